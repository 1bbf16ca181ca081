"""The contact integrator (the default) against rk4-fixed, the rule it replaced, where
each is converged, and where rk4-fixed is not: steps from the contact's own time scale,
split at the force law's kinks and jumps, higher modes carried exactly."""

import math

import mujoco
import numpy as np
import pytest

from afmsim import flat


def settle(plant, z, ticks=40):
    plant.reset(z)
    for _ in range(ticks):
        m = plant.step(z)
    return m


def test_phase_does_not_depend_on_where_the_contact_falls_between_steps(plant_cls):
    """DMT at a 15 nm gap, driven 100 Hz below f0, so that the contact drifts slowly
    along the grid of fine steps. rk4-fixed steps across the contact's kink (the
    attraction's slope HR / 3 a0^3 = 52 N/m meets none at d = a0): its phase moves by
    0.29 deg between 100 and 120 fine steps per cycle (with 100, the contact keeps
    nearly the same place between steps for 33 cycles at a time). The contact
    integrator ends a step at the kink: at each grid the phase is within 0.01 deg of
    its value at 1000 steps per cycle (measured: 0.008 and 0.001), so the two agree
    within 0.02 deg (measured: 0.008), and the amplitudes within 2e-5 (6e-6)."""
    z = 10e-6 - 15e-9
    probe = {"drive_frequency": 349.9e3}

    def run(**kw):
        return settle(plant_cls(sample=flat(), probe=probe | kw), z)

    a = run(substeps_per_cycle=100, coarse_ratio=5)
    b = run(substeps_per_cycle=120, coarse_ratio=6)
    assert abs(math.degrees(a.lockin_phase_rad - b.lockin_phase_rad)) < 0.02
    assert abs(a.lockin_amplitude_m / b.lockin_amplitude_m - 1) < 2e-5
    # the case is one where the grid matters: without the located kink it moves the phase
    fa = run(substeps_per_cycle=100, coarse_ratio=5, integrator="rk4-fixed")
    fb = run(substeps_per_cycle=120, coarse_ratio=6, integrator="rk4-fixed")
    assert abs(math.degrees(fa.lockin_phase_rad - fb.lockin_phase_rad)) > 0.1


def test_lennard_jones_tapping_stays_out_of_the_wall(plant_cls):
    """LJ's repulsion, -HR/6d^2 [1 - (a0/d)^6], stiffens as d^-9: at the 0.1 nm where a
    30 nm gap's tapping turns the tip it is 1e3 to 1e4 N/m, a rate sqrt(k / m) that
    RK4 at 100 steps per cycle does not hold (rk4-fixed drives the tip through the
    sample: gaps of -1 mm). The contact integrator shortens its steps to that rate
    (theta = 0.3 rad per piece). Against rk4-fixed at 2000 steps per cycle, which holds
    it without: amplitude within 1e-4, phase within 0.01 deg, mean force within 1 %
    (measured: 6e-9, 3e-5 deg, 4e-7); both turn the tip at 0.097 nm."""
    z = 10e-6 - 30e-9
    fast = settle(plant_cls(sample=flat(), probe={"force_model": "lj"}), z)
    fine = settle(plant_cls(sample=flat(), probe={
        "force_model": "lj", "integrator": "rk4-fixed", "substeps_per_cycle": 2000,
        "coarse_ratio": 100}), z)
    assert 0.0 < fine.min_gap_m < 0.165e-9 and fast.min_gap_m > 0.0
    assert abs(fast.lockin_amplitude_m / fine.lockin_amplitude_m - 1) < 1e-4
    assert abs(math.degrees(fast.lockin_phase_rad - fine.lockin_phase_rad)) < 0.01
    assert abs(fast.mean_force_n / fine.mean_force_n - 1) < 0.01


def modal_harmonics(plant, z, settle_ticks=40, samples=1000, harmonics=25):
    """Each mode's Fourier coefficients at harmonics 1..harmonics of the drive, fitted
    to its modal coordinate read after every MuJoCo step (the drive is off the step's
    seven cycles, so the samples strobe through the phase)."""
    m = settle(plant, z, settle_ticks)
    f = float(plant.config["drive_frequency"])
    adr = plant.plugin_state_index("modal") + 2 * np.arange(plant.nmodes)
    t, q = np.empty(samples), np.empty((samples, plant.nmodes))
    for j in range(samples):
        mujoco.mj_step(plant.model, plant.data)
        t[j], q[j] = plant.data.time, plant.data.plugin_state[adr]
    cols = [np.ones(samples)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(2 * math.pi * k * f * t), np.sin(2 * math.pi * k * f * t)]
    coef = np.linalg.lstsq(np.column_stack(cols), q, rcond=None)[0]
    return m, coef[1::2] + 1j * coef[2::2]  # (harmonic - 1, mode)


@pytest.mark.parametrize("model,gap", [("dmt", 30e-9), ("jkr", 45e-9)])
def test_three_modes_match_the_highest_mode_rule(plant_cls, model, gap):
    """Three modes in tapping on a flat sample: the contact integrator steps at 100 per
    drive cycle (200 for JKR, whose force jumps excite the higher modes) and carries
    modes 2 and 3 (6.3 and 17.5 f0) exactly between its steps; rk4-fixed at 400 per
    cycle of mode 3 (7019 per drive cycle) resolves them all. The lock-in within the
    accuracy targets (amplitude 1e-4, phase 0.05 deg, mean force 1 %), and each higher
    mode's largest harmonic (6 f0, 17 or 18 f0, 10 and 1.5 pm) within 1 % in amplitude
    and 1 deg in phase (measured, DMT: 3e-4 and 0.005 deg for mode 2, 1.6e-3 and 0.001
    deg for mode 3; JKR: 4e-4 and 0.62 deg, 1.2e-3 and 0.14 deg)."""
    z = 10e-6 - gap
    probe = {"nmodes": 3, "force_model": model, "drive_frequency": 349.9e3}
    m, c = modal_harmonics(plant_cls(sample=flat(), probe=probe), z)
    mr, cr = modal_harmonics(plant_cls(sample=flat(), probe=probe | {
        "integrator": "rk4-fixed", "substeps_per_cycle": 400}), z)
    assert abs(m.lockin_amplitude_m / mr.lockin_amplitude_m - 1) < 1e-4
    assert abs(math.degrees(m.lockin_phase_rad - mr.lockin_phase_rad)) < 0.05
    assert abs(m.mean_force_n / mr.mean_force_n - 1) < 0.01
    for mode in (1, 2):
        k = int(np.argmax(np.abs(cr[:, mode])))
        assert abs(abs(c[k, mode]) / abs(cr[k, mode]) - 1) < 0.01, (mode, k + 1)
        assert abs(math.degrees(np.angle(c[k, mode] / cr[k, mode]))) < 1.0, (mode, k + 1)


def test_jkr_pull_off_tolerances_do_not_grow_with_the_fine_step(plant_cls):
    """JKR's pull-off, approached by halving the time left to it down to a sixteenth of
    the event time scale, carries an error that grows as that last piece's length^3/2.
    The scale is the fine step, at most a hundredth of the cycle: at 40 fine steps per
    cycle on a flat sample at 30 nm the phase is within 0.05 deg of its value at 1000
    (measured: 1e-4 deg; 1.76 deg when the scale was the fine step itself), the
    amplitude within 1e-4 and the mean force within 1 % (3e-6, 3e-6)."""
    z = 10e-6 - 30e-9

    def run(**kw):
        return settle(plant_cls(sample=flat(), probe={"force_model": "jkr"} | kw), z)

    a = run(substeps_per_cycle=40, coarse_ratio=2)
    ref = run(substeps_per_cycle=1000, coarse_ratio=50)
    assert abs(math.degrees(a.lockin_phase_rad - ref.lockin_phase_rad)) < 0.05
    assert abs(a.lockin_amplitude_m / ref.lockin_amplitude_m - 1) < 1e-4
    assert abs(a.mean_force_n / ref.mean_force_n - 1) < 0.01


@pytest.mark.parametrize("model", ["hertz", "jkr"])
@pytest.mark.parametrize("gap,drive_hz", [(15e-9, 349.9e3), (50e-9, None)])
def test_peak_force_and_min_gap_within_a_thousandth(plant_cls, model, gap, drive_hz):
    """The peak force and the smallest gap of steady tapping on a flat sample within
    0.1 % of the plant at 1000 fine steps per cycle (issue 16's target). Driven 100 Hz
    below f0 at 15 nm, the contact drifts along the grid of fine steps and the tick's
    peak is the worst place it takes there; at 50 nm the contact is short, 3.6 % of the
    cycle. Contact pieces laid out from the onset, at least AFM_CONTACT_PIECES of them
    (measured, peak force: Hertz +0.015 % and -0.003 %, JKR -0.023 % and -0.041 %); on
    the fine grid, as before, Hertz +0.150 % and -0.168 %, JKR +0.145 % and -0.118 %
    (+0.89 % at 15 nm while JKR's jump-in could fall in a piece's last 64th)."""
    z = 10e-6 - gap
    probe = {"force_model": model} | ({"drive_frequency": drive_hz} if drive_hz else {})

    def run(**kw):
        return settle(plant_cls(sample=flat(), probe=probe | kw), z)

    m = run()
    ref = run(substeps_per_cycle=1000, coarse_ratio=50)
    assert abs(m.peak_force_n / ref.peak_force_n - 1) < 1e-3
    assert abs(m.min_gap_m / ref.min_gap_m - 1) < 1e-3


@pytest.mark.parametrize("model", ["hertz", "jkr"])
def test_steady_tapping_with_three_modes_is_periodic(plant_cls, model):
    """Tapping at 30 nm with three modes, driven at f0, settles on a motion periodic in
    the drive: mode 1 read at the end of each MuJoCo step (seven whole cycles apart)
    repeats within 0.1 pm (measured: 2e-6 pm, the transient's rest). A layout of pieces
    that changes with the state can instead sustain a slow oscillation of its own (one
    that let contact pieces run on past the demodulators' sample times did: 60 pm, the
    peak force 1.5 % high)."""
    z = 10e-6 - 30e-9
    plant = plant_cls(sample=flat(), probe={"force_model": model, "nmodes": 3})
    settle(plant, z, ticks=60)
    q = []
    for _ in range(100):
        mujoco.mj_step(plant.model, plant.data)
        q.append(plant.data.plugin_state[plant.plugin_state_index("modal")])
    assert np.ptp(q) < 1e-13


def test_restore_inside_a_contact_continues_bit_for_bit(plant_cls):
    """A state saved while the tip is inside a contact (a MuJoCo step ends there; driven
    100 Hz below f0, the contact drifts across the step ends) carries the contact's
    layout of pieces (its onset, origin and piece length): restored, the plant steps on
    to the same bits."""

    plant = plant_cls(sample=flat(), probe={"force_model": "hertz", "drive_frequency": 349.9e3})
    z = 10e-6 - 15e-9
    settle(plant, z, ticks=20)
    slot = plant.plugin_state_index("contact_on")
    for _ in range(200):
        mujoco.mj_step(plant.model, plant.data)
        if plant.data.plugin_state[slot] == 1.0:
            break
    assert plant.data.plugin_state[slot] == 1.0
    state = plant.get_state()
    a = [plant.step(z) for _ in range(5)]
    plant.set_state(state)
    b = [plant.step(z) for _ in range(5)]
    for ma, mb in zip(a, b, strict=True):
        assert ma.peak_force_n == mb.peak_force_n
        assert ma.min_gap_m == mb.min_gap_m
        assert ma.lockin_amplitude_m == mb.lockin_amplitude_m
