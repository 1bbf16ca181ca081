"""`afmsim reproduce` in quick mode: the report's numbers recomputed from saved data."""

import dataclasses
import json
import re
import shutil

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


def test_report_tables_contain_every_experiment_it_runs(report):
    """The metrics table has a row for every tracking run (its RMS and overshoot), every
    grating scan speed and every image speed (the 45 deg images' CSE and forces); a
    sentence says where the RC does worse; the design the scans use is named beside the
    tuned best; no number is left as nan."""
    out, md_path = report
    md = md_path.read_text()
    rows = table(md)
    info = json.loads((out / "data" / "tracking.json").read_text())
    for key, v in info.items():
        if key != "config":
            label = v["name"].split(", ")[0]
            for what in ("last-period RMS error (nm)", "last-period overshoot (% of the step)"):
                assert f"tracking {label}: {what}" in rows
    for sp in ("3", "21"):
        assert f"grating at {sp} um/s: CSE of the last line" in rows
    lines = reproduce.QUICK.image_lines
    for sp in reproduce.QUICK.image_speeds:
        for what in ("CSE, all lines", "true peak force, all lines (nN)",
                     "servo periods beyond the contact law"):
            assert f"45 deg images at {sp * 1e6:g} um/s, {lines} lines: {what}" in rows
    nums = reproduce.report_numbers(out)
    for label in rows:
        pi, rc = nums[f"{label} [PI]"], nums[f"{label} [PI+RC]"]
        worse = rc > pi * (1 + reproduce.WORSE_BY)
        assert (f"The RC does worse than the PI on {label}:" in md) == worse, label
    scan_design = json.loads((out / "data" / "design.json").read_text())["scan"]
    assert (f"use the design's nq = {scan_design['nq']}, nb = {scan_design['nb']}") in md
    assert not re.search(r"\bnan\b", md, re.I)


def test_metrics_table_takes_its_columns():
    """One function builds the table from the columns it is given: a column without a
    value for a metric shows "-", and the RC's improvement needs both PI and PI + RC."""
    nums = {"CSE [PI]": 2.0, "CSE [PI+RC]": 1.0, "CSE [lab]": 3.0, "force (nN) [PI]": 4.0}
    md = reproduce.metrics_table(nums, ["PI", "PI+RC", "lab"])
    assert md[0] == "| metric | PI | PI + RC | lab | RC improvement |"
    assert md[2] == "| CSE | 2 | 1 | 3 | +50.0 % |"
    assert md[3] == "| force (nN) | 4 | - | - | - |"
    assert reproduce.metrics_table(nums, ["PI", "lab"])[2] == "| CSE | 2 | 3 |"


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


def _rerun_scans_and_images(report, tmp_path, **kw):
    """A copy of the report folder whose scans and images are run again."""
    out, _ = report
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for name in ("scans", "images"):
        for ext in (".json", ".npz"):
            (copy / "data" / f"{name}{ext}").unlink()
    said = []
    reproduce.run(copy, reproduce.QUICK, progress=said.append, **kw)
    return copy, said


def _same_arrays(a, b):
    for name in ("scans", "images"):
        x, y = np.load(a / "data" / f"{name}.npz"), np.load(b / "data" / f"{name}.npz")
        assert sorted(x.files) == sorted(y.files)
        for k in x.files:
            np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name}: {k}")


def test_scans_and_images_do_not_depend_on_the_workers(report, tmp_path):
    """The fixture ran them on the machine's cores (in parallel where it has two); one
    after the other in this process they give the same numbers, bit for bit: each run
    has a plant of its own."""
    copy, said = _rerun_scans_and_images(report, tmp_path, workers=1)
    assert {s.split(":")[0] for s in said if s.endswith("running")} == {"scans", "images"}
    _same_arrays(report[0], copy)


def test_an_interrupted_experiment_keeps_its_finished_runs(report, tmp_path, monkeypatch):
    """Ctrl-C during the images' second run: the first run is saved, and the rerun reads
    it back instead of running it again, with the same numbers as the uninterrupted."""
    out, _ = report
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    for ext in (".json", ".npz"):
        (copy / "data" / f"images{ext}").unlink()
    real_run = reproduce.ScanJob.run
    started = []

    def interrupted(job, say=None):
        started.append(job.key)
        if len(started) == 2:
            raise KeyboardInterrupt
        return real_run(job, say)

    monkeypatch.setattr(reproduce.ScanJob, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        reproduce.run(copy, reproduce.QUICK, workers=1)
    first = started[0]
    assert (copy / "data" / f"images_{first}.json").is_file()
    assert not (copy / "data" / "images.json").is_file()
    monkeypatch.setattr(reproduce.ScanJob, "run", real_run)
    said = []
    reproduce.run(copy, reproduce.QUICK, progress=said.append, workers=1)
    assert f"  images: {first}: saved, skipped" in said
    assert not list((copy / "data").glob("images_*"))  # folded into images.npz
    _same_arrays(out, copy)
    # the timing table counts the simulated time of the run made now, not of the one read
    timing = [t for t in json.loads((copy / "data" / "timing.json").read_text())
              if t["experiment"] == "images"]
    assert timing[-1]["sim_s"] == pytest.approx(timing[0]["sim_s"] / 2)


def test_a_bad_worker_count_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="workers = 0"):
        reproduce.run(tmp_path / "r", reproduce.QUICK, workers=0)
    assert not (tmp_path / "r").exists()


def test_the_tuning_step_tunes_the_given_tip(report, tmp_path, monkeypatch):
    """The tip given to reproduce (here a 10 nm apex) is the one the advances are tuned
    for, not the default."""
    from afmsim import tune

    out, _ = report
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    seen = {}

    class Stop(Exception):
        pass

    def tune_spy(*args, **kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(tune, "tune", tune_spy)
    with pytest.raises(Stop):
        reproduce.run(copy, reproduce.QUICK, probe={"tip_radius": 10e-9})
    assert seen["probe"] == {"tip_radius": 10e-9}
