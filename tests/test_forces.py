"""Each force model in the plugin against its analytic formula, and action = -reaction.

The reference configuration applies the force at the current positions in the plugin's
passive callback: the plugin's share of qfrc_passive on the cantilever joint is the
force on the tip, and on the stage joint the force on the sample.
"""

import math

import mujoco
import numpy as np
import pytest

from afmsim import flat

R = 7e-9
E_STAR = 1.0 / ((1 - 0.28**2) / 130e9 + (1 - 0.17**2) / 70e9)
H = 1e-19
A0 = 0.165e-9
Z_STAGE = 9.99e-6


def dmt(d):
    if d > A0:
        return -H * R / (6 * d * d)
    return -H * R / (6 * A0 * A0) + 4 / 3 * E_STAR * math.sqrt(R) * (A0 - d) ** 1.5


def hertz(d):
    return 4 / 3 * E_STAR * math.sqrt(R) * (-d) ** 1.5 if d < 0 else 0.0


def lj(d):
    return -H * R / (6 * d * d) * (1 - (A0 / d) ** 6)


def plugin_forces(plant, q, v=0.0):
    """(force on the tip, force on the sample, gap) at cantilever deflection q, speed v."""
    m, d = plant.model, plant.data
    jc = m.joint("cantilever")
    js = m.joint("stage_z")
    d.qpos[:] = 0
    d.qvel[:] = 0
    d.qpos[js.qposadr[0]] = Z_STAGE
    d.qpos[jc.qposadr[0]] = q
    d.qvel[jc.dofadr[0]] = v
    # springs at rest where the joints are, so that their (large) forces do not round
    # away digits of the plugin's share of qfrc_passive
    m.qpos_spring[js.qposadr[0]] = Z_STAGE
    m.qpos_spring[jc.qposadr[0]] = q
    m.dof_damping[:] = 0.0
    mujoco.mj_forward(m, d)
    own = d.qfrc_passive - d.qfrc_spring - d.qfrc_damper
    gap = (10e-6 + q) - Z_STAGE  # the tip apex is 10 um above the stage's sample plane
    return own[jc.dofadr[0]], own[js.dofadr[0]], gap


def make(plant_cls, **probe):
    probe.setdefault("free_amplitude", 0.0)  # no drive force on the cantilever joint
    return plant_cls(sample=flat(), probe=probe, reference=True, reference_steps_per_cycle=48)


GAPS = np.concatenate([np.linspace(-2e-9, 0.16e-9, 23), np.linspace(0.17e-9, 20e-9, 37)])


@pytest.mark.parametrize("model,law", [("dmt", dmt), ("hertz", hertz), ("lj", lj)])
def test_force_law_and_reaction(plant_cls, model, law):
    plant = make(plant_cls, force_model=model)
    checked = 0
    # the LJ form holds for d > 0; the plugin holds it at d = a0 / 20 below that
    for g in (GAPS[GAPS > 0.1e-9] if model == "lj" else GAPS):
        q = g - 10e-6 + Z_STAGE
        f_tip, f_sample, gap = plugin_forces(plant, q)
        expected = law(gap)
        assert f_sample == -f_tip
        if expected == 0.0:
            assert f_tip == 0.0
        else:
            assert abs(f_tip - expected) <= 1e-12 * abs(expected), (gap, f_tip, expected)
            checked += 1
    assert checked >= 20


@pytest.mark.parametrize("model", ["dmt", "hertz"])
def test_kelvin_voigt(plant_cls, model):
    eta = 50.0
    plant = make(plant_cls, force_model=model, viscosity=eta)
    law = dmt if model == "dmt" else hertz
    for g in np.linspace(-1.5e-9, 0.1e-9 if model == "dmt" else -0.05e-9, 9):
        for v in (-0.05, 0.03):
            q = g - 10e-6 + Z_STAGE
            f_tip, f_sample, gap = plugin_forces(plant, q, v)
            delta = (A0 - gap) if model == "dmt" else -gap
            expected = law(gap) - eta * math.sqrt(R) * math.sqrt(delta) * v
            assert f_sample == -f_tip
            assert abs(f_tip - expected) <= 1e-12 * abs(expected), (gap, v)


def test_jkr_loaded_branch(plant_cls):
    w = H / (12 * math.pi * A0**2)
    plant = make(plant_cls, force_model="jkr")
    slot = plant.plugin_state_index("jkr_contact")
    c = math.sqrt(2 * math.pi * w / E_STAR)
    s_crit = (c * R / 4) ** (1 / 3)
    for g in np.linspace(-1.5e-9, 0.04e-9, 17):
        q = g - 10e-6 + Z_STAGE
        plant.data.plugin_state[slot] = 1.0  # on the contact branch
        f_tip, f_sample, gap = plugin_forces(plant, q)
        # independent solution of delta = a^2/R - c sqrt(a) for s = sqrt(a) on the
        # stable branch: the largest real root of s^4/R - c s + gap = 0
        roots = np.roots([1 / R, 0, 0, -c, gap])
        s = max(r.real for r in roots if abs(r.imag) < 1e-9 * abs(r) and r.real > s_crit)
        for _ in range(3):
            s -= (s**4 / R - c * s + gap) / (4 * s**3 / R - c)
        a = s * s
        expected = 4 * E_STAR * a**3 / (3 * R) - math.sqrt(8 * math.pi * w * E_STAR * a**3)
        assert f_sample == -f_tip
        assert abs(f_tip - expected) <= 1e-12 * abs(expected), (gap, f_tip, expected)
    # off the contact branch (approach) there is no force until contact forms at d = 0
    plant.data.plugin_state[slot] = 0.0
    f_tip, _, gap = plugin_forces(plant, 0.5e-9 - 10e-6 + Z_STAGE)
    assert gap > 0 and f_tip == 0.0


def test_jkr_hysteresis(plant_cls):
    """Contact forms at d = 0 and breaks only at the pull-off indentation: on the way
    out the tip is held (pulled, F < 0) at gaps up to -delta_c > 0."""
    plant = make(plant_cls, force_model="jkr")
    slot = plant.plugin_state_index("jkr_contact")
    g = 0.02e-9  # between 0 and -delta_c (about 0.05 nm)
    q = g - 10e-6 + Z_STAGE
    plant.data.plugin_state[slot] = 0.0   # approaching: no contact yet
    assert plugin_forces(plant, q)[0] == 0.0
    plant.data.plugin_state[slot] = 1.0   # retracting: still in contact, adhesive
    assert plugin_forces(plant, q)[0] < 0.0
