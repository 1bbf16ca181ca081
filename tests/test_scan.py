"""Closed-loop tapping-mode scans of the grating (paper Section VI-B)."""

import numpy as np
import pytest

from afmsim.design import design_for_stage
from afmsim.raster import ScanConfig
from afmsim.scan import scan


@pytest.fixture(scope="module")
def plant_design():
    from afmsim import Plant

    plant = Plant()
    return plant, design_for_stage(plant)


def edges(x, h, level):
    """x of the rising crossings of h through level, linearly interpolated."""
    up = np.nonzero((h[:-1] < level) & (h[1:] >= level))[0]
    return x[up] + (level - h[up]) * (x[up + 1] - x[up]) / (h[up + 1] - h[up])


def test_slow_scan_images_the_grating(plant_design):
    """3 um/s over 6.6 um (two rising edges): pitch within 1 %, step height within 2 %."""
    plant, d = plant_design
    r = scan(plant, ScanConfig(size_m=6.6e-6, lines=1, pixels=660, speed_m_s=3e-6, rc=False),
             design=d)
    half = r.meta["ticks_per_line"] // 2
    x = r.profile["x_m"][:half]
    h = -r.profile["stage_z_m"][:half]
    lo, hi = np.percentile(h, 25), np.percentile(h, 75)
    mid = 0.5 * (lo + hi)
    step = np.median(h[h > mid]) - np.median(h[h < mid])
    assert abs(step / 82.5e-9 - 1) < 0.02
    e = edges(x, h, mid)
    assert len(e) == 2
    assert abs((e[1] - e[0]) / 3e-6 - 1) < 0.01


def test_rc_beats_pi_at_21_um_s(plant_design):
    plant, d = plant_design
    res = {rc: scan(plant, ScanConfig(rc=rc, lines=4, speed_m_s=21e-6), design=d)
           for rc in (False, True)}
    assert res[True].summary["cse"] < res[False].summary["cse"]
    assert (res[True].summary["true_force_deviation_rms_n"]
            < res[False].summary["true_force_deviation_rms_n"])


def test_engage_force_is_bounded(plant_design):
    """The engage from 300 nm above closes the gap with a peak force no larger than
    1.5 times the steady tapping peak at the setpoint on the same spot."""
    plant, d = plant_design
    r = scan(plant, ScanConfig(rc=False, lines=1, size_m=0.2e-6, pixels=8), design=d)
    plant.reset(r.engage["z_m"], 0.1e-6, 0.0)
    steady = max(plant.step(r.engage["z_m"], 0.1e-6, 0.0).peak_force_n for _ in range(40))
    assert r.engage["peak_force_n"] <= 1.5 * steady
    assert r.engage["time_s"] < 1.0


def test_interrupted_scan_keeps_finished_lines(plant_design, tmp_path):
    plant, d = plant_design

    def stop_after_two(line, signals, images):
        if line == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        scan(plant, ScanConfig(lines=5, size_m=0.5e-6, pixels=16, height_m=0.4e-6),
             design=d, out=tmp_path, on_line=stop_after_two)
    img = np.load(tmp_path / "trace_height_sensor_m.npy")
    assert np.isfinite(img[:2]).all() and np.isnan(img[2:]).all()


def test_an_interrupt_from_progress_keeps_the_line_it_reported(plant_design, tmp_path):
    """progress(n) comes after the line is kept: an interrupt raised in it (as --compare's
    workers raise theirs) loses none of the lines it reported."""
    import json

    plant, d = plant_design
    reported = []

    def progress(n):
        reported.append(n)
        if len(reported) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        scan(plant, ScanConfig(lines=4, size_m=0.5e-6, pixels=16), design=d, out=tmp_path,
             progress=progress)
    summary = json.loads((tmp_path / "summary.json").read_text())["summary"]
    assert summary["lines_done"] == 2 and np.isfinite(summary["cse"])
    img = np.load(tmp_path / "trace_height_sensor_m.npy")
    assert np.isfinite(img[:2]).all() and np.isnan(img[2:]).all()


@pytest.mark.parametrize("kwargs,fragment", [
    ({"speed_m_s": 0.0}, "speed"),
    ({"speed_m_s": -1e-6}, "speed"),
    ({"setpoint_ratio": 1.0}, "setpoint_ratio"),
    ({"setpoint_ratio": 0.0}, "setpoint_ratio"),
    ({"size_m": 200e-6}, "travel"),
    ({"size_m": 20e-6}, "heightfield"),
])
def test_bad_scan_input_is_refused(plant_design, kwargs, fragment):
    plant, d = plant_design
    with pytest.raises(ValueError, match=fragment):
        scan(plant, ScanConfig(**kwargs), design=d)


def test_bad_height_maps_are_refused():
    from afmsim.samples import HeightMap

    with pytest.raises(ValueError, match="NaN"):
        HeightMap(np.array([[0.0, np.nan], [0.0, 1e-9]]), 1e-6, 1e-6)
    with pytest.raises(ValueError, match="2-D"):
        HeightMap(np.zeros(5), 1e-6, 1e-6)


def test_scan_command_writes_results_and_a_valid_recording(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "scan"
    r = subprocess.run([sys.executable, "-m", "afmsim.cli", "scan", "--lines", "2",
                        "--out", str(out)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "CSE" in r.stdout
    s = json.loads((out / "summary.json").read_text())["summary"]
    assert s["cse"] > 0
    assert np.isfinite(np.load(out / "trace_height_sensor_m.npy")).all()
    rerun = Path(sys.executable).with_name("rerun")
    v = subprocess.run([str(rerun), "rrd", "verify", str(out / "scan.rrd")],
                       capture_output=True, text=True)
    assert v.returncode == 0, v.stderr


def test_rotated_grating_is_imaged_at_its_angle():
    """The grating rotated by 45 degrees: an edge followed from line to line lies on
    x cos(a) + y sin(a) = const, so x(y) has slope -tan(a): within 1 degree of 45.
    (The controller's lag shifts every trace's edges alike and cancels.)"""
    from afmsim import Plant, grating

    plant = Plant(sample=grating(angle_rad=np.pi / 4, half_x_m=4e-6, half_y_m=4e-6,
                                 pixel_m=10e-9))
    d = design_for_stage(plant)
    cfg = ScanConfig(size_m=6e-6, height_m=6e-6, lines=12, pixels=300, speed_m_s=21e-6)
    r = scan(plant, cfg, design=d)
    img = r.trace["height_sensor_m"]
    x = -cfg.size_m / 2 + (np.arange(cfg.pixels) + 0.5) * cfg.size_m / cfg.pixels
    y = np.linspace(-cfg.height_m / 2, cfg.height_m / 2, cfg.lines)
    mid = 0.5 * (np.percentile(img, 10) + np.percentile(img, 90))
    # rising edges, away from the turn-around at the start of each trace
    rows = [e[(e > x[0] + 0.5e-6) & (e < x[-1] - 0.2e-6)] for e in (edges(x, r_, mid)
                                                                     for r_ in img)]
    # the same edge in consecutive lines: edges of one line are pitch / cos(a) = 4.2 um
    # apart along x, far more than the shift from line to line
    shifts = [b - a for r0, r1 in zip(rows[:-1], rows[1:], strict=True) for a in r0 for b in r1
              if abs(b - a) < 1.5e-6]
    assert len(shifts) >= 8
    slope = np.median(shifts) / (y[1] - y[0])
    angle = np.degrees(np.arctan(-slope))
    assert abs(angle - 45) < 1.0


def test_user_height_maps(tmp_path):
    from PIL import Image

    from afmsim import load_height_map

    h = np.zeros((20, 30))
    h[:, 15:] = 50e-9
    np.save(tmp_path / "m.npy", h)
    hm = load_height_map(tmp_path / "m.npy", 10e-9)
    assert hm.heights_m.shape == (20, 30) and hm.elevation_m == pytest.approx(50e-9)
    Image.fromarray((h / 1e-9).astype(np.uint16)).save(tmp_path / "m.png")
    hp = load_height_map(tmp_path / "m.png", 10e-9, height_scale_m=1e-9)
    assert np.allclose(hp.heights_m, np.flipud(h))
    (tmp_path / "bad.npy").write_bytes(b"not a numpy file")
    with pytest.raises(ValueError, match="cannot read"):
        load_height_map(tmp_path / "bad.npy", 10e-9)
    bad = h.copy()
    bad[3, 4] = np.inf
    np.save(tmp_path / "inf.npy", bad)
    with pytest.raises(ValueError, match="NaN or infinite"):
        load_height_map(tmp_path / "inf.npy", 10e-9)


def test_slow_axis_paths():
    """The slow axis: "retrace" holds the line's y over the trace and reaches the next
    line's y at the retrace's end, "continuous" over the whole line, "step" jumps a
    pitch in the next line's first tick; the first two never move y by more than a
    pitch over the ticks they spread it over."""
    from afmsim.raster import SLOW_AXIS_MODES, line_y, line_y_path

    n = 101  # odd: the retrace has the one tick more
    for mode in SLOW_AXIS_MODES:
        cfg = ScanConfig(lines=3, height_m=2e-6, slow_axis=mode)
        pitch = line_y(cfg, 1) - line_y(cfg, 0)
        y = np.concatenate([line_y_path(cfg, i, n) for i in range(cfg.lines)])
        largest = np.max(np.abs(np.diff(np.r_[line_y(cfg, 0), y])))
        spread = {"retrace": n - n // 2, "continuous": n, "step": 1}[mode]
        assert largest == pytest.approx(pitch / spread, rel=1e-9)
        assert y[-1] == line_y(cfg, 2)  # the last line holds its y
        for i in range(cfg.lines - 1):
            line = y[i * n:(i + 1) * n]
            assert line[-1] == pytest.approx(line_y(cfg, i + (mode != "step")), abs=1e-18)
            if mode == "retrace":
                assert np.all(line[:n // 2] == line_y(cfg, i))
    with pytest.raises(ValueError, match="slow_axis 'jump'"):
        ScanConfig(slow_axis="jump").validate(None)


def _first_pixels(k_pixels, pixels, first, rest, line, sig, _images):
    """on_line: the largest peak indentation of the trace's first k_pixels, and of the
    rest of it, after line 0 (which follows the engage)."""
    half = sig["x_m"].size // 2
    k = k_pixels * half // pixels
    if line:
        first.append(sig["peak_indentation_m"][:k].max())
        rest.append(sig["peak_indentation_m"][k:half].max())


def test_first_pixels_of_a_trace_no_worse_than_the_rest(plant_design):
    """On the 45 deg grating a step edge crosses the trace's start between lines 1 and
    2 (0.2 um pitch): a slow axis that jumps the pitch in one tick drives the tip into
    it (over 0.5 R = 3.5 nm of indentation there, several times the rest of the
    traces), while y moved during the retrace leaves the first pixels of every trace
    within the indentation of the other pixels."""
    import functools
    import warnings

    from afmsim import Plant, metrics
    from afmsim.samples import rotated_grating

    plant = Plant(sample=rotated_grating())
    worst = {}
    for mode in ("step", "retrace"):
        cfg = ScanConfig(size_m=1.5e-6, lines=4, height_m=0.6e-6, pixels=32, rc=False,
                         center_m=(-0.4e-6, 0.0), slow_axis=mode)
        first, rest = [], []
        on_line = functools.partial(_first_pixels, 2, cfg.pixels, first, rest)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", metrics.ContactLawWarning)
            scan(plant, cfg, design=plant_design[1], on_line=on_line)
        worst[mode] = max(first), max(rest)
    limit = 0.5 * plant.probe_constants.tip_radius_m
    assert worst["step"][0] > max(limit, 2 * worst["step"][1]), worst
    assert worst["retrace"][0] <= worst["retrace"][1] < limit, worst


def test_lines_without_height_say_they_are_passes(capsys, tmp_path, monkeypatch):
    """`scan --lines N` without --height scans one line N times: a warning says so once
    the input is checked, before any work (here the design, interrupted); bad input is
    still its one error line; with --height the scan images an area and says nothing."""
    import afmsim.design
    from afmsim import cli

    def stop(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(afmsim.design, "design_for_scan", stop)
    out = str(tmp_path / "o")
    assert cli.main(["scan", "--lines", "3", "--rrd", "none", "--out", out]) == 130
    err = capsys.readouterr().err.splitlines()
    assert err[0] == ("afmsim: warning: --lines 3 without --height scans the same line 3 "
                      "times, not an area: give --height M to image 3 lines over M"), err
    assert cli.main(["scan", "--lines", "3", "--pixels", "1", "--out", out]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert cli.main(["scan", "--lines", "3", "--height", "1e-7", "--rrd", "none",
                     "--out", out]) == 130
    assert "warning" not in capsys.readouterr().err
