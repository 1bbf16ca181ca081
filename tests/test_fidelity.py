"""The averaged probe (fidelity "averaged") against the full plant and against physics:
its table's interpolation error, the energy balance of its cycle integrals, the free
lever, steady tapping, the hybrid switch, thermal equipartition and its refusals. The
long comparisons are in benchmarks/bench_fidelity.py."""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest

from afmsim import _native
from afmsim.plant import Plant

A_FREE = 52e-9  # the built-in probe's free amplitude, m
K = 42.0  # its stiffness, N/m
# the stage height at which the free tip's lowest point meets the default sample
TOUCH_Z = 9.9175e-6 - A_FREE


def _cycle_check():
    f = _native.load_plugin().afmsim_cycle_check
    f.restype = ctypes.c_int
    f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    return f


def _cycles(plant: Plant, amp: float, closest: float) -> tuple[int, np.ndarray, np.ndarray]:
    """(in the table, interpolated, by quadrature): mean, kc, ks, fmax, edis."""
    t, d = (ctypes.c_double * 5)(), (ctypes.c_double * 5)()
    inside = _cycle_check()(plant.model._address, plant.data._address, amp, closest, t, d)
    return inside, np.array(t[:]), np.array(d[:])


@pytest.mark.parametrize("law", ["dmt", "jkr"])
def test_table_interpolation_error_is_bounded(law):
    # Over tapping's range (A 20..55 nm, closest approach within 1 nm of the contact) the
    # bilinear table against direct quadrature. Bounds: the mean force 1e-11 N (1 % of a
    # 1 nN tapping force, half the shadow comparison's 2 %), the peak force 1e-10 N (0.2 %
    # of its 50 nN), K_c 2e-3 N/m (5e-5 k: the resonance moves by 9 Hz, 1/90 of its
    # 800 Hz line width), K_s 1e-5 N/m.
    p = Plant(fidelity="averaged", probe={"force_model": law})
    gc = 0.165e-9 if law == "dmt" else 0.0
    rng = np.random.default_rng(7)
    err = np.zeros(5)
    for _ in range(400):
        inside, tab, quad = _cycles(p, rng.uniform(20e-9, 55e-9), gc + rng.uniform(-1e-9, 1e-9))
        assert inside == 1
        err = np.maximum(err, np.abs(tab - quad))
    assert err[0] < 1e-11 and err[3] < 1e-10
    assert err[1] < 2e-3 and err[2] < 1e-5


def test_outside_the_table_the_cycle_is_computed():
    p = Plant(fidelity="averaged")
    inside, tab, quad = _cycles(p, 3 * A_FREE, 0.1e-9)  # beyond the table's amplitudes
    assert inside == 0 and np.array_equal(tab, quad)


@pytest.mark.parametrize("law, extra", [("hertz", {"viscosity": "50"}), ("jkr", {})])
def test_dissipation_is_the_quadrature_harmonic(law, extra):
    # On the harmonic path the energy the force takes per cycle is the work of its
    # quadrature first harmonic: E = pi A^2 K_s (Kelvin-Voigt's power, JKR's loop)
    p = Plant(fidelity="averaged", probe={"force_model": law, **extra})
    for amp, closest in [(40e-9, -0.5e-9), (25e-9, -1.0e-9)]:
        _, _, (_, _, ks, _, edis) = _cycles(p, amp, closest)
        assert edis > 0
        assert math.pi * amp**2 * ks == pytest.approx(edis, rel=2e-3)


def _run(plant: Plant, zs, n: int) -> np.ndarray:
    rows = []
    for z in zs:
        for _ in range(n):
            m = plant.step(z)
        rows.append((m.lockin_amplitude_m, m.lockin_phase_rad, m.mean_force_n,
                     m.peak_force_n, m.deflection_m, m.tip_velocity_m_s))
    return np.array(rows)


def test_free_lever_is_the_full_plants():
    # Free flight: the averaged flow of the linear mode is exact, and the lock-in is fed
    # that flow exactly, so through the ring-up, the drive switched off, a new drive and a
    # 1 kHz detuning the deflection, velocity and lock-in output are the full plant's (its
    # free steps are exact propagators too, beside a distant attraction of 1e-18 N): the
    # issue asks 1e-6 of A_free of the envelope; they agree to rounding, 1e-11 here.
    traces = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid)
        p.reset(0.0)
        rows = [_run(p, [0.0], 20)]
        for drive in ({"force_n": 0.0}, {"free_amplitude_m": 30e-9}, {"frequency_hz": 351e3}):
            p.set_drive(**drive)
            rows.append(_run(p, [0.0] * 20, 1))
        traces[fid] = np.vstack(rows)
        if fid == "averaged":
            assert p.full_resolution_steps == 0
    d = np.abs(traces["averaged"] - traces["full"])
    assert d[:, 0].max() < 1e-11 * A_FREE and d[:, 1].max() < 1e-9
    assert d[:, 4].max() < 1e-11 * A_FREE
    assert d[:, 5].max() < 1e-11 * A_FREE * 2 * math.pi * 350e3


def test_steady_tapping_matches_the_full_plant():
    # the tolerances for steady curves: amplitude 0.2 % of A_free, phase 0.2 deg,
    # mean force 2 %, peak force 5 %
    zs = [TOUCH_Z - 5e-9, TOUCH_Z + 5e-9, TOUCH_Z + 20e-9]
    res = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid)
        p.reset(zs[0])
        res[fid] = _run(p, zs, 25)
        if fid == "averaged":  # averaged but for the jumps' transients
            assert p.full_resolution_steps < 0.1 * 75 * p.steps_per_tick
    f, a = res["full"], res["averaged"]
    assert np.all(np.abs(a[:, 0] - f[:, 0]) < 2e-3 * A_FREE)
    assert np.all(np.degrees(np.abs(a[:, 1] - f[:, 1])) < 0.2)
    assert np.all(np.abs(a[1:, 2] / f[1:, 2] - 1) < 0.02)
    assert np.all(np.abs(a[1:, 3] / f[1:, 3] - 1) < 0.05)


@pytest.mark.parametrize("law", ["dmt", "jkr"])
def test_steady_state_is_the_orbits(law):
    # Steady tapping 2 to 20 nm past the touch (200 ticks a point): the averaged probe's
    # cycle integrals over the lever's periodic orbit (the higher harmonics' quasi-static
    # response shaping the path) give the full plant's steady state within 0.25 pm of
    # amplitude, 0.2 pm of closest approach and 0.1 % of the peak force (on the harmonic
    # path: 19 to 57 pm, 2 to 5 pm and 0.9 to 1.4 %). Bounds: 1 pm (the table's mean force
    # bound, 1e-11 N, is 0.24 pm of mean deflection, here taken 4 times), 0.3 % of the
    # peak (the table's 1e-10 N of 30 to 60 nN, taken 4 times; about 1 pm of closest
    # approach), 0.1 % of the mean force.
    res = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid, probe={"force_model": law})
        p.reset(TOUCH_Z - 5e-9)
        res[fid] = _run(p, [TOUCH_Z + s * 1e-9 for s in (2, 5, 10, 20)], 200)
        if fid == "averaged":
            assert p.full_resolution_steps == 0
    f, a = res["full"], res["averaged"]
    assert np.all(np.abs(a[:, 0] - f[:, 0]) < 1e-12)
    assert np.all(np.abs(a[:, 2] / f[:, 2] - 1) < 1e-3)
    assert np.all(np.abs(a[:, 3] / f[:, 3] - 1) < 3e-3)


def test_hybrid_switch_hands_over_and_back():
    # LJ's steep wall makes the envelope too fast for the averaged step near it: those
    # steps go to the full integrator, from the same modal state, and come back; the
    # lock-in amplitude stays within the steady tolerance of the full plant's
    zs = [TOUCH_Z + 2e-9, TOUCH_Z + 20e-9, TOUCH_Z + 30e-9]
    res = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid, probe={"force_model": "lj"})
        p.reset(TOUCH_Z - 5e-9)
        res[fid] = _run(p, zs, 25)
        if fid == "averaged":
            steps = p.full_resolution_steps
            assert 0 < steps < 0.9 * 75 * p.steps_per_tick
    f, a = res["full"], res["averaged"]
    assert np.all(np.abs(a[:, 0] - f[:, 0]) < 2e-3 * A_FREE)


def test_thermal_equipartition():
    # The undriven lever at 300 K: <q^2> = kT/k and <v^2> = kT/m. The ticks (0.2 ms, 70
    # whole cycles apart) see q^2 correlated as exp(-2 T / tau), tau = 2Q/w0 = 0.4 ms:
    # over 20000 ticks the estimate's relative standard deviation is 1.5 %; 6 % is 4 of it.
    p = Plant(fidelity="averaged", probe={"temperature": "300", "free_amplitude": "0",
                                          "seed": "3"})
    p.reset(0.0)
    z, v = np.empty(20000), np.empty(20000)
    for i in range(z.size):
        m = p.step(0.0)
        z[i], v[i] = m.deflection_m, m.tip_velocity_m_s
    kt = 1.380649e-23 * 300
    mass = K / (2 * math.pi * 350e3) ** 2
    assert np.mean(z[100:] ** 2) * K / kt == pytest.approx(1.0, abs=0.06)
    assert np.mean(v[100:] ** 2) * mass / kt == pytest.approx(1.0, abs=0.06)


def test_state_restore_continues_bit_for_bit():
    z = TOUCH_Z + 10e-9
    p = Plant(fidelity="averaged")
    p.reset(z)
    for _ in range(30):
        p.step(z)
    state = p.get_state()
    first = [p.step(z + 1e-9 * i) for i in range(20)]
    p.set_state(state)
    assert [p.step(z + 1e-9 * i) for i in range(20)] == first


@pytest.mark.parametrize("probe, words", [
    ({"nmodes": "2"}, "first mode only"),
    ({"mode": "reference"}, "mode=reference"),
    ({"q": "200"}, r"q >= 300 \(got q=200\)"),  # its error grows as 1/Q: the validity map
])
def test_refusals(probe, words):
    with pytest.raises(ValueError, match=words):
        Plant(fidelity="averaged", probe=probe)


def test_fidelity_argument_and_probe_key_must_agree():
    with pytest.raises(ValueError, match="disagree"):
        Plant(fidelity="averaged", probe={"fidelity": "full"})
    with pytest.raises(ValueError, match="fidelity"):
        Plant(fidelity="fast")
    assert Plant().fidelity == "full"


@pytest.mark.filterwarnings("ignore:the indentation exceeded")
def test_scan_records_the_fidelity(tmp_path):
    import argparse
    import json

    from afmsim.cli import common
    from afmsim.design import design_for_stage
    from afmsim.raster import ScanConfig
    from afmsim.scan import scan

    ap = argparse.ArgumentParser()
    common.add_tip_args(ap)
    probe = common.probe_overrides(ap.parse_args(["--fidelity", "averaged"]))
    assert probe == {"fidelity": "averaged"}
    plant = Plant(probe=probe)
    r = scan(plant, ScanConfig(size_m=1e-6, lines=1, pixels=16),
             design=design_for_stage(plant))
    s = json.loads((r.save(tmp_path) / "summary.json").read_text())
    assert s["fidelity"] == "averaged"
    assert 0.0 <= s["full_resolution_fraction"] < 0.5  # the grating's edges at most
    assert s["summary"]["cse"] > 0


# ---------------------------------------------------------------- the averaged tick


def _stage_prbs(plant: Plant, n: int) -> np.ndarray:
    from afmsim import sysid

    z0 = 5e-6  # the tip 5 um above the sample: free flight
    w = sysid.prbs(n, 20e-9, seed=0, hold=2)
    plant.reset(z0)
    return np.array([plant.step(z0 + w[k]).stage_z_m for k in range(n)]) - z0, w


@pytest.mark.parametrize("instrument", ["ideal", "lab"])
def test_averaged_stage_is_mujocos_step(instrument):
    # The averaged tick steps the joints by the map of MuJoCo's own step and the servo
    # by its own code (lab: its noise, converters, hysteresis and creep): the stage's
    # response to a PRBS is the full plant's to rounding (the probe's force, held over
    # the tick there, moves the stage by 1e-15 m), far inside the 0.2 dB and
    # 1 deg on G to 1 kHz, which the ideal case checks as well.
    from afmsim import sysid

    ys = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid, instrument=instrument)
        ys[fid], w = _stage_prbs(p, 1024)
        if fid == "averaged":
            assert p.averaged_stage == "on", p.averaged_stage
            assert p.full_resolution_steps == 0
    assert np.max(np.abs(ys["averaged"] - ys["full"])) < 1e-9 * 20e-9
    if instrument == "ideal":
        fr = {f: sysid.empirical_frequency_response(w, y - y.mean(), 2e-4, 0.05)
              for f, y in ys.items()}
        band = (fr["full"].f_hz > 0) & (fr["full"].f_hz <= 1000)
        r = fr["averaged"].response[band] / fr["full"].response[band]
        assert np.max(np.abs(20 * np.log10(np.abs(r)))) < 0.2
        assert np.max(np.abs(np.degrees(np.angle(r)))) < 1.0
    assert Plant().averaged_stage == "the probe is at fidelity full"


def test_averaged_detector_noise_from_the_floor_and_the_enbw():
    # The averaged probe carries the detector's floor near the drive into the lock-in as
    # the cascades' state noise: the amplitude's std is density sqrt(2 ENBW), as at full
    # resolution (tests/test_instrument.py; relative error 1/sqrt(2 n) for n ticks), and
    # the RMS converter's fluctuation is the full plant's within the same statistics.
    from test_instrument import FAR_Z, FS, _lockin_enbw

    from afmsim import flat

    d, n = 5e-13, 1500
    std = {}
    for fid in ("full", "averaged"):
        plant = Plant(sample=flat(), probe={"detector_noise_density": d, "fidelity": fid})
        plant.reset(FAR_Z)
        for _ in range(50):
            plant.step(FAR_Z)
        m = [plant.step(FAR_Z) for _ in range(n)]
        std[fid] = (np.std([x.lockin_amplitude_m for x in m]),
                    np.std([x.rms_amplitude_m for x in m]))
    want = d * math.sqrt(2 * _lockin_enbw(3, 10e3, FS))
    assert abs(std["averaged"][0] / want - 1) < 5 / math.sqrt(2 * n)
    # two estimates of the RMS's std, each with relative error about 1/sqrt(2 n_eff); its
    # filter correlates the ticks little (10 kHz against the 5 kHz ticks)
    assert abs(std["averaged"][1] / std["full"][1] - 1) < 5 * math.sqrt(2 / (2 * n))


def test_averaged_burst_carries_the_detector_floor():
    # The averaged tick's burst is written when read (Plant.deflection_burst); with the
    # lever undriven it is the detector's white floor: its PSD is density^2 within the
    # Bartlett estimate's statistics (tests/test_instrument.py's _bands)
    from test_instrument import FAR_Z, _bands

    from afmsim import flat

    d = 5e-13
    p = Plant(sample=flat(), fidelity="averaged",
              probe={"free_amplitude": 0, "burst_samples": 14000, "detector_noise_density": d})
    p.reset(FAR_Z)
    for _ in range(10):
        p.step(FAR_Z)
    _, z = p.deflection_burst()
    for _, mean, rel in _bands(z, 10, [(1e5, 1e6), (1e6, 3e6)]):
        assert abs(mean / d**2 - 1) < 5 * rel


def test_averaged_tick_burst_is_the_envelope_and_restores():
    # The free lever's burst from averaged ticks is the full plant's deflection: the
    # envelope, exact at the tick's ends, is linear between them, which after 80 ticks of
    # ring-up (40 envelope times 2Q/w0, the envelope within e^-40 of steady) misses by
    # rounding only. A state saved with the burst still pending gives the same burst and
    # the same ticks after it when restored.
    bursts = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid)
        p.reset(0.0)
        for _ in range(80):
            p.step(0.0)
        bursts[fid] = p.deflection_burst()[1]
    assert np.max(np.abs(bursts["averaged"] - bursts["full"])) < 1e-9 * A_FREE
    p = Plant(fidelity="averaged")
    p.reset(TOUCH_Z + 10e-9)
    for _ in range(30):
        p.step(TOUCH_Z + 10e-9)
    state = p.get_state()
    after = [p.step(TOUCH_Z + 10e-9 + 1e-10 * i) for i in range(5)], p.deflection_burst()[1]
    p.set_state(state)
    again = [p.step(TOUCH_Z + 10e-9 + 1e-10 * i) for i in range(5)], p.deflection_burst()[1]
    assert after[0] == again[0] and np.array_equal(after[1], again[1])


def test_averaged_burst_segments_are_the_ring_written_at_once():
    # Every averaged step leaves its burst pending (a tick's, or each MuJoCo step's of a
    # tick that falls back; up to 16 segments, then written), written before a step at
    # full resolution or when read: a press into contact (fallbacks and full steps) read
    # every tick and read only at the end gives the same ticks and the same ring, sample
    # for sample, with the detector's noise keyed by sample count; for a ring of a tick
    # and one of 100 MuJoCo steps (whose segments overflow the 16). A state saved with
    # segments pending restores to the same ticks and ring.
    zs = [TOUCH_Z + 10e-9] * 20 + [TOUCH_Z - 25e-9] * 30 + [TOUCH_Z + 10e-9] * 20
    probe = {"detector_noise_density": 5e-13}
    for nb in (1400, 14000):
        runs = []
        for read_each in (True, False):
            p = Plant(fidelity="averaged", probe={**probe, "burst_samples": nb})
            p.reset(zs[0])
            ms = []
            for z in zs:
                ms.append(p.step(z))
                if read_each:
                    p.deflection_burst()
            runs.append((ms, p.deflection_burst()[1]))
            assert p.full_resolution_steps > 0  # the press went through the fallback
        assert runs[0][0] == runs[1][0] and np.array_equal(runs[0][1], runs[1][1])
    p = Plant(fidelity="averaged", probe={**probe, "burst_samples": 14000})
    p.reset(zs[0])
    for z in zs[:23]:
        p.step(z)
    state = p.get_state()
    after = [p.step(z) for z in zs[23:40]], p.deflection_burst()[1]
    p.set_state(state)
    again = [p.step(z) for z in zs[23:40]], p.deflection_burst()[1]
    assert after[0] == again[0] and np.array_equal(after[1], again[1])


def test_averaged_tick_split_is_checked_on_restore():
    # a tick starts from the split the last one took: a restored state's must be a whole
    # number of intervals within the largest split (64)
    p = Plant(fidelity="averaged")
    p.reset(TOUCH_Z - 5e-9)
    for _ in range(5):
        p.step(TOUCH_Z - 5e-9)
    state = p.get_state()
    assert state[p.state_index("tick_split")] in (1, 2, 4, 8)
    for bad in (2.5, 65.0, -1.0):
        tampered = state.copy()
        tampered[p.state_index("tick_split")] = bad
        with pytest.raises(ValueError, match=r"tick_split = .* in \[0, 64\]"):
            p.set_state(tampered)
    assert np.array_equal(p.get_state(), state)


def test_averaged_amplitude_adc_reads_whole_steps():
    # the amplitude ADC reads the averaged probe's amplitudes as at full resolution
    bits, full = 10, 100e-9
    step = full / 2**bits
    p = Plant(fidelity="averaged", probe={"amplitude_adc_bits": bits,
                                          "amplitude_adc_range": full})
    p.reset(TOUCH_Z + 5e-9)
    amp = np.array([[m.lockin_amplitude_m, m.rms_amplitude_m]
                    for m in (p.step(TOUCH_Z + 5e-9 + 1e-10 * i) for i in range(50))])
    assert np.array_equal(amp, np.round(amp / step) * step)
