"""The rerun viewer, headless on software Vulkan, opens a scan recording and renders it
with no errors; the screenshot is kept as a test artifact."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

ICD = Path("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json")
ARTIFACTS = Path(os.environ.get("AFMSIM_TEST_ARTIFACTS", Path(__file__).parent / "artifacts"))


@pytest.mark.skipif(not ICD.is_file(), reason="software Vulkan (mesa-vulkan-drivers) missing")
def test_viewer_renders_a_scan_recording(tmp_path):
    rx = pytest.importorskip("rerun.experimental")
    out = tmp_path / "scan"
    subprocess.run([sys.executable, "-m", "afmsim.cli", "scan", "--lines", "2", "--out",
                    str(out)], check=True, capture_output=True, cwd=tmp_path)
    rerun = str(Path(sys.executable).with_name("rerun"))
    vc = rx.ViewerClient.spawn(headless=True, port=9931, executable_path=rerun,
                               hide_welcome_screen=True)
    try:
        opened = vc.open(str((out / "scan.rrd").resolve()))
        assert opened.store_ids and not opened.loading
        # the end of the scan: both lines, the finished images
        vc.set_time("sim_time", duration=0.6, play_state="paused")
        time.sleep(1.0)  # let the software rasterizer catch up before the artifact
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        shot = ARTIFACTS / "viewer_scan.png"
        vc.save_screenshot(str(shot))
        assert shot.stat().st_size > 10000
        errors = [e for e in vc.get_logs() if "ERROR" in str(getattr(e, "level", "")).upper()]
        assert not errors, errors
    finally:
        vc.quit()
