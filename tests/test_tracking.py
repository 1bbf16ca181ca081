"""Stage tracking experiments on the simulated plant (paper Section VI-A)."""

import numpy as np
import pytest

from afmsim import control
from afmsim import experiments as ex
from afmsim.design import Z0_M, design_for_stage


@pytest.fixture(scope="module")
def setup():
    from afmsim import Plant

    plant = Plant()
    return plant, design_for_stage(plant)


def limits(plant):
    return tuple(t - Z0_M for t in plant.travel_m["stage_z"])


def overshoot(r, n):
    """Largest excursion past the 100 nm square wave's level after an edge, in the last
    period, as a fraction of the step."""
    y = r.position_m[-n:]
    h = n // 2
    return max(np.max(y[:h]) - 50e-9, -50e-9 - np.min(y[h:])) / 100e-9


def test_designed_filters_are_valid_and_regeneration_below_one(setup):
    plant, d = setup
    pi = control.pi_filter(d.kp, d.ki, d.g.dt)
    a = control.analyze(d.g, pi, d.q, d.b, period=5000, nq=d.nq, nb=d.nb)
    assert a.rc_stable
    assert d.q.dc_gain == pytest.approx(1, abs=1e-12)
    assert d.b.dc_gain == pytest.approx(1, abs=1e-6)
    # the performance PI keeps the margins it was tuned for on the identified stage
    assert a.gain_margin_pi >= 2 - 1e-3 and a.phase_margin_pi_deg >= 45 - 0.1
    # nq is q's own delay, nb the lag of b T read off its phase (4 samples of relative
    # degree of G, and a little more from the reflected zeros)
    assert d.nq == round(d.q_design.delay_samples) and 4 <= d.nb <= 6


@pytest.mark.parametrize("f_hz", [1.0, 7.0])
def test_rc_beats_pi_on_the_stage(setup, f_hz):
    """Against the performance PI (crossover about 130 Hz) an RC whose q ends at the
    stage's 80 Hz bandwidth can learn only the part of the edge error below 80 Hz:
    the RMS error falls period after period and ends below the PI's."""
    plant, d = setup
    n = int(round(1 / (f_hz * plant.servo_period_s)))
    ref = ex.square_wave(f_hz, [100e-9] * 4, plant.servo_period_s)
    lo, hi = limits(plant)
    pi = ex.track(plant, d.controller(n, False, lo, hi), ref, n, "PI")
    rc = ex.track(plant, d.controller(n, True, lo, hi), ref, n, "PI+RC")
    e_pi, e_rc = pi.rms_per_period_m, rc.rms_per_period_m
    # no memory yet: identical until the advanced taps reach the first samples
    quiet = n - d.nq - d.nb
    assert np.array_equal(rc.error_m[:quiet], pi.error_m[:quiet])
    assert e_rc[2] < e_rc[1] < e_pi[1]         # falls period after period
    assert e_rc[-1] < e_pi[-1]                 # and ends below the PI's


def test_q_and_its_advance_designed_together_do_not_overshoot(setup):
    """The 1 Hz 100 nm square wave with the conservative PI (which itself does not
    overshoot, so what overshoots is the RC): with nq equal to q's delay the RC's
    overshoot after the first period stays below 5 % of the step; the same q run 19
    samples early (nq = 7, the paper's value, against a delay of 26) overshoots by
    more than 15 % (21 % measured)."""
    plant, _ = setup
    d = design_for_stage(plant, pi_rule="conservative")
    n = int(round(1 / plant.servo_period_s))
    ref = ex.square_wave(1.0, [100e-9] * 3, plant.servo_period_s)
    lo, hi = limits(plant)
    pi = ex.track(plant, d.controller(n, False, lo, hi), ref, n, "PI")
    rc = ex.track(plant, d.controller(n, True, lo, hi), ref, n, "PI+RC")
    early = ex.track(plant, d.with_advances(7, d.nb).controller(n, True, lo, hi), ref, n,
                     "PI+RC, nq = 7")
    assert d.nq == 26
    assert overshoot(pi, n) < 0.005
    assert overshoot(rc, n) < 0.05
    assert overshoot(early, n) > 0.15
    assert rc.rms_per_period_m[-1] < 0.4 * pi.rms_per_period_m[-1]


def test_amplitude_drop_transient_dies_out(setup):
    """80 nm -> 5 nm: the remembered 80 nm correction overshoots for a line or two
    (above the PI's error), then dies out below it."""
    plant, d = setup
    n = int(round(1 / plant.servo_period_s))
    ref = ex.square_wave(1.0, [80e-9] * 2 + [5e-9] * 4, plant.servo_period_s)
    lo, hi = limits(plant)
    pi = ex.track(plant, d.controller(n, False, lo, hi), ref, n, "PI")
    rc = ex.track(plant, d.controller(n, True, lo, hi), ref, n, "PI+RC")
    e_pi, e_rc = pi.rms_per_period_m, rc.rms_per_period_m
    assert e_rc[2] > e_pi[2]                   # the overshoot after the drop
    assert e_rc[-1] < e_pi[-1]                 # gone within a few periods
    assert np.all(np.isfinite(rc.command_m))
