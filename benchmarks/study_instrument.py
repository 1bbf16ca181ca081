"""What the instrument changes for a designer (issue 32's closing note): PI against PI + RC
on the ideal instrument, on the lab one and on the lab one with the stage's internal servo
open (servo="open"), for q cut-offs of 80, 150 and 300 Hz: stage tracking of 100 nm square
waves at 1 and 7 Hz (as `afmsim track` does: afmsim.design.design_for_stage on the plant,
afmsim.experiments.track, the last period's RMS error and the RC's gain) and scans of the
default grating at 3 and 21 um/s (as `afmsim scan` does: afmsim.design.design_for_scan,
afmsim.scan.scan; CSE, profile error, true and estimator mean forces).

    python benchmarks/study_instrument.py [--instruments ideal lab lab-open]
        [--cutoffs 80 150 300] [--experiments track1 track7 scan3 scan21]
        [--periods 6] [--lines 4] [--workers 2] [--out study-instrument]

Each run is one job (its own plant and design) on a spawned pool (afmsim.parallel). A row
is printed as each run ends and appended to OUT/runs.jsonl; OUT/study.md holds the tables
(the RC's gains against the PI of the same instrument and experiment) at the end. The PI
does not depend on q, so it runs once per instrument and experiment. A run that fails
(an unstable loop, a divergence) is a row that says so, never a number."""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

#: instrument -> (preset, the stage's overrides, the preset's groups of fields set off)
INSTRUMENTS = {"ideal": ("ideal", None, ()), "lab": ("lab", None, ()),
               "lab-open": ("lab", {"servo": "open"}, ()),
               # lab less one group of effects: which of them moves a figure
               "lab-no-detector": ("lab", None, ("detector",)),
               "lab-no-geometry": ("lab", None, ("geometry",)),
               "lab-no-drift": ("lab", None, ("drift",)),
               "lab-no-floor": ("lab", None, ("floor",)),
               "lab-no-stage": ("lab", None, ("stage",)),
               "lab-no-hysteresis": ("lab", None, ("hysteresis",)),
               "lab-no-creep": ("lab", None, ("creep",)),
               "lab-open-no-hysteresis": ("lab", {"servo": "open"}, ("hysteresis",)),
               "lab-open-no-creep": ("lab", {"servo": "open"}, ("creep",))}
GROUPS = {"detector": ("detector_noise_density_m_rthz", "detector_noise_corner_hz",
                       "amplitude_adc_bits", "amplitude_adc_range_m"),
          "geometry": ("sample_tilt_x", "sample_tilt_y", "scanner_bow_per_m", "xz_coupling"),
          "drift": ("drift_x_m_s", "drift_y_m_s", "drift_z_m_s"),
          "floor": ("floor_vibration_amplitudes_m", "floor_vibration_frequencies_hz"),
          "hysteresis": ("hysteresis_ratio", "hysteresis_operators"),
          "creep": ("creep_ratio", "creep_time_min_s", "creep_time_max_s")}
MAIN_INSTRUMENTS = ["ideal", "lab", "lab-open"]
#: experiment -> (kind, square wave frequency (Hz) or scan speed (m/s))
EXPERIMENTS = {"track1": ("track", 1.0), "track7": ("track", 7.0),
               "scan3": ("scan", 3e-6), "scan21": ("scan", 21e-6)}
LABELS = {"track1": "track 1 Hz", "track7": "track 7 Hz", "scan3": "scan 3 um/s",
          "scan21": "scan 21 um/s"}
SCAN_KEYS = ("cse", "profile_error_m", "true_mean_force_n", "estimator_mean_force_n",
             "nominal_force_n", "error_rms_m", "contact_guard_periods")


def _plant(instrument: str):
    import dataclasses

    from afmsim import instrument as presets
    from afmsim.plant import Plant

    name, stage, off = INSTRUMENTS[instrument]
    inst = presets.preset(name)
    if off:
        fields = {f.name: f for f in presets.value_fields()}
        names = [n for g in off if g != "stage" for n in GROUPS[g]]
        if "stage" in off:  # the whole stage side, its servo closed
            names += [n for n, f in fields.items() if f.metadata["plugin"] == presets.STAGE]
        inst = dataclasses.replace(inst, name=instrument,
                                   **{n: fields[n].default for n in names})
    return Plant(instrument=inst, stage=stage)


def _tracking(plant, f_hz: float, cutoff_hz: float | None, periods: int,
              nb: int | None) -> dict:
    """One tracking run as afmsim.experiments.tracking_experiments runs it: PI (cutoff
    None) or PI + RC with q at cutoff_hz; the RMS error per period (m) and the design."""
    from afmsim import control, experiments
    from afmsim.design import Z0_M, design_for_stage

    d = design_for_stage(plant, q_cutoff_hz=cutoff_hz, nb=nb)
    dt = plant.servo_period_s
    n = int(round(1 / (f_hz * dt)))
    travel = plant.travel_m["stage_z"]
    rc = cutoff_hz is not None
    ctrl = d.controller(n, rc, travel[0] - Z0_M, travel[1] - Z0_M)
    r = experiments.track(plant, ctrl, experiments.square_wave(f_hz, [100e-9] * periods, dt),
                          n, "PI+RC" if rc else "PI")
    out = {"kp": d.kp, "ki": d.ki, "rms_per_period_m": r.rms_per_period_m.tolist(),
           "rms_last_m": float(r.rms_per_period_m[-1])}
    if rc:
        a = control.analyze(d.g, control.pi_filter(d.kp, d.ki, dt), d.q, d.b, n, d.nq, d.nb)
        out |= {"nq": d.nq, "nb": d.nb, "max_regeneration": float(a.max_regeneration),
                "rc_stable": bool(a.rc_stable)}
    return out


def _scanning(plant, speed_m_s: float, cutoff_hz: float | None, lines: int,
              nb: int | None) -> dict:
    """One scan of the default grating as `afmsim scan` runs it (its defaults: 3 um lines,
    128 pixels, setpoint 0.7), PI (cutoff None) or PI + RC with q at cutoff_hz."""
    from afmsim import scan
    from afmsim.design import design_for_scan
    from afmsim.raster import ScanConfig

    rc = cutoff_hz is not None
    cfg = ScanConfig(lines=lines, speed_m_s=speed_m_s, rc=rc)
    d = design_for_scan(plant, cfg, q_cutoff_hz=cutoff_hz, nb=nb)
    s = scan.scan(plant, cfg, d).summary
    out = {"kp": d.kp, "ki": d.ki, **{k: s[k] for k in SCAN_KEYS},
           "nb_delay_samples": d.nb_reading.delay_samples, "design_notes": d.notes}
    if rc:
        out |= {"nq": d.nq, "nb": d.nb}
    return out


def design_row(instrument: str) -> dict:
    """The stage's design on an instrument, as `afmsim track` prints it: the identified
    stage (ARX 3/7 on the PRBS: DC gain, bandwidth, resonance) and the PI tuned on it."""
    from afmsim import control
    from afmsim.design import design_for_stage, identify_stage_data

    plant = _plant(instrument)
    m = identify_stage_data(plant)[2]
    g = control.DiscreteFilter(m.num, m.den, plant.servo_period_s, name="G (identified)")
    d = design_for_stage(plant, g=g)
    return {"instrument": instrument, "stage": m.summary(), "pi": d.pi_tuning.describe()}


def run_one(job: tuple[str, str, float | None, int, int, int | None]) -> dict:
    """A job in a worker: (instrument, experiment, cutoff or None for the PI, periods,
    lines, nb or None for the design's) -> its row, with the warnings it gave, the error
    it raised and its wall time."""
    instrument, experiment, cutoff, periods, lines, nb = job
    row: dict = {"instrument": instrument, "experiment": experiment, "cutoff_hz": cutoff}
    t0 = time.perf_counter()
    kind, value = EXPERIMENTS[experiment]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            plant = _plant(instrument)
            row |= (_tracking(plant, value, cutoff, periods, nb) if kind == "track"
                    else _scanning(plant, value, cutoff, lines, nb))
        except Exception as e:  # an unstable design or a diverged plant: said, not filled
            row["error"] = f"{type(e).__name__}: {e}"
    row["warnings"] = [str(w.message) for w in caught]
    row["wall_s"] = time.perf_counter() - t0
    return row


def describe(row: dict) -> str:
    """One line of a finished run."""
    c = row["cutoff_hz"]
    name = "PI" if c is None else f"PI+RC q {c:g} Hz"
    head = f"{row['instrument']:9s} {LABELS[row['experiment']]:13s} {name:15s}"
    if "error" in row:
        return f"{head} FAILED: {row['error']}"
    adv = f"nq {row['nq']:2d} nb {row['nb']:2d}" if "nq" in row else " " * 11
    if EXPERIMENTS[row["experiment"]][0] == "track":
        per = " ".join(f"{v * 1e9:.2f}" for v in row["rms_per_period_m"])
        body = f"RMS per period (nm) {per}"
        if "max_regeneration" in row:
            body += f"; max R {row['max_regeneration']:.3g}"
    else:
        body = (f"CSE {row['cse']:.4g}, profile {row['profile_error_m'] * 1e9:.3g} nm, force "
                f"true {row['true_mean_force_n'] * 1e9:.3g} / estimator "
                f"{row['estimator_mean_force_n'] * 1e9:.3g} nN, guard "
                f"{row['contact_guard_periods']}")
    return f"{head} {adv} {body} ({row['wall_s']:.1f} s)"


def _cell(row: dict | None, key: str, scale: float, fmt: str) -> str:
    if row is None:
        return "not run"
    if "error" in row:
        return "failed"
    return format(row[key] * scale, fmt)


def markdown(rows: list[dict], instruments: list[str], experiments: list[str],
             cutoffs: list[float]) -> str:
    """The study's tables: tracking and scans, each RC row against the PI of its
    instrument and experiment (metrics.rc_gain_text); cells not run say so."""
    from afmsim.metrics import rc_gain_text

    at = {(r["instrument"], r["experiment"], r["cutoff_hz"]): r for r in rows}

    def gain(pi, rc, key):
        if pi is None or rc is None or "error" in pi or "error" in rc:
            return "-"
        return rc_gain_text(pi[key], rc[key])

    out = []
    tracks = [e for e in experiments if EXPERIMENTS[e][0] == "track"]
    scans = [e for e in experiments if EXPERIMENTS[e][0] == "scan"]
    if tracks:
        out += ["| instrument | experiment | controller | nq | nb | max R(w) | RMS error, last "
                "period (nm) | RC gain |", "|---|---|---|---|---|---|---|---|"]
        for inst in instruments:
            for e in tracks:
                pi = at.get((inst, e, None))
                out.append(f"| {inst} | {LABELS[e]} | PI | | | | "
                           f"{_cell(pi, 'rms_last_m', 1e9, '.3f')} | |")
                for c in cutoffs:
                    rc = at.get((inst, e, c))
                    ok = rc is not None and "error" not in rc
                    out.append(
                        f"| {inst} | {LABELS[e]} | PI+RC, q {c:g} Hz | "
                        f"{rc['nq'] if ok else ''} | {rc['nb'] if ok else ''} | "
                        f"{format(rc['max_regeneration'], '.3g') if ok else ''} | "
                        f"{_cell(rc, 'rms_last_m', 1e9, '.3f')} | "
                        f"{gain(pi, rc, 'rms_last_m')} |")
        out.append("")
    if scans:
        out += ["| instrument | experiment | controller | nq | nb | CSE | RC gain | profile "
                "error (nm) | RC gain | true mean force (nN) | estimator mean force (nN) |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for inst in instruments:
            for e in scans:
                pi = at.get((inst, e, None))
                for c in (None, *cutoffs):
                    r = at.get((inst, e, c))
                    ok = r is not None and "error" not in r and c is not None
                    name = "PI" if c is None else f"PI+RC, q {c:g} Hz"
                    out.append(
                        f"| {inst} | {LABELS[e]} | {name} | {r['nq'] if ok else ''} | "
                        f"{r['nb'] if ok else ''} | {_cell(r, 'cse', 1, '.4f')} | "
                        f"{gain(pi, r, 'cse') if c is not None else ''} | "
                        f"{_cell(r, 'profile_error_m', 1e9, '.3f')} | "
                        f"{gain(pi, r, 'profile_error_m') if c is not None else ''} | "
                        f"{_cell(r, 'true_mean_force_n', 1e9, '.3f')} | "
                        f"{_cell(r, 'estimator_mean_force_n', 1e9, '.3f')} |")
    missing = [j for j in _jobs(instruments, experiments, cutoffs, 0, 0, None)
               if (j[0], j[1], j[2]) not in at]
    if missing:
        out += ["", "Not run: " + ", ".join(
            f"{i} {LABELS[e]} {'PI' if c is None else f'PI+RC q {c:g} Hz'}"
            for i, e, c, *_ in missing) + "."]
    return "\n".join(out) + "\n"


def _jobs(instruments, experiments, cutoffs, periods, lines, nb) -> list[tuple]:
    """The PIs first (the RC rows are read against them), the long scans early."""
    order = sorted(experiments, key=lambda e: e != "scan3")
    return [(i, e, c, periods, lines, nb) for c in (None, *cutoffs) for e in order
            for i in instruments]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--instruments", nargs="+", choices=list(INSTRUMENTS),
                    default=MAIN_INSTRUMENTS,
                    help="default: ideal lab lab-open; lab-no-GROUP is lab with one group "
                         "of effects off, lab-open-no-GROUP the open stage's")
    ap.add_argument("--cutoffs", nargs="+", type=float, default=[80.0, 150.0, 300.0],
                    help="q cut-offs, Hz (default 80 150 300)")
    ap.add_argument("--experiments", nargs="+", choices=list(EXPERIMENTS),
                    default=list(EXPERIMENTS))
    ap.add_argument("--periods", type=int, default=6, help="tracking periods (default 6)")
    ap.add_argument("--lines", type=int, default=4, help="scan lines (default 4)")
    ap.add_argument("--nb", type=int, default=None,
                    help="the RC's b advance, samples (default: the design's reading)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--out", default="study-instrument", help="output folder")
    ap.add_argument("--designs-only", action="store_true",
                    help="only the stage's identification and PI on each instrument")
    args = ap.parse_args()
    for flag, v, least in (("--periods", args.periods, 1), ("--lines", args.lines, 1),
                           ("--workers", args.workers, 1),
                           ("--nb", 0 if args.nb is None else args.nb, 0)):
        if v < least:
            print(f"study_instrument: error: {flag} {v} must be >= {least}", file=sys.stderr)
            return 2
    if not all(0 < c < 2500 for c in args.cutoffs):
        print(f"study_instrument: error: --cutoffs {args.cutoffs} must lie in (0, 2500) Hz "
              "(below Nyquist)", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    try:
        return _run(args, out, rows)
    except KeyboardInterrupt:
        print(f"study_instrument: interrupted: {len(rows)} runs kept in "
              f"{out / 'runs.jsonl'}", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace, out: Path, rows: list[dict]) -> int:
    """The designs, then the runs on one spawned pool, each row printed and appended to
    OUT/runs.jsonl as it ends (into rows too), then OUT/study.md."""
    from afmsim import parallel

    jobs = _jobs(args.instruments, args.experiments, args.cutoffs, args.periods, args.lines,
                 args.nb)
    t0 = time.perf_counter()
    with parallel.spawn_pool(args.workers) as pool:
        designs = pool.map(design_row, args.instruments)
        for d in designs:
            s = d["stage"]
            print(f"{d['instrument']:9s} identified stage: DC gain {s['dc_gain']:.4g}, "
                  f"bandwidth {s['bandwidth_hz']:.4g} Hz, resonance {s['resonance_hz']:.4g} "
                  f"Hz, fit error {s['fit_error']:.3g}; {d['pi']}", flush=True)
        (out / "designs.json").write_text(json.dumps(designs, indent=2))
        if args.designs_only:
            return 0
        with (out / "runs.jsonl").open("w") as log:
            for row in pool.imap_unordered(run_one, jobs):
                rows.append(row)
                log.write(json.dumps(row) + "\n")
                log.flush()
                print(describe(row), flush=True)
                for w in row["warnings"]:
                    print(f"    warning: {w}", flush=True)
    table = markdown(rows, args.instruments, args.experiments, args.cutoffs)
    (out / "study.md").write_text(table)
    print(f"\n{table}\n{len(rows)} runs in {time.perf_counter() - t0:.0f} s; tables: "
          f"{out / 'study.md'}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
