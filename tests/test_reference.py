"""The fast default against the MuJoCo-joint reference, and an independent scipy
integration of the same equations (tapping approach curve)."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from afmsim import flat

# RK4's frequency error at n steps per cycle is (2 pi / n)^4 / 120; at the resonance of
# a Q = 436 oscillator it shifts the phase by 2 Q times that: 0.12 deg at 48 steps, but
# 0.0007 deg at 200. The reference therefore runs at 200 steps per cycle here.
REF_SPC = 200


def run(plant, z, ticks):
    plant.reset(z)
    for _ in range(ticks):
        m = plant.step(z)
    return m


@pytest.mark.parametrize("z", [9.0e-6, 9.8815e-6], ids=["free", "tapping-on-grating"])
def test_fast_matches_reference(plant_cls, z):
    fast = run(plant_cls(), z, 40)
    ref = run(plant_cls(reference=True, reference_steps_per_cycle=REF_SPC), z, 40)
    assert abs(fast.lockin_amplitude_m / ref.lockin_amplitude_m - 1) < 1e-4
    assert abs(math.degrees(fast.lockin_phase_rad - ref.lockin_phase_rad)) < 0.05
    if z > 9.5e-6:
        assert fast.peak_force_n > 1e-9  # intermittent contact
        assert abs(fast.mean_force_n / ref.mean_force_n - 1) < 0.01


def _scipy_amplitude(gap0, cycles=2400, tail=200):
    """Point-mass cantilever with the DMT force, integrated by DOP853 at rtol 1e-11;
    first-harmonic amplitude over the last `tail` cycles."""
    f0, k, q, a_free = 350e3, 42.0, 436.0, 52e-9
    r, h, a0 = 7e-9, 1e-19, 0.165e-9
    estar = 1.0 / ((1 - 0.28**2) / 130e9 + (1 - 0.17**2) / 70e9)
    w = 2 * math.pi * f0
    m = k / w**2
    f_drive = k * a_free / q

    def force(d):
        if d > a0:
            return -h * r / (6 * d * d)
        return -h * r / (6 * a0 * a0) + 4 / 3 * estar * math.sqrt(r) * (a0 - d) ** 1.5

    def rhs(t, y):
        return [y[1], (-k * y[0] - m * w / q * y[1] + f_drive * math.cos(w * t)
                       + force(gap0 + y[0])) / m]

    period = 1 / f0
    t_end = cycles * period
    t_eval = np.linspace(t_end - tail * period, t_end, tail * 64, endpoint=False)
    sol = solve_ivp(rhs, (0, t_end), [0.0, 0.0], method="DOP853", rtol=1e-11, atol=1e-22,
                    t_eval=t_eval, max_step=period / 40)
    z = sol.y[0]
    c = 2 * np.mean(z * np.cos(w * t_eval))
    s = 2 * np.mean(z * np.sin(w * t_eval))
    return math.hypot(c, s)


@pytest.mark.parametrize("gap0", [45e-9, 30e-9, 15e-9])
def test_approach_curve_matches_scipy(plant_cls, gap0):
    """Amplitude against the resting tip-sample distance on a flat sample."""
    plant = plant_cls(sample=flat())
    z = 10e-6 - gap0
    m = run(plant, z, 35)  # 7 ms: 2450 cycles, as the scipy run
    assert abs(m.lockin_amplitude_m / _scipy_amplitude(gap0) - 1) < 0.005
