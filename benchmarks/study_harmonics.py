"""The averaged probe's steady state against the single-mode lever's harmonic balance, on
the harmonic path and on its periodic orbit (docs/physics.md, "The harmonic path's
error"): why the averaged probe integrates its cycle over the orbit.

At points of a steady approach curve, both fidelities as bench_fidelity.py's curves, and
the lever's steady state at the same stage geometry (the gap at rest, gap - deflection)
by harmonic balance: the drive's response A = |F_d / (k - m w^2 + i w c - K_c)| (the drive
at the resonance, the plant's default) with K_c the force's in-phase first harmonic per
unit amplitude, the mean deflection F0 / k, the force the plugin's own law (sampled
through afmsim_cycle_check at zero amplitude), over three paths:

- harmonic: z0 + A cos(psi), the averaged probe's cycle integrals before the orbit's;
- shifted: that path moved by the higher harmonics' deflection at its closest approach;
- orbit: the path the higher harmonics make, z0 + A cos(psi) + delta(psi), delta the
  mode's quasi-static response F_n / (k (1 - n^2)) to each harmonic n >= 2 of the force
  on that path (self-consistent: the single-mode lever's periodic orbit itself).

The amplitudes are the lock-in's readings less its filter's 2 w ripple (sampled at the
same phase each tick, 70 whole cycles: its reading less the envelope on the averaged
plant, about +0.8 pm), taken from both plants' readings alike.

    python benchmarks/study_harmonics.py [--law dmt|hertz|lj] [--nodes N]
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import sys
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

from afmsim import _native  # noqa: E402
from afmsim.plant import Plant  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_fidelity import CURVE_TICKS, TOUCH_Z  # noqa: E402

STEPS_NM = (2, 5, 10, 20)  # the stage past the touch, approaching
PATHS = ("harmonic", "shifted", "orbit")


def steady_points(probe: dict) -> dict[str, np.ndarray]:
    """(lock-in amplitude, smallest gap, mean force, peak force, gap at rest, the lock-in's
    ripple) after the harness's CURVE_TICKS (steady) at each of STEPS_NM, from 5 nm short
    of the touch, at both fidelities (the ripple: the averaged plant's reading less its
    envelope, m; nan at full resolution)."""
    out = {}
    for fid in ("full", "averaged"):
        p = Plant(fidelity=fid, probe=probe)
        p.reset(TOUCH_Z - 5e-9)
        k = p.probe_constants.k_n_m
        rows = []
        for s in STEPS_NM:
            for _ in range(CURVE_TICKS):
                m = p.step(TOUCH_Z + s * 1e-9)
            ripple = math.nan
            if fid == "averaged":
                st = p.get_state()
                z0 = st[p.state_index("force_step_mean")] / k
                w = st[p.state_index("drive_omega")]
                ripple = m.lockin_amplitude_m - math.hypot(m.deflection_m - z0,
                                                           m.tip_velocity_m_s / w)
            rows.append((m.lockin_amplitude_m, m.min_gap_m, m.mean_force_n, m.peak_force_n,
                         m.gap_m - m.deflection_m, ripple))
        out[fid] = np.array(rows)
    return out


def force_law(plant: Plant, lo_m: float, hi_m: float):
    """F(gap) (N) and dF/dgap (N/m) of the averaged plant's probe, interpolated from its
    own law sampled on [lo_m, hi_m] (the cycle integrals' mean over a path of zero
    amplitude): every
    0.01 pm from 0.2 nm below the contact to 1 nm above it (LJ's wall changes by a
    percent in 0.1 pm), coarser beyond."""
    f = _native.load_plugin().afmsim_cycle_check
    f.restype = ctypes.c_int
    f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                  ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double)]
    gaps = np.unique(np.concatenate([np.linspace(lo_m, -0.2e-9, 2000),
                                     np.linspace(-0.2e-9, 1.2e-9, 140001),
                                     np.linspace(1.2e-9, hi_m, 20000)]))
    vals = np.empty(gaps.size)
    t, d = (ctypes.c_double * 5)(), (ctypes.c_double * 5)()
    for i, g in enumerate(gaps):
        if f(plant.model._address, plant.data._address, 0.0, g, t, d) < 0:
            raise RuntimeError("study_harmonics: the plant has no averaged probe")
        vals[i] = d[0]
    slope = np.gradient(vals, gaps)
    return (lambda g: np.interp(g, gaps, vals)), (lambda g: np.interp(g, gaps, slope))


class Orbit:
    """The single-mode lever's steady state over one of PATHS (N nodes on the cycle)."""

    def __init__(self, force, stiffness, k: float, q: float, a_free: float,
                 nodes: int) -> None:
        self.force, self.stiffness, self.k = force, stiffness, k
        self.q = q
        self.fd_over_k = a_free / q  # the drive at the resonance, F_d / k
        self.psi = (np.arange(nodes) + 0.5) * 2 * np.pi / nodes
        x = np.abs(self.psi[:, None] - self.psi[None, :])
        # sum over n >= 2 of cos(n x) / (n^2 - 1), in closed form for x in [0, 2 pi]
        # (times the node weight 2 pi / N over pi)
        self.kernel = (0.5 + 0.25 * np.cos(x) - 0.5 * (np.pi - x) * np.sin(x)) * 2 / nodes

    def path(self, amp: float, rest: float, kind: str) -> np.ndarray:
        """The gap over the cycle (m) at amplitude amp (m) and rest gap rest (m, the
        stage's, before the mean deflection): the deflection beyond the first harmonic,
        x = z0 + delta, solved by Newton's method on x = M F(rest + A cos(psi) + x),
        M the mean's 1 / k and (orbit) the higher harmonics' response, or (shifted) that
        response at the closest approach alone."""
        n = self.psi.size
        mean = np.full((n, n), 1.0 / (n * self.k))
        if kind == "orbit":
            op = mean - self.kernel / self.k
        elif kind == "shifted":
            op = mean - np.tile(0.5 * (self.kernel[n // 2 - 1] + self.kernel[n // 2]),
                                (n, 1)) / self.k
        else:
            op = mean
        base = rest + amp * np.cos(self.psi)
        x = np.zeros(n)
        r = x - op @ self.force(base)
        for _ in range(200):
            if float(np.abs(r).max()) < 1e-17:
                break
            jac = np.eye(n) - op * self.stiffness(base + x)[None, :]
            step = np.linalg.solve(jac, r)
            # (backtracking: LJ's wall throws a full step far off)
            for t in 0.5 ** np.arange(30):
                xn = x - t * step
                rn = xn - op @ self.force(base + xn)
                if np.abs(rn).max() < np.abs(r).max():
                    break
            x, r = xn, rn
        return base + x

    def residual(self, amp: float, rest: float, kind: str) -> float:
        """The drive's steady response at amp less amp (m): zero on the steady state."""
        f = self.force(self.path(amp, rest, kind))
        kc_over_k = 2 * np.mean(f * np.cos(self.psi)) / (amp * self.k)
        # F_d / |k - m w^2 + i w c - K_c| at w = w0, F_d = k A_free / Q
        return self.fd_over_k / abs(1j / self.q - kc_over_k) - amp


    def steady_amplitude(self, guess: float, rest: float, kind: str) -> float:
        """The steady amplitude (m) nearest guess: the residual's sign change, found in
        5 pm steps from guess, then bisected (Brent) to 1e-16 m."""
        def res(a: float) -> float:
            return self.residual(a, rest, kind)
        up = res(guess) > 0  # the response exceeds the amplitude: the root lies above
        a, step = guess, 5e-12 if up else -5e-12
        for _ in range(400):
            b = a + step
            if (res(b) > 0) != up:
                lo, hi = sorted((a, b))
                return brentq(res, lo, hi, xtol=1e-16)
            a = b
        raise RuntimeError(f"study_harmonics: no steady amplitude within 2 nm of {guess:g} m")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--law", choices=("dmt", "hertz", "lj"), default="dmt",
                    help="the force law (conservative: one force at each gap)")
    ap.add_argument("--nodes", type=int, default=2048, help="nodes on the cycle (>= 256)")
    args = ap.parse_args()
    if args.nodes < 256:
        print(f"study_harmonics: error: --nodes {args.nodes} must be >= 256", file=sys.stderr)
        return 2
    warnings.simplefilter("ignore")
    try:
        _run(args)
    except KeyboardInterrupt:
        print("study_harmonics: interrupted (the rows above are complete)", file=sys.stderr)
        return 130
    return 0


def _run(args: argparse.Namespace) -> None:
    probe = {} if args.law == "dmt" else {"force_model": args.law}
    pts = steady_points(probe)
    plant = Plant(fidelity="averaged", probe=probe)
    pc = plant.probe_constants
    force, stiffness = force_law(plant, -30e-9, 2 * pc.free_amplitude_m + 30e-9)
    orbit = Orbit(force, stiffness, pc.k_n_m, pc.q, pc.free_amplitude_m, args.nodes)
    print(f"{args.law}: the steady state past the touch, each path against the full plant",
          flush=True)
    print(" step | amplitude - full's, pm          | closest approach - full's, pm   "
          "| peak force / full's - 1")
    print("  nm  | plant  harmonic shifted orbit  | plant  harmonic shifted orbit  "
          "| plant   harmonic shifted orbit")
    for i, s in enumerate(STEPS_NM):
        fa, av = pts["full"][i], pts["averaged"][i]
        rest, ripple = av[4], av[5]
        cols = {"plant": (av[0] - ripple, av[1], av[3])}
        for kind in PATHS:
            amp = orbit.steady_amplitude(av[0] - ripple, rest, kind)
            gap = orbit.path(amp, rest, kind)
            cols[kind] = (amp, gap.min(), force(gap).max())
        fa = fa.copy()
        fa[0] -= ripple  # (the full plant's reading carries the same ripple)
        da = " ".join(f"{(c[0] - fa[0]) * 1e12:+7.1f}" for c in cols.values())
        dd = " ".join(f"{(c[1] - fa[1]) * 1e12:+7.2f}" for c in cols.values())
        dp = " ".join(f"{c[2] / fa[3] - 1:+7.2%}" for c in cols.values())
        print(f" {s:4d} | {da} | {dd} | {dp}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
