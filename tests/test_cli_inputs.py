"""The command line's inputs: what the physics cannot use and options that would have no
effect are refused in one line before any work; every probe parameter reaches the plugin
from every command that builds a plant; height maps are read as the README says."""

import math
import os
import struct
import sys

import numpy as np
import pytest

from afmsim import cli, samples
from afmsim.cli import common
from afmsim.parameters import PROBE_KEYS
from afmsim.plant import Plant


class _WorkStarted(AssertionError):
    """A design, a scan or a simulation started: the refusal came too late."""


@pytest.fixture
def no_work(monkeypatch):
    """Every entry to the work of the commands fails the test if it is called."""
    import afmsim.design
    import afmsim.reproduce
    import afmsim.scan
    import afmsim.stagefit
    import afmsim.sysid

    def started(*a, **k):
        raise _WorkStarted("work started before the refusal")

    for module, name in ((afmsim.design, "design_for_scan"), (afmsim.scan, "scan"),
                         (afmsim.design, "design_for_stage"),
                         (afmsim.sysid, "run_stage"), (afmsim.reproduce, "run"),
                         (afmsim.stagefit, "fit"), (Plant, "step")):
        monkeypatch.setattr(module, name, started)


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    from PIL import Image

    d = tmp_path_factory.mktemp("maps")
    h = np.zeros((20, 30))
    h[:, 15:] = 50e-9
    np.save(d / "m.npy", h)
    np.save(d / "mask.npy", h > 0)
    Image.fromarray(h.astype(np.float32)).save(d / "f32.tif")
    Image.fromarray(np.round(h / 1e-9).astype(np.uint16)).save(d / "u16.png")
    Image.fromarray(np.round(h / 1e-9).astype(np.uint8)).save(d / "u8.png")
    return d, h


CASES = [
    # what the physics cannot use
    (["scan", "--tip-radius", "0"], "--tip-radius 0: 0.0 must be > 0"),
    (["scan", "--tip-radius", "1"], "--tip-radius 1: the apex sphere must fit on the sample: "
                                    "at most 6e-06 m, half the longer side of its heightfield"),
    (["scan", "--probe", "tip_radius=1"], "--probe tip_radius=1: the apex sphere must fit"),
    (["scan", "--pitch", "1e-12"], "--pitch 1e-12 m is not resolved by the grating's 2e-09 m "
                                   "pixels: give at least 8e-09 m (4 pixels)"),
    (["scan", "--pitch", "2e-8", "--angle", "10"], "1e-08 m pixels: give at least 4e-08 m"),
    (["scan", "--pitch", "1"], "--pitch 1 m is wider than the grating's heightfield "
                               "(1.2e-05 m)"),
    # sysid's ARX degrees (not --na/--nb, which scan and track use for the RC's advances)
    (["sysid", "--den-degree", "0"], "--den-degree 0 and --num-degree 3: need --den-degree >= 1"),
    (["sysid", "--num-degree", "8"], "0 <= --num-degree <= --den-degree (a causal model)"),
    (["sysid", "--samples", "10"], "--samples 10 are too few for ARX 3/7: at least 18"),
    # options with no effect
    (["scan", "--sample", "flat", "--pitch", "2e-6"],
     "--pitch: no effect on the flat sample (options that shape the grating)"),
    (["scan", "--sample", "flat", "--sidewall-angle", "10"], "shape the grating"),
    (["scan", "--sample", "{d}/m.npy", "--angle", "5"], "--angle: no effect on"),
    (["scan", "--sample", "{d}/m.npy", "--height-scale", "1e-9"],
     "--height-scale: no effect on"),
    (["scan", "--channel", "1"], "--channel: no effect on the grating"),
    (["scan", "--pixel-size", "1e-9"], "--pixel-size: no effect on the grating"),
    (["scan", "--controller", "pi", "--nq", "5"], "--nq: no effect with --controller pi"),
    (["scan", "--controller", "pi", "--nb", "3"], "--nb: no effect with --controller pi"),
    (["scan", "--q-order", "6"], "--q-order 6 sets the poles of an allpole or butterworth q"),
    (["tap", "--spawn"], "--spawn shows the recording, and this run writes none"),
    (["scan", "--rrd", "none", "--spawn"], "--spawn shows the recording"),
    (["--model", "x.xml", "reproduce", "--out", "{t}/r"], "--model has no effect: afmsim "
                                                          "reproduce runs the built-in model"),
    (["--model", "x.xml", "stagefit"], "--model has no effect: afmsim stagefit"),
    (["--model", "a.xml", "scan", "--model", "b.xml"], "--model given twice"),
    # messages that name the flags and say why
    (["scan", "--sample", "{d}/u16.png"], "give --height-scale (m per count)"),
    (["scan", "--sample", "{d}/u16.png", "--height-scale", "1e-9", "--max-pixels", "10"],
     "(raise it with --max-pixels)"),
    (["scan", "--sample", "{d}/m.npy", "--pixel-size", "0"], "--pixel-size 0.0 must be > 0"),
    (["scan", "--sample", "{d}/u8.png", "--height-scale", "1e-9"],
     "an image of mode L holds no heights: give 16-bit grey counts (with --height-scale) or "
     "a float32 or float64 TIFF"),
    (["scan", "--sample", "{d}/mask.npy"], "the .npy holds booleans"),
    (["scan", "--rrd", "/dev/full"], "/dev/full is not a regular file"),
    (["scan", "--model", "{t}/none.xml"], "none.xml: model file not found"),
    # the probe's parameters
    (["scan", "--probe", "k=abc"], "--probe k=abc: 'abc' is not a number"),
    (["scan", "--probe", "q=0.1"], "--probe q=0.1: 0.1 must be > 0.5"),
    (["scan", "--probe", "nosuch=1"], "--probe nosuch=1: unknown probe parameter 'nosuch'"),
    (["scan", "--probe", "k"], "--probe 'k': give KEY=VALUE"),
    (["scan", "--probe", "force_model=maugis"], "'maugis' is not one of dmt, hertz, lj, jkr"),
    (["scan", "--probe", "nmodes=2.5"], "--probe nmodes=2.5: '2.5' is not a whole number"),
    (["scan", "--probe", "tip_radius=1e-9", "--tip-radius", "2e-9"],
     "--tip-radius 2e-09: tip_radius is already set by --probe tip_radius=1e-9"),
    (["scan", "--probe", "tip_shape=sphere", "--cone-angle", "10"],
     "--cone-angle 10 applies to the cone; the tip is a sphere (--probe tip_shape=sphere)"),
] + [([cmd, "--probe", "k=-1", *extra], "--probe k=-1: -1.0 must be > 0")
     for cmd, extra in (("info", ()), ("tap", ()), ("sysid", ("--out", "{t}/s")),
                        ("track", ("--out", "{t}/k")), ("scan", ()),
                        ("tune", ("--results", "{t}/t.jsonl")), ("reproduce", ("--out", "{t}/r")))]


@pytest.mark.parametrize("argv,message", CASES, ids=[" ".join(c[0][:4]) for c in CASES])
def test_refused_in_one_line_before_any_work(argv, message, maps, tmp_path, no_work, capsys):
    if "/dev/full" in argv and not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    argv = [a.format(d=maps[0], t=tmp_path) for a in argv]
    if "scan" in argv and "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("afmsim: error: "), err
    assert message in err[0], err[0]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="X11/Wayland displays")
def test_spawn_without_a_display_is_refused(tmp_path, monkeypatch, no_work, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["tap", "--spawn", "--rrd", str(tmp_path / "t.rrd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["afmsim: error: --spawn opens a viewer window, and there is no display "
                   "(DISPLAY and WAYLAND_DISPLAY are unset)"]


def test_every_plant_command_lists_every_probe_parameter(capsys):
    """--help of each command that builds a plant lists --model (but reproduce's, which
    runs the built-in model) and --probe with every key, its unit and the model's value."""
    from afmsim.plant import probe_defaults

    model = probe_defaults()
    for cmd in ("info", "tap", "sysid", "track", "scan", "tune", "reproduce"):
        with pytest.raises(SystemExit):
            cli.main([cmd, "--help"])
        out = capsys.readouterr().out
        assert "--probe KEY=VALUE" in out and ("--model MJCF" in out) == (cmd != "reproduce")
        # the table's columns: key, unit, the built-in model's value, meaning
        rows = {ln[2:30].strip(): (ln[31:41].strip(), ln[42:61].strip())
                for ln in out.splitlines() if ln[2:30].strip() in PROBE_KEYS}
        assert rows.keys() == PROBE_KEYS.keys(), cmd
        for key, (unit, value) in rows.items():
            assert unit == (PROBE_KEYS[key][0] or "-"), key
            assert value == model.get(key, "(plugin)"), key


def test_probe_options_reach_the_plugin():
    """The parsed options build a plant whose plugin runs with them: the free amplitude
    asked for is the one the lock-in reads far from the sample."""
    args = cli.build_parser().parse_args(
        ["scan", "--probe", "k=40", "--probe", "q=300", "--probe", "force_model=hertz",
         "--probe", "free_amplitude=30e-9", "--probe", "lockin_order=4",
         "--tip-radius", "9e-9", "--tip-shape", "sphere"])
    plant = Plant(args.model, probe=common.probe_overrides(args))
    for key, value in (("k", "40"), ("q", "300"), ("force_model", "hertz"),
                       ("free_amplitude", "30e-9"), ("lockin_order", "4"),
                       ("tip_radius", "9e-09"), ("tip_shape", "sphere")):
        assert plant.config[key] == value
    plant.reset(0.0)  # the tip 10 um above the sample: free oscillation
    for _ in range(40):  # 8 ms: the drive's ring-up (Q / (pi f0) = 0.27 ms) is long done
        m = plant.step(0.0)
    # the lock-in's ripple at twice the drive is below 1e-3 of the amplitude
    assert m.lockin_amplitude_m == pytest.approx(30e-9, rel=5e-3)


def test_info_prints_the_probe_parameters_set(capsys):
    assert cli.main(["info", "--probe", "k=40", "--probe", "hamaker=2e-19"]) == 0
    rows = {ln.split()[0]: ln.split()[1:] for ln in capsys.readouterr().out.splitlines()
            if ln.startswith("probe.")}
    assert rows["probe.k"] == ["40", "N/m"] and rows["probe.hamaker"] == ["2e-19", "J"]


def test_model_after_the_command(capsys):
    from afmsim.plant import default_model_path

    assert cli.main(["info", "--model", str(default_model_path())]) == 0
    assert f"model: {default_model_path()}" in capsys.readouterr().out


def _tap_forces(capsys, *extra) -> dict[str, float]:
    assert cli.main(["tap", "--duration", "0.004", *extra]) == 0
    out = capsys.readouterr().out
    return {ln[:27].strip(): float(ln[27:].split()[0]) for ln in out.splitlines()
            if "force" in ln}


def test_force_model_from_the_command_line_changes_tap(capsys):
    """The same tapping (deterministic: a rerun prints the same forces) with Hertz's
    force, which lacks DMT's adhesion in contact (H R / (6 a0^2) = 4.3 nN for the model's
    tip), peaks more than 1 nN away from DMT's. The mean force does not tell them apart:
    it is k times the mean deflection, which the stage height sets."""
    dmt = _tap_forces(capsys)
    assert _tap_forces(capsys, "--probe", "force_model=dmt") == dmt
    hertz = _tap_forces(capsys, "--probe", "force_model=hertz")
    assert abs(hertz["peak tip-sample force"] - dmt["peak tip-sample force"]) > 1.0


def test_float32_tiff_is_read_as_heights(maps, monkeypatch):
    """A float32 TIFF's values are heights in m (row 0 at +y, as images are), a
    --height-scale multiplies them; a 16-bit PNG's counts need one."""
    import afmsim.design

    d, h = maps
    hm = samples.load_height_map(d / "f32.tif", 10e-9)
    assert np.array_equal(hm.heights_m, np.flipud(h.astype(np.float32)).astype(float))
    hm = samples.load_height_map(d / "f32.tif", 10e-9, height_scale_m=2.0)
    assert hm.elevation_m == pytest.approx(100e-9, rel=1e-7)
    hm = samples.load_height_map(d / "u16.png", 10e-9, height_scale_m=1e-9)
    assert np.allclose(hm.heights_m, np.flipud(h), rtol=0, atol=1e-18)
    seen = {}

    class Reached(Exception):
        pass

    def design(plant, *a, **k):
        seen["heights"] = plant.sample.heights_m
        raise Reached

    monkeypatch.setattr(afmsim.design, "design_for_scan", design)
    with pytest.raises(Reached):
        cli.main(["scan", "--sample", str(d / "f32.tif"), "--pixel-size", "2e-7", "--rrd",
                  "none", "--out", str(d / "out")])
    assert seen["heights"].max() == pytest.approx(50e-9, rel=1e-7)
    assert seen["heights"].shape == h.shape


def _float64_tiff(path, a: np.ndarray, order: str = "<") -> None:
    """An uncompressed grey float64 TIFF of one strip, as AFM tools write (PIL cannot)."""
    h, w = a.shape
    data = a.astype(order + "f8").tobytes()
    tags = [(256, w), (257, h), (258, 64), (259, 1), (262, 1), (273, 8), (277, 1), (278, h),
            (279, len(data)), (339, 3)]
    out = (b"II*\0" if order == "<" else b"MM\0*") + struct.pack(order + "I", 8 + len(data))
    out += data + struct.pack(order + "H", len(tags))
    for tag, v in tags:
        out += struct.pack(order + "HHII", tag, 4, 1, v)
    path.write_bytes(out + struct.pack(order + "I", 0))


@pytest.mark.parametrize("order", ["<", ">"])
def test_float64_tiff_is_read_as_heights(tmp_path, order):
    h = np.random.default_rng(1).random((7, 9)) * 80e-9
    _float64_tiff(tmp_path / "f64.tif", h, order)
    hm = samples.load_height_map(tmp_path / "f64.tif", 10e-9)
    assert np.array_equal(hm.heights_m, np.flipud(h) - h.min())  # to the last bit
    with pytest.raises(ValueError, match="exceed the limit of 50"):
        samples.load_height_map(tmp_path / "f64.tif", 10e-9, max_pixels=50)
    (tmp_path / "cut.tif").write_bytes((tmp_path / "f64.tif").read_bytes()[:200])
    with pytest.raises(ValueError, match="cut.tif: the TIFF ends inside its directory"):
        samples.load_height_map(tmp_path / "cut.tif", 10e-9)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full here")
def test_a_recording_that_cannot_be_written_says_where_and_why():
    from afmsim.recording import record_series

    with pytest.raises(RuntimeError, match="could not be written to /dev/full: No space"):
        record_series("/dev/full", np.arange(3) * 1e-3, {"x_m": np.zeros(3)})


def test_cone_angle_message_rounds():
    args = cli.build_parser().parse_args(["tap", "--cone-angle", "90"])
    with pytest.raises(ValueError, match=r"--cone-angle 90.0 deg must be in \(0, 90\)"):
        common.probe_overrides(args)
    args = cli.build_parser().parse_args(["tap", "--cone-angle", "25"])
    assert common.probe_overrides(args)["cone_half_angle"] == math.radians(25)
