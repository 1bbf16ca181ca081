"""The compiled closed loop (afmsim.loop, afm_loop.c) against the Python loop over
Plant.step: the same numbers, bit for bit, and the same errors at the same tick."""

import warnings

import numpy as np
import pytest

from afmsim import Plant, loop
from afmsim import experiments as ex
from afmsim.design import Z0_M, design_for_stage
from afmsim.raster import ScanConfig, operating_point
from afmsim.scan import scan


@pytest.fixture(scope="module")
def plant_design():
    plant = Plant()
    return plant, design_for_stage(plant)


@pytest.mark.parametrize("rc", [False, True], ids=["PI", "PI+RC"])
def test_compiled_scan_is_the_python_scan_bit_for_bit(plant_design, rc):
    plant, d = plant_design
    cfg = ScanConfig(lines=2, rc=rc)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the contact-law warning, the same for both
        a = scan(plant, cfg, design=d, compiled=False)
        b = scan(plant, cfg, design=d, compiled=True)
    for part in ("trace", "retrace", "profile"):
        for k, v in getattr(a, part).items():
            assert np.array_equal(v, getattr(b, part)[k], equal_nan=True), (part, k)
    assert a.summary == b.summary and a.engage == b.engage


def _controller(plant, d, cfg):
    n, a_set, z0 = operating_point(plant, cfg)
    lo, hi = plant.travel_m["stage_z"]
    return d.controller(n, False, z0 - hi, z0 - lo), a_set, z0


def test_a_command_beyond_travel_stops_both_loops_at_the_same_tick(plant_design):
    """A scanner command beyond its travel at tick 7: both raise Plant.step's error
    there, with the plant 7 ticks on."""
    _, d = plant_design
    cfg = ScanConfig()
    x = np.zeros(12)
    y = np.zeros(12)
    states = []
    for compiled in (False, True):
        plant = Plant()
        x[7] = plant.travel_m["scanner_x"][1] * 2
        ctrl, a_set, z0 = _controller(plant, d, cfg)
        plant.reset(z0)
        amp = plant.measure().lockin_amplitude_m
        with pytest.raises(ValueError, match="scanner_x command .* is beyond its travel"):
            if compiled:
                loop.run_line(plant, ctrl, a_set, z0, amp, x, y)
            else:
                for i in range(len(x)):
                    m = plant.step(z0 - ctrl.update(a_set - amp), x[i], y[i])
                    amp = m.lockin_amplitude_m
        states.append((plant.data.time, plant.get_state().tobytes(), ctrl.rc_output))
    assert states[0] == states[1]
    assert abs(states[0][0] - 7 * plant.servo_period_s) < 1e-12


def test_run_line_refuses_mismatched_commands(plant_design):
    plant, d = plant_design
    ctrl, a_set, z0 = _controller(plant, d, ScanConfig())
    with pytest.raises(ValueError, match="y_m has 2 commands for 3 ticks"):
        loop.run_line(plant, ctrl, a_set, z0, 0.0, np.zeros(3), np.zeros(2))


def test_compiled_tracking_is_the_python_tracking_bit_for_bit(plant_design):
    """Two periods of the paper's tracking run with the RC (1200 ticks: three calls of
    500, 500 and 200 ticks in C)."""
    _, d = plant_design
    period = 600
    t = np.arange(2 * period)
    ref = 0.5e-6 * np.sin(2 * np.pi * t / period)
    runs = []
    for compiled in (False, True):
        plant = Plant()
        lo, hi = (v - Z0_M for v in plant.travel_m["stage_z"])
        ctrl = d.controller(period, True, lo, hi)
        runs.append(ex.track(plant, ctrl, ref, period, "rc", compiled=compiled))
    a, b = runs
    assert np.array_equal(a.position_m, b.position_m)
    assert np.array_equal(a.command_m, b.command_m)
    assert np.abs(a.position_m).max() > 0.4e-6  # it did track
