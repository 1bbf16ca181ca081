"""Reproduce the reference paper in simulation and write a report folder.

Each experiment saves its data under DATA/ (arrays in .npz, figures as .json) before
the report is written, and is skipped when its data exist, so an interrupted run
resumes where it stopped. The report (report.md) shows the figures (PNG), a table of
the metrics for PI and PI + RC with the RC's improvement, the parameters used, the
time of each experiment, and links to the recordings. Every number in the report is
computed from the saved data by `report_numbers`, which a test reruns.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from afmsim import control, experiments, figures, metrics, sysid
from afmsim.plant import Plant
from afmsim.scan import ScanConfig, scan


@dataclass(frozen=True)
class Mode:
    name: str
    periods: int               # tracking periods per run
    scan_lines: int            # grating profile scans
    image_lines: int           # rotated grating images
    image_speeds: tuple[float, ...]
    tune_nq: tuple[int, int]
    tune_nb: tuple[int, int]
    tune_lines: int


QUICK = Mode("quick", periods=3, scan_lines=2, image_lines=4, image_speeds=(21e-6,),
             tune_nq=(6, 8), tune_nb=(3, 5), tune_lines=1)
FULL = Mode("full", periods=8, scan_lines=8, image_lines=64, image_speeds=(3e-6, 21e-6),
            tune_nq=(1, 20), tune_nb=(1, 10), tune_lines=3)


def _save(data_dir: Path, name: str, arrays: dict, info: dict) -> None:
    np.savez(data_dir / f"{name}.npz", **arrays)
    (data_dir / f"{name}.json").write_text(json.dumps(info, indent=2, default=float))


def _done(data_dir: Path, name: str) -> bool:
    return (data_dir / f"{name}.json").is_file()


def run(out: str | Path, mode: Mode = QUICK,
        progress: Callable[[str], None] | None = None) -> Path:
    """Run every experiment (skipping those already saved) and write out/report.md."""
    out = Path(out)
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    timing_path = data / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {}

    def step(name: str, fn: Callable[[], float]) -> None:
        if _done(data, name):
            say(f"{name}: saved, skipped")
            return
        say(f"{name}: running")
        t0 = time.perf_counter()
        sim_s = fn()
        timing[name] = {"wall_s": time.perf_counter() - t0, "sim_s": sim_s}
        timing_path.write_text(json.dumps(timing, indent=2))

    plant = Plant()
    T = plant.servo_period_s
    state: dict = {}

    def design() -> experiments.StageDesign:
        if "design" not in state:
            state["design"] = experiments.design_for_stage(plant)
        return state["design"]

    def do_sysid() -> float:
        u = sysid.prbs(3000, 50e-9, seed=0, hold=4)
        y = sysid.run_stage(plant, u, experiments.Z0_M)
        m = sysid.arx(u, y, T)
        figures.bode(out / "fig_bode.png", m, _published(),
                     sysid.empirical_frequency_response(u, y, T, 0.05))
        _save(data, "sysid", {"u": u, "y": y}, {"num": m.num.tolist(), "den": m.den.tolist()})
        return u.size * T

    def do_design() -> float:
        d = design()
        a = control.analyze(d.g, control.pi_filter(d.kp, d.ki, T), d.q, d.b,
                            int(round(1 / T)), d.nq, d.nb)
        figures.loop_analysis(out / "fig_loop.png", a)
        _save(data, "design", {"f_hz": a.f_hz, "regeneration": a.regeneration},
              {"kp": d.kp, "ki": d.ki, "q_num": d.q.num.tolist(), "q_den": d.q.den.tolist(),
               "b_num": d.b.num.tolist(), "b_den": d.b.den.tolist(), "nq": d.nq, "nb": d.nb,
               "gain_margin_pi": a.gain_margin_pi, "phase_margin_pi_deg": a.phase_margin_pi_deg})
        return 0.0

    def do_tracking() -> float:
        from afmsim.recording import TrackRecorder

        res = experiments.tracking_experiments(plant, design(), periods=mode.periods)
        figures.tracking(out / "fig_tracking.png", res)
        with TrackRecorder(out / "recordings" / "tracking.rrd", {"mode": asdict(mode)}) as rec:
            for r in res.values():
                rec.run(r)
        arrays, info = {}, {}
        for i, (name, r) in enumerate(res.items()):
            arrays[f"r{i}_ref"] = r.reference_m
            arrays[f"r{i}_pos"] = r.position_m
            info[f"r{i}"] = {"name": name, "period": r.period}
        _save(data, "tracking", arrays, info)
        return sum(r.time_s.size for r in res.values()) * T

    def do_scans() -> float:
        sim = 0.0
        arrays, info = {}, {}
        for speed in (3e-6, 21e-6):
            for rc in (False, True):
                cfg = ScanConfig(size_m=3e-6, lines=mode.scan_lines, pixels=128,
                                 speed_m_s=speed, rc=rc)
                key = f"{'pirc' if rc else 'pi'}_{speed * 1e6:g}"
                r = _recorded_scan(plant, cfg, design(), out / "recordings" / f"scan_{key}.rrd")
                arrays[f"{key}_error"] = r.profile["error_m"]
                arrays[f"{key}_force"] = r.profile["mean_force_n"]
                arrays[f"{key}_height"] = -r.profile["stage_z_m"]
                arrays[f"{key}_true"] = r.profile["true_height_m"]
                arrays[f"{key}_x"] = r.profile["x_m"]
                info[key] = {"summary": r.summary, "config": asdict(cfg)}
                sim += cfg.lines * r.meta["ticks_per_line"] * T
        figures.scan_profiles(out / "fig_scans.png", {
            k: {f: arrays[f"{k}_{f}"] for f in ("height", "error", "force", "true")}
            | {"x_m": arrays[f"{k}_x"]} for k in info})
        _save(data, "scans", arrays, info)
        return sim

    def do_images() -> float:
        from afmsim import grating

        rot = Plant(sample=grating(angle_rad=np.pi / 4, half_x_m=4e-6, half_y_m=4e-6,
                                   pixel_m=10e-9))
        sim = 0.0
        arrays, info = {}, {}
        for speed in mode.image_speeds:
            for rc in (False, True):
                cfg = ScanConfig(size_m=6e-6, height_m=6e-6, lines=mode.image_lines,
                                 pixels=128, speed_m_s=speed, rc=rc)
                key = f"{'pirc' if rc else 'pi'}_{speed * 1e6:g}"
                r = _recorded_scan(rot, cfg, design(), out / "recordings" / f"image_{key}.rrd")
                arrays[f"{key}_height"] = r.trace["height_sensor_m"]
                info[key] = {"summary": r.summary}
                sim += cfg.lines * r.meta["ticks_per_line"] * T
        figures.images(out / "fig_images.png",
                       {k: arrays[f"{k}_height"] for k in info}, 6.0)
        _save(data, "images", arrays, info)
        return sim

    def do_tune() -> float:
        from afmsim import tune

        cfg = ScanConfig(size_m=3e-6, lines=mode.tune_lines, pixels=32, speed_m_s=21e-6)
        best, res = tune.tune(design(), cfg, nq_range=mode.tune_nq, nb_range=mode.tune_nb,
                              results=data / "tune.jsonl")
        n = int(round(2 * cfg.size_m / cfg.speed_m_s / T))
        _save(data, "tune", {"nq": np.array([p[0] for p in res]),
                             "nb": np.array([p[1] for p in res]),
                             "cse": np.array([r.cse for r in res.values()])},
              {"best": list(best)})
        return len(res) * cfg.lines * n * T

    for name, fn in (("sysid", do_sysid), ("design", do_design), ("tracking", do_tracking),
                     ("tune", do_tune), ("scans", do_scans), ("images", do_images)):
        step(name, fn)
    write_report(out, mode, timing)
    return out / "report.md"


def _recorded_scan(plant: Plant, cfg: ScanConfig, design, path: Path):
    from afmsim.recording import ScanRecorder

    T = plant.servo_period_s
    n = int(round(2 * cfg.size_m / cfg.speed_m_s / T))
    with ScanRecorder(path, {"scan": asdict(cfg)}, 2.5 * cfg.step_height_m, (0.0, 5e-8),
                      (-2e-8, 2e-8)) as rec:
        rec.model3d(plant.model)

        def on_line(line, sig, images):
            rec.line(line, line * n * T, T, {k: sig[k] for k in (
                "amplitude_m", "error_m", "z_command_m", "mean_force_n")},
                {"height_m": images["height_sensor_m"], "mean_force_n": images["mean_force_n"],
                 "error_m": images["error_m"]}, burst=plant.deflection_burst())
            rec.poses(plant.model, plant.data)

        r = scan(plant, cfg, design=design, on_line=on_line)
        rec.metrics(r.summary)
    return r


def _published():
    p = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "paper_filters.json"
    if not p.is_file():
        return None
    g = json.loads(p.read_text())["G_stage"]
    return sysid.IdentifiedModel(np.array(g["num"]), np.array(g["den"]), 2e-4)


def report_numbers(out: str | Path) -> dict[str, float]:
    """Every number of the report's metrics table, recomputed from the saved data."""
    data = Path(out) / "data"
    nums: dict[str, float] = {}
    tr = np.load(data / "tracking.npz")
    info = json.loads((data / "tracking.json").read_text())
    for key, v in info.items():
        e = tr[f"{key}_ref"] - tr[f"{key}_pos"]
        n = v["period"]
        last = e[(e.size // n - 1) * n:(e.size // n) * n]
        label, ctrl = v["name"].split(", ")
        nums[f"tracking {label}: last-period RMS error (nm) [{ctrl}]"] = float(
            np.sqrt(np.mean(last**2)) * 1e9)
    sc = np.load(data / "scans.npz")
    sinfo = json.loads((data / "scans.json").read_text())
    for key, v in sinfo.items():
        cfg = v["config"]
        ctrl = "PI+RC" if key.startswith("pirc") else "PI"
        where = f"grating at {cfg['speed_m_s'] * 1e6:g} um/s"
        nums[f"{where}: CSE of the last line [{ctrl}]"] = metrics.cse(
            sc[f"{key}_error"], 2e-4, cfg["speed_m_s"], cfg["step_height_m"],
            cfg["step_width_m"])
        nums[f"{where}: true mean force, last line (nN) [{ctrl}]"] = float(
            np.mean(sc[f"{key}_force"]) * 1e9)
        nums[f"{where}: profile error, last trace (nm) [{ctrl}]"] = metrics.profile_error(
            sc[f"{key}_height"][:sc[f"{key}_height"].size // 2],
            sc[f"{key}_true"][:sc[f"{key}_true"].size // 2]) * 1e9
    return nums


def write_report(out: Path, mode: Mode, timing: dict) -> None:
    data = out / "data"
    nums = report_numbers(out)
    des = json.loads((data / "design.json").read_text())
    tune_best = json.loads((data / "tune.json").read_text())["best"]
    lines = [f"# afmsim: the reference paper reproduced ({mode.name} mode)", "",
             "Necipoglu et al., *A Robust Repetitive Controller for Fast AFM Imaging*: every "
             "experiment run on the simulated plant. Numbers below are recomputed from "
             "`data/` by `afmsim.reproduce.report_numbers`.", "",
             "## Stage identification (ARX 3/7)", "", "![Bode](fig_bode.png)", "",
             "## Filters and loop analysis", "",
             f"PI kp = {des['kp']:.4g}, ki = {des['ki']:.4g} /s; gain margin "
             f"{des['gain_margin_pi']:.3g}, phase margin {des['phase_margin_pi_deg']:.1f} deg; "
             f"nq = {des['nq']}, nb = {des['nb']}.", "", "![loop](fig_loop.png)", "",
             "## Tracking", "", "![tracking](fig_tracking.png)", "",
             "## Grating scans (profiles, error, tapping forces)", "",
             "![scans](fig_scans.png)", "",
             "## The grating rotated by 45 degrees", "", "![images](fig_images.png)", "",
             "## Metrics: PI against PI + RC", "",
             "| metric | PI | PI + RC | RC improvement |", "|---|---|---|---|"]
    pairs: dict[str, dict[str, float]] = {}
    for k, v in nums.items():
        label, ctrl = k.rsplit(" [", 1)
        pairs.setdefault(label, {})[ctrl.rstrip("]")] = v
    for label, v in pairs.items():
        if "PI" in v and "PI+RC" in v:
            gain = 100 * (1 - v["PI+RC"] / v["PI"]) if v["PI"] else float("nan")
            lines.append(f"| {label} | {v['PI']:.4g} | {v['PI+RC']:.4g} | {gain:+.1f} % |")
    recs = sorted((out / "recordings").glob("*.rrd")) if (out / "recordings").is_dir() else []
    lines += ["", "## Recordings", "", "Open with `rerun FILE`:", ""]
    lines += [f"- [`{p.relative_to(out)}`]({p.relative_to(out)})" for p in recs]
    lines += ["", "## Tuning of the advances", "",
              f"Best advances over nq in {list(mode.tune_nq)}, nb in {list(mode.tune_nb)}: "
              f"nq = {tune_best[0]}, nb = {tune_best[1]} (all results: `data/tune.jsonl`).", "",
              "## Benchmark", "", "| experiment | wall s | simulated s | sim s / wall s |",
              "|---|---|---|---|"]
    for name, t in timing.items():
        rate = t["sim_s"] / t["wall_s"] if t["wall_s"] > 0 and t["sim_s"] else float("nan")
        lines.append(f"| {name} | {t['wall_s']:.1f} | {t['sim_s']:.2f} | {rate:.3g} |")
    lines += ["", "## Parameters", "", "```json",
              json.dumps({"mode": asdict(mode)}, indent=2), "```", ""]
    (out / "report.md").write_text("\n".join(lines))
