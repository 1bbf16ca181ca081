"""The README's Python examples run as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks
    for code in blocks:
        exec(compile(code, str(README), "exec"), {})


# the README's table of what the main job prints: each row's numbers in brackets, and the
# keys of summary.json they are (with the unit the README gives them in)
MAIN_JOB_ROWS = {
    "CSE (Eq. 11)": (("cse", 1.0),),
    "error RMS, mean abs(e)": (("error_rms_m", 1e-9), ("error_mean_abs_m", 1e-9)),
    "profile error": (("profile_error_m", 1e-9),),
    "nominal force": (("nominal_force_n", 1e-9),),
    "true mean force, deviation RMS, above nominal, peak": (
        ("true_mean_force_n", 1e-9), ("true_force_deviation_rms_n", 1e-9),
        ("true_force_above_nominal_n", 1e-9), ("true_peak_force_n", 1e-9)),
    "estimator mean force, ...": (
        ("estimator_mean_force_n", 1e-9), ("estimator_force_deviation_rms_n", 1e-9),
        ("estimator_force_above_nominal_n", 1e-9)),
    "servo periods beyond the contact law": (("contact_guard_periods", 1.0),),
}


def test_readme_numbers_of_the_main_job_are_the_default_runs(tmp_path):
    """The numbers the README quotes for the main job (`afmsim scan` on the defaults) are
    those the run gives, to the digits quoted: each within half a unit of its last digit."""
    import json

    from afmsim import cli

    quoted = {}
    for label, numbers in re.findall(r"^\| (.+?) \[([^\]]+)\] \|", README.read_text(), re.M):
        if label in MAIN_JOB_ROWS:
            quoted[label] = re.findall(r"[-+]?\d+(?:\.\d+)?", numbers)
    assert quoted.keys() == MAIN_JOB_ROWS.keys()
    assert cli.main(["scan", "--out", str(tmp_path / "scan"), "--rrd", "none"]) == 0
    run = json.loads((tmp_path / "scan" / "summary.json").read_text())["summary"]
    for label, keys in MAIN_JOB_ROWS.items():
        assert len(quoted[label]) == len(keys), label
        for text, (key, unit) in zip(quoted[label], keys, strict=True):
            digits = len(text.partition(".")[2])
            value = run[key] / unit
            assert abs(value - float(text)) <= 0.5 * 10.0 ** -digits, (
                f"README quotes {text} for {key}; the default run gives {value:.{digits + 2}f}")
