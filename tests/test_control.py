"""Filters, PI, the repetitive controller and its analysis (paper Sections II and V)."""

import math

import numpy as np
import pytest
from scipy import signal

from afmsim import control as c

T = 2e-4
QD = c.design_q("fir", cutoff_hz=80.0, dt=T)  # q and its advance, designed together
NQ, NB = QD.nq, 4                               # nb: the stage's relative degree


def stage():
    """The paper's printed G(z) (Eq. 8), from the package data."""
    return c.paper_filters()["G_stage"]


@pytest.fixture(scope="module")
def design():
    g = stage()
    kp, ki = c.tune_pi(g, 15.0)
    pi = c.pi_filter(kp, ki, T)
    return g, kp, ki, pi, QD.q, c.design_b(g, pi)


def test_designed_filters_satisfy_the_regeneration_condition(design):
    g, kp, ki, pi, q, b = design
    a = c.analyze(g, pi, q, b, period=5000, nq=NQ, nb=NB)
    assert a.rc_stable and a.max_regeneration < 1
    assert abs(q.dc_gain - 1) < 1e-12 and abs(b.dc_gain - 1) < 1e-6
    assert a.gain_margin_pi > 2 and 30 < a.phase_margin_pi_deg < 180


def run_loop(g, ctrl, ref, rc_from=None):
    """The controller in closed loop with the discrete stage model, tick by tick."""
    sos = c.DiscreteFilter(g.num, g.den, T).sos()
    zi = np.zeros((len(sos), 2))
    y = 0.0
    out = np.empty(ref.size)
    for k, r in enumerate(ref):
        if rc_from is not None and k == rc_from:
            ctrl.set_rc(True)
        u = ctrl.update(r - y)
        yk, zi = signal.sosfilt(sos, [u], zi=zi)
        out[k] = y
        y = float(yk[0])
    return out


def square(n_periods, period, amp):
    k = np.arange(n_periods * period)
    return np.where((k % period) < period // 2, amp, -amp) * 0.5


@pytest.mark.parametrize("f_hz", [1.0, 7.0])
def test_rc_error_falls_period_after_period_and_beats_pi(design, f_hz):
    g, kp, ki, pi, q, b = design
    n = int(round(1 / (f_hz * T)))
    ref = square(8, n, 100e-9)
    pi_only = c.PIRC(kp, ki, T)
    rc = c.PIRC(kp, ki, T, q=q, b=b, period=n, nq=NQ, nb=NB, rc_enabled=True)
    e_pi = (ref - run_loop(g, pi_only, ref)).reshape(8, n)
    e_rc = (ref - run_loop(g, rc, ref)).reshape(8, n)
    rms_pi = np.sqrt(np.mean(e_pi**2, axis=1))
    rms_rc = np.sqrt(np.mean(e_rc**2, axis=1))
    # the memory acts from the second period on: the error falls, then settles where
    # the q filter stops the learning (the edges' harmonics above its cut-off remain)
    assert rms_rc[1] < rms_pi[1] and rms_rc[2] < rms_rc[1]
    assert abs(rms_rc[-1] / rms_rc[-2] - 1) < 0.01
    assert rms_rc[-1] < 0.7 * rms_pi[-1]


def test_rc_off_is_exactly_pi(design):
    g, kp, ki, pi, q, b = design
    n = 714
    ref = square(3, n, 100e-9)
    a = run_loop(g, c.PIRC(kp, ki, T), ref)
    bb = run_loop(g, c.PIRC(kp, ki, T, q=q, b=b, period=n, nq=NQ, nb=NB), ref)
    assert np.array_equal(a, bb)


def test_rc_switched_on_mid_run(design):
    g, kp, ki, pi, q, b = design
    n = 714
    ref = square(8, n, 100e-9)
    ctrl = c.PIRC(kp, ki, T, q=q, b=b, period=n, nq=NQ, nb=NB)
    y = run_loop(g, ctrl, ref, rc_from=2 * n)
    y_pi = run_loop(g, c.PIRC(kp, ki, T), ref)
    assert np.array_equal(y[:2 * n], y_pi[:2 * n])  # exactly the PI before switch-on
    e = (ref - y).reshape(8, n)
    e_pi = (ref - y_pi).reshape(8, n)
    rms = np.sqrt(np.mean(e**2, axis=1))
    rms_pi = np.sqrt(np.mean(e_pi**2, axis=1))
    assert rms[-1] < 0.7 * rms_pi[-1]


def test_amplitude_drop_transient_dies_out(design):
    """A 1 Hz square wave whose amplitude drops 80 nm -> 5 nm: the remembered signal
    overshoots for a line or two, then dies out."""
    g, kp, ki, pi, q, b = design
    n = 5000
    ref = np.concatenate([square(4, n, 80e-9), square(6, n, 5e-9)])
    ctrl = c.PIRC(kp, ki, T, q=q, b=b, period=n, nq=NQ, nb=NB, rc_enabled=True)
    e = (ref - run_loop(g, ctrl, ref)).reshape(10, n)
    peak = np.max(np.abs(e), axis=1)
    assert peak[4] > peak[-1]                      # the transient after the drop
    assert peak[-1] < 0.1 * peak[4]                # gone within a few periods


def test_pi_limits_and_anti_windup():
    ctrl = c.PIRC(0.5, 100.0, T, u_min=-1.0, u_max=1.0)
    for _ in range(1000):
        u = ctrl.update(10.0)
    assert u == 1.0
    # without anti-windup the integral would hold the output at the limit for a long
    # time after the error reverses; with it the output leaves the limit at once
    assert ctrl.update(-1.0) < 1.0


def test_unstable_or_wrong_gain_q_is_refused():
    unstable = c.DiscreteFilter([0.1], [1.0, -1.05], T, name="q")
    with pytest.raises(c.FilterError, match="unstable.*1.05"):
        unstable.validate(unit_dc_gain=True)
    wrong = c.DiscreteFilter([0.2], [1.0, -0.9], T, name="q")
    with pytest.raises(c.FilterError, match="DC gain 2 is not 1"):
        wrong.validate(unit_dc_gain=True)
    with pytest.raises(c.FilterError, match="not causal"):
        c.DiscreteFilter([1.0, 0.0, 0.0], [1.0, 0.5], T).validate()
    with pytest.raises(c.FilterError):
        c.PIRC(0.1, 10.0, T, q=unstable, b=c.design_q("allpole", 2, 50.0, dt=T).q, period=100)


def test_printed_paper_filters_are_refused_and_the_stabilised_ones_run():
    pf = c.paper_filters()
    g, q, b = pf["G_stage"], pf["q_filter"], pf["b_filter"]
    pi = c.pi_filter(0.25, 100.0, T)
    # the printed q, rounded to 4 digits, has a pole at 1.022: the analysis refuses it
    # (it does not report R(w) of a filter that cannot run), and so does the controller
    for run in (lambda: c.analyze(g, pi, q, b, 5000, 7, 4),
                lambda: c.PIRC(0.25, 100.0, T, q=q, b=b, period=5000, nq=7, nb=4)):
        with pytest.raises(c.FilterError, match=r"unstable, pole 1\.0224"):
            run()
    # the printed b's DC gain is 0.991: refused, unless the check is waived
    qs, change = c.stabilise(q)
    with pytest.raises(c.FilterError, match="DC gain 0.991"):
        c.PIRC(0.25, 100.0, T, q=qs, b=b, period=5000, nq=7, nb=4)
    c.PIRC(0.25, 100.0, T, q=qs, b=b, period=5000, nq=7, nb=4, b_dc_tolerance=None)
    # the stabilised q: the pole reflected to 1/1.0224, unit DC gain, and it validates
    assert "1.02241" in change and "0.978077" in change
    qs.validate(unit_dc_gain=True, dc_tolerance=1e-12)
    assert np.max(np.abs(qs.poles)) == pytest.approx(1 / 1.02241, abs=1e-5)
    bs, _ = c.stabilise(b)
    bs.validate(unit_dc_gain=True, dc_tolerance=1e-12)
    c.analyze(g, pi, qs, bs, 5000, 7, 4)


def test_paper_data_are_the_printed_coefficients():
    """Read from the installed package (pytest imports it, not the source tree), so a
    wheel without its data would fail here."""
    from importlib import resources
    from pathlib import Path

    tree = Path(__file__).resolve().parents[1] / "afmsim"
    assert Path(c.__file__).resolve().parent != tree
    assert resources.files("afmsim").joinpath("data/paper.json").is_file()
    pf = c.paper_filters()
    assert pf["G_stage"].num.tolist() == [0.0395, 0.0707, 0.0525, 0.0121]
    assert pf["q_filter"].num.tolist() == [8.853e-5]
    assert pf["q_filter"].den.tolist() == [1.0, -3.612, 4.892, -2.945, 0.6649]
    d = c.paper_data()
    assert d["initial_advances"] == {"nb": 4, "nq": 7}
    assert d["advance_search_ranges"] == {"nb": [1, 10], "nq": [1, 20]}
    assert d["published_stage_figures"]["gain_margin"] == 3.55


@pytest.mark.parametrize("kind", ["allpole", "butterworth", "fir"])
def test_q_design_delay_agrees_with_scipy_and_fixes_nq(kind):
    for kw in ({"cutoff_hz": 80.0}, {"nq": 7}, {"cutoff_hz": 150.0}):
        qd = c.design_q(kind, 4, dt=T, **kw)
        _, gd = signal.group_delay((qd.q.num, qd.q.den), w=[1.0, 5.0, 10.0], fs=1 / T)
        assert np.all(np.abs(gd - qd.delay_samples) < 0.5)   # the printed delay
        assert abs(qd.nq - gd[0]) <= 0.5                      # nq is that delay
        assert qd.q.dc_gain == pytest.approx(1, abs=1e-12)
        if "nq" in kw:
            assert qd.nq == kw["nq"]
    fir = c.design_q("fir", nq=26, cutoff_hz=80.0, dt=T)
    _, gd = signal.group_delay((fir.q.num, fir.q.den), w=np.linspace(1, 200, 20), fs=1 / T)
    assert np.allclose(gd, 26, atol=1e-6)                     # linear phase: exactly nq


def test_performance_pi_keeps_its_margins_and_beats_the_conservative_rule():
    g = stage()
    perf, cons = c.tune_pi_performance(g), c.tune_pi_conservative(g)
    assert perf.gain_margin >= 2 - 1e-3 and perf.phase_margin_deg >= 45 - 0.1
    assert perf.crossover_hz > 3 * cons.crossover_hz

    def mean_abs_step_error(t):
        t = c.closed_loop(g, c.pi_filter(t.kp, t.ki, T))
        y = signal.lfilter(np.r_[np.zeros(t.den.size - t.num.size), t.num], t.den,
                           np.ones(2500))
        return np.mean(np.abs(1 - y))

    assert mean_abs_step_error(perf) < 0.5 * mean_abs_step_error(cons)


def test_controller_sos_matches_the_transfer_function(design):
    """The C second-order sections realise the designed b (8th order) exactly."""
    g, kp, ki, pi, q, b = design
    x = np.random.default_rng(0).normal(size=500)
    y_tf = signal.lfilter(np.concatenate([np.zeros(b.den.size - b.num.size), b.num]),
                          b.den, x)
    assert np.allclose(b.simulate(x), y_tf, rtol=1e-9, atol=1e-9 * np.abs(y_tf).max())
    assert math.isfinite(b.dc_gain)


def test_b_from_a_nonminimum_phase_model():
    """A ZOH-sampled third-order lag has a sampling zero outside the unit circle: b
    reflects it (stable, unit DC gain) or, when asked, refuses the model."""
    num, den = signal.cont2discrete(([1.0], np.poly([-300.0, -2000.0, -2500.0]) / 1.5e9),
                                    T, method="zoh")[:2]
    g = c.DiscreteFilter(np.ravel(num), den, T, name="G")
    assert np.any(np.abs(np.roots(np.trim_zeros(np.ravel(num), "f"))) > 1)
    kp, ki = c.tune_pi(g, 10.0)
    pi = c.pi_filter(kp, ki, T)
    b = c.design_b(g, pi)
    assert np.all(np.abs(b.poles) < 1) and abs(b.dc_gain - 1) < 1e-9
    with pytest.raises(c.FilterError, match="outside the unit circle"):
        c.design_b(g, pi, reflect_unstable_zeros=False)
