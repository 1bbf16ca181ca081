"""The Gymnasium environment (afmsim.env): Gymnasium's checker, seeded episodes, and
the built-in PI+RC through it against afmsim scan."""

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from afmsim import Plant  # noqa: E402
from afmsim import env as afm_env  # noqa: E402
from afmsim.design import design_for_stage  # noqa: E402
from afmsim.raster import ScanConfig  # noqa: E402
from afmsim.scan import scan  # noqa: E402


@pytest.fixture(scope="module")
def design():
    return design_for_stage(Plant())


def test_passes_gymnasiums_checker(design):
    env = gym.make(afm_env.ENV_ID, config=ScanConfig(lines=1), design=design)
    check_env(env.unwrapped)


def test_a_seeded_episode_repeats_exactly(design):
    """Two samples to draw from; the same seed draws the same one and the same actions
    give the same observations, bit for bit."""
    env = afm_env.ZScanEnv(ScanConfig(lines=1), samples=("grating", "step"), design=design)
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=3)
        seq = [obs]
        for k in range(50):
            obs, *_ = env.step(np.array([info["z0_m"] + 1e-9 * k]))
            seq.append(obs)
        runs.append(np.array(seq))
    assert np.array_equal(runs[0], runs[1])
    drawn = set()
    for seed in range(8):
        env.reset(seed=seed)
        drawn.add(id(env.plant))
    assert len(drawn) == 2  # both samples get drawn


def test_pi_rc_through_the_environment_is_afmsim_scan(design):
    """The engage's controller, its RC switched on, stepping the environment: every
    error of every line equals the scan's, so the CSE does too."""
    cfg = ScanConfig(lines=2)
    env = gym.make(afm_env.ENV_ID, config=cfg, design=design)
    obs, info = env.reset(seed=0)
    ctrl = env.unwrapped.controller
    ctrl.set_rc(True)
    n, z0 = env.unwrapped.n, info["z0_m"]
    errors = np.empty(cfg.lines * n)
    done, k = False, 0
    while not done:
        errors[k] = obs[0]
        obs, reward, done, truncated, info = env.step(np.array([z0 - ctrl.update(obs[0])]))
        k += 1
    assert k == cfg.lines * n and not truncated
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = scan(Plant(), cfg, design=design)
    lines = errors.reshape(cfg.lines, n)
    assert np.array_equal(lines[-1], res.profile["error_m"])
    total = 0.0
    for v in lines:  # summed as scan sums
        total += float(np.sum(np.abs(v)))
    period = env.unwrapped.plant.servo_period_s
    cse = total * period * cfg.speed_m_s / (cfg.step_height_m * cfg.step_width_m)
    assert cse == res.summary["cse"]


def test_refuses_unknown_samples_and_weights():
    with pytest.raises(ValueError, match="sample 'moon' is not one of"):
        afm_env.ZScanEnv(samples=("moon",))
    with pytest.raises(ValueError, match="force_weight=-1"):
        afm_env.ZScanEnv(force_weight=-1)


def test_vector_form_steps_copies_like_single_environments(design):
    """Gymnasium's vector API over two copies: each copy's observations are those of a
    single environment with its seed."""
    kw = dict(config=ScanConfig(lines=1), samples=("grating", "step"), design=design)
    envs = gym.make_vec(afm_env.ENV_ID, num_envs=2, vectorization_mode="sync", **kw)
    obs, info = envs.reset(seed=[4, 5])
    assert obs.shape == (2, len(afm_env.OBSERVATIONS))
    z = info["z0_m"][:, None] - 2e-9
    for _ in range(20):
        obs, *_ = envs.step(z)
    for i, seed in enumerate((4, 5)):
        single = afm_env.ZScanEnv(**kw)
        o, _ = single.reset(seed=seed)
        for _ in range(20):
            o, *_ = single.step(z[i])
        assert np.array_equal(obs[i], o)


def test_options_pick_a_sample_without_changing_the_draws(design):
    env = afm_env.ZScanEnv(ScanConfig(lines=1), samples=("grating",), design=design)
    env.reset(seed=0)
    grating_plant = env.plant
    env.reset(seed=0, options={"sample": "step"})
    assert env.plant is not grating_plant
    env.reset(seed=1)
    assert env.plant is grating_plant  # the draws are still from ("grating",)
    with pytest.raises(ValueError, match="options sample 'moon' is not one of"):
        env.reset(options={"sample": "moon"})
