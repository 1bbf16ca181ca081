"""Steady tapping on the default grating, Python stepping the plant at the servo rate.

Prints simulated seconds per wall second (one core) for the fast default and for the
MuJoCo-joint reference, measured in the same run, and their ratio. The trivial
controller holds the z command at about 0.7 of the free amplitude on a grating line;
the scanner moves along y (along the line) at 3 um/s, so every MuJoCo step looks up
a new point of the heightfield.

Then the probe variants of the same tapping (1 and 3 modes, with and without thermal
noise at 300 K) under each integrator, contact (the default) and rk4-fixed (the rule
it replaced), each against 1 mode without noise under the same integrator; runs
alternate, best of --repeats. Then each integrator's accuracy on every force model
(steady tapping on the grating line, and on a flat sample at 15 nm driven 100 Hz below
f0), against the same plant converged (contact integrator, 1000 fine steps per cycle).
The last line is the default tapping's speed-up over rk4-fixed.

    python benchmarks/bench_plant.py [--seconds 1.0] [--reference-spc 48]
                                     [--probe-seconds 0.1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import os
import time

# one core: keep numpy's BLAS threads from spinning on the other
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from afmsim import Plant, flat  # noqa: E402

Z = 9.8815e-6  # about 0.7 of the free amplitude on a grating line
SPEED = 3e-6   # m/s


def run(plant: Plant, sim_seconds: float) -> tuple[float, float]:
    plant.reset(Z, 0.0, -1.5e-6)
    n = max(1, int(round(sim_seconds / plant.servo_period_s)))
    t0 = time.perf_counter()
    for i in range(n):
        m = plant.step(Z, 0.0, -1.5e-6 + SPEED * (i + 1) * plant.servo_period_s)
    wall = time.perf_counter() - t0
    return n * plant.servo_period_s / wall, m.lockin_amplitude_m


CONVERGED = {"substeps_per_cycle": 1000, "coarse_ratio": 50}
ACCURACY_CASES = (("tapping on the grating line", None, Z, None),
                  ("flat, 15 nm, 100 Hz below f0", "flat", 10e-6 - 15e-9, 349.9e3))


def settled(probe: dict, sample, z: float, drive_hz) -> tuple[float, float, float]:
    """Lock-in amplitude (m), phase (rad) and mean force (N) after 40 ticks at z."""
    probe = dict(probe) | ({"drive_frequency": drive_hz} if drive_hz else {})
    plant = Plant(probe=probe, **({"sample": flat()} if sample else {}))
    plant.reset(z)
    for _ in range(40):
        m = plant.step(z)
    return m.lockin_amplitude_m, m.lockin_phase_rad, m.mean_force_n


def accuracy(integrator: str) -> dict[str, tuple[float, float, float]]:
    """Worst |amplitude error|, |phase error| (deg) and |mean force error| per model."""
    out = {}
    for model in ("dmt", "hertz", "lj", "jkr"):
        worst = [0.0, 0.0, 0.0]
        for _, sample, z, fd in ACCURACY_CASES:
            ref = settled({"force_model": model} | CONVERGED, sample, z, fd)
            got = settled({"force_model": model, "integrator": integrator}, sample, z, fd)
            errs = (abs(got[0] / ref[0] - 1), abs(math.degrees(got[1] - ref[1])),
                    abs(got[2] / ref[2] - 1))
            worst = [max(w, e) if math.isfinite(e) else math.inf
                     for w, e in zip(worst, errs, strict=True)]
        out[model] = tuple(worst)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated s for the fast plant")
    ap.add_argument("--reference-seconds", type=float, default=0.004,
                    help="simulated s for the reference")
    ap.add_argument("--reference-spc", type=int, default=48,
                    help="reference RK4 steps per cycle (the issue's minimum: 48)")
    ap.add_argument("--probe-seconds", type=float, default=0.1,
                    help="simulated s of each probe variant (modes, thermal noise)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="alternated runs of each probe variant (the best is kept)")
    args = ap.parse_args()
    fast_rate, fast_amp = run(Plant(), args.seconds)
    ref_rate, _ = run(Plant(reference=True, reference_steps_per_cycle=args.reference_spc),
                      args.reference_seconds)
    print(f"{'plant':34s} {'sim s / wall s':>15s}")
    print(f"{'fast default':34s} {fast_rate:15.3f}")
    print(f"{f'reference (RK4, {args.reference_spc} steps/cycle)':34s} {ref_rate:15.4f}")
    print(f"{'ratio fast / reference':34s} {fast_rate / ref_rate:15.1f}")
    print(f"(final amplitude {fast_amp * 1e9:.2f} nm)")
    print()

    variants = (("1 mode", {}), ("3 modes", {"nmodes": 3}),
                ("1 mode, temperature 300 K", {"temperature": 300.0}),
                ("3 modes, 300 K", {"nmodes": 3, "temperature": 300.0}))
    integrators = ("contact", "rk4-fixed")
    best = {}
    for _ in range(args.repeats):
        for name, probe in variants:
            for integ in integrators:
                rate, _ = run(Plant(probe=probe | {"integrator": integ}), args.probe_seconds)
                best[name, integ] = max(rate, best.get((name, integ), 0.0))
    print(f"{'probe, the same tapping':28s} {'integrator':>10s} {'sim s / wall s':>15s} "
          f"{'against 1 mode':>15s}")
    for name, _ in variants:
        for integ in integrators:
            rate = best[name, integ]
            print(f"{name:28s} {integ:>10s} {rate:15.3f} {best['1 mode', integ] / rate:14.2f}x")
    print()

    print("accuracy against the converged plant (worst of the two cases above):")
    print(f"{'model':6s} {'integrator':>10s} {'amplitude':>10s} {'phase deg':>10s} "
          f"{'mean force':>11s}")
    for integ in integrators:
        for model, (ea, ep, ef) in accuracy(integ).items():
            print(f"{model:6s} {integ:>10s} {ea:10.1e} {ep:10.4f} {ef:11.1e}")
    print()
    speedup = best["1 mode", "contact"] / best["1 mode", "rk4-fixed"]
    print(f"speed-up over rk4-fixed: {speedup:.1f}x")


if __name__ == "__main__":
    main()
