"""What several commands share: design, tip and sample options, and how they print."""

from __future__ import annotations

import argparse
import importlib.metadata
import math


def versions() -> list[tuple[str, str]]:
    out = []
    for pkg in ("afmsim", "mujoco", "numpy", "scipy", "fmpy", "rerun-sdk"):
        try:
            out.append((pkg, importlib.metadata.version(pkg)))
        except importlib.metadata.PackageNotFoundError:
            out.append((pkg, "not installed"))
    return out


def add_design_args(p: argparse.ArgumentParser) -> None:
    """The controller design options shared by track, scan and tune."""
    g = p.add_argument_group("controller design")
    g.add_argument("--pi", choices=("performance", "conservative"), default="performance",
                   help="PI rule: performance (least mean |e| on a 1 Hz square wave with "
                        "gain margin >= 2, phase margin >= 45 deg; default) or conservative "
                        "(integral crossover 15 Hz)")
    g.add_argument("--q", dest="q_kind", choices=("fir", "allpole", "butterworth"),
                   default="fir", help="q filter: fir (linear phase, delay exactly nq; "
                   "default), allpole (the paper's form) or butterworth")
    g.add_argument("--q-order", type=int, default=4, help="poles of an allpole/butterworth q "
                   "(default 4)")
    g.add_argument("--q-cutoff", type=float, default=None,
                   help="q cut-off, Hz (default 80, or chosen from --nq)")
    g.add_argument("--nq", type=int, default=None,
                   help="q advance, samples (default: q's group delay)")
    g.add_argument("--nb", type=int, default=None,
                   help="b advance, samples (default: read off the phase of b T)")


def design_kwargs(args: argparse.Namespace) -> dict:
    return {"pi_rule": args.pi, "q_kind": args.q_kind, "q_order": args.q_order,
            "q_cutoff_hz": args.q_cutoff, "nq": args.nq, "nb": args.nb}


def print_design(d) -> None:
    print("controller design:")
    for line in d.describe():
        print(f"  {line}")


def add_tip_args(p: argparse.ArgumentParser) -> None:
    """The tip's shape and size, over the model's (a 20 deg cone on a 7 nm sphere)."""
    g = p.add_argument_group("tip")
    g.add_argument("--tip-shape", choices=("cone", "sphere"), default=None,
                   help="cone (capped by the apex sphere, tangent to it) or sphere (the apex "
                        "sphere alone); default: the model's (cone)")
    g.add_argument("--cone-angle", type=float, default=None, metavar="DEG",
                   help="the cone's half-angle, degrees, in (0, 90) (default: the model's, 20)")
    g.add_argument("--tip-radius", type=float, default=None, metavar="M",
                   help="the apex sphere's radius, m (default: the model's, 7e-9)")


def describe_tip(config: dict) -> str:
    """afmsim.plant.describe_tip, imported when needed (the CLI starts without MuJoCo)."""
    from afmsim.plant import describe_tip

    return describe_tip(config)


def probe_overrides(args: argparse.Namespace) -> dict:
    """The probe configuration the tip options ask for (afmsim.Plant's probe=)."""
    out: dict = {}
    if args.tip_shape is not None:
        out["tip_shape"] = args.tip_shape
    if args.cone_angle is not None:
        if not (math.isfinite(args.cone_angle) and 0 < args.cone_angle < 90):
            raise ValueError(f"--cone-angle {args.cone_angle!r} deg must be in (0, 90)")
        if args.tip_shape == "sphere":
            raise ValueError("--cone-angle applies to the cone; it was given with "
                             "--tip-shape sphere")
        out["cone_half_angle"] = math.radians(args.cone_angle)
    if args.tip_radius is not None:
        if not (math.isfinite(args.tip_radius) and args.tip_radius >= 0):
            raise ValueError(f"--tip-radius {args.tip_radius!r} m must be >= 0")
        out["tip_radius"] = args.tip_radius
    return out


# the force figures of a scan, true (simulated) and estimated (the paper's amplitude
# formula), each against the nominal force
FORCE_ROWS = (("true_mean_force_n", "true mean force (nN)", 1e9),
              ("true_force_deviation_rms_n", "true force deviation RMS (nN)", 1e9),
              ("true_force_above_nominal_n", "true force above nominal (nN)", 1e9),
              ("true_peak_force_n", "true peak force (nN)", 1e9),
              ("estimator_mean_force_n", "estimator mean force (nN)", 1e9),
              ("estimator_force_deviation_rms_n", "estimator force deviation RMS (nN)", 1e9),
              ("estimator_force_above_nominal_n", "estimator force above nominal (nN)", 1e9))


def print_forces(s: dict) -> None:
    """The scan summary's force figures, true and estimator, and the contact guard."""
    print(f"  {'nominal force':36s} {s['nominal_force_n'] * 1e9:12.4g} nN")
    for key, label, scale in FORCE_ROWS:
        print(f"  {label[:-5]:36s} {s[key] * scale:12.4g} nN")
    print(f"  {'servo periods beyond the contact law':36s} {s['contact_guard_periods']:12d} "
          f"(indentation > {s['contact_guard_limit_m'] * 1e9:.3g} nm; worst "
          f"{s['contact_guard_worst_indentation_m'] * 1e9:.3g} nm)")
