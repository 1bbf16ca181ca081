"""The slow axis on the 45 deg grating: the first pixels of each trace against the rest.

For each slow-axis mode (afmsim.raster.SLOW_AXIS_MODES) and controller, scan LINES lines
of the rotated grating at the line pitch of `reproduce --full`'s images (6 um / 63) and
report, over the traces after the first line, the largest peak indentation and peak
force in the first FIRST pixels of a trace and in the other pixels, and the CSE.

    python benchmarks/bench_slow_axis.py [--lines 16] [--speed 21e-6] [--modes step,retrace]
"""

from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

from afmsim import metrics
from afmsim.plant import Plant
from afmsim.raster import ScanConfig
from afmsim.samples import rotated_grating
from afmsim.scan import scan

FIRST = 4  # pixels at a trace's start


def run(mode: str, rc: bool, lines: int, speed: float, pitch: float, pixels: int = 128
        ) -> dict:
    cfg = ScanConfig(size_m=6e-6, height_m=pitch * (lines - 1), lines=lines, pixels=pixels,
                     speed_m_s=speed, rc=rc, slow_axis=mode)
    plant = Plant(sample=rotated_grating())
    first: dict[str, list[float]] = {"ind": [], "f": []}
    rest: dict[str, list[float]] = {"ind": [], "f": []}

    def on_line(line, sig, _images):
        if line == 0:  # the first line follows the engage, not a line change
            return
        half = sig["x_m"].size // 2
        k = FIRST * half // pixels
        for d, sl in ((first, slice(0, k)), (rest, slice(k, half))):
            d["ind"].append(float(np.max(sig["peak_indentation_m"][sl])))
            d["f"].append(float(np.max(sig["peak_force_n"][sl])))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", metrics.ContactLawWarning)
        r = scan(plant, cfg, on_line=on_line)
    return {"mode": mode, "controller": "PI+RC" if rc else "PI", "lines": lines,
            "speed_um_s": speed * 1e6, "pitch_nm": pitch * 1e9,
            "first_indentation_nm": max(first["ind"]) * 1e9,
            "rest_indentation_nm": max(rest["ind"]) * 1e9,
            "first_peak_force_nN": max(first["f"]) * 1e9,
            "rest_peak_force_nN": max(rest["f"]) * 1e9,
            "cse": r.summary["cse"],
            "contact_guard_periods": r.summary["contact_guard_periods"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lines", type=int, default=16)
    ap.add_argument("--speed", type=float, default=21e-6)
    ap.add_argument("--pitch", type=float, default=6e-6 / 63)
    ap.add_argument("--modes", default="step,retrace")
    ap.add_argument("--controllers", default="pi,pirc")
    a = ap.parse_args()
    for mode in a.modes.split(","):
        for c in a.controllers.split(","):
            print(json.dumps(run(mode, c == "pirc", a.lines, a.speed, a.pitch)), flush=True)


if __name__ == "__main__":
    main()
