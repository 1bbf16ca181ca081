"""The FMU commands: fmu build."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def cmd_fmu(args: argparse.Namespace) -> int:
    """Pack the plant and controller FMUs (FMI 3.0 and 2.0 co-simulation)."""
    from afmsim import fmu

    if args.model is not None:
        raise ValueError("afmsim fmu build packs the built-in model; --model is not supported")
    from afmsim.cli import common

    common.output_folder(args.out)
    versions = [v if "." in v else f"{v}.0" for v in args.fmi]
    paths = fmu.build_all(args.out, models=args.which, fmi_versions=versions,
                          progress=lambda p: print(f"  {p}", file=sys.stderr))
    print(f"{len(paths)} FMUs in {args.out}")
    if set(args.which) == set(fmu.MODELS) and "2.0" in versions:
        fmi2 = {m: Path(args.out) / fmu.fmu_name(m, "2.0") for m in fmu.MODELS}
        print(f"the closed loop as an SSP: {fmu.build_ssp(args.out, fmi2)}")
        try:
            print(f"the closed loop as one FMU: {fmu.build_container(args.out, fmi2)}")
        except fmu.FMUBuildError as e:
            print(f"afmsim: note: no container FMU: {e}", file=sys.stderr)
    return 0


def add_parsers(sub) -> None:
    fm = sub.add_parser("fmu", help="co-simulation FMUs of the plant and the controller")
    fsub = fm.add_subparsers(dest="fmu_command", required=True)
    fb = fsub.add_parser("build", help="build self-contained FMI 3.0 and 2.0 co-simulation "
                                       "FMUs (libmujoco bundled), and with both FMI 2.0 "
                                       "FMUs the closed loop as an SSP and as one "
                                       "container FMU")
    fb.add_argument("--out", default="afmsim-out/fmu", help="output folder")
    fb.add_argument("--fmi", nargs="+", choices=("3", "2", "3.0", "2.0"), default=["3", "2"],
                    help="FMI versions (default: 3 2)")
    fb.add_argument("--which", nargs="+", choices=("plant", "controller"),
                    default=["plant", "controller"], help="FMUs to build (default: both)")
