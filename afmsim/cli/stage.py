"""The stage's commands: sysid, stagefit and track."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from afmsim.cli import common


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

    from afmsim import sysid
    from afmsim.plant import Plant

    na, nb = args.den_degree, args.num_degree
    if not (na >= 1 and 0 <= nb <= na):
        raise ValueError(f"--den-degree {na} and --num-degree {nb}: need --den-degree >= 1 and "
                         "0 <= --num-degree <= --den-degree (a causal model)")
    if args.samples < 2 * na + nb + 1:
        raise ValueError(f"--samples {args.samples} are too few for ARX {nb}/{na}: at least "
                         f"{2 * na + nb + 1}")
    out = common.output_folder(args.out)
    rrd = None if args.rrd == "none" else common.output_file(args.rrd or out / "sysid.rrd")
    plant = Plant(args.model, **common.plant_kwargs(args))
    T = plant.servo_period_s
    u = sysid.prbs(args.samples, args.amplitude, seed=args.seed, hold=4)
    y = sysid.run_stage(plant, u, args.z)
    m = sysid.arx(u, y, T, na=na, nb=nb)
    pub = _published(args.target)
    print(f"ARX {nb}/{na} of the simulated stage from a {args.samples}-sample PRBS "
          f"({args.amplitude:g} m about z = {args.z:g} m), T = {T:g} s")
    ref = sysid.IdentifiedModel(pub[0], pub[1], T)
    print(f"{'coefficient':12s} {'simulated':>12s} {'published':>12s}")
    for i, a in enumerate(m.den[1:]):
        name = f"a{na - 1 - i}"
        other = f"{ref.den[1 + i]:12.4f}" if ref is not None and ref.den.size == m.den.size \
            else f"{'':>12s}"
        print(f"{name:12s} {a:12.4f} {other}")
    for i, b in enumerate(m.num):
        name = f"b{nb - i}"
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
    png = out / "sysid_bode.png"
    from afmsim import figures

    figures.bode(png, m, ref, sysid.empirical_frequency_response(u, y, T, 0.05))
    print(f"\nBode plot: {png}")
    if rrd is not None:
        from afmsim.recording import record_curves

        f = np.logspace(0, np.log10(0.5 / T * 0.999), 400)
        curves = {}
        for name, mod in (("identified", m), ("published", ref)):
            if mod is not None:
                h = mod.frequency_response(f)
                curves[f"{name}/magnitude_db"] = 20 * np.log10(np.abs(h))
                curves[f"{name}/phase_deg"] = np.degrees(np.unwrap(np.angle(h)))
        rrd = record_curves(rrd, "bode", f, curves, {"bode": png},
                            {"sysid": vars(args) | {"summary": s}}, spawn=args.spawn)
        print(f"recording: {rrd}")
    return 0


def cmd_stagefit(args: argparse.Namespace) -> int:
    """Fit the physical stage to a target G(z) and print the MJCF values."""
    from afmsim import stagefit

    rrd = common.output_file(args.rrd) if args.rrd else None
    num, den, _ = _published(args.target)
    if args.servo_period is None or args.timestep is None:
        from afmsim.plant import Plant

        plant = Plant()  # the built-in model's servo period and MuJoCo timestep
        if args.servo_period is None:
            args.servo_period = plant.servo_period_s
        if args.timestep is None:
            args.timestep = plant.timestep_s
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
        f = np.logspace(0, np.log10(0.5 / T * 0.999), 300)
        fitted = stagefit.frequency_response(p, T, args.timestep, f)
        target = IdentifiedModel(num, den, T).frequency_response(f)
        curves = {"fitted/magnitude_db": 20 * np.log10(np.abs(fitted)),
                  "fitted/phase_deg": np.degrees(np.unwrap(np.angle(fitted))),
                  "target/magnitude_db": 20 * np.log10(np.abs(target)),
                  "target/phase_deg": np.degrees(np.unwrap(np.angle(target)))}
        path = record_curves(rrd, "bode", f, curves, None,
                             {"stagefit": stagefit.as_dict(p)}, spawn=args.spawn)
        print(f"recording: {path}")
    return 0


def cmd_track(args: argparse.Namespace) -> int:
    """The paper's stage tracking experiments, PI against PI + RC."""
    from afmsim import control
    from afmsim import experiments as ex
    from afmsim.design import design_for_stage
    from afmsim.plant import Plant

    if args.periods < 1:
        raise ValueError(f"--periods {args.periods} must be >= 1")
    out = common.output_folder(args.out)
    rrd = None if args.rrd == "none" else common.output_file(args.rrd or out / "track.rrd")
    plant = Plant(args.model, **common.plant_kwargs(args))
    d = design_for_stage(plant, **common.design_kwargs(args))
    if args.filters != "designed":
        d = _paper_design(d, args)
    common.print_design(d)
    a = control.analyze(d.g, control.pi_filter(d.kp, d.ki, d.g.dt), d.q, d.b,
                        int(round(1 / plant.servo_period_s)), d.nq, d.nb)
    print(f"PI loop: gain margin {a.gain_margin_pi:.3g}, phase margin "
          f"{a.phase_margin_pi_deg:.1f} deg; max R(w) = {a.max_regeneration:.3g} "
          f"({'stable' if a.rc_stable else 'NOT guaranteed stable'})")
    with common.Progress(ex.total_ticks(plant, args.periods), "tracking", "tick") as bar:
        res = ex.tracking_experiments(plant, d, periods=args.periods, progress=bar.update)

    from afmsim import figures

    png_loop = figures.loop_analysis(out / "loop_analysis.png", a)
    png_track = figures.tracking(out / "tracking.png", res)
    if d.nb_reading is not None:
        print(f"nb phase plot: {figures.nb_phase(out / 'nb_phase.png', d.nb_reading, d.g.dt)}")
    if rrd is not None:
        from afmsim.recording import TrackRecorder

        with TrackRecorder(rrd, vars(args) | {"kp": d.kp, "ki": d.ki}, spawn=args.spawn,
                           runs=list(res.values()), figures=("loop_analysis", "tracking")) as rec:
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


def add_parsers(sub) -> None:
    si = sub.add_parser("sysid", help="identify the default z-stage (ARX, as the paper) and "
                                      "compare with the published G(z); Bode plot to PNG")
    si.add_argument("--samples", type=int, default=4000, help="PRBS length (default 4000)")
    si.add_argument("--amplitude", type=float, default=50e-9, help="PRBS amplitude, m")
    si.add_argument("--z", type=float, default=5e-6, help="operating point, m (default 5e-6)")
    si.add_argument("--seed", type=int, default=0, help="PRBS seed")
    # not --na/--nb: scan's and track's --nb is the RC's advance
    si.add_argument("--den-degree", type=int, default=7,
                    help="the ARX model's denominator degree, na (default 7)")
    si.add_argument("--num-degree", type=int, default=3,
                    help="the ARX model's numerator degree, nb (default 3)")
    si.add_argument("--target", default=None, help="paper_filters.json with the published G")
    si.add_argument("--out", default="afmsim-out/sysid", help="output folder")
    si.add_argument("--rrd", default="", help="recording path (default OUT/sysid.rrd; 'none': off)")
    sf = sub.add_parser("stagefit", help="fit the physical z-stage to a target G(z)")
    sf.add_argument("--target", default=None,
                    help="JSON with num and den (or paper_filters.json); default: the paper's")
    sf.add_argument("--servo-period", type=float, default=None,
                    help="T of the target G(z), s (default: the built-in model's)")
    sf.add_argument("--timestep", type=float, default=None,
                    help="MuJoCo timestep the fitted stage runs at, s (default: the built-in "
                         "model's)")
    sf.add_argument("--rrd", default=None, help="write the fitted and target Bode curves "
                                                "to this rerun recording")
    tr = sub.add_parser("track", help="stage tracking: 100 nm square waves at 1 and 7 Hz and "
                                      "amplitude jumps, PI against PI + RC")
    tr.add_argument("--periods", type=int, default=6, help="periods per run (default 6)")
    tr.add_argument("--filters", choices=("designed", "paper", "paper-stabilised"),
                    default="designed",
                    help="q and b: designed for this stage (default), the paper's printed "
                         "ones (refused: the printed q is unstable), or those with the "
                         "smallest change that makes them runnable")
    common.add_design_args(tr)
    tr.add_argument("--out", default="afmsim-out/track", help="output folder for figures")
    tr.add_argument("--rrd", default="", help="recording path (default OUT/track.rrd; 'none': off)")
    for cmd in (si, tr):
        common.add_tip_args(cmd)
    for cmd in (si, sf, tr):
        cmd.add_argument("--spawn", action="store_true",
                         help="also show the recording in a live rerun viewer (needs a display)")
