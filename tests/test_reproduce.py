"""`afmsim reproduce` in quick mode: the report's numbers recomputed from saved data."""

import dataclasses
import json
import re

import numpy as np
import pytest

from afmsim import reproduce


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, reproduce.run(out, reproduce.QUICK)


def table(md: str) -> dict[str, tuple[float, float]]:
    """The metrics table: label -> (PI, PI + RC)."""
    md = md.split("## Metrics", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for m in re.finditer(r"^\| (.+?) \| ([-+0-9.e]+) \| ([-+0-9.e]+) \| .+ \|$", md, re.M):
        rows[m.group(1)] = (float(m.group(2)), float(m.group(3)))
    return rows


def test_report_has_every_section_and_figure(report):
    out, md_path = report
    md = md_path.read_text()
    for title in ("Stage identification", "loop analysis", "Tracking", "Grating scans",
                  "rotated by 45", "Metrics", "Recordings", "Tuning", "Benchmark",
                  "Parameters"):
        assert title in md
    for fig in re.findall(r"\]\((fig_\w+\.png)\)", md):
        assert (out / fig).stat().st_size > 1000
    assert len(list((out / "recordings").glob("*.rrd"))) >= 5


def test_report_numbers_agree_with_the_saved_data(report):
    out, md_path = report
    rows = table(md_path.read_text())
    assert len(rows) >= 8
    nums = reproduce.report_numbers(out)
    for label, (pi, rc) in rows.items():
        assert pi == pytest.approx(nums[f"{label} [PI]"], rel=1e-3)
        assert rc == pytest.approx(nums[f"{label} [PI+RC]"], rel=1e-3)
    # and one family computed here directly from the arrays, without the module
    tr = np.load(out / "data" / "tracking.npz")
    info = json.loads((out / "data" / "tracking.json").read_text())
    for key, v in info.items():
        if key == "config":
            continue
        if v["name"] == "1 Hz, PI+RC":
            e = (tr[f"{key}_ref"] - tr[f"{key}_pos"])[-v["period"]:]
            rms_nm = np.sqrt(np.mean(e**2)) * 1e9
            assert rows["tracking 1 Hz: last-period RMS error (nm)"][1] == pytest.approx(
                rms_nm, rel=1e-3)


def test_rerun_resumes_without_running_anything(report):
    out, _ = report
    said = []
    reproduce.run(out, reproduce.QUICK, progress=said.append)
    assert said and all(s.endswith("saved, skipped") for s in said)


def test_another_mode_recomputes_what_it_changes_and_nothing_else(report):
    """Saved experiments carry the configuration that made them: a run in another mode
    into the same folder recomputes exactly those whose settings differ (here the
    tracking periods), and the timing table keeps every attempt."""
    out, _ = report
    variant = dataclasses.replace(reproduce.QUICK, name="variant", periods=2)
    said = []
    md = reproduce.run(out, variant, progress=said.append).read_text()
    reran = {s.split(":")[0] for s in said if s.endswith("running") or "recomputed" in s}
    assert reran == {"tracking"}
    assert "(variant mode)" in md
    timing = json.loads((out / "data" / "timing.json").read_text())
    assert [t["experiment"] for t in timing].count("tracking") == 2
    info = json.loads((out / "data" / "tracking.json").read_text())
    assert info["config"]["settings"] == {"periods": 2}
    assert info["r0"]["period"] * 2 == np.load(out / "data" / "tracking.npz")["r0_ref"].size
