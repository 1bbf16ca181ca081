"""Tapping-mode raster scanning in closed loop (paper Section VI-B).

The z controller (PI, or PI + RC with the line as its period) keeps the lock-in
amplitude at the setpoint: e = A_set - A, z command = z_engage - u. Each line is a
trace and a retrace along x at constant speed; the scanner moves the sample, so the
tip is over sample point (x, y) when the scanner is at (-x, -y). Before the first
line the probe starts start_gap_m above the sample and the controller closes the
gap itself (engage). Images are written line by line to memory-mapped .npy files
when an output folder is given, so an interrupted scan keeps its finished lines.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from afmsim import control, loop, metrics, sysid
from afmsim.experiments import StageDesign, design_for_stage, read_nb
from afmsim.plant import Plant

IMAGES = ("height_command_m", "height_sensor_m", "error_m", "amplitude_m", "phase_rad",
          "mean_force_n", "peak_force_n", "peak_indentation_m", "true_height_m")
#: the images' titles and SI units in the Gwyddion file
IMAGE_TITLES = {"height_command_m": ("height (z command)", "m"),
                "height_sensor_m": ("height (z sensor)", "m"),
                "error_m": ("amplitude error", "m"), "amplitude_m": ("amplitude", "m"),
                "phase_rad": ("phase", "rad"), "mean_force_n": ("mean force (true)", "N"),
                "peak_force_n": ("peak force (true)", "N"),
                "peak_indentation_m": ("peak indentation", "m"),
                "true_height_m": ("true height (tip-dilated)", "m")}


@dataclass(frozen=True)
class ScanConfig:
    """What to scan and how (SI units)."""

    size_m: float = 3e-6            # trace length along x
    lines: int = 4
    pixels: int = 128               # per trace
    speed_m_s: float = 21e-6
    height_m: float = 0.0           # extent along y (0: the same line again and again)
    center_m: tuple[float, float] = (0.0, 0.0)
    setpoint: float = 0.7           # of the free amplitude
    rc: bool = True
    nq: int | None = None           # RC advances (samples); None: the design's
    nb: int | None = None
    start_gap_m: float = 300e-9     # lowest tip point above the highest sample point
    engage_timeout_s: float = 1.0
    step_height_m: float = 82.5e-9  # for the CSE (Eq. 11)
    step_width_m: float = 1.5e-6
    indentation_limit_ratio: float = 0.5  # the contact-law guard: peak indentation / R

    def ticks_per_line(self, servo_period_s: float) -> int:
        """Servo ticks of one line, trace and retrace (the RC's period)."""
        return int(round(2 * self.size_m / self.speed_m_s / servo_period_s))

    def validate(self, plant: Plant) -> None:
        if not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0):
            raise ValueError(f"scan speed {self.speed_m_s!r} m/s must be > 0")
        if not 0 < self.setpoint < 1:
            raise ValueError(f"setpoint {self.setpoint!r} must be in (0, 1) of the free "
                             "amplitude")
        if not (math.isfinite(self.indentation_limit_ratio) and self.indentation_limit_ratio > 0):
            raise ValueError(f"indentation_limit_ratio {self.indentation_limit_ratio!r} must be "
                             "> 0 (of the tip radius)")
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


@dataclass
class ScanResult:
    """Images (lines x pixels, trace and retrace), the last line's tick signals, and
    the scan's metrics."""

    config: ScanConfig
    trace: dict[str, np.ndarray]
    retrace: dict[str, np.ndarray]
    profile: dict[str, np.ndarray]
    summary: dict[str, float]
    engage: dict[str, float]
    meta: dict = field(default_factory=dict)

    def save(self, folder: str | Path) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        np.savez(folder / "profile.npz", **self.profile)
        (folder / "summary.json").write_text(json.dumps(
            {"config": asdict(self.config), "summary": self.summary, "engage": self.engage,
             "meta": self.meta}, indent=2, default=float))
        return folder


def line_path(cfg: ScanConfig, n: int) -> np.ndarray:
    """x of the tip over the sample for the n ticks of one line: trace then retrace."""
    half = n // 2
    x0, x1 = cfg.center_m[0] - cfg.size_m / 2, cfg.center_m[0] + cfg.size_m / 2
    trace = x0 + (x1 - x0) * (np.arange(half) + 0.5) / half
    return np.concatenate([trace, trace[::-1], np.full(n - 2 * half, x0)])


def _line_y(cfg: ScanConfig, line: int) -> float:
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


def operating_point(plant: Plant, cfg: ScanConfig) -> tuple[int, float, float]:
    """Servo ticks per line (trace and retrace: the RC period), the amplitude setpoint
    (m) and the engage height z0 (m, the z command at zero controller output: the
    sample's highest point start_gap_m below the tip's lowest point)."""
    n = cfg.ticks_per_line(plant.servo_period_s)
    a_free = plant.probe_constants.free_amplitude_m
    top = float(plant.model.hfield("sample").size[2])
    site_z = float(plant.model.body("cantilever_base").pos[2] + plant.model.site("tip").pos[2])
    return n, cfg.setpoint * a_free, site_z - a_free - cfg.start_gap_m - top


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


def identify_scan_loop(plant: Plant, cfg: ScanConfig, design: StageDesign,
                       samples: int = 4096, amplitude_m: float = 1e-9, seed: int = 0
                       ) -> sysid.FrequencyResponse:
    """The loop the RC sees during a scan, from a simulated run: the response from the
    controller output u (z = z0 - u) to the lock-in amplitude, tapping at the setpoint
    at the scan's first point. The probe engages with the design's PI, then u is held
    at its engaged value plus a PRBS of +-amplitude_m (two-sample levels) and the
    response is read off the FFT (stage, probe amplitude response and demodulator)."""
    n, a_set, z0 = operating_point(plant, cfg)
    x, y = -line_path(cfg, max(n, 2))[0], -cfg.center_m[1]
    travel = plant.travel_m["stage_z"]
    ctrl = design.controller(0, False, z0 - travel[1], z0 - travel[0])
    m, engage = engage_probe(plant, ctrl, cfg, a_set, z0, x, y)
    u0 = z0 - engage["z_m"]
    w = sysid.prbs(samples, amplitude_m, seed=seed, hold=2)
    amp = np.empty(samples)
    for k in range(samples):
        amp[k] = m.lockin_amplitude_m
        m = plant.step(z0 - (u0 + w[k]), x, y)
    return sysid.empirical_frequency_response(w, amp - np.mean(amp), plant.servo_period_s,
                                              0.05)


def design_for_scan(plant: Plant, cfg: ScanConfig, **kwargs) -> StageDesign:
    """design_for_stage (kwargs go to it), with nb read off the phase of b times the
    closed loop of the scan (identify_scan_loop: the stage, the probe's amplitude
    response and the demodulator) unless nb is given; the PI's margins on that loop are
    added to the design's notes."""
    d = design_for_stage(plant, **kwargs)
    fr = identify_scan_loop(plant, cfg, d)
    pi = control.pi_filter(d.kp, d.ki, d.g.dt).frequency_response(fr.f_hz)
    loop = pi * fr.response
    gm, pm = control.margins(loop, fr.f_hz)
    reading = read_nb(d.b, fr.f_hz, loop / (1 + loop), d.q_design.cutoff_hz,
                      "scan: stage, probe and lock-in, identified")
    notes = [f"PI on the scan loop (identified): gain margin {gm:.3g}, phase margin "
             f"{pm:.1f} deg", f"stage-only reading: {d.nb_reading.describe()}"]
    nb = kwargs.get("nb")
    return replace(d, nb=reading.nb if nb is None else nb, nb_reading=reading,
                   notes=d.notes + notes)


def _cse(cfg: ScanConfig, abs_err_sum_m: float, servo_period_s: float) -> float:
    """metrics.cse_of_sum with the scan's speed and the grating's step (Eq. 11)."""
    return metrics.cse_of_sum(abs_err_sum_m, servo_period_s, cfg.speed_m_s, cfg.step_height_m,
                              cfg.step_width_m)


def _force_figures(traces: dict[str, list[np.ndarray]], plant: Plant, a_set: float,
                   cfg: ScanConfig) -> tuple[dict[str, float], metrics.ContactGuard]:
    """metrics.force_summary of the per-period traces of the lines scanned."""
    c = plant.probe_constants
    return metrics.force_summary(
        *(np.concatenate(traces[n]) for n in ("mean_force_n", "peak_force_n", "amplitude_m",
                                              "peak_indentation_m")),
        c.free_amplitude_m, a_set, c.k_n_m, c.q, c.tip_radius_m, cfg.indentation_limit_ratio)


def write_gwy(path: str | Path, cfg: ScanConfig, trace: dict[str, np.ndarray],
              retrace: dict[str, np.ndarray], meta: dict | None = None) -> Path:
    """The scan's images as one Gwyddion file: a channel per image, trace and retrace
    (unscanned lines left out), over the scanned rectangle, with the scan's parameters
    as metadata."""
    from afmsim import gwy

    chans = []
    for name in IMAGES:
        title, unit = IMAGE_TITLES[name]
        chans.append(gwy.Channel(f"{title}, trace", trace[name], unit))
        chans.append(gwy.Channel(f"{title}, retrace", retrace[name], unit))
    px = cfg.size_m / cfg.pixels
    x0 = cfg.center_m[0] - cfg.size_m / 2 + px / 2
    y0 = cfg.center_m[1] - cfg.height_m / 2
    info = {f"scan {k}": v for k, v in asdict(cfg).items()} | dict(meta or {})
    return gwy.write(path, chans, (x0, x0 + (cfg.pixels - 1) * px),
                     (y0, y0 + cfg.height_m), info)


def _save_partial(folder: Path, cfg: ScanConfig, engage: dict, lines_done: int, cse: float,
                  traces: dict[str, list[np.ndarray]], plant: Plant, a_set: float) -> None:
    """summary.json of an interrupted scan: the lines finished, marked partial."""
    summary: dict = {"partial": True, "lines_done": lines_done, "lines": cfg.lines}
    if lines_done:
        done = {k: v[:lines_done] for k, v in traces.items()}
        summary |= {"cse": cse, **_force_figures(done, plant, a_set, cfg)[0]}
    (folder / "summary.json").write_text(json.dumps(
        {"config": asdict(cfg), "summary": summary, "engage": engage}, indent=2, default=float))


def scan(plant: Plant, cfg: ScanConfig, design: StageDesign | None = None,
         out: str | Path | None = None,
         progress: Callable[[int], None] | None = None,
         on_line: Callable[[int, dict[str, np.ndarray], dict[str, np.ndarray]], None] | None
         = None, compiled: bool = True) -> ScanResult:
    """Engage, then scan cfg.lines lines; returns images, the last line and metrics.

    on_line(line, signals, trace_images) is called after each line with its tick
    signals and the trace images so far (for recordings and progress displays).
    compiled runs each line in C (afmsim.loop); False steps the plant from Python
    tick by tick, with the same numbers bit for bit (slower: the reference)."""
    cfg.validate(plant)
    if design is None:
        design = design_for_scan(plant, cfg)
    if cfg.nq is not None or cfg.nb is not None:
        design = design.with_advances(design.nq if cfg.nq is None else cfg.nq,
                                      design.nb if cfg.nb is None else cfg.nb)
    T = plant.servo_period_s
    n, a_set, z0 = operating_point(plant, cfg)
    if n < 2 * cfg.pixels:
        raise ValueError(f"{n} servo ticks per line are fewer than 2 per pixel: lower the "
                         f"speed or the pixel count")
    travel = plant.travel_m["stage_z"]
    # the controller's output u moves z the other way: z = z0 - u
    ctrl = design.controller(n, False, z0 - travel[1], z0 - travel[0])
    x_path = line_path(cfg, n)

    m, engage = engage_probe(plant, ctrl, cfg, a_set, z0, -x_path[0], -_line_y(cfg, 0))
    if cfg.rc:
        ctrl.set_rc(True)

    # images, written line by line
    shape = (cfg.lines, cfg.pixels)
    if out is not None:
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        rows = max(1, 2 ** 17 // cfg.pixels)  # 1 MB of lines at a time

        def mk(name):
            a = np.lib.format.open_memmap(folder / f"{name}.npy", "w+", float, shape)
            for i in range(0, cfg.lines, rows):  # lines not scanned yet; Ctrl-C seen between
                a[i:i + rows] = np.nan
            a.flush()
            return a
    else:
        mk = lambda name: np.full(shape, np.nan)  # noqa: E731
    trace = {k_: mk(f"trace_{k_}") for k_ in IMAGES}
    retrace = {k_: mk(f"retrace_{k_}") for k_ in IMAGES}
    half = n // 2
    pix = np.minimum((np.arange(half) * cfg.pixels) // half, cfg.pixels - 1)

    sig = {name: np.empty(n) for name in ("x_m", "z_command_m", "stage_z_m", "amplitude_m",
                                          "phase_rad", "error_m", "mean_force_n",
                                          "peak_force_n", "peak_indentation_m",
                                          "true_height_m")}
    abs_err_sum = 0.0
    traces: dict[str, list[np.ndarray]] = {k_: [] for k_ in ("mean_force_n", "peak_force_n",
                                                             "amplitude_m",
                                                             "peak_indentation_m")}
    lines_done = 0
    try:
        for line in range(cfg.lines):
            yv = _line_y(cfg, line)
            if compiled:  # the line in one call of afm_loop.c: the same numbers
                run = loop.run_line(plant, ctrl, a_set, z0, m.lockin_amplitude_m, -x_path,
                                    np.full(n, -yv))
                sig["x_m"][:] = x_path
                sig["z_command_m"][:] = run.z_command_m
                sig["error_m"][:] = run.error_m
                sig["stage_z_m"][:] = run.signal("stage_z_m")
                sig["amplitude_m"][:] = run.signal("lockin_amplitude_m")
                sig["phase_rad"][:] = run.signal("lockin_phase_rad")
                for k_ in ("mean_force_n", "peak_force_n", "peak_indentation_m"):
                    sig[k_][:] = run.signal(k_)
                sig["true_height_m"][:] = run.signal("surface_height_m") - sig["stage_z_m"]
                m = run.last
            else:  # the reference: Python steps the plant tick by tick
                for i in range(n):
                    e = a_set - m.lockin_amplitude_m
                    z = z0 - ctrl.update(e)
                    m = plant.step(z, -x_path[i], -yv)
                    sig["x_m"][i] = x_path[i]
                    sig["z_command_m"][i] = z
                    sig["stage_z_m"][i] = m.stage_z_m
                    sig["amplitude_m"][i] = m.lockin_amplitude_m
                    sig["phase_rad"][i] = m.lockin_phase_rad
                    sig["error_m"][i] = e
                    sig["mean_force_n"][i] = m.mean_force_n
                    sig["peak_force_n"][i] = m.peak_force_n
                    sig["peak_indentation_m"][i] = m.peak_indentation_m
                    sig["true_height_m"][i] = m.surface_height_m - m.stage_z_m
            abs_err_sum += float(np.sum(np.abs(sig["error_m"])))
            for k_, v in traces.items():
                v.append(sig[k_].copy())
            vals = {"height_command_m": -sig["z_command_m"], "height_sensor_m": -sig["stage_z_m"],
                    "error_m": sig["error_m"], "amplitude_m": sig["amplitude_m"],
                    "phase_rad": sig["phase_rad"], "mean_force_n": sig["mean_force_n"],
                    "peak_force_n": sig["peak_force_n"],
                    "peak_indentation_m": sig["peak_indentation_m"],
                    "true_height_m": sig["true_height_m"]}
            counts = np.bincount(pix, minlength=cfg.pixels)
            for name, v in vals.items():
                trace[name][line] = np.bincount(pix, v[:half], cfg.pixels) / counts
                retrace[name][line] = (np.bincount(pix, v[half:2 * half][::-1], cfg.pixels)
                                       / counts)
                if out is not None:
                    trace[name].flush()
                    retrace[name].flush()
            if on_line:
                on_line(line, sig, trace)
            lines_done = line + 1
            if progress:  # after the line is kept: an interrupt raised in it loses nothing shown
                progress(n)
    except KeyboardInterrupt:
        if out is not None:  # what was scanned is kept: its images and their summary
            _save_partial(Path(out), cfg, engage, lines_done, _cse(cfg, abs_err_sum, T), traces,
                          plant, a_set)
            if lines_done:
                write_gwy(Path(out) / "images.gwy", cfg, trace, retrace,
                          {"afmsim: partial": f"{lines_done} of {cfg.lines} lines"})
        raise

    forces, guard = _force_figures(traces, plant, a_set, cfg)
    h_meas = -sig["stage_z_m"][:half]
    summary = {
        "cse": _cse(cfg, abs_err_sum, T),
        "error_rms_m": float(np.sqrt(np.mean(sig["error_m"] ** 2))),
        "error_mean_abs_m": float(np.mean(np.abs(sig["error_m"]))),
        "profile_error_m": metrics.profile_error(h_meas, sig["true_height_m"][:half]),
        **forces,
    }
    if guard.periods:
        warnings.warn(guard.describe(), metrics.ContactLawWarning, stacklevel=2)
    result = ScanResult(cfg, {k_: np.asarray(v) for k_, v in trace.items()},
                        {k_: np.asarray(v) for k_, v in retrace.items()},
                        {k_: v.copy() for k_, v in sig.items()}, summary, engage,
                        {"ticks_per_line": n, "servo_period_s": T, "kp": ctrl.kp,
                         "ki": ctrl.ki, "nq": design.nq, "nb": design.nb})
    if out is not None:
        result.save(out)
        write_gwy(Path(out) / "images.gwy", cfg, result.trace, result.retrace,
                  {f"probe {k}": v for k, v in plant.config.items()}
                  | {f"result {k}": v for k, v in summary.items()})
    return result
