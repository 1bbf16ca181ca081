"""Command line: argument parsing and printing only; the physics lives elsewhere."""

from __future__ import annotations

import argparse
import importlib.metadata
import sys

import numpy as np


def _versions() -> list[tuple[str, str]]:
    out = []
    for pkg in ("afmsim", "mujoco", "numpy", "scipy", "fmpy", "rerun-sdk"):
        try:
            out.append((pkg, importlib.metadata.version(pkg)))
        except importlib.metadata.PackageNotFoundError:
            out.append((pkg, "not installed"))
    return out


def _add_design_args(p: argparse.ArgumentParser) -> None:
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


def _design_kwargs(args: argparse.Namespace) -> dict:
    return {"pi_rule": args.pi, "q_kind": args.q_kind, "q_order": args.q_order,
            "q_cutoff_hz": args.q_cutoff, "nq": args.nq, "nb": args.nb}


def _print_design(d) -> None:
    print("controller design:")
    for line in d.describe():
        print(f"  {line}")


def cmd_info(args: argparse.Namespace) -> int:
    from afmsim.plant import Plant

    plant = Plant(args.model)
    print(f"model: {plant.model_path}")
    print(f"servo period {plant.servo_period_s:g} s = {plant.steps_per_tick} MuJoCo steps "
          f"of {plant.timestep_s:g} s")
    print(f"{'parameter':32s} {'value':>24s}  unit")
    for p in plant.parameters():
        v = p.value
        text = f"{v[0]:g} .. {v[1]:g}" if isinstance(v, tuple) else str(v)
        print(f"{p.name:32s} {text:>24s}  {p.unit}")
    print()
    for pkg, ver in _versions():
        print(f"{pkg:10s} {ver}")
    return 0


def cmd_tap(args: argparse.Namespace) -> int:
    """Steady tapping over the sample at a fixed stage height: a quick look at the probe."""
    from tqdm import tqdm

    from afmsim.plant import Plant

    plant = Plant(args.model)
    m = plant.reset(args.z, args.x, 0.0)
    n = int(round(args.duration / plant.servo_period_s))
    if n < 1:
        raise SystemExit(f"--duration {args.duration!r} s is shorter than one servo period")
    rows = []
    series = {k: [] for k in ("time_s", "lockin_amplitude_m", "lockin_phase_rad",
                              "mean_force_n", "peak_force_n", "deflection_m")}
    for _ in tqdm(range(n), desc="tapping", unit="tick", disable=not sys.stderr.isatty()):
        m = plant.step(args.z, args.x, 0.0)
        rows.append((m.lockin_amplitude_m, m.mean_force_n, m.peak_force_n))
        for k, v in series.items():
            v.append(getattr(m, k))
    tail = np.array(rows[len(rows) // 2:])
    free = float(plant.config["free_amplitude"])
    print(f"stage z {args.z:g} m, x {args.x:g} m, {args.duration:g} s simulated")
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

        t = np.array(series.pop("time_s"))
        path = record_series(args.rrd, t, {k: np.array(v) for k, v in series.items()},
                             vars(args), burst=plant.deflection_burst(), spawn=args.spawn)
        print(f"recording: {path}")
    return 0


def _published(path: str | None):
    """num, den of a target G(z): from a JSON file (num, den, or a G_stage entry), or the
    paper's (afmsim/data/paper.json)."""
    import json
    from pathlib import Path

    if path is None:
        g = _paper_g()
        return g.num, g.den, "the paper's G(z) (Eq. 8)"
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"target model file not found: {path}")
    try:
        data = json.loads(p.read_text())
        g = data.get("G_stage", data)
        return np.array(g["num"], dtype=float), np.array(g["den"], dtype=float), str(p)
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path}: not a JSON file with num and den ({e})") from None


def _paper_g():
    from afmsim import control

    return control.paper_filters()["G_stage"]


def cmd_sysid(args: argparse.Namespace) -> int:
    """Identify the default stage as the paper did and compare with its G(z)."""
    from pathlib import Path

    from afmsim import sysid
    from afmsim.plant import Plant

    plant = Plant(args.model)
    T = plant.servo_period_s
    u = sysid.prbs(args.samples, args.amplitude, seed=args.seed, hold=4)
    y = sysid.run_stage(plant, u, args.z)
    m = sysid.arx(u, y, T, na=args.na, nb=args.nb)
    pub = _published(args.target)
    print(f"ARX {args.nb}/{args.na} of the simulated stage from a {args.samples}-sample PRBS "
          f"({args.amplitude:g} m about z = {args.z:g} m), T = {T:g} s")
    ref = sysid.IdentifiedModel(pub[0], pub[1], T)
    print(f"{'coefficient':12s} {'simulated':>12s} {'published':>12s}")
    for i, a in enumerate(m.den[1:]):
        name = f"a{args.na - 1 - i}"
        other = f"{ref.den[1 + i]:12.4f}" if ref is not None and ref.den.size == m.den.size \
            else f"{'':>12s}"
        print(f"{name:12s} {a:12.4f} {other}")
    for i, b in enumerate(m.num):
        name = f"b{args.nb - i}"
        other = f"{ref.num[i]:12.4f}" if ref is not None and ref.num.size == m.num.size \
            else f"{'':>12s}"
        print(f"{name:12s} {b:12.4f} {other}")
    print()
    s = m.summary()
    r = ref.summary()
    labels = [("dc_gain", "DC gain", ""), ("bandwidth_hz", "-3 dB bandwidth", "Hz"),
              ("resonance_hz", "resonance", "Hz"), ("gain_margin", "gain margin", ""),
              ("zeros_outside_unit_circle", "zeros outside |z| = 1", ""),
              ("fit_error", "fit error (relative RMS)", "")]
    print(f"{'figure':28s} {'simulated':>12s} {'published':>12s}")
    for key, label, unit in labels:
        pv = f"{r[key]:12.4g}" if key in r else f"{'':>12s}"
        print(f"{label + (' (' + unit + ')' if unit else ''):28s} {s[key]:12.4g} {pv}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = out / "sysid_bode.png"
    from afmsim import figures

    figures.bode(png, m, ref, sysid.empirical_frequency_response(u, y, T, 0.05))
    print(f"\nBode plot: {png}")
    if args.rrd != "none":
        from afmsim.recording import record_curves

        f = np.logspace(0, np.log10(0.5 / T * 0.999), 400)
        curves = {}
        for name, mod in (("identified", m), ("published", ref)):
            if mod is not None:
                h = mod.frequency_response(f)
                curves[f"{name}/magnitude_db"] = 20 * np.log10(np.abs(h))
                curves[f"{name}/phase_deg"] = np.degrees(np.unwrap(np.angle(h)))
        rrd = record_curves(args.rrd or out / "sysid.rrd", "bode", f, curves, {"bode": png},
                            {"sysid": vars(args) | {"summary": s}}, spawn=args.spawn)
        print(f"recording: {rrd}")
    return 0


def cmd_stagefit(args: argparse.Namespace) -> int:
    """Fit the physical stage to a target G(z) and print the MJCF values."""
    from afmsim import stagefit

    num, den, _ = _published(args.target)
    p, rep = stagefit.fit(num, den, servo_period_s=args.servo_period, timestep_s=args.timestep,
                          progress=lambda d, c: print(f"  latency {d * 1e6:7.1f} us: cost {c:.4g}",
                                                      file=sys.stderr))
    print("fitted z-stage (for models/afm.xml):")
    print(f'  <joint name="stage_z" ... stiffness="{p.stiffness_n_m:.8g}" '
          f'damping="{p.damping_n_s_m:.8g}"/>   (mass {p.mass_kg:g} kg, '
          f'{p.resonance_hz:.1f} Hz)')
    for key, v in (("kp", p.kp_n_m), ("ki", p.ki_n_m_s), ("tau", p.tau_s),
                   ("delay", p.delay_s)):
        print(f'  <config key="{key}" value="{v:.8g}"/>')
    print(f"max magnitude error {rep.max_magnitude_error_db:.3f} dB, max phase error "
          f"{rep.max_phase_error_deg:.2f} deg (1 Hz - 1 kHz), step RMS error "
          f"{100 * rep.step_rms_error:.2f} %: {'within' if rep.within() else 'NOT within'} "
          "1 dB / 10 deg / 3 %")
    if args.rrd:
        from afmsim.recording import record_curves
        from afmsim.sysid import IdentifiedModel

        T = args.servo_period
        g = stagefit.impulse_response(p, T, args.timestep, 400)
        f = np.logspace(0, np.log10(0.5 / T * 0.999), 300)
        z = np.exp(-2j * np.pi * np.outer(f * T, np.arange(g.size)))
        fitted = z @ g
        target = IdentifiedModel(num, den, T).frequency_response(f)
        curves = {"fitted/magnitude_db": 20 * np.log10(np.abs(fitted)),
                  "fitted/phase_deg": np.degrees(np.unwrap(np.angle(fitted))),
                  "target/magnitude_db": 20 * np.log10(np.abs(target)),
                  "target/phase_deg": np.degrees(np.unwrap(np.angle(target)))}
        path = record_curves(args.rrd, "bode", f, curves, None,
                             {"stagefit": stagefit.as_dict(p)}, spawn=args.spawn)
        print(f"recording: {path}")
    return 0


def cmd_track(args: argparse.Namespace) -> int:
    """The paper's stage tracking experiments, PI against PI + RC."""
    from tqdm import tqdm

    from afmsim import control
    from afmsim import experiments as ex
    from afmsim.plant import Plant

    plant = Plant(args.model)
    if args.periods < 1:
        raise ValueError(f"--periods {args.periods} must be >= 1")
    d = ex.design_for_stage(plant, **_design_kwargs(args))
    if args.filters != "designed":
        d = _paper_design(d, args)
    _print_design(d)
    a = control.analyze(d.g, control.pi_filter(d.kp, d.ki, d.g.dt), d.q, d.b,
                        int(round(1 / plant.servo_period_s)), d.nq, d.nb)
    print(f"PI loop: gain margin {a.gain_margin_pi:.3g}, phase margin "
          f"{a.phase_margin_pi_deg:.1f} deg; max R(w) = {a.max_regeneration:.3g} "
          f"({'stable' if a.rc_stable else 'NOT guaranteed stable'})")
    with tqdm(total=ex.total_ticks(plant, args.periods), unit="tick", desc="tracking",
              disable=not sys.stderr.isatty()) as bar:
        res = ex.tracking_experiments(plant, d, periods=args.periods, progress=bar.update)
    from pathlib import Path

    from afmsim import figures

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png_loop = figures.loop_analysis(out / "loop_analysis.png", a)
    png_track = figures.tracking(out / "tracking.png", res)
    if d.nb_reading is not None:
        print(f"nb phase plot: {figures.nb_phase(out / 'nb_phase.png', d.nb_reading, d.g.dt)}")
    if args.rrd != "none":
        from afmsim.recording import TrackRecorder

        with TrackRecorder(args.rrd or out / "track.rrd", vars(args) | {"kp": d.kp, "ki": d.ki},
                           spawn=args.spawn) as rec:
            for r in res.values():
                rec.run(r)
            rec.figures({"loop_analysis": png_loop, "tracking": png_track})
        print(f"recording: {rec.path}")
    print(f"figures: {png_loop}, {png_track}")
    names = list(res)
    for label, attr in (("RMS", "rms_per_period_m"), ("mean |e|", "mean_abs_per_period_m")):
        print(f"\n{'experiment':24s} {label + ' error per period (nm)':>44s}  "
              "last period: RC vs PI")
        for i in range(0, len(names), 2):
            pi, rc = res[names[i]], res[names[i + 1]]
            for r in (pi, rc):
                per = " ".join(f"{v * 1e9:6.2f}" for v in getattr(r, attr))
                extra = ""
                if r is rc:
                    gain = 1 - getattr(rc, attr)[-1] / getattr(pi, attr)[-1]
                    extra = f"  {100 * gain:+.1f} %"
                print(f"{r.name:24s} {per:>44s}{extra}")
    return 0


def _paper_design(d, args: argparse.Namespace):
    """The design d with the paper's printed q and b (--filters paper), or with the
    smallest change that makes them runnable (--filters paper-stabilised); the advances
    are the paper's initial ones unless given. The printed b inverts the paper's own PI
    closed loop, not this plant's."""
    from dataclasses import replace

    from afmsim import control

    pf = control.paper_filters()
    q, b = pf["q_filter"], pf["b_filter"]
    adv = control.paper_data()["initial_advances"]
    nq = args.nq if args.nq is not None else adv["nq"]
    nb = args.nb if args.nb is not None else adv["nb"]
    notes = [f"filters: the paper's printed q (Eq. 10) and b (Eq. 9), nq = {nq}, nb = {nb}; "
             "the printed b inverts the paper's PI loop, not this one"]
    if args.filters == "paper":
        control.check_rc_filters(q, b)  # refuses the printed q: its pole at 1.022
    else:
        q, q_change = control.stabilise(q)
        b, b_change = control.stabilise(b)
        notes += [f"stabilised q: {q_change}", f"stabilised b: {b_change}" if b_change
                  else "b: unchanged", f"stabilised q: group delay "
                  f"{control.group_delay_samples(q, 1.0):.1f} samples at 1 Hz against nq = {nq}"]
    return replace(d, q=q, b=b, nq=nq, nb=nb, q_design=None, nb_reading=None,
                   notes=d.notes + notes)


def _sample(args: argparse.Namespace):
    """The sample chosen on the command line (None: the model's own)."""
    import math

    from afmsim import samples

    if args.sample == "grating" and args.angle == 0.0 and args.pitch is None:
        return None
    if args.sample == "grating":
        pitch = args.pitch or 3e-6
        if args.angle == 0.0:
            return samples.grating(pitch_m=pitch)
        return samples.grating(pitch_m=pitch, angle_rad=math.radians(args.angle),
                               half_x_m=4e-6, half_y_m=4e-6, pixel_m=10e-9)
    if args.sample == "flat":
        return samples.flat()
    return samples.load_height_map(args.sample, args.pixel_size, args.height_scale)


def _scan_compare(args: argparse.Namespace) -> int:
    """PI against PI + RC on the same scan, with the RC's improvement."""
    from dataclasses import replace

    from tqdm import tqdm

    from afmsim.plant import Plant
    from afmsim.scan import ScanConfig, design_for_scan, scan

    plant = Plant(args.model, sample=_sample(args))
    cfg0 = ScanConfig(size_m=args.size, lines=args.lines, pixels=args.pixels,
                      speed_m_s=args.speed, height_m=args.height, setpoint=args.setpoint)
    cfg0.validate(plant)
    design = design_for_scan(plant, cfg0, **_design_kwargs(args))
    _print_design(design)
    results = {}
    for rc in (False, True):
        cfg = replace(cfg0, rc=rc)
        n = int(round(2 * cfg.size_m / cfg.speed_m_s / plant.servo_period_s))
        with tqdm(total=cfg.lines * n, unit="tick", desc="PI+RC" if rc else "PI",
                  disable=not sys.stderr.isatty()) as bar:
            results[rc] = scan(plant, cfg, design=design,
                               out=f"{args.out}/{'pirc' if rc else 'pi'}", progress=bar.update)
    print(f"grating scan, {args.lines} lines of {args.size * 1e6:g} um at "
          f"{args.speed * 1e6:g} um/s: PI against PI + RC (nq = {design.nq}, "
          f"nb = {design.nb})")
    print(f"  {'metric':28s} {'PI':>12s} {'PI+RC':>12s} {'RC gain':>9s}")
    for key, label, scale in (("cse", "CSE", 1), ("error_rms_m", "error RMS (nm)", 1e9),
                              ("profile_error_m", "profile error (nm)", 1e9),
                              ("mean_force_n", "true mean force (nN)", 1e9),
                              ("force_deviation_rms_n", "force deviation RMS (nN)", 1e9),
                              ("force_above_nominal_n", "force above nominal (nN)", 1e9),
                              ("peak_force_n", "peak force (nN)", 1e9)):
        a, b = results[False].summary[key], results[True].summary[key]
        print(f"  {label:28s} {a * scale:12.4g} {b * scale:12.4g} {100 * (1 - b / a):+8.1f} %")
    return 0


def cmd_scan(args: argparse.Namespace) -> int:
    """The main job: a tapping-mode scan of the grating in closed loop."""
    import json
    from pathlib import Path

    from tqdm import tqdm

    from afmsim.plant import Plant
    from afmsim.scan import ScanConfig, design_for_scan, scan

    if args.compare:
        return _scan_compare(args)
    plant = Plant(args.model, sample=_sample(args))
    cfg = ScanConfig(size_m=args.size, lines=args.lines, pixels=args.pixels,
                     speed_m_s=args.speed, height_m=args.height, setpoint=args.setpoint,
                     rc=args.controller == "pirc")
    cfg.validate(plant)
    design = design_for_scan(plant, cfg, **_design_kwargs(args))
    _print_design(design)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if design.nb_reading is not None:
        from afmsim import figures

        png = figures.nb_phase(out / "nb_phase.png", design.nb_reading, design.g.dt)
        print(f"  nb phase plot: {png}")
    n = int(round(2 * cfg.size_m / cfg.speed_m_s / plant.servo_period_s))
    recorder = None
    if args.rrd != "none":
        from afmsim.recording import ScanRecorder

        a_free = float(plant.config["free_amplitude"])
        recorder = ScanRecorder(args.rrd or out / "scan.rrd",
                                {"scan": vars(args) | {"command": "scan"}},
                                height_range_m=2.5 * cfg.step_height_m,
                                force_range_n=(0.0, 50e-9),
                                error_range_m=(-0.3 * a_free, 0.3 * a_free),
                                spawn=args.spawn)
        recorder.model3d(plant.model)
    T = plant.servo_period_s
    with tqdm(total=cfg.lines * n, unit="tick", desc="scanning",
              disable=not sys.stderr.isatty()) as bar:
        def on_line(line, sig, images):
            if recorder is not None:
                recorder.line(line, line * n * T, T,
                              {k: sig[k] for k in ("amplitude_m", "error_m", "z_command_m",
                                                   "stage_z_m", "mean_force_n",
                                                   "peak_force_n")},
                              {"height_m": images["height_sensor_m"],
                               "mean_force_n": images["mean_force_n"],
                               "error_m": images["error_m"]},
                              burst=plant.deflection_burst())
                recorder.poses(plant.model, plant.data)

        r = scan(plant, cfg, design=design, out=out, progress=bar.update, on_line=on_line)
    if recorder is not None:
        recorder.metrics(r.summary)
        recorder.close()
    s = r.summary
    name = "PI+RC" if cfg.rc else "PI"
    what = plant.sample.name if plant.sample is not None else "the default grating"
    print(f"{name} scan of {what}: {cfg.lines} lines x {cfg.pixels} px, "
          f"{cfg.size_m * 1e6:g} um at {cfg.speed_m_s * 1e6:g} um/s, setpoint "
          f"{cfg.setpoint:g} of the free amplitude")
    print(f"engage: {r.engage['time_s'] * 1e3:.1f} ms, peak force "
          f"{r.engage['peak_force_n'] * 1e9:.1f} nN")
    rows = [("CSE (Eq. 11)", s["cse"], ""), ("error RMS", s["error_rms_m"] * 1e9, "nm"),
            ("error mean |e|", s["error_mean_abs_m"] * 1e9, "nm"),
            ("profile error (last trace)", s["profile_error_m"] * 1e9, "nm"),
            ("true mean force", s["mean_force_n"] * 1e9, "nN"),
            ("estimated force (amplitude)", s["estimated_force_n"] * 1e9, "nN"),
            ("nominal force", s["nominal_force_n"] * 1e9, "nN"),
            ("force deviation RMS", s["force_deviation_rms_n"] * 1e9, "nN"),
            ("force above nominal", s["force_above_nominal_n"] * 1e9, "nN"),
            ("peak force", s["peak_force_n"] * 1e9, "nN")]
    for label, v, unit in rows:
        print(f"  {label:30s} {v:12.4g} {unit}")
    print(f"results: {out}/" + (f", recording: {recorder.path}" if recorder else ""))
    (out / "summary.json").write_text(json.dumps({"summary": s, "engage": r.engage},
                                                 indent=2, default=float))
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    """The paper's search of nb and nq minimising the CSE, scans in parallel."""
    from pathlib import Path

    from tqdm import tqdm

    from afmsim import figures
    from afmsim import tune as tn
    from afmsim.plant import Plant
    from afmsim.scan import ScanConfig, design_for_scan

    plant = Plant(args.model)
    cfg = ScanConfig(size_m=args.size, lines=args.lines, pixels=args.pixels,
                     speed_m_s=args.speed, setpoint=args.setpoint)
    cfg.validate(plant)
    design = design_for_scan(plant, cfg, **_design_kwargs(args))
    _print_design(design)
    nq_range = tuple(args.nq_range) if args.nq_range else None
    nb_range = tuple(args.nb_range) if args.nb_range else None
    start = (args.nq if args.nq is not None else design.nq,
             args.nb if args.nb is not None else design.nb)
    with tqdm(total=0, unit="scan", desc="tuning", disable=not sys.stderr.isatty()) as bar:
        def progress(r, done, planned):
            bar.total = planned
            bar.update(done - bar.n)
            bar.set_postfix(nq=r.nq, nb=r.nb, cse=f"{r.cse:.4g}")

        o = tn.tune(design, cfg, nq_range=nq_range, nb_range=nb_range, start=start,
                    grid=args.grid, results=args.results, workers=args.workers,
                    scheduler=args.scheduler, model=args.model, progress=progress)
    best, res = o.best, o.results
    print(f"{'nq':>4s} {'nb':>4s} {'CSE':>10s} {'force dev. RMS (nN)':>20s}")
    for (nq, nb), r in sorted(res.items()):
        mark = "  <- best" if (nq, nb) == best else ""
        print(f"{nq:4d} {nb:4d} {r.cse:10.4g} {r.force_deviation_rms_n * 1e9:20.4g}{mark}")
    print(f"searched nq {o.nq_range[0]} .. {o.nq_range[1]}, nb {o.nb_range[0]} .. "
          f"{o.nb_range[1]} ({len(res)} scans)")
    for note in o.edge_notes:
        print(note)
    png = figures.tune_map(Path(args.results).with_suffix(".png"), res, best, o.path)
    print(f"best: nq = {best[0]}, nb = {best[1]} (results in {args.results}; map {png})")
    if args.rrd != "none":
        from afmsim.recording import record_series

        order = sorted(res)
        path = record_series(args.rrd or Path(args.results).with_suffix(".rrd"),
                             np.arange(len(order)),
                             {"nq": [p[0] for p in order], "nb": [p[1] for p in order],
                              "cse": [res[p].cse for p in order],
                              "force_deviation_rms_n": [res[p].force_deviation_rms_n
                                                        for p in order]},
                             vars(args) | {"best": best}, sequence="evaluation",
                             spawn=args.spawn)
        print(f"recording: {path}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Every experiment of the reference paper, and a report folder."""
    from afmsim import reproduce

    mode = reproduce.FULL if args.full else reproduce.QUICK
    path = reproduce.run(args.out, mode, progress=lambda s: print(f"  {s}", file=sys.stderr))
    print(f"report: {path}")
    return 0


def cmd_fmu(args: argparse.Namespace) -> int:
    """Pack the plant and controller FMUs (FMI 3.0 and 2.0 co-simulation)."""
    from afmsim import fmu

    if args.model is not None:
        raise ValueError("afmsim fmu build packs the built-in model; --model is not supported")
    versions = [v if "." in v else f"{v}.0" for v in args.fmi]
    paths = fmu.build_all(args.out, models=args.which, fmi_versions=versions,
                          progress=lambda p: print(f"  {p}", file=sys.stderr))
    print(f"{len(paths)} FMUs in {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afmsim",
        description="Physics-based tapping-mode AFM simulator for z-axis controller design.",
    )
    p.add_argument("--model", default=None, help="MJCF of the plant (default: the built-in one)")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="print the default plant's parameters and installed versions")
    t = sub.add_parser("tap", help="steady tapping at a fixed stage height; prints a summary")
    t.add_argument("--z", type=float, default=9.8815e-6,
                   help="stage z command, m (default 9.8815e-6: about 0.7 of the free "
                        "amplitude on a grating line)")
    t.add_argument("--x", type=float, default=0.0, help="scanner x command, m (default 0)")
    t.add_argument("--duration", type=float, default=0.02,
                   help="simulated time, s (default 0.02)")
    t.add_argument("--rrd", default=None, help="write a rerun recording to this path")
    si = sub.add_parser("sysid", help="identify the default z-stage (ARX, as the paper) and "
                                      "compare with the published G(z); Bode plot to PNG")
    si.add_argument("--samples", type=int, default=4000, help="PRBS length (default 4000)")
    si.add_argument("--amplitude", type=float, default=50e-9, help="PRBS amplitude, m")
    si.add_argument("--z", type=float, default=5e-6, help="operating point, m (default 5e-6)")
    si.add_argument("--seed", type=int, default=0, help="PRBS seed")
    si.add_argument("--na", type=int, default=7, help="denominator degree (default 7)")
    si.add_argument("--nb", type=int, default=3, help="numerator degree (default 3)")
    si.add_argument("--target", default=None, help="paper_filters.json with the published G")
    si.add_argument("--out", default="afmsim-out/sysid", help="output folder")
    si.add_argument("--rrd", default="", help="recording path (default OUT/sysid.rrd; 'none': off)")
    sf = sub.add_parser("stagefit", help="fit the physical z-stage to a target G(z)")
    sf.add_argument("--target", default=None,
                    help="JSON with num and den (or paper_filters.json); default: the paper's")
    sf.add_argument("--servo-period", type=float, default=2e-4, help="T, s (default 2e-4)")
    sf.add_argument("--timestep", type=float, default=2e-5, help="MuJoCo timestep, s")
    sf.add_argument("--rrd", default=None, help="write the fitted and target Bode curves "
                                                "to this rerun recording")
    sc = sub.add_parser("scan", help="the main job: closed-loop tapping-mode scan of the "
                                     "default grating; writes images, a recording and prints "
                                     "a summary")
    sc.add_argument("--speed", type=float, default=21e-6, help="scan speed, m/s (default 21e-6)")
    sc.add_argument("--size", type=float, default=3e-6, help="trace length, m (default 3e-6)")
    sc.add_argument("--height", type=float, default=0.0,
                    help="extent along y, m (default 0: the same line)")
    sc.add_argument("--lines", type=int, default=4, help="number of lines (default 4)")
    sc.add_argument("--pixels", type=int, default=128, help="pixels per trace (default 128)")
    sc.add_argument("--setpoint", type=float, default=0.7,
                    help="amplitude setpoint, fraction of the free amplitude (default 0.7)")
    sc.add_argument("--controller", choices=("pi", "pirc"), default="pirc",
                    help="z controller (default pirc: PI + repetitive)")
    _add_design_args(sc)
    sc.add_argument("--sample", default="grating",
                    help="grating (default), flat, or a height map: .npy (m) or 16-bit PNG/TIFF")
    sc.add_argument("--angle", type=float, default=0.0, help="grating rotation, degrees")
    sc.add_argument("--pitch", type=float, default=None, help="grating pitch, m (default 3e-6)")
    sc.add_argument("--pixel-size", type=float, default=10e-9,
                    help="height map pixel size, m (default 1e-8)")
    sc.add_argument("--height-scale", type=float, default=None,
                    help="PNG/TIFF height map: metres per count")
    sc.add_argument("--compare", action="store_true",
                    help="scan with PI and with PI + RC and print the RC's improvement")
    sc.add_argument("--out", default="afmsim-out/scan", help="output folder")
    sc.add_argument("--rrd", default="", help="recording path (default OUT/scan.rrd; 'none': off)")
    sc.add_argument("--spawn", action="store_true", help="also open a live rerun viewer")
    tu = sub.add_parser("tune", help="search the RC advances nb, nq minimising the CSE "
                                     "(iterative as the paper, or --grid), scans in parallel")
    tu.add_argument("--grid", action="store_true", help="scan the full grid")
    tu.add_argument("--nq-range", type=int, nargs=2, default=None, metavar=("LO", "HI"),
                    help="nq range (default: the designed nq +-10; widened when the best "
                         "lies on an edge)")
    tu.add_argument("--nb-range", type=int, nargs=2, default=None, metavar=("LO", "HI"),
                    help="nb range (default 1 .. max(10, 2 nb); widened likewise)")
    _add_design_args(tu)
    tu.add_argument("--speed", type=float, default=21e-6, help="scan speed, m/s")
    tu.add_argument("--size", type=float, default=3e-6, help="trace length, m")
    tu.add_argument("--lines", type=int, default=3, help="lines per scan (default 3)")
    tu.add_argument("--pixels", type=int, default=64, help="pixels per trace")
    tu.add_argument("--setpoint", type=float, default=0.7, help="fraction of free amplitude")
    tu.add_argument("--results", default="afmsim-out/tune.jsonl",
                    help="results file, appended as scans finish; a rerun resumes from it")
    tu.add_argument("--workers", type=int, default=None, help="local processes (default: cores)")
    tu.add_argument("--rrd", default="",
                    help="recording path (default: the results file with .rrd; 'none': off)")
    tu.add_argument("--scheduler", default=None,
                    help="Dask distributed scheduler address (e.g. tcp://host:8786) instead "
                         "of local processes")
    tr = sub.add_parser("track", help="stage tracking: 100 nm square waves at 1 and 7 Hz and "
                                      "amplitude jumps, PI against PI + RC")
    tr.add_argument("--periods", type=int, default=6, help="periods per run (default 6)")
    tr.add_argument("--filters", choices=("designed", "paper", "paper-stabilised"),
                    default="designed",
                    help="q and b: designed for this stage (default), the paper's printed "
                         "ones (refused: the printed q is unstable), or those with the "
                         "smallest change that makes them runnable")
    _add_design_args(tr)
    tr.add_argument("--out", default="afmsim-out/track", help="output folder for figures")
    tr.add_argument("--rrd", default="", help="recording path (default OUT/track.rrd; 'none': off)")
    rp = sub.add_parser("reproduce", help="the whole reference paper in simulation, with a "
                                          "report (quick mode by default; resumable)")
    rp.add_argument("--full", action="store_true", help="the full mode (long)")
    rp.add_argument("--out", default="afmsim-out/report", help="report folder")
    fm = sub.add_parser("fmu", help="co-simulation FMUs of the plant and the controller")
    fsub = fm.add_subparsers(dest="fmu_command", required=True)
    fb = fsub.add_parser("build", help="build self-contained FMI 3.0 and 2.0 co-simulation "
                                       "FMUs (libmujoco bundled)")
    fb.add_argument("--out", default="afmsim-out/fmu", help="output folder")
    fb.add_argument("--fmi", nargs="+", choices=("3", "2", "3.0", "2.0"), default=["3", "2"],
                    help="FMI versions (default: 3 2)")
    fb.add_argument("--which", nargs="+", choices=("plant", "controller"),
                    default=["plant", "controller"], help="FMUs to build (default: both)")
    for cmd in (t, si, sf, tu, tr):
        cmd.add_argument("--spawn", action="store_true",
                         help="also show the recording in a live rerun viewer (needs a display)")
    return p


COMMANDS = {"info": cmd_info, "tap": cmd_tap, "sysid": cmd_sysid, "stagefit": cmd_stagefit,
            "track": cmd_track, "scan": cmd_scan, "tune": cmd_tune,
            "reproduce": cmd_reproduce, "fmu": cmd_fmu}


def main(argv: list[str] | None = None) -> int:
    from afmsim.fmu import FMUBuildError

    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (ValueError, FileNotFoundError, FMUBuildError) as e:
        print(f"afmsim: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
