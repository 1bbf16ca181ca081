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
from afmsim.recording import ScanRecorder  # noqa: E402
from afmsim.scan import scan  # noqa: E402


def main() -> None:
    plant = Plant()
    design = design_for_stage(plant)
    cfg = ScanConfig()
    T = plant.servo_period_s
    n = int(round(2 * cfg.size_m / cfg.speed_m_s / T))
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scan.rrd"
        for mode in ("plain", "recorded", "plain ", "recorded "):
            rec = None
            if mode.startswith("recorded"):
                rec = ScanRecorder(path, {}, 2.5 * cfg.step_height_m, (0, 5e-8), (-2e-8, 2e-8))
                rec.model3d(plant.model)

            def on_line(line, sig, images, rec=rec):
                if rec is not None:
                    rec.line(line, line * n * T, T, {k: sig[k] for k in (
                        "amplitude_m", "error_m", "z_command_m", "stage_z_m", "mean_force_n",
                        "peak_force_n")}, {"height_m": images["height_sensor_m"],
                                           "mean_force_n": images["mean_force_n"],
                                           "error_m": images["error_m"]})
                    rec.poses(plant.model, plant.data)

            t0 = time.perf_counter()
            scan(plant, cfg, design=design, on_line=on_line)
            if rec is not None:
                rec.close()
            times.setdefault(mode.strip(), []).append(time.perf_counter() - t0)
        size = path.stat().st_size
    plain, recorded = min(times["plain"]), min(times["recorded"])
    print(f"{'default scan':24s} {'wall s':>8s}")
    print(f"{'without recording':24s} {plain:8.3f}")
    print(f"{'with recording':24s} {recorded:8.3f}")
    print(f"{'logging overhead':24s} {100 * (recorded / plain - 1):7.1f} %")
    print(f"{'recording size':24s} {size / 1e6:8.2f} MB")


if __name__ == "__main__":
    main()
