"""The instrument's probe side: the detector's noise floor, the amplitude ADC, the
sample's and scanner's geometry under the tip, and the presets (afmsim.instrument)."""

import dataclasses
import json
import math
import re
import warnings

import numpy as np
import pytest
from scipy import signal

from afmsim import flat, instrument
from afmsim.design import design_for_stage
from afmsim.metrics import ContactLawWarning
from afmsim.raster import ScanConfig, line_y
from afmsim.scan import scan

FAR_Z = 9.0e-6  # the sample 1 um below the resting tip: free oscillation
FS = 7e6  # the demodulators' sample rate of the default probe (20 a drive cycle), Hz


def _burst(plant_cls, n, **probe):
    """n detected deflection samples of a free lever (drive off unless given)."""
    plant = plant_cls(sample=flat(), probe={"free_amplitude": 0, "burst_samples": n, **probe})
    plant.reset(FAR_Z)
    for _ in range(math.ceil(n / 1400)):
        plant.step(FAR_Z)
    t, z = plant.deflection_burst()
    assert len(z) == n
    return t, z


def _bands(z, nseg, bands):
    """Bartlett PSD (Hann, no overlap, nseg segments) averaged over each band; the
    relative standard deviation of each band's mean: sqrt(1.5 / (nseg M)) for M bins
    (the Hann window's noise bandwidth is 1.5 bins)."""
    f, p = signal.welch(z, fs=FS, window="hann", nperseg=len(z) // nseg, noverlap=0,
                        detrend="constant")
    out = []
    for lo, hi in bands:
        sel = (f >= lo) & (f < hi)
        out.append((f[sel], p[sel].mean(), math.sqrt(1.5 / (nseg * sel.sum()))))
    return out


def test_detector_noise_white_floor(plant_cls):
    """With the drive and the thermal noise off the detected deflection is the detector's
    floor: its one-sided PSD is density^2 at every frequency up to half the rate."""
    d = 2e-13
    _, z = _burst(plant_cls, 2**18, detector_noise_density=d, seed=5)
    for f, p, rel in _bands(z, 16, [(2e4, 2e5), (2e5, 1e6), (1e6, 3.4e6)]):
        assert abs(p / d**2 - 1) < 5 * rel, (f[0], p / d**2, rel)
    assert abs(np.std(z) / (d * math.sqrt(FS / 2)) - 1) < 5 / math.sqrt(2 * len(z))


def test_detector_noise_one_over_f_corner(plant_cls):
    """With a corner fc the PSD is density^2 (1 + fc / f): 1/f below fc, white above. The
    corner fitted to the bands' excess over the white floor (weighted least squares) is fc
    within 5 sigma of the fit and the 1/f shaping's ripple (0.25 dB, 5.9 %: afm_instrument.c);
    each band within its own 5 sigma and the ripple."""
    d, fc = 1e-13, 5e3
    _, z = _burst(plant_cls, 2**20, detector_noise_density=d, detector_noise_corner=fc)
    edges = fc * 2.0 ** np.arange(-4, 5)
    num = den = 0.0
    for f, p, rel in _bands(z, 32, list(zip(edges[:-1], edges[1:], strict=True))):
        want, m = np.mean(1 + fc / f), np.mean(1 / f)
        ripple = 0.059 * (want - 1) / want
        assert abs(p / d**2 / want - 1) < 5 * rel + ripple, (f[0], p / d**2, want, rel)
        w = 1 / (rel * want) ** 2  # the band's excess p / d^2 - 1 has std rel * want
        num += w * (p / d**2 - 1) * m
        den += w * m * m
    fit, sigma = num / den, 1 / math.sqrt(den)
    assert abs(fit / fc - 1) < 5 * sigma / fc + 0.059, (fit, sigma)


def test_detector_noise_spares_the_motion_and_the_thermal_stream(plant_cls):
    """The floor is added to what the detector reads, not to the lever: with thermal noise
    on, the deflection (the lever's motion) is the same bit for bit with and without it,
    while the burst and the demodulators see it; the same seed gives the same numbers."""
    runs = []
    for dens in (0.0, 1e-12, 1e-12):
        plant = plant_cls(sample=flat(), probe={"temperature": 300, "seed": 9,
                                                 "detector_noise_density": dens})
        plant.reset(FAR_Z)
        ms = [plant.step(FAR_Z) for _ in range(20)]
        runs.append((np.array([m.deflection_m for m in ms]),
                     np.array([m.lockin_amplitude_m for m in ms]), plant.deflection_burst()[1]))
    (z0, a0, b0), (z1, a1, b1), (z2, a2, b2) = runs
    assert np.array_equal(z0, z1)
    assert not np.array_equal(a0, a1) and not np.array_equal(b0, b1)
    assert np.array_equal(a1, a2) and np.array_equal(b1, b2)


def test_detector_state_restores_bit_for_bit(plant_cls):
    """The detector's counter and 1/f filter live in the plugin's state (after the burst):
    a restored state continues bit for bit; a counter that is not a whole number is
    refused."""
    plant = plant_cls(sample=flat(), probe={"detector_noise_density": 1e-12,
                                            "detector_noise_corner": 2e3})
    plant.reset(FAR_Z)
    for _ in range(3):
        plant.step(FAR_Z)
    state = plant.get_state()
    first = [plant.step(FAR_Z) for _ in range(3)]
    plant.set_state(state)
    assert [plant.step(FAR_Z) for _ in range(3)] == first
    lay = plant.layout  # the detector's counter: right after the burst ring
    det = lay.probe_burst + lay.burst_n
    plant.data.plugin_state[det] = 0.5
    bad = plant.get_state()
    plant.set_state(state)
    with pytest.raises(ValueError, match="detector value"):
        plant.set_state(bad)


def test_probe_refuses_what_the_instrument_cannot_be(plant_cls):
    """The plugin's checks across the new attributes, each one line with its limit."""
    for probe, words in (
            ({"detector_noise_density": 1e-13, "detector_noise_corner": 2e4},
             "detector_noise_corner=20000 Hz must be <= 17500 Hz"),
            ({"amplitude_adc_bits": 12}, "amplitude_adc_bits=12 needs amplitude_adc_range > 0"),
            ({"floor_vibration_amplitudes": "1e-9 2e-9", "floor_vibration_frequencies": "50"},
             "tone 2 of amplitude 2e-09 m needs a frequency > 0"),
            ({"floor_vibration_amplitudes": " ".join(["1e-10"] * 9),
              "floor_vibration_frequencies": " ".join(["10"] * 9)}, "at most 8 tones"),
            ({"detector_noise_density": -1e-13}, "-1e-13 must be >= 0")):
        with pytest.raises(ValueError, match=re.escape(words)):
            plant_cls(sample=flat(), probe=probe)


def _lockin_enbw(order, bandwidth, fs):
    """The lock-in low-pass' equivalent noise bandwidth (one-sided, Hz, DC gain 1): fs / 2
    times the sum of its squared impulse response. The filter: order equal sections
    y += alpha (x - y) at fs, each of corner bandwidth / sqrt(2^(1/order) - 1)."""
    fcs = bandwidth / math.sqrt(2 ** (1 / order) - 1)
    alpha = -math.expm1(-2 * math.pi * fcs / fs)
    h = np.zeros(int(40 * fs / fcs))
    h[0] = 1.0
    for _ in range(order):
        h = signal.lfilter([alpha], [1, alpha - 1], h)
    assert abs(h.sum() - 1) < 1e-9  # the response has decayed within the record
    return fs / 2 * float(np.sum(h**2))


def test_lockin_amplitude_noise_from_the_floor_and_the_enbw(plant_cls):
    """Driven free at resonance, the lock-in amplitude's noise is the detector floor's in
    phase with the drive: std = density sqrt(2 ENBW) (the mixing halves the density's
    square, the amplitude doubles X). Samples a servo period apart are independent (the
    filter's response lasts about 20 us), so the std's relative error is 1/sqrt(2 n)."""
    d = 5e-13
    plant = plant_cls(sample=flat(), probe={"detector_noise_density": d})
    plant.reset(FAR_Z)
    for _ in range(50):  # ring-up: Q / (pi f0) = 0.4 ms
        plant.step(FAR_Z)
    amp = np.array([plant.step(FAR_Z).lockin_amplitude_m for _ in range(1500)])
    want = d * math.sqrt(2 * _lockin_enbw(3, 10e3, FS))
    assert abs(np.std(amp) / want - 1) < 5 / math.sqrt(2 * len(amp)), (np.std(amp), want)
    assert abs(np.mean(amp) / 52e-9 - 1) < 1e-3


# ---------------------------------------------------------------- the geometry


@pytest.fixture(scope="module")
def stage_design(plant_cls):
    """The default stage's PI design (the probe's parameters do not enter it)."""
    return design_for_stage(plant_cls(sample=flat()))


def _plane(img, x, y):
    """Least-squares plane z = a x + b y + c through an image; (a, b) and the std of a
    and b from the residuals."""
    xx, yy = np.meshgrid(x, y)
    a = np.column_stack([xx.ravel(), yy.ravel(), np.ones(xx.size)])
    coef, *_ = np.linalg.lstsq(a, img.ravel(), rcond=None)
    res = np.std(img.ravel() - a @ coef)
    return coef[:2], (res / math.sqrt(np.sum((xx - xx.mean()) ** 2)),
                      res / math.sqrt(np.sum((yy - yy.mean()) ** 2)))


def test_plane_fit_of_a_scanned_image_recovers_the_tilt(plant_cls, stage_design):
    """A flat sample tilted by (tx, ty), scanned in closed loop: the plane fit of the
    height image (the stage sensor's) gives (tx, ty) within 5 sigma of the fit's residuals.
    The two pixels after each turnaround are left out: the scanner's and the servo's
    transients there are not the sample's. The trace's: the retrace carries the slow axis
    to the next line (ScanConfig.slow_axis "retrace"), so its pixels lie between lines."""
    tilt = (1e-2, -5e-3)
    plant = plant_cls(sample=flat(), probe={"sample_tilt_x": tilt[0], "sample_tilt_y": tilt[1]})
    cfg = ScanConfig(rc=False, lines=6, size_m=1e-6, height_m=1e-6, pixels=16,
                     speed_m_s=20e-6)
    r = scan(plant, cfg, design=stage_design)
    x = -cfg.size_m / 2 + (np.arange(cfg.pixels) + 0.5) * cfg.size_m / cfg.pixels
    y = np.array([line_y(cfg, i) for i in range(cfg.lines)])
    keep = slice(2, None)
    (a, b), (sa, sb) = _plane(r.trace["height_sensor_m"][:, keep], x[keep], y)
    assert abs(a - tilt[0]) < 5 * sa and abs(b - tilt[1]) < 5 * sb, (a, b, sa, sb)


def test_drift_rate_between_lines_of_the_same_area(plant_cls, stage_design, tmp_path):
    """The same line scanned again and again over a grating's rising edge, with the sample
    drifting: between lines a line period T apart the plateau's height rises by drift_z T
    and the edge moves by drift_x T. The edge is located by the centroid of the height's
    gradient; its error, a tenth of a pixel (8 nm), over the 30 nm of three lines' drift is
    the tolerance on drift_x (3 %); the plateaus' means are exact to the servo's
    numerics (1e-4). The scan's summary.json names the instrument."""
    drift_x, drift_z = 1e-7, 2e-8
    plant = plant_cls(instrument=instrument.Instrument(name="drifting", drift_x_m_s=drift_x,
                                                       drift_z_m_s=drift_z))
    cfg = ScanConfig(rc=False, lines=4, size_m=1e-6, center_m=(-0.75e-6, 0.0), pixels=125,
                     speed_m_s=20e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ContactLawWarning)  # the edge's peak indentation
        img = scan(plant, cfg, design=stage_design, out=tmp_path).trace["height_sensor_m"]
    assert json.loads((tmp_path / "summary.json").read_text())["instrument"] == "drifting"
    period = 2 * cfg.size_m / cfg.speed_m_s
    x = cfg.center_m[0] - cfg.size_m / 2 + (np.arange(cfg.pixels) + 0.5) * cfg.size_m / cfg.pixels
    xm = 0.5 * (x[1:] + x[:-1])
    low = img[:, 5:40].mean(axis=1)
    assert np.allclose(np.diff(low) / period, drift_z, rtol=1e-4)
    edges = []
    for row in img:
        g = np.diff(row)
        k = int(np.argmax(g))
        w = slice(k - 20, k + 20)
        edges.append(np.sum(xm[w] * g[w]) / np.sum(g[w]))
    rate = (edges[-1] - edges[0]) / ((cfg.lines - 1) * period)
    assert abs(rate / drift_x - 1) < 0.03, rate


def _surface_at_rest(plant_cls, x, y, **probe):
    """The surface under the tip with the scanner held at (x, y) (m), one servo period."""
    plant = plant_cls(sample=flat(), probe=probe)
    plant.reset(FAR_Z, x, y)
    return plant.step(FAR_Z, x, y).surface_height_m


def test_scanner_bow_and_coupling_by_their_closed_form(plant_cls):
    """On a flat sample the surface under the tip, the scanner at rest at (x, y), rises by
    scanner_bow (x^2 + y^2) + xz_coupling x over that of the ideal scanner (x, y the
    scanner's displacement, not the sample point under the tip, which is (-x, -y))."""
    bow, xz = 2e-3, 1e-3
    for x, y in ((0.0, 0.0), (20e-6, 0.0), (-30e-6, 10e-6), (5e-6, -40e-6)):
        base = _surface_at_rest(plant_cls, x, y)
        dz = _surface_at_rest(plant_cls, x, y, scanner_bow=bow, xz_coupling=xz) - base
        want = bow * (x * x + y * y) + xz * x
        assert abs(dz - want) <= 1e-12 * max(abs(want), 1e-9), (x, y, dz, want)


def test_floor_vibration_tones_on_the_gap(plant_cls):
    """The floor's tones move the surface under the tip by sum a_i sin(2 pi f_i t), t the
    time of the measurement; a tone of amplitude 0 is off."""
    amps, freqs = (1e-9, 0.0, 3e-10), (120.0, 50.0, 1e3)
    ideal = plant_cls(sample=flat())
    plant = plant_cls(sample=flat(), probe={"floor_vibration_amplitudes": list(amps),
                                            "floor_vibration_frequencies": list(freqs)})
    for p in (ideal, plant):
        p.reset(FAR_Z)
    for _ in range(60):
        m0, m = ideal.step(FAR_Z), plant.step(FAR_Z)
        want = sum(a * math.sin(2 * math.pi * f * m.time_s)
                   for a, f in zip(amps, freqs, strict=True))
        assert abs(m.surface_height_m - m0.surface_height_m - want) < 1e-18


# ---------------------------------------------------------------- the amplitude ADC


def _amplitude_ramp(plant_cls, ticks, **probe):
    """The lock-in and RMS amplitudes of a free lever whose drive rises slowly from 10 to
    50 nm of free amplitude (0.1 code of a 10-bit ADC over 100 nm a servo period)."""
    plant = plant_cls(sample=flat(), probe={"free_amplitude": 10e-9, **probe})
    plant.reset(FAR_Z)
    out = []
    for i in range(ticks):
        plant.set_drive(free_amplitude_m=10e-9 + 40e-9 * i / ticks)
        m = plant.step(FAR_Z)
        out.append((m.lockin_amplitude_m, m.rms_amplitude_m))
    return np.array(out)[20:]  # after the ring-up


def test_amplitude_adc_step_and_uniform_error(plant_cls):
    """amplitude_adc_bits over amplitude_adc_range: each reading is a whole number of steps
    range / 2^bits, and the error against the same run without the ADC is uniform over a
    step: mean 0 within 5 step / sqrt(12 n), variance step^2 / 12 within 5 times its
    estimate's std (0.894 / sqrt(n) of it for a uniform error)."""
    bits, full = 10, 100e-9
    step = full / 2**bits
    exact = _amplitude_ramp(plant_cls, 2000)
    read = _amplitude_ramp(plant_cls, 2000, amplitude_adc_bits=bits, amplitude_adc_range=full)
    assert np.array_equal(read, np.round(read / step) * step)
    assert np.min(np.diff(np.unique(read[:, 0]))) == pytest.approx(step, rel=1e-12)
    err = read - exact
    n = len(err)
    assert np.all(np.abs(err) <= step / 2 * (1 + 1e-9))
    for e in err.T:
        assert abs(np.mean(e)) < 5 * step / math.sqrt(12 * n)
        assert abs(np.var(e) / (step**2 / 12) - 1) < 5 * 0.894 / math.sqrt(n)


def test_amplitude_adc_saturates_at_its_top_code(plant_cls):
    """Beyond its range the ADC reads its top code, range (1 - 2^-bits)."""
    bits, full = 8, 30e-9
    plant = plant_cls(sample=flat(), probe={"amplitude_adc_bits": bits,
                                            "amplitude_adc_range": full})
    plant.reset(FAR_Z)
    for _ in range(20):
        m = plant.step(FAR_Z)
    top = full * (1 - 2.0**-bits)
    assert m.lockin_amplitude_m == top and m.rms_amplitude_m == top


# ---------------------------------------------------------------- the presets


def _probe_half(inst):
    """inst with its stage side off (the stage's attributes land with afm_servo.c's)."""
    stage_off = {f.name: f.default for f in instrument.value_fields()
                 if f.metadata["plugin"] == instrument.STAGE}
    return dataclasses.replace(inst, name=f"{inst.name} (probe side)", **stage_off)


def test_ideal_is_the_model_as_it_is(plant_cls):
    """instrument="ideal" (the default) sets nothing: the same configuration and the same
    numbers bit for bit; every one of its values is the off value."""
    assert instrument.IDEAL.attributes(instrument.PROBE) == {}
    assert instrument.IDEAL.attributes(instrument.STAGE) == {}
    plants = [plant_cls(), plant_cls(instrument="ideal")]
    assert plants[0].config == plants[1].config
    rows = [[p.step(9.6e-6) for _ in range(5)] for p in plants]
    assert rows[0] == rows[1]


def test_every_lab_value_has_its_unit_doc_and_source():
    for f in instrument.value_fields():
        assert f.metadata["unit"] and f.metadata["doc"], f.name
        assert instrument.LAB.sources.get(f.name), f.name
    lines = instrument.LAB.describe()
    assert len(lines) == 1 + len(instrument.value_fields())
    assert instrument.LAB.resolutions(20e-6) == {"amplitude_adc_m_per_lsb": 100e-9 / 2**16,
                                                 "dac_m_per_lsb": 20e-6 / 2**16,
                                                 "sensor_adc_m_per_lsb": 20e-6 / 2**16}


def test_lab_probe_side_reaches_the_probe(plant_cls):
    """The lab preset's probe side sets the probe's attributes (one place: Instrument.apply),
    and its effects show: the amplitude read in whole ADC steps, the surface tilted."""
    lab = _probe_half(instrument.LAB)
    plant = plant_cls(sample=flat(), instrument=lab)
    for attr, text in instrument.LAB.attributes(instrument.PROBE).items():
        assert plant.config[attr] == text
    plant.reset(FAR_Z, -20e-6, 0.0)
    for _ in range(10):
        m = plant.step(FAR_Z, -20e-6, 0.0)
    step = 100e-9 / 2**16
    assert m.lockin_amplitude_m == round(m.lockin_amplitude_m / step) * step
    ideal = plant_cls(sample=flat())
    ideal.reset(FAR_Z, -20e-6, 0.0)
    for _ in range(10):
        m0 = ideal.step(FAR_Z, -20e-6, 0.0)
    # the sample point under the tip is (20 um, 0): tilt, bow and coupling there
    want = 1e-3 * 20e-6 + 4.0 * (20e-6) ** 2 + 1e-4 * -20e-6
    assert abs(m.surface_height_m - m0.surface_height_m - want) < 2e-10  # + drift, tones


def test_lab_builds_with_its_stage_side(plant_cls):
    plant = plant_cls(instrument="lab")
    for attr, text in instrument.LAB.attributes(instrument.STAGE).items():
        assert plant.servo_config()[attr] == text
    plant.step(9.6e-6)


def test_instrument_file_round_trip_and_refusals(tmp_path):
    """A JSON file of field names gives the instrument they name; an unknown key is refused
    by name, a bad value with the value and its limit."""
    good = tmp_path / "bench.json"
    good.write_text(json.dumps({"name": "bench", "detector_noise_density_m_rthz": 2e-13,
                                "floor_vibration_amplitudes_m": [1e-10],
                                "floor_vibration_frequencies_hz": [50],
                                "sources": {"detector_noise_density_m_rthz": "measured"}}))
    inst = instrument.load(good)
    assert inst.name == "bench" and inst.detector_noise_density_m_rthz == 2e-13
    assert inst.label == str(good) and not inst.is_ideal and instrument.IDEAL.is_ideal
    assert inst.attributes(instrument.PROBE) == {"detector_noise_density": "2e-13",
                                                 "floor_vibration_amplitudes": "1e-10",
                                                 "floor_vibration_frequencies": "50.0"}
    assert instrument.load("lab") is instrument.LAB and instrument.load(None) is instrument.IDEAL
    for content, words in (({"detector_noise_density": 1e-13}, "unknown key "
                                                                "'detector_noise_density'"),
                           ({"drift_x_m_s": "fast"}, "drift_x_m_s='fast': must be a finite"),
                           ({"detector_noise_corner_hz": -1}, "-1.0 must be >= 0"),
                           ({"amplitude_adc_bits": 40}, "40.0 must be <= 32"),
                           ({"servo": "half"}, "servo='half': must be closed or open")):
        bad = tmp_path / "bad.json"
        bad.write_text(json.dumps(content))
        with pytest.raises(ValueError, match=re.escape(words)):
            instrument.load(bad)
    with pytest.raises(ValueError, match="is not one of ideal, lab"):
        instrument.load("bench")


def test_cli_instrument_option(tmp_path, capsys):
    """--instrument FILE.json reaches the plant (info lists each value and the converters'
    resolutions); a bad name is one line naming the option as typed."""
    from afmsim import cli

    path = tmp_path / "det.json"
    path.write_text(json.dumps({"name": "det", "amplitude_adc_bits": 12,
                                "amplitude_adc_range_m": 1e-7}))
    assert cli.main(["info", "--instrument", str(path)]) == 0
    out = capsys.readouterr().out
    assert "instrument: det" in out and "amplitude_adc_bits = 12 bit" in out
    assert f"amplitude_adc_m_per_lsb = {1e-7 / 4096:.4g} m" in out
    assert "dac_m_per_lsb = off" in out
    assert cli.main(["info", "--instrument", "bench"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["afmsim: error: --instrument bench: instrument 'bench' is not one of "
                   "ideal, lab nor a .json file"]


def test_env_passes_its_instrument_to_the_plant():
    from afmsim.env import ZScanEnv

    env = ZScanEnv(ScanConfig(lines=1, size_m=0.2e-6, pixels=4), samples=("step",),
                     instrument=_probe_half(instrument.LAB))
    assert env.plant.instrument.name == "lab (probe side)"
    assert env.plant.config["detector_noise_density"] == "1e-13"


def test_compiled_loop_matches_python_with_the_lab_probe_side(plant_cls, stage_design):
    """The instrument acts inside the plant's tick, which the compiled loop and Plant.step
    share: a scan with the lab preset's probe side gives the same numbers bit for bit."""
    cfg = ScanConfig(lines=2, size_m=0.3e-6, pixels=8, speed_m_s=20e-6)
    runs = []
    for compiled in (True, False):
        plant = plant_cls(instrument=_probe_half(instrument.LAB))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ContactLawWarning)
            r = scan(plant, cfg, design=stage_design, compiled=compiled)
        runs.append(r)
    for name, img in runs[0].trace.items():
        assert np.array_equal(img, runs[1].trace[name]), name
    assert runs[0].summary == runs[1].summary
