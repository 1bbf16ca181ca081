"""Reproduce the reference paper in simulation and write a report folder.

Each experiment saves its data under DATA/ (arrays in .npz, figures as .json) before
the report is written, and is skipped when its data exist, so an interrupted run
resumes where it stopped. The scans and the images are independent runs, each on a
fresh plant: they run on local processes (afmsim.parallel; by default as many as the
machine has cores), with the same numbers as one after the other, and each is saved as
it finishes. The report (report.md) shows the figures (PNG), a table of the metrics for
PI and PI + RC with the RC's improvement, the parameters used, the time of each
experiment, and links to the recordings. Every number in the report is computed from
the saved data by `report_numbers`, which a test reruns.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from afmsim import control, experiments, figures, metrics, parallel, sysid
from afmsim.design import StageDesign, design_for_scan, design_for_stage, identify_stage_data
from afmsim.plant import Plant
from afmsim.raster import ScanConfig
from afmsim.samples import HeightMap, rotated_grating
from afmsim.scan import recorded_scan


@dataclass(frozen=True)
class Mode:
    name: str
    periods: int               # tracking periods per run
    scan_lines: int            # grating profile scans
    image_lines: int           # rotated grating images
    image_speeds: tuple[float, ...]
    tune_span: int | None      # nq, nb searched within +-span of the design; None: tune's
    tune_lines: int
    image_height_m: float      # the images' extent along y (6 um along x)


# quick mode's images: 4 lines over 6 x 1.5 um, 0.5 um apart (8.5 lines a period of the
# 45 deg grating along y, 4.24 um): over 6 x 6 um, 4 lines 2 um apart alias the period
# into a checkerboard; full mode's 64 lines over 6 x 6 um are 0.095 um apart
QUICK = Mode("quick", periods=3, scan_lines=2, image_lines=4, image_speeds=(21e-6,),
             tune_span=1, tune_lines=2, image_height_m=1.5e-6)
FULL = Mode("full", periods=8, scan_lines=8, image_lines=64, image_speeds=(3e-6, 21e-6),
            tune_span=None, tune_lines=3, image_height_m=6e-6)


# the mode's settings each experiment reads (its saved results depend on these alone)
READS = {"sysid": (), "design": (), "tracking": ("periods",),
         "tune": ("tune_span", "tune_lines"), "scans": ("scan_lines",),
         "images": ("image_lines", "image_speeds", "image_height_m")}


def _save(data_dir: Path, name: str, arrays: dict, info: dict, config: dict) -> None:
    """Arrays and info of one experiment, with the configuration that produced it (the
    .json is written last: its presence marks the experiment done)."""
    np.savez(data_dir / f"{name}.npz", **arrays)
    (data_dir / f"{name}.json").write_text(json.dumps(
        {"config": config, **info}, indent=2, default=float))


def _saved_config(data_dir: Path, name: str) -> dict | None:
    p = data_dir / f"{name}.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text()).get("config")
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None


# the layout of the saved data; results saved in another layout are recomputed
DATA_VERSION = 6


def run(out: str | Path, mode: Mode = QUICK,
        progress: Callable[[str], None] | None = None, probe: dict | None = None,
        workers: int | None = None) -> Path:
    """Run every experiment (skipping those already saved) and write out/report.md.
    probe: overrides of the plant's probe configuration (the tip's, say); workers: local
    processes for the tuning, the scans and the images (default: the machine's cores;
    the numbers do not depend on it)."""
    from afmsim.tune import check_workers

    check_workers(workers)
    r = _Reproduction(Path(out), mode, progress or (lambda s: None), dict(probe or {}),
                      workers)
    for name, fn in (("sysid", r.do_sysid), ("design", r.do_design),
                     ("tracking", r.do_tracking), ("tune", r.do_tune), ("scans", r.do_scans),
                     ("images", r.do_images)):
        r.step(name, fn)
    write_report(r.out, mode, r.timing)
    return r.out / "report.md"


class _Reproduction:
    """One run of the experiments into a report folder: each experiment's step saves its
    data with the configuration it depends on, which a rerun compares to skip it."""

    def __init__(self, out: Path, mode: Mode, say: Callable[[str], None], probe: dict,
                 workers: int | None) -> None:
        self.out, self.mode, self.say, self.probe, self.workers = out, mode, say, probe, workers
        self.data = out / "data"
        self.data.mkdir(parents=True, exist_ok=True)
        self.timing_path = self.data / "timing.json"
        timing = (json.loads(self.timing_path.read_text()) if self.timing_path.is_file()
                  else [])
        # (the one-entry-per-experiment form of older runs is dropped)
        self.timing: list[dict] = timing if isinstance(timing, list) else []
        self.plant = Plant(probe=probe)
        self.T = self.plant.servo_period_s
        self._designs: dict[str, StageDesign] = {}

    def config(self, name: str) -> dict:
        """What an experiment's results depend on: the mode's settings that it reads and
        the designs (so results of one mode or design are never reused for another)."""
        m = asdict(self.mode)
        c = {"experiment": name, "settings": {k: m[k] for k in READS[name]},
             "data_version": DATA_VERSION}
        if name in ("tune", "scans", "images"):
            c["probe"] = dict(self.plant.config)  # the tip and the probe as simulated
        if name not in ("sysid",):
            c["stage_design"] = self.stage_design().as_dict()
        if name in ("tune", "scans", "images"):
            c["scan_design"] = self.scan_design().as_dict()
        return json.loads(json.dumps(c, default=float))

    def step(self, name: str, fn: Callable[[dict], float]) -> None:
        """Run one experiment unless saved with the same configuration; time it."""
        cfg = self.config(name)
        if _saved_config(self.data, name) == cfg:
            self.say(f"{name}: saved, skipped")
            return
        again = (self.data / f"{name}.json").is_file()
        self.say(f"{name}: running" + (" (saved results of another configuration are "
                                       "recomputed)" if again else ""))
        t0 = time.perf_counter()
        sim_s = fn(cfg)
        self.timing.append({"experiment": name, "mode": self.mode.name,
                            "wall_s": time.perf_counter() - t0, "sim_s": sim_s})
        self.timing_path.write_text(json.dumps(self.timing, indent=2))

    def stage_design(self) -> StageDesign:
        if "stage" not in self._designs:
            self._designs["stage"] = design_for_stage(self.plant)
        return self._designs["stage"]

    def scan_design(self) -> StageDesign:
        if "scan" not in self._designs:
            self._designs["scan"] = design_for_scan(self.plant, ScanConfig())
        return self._designs["scan"]

    def do_sysid(self, cfg: dict) -> float:
        u, y, m = identify_stage_data(self.plant)
        figures.step_response(self.out / "fig_step.png", m, _published())
        figures.bode(self.out / "fig_bode.png", m, _published(),
                     sysid.empirical_frequency_response(u, y, self.T, 0.05))
        _save(self.data, "sysid", {"u": u, "y": y},
              {"num": m.num.tolist(), "den": m.den.tolist()}, cfg)
        return u.size * self.T

    def do_design(self, cfg: dict) -> float:
        T, info = self.T, {}
        for key, d in (("stage", self.stage_design()), ("scan", self.scan_design())):
            a = control.analyze(d.g, control.pi_filter(d.kp, d.ki, T), d.q, d.b,
                                int(round(1 / T)), d.nq, d.nb)
            info[key] = d.as_dict() | {"describe": d.describe(),
                                       "gain_margin_pi": a.gain_margin_pi,
                                       "phase_margin_pi_deg": a.phase_margin_pi_deg,
                                       "max_regeneration": a.max_regeneration}
            if key == "stage":
                figures.loop_analysis(self.out / "fig_loop.png", a)
                figures.rc_filters(self.out / "fig_filters.png", d.q, d.b, d.nq, d.nb, T)
            figures.nb_phase(self.out / f"fig_nb_{key}.png", d.nb_reading, T)
        _save(self.data, "design", {"f_hz": a.f_hz, "regeneration": a.regeneration}, info,
              cfg)
        return 0.0

    def do_tracking(self, cfg: dict) -> float:
        from afmsim.recording import TrackRecorder

        res = experiments.tracking_experiments(self.plant, self.stage_design(),
                                               periods=self.mode.periods)
        figures.tracking(self.out / "fig_tracking.png", res)
        with TrackRecorder(self.out / "recordings" / "tracking.rrd",
                           {"mode": asdict(self.mode)}, runs=list(res.values())) as rec:
            for r in res.values():
                rec.run(r)
        arrays, info = {}, {}
        for i, (name, r) in enumerate(res.items()):
            arrays[f"r{i}_ref"] = r.reference_m
            arrays[f"r{i}_pos"] = r.position_m
            info[f"r{i}"] = {"name": name, "period": r.period}
        _save(self.data, "tracking", arrays, info, cfg)
        return sum(r.time_s.size for r in res.values()) * self.T

    def runs(self, name: str, cfg: dict, jobs: list[ScanJob]
             ) -> tuple[dict[str, tuple[dict, dict]], float]:
        """The experiment's runs, by key in the jobs' order: those saved from an interrupted
        attempt of the same configuration read back, the others run (in parallel) and
        each saved as it finishes; and the simulated time of those run now, s (the
        timing table's, beside their wall time)."""
        done: dict[str, tuple[dict, dict]] = {}
        todo = []
        for job in jobs:
            saved = _load_run(self.data, f"{name}_{job.key}", cfg | {"run": job.key})
            if saved is None:
                todo.append(job)
            else:
                self.say(f"  {name}: {job.key}: saved, skipped")
                done[job.key] = saved

        def finished(job: ScanJob, arrays: dict, info: dict) -> None:
            _save(self.data, f"{name}_{job.key}", arrays, {"run": info},
                  cfg | {"run": job.key})
            done[job.key] = (arrays, info)

        run_jobs(todo, self.workers, self.say, finished)
        sim_s = sum(job.scan.lines * done[job.key][1]["ticks_per_line"] for job in todo)
        return {job.key: done[job.key] for job in jobs}, sim_s * self.T

    def forget_runs(self, name: str, jobs: list[ScanJob]) -> None:
        """The runs' own files, once the experiment's are written."""
        for job in jobs:
            for ext in (".json", ".npz"):
                (self.data / f"{name}_{job.key}{ext}").unlink(missing_ok=True)

    def do_scans(self, cfg: dict) -> float:
        jobs = [ScanJob("scans", f"{'pirc' if rc else 'pi'}_{speed * 1e6:g}",
                        ScanConfig(size_m=3e-6, lines=self.mode.scan_lines, pixels=128,
                                   speed_m_s=speed, rc=rc), self.scan_design(), self.probe,
                        self.out)
                for speed in (3e-6, 21e-6) for rc in (False, True)]
        res, sim_s = self.runs("scans", cfg, jobs)
        arrays = {k: v for a, _ in res.values() for k, v in a.items()}
        info = {key: i for key, (_, i) in res.items()}
        fm = next(iter(info.values()))["force_model"]
        nominal = metrics.nominal_force(fm["free_amplitude_m"], fm["setpoint_m"], fm["k_n_m"],
                                        fm["q"])
        figures.scan_profiles(self.out / "fig_scans.png", {
            k: {f: arrays[f"{k}_{f}"] for f in ("height", "error", "force", "true")}
            | {"x_m": arrays[f"{k}_x"]} for k in info}, nominal)
        _save(self.data, "scans", arrays, {"runs": info}, cfg)
        self.forget_runs("scans", jobs)
        return sim_s

    def do_images(self, cfg: dict) -> float:
        jobs = [ScanJob("images", f"{'pirc' if rc else 'pi'}_{speed * 1e6:g}",
                        ScanConfig(size_m=6e-6, height_m=self.mode.image_height_m,
                                   lines=self.mode.image_lines,
                                   pixels=128, speed_m_s=speed, rc=rc), self.scan_design(),
                        self.probe, self.out)
                for speed in self.mode.image_speeds for rc in (False, True)]
        res, sim_s = self.runs("images", cfg, jobs)
        arrays = {k: v for a, _ in res.values() for k, v in a.items()}
        info = {key: {"summary": i["summary"], "lines": self.mode.image_lines}
                for key, (_, i) in res.items()}
        h_um = self.mode.image_height_m * 1e6
        pitch = h_um / max(self.mode.image_lines - 1, 1)
        figures.images(self.out / "fig_images.png",
                       {k: arrays[f"{k}_height"] for k in info}, (6.0, h_um),
                       f"{self.mode.image_lines} lines {pitch:.3g} um apart over 6 x {h_um:g} "
                       f"um: {4.24 / pitch:.1f} lines a period of the grating along y "
                       "(4.24 um). Heights from the z sensor, levelled on their lowest level.")
        _save(self.data, "images", arrays, {"runs": info}, cfg)
        self.forget_runs("images", jobs)
        return sim_s

    def do_tune(self, cfg: dict) -> float:
        from afmsim import tune

        sc = ScanConfig(size_m=3e-6, lines=self.mode.tune_lines, pixels=32, speed_m_s=21e-6)
        d = self.scan_design()
        ranges = {}
        if self.mode.tune_span is not None:
            w = self.mode.tune_span
            ranges = {"nq_range": (max(1, d.nq - w), d.nq + w),
                      "nb_range": (max(0, d.nb - w), d.nb + w)}
        results = self.data / "tune.jsonl"
        results.unlink(missing_ok=True)  # its results belong to the configuration saved
        # widened as the search needs, so that the optimum lies inside the range searched
        o = tune.tune(d, sc, results=results, widen=True, **ranges,
                      workers=self.workers, probe=self.probe,
                      progress=lambda r, done, planned: r and self.say(
                          f"  tune: {done}/{planned} scans (nq = {r.nq}, nb = {r.nb}, "
                          f"CSE {r.cse:.4g})"))
        figures.tune_map(self.out / "fig_tune.png", o.results, o.best, o.path, (d.nq, d.nb))
        n = sc.ticks_per_line(self.T)
        _save(self.data, "tune", {"nq": np.array([p[0] for p in o.results]),
                                  "nb": np.array([p[1] for p in o.results]),
                                  "cse": np.array([r.cse for r in o.results.values()])},
              {"best": list(o.best), "nq_range": list(o.nq_range),
               "nb_range": list(o.nb_range), "edge_notes": o.edge_notes,
               "path": [list(p) for p in o.path]}, cfg)
        return len(o.results) * sc.lines * n * self.T


def image_sample() -> HeightMap:
    """The images' sample: the default grating rotated by 45 degrees."""
    return rotated_grating()


@dataclass(frozen=True)
class ScanJob:
    """One recorded scan of the scans (the default grating) or of the images (the
    rotated one), on a plant of its own: its results depend on nothing run before it."""
    experiment: str  # "scans" or "images"
    key: str         # its controller and speed, "pi_3"
    scan: ScanConfig
    design: StageDesign
    probe: dict
    out: Path        # the report folder (its recording goes to out/recordings)

    def run(self, say: Callable[[str], None] | None = None) -> tuple[dict, dict]:
        """Its arrays (named key_...) and its info (summary, ticks per line; for the
        scans also the scan's configuration and the force figures' constants)."""
        plant = Plant(sample=image_sample() if self.experiment == "images" else None,
                      probe=self.probe)
        if say:
            say(f"  {self.experiment}: {self.key} ({self.scan.lines} lines)")
        r = _recorded_scan(plant, self.scan, self.design, self.out / "recordings" /
                           f"{self.experiment[:-1]}_{self.key}.rrd", say)
        k = self.key
        info = {"summary": r.summary, "ticks_per_line": r.meta["ticks_per_line"],
                "servo_period_s": plant.servo_period_s, "tip": plant.tip_description}
        if self.experiment == "images":
            return {f"{k}_height": r.trace["height_sensor_m"]}, info
        p = r.profile
        arrays = {f"{k}_error": p["error_m"], f"{k}_force": p["mean_force_n"],
                  f"{k}_peak_force": p["peak_force_n"], f"{k}_amplitude": p["amplitude_m"],
                  f"{k}_indentation": p["peak_indentation_m"], f"{k}_height": -p["stage_z_m"],
                  f"{k}_true": p["true_height_m"], f"{k}_x": p["x_m"]}
        return arrays, info | {"config": asdict(self.scan),
                               "force_model": _force_constants(plant, self.scan)}


_progress: queue.Queue | None = None  # a worker's line to the parent's progress


def _worker_init(q) -> None:
    """Workers leave Ctrl-C to the parent, which stops them and keeps what finished
    (ignored from their start, afmsim.parallel; and here, should SIGINT be set again)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    global _progress
    _progress = q


def _run_remote(job: ScanJob) -> tuple[tuple[dict, dict], list[tuple[str, type]]]:
    """job.run() in a worker: its progress lines sent to the parent, its warnings
    returned for the parent to give (in its own format)."""
    return parallel.with_warnings(
        lambda: job.run(_progress.put if _progress is not None else None))


def run_jobs(jobs: list[ScanJob], workers: int | None,
             say: Callable[[str], None] | None,
             finished: Callable[[ScanJob, dict, dict], None]) -> None:
    """Run jobs on up to `workers` local processes (default: the machine's cores; 1: one
    after the other in this process), calling finished(job, arrays, info) as each ends.
    An interruption stops the workers; what finished before it has been handed on."""
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    if workers <= 1:
        for job in jobs:
            finished(job, *job.run(say))
        return
    q = parallel.CONTEXT.Queue()
    pool = parallel.spawn_pool(workers, _worker_init, (q,))
    try:
        pending = {pool.apply_async(_run_remote, (job,)): job for job in jobs}

        def relay(timeout_s: float) -> None:
            """The workers' progress lines so far, waiting up to timeout_s for the first."""
            try:
                line = q.get(timeout=timeout_s)
                while True:
                    if say:
                        say(line)
                    line = q.get_nowait()
            except queue.Empty:
                return

        while pending:
            relay(0.2)
            for res in [r for r in pending if r.ready()]:
                job = pending.pop(res)
                (arrays, info), caught = res.get()
                parallel.warn_again(caught)
                finished(job, arrays, info)
        pool.close()
        pool.join()
        relay(0.0)
    except BaseException:
        pool.terminate()
        raise


def _load_run(data: Path, name: str, config: dict) -> tuple[dict, dict] | None:
    """A run saved by an interrupted attempt of the same configuration, or None."""
    if _saved_config(data, name) != json.loads(json.dumps(config, default=float)):
        return None
    try:
        with np.load(data / f"{name}.npz") as z:
            arrays = {k: z[k] for k in z.files}
        return arrays, json.loads((data / f"{name}.json").read_text())["run"]
    except (OSError, ValueError, KeyError):
        return None


def _recorded_scan(plant: Plant, cfg: ScanConfig, design, path: Path,
                   say: Callable[[str], None] | None = None):
    """The run's scan, recorded to path (afmsim.scan.recorded_scan, the last line's
    profile), its progress said every 10 s."""
    t0 = last = time.perf_counter()

    def on_line(line, sig, images):
        nonlocal last
        now = time.perf_counter()
        if say and (now - last > 10.0 or line + 1 == cfg.lines) and cfg.lines > 1:
            last = now
            left = (now - t0) / (line + 1) * (cfg.lines - line - 1)
            say(f"    {path.stem}: line {line + 1}/{cfg.lines}, {now - t0:.0f} s, "
                f"{left:.0f} s left")

    return recorded_scan(plant, cfg, path, {"scan": asdict(cfg), "probe": dict(plant.config),
                                            "tip": plant.tip_description},
                         design=design, on_line=on_line, profiles=1)


def _published() -> sysid.IdentifiedModel:
    """The paper's G(z) (Eq. 8), from the package data."""
    g = control.paper_filters()["G_stage"]
    return sysid.IdentifiedModel(g.num, g.den, g.dt)


def _force_constants(plant: Plant, sc: ScanConfig) -> dict[str, float]:
    """What the force figures of a scan need besides its traces."""
    c = plant.probe_constants
    return {"free_amplitude_m": c.free_amplitude_m,
            "setpoint_m": sc.setpoint_ratio * c.free_amplitude_m,
            "k_n_m": c.k_n_m, "q": c.q, "tip_radius_m": c.tip_radius_m,
            "indentation_limit_ratio": sc.indentation_limit_ratio}


def report_numbers(out: str | Path) -> dict[str, float]:
    """Every number of the report's metrics table, recomputed from the saved data."""
    data = Path(out) / "data"
    nums: dict[str, float] = {}
    tr = np.load(data / "tracking.npz")
    info = json.loads((data / "tracking.json").read_text())
    for key, v in info.items():
        if key == "config":
            continue
        e = tr[f"{key}_ref"] - tr[f"{key}_pos"]
        n = v["period"]
        last = e[(e.size // n - 1) * n:(e.size // n) * n]
        label, ctrl = v["name"].split(", ")
        nums[f"tracking {label}: last-period RMS error (nm) [{ctrl}]"] = float(
            np.sqrt(np.mean(last**2)) * 1e9)
        nums[f"tracking {label}: last-period overshoot (% of the step) [{ctrl}]"] = (
            _overshoot_percent(tr[f"{key}_ref"], tr[f"{key}_pos"], n))
    sc = np.load(data / "scans.npz")
    sinfo = json.loads((data / "scans.json").read_text())["runs"]
    for key, v in sinfo.items():
        cfg = v["config"]
        ctrl = "PI+RC" if key.startswith("pirc") else "PI"
        where = f"grating at {cfg['speed_m_s'] * 1e6:g} um/s"
        nums[f"{where}: CSE of the last line [{ctrl}]"] = metrics.cse(
            sc[f"{key}_error"], v["servo_period_s"], cfg["speed_m_s"], cfg["step_height_m"],
            cfg["step_width_m"])
        forces, _ = metrics.force_summary(sc[f"{key}_force"], sc[f"{key}_peak_force"],
                                          sc[f"{key}_amplitude"], sc[f"{key}_indentation"],
                                          **v["force_model"])
        for fkey, flabel in (("true_mean_force_n", "true mean force"),
                             ("true_force_deviation_rms_n", "true force deviation RMS"),
                             ("true_force_above_nominal_n", "true force above nominal"),
                             ("true_peak_force_n", "true peak force"),
                             ("estimator_mean_force_n", "estimator mean force"),
                             ("estimator_force_deviation_rms_n", "estimator force deviation RMS"),
                             ("estimator_force_above_nominal_n",
                              "estimator force above nominal")):
            nums[f"{where}: {flabel}, last line (nN) [{ctrl}]"] = forces[fkey] * 1e9
        nums[f"{where}: servo periods beyond the contact law, last line [{ctrl}]"] = float(
            forces["contact_guard_periods"])
        nums[f"{where}: profile error, last trace (nm) [{ctrl}]"] = metrics.profile_error(
            sc[f"{key}_height"][:sc[f"{key}_height"].size // 2],
            sc[f"{key}_true"][:sc[f"{key}_true"].size // 2]) * 1e9
    nums |= _image_numbers(data)
    return nums


#: the 45 deg images' figures in the metrics table: (summary key, label, scale)
IMAGE_ROWS = (("cse", "CSE, all lines", 1.0),
              ("true_force_deviation_rms_n", "true force deviation RMS, all lines (nN)", 1e9),
              ("true_peak_force_n", "true peak force, all lines (nN)", 1e9),
              ("contact_guard_worst_indentation_m", "worst peak indentation (nm)", 1e9),
              ("contact_guard_periods", "servo periods beyond the contact law", 1.0))


def _image_numbers(data: Path) -> dict[str, float]:
    """The 45 deg images' rows of the metrics table, from their saved summaries."""
    nums = {}
    runs = json.loads((data / "images.json").read_text())["runs"]
    for key, v in runs.items():
        ctrl = "PI+RC" if key.startswith("pirc") else "PI"
        where = f"45 deg images at {key.split('_')[1]} um/s, {v['lines']} lines"
        for skey, label, scale in IMAGE_ROWS:
            nums[f"{where}: {label} [{ctrl}]"] = float(v["summary"][skey]) * scale
    return nums


def _overshoot_percent(ref: np.ndarray, pos: np.ndarray, period: int) -> float:
    """The position's largest excursion beyond the reference's upper level over the last
    period, in % of the reference's step there (0 if it stays below)."""
    k0 = (ref.size // period - 1) * period
    r, y = ref[k0:k0 + period], pos[k0:k0 + period]
    return float(max(0.0, (y.max() - r.max()) / (r.max() - r.min()) * 100))


#: the metrics table's columns: the controllers compared (wt-inst's presets may add more)
COLUMNS = ("PI", "PI+RC")
#: how each column is headed
HEADERS = {"PI": "PI", "PI+RC": "PI + RC"}


def metrics_table(nums: dict[str, float], columns: tuple[str, ...] | list[str] = COLUMNS
                  ) -> list[str]:
    """The metrics table as Markdown lines: a row per metric ("label [column]" keys of
    nums), a column per entry of columns ("-" where a metric has no value there), and
    the RC's improvement where both PI and PI+RC are among them (lower is better)."""
    rows: dict[str, dict[str, float]] = {}
    for k, v in nums.items():
        label, col = k.rsplit(" [", 1)
        rows.setdefault(label, {})[col.rstrip("]")] = v
    gain = "PI" in columns and "PI+RC" in columns
    head = [HEADERS.get(c, c) for c in columns] + (["RC improvement"] if gain else [])
    lines = ["| metric | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for label, v in rows.items():
        cells = [f"{v[c]:.4g}" if c in v else "-" for c in columns]
        if gain:
            cells.append(metrics.rc_gain_text(v["PI"], v["PI+RC"]) if "PI" in v and
                         "PI+RC" in v else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


#: why the RC does worse where the report has measured it (physics.md's evidence)
WHY_WORSE = {"45 deg images": "on the 45 deg grating the pattern moves by the line pitch "
                              "along x from one line to the next, so the RC's correction, "
                              "learnt one line earlier, arrives beside the edge it was "
                              "learnt on (docs/physics.md, \"The slow axis\": the RC's "
                              "gain holds for pitches of a few nm and turns into a loss "
                              "near 100 nm)"}


#: PI + RC counts as worse than PI where it is higher by more than this fraction
WORSE_BY = 0.01


def rc_worse_notes(nums: dict[str, float]) -> list[str]:
    """A sentence for each metric where PI + RC is worse (higher) than PI by more than
    WORSE_BY of it, with its reason where the report has measured one."""
    out = []
    for k, pi in nums.items():
        if not k.endswith(" [PI]"):
            continue
        label = k[:-len(" [PI]")]
        rc = nums.get(f"{label} [PI+RC]")
        if rc is None or not rc > pi * (1 + WORSE_BY):
            continue
        why = next((w for key, w in WHY_WORSE.items() if key in label), "")
        out.append(f"- The RC does worse than the PI on {label}: {rc:.4g} against "
                   f"{pi:.4g}" + (f"; {why}." if why else "."))
    return out


def _design_lines(des: dict) -> list[str]:
    lines = []
    for key, title in (("stage", "stage tracking (the stage's closed loop)"),
                       ("scan", "scans (the loop with the probe, identified)")):
        d = des[key]
        lines += [f"Design for {title}:", ""]
        lines += [f"- {line}" for line in d["describe"]]
        lines += [f"- PI loop: gain margin {d['gain_margin_pi']:.3g}, phase margin "
                  f"{d['phase_margin_pi_deg']:.1f} deg; max R(w) = "
                  f"{d['max_regeneration']:.3g} (Eq. 1: stable below 1)", ""]
    return lines


def _tuning_lines(tune_info: dict, scan_design: dict) -> list[str]:
    """The tuning's section: the best pair over the ranges searched, and the design's
    pair the scans and images use beside it."""
    best, (q0, q1), (b0, b1) = (tune_info["best"], tune_info["nq_range"],
                                tune_info["nb_range"])
    used = (scan_design["nq"], scan_design["nb"])
    same = tuple(best) == used
    lines = ["## Tuning of the advances", "",
             f"Best advances over nq in {q0} .. {q1}, nb in {b0} .. {b1}: nq = {best[0]}, "
             f"nb = {best[1]} (all results: `data/tune.jsonl`). The scans and the images "
             f"use the design's nq = {used[0]}, nb = {used[1]}" +
             (", the tuned pair." if same else
              ": the tuning runs beside them, on its own shorter scans (the paper's "
              "search), and its best pair is reported, not fed back."), ""]
    lines += [f"- {note}" for note in tune_info["edge_notes"]]
    return lines + ["", "![tune](fig_tune.png)", ""]


def _benchmark_lines(timing: list[dict]) -> list[str]:
    lines = ["## Benchmark", "", "Every run of an experiment into this folder, in order "
             "(- where an experiment simulates no plant time):", "",
             "| experiment | mode | wall s | simulated s | sim s / wall s |",
             "|---|---|---|---|---|"]
    for t in timing:
        rate = (f"{t['sim_s'] / t['wall_s']:.3g}" if t["wall_s"] > 0 and t["sim_s"]
                else "-")
        lines.append(f"| {t['experiment']} | {t['mode']} | {t['wall_s']:.1f} | "
                     f"{t['sim_s']:.2f} | {rate} |")
    total = sum(t["wall_s"] for t in timing)
    return lines + ["", f"Total wall time of these runs: {total:.0f} s.", ""]


def write_report(out: Path, mode: Mode, timing: list[dict]) -> None:
    data = out / "data"
    nums = report_numbers(out)
    des = json.loads((data / "design.json").read_text())
    tune_info = json.loads((data / "tune.json").read_text())
    worse = rc_worse_notes(nums)
    lines = [f"# afmsim: the reference paper reproduced ({mode.name} mode)", "",
             "Necipoglu et al., *A Robust Repetitive Controller for Fast AFM Imaging*: every "
             "experiment run on the simulated plant. Numbers below are recomputed from "
             "`data/` by `afmsim.reproduce.report_numbers`.", "",
             "## Stage identification (ARX 3/7)", "", "![Bode](fig_bode.png)", "",
             "![step response](fig_step.png)", "",
             "## Filters and loop analysis", "", *_design_lines(des),
             "![q and b](fig_filters.png)", "", "![loop](fig_loop.png)", "",
             "nb read off the phase of b T, for tracking and for scans:", "",
             "![nb stage](fig_nb_stage.png) ![nb scan](fig_nb_scan.png)", "",
             "## Tracking", "", "Around the last period's rising edge, and the RMS error "
             "of every period (its overshoot and last-period RMS are in the metrics "
             "table):", "", "![tracking](fig_tracking.png)", "",
             "## Grating scans (profiles, error, tapping forces)", "",
             "![scans](fig_scans.png)", "",
             "## The grating rotated by 45 degrees", "", "![images](fig_images.png)", "",
             "## Metrics: PI against PI + RC", "",
             "Every experiment's runs: tracking, the grating scans and the 45 deg images. "
             "Forces are the true tip-sample force per servo period; a peak force is the "
             "largest instantaneous force of any period.", "",
             *metrics_table(nums), ""]
    if worse:
        lines += [f"Where the RC does worse (by more than {100 * WORSE_BY:g} %):", "", *worse,
                  ""]
    recs = sorted((out / "recordings").glob("*.rrd")) if (out / "recordings").is_dir() else []
    lines += ["## Recordings", "", "Open with `rerun FILE`:", ""]
    lines += [f"- [`{p.relative_to(out)}`]({p.relative_to(out)})" for p in recs]
    lines += ["", *_tuning_lines(tune_info, des["scan"]), *_benchmark_lines(timing)]
    scans = json.loads((data / "scans.json").read_text())
    probe = scans["config"].get("probe", {})
    tip = next(iter(scans["runs"].values()))["tip"]
    lines += ["## Parameters", "", tip + " (the scans' and the images')",
              "", "```json", json.dumps({"mode": asdict(mode), "probe": probe}, indent=2),
              "```", ""]
    (out / "report.md").write_text("\n".join(lines))
