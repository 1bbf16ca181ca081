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
(steady tapping on the grating line, on a flat sample at 30 and 50 nm, and at 15 nm
driven 100 Hz below f0): amplitude, phase, mean force, peak force and smallest gap
against the same plant converged (contact integrator, 1000 fine steps per cycle), with
1 mode and, for the default, with 3; and the default against rk4-fixed at the fewest
fine steps per cycle that give the same accuracy (for every model but LJ, and for every
model; 20 coarse steps per cycle, as in each integrator's own setting), by issue 13's
targets (1e-4, 0.05 deg, 1 %) and by those with issue 16's (peak force and smallest gap
within 0.1 %).
The last line is the default tapping's speed-up over rk4-fixed at the same steps (100
fine and 20 coarse steps per cycle, each integrator's own setting).

    python benchmarks/bench_plant.py [--seconds 1.0] [--reference-spc 48]
                                     [--probe-seconds 0.1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import functools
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
# JKR's flat 30 nm case is where rk4-fixed at 150 steps per cycle still misses the phase;
# at 50 nm the contact is short (3.6 % of the cycle); at 15 nm, detuned, it drifts along
# the grid of fine steps
ACCURACY_CASES = (("tapping on the grating line", None, Z, None),
                  ("flat, 30 nm", "flat", 10e-6 - 30e-9, None),
                  ("flat, 50 nm", "flat", 10e-6 - 50e-9, None),
                  ("flat, 15 nm, 100 Hz below f0", "flat", 10e-6 - 15e-9, 349.9e3))


def settled(probe: dict, sample, z: float, drive_hz) -> tuple[float, ...]:
    """Lock-in amplitude (m), phase (rad), mean force (N), peak force (N) and smallest
    gap (m) after 40 ticks at z."""
    probe = dict(probe) | ({"drive_frequency": drive_hz} if drive_hz else {})
    plant = Plant(probe=probe, **({"sample": flat()} if sample else {}))
    plant.reset(z)
    for _ in range(40):
        m = plant.step(z)
    return (m.lockin_amplitude_m, m.lockin_phase_rad, m.mean_force_n, m.peak_force_n,
            m.min_gap_m)


MODELS = ("dmt", "hertz", "lj", "jkr")
# amplitude, phase (deg), mean force: issue 13's table; peak force, smallest gap: issue 16's
TARGETS = (1e-4, 0.05, 0.01, 1e-3, 1e-3)
# fine steps per cycle, each with 20 coarse steps per cycle as at rk4-fixed's own 100 and 5
# (more coarse steps would make it dearer in free flight, which it steps as the default does)
RK4_LADDER = (100, 120, 160, 200, 300, 400, 600, 800, 1200, 1600, 2000)


def rk4_probe(steps_per_cycle: int) -> dict:
    return {"integrator": "rk4-fixed", "substeps_per_cycle": steps_per_cycle,
            "coarse_ratio": steps_per_cycle // 20}


@functools.cache
def converged(model: str, case: int, nmodes: int = 1) -> tuple[float, ...]:
    _, sample, z, fd = ACCURACY_CASES[case]
    return settled({"force_model": model, "nmodes": nmodes} | CONVERGED, sample, z, fd)


def accuracy(probe: dict, nmodes: int = 1) -> dict[str, tuple[float, ...]]:
    """Worst |amplitude error|, |phase error| (deg), |mean force error|, |peak force
    error| and |smallest gap error| (relative but the phase) per model."""
    out = {}
    for model in MODELS:
        worst = [0.0] * 5
        for case, (_, sample, z, fd) in enumerate(ACCURACY_CASES):
            ref = converged(model, case, nmodes)
            got = settled({"force_model": model, "nmodes": nmodes} | probe, sample, z, fd)
            errs = (abs(got[0] / ref[0] - 1), abs(math.degrees(got[1] - ref[1])),
                    abs(got[2] / ref[2] - 1), abs(got[3] / ref[3] - 1),
                    abs(got[4] / ref[4] - 1))
            worst = [max(w, e) if math.isfinite(e) else math.inf
                     for w, e in zip(worst, errs, strict=True)]
        out[model] = tuple(worst)
    return out


def meets(errors: tuple[float, ...], ntargets: int = 5) -> bool:
    """Whether errors meet the first ntargets of TARGETS (3: issue 13's)."""
    return all(e <= t for e, t in zip(errors[:ntargets], TARGETS[:ntargets], strict=True))


@functools.cache
def rk4_accuracy(steps_per_cycle: int) -> dict[str, tuple[float, float, float]]:
    return accuracy(rk4_probe(steps_per_cycle))


def fewest_rk4_steps(models: tuple[str, ...], ntargets: int) -> int | None:
    """The fewest fine steps per cycle of the ladder at which rk4-fixed meets the first
    ntargets targets for every one of models, or None."""
    for n in RK4_LADDER:
        errs = rk4_accuracy(n)
        if all(meets(errs[m], ntargets) for m in models):
            return n
    return None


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

    print("accuracy against the converged plant, worst of: "
          + "; ".join(name for name, *_ in ACCURACY_CASES))
    print(f"{'model':6s} {'integrator':>10s} {'modes':>5s} {'amplitude':>10s} "
          f"{'phase deg':>10s} {'mean force':>11s} {'peak force':>11s} {'min gap':>9s}")
    default = {}
    for integ, nmodes in (("contact", 1), ("rk4-fixed", 1), ("contact", 3)):
        for model, errs in accuracy({"integrator": integ}, nmodes).items():
            ea, ep, ef, ek, eg = errs
            miss = "" if meets(errs) else "  misses"
            print(f"{model:6s} {integ:>10s} {nmodes:5d} {ea:10.1e} {ep:10.4f} {ef:11.1e} "
                  f"{ek:11.1e} {eg:9.1e}{miss}")
            if integ == "contact":
                default[model, nmodes] = errs
    print("(LJ with 3 modes does not converge: the tip's higher modes ring on its stiff wall "
          "and the motion is not periodic in the drive, at 1000 steps per cycle too)")
    print()

    # The same accuracy: rk4-fixed at the fewest fine steps per cycle (of RK4_LADDER)
    # that meet the targets, timed alternated with the default (best of --repeats)
    for ntargets, what in ((3, f"amplitude {TARGETS[0]:g}, phase {TARGETS[1]:g} deg, mean "
                               f"force {TARGETS[2]:.0%}"),
                           (5, f"and peak force and smallest gap {TARGETS[3]:.1%}")):
        print(f"the same accuracy ({what}), 1 mode:")
        for label, models in (("every model but LJ", ("dmt", "hertz", "jkr")),
                              ("every model", MODELS)):
            if not all(meets(default[m, 1], ntargets) for m in models):
                print(f"  {label}: the default misses the targets")
                continue
            n = fewest_rk4_steps(models, ntargets)
            if n is None:
                print(f"  {label}: rk4-fixed meets the targets at none of {RK4_LADDER} steps "
                      "per cycle")
                continue
            fast = slow = 0.0
            for _ in range(args.repeats):
                fast = max(fast, run(Plant(), args.probe_seconds)[0])
                slow = max(slow, run(Plant(probe=rk4_probe(n)), args.probe_seconds)[0])
            print(f"  {label}: rk4-fixed needs {n} steps per cycle, {slow:.3f} sim s / wall "
                  f"s; the default (contact, 100) {fast:.3f}: {fast / slow:.1f}x")
    print()
    speedup = best["1 mode", "contact"] / best["1 mode", "rk4-fixed"]
    print(f"speed-up over rk4-fixed: {speedup:.1f}x")


if __name__ == "__main__":
    main()
