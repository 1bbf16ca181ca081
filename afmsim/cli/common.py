"""What several commands share: design, tip and sample options, and how they print."""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import os
import shutil
import sys
import time
from pathlib import Path

#: what an interrupted command has kept, said in one line when Ctrl-C stops it
kept: list[str] = []


def versions() -> list[tuple[str, str]]:
    out = []
    for pkg in ("afmsim", "mujoco", "numpy", "scipy", "fmpy", "rerun-sdk"):
        try:
            out.append((pkg, importlib.metadata.version(pkg)))
        except importlib.metadata.PackageNotFoundError:
            out.append((pkg, "not installed"))
    return out


def add_design_args(p: argparse.ArgumentParser) -> None:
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


def design_kwargs(args: argparse.Namespace) -> dict:
    return {"pi_rule": args.pi, "q_kind": args.q_kind, "q_order": args.q_order,
            "q_cutoff_hz": args.q_cutoff, "nq": args.nq, "nb": args.nb}


def print_design(d) -> None:
    print("controller design:")
    for line in d.describe():
        print(f"  {line}")


def add_tip_args(p: argparse.ArgumentParser) -> None:
    """The tip's shape and size, over the model's (a 20 deg cone on a 7 nm sphere)."""
    g = p.add_argument_group("tip")
    g.add_argument("--tip-shape", choices=("cone", "sphere"), default=None,
                   help="cone (capped by the apex sphere, tangent to it) or sphere (the apex "
                        "sphere alone); default: the model's (cone)")
    g.add_argument("--cone-angle", type=float, default=None, metavar="DEG",
                   help="the cone's half-angle, degrees, in (0, 90) (default: the model's, 20)")
    g.add_argument("--tip-radius", type=float, default=None, metavar="M",
                   help="the apex sphere's radius, m (default: the model's, 7e-9)")


def describe_tip(config: dict) -> str:
    """afmsim.plant.describe_tip, imported when needed (the CLI starts without MuJoCo)."""
    from afmsim.plant import describe_tip

    return describe_tip(config)


def probe_overrides(args: argparse.Namespace) -> dict:
    """The probe configuration the tip options ask for (afmsim.Plant's probe=)."""
    out: dict = {}
    if args.tip_shape is not None:
        out["tip_shape"] = args.tip_shape
    if args.cone_angle is not None:
        if not (math.isfinite(args.cone_angle) and 0 < args.cone_angle < 90):
            raise ValueError(f"--cone-angle {args.cone_angle!r} deg must be in (0, 90)")
        if args.tip_shape == "sphere":
            raise ValueError("--cone-angle applies to the cone; it was given with "
                             "--tip-shape sphere")
        out["cone_half_angle"] = math.radians(args.cone_angle)
    if args.tip_radius is not None:
        if not (math.isfinite(args.tip_radius) and args.tip_radius >= 0):
            raise ValueError(f"--tip-radius {args.tip_radius!r} m must be >= 0")
        out["tip_radius"] = args.tip_radius
    return out


# the force figures of a scan, true (simulated) and estimated (the paper's amplitude
# formula), each against the nominal force
FORCE_ROWS = (("true_mean_force_n", "true mean force (nN)", 1e9),
              ("true_force_deviation_rms_n", "true force deviation RMS (nN)", 1e9),
              ("true_force_above_nominal_n", "true force above nominal (nN)", 1e9),
              ("true_peak_force_n", "true peak force (nN)", 1e9),
              ("estimator_mean_force_n", "estimator mean force (nN)", 1e9),
              ("estimator_force_deviation_rms_n", "estimator force deviation RMS (nN)", 1e9),
              ("estimator_force_above_nominal_n", "estimator force above nominal (nN)", 1e9))


def print_forces(s: dict) -> None:
    """The scan summary's force figures, true and estimator, and the contact guard."""
    print(f"  {'nominal force':36s} {s['nominal_force_n'] * 1e9:12.4g} nN")
    for key, label, scale in FORCE_ROWS:
        print(f"  {label[:-5]:36s} {s[key] * scale:12.4g} nN")
    print(f"  {'servo periods beyond the contact law':36s} {s['contact_guard_periods']:12d} "
          f"(indentation > {s['contact_guard_limit_m'] * 1e9:.3g} nm; worst "
          f"{s['contact_guard_worst_indentation_m'] * 1e9:.3g} nm)")


class Progress:
    """Progress of a long run: a tqdm bar on a terminal; elsewhere (CI, a pipe, nohup) a
    line on stderr every `every` of the way or every `seconds`, with the rate and the
    time left. update(n), total, n and set_postfix as tqdm's."""

    def __init__(self, total: int, desc: str, unit: str, every: float = 0.05,
                 seconds: float = 10.0, position: int | None = None) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, 0
        self._bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            # position: the bar's line, for bars that run at once
            self._bar = tqdm(total=total, desc=desc, unit=unit, position=position)
        self._every, self._seconds = every, seconds
        self._t0 = self._last_t = time.perf_counter()
        self._last_n = 0
        self._postfix = ""

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def set_postfix(self, **kw) -> None:
        if self._bar is not None:
            self._bar.set_postfix(**kw)
        self._postfix = ", ".join(f"{k}={v}" for k, v in kw.items())

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.total = self.total
            self._bar.update(n)
            return
        now = time.perf_counter()
        step = self._every * self.total if self.total else float("inf")
        if self.n - self._last_n >= step or now - self._last_t >= self._seconds or (
                self.total and self.n >= self.total and self._last_n < self.total):
            self._print(now)

    def _print(self, now: float) -> None:
        self._last_n, self._last_t = self.n, now
        elapsed = now - self._t0
        rate = self.n / elapsed if elapsed > 0 else 0.0
        if self.total:
            left = (self.total - self.n) / rate if rate > 0 else float("nan")
            where = f"{100 * self.n / self.total:3.0f}% ({self.n}/{self.total} {self.unit})"
            eta = f", {left:.0f} s left" if self.n < self.total else ""
        else:
            where, eta = f"{self.n} {self.unit}", ""
        extra = f", {self._postfix}" if self._postfix else ""
        print(f"{self.desc}: {where}, {elapsed:.0f} s{eta}{extra}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


#: servo ticks a wall second, for the estimate of a run's time (not measured, so the same
#: on every machine): a scan's compiled lines ran about 2300 a second on one core of the
#: developers' machines (the default scan, 5716 ticks, in 2.5 s), tap's Python loop 1900
NOMINAL_TICKS_PER_S = 2000
#: the most servo ticks a run starts with without --force: a day at the nominal rate
MAX_TICKS = 86_400 * NOMINAL_TICKS_PER_S
#: runs estimated at this or longer are announced, s
ANNOUNCE_S = 60.0


def _duration(s: float) -> str:
    for unit, size in (("years", 365.25 * 86400), ("days", 86400), ("h", 3600), ("min", 60)):
        if s >= 2 * size:
            return f"{s / size:.3g} {unit}"
    return f"{s:.0f} s"


def _bytes(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n / 1e3:.3g} kB"


def machine_memory_bytes() -> int:
    """The machine's physical memory, bytes."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_run_size(what: str, ticks: int, memory_bytes: float, force: bool,
                   disk_bytes: float = 0.0, folder: Path | None = None) -> None:
    """Before a run of `ticks` servo ticks (what: the options that set it, as typed):
    refuse it beyond MAX_TICKS unless force, and always where it needs more memory than
    the machine has or more disk than folder's file system has free; a run estimated at
    ANNOUNCE_S or more is announced in one line on stderr (ticks, time, memory)."""
    t = ticks / NOMINAL_TICKS_PER_S
    size = (f"{ticks:.4g} servo ticks, about {_duration(t)} at a nominal {NOMINAL_TICKS_PER_S} "
            f"ticks/s, {_bytes(memory_bytes)} of memory")
    if disk_bytes:
        size += f", {_bytes(disk_bytes)} on disk"
    if ticks > MAX_TICKS and not force:
        raise ValueError(f"{what}: {size}, beyond the limit of a day ({MAX_TICKS:.4g} "
                         "ticks); give --force to run it anyway")
    if memory_bytes > machine_memory_bytes():
        raise ValueError(f"{what}: {size}, more memory than this machine's "
                         f"{_bytes(machine_memory_bytes())}")
    if disk_bytes and folder is not None and disk_bytes > shutil.disk_usage(folder).free:
        raise ValueError(f"{what}: {size}, more than the {_bytes(shutil.disk_usage(folder).free)}"
                         f" free in {folder}")
    if t >= ANNOUNCE_S:
        print(f"afmsim: {what}: {size}", file=sys.stderr, flush=True)


def output_folder(path: str) -> Path:
    """The output folder, created now: a clear error before any work if it cannot be."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"output folder {p} is a file") from None
    except NotADirectoryError:
        raise ValueError(f"output folder {p} lies below a file") from None
    except OSError as e:
        raise ValueError(f"cannot create the output folder {p}: {e.strerror}") from None
    if not os.access(p, os.W_OK):
        raise ValueError(f"output folder {p} is not writable")
    return p


def output_file(path: str | Path) -> Path:
    """A file to be written (a recording, say): its folder created and writable, and the
    path not a folder, before any work."""
    p = Path(path)
    output_folder(str(p.parent) if str(p.parent) else ".")
    if p.is_dir():
        raise ValueError(f"{p} is a folder; give a file name")
    existed = p.exists()
    try:
        with open(p, "ab"):
            pass
    except OSError as e:
        raise ValueError(f"cannot write {p}: {e.strerror}") from None
    if not existed:
        p.unlink(missing_ok=True)
    return p
