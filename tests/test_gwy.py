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


def test_every_image_reads_back_equal(scanned):
    out, cfg, r = scanned
    titles = gwy.channels(out / "images.gwy")
    assert len(titles) == 2 * len(IMAGES)
    for i, name in enumerate(IMAGES):
        for j, (side, img) in enumerate((("trace", r.trace), ("retrace", r.retrace))):
            data, dx, dy, unit = gwy.read_channel(out / "images.gwy", 2 * i + j)
            assert titles[2 * i + j].endswith(side)
            np.testing.assert_array_equal(data, img[name])
            assert dx == pytest.approx(cfg.size_m / cfg.pixels, rel=1e-12)
            assert dy == pytest.approx(cfg.height_m / (cfg.lines - 1), rel=1e-12)
            assert unit == {"phase_rad": "rad", "mean_force_n": "N",
                            "peak_force_n": "N"}.get(name, "m")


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
    bad = tmp_path / "bad.gwy"
    bad.write_bytes(b"not a gwyddion file")
    r = subprocess.run(["gwyddion-thumbnailer", "gnome2", "256", str(bad),
                        str(tmp_path / "bad.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
