"""The closed loop of a built-in controller run in C, many servo ticks per call.

`run` advances the plant and a `control.PIRC` (PI, or PI with the repetitive add-on)
through n servo ticks in one call of afm_loop.c: the error of a measured signal against
its reference, the controller's command, the plant core's tick (afm_plant.c, the one
Plant.step calls).
`run_line` is a scan's line (the lock-in amplitude against the setpoint, z = z0 - u),
`run_tracking` the stage tracking a reference (z = z0 + u). They do what the per-tick
Python loops over `Plant.step` in afmsim.scan and afmsim.experiments.track do, in the
same order and the same floating-point operations, so both give the same numbers bit
for bit (tests check it); only Python's share of each tick goes.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass, fields

import numpy as np

from afmsim import _native
from afmsim.control import PIRC
from afmsim.plant import Measurement, Plant, diverged_error, reset_error

MEASUREMENT_FIELDS = tuple(f.name for f in fields(Measurement))  # time_s first

class _LoopLaw(ctypes.Structure):
    """afm_loop_law (afm_loop.h)."""

    _fields_ = [("reference", ctypes.POINTER(ctypes.c_double)), ("field", ctypes.c_int),
                ("offset", ctypes.c_double), ("z0", ctypes.c_double), ("sign", ctypes.c_double)]


@dataclass
class LoopRun:
    """The per-tick signals of a loop run in C: the measured signal y (less its offset),
    the error e = r - y and the command z of each tick (m), and the measurement after it
    (`measurements[i]`, in the order of `MEASUREMENT_FIELDS`)."""

    measured_m: np.ndarray
    error_m: np.ndarray
    z_command_m: np.ndarray
    measurements: np.ndarray

    def signal(self, name: str) -> np.ndarray:
        """One Measurement field over the line, by its name."""
        return self.measurements[:, MEASUREMENT_FIELDS.index(name)]

    @property
    def last(self) -> Measurement:
        """The measurement after the last tick, as Plant.step returned it."""
        return Measurement(*self.measurements[-1].tolist())


def _library() -> ctypes.CDLL:
    lib = _native.load_plugin()
    if not getattr(lib, "_afm_loop_ready", False):
        dp = ctypes.POINTER(ctypes.c_double)
        lib.afm_loop_run.restype = ctypes.c_int
        lib.afm_loop_run.argtypes = [ctypes.c_void_p, ctypes.c_void_p,
                                     ctypes.POINTER(_native.PlantLayout), ctypes.c_void_p,
                                     ctypes.c_void_p, dp, ctypes.POINTER(_LoopLaw),
                                     ctypes.c_double, dp, dp, ctypes.c_int, dp, dp, dp, dp,
                                     ctypes.POINTER(ctypes.c_int)]
        lib._afm_loop_ready = True
    return lib


def run(plant: Plant, ctrl: PIRC, reference_m: np.ndarray, field: str, offset_m: float,
        z0_m: float, sign: float, measured_m: float, x_m: np.ndarray | None = None,
        y_m: np.ndarray | None = None) -> LoopRun:
    """len(reference_m) servo ticks of ctrl on plant: y = the Measurement field `field`
    less offset_m (measured_m before the first tick), e = reference_m[i] - y,
    z = z0_m + sign ctrl.update(e), then plant.step(z, x_m[i], y_m[i]) (None: held).

    Raises what Plant.step would raise at the tick where it would (a command beyond
    its travel, a diverged or reset simulation); the plant and ctrl are then where the
    Python loop would have left them."""
    ref = np.ascontiguousarray(reference_m, dtype=float)
    n = ref.size
    cmds = []
    for name, c in (("x_m", x_m), ("y_m", y_m)):
        if c is not None:
            c = np.ascontiguousarray(c, dtype=float)
            if c.shape != (n,):
                raise ValueError(f"{name} has {c.size} commands for {n} ticks: they must match")
        cmds.append(c)
    if sign not in (1.0, -1.0):
        raise ValueError(f"sign={sign!r} must be +1 or -1")
    law = _LoopLaw(ref.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                   MEASUREMENT_FIELDS.index(field) - 1, offset_m, z0_m, sign)
    lib = _library()
    z, e, y = np.empty(n), np.empty(n), np.empty(n)
    rows = np.empty((n, len(MEASUREMENT_FIELDS)))
    fail = ctypes.c_int()
    dp = ctypes.POINTER(ctypes.c_double)
    ptr = [None if c is None else c.ctypes.data_as(dp) for c in cmds]
    code = lib.afm_loop_run(plant.model._address, plant.data._address,
                            ctypes.byref(plant.layout), *ctrl.native_step(), ctypes.byref(law),
                            measured_m, ptr[0], ptr[1], n, z.ctypes.data_as(dp),
                            e.ctypes.data_as(dp), y.ctypes.data_as(dp),
                            rows.ctypes.data_as(dp), ctypes.byref(fail))
    del ref  # kept alive through the call
    i = fail.value
    if code == _native.PLANT_COMMAND:
        xs, ys = (None if c is None else float(c[i]) for c in cmds)
        plant.check_commands(float(z[i]), xs, ys)  # raises its own error
        raise RuntimeError(f"afm_loop_run refused tick {i} with commands in range")
    if code == _native.PLANT_DIVERGED:
        raise diverged_error(float(rows[i, 0]))
    if code == _native.PLANT_RESET:
        raise reset_error(float(rows[i, 0]))
    if code != _native.PLANT_OK:
        raise RuntimeError(f"afm_loop_run returned {code}")
    return LoopRun(y, e, z, rows)


def run_line(plant: Plant, ctrl: PIRC, setpoint_m: float, z0_m: float,
             amplitude_m: float, x_m: np.ndarray, y_m: np.ndarray) -> LoopRun:
    """A scan's line: e = setpoint_m - lock-in amplitude (amplitude_m before the first
    tick), z = z0_m - ctrl.update(e), then plant.step(z, x_m[i], y_m[i])."""
    return run(plant, ctrl, np.full(len(x_m), float(setpoint_m)), "lockin_amplitude_m", 0.0,
               z0_m, -1.0, amplitude_m, x_m, y_m)


def run_tracking(plant: Plant, ctrl: PIRC, reference_m: np.ndarray, z0_m: float,
                 stage_z_m: float) -> LoopRun:
    """The stage tracking reference_m about z0_m: y = stage sensor - z0_m (stage_z_m
    before the first tick), e = r - y, z = z0_m + ctrl.update(e), scanner held."""
    return run(plant, ctrl, reference_m, "stage_z_m", z0_m, z0_m, 1.0, stage_z_m)
