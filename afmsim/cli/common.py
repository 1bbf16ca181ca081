"""What several commands share: design, tip and sample options, and how they print."""

from __future__ import annotations

import argparse
import functools
import importlib.metadata
import math
import os
import shutil
import sys
import textwrap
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


#: the q filter's kind and order when not given (an order given with fir has no effect)
Q_KIND, Q_ORDER = "fir", 4


def add_design_args(p: argparse.ArgumentParser) -> None:
    """The controller design options shared by track, scan and tune."""
    g = p.add_argument_group("controller design")
    g.add_argument("--pi", choices=("performance", "conservative"), default="performance",
                   help="PI rule: performance (least mean |e| on a 1 Hz square wave with "
                        "gain margin >= 2, phase margin >= 45 deg; default) or conservative "
                        "(integral crossover 15 Hz)")
    g.add_argument("--q", dest="q_kind", choices=("fir", "allpole", "butterworth"),
                   default=Q_KIND, help="q filter: fir (linear phase, delay exactly nq; "
                   "default), allpole (the paper's form) or butterworth")
    g.add_argument("--q-order", type=int, default=Q_ORDER, help="poles of an allpole/butterworth q "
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


def add_tip_args(p: argparse.ArgumentParser, model: bool = True) -> None:
    """The probe options of a command that builds a plant: the model file (where the
    command takes one), every probe parameter (--probe KEY=VALUE, each key listed in the
    command's help with its unit and the model's value) and the tip's shape and size."""
    g = p.add_argument_group("probe (every parameter of the table below: --probe KEY=VALUE)")
    if model:
        g.add_argument("--model", dest="model_after", default=None, metavar="MJCF",
                       help="MJCF of the plant (default: the built-in one); also accepted "
                            "before the command")
    g.add_argument("--instrument", default="ideal", metavar="ideal|lab|FILE.json",
                   help="the instrument's imperfections (afmsim.instrument): ideal (default: "
                        "none), lab (a P-517-class stage, optical-lever detector, 16-bit "
                        "converters) or a JSON file of its fields; afmsim info --instrument "
                        "NAME lists them")
    g.add_argument("--probe", action="append", default=[], metavar="KEY=VALUE",
                   help="set one probe parameter (repeatable), e.g. --probe force_model=hertz "
                        "--probe k=40 --probe q=300 (the cantilever's Q; --q is the q "
                        "filter's kind)")
    g.add_argument("--fidelity", choices=("full", "averaged"), default=None,
                   help="full (every cantilever cycle, the default) or averaged (the first "
                        "mode's envelope, with full resolution where averaging fails; "
                        "docs/physics.md)")
    g.add_argument("--tip-shape", choices=("cone", "sphere"), default=None,
                   help="cone (capped by the apex sphere, tangent to it) or sphere (the apex "
                        "sphere alone); default: the model's (cone)")
    g.add_argument("--cone-angle", type=float, default=None, metavar="DEG",
                   help="the cone's half-angle, degrees, in (0, 90) (default: the model's)")
    g.add_argument("--tip-radius", type=float, default=None, metavar="M",
                   help="the apex sphere's radius, m, > 0 and at most the sample "
                        "heightfield's longer side's half (default: the model's)")
    p.formatter_class = argparse.RawDescriptionHelpFormatter  # the table as laid out
    p.epilog = probe_table()


@functools.cache  # one table for the seven commands' parsers
def probe_table() -> str:
    """The probe's parameters (afmsim.parameters.PROBE_KEYS) with unit and the built-in
    model's value, for --help."""
    from afmsim.parameters import PROBE_KEYS
    from afmsim.plant import probe_defaults

    model = probe_defaults()
    rows = []
    for key, (unit, text, _) in PROBE_KEYS.items():
        lines = textwrap.wrap(text, 40) or [""]
        rows.append(f"  {key:28s} {unit or '-':10s} {model.get(key, '(plugin)'):>19s}  "
                    f"{lines[0]}")
        rows += [f"{'':63s}{line}" for line in lines[1:]]
    return "\n".join(["probe parameters (--probe KEY=VALUE; VALUE in the unit shown; "
                      "lists space-separated, quoted):",
                      f"  {'key':28s} {'unit':10s} {'built-in model':>19s}  meaning", *rows])


def _probe_settings(args: argparse.Namespace) -> list[tuple[str, object, str]]:
    """(key, value, the option as typed) of each probe parameter the options set."""
    out: list[tuple[str, object, str]] = []
    for item in getattr(args, "probe", None) or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--probe {item!r}: give KEY=VALUE (the keys: afmsim "
                             f"{args.command} --help)")
        out.append((key.strip(), value.strip(), f"--probe {item}"))
    if getattr(args, "fidelity", None) is not None:
        out.append(("fidelity", args.fidelity, f"--fidelity {args.fidelity}"))
    if getattr(args, "tip_shape", None) is not None:
        out.append(("tip_shape", args.tip_shape, f"--tip-shape {args.tip_shape}"))
    if getattr(args, "cone_angle", None) is not None:
        deg = args.cone_angle
        if not (math.isfinite(deg) and 0 < deg < 90):
            raise ValueError(f"--cone-angle {deg!r} deg must be in (0, 90)")
        out.append(("cone_half_angle", math.radians(deg), f"--cone-angle {deg:g}"))
    if getattr(args, "tip_radius", None) is not None:
        out.append(("tip_radius", args.tip_radius, f"--tip-radius {args.tip_radius:g}"))
    return out


def probe_overrides(args: argparse.Namespace) -> dict:
    """The probe configuration the options ask for (afmsim.Plant's probe=), each value
    checked against PROBE_KEYS' limits; a refusal names the option as typed."""
    from afmsim.parameters import ProbeParameterError, validate_probe_config

    out: dict = {}
    typed: dict[str, str] = {}
    for key, value, option in _probe_settings(args):
        if key in typed:
            raise ValueError(f"{option}: {key} is already set by {typed[key]}")
        try:
            validate_probe_config({key: value})
        except ProbeParameterError as e:
            raise ValueError(f"{option}: {e.reason}") from None
        except ValueError as e:  # an unknown key
            raise ValueError(f"{option}: {e}") from None
        out[key], typed[key] = value, option
    if "cone_half_angle" in out and out.get("tip_shape") == "sphere":
        raise ValueError(f"{typed['cone_half_angle']} applies to the cone; the tip is a "
                         f"sphere ({typed['tip_shape']})")
    return out


def instrument(args: argparse.Namespace):
    """The instrument --instrument names (afmsim.instrument.load); a refusal names the
    option as typed."""
    from afmsim import instrument as presets

    typed = getattr(args, "instrument", None) or "ideal"
    try:
        return presets.load(typed)
    except ValueError as e:
        raise ValueError(f"--instrument {typed}: {e}") from None


def plant_kwargs(args: argparse.Namespace) -> dict:
    """afmsim.Plant's probe= and instrument= from the options."""
    return {"probe": probe_overrides(args), "instrument": instrument(args)}


def probe_error(args: argparse.Namespace, e: ValueError) -> str:
    """A probe parameter the plant refused (afmsim.parameters.ProbeParameterError), named by
    the option that set it (the model's own value: by the model)."""
    for key, _, option in _probe_settings(args):
        if key == e.probe_key:
            return f"{option}: {e.reason}"
    return f"the model's {e.probe_key} {e.value}: {e.reason}"


def settle_model(args: argparse.Namespace) -> None:
    """--model before the command or after it (once) into args.model."""
    after = getattr(args, "model_after", None)
    if after is not None:
        if args.model is not None and args.model != after:
            raise ValueError(f"--model given twice ({args.model} and {after}); give one")
        args.model = after


#: commands whose plant is not built from --model
_BUILT_IN_ONLY = {"stagefit": "fits a stage of its own", "reproduce": "runs the built-in model"}


def check_effective_options(args: argparse.Namespace) -> None:
    """Refuse, in one line saying why, an option that would have no effect on this run."""
    if args.model is not None and args.command in _BUILT_IN_ONLY:
        raise ValueError(f"--model has no effect: afmsim {args.command} "
                         f"{_BUILT_IN_ONLY[args.command]}")
    # (--compare refuses --spawn itself, whatever the display: it records two scans)
    if getattr(args, "spawn", False) and not getattr(args, "compare", False):
        if getattr(args, "rrd", None) in (None, "none"):
            raise ValueError("--spawn shows the recording, and this run writes none "
                             f"(--rrd {args.rrd or 'not given'})")
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                     or os.environ.get("WAYLAND_DISPLAY")):
            raise ValueError("--spawn opens a viewer window, and there is no display "
                             "(DISPLAY and WAYLAND_DISPLAY are unset)")
    if getattr(args, "q_kind", None) == "fir" and args.q_order != Q_ORDER:
        raise ValueError(f"--q-order {args.q_order} sets the poles of an allpole or "
                         "butterworth q; the fir q (--q fir, the default) has none")
    if args.command == "scan" and args.controller == "pi" and not args.compare:
        rc_only = [f for f, v in (("--nq", args.nq), ("--nb", args.nb),
                                  ("--q-cutoff", args.q_cutoff)) if v is not None]
        if rc_only:
            raise ValueError(f"{', '.join(rc_only)}: no effect with --controller pi (options "
                             "of the repetitive add-on, which it leaves out)")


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
    if p.exists() and not p.is_file():  # /dev/full, a pipe: what is written there is lost
        raise ValueError(f"{p} is not a regular file (a device or a pipe); give a file name")
    existed = p.exists()
    try:
        with open(p, "ab"):
            pass
    except OSError as e:
        raise ValueError(f"cannot write {p}: {e.strerror}") from None
    if not existed:
        p.unlink(missing_ok=True)
    return p
