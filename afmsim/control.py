"""Discrete filters, the PI and repetitive controllers, filter design and loop analysis.

The controllers run at the servo rate from C (afmsim/csrc/afm_control.c) through
a small handle; design and analysis are numpy/scipy/python-control in Python.
The repetitive controller (RC) is the add-on of the reference paper in series
with the PI (its Fig. 2b and Eq. 1-4):

    u = PI (e + v),   v = b z^-(n-nq-nb) q / (1 - q z^-(n-nq)) e

with q' = z^nq q and b' = z^nb b the advanced filters. Transfer functions are
(num, den) coefficient arrays in descending powers of z.
"""

from __future__ import annotations

import ctypes
import json
import math
import re
import warnings
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import numpy as np
from scipy import signal

from afmsim import _native

MAX_SECTIONS = 64  # AFM_MAX_SECTIONS in csrc/afm_control.h


class FilterError(ValueError):
    """A filter that must not be run: unstable, non-causal, or with the wrong DC gain."""


def _poly(c) -> np.ndarray:
    c = np.atleast_1d(np.asarray(c, dtype=float))
    if c.ndim != 1 or c.size == 0 or not np.all(np.isfinite(c)):
        raise FilterError(f"coefficients must be a non-empty finite 1-D sequence, got {c!r}")
    return c


def _trim(den: np.ndarray, num: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop common trailing zeros (factors of z) and leading zeros of den."""
    while den.size > 1 and num.size > 1 and den[-1] == 0 and num[-1] == 0:
        den, num = den[:-1], num[:-1]
    nz = np.nonzero(den)[0]
    if nz.size == 0:
        raise FilterError("the denominator is identically zero")
    den = den[nz[0]:]
    return den, num


@dataclass(frozen=True)
class DiscreteFilter:
    """A discrete LTI filter num(z)/den(z) at sample time dt (s); den made monic."""

    num: np.ndarray
    den: np.ndarray
    dt: float
    name: str = "filter"

    def __post_init__(self) -> None:
        num, den = _trim(_poly(self.den), _poly(self.num))[::-1]
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise FilterError(f"{self.name}: sample time dt={self.dt!r} s must be > 0")
        object.__setattr__(self, "num", num / den[0])
        object.__setattr__(self, "den", den / den[0])

    # ------------------------------------------------------------------ properties
    @property
    def poles(self) -> np.ndarray:
        return np.roots(self.den) if self.den.size > 1 else np.array([])

    @property
    def zeros(self) -> np.ndarray:
        return np.roots(self.num) if self.num.size > 1 else np.array([])

    @property
    def dc_gain(self) -> float:
        d = float(np.sum(self.den))
        return float("inf") if d == 0 else float(np.sum(self.num) / d)

    @property
    def is_causal(self) -> bool:
        return self.num.size <= self.den.size

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        z = np.exp(2j * np.pi * np.asarray(f_hz, dtype=float) * self.dt)
        return np.polyval(self.num, z) / np.polyval(self.den, z)

    def to_control(self):
        """The filter as a python-control TransferFunction with its sample time dt (s)
        and its name."""
        import control as pyc  # python-control (afmsim.control is this module)

        return pyc.tf(self.num, self.den, self.dt,
                      name=re.sub(r"\W+", "_", self.name).strip("_") or "filter")

    def sos(self) -> np.ndarray:
        """Second-order sections [b0 b1 b2 a0 a1 a2] (numerically sound at high order)."""
        # from the roots, so that the relative degree (poles beyond the zeros) does
        # not go through a numerator with leading zeros
        return signal.zpk2sos(self.zeros, self.poles, float(self.num[0]))

    # ------------------------------------------------------------------ checks
    def validate(self, unit_dc_gain: bool = False, dc_tolerance: float = 1e-6,
                 pole_margin: float = 1e-9) -> DiscreteFilter:
        """Refuse (FilterError) a filter that is non-causal, has a pole on or outside
        the unit circle, or (unit_dc_gain) a DC gain other than 1. Returns self."""
        if not self.is_causal:
            raise FilterError(
                f"{self.name}: not causal (numerator degree {self.num.size - 1} > "
                f"denominator degree {self.den.size - 1})")
        p = self.poles
        if p.size and np.max(np.abs(p)) >= 1 - pole_margin:
            worst = p[np.argmax(np.abs(p))]
            raise FilterError(
                f"{self.name}: unstable, pole {worst:.6g} has |z| = {abs(worst):.6g} >= 1 "
                f"(by {abs(worst) - 1:+.3g})")
        if unit_dc_gain:
            g = self.dc_gain
            if not abs(g - 1) <= dc_tolerance:
                raise FilterError(
                    f"{self.name}: DC gain {g:.6g} is not 1 (off by {g - 1:+.3g}; "
                    f"tolerance {dc_tolerance:g})")
        return self

    def simulate(self, x: np.ndarray) -> np.ndarray:
        """Filter a whole sequence (second-order sections, zero initial state)."""
        return signal.sosfilt(self.sos(), np.asarray(x, dtype=float))


def paper_data() -> dict:
    """The reference paper's printed data (afmsim/data/paper.json, installed with the
    package): G(z), b(z), q(z) as printed, the stage figures, the initial advances and
    the search ranges of the advances."""
    return json.loads(resources.files("afmsim").joinpath("data/paper.json").read_text())


def paper_filters() -> dict[str, DiscreteFilter]:
    """The filters printed in the reference paper (G_stage, b_filter, q_filter),
    unvalidated: check each before use (the printed q has a pole at 1.022)."""
    data = paper_data()
    dt = float(data["sample_time_s"])
    return {k: DiscreteFilter(data[k]["num"], data[k]["den"], dt, name=f"printed {k}")
            for k in ("G_stage", "b_filter", "q_filter")}


def stabilise(f: DiscreteFilter) -> tuple[DiscreteFilter, str]:
    """The smallest change that makes f runnable: each pole p on or outside the unit
    circle is reflected to 1/p* (which leaves the shape of the magnitude response
    unchanged up to a constant and changes only the phase), and the numerator is
    rescaled for a DC gain of 1. Returns the filter and a one-line account of what
    changed (empty if nothing had to)."""
    p = f.poles
    moved = np.abs(p) >= 1
    if not moved.any() and abs(f.dc_gain - 1) <= 1e-12:
        return f, ""
    changes = [f"pole {x:.6g} -> {1 / np.conj(x):.6g}" for x in p[moved]]
    p = np.where(moved, 1 / np.conj(np.where(moved, p, 1)), p)
    den = np.real(np.poly(p)) if p.size else np.array([1.0])
    num = f.num * np.sum(den) / np.sum(f.num)
    changes.append(f"numerator x {np.sum(den) / np.sum(f.num):.6g} for a DC gain of 1 "
                   f"(it was {f.dc_gain:.6g})")
    out = DiscreteFilter(num, den, f.dt, name=f"{f.name.removeprefix('printed ')} (stabilised)")
    return out.validate(unit_dc_gain=True), "; ".join(changes)


def group_delay_samples(f: DiscreteFilter, f_hz: float | np.ndarray = 1.0) -> np.ndarray | float:
    """Group delay of f in samples at f_hz (scipy.signal.group_delay)."""
    w = np.atleast_1d(np.asarray(f_hz, dtype=float))
    with warnings.catch_warnings():  # its warning about poles near z = 1 is expected here
        warnings.simplefilter("ignore", UserWarning)
        _, gd = signal.group_delay((f.num, f.den), w=w, fs=1 / f.dt)
    return float(gd[0]) if np.ndim(f_hz) == 0 else gd


# ---------------------------------------------------------------------- design

def pi_filter(kp: float, ki: float, dt: float) -> DiscreteFilter:
    """The PI as run: u(k) = kp e(k) + I(k), I(k) = I(k-1) + ki dt e(k)."""
    return DiscreteFilter([kp + ki * dt, -kp], [1.0, -1.0], dt, name="PI")


def loop_to_control(g: DiscreteFilter, pi: DiscreteFilter, q: DiscreteFilter | None = None,
                    b: DiscreteFilter | None = None, period: int = 0, nq: int = 0,
                    nb: int = 0) -> dict:
    """The loop in python-control at the sample time: "G", "PI" (and "q", "b") as
    TransferFunctions; "L_pi" = PI G, "S_pi" = 1 / (1 + L), "T_pi" = L / (1 + L) and,
    with q, b and the period (samples), the add-on "rc" = b z^-(n-nq-nb) q /
    (1 - q z^-(n-nq)) with "L_rc" = G (1 + rc) PI, "S_rc", "T_rc": the functions analyze
    evaluates (Eq. 3-4), as StateSpace systems. Connected in state space they keep the
    frequency response to about 1e-13 of analyze's; multiplied out as polynomials they
    would lose digits to the stage's poles near z = 1 (1e-12 for L_pi). The RC's systems
    have about n states."""
    import control as pyc  # python-control (afmsim.control is this module)

    dt = g.dt
    out = {"G": g.to_control(), "PI": pi.to_control()}
    gs, ps = pyc.ss(out["G"]), pyc.ss(out["PI"])
    lpi = gs * ps
    out |= {"L_pi": lpi, "S_pi": pyc.feedback(1, lpi), "T_pi": pyc.feedback(lpi, 1)}
    if q is None and b is None and not period:
        return out
    if q is None or b is None or not period > nq + nb:
        raise ValueError(f"the RC needs q, b and period > nq + nb (period={period}, nq={nq}, "
                         f"nb={nb})")
    check_rc_filters(q, b, None)

    def delay(n: int):  # z^-n
        return pyc.ss(pyc.tf([1.0], np.r_[1.0, np.zeros(n)], dt))

    out |= {"q": q.to_control(), "b": b.to_control()}
    qs, bs = pyc.ss(out["q"]), pyc.ss(out["b"])
    rc = bs * delay(period - nq - nb) * qs * pyc.feedback(1, -qs * delay(period - nq))
    lrc = gs * (1 + rc) * ps
    return out | {"rc": rc, "L_rc": lrc, "S_rc": pyc.feedback(1, lrc),
                  "T_rc": pyc.feedback(lrc, 1)}


def closed_loop(g: DiscreteFilter, pi: DiscreteFilter) -> DiscreteFilter:
    """T = PI G / (1 + PI G)."""
    n = np.polymul(pi.num, g.num)
    d = np.polyadd(np.polymul(pi.den, g.den), n)
    return DiscreteFilter(n, d, g.dt, name="PI G / (1 + PI G)")


Q_KINDS = ("allpole", "fir", "butterworth")
FIR_WIDTH = 0.416  # nq * cut-off * dt of the FIR q when only one of nq, cut-off is given


@dataclass(frozen=True)
class QDesign:
    """The memory-loop low-pass q and its advance nq, designed as one: nq is q's
    low-frequency group delay (samples), so that q' = z^nq q is close to zero phase
    over the band where the RC acts."""

    q: DiscreteFilter
    kind: str
    order: int              # poles (allpole, butterworth) or taps - 1 (fir)
    cutoff_hz: float        # -3 dB (allpole, butterworth) or -6 dB (fir) frequency
    delay_samples: float    # group delay at 1 Hz
    nq: int

    def describe(self) -> str:
        return (f"q: {self.kind}, order {self.order}, cut-off {self.cutoff_hz:.4g} Hz, "
                f"group delay {self.delay_samples:.2f} samples at 1 Hz -> nq = {self.nq}")


def _allpole(order: int, cutoff_hz: float, dt: float) -> DiscreteFilter:
    """The paper's form: all poles, no zeros, unit DC gain; the poles are those of the
    analog Butterworth prototype mapped by z = exp(s dt) (matched z-transform)."""
    _, p, _ = signal.buttap(order)
    pz = np.exp(p * 2 * np.pi * cutoff_hz * dt)
    den = np.real(np.poly(pz))
    return DiscreteFilter([np.sum(den)], den, dt, name="q")


def _fir(nq: int, cutoff_hz: float, dt: float) -> DiscreteFilter:
    """Linear-phase low-pass of 2 nq + 1 taps (Hamming window, scipy.signal.firwin,
    unit DC gain): its group delay is exactly nq samples at every frequency."""
    h = signal.firwin(2 * nq + 1, cutoff_hz, fs=1 / dt)
    q = DiscreteFilter(h / np.sum(h), np.r_[1.0, np.zeros(2 * nq)], dt, name="q")
    # the controller runs second-order sections made from the roots: check that they
    # realise the taps (root finding loses accuracy as the taps grow)
    impulse = signal.sosfilt(q.sos(), np.r_[1.0, np.zeros(2 * nq)])
    err = float(np.max(np.abs(impulse - q.num)) / np.max(np.abs(q.num)))
    if err > 1e-9:
        raise FilterError(f"a FIR q of {2 * nq + 1} taps is not realised accurately by "
                          f"second-order sections (error {err:.2g} > 1e-9): use fewer taps")
    return q


def _butterworth(order: int, cutoff_hz: float, dt: float) -> DiscreteFilter:
    b, a = signal.butter(order, cutoff_hz, fs=1 / dt)
    return DiscreteFilter(b * np.sum(a) / np.sum(b), a, dt, name="q")


def design_q(kind: str = "fir", order: int = 4, cutoff_hz: float | None = None,
             nq: int | None = None, *, dt: float) -> QDesign:
    """Design q and nq together. Give the cut-off (nq follows from q's delay) or nq (the
    cut-off is chosen so that q's delay is nq samples); given both, both are kept.

    kinds: "allpole" (the paper's form, order poles), "butterworth" (bilinear, zeros at
    z = -1) and "fir" (linear phase, 2 nq + 1 taps, delay exactly nq; without nq the
    taps follow from the cut-off, nq = FIR_WIDTH / (cut-off * dt): a smooth roll-off with
    no ripple to speak of, 26 samples at 80 Hz).
    """
    if kind not in Q_KINDS:
        raise ValueError(f"q kind {kind!r} must be one of {', '.join(Q_KINDS)}")
    nyq = 0.5 / dt
    if cutoff_hz is None and nq is None:
        cutoff_hz = 80.0
    if cutoff_hz is not None and not (math.isfinite(cutoff_hz) and 0 < cutoff_hz < nyq):
        raise ValueError(f"q cut-off {cutoff_hz!r} Hz must be in (0, {nyq:g}) Hz")
    if nq is not None and not 1 <= nq <= 64:
        raise ValueError(f"nq = {nq!r} must be a whole number of samples in [1, 64]")
    if kind == "fir":
        if nq is None:
            nq = max(1, math.ceil(FIR_WIDTH / (cutoff_hz * dt)))
            if nq > 64:
                raise ValueError(f"a FIR q with a cut-off of {cutoff_hz:g} Hz needs "
                                 f"{2 * nq + 1} taps (nq = {nq} > 64): raise the cut-off")
        if cutoff_hz is None:
            cutoff_hz = min(FIR_WIDTH / (nq * dt), 0.9 * nyq)
        q, order = _fir(nq, cutoff_hz, dt), 2 * nq
    else:
        if order < 1:
            raise ValueError(f"q order {order} must be >= 1")
        make = _allpole if kind == "allpole" else _butterworth

        def delay(fc: float) -> float:
            return group_delay_samples(make(order, fc, dt), 1.0)

        if cutoff_hz is None:
            lo, hi = 1e-3 * nyq, 0.95 * nyq
            if not delay(hi) <= nq <= delay(lo):
                raise ValueError(f"no {kind} q of order {order} has a delay of {nq} "
                                 f"samples (between {delay(hi):.2f} and {delay(lo):.1f})")
            from scipy.optimize import brentq

            cutoff_hz = brentq(lambda fc: delay(fc) - nq, lo, hi, xtol=1e-9)
        q = make(order, cutoff_hz, dt)
    q = q.validate(unit_dc_gain=True, dc_tolerance=1e-12)
    d = group_delay_samples(q, 1.0)
    return QDesign(q, kind, order, float(cutoff_hz), d, nq if nq is not None else round(d))


def design_b(g: DiscreteFilter, pi: DiscreteFilter,
             lowpass_poles: tuple[float, ...] | None = None,
             reflect_unstable_zeros: bool = True) -> DiscreteFilter:
    """b = (PI G / (1 + PI G))^-1 times a unit-DC-gain low-pass whose poles (distinct,
    near the origin) make it causal.

    The inverse needs a minimum-phase closed loop. A zero z0 outside the unit circle
    (sampling zeros of a model fitted without noise often are) is replaced by 1/z0*,
    which keeps the magnitude response of the inverse up to a constant (restored at
    DC) and leaves its phase error to the advance nb; with reflect_unstable_zeros=False
    such a model is refused instead."""
    t = closed_loop(g, pi)
    zeros = t.zeros
    outside = np.abs(zeros) >= 1
    if outside.any():
        if not reflect_unstable_zeros:
            raise FilterError(
                f"the closed loop has zeros outside the unit circle ({zeros[outside]}): its "
                "inverse would be unstable")
        zeros = np.where(outside, 1 / np.conj(zeros), zeros)
        num = np.real(np.poly(zeros)) * t.num[0]
        num *= np.sum(t.num) / np.sum(num)
        t = DiscreteFilter(num, t.den, t.dt, name=t.name)
    rel = t.den.size - t.num.size
    if lowpass_poles is None:
        lowpass_poles = tuple(0.01 * (i + 1) for i in range(rel))
    if len(lowpass_poles) < rel:
        raise ValueError(f"b needs at least {rel} low-pass poles for causality, got "
                         f"{len(lowpass_poles)}")
    lp_den = np.poly(lowpass_poles)
    num = np.polymul(t.den, [np.prod(1 - np.asarray(lowpass_poles))])
    den = np.polymul(t.num, lp_den)
    return DiscreteFilter(num, den, g.dt, name="b").validate(unit_dc_gain=True)


def tune_pi(g: DiscreteFilter, crossover_hz: float, kp_fraction: float = 0.25
            ) -> tuple[float, float]:
    """A documented rule for the PI alone: integral action sets the loop crossover
    (ki = 2 pi f_c / |G(f_c)|), and kp = kp_fraction * ki / (2 pi f_c) adds a zero a
    factor 1/kp_fraction below it. Returns (kp, ki)."""
    mag = abs(g.frequency_response([crossover_hz])[0])
    ki = 2 * np.pi * crossover_hz / mag
    kp = kp_fraction * ki / (2 * np.pi * crossover_hz)
    return float(kp), float(ki)


@dataclass(frozen=True)
class PITuning:
    """PI gains (u = kp e + ki * integral of e) with the loop figures they give on G."""

    kp: float
    ki: float               # 1/s
    crossover_hz: float     # gain crossover of PI G
    gain_margin: float
    phase_margin_deg: float
    rule: str

    def describe(self) -> str:
        return (f"PI ({self.rule}): kp = {self.kp:.4g}, ki = {self.ki:.4g} /s, crossover "
                f"{self.crossover_hz:.3g} Hz, gain margin {self.gain_margin:.3g}, phase "
                f"margin {self.phase_margin_deg:.1f} deg")


PI_RULES = ("performance", "conservative")


def crossover_hz(g: DiscreteFilter, pi: DiscreteFilter, npoints: int = 20000) -> float:
    """The first frequency where |PI G| falls through 1 (nan if it never does)."""
    f = np.geomspace(1e-4 / g.dt, 0.5 / g.dt * (1 - 1e-9), npoints)
    mag = np.abs(g.frequency_response(f) * pi.frequency_response(f))
    c = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    if not c.size:
        return math.nan
    i = c[0]  # interpolate log|L| in log f
    t = np.log(mag[i]) / (np.log(mag[i]) - np.log(mag[i + 1]))
    return float(np.exp(np.log(f[i]) + t * (np.log(f[i + 1]) - np.log(f[i]))))


def tune_pi_conservative(g: DiscreteFilter, crossover: float = 15.0) -> PITuning:
    """tune_pi's rule at a fixed integral crossover (15 Hz by default): large margins."""
    kp, ki = tune_pi(g, crossover)
    pi = pi_filter(kp, ki, g.dt)
    gm, pm = margins((g, pi))
    return PITuning(kp, ki, crossover_hz(g, pi), gm, pm, f"conservative, {crossover:g} Hz")


def tune_pi_performance(g: DiscreteFilter, gain_margin_min: float = 2.0,
                        phase_margin_min_deg: float = 45.0, square_wave_hz: float = 1.0
                        ) -> PITuning:
    """The PI for performance, as the paper tuned its PI on a 1 Hz square wave before
    adding the RC: the gains that minimise the mean |e| of G's closed loop over a half
    period of the square wave (a unit step from rest), among those that keep the gain
    margin >= gain_margin_min and the phase margin >= phase_margin_min_deg. A log grid
    over kp and ki, refined once about its best point."""
    if not (gain_margin_min > 1 and 0 < phase_margin_min_deg < 90):
        raise ValueError(f"margins gm >= {gain_margin_min!r} (> 1) and pm >= "
                         f"{phase_margin_min_deg!r} deg (0 .. 90) are not a tuning goal")
    dt = g.dt
    half = int(round(0.5 / (square_wave_hz * dt)))
    if half < 10:
        raise ValueError(f"a {square_wave_hz:g} Hz square wave has under 10 samples per half "
                         f"period at dt = {dt:g} s")
    f = np.geomspace(1e-4 / dt, 0.5 / dt * (1 - 1e-9), 3000)
    gz = g.frequency_response(f)
    z = np.exp(2j * np.pi * f * dt)
    step = np.ones(half)

    def admissible(kp: float, ki: float) -> bool:
        gm, pm = margins(gz * ((kp + ki * dt) - kp / z) / (1 - 1 / z), f)
        return gm >= gain_margin_min and math.isfinite(pm) and pm >= phase_margin_min_deg

    def cost(kp: float, ki: float) -> float:
        t = closed_loop(g, pi_filter(kp, ki, dt))
        y = signal.lfilter(np.r_[np.zeros(t.den.size - t.num.size), t.num], t.den, step)
        return float(np.mean(np.abs(1 - y)))

    def search(kps: np.ndarray, kis: np.ndarray, best):
        for kp in kps:
            for ki in kis:
                if admissible(kp, ki):
                    j = cost(kp, ki)
                    if best is None or j < best[0]:
                        best = (j, kp, ki)
        return best

    scale = 1 / abs(g.dc_gain) if g.dc_gain else 1.0
    best = search(scale * np.geomspace(1e-3, 10, 40), scale * np.geomspace(1e-1, 1e5, 40), None)
    if best is None:
        raise ValueError(f"no PI reaches gain margin {gain_margin_min:g} and phase margin "
                         f"{phase_margin_min_deg:g} deg on {g.name}")
    _, kp0, ki0 = best
    best = search(kp0 * np.geomspace(0.8, 1.25, 15), ki0 * np.geomspace(0.8, 1.25, 15), best)
    _, kp, ki = best
    pi = pi_filter(kp, ki, dt)
    gm, pm = margins((g, pi))
    return PITuning(float(kp), float(ki), crossover_hz(g, pi), gm, pm,
                    f"performance: least mean |e| on a {square_wave_hz:g} Hz square wave "
                    f"with gm >= {gain_margin_min:g}, pm >= {phase_margin_min_deg:g} deg")


# ---------------------------------------------------------------------- analysis

B_DC_TOLERANCE = 1e-6  # b inverts a closed loop whose DC gain is 1 (integral action)


def check_rc_filters(q: DiscreteFilter, b: DiscreteFilter,
                     b_dc_tolerance: float | None = B_DC_TOLERANCE) -> None:
    """Refuse (FilterError) a q that is unstable, non-causal or without unit DC gain,
    and a b that is unstable, non-causal or (b_dc_tolerance not None) whose DC gain is
    off 1 by more than b_dc_tolerance."""
    q.validate(unit_dc_gain=True)
    if b_dc_tolerance is None:
        b.validate()
    else:
        b.validate(unit_dc_gain=True, dc_tolerance=b_dc_tolerance)



@dataclass(frozen=True)
class LoopAnalysis:
    """Frequency responses on f_hz (0 < f < Nyquist) of the loop with and without RC."""

    f_hz: np.ndarray
    loop_pi: np.ndarray
    loop_rc: np.ndarray
    regeneration: np.ndarray
    gain_margin_pi: float
    phase_margin_pi_deg: float

    @property
    def sensitivity_pi(self) -> np.ndarray:
        return 1 / (1 + self.loop_pi)

    @property
    def sensitivity_rc(self) -> np.ndarray:
        return 1 / (1 + self.loop_rc)

    @property
    def complementary_pi(self) -> np.ndarray:
        return self.loop_pi / (1 + self.loop_pi)

    @property
    def complementary_rc(self) -> np.ndarray:
        return self.loop_rc / (1 + self.loop_rc)

    @property
    def max_regeneration(self) -> float:
        return float(np.max(self.regeneration))

    @property
    def rc_stable(self) -> bool:
        """The sufficient condition of Eq. 1: R(w) < 1 for 0 < w < pi / T."""
        return self.max_regeneration < 1.0


def analyze(g: DiscreteFilter, pi: DiscreteFilter, q: DiscreteFilter, b: DiscreteFilter,
            period: int, nq: int, nb: int, npoints: int | None = None,
            b_dc_tolerance: float | None = B_DC_TOLERANCE) -> LoopAnalysis:
    """L, S, T with and without the RC (Eq. 3-4) and R(w) with the advances (Eq. 1), on
    a linear grid fine enough to resolve the RC's comb (10 points per harmonic of the
    period by default). q and b are checked as PIRC checks them (FilterError for an
    unstable or non-causal filter, a q without unit DC gain, a b whose DC gain is off
    by more than b_dc_tolerance): the analysis of a filter that cannot run is refused,
    not reported."""
    check_rc_filters(q, b, b_dc_tolerance)
    dt = g.dt
    if npoints is None:
        npoints = max(4000, 10 * period)
    f = np.linspace(0.5 / dt / npoints, 0.5 / dt * (1 - 1.0 / npoints), npoints)
    z = np.exp(2j * np.pi * f * dt)
    gz, piz, qz, bz = (x.frequency_response(f) for x in (g, pi, q, b))
    loop_pi = gz * piz
    rc = bz * z ** (-(period - nq - nb)) * qz / (1 - qz * z ** (-(period - nq)))
    loop_rc = gz * (1 + rc) * piz
    tpi = loop_pi / (1 + loop_pi)
    regeneration = np.abs(qz * z**nq * (1 - z**nb * bz * tpi))
    gm, pm = margins((g, pi))
    return LoopAnalysis(f, loop_pi, loop_rc, regeneration, gm, pm)


#: points of the dense grid, up to Nyquist, on which margins() reads a loop's crossings
MARGIN_GRID_POINTS = 200000


def margins(loop: DiscreteFilter | tuple[DiscreteFilter, ...] | np.ndarray,
            f_hz: np.ndarray | None = None) -> tuple[float, float]:
    """Gain margin (ratio) and phase margin (deg) of a loop, inf where there is no crossing.

    loop: a filter, or filters in series (PI and G, say), read on a dense grid up to
    Nyquist; or, with f_hz (Hz, increasing), the loop's frequency response on f_hz.
    """
    if f_hz is None:
        filters = loop if isinstance(loop, tuple) else (loop,)
        dt = filters[0].dt
        f_hz = np.geomspace(1e-3 / dt, 0.5 / dt * (1 - 1e-9), MARGIN_GRID_POINTS)
        loop = filters[0].frequency_response(f_hz)
        for x in filters[1:]:
            loop = loop * x.frequency_response(f_hz)
    mag = np.abs(loop)
    phase = np.unwrap(np.angle(loop))
    gm = math.inf
    k = np.nonzero(np.diff(np.floor((phase + np.pi) / (2 * np.pi))) != 0)[0]
    if k.size:
        gm = float(1 / mag[k[0] + 1])
    pm = math.inf
    c = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    if c.size:
        pm = float(np.degrees(np.pi + phase[c[0] + 1]) % 360)
        if pm > 180:
            pm -= 360
    return gm, pm


# ---------------------------------------------------------------------- controllers

@dataclass
class PIRC:
    """PI controller with output limits and anti-windup, optionally with the
    repetitive add-on (period n samples, advances nq and nb), run in C. q and b are
    checked by check_rc_filters (b_dc_tolerance=None skips b's DC gain check).

    update(e) returns the command for the error e; rc_enabled switches the add-on
    (on switch-on its memory starts empty; while off the loop is exactly the PI).
    """

    kp: float
    ki: float
    dt: float
    u_min: float = -math.inf
    u_max: float = math.inf
    q: DiscreteFilter | None = None
    b: DiscreteFilter | None = None
    period: int = 0
    nq: int = 0
    nb: int = 0
    rc_enabled: bool = False
    b_dc_tolerance: float | None = B_DC_TOLERANCE
    _handle: int | None = field(default=None, init=False, repr=False)
    _v: ctypes.c_double = field(default_factory=ctypes.c_double, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "dt", "u_min", "u_max"):
            v = float(getattr(self, name))
            if math.isnan(v):
                raise ValueError(f"{name} is NaN")
        if not self.dt > 0:
            raise ValueError(f"dt={self.dt!r} s must be > 0")
        if not self.u_min < self.u_max:
            raise ValueError(f"u_min={self.u_min!r} must be < u_max={self.u_max!r}")
        lib = _native.control_lib()
        dp = ctypes.POINTER(ctypes.c_double)
        if self.period:
            if self.q is None or self.b is None:
                raise ValueError("the repetitive controller needs both q and b filters")
            check_rc_filters(self.q, self.b, self.b_dc_tolerance)
            if not (self.period > 0 and self.nq >= 0 and self.nb >= 0
                    and self.nq + self.nb < self.period):
                raise ValueError(f"advances nq={self.nq}, nb={self.nb} must be >= 0 with "
                                 f"nq + nb < period={self.period}")
            limit = lib.afm_rc_max_period()  # the C code's, which refuses beyond it too
            if self.period > limit:
                raise ValueError(f"period={self.period} samples is beyond the limit of "
                                 f"{limit} (2^25: a memory of 256 MiB, a scan line of 671 s "
                                 "at the plant's shortest servo period)")
            qs = np.ascontiguousarray(self.q.sos(), dtype=float)
            bs = np.ascontiguousarray(self.b.sos(), dtype=float)
            for f, sos in ((self.q, qs), (self.b, bs)):
                if len(sos) > MAX_SECTIONS:
                    raise ValueError(f"{f.name} has {len(sos)} second-order sections; the "
                                     f"controller runs at most {MAX_SECTIONS}")
            h = lib.afm_pirc_new(self.kp, self.ki * self.dt, self.u_min, self.u_max,
                                 int(self.period), int(self.nq), int(self.nb), len(qs),
                                 qs.ctypes.data_as(dp), len(bs), bs.ctypes.data_as(dp))
        else:
            h = lib.afm_pirc_new(self.kp, self.ki * self.dt, self.u_min, self.u_max,
                                 0, 0, 0, 0, None, 0, None)
        if not h:
            raise MemoryError("could not create the controller")
        self._handle = h
        self._lib = lib
        self._step = lib.afm_pirc_step
        self._vp = ctypes.byref(self._v)
        if self.rc_enabled:
            self.set_rc(True)

    def __del__(self) -> None:
        if getattr(self, "_handle", None):
            self._lib.afm_pirc_free(self._handle)
            self._handle = None

    def reset(self) -> None:
        self._lib.afm_pirc_reset(self._handle)

    def set_rc(self, enabled: bool) -> None:
        if enabled and not self.period:
            raise ValueError("this controller has no repetitive add-on (period = 0)")
        self.rc_enabled = bool(enabled)
        self._lib.afm_pirc_enable_rc(self._handle, int(self.rc_enabled))

    def update(self, e: float) -> float:
        """One servo tick: the command for the error e."""
        return self._step(self._handle, e, self._vp)

    @property
    def rc_output(self) -> float:
        """v, the RC's contribution at the last update."""
        return self._v.value

    def native_step(self) -> tuple[ctypes.c_void_p, int, Any]:
        """What a compiled loop calls in place of update (afm_loop.c): the C step
        function, this controller's handle and the pointer it writes v through."""
        return ctypes.cast(self._step, ctypes.c_void_p), self._handle, ctypes.pointer(self._v)
