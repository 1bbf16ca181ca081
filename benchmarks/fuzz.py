"""A longer fuzzing run than CI's: tests/test_fuzz.py with every example count scaled.

    .venv/bin/python benchmarks/fuzz.py [SCALE]   (default 25)

Prints, for each property, the examples hypothesis ran and how they ended, then the
pytest outcome (a failure prints the smallest falsifying example). CI runs the same
properties at scale 1.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path


def main() -> int:
    scale = int(sys.argv[1]) if len(sys.argv) > 1 else 25
    tests = Path(__file__).resolve().parent.parent / "tests" / "test_fuzz.py"
    tally = Path(tempfile.mkdtemp()) / "fmu_sequences.txt"
    env = dict(os.environ, AFMSIM_FUZZ_EXAMPLES=str(scale), AFMSIM_FUZZ_COUNTS=str(tally))
    # the pytest script, not python -m pytest: the installed package, not the source tree
    pytest = Path(sys.executable).with_name("pytest")
    r = subprocess.run([str(pytest), "-q", "-p", "no:cacheprovider",
                        "--hypothesis-show-statistics", str(tests)], env=env,
                       capture_output=True, text=True)
    total = 0
    for block in re.split(r"\n(?=.*test_fuzz\.py::)", r.stdout):
        name = re.search(r"test_fuzz\.py::(\S+):", block)
        runs = re.search(r"(\d+) passing, (\d+) failing, and (\d+) invalid", block)
        if name and runs:
            passing, failing, invalid = (int(g) for g in runs.groups())
            total += passing + failing
            print(f"{name.group(1):48s} {passing:6d} passing {failing:4d} failing "
                  f"{invalid:5d} invalid")
    if tally.is_file():  # the FMU sequences (an inner property: counted by the test)
        runs = tally.read_text().split()
        for model in ("plant", "controller"):
            lengths = [int(runs[i + 1]) for i in range(0, len(runs), 2) if runs[i] == model]
            total += len(lengths)
            print(f"{'FMI call sequences, ' + model:48s} {len(lengths):6d} sequences of "
                  f"{min(lengths, default=0)}..{max(lengths, default=0)} calls, each on FMI "
                  "3.0 and 2.0 in a subprocess")
    print(f"{total} examples at scale {scale}")
    print(r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-2000:])
    if r.returncode:
        print(r.stdout[-6000:])
    return r.returncode


if __name__ == "__main__":
    sys.exit(main())
