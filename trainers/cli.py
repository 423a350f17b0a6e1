"""The ``torchmpc`` command line.

Each sub-command is a small function ``add_<name>(subparsers)`` that declares its arguments and
names the function that runs it as ``"module:function"``; the module is imported only when that
sub-command runs, so ``torchmpc --help`` stays fast and a plant-only command never imports torch.
A runner takes the parsed ``argparse.Namespace`` and returns the process exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from torchmpc import __version__


def add_pflow(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pflow", help="solve the power flow of a case and print the bus table")
    p.add_argument("--case", default="rps", help="built-in case name (rps, cps, rps-farm) or a JSON file")
    p.add_argument("--json", metavar="FILE", help="also write the solution as JSON")
    p.set_defaults(runner="envs.powerflow:cli_pflow")


def add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="time-domain simulation with the built-in controls")
    p.add_argument("--case", default="rps", help="built-in case name (rps, cps, rps-farm) or a JSON file")
    p.add_argument("--fault", metavar="LINE", help="three-phase fault on this named line (mid-line by default)")
    p.add_argument("--fault-bus", metavar="BUS", help="three-phase fault at this named bus instead of a line")
    p.add_argument("--fault-location", type=float, default=0.5, help="fraction of the line from its from-bus (default 0.5)")
    p.add_argument("--fault-resistance", type=float, default=0.0, help="fault resistance in pu on 100 MVA (default 0)")
    p.add_argument("--fault-start", type=float, default=0.1, help="fault-on time in s (default 0.1)")
    p.add_argument("--clear", type=float, default=0.1, help="fault duration in s (default 0.1)")
    p.add_argument("--duration", type=float, default=5.0, help="simulated time in s (default 5)")
    p.add_argument("--dt", type=float, default=None, help="integration step in s (default: the plant's)")
    p.add_argument("--slip", type=float, default=None, help="start the DFIGs at this slip (solves for the wind speed)")
    p.add_argument("--out", metavar="DIR", help="write summary.json and trajectory.npz here")
    p.set_defaults(runner="envs.simulate:cli_simulate")


def add_eig(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eig", help="small-signal eigenvalues, damping ratios and the dominant mode")
    p.add_argument("--case", default="rps", help="built-in case name (rps, cps, rps-farm) or a JSON file")
    p.add_argument("--slip", type=float, default=None, help="DFIG operating slip (default: the case dispatch)")
    p.add_argument("--json", metavar="FILE", help="write eigenvalues ([re, im] pairs), damping ratios and the dominant mode")
    p.set_defaults(runner="envs.modal:cli_eig")


COMMANDS = [add_pflow, add_simulate, add_eig]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchmpc",
        description="ADM-MPC for DFIG wind farms: plant studies, online-adaptation experiments, tests.",
    )
    parser.add_argument("--version", action="version", version=f"torchmpc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "runner", None) is None:
        parser.print_help()
        return 2
    module_name, func_name = args.runner.split(":")
    runner = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(runner(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
