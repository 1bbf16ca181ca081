"""Peak force and minimum gap located inside the integrator's steps (afm_hermite5_min),
not read at its stage evaluations."""

import ctypes
import math

import numpy as np

from afmsim import _native, flat

FREE_Z = 10e-6 - 100e-9  # the resting tip 100 nm above a flat sample: no contact


def _hermite5_min(e0, e1, h):
    lib = _native.load_plugin()
    f = lib.afm_hermite5_min
    f.restype = ctypes.c_double
    f.argtypes = [ctypes.POINTER(ctypes.c_double)] * 2 + [ctypes.c_double,
                                                         ctypes.POINTER(ctypes.c_double)]
    s = ctypes.c_double()
    g = f((ctypes.c_double * 3)(*e0), (ctypes.c_double * 3)(*e1), h, ctypes.byref(s))
    return g, s.value


def test_quintic_locates_the_minimum_of_a_damped_oscillation():
    """g(t) = d + A e^(-t/tau) cos(w t) has its minimum near t = pi / w. From the values,
    rates and second derivatives at the ends of a step of T/20 or T/100 around it, the
    quintic's minimum matches the exact one within its remainder bound
    max|g^(6)| h^6 max(s^3 (1 - s)^3) / 6! = A (w h)^6 / (720 * 64): 2e-8 A at T/20."""
    w, amp, d, tau = 2 * math.pi * 350e3, 50e-9, 60e-9, 4e-4

    def g(t):
        e = math.exp(-t / tau)
        c, s = math.cos(w * t), math.sin(w * t)
        return (d + amp * e * c, amp * e * (-c / tau - w * s),
                amp * e * ((1 / tau**2 - w * w) * c + 2 * w / tau * s))

    t_exact = np.linspace(math.pi / w - 1e-8, math.pi / w + 1e-8, 200001)
    exact = min(g(t)[0] for t in t_exact)
    period = 2 * math.pi / w
    for n in (20, 100):
        h = period / n
        for frac in (0.1, 0.25, 0.5, 0.75, 0.93):  # where the minimum falls in the step
            t0 = math.pi / w - frac * h
            gm, s = _hermite5_min(g(t0), g(t0 + h), h)
            assert 0 < s < 1
            sampled = min(g(t0)[0], g(t0 + h / 2)[0], g(t0 + h)[0])  # the stages
            bound = amp * (w * h) ** 6 / (720 * 64)
            assert abs(gm - exact) < bound + 1e-18, (n, frac, gm - exact, bound)
            if n == 20 and frac in (0.25, 0.75):  # midway between stages
                assert sampled - exact > 2e-3 * amp  # what the stages alone would read


def test_minimum_gap_of_free_oscillation_is_the_swing(plant_cls):
    """100 nm above the sample, the tip swings freely (the attraction moves it by about
    1e-15 m): its smallest gap is the resting gap less the amplitude. With the coarse
    step at T/10, the swing's bottom (drive phase 270 deg at resonance) falls midway
    between two stage evaluations: read there it would be A (1 - cos 18 deg) = 2.5 nm,
    5 %, too large."""
    plant = plant_cls(sample=flat(), probe={"substeps_per_cycle": 40, "coarse_ratio": 4})
    plant.reset(FREE_Z)
    for _ in range(40):
        m = plant.step(FREE_Z)
    expected = (10e-6 - m.stage_z_m) - m.lockin_amplitude_m  # resting gap less the swing
    assert abs(m.min_gap_m / expected - 1) < 1e-3, (m.min_gap_m, expected)


def test_peak_force_of_free_oscillation_is_the_attraction_at_the_top_of_the_swing(
        plant_cls):
    """100 nm above the sample no force is repulsive: the largest (least attractive)
    force is -HR / 6 d^2 at the largest gap d, the resting gap plus the amplitude,
    located inside the step that holds the top of the swing. With the coarse step at
    T/10 the top (drive phase 90 deg at resonance) falls midway between two stage
    evaluations: read there the force is 3.4 % too attractive (measured: the stages'
    reading before the top was located; now 4e-5)."""
    r, h = 7e-9, 1e-19
    plant = plant_cls(sample=flat(), probe={"substeps_per_cycle": 40, "coarse_ratio": 4})
    plant.reset(FREE_Z)
    for _ in range(40):
        m = plant.step(FREE_Z)
    top = (10e-6 - m.stage_z_m) + m.lockin_amplitude_m
    assert abs(m.peak_force_n / (-h * r / (6 * top * top)) - 1) < 1e-3


def test_peak_force_is_the_force_law_at_the_smallest_gap(plant_cls):
    """Without viscosity the DMT force is largest at the smallest gap: the reported
    peak is the law at the reported minimum, both located inside the same step."""
    r, h, a0 = 7e-9, 1e-19, 0.165e-9
    estar = 1.0 / ((1 - 0.28**2) / 130e9 + (1 - 0.17**2) / 70e9)
    plant = plant_cls(sample=flat())
    z = 10e-6 - 50e-9
    plant.reset(z)
    for _ in range(40):
        m = plant.step(z)
    d = m.min_gap_m
    assert d < a0  # in contact
    law = -h * r / (6 * a0 * a0) + 4 / 3 * estar * math.sqrt(r) * (a0 - d) ** 1.5
    assert abs(m.peak_force_n / law - 1) < 1e-9
