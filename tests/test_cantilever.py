"""Free cantilever: resonance, Q, amplitude, higher eigenmodes, thermal noise."""

import ctypes
import math
from decimal import Decimal, localcontext

import numpy as np
import pytest
from scipy import stats

from afmsim import _native, flat

FAR_Z = 9.0e-6  # the sample 1 um below the resting tip: free oscillation


def test_free_amplitude_and_phase_at_resonance(plant_cls):
    plant = plant_cls(sample=flat())
    plant.reset(FAR_Z)
    for _ in range(40):  # 8 ms = 20 amplitude time constants (2Q/w0 = 0.40 ms)
        m = plant.step(FAR_Z)
    assert abs(m.lockin_amplitude_m / 52e-9 - 1) < 0.005
    assert abs(m.rms_amplitude_m / 52e-9 - 1) < 0.005
    assert abs(math.degrees(m.lockin_phase_rad) + 90) < 0.05


def test_ring_down_gives_f0_and_q(plant_cls):
    """Switch the drive off in steady state; the lock-in keeps its reference at f0.

    The amplitude decays as exp(-t w0 / 2Q) and the phase drifts at the damped
    frequency minus the reference frequency.
    """
    plant = plant_cls(sample=flat())
    plant.reset(FAR_Z)
    for _ in range(40):
        plant.step(FAR_Z)
    plant.set_drive(force_n=0.0)
    t, amp, ph = [], [], []
    for _ in range(12):
        m = plant.step(FAR_Z)
        t.append(m.time_s)
        amp.append(m.lockin_amplitude_m)
        ph.append(m.lockin_phase_rad)
    t, amp, ph = np.array(t[2:]), np.array(amp[2:]), np.unwrap(ph[2:])
    decay = -np.polyfit(t, np.log(amp), 1)[0]
    drift = np.polyfit(t, ph, 1)[0]
    w_ref = 2 * math.pi * 350e3
    w_damped = w_ref + drift
    # w_d = w0 sqrt(1 - 1/(4 Q^2)), decay = w0 / (2 Q)
    w0 = math.sqrt(w_damped**2 + decay**2)
    q = w0 / (2 * decay)
    assert abs(w0 / w_ref - 1) < 1e-4
    assert abs(q / 436 - 1) < 0.005


def _complex_response(plant, f_hz, settle_ticks):
    plant.reset(FAR_Z)
    plant.set_drive(frequency_hz=f_hz)
    for _ in range(settle_ticks):
        m = plant.step(FAR_Z)
    force = float(plant.config["k"]) * float(plant.config["free_amplitude"]) / float(
        plant.config["q"]
    )
    return m.lockin_amplitude_m / force * np.exp(1j * m.lockin_phase_rad)


def test_higher_mode_frequency_ratios(plant_cls):
    """Drive each higher mode; for one mode 1/H = k - m w^2 + i c w, so Re(1/H) is
    linear in w^2 and its zero is the mode's frequency."""
    plant = plant_cls(
        sample=flat(),
        probe={"nmodes": 3, "mode_q": "50 50", "mode_drive_ratios": "1 1", "q": 50,
               "substeps_per_cycle": 8, "lockin_bandwidth": 50e3, "servo_period": 4e-5},
    )
    f0 = 350e3
    for ratio in (6.2669, 17.5475):
        pts = []
        for f in (ratio * f0 * 0.99, ratio * f0 * 1.01):
            pts.append((f, (1 / _complex_response(plant, f, 5)).real))
        (fa, ra), (fb, rb) = pts
        w2 = fa**2 + (0 - ra) * (fb**2 - fa**2) / (rb - ra)
        assert abs(math.sqrt(w2) / f0 / ratio - 1) < 0.005


def test_thermal_equipartition(plant_cls):
    """k <z^2> = k_B T. Q = 10 gives a 9 us correlation time, so the 20000 samples,
    50 us apart, are independent: the relative standard error of <z^2> is
    sqrt(2 / 20000) = 1 %; the test allows 4 of them."""
    kb, temp, k = 1.380649e-23, 300.0, 42.0
    plant = plant_cls(
        sample=flat(),
        probe={"temperature": temp, "free_amplitude": 0.0, "q": 10, "seed": 7,
               "servo_period": 4e-5},
    )
    plant.reset(FAR_Z)
    z = np.empty(20000)
    for i in range(len(z)):
        z[i] = plant.step(FAR_Z).deflection_m
    ratio = k * np.mean(z[100:] ** 2) / (kb * temp)
    assert abs(ratio - 1) < 0.04


def test_thermal_noise_is_seeded(plant_cls):
    a = plant_cls(sample=flat(), probe={"temperature": 300.0, "seed": 3})
    b = plant_cls(sample=flat(), probe={"temperature": 300.0, "seed": 3})
    c = plant_cls(sample=flat(), probe={"temperature": 300.0, "seed": 4})
    za = [a.step(FAR_Z).deflection_m for _ in range(5)]
    zb = [b.step(FAR_Z).deflection_m for _ in range(5)]
    zc = [c.step(FAR_Z).deflection_m for _ in range(5)]
    assert za == zb and za != zc


def _normals(seed, counter, n):
    """n of the plugin's counter-based standard normals and the counter after them."""
    lib = _native.load_plugin()
    f = lib.afm_normal_fill
    f.restype = None
    f.argtypes = [ctypes.c_uint64, ctypes.POINTER(ctypes.c_uint64), ctypes.c_int,
                  ctypes.POINTER(ctypes.c_double)]
    ctr = ctypes.c_uint64(counter)
    z = np.empty(n)
    f(seed, ctypes.byref(ctr), n, z.ctypes.data_as(ctypes.POINTER(ctypes.c_double)))
    return z, ctr.value


def test_thermal_normals_are_standard_normal():
    """The thermal increments' normals (a ziggurat of 256 layers, afm_noise.c) against
    N(0, 1) on 2^24 draws of a fixed seed: 512 equiprobable bins (a chi-square test;
    each bin's count has a statistical error of 0.6 %, and a wrong layer or wedge
    moves it by far more), and the tail beyond the base layer's edge
    r = 3.654, drawn by another path, with its count within 5 Poisson standard
    deviations and its mean excess within 5 of its standard errors (the exponential
    tail's mean excess is 1 / r nearly; computed here exactly from scipy's normal)."""
    n = 1 << 24
    z, ctr = _normals(11, 0, n)
    assert n <= ctr < 1.05 * n  # one 64-bit word a draw but for the wedges and the tail
    edges = stats.norm.ppf(np.linspace(0, 1, 513))
    counts = np.histogram(z, edges)[0]
    assert stats.chisquare(counts).pvalue > 1e-3
    r = 3.6541528853610088
    tail = np.abs(z[np.abs(z) > r]) - r
    expected = 2 * n * stats.norm.sf(r)
    assert abs(tail.size - expected) < 5 * math.sqrt(expected)
    dist = stats.truncnorm(r, np.inf)
    assert abs(tail.mean() - (dist.mean() - r)) < 5 * dist.std() / math.sqrt(tail.size)


def test_thermal_normals_are_a_function_of_seed_and_counter():
    """Draws resumed from a counter continue the same sequence; another seed gives
    another one."""
    z, ctr = _normals(3, 100, 1000)
    head, mid = _normals(3, 100, 400)
    tail, end = _normals(3, mid, 600)
    assert np.array_equal(z, np.concatenate([head, tail])) and end == ctr
    other, _ = _normals(4, 100, 1000)
    assert not np.any(other == z)


def _sin_cos_exp_50_digits(x: float) -> tuple[Decimal, Decimal, Decimal]:
    """sin, cos and exp of the double x to 50 digits (their Taylor series, |x| < 0.1)."""
    with localcontext() as ctx:
        ctx.prec = 50
        d = Decimal(x)
        s, c, term, n = Decimal(0), Decimal(0), Decimal(1), 0
        while n < 40:  # term = x^n / n!: 40 terms reach far below 1e-50 at |x| < 0.1
            if n % 2:
                s += term if n % 4 == 1 else -term
            else:
                c += term if n % 4 == 0 else -term
            n += 1
            term = term * d / n
        return s, c, d.exp()


def test_small_angle_sin_cos_and_exp_are_rounded_as_libm():
    """The propagators' sin, cos and exp (afm_sincos, afm_exp: Taylor polynomials for
    |x| <= 0.06 and 0.01, libm beyond) against 50-digit values: within 0.52 ulp, as a
    correctly rounded result (0.5) with the polynomial's own rounding, which enters
    only through its correction to the leading 1 or x (at most 1.8e-3 of it for sin and
    cos, 1e-2 for exp: a few ulp of it are below 0.02 ulp of the result), and truncation
    below 1e-19; libm's own exactly beyond."""
    lib = _native.load_plugin()
    sincos, exp_ = lib.afm_sincos, lib.afm_exp
    sincos.restype = None
    sincos.argtypes = [ctypes.c_double, ctypes.POINTER(ctypes.c_double),
                       ctypes.POINTER(ctypes.c_double)]
    exp_.restype = ctypes.c_double
    exp_.argtypes = [ctypes.c_double]
    s, c = ctypes.c_double(), ctypes.c_double()

    def ulps(got: float, want: Decimal) -> float:
        return float(abs(Decimal(got) - want)) / math.ulp(float(want))

    worst = [0.0, 0.0, 0.0]
    for x in np.r_[np.linspace(-0.06, 0.06, 2001), np.linspace(-0.01, 0.01, 2000)]:
        x = float(x)
        ws, wc, we = _sin_cos_exp_50_digits(x)
        sincos(x, ctypes.byref(s), ctypes.byref(c))
        errs = (ulps(s.value, ws) if x else float(s.value != 0.0), ulps(c.value, wc),
                ulps(exp_(x), we) if abs(x) <= 0.01 else 0.0)
        worst = [max(w, e) for w, e in zip(worst, errs, strict=True)]
    assert max(worst) <= 0.52, worst
    for x in (0.0601, -0.2, 1.3, 3.0):
        sincos(x, ctypes.byref(s), ctypes.byref(c))
        assert (s.value, c.value) == (math.sin(x), math.cos(x))
    for x in (0.0101, -0.5, 3.0):
        assert exp_(x) == math.exp(x)


def test_deflection_burst_is_the_raw_motion(plant_cls):
    """The burst holds the deflection at 20 samples per drive cycle; in free steady state
    it is the linear response A cos(w t + phi) with A = F Q / k (the 52 nm set)."""
    plant = plant_cls(sample=flat())
    plant.reset(FAR_Z)
    for _ in range(40):
        m = plant.step(FAR_Z)
    t, z = plant.deflection_burst()
    assert z[-1] == m.deflection_m and t[-1] == m.time_s
    assert np.allclose(np.diff(t), 1 / (20 * 350e3), rtol=1e-9)
    w = 2 * math.pi * 350e3
    c, s = np.linalg.lstsq(np.column_stack([np.cos(w * t), np.sin(w * t)]), z, rcond=None)[0]
    assert abs(math.hypot(c, s) / 52e-9 - 1) < 1e-6


@pytest.mark.parametrize("integrator", ["contact", "rk4-fixed"])
def test_thermal_equipartition_per_mode_at_coarse_steps(plant_cls, integrator):
    """Three modes at Q = 10, no drive, far from the sample, at coarse steps: rk4-fixed
    with 8 sub-steps per cycle of the third mode (6.1 MHz); the contact integrator with
    8 per drive cycle, each step 2.5 cycles of the third mode long (its shortest sample
    step). Each mode's k_n <q_n^2> = k_B T under both schedules: the thermal increments
    are the exact discretisation of each mode's Ornstein-Uhlenbeck process, so the step
    length does not bias them; the force held over each step that they replace put
    mode 3 (w3 h)^2 / 12 = 5 % low at rk4-fixed's steps (measured: 0.946). 20000 samples
    20 us apart (mode 1 decorrelates in 9 us): the relative standard error of a variance
    is about 1 %; the test allows 4 of them."""
    kb, temp, k = 1.380649e-23, 300.0, 42.0
    ratios = (1.0, 6.2669, 17.5475)
    plant = plant_cls(
        sample=flat(),
        probe={"temperature": temp, "free_amplitude": 0.0, "q": 10, "mode_q": "10 10",
               "nmodes": 3, "seed": 11, "servo_period": 2e-5, "substeps_per_cycle": 8,
               "coarse_ratio": 1, "integrator": integrator},
    )
    plant.reset(FAR_Z)
    q = np.empty((20000, 3))
    slots = plant.plugin_state_index("modal") + 2 * np.arange(3)
    for i in range(len(q)):
        plant.step(FAR_Z)
        q[i] = plant.data.plugin_state[slots]
    for n, ratio in enumerate(ratios):
        kn = k * ratio**2  # Euler-Bernoulli: k_n = k (f_n / f_1)^2
        assert abs(kn * np.mean(q[50:, n] ** 2) / (kb * temp) - 1) < 0.04, n


@pytest.mark.parametrize("nmodes", [1, 3])
def test_thermal_spectrum_is_the_sum_of_lorentzians(plant_cls, nmodes):
    """The deflection's power spectrum (no drive, far from the sample, Q = 10 on every
    mode) against the analytic one: the expected periodogram of the 1400-sample burst
    computed from the exact autocovariance, sum over modes of (k_B T / k_n) e^(-s t)
    (cos w_d t + s / w_d sin w_d t). Over each mode's half-power band the mean of 300
    periodograms agrees within 4 standard errors, 4 / sqrt(300 bins). Three modes: the
    burst samples 2.5 times per cycle of the third mode (the contact integrator's rule
    for its sample step), so every band is resolved in its 91 us; mode 3's lies below
    the Nyquist frequency, and what folds over it is in the expected periodogram, which
    is that of the samples."""
    kb, temp, k, f0, q = 1.380649e-23, 300.0, 42.0, 350e3, 10.0
    probe = {"temperature": temp, "free_amplitude": 0.0, "q": q, "seed": 5}
    if nmodes == 3:
        probe |= {"nmodes": 3, "mode_q": "10 10", "substeps_per_cycle": 20,
                  "coarse_ratio": 1}
    plant = plant_cls(sample=flat(), probe=probe)
    plant.reset(FAR_Z)
    for _ in range(3):
        plant.step(FAR_Z)
    windows, total = 300, None
    for _ in range(windows):  # each servo period's burst: independent windows
        plant.step(FAR_Z)
        t, z = plant.deflection_burst()
        dt, n = t[1] - t[0], len(z)
        p = np.abs(np.fft.rfft(z)) ** 2 * dt / n
        total = p if total is None else total + p
    measured = total / windows
    f = np.fft.rfftfreq(n, dt)
    lag = np.arange(n) * dt
    ratios = (1.0, 6.2669, 17.5475)[:nmodes]
    cov = np.zeros(n)
    for r in ratios:
        w = 2 * math.pi * f0 * r
        s, wd = w / (2 * q), w * math.sqrt(1 - 1 / (4 * q * q))
        cov += kb * temp / (k * r * r) * np.exp(-s * lag) * (np.cos(wd * lag)
                                                             + s / wd * np.sin(wd * lag))
    tri = cov * (1 - np.arange(n) / n)  # E[periodogram] = dt sum_|j|<n (1 - |j|/n) C_j e^-iwj
    expected = dt * (tri[0] + 2 * np.real(np.fft.rfft(tri) - tri[0]))
    for r in ratios:
        band = (f > f0 * r * (1 - 0.5 / q)) & (f < f0 * r * (1 + 0.5 / q))
        assert band.sum() >= 3, (r, band.sum())
        ratio = measured[band].mean() / expected[band].mean()
        assert abs(ratio - 1) < 4 / math.sqrt(windows * band.sum()), (r, ratio)
