"""The scan's geometry: what to scan (ScanConfig, checked against the plant), the servo
ticks of a line, the raster path (x along a line, the line's y), the operating point
(the amplitude setpoint and the engage height) and the engage itself.

The scanner moves the sample, so the tip is over sample point (x, y) when the scanner
is at (-x, -y). Each line is a trace and a retrace along x at constant speed; before
the first line the probe starts start_gap_m above the sample and the controller closes
the gap itself (engage_probe).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from afmsim import control
from afmsim.plant import Plant

#: how the slow axis (y) reaches the next line: "retrace" at constant speed during the
#: retrace (the trace at the line's y, as most instruments), "continuous" at constant
#: speed over the whole line (trace and retrace each half a pitch), "step" in the first
#: servo tick of the next trace (a jump of a whole pitch: the tip crashes on a sample
#: that varies along y; kept to compare with)
SLOW_AXIS_MODES = ("retrace", "continuous", "step")


@dataclass(frozen=True)
class ScanConfig:
    """What to scan and how (SI units)."""

    size_m: float = 3e-6            # trace length along x
    lines: int = 4
    pixels: int = 128               # per trace
    speed_m_s: float = 21e-6
    height_m: float = 0.0           # extent along y (0: the same line again and again)
    center_m: tuple[float, float] = (0.0, 0.0)
    setpoint_ratio: float = 0.7     # the amplitude setpoint over the free amplitude
    rc: bool = True
    nq: int | None = None           # RC advances (samples); None: the design's
    nb: int | None = None
    start_gap_m: float = 300e-9     # lowest tip point above the highest sample point
    engage_timeout_s: float = 1.0
    step_height_m: float = 82.5e-9  # for the CSE (Eq. 11)
    step_width_m: float = 1.5e-6
    indentation_limit_ratio: float = 0.5  # the contact-law guard: peak indentation / R
    slow_axis: str = "retrace"      # how y moves to the next line: SLOW_AXIS_MODES

    def ticks_per_line(self, servo_period_s: float) -> int:
        """Servo ticks of one line, trace and retrace (the RC's period)."""
        return int(round(2 * self.size_m / self.speed_m_s / servo_period_s))

    def validate(self, plant: Plant) -> None:
        if not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0):
            raise ValueError(f"scan speed {self.speed_m_s!r} m/s must be > 0")
        if not 0 < self.setpoint_ratio < 1:
            raise ValueError(f"setpoint_ratio {self.setpoint_ratio!r} must be in (0, 1) of the "
                             "free amplitude")
        if not (math.isfinite(self.indentation_limit_ratio) and self.indentation_limit_ratio > 0):
            raise ValueError(f"indentation_limit_ratio {self.indentation_limit_ratio!r} must be "
                             "> 0 (of the tip radius)")
        if self.slow_axis not in SLOW_AXIS_MODES:
            raise ValueError(f"slow_axis {self.slow_axis!r} must be one of "
                             f"{', '.join(SLOW_AXIS_MODES)}")
        if self.lines < 1 or self.pixels < 2:
            raise ValueError(f"lines={self.lines} must be >= 1 and pixels={self.pixels} >= 2")
        if not (self.size_m > 0 and self.height_m >= 0):
            raise ValueError(f"scan size {self.size_m!r} x {self.height_m!r} m must be > 0")
        for axis, half, c in (("scanner_x", self.size_m / 2, self.center_m[0]),
                              ("scanner_y", self.height_m / 2, self.center_m[1])):
            lo, hi = plant.travel_m[axis]
            if not (lo <= -c - half and -c + half <= hi):
                raise ValueError(f"scan of {2 * half!r} m about {c!r} m exceeds the {axis} "
                                 f"travel [{lo!r}, {hi!r}] m")
        # the engage starts start_gap_m above the highest point; the stage then lifts
        # the lowest one to the tip: the relief must leave that engage height in travel
        relief = float(plant.model.hfield("sample").size[2])
        z0 = operating_point(plant, self)[2]
        zlo, zhi = plant.travel_m["stage_z"]
        if z0 < zlo:
            room = z0 + relief - zlo
            raise ValueError(f"the sample's relief of {relief:.4g} m does not fit the z travel "
                             f"[{zlo:g}, {zhi:g}] m: engaging {self.start_gap_m:g} m above its "
                             f"highest point needs a z command of {z0:.4g} m; at most "
                             f"{room:.4g} m of relief fits")
        hx, hy = (float(v) for v in plant.model.hfield("sample").size[:2])
        if (abs(self.center_m[0]) + self.size_m / 2 > hx
                or abs(self.center_m[1]) + self.height_m / 2 > hy):
            raise ValueError(f"the scan leaves the sample's heightfield ({2 * hx:g} x "
                             f"{2 * hy:g} m)")


def line_path(cfg: ScanConfig, n: int) -> np.ndarray:
    """x of the tip over the sample for the n ticks of one line: trace then retrace."""
    half = n // 2
    x0, x1 = cfg.center_m[0] - cfg.size_m / 2, cfg.center_m[0] + cfg.size_m / 2
    trace = x0 + (x1 - x0) * (np.arange(half) + 0.5) / half
    return np.concatenate([trace, trace[::-1], np.full(n - 2 * half, x0)])


def line_y(cfg: ScanConfig, line: int) -> float:
    """y (m) of the tip over the sample on line `line`: np.linspace(-h/2, h/2, lines)[line]
    + the centre's y, bit for bit, computed alone so that no array of every line is made."""
    if cfg.lines == 1:
        return cfg.center_m[1]
    lo, hi, div = -cfg.height_m / 2, cfg.height_m / 2, cfg.lines - 1
    delta = hi - lo
    step = delta / div
    if line == div:
        y = hi
    elif step == 0:  # as numpy's linspace: a subnormal step is applied as line / div * delta
        y = line / div * delta + lo
    else:
        y = line * step + lo
    return y + cfg.center_m[1]


def line_y_path(cfg: ScanConfig, line: int, n: int) -> np.ndarray:
    """y (m) of the tip over the sample for the n ticks of line `line` (trace then
    retrace), moved to the next line's y as cfg.slow_axis says; the last line, and a
    scan without extent along y, hold their y (the same numbers as a constant y)."""
    y0 = line_y(cfg, line)
    y1 = line_y(cfg, line + 1) if line + 1 < cfg.lines else y0
    if cfg.slow_axis == "step" or y1 == y0:
        return np.full(n, y0)  # "step": the next line's first tick jumps to its y
    if cfg.slow_axis == "continuous":
        return y0 + (y1 - y0) * (np.arange(n) + 1.0) / n
    half = n // 2
    ramp = y0 + (y1 - y0) * (np.arange(n - half) + 1.0) / (n - half)
    return np.concatenate([np.full(half, y0), ramp])


def operating_point(plant: Plant, cfg: ScanConfig) -> tuple[int, float, float]:
    """Servo ticks per line (trace and retrace: the RC period), the amplitude setpoint
    (m) and the engage height z0 (m, the z command at zero controller output: the
    sample's highest point start_gap_m below the tip's lowest point)."""
    n = cfg.ticks_per_line(plant.servo_period_s)
    a_free = plant.probe_constants.free_amplitude_m
    top = float(plant.model.hfield("sample").size[2])
    site_z = float(plant.model.body("cantilever_base").pos[2] + plant.model.site("tip").pos[2])
    return n, cfg.setpoint_ratio * a_free, site_z - a_free - cfg.start_gap_m - top


def engage_probe(plant: Plant, ctrl: control.PIRC, cfg: ScanConfig, a_set: float, z0: float,
                 x: float, y: float):
    """Reset the plant start_gap_m above the sample at scanner position (x, y) and let
    the controller close the gap until the amplitude stays within 2 % of a_set for
    10 ms. Returns the last measurement and the engage figures."""
    T = plant.servo_period_s
    m = plant.reset(z0, x, y)
    settle, peak = 0, 0.0
    for i in range(int(cfg.engage_timeout_s / T)):
        e = a_set - m.lockin_amplitude_m
        z = z0 - ctrl.update(e)
        m = plant.step(z, x, y)
        peak = max(peak, m.peak_force_n)
        settle = settle + 1 if abs(e) < 0.02 * a_set else 0
        if settle >= int(0.01 / T):
            return m, {"time_s": (i + 1) * T, "peak_force_n": peak, "z_m": z}
    raise RuntimeError(f"engage did not settle within {cfg.engage_timeout_s:g} s "
                       f"(amplitude {m.lockin_amplitude_m:.3g} m, setpoint {a_set:.3g} m)")
