"""Scan metrics of the reference paper (Section VI-B): CSE, profile error, forces."""

from __future__ import annotations

import numpy as np


def cse(error_m: np.ndarray, sample_time_s: float, speed_m_s: float, step_height_m: float,
        step_width_m: float) -> float:
    """Cumulative scan error, Eq. 11: sum(|e| Ts v) / (h w) (dimensionless)."""
    if not (step_height_m > 0 and step_width_m > 0):
        raise ValueError("step height and width must be > 0 m")
    return float(np.sum(np.abs(error_m)) * sample_time_s * speed_m_s
                 / (step_height_m * step_width_m))


def nominal_force(free_amplitude_m: float, setpoint_m: float, k_n_m: float, q: float) -> float:
    """The usual estimate of the mean tapping force, sqrt(A_free^2 - A_set^2) k / Q (N)."""
    return float(np.sqrt(max(free_amplitude_m**2 - setpoint_m**2, 0.0)) * k_n_m / q)


def estimated_force(amplitude_m: np.ndarray, free_amplitude_m: float, k_n_m: float,
                    q: float) -> np.ndarray:
    """The same estimate with the instantaneous amplitude in place of A_set (N)."""
    a = np.asarray(amplitude_m, dtype=float)
    return np.sqrt(np.clip(free_amplitude_m**2 - a**2, 0.0, None)) * k_n_m / q


def force_statistics(mean_force_n: np.ndarray, nominal_n: float) -> dict[str, float]:
    """Deviation of the true mean force from the nominal one, and the average of the
    force above nominal (N)."""
    f = np.asarray(mean_force_n, dtype=float)
    return {
        "mean_force_n": float(np.mean(f)),
        "force_deviation_rms_n": float(np.sqrt(np.mean((f - nominal_n) ** 2))),
        "force_above_nominal_n": float(np.mean(np.clip(f - nominal_n, 0.0, None))),
    }


def profile_error(measured_m: np.ndarray, true_m: np.ndarray) -> float:
    """RMS of the measured minus the true (tip-dilated) profile after removing the mean
    offset between them (m)."""
    d = np.asarray(measured_m, dtype=float) - np.asarray(true_m, dtype=float)
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))
