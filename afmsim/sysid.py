"""System identification of the z-stage, as in the reference paper (Section IV).

ARX least squares (Eq. 6-7): for a model with a numerator of degree ``nb`` and a
denominator of degree ``na`` (the paper: 3 and 7),

    y(k+na) = -a_{na-1} y(k+na-1) - ... - a_0 y(k) + b_nb u(k+nb) + ... + b_0 u(k),

the rows phi_k = [-y(k+na-1) ... -y(k), u(k+nb) ... u(k)] are stacked against
lambda_k = y(k+na) and theta = [a_{na-1} .. a_0, b_nb .. b_0] solves the least-squares
problem (by an orthogonal factorization rather than the normal equations, which gives
the same minimizer with better conditioning).

Data are sequences sampled at dt (s); u is the stage command and y its sensor, both
in metres (or any consistent unit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from afmsim.control import DiscreteFilter, margins


def _check_data(u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u = np.asarray(u, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if u.shape != y.shape:
        raise ValueError(f"u and y must have the same length, got {u.size} and {y.size}")
    for name, v in (("u", u), ("y", y)):
        bad = ~np.isfinite(v)
        if bad.any():
            raise ValueError(f"{name} contains NaN or infinite values (first at index "
                             f"{int(np.argmax(bad))})")
    return u, y


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"sample time dt={dt!r} s must be > 0")
    return dt


@dataclass(frozen=True)
class IdentifiedModel(DiscreteFilter):
    """An identified G(z) = num(z) / den(z) at sample time dt (s): a control.DiscreteFilter
    (coefficients in descending powers of z, den monic) with the stage's figures.

    fit_error: RMS one-step prediction error relative to the RMS of y (0 for exact).
    """

    name: str = "G"
    fit_error: float = 0.0

    @property
    def zeros_outside_unit_circle(self) -> np.ndarray:
        """Zeros with |z| >= 1: the model cannot be inverted stably if there are any."""
        z = self.zeros
        return z[np.abs(z) >= 1]

    def _grid(self, n: int = 20000) -> tuple[np.ndarray, np.ndarray]:
        f = np.linspace(0.0, 0.5 / self.dt, n)[1:]
        return f, np.abs(self.frequency_response(f))

    @property
    def bandwidth_hz(self) -> float:
        """First frequency where |G| falls 3 dB below its DC gain, Hz."""
        f, mag = self._grid()
        below = np.nonzero(mag < abs(self.dc_gain) / np.sqrt(2))[0]
        if below.size == 0:
            return float("nan")
        i = below[0]
        if i == 0:
            return float(f[0])
        # interpolate in dB between the two grid points
        lo, hi = 20 * np.log10(mag[i - 1]), 20 * np.log10(mag[i])
        target = 20 * np.log10(abs(self.dc_gain)) - 3.0103
        return float(f[i - 1] + (f[i] - f[i - 1]) * (lo - target) / (lo - hi))

    @property
    def resonance_hz(self) -> float:
        """Frequency of the largest local maximum of |G| above the bandwidth, Hz."""
        f, mag = self._grid()
        peaks = np.nonzero((mag[1:-1] > mag[:-2]) & (mag[1:-1] > mag[2:]))[0] + 1
        if peaks.size == 0:
            return float("nan")
        return float(f[peaks[np.argmax(mag[peaks])]])

    def margins(self) -> tuple[float, float]:
        """Gain margin (ratio) and phase margin (deg) of the unity-feedback loop."""
        return margins(self)

    def summary(self) -> dict[str, float]:
        gm, pm = self.margins()
        return {
            "dc_gain": self.dc_gain,
            "bandwidth_hz": self.bandwidth_hz,
            "resonance_hz": self.resonance_hz,
            "gain_margin": gm,
            "phase_margin_deg": pm,
            "zeros_outside_unit_circle": float(self.zeros_outside_unit_circle.size),
            "fit_error": self.fit_error,
        }


def arx(u: np.ndarray, y: np.ndarray, dt: float, na: int = 7, nb: int = 3) -> IdentifiedModel:
    """Least-squares ARX fit with a denominator of degree na and numerator of degree nb."""
    if int(na) != na or int(nb) != nb or na <= 0 or nb < 0:
        raise ValueError(f"orders must be whole numbers with na > 0 and nb >= 0, got "
                         f"na={na!r}, nb={nb!r}")
    if nb > na:
        raise ValueError(f"numerator degree nb={nb} exceeds denominator degree na={na} "
                         "(the model would not be causal)")
    dt = _check_dt(dt)
    u, y = _check_data(u, y)
    nrows = y.size - na
    nparam = na + nb + 1
    if nrows < nparam:
        raise ValueError(f"{y.size} samples are too few for orders na={na}, nb={nb}: need at "
                         f"least {na + nparam}")
    k = np.arange(nrows)
    cols = [-y[k + na - 1 - i] for i in range(na)] + [u[k + nb - j] for j in range(nb + 1)]
    phi = np.column_stack(cols)
    lam = y[k + na]
    theta, *_ = np.linalg.lstsq(phi, lam, rcond=None)
    resid = lam - phi @ theta
    scale = np.sqrt(np.mean(y**2))
    fit = float(np.sqrt(np.mean(resid**2)) / scale) if scale > 0 else 0.0
    den = np.concatenate([[1.0], theta[:na]])
    num = theta[na:]
    return IdentifiedModel(num, den, dt, fit_error=fit)


@dataclass(frozen=True)
class FrequencyResponse:
    """An empirical frequency response: f_hz and the complex ratio Y/U there."""

    f_hz: np.ndarray
    response: np.ndarray

    @property
    def magnitude_db(self) -> np.ndarray:
        return 20 * np.log10(np.abs(self.response))

    @property
    def phase_deg(self) -> np.ndarray:
        return np.degrees(np.unwrap(np.angle(self.response)))


def empirical_frequency_response(u: np.ndarray, y: np.ndarray, dt: float,
                                 min_relative_energy: float = 1e-3) -> FrequencyResponse:
    """Y(f) / U(f) by FFT (as the paper's Fig. 5), kept where |U| is at least
    min_relative_energy of its largest value (elsewhere the ratio is noise)."""
    dt = _check_dt(dt)
    u, y = _check_data(u, y)
    if u.size < 4:
        raise ValueError(f"{u.size} samples are too few for a frequency response")
    uf = np.fft.rfft(u)
    yf = np.fft.rfft(y)
    f = np.fft.rfftfreq(u.size, dt)
    keep = (np.abs(uf) >= min_relative_energy * np.abs(uf).max()) & (f > 0)
    return FrequencyResponse(f[keep], yf[keep] / uf[keep])


# ---------------------------------------------------------------- excitations

def prbs(n: int, amplitude: float, seed: int = 0, hold: int = 1) -> np.ndarray:
    """Pseudo-random binary sequence of +-amplitude, each level held `hold` samples."""
    if n < 1 or hold < 1:
        raise ValueError(f"n={n} and hold={hold} must be >= 1")
    rng = np.random.default_rng(seed)
    levels = rng.choice([-1.0, 1.0], size=(n + hold - 1) // hold)
    return amplitude * np.repeat(levels, hold)[:n]


def step_input(n: int, amplitude: float, delay: int = 0) -> np.ndarray:
    """A step of the given amplitude after `delay` samples."""
    u = np.zeros(n)
    u[delay:] = amplitude
    return u


def impulse_input(n: int, amplitude: float, delay: int = 0) -> np.ndarray:
    """A single-sample pulse."""
    u = np.zeros(n)
    u[delay] = amplitude
    return u


def chirp_input(n: int, amplitude: float, dt: float, f0_hz: float, f1_hz: float) -> np.ndarray:
    """Linear chirp from f0_hz to f1_hz over n samples."""
    from scipy.signal import chirp

    t = np.arange(n) * _check_dt(dt)
    return amplitude * chirp(t, f0_hz, t[-1], f1_hz)


def run_stage(plant, u: np.ndarray, z0_m: float) -> np.ndarray:
    """Drive the plant's z stage with z0_m + u(k) held over servo period k and return
    y(k), its position sensor minus z0_m at the start of period k (so y(0) is the
    rest position): the sampled-data convention of G(z). The probe should be far
    from the sample (z0_m well below contact)."""
    u = np.asarray(u, dtype=float)
    y = np.empty(u.size)
    y[0] = plant.reset(z0_m).stage_z_m - z0_m
    for i in range(u.size - 1):
        y[i + 1] = plant.step(z0_m + u[i]).stage_z_m - z0_m
    return y
