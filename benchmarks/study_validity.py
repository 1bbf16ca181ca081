"""The averaged plant's validity map (issue 33): the same short closed-loop scan (PI + RC
designed as bench_fidelity.py does: design_for_stage on the default plant) at both
fidelities, one axis varied at a time around the default (setpoint ratio, scan speed,
the grating's step height, the sample's Young's modulus, the first mode's Q) and at a
few corners where two axes' effects add, each comparison of the shadow harness printed
against its tolerance (the scan's figures within 3 %, the image within 1 % of the step
height RMS; the image's difference split into its mean offset and the rest) with the
averaged plant's share of full-resolution MuJoCo steps and the wall-time ratio of the
scanned lines after the first. Then the approach and retract curves at the default and
the extremes of Q and of the stiffness: bench_fidelity.curves' path and comparisons, each
point's stage height kept with the worst of each.

    python benchmarks/study_validity.py [--lines 4] [--workers 2] [--axes setpoint speed
        step stiffness q] [--no-curves] [--no-corners] [--out study-validity]

Each point is one job (both fidelities in one spawned worker, afmsim.parallel, so that
its wall-time ratio compares runs on the same process). A row is printed as each job
ends and appended to OUT/runs.jsonl; OUT/study.md holds one table per axis (value | worst
comparison / tolerance | image offset | full-resolution share | speed-up), the corners'
and the curves'. The last line names the points outside tolerance, and flags as "silent"
those where the averaged plant took no full-resolution step: a wrong answer its hybrid
switch did not catch.
Wall-time ratios on a shared machine scatter (bench_fidelity.py's notes: by 2x).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import bench_fidelity  # noqa: E402  (benchmarks/ is the script's own folder)
import numpy as np  # noqa: E402

#: each axis's values besides the default's: setpoint ratio, um/s, nm, x the sample's
#: Young's modulus, Q
AXES = {"setpoint": (0.5, 0.85, 0.95), "speed": (3.0, 50.0, 100.0),
        "step": (5.0, 20.0, 200.0), "stiffness": (0.1, 10.0),
        "q": (50.0, 100.0, 200.0, 300.0, 1000.0)}
UNITS = {"setpoint": "of A_free", "speed": "um/s", "step": "nm", "stiffness": "x E_sample",
         "q": ""}  # Q has none
#: the scan's comparisons: the summary's figures (relative, 3 %), then the image's
SCAN_KEYS = ("cse", "error_rms_m", "profile_error_m", "true_mean_force_n",
             "estimator_mean_force_n")
SCAN_TOL, IMAGE_TOL = 0.03, 0.01
#: a few points off the axes, where two axes' effects add (the default elsewhere)
CORNERS = ({"q": 100.0, "speed": 3.0}, {"q": 100.0, "speed": 3.0, "step": 20.0},
           {"q": 100.0, "speed": 3.0, "step": 10.0},
           {"q": 1000.0, "speed": 3.0}, {"speed": 100.0, "step": 200.0},
           {"setpoint": 0.5, "q": 100.0}, {"setpoint": 0.5, "stiffness": 0.1})
#: the approach curves (DMT): the default, then Q (down to a lever in liquid's) and the
#: sample's modulus (x the default's) at their extremes
CURVES = (("dmt", {}), ("dmt, q 5", {"q": 5.0}), ("dmt, q 50", {"q": 50.0}),
          ("dmt, q 100", {"q": 100.0}), ("dmt, q 200", {"q": 200.0}),
          ("dmt, q 1000", {"q": 1000.0}), ("dmt, E_sample x0.1", {"stiffness": 0.1}),
          ("dmt, E_sample x10", {"stiffness": 10.0}))
#: bench_fidelity.curves' stage heights (nm from touching) and its tolerances: amplitude
#: / A_free, phase (deg), mean force where above 0.1 nN, peak force where above 1 nN
CURVE_STEPS_NM = (-5, 0, 2, 5, 10, 20, 30, 20, 10, 5, 2, 0, -5)
CURVE_TOL = {"amplitude / A_free": 2e-3, "phase (deg)": 0.2, "mean force (relative)": 0.02,
             "peak force (relative)": 0.05}
#: the steady curves' ticks a point, bench_fidelity's
STEADY_TICKS = bench_fidelity.CURVE_TICKS


def defaults() -> dict[str, float]:
    """The default scan's value on each axis: ScanConfig's, and the built-in probe's Q
    and sample modulus (models/afm.xml, the single source), the latter in Pa too."""
    from afmsim import Plant
    from afmsim.raster import ScanConfig

    cfg, plant = ScanConfig(), Plant()
    return {"setpoint": cfg.setpoint_ratio, "speed": cfg.speed_m_s * 1e6,
            "step": cfg.step_height_m * 1e9, "stiffness": 1.0,
            "q": plant.probe_constants.q,
            "modulus_pa": float(plant.config["sample_youngs_modulus"])}


def probe_overrides(values: dict[str, float], default: dict[str, float]) -> dict[str, str]:
    """The probe keys of a point's Q and sample modulus where they are not the default."""
    probe = {}
    if values.get("stiffness", 1.0) != 1.0:
        probe["sample_youngs_modulus"] = repr(values["stiffness"] * default["modulus_pa"])
    if values.get("q", default["q"]) != default["q"]:
        probe["q"] = repr(values["q"])
    return probe


def point_setup(values: dict[str, float], default: dict[str, float], lines: int):
    """The probe overrides, the sample and the ScanConfig of one point of the map."""
    from afmsim.raster import ScanConfig
    from afmsim.samples import grating

    step_m = values["step"] * 1e-9
    sample = grating(step_height_m=step_m) if values["step"] != default["step"] else None
    cfg = ScanConfig(lines=lines, speed_m_s=values["speed"] * 1e-6,
                     setpoint_ratio=values["setpoint"], step_height_m=step_m)
    return probe_overrides(values, default), sample, cfg


def scan_point(job: dict) -> dict:
    """Both fidelities' scans of one point; its comparisons [(name, value, tolerance)],
    the averaged plant's full-resolution share, the wall times of the lines after the
    first and each fidelity's contact-guard periods."""
    from afmsim import Plant
    from afmsim.scan import scan

    probe, sample, cfg = point_setup(job["values"], job["default"], job["lines"])
    res, wall = {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the contact-law guard: kept as its periods
        for fid in ("full", "averaged"):
            stamps: list[float] = []
            res[fid] = scan(Plant(fidelity=fid, probe=probe, sample=sample), cfg,
                            design=job["design"],
                            on_line=lambda *a, s=stamps: s.append(time.perf_counter()))
            wall[fid] = stamps[-1] - stamps[0] if len(stamps) > 1 else math.nan
    f, a = res["full"].summary, res["averaged"].summary
    comps = [(key, abs(a[key] / f[key] - 1), SCAN_TOL) for key in SCAN_KEYS]
    img = res["averaged"].trace["height_sensor_m"] - res["full"].trace["height_sensor_m"]
    comps.append(("image RMS / step height", float(np.sqrt(np.mean(img ** 2)))
                  / cfg.step_height_m, IMAGE_TOL))
    return {"kind": "scan", "axis": job["axis"], "value": job["value"],
            "values": job["values"], "comparisons": comps,
            # the image's difference split: its mean (a height offset, which levelling
            # removes) and the RMS of the rest (the shape), both in m
            "image_offset_m": float(np.mean(img)), "image_shape_rms_m": float(np.std(img)),
            "full_resolution": res["averaged"].full_resolution_fraction,
            "wall_full_s": wall["full"], "wall_averaged_s": wall["averaged"],
            "guard_full": f["contact_guard_periods"],
            "guard_averaged": a["contact_guard_periods"]}


def steady_curve(job: dict) -> dict:
    """bench_fidelity.curves' path and comparisons on its steady states: each stage
    height held STEADY_TICKS ticks, its last tick compared (the issue asks steady curves);
    the worst point's stage height kept with each comparison."""
    from afmsim import Plant

    zs = [bench_fidelity.TOUCH_Z + s * 1e-9 for s in CURVE_STEPS_NM]
    out, frac = {}, 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for fid in ("full", "averaged"):
            p = Plant(fidelity=fid, probe=probe_overrides(job["values"], job["default"]))
            p.reset(zs[0])
            rows = []
            for z in zs:
                for _ in range(STEADY_TICKS):
                    m = p.step(z)
                rows.append((m.lockin_amplitude_m, m.lockin_phase_rad, m.mean_force_n,
                             m.peak_force_n))
            out[fid] = np.array(rows)
            frac = p.full_resolution_steps / (len(zs) * STEADY_TICKS * p.steps_per_tick)
    f, a = out["full"], out["averaged"]
    diffs = {"amplitude / A_free": np.abs(a[:, 0] - f[:, 0]) / bench_fidelity.A_FREE,
             "phase (deg)": np.degrees(np.abs(a[:, 1] - f[:, 1])),
             "mean force (relative)": np.where(np.abs(f[:, 2]) > 0.1e-9,
                                               np.abs(a[:, 2] / f[:, 2] - 1), 0.0),
             "peak force (relative)": np.where(f[:, 3] > 1e-9, np.abs(a[:, 3] / f[:, 3] - 1),
                                               0.0)}
    comps = [(f"{name} at {CURVE_STEPS_NM[int(np.argmax(d))]} nm", float(np.max(d)),
              CURVE_TOL[name]) for name, d in diffs.items()]
    return {"kind": "steady", "axis": "steady curves", "value": job["label"],
            "comparisons": comps, "full_resolution": frac}


def run_job(job: dict) -> dict:
    """One job; its failure (a divergence, an invalid point) is a row that says so."""
    t0 = time.perf_counter()
    try:
        row = {"scan": scan_point, "steady": steady_curve}[job["kind"]](job)
    except (ValueError, RuntimeError, FloatingPointError) as e:
        row = {"kind": job["kind"], "axis": job["axis"],
               "value": job.get("value", job.get("label")), "values": job.get("values"),
               "error": f"{type(e).__name__}: {e}", "comparisons": []}
    row["job_s"] = time.perf_counter() - t0
    return row


def jobs(axes: list[str], lines: int, curves: bool, corners: bool, design) -> list[dict]:
    """The default point once (the model's and ScanConfig's values), each axis's other
    values, the corners, then the curves; the slowest scans first so that the pool's two
    workers end together."""
    default = defaults()
    point = {k: v for k, v in default.items() if k in AXES}
    out = [{"kind": "scan", "axis": "default", "value": None, "values": point}]
    out += [{"kind": "scan", "axis": axis, "value": v, "values": point | {axis: v}}
            for axis in axes for v in AXES[axis]]
    if corners:
        out += [{"kind": "scan", "axis": "corners", "value": corner_label(c),
                 "values": point | c} for c in CORNERS]
    for job in out:
        job |= {"lines": lines, "design": design, "default": default}
    out.sort(key=lambda j: j["values"]["speed"])
    if curves:
        out += [{"kind": "steady", "axis": "steady curves", "label": label,
                 "values": values, "default": default} for label, values in CURVES]
    return out


def corner_label(values: dict[str, float]) -> str:
    return ", ".join(f"{axis} {v:g}" for axis, v in values.items())


def worst(row: dict) -> tuple[str, float]:
    """The comparison farthest past (or nearest to) its tolerance, as value / tolerance."""
    if not row["comparisons"]:
        return "-", math.nan
    name, v, tol = max(row["comparisons"], key=lambda c: c[1] / c[2])
    return name, v / tol


def outside(row: dict) -> list[str]:
    return [n for n, v, tol in row["comparisons"] if not v <= tol]


def describe(row: dict) -> str:
    """A row as it ends: each comparison against its tolerance, the share, the ratio."""
    head = f"{row['axis']} {row['value'] if row['value'] is not None else '(default)'}"
    if "error" in row:
        return f"{head}: failed: {row['error']}"
    head += f": full resolution {row['full_resolution']:.3f} of the averaged plant's steps"
    if row["kind"] == "scan":
        head += (f"; speed-up {speedup(row):.1f}x; image offset "
                 f"{row['image_offset_m'] * 1e9:.3f} nm, shape RMS "
                 f"{row['image_shape_rms_m'] * 1e9:.3f} nm; contact-guard periods full "
                 f"{row['guard_full']}, averaged {row['guard_averaged']}")
    lines = [head] + [f"    {name:38s} {v:10.3g} (tolerance {tol:g})  "
                      f"{'ok' if v <= tol else 'NOT'}" for name, v, tol in row["comparisons"]]
    return "\n".join(lines)


def speedup(row: dict) -> float:
    return row["wall_full_s"] / row["wall_averaged_s"]


SCAN_HEAD = ("worst comparison / tolerance | image offset (nm) | full-resolution share | "
             "speed-up |\n|---|---|---|---|---|")


def markdown(rows: list[dict], axes: list[str]) -> str:
    """One table per axis (the default point in each), the corners', the curves'."""
    out = []
    for axis in axes:
        mine = sorted((r for r in rows if r["axis"] in (axis, "default")),
                      key=lambda r: r["values"][axis])
        unit = f" ({UNITS[axis]})" if UNITS[axis] else ""
        out += [f"| {axis}{unit} | {SCAN_HEAD}"]
        out += [table_row(r, f"{r['values'][axis]:g}") for r in mine] + [""]
    for axis in ("corners", "steady curves"):
        order = [label for label, _ in CURVES] + [corner_label(c) for c in CORNERS]
        mine = sorted((r for r in rows if r["axis"] == axis),
                      key=lambda r: order.index(r["value"]))
        if mine and axis == "corners":
            out += [f"| {axis} | {SCAN_HEAD}"]
        elif mine:
            out += [f"| {axis} | worst comparison / tolerance | full-resolution share |",
                    "|---|---|---|"]
        out += [table_row(r, r["value"]) for r in mine] + ([""] if mine else [])
    return "\n".join(out)


def table_row(row: dict, value: str) -> str:
    if "error" in row:
        return f"| {value} | failed: {row['error']} |"
    name, ratio = worst(row)
    cells = [value, f"{ratio:.2f} ({name}){'' if ratio <= 1 else ' **not within**'}"]
    if row["kind"] == "scan":
        cells.append(f"{row['image_offset_m'] * 1e9:+.3f}")
    cells.append(f"{row['full_resolution']:.3f}")
    if row["kind"] == "scan":
        cells.append(f"{speedup(row):.1f}x")
    return "| " + " | ".join(cells) + " |"


def summary_line(rows: list[dict]) -> str:
    """The last line: every point within tolerance, or those that are not (silent where
    the averaged plant took no full-resolution step)."""
    bad = []
    for r in rows:
        names = outside(r) if "error" not in r else ["failed"]
        if names:
            silent = " (silent)" if r.get("full_resolution", 1.0) == 0.0 else ""
            bad.append(f"{r['axis']} {r['value']}{silent}: {', '.join(names)}")
    if not bad:
        return f"validity: all {len(rows)} points within tolerance"
    return f"validity: {len(bad)} of {len(rows)} points outside tolerance: " + "; ".join(bad)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=4, help="scan lines (>= 2, default 4)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--axes", nargs="+", choices=list(AXES), default=list(AXES))
    ap.add_argument("--no-curves", action="store_true", help="no approach curves")
    ap.add_argument("--no-corners", action="store_true", help="no points off the axes")
    ap.add_argument("--out", default="study-validity", help="output folder")
    args = ap.parse_args()
    for flag, v, least in (("--lines", args.lines, 2), ("--workers", args.workers, 1)):
        if v < least:
            print(f"study_validity: error: {flag} {v} must be >= {least}", file=sys.stderr)
            return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    try:
        return _run(args, out, rows)
    except KeyboardInterrupt:
        print(f"study_validity: interrupted: {len(rows)} points kept in "
              f"{out / 'runs.jsonl'}", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace, out: Path, rows: list[dict]) -> int:
    from afmsim import Plant, parallel
    from afmsim.design import design_for_stage

    design = design_for_stage(Plant())  # as bench_fidelity.py: the stage's PI + RC
    todo = jobs(args.axes, args.lines, not args.no_curves, not args.no_corners, design)
    t0 = time.perf_counter()
    with parallel.spawn_pool(args.workers) as pool, (out / "runs.jsonl").open("w") as log:
        for row in pool.imap_unordered(run_job, todo):
            rows.append(row)
            log.write(json.dumps(row, default=float) + "\n")
            log.flush()
            print(describe(row), flush=True)
    table = markdown(rows, args.axes)
    (out / "study.md").write_text(table)
    print(f"\n{table}\n{len(rows)} points in {time.perf_counter() - t0:.0f} s "
          f"({args.lines} lines a scan); tables: {out / 'study.md'}")
    print(summary_line(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
