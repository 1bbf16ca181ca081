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


# the default plant's probe (models/afm.xml), for the independent integrations below
F0, K, Q, A_FREE = 350e3, 42.0, 436.0, 52e-9
R, H, A0 = 7e-9, 1e-19, 0.165e-9
E_STAR = 1.0 / ((1 - 0.28**2) / 130e9 + (1 - 0.17**2) / 70e9)
W0 = 2 * math.pi * F0
MASS = K / W0**2
F_DRIVE = K * A_FREE / Q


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
    f0, k, q, r, h, a0, estar, w, m, f_drive = F0, K, Q, R, H, A0, E_STAR, W0, MASS, F_DRIVE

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


def _scipy_kv_dissipation(gap0, eta, cycles=2400, tail=200):
    """Energy per cycle taken by a Kelvin-Voigt DMT contact, from an independent
    DOP853 integration that carries the dissipated energy as a third state."""
    f0, k, q, r, h, a0, estar, w, m, f_drive = F0, K, Q, R, H, A0, E_STAR, W0, MASS, F_DRIVE

    def rhs(t, y):
        d, ddot = gap0 + y[0], y[1]
        if d > a0:
            f, p = -h * r / (6 * d * d), 0.0
        else:
            delta = a0 - d
            fv = -eta * math.sqrt(r * delta) * ddot
            f = -h * r / (6 * a0 * a0) + 4 / 3 * estar * math.sqrt(r) * delta**1.5 + fv
            p = -fv * ddot
        return [y[1], (-k * y[0] - m * w / q * y[1] + f_drive * math.cos(w * t) + f) / m, p]

    period = 1 / f0
    t1 = (cycles - tail) * period
    sol = solve_ivp(rhs, (0, cycles * period), [0.0, 0.0, 0.0], method="DOP853", rtol=1e-11,
                    atol=[1e-22, 1e-16, 1e-30], t_eval=[t1, cycles * period],
                    max_step=period / 40)
    return (sol.y[2][1] - sol.y[2][0]) / tail


def test_viscous_dissipation_matches_scipy(plant_cls):
    """The dissipated power eta sqrt(R delta) ddot^2 switches on as sqrt(delta) at
    contact. RK4's weights on the pieces that start or end there converge only as
    h^1.5 (measured: -1.8 %, -0.8 %, -0.3 % at 100, 200, 400 steps per cycle); the
    contact integrator weighs them by a rule exact for sqrt(s) (a + b s): -0.16 %,
    -0.05 %, -0.01 % on the grid of fine steps, -0.29 %, -0.33 %, -0.06 % with the
    contact's pieces laid out from its onset. The test allows 0.5 %."""
    eta, gap0 = 20.0, 40e-9
    plant = plant_cls(sample=flat(), probe={"viscosity": eta})
    m = run(plant, 10e-6 - gap0, 35)
    expected = _scipy_kv_dissipation(gap0, eta)
    assert expected > 0
    assert abs(m.dissipated_energy_j / expected - 1) < 0.005


def test_jkr_loop_energy_per_cycle():
    """JKR dissipates the area of its hysteresis loop once per tapping cycle: compare
    with an independent quadrature of the analytic JKR curve."""
    from scipy.integrate import quad

    from afmsim import Plant

    r, h, a0 = 7e-9, 1e-19, 0.165e-9
    e = 1.0 / ((1 - 0.28**2) / 130e9 + (1 - 0.17**2) / 70e9)
    w = h / (12 * math.pi * a0**2)
    c = math.sqrt(2 * math.pi * w / e)
    a_c = (math.pi * w * r * r / (8 * e)) ** (1 / 3)  # pull-off under fixed grips
    a_0 = (2 * math.pi * w * r * r / e) ** (1 / 3)    # contact radius at delta = 0

    def integrand(a):  # F(a) d(delta)/da
        f = 4 * e * a**3 / (3 * r) - math.sqrt(8 * math.pi * w * e * a**3)
        return f * (2 * a / r - 0.5 * c / math.sqrt(a))

    loop = -quad(integrand, a_c, a_0, epsabs=0, epsrel=1e-12)[0]
    plant = Plant(sample=flat(), probe={"force_model": "jkr"})
    m = run(plant, 10e-6 - 40e-9, 30)
    assert m.peak_force_n > 0
    assert abs(m.dissipated_energy_j / loop - 1) < 1e-6
