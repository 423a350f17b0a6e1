"""The ``torchmpc`` command line.

Each sub-command is a small function ``add_<name>(subparsers)`` that declares its arguments and
names the function that runs it as ``"module:function"``; the module is imported only when that
sub-command runs, so ``torchmpc --help`` stays fast and a plant-only command never imports torch.
A runner takes the parsed ``argparse.Namespace`` and returns the process exit code:

====  ==========================================================================================
0     the command finished
1     a run-time failure: a plant, solver or controller error while the work ran
2     bad input, found before any work and with nothing written: an unknown command, experiment,
      controller, case, generator, line, bus or configuration key, a bad value (type, NaN or
      infinite, out of range), an output path that is a file or not writable, a resume folder
      that does not exist or conflicts with the flags
130   interrupted (Ctrl-C)
====  ==========================================================================================

Every sub-command follows it; the plant commands (``pflow``, ``simulate``, ``eig``, runners in
``envs``) map their errors with ``envs.errors.exit_code``. Malformed arguments exit 2 (argparse).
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


def add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="run the paper's four studies (eig, mppt, fault, cct) and the soak study, "
                                         "and write REPORT.md")
    p.add_argument("--quick", action="store_true", help="reduced studies for testing (labelled QUICK in the report)")
    p.add_argument("--out", default=None,
                   help="output folder (default: a new folder runs/reproduce/<UTC time>; "
                        "--out runs/reference refreshes the committed reference results)")
    p.add_argument("--only", metavar="LIST", help="comma-separated subset of eig,mppt,fault,cct,soak (the others "
                                                  "keep an earlier invocation's results in the same --out folder)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--workers", type=int, default=1,
                   help="parallel processes for the studies made of independent runs (soak; default 1); "
                        "the results do not depend on it")
    p.set_defaults(runner="trainers.reproduce:cli_reproduce")


def add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run an experiment (torchmpc list shows them), logging to TensorBoard")
    p.add_argument("experiment", help="experiment name, e.g. mppt")
    from .registry import controller_names

    p.add_argument("--controller", action="append", metavar="KIND",
                   help=f"{', '.join(controller_names())} (the registered controllers, trainers.registry) or all "
                        "(every one for the experiment's machines; repeatable; default: the experiment's)")
    p.add_argument("--case", help="built-in case (rps, cps, rps-farm) or a JSON file")
    p.add_argument("--duration", type=float, help="simulated time in s")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--logdir", help="root folder of the run folders (default runs)")
    p.add_argument("--config", metavar="FILE", help="configuration JSON (e.g. a run's config.json)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a configuration value, e.g. --set controller.eta=0.5 (repeatable)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue an interrupted run from its last checkpoint")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: fastest at these sizes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(runner="trainers.experiments:cli_run")


def add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="a sweep of an experiment's configuration on Ray Tune (extra 'sweep'), "
                                     "with early stopping; one table and TensorBoard's HParams view")
    p.add_argument("experiment", help="experiment name, e.g. mppt")
    p.add_argument("--param", action="append", default=[], metavar="PATH=SPEC",
                   help="a swept field: loguniform(a,b), uniform(a,b), choice(x,y,...), grid(x,y,...) or a value, "
                        "e.g. controller.eta=loguniform(1e3,1e6) (repeatable; trainers/README.md 'Sweeps')")
    p.add_argument("--samples", type=int, default=4, help="trials (for a grid: repetitions of it; default 4)")
    p.add_argument("--scheduler", default="asha", help="asha (early stopping, default) or fifo")
    p.add_argument("--metric", default="p_rmse", help="the metric the scheduler compares (default p_rmse)")
    p.add_argument("--mode", default="min", help="min (default) or max")
    p.add_argument("--max-concurrent", type=int, default=1, help="trials at a time (default 1)")
    p.add_argument("--address", help="a Ray cluster's address (default: a Ray instance on this machine)")
    p.add_argument("--controller", metavar="KIND", help="the controller of every trial (default: the experiment's)")
    p.add_argument("--case", help="built-in case (rps, cps, rps-farm) or a JSON file")
    p.add_argument("--duration", type=float, help="simulated time of each trial in s")
    p.add_argument("--seed", type=int, help="seed of the search and of every trial (default 0)")
    p.add_argument("--logdir", help="root folder; the sweep folder is <logdir>/sweeps/<stamp>_<experiment> "
                                    "(default runs)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a configuration value of every trial (repeatable)")
    p.add_argument("--report-every", type=float, default=1.0, help="simulated seconds between reports to the "
                   "scheduler (default 1)")
    p.add_argument("--grace-period", type=float, default=None, help="ASHA's grace period in simulated seconds "
                   "(default: a quarter of the duration)")
    p.set_defaults(runner="trainers.sweep:cli_sweep")


def add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="the speed benchmark: every figure of issue 9 beside its target")
    p.add_argument("--quick", action="store_true", help="seconds instead of minutes (a smoke test, not the measurement)")
    p.add_argument("--only", metavar="LIST", help="comma-separated sections: layer, controller, plant, loop, faults, "
                   "startup (default: all of them), learning (only when named)")
    p.add_argument("--peer-python", metavar="PATH", help="python of an environment with mpc.pytorch (numpy < 2) for "
                   "the layer's peer comparison; without it that row is skipped")
    p.add_argument("--backend", choices=("compiled", "torch"), help="controller backend, passed to the controller "
                   "configuration (default: the configuration's)")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per closed-loop run (default 2)")
    p.add_argument("--repeat", type=int, default=3, help="closed-loop runs per row, the best is shown (default 3)")
    p.set_defaults(runner="trainers.benchmarks:cli_bench")


def add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="import a MATPOWER case (.m), with PSS/E dynamic data (.dyr), as a case JSON")
    p.add_argument("file", help="MATPOWER case file (.m)")
    p.add_argument("--dyr", metavar="FILE", help="PSS/E .dyr file: GENROU, GENCLS, SEXS, STAB1, TGOV1 records")
    p.add_argument("--out", required=True, metavar="FILE", help="the case JSON to write")
    p.add_argument("--name", help="case name (default: the file's stem)")
    p.add_argument("--frequency", type=float, default=60.0, help="system frequency in Hz (default 60; MATPOWER "
                   "files do not state it)")
    p.add_argument("--ignore-saturation", action="store_true", help="drop GENROU saturation (our machine has none) "
                   "instead of refusing it")
    p.set_defaults(runner="envs.io:cli_import")


def add_list(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("list", help="list the experiments")
    p.set_defaults(runner="trainers.experiments:cli_list")


COMMANDS = [add_pflow, add_simulate, add_eig, add_import, add_reproduce]
COMMANDS += [add_run, add_sweep, add_list, add_bench]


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
