"""The rerun viewer, headless on software Vulkan, opens a scan recording and renders it
with no errors; the screenshot is kept as a test artifact."""

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ICD = Path("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json")
ARTIFACTS = Path(os.environ.get("AFMSIM_TEST_ARTIFACTS", Path(__file__).parent / "artifacts"))


def _panels(png: Path) -> dict[str, np.ndarray]:
    """The screenshot's panels (the layout of afmsim.recording.scan_blueprint, at the
    viewer's default 1920 x 1080): the 3D plant, and the trace's height, error and peak
    force images."""
    from PIL import Image

    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = im.shape

    def region(x0, x1, y0, y1):
        return im[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]

    return {"plant": region(0.34, 0.66, 0.58, 0.79), "height": region(0.34, 0.49, 0.07, 0.27),
            "error": region(0.675, 0.825, 0.07, 0.27),
            "peak_force": region(0.675, 0.825, 0.33, 0.53)}


BACKDROP = 13  # the viewer's backdrop, RGB (13, 13, 13)


def _colours(panel: np.ndarray, share: float) -> list[np.ndarray]:
    """The panel's colours (to 1/16) other than the backdrop's, each over `share` of it."""
    px = panel.reshape(-1, 3) // 16
    cols, counts = np.unique(px, axis=0, return_counts=True)
    return [c for c, k in zip(cols, counts, strict=True)
            if k > share * px.shape[0] and not np.array_equal(c, [0, 0, 0])]


def _check_rendering(png: Path) -> dict[str, np.ndarray]:
    """What a person would look for: the 3D panel shows the plant (many colours, not an
    empty frame), and the height image the grating's two levels (two colours other than
    the viewer's backdrop, each over a twentieth of the panel)."""
    p = _panels(png)
    assert len(np.unique(p["plant"].reshape(-1, 3) // 8, axis=0)) > 40
    assert len(_colours(p["height"], 0.05)) >= 2, _colours(p["height"], 0.01)
    return p


def _check_picture(p: dict[str, np.ndarray]) -> None:
    """The asymmetric sample as a microscopist reads it: its raised half (+y) on top
    (the height panel's upper half brighter than its lower half), the error image of
    the slow scan not one colour (its zero, and the error's both signs at the edges),
    and the edges' peak force at the top of the peak channel's palette."""
    top, bottom = np.array_split(p["height"].sum(axis=2), 2, axis=0)
    assert top.mean() > bottom.mean() + 60, (top.mean(), bottom.mean())
    err = [c for c in _colours(p["error"], 0.001)]
    reds = [c for c in err if c[0] > c[2] + 4]
    blues = [c for c in err if c[2] > c[0] + 4]
    assert reds and blues and len(err) >= 3, err
    px = p["peak_force"].reshape(-1, 3)
    assert np.sum((px[:, 0] > 220) & (px[:, 1] > 200)) >= 4  # inferno's brightest


def _screenshot(rx, rrd: Path, at_s: float, shot: Path) -> None:
    rerun = str(Path(sys.executable).with_name("rerun"))
    vc = rx.ViewerClient.spawn(headless=True, port=9931, executable_path=rerun,
                               hide_welcome_screen=True)
    try:
        opened = vc.open(str(rrd.resolve()))
        assert opened.store_ids and not opened.loading
        vc.set_time("sim_time", duration=at_s, play_state="paused")
        time.sleep(1.0)  # let the software rasterizer catch up before the artifact
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        vc.save_screenshot(str(shot))
        assert shot.stat().st_size > 10000
        errors = [e for e in vc.get_logs() if "ERROR" in str(getattr(e, "level", "")).upper()]
        assert not errors, errors
    finally:
        vc.quit()


def _asymmetric_sample(path: Path) -> Path:
    """A 2 x 2 um height map (10 nm pixels): stripes 40 nm high along y (edges across
    x), raised by another 40 nm over +y: what is up and what is down cannot be
    mistaken."""
    x = np.linspace(-1e-6, 1e-6, 201)
    xx, yy = np.meshgrid(x, x)  # rows along y, from -y
    h = 40e-9 * (np.mod(xx, 0.8e-6) < 0.4e-6) + 40e-9 * (yy > 0)
    np.save(path, h)
    return path


@pytest.mark.skipif(not ICD.is_file(), reason="software Vulkan (mesa-vulkan-drivers) missing")
@pytest.mark.parametrize("name,args,end_s", [
    ("viewer_scan", ["--lines", "2"], 0.6),
    ("viewer_asymmetric_3_um_s", ["--sample", "SAMPLE", "--pixel-size", "1e-8", "--lines", "8",
                                  "--size", "1.6e-6", "--height", "1.6e-6", "--pixels", "32",
                                  "--speed", "3e-6"], 9.0),
])
def test_viewer_renders_a_scan_recording(tmp_path, name, args, end_s):
    """The default scan, and a slow image of an asymmetric sample, rendered at their
    end: screenshots kept as test artifacts (tests/artifacts/), checked as a person
    would look at them."""
    rx = pytest.importorskip("rerun.experimental")
    out = tmp_path / "scan"
    args = [str(_asymmetric_sample(tmp_path / "sample.npy")) if a == "SAMPLE" else a
            for a in args]
    subprocess.run([sys.executable, "-m", "afmsim.cli", "scan", *args, "--out", str(out)],
                   check=True, capture_output=True, cwd=tmp_path)
    shot = ARTIFACTS / f"{name}.png"
    _screenshot(rx, out / "scan.rrd", end_s, shot)
    panels = _check_rendering(shot)
    if "SAMPLE" in str(args) or "--sample" in args:
        _check_picture(panels)
