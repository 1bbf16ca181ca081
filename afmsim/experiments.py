"""Scenarios of the reference paper, run on the plant. Each returns plain results and
never prints.

Stage tracking (Section VI-A): a square-wave z reference with the probe far from
the sample, PI against PI + repetitive controller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from afmsim import control, loop, sysid
from afmsim.plant import Plant

Z0_M = 5e-6  # operating point of the stage experiments: mid-travel, probe 5 um away


def square_wave(f_hz: float, amplitudes_m: list[float] | np.ndarray, dt: float) -> np.ndarray:
    """Square wave of frequency f_hz, one period per amplitude (peak-to-peak), about 0:
    +a/2 in the first half period, -a/2 in the second."""
    n = int(round(1 / (f_hz * dt)))
    if n < 2:
        raise ValueError(f"f_hz={f_hz!r} is too high for the sample time {dt!r} s")
    half = np.where(np.arange(n) < n // 2, 0.5, -0.5)
    return np.concatenate([a * half for a in amplitudes_m])


@dataclass
class StageDesign:
    """The stage model and the controllers designed for it: the PI, q with its advance
    nq (designed as one), b and its advance nb (read off the phase of b times the
    closed loop the RC sees)."""

    g: control.DiscreteFilter
    kp: float
    ki: float
    q: control.DiscreteFilter
    b: control.DiscreteFilter
    nq: int = 7
    nb: int = 4
    pi_tuning: control.PITuning | None = None
    q_design: control.QDesign | None = None
    nb_reading: NbReading | None = None
    notes: list[str] = field(default_factory=list)

    def controller(self, period: int, rc: bool, u_min: float, u_max: float) -> control.PIRC:
        """PI (+ RC of the given period) with output limits u_min, u_max."""
        return control.PIRC(self.kp, self.ki, self.g.dt, u_min=u_min, u_max=u_max, q=self.q,
                            b=self.b, period=period, nq=self.nq, nb=self.nb, rc_enabled=rc)

    def with_advances(self, nq: int, nb: int) -> StageDesign:
        return replace(self, nq=int(nq), nb=int(nb))

    def describe(self) -> list[str]:
        """One line each: the PI, q and nq, b and nb, and any notes."""
        out = []
        if self.pi_tuning is not None:
            out.append(self.pi_tuning.describe())
        if self.q_design is not None:
            out.append(self.q_design.describe()
                       + ("" if self.q_design.nq == self.nq else f" (run with nq = {self.nq})"))
        lead = -control.group_delay_samples(self.b, 1.0)
        line = f"b: order {self.b.den.size - 1}, lead {lead:.2f} samples at 1 Hz"
        if self.nb_reading is not None:
            line += "; " + self.nb_reading.describe()
        out.append(line + ("" if self.nb_reading and self.nb_reading.nb == self.nb
                           else f"; nb = {self.nb}"))
        return out + self.notes

    def as_dict(self) -> dict:
        """The design's parameters (for saved results and recordings)."""
        d = {"kp": self.kp, "ki": self.ki, "nq": self.nq, "nb": self.nb,
             "q_num": self.q.num.tolist(), "q_den": self.q.den.tolist(),
             "b_num": self.b.num.tolist(), "b_den": self.b.den.tolist()}
        if self.pi_tuning is not None:
            d["pi"] = asdict(self.pi_tuning)
        if self.q_design is not None:
            d["q"] = {k: v for k, v in asdict(self.q_design).items() if k != "q"}
        if self.nb_reading is not None:
            d["nb_reading"] = {"loop": self.nb_reading.loop, "nb": self.nb_reading.nb,
                               "delay_samples": self.nb_reading.delay_samples,
                               "band_hz": self.nb_reading.band_hz}
        return d


@dataclass(frozen=True)
class NbReading:
    """nb read off the phase of b T, T the closed loop the RC sees: its phase lag over
    the RC's band (up to q's cut-off) as a delay in samples, rounded."""

    loop: str
    f_hz: np.ndarray
    phase_deg: np.ndarray           # of b T
    delay_samples: float            # least-squares fit of -phase / (360 f T) over band
    band_hz: float
    nb: int

    def describe(self) -> str:
        return (f"b T ({self.loop}) lags {self.delay_samples:.2f} samples up to "
                f"{self.band_hz:.3g} Hz -> nb = {self.nb}")


def read_nb(b: control.DiscreteFilter, f_hz: np.ndarray, t_response: np.ndarray,
            band_hz: float, loop: str) -> NbReading:
    """nb from the phase of b(f) T(f), T given as a frequency response on f_hz."""
    f_hz = np.asarray(f_hz, dtype=float)
    bt = b.frequency_response(f_hz) * np.asarray(t_response)
    phase = np.unwrap(np.angle(bt))
    sel = (f_hz > 0) & (f_hz <= band_hz)
    if np.count_nonzero(sel) < 2:
        raise ValueError(f"too few frequencies below {band_hz:g} Hz to read nb")
    w = 2 * np.pi * f_hz[sel] * b.dt
    delay = float(-np.sum(w * phase[sel]) / np.sum(w * w))
    nb = max(0, int(round(delay)))
    return NbReading(loop, f_hz, np.degrees(phase), delay, float(band_hz), nb)


def identify_stage_data(plant: Plant, seed: int = 0
                        ) -> tuple[np.ndarray, np.ndarray, sysid.IdentifiedModel]:
    """The paper's identification (Section IV): a PRBS u on the stage, the probe far from
    the sample, its response y (m) and their ARX 3/7 fit."""
    u = sysid.prbs(3000, 50e-9, seed=seed, hold=4)
    y = sysid.run_stage(plant, u, Z0_M)
    return u, y, sysid.arx(u, y, plant.servo_period_s, na=7, nb=3)


def identify_stage(plant: Plant, seed: int = 0) -> control.DiscreteFilter:
    """ARX 3/7 of the stage on a PRBS, as the paper, the probe far from the sample."""
    m = identify_stage_data(plant, seed)[2]
    return control.DiscreteFilter(m.num, m.den, plant.servo_period_s, name="G (identified)")


def design_for_stage(plant: Plant, pi_rule: str = "performance", q_kind: str = "fir",
                     q_order: int = 4, q_cutoff_hz: float | None = None,
                     nq: int | None = None, nb: int | None = None, seed: int = 0,
                     g: control.DiscreteFilter | None = None) -> StageDesign:
    """Identify the plant's stage (ARX 3/7 on a PRBS, as the paper; or take g) and
    design the PI (pi_rule: "performance", the largest crossover with gain margin >= 2
    and phase margin >= 45 deg; "conservative", tune_pi at 15 Hz), q with its advance nq
    (control.design_q: the cut-off, 80 Hz by default, sets nq; or nq sets the cut-off;
    both given, both are kept) and b with its
    advance nb (given, or read off the phase of b times the stage's closed loop)."""
    if g is None:
        g = identify_stage(plant, seed)
    dt = g.dt
    if pi_rule == "performance":
        pt = control.tune_pi_performance(g)
    elif pi_rule == "conservative":
        pt = control.tune_pi_conservative(g)
    else:
        raise ValueError(f"PI rule {pi_rule!r} must be one of {', '.join(control.PI_RULES)}")
    pi = control.pi_filter(pt.kp, pt.ki, dt)
    qd = control.design_q(q_kind, q_order, q_cutoff_hz, nq, dt)
    b = control.design_b(g, pi)
    f = np.linspace(0.5, 0.5 / dt * 0.99, 4000)
    t = control.closed_loop(g, pi).frequency_response(f)
    reading = read_nb(b, f, t, qd.cutoff_hz, "stage: PI G / (1 + PI G)")
    return StageDesign(g, pt.kp, pt.ki, qd.q, b, qd.nq, reading.nb if nb is None else nb,
                       pt, qd, reading)


@dataclass
class TrackingResult:
    """One tracking run: time (s), reference, stage position and command (m)."""

    name: str
    period: int
    time_s: np.ndarray
    reference_m: np.ndarray
    position_m: np.ndarray
    command_m: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def error_m(self) -> np.ndarray:
        return self.reference_m - self.position_m

    def _per_period(self) -> np.ndarray:
        n = self.error_m.size // self.period
        return self.error_m[:n * self.period].reshape(n, self.period)

    @property
    def rms_per_period_m(self) -> np.ndarray:
        return np.sqrt(np.mean(self._per_period() ** 2, axis=1))

    @property
    def mean_abs_per_period_m(self) -> np.ndarray:
        return np.mean(np.abs(self._per_period()), axis=1)


def track(plant: Plant, ctrl: control.PIRC, reference_m: np.ndarray, period: int,
          name: str, z0_m: float = Z0_M,
          progress: Callable[[int], None] | None = None,
          compiled: bool = True) -> TrackingResult:
    """Run the stage in closed loop on a reference about z0_m, one command per servo tick:
    e = r - y from the stage sensor, z command = z0_m + controller output. compiled runs
    500 ticks per call in C (afmsim.loop); False steps the plant from Python, with the
    same numbers bit for bit."""
    ctrl.reset()
    if ctrl.rc_enabled:
        ctrl.set_rc(False)
        ctrl.set_rc(True)
    m = plant.reset(z0_m)
    n = reference_m.size
    y = np.empty(n)
    z = np.empty(n)
    for k0 in range(0, n, 500):
        k1 = min(k0 + 500, n)
        if compiled:
            run = loop.run_tracking(plant, ctrl, reference_m[k0:k1], z0_m, m.stage_z_m)
            y[k0:k1] = run.measured_m
            z[k0:k1] = run.z_command_m
            m = run.last
        else:
            for k in range(k0, k1):
                y[k] = m.stage_z_m - z0_m
                z[k] = z0_m + ctrl.update(reference_m[k] - y[k])
                m = plant.step(z[k])
        if progress:
            progress(k1 - k0)
    t = np.arange(n) * plant.servo_period_s
    return TrackingResult(name, period, t, reference_m, y, z,
                          {"kp": ctrl.kp, "ki": ctrl.ki, "rc": ctrl.rc_enabled,
                           "nq": ctrl.nq, "nb": ctrl.nb})


def tracking_experiments(plant: Plant, design: StageDesign, periods: int = 6,
                         progress: Callable[[int], None] | None = None
                         ) -> dict[str, TrackingResult]:
    """The paper's stage experiments: 100 nm square waves at 1 Hz and 7 Hz, PI against
    PI + RC; and 1 Hz square waves whose amplitude jumps 5 -> 80 nm and 80 -> 5 nm."""
    dt = plant.servo_period_s
    travel = plant.travel_m["stage_z"]
    out = {}
    cases = [(f"{f:g} Hz", f, [100e-9] * periods) for f in (1.0, 7.0)]
    half = periods // 2
    cases += [("5 -> 80 nm", 1.0, [5e-9] * half + [80e-9] * (periods - half)),
              ("80 -> 5 nm", 1.0, [80e-9] * half + [5e-9] * (periods - half))]
    for label, f, amps in cases:
        n = int(round(1 / (f * dt)))
        ref = square_wave(f, amps, dt)
        for rc in (False, True):
            name = f"{label}, {'PI+RC' if rc else 'PI'}"
            ctrl = design.controller(n, rc, travel[0] - Z0_M, travel[1] - Z0_M)
            out[name] = track(plant, ctrl, ref, n, name, progress=progress)
    return out


def total_ticks(plant: Plant, periods: int = 6) -> int:
    dt = plant.servo_period_s
    per = [int(round(1 / (f * dt))) * periods for f in (1.0, 7.0, 1.0, 1.0)]
    return 2 * sum(per)
