"""Stage tracking experiments on the simulated plant (paper Section VI-A)."""

import numpy as np
import pytest

from afmsim import control
from afmsim import experiments as ex


@pytest.fixture(scope="module")
def setup():
    from afmsim import Plant

    plant = Plant()
    return plant, ex.design_for_stage(plant)


def test_designed_filters_are_valid_and_regeneration_below_one(setup):
    plant, d = setup
    pi = control.pi_filter(d.kp, d.ki, d.g.dt)
    a = control.analyze(d.g, pi, d.q, d.b, period=5000, nq=d.nq, nb=d.nb)
    assert a.rc_stable
    assert d.q.dc_gain == pytest.approx(1, abs=1e-12)
    assert d.b.dc_gain == pytest.approx(1, abs=1e-6)


@pytest.mark.parametrize("f_hz", [1.0, 7.0])
def test_rc_beats_pi_on_the_stage(setup, f_hz):
    plant, d = setup
    n = int(round(1 / (f_hz * plant.servo_period_s)))
    ref = ex.square_wave(f_hz, [100e-9] * 4, plant.servo_period_s)
    lo, hi = (t - ex.Z0_M for t in plant.travel_m["stage_z"])
    pi = ex.track(plant, d.controller(n, False, lo, hi), ref, n, "PI")
    rc = ex.track(plant, d.controller(n, True, lo, hi), ref, n, "PI+RC")
    e_pi, e_rc = pi.rms_per_period_m, rc.rms_per_period_m
    # no memory yet: identical until the advanced taps reach the first samples
    quiet = n - d.nq - d.nb
    assert np.array_equal(rc.error_m[:quiet], pi.error_m[:quiet])
    assert e_rc[2] < e_rc[1] < e_pi[1]         # falls period after period
    assert e_rc[-1] < 0.8 * e_pi[-1]           # and ends below the PI's


def test_amplitude_drop_transient_dies_out(setup):
    """80 nm -> 5 nm: the remembered 80 nm correction overshoots for a line or two
    (above the PI's error), then dies out below it."""
    plant, d = setup
    n = int(round(1 / plant.servo_period_s))
    ref = ex.square_wave(1.0, [80e-9] * 2 + [5e-9] * 4, plant.servo_period_s)
    lo, hi = (t - ex.Z0_M for t in plant.travel_m["stage_z"])
    pi = ex.track(plant, d.controller(n, False, lo, hi), ref, n, "PI")
    rc = ex.track(plant, d.controller(n, True, lo, hi), ref, n, "PI+RC")
    e_pi, e_rc = pi.rms_per_period_m, rc.rms_per_period_m
    assert e_rc[2] > e_pi[2]                   # the overshoot after the drop
    assert e_rc[-1] < e_pi[-1]                 # gone within a few periods
    assert np.all(np.isfinite(rc.command_m))
