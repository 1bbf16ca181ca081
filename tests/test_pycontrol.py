"""afmsim's stage, filters and loop as python-control objects: the same frequency
responses as afmsim's own evaluation."""

import numpy as np
import pytest

from afmsim import Plant, control
from afmsim.design import design_for_stage


@pytest.fixture(scope="module")
def design():
    return design_for_stage(Plant())


def _at(sys, f_hz, dt):
    return np.ravel(sys(np.exp(2j * np.pi * f_hz * dt)))


def test_filters_and_stage_as_transfer_functions(design):
    """G (as identified), PI, q and b: coefficient for coefficient the same polynomials,
    so the responses agree to rounding (1e-12)."""
    d = design
    f = np.geomspace(0.1, 0.499 / d.g.dt, 200)
    pi = control.pi_filter(d.kp, d.ki, d.g.dt)
    for flt in (d.g, pi, d.q, d.b):
        tf = flt.to_control()
        assert tf.dt == flt.dt
        h = _at(tf, f, flt.dt)
        assert np.max(np.abs(h / flt.frequency_response(f) - 1)) < 1e-12, flt.name


def test_identified_model_to_control():
    from afmsim import sysid

    m = sysid.IdentifiedModel(np.array([0.0, 0.2, 0.1]), np.array([1.0, -1.2, 0.5]), 2e-4)
    f = np.geomspace(1, 2400, 50)
    h = _at(m.to_control(), f, m.dt)
    assert np.max(np.abs(h / m.frequency_response(f) - 1)) < 1e-12


def test_loop_functions_match_analyze(design):
    """L, S and T with and without the RC (period 100 samples) against control.analyze
    on its own grid: 1e-12."""
    d = design
    pi = control.pi_filter(d.kp, d.ki, d.g.dt)
    period = 100
    sys = control.loop_to_control(d.g, pi, d.q, d.b, period, d.nq, d.nb)
    a = control.analyze(d.g, pi, d.q, d.b, period, d.nq, d.nb, npoints=4000)
    idx = np.arange(5, 4000, 97)
    f = a.f_hz[idx]
    expected = {"L_pi": a.loop_pi, "S_pi": a.sensitivity_pi, "T_pi": a.complementary_pi,
                "L_rc": a.loop_rc, "S_rc": a.sensitivity_rc, "T_rc": a.complementary_rc}
    for name, ref in expected.items():
        h = _at(sys[name], f, d.g.dt)
        assert np.max(np.abs(h / ref[idx] - 1)) < 1e-12, name


def test_margins_in_python_control_agree_with_afmsim(design):
    """python-control's margins of L_pi against afmsim's own (read off a dense grid)."""
    import control as pyc

    d = design
    pi = control.pi_filter(d.kp, d.ki, d.g.dt)
    gm, pm, _, _ = pyc.margin(control.loop_to_control(d.g, pi)["L_pi"])
    gm_a, pm_a = control.margins((d.g, pi))
    assert abs(gm / gm_a - 1) < 1e-4 and abs(pm - pm_a) < 0.01


def test_rc_needs_its_filters(design):
    d = design
    pi = control.pi_filter(d.kp, d.ki, d.g.dt)
    with pytest.raises(ValueError, match="the RC needs q, b and period"):
        control.loop_to_control(d.g, pi, d.q, None, 100)
