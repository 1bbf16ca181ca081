"""Command line: argument parsing and printing only; the physics lives elsewhere.

One module per command group: probe (info, tap), stage (sysid, stagefit, track),
scanning (scan, tune, reproduce), fmu and bench; common holds the options they share.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

from afmsim.cli import bench, common, fmu, probe, scanning, stage

COMMANDS = {"info": probe.cmd_info, "tap": probe.cmd_tap, "sysid": stage.cmd_sysid,
            "stagefit": stage.cmd_stagefit, "track": stage.cmd_track,
            "scan": scanning.cmd_scan, "tune": scanning.cmd_tune,
            "reproduce": scanning.cmd_reproduce, "fmu": fmu.cmd_fmu,
            "bench": bench.cmd_bench}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afmsim",
        description="Physics-based tapping-mode AFM simulator for z-axis controller design.",
    )
    p.add_argument("--model", default=None, metavar="MJCF",
                   help="MJCF of the plant (default: the built-in one); also accepted after "
                        "the command")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (probe, stage, scanning, fmu, bench):
        group.add_parsers(sub)
    return p


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"afmsim: warning: {message}", file=sys.stderr)


class _Stdout:
    """sys.stdout that outlives its reader: once the pipe is closed (afmsim scan | head -1)
    what is printed goes nowhere and the command goes on to write its results on disk.
    Everything else is the stream's."""

    def __init__(self, stream) -> None:
        self._stream, self._gone = stream, False

    def write(self, text: str) -> int:
        if not self._gone:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._drop()
        return len(text)

    def flush(self) -> None:
        if not self._gone:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._drop()

    def _drop(self) -> None:
        # what the stream still holds, and Python's flush at exit, go to /dev/null
        self._gone = True
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, self._stream.fileno())
        os.close(devnull)

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def main(argv: list[str] | None = None) -> int:
    """Run one command; errors end in one line on stderr (exit status 2), Ctrl-C in one
    line saying what was kept (130); a closed stdout is left quietly, the command going
    on to its end (its results on disk complete)."""
    common.kept.clear()
    stdout = sys.stdout
    sys.stdout = _Stdout(stdout)
    try:
        try:  # the parsers' help reads the built-in model (an install without it: one line)
            parser = build_parser()
        except (OSError, RuntimeError, ValueError) as e:
            print(f"afmsim: error: {e}", file=sys.stderr)
            return 2
        return _run(parser.parse_args(argv))
    finally:
        sys.stdout = stdout


def _run(args: argparse.Namespace) -> int:
    from afmsim.fmu import FMUBuildError

    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        try:
            common.settle_model(args)
            common.check_effective_options(args)  # before any work
            return COMMANDS[args.command](args)
        except KeyboardInterrupt:
            kept = "; ".join(common.kept) if common.kept else "nothing was written yet"
            print(f"\nafmsim: interrupted; {kept}", file=sys.stderr)
            return 130
        except BrokenPipeError:
            # the reader went away (afmsim info | head): stop without a word
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            return 0
        except OSError as e:
            where = f" {e.filename}" if e.filename else ""
            print(f"afmsim: error: cannot use{where}: {e.strerror or e}", file=sys.stderr)
            return 2
        except (ValueError, FMUBuildError, RuntimeError, FloatingPointError) as e:
            # a probe parameter the plant refused: named by the option that set it
            why = common.probe_error(args, e) if hasattr(e, "probe_key") else e
            print(f"afmsim: error: {why}", file=sys.stderr)
            return 2
