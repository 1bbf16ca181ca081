"""Steady tapping on the default grating, Python stepping the plant at the servo rate.

Prints simulated seconds per wall second (one core) for the fast default and for the
MuJoCo-joint reference, measured in the same run, and their ratio. The trivial
controller holds the z command at about 0.7 of the free amplitude on a grating line;
the scanner moves along y (along the line) at 3 um/s, so every MuJoCo step looks up
a new point of the heightfield.

Then the probe variants of the same tapping (1 and 3 modes, with and without thermal
noise at 300 K), each against 1 mode without noise, in the same run.

    python benchmarks/bench_plant.py [--seconds 1.0] [--reference-spc 48] [--probe-seconds 0.1]
"""

from __future__ import annotations

import argparse
import os
import time

# one core: keep numpy's BLAS threads from spinning on the other
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from afmsim import Plant  # noqa: E402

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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated s for the fast plant")
    ap.add_argument("--reference-seconds", type=float, default=0.004,
                    help="simulated s for the reference")
    ap.add_argument("--reference-spc", type=int, default=48,
                    help="reference RK4 steps per cycle (the issue's minimum: 48)")
    ap.add_argument("--probe-seconds", type=float, default=0.1,
                    help="simulated s of each probe variant (modes, thermal noise)")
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
    print(f"{'probe, the same tapping':34s} {'sim s / wall s':>15s} {'against 1 mode':>15s}")
    variants = (("1 mode", {}), ("3 modes", {"nmodes": 3}),
                ("1 mode, temperature 300 K", {"temperature": 300.0}),
                ("3 modes, 300 K", {"nmodes": 3, "temperature": 300.0}))
    base = None
    for name, probe in variants:
        rate, _ = run(Plant(probe=probe), args.probe_seconds)
        base = base or rate
        print(f"{name:34s} {rate:15.3f} {base / rate:14.1f}x")


if __name__ == "__main__":
    main()
