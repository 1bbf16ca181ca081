"""The compiled probe plugin: locating, registering, and calling into it."""

from __future__ import annotations

import ctypes
import functools
import os
from pathlib import Path

import mujoco
import numpy as np

PLUGIN_NAME = "afmsim.probe"
_LIB_NAME = "libafmsim_probe.so"


class PluginNotFoundError(RuntimeError):
    """The compiled plugin library is missing (the package was not built)."""


def plugin_path() -> Path:
    """Path of the plugin library: $AFMSIM_PLUGIN if set, else next to this module."""
    env = os.environ.get("AFMSIM_PLUGIN")
    path = Path(env) if env else Path(__file__).with_name(_LIB_NAME)
    if not path.is_file():
        raise PluginNotFoundError(
            f"afmsim plugin library not found at {path}; build and install the package "
            "with 'pip install .' (or point AFMSIM_PLUGIN at a built library)"
        )
    return path


def plugin_soname() -> str:
    """The plugin's SONAME, shared by the package's copy and the FMUs' copy."""
    from importlib.metadata import version

    return f"{_LIB_NAME}.{version('afmsim')}"


@functools.lru_cache(maxsize=1)
def load_plugin() -> ctypes.CDLL:
    """Register the plugin with MuJoCo (once per process) and return the library.

    An FMU loaded into this process before (through FMPy, say) brings its own copy
    of the plugin with the same SONAME, already registered: that copy is used, as
    loading a second one would register the plugin twice (a MuJoCo error).
    """
    from importlib.metadata import PackageNotFoundError

    try:
        lib = ctypes.CDLL(plugin_soname(), mode=os.RTLD_NOLOAD | os.RTLD_NOW)
    except (OSError, PackageNotFoundError):  # not loaded yet; or run from a source tree
        lib = None
    if lib is None:
        path = plugin_path()
        mujoco.mj_loadPluginLibrary(str(path))
        lib = ctypes.CDLL(str(path))
    lib.afmsim_probe_slot.restype = ctypes.c_int
    lib.afmsim_probe_slot.argtypes = [ctypes.c_char_p]
    lib.afmsim_probe_nsensor.restype = ctypes.c_int
    lib.afmsim_probe_param.restype = ctypes.POINTER(ProbeParamRow)
    lib.afmsim_probe_param.argtypes = [ctypes.c_int]
    lib.afmsim_measurement.restype = ctypes.POINTER(MeasurementRow)
    lib.afmsim_measurement.argtypes = [ctypes.c_int]
    lib.afmsim_servo_param.restype = ctypes.POINTER(ProbeParamRow)
    lib.afmsim_servo_param.argtypes = [ctypes.c_int]
    lib.afmsim_probe_burst_flush.restype = None
    lib.afmsim_probe_burst_flush.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.afmsim_check_state.restype = ctypes.c_int
    lib.afmsim_check_state.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_char_p,
                                       ctypes.c_int]
    _bind_plant(lib)
    return lib


#: the kinds of the probe's parameters (afm_probe_params.h, AFM_PARAM_*)
PARAM_NUMBER, PARAM_INTEGER, PARAM_CHOICE, PARAM_LIST, PARAM_NAME = range(5)


class ProbeParamRow(ctypes.Structure):
    """afm_probe_param_row (afm_probe_params.h): one probe parameter's name, SI unit, kind,
    limits (inf: none) with open ends and their text as written, choices and doc."""

    _fields_ = [("name", ctypes.c_char_p), ("unit", ctypes.c_char_p), ("kind", ctypes.c_int),
                ("lower", ctypes.c_double), ("upper", ctypes.c_double),
                ("lower_open", ctypes.c_int), ("upper_open", ctypes.c_int),
                ("lower_text", ctypes.c_char_p), ("upper_text", ctypes.c_char_p),
                ("choices", ctypes.c_char_p), ("doc", ctypes.c_char_p)]


def probe_param_rows() -> list[ProbeParamRow]:
    """The plugin's parameter table (afmsim_probe_param), row by row in its order."""
    return _rows(load_plugin().afmsim_probe_param)


def servo_param_rows() -> list[ProbeParamRow]:
    """The stage servo's parameter table (afmsim_servo_param, afm_servo_params.h: the
    probe's row type), row by row in its order."""
    return _rows(load_plugin().afmsim_servo_param)


def _rows(table) -> list[ProbeParamRow]:
    rows, i = [], 0
    while row := table(i):
        rows.append(row.contents)
        i += 1
    return rows


class MeasurementRow(ctypes.Structure):
    """afm_measurement_row (afm_plant.h): one field of the plant core's measurement row, its
    name (afmsim.Measurement's field, the plant FMU's output), SI unit and meaning."""

    _fields_ = [("name", ctypes.c_char_p), ("unit", ctypes.c_char_p), ("doc", ctypes.c_char_p)]


def measurement_rows() -> list[MeasurementRow]:
    """The plant core's measurement table (afmsim_measurement), field by field in its row."""
    lib = load_plugin()
    rows, j = [], 0
    while row := lib.afmsim_measurement(j):
        rows.append(row.contents)
        j += 1
    return rows


#: afm_plant_tick's and afm_plant_hold's codes (afm_plant.h, AFM_PLANT_*)
PLANT_OK, PLANT_COMMAND, PLANT_DIVERGED, PLANT_RESET = 0, 1, 2, 3
#: the scanner commands a tick applies (AFM_PLANT_SET_X, AFM_PLANT_SET_Y)
PLANT_SET_X, PLANT_SET_Y = 1, 2
#: the tip shapes (afm_physics.h, AFM_TIP_*)
TIP_SPHERE, TIP_CONE = 0, 1
#: the measurement row after its time (AFM_PLANT_NMEAS)
PLANT_NMEAS = 17


#: the stage map's bound (afm_plant.h, AFM_MAP_MAXN)
MAP_MAXN = 12
#: why a layout has no stage map (afm_plant.h, AFM_MAP_*), by its index
MAP_WHY = ("on", "the probe is at fidelity full",
           "the z actuator is not an afmsim.stage_servo on its joint",
           "more joints, activations or stage servo state than the map holds",
           "a stage sensor is not a plain jointpos of its joint",
           "the map missed MuJoCo's steps in its check",
           "no memory for the map's scratch data")


class StageMap(ctypes.Structure):
    """afm_stage_map (afm_plant.h): the averaged tick's stage, MuJoCo's step of the
    joints as an affine map with the z servo stepped by its own code (why: MAP_WHY's
    index)."""

    _fields_ = [("why", ctypes.c_int), ("n", ctypes.c_int), ("nq", ctypes.c_int),
                ("servo", ctypes.c_int), ("force", ctypes.c_int), ("gear", ctypes.c_double),
                ("err", ctypes.c_double), ("a", ctypes.c_double * (MAP_MAXN * MAP_MAXN)),
                ("bz", ctypes.c_double * MAP_MAXN), ("bx", ctypes.c_double * MAP_MAXN),
                ("by", ctypes.c_double * MAP_MAXN), ("bf", ctypes.c_double * MAP_MAXN),
                ("c", ctypes.c_double * MAP_MAXN), ("nz", ctypes.c_int),
                ("nz_row", ctypes.c_int * (MAP_MAXN * MAP_MAXN)),
                ("nz_col", ctypes.c_int * (MAP_MAXN * MAP_MAXN)),
                ("nz_val", ctypes.c_double * (MAP_MAXN * MAP_MAXN))]


class PlantLayout(ctypes.Structure):
    """afm_plant_layout (afm_plant.h): the MuJoCo steps of a servo period, the actuators
    and joints of z, x, y, their travels (m), the sensordata index of each measurement
    field, and the plugin_state addresses of the probe's state, its named scalars
    (state_slot) and its deflection burst (burst_n samples), and the probe's constants as
    the plugin parsed them (SI; tip_shape: TIP_SPHERE or TIP_CONE)."""

    _fields_ = [("steps_per_tick", ctypes.c_int), ("act", ctypes.c_int * 3),
                ("jnt", ctypes.c_int * 3), ("lo", ctypes.c_double * 3),
                ("hi", ctypes.c_double * 3), ("nmeas", ctypes.c_int),
                ("meas", ctypes.c_int * PLANT_NMEAS), ("probe_state", ctypes.c_int),
                ("probe_scalars", ctypes.c_int), ("probe_burst", ctypes.c_int),
                ("burst_n", ctypes.c_int), ("servo_period", ctypes.c_double),
                ("free_amplitude", ctypes.c_double), ("k", ctypes.c_double),
                ("q", ctypes.c_double), ("tip_radius", ctypes.c_double),
                ("cone_half_angle", ctypes.c_double), ("nmodes", ctypes.c_int),
                ("tip_shape", ctypes.c_int), ("probe_lockin", ctypes.c_int),
                ("probe_rms", ctypes.c_int), ("servo_state", ctypes.c_int),
                ("probe_inst", ctypes.c_int), ("map", StageMap)]


def _bind_plant(lib: ctypes.CDLL) -> None:
    vp, d, i = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    lib.afm_plant_tick.restype = i
    lib.afm_plant_tick.argtypes = [vp, vp, vp, ctypes.c_longlong, d, d, d, i, vp, vp]
    lib.afm_plant_layout_size.restype = ctypes.c_size_t
    lib.afm_plant_layout_size.argtypes = []
    if lib.afm_plant_layout_size() != ctypes.sizeof(PlantLayout):
        raise RuntimeError("afmsim._native.PlantLayout does not mirror afm_plant_layout "
                           "(afm_plant.h): the package and its plugin are out of step")
    lib.afm_plant_hold.restype = i
    lib.afm_plant_hold.argtypes = [vp, vp, vp, d, d, d, vp]
    lib.afm_plant_layout_init.restype = i
    lib.afm_plant_layout_init.argtypes = [vp, vp, vp, ctypes.c_char_p, i]


def plant_layout(model: mujoco.MjModel, data: mujoco.MjData) -> PlantLayout:
    """The plant core's layout of this model (afm_plant_layout_init); ValueError saying
    what the model lacks."""
    layout, buf = PlantLayout(), ctypes.create_string_buffer(256)
    if load_plugin().afm_plant_layout_init(model._address, data._address,
                                           ctypes.addressof(layout), buf, len(buf)):
        raise ValueError(f"the model cannot be stepped: {buf.value.decode()}")
    return layout


def check_state(model: mujoco.MjModel, data: mujoco.MjData) -> str | None:
    """Why the afmsim plugins cannot run from data's state (a restored one), or None."""
    buf = ctypes.create_string_buffer(256)
    if load_plugin().afmsim_check_state(model._address, data._address, buf, len(buf)) == 0:
        return None
    return buf.value.decode()


def state_slot(name: str) -> int:
    """Index of a named scalar in the plugin state, after the modal coordinates."""
    i = load_plugin().afmsim_probe_slot(name.encode())
    if i < 0:
        raise KeyError(name)
    return i


@functools.lru_cache(maxsize=1)
def _libmujoco() -> ctypes.CDLL:
    folder = Path(mujoco.__file__).parent
    libs = sorted(folder.glob("libmujoco.so.*"))
    if not libs:
        raise PluginNotFoundError(f"libmujoco.so.* not found in {folder}")
    return ctypes.CDLL(str(libs[-1]))


def disable_profiling_timer() -> None:
    """Remove the profiling timer the bindings install with every MjData.

    It costs 2-3x on small models (see the engineering notes) and only feeds
    MuJoCo's internal timers, which afmsim does not use.
    """
    ctypes.c_void_p.in_dll(_libmujoco(), "mjcb_time").value = None


@functools.lru_cache(maxsize=1)
def control_lib() -> ctypes.CDLL:
    """The controller library (plain C, no MuJoCo)."""
    env = os.environ.get("AFMSIM_CONTROL_LIB")
    path = Path(env) if env else Path(__file__).with_name("libafmsim_control.so")
    if not path.is_file():
        raise PluginNotFoundError(
            f"afmsim controller library not found at {path}; build and install the package "
            "with 'pip install .'"
        )
    lib = ctypes.CDLL(str(path))
    dp = ctypes.POINTER(ctypes.c_double)
    lib.afm_pirc_new.restype = ctypes.c_void_p
    lib.afm_pirc_new.argtypes = [ctypes.c_double] * 4 + [ctypes.c_int] * 4 + [dp, ctypes.c_int, dp]
    lib.afm_pirc_free.argtypes = [ctypes.c_void_p]
    lib.afm_pirc_reset.argtypes = [ctypes.c_void_p]
    lib.afm_pirc_enable_rc.argtypes = [ctypes.c_void_p, ctypes.c_int]
    lib.afm_pirc_step.restype = ctypes.c_double
    lib.afm_pirc_step.argtypes = [ctypes.c_void_p, ctypes.c_double, dp]
    lib.afm_rc_max_period.restype = ctypes.c_int
    lib.afm_rc_max_period.argtypes = []
    return lib


class _HField(ctypes.Structure):
    """afm_hfield (afm_physics.h)."""

    _fields_ = [("data", ctypes.POINTER(ctypes.c_float)), ("nrow", ctypes.c_int),
                ("ncol", ctypes.c_int), ("half_x", ctypes.c_double),
                ("half_y", ctypes.c_double), ("scale_z", ctypes.c_double),
                ("block_max", ctypes.POINTER(ctypes.c_float)), ("block", ctypes.c_int)]


def dilated_heights(data: np.ndarray, half_x_m: float, half_y_m: float, scale_z_m: float,
                    x_m: np.ndarray, y_m: np.ndarray, radius_m: float,
                    cone_half_angle_rad: float | None, block: int = 16) -> np.ndarray:
    """The plugin's own tip-dilated heights (m) of a heightfield (float32 data in [0, 1]
    times scale_z_m) at the points (x_m, y_m): the sphere of radius_m, or the
    sphere-capped cone of that half-angle (with the block maxima the plugin uses)."""
    lib = load_plugin()
    fp = ctypes.POINTER(ctypes.c_float)
    hf_p = ctypes.POINTER(_HField)
    lib.afm_dilated_height.restype = ctypes.c_double
    lib.afm_dilated_height.argtypes = [hf_p] + [ctypes.c_double] * 3
    lib.afm_dilated_height_cone.restype = ctypes.c_double
    lib.afm_dilated_height_cone.argtypes = [hf_p] + [ctypes.c_double] * 4
    lib.afm_hfield_block_max.restype = ctypes.c_int
    lib.afm_hfield_block_max.argtypes = [hf_p, ctypes.c_int, fp]
    d = np.ascontiguousarray(data, dtype=np.float32)
    hf = _HField(d.ctypes.data_as(fp), d.shape[0], d.shape[1], half_x_m, half_y_m, scale_z_m,
                 None, 0)
    bmax = None
    if cone_half_angle_rad is not None and block > 0:
        nbr, nbc = -(-(d.shape[0] - 1) // block), -(-(d.shape[1] - 1) // block)
        bmax = np.empty(nbr * nbc, dtype=np.float32)
        lib.afm_hfield_block_max(ctypes.byref(hf), block, bmax.ctypes.data_as(fp))
        hf.block_max, hf.block = bmax.ctypes.data_as(fp), block
    xs, ys = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
    out = np.empty(xs.shape)
    for i, (x, y) in enumerate(zip(xs.ravel(), ys.ravel(), strict=True)):
        out.flat[i] = (lib.afm_dilated_height(ctypes.byref(hf), x, y, radius_m)
                       if cone_half_angle_rad is None else
                       lib.afm_dilated_height_cone(ctypes.byref(hf), x, y, radius_m,
                                                   cone_half_angle_rad))
    return out
