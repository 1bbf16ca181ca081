"""A benchmark run: the engage, then the scenario's lines, each tick's signals kept in a
Run (saved as one .npz), through one of three paths with the same numbers for the same
controller:

- run_python: a bench controller object (update(e) -> u) on the Python Plant;
- run_gym: a Gymnasium policy on afmsim.env's ZScanEnv (whose reset engages with the
  design's PI; the policy drives the lines);
- run_fmu: a controller FMU against the plant FMU (FMI 3.0, through FMPy), the
  scenario's sample the plant FMU's own grating.

Each runs the scenario's fidelity (the Gymnasium and FMU paths on the ideal instrument).
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from afmsim.bench.controllers import Setup
from afmsim.bench.scenarios import Scenario
from afmsim.raster import engage_probe, line_path, line_y

#: the tick signals of a run (SI units); error_m is what the controller was given,
#: true_height_m the tip-dilated surface under the tip in the frame of -stage_z_m
SIGNALS = ("x_m", "y_m", "z_command_m", "stage_z_m", "amplitude_m", "phase_rad", "error_m",
           "mean_force_n", "peak_force_n", "peak_indentation_m", "min_gap_m",
           "true_height_m")
#: Measurement's name of each plant signal
_MEASURED = {"stage_z_m": "stage_z_m", "amplitude_m": "lockin_amplitude_m",
             "phase_rad": "lockin_phase_rad", "mean_force_n": "mean_force_n",
             "peak_force_n": "peak_force_n", "peak_indentation_m": "peak_indentation_m",
             "min_gap_m": "min_gap_m"}


@dataclass
class Run:
    """The lines' tick signals (SIGNALS), the controller's compute time per tick (s)
    and what the metrics need to know of the run (meta: the path, the plant's fidelity,
    the operating point, the probe's constants, the raster, the engage)."""

    signals: dict[str, np.ndarray]
    controller_s: np.ndarray
    meta: dict = field(default_factory=dict)

    def save(self, path: str | Path) -> Path:
        """The run as one .npz file (its folder made if missing)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, controller_s=self.controller_s, meta=json.dumps(self.meta),
                 **self.signals)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Run:
        with np.load(path) as z:
            return cls({k: z[k] for k in SIGNALS}, z["controller_s"],
                       json.loads(str(z["meta"])))


class _Recorder:
    def __init__(self, ticks: int) -> None:
        self.sig = {k: np.empty(ticks) for k in SIGNALS}
        self.cost = np.empty(ticks)
        self.k = 0

    def add(self, x: float, y: float, z: float, e: float, m, cost_s: float) -> None:
        k, s = self.k, self.sig
        s["x_m"][k], s["y_m"][k], s["z_command_m"][k], s["error_m"][k] = x, y, z, e
        for name, attr in _MEASURED.items():
            s[name][k] = getattr(m, attr)
        s["true_height_m"][k] = m.surface_height_m - m.true_stage_z_m
        self.cost[k] = cost_s
        self.k += 1


def _meta(sc: Scenario, s: Setup, engage: dict, path: str, fidelity: str) -> dict:
    c = s.plant.probe_constants
    return {"path": path, "fidelity": fidelity, "ticks_per_line": s.n, "lines": sc.lines,
            "servo_period_s": s.plant.servo_period_s, "setpoint_m": s.a_set_m,
            "z0_m": s.z0_m, "free_amplitude_m": c.free_amplitude_m, "k_n_m": c.k_n_m,
            "q": c.q, "tip_radius_m": c.tip_radius_m, "speed_m_s": sc.speed_m_s,
            "cse_height_m": sc.cse_height_m, "cse_width_m": sc.cse_width_m,
            "indentation_limit_ratio": s.cfg.indentation_limit_ratio,
            "engage_time_s": float(engage["time_s"]),
            "engage_peak_force_n": float(engage["peak_force_n"])}


def run_python(sc: Scenario, s: Setup, ctrl, progress: Callable[[int], None] | None = None
               ) -> Run:
    """The controller object engages from the scenario's gap (afmsim.raster's engage),
    then scans the lines on s.plant; each line reported to progress (its ticks)."""
    plant, cfg, n = s.plant, s.cfg, s.n
    x_path = line_path(cfg, n)
    m, engage = engage_probe(plant, ctrl, cfg, s.a_set_m, s.z0_m, -x_path[0], -line_y(cfg, 0))
    start = getattr(ctrl, "start_lines", None)
    if start is not None:
        start()
    rec = _Recorder(n * cfg.lines)
    clock = time.perf_counter
    for line in range(cfg.lines):
        yv = line_y(cfg, line)
        for i in range(n):
            e = s.a_set_m - m.lockin_amplitude_m
            t0 = clock()
            u = ctrl.update(e)
            t1 = clock()
            z = s.z0_m - u
            m = plant.step(z, -x_path[i], -yv)
            rec.add(x_path[i], yv, z, e, m, t1 - t0)
        if progress:
            progress(n)
    return Run(rec.sig, rec.cost, _meta(sc, s, engage, "python", plant.fidelity))


def _plain(sc: Scenario, path: str) -> None:
    if sc.instrument != "ideal":
        raise ValueError(f"the {path} path runs the ideal instrument only "
                         f"(scenario {sc.name}: {sc.instrument})")


def run_gym(sc: Scenario, s: Setup, make_policy: Callable, start_lines: Callable | None = None
            ) -> Run:
    """make_policy(env) -> policy(observation) -> action, on afmsim.env.ZScanEnv with the
    scenario's sample, raster and the setup's design: the env's reset engages with the
    design's PI (env.controller), then start_lines(env) if given, then the policy
    drives every tick of the lines."""
    _plain(sc, "Gymnasium")
    try:
        from afmsim.env import ZScanEnv
    except ImportError as e:
        raise ValueError(f"the Gymnasium path needs gymnasium (pip install 'afmsim[rl]'): "
                         f"{e}") from None
    from afmsim.plant import Plant

    hm = sc.sample.build()
    env = ZScanEnv(config=s.cfg, samples=(hm if hm is not None else "grating",),
                   probe={"seed": str(sc.seed)}, design=s.design,
                   fidelity=None if sc.fidelity == "full" else sc.fidelity)
    obs, info = env.reset(seed=sc.seed)
    if start_lines is not None:
        start_lines(env)
    policy = make_policy(env)
    rec = _Recorder(s.n * sc.lines)
    clock = time.perf_counter
    plant: Plant = env.plant
    done = False
    while not done:
        t0 = clock()
        action = policy(obs)
        t1 = clock()
        e, x, y = obs[0], None, None
        obs, _, done, _, info = env.step(action)
        x, y = obs[3], obs[4]
        rec.add(x, y, float(np.asarray(action).reshape(-1)[0]), e, plant.measure(), t1 - t0)
    return Run(rec.sig, rec.cost, _meta(sc, s, env.engage, "gymnasium", plant.fidelity))


def pirc_policy(env) -> Callable:
    """The PI (+ RC) of the env's design as a Gymnasium policy: env.controller, the
    controller that engaged, on the observed error (z = z0 - u)."""
    ctrl, z0 = env.controller, env.z0_m
    return lambda obs: np.array([z0 - ctrl.update(obs[0])])


class _Fmu:
    """An FMI 3.0 co-simulation FMU through FMPy's low-level class."""

    def __init__(self, path: Path, name: str) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Slave

        md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        # removed by close(), or with the object if instantiating fails
        self.unzipped = tempfile.TemporaryDirectory(prefix="afmsim-bench-fmu-")
        self.fmu = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(path),
                                                                self.unzipped.name),
                             modelIdentifier=md.coSimulation.modelIdentifier,
                             instanceName=name)
        self.fmu.instantiate()

    def init(self, values: dict) -> None:
        self.fmu.enterInitializationMode(startTime=0.0)
        for k, v in values.items():
            self.set(k, v)
        self.fmu.exitInitializationMode()

    def set(self, name: str, v) -> None:
        vr = [self.vr[name]]
        if isinstance(v, bool):
            self.fmu.setBoolean(vr, [v])
        elif isinstance(v, int):
            self.fmu.setInt32(vr, [v])
        elif isinstance(v, str):
            self.fmu.setString(vr, [v])
        else:
            self.fmu.setFloat64(vr, [float(v)])

    def get(self, name: str) -> float:
        return self.fmu.getFloat64([self.vr[name]])[0]

    def close(self) -> None:
        """Terminate and free the instance, and remove its extracted copy."""
        try:
            self.fmu.terminate()
            self.fmu.freeInstance()
        finally:
            self.unzipped.cleanup()


class _FmuMeasurement:
    """The plant FMU's outputs under Measurement's names."""

    def __init__(self, p: _Fmu) -> None:
        for attr in _MEASURED.values():  # the FMU's outputs are Measurement's fields
            setattr(self, attr, p.get(attr))
        self.surface_height_m = p.get("surface_height_m")
        self.true_stage_z_m = p.get("true_stage_z_m")


def fmu_parameters(s: Setup) -> dict:
    """The afmsim controller FMU's parameters for the setup's PI + RC design (the add-on
    off until rc_enabled is set)."""
    d = s.design

    def sos(f) -> str:
        return "; ".join(" ".join(repr(float(x)) for x in row) for row in f.sos())

    lo, hi = s.plant.travel_m["stage_z"]
    return {"setpoint_m": s.a_set_m, "z_offset_m": s.z0_m, "z_min_m": lo, "z_max_m": hi,
            "kp": float(d.kp), "ki_per_s": float(d.ki),
            "servo_period_s": s.plant.servo_period_s, "rc_period": s.n,
            "rc_nq": d.nq, "rc_nb": d.nb, "q_sos": sos(d.q), "b_sos": sos(d.b)}


def build_fmus(folder: str | Path | None = None) -> tuple[Path, Path]:
    """The plant and controller FMUs (FMI 3.0), built into folder (without one, a new
    temporary folder the caller removes)."""
    from afmsim import fmu

    out = Path(folder or tempfile.mkdtemp(prefix="afmsim-bench-fmu-"))
    return fmu.build_fmu("plant", "3.0", out), fmu.build_fmu("controller", "3.0", out)


def run_fmu(sc: Scenario, s: Setup, controller_fmu: Path, parameters: dict,
            plant_fmu: Path, start_inputs: dict | None = None) -> Run:
    """A controller FMU (input amplitude_m, output z_command_m, parameters as given)
    against the plant FMU, FMPy as the master: at each tick the controller reads the
    amplitude after the plant's last step and its command drives the plant's next. The
    engage ends as afmsim.raster.engage_probe's (within 2 % of the setpoint for 10 ms);
    start_inputs are then set on the controller (rc_enabled: True for the PI + RC)."""
    _plain(sc, "FMU")
    if sc.sample.kind != "model":
        raise ValueError(f"the FMU path scans the plant FMU's own grating; scenario "
                         f"{sc.name} has a {sc.sample.kind} sample")
    cfg, n, T = s.cfg, s.n, s.plant.servo_period_s
    x_path = line_path(cfg, n)
    plant, ctrl = _Fmu(plant_fmu, "plant"), _Fmu(controller_fmu, "controller")
    try:
        ctrl.init(parameters)
        x, y = -x_path[0], -line_y(cfg, 0)
        plant.init({"seed": sc.seed, "fidelity": sc.fidelity, "z_command_m": s.z0_m,
                    "x_command_m": x, "y_command_m": y})
        k = 0

        def tick(xc: float, yc: float):
            nonlocal k
            ctrl.set("amplitude_m", plant.get("lockin_amplitude_m"))
            t0 = time.perf_counter()
            ctrl.fmu.doStep(k * T, T)
            z = ctrl.get("z_command_m")
            cost = time.perf_counter() - t0
            plant.set("z_command_m", z)
            plant.set("x_command_m", xc)
            plant.set("y_command_m", yc)
            plant.fmu.doStep(k * T, T)
            k += 1
            return z, cost, _FmuMeasurement(plant)

        settle, peak, engage = 0, 0.0, None
        for i in range(int(cfg.engage_timeout_s / T)):
            e = s.a_set_m - plant.get("lockin_amplitude_m")
            z, _, m = tick(x, y)
            peak = max(peak, m.peak_force_n)
            settle = settle + 1 if abs(e) < 0.02 * s.a_set_m else 0
            if settle >= int(0.01 / T):
                engage = {"time_s": (i + 1) * T, "peak_force_n": peak, "z_m": z}
                break
        if engage is None:
            raise RuntimeError(f"engage did not settle within {cfg.engage_timeout_s:g} s")
        for name, v in (start_inputs or {}).items():
            ctrl.set(name, v)
        rec = _Recorder(n * cfg.lines)
        for line in range(cfg.lines):
            yv = line_y(cfg, line)
            for i in range(n):
                e = s.a_set_m - plant.get("lockin_amplitude_m")
                z, cost, m = tick(-x_path[i], -yv)
                rec.add(x_path[i], yv, z, e, m, cost)
    finally:
        ctrl.close()
        plant.close()
    return Run(rec.sig, rec.cost, _meta(sc, s, engage, "fmu", sc.fidelity))
