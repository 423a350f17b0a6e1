"""Sweeps of an experiment's configuration on Ray Tune (``torchmpc sweep``, :func:`run_sweep`).

Ray Tune is the optional extra ``sweep`` (``pip install torchmpc[sweep]``); it is imported only
when a sweep runs. A sweep runs ``num_samples`` trials of one registered experiment
(``trainers.registry``); each trial is one run of it (``run_fn(cfg, RunOptions(...))``) with the
trial's values of the swept configuration fields, torch threads 1 and no progress bar, in its own
run folder ``<sweep folder>/<experiment>/<stamp>_<controller>_s<seed>/`` (the normal layout,
``trainers.logger.run_dir``, with its HParams entry). The sweep folder is
``<logdir>/sweeps/<stamp>_<experiment>/``; ``tensorboard --logdir <sweep folder>`` shows every
trial, and its HParams dashboard the trials side by side.

Parameter specs (``--param``; the keys of ``space``) name a configuration field by the dotted
path ``--set`` takes and its values:

==================================  ==============================================================
``controller.eta=loguniform(a,b)``   log-uniform between a and b (``tune.loguniform``; 0 < a < b)
``controller.alpha=uniform(a,b)``    uniform between a and b (``tune.uniform``; a < b)
``plant.slip0=choice(x,y,...)``      one of the values, drawn per trial (``tune.choice``)
``run.seed=grid(x,y,...)``           every value in turn (``tune.grid_search``; every grid
                                     point is run ``num_samples`` times)
``plant.wind=turbulent``             one value for every trial
==================================  ==============================================================

Values are JSON (numbers, ``true``, ``null``, quoted strings) or else plain strings.

Early stopping: every trial reports its running tracking errors (``trainers.loop.RUNNING_METRIC_KEYS``
and ``sim_time_s``) every ``report_every_s`` simulated seconds through ``RunOptions.on_report``;
with ``scheduler="asha"`` Tune's ASHA (time attribute ``sim_time_s``, ``max_t`` the run's
duration, ``grace_period_s``, reduction factor 2) stops the trials whose metric is behind. A
stopped trial ends its run cleanly at that sample (``trainers.loop.StopEpisode``): its
``status.json`` says ``stopped`` with reason ``"stopped by the scheduler"``, its logs, metrics and
a checkpoint are kept. The experiment's run function must pass ``RunOptions.on_report`` to
``trainers.experiments.run_controller`` (``mppt`` does).

Results: ``sweep.csv`` and ``sweep.md`` in the sweep folder, one row per trial (trial, the swept
values, the metric, status ``completed`` / ``stopped early`` / ``failed``, the run folder). Ray's
own records are in ``<sweep folder>/tune/``.

Where it runs: one machine by default (``ray.init(num_cpus=max_concurrent)``, no dashboard); a
Ray cluster by ``address`` (then torchmpc must be installed on its nodes and the sweep folder on
storage they share).
"""
from __future__ import annotations

import csv
import json
import math
import os
import re
import threading
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

__all__ = ["SweepSpecError", "ParamSpec", "parse_param", "parse_space", "run_sweep", "SweepResult", "cli_sweep",
           "SCHEDULERS", "STOPPED_REASON"]

SCHEDULERS = ("asha", "fifo")
#: the ``reason`` of a run that the scheduler stopped
STOPPED_REASON = "stopped by the scheduler"
_KINDS = ("loguniform", "uniform", "choice", "grid")


class SweepSpecError(ValueError):
    """A parameter spec or a sweep option is malformed; the message says what was expected."""


@dataclass(frozen=True)
class ParamSpec:
    """One swept field: ``path`` (dotted, as ``--set``), ``kind`` (loguniform, uniform, choice,
    grid or value) and its ``args``."""

    path: str
    kind: str
    args: tuple

    def tune_domain(self):
        """The Ray Tune search-space entry of this spec."""
        from ray import tune

        if self.kind == "loguniform":
            return tune.loguniform(*self.args)
        if self.kind == "uniform":
            return tune.uniform(*self.args)
        if self.kind == "choice":
            return tune.choice(list(self.args))
        if self.kind == "grid":
            return tune.grid_search(list(self.args))
        return self.args[0]

    def example(self):
        """One value the spec can take (used to check the field before any work)."""
        return self.args[0]


def _value(text: str):
    text = text.strip()
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_param(spec: str) -> ParamSpec:
    """``"path=kind(a,b,...)"`` or ``"path=value"`` (module docstring) as a :class:`ParamSpec`.

    Raises
    ------
    SweepSpecError
        No ``=``, an empty path, an unknown kind, the wrong number of bounds, bounds that are not
        finite numbers in order (log-uniform: positive), an empty list.
    """
    if not isinstance(spec, str) or "=" not in spec:
        raise SweepSpecError(f"parameter spec: expected PATH=SPEC, e.g. controller.eta=loguniform(1e3,1e6), "
                             f"got {spec!r}")
    path, _, rhs = spec.partition("=")
    path, rhs = path.strip(), rhs.strip()
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*", path):
        raise SweepSpecError(f"parameter spec {spec!r}: expected a dotted configuration path before '=', "
                             f"got {path!r}")
    m = re.fullmatch(r"([A-Za-z_]+)\((.*)\)", rhs, flags=re.S)
    if m is None:
        if not rhs:
            raise SweepSpecError(f"parameter spec {spec!r}: expected a value or one of "
                                 f"{', '.join(k + '(...)' for k in _KINDS)} after '='")
        return ParamSpec(path, "value", (_value(rhs),))
    kind, body = m.group(1), m.group(2)
    if kind not in _KINDS:
        raise SweepSpecError(f"parameter spec {spec!r}: unknown kind {kind!r}; expected one of {', '.join(_KINDS)}")
    args = tuple(_value(a) for a in body.split(",")) if body.strip() else ()
    if kind in ("choice", "grid"):
        if not args:
            raise SweepSpecError(f"parameter spec {spec!r}: {kind}(...) expected at least one value, got none")
        return ParamSpec(path, kind, args)
    ok = (len(args) == 2 and all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a)
                                 for a in args))
    if not ok or not args[0] < args[1] or (kind == "loguniform" and args[0] <= 0):
        need = "0 < low < high" if kind == "loguniform" else "low < high"
        raise SweepSpecError(f"parameter spec {spec!r}: {kind}(low,high) expected two finite numbers with {need}, "
                             f"got {body!r}")
    return ParamSpec(path, kind, (float(args[0]), float(args[1])))


def parse_space(space) -> tuple:
    """A sweep's parameters as :class:`ParamSpec` s: ``space`` is a sequence of spec strings or a
    mapping ``path -> spec`` (the part after ``=``, or a Ray Tune domain object as it is)."""
    if isinstance(space, Mapping):
        out = []
        for k, v in space.items():
            out.append(parse_param(f"{k}={v}") if isinstance(v, str) else ParamSpec(str(k), "domain", (v,)))
        specs = tuple(out)
    elif isinstance(space, (list, tuple)):
        specs = tuple(parse_param(s) for s in space)
    else:
        raise SweepSpecError(f"sweep space: expected a list of PATH=SPEC strings or a mapping, got {space!r}")
    if not specs:
        raise SweepSpecError("sweep space: expected at least one parameter, got none")
    paths = [s.path for s in specs]
    dup = sorted({p for p in paths if paths.count(p) > 1})
    if dup:
        raise SweepSpecError(f"sweep space: each field once, got {', '.join(dup)} more than once")
    return specs


def _domain(spec: ParamSpec):
    return spec.args[0] if spec.kind == "domain" else spec.tune_domain()


def _assignments(values: Mapping[str, Any]) -> list:
    return [f"{k}={json.dumps(v)}" for k, v in values.items()]


@dataclass
class SweepResult:
    """What :func:`run_sweep` returns: the sweep folder, its table rows and the two table files."""

    folder: Path
    rows: list = field(default_factory=list)
    csv_path: Optional[Path] = None
    md_path: Optional[Path] = None


def _trainable():
    """The Tune trainable of a trial (a class API trainable: its ``cleanup`` waits until the run
    has ended cleanly, which a function trainable's stop does not)."""
    from ray import tune

    class TorchmpcTrial(tune.Trainable):
        def setup(self, config, *, experiment, overrides, controllers, report_every_s, trials_dir):
            import torch

            torch.set_num_threads(1)
            self._queue: queue.Queue = queue.Queue()
            self._go = threading.Event()
            self._stop_asked = False
            self._first = True
            self._info: dict = {}
            self._trials_dir = Path(trials_dir)
            self._thread = threading.Thread(target=self._run, daemon=True,
                                            args=(experiment, list(overrides) + _assignments(config),
                                                  tuple(controllers), report_every_s))
            self._thread.start()

        def _run(self, experiment, overrides, controllers, report_every_s):
            from . import config as cfgmod
            from .experiments import RunOptions
            from .registry import get

            try:
                exp = get(experiment)
                cfg = cfgmod.apply_overrides(exp.config_cls(), overrides)
                recs = exp.run_fn(cfg, RunOptions(controllers=controllers, progress=False, on_report=self._report,
                                                  report_every_s=report_every_s))
                self._queue.put(("done", list(recs or [])))
            except BaseException as exc:  # noqa: BLE001 - handed to the trial's step
                self._queue.put(("error", exc))

        def _report(self, t, metrics):
            from .loop import StopEpisode

            self._queue.put(("report", {**metrics, "sim_time_s": float(t)}))
            self._go.wait()
            self._go.clear()
            if self._stop_asked:
                raise StopEpisode(STOPPED_REASON)

        def step(self):
            if not self._first:
                self._go.set()
            self._first = False
            kind, payload = self._queue.get()
            if kind == "report":
                return payload
            if kind == "error":
                self._info = {"error": f"{type(payload).__name__}: {payload}"}
                raise payload
            rec = payload[0]
            self._info = {"run_dir": str(rec.run_dir)}
            return {**{k: rec.metrics.get(k) for k in ("p_rmse", "q_rmse", "p_max_abs_err", "q_max_abs_err")},
                    "sim_time_s": float(rec.metrics.get("duration_s") or 0.0), "done": True}

        def cleanup(self):
            self._stop_asked = True
            self._go.set()
            self._thread.join()
            while not self._queue.empty():
                kind, payload = self._queue.get()
                if kind == "done" and payload:
                    self._info = {"run_dir": str(payload[0].run_dir)}
                elif kind == "error":
                    self._info = {"error": f"{type(payload).__name__}: {payload}"}
            (self._trials_dir / f"{self.trial_id}.json").write_text(json.dumps(self._info) + "\n")

    return TorchmpcTrial


def run_sweep(experiment: str, space, *, num_samples: int = 1, scheduler: str = "asha", metric: str = "p_rmse",
              mode: str = "min", max_concurrent: int = 1, address: Optional[str] = None, logdir: str = "runs",
              seed: int = 0, overrides: Sequence[str] = (), controller: Optional[str] = None,
              report_every_s: float = 1.0, grace_period_s: Optional[float] = None) -> SweepResult:
    """Run a sweep of ``experiment`` on Ray Tune (module docstring) and gather its table.

    Parameters
    ----------
    experiment : str
        A registered experiment (``torchmpc list``).
    space : list of str or mapping
        The swept fields (:func:`parse_space`).
    num_samples : int
        Trials (for a grid: repetitions of the grid).
    scheduler : str
        ``asha`` (early stopping on ``metric``) or ``fifo`` (every trial to its end).
    metric, mode : str
        The reported metric (``trainers.loop.RUNNING_METRIC_KEYS``) and ``min`` or ``max``.
    max_concurrent : int
        Trials at a time (and the CPUs Ray is given on one machine).
    address : str, optional
        A Ray cluster (``ray.init(address)``); None: a Ray instance on this machine.
    logdir : str
        Root of the sweep folder ``<logdir>/sweeps/<stamp>_<experiment>/``.
    seed : int
        Seed of the search (the drawn values) and ``--seed`` of every trial's run.
    overrides : sequence of str
        ``key=value`` settings of every trial (as ``--set``).
    controller : str, optional
        The controller of every trial (``--controller``; one); None: the experiment's default.
    report_every_s : float
        Simulated seconds between reports to Tune.
    grace_period_s : float, optional
        ASHA's grace period in simulated seconds (None: a quarter of the run's duration).

    Raises
    ------
    SweepSpecError
        A bad spec or option. The experiment's own checks (``validate``) run on the first value
        of every spec before any work: ``trainers.config.ConfigError`` (a ValueError) for an
        unknown field, the experiment's errors for bad values.
    """
    from . import config as cfgmod
    from .experiments import RunOptions
    from .registry import get

    specs = parse_space(space)
    if scheduler not in SCHEDULERS:
        raise SweepSpecError(f"scheduler: expected one of {', '.join(SCHEDULERS)}, got {scheduler!r}")
    if mode not in ("min", "max"):
        raise SweepSpecError(f"mode: expected min or max, got {mode!r}")
    from .loop import RUNNING_METRIC_KEYS

    if metric not in RUNNING_METRIC_KEYS:
        raise SweepSpecError(f"metric: expected one of {', '.join(RUNNING_METRIC_KEYS)}, got {metric!r}")
    for name, v in (("num_samples", num_samples), ("max_concurrent", max_concurrent)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise SweepSpecError(f"{name}: expected a positive integer, got {v!r}")
    if not (isinstance(report_every_s, (int, float)) and math.isfinite(report_every_s) and report_every_s > 0):
        raise SweepSpecError(f"report_every_s: expected positive simulated seconds, got {report_every_s!r}")
    exp = get(experiment)
    base = cfgmod.apply_overrides(exp.config_cls(), list(overrides) + [f"run.seed={int(seed)}"])
    fixed = [s for s in specs if s.kind != "domain"]
    probe = cfgmod.apply_overrides(base, _assignments({s.path: s.example() for s in fixed}))
    controllers = (controller,) if controller else ()
    exp.validate(probe, RunOptions(controllers=controllers))
    duration = float(getattr(getattr(probe, "plant", probe), "duration"))
    grace = duration / 4 if grace_period_s is None else float(grace_period_s)
    if not (math.isfinite(grace) and 0 < grace <= duration):
        raise SweepSpecError(f"grace_period_s: expected seconds in (0, {duration:g}], got {grace_period_s!r}")

    import ray
    from ray import tune

    first = Path(logdir).resolve() / "sweeps" / f"{time.strftime('%Y%m%d-%H%M%S')}_{experiment}"
    first.parent.mkdir(parents=True, exist_ok=True)
    folder, k = first, 1
    while True:
        try:
            folder.mkdir()
            break
        except FileExistsError:
            k += 1
            folder = first.with_name(f"{first.name}-{k}")
    trials_dir = folder / "trials"
    trials_dir.mkdir()
    run_overrides = list(overrides) + [f"run.seed={int(seed)}", f"run.logdir={json.dumps(str(folder))}"]
    started = False
    if not ray.is_initialized():
        root = str(Path(__file__).resolve().parent.parent)
        env = {"PYTHONPATH": os.pathsep.join([root] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH")
                                                        else []))}
        if address is None:
            ray.init(num_cpus=max_concurrent, include_dashboard=False, runtime_env={"env_vars": env},
                     logging_level="WARNING", log_to_driver=False)
        else:
            ray.init(address=address, logging_level="WARNING")
        started = True
    # Tune's JSON and CSV records, not its TensorBoard ones: the sweep folder's events are the runs'
    saved_env = os.environ.get("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS")
    os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = "1"
    try:
        from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

        sched = None
        if scheduler == "asha":
            sched = tune.schedulers.ASHAScheduler(time_attr="sim_time_s", max_t=duration, grace_period=grace,
                                                  reduction_factor=2)
        trainable = tune.with_parameters(_trainable(), experiment=experiment, overrides=run_overrides,
                                         controllers=controllers, report_every_s=float(report_every_s),
                                         trials_dir=str(trials_dir))
        tuner = tune.Tuner(
            tune.with_resources(trainable, {"cpu": 1}),
            param_space={s.path: _domain(s) for s in specs},
            tune_config=tune.TuneConfig(metric=metric, mode=mode, num_samples=num_samples, scheduler=sched,
                                        search_alg=tune.search.BasicVariantGenerator(
                                            random_state=int(seed), max_concurrent=max_concurrent)),
            run_config=tune.RunConfig(name="tune", storage_path=str(folder), verbose=0,
                                      callbacks=[JsonLoggerCallback(), CSVLoggerCallback()],
                                      checkpoint_config=tune.CheckpointConfig(checkpoint_at_end=False)),
        )
        grid = tuner.fit()
    finally:
        if saved_env is None:
            os.environ.pop("TUNE_DISABLE_AUTO_CALLBACK_LOGGERS", None)
        else:
            os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = saved_env
        if started:
            ray.shutdown()
    rows = []
    for i, res in enumerate(grid):
        tid = res.metrics.get("trial_id") if res.metrics else None
        info_path = trials_dir / f"{tid}.json"
        info = json.loads(info_path.read_text()) if tid and info_path.exists() else {}
        run = info.get("run_dir")
        status = "failed"
        value = None
        if run:
            from .logger import read_status

            st = read_status(run)
            status = {"stopped": "stopped early"}.get(st["status"], st["status"])
            mpath = Path(run) / "metrics.json"
            if mpath.exists():
                value = json.loads(mpath.read_text()).get(metric)
        rows.append({"trial": tid or f"#{i}", **{s.path: (res.config or {}).get(s.path) for s in specs},
                     metric: value, "status": status,
                     "run_folder": os.path.relpath(run, folder) if run else info.get("error", "")})
    rows.sort(key=lambda r: str(r["trial"]))
    res = SweepResult(folder, rows)
    res.csv_path, res.md_path = _write_tables(folder, rows)
    return res


def _write_tables(folder: Path, rows: list) -> tuple:
    cols = list(rows[0]) if rows else ["trial", "status", "run_folder"]
    csv_path = folder / "sweep.csv"
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)

    def fmt(v):
        return "-" if v is None else format(v, ".4g") if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    lines += ["", f"tensorboard --logdir {folder}"]
    md_path = folder / "sweep.md"
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


def cli_sweep(args) -> int:
    """``torchmpc sweep``: exit 0 the sweep finished (its table printed), 2 bad input (before any
    work), 1 a run-time failure, 130 interrupted."""
    import sys

    from .experiments import cli_overrides
    from .registry import get

    try:
        exp = get(args.experiment)
        cfg = exp.config_cls()
        over = cli_overrides(cfg, args) + list(args.set or [])
        specs = parse_space(list(args.param or []))
    except (ValueError, KeyError, TypeError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"torchmpc sweep {args.experiment}: {type(exc).__name__}: {msg}", file=sys.stderr)
        return 2
    try:
        import ray  # noqa: F401
    except ImportError:
        print("torchmpc sweep: Ray Tune is not installed (pip install 'torchmpc[sweep]')", file=sys.stderr)
        return 2
    seed = 0 if args.seed is None else int(args.seed)
    try:
        res = run_sweep(args.experiment, [f"{s.path}={_spec_text(s)}" for s in specs], num_samples=args.samples,
                        scheduler=args.scheduler, metric=args.metric, mode=args.mode,
                        max_concurrent=args.max_concurrent, address=args.address, logdir=args.logdir or "runs",
                        seed=seed, overrides=[o for o in over if not o.startswith(("run.seed=", "run.logdir="))],
                        controller=args.controller, report_every_s=args.report_every,
                        grace_period_s=args.grace_period)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, KeyError, TypeError, OSError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"torchmpc sweep {args.experiment}: {type(exc).__name__}: {msg}", file=sys.stderr)
        return 2
    print(res.md_path.read_text())
    return 1 if any(r["status"] == "failed" for r in res.rows) else 0


def _spec_text(s: ParamSpec) -> str:
    if s.kind == "value":
        return json.dumps(s.args[0])
    return f"{s.kind}({','.join(json.dumps(a) for a in s.args)})"
