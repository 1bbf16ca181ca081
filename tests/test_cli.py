"""The command line: bad input ends in one line (`afmsim: error: ...`, status 2) before
any work, an interrupt in one line saying what was kept (130), nothing in tracebacks."""

import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from afmsim import cli


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("inputs")
    (d / "empty.npy").write_bytes(b"")
    (d / "random.npy").write_bytes(np.random.default_rng(0).bytes(300))
    np.save(d / "complex.npy", np.ones((4, 4)) * (1 + 1j))
    np.save(d / "objects.npy", np.array([[None, 1], [2, 3]], dtype=object), allow_pickle=True)
    np.save(d / "nan.npy", np.array([[np.nan, 1.0], [2.0, 3.0]]))
    x = np.linspace(-3e-6, 3e-6, 601)
    np.save(d / "step1m.npy", np.vstack([np.where(x > 0, 1.0, 0.0)] * 2))
    from PIL import Image

    Image.new("I;16", (6000, 5000)).save(d / "big.png")
    (d / "a_file").write_text("")
    (d / "garbage.json").write_bytes(b"\x93\x82\xff garbage")
    return d


CASES = [
    (["scan", "--sample", "{d}/empty.npy"], "empty.npy: not a .npy file"),
    (["scan", "--sample", "{d}/random.npy"], "random.npy: not a .npy file"),
    (["scan", "--sample", "{d}/complex.npy"], "real numbers"),
    (["scan", "--sample", "{d}/objects.npy"], "Python objects"),
    (["scan", "--sample", "{d}/nan.npy"], "nan.npy: heights_m contains NaN"),
    (["scan", "--sample", "{d}/big.png", "--height-scale", "1e-9"],
     "6000 x 5000 pixels exceed the limit of 25000000"),
    (["scan", "--sample", "{d}/step1m.npy"], "relief of 1 m does not fit the z travel"),
    (["scan", "--out", "{d}/a_file"], "a_file is a file"),
    (["scan", "--out", "{d}/a_file/below"], "lies below a file"),
    (["scan", "--rrd", "/proc/no/such.rrd"], "cannot create the output folder /proc/no"),
    (["scan", "--angle", "nan"], "--angle nan is not a number"),
    (["scan", "--pitch", "0"], "--pitch 0.0 m must be > 0"),
    (["scan", "--cone-angle", "95"], "--cone-angle 95.0 deg must be in (0, 90)"),
    (["scan", "--sidewall-angle", "-5"], "--sidewall-angle -5.0 deg"),
    (["scan", "--sample", "flat", "--sidewall-angle", "10"], "shape the grating"),
    (["scan", "--indentation-limit", "0"], "--indentation-limit 0 must be > 0"),
    (["scan", "--setpoint", "1.9999999999999998"], "--setpoint 2 must be in (0, 1)"),
    (["scan", "--speed", "-0"], "--speed -0 m/s must be > 0"),
    (["scan", "--size", "2"], "--size 2 m exceeds the scanner's x travel"),
    (["scan", "--pixels", "1000"], "fewer than 2 per pixel of --pixels 1000"),
    (["scan", "--lines", "0"], "--lines 0 must be >= 1"),
    (["scan", "--lines", "1000000000"], "--lines 1000000000 of 1429 servo ticks (--size 3e-06 "
     "m at --speed 2.1e-05 m/s): 1.429e+12 servo ticks, about "
     "22.6 years at a nominal 2000 ticks/s, 91.5 TB of memory, 18.4 TB on disk, beyond the "
     "limit of a day (1.728e+08 ticks); give --force"),
    (["scan", "--lines", "1000000000", "--force"], "more memory than this machine's"),
    (["scan", "--compare", "--lines", "1000000000"],
     "--lines 1000000000 (two scans) of 1429 servo ticks"),
    (["scan", "--compare", "--controller", "pi"], "--controller pi with --compare"),
    (["scan", "--compare", "--rrd", "{d}/one.rrd"], "one.rrd with --compare: each scan is "
     "recorded in its own folder"),
    (["scan", "--compare", "--spawn"], "--spawn with --compare"),
    (["tap", "--duration", "-1"], "--duration -1 s must be > 0"),
    (["tap", "--duration", "1e9"], "--duration 1e+09: 5e+12 servo ticks, about 79.2 years"),
    (["track", "--periods", "0"], "--periods 0 must be >= 1"),
    (["stagefit", "--target", "{d}/garbage.json"], "garbage.json: not a JSON file"),
    (["tune", "--nb-range", "1", "100000", "--results", "{d}/t.jsonl"],
     "--nb-range 1 100000: an advance of 100000 does not fit a line of 1429 servo ticks"),
    (["tune", "--nq-range", "20", "30", "--nb-range", "1", "1400", "--results",
      "{d}/t.jsonl"], "nq up to 30 and nb up to 1400 do not fit a line of 1429 servo ticks"),
    (["tune", "--nq-range", "5", "1", "--results", "{d}/t.jsonl"],
     "--nq-range 5 1 must run low to high, from 1"),
    (["tune", "--lines", "1", "--results", "{d}/t.jsonl"],
     "--lines 1: tuning needs scans of at least 2 lines"),
    (["tune", "--lines", "1000000", "--results", "{d}/t.jsonl"],
     "--lines 1000000 (each scan) of 1429 servo ticks (--size 3e-06 m at --speed 2.1e-05 "
     "m/s): 1.429e+09 servo ticks"),
    (["tune", "--speed", "1e-300", "--results", "{d}/t.jsonl"],
     "--lines 3 (each scan) of 3e+298 servo ticks (--size 3e-06 m at --speed 1e-300 m/s)"),
    (["tune", "--grid", "--nq-range", "1", "100", "--nb-range", "0", "100", "--results",
      "{d}/t.jsonl"], "a grid of 10100 scans is more than 2000"),
    (["tune", "--workers", "0", "--results", "{d}/w/t.jsonl"], "workers = 0"),
    (["reproduce", "--workers", "-2", "--out", "{d}/r"], "workers = -2"),
]


@pytest.fixture
def no_work(monkeypatch):
    """Any design, scan or servo tick fails the test: a refusal must come before them."""
    import afmsim.design
    import afmsim.scan
    from afmsim.plant import Plant

    def work(*args, **kwargs):
        raise AssertionError("work started before the refusal")

    monkeypatch.setattr(afmsim.design, "design_for_scan", work)
    monkeypatch.setattr(afmsim.scan, "scan", work)
    monkeypatch.setattr(Plant, "step", work)


@pytest.mark.parametrize("argv,message", CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_bad_input_is_one_line_before_any_work(files, argv, message, capsys, tmp_path,
                                               no_work):
    argv = [a.format(d=files) for a in argv]
    if argv[0] == "scan" and "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("afmsim: error: "), err
    assert message in err[0]
    if "workers" in message:  # nothing made either
        assert not (files / "w").exists() and not (files / "r").exists()


def test_no_scheduler_answers(tmp_path, capsys, no_work):
    argv = ["tune", "--scheduler", "tcp://127.0.0.1:1", "--results", str(tmp_path / "t.jsonl")]
    assert cli.main(argv) == 2
    assert "no Dask scheduler answers at tcp://127.0.0.1:1" in capsys.readouterr().err


def test_scheduler_without_dask_names_the_extra(tmp_path, capsys, monkeypatch, no_work):
    """Dask not installed (its import fails as a missing module's would): one line naming
    the extra to install, before any design."""
    for name in ("dask", "dask.distributed"):
        monkeypatch.setitem(sys.modules, name, None)  # import then raises ImportError
    argv = ["tune", "--scheduler", "tcp://127.0.0.1:1", "--results", str(tmp_path / "t.jsonl")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["afmsim: error: a Dask scheduler needs the cluster extra: pip install "
                   "'afmsim[cluster]'"]


def test_a_long_run_is_announced_and_a_longer_one_forced():
    """The size of a run from its tick count at the nominal rate, not from a measurement:
    a day's ticks run (announced in one line); one more needs --force."""
    import contextlib
    import io

    from afmsim.cli import common

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        common.check_run_size("--lines 5", common.MAX_TICKS, 1e6, force=False)
        common.check_run_size("--lines 6", 1000, 1e3, force=False)  # 0.5 s: not announced
    assert err.getvalue() == ("afmsim: --lines 5: 1.728e+08 servo ticks, about 24 h at a "
                              "nominal 2000 ticks/s, 1 MB of memory\n")
    with pytest.raises(ValueError, match="beyond the limit of a day .* give --force"):
        common.check_run_size("--lines 7", common.MAX_TICKS + 1, 1e6, force=False)
    with contextlib.redirect_stderr(io.StringIO()):
        common.check_run_size("--lines 7", common.MAX_TICKS + 1, 1e6, force=True)


def test_closed_pipe_is_quiet():
    # cwd="/": the installed package, not the source tree
    r = subprocess.run(f"{sys.executable} -m afmsim.cli info | head -1", shell=True,
                       capture_output=True, text=True, timeout=60, cwd="/")
    assert r.stderr == "" and r.stdout.startswith("model:")


def _ctrl_c_as_on_a_terminal() -> None:
    """In the child before it starts: SIGINT's default action, as a shell gives a command
    it runs in the foreground (a background job, pytest started with &, gets it ignored,
    and the child would inherit that and never see the test's Ctrl-C)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_closed_stdout_finishes_the_scan(tmp_path):
    """afmsim scan | head -1: the reader goes after the first line, the scan goes on to
    its end and writes its results (only what it prints is lost), status 0."""
    import json

    out = tmp_path / "scan"
    r = subprocess.run(f"{sys.executable} -m afmsim.cli scan --lines 1 --pixels 16 --rrd none "
                       f"--out {out} | head -1; exit ${{PIPESTATUS[0]}}", shell=True,
                       executable="/bin/bash", capture_output=True, text=True, timeout=300,
                       cwd="/")
    assert r.returncode == 0 and r.stdout == "controller design:\n", r.stderr
    assert "Traceback" not in r.stderr
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert "partial" not in summary and summary["cse"] > 0
    assert np.isfinite(np.load(out / "trace_height_sensor_m.npy")).all()
    assert (out / "images.gwy").is_file()


def test_compare_on_a_flat_answers_with_honest_gains(tmp_path, capsys):
    """On a flat the PI's error sits at its rounding floor (1e-20 m) and its force never
    exceeds the nominal: no division by zero, no gain of millions of percent; the title
    names the flat; each scan is recorded in its own folder."""
    import re

    out = tmp_path / "cmp"
    assert cli.main(["scan", "--compare", "--sample", "flat", "--lines", "2", "--pixels", "16",
                     "--out", str(out)]) == 0
    table = capsys.readouterr().out.split("RC gain\n")
    assert table[0].splitlines()[-2].startswith("scan of flat, 2 lines")
    rows = {r[:38].strip(): r[38:] for r in table[1].splitlines() if not r.startswith("res")}
    assert rows["true force above nominal (nN)"].split()[-3:] == ["-", "(PI:", "0)"]
    for label, row in rows.items():
        gain = row.split()[2:]
        if gain[-1] == "%":  # a percentage only where it is a readable one
            assert abs(float(gain[0])) <= 1000, (label, row)
        else:
            assert gain[0] == "x" and gain[-2:] == ["of", "PI"] or gain[0] == "-", (label, row)
    assert re.search(r"error RMS \(nm\) .* x [0-9.e+]+ of PI", table[1])
    for sub in ("pi", "pirc"):
        assert (out / sub / "scan.rrd").stat().st_size > 0


def test_ctrl_c_before_the_first_line_says_nothing_was_scanned(tmp_path, monkeypatch,
                                                             capsys):
    """A Ctrl-C during the first line (here raised from its compiled run): one line that
    says no line was finished, not that images were kept."""
    import json

    import afmsim.design
    import afmsim.loop
    from afmsim.plant import Plant

    design = afmsim.design.design_for_stage(Plant())  # the scan's identification not needed

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(afmsim.design, "design_for_scan", lambda *a, **k: design)
    monkeypatch.setattr(afmsim.loop, "run_line", interrupted)
    out = tmp_path / "scan"
    assert cli.main(["scan", "--lines", "2", "--rrd", "none", "--out", str(out)]) == 130
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == f"afmsim: interrupted; no line was finished; the nb phase plot " \
                   f"{out / 'nb_phase.png'}"
    assert json.loads((out / "summary.json").read_text())["summary"]["lines_done"] == 0


def _ticks_shown(err: str, label: str) -> int:
    """The most servo ticks a progress line of `label` showed (0: none)."""
    import re

    found = re.findall(rf"^{re.escape(label)}: .*\((\d+)/\d+ tick\)", err, re.M)
    return max(map(int, found), default=0)


def _interrupt_after_a_line(argv: list[str], cwd, labels: tuple[str, ...]):
    """Run the CLI, wait until its progress shows a finished line (a progress line of one
    of labels with ticks done), send SIGINT; its status and stderr."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "afmsim.cli", *argv], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=cwd,
                         preexec_fn=_ctrl_c_as_on_a_terminal)
    seen = []
    for line in p.stderr:
        seen.append(line)
        if any(_ticks_shown(line, label) for label in labels):
            break
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    return p.returncode, "".join(seen) + err


def test_ctrl_c_keeps_the_scanned_lines(tmp_path):
    """SIGINT in the middle of a long scan: one line naming what was kept, status 130;
    every line the progress showed finished is in the images, summary.json says partial,
    and the recording reads back."""
    import json

    out = tmp_path / "scan"
    rc, err = _interrupt_after_a_line(["scan", "--lines", "40", "--out", str(out)], tmp_path,
                                      ("scanning",))  # (a progress line every 2 lines)
    assert rc == 130, err
    summary = json.loads((out / "summary.json").read_text())["summary"]
    done = summary["lines_done"]
    assert summary["partial"] is True and 1 <= _ticks_shown(err, "scanning") // 1429 <= done < 40
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"afmsim: interrupted; {done} of 40 lines in {out}/")
    assert "Traceback" not in err
    img = np.load(out / "trace_height_sensor_m.npy")
    assert np.isfinite(img[:done]).all() and np.isnan(img[done + 1:]).all()
    from pathlib import Path

    rerun = Path(sys.executable).with_name("rerun")
    v = subprocess.run([str(rerun), "rrd", "verify", str(out / "scan.rrd")],
                       capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr


def test_compare_on_two_processes_matches_one_after_the_other(tmp_path, monkeypatch, capsys):
    """scan --compare runs long PI and PI + RC scans at once where the machine has two
    cores (each on a plant of its own): the same table and images, bit for bit, as on
    one (here short ones, the threshold lowered)."""
    from afmsim.cli import scanning

    monkeypatch.setattr(scanning, "COMPARE_PARALLEL_TICKS", 0)
    argv = ["scan", "--compare", "--lines", "2", "--pixels", "32", "--rrd", "none"]
    assert cli.main(argv + ["--out", str(tmp_path / "two")]) == 0
    two = capsys.readouterr().out.split("results:")[0]
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert cli.main(argv + ["--out", str(tmp_path / "one")]) == 0
    assert capsys.readouterr().out.split("results:")[0] == two
    for sub in ("pi", "pirc"):
        files = sorted((tmp_path / "one" / sub).glob("*.npy"))
        assert files
        for f in files:
            np.testing.assert_array_equal(np.load(f), np.load(tmp_path / "two" / sub / f.name))


def test_ctrl_c_during_compare_keeps_both_scans_lines(tmp_path):
    """SIGINT while both scans of --compare run on their processes, once a line shows
    finished: each stops at the end of its line and keeps at least every line its
    progress showed (summary.json marked partial), and the one line says how many."""
    import json

    if (os.cpu_count() or 1) < 2:
        pytest.skip("--compare runs its scans one after the other on one core")
    out = tmp_path / "cmp"
    rc, err = _interrupt_after_a_line(["scan", "--compare", "--lines", "40", "--pixels", "32",
                                       "--out", str(out)], tmp_path, ("PI", "PI+RC"))
    assert rc == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("afmsim: interrupted; PI: ") and "Traceback" not in err
    for sub, label in (("pi", "PI"), ("pirc", "PI+RC")):
        summary = json.loads((out / sub / "summary.json").read_text())["summary"]
        done = summary["lines_done"]
        assert summary["partial"] is True and done < 40
        assert done >= _ticks_shown(err, label) // 1429  # no line shown finished is lost
        assert f"{label}: {done} of 40 lines in {out / sub}/" in last
