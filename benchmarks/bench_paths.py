"""The benchmark's three ways in on whole scenarios: the reference PI and PI + RC through
Python, Gymnasium and the FMUs (afmsim.bench.run), every tick signal compared bit for
bit and every metric but the timed ones, and the controller's cost per tick each way
(the FMU's through FMPy's Python methods, what a Python master pays). The test suite
checks the PI on one short line; this runs the scenarios in full.

    python benchmarks/bench_paths.py [--scenario grating-21um-s] [--scenario ...]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from afmsim.bench import controllers, metrics, run, scenarios  # noqa: E402


def compare(name: str, fmus: tuple) -> bool:
    sc = scenarios.find(name)
    s = controllers.setup(scenarios.build_plant(sc), sc.scan_config())
    same = True
    for ctrl in ("pi", "pirc"):
        rc = ctrl == "pirc"
        t0 = time.perf_counter()
        runs = {"python": run.run_python(sc, s, controllers.reference(ctrl, s)),
                "gymnasium": run.run_gym(sc, s, run.pirc_policy,
                                         (lambda env: env.controller.set_rc(True)) if rc
                                         else None),
                "fmu": run.run_fmu(sc, s, fmus[1], run.fmu_parameters(s), fmus[0],
                                   {"rc_enabled": True} if rc else None)}
        ref = runs["python"]
        mref = metrics.compute(ref)
        for path, r in runs.items():
            diff = [k for k in run.SIGNALS if not np.array_equal(r.signals[k], ref.signals[k])]
            m = metrics.compute(r)
            mdiff = [k for k in mref if k not in metrics.TIMED and m[k] != mref[k]]
            same &= not diff and not mdiff
            print(f"{sc.name} {ctrl} {path:>9}: {r.signals['error_m'].size} ticks, "
                  f"signals {'identical' if not diff else 'differ: ' + ', '.join(diff)}, "
                  f"metrics {'identical' if not mdiff else 'differ: ' + ', '.join(mdiff)}, "
                  f"controller {m['controller_mean_s'] * 1e6:.2f} us/tick")
        print(f"  ({time.perf_counter() - t0:.1f} s)")
    return same


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", default=None,
                    help="a scenario on the model's grating (default: the four of them)")
    args = ap.parse_args()
    names = args.scenario or ["engage-300nm", "grating-3um-s", "grating-21um-s",
                              "grating-100um-s"]
    with tempfile.TemporaryDirectory() as tmp:
        fmus = run.build_fmus(tmp)
        ok = all([compare(n, fmus) for n in names])
    print("all paths identical" if ok else "PATHS DIFFER")
    raise SystemExit(0 if ok else 1)


if __name__ == "__main__":
    main()
