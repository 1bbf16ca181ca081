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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import signal

from afmsim import _native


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


def paper_filters(path: str | Path | None = None) -> dict[str, DiscreteFilter]:
    """The filters printed in the reference paper (shared/data/paper_filters.json),
    unvalidated: check each before use."""
    if path is None:
        path = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "paper_filters.json"
    data = json.loads(Path(path).read_text())
    dt = float(data["sample_time_s"])
    return {k: DiscreteFilter(data[k]["num"], data[k]["den"], dt, name=k)
            for k in ("G_stage", "b_filter", "q_filter")}


# ---------------------------------------------------------------------- design

def pi_filter(kp: float, ki: float, dt: float) -> DiscreteFilter:
    """The PI as run: u(k) = kp e(k) + I(k), I(k) = I(k-1) + ki dt e(k)."""
    return DiscreteFilter([kp + ki * dt, -kp], [1.0, -1.0], dt, name="PI")


def closed_loop(g: DiscreteFilter, pi: DiscreteFilter) -> DiscreteFilter:
    """T = PI G / (1 + PI G)."""
    n = np.polymul(pi.num, g.num)
    d = np.polyadd(np.polymul(pi.den, g.den), n)
    return DiscreteFilter(n, d, g.dt, name="PI G / (1 + PI G)")


def design_q(order: int = 4, cutoff_hz: float = 80.0, dt: float = 2e-4) -> DiscreteFilter:
    """Memory-loop low-pass: Butterworth of the given order, DC gain exactly 1."""
    if order < 1:
        raise ValueError(f"q order {order} must be >= 1")
    if not 0 < cutoff_hz < 0.5 / dt:
        raise ValueError(f"q cut-off {cutoff_hz!r} Hz must be in (0, {0.5 / dt:g}) Hz")
    b, a = signal.butter(order, cutoff_hz, fs=1 / dt)
    b = b * np.sum(a) / np.sum(b)
    return DiscreteFilter(b, a, dt, name="q").validate(unit_dc_gain=True, dc_tolerance=1e-12)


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


# ---------------------------------------------------------------------- analysis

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
            period: int, nq: int, nb: int, npoints: int | None = None) -> LoopAnalysis:
    """L, S, T with and without the RC (Eq. 3-4) and R(w) with the advances (Eq. 1), on
    a linear grid fine enough to resolve the RC's comb (10 points per harmonic of the
    period by default)."""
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
    gm, pm = margins(g, pi)
    return LoopAnalysis(f, loop_pi, loop_rc, regeneration, gm, pm)


def margins(g: DiscreteFilter, pi: DiscreteFilter, npoints: int = 200000
            ) -> tuple[float, float]:
    """Gain margin (ratio) and phase margin (deg) of the loop PI G, read off its
    frequency response on a dense grid up to Nyquist (inf where there is no
    crossing)."""
    f = np.geomspace(1e-3 / g.dt, 0.5 / g.dt * (1 - 1e-9), npoints)
    loop = g.frequency_response(f) * pi.frequency_response(f)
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
    repetitive add-on (period n samples, advances nq and nb), run in C.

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
            self.q.validate(unit_dc_gain=True)
            self.b.validate()
            if not (self.period > 0 and self.nq >= 0 and self.nb >= 0
                    and self.nq + self.nb < self.period):
                raise ValueError(f"advances nq={self.nq}, nb={self.nb} must be >= 0 with "
                                 f"nq + nb < period={self.period}")
            qs = np.ascontiguousarray(self.q.sos(), dtype=float)
            bs = np.ascontiguousarray(self.b.sos(), dtype=float)
            if len(qs) > 16 or len(bs) > 16:
                raise ValueError("filters are limited to 16 second-order sections")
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
