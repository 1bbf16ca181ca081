"""The instrument's probe side: the detector's noise floor, the amplitude ADC, the
sample's and scanner's geometry under the tip, and the presets (afmsim.instrument)."""

import math

import numpy as np
from scipy import signal

from afmsim import flat

FAR_Z = 9.0e-6  # the sample 1 um below the resting tip: free oscillation
FS = 7e6  # the demodulators' sample rate of the default probe (20 a drive cycle), Hz


def _burst(plant_cls, n, **probe):
    """n detected deflection samples of a free lever (drive off unless given)."""
    plant = plant_cls(sample=flat(), probe={"free_amplitude": 0, "burst_samples": n, **probe})
    plant.reset(FAR_Z)
    for _ in range(math.ceil(n / 1400)):
        plant.step(FAR_Z)
    t, z = plant.deflection_burst()
    assert len(z) == n
    return t, z


def _bands(z, nseg, bands):
    """Bartlett PSD (Hann, no overlap, nseg segments) averaged over each band; the
    relative standard deviation of each band's mean: sqrt(1.5 / (nseg M)) for M bins
    (the Hann window's noise bandwidth is 1.5 bins)."""
    f, p = signal.welch(z, fs=FS, window="hann", nperseg=len(z) // nseg, noverlap=0,
                        detrend="constant")
    out = []
    for lo, hi in bands:
        sel = (f >= lo) & (f < hi)
        out.append((f[sel], p[sel].mean(), math.sqrt(1.5 / (nseg * sel.sum()))))
    return out


def test_detector_noise_white_floor(plant_cls):
    """With the drive and the thermal noise off the detected deflection is the detector's
    floor: its one-sided PSD is density^2 at every frequency up to half the rate."""
    d = 2e-13
    _, z = _burst(plant_cls, 2**18, detector_noise_density=d, seed=5)
    for f, p, rel in _bands(z, 16, [(2e4, 2e5), (2e5, 1e6), (1e6, 3.4e6)]):
        assert abs(p / d**2 - 1) < 5 * rel, (f[0], p / d**2, rel)
    assert abs(np.std(z) / (d * math.sqrt(FS / 2)) - 1) < 5 / math.sqrt(2 * len(z))


def test_detector_noise_one_over_f_corner(plant_cls):
    """With a corner fc the PSD is density^2 (1 + fc / f): 1/f below fc, white above. The
    corner fitted to the bands' excess over the white floor (weighted least squares) is fc
    within 5 sigma of the fit and the 1/f shaping's ripple (0.2 dB, 4.7 %: afm_instrument.c);
    each band within its own 5 sigma and the ripple."""
    d, fc = 1e-13, 5e3
    _, z = _burst(plant_cls, 2**20, detector_noise_density=d, detector_noise_corner=fc)
    edges = fc * 2.0 ** np.arange(-4, 5)
    num = den = 0.0
    for f, p, rel in _bands(z, 32, list(zip(edges[:-1], edges[1:], strict=True))):
        want, m = np.mean(1 + fc / f), np.mean(1 / f)
        ripple = 0.047 * (want - 1) / want
        assert abs(p / d**2 / want - 1) < 5 * rel + ripple, (f[0], p / d**2, want, rel)
        w = 1 / (rel * want) ** 2  # the band's excess p / d^2 - 1 has std rel * want
        num += w * (p / d**2 - 1) * m
        den += w * m * m
    fit, sigma = num / den, 1 / math.sqrt(den)
    assert abs(fit / fc - 1) < 5 * sigma / fc + 0.047, (fit, sigma)


def test_detector_noise_spares_the_motion_and_the_thermal_stream(plant_cls):
    """The floor is added to what the detector reads, not to the lever: with thermal noise
    on, the deflection (the lever's motion) is the same bit for bit with and without it,
    while the burst and the demodulators see it; the same seed gives the same numbers."""
    runs = []
    for dens in (0.0, 1e-12, 1e-12):
        plant = plant_cls(sample=flat(), probe={"temperature": 300, "seed": 9,
                                                 "detector_noise_density": dens})
        plant.reset(FAR_Z)
        ms = [plant.step(FAR_Z) for _ in range(20)]
        runs.append((np.array([m.deflection_m for m in ms]),
                     np.array([m.lockin_amplitude_m for m in ms]), plant.deflection_burst()[1]))
    (z0, a0, b0), (z1, a1, b1), (z2, a2, b2) = runs
    assert np.array_equal(z0, z1)
    assert not np.array_equal(a0, a1) and not np.array_equal(b0, b1)
    assert np.array_equal(a1, a2) and np.array_equal(b1, b2)


def _lockin_enbw(order, bandwidth, fs):
    """The lock-in low-pass' equivalent noise bandwidth (one-sided, Hz, DC gain 1): fs / 2
    times the sum of its squared impulse response. The filter: order equal sections
    y += alpha (x - y) at fs, each of corner bandwidth / sqrt(2^(1/order) - 1)."""
    fcs = bandwidth / math.sqrt(2 ** (1 / order) - 1)
    alpha = -math.expm1(-2 * math.pi * fcs / fs)
    h = np.zeros(int(40 * fs / fcs))
    h[0] = 1.0
    for _ in range(order):
        h = signal.lfilter([alpha], [1, alpha - 1], h)
    assert abs(h.sum() - 1) < 1e-9  # the response has decayed within the record
    return fs / 2 * float(np.sum(h**2))


def test_lockin_amplitude_noise_from_the_floor_and_the_enbw(plant_cls):
    """Driven free at resonance, the lock-in amplitude's noise is the detector floor's in
    phase with the drive: std = density sqrt(2 ENBW) (the mixing halves the density's
    square, the amplitude doubles X). Samples a servo period apart are independent (the
    filter's response lasts about 20 us), so the std's relative error is 1/sqrt(2 n)."""
    d = 5e-13
    plant = plant_cls(sample=flat(), probe={"detector_noise_density": d})
    plant.reset(FAR_Z)
    for _ in range(50):  # ring-up: Q / (pi f0) = 0.4 ms
        plant.step(FAR_Z)
    amp = np.array([plant.step(FAR_Z).lockin_amplitude_m for _ in range(1500)])
    want = d * math.sqrt(2 * _lockin_enbw(3, 10e3, FS))
    assert abs(np.std(amp) / want - 1) < 5 / math.sqrt(2 * len(amp)), (np.std(amp), want)
    assert abs(np.mean(amp) / 52e-9 - 1) < 1e-3
