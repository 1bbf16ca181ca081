"""Scan speed and memory: the default scan through the compiled loop against the Python
loop (side by side, results compared bit for bit), the 3 and 21 um/s profile comparison
(PI and PI+RC at each), the 64-line 6 x 6 um image at 21 um/s, and the peak resident
memory.

    python benchmarks/bench_scan.py [--repeats 3] [--image-lines 64] [--skip-image]
"""

from __future__ import annotations

import argparse
import os
import resource
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from afmsim import Plant  # noqa: E402
from afmsim.design import design_for_stage  # noqa: E402
from afmsim.raster import ScanConfig  # noqa: E402
from afmsim.scan import ScanResult, scan  # noqa: E402


def same(a: ScanResult, b: ScanResult) -> bool:
    """Every image, tick signal and figure of two scans equal, bit for bit."""
    return all(np.array_equal(v, getattr(b, part)[k], equal_nan=True)
               for part in ("trace", "retrace", "profile") for k, v in getattr(a, part).items()
               ) and a.summary == b.summary and a.engage == b.engage


def compiled_against_python(plant: Plant, design, repeats: int) -> None:
    """The default scan through each loop, alternated `repeats` times (best of each)."""
    cfg = ScanConfig()
    best = {False: float("inf"), True: float("inf")}
    results = {}
    for _ in range(repeats):
        for compiled in (False, True):
            t0 = time.perf_counter()
            results[compiled] = r = scan(plant, cfg, design=design, compiled=compiled)
            best[compiled] = min(best[compiled], time.perf_counter() - t0)
    sim = cfg.lines * r.meta["ticks_per_line"] * plant.servo_period_s
    print(f"{'default scan (engage and 4 lines)':44s} {'wall s':>8s} {'sim s/wall s':>13s}")
    for compiled, name in ((False, "Python loop (Plant.step per tick)"),
                           (True, "compiled loop (afm_loop.c per line)")):
        print(f"{name:44s} {best[compiled]:8.3f} {sim / best[compiled]:13.3f}")
    print(f"results identical: {'yes' if same(results[False], results[True]) else 'NO'}")
    print(f"compiled loop speed-up: {best[False] / best[True]:.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3,
                    help="runs of each loop on the default scan (the best counts)")
    ap.add_argument("--image-lines", type=int, default=64)
    ap.add_argument("--skip-image", action="store_true")
    args = ap.parse_args()
    # the contact-law warnings of the scans are not the benchmark's output
    warnings.simplefilter("ignore")
    plant = Plant()
    design = design_for_stage(plant)
    compiled_against_python(plant, design, args.repeats)
    t0 = time.perf_counter()
    sim = 0.0
    for speed in (3e-6, 21e-6):
        for rc in (False, True):
            cfg = ScanConfig(size_m=3e-6, lines=4, pixels=128, speed_m_s=speed, rc=rc)
            r = scan(plant, cfg, design=design)
            sim += cfg.lines * r.meta["ticks_per_line"] * plant.servo_period_s
    t_profile = time.perf_counter() - t0
    print(f"{'run':44s} {'wall s':>8s} {'sim s':>8s}")
    print(f"{'profiles: 3 and 21 um/s, PI and PI+RC, 4 lines':44s} {t_profile:8.1f} {sim:8.2f}")
    if not args.skip_image:
        from afmsim import grating

        rot = Plant(sample=grating(angle_rad=0.7853981633974483, half_x_m=4e-6,
                                   half_y_m=4e-6, pixel_m=10e-9))
        cfg = ScanConfig(size_m=6e-6, height_m=6e-6, lines=args.image_lines, pixels=128,
                         speed_m_s=21e-6)
        t1 = time.perf_counter()
        r = scan(rot, cfg, design=design)
        t_image = time.perf_counter() - t1
        sim_i = cfg.lines * r.meta["ticks_per_line"] * rot.servo_period_s
        print(f"{f'{cfg.lines}-line 6 x 6 um image (45 deg) at 21 um/s':44s} {t_image:8.1f} "
              f"{sim_i:8.2f}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory {rss:.0f} MB")


if __name__ == "__main__":
    main()
