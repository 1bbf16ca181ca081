"""The probe's commands: info (the plant's parameters) and tap (steady tapping)."""

from __future__ import annotations

import argparse
import math

import numpy as np

from afmsim.cli import common


def cmd_info(args: argparse.Namespace) -> int:
    from afmsim.plant import Plant

    plant = Plant(args.model, **common.plant_kwargs(args))
    print(f"model: {plant.model_path}")
    print(plant.tip_description)
    print(f"servo period {plant.servo_period_s:g} s = {plant.steps_per_tick} MuJoCo steps "
          f"of {plant.timestep_s:g} s")
    print(f"{'parameter':32s} {'value':>24s}  unit")
    for p in plant.parameters():
        v = p.value
        text = f"{v[0]:g} .. {v[1]:g}" if isinstance(v, tuple) else str(v)
        print(f"{p.name:32s} {text:>24s}  {p.unit}")
    inst = plant.instrument
    print()
    for line in inst.describe():
        print(line)
    for key, lsb in inst.resolutions(plant.travel_m["stage_z"][1] -
                                     plant.travel_m["stage_z"][0]).items():
        print(f"  {key} = {'off' if lsb is None else f'{lsb:.4g} m'}")
    print()
    for pkg, ver in common.versions():
        print(f"{pkg:10s} {ver}")
    return 0


def cmd_tap(args: argparse.Namespace) -> int:
    """Steady tapping over the sample at a fixed stage height: a quick look at the probe."""
    from afmsim.plant import Plant

    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration {args.duration:g} s must be > 0")
    rrd = common.output_file(args.rrd) if args.rrd else None
    plant = Plant(args.model, **common.plant_kwargs(args))
    n = int(round(args.duration / plant.servo_period_s))
    if n < 1:
        raise ValueError(f"--duration {args.duration:g} s is shorter than one servo period "
                         f"({plant.servo_period_s:g} s)")
    names = ("time_s", "lockin_amplitude_m", "lockin_phase_rad", "mean_force_n",
             "peak_force_n", "deflection_m")
    common.check_run_size(f"--duration {args.duration:g}", n, 8 * len(names) * n, args.force)
    m = plant.reset(args.z, args.x, 0.0)
    series = {k: np.empty(n) for k in names}  # allocated once: nothing grows per tick
    with common.Progress(n, "tapping", "tick") as bar:
        for i in range(n):
            m = plant.step(args.z, args.x, 0.0)
            for k, v in series.items():
                v[i] = getattr(m, k)
            bar.update(1)
    tail = np.column_stack([series[k][n // 2:] for k in ("lockin_amplitude_m", "mean_force_n",
                                                          "peak_force_n")])
    free = plant.probe_constants.free_amplitude_m
    print(f"stage z {args.z:g} m, x {args.x:g} m, {args.duration:g} s simulated")
    print(plant.tip_description)
    print(f"surface under the tip      {m.surface_height_m * 1e9:10.3f} nm (world z)")
    print(f"amplitude (lock-in)        {tail[:, 0].mean() * 1e9:10.3f} nm "
          f"({tail[:, 0].mean() / free:.3f} of free)")
    print(f"phase (lock-in)            {np.degrees(m.lockin_phase_rad):10.3f} deg")
    print(f"mean tip-sample force      {tail[:, 1].mean() * 1e9:10.4f} nN")
    print(f"peak tip-sample force      {tail[:, 2].mean() * 1e9:10.4f} nN")
    print(f"peak indentation           {m.peak_indentation_m * 1e9:10.4f} nm")
    print(f"dissipated energy / cycle  {m.dissipated_energy_j * 1e18:10.4f} aJ")
    if args.rrd:
        from afmsim.recording import record_series

        t = series.pop("time_s")
        path = record_series(rrd, t, series,
                             vars(args), burst=plant.deflection_burst(), spawn=args.spawn)
        print(f"recording: {path}")
    return 0


def add_parsers(sub) -> None:
    i = sub.add_parser("info", help="print the plant's parameters (the tip's included) and "
                                    "installed versions")
    common.add_tip_args(i)
    t = sub.add_parser("tap", help="steady tapping at a fixed stage height; prints a summary")
    t.add_argument("--z", type=float, default=9.8815e-6,
                   help="stage z command, m (default 9.8815e-6: about 0.7 of the free "
                        "amplitude on a grating line)")
    t.add_argument("--x", type=float, default=0.0, help="scanner x command, m (default 0)")
    t.add_argument("--duration", type=float, default=0.02,
                   help="simulated time, s (default 0.02)")
    t.add_argument("--rrd", default=None, help="write a rerun recording to this path")
    t.add_argument("--spawn", action="store_true",
                   help="also show the recording in a live rerun viewer (needs a display)")
    t.add_argument("--force", action="store_true",
                   help="run even beyond a day's estimated time (at a nominal "
                        f"{common.NOMINAL_TICKS_PER_S} servo ticks/s)")
    common.add_tip_args(t)
