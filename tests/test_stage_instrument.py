"""The z stage as an instrument (afm_servo.c, afm_piezo.c): its sensor's and amplifier's
noise against their densities and the loop that shapes them, its converters' steps, the
piezo's hysteresis and creep against their closed forms, the open stage; and the table
the stage's parameters come from (afm_servo_params.h)."""

import mujoco
import numpy as np
import pytest
from scipy import signal

from afmsim import stagefit
from afmsim.parameters import STAGE_KEYS, StageParameterError
from afmsim.plant import Plant, PlantBatch

H = 2e-5  # the default model's MuJoCo step, s
T = 2e-4  # its servo period, s
Z0 = 2e-6  # the stage held here: the tip 8 um above the holder, far from any contact
NPERSEG = 512  # Welch's segments: 9.8 Hz bins at the servo rate
SKIP = 2000  # ticks dropped while the noise filters and the loop reach their steady state


def record(plant, n, z=Z0):
    """n ticks at the command z: the reported stage_z and the true joint position."""
    j = plant.model.joint("stage_z").qposadr[0]
    rep, true = np.empty(n), np.empty(n)
    for i in range(n):
        rep[i] = plant.step(z).stage_z_m
        true[i] = plant.data.qpos[j]
    return rep[SKIP:], true[SKIP:]


def band_ratio(x, expected, bands):
    """Welch's PSD of x (one-sided, at the servo rate) over the expected one (a function
    of f), averaged in each band; with the tolerance the record length gives: each bin's
    relative spread is sqrt(1.06 / K) over K Hann segments at 50 % overlap, and neighbours
    are correlated, so a band of B bins counts as B / 2 independent ones (4 sigma)."""
    f, p = signal.welch(x, fs=1 / T, nperseg=NPERSEG)
    k = 2 * x.size // NPERSEG - 1
    out = []
    for lo, hi in bands:
        s = (f >= lo) & (f < hi)
        out.append((float(np.mean(p[s] / expected(f[s]))),
                    4 * np.sqrt(1.06 / (k * s.sum() / 2))))
    return out


def lowpass_psd_50k(f, density, fc):
    """Two-sided PSD at the MuJoCo step rate of the sensor noise (afm_piezo.h): white of
    one-sided density `density` through the exact first-order low-pass at fc."""
    a = np.exp(-2 * np.pi * fc * H) if fc > 0 else 0.0
    white = density**2 / 2
    return white * (1 - a) ** 2 / np.abs(1 - a * np.exp(-2j * np.pi * f * H)) ** 2


def decimated(two_sided_50k):
    """One-sided PSD at the servo rate (1 Hz grid, 0 .. 5 kHz) of a process whose
    two-sided PSD at the step rate is given on a 1 Hz grid (0 .. 50 kHz): read every 10th
    step, its 10 images fold onto 0 .. 5 kHz."""
    return 2 * sum(np.roll(two_sided_50k, -5000 * m)[:5000] for m in range(10))


def on_grid(pdec):
    return lambda f: np.interp(f, np.arange(pdec.size), pdec)


def loop_response(plant):
    """The stage loop's complementary sensitivity T on a 1 Hz grid up to the step rate,
    identified: the response of the stage alone (stagefit.stage_only, the plant's flexure
    and servo) to a one-step command pulse. Sensor noise enters the servo's error where
    the (delayed) command does, so the position follows it by -T (the latency only shifts
    the phase)."""
    m = stagefit.stage_only(stagefit.from_plant(plant), H)
    d = mujoco.MjData(m)
    g = np.empty(int(round(1 / H)))
    for k in range(g.size):
        g[k] = d.qpos[0]
        d.ctrl[0] = 1.0 if k == 0 else 0.0
        mujoco.mj_step(m, d)
    return np.fft.fft(g)


F50 = np.arange(int(round(1 / H)), dtype=float)  # 1 Hz grid over the step rate


def test_sensor_noise_reported_and_followed_by_the_stage():
    """The reported height carries the sensor noise at its density and bandwidth; the
    stage itself follows that noise by the loop's |T|^2 (its true position), and the
    reported height is the true position plus the noise the servo saw."""
    density, fc = 1e-11, 300.0
    plant = Plant(stage={"sensor_noise_density": density, "sensor_bandwidth": fc, "seed": 3})
    plant.reset(Z0)
    rep, true = record(plant, 16384)
    noise = rep - true
    sn = decimated(lowpass_psd_50k(F50, density, fc))
    bands = ((20, 150), (150, 400), (400, 1000), (1000, 2400))
    for (lo, hi), (r, tol) in zip(bands, band_ratio(noise, on_grid(sn), bands), strict=True):
        assert abs(r - 1) < tol, f"sensor noise {lo}-{hi} Hz: PSD {r:.3f} of the law"
    ty = decimated(np.abs(loop_response(plant)) ** 2 * lowpass_psd_50k(F50, density, fc))
    for (lo, hi), (r, tol) in zip(bands, band_ratio(true - true.mean(), on_grid(ty), bands),
                                  strict=True):
        assert abs(r - 1) < tol, f"stage position {lo}-{hi} Hz: PSD {r:.3f} of |T|^2 S_n"


def test_white_sensor_noise_at_the_step_rate():
    """Bandwidth 0: white at the MuJoCo step rate, read every servo period: its variance
    density^2 / (2 h) folds into 0 .. 2.5 kHz, 10 density^2 at the servo rate."""
    density = 2e-12
    plant = Plant(stage={"sensor_noise_density": density})
    plant.reset(Z0)
    rep, true = record(plant, 6000)
    noise = rep - true
    n = noise.size  # the variance's estimate is chi^2 with n degrees: 4 sigma
    assert noise.var() / (density**2 / (2 * H)) == pytest.approx(1, abs=4 * np.sqrt(2 / n))
    (r, tol), = band_ratio(noise, lambda f: 10 * density**2 + 0 * f, ((20, 2400),))
    assert abs(r - 1) < tol


def test_amplifier_noise_as_free_stroke_on_the_open_stage():
    """The amplifier's noise on the open stage: the position's PSD is its density times
    |G|^2, G the flexure's response to the stroke (identified from a one-step pulse of
    the same plant, with no amplifier lag or latency in the way)."""
    density = 5e-12
    cfg = {"servo": "open", "tau": 0, "delay": 0}
    plant = Plant(stage=cfg | {"amplifier_noise_density": density, "seed": 5})
    plant.reset(Z0)
    _, true = record(plant, 12000)
    probe = Plant(stage=cfg)
    probe.reset(Z0)
    m, d, act = probe.model, probe.data, probe.actuators["stage_z"]
    j = m.joint("stage_z").qposadr[0]
    g = np.empty(F50.size)
    for k in range(g.size):
        g[k] = (d.qpos[j] - Z0) / 1e-9
        d.ctrl[act] = Z0 + (1e-9 if k == 0 else 0.0)
        mujoco.mj_step(m, d)
    sy = decimated(np.abs(np.fft.fft(g)) ** 2 * density**2 / 2)
    bands = ((20, 300), (300, 700), (700, 1500))
    for (lo, hi), (r, tol) in zip(bands, band_ratio(true - true.mean(), on_grid(sy), bands),
                                  strict=True):
        assert abs(r - 1) < tol, f"open stage {lo}-{hi} Hz: PSD {r:.3f} of |G|^2 S_a"


def test_noise_is_seeded_and_restored_with_the_state():
    """Same seed, same noise; another seed, another; a saved state continues bit for
    bit (the noise's counter and filter are in plugin_state)."""
    cfg = {"sensor_noise_density": 1e-11, "sensor_bandwidth": 500, "amplifier_noise_density":
           1e-12}
    a, b, c = (Plant(stage=cfg | {"seed": s}) for s in (1, 1, 2))
    runs = []
    for p in (a, b, c):
        p.reset(Z0)
        runs.append([p.step(Z0).stage_z_m for _ in range(50)])
    assert runs[0] == runs[1] and runs[0] != runs[2]
    state = a.get_state()
    first = [a.step(Z0).stage_z_m for _ in range(20)]
    a.set_state(state)
    assert [a.step(Z0).stage_z_m for _ in range(20)] == first
    with pytest.raises(ValueError, match="batch"):
        PlantBatch(a, 2)


def test_stage_table_and_overrides():
    """Plant(stage=...) is checked against the plugin's table, before anything is built;
    the plugin itself refuses what the table cannot say."""
    assert {"sensor_noise_density", "dac_bits", "hysteresis_ratio", "creep_ratio", "servo",
            "seed"} <= set(STAGE_KEYS)
    assert STAGE_KEYS["sensor_noise_density"][0] == "m/sqrt(Hz)"
    with pytest.raises(StageParameterError, match=r"dac_bits=2\.5.*whole"):
        Plant(stage={"dac_bits": 2.5})
    with pytest.raises(StageParameterError, match="servo='half'.*closed, open"):
        Plant(stage={"servo": "half"})
    with pytest.raises(ValueError, match="unknown stage parameter 'gain'"):
        Plant(stage={"gain": 1})
    with pytest.raises(ValueError, match="creep_ratio=0.02 needs 0 < creep_time_min"):
        Plant(stage={"creep_ratio": 0.02, "creep_time_min": 1, "creep_time_max": 0.5})
    with pytest.raises(ValueError, match="hysteresis_ratio=0.1 must be < 0"):
        Plant(stage={"hysteresis_ratio": 0.1, "hysteresis_operators": 1})


def codes(v, lsb, lo=0.0):
    """v in steps of lsb from lo (the travel's start)."""
    return (np.asarray(v) - lo) / lsb


def uniform_checks(err, lsb, what):
    """err against the uniform error of a converter of step lsb: within +-lsb / 2, its
    variance lsb^2 / 12 (the estimate's relative spread is 0.894 / sqrt(n) for a uniform
    variable: 4 sigma), and Kolmogorov-Smirnov's test at the 0.1 % level."""
    from scipy import stats

    n = err.size
    assert np.all(np.abs(err) <= lsb / 2 * (1 + 1e-9)), what
    assert np.var(err) / (lsb**2 / 12) == pytest.approx(1, abs=4 * 0.894 / np.sqrt(n)), what
    assert stats.kstest(err / lsb, stats.uniform(-0.5, 1).cdf).pvalue > 1e-3, what


def test_dac_quantises_the_command():
    """dac_bits: the stage follows the command rounded to the DAC's codes (the same
    positions, bit for bit, as a stage without a DAC given the rounded commands), it
    settles on the codes, and the settled position's error is uniform over one step."""
    bits = 8
    lsb = 20e-6 / (2**bits - 1)  # the actuator's ctrlrange, both ends codes
    z = np.random.default_rng(0).uniform(0.5e-6, 4e-6, 80)
    dac, plain = Plant(stage={"dac_bits": bits}), Plant()
    q = np.round(z / lsb) * lsb
    assert dac.reset(z[0]).stage_z_m == q[0]  # the hold rests where the command lands
    plain.reset(q[0])
    settled = []
    for zi, qi in zip(z, q, strict=True):
        a = [dac.step(zi).stage_z_m for _ in range(100)]
        b = [plain.step(qi).stage_z_m for _ in range(100)]
        assert a == b
        settled.append(a[-1])
    # after 100 ticks (20 ms) the stage is within 1e-4 of a step (<= 45 codes) of its end
    k = codes(settled, lsb)
    assert np.all(np.abs(k - np.round(k)) < 0.01)
    assert len(set(np.round(k))) > 20
    uniform_checks(np.asarray(settled) - z, lsb, "DAC error")


def test_adc_quantises_the_reported_sensor():
    """sensor_adc_bits: the reported stage_z is on the ADC's codes over the travel, its
    error against the true position uniform over one step (a slow ramp across 180
    codes)."""
    bits = 10
    lsb = 20e-6 / (2**bits - 1)
    plant = Plant(stage={"sensor_adc_bits": bits})
    j = plant.model.joint("stage_z").qposadr[0]
    plant.reset(0.5e-6)
    rep, true = [], []
    for z in np.linspace(0.5e-6, 4e-6, 5000):
        rep.append(plant.step(z).stage_z_m)
        true.append(plant.data.qpos[j])
    k = codes(rep, lsb)
    assert np.all(np.abs(k - np.round(k)) < 1e-6)
    assert np.unique(np.diff(np.unique(np.round(k)))).tolist() == [1.0]  # every code seen
    uniform_checks(np.asarray(rep) - np.asarray(true), lsb, "ADC error")
