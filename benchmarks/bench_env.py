"""The Gymnasium environment's step against Plant.step: the same servo ticks of a
default scan line (the design's PI driving both), side by side in one run.

    python benchmarks/bench_env.py [--ticks 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from afmsim import Plant  # noqa: E402
from afmsim.design import design_for_stage  # noqa: E402
from afmsim.env import ZScanEnv  # noqa: E402
from afmsim.raster import ScanConfig, line_path  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    cfg = ScanConfig(lines=1)
    design = design_for_stage(Plant())
    env = ZScanEnv(cfg, design=design)
    best_env = best_plant = float("inf")
    for _ in range(args.repeats):
        obs, info = env.reset(seed=0)
        ctrl, z0 = env.controller, info["z0_m"]
        n = min(args.ticks, env.n)
        t0 = time.perf_counter()
        for _ in range(n):
            obs, *_ = env.step(np.array([z0 - ctrl.update(obs[0])]))
        best_env = min(best_env, (time.perf_counter() - t0) / n)
        # the same ticks straight on the plant
        obs, info = env.reset(seed=0)
        plant, ctrl, a_set = env.plant, env.controller, env.setpoint_m
        x = line_path(cfg, env.n)
        m = plant.measure()
        t0 = time.perf_counter()
        for i in range(n):
            m = plant.step(z0 - ctrl.update(a_set - m.lockin_amplitude_m), -x[i], 0.0)
        best_plant = min(best_plant, (time.perf_counter() - t0) / n)
    print(f"{'per servo tick':28s} {'us':>8s}")
    print(f"{'Plant.step':28s} {best_plant * 1e6:8.1f}")
    print(f"{'ZScanEnv.step':28s} {best_env * 1e6:8.1f}")
    print(f"environment overhead: {(best_env / best_plant - 1) * 100:.1f} % of Plant.step")


if __name__ == "__main__":
    main()
