"""Gwyddion files: a scan's images written as .gwy read back equal, Gwyddion itself opens
them, and a .gwy channel serves as a sample."""

import shutil
import subprocess

import numpy as np
import pytest

from afmsim import gwy, samples
from afmsim.raster import ScanConfig
from afmsim.scan import IMAGES, scan


@pytest.fixture(scope="module")
def scanned(tmp_path_factory, plant_cls):
    from afmsim.design import design_for_stage

    out = tmp_path_factory.mktemp("scan")
    plant = plant_cls()
    cfg = ScanConfig(lines=3, size_m=0.6e-6, pixels=24, height_m=0.2e-6, rc=False)
    r = scan(plant, cfg, design=design_for_stage(plant), out=out)
    return out, cfg, r


HEIGHTS = ("height_command_m", "height_sensor_m", "true_height_m")


def test_every_image_reads_back_equal(scanned):
    """Each image reads back as scanned, heights less the lowest point of their trace and
    retrace (the offset in the metadata), the phase in degrees; pixels at their size."""
    out, cfg, r = scanned
    titles = gwy.channels(out / "images.gwy")
    assert len(titles) == 2 * len(IMAGES)
    for i, name in enumerate(IMAGES):
        low = min(np.min(r.trace[name]), np.min(r.retrace[name]))
        for j, (side, img) in enumerate((("trace", r.trace), ("retrace", r.retrace))):
            data, dx, dy, unit = gwy.read_channel(out / "images.gwy", 2 * i + j)
            assert titles[2 * i + j].endswith(side)
            want = {"phase_rad": np.degrees(img[name])}.get(
                name, img[name] - low if name in HEIGHTS else img[name])
            np.testing.assert_array_equal(data, want)
            assert dx == pytest.approx(cfg.size_m / cfg.pixels, rel=1e-12)
            assert dy == pytest.approx(cfg.height_m / (cfg.lines - 1), rel=1e-12)
            assert unit == {"phase_rad": "deg", "mean_force_n": "N",
                            "peak_force_n": "N"}.get(name, "m")
        if name in HEIGHTS:
            assert min(np.min(gwy.read_channel(out / "images.gwy", 2 * i + j)[0])
                       for j in (0, 1)) == 0.0


def test_the_file_is_what_gwyddion_expects_and_saves_again(scanned, tmp_path):
    """Every metadata value a string (a one-character one too: "3" lines), square
    pixels, a palette per channel, the error's colour range symmetric about 0; read,
    saved and read again by gwyfile with nothing changed."""
    import gwyfile

    out, cfg, _ = scanned
    c = gwyfile.load(str(out / "images.gwy"))
    again = tmp_path / "again.gwy"
    c.tofile(str(again))
    c2 = gwyfile.load(str(again))
    assert list(c2.keys()) == list(c.keys())
    for i in range(2 * len(IMAGES)):
        meta = c2[f"/{i}/meta"]
        assert all(isinstance(v, str) for v in meta.values()), meta
        assert meta["scan lines"] == str(cfg.lines) == "3"
        # the scan in an instrument's terms: the line rate of trace and retrace, in Hz
        rate, unit = meta["line rate"].split()[:2]
        assert unit == "Hz"
        assert float(rate) == pytest.approx(cfg.speed_m_s / (2 * cfg.size_m), rel=0.01)
        assert meta["samples per line"] == "24" and meta["scan size"] == "0.6 x 0.2 um"
        assert c2[f"/{i}/data/realsquare"] is True
        assert c2[f"/{i}/base/palette"] in ("Gold", "Gray", "Warm")
        np.testing.assert_array_equal(c2[f"/{i}/data"].data, c[f"/{i}/data"].data)
    err = 2 * IMAGES.index("error_m")
    assert c2[f"/{err}/base/palette"] == "Gray"
    lo, hi = c2[f"/{err}/base/min"], c2[f"/{err}/base/max"]
    assert lo == -hi == -np.max(np.abs(c2[f"/{err}/data"].data))
    assert c2[f"/{2 * IMAGES.index('height_sensor_m')}/base/palette"] == "Gold"


def test_a_channel_is_a_sample(scanned):
    out, cfg, r = scanned
    hm = samples.load_height_map(out / "images.gwy", 1.0, channel="true height (tip-dilated), "
                                                                   "trace")
    assert hm.heights_m.shape == (cfg.lines, cfg.pixels)
    assert hm.pixel_x_m == pytest.approx(cfg.size_m / cfg.pixels)
    with pytest.raises(ValueError, match="not heights in m"):
        samples.load_height_map(out / "images.gwy", 1.0, channel="phase, trace")
    with pytest.raises(ValueError, match="no channel 'nothing'"):
        samples.load_height_map(out / "images.gwy", 1.0, channel="nothing")
    with pytest.raises(ValueError, match="out of range"):
        samples.load_height_map(out / "images.gwy", 1.0, channel=99)
    bad = out / "bad.gwy"
    bad.write_bytes(b"GWYPgarbage")
    with pytest.raises(ValueError, match="not a readable Gwyddion file"):
        samples.load_height_map(bad, 1.0)


@pytest.mark.skipif(shutil.which("gwyddion-thumbnailer") is None,
                    reason="Gwyddion is not installed (.ci/run installs it)")
def test_gwyddion_opens_the_file(scanned, tmp_path):
    """gwyddion-thumbnailer renders a file headless and fails on one it cannot read."""
    out, _, _ = scanned
    png = tmp_path / "thumb.png"
    r = subprocess.run(["gwyddion-thumbnailer", "gnome2", "256", str(out / "images.gwy"),
                        str(png)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert png.stat().st_size > 100
    from PIL import Image

    # the first channel (the height) in the file's "Gold" palette: red over green over
    # blue, not grey, and more than the two ends of it
    rgb = np.asarray(Image.open(png).convert("RGB")).reshape(-1, 3).astype(int)
    cols = np.unique(rgb, axis=0)
    assert len(cols) > 2, cols
    assert np.all(cols[:, 0] >= cols[:, 1]) and np.all(cols[:, 1] >= cols[:, 2]), cols
    assert np.any(cols[:, 0] > cols[:, 2] + 30), cols
    bad = tmp_path / "bad.gwy"
    bad.write_bytes(b"not a gwyddion file")
    r = subprocess.run(["gwyddion-thumbnailer", "gnome2", "256", str(bad),
                        str(tmp_path / "bad.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0


def test_peak_images_hold_each_pixels_largest_period(scanned):
    """A peak image's pixel is the largest of its servo periods: the scan's peak force is
    the largest pixel of its trace or retrace, and no pixel's peak is below the mean."""
    _, _, r = scanned
    peak = np.maximum(r.trace["peak_force_n"], r.retrace["peak_force_n"])
    assert np.max(peak) == r.summary["true_peak_force_n"]
    assert np.all(r.trace["peak_force_n"] >= r.trace["mean_force_n"])
