"""Logging overhead of the rerun recording on the default scan, measured side by side,
and the recording's size.

    python benchmarks/bench_recording.py
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from afmsim import Plant  # noqa: E402
from afmsim.design import design_for_stage  # noqa: E402
from afmsim.raster import ScanConfig  # noqa: E402
from afmsim.scan import recorded_scan, scan  # noqa: E402


def main() -> None:
    plant = Plant()
    design = design_for_stage(plant)
    cfg = ScanConfig()
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scan.rrd"
        # "recorded" as `afmsim scan` records (a profile figure per line here), "images"
        # without the profile figures
        for mode in ("plain", "recorded", "images", "plain ", "recorded ", "images "):
            t0 = time.perf_counter()
            if mode.startswith("plain"):
                scan(plant, cfg, design=design)
            else:
                recorded_scan(plant, cfg, path, {}, design=design,
                              profiles=16 if mode.startswith("recorded") else 0)
            times.setdefault(mode.strip(), []).append(time.perf_counter() - t0)
            if mode.startswith("recorded"):
                size = path.stat().st_size
    plain, recorded = min(times["plain"]), min(times["recorded"])
    print(f"{'default scan':24s} {'wall s':>8s}")
    print(f"{'without recording':24s} {plain:8.3f}")
    print(f"{'with recording':24s} {recorded:8.3f}")
    print(f"{'logging overhead':24s} {100 * (recorded / plain - 1):7.1f} %")
    images = min(times["images"])
    print(f"{'without profile figures':24s} {images:8.3f}  "
          f"({100 * (images / plain - 1):.1f} % overhead)")
    print(f"{'recording size':24s} {size / 1e6:8.2f} MB")


if __name__ == "__main__":
    main()
