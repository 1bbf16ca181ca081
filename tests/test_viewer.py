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
    """The screenshot's 3D panel and topography panel (the layout of
    afmsim.recording.scan_blueprint, at the viewer's default 1920 x 1080)."""
    from PIL import Image

    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = im.shape

    def region(x0, x1, y0, y1):
        return im[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)]

    return {"plant": region(0.52, 0.74, 0.40, 0.64), "topography": region(0.505, 0.66, 0.08, 0.33)}


def _check_rendering(png: Path) -> None:
    """What a person would look for: the 3D panel shows the plant (many colours, not an
    empty frame), and the topography panel the grating's two levels (two colours other
    than the viewer's backdrop, each over a tenth of the panel)."""
    p = _panels(png)
    assert len(np.unique(p["plant"].reshape(-1, 3) // 8, axis=0)) > 40
    top = p["topography"].reshape(-1, 3) // 16
    cols, counts = np.unique(top, axis=0, return_counts=True)
    background = np.array([0, 0, 0])  # the viewer's backdrop, RGB (13, 13, 13)
    big = [c for c, k in zip(cols, counts, strict=True)
           if k > 0.1 * top.shape[0] and not np.array_equal(c, background)]
    assert len(big) >= 2, (cols, counts)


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


@pytest.mark.skipif(not ICD.is_file(), reason="software Vulkan (mesa-vulkan-drivers) missing")
@pytest.mark.parametrize("name,args,end_s", [
    ("viewer_scan", ["--lines", "2"], 0.6),
    ("viewer_image_64_lines", ["--lines", "64", "--height", "3e-6", "--size", "3e-6"], 18.3),
])
def test_viewer_renders_a_scan_recording(tmp_path, name, args, end_s):
    """The default scan, and a 64-line image, rendered at their end: screenshots kept as
    test artifacts (tests/artifacts/), checked as a person would look at them."""
    rx = pytest.importorskip("rerun.experimental")
    out = tmp_path / "scan"
    subprocess.run([sys.executable, "-m", "afmsim.cli", "scan", *args, "--out", str(out)],
                   check=True, capture_output=True, cwd=tmp_path)
    shot = ARTIFACTS / f"{name}.png"
    _screenshot(rx, out / "scan.rrd", end_s, shot)
    _check_rendering(shot)
