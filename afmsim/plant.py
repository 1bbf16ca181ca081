"""The plant: the MuJoCo model of the AFM with the probe plugin, stepped per servo tick.

The controller sends a z command (and scanner commands) each servo period; the
physics runs many MuJoCo steps inside one :meth:`Plant.step`, and the plugin
integrates the cantilever in many sub-steps inside each MuJoCo step.

Commands beyond the travel of an axis are refused with a ValueError (never
clipped silently): a controller is expected to limit its own output.
"""

from __future__ import annotations

import ctypes
import errno
import functools
import math
import numbers
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from afmsim import _native, metrics
from afmsim import instrument as instrument_presets
from afmsim.parameters import (
    PROBE_KEYS,
    check_tip_fits,
    describe_tip,
    first_choice,
    validate_probe_config,
    validate_stage_config,
)
from afmsim.samples import HeightMap

#: the z stage's drive electronics' plugin (afm_servo.c)
SERVO_PLUGIN_NAME = "afmsim.stage_servo"

#: the axes, in the plant core's order (afm_plant.h, AFM_AXIS_*)
AXES = ("stage_z", "scanner_x", "scanner_y")


@functools.cache
def measurement_fields() -> tuple[str, ...]:
    """Measurement's fields after its time, from the plant core's table (afm_plant.h,
    afmsim_measurement): the stage and scanner sensors, then the probe's outputs."""
    return tuple(r.name.decode() for r in _native.measurement_rows())


def default_model_path() -> Path:
    """The default plant's MJCF (installed with the package, or the source tree's)."""
    here = Path(__file__).parent
    for candidate in (here / "models" / "afm.xml", here.parent / "models" / "afm.xml"):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"default model afm.xml not found under {here}")


@dataclass(slots=True)
class Measurement:
    """What the plant reports at the end of one servo period (SI units).

    mean_force_n, peak_force_n, min_gap_m, peak_indentation_m and
    dissipated_energy_j (per drive cycle) cover the servo period just finished;
    the others are instantaneous. Forces are positive when repulsive. The peak force
    and the smallest gap are located inside the integrator's sub-steps (on the quintic
    Hermite path of the gap through each sub-step's ends), not read at its stages.
    """

    time_s: float
    stage_z_m: float
    scanner_x_m: float
    scanner_y_m: float
    lockin_amplitude_m: float
    lockin_phase_rad: float
    rms_amplitude_m: float
    deflection_m: float
    tip_velocity_m_s: float
    gap_m: float
    force_n: float
    mean_force_n: float
    peak_force_n: float
    min_gap_m: float
    peak_indentation_m: float
    dissipated_energy_j: float
    surface_height_m: float
    #: the stage's true position (its joint: stage_z_m is its sensor's reading, with the
    #: instrument's noise and ADC): the truth a profile is scored against
    true_stage_z_m: float


MEASUREMENT_FIELDS = tuple(f.name for f in fields(Measurement))


@dataclass(frozen=True)
class ProbeConstants:
    """The probe's constants that the scan's figures use, as the plugin parsed them."""

    free_amplitude_m: float
    k_n_m: float
    q: float
    tip_radius_m: float

    def nominal_force_n(self, setpoint_m: float) -> float:
        """metrics.nominal_force of this probe at the amplitude setpoint (m), N."""
        return metrics.nominal_force(self.free_amplitude_m, setpoint_m, self.k_n_m, self.q)


@dataclass(frozen=True)
class Parameter:
    """One physical parameter of the plant, with its unit and where it comes from."""

    name: str
    value: Any
    unit: str
    description: str


def probe_defaults(model: str | Path | None = None) -> dict[str, str]:
    """The probe configuration an MJCF gives (default: the package's model), uncompiled;
    keys it leaves out take the plugin's defaults (PROBE_KEYS' descriptions say which)."""
    _native.load_plugin()
    path = Path(model) if model is not None else default_model_path()
    return dict(Plant._probe_plugin(mujoco.MjSpec.from_file(str(path))).config)


def stage_defaults(model: str | Path | None = None) -> dict[str, str]:
    """The z stage servo's configuration an MJCF gives (default: the package's model),
    uncompiled; keys it leaves out are 0 (off), "closed" for servo."""
    _native.load_plugin()
    path = Path(model) if model is not None else default_model_path()
    return dict(Plant._servo_plugin(mujoco.MjSpec.from_file(str(path))).config)


def diverged_error(time_s: float) -> FloatingPointError:
    """What a step raises when a measurement is not finite."""
    return FloatingPointError(f"the simulation diverged at t = {time_s!r} s")


def reset_error(time_s: float) -> FloatingPointError:
    """What a step raises when MuJoCo reset the state during it."""
    return FloatingPointError(f"the simulation became unstable near t = {time_s!r} s "
                              "(MuJoCo reset it); check the model's stiffness, damping "
                              "and timestep")


def _finite(name: str, v: float) -> float:
    if isinstance(v, (str, bytes, bool)):  # float("9e-6") would take a string silently
        raise TypeError(f"{name} command {v!r} is a {type(v).__name__}; give a number in m")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TypeError(f"{name} command {v!r} is a {type(v).__name__}; give a number "
                        "in m") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} command {v!r} is not finite")
    return x


class Plant:
    """The AFM plant: stage, scanner, sample and probe, stepped per servo period.

    model: path of an MJCF (default: the package's models/afm.xml).
    sample: a HeightMap to put into the sample heightfield (default: the model's).
    probe: overrides of the probe plugin configuration (see PROBE_KEYS); "integrator"
        picks the fast cantilever's sub-step rule: "contact" (default: steps from the
        tip's motion and the contact, split at the force law's kinks and jumps, a
        contact's pieces laid out from its onset, higher modes carried exactly) or
        "rk4-fixed" (the rule before it, per cycle of the highest mode).
    stage: overrides of the z stage's drive electronics (the afmsim.stage_servo
        instance; see STAGE_KEYS): its servo, the sensor's and the amplifier's noise, the
        converters, the piezo's hysteresis and creep.
    reference: replace the fast cantilever by an ordinary MuJoCo slide joint
        stepped by MuJoCo's RK4 at reference_steps_per_cycle steps per cycle.
    fidelity: "full" (the default: every cantilever cycle resolved) or "averaged" (the
        first mode's envelope driven by the tip-sample force's cycle integrals, with the
        full integrator taking over where averaging fails; docs/physics.md, "The averaged
        probe"); the same as probe={"fidelity": ...}. None: the model's.
    edit: a function that changes any other parameter of the model before it is
        compiled, given the mujoco.MjSpec (e.g. ``lambda s: setattr(s.joint("stage_z"),
        "stiffness", [4e6, 0, 0])``).
    instrument: the instrument's imperfections (afmsim.instrument): a preset's name
        ("ideal", the default: the model as it is; "lab"), a JSON file's path or an
        Instrument; set in the model before probe's overrides, which win over it.
    """

    def __init__(
        self,
        model: str | Path | None = None,
        *,
        sample: HeightMap | None = None,
        probe: Mapping[str, Any] | None = None,
        stage: Mapping[str, Any] | None = None,
        reference: bool = False,
        reference_steps_per_cycle: int = 200,
        edit: Callable[[mujoco.MjSpec], None] | None = None,
        instrument: str | Path | instrument_presets.Instrument | None = None,
        fidelity: str | None = None,
    ) -> None:
        _native.load_plugin()
        self.instrument = instrument_presets.load(instrument)
        path = Path(model) if model is not None else default_model_path()
        if not path.is_file():
            raise FileNotFoundError(errno.ENOENT, "model file not found", str(path))
        try:
            spec = mujoco.MjSpec.from_file(str(path))
        except Exception as e:  # MuJoCo raises ValueError with its parser message
            raise ValueError(f"invalid model file {path}: {e}") from None
        self.model_path = path
        self.instrument.apply(spec)
        if edit is not None:
            edit(spec)
        probe = dict(probe or {})
        if fidelity is not None:
            if probe.get("fidelity", fidelity) != fidelity:
                raise ValueError(f"fidelity={fidelity!r} and probe fidelity="
                                 f"{probe['fidelity']!r} disagree")
            probe["fidelity"] = fidelity
        overrides = validate_probe_config(probe)
        if stage:
            servo = self._servo_plugin(spec)
            servo.config = dict(servo.config) | validate_stage_config(dict(stage))
        plugin = self._probe_plugin(spec)
        config = dict(plugin.config)
        config.update(overrides)
        if reference or overrides.get("mode") == "reference":  # probe={"mode": ...} too
            if int(float(config.get("nmodes", "1"))) != 1:
                raise ValueError("the reference configuration supports nmodes=1 only")
            if reference_steps_per_cycle < 48:
                raise ValueError(
                    f"reference_steps_per_cycle={reference_steps_per_cycle} must be >= 48"
                )
            config["mode"] = "reference"
            self._make_reference(spec, config, int(reference_steps_per_cycle))
        plugin.config = config
        self.config: dict[str, str] = config
        if sample is not None:
            self._set_sample_spec(spec, sample)
        hf = spec.hfield("sample")
        if hf is not None and "tip_radius" in config:
            check_tip_fits(probe.get("tip_radius", config["tip_radius"]),
                           float(hf.size[0]), float(hf.size[1]))
        try:
            self.model = spec.compile()
        except Exception as e:
            msg = str(e)
            own = re.search(r"afmsim\.\w+: ", msg)  # the plugin's own words say what is wrong
            if own:  # (not MuJoCo's naming of a plugin, "for plugin afmsim.stage_servo")
                msg = msg[own.start():]
            lines = list(dict.fromkeys(ln.strip() for ln in msg.splitlines() if ln.strip()))
            msg = lines[0] if lines and lines[0].startswith("afmsim.") else "; ".join(lines)
            raise ValueError(f"cannot build the plant from {path}: {msg}") from None
        self.spec = spec
        if sample is not None:
            self._write_sample(sample)
        self.sample = sample
        self.data = mujoco.MjData(self.model)
        _native.disable_profiling_timer()
        self._index()
        self.reset()

    # ------------------------------------------------------------------ building
    @staticmethod
    def _probe_plugin(spec: mujoco.MjSpec):
        for p in spec.plugins:
            if p.plugin_name == _native.PLUGIN_NAME:
                return p
        raise ValueError(f"model has no {_native.PLUGIN_NAME} plugin instance")

    @staticmethod
    def _servo_plugin(spec: mujoco.MjSpec):
        for p in spec.plugins:
            if p.plugin_name == SERVO_PLUGIN_NAME:
                return p
        raise ValueError(f"model has no {SERVO_PLUGIN_NAME} plugin instance to override")

    @staticmethod
    def _make_reference(spec: mujoco.MjSpec, config: dict[str, str], spc: int) -> None:
        missing = [key for key in ("f0", "k", "q") if key not in config]
        if missing:  # the joint is made before the plugin parses them: no default to take
            raise ValueError(f"the reference mode builds the cantilever's joint from f0, k "
                             f"and q: the MJCF's probe sets no {', '.join(missing)}")
        f0, k, q = (float(config[key]) for key in ("f0", "k", "q"))
        w = 2 * math.pi * f0
        mass = k / w**2
        site_name = config.get("tip_site", "tip")
        site = spec.site(site_name)
        if site is None:
            raise ValueError(f"tip_site {site_name!r} not found in the model")
        parent = site.parent
        pos = np.array(site.pos)
        spec.delete(site)
        body = parent.add_body(name="cantilever", pos=[0, 0, 0])
        body.add_joint(name="cantilever", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1],
                       stiffness=[k], damping=[mass * w / q])
        body.mass = mass
        body.inertia = [mass * 1e-12 + 1e-15] * 3
        body.explicitinertial = True
        body.add_site(name=site_name, pos=pos)
        config["cantilever_joint"] = "cantilever"
        spec.option.timestep = 1.0 / (f0 * spc)
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4

    @staticmethod
    def _set_sample_spec(spec: mujoco.MjSpec, sample: HeightMap) -> None:
        hf = spec.hfield("sample")
        if hf is None:
            raise ValueError("model has no heightfield named 'sample'")
        hf.file = ""
        hf.nrow, hf.ncol = sample.heights_m.shape
        hf.userdata = sample.normalized().ravel().tolist()
        base = hf.size[3]
        hf.size = [sample.half_x_m, sample.half_y_m, max(sample.elevation_m, 1e-12), base]

    def _write_sample(self, sample: HeightMap) -> None:
        i = self.model.hfield("sample").id
        adr, n = self.model.hfield_adr[i], sample.heights_m.size
        self.model.hfield_data[adr:adr + n] = sample.normalized().ravel()

    def _index(self) -> None:
        m = self.model
        #: the layout the plant core's tick and hold read (afm_plant.h), shared with the
        #: compiled loop: actuator ids and travels by axis, and the sensordata index of
        #: each Measurement field after its time
        self.layout = lay = _native.plant_layout(m, self.data)
        self.actuators = dict(zip(AXES, lay.act, strict=True))
        self.travel_m = {n: (lay.lo[i], lay.hi[i]) for i, n in enumerate(AXES)}
        self.measurement_index = np.array(lay.meas[:lay.nmeas])
        self._sens = dict(zip(AXES, lay.meas[:len(AXES)], strict=True))
        if measurement_fields() != tuple(f.name for f in fields(Measurement))[1:]:
            raise RuntimeError("the plant core's measurement table (afm_plant.h) does not "
                               "match this afmsim version's Measurement")
        self.timestep_s = float(m.opt.timestep)
        self.servo_period_s = lay.servo_period
        self.steps_per_tick = lay.steps_per_tick
        self._lib = _native.load_plugin()
        self._row = np.empty(1 + len(self.measurement_index))  # the tick's: time first
        self._which = ctypes.c_int()
        self._tick_args = (ctypes.addressof(self.layout), self.steps_per_tick)
        self._out_args = (self._row.ctypes.data, ctypes.addressof(self._which))
        self.nmodes = lay.nmodes
        self._nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)

    def servo_config(self) -> dict[str, str]:
        """Configuration of the z-stage's drive electronics (afmsim.stage_servo)."""
        try:
            return dict(self._servo_plugin(self.spec).config)
        except ValueError:
            return {}

    # ------------------------------------------------------------------ stepping
    def reset(self, stage_z_m: float = 0.0, x_m: float = 0.0, y_m: float = 0.0) -> Measurement:
        """Reset to rest: the stage and scanner held still at the given positions (the
        z drive in its steady state there, its piezo's hysteresis and creep at rest; with
        a DAC, at the code it rounds stage_z_m to), the cantilever at rest, the
        demodulators empty, time zero. Commands beyond the travel are refused before
        anything moves."""
        c = self.check_commands(stage_z_m, x_m, y_m)
        code = self._lib.afm_plant_hold(self.model._address, self.data._address,
                                        self._tick_args[0], c["stage_z"], c["scanner_x"],
                                        c["scanner_y"], self._out_args[1])
        if code != _native.PLANT_OK:
            raise RuntimeError(f"afm_plant_hold refused commands in range ({code})")
        return self.measure()

    def check_commands(self, z_m: float, x_m: float | None, y_m: float | None
                       ) -> dict[str, float]:
        """The commands (m) by axis, each refused (ValueError, TypeError) where it is not a
        finite number within its axis' travel; x_m, y_m of None are left out."""
        out = {"stage_z": _finite("z", z_m)}
        if x_m is not None:
            out["scanner_x"] = _finite("x", x_m)
        if y_m is not None:
            out["scanner_y"] = _finite("y", y_m)
        for name, v in out.items():
            lo, hi = self.travel_m[name]
            if not lo <= v <= hi:
                raise ValueError(
                    f"{name} command {v!r} m is beyond its travel [{lo!r}, {hi!r}] m"
                )
        return out

    def step(self, z_m: float, x_m: float | None = None, y_m: float | None = None) -> Measurement:
        """Apply the commands (m) for one servo period and advance it (the plant core's
        tick, afm_plant.c).

        Scanner commands left as None keep their previous values.
        """
        held = x_m is None, y_m is None
        try:
            code = self._lib.afm_plant_tick(
                self.model._address, self.data._address, *self._tick_args, z_m,
                0.0 if held[0] else x_m, 0.0 if held[1] else y_m,
                (0 if held[0] else _native.PLANT_SET_X) | (0 if held[1] else
                                                           _native.PLANT_SET_Y),
                *self._out_args)
        except ctypes.ArgumentError:  # not a number ctypes takes: check_commands says why
            c = self.check_commands(z_m, x_m, y_m)
            return self.step(c["stage_z"], c.get("scanner_x"), c.get("scanner_y"))
        v = self._row.tolist()
        if code != _native.PLANT_OK:
            self._refuse(code, v[0], z_m, x_m, y_m)
        return Measurement(*v)

    def _refuse(self, code: int, time_s: float, z_m: float, x_m: float | None,
                y_m: float | None) -> None:
        """Raise the error of a tick's code (afm_plant.h)."""
        if code == _native.PLANT_COMMAND:
            self.check_commands(z_m, x_m, y_m)  # raises the specific error
            raise RuntimeError("afm_plant_tick refused commands in range")
        if code == _native.PLANT_DIVERGED:
            raise diverged_error(time_s)
        if code == _native.PLANT_RESET:
            raise reset_error(time_s)
        raise RuntimeError(f"afm_plant_tick returned {code}")

    def measure(self) -> Measurement:
        """The current measurement (as returned by the last step)."""
        v = self.data.sensordata[self.measurement_index].tolist()
        return Measurement(float(self.data.time), *v)

    # ------------------------------------------------------------------ drive, state
    def set_drive(self, force_n: float | None = None, frequency_hz: float | None = None,
                  free_amplitude_m: float | None = None) -> None:
        """Change the dither drive at run time: its force amplitude on the first mode
        (or the free amplitude it gives at resonance, A = F Q / k) and its frequency."""
        s = self.data.plugin_state
        if free_amplitude_m is not None:
            if force_n is not None:
                raise ValueError("give force_n or free_amplitude_m, not both")
            a = _finite("free amplitude", free_amplitude_m)
            if a < 0:
                raise ValueError(f"free_amplitude_m={a!r} must be >= 0")
            c = self.probe_constants
            force_n = c.k_n_m * a / c.q
        if force_n is not None:
            f = _finite("drive force", force_n)
            s[self.plugin_state_index("drive_force")] = f
        if frequency_hz is not None:
            f = _finite("drive frequency", frequency_hz)
            if f <= 0:
                raise ValueError(f"frequency_hz={f!r} must be > 0")
            s[self.plugin_state_index("drive_omega")] = 2 * math.pi * f

    def deflection_burst(self) -> tuple[np.ndarray, np.ndarray]:
        """The last burst_samples raw deflection samples (m) at the demodulators' sample
        rate (20 per drive cycle by default), oldest first, with their times (s).

        With higher modes the rate is at least 2.5 samples per cycle of the highest one
        (the default integrator, contact) or 20 (rk4-fixed), so no mode folds over;
        harmonics of the deflection above half the rate do."""
        n, adr = self.layout.burst_n, self.layout.probe_burst
        if n == 0:
            raise ValueError("the probe keeps no deflection burst (burst_samples = 0)")
        # the averaged steps leave their burst to be written when read
        self._lib.afmsim_probe_burst_flush(self.model._address, self.data._address)
        s = self.data.plugin_state
        count = int(s[self.plugin_state_index("burst_count")])
        dt = float(s[self.plugin_state_index("burst_dt")])
        ring = s[adr:adr + n]
        k = min(count, n)
        idx = (np.arange(count - k, count)) % n
        t = float(self.data.time) - dt * np.arange(k - 1, -1, -1)
        return t, ring[idx].copy()

    def plugin_state_index(self, name: str) -> int:
        """Index in data.plugin_state of the probe's named state: "modal" (its 2 nmodes
        modal coordinates start there), a scalar slot (afm_plugin.h, AFM_PROBE_SLOTS'
        names), "lockin" and "rms" (the demodulators' stages start there), "burst" (its
        deflection ring); or "servo" (the stage servo's state). KeyError for another."""
        lay = self.layout
        starts = {"modal": lay.probe_state, "lockin": lay.probe_lockin, "rms": lay.probe_rms,
                  "burst": lay.probe_burst, "servo": lay.servo_state}
        return starts[name] if name in starts else lay.probe_scalars + _native.state_slot(name)

    def state_index(self, name: str) -> int:
        """Index in get_state()'s vector of plugin_state_index(name): the plugins' states
        come last in mjSTATE_INTEGRATION."""
        plugins = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_PLUGIN)
        return self._nstate - plugins + self.plugin_state_index(name)

    def get_state(self) -> np.ndarray:
        """Full integration state (mjSTATE_INTEGRATION, including the plugin's), every
        value finite: the servo period's running extrema start at -DBL_MAX (peak force)
        and DBL_MAX (smallest gap), not at infinities."""
        out = np.empty(self._nstate)
        mujoco.mj_getState(self.model, self.data, out, mujoco.mjtState.mjSTATE_INTEGRATION)
        return out

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from get_state; the continuation is bit-identical. A state the
        plugins cannot run from (a counter or index out of range, a value not finite, a
        demodulator value beyond any cantilever's deflection, 1 m) is refused with a
        ValueError, and the plant keeps its state."""
        state = np.asarray(state, dtype=float)
        if state.shape != (self._nstate,):
            raise ValueError(f"state must have shape ({self._nstate},), got {state.shape}")
        before = self.get_state()
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        why = _native.check_state(self.model, self.data)
        if why is not None:
            mujoco.mj_setState(self.model, self.data, before,
                               mujoco.mjtState.mjSTATE_INTEGRATION)
            raise ValueError(f"refused state: {why}")
        mujoco.mj_forward(self.model, self.data)

    @property
    def fidelity(self) -> str:
        """The probe's fidelity: "full" or "averaged"."""
        return self.config.get("fidelity") or first_choice("fidelity")

    @property
    def averaged_stage(self) -> str:
        """How the averaged probe's ticks step the stage and scanner: "on" (by the exact
        map of MuJoCo's step of the joints and the servo's own steps, checked against
        mj_step when the plant was built: no MuJoCo step a tick), or why MuJoCo steps them
        (at fidelity full: "the probe is at fidelity full")."""
        return _native.MAP_WHY[self.layout.map.why]

    @property
    def full_resolution_steps(self) -> int:
        """MuJoCo steps since the reset that the averaged probe handed to the full
        integrator (0 at fidelity full, where every step is at full resolution)."""
        s = self.data.plugin_state
        return int(s[self.plugin_state_index("full_steps")])

    # ------------------------------------------------------------------ parameters
    @property
    def probe_constants(self) -> ProbeConstants:
        """Free amplitude (m), k (N/m), Q and tip radius (m) of the probe as simulated
        (as the plugin parsed them)."""
        lay = self.layout
        return ProbeConstants(lay.free_amplitude, lay.k, lay.q, lay.tip_radius)

    @property
    def tip_description(self) -> str:
        """One line on the tip as simulated (parameters.describe_tip)."""
        lay = self.layout
        return describe_tip(lay.tip_radius, lay.cone_half_angle
                            if lay.tip_shape == _native.TIP_CONE else None)

    def parameters(self) -> list[Parameter]:
        """The plant's physical parameters with units (from the compiled model)."""
        m = self.model
        out = [Parameter(f"probe.{k}", v, PROBE_KEYS[k][0], PROBE_KEYS[k][1])
               for k, v in self.config.items() if k in PROBE_KEYS]
        for name in ("scanner_x", "scanner_y", "stage_z"):
            j = m.joint(name)
            out.append(Parameter(f"{name}.stiffness", float(j.stiffness[0]), "N/m",
                                 f"{name} flexure stiffness"))
            out.append(Parameter(f"{name}.damping", float(j.damping[0]), "N s/m",
                                 f"{name} flexure damping"))
            lo, hi = self.travel_m[name]
            out.append(Parameter(f"{name}.travel", (lo, hi), "m", f"{name} command range"))
        stage = m.body("stage")
        out.append(Parameter("stage.mass", float(stage.mass[0]), "kg", "z-stage moving mass"))
        out.append(Parameter("timestep", self.timestep_s, "s", "MuJoCo timestep"))
        return out


def batch_values(name: str, v: Any, n: int, unit: str) -> np.ndarray:
    """v as n floats: a number for every simulation, or one per simulation (shape (n,));
    anything else (strings, flags, other shapes) is refused naming `name`."""
    a = np.asarray(v)
    if a.dtype.kind not in "iuf":
        raise TypeError(f"{name} {v!r} must be numbers in {unit}, got {a.dtype} values")
    if a.shape not in ((), (n,)):
        raise ValueError(f"{name} have shape {a.shape}; give one number or one per "
                         f"simulation, shape ({n},)")
    return np.broadcast_to(a.astype(float), (n,))


class PlantBatch:
    """Many copies of one plant stepped together through mujoco.batch (for sweeps).

    Each simulation starts from the plant's current state; commands are arrays
    of shape (nsim,). Results are bit-identical to stepping each plant alone.
    """

    def __init__(self, plant: Plant, nsim: int, nthread: int = 0) -> None:
        from mujoco import batch as mjbatch

        for name, v, least in (("nsim", nsim, 1), ("nthread", nthread, 0)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise TypeError(f"{name}={v!r} must be a whole number, not a "
                                f"{type(v).__name__}")
            if v < least:
                raise ValueError(f"{name}={v!r} must be >= {least}")
        cfg = plant.servo_config()
        if any(float(cfg.get(k, "0")) != 0 for k in ("sensor_noise_density", "sensor_adc_bits")):
            raise ValueError("a batch reads the stage_z sensor without the plant core, so "
                             "without its noise and ADC (stage sensor_noise_density, "
                             "sensor_adc_bits): step the plants one by one")
        self.plant = plant
        self.batch = mjbatch.Batch(plant.model, nsim=nsim, nthread=nthread)
        state = plant.get_state()
        self.batch.state[:] = state
        self._ctrl = self.batch.bind("ctrl")
        self._sensor = self.batch.bind("sensordata")

    def step(self, z_m: np.ndarray, x_m: np.ndarray | None = None,
             y_m: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """One servo period for every simulation; returns arrays keyed like Measurement."""
        p = self.plant
        n = self.batch.nsim
        for name, cmd in (("stage_z", z_m), ("scanner_x", x_m), ("scanner_y", y_m)):
            if cmd is None:
                continue
            c = batch_values(f"{name} commands", cmd, n, "m")
            if not np.isfinite(c).all():
                raise ValueError(f"{name} commands contain NaN or infinite values")
            lo, hi = p.travel_m[name]
            bad = (c < lo) | (c > hi)
            if bad.any():
                raise ValueError(
                    f"{name} command {c[bad][0]!r} m is beyond its travel [{lo!r}, {hi!r}] m"
                )
            self._ctrl[:, p.actuators[name]] = c
        self.batch.step(nstep=p.steps_per_tick, stage=mujoco.mjtStage.mjSTAGE_ACC.value)
        return {name: self._sensor[:, i].copy()
                for name, i in zip(measurement_fields(), p.measurement_index, strict=True)}

    def set_drive_frequency(self, frequency_hz: np.ndarray) -> None:
        """Per-simulation drive frequency, Hz."""
        f = batch_values("drive frequencies", frequency_hz, self.batch.nsim, "Hz")
        if not (np.isfinite(f).all() and (f > 0).all()):
            raise ValueError("drive frequencies must be finite and > 0 Hz")
        ps = self.batch.bind("plugin_state")
        ps[:, self.plant.plugin_state_index("drive_omega")] = 2 * math.pi * f
