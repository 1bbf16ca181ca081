"""The averaged probe's shadow harness: both fidelities on the same work, each comparison
printed with its tolerance (issue 33), and the speed-ups of the closed-loop scans through
the compiled loop (the scanned lines after the same engage, medians of 3 runs of each
fidelity), the Python loop and the plant FMU (--skip-python leaves the last two out).

    python benchmarks/bench_fidelity.py [--lines 9] [--skip-python] [--stage]

Last line: `fidelity: all N comparisons within tolerance`, or the ones that are not.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from afmsim import Plant  # noqa: E402
from afmsim.design import design_for_stage, identify_scan_loop  # noqa: E402
from afmsim.raster import ScanConfig  # noqa: E402
from afmsim.samples import HeightMap, grating, rotated_grating  # noqa: E402
from afmsim.scan import scan  # noqa: E402

A_FREE = 52e-9
TOUCH_Z = 9.9175e-6 - A_FREE  # the stage height where the free tip meets the grating
RESULTS: list[tuple[str, bool]] = []


def check(name: str, value: float, tol: float, unit: str = "") -> None:
    """Print one comparison and keep whether it holds."""
    ok = bool(value <= tol)
    RESULTS.append((name, ok))
    print(f"  {name:58s} {value:11.4g} {unit:6s} (tolerance {tol:g})  {'ok' if ok else 'NOT'}")


def _trace(plant: Plant, zs, n: int, drive=None) -> np.ndarray:
    rows = []
    for i, z in enumerate(zs):
        if drive is not None and drive[i]:
            plant.set_drive(**drive[i])
        for _ in range(n):
            m = plant.step(z)
            rows.append((m.lockin_amplitude_m, m.lockin_phase_rad, m.mean_force_n,
                         m.peak_force_n))
    return np.array(rows)


def both(probe: dict, fn) -> tuple[np.ndarray, np.ndarray, Plant]:
    """fn(plant) at fidelity full and averaged; the averaged plant last."""
    out = []
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid, probe=probe)
        out.append(fn(p))
    return out[0], out[1], p


def free_lever() -> None:
    print("free lever (ring-up, drive off, drive to 30 nm, detuned 1 kHz), lock-in envelope:")

    def run(p: Plant) -> np.ndarray:
        p.reset(0.0)
        drive = [None, {"force_n": 0.0}, {"free_amplitude_m": 30e-9},
                 {"frequency_hz": 351e3}]
        return _trace(p, [0.0] * 4, 20, drive)
    f, a, _ = both({}, run)
    d = np.abs(a[:, 0] - f[:, 0]) / A_FREE
    check("free lever: steady amplitude / A_free", float(d[19]), 1e-6)
    check("free lever: transients' amplitude / A_free", float(d.max()), 1e-6)


# ticks at each point of the steady curves: 100 of the free envelope's time constants
# 2Q / w0 at the default Q (44 at Q 1000). Near the touch the tip settles onto the
# repulsive branch slowly (2 nm past it, the closest approach still moves 30 pm after 25
# ticks and 0.02 pm after 100): fewer compare two transients, not two steady states
CURVE_TICKS = 200


def curves(name: str, probe: dict) -> None:
    print(f"approach and retract, {name}:")
    steps = [-5, 0, 2, 5, 10, 20, 30, 20, 10, 5, 2, 0, -5]
    zs = [TOUCH_Z + s * 1e-9 for s in steps]

    def run(p: Plant) -> np.ndarray:
        p.reset(zs[0])
        return _trace(p, zs, CURVE_TICKS)[CURVE_TICKS - 1::CURVE_TICKS]
    f, a, p = both(probe, run)
    check(f"{name}: amplitude / A_free", float(np.max(np.abs(a[:, 0] - f[:, 0])) / A_FREE),
          2e-3)
    check(f"{name}: phase", float(np.degrees(np.max(np.abs(a[:, 1] - f[:, 1])))), 0.2, "deg")
    tap = np.abs(f[:, 2]) > 0.1e-9
    check(f"{name}: mean force (relative)", float(np.max(np.abs(a[tap, 2] / f[tap, 2] - 1))),
          0.02)
    con = f[:, 3] > 1e-9
    check(f"{name}: peak force (relative)", float(np.max(np.abs(a[con, 3] / f[con, 3] - 1))),
          0.05)
    frac = p.full_resolution_steps / (len(zs) * CURVE_TICKS * p.steps_per_tick)
    print(f"  {name}: share of MuJoCo steps at full resolution {frac:.3f}")


def branch_jumps(name: str, probe: dict) -> None:
    """The stage heights where the amplitude jumps between the attractive and repulsive
    branches, approaching and retracting in 0.1 nm steps (10 ticks each, 5 of the
    envelope's time constants)."""
    zs = TOUCH_Z + np.arange(-1.0, 3.01, 0.1) * 1e-9
    path = np.concatenate([zs, zs[::-1]])

    def run(p: Plant) -> np.ndarray:
        p.reset(path[0])
        return _trace(p, path, 10)[9::10, 0]
    f, a, _ = both(probe, run)
    n = zs.size
    for label, part in (("approach", slice(0, n)), ("retract", slice(n, 2 * n))):
        jf, ja = (int(np.argmax(np.abs(np.diff(x[part])))) for x in (f, a))
        dz = abs(path[part][ja] - path[part][jf])
        check(f"{name}: the {label} jump's stage height", dz * 1e9, 0.5, "nm")


def stage_steps() -> None:
    print("open-loop stage steps in tapping (the lock-in amplitude's response to the step, "
          "from its value before it):")
    for step in (1e-9, 5e-9, 20e-9):
        z = TOUCH_Z + 12e-9

        def run(p: Plant, z=z, step=step) -> np.ndarray:
            p.reset(z)
            before = _trace(p, [z], 30)[-1, 0]
            return _trace(p, [z + step], 30)[:, 0] - before
        f, a, _ = both({}, run)
        check(f"step {step * 1e9:g} nm: |trace difference| / step",
              float(np.max(np.abs(a - f)) / step), 0.01)


def scan_loop(design) -> None:
    print("identify_scan_loop (command to amplitude), to 1 kHz:")
    cfg = ScanConfig()
    f, a, _ = both({}, lambda p: identify_scan_loop(p, cfg, design))
    band = (f.f_hz > 0) & (f.f_hz <= 1000)
    db = 20 * np.log10(np.abs(a.response[band]) / np.abs(f.response[band]))
    ph = np.degrees(np.angle(a.response[band] / f.response[band]))
    check("scan loop: gain", float(np.max(np.abs(db))), 0.2, "dB")
    check("scan loop: phase", float(np.max(np.abs(ph))), 2.0, "deg")


def stage_at_coarser_steps() -> None:
    """Not a comparison: why the averaged plant keeps MuJoCo's step for the stage. The
    stage's G (command to z sensor, a PRBS in free flight) with MuJoCo stepped coarser,
    against the full plant's, to 1 kHz (the issue asks 0.2 dB and 1 deg)."""
    import mujoco

    from afmsim import sysid

    print("the stage with MuJoCo stepped coarser (averaged probe), G against the full "
          "plant's to 1 kHz:")
    n, z0 = 4096, 5e-6
    w = sysid.prbs(n, 20e-9, seed=0, hold=2)
    rk4 = mujoco.mjtIntegrator.mjINT_RK4
    cases = [("full", None, None), ("averaged", None, None), ("averaged", 4e-5, None),
             ("averaged", 4e-5, rk4), ("averaged", 2e-4, rk4)]
    res = []
    for fid, dt, integ in cases:
        def edit(spec, dt=dt, integ=integ):
            if dt:
                spec.option.timestep = dt
            if integ is not None:
                spec.option.integrator = integ
        p = Plant(fidelity=fid, edit=edit)
        p.reset(z0)
        y = np.array([p.step(z0 + w[k]).stage_z_m for k in range(n)])
        res.append(sysid.empirical_frequency_response(w, y - y.mean(), 2e-4, 0.05))
    band = (res[0].f_hz > 0) & (res[0].f_hz <= 1000)
    for (fid, dt, integ), fr in zip(cases[1:], res[1:], strict=True):
        r = fr.response[band] / res[0].response[band]
        label = f"{fid}, step {dt or 2e-5:g} s{', RK4' if integ is not None else ''}"
        print(f"  {label:40s} {np.max(np.abs(20 * np.log10(np.abs(r)))):7.3f} dB "
              f"{np.max(np.abs(np.degrees(np.angle(r)))):7.2f} deg")


def scans(design, lines: int, python: bool, repeats: int = 3) -> None:
    """The default grating at 3 and 21 um/s at both fidelities, compared; the wall time of
    the lines after the first (after the engage), each fidelity's median of `repeats`
    runs, alternated (the averaged 9 lines at 3 um/s take a third of a second, which a
    busy machine's other work moves by a fifth)."""
    import statistics

    print(f"closed-loop scans of the default grating, PI + RC, {lines} lines:")
    for speed in (3e-6, 21e-6):
        cfg = ScanConfig(lines=lines, speed_m_s=speed)
        res, walls, frac = {}, {"full": [], "averaged": []}, 0.0
        for _ in range(repeats):
            for fid in ("full", "averaged"):
                plant = Plant(fidelity=fid)
                stamps = []
                r = scan(plant, cfg, design=design,
                         on_line=lambda *a, s=stamps: s.append(time.perf_counter()))
                res[fid] = r
                walls[fid].append(stamps[-1] - stamps[0])
                frac = r.full_resolution_fraction
        wall = {fid: statistics.median(w) for fid, w in walls.items()}
        sim = (lines - 1) * res["full"].meta["ticks_per_line"] * 2e-4
        f, a = res["full"].summary, res["averaged"].summary
        tag = f"{speed * 1e6:g} um/s"
        for key in ("cse", "error_rms_m", "profile_error_m", "true_mean_force_n",
                    "estimator_mean_force_n"):
            check(f"{tag}: {key} (relative)", abs(a[key] / f[key] - 1), 0.03)
        img = res["averaged"].trace["height_sensor_m"] - res["full"].trace["height_sensor_m"]
        check(f"{tag}: image RMS / step height", float(np.sqrt(np.mean(img ** 2)) / 82.5e-9),
              0.01)
        print(f"  averaged speed-up at {tag}: {wall['full'] / wall['averaged']:.1f}x "
              f"(full {sim / wall['full']:.2f}, averaged {sim / wall['averaged']:.2f} "
              f"simulated s per wall s, medians of {repeats}; full resolution {frac:.3f} of "
              f"the steps)")
        if python:
            short = ScanConfig(lines=2, speed_m_s=speed)
            t = {}
            for fid in ("full", "averaged"):
                plant = Plant(fidelity=fid)
                stamps = []
                scan(plant, short, design=design, compiled=False,
                     on_line=lambda *a, s=stamps: s.append(time.perf_counter()))
                t[fid] = stamps[-1] - stamps[0]
            print(f"  Python loop's averaged speed-up at {tag}: {t['full'] / t['averaged']:.1f}x")


def fmu_speedup(repeats: int = 5) -> None:
    """The plant FMU (FMI 3.0, its C functions: bench_fmu's) at both fidelities on
    bench_fmu's work, steady tapping on a grating line, alternated; medians."""
    import statistics
    import tempfile

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_fmu import FmuRun

    from afmsim import fmu as afmfmu

    with tempfile.TemporaryDirectory() as tmp:
        path = str(afmfmu.build_fmu("plant", "3.0", tmp))
        runs = {f: FmuRun(path, raw=True, fidelity=f) for f in ("full", "averaged")}
        t = {f: [] for f in runs}
        for _ in range(repeats):
            for f, run in runs.items():
                t[f].append(run(1000))
    med = {f: statistics.median(v) for f, v in t.items()}
    print(f"  FMU's averaged speed-up (FMI 3.0, steady tapping): "
          f"{med['full'] / med['averaged']:.1f}x (full {med['full'] * 1e6:.0f} us, "
          f"averaged {med['averaged'] * 1e6:.1f} us a tick)")


def rough_sample(seed: int = 0) -> HeightMap:
    """A rough surface: white noise smoothed over 50 nm, 20 nm RMS, on 3 x 3 um."""
    rng = np.random.default_rng(seed)
    n, pixel = 601, 5e-9
    k = np.fft.fftfreq(n, pixel)
    kernel = np.exp(-0.5 * ((k[:, None] ** 2 + k[None, :] ** 2) * (2 * math.pi * 50e-9) ** 2))
    h = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * kernel))
    h = 20e-9 * (h - h.mean()) / h.std()
    return HeightMap(h - h.min(), 1.5e-6, 1.5e-6, name="rough")


def other_samples(design) -> None:
    """Closed-loop scans of the 45 deg grating, sloped walls and a rough sample, 3 lines at
    21 um/s: the scan's figures within 3 %, the image within 1 % of the step (the rough
    sample's: of its 20 nm RMS)."""
    cases = [("45 deg grating", rotated_grating(), 3e-6, 82.5e-9),
             ("sloped walls (30 deg, 20 nm edges)",
              grating(sidewall_rad=math.radians(30), edge_radius_m=20e-9), 3e-6, 82.5e-9),
             ("rough (20 nm RMS)", rough_sample(), 2e-6, 20e-9)]
    for name, sample, size, height in cases:
        print(f"closed-loop scan of the {name}, PI + RC, 3 lines at 21 um/s:")
        cfg = ScanConfig(size_m=size, lines=3, speed_m_s=21e-6)
        res = {fid: scan(Plant(fidelity=fid, sample=sample), cfg, design=design)
               for fid in ("full", "averaged")}
        f, a = res["full"].summary, res["averaged"].summary
        for key in ("cse", "error_rms_m", "profile_error_m", "true_mean_force_n",
                    "estimator_mean_force_n"):
            check(f"{name}: {key} (relative)", abs(a[key] / f[key] - 1), 0.03)
        img = res["averaged"].trace["height_sensor_m"] - res["full"].trace["height_sensor_m"]
        check(f"{name}: image RMS / height", float(np.sqrt(np.mean(img ** 2)) / height), 0.01)
        print(f"  full resolution {res['averaged'].full_resolution_fraction:.3f} of the steps")


def _ranks(v: np.ndarray) -> np.ndarray:
    r = np.empty(v.size)
    r[np.argsort(v, kind="stable")] = np.arange(v.size)
    return r


def tune_map(design, half: int) -> None:
    """afmsim tune's grid of (nq, nb) around the design's pair, the default scan, at both
    fidelities: the same optimum and the CSE maps' Spearman rank correlation >= 0.98; the
    times side by side (one worker each)."""
    from afmsim.tune import tune

    nq_range = (max(1, design.nq - half), design.nq + half)
    nb_range = (max(0, design.nb - half), design.nb + half)
    print(f"tune's grid nq {nq_range}, nb {nb_range} on the default scan:")
    out, wall = {}, {}
    for fid in ("full", "averaged"):
        t0 = time.perf_counter()
        out[fid] = tune(design, ScanConfig(), nq_range, nb_range, grid=True, workers=1,
                        probe={"fidelity": fid})
        wall[fid] = time.perf_counter() - t0
    keys = sorted(out["full"].results)
    cf = np.array([out["full"].results[k].cse for k in keys])
    ca = np.array([out["averaged"].results[k].cse for k in keys])
    rho = float(np.corrcoef(_ranks(cf), _ranks(ca))[0, 1])
    best_f, best_a = keys[int(np.argmin(cf))], keys[int(np.argmin(ca))]
    check("tune: 1 - Spearman of the CSE maps", 1.0 - rho, 0.02)
    check("tune: the optimum (nq, nb) differs (0: the same)", float(best_f != best_a), 0.0)
    print(f"  optimum full {best_f}, averaged {best_a}; {len(keys)} scans: full "
          f"{wall['full']:.0f} s, averaged {wall['averaged']:.0f} s "
          f"({wall['full'] / wall['averaged']:.1f}x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=9, help="lines of each scan (>= 2)")
    ap.add_argument("--skip-python", action="store_true", help="no Python-loop timing")
    ap.add_argument("--skip-samples", action="store_true",
                    help="no scans of the 45 deg grating, sloped walls and rough sample")
    ap.add_argument("--tune-half", type=int, default=2, metavar="N",
                    help="tune's grid: the design's nq and nb +-N (0: no tune comparison)")
    ap.add_argument("--stage", action="store_true",
                    help="also the stage's G with MuJoCo stepped coarser (why it is not)")
    args = ap.parse_args()
    warnings.simplefilter("ignore")  # the scans' contact-law warnings are not its output
    free_lever()
    for name, probe in (("dmt", {}), ("hertz", {"force_model": "hertz"}),
                        ("jkr", {"force_model": "jkr"}), ("lj", {"force_model": "lj"}),
                        ("kelvin-voigt", {"force_model": "hertz", "viscosity": "50"})):
        curves(name, probe)
    for name, probe in (("dmt", {}), ("jkr", {"force_model": "jkr"})):
        branch_jumps(name, probe)
    stage_steps()
    if args.stage:
        stage_at_coarser_steps()
    design = design_for_stage(Plant())
    scan_loop(design)
    scans(design, max(args.lines, 2), not args.skip_python)
    if not args.skip_python:
        fmu_speedup()
    if not args.skip_samples:
        other_samples(design)
    if args.tune_half:
        tune_map(design, args.tune_half)
    bad = [n for n, ok in RESULTS if not ok]
    if bad:
        print(f"fidelity: {len(bad)} of {len(RESULTS)} comparisons outside tolerance: "
              + "; ".join(bad))
    else:
        print(f"fidelity: all {len(RESULTS)} comparisons within tolerance")


if __name__ == "__main__":
    main()
