"""Scan metrics of the reference paper (Section VI-B): CSE, profile error, forces."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def cse(error_m: np.ndarray, sample_time_s: float, speed_m_s: float, step_height_m: float,
        step_width_m: float) -> float:
    """Cumulative scan error, Eq. 11: sum(|e| Ts v) / (h w) (dimensionless)."""
    if not (step_height_m > 0 and step_width_m > 0):
        raise ValueError("step height and width must be > 0 m")
    return cse_of_sum(float(np.sum(np.abs(error_m))), sample_time_s, speed_m_s, step_height_m,
                      step_width_m)


def cse_of_sum(abs_error_sum_m: float, sample_time_s: float, speed_m_s: float,
               step_height_m: float, step_width_m: float) -> float:
    """Eq. 11 from the sum of |e| (m) over the scan's ticks, as a scan accumulates it."""
    return abs_error_sum_m * sample_time_s * speed_m_s / (step_height_m * step_width_m)


def rc_gain_text(pi: float, pirc: float) -> str:
    """The RC's improvement on a metric where lower is better, as the tables print it:
    "+12.3 %" (1 - PI+RC / PI); "- (PI: 0)" where the PI's value is 0 (no relative change
    from zero: a force never above nominal, no period beyond the contact law); and where
    PI+RC is more than ten times the PI (a PI at its rounding floor, as on a flat),
    the ratio ("x 5.7e+06 of PI"), which a percentage of millions would hide."""
    if pi == 0 or not (math.isfinite(pi) and math.isfinite(pirc)):
        return "- (PI: 0)" if pi == 0 else "- (not finite)"
    ratio = pirc / pi
    return f"x {ratio:.3g} of PI" if ratio > 10 else f"{100 * (1 - ratio):+.1f} %"


def nominal_force(free_amplitude_m: float, setpoint_m: float, k_n_m: float, q: float) -> float:
    """The usual estimate of the mean tapping force, sqrt(A_free^2 - A_set^2) k / Q (N):
    with the drive at resonance and a conservative force, the amplitude of the tip force's
    first harmonic, which for a tap short against the cycle is twice its true mean."""
    return float(np.sqrt(max(free_amplitude_m**2 - setpoint_m**2, 0.0)) * k_n_m / q)


def estimated_force(amplitude_m: np.ndarray, free_amplitude_m: float, k_n_m: float,
                    q: float) -> np.ndarray:
    """The same estimate with the instantaneous amplitude in place of A_set (N)."""
    a = np.asarray(amplitude_m, dtype=float)
    return np.sqrt(np.clip(free_amplitude_m**2 - a**2, 0.0, None)) * k_n_m / q


def force_statistics(force_n: np.ndarray, nominal_n: float, prefix: str) -> dict[str, float]:
    """The paper's force metrics (Section VI-B) of a force trace, one value per servo
    period: its mean, its deviation from the nominal force (RMS of F - F_nom) and its
    average above nominal (the mean over all periods of max(F - F_nom, 0)), N, keyed
    '{prefix}_mean_force_n', '{prefix}_force_deviation_rms_n' and
    '{prefix}_force_above_nominal_n'. The prefix says which force it is: 'true' for the
    simulated tip-sample force, 'estimator' for estimated_force of the amplitude."""
    f = np.asarray(force_n, dtype=float)
    return {
        f"{prefix}_mean_force_n": float(np.mean(f)),
        f"{prefix}_force_deviation_rms_n": float(np.sqrt(np.mean((f - nominal_n) ** 2))),
        f"{prefix}_force_above_nominal_n": float(np.mean(np.clip(f - nominal_n, 0.0, None))),
    }


class ContactLawWarning(UserWarning):
    """The contact was deeper than the force law's range of validity."""


@dataclass(frozen=True)
class ContactGuard:
    """Servo periods whose peak indentation exceeded limit_m (limit_ratio times the tip
    radius): Hertz and DMT assume an indentation small against R (contact radius
    a = sqrt(R delta) well below R); beyond, the force is an extrapolation."""

    limit_ratio: float
    limit_m: float
    periods: int
    total_periods: int
    worst_indentation_m: float

    def describe(self) -> str:
        return (f"the indentation exceeded {self.limit_ratio:g} R = {self.limit_m * 1e9:.3g} nm "
                f"in {self.periods} of {self.total_periods} servo periods (worst "
                f"{self.worst_indentation_m * 1e9:.3g} nm): the contact law is extrapolated "
                "there")


def contact_guard(peak_indentation_m: np.ndarray, tip_radius_m: float,
                  limit_ratio: float = 0.5) -> ContactGuard:
    """Count the servo periods whose peak indentation (m) exceeds limit_ratio * R."""
    if not (np.isfinite(limit_ratio) and limit_ratio > 0):
        raise ValueError(f"indentation limit ratio {limit_ratio!r} must be > 0 (of R)")
    d = np.asarray(peak_indentation_m, dtype=float)
    limit = limit_ratio * tip_radius_m
    return ContactGuard(limit_ratio, limit, int(np.count_nonzero(d > limit)), int(d.size),
                        float(d.max()) if d.size else 0.0)


def force_summary(mean_force_n: np.ndarray, peak_force_n: np.ndarray,
                  amplitude_m: np.ndarray, peak_indentation_m: np.ndarray,
                  free_amplitude_m: float, setpoint_m: float, k_n_m: float, q: float,
                  tip_radius_m: float, indentation_limit_ratio: float = 0.5
                  ) -> tuple[dict[str, float], ContactGuard]:
    """The force figures of a scan, from per-servo-period traces: the nominal force; the
    true force's statistics (true_*, from the simulated tip-sample force) with its peak;
    the paper's estimator's (estimator_*, from the measured amplitude); and the
    contact-law guard (contact_guard_*). Returns them and the guard."""
    f_nom = nominal_force(free_amplitude_m, setpoint_m, k_n_m, q)
    f_est = estimated_force(amplitude_m, free_amplitude_m, k_n_m, q)
    guard = contact_guard(peak_indentation_m, tip_radius_m, indentation_limit_ratio)
    out = {"nominal_force_n": f_nom,
           **force_statistics(mean_force_n, f_nom, "true"),
           "true_peak_force_n": float(np.max(peak_force_n)),
           **force_statistics(f_est, f_nom, "estimator"),
           "contact_guard_periods": guard.periods,
           "contact_guard_worst_indentation_m": guard.worst_indentation_m,
           "contact_guard_limit_m": guard.limit_m}
    return out, guard


def profile_error(measured_m: np.ndarray, true_m: np.ndarray) -> float:
    """RMS of the measured minus the true (tip-dilated) profile after removing the mean
    offset between them (m)."""
    d = np.asarray(measured_m, dtype=float) - np.asarray(true_m, dtype=float)
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))
