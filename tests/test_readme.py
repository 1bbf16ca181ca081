"""The README's and the docs' Python examples run as written, the numbers the README
quotes are the default run's, and the docs' probe and stage parameter tables are the
generated ones."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))


def test_readme_and_docs_examples_run():
    ran = 0
    for page in [README, *DOCS]:
        for code in re.findall(r"```python\n(.*?)```", page.read_text(), re.S):
            exec(compile(code, str(page), "exec"), {})
            ran += 1
    assert ran >= 4  # the README's, and python.md's three


def test_docs_probe_table_is_the_generated_one():
    from afmsim.parameters import markdown_table
    from afmsim.plant import probe_defaults

    text = (ROOT / "docs" / "parameters.md").read_text()
    table = text.split("<!-- probe table: generated -->\n")[1].split("<!-- end of")[0]
    assert table == markdown_table(probe_defaults()), (
        "docs/parameters.md's probe table is not the generated one: regenerate it (see "
        "docs/development.md)")


def test_docs_stage_table_is_the_generated_one():
    from afmsim.parameters import STAGE_KEYS, markdown_table
    from afmsim.plant import stage_defaults

    text = (ROOT / "docs" / "parameters.md").read_text()
    table = text.split("<!-- stage table: generated -->\n")[1].split("<!-- end of")[0]
    assert table == markdown_table(stage_defaults(), STAGE_KEYS), (
        "docs/parameters.md's stage table is not the generated one: regenerate it (see "
        "docs/development.md)")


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
