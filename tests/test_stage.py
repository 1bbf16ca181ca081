"""The physical z-stage against the paper's identified model, and its identification."""


import numpy as np
import pytest
from scipy import signal

from afmsim import control, stagefit, sysid

T = 2e-4
Z0 = 5e-6  # mid-travel, the probe 5 um from the sample: the stage alone

@pytest.fixture(scope="module")
def target():
    g = control.paper_filters()["G_stage"]
    return g.num, g.den


@pytest.fixture(scope="module")
def plant():
    from afmsim import Plant

    return Plant()


def test_stage_reproduces_the_published_model(plant, target):
    """Driven through a ZOH at T and read by its sensor, within 1 dB and 10 deg from
    1 Hz to 1 kHz, and the step response within 3 % RMS of the step height."""
    num, den = target
    rep = stagefit.compare(stagefit.from_plant(plant), num, den, T, plant.timestep_s)
    assert rep.max_magnitude_error_db < 1.0
    assert rep.max_phase_error_deg < 10.0
    assert rep.step_rms_error < 0.03


def test_the_plant_stage_is_the_fitted_stage(plant, target):
    """The step response through the whole plant (probe included, far from the sample)
    equals the stage-only model's, and both follow the published step."""
    num, den = target
    n = 80
    u = sysid.step_input(n, 100e-9)
    y = sysid.run_stage(plant, u, Z0) / 100e-9
    g = stagefit.impulse_response(stagefit.from_plant(plant), T, plant.timestep_s, n)
    assert np.allclose(y, np.cumsum(g), atol=1e-6)
    published = signal.dstep((num, den, T), n=n)[1][0].ravel()
    assert np.sqrt(np.mean((y - published) ** 2)) < 0.03


def test_identified_model_of_the_simulated_stage(plant, target):
    """ARX 3/7 on a PRBS experiment run on the plant: DC gain 1 within 2 %, -3 dB
    bandwidth 80 Hz within 10 %, gain margin within 10 % of the published G's (3.61,
    computed from its printed coefficients)."""
    num, den = target
    published_gm = sysid.IdentifiedModel(num, den, T).margins()[0]
    u = sysid.prbs(3000, 50e-9, seed=3, hold=4)
    y = sysid.run_stage(plant, u, Z0)
    m = sysid.arx(u, y, T, na=7, nb=3)
    assert abs(m.dc_gain - 1) < 0.02
    assert abs(m.bandwidth_hz / 80 - 1) < 0.10
    assert abs(m.margins()[0] / published_gm - 1) < 0.10
    # the empirical FFT response agrees with the identified model where excited
    fr = sysid.empirical_frequency_response(u, y, T, min_relative_energy=0.05)
    sel = fr.f_hz < 500
    model = m.frequency_response(fr.f_hz[sel])
    err_db = np.abs(20 * np.log10(np.abs(fr.response[sel] / model)))
    assert np.median(err_db) < 1.0


def test_fit_recovers_a_stage_of_the_same_structure():
    """The fitting script, given the response of a known stage, finds it again."""
    truth = stagefit.StageParams(0.05, 1.2e6, 90.0, 2.5e5, 6e8, 1.5e-4, 5.6e-4)
    g = stagefit.impulse_response(truth, T, 2e-5, 400)
    # the sampled impulse response as a FIR transfer function sum_k g[k] z^-k
    num = g[1:]
    den = np.concatenate([[1.0], np.zeros(len(num))])
    p, rep = stagefit.fit(num, den, servo_period_s=T, timestep_s=2e-5,
                          delays_s=np.array([5.6e-4]))
    assert rep.within(0.1, 1.0, 0.003)
    assert abs(p.resonance_hz / truth.resonance_hz - 1) < 0.02
