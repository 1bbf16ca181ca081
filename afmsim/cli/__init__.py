"""Command line: argument parsing and printing only; the physics lives elsewhere.

One module per command group: probe (info, tap), stage (sysid, stagefit, track),
scanning (scan, tune, reproduce) and fmu; common holds the options they share.
"""

from __future__ import annotations

import argparse
import sys
import warnings

from afmsim.cli import fmu, probe, scanning, stage

COMMANDS = {"info": probe.cmd_info, "tap": probe.cmd_tap, "sysid": stage.cmd_sysid,
            "stagefit": stage.cmd_stagefit, "track": stage.cmd_track,
            "scan": scanning.cmd_scan, "tune": scanning.cmd_tune,
            "reproduce": scanning.cmd_reproduce, "fmu": fmu.cmd_fmu}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="afmsim",
        description="Physics-based tapping-mode AFM simulator for z-axis controller design.",
    )
    p.add_argument("--model", default=None, help="MJCF of the plant (default: the built-in one)")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (probe, stage, scanning, fmu):
        group.add_parsers(sub)
    return p


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"afmsim: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    from afmsim.fmu import FMUBuildError

    args = build_parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.showwarning = _one_line_warning
        try:
            return COMMANDS[args.command](args)
        except (ValueError, FileNotFoundError, FMUBuildError) as e:
            print(f"afmsim: error: {e}", file=sys.stderr)
            return 2
