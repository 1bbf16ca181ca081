"""Fit the physical z-stage to an identified discrete transfer function.

The stage of models/afm.xml is physical: a flexure (mass, stiffness, damping)
driven through the drive electronics of a closed-loop piezo stage, the MuJoCo
actuator plugin ``afmsim.stage_servo`` (a command latency, a PI on the position
sensor, and an amplifier lag). This module finds the parameters for which that
stage, stepped by MuJoCo exactly as in the plant and driven through a zero-order
hold at the servo period, reproduces a target G(z) (by default the paper's): the
fit runs MuJoCo itself on a model of the stage alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import mujoco
import numpy as np
from scipy import optimize, signal

from afmsim import _native


@dataclass(frozen=True)
class StageParams:
    """Physical parameters of the z-stage (SI)."""

    mass_kg: float
    stiffness_n_m: float
    damping_n_s_m: float
    kp_n_m: float
    ki_n_m_s: float
    tau_s: float
    delay_s: float

    @property
    def resonance_hz(self) -> float:
        return float(np.sqrt(self.stiffness_n_m / self.mass_kg) / (2 * np.pi))


def from_plant(plant) -> StageParams:
    """The z-stage parameters of a Plant (from its compiled model and spec)."""
    m = plant.model
    j = m.joint("stage_z")
    cfg = plant.servo_config()
    if not cfg:
        raise ValueError("the plant's z actuator is not an afmsim.stage_servo")
    return StageParams(
        mass_kg=float(m.body("stage").mass[0]),
        stiffness_n_m=float(j.stiffness[0]),
        damping_n_s_m=float(j.damping[0]),
        kp_n_m=float(cfg["kp"]),
        ki_n_m_s=float(cfg["ki"]),
        tau_s=float(cfg["tau"]),
        delay_s=float(cfg["delay"]),
    )


_STAGE_ONLY = """
<mujoco model="z-stage">
  <option timestep="{timestep!r}" integrator="Euler" gravity="0 0 0"/>
  <extension>
    <plugin plugin="afmsim.stage_servo">
      <instance name="zservo">
        <config key="kp" value="{kp!r}"/>
        <config key="ki" value="{ki!r}"/>
        <config key="tau" value="{tau!r}"/>
        <config key="delay" value="{delay!r}"/>{extra}
      </instance>
    </plugin>
  </extension>
  <worldbody>
    <body name="stage">
      <inertial pos="0 0 0" mass="{mass!r}" diaginertia="1e-5 1e-5 1e-5"/>
      <joint name="stage_z" type="slide" axis="0 0 1" stiffness="{k!r}" damping="{c!r}"/>
    </body>
  </worldbody>
  <actuator>
    <plugin name="stage_z" plugin="afmsim.stage_servo" instance="zservo" joint="stage_z"{range}/>
  </actuator>
</mujoco>
"""


def stage_only(p: StageParams, timestep_s: float, servo: Mapping[str, str] | None = None,
               travel_m: tuple[float, float] | None = None) -> mujoco.MjModel:
    """A model of the z-stage alone, with the same MuJoCo elements as the plant; servo:
    attributes of its electronics (config strings, e.g. the plant's servo_config()) beside
    or instead of p's kp, ki, tau and delay; travel_m: the actuator's ctrlrange (m; default
    none)."""
    _native.load_plugin()
    v = {k: float(x) for k, x in asdict(p).items()}
    own = {"kp": "kp_n_m", "ki": "ki_n_m_s", "tau": "tau_s", "delay": "delay_s"}
    v |= {own[k]: float(x) for k, x in (servo or {}).items() if k in own}
    extra = "".join(f'\n        <config key="{k}" value="{x}"/>'
                    for k, x in (servo or {}).items() if k not in own)
    rng = f' ctrlrange="{travel_m[0]!r} {travel_m[1]!r}"' if travel_m else ""
    xml = _STAGE_ONLY.format(timestep=float(timestep_s), kp=v["kp_n_m"], ki=v["ki_n_m_s"],
                             tau=v["tau_s"], delay=v["delay_s"], mass=v["mass_kg"],
                             k=v["stiffness_n_m"], c=v["damping_n_s_m"], extra=extra,
                             range=rng)
    return mujoco.MjModel.from_xml_string(xml)


def impulse_response(p: StageParams, servo_period_s: float, timestep_s: float,
                     n: int = 300) -> np.ndarray:
    """Sampled response to a unit command pulse held for one servo period:
    g[k] is the position at the start of period k."""
    m = stage_only(p, timestep_s)
    d = mujoco.MjData(m)
    _native.disable_profiling_timer()
    steps = int(round(servo_period_s / timestep_s))
    g = np.empty(n)
    for k in range(n):
        g[k] = d.qpos[0]
        d.ctrl[0] = 1.0 if k == 0 else 0.0
        mujoco.mj_step(m, d, nstep=steps)
    return g


def frequency_response(p: StageParams, servo_period_s: float, timestep_s: float,
                       f_hz: np.ndarray, n: int = 400) -> np.ndarray:
    """The stage's sampled frequency response at f_hz (Hz): the DFT of its first n
    impulse-response samples, sum_k g[k] z^-k on z = exp(j 2 pi f T)."""
    g = impulse_response(p, servo_period_s, timestep_s, n)
    z = np.exp(-2j * np.pi * np.outer(np.asarray(f_hz, dtype=float) * servo_period_s,
                                      np.arange(g.size)))
    return z @ g


@dataclass(frozen=True)
class FitReport:
    """Agreement of the stage with the target from 1 Hz to 1 kHz."""

    max_magnitude_error_db: float
    max_phase_error_deg: float
    step_rms_error: float  # relative to the step height

    def within(self, mag_db: float = 1.0, phase_deg: float = 10.0, step: float = 0.03) -> bool:
        return (self.max_magnitude_error_db <= mag_db and self.max_phase_error_deg <= phase_deg
                and self.step_rms_error <= step)


_F = np.logspace(0, 3, 60)


def _errors(g: np.ndarray, num, den, dt: float, nstep: int = 150):
    w = 2 * np.pi * _F * dt
    target = np.polyval(num, np.exp(1j * w)) / np.polyval(den, np.exp(1j * w))
    model = np.exp(-1j * np.outer(w, np.arange(g.size))) @ g
    mag = 20 * np.log10(np.abs(model) / np.abs(target))
    ph = np.degrees(np.angle(model / target))
    step_t = signal.dstep((np.asarray(num, float), np.asarray(den, float), dt), n=nstep)[1][0]
    step = np.cumsum(g)[:nstep] - step_t.ravel()
    return mag, ph, step


def compare(p: StageParams, num, den, servo_period_s: float, timestep_s: float) -> FitReport:
    mag, ph, step = _errors(impulse_response(p, servo_period_s, timestep_s), num, den,
                            servo_period_s)
    return FitReport(float(np.max(np.abs(mag))), float(np.max(np.abs(ph))),
                     float(np.sqrt(np.mean(step**2))))


def fit(num, den, *, servo_period_s: float, timestep_s: float, mass_kg: float = 0.05,
        delays_s: np.ndarray | None = None,
        progress=None) -> tuple[StageParams, FitReport]:
    """Least-squares fit of flexure and servo parameters (mass fixed) to G(z) = num/den:
    magnitude (dB) and phase (per 10 deg) from 1 Hz to 1 kHz and the step response
    (per 1/30 of the step), for each whole-timestep latency in delays_s."""
    if delays_s is None:
        delays_s = np.arange(20, 41, 2) * timestep_s
    best = None
    for delay in delays_s:
        def resid(x, delay=delay):
            fn, zeta, kpr, fi, tau = x
            k = mass_kg * (2 * np.pi * fn) ** 2
            p = StageParams(mass_kg, k, 2 * zeta * np.sqrt(k * mass_kg), kpr * k,
                            kpr * k * 2 * np.pi * fi, tau, float(delay))
            mag, ph, step = _errors(impulse_response(p, servo_period_s, timestep_s), num, den,
                                    servo_period_s)
            return np.concatenate([mag, ph / 10, step * 30])

        r = optimize.least_squares(resid, [850, 0.2, 0.16, 500, 1e-4],
                                   bounds=([300, 0.01, 0.01, 1, 1e-6], [5000, 2, 100, 5000, 5e-3]),
                                   x_scale=[100, 0.05, 0.05, 100, 3e-5], max_nfev=200)
        if best is None or r.cost < best[0]:
            best = (r.cost, r.x, float(delay))
        if progress:
            progress(delay, r.cost)
    fn, zeta, kpr, fi, tau = best[1]
    k = mass_kg * (2 * np.pi * fn) ** 2
    p = StageParams(mass_kg, k, 2 * zeta * np.sqrt(k * mass_kg), kpr * k,
                    kpr * k * 2 * np.pi * fi, tau, best[2])
    return p, compare(p, num, den, servo_period_s, timestep_s)


def as_dict(p: StageParams) -> dict[str, float]:
    return asdict(p)
