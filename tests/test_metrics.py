"""The scan's force figures: the paper's estimator beside the true force, and the guard
on the contact law's range."""

import math
import warnings

import numpy as np
import pytest

from afmsim import metrics
from afmsim.samples import flat

K, Q, A_FREE = 42.0, 436.0, 52e-9


def test_estimator_statistics_by_hand():
    """Three periods at amplitudes 0.7, 0.6 and 0.9 A_free: F = sqrt(A_free^2 - A^2) k/Q
    each, against the nominal force at A_set = 0.7 A_free."""
    a = np.array([0.7, 0.6, 0.9]) * A_FREE
    f = [math.sqrt(A_FREE**2 - x**2) * K / Q for x in a]
    nom = f[0]
    out, guard = metrics.force_summary(
        np.array([1e-9, 2e-9, 30e-9]), np.array([5e-9, 6e-9, 90e-9]), a,
        np.array([0.1e-9, 0.2e-9, 4e-9]), A_FREE, 0.7 * A_FREE, K, Q, 7e-9)
    assert out["nominal_force_n"] == pytest.approx(nom, rel=1e-15)
    assert out["estimator_mean_force_n"] == pytest.approx(sum(f) / 3, rel=1e-15)
    dev = math.sqrt(((f[1] - nom) ** 2 + (f[2] - nom) ** 2) / 3)
    assert out["estimator_force_deviation_rms_n"] == pytest.approx(dev, rel=1e-14)
    assert out["estimator_force_above_nominal_n"] == pytest.approx((f[1] - nom) / 3, rel=1e-14)
    # the true force's, from the simulated force trace, side by side
    assert out["true_mean_force_n"] == pytest.approx(11e-9, rel=1e-14)
    assert out["true_force_above_nominal_n"] == pytest.approx((30e-9 - nom) / 3, rel=1e-14)
    assert out["true_peak_force_n"] == 90e-9
    # one period (4 nm) beyond R/2 = 3.5 nm
    assert (guard.periods, guard.worst_indentation_m) == (1, 4e-9)
    assert out["contact_guard_periods"] == 1 and out["contact_guard_limit_m"] == 3.5e-9


def test_amplitude_above_free_estimates_zero_force():
    assert metrics.estimated_force(np.array([1.1 * A_FREE]), A_FREE, K, Q)[0] == 0.0


def test_contact_guard_counts_a_deep_indentation_and_not_steady_tapping(plant_cls):
    """On a flat sample: tapping at 0.7 A_free indents far less than R/2; the stage
    pushed 50 nm further (the amplitude all but gone, the lever pressed into the sample)
    indents beyond it in every period."""
    plant = plant_cls(sample=flat())
    R = float(plant.config["tip_radius"])
    z_touch = 10e-6 - A_FREE  # the lowest tip point meets the surface
    lo, hi = z_touch - 40e-9, z_touch + 40e-9
    for _ in range(30):  # the stage height that taps at 0.7 A_free
        z = 0.5 * (lo + hi)
        plant.reset(z)
        for _ in range(40):
            m = plant.step(z)
        lo, hi = (z, hi) if m.lockin_amplitude_m > 0.7 * A_FREE else (lo, z)
    steady = [plant.step(z).peak_indentation_m for _ in range(50)]
    assert metrics.contact_guard(np.array(steady), R).periods == 0
    assert max(steady) < 0.2 * R
    plant.reset(z + 150e-9)
    deep = [plant.step(z + 150e-9).peak_indentation_m for _ in range(50)]
    g = metrics.contact_guard(np.array(deep[10:]), R)
    assert g.periods == 40 and g.worst_indentation_m > R / 2
    with pytest.raises(ValueError, match="ratio"):
        metrics.contact_guard(np.array(deep), R, 0.0)


def test_scan_warns_once_with_the_count(plant_cls):
    """A scan whose contact exceeds the limit warns once, with the count and the worst,
    and puts both in its summary; a run within it stays silent."""
    from afmsim.design import design_for_stage
    from afmsim.raster import ScanConfig
    from afmsim.scan import scan

    plant = plant_cls()
    d = design_for_stage(plant)
    cfg = ScanConfig(lines=2, size_m=0.3e-6, pixels=8, rc=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", metrics.ContactLawWarning)
        quiet = scan(plant, cfg, design=d)  # on the top of a line: steady tapping
    assert quiet.summary["contact_guard_periods"] == 0
    from dataclasses import replace

    with pytest.warns(metrics.ContactLawWarning) as rec:
        loud = scan(plant, replace(cfg, indentation_limit_ratio=1e-3), design=d)
    assert len(rec) == 1
    n = loud.summary["contact_guard_periods"]
    assert n > 0 and f"in {n} of " in str(rec[0].message)
    assert loud.summary["contact_guard_worst_indentation_m"] > 1e-3 * 7e-9


@pytest.mark.parametrize("model", ["hertz", "dmt"])
@pytest.mark.parametrize("gap_m", [40e-9, 20e-9])
def test_the_nominal_force_is_the_first_harmonic_twice_the_mean(plant_cls, model, gap_m):
    """What the paper's estimate sqrt(A_free^2 - A^2) k/Q measures: with the drive at
    resonance and a conservative force, the balance of the first harmonic (amplitude and
    phase, A/A_free = sin(phi)) makes it the amplitude |F1| of the tip force's first
    harmonic, exactly. A tap short against the cycle is nearly an impulse train, whose
    first harmonic is twice its mean: the true mean force is half the estimate, raised by
    the pulse's width, 0.935 (tau/T)^2 for a half-sine pulse of width tau (its mean
    (2/pi) F_peak tau/T gives tau/T). For a force >= 0, |F1| <= 2 mean (Hertz), so it can
    only be raised; DMT's attraction is a few per cent of its cycle's impulse. Bounds:
    from half the estimate up to twice the half-sine's correction. This ties the plant's
    mean force to its lock-in amplitude, k and Q: a mean force, an amplitude or a Q off
    by 1 % would miss."""
    plant = plant_cls(probe={"force_model": model}, sample=flat())
    a_free = float(plant.config["free_amplitude"])
    z = 10e-6 - gap_m  # the flat sample's surface is at 10 um
    plant.reset(z)
    mean_force, amplitude, peak = [], [], []
    for i in range(300):
        m = plant.step(z)
        if i >= 200:  # settled: the cantilever's and the lock-in's transients are < 1 ms
            mean_force.append(m.mean_force_n)
            amplitude.append(m.lockin_amplitude_m)
            peak.append(m.peak_force_n)
    f_mean, a = float(np.mean(mean_force)), float(np.mean(amplitude))
    assert 0.3 < a / a_free < 0.9  # tapping, not touching the free amplitude or stuck
    tau_over_t = 0.5 * math.pi * f_mean / float(np.mean(peak))
    width = (math.pi**2 / 2 - 4) * tau_over_t**2  # = 0.935 (tau/T)^2
    raised = f_mean / (0.5 * metrics.nominal_force(a_free, a, float(plant.config["k"]),
                                                   float(plant.config["q"]))) - 1.0
    assert 0.0 <= raised <= 2.0 * width, (raised, width)
