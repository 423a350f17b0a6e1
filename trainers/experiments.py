"""Experiment registry and the shared run infrastructure of the closed-loop experiments.

Registry
--------
``@register_study(name, description, config_cls, validate)`` on the run function (or
``register(name, description, config_cls, run_fn, validate)``) adds an experiment; ``get(name)``,
``names()`` and ``describe()`` read the registry (``torchmpc list``); all of them are
``trainers.registry``'s, which finds the studies (every module of ``trainers.studies``).

``config_cls`` is a frozen dataclass with defaults (``trainers.config`` loads it from JSON and
applies ``--set`` overrides). ``run_fn(cfg, opts) -> list[RunRecord]`` runs it, where ``opts`` is
a :class:`RunOptions` (controllers from ``--controller``, ``resume`` from ``--resume``, whether to
show a progress bar). ``validate(cfg, opts) -> cfg`` checks everything the run will use before any
work and writes nothing (``trainers.validation``): the command line calls it before the run (exit
2 on a failure) and ``run_fn`` calls it first, so the Python API gets the same checks. The command line maps ``--case``, ``--duration``, ``--seed``, ``--logdir``
onto the config fields ``plant.case`` / ``case``, ``plant.duration`` / ``duration``,
``run.seed`` / ``seed`` and ``run.logdir`` / ``logdir``, whichever exists; ``--seed`` also sets
``controller.seed`` (the initial parameters of the ADM network) where the configuration has it,
so one seed fixes everything random in a run (the paper wind profile itself is deterministic).

Run infrastructure
------------------
:class:`RunOptions` and :class:`RunRecord` (what a run function gets and returns), the
configuration sections :class:`PlantConfig`, :class:`RunConfig` and :class:`TuningConfig`, the
env of a run (:func:`build_env`), the learning-rate tuning (:func:`tune_rate`) and one logged,
checkpointed closed-loop run (:func:`run_controller`). The ``mppt`` experiment
(``trainers.studies.mppt``) and the soak study run through them; ``cli_run`` and ``cli_list``
are ``torchmpc run`` and ``torchmpc list``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np

from .config import FloatOrInf
from .controller_factory import ControllerSettings
from .registry import (Experiment, UnknownExperimentError, describe, get, load_studies, names, register,
                       register_study)

if TYPE_CHECKING:   # the configuration a closed-loop run takes: sections plant, controller, run, tuning
    from .studies.mppt import MPPTConfig

__all__ = ["Experiment", "RunOptions", "RunRecord", "register", "register_study", "get", "names", "describe",
           "load_studies", "PlantConfig", "RunConfig", "TuningConfig", "UnknownExperimentError",
           "build_env", "case_with_frt", "run_controller", "check_resume", "cli_overrides"]


@dataclass(frozen=True)
class RunOptions:
    """What the command line passes to a run function besides the configuration.

    Attributes
    ----------
    controllers : tuple of str
        Controllers to run (``--controller``; ``all`` expanded by the experiment). Empty: the
        experiment's default.
    resume : str or None
        A run folder (or checkpoint file) to resume (``--resume``).
    progress : bool or None
        Progress bar on/off (None: only when standard error is a terminal).
    on_report : callable or None
        ``on_report(t, metrics)`` with the running tracking errors every ``report_every_s``
        simulated seconds of each closed-loop run (``trainers.loop.run_episode``); it may raise
        ``trainers.loop.StopEpisode`` to end the run early (status ``stopped``). ``trainers.sweep``
        reports to Ray Tune through it.
    report_every_s : float
        Simulated seconds between ``on_report`` calls.
    """

    controllers: tuple = ()
    resume: Optional[str] = None
    progress: Optional[bool] = None
    on_report: Optional[Callable] = None
    report_every_s: float = 1.0


@dataclass
class RunRecord:
    """One finished run for the summary table: controller, folder, headline metrics, the
    decimated history of the run (``trainers.loop.EpisodeResult.history``; empty when the
    experiment does not keep it), and a study's own summary (its markdown table; ``torchmpc run``
    prints it instead of the closed-loop table when given)."""

    controller: str
    run_dir: Optional[Path]
    metrics: dict = field(default_factory=dict)
    history: dict = field(default_factory=dict)
    summary: str = ""


# ============================================================================ configuration
@dataclass(frozen=True)
class PlantConfig:
    """The plant side of a run.

    Attributes
    ----------
    case : str
        Built-in case (``rps``, ``cps``, ``rps-farm``) or a JSON file.
    duration : float
        Simulated time, s.
    control_dt : float
        Control sample time, s (``trainers.studies.mppt`` for the choice of 10 ms in ``mppt``).
    dt : float or None
        Plant integration step, s (None: the plant's default, checked against its fastest mode).
    wind : str
        ``paper`` (the Table 1 profile), ``constant`` or ``turbulent`` (seeded Kaimal).
    slip0 : float or None
        Initial DFIG slip; None: the first plateau of the paper profile (``wind=paper``) or the
        case dispatch.
    frt : bool
        Every DFIG's fault ride-through in force (``envs.frt``: crowbar, chopper, converter
        limits, rotor voltage limited by Vdc; :func:`case_with_frt`), the same for every
        controller: a real DFIG always has its protection (``trainers/tuning.md``). False: the
        case's own ``frt`` block (off in the built-in cases).
    """

    case: str = "rps"
    duration: float = 600.0
    control_dt: float = 0.01
    dt: Optional[float] = None
    wind: str = "paper"
    slip0: Optional[float] = None
    frt: bool = True

    def __post_init__(self):
        if self.wind not in ("paper", "constant", "turbulent"):
            raise ValueError(f"plant.wind: expected paper, constant or turbulent, got {self.wind!r}")
        if not (self.duration > 0 and self.control_dt > 0):
            raise ValueError(f"plant.duration and plant.control_dt: expected positive seconds, got "
                             f"{self.duration!r} and {self.control_dt!r}")


@dataclass(frozen=True)
class RunConfig:
    """Run bookkeeping.

    Attributes
    ----------
    seed : int
        Seed of every random draw of the episode (turbulent wind) and of the network.
    logdir : str
        Root of the run folders.
    checkpoint_every_s : float
        Simulated seconds between checkpoints (0: only on Ctrl-C).
    log_every : int
        Logging period in control samples.
    tensorboard : bool
        Write TensorBoard events.
    figures : bool
        Add the end-of-run figure (needs matplotlib, the ``plot`` extra).
    """

    seed: int = 0
    logdir: str = "runs"
    checkpoint_every_s: FloatOrInf = 30.0
    log_every: int = 10
    tensorboard: bool = True
    figures: bool = True


@dataclass(frozen=True)
class TuningConfig:
    """The documented rate-tuning procedure (README "Running experiments").

    Attributes
    ----------
    enabled : bool
        Tune the ADM learning rate ``eta`` before the run when ``controller.eta`` is not given
        (None). A given ``controller.eta`` is used as it is and the tuning is skipped (``tuning.json``
        says so); with ``enabled`` false and no ``controller.eta``,
        ``trainers.controller_factory.DEFAULT_ETA``.
    target : float
        Wanted median of ``||dw||_1`` of one update (fraction of the unit weight sum).
    seconds : float
        Length of the calibration episode (turbulent wind at the start slip, fixed seed), s.
    seed : int
        Seed of the calibration episode's wind.
    """

    enabled: bool = True
    target: float = 0.02
    seconds: float = 2.0
    seed: int = 12345


# ============================================================================ building blocks
def _setpoint_slips() -> list:
    """The slips at which the MPPT characteristic gives the Table 1 set points."""
    from envs.turbine import mppt_speed, wind_for_power
    from envs.wind import TABLE1_SETPOINTS

    return [1.0 - float(mppt_speed(wind_for_power(p))) for p in TABLE1_SETPOINTS]


@functools.lru_cache(maxsize=8)
def paper_profile_with_losses(case: str = "rps"):
    """The paper profile whose plateaus hold the DFIG exactly at the Table 1 set points.

    ``envs.wind.paper_wind_profile()`` inverts the MPPT characteristic without the DFIG's steady
    losses, so the plant settles 0.013-0.047 pu below Table 1. Here each plateau's wind speed is
    the one the plant itself solves for at the set point's slip (``Plant.from_case(case,
    slip=S_k).wind_speed0``: aerodynamic power = Pref + the machine's and converter's losses);
    the ramps are those of ``paper_wind_profile`` (20 s half-cosine from t = 100 k + 5 s).
    """
    from envs.system import Plant
    from envs.wind import PaperWindProfile, paper_wind_profile

    base = paper_wind_profile()
    plateaus = [float(np.atleast_1d(Plant.from_case(case, slip=s).wind_speed0)[0]) for s in _setpoint_slips()]
    return PaperWindProfile(plateaus, base.ramp_starts, base.ramp)


def _start_slip(plant_cfg: PlantConfig):
    if plant_cfg.slip0 is not None:
        return plant_cfg.slip0
    if plant_cfg.wind == "paper":
        return _setpoint_slips()[0]
    return None


def build_env(plant_cfg: PlantConfig, kind: str, settings: ControllerSettings, *, wind: Optional[str] = None,
              duration: Optional[float] = None):
    """The env of a run: case, external generators for ``kind``, wind profile, start slip."""
    from envs.env import RPSEnv
    from envs.system import Plant

    from .controller_factory import external_generators

    ext = external_generators(plant_cfg.case, replace_kind(settings, kind))
    wind = wind or plant_cfg.wind
    slip0 = _start_slip(plant_cfg)
    case = case_with_frt(plant_cfg.case, plant_cfg.frt)
    plant = Plant.from_case(case, slip=slip0, external=ext)
    if wind == "paper":
        from envs.wind import paper_wind_profile

        prof = paper_profile_with_losses(plant_cfg.case) if isinstance(plant_cfg.case, str) else paper_wind_profile()
        n = len(plant.wind_speed)

        def wind_fn(t, rng, _p=prof, _n=n):
            return np.full(_n, _p(t))
        w = wind_fn
    else:
        w = wind
    return RPSEnv(case, duration=duration or plant_cfg.duration, control_dt=plant_cfg.control_dt,
                  dt=plant_cfg.dt, wind=w, plant=plant)


def case_with_frt(case, frt: bool = True):
    """``case`` (a name, path or ``envs.case.Case``) with every DFIG's fault ride-through in force
    (``envs.case.load_case(case, frt=True)``) when ``frt`` and the case has a DFIG; else ``case``
    as it is (a case without DFIG, e.g. ``cps``, has nothing to switch on)."""
    if not frt:
        return case
    from envs.case import load_case

    c = load_case(case)
    return load_case(c, frt=True) if c.dfig_idx else case


def replace_kind(settings: ControllerSettings, kind: str) -> ControllerSettings:
    return dataclasses.replace(settings, kind=kind)


def tune_rate(kind: str, cfg: MPPTConfig) -> tuple[ControllerSettings, dict]:
    """The documented tuning of the learning rate (README): returns the settings to use and a report.

    ADM-MPC: run a calibration episode (``tuning.seconds`` of turbulent wind at the start slip,
    seed ``tuning.seed``) with the online updates computed but rolled back (weights frozen at
    their start), and record for each update the weight change per unit learning rate,
    ``s_k = ||w(theta - eps g_k) - w(theta)||_1 / eps`` (the first step of Eq. 35 is
    ``dtheta = -eta g``). ``eta = target / median_k s_k``: the first updates change the weights by
    ``target`` (2 %) in the median. A given ``controller.eta`` (not None) is used as it is: no
    calibration. BDM-MPC: its convergence factor is the Gaussian likelihood's
    (``S_j^-1``), not tuned down; the same calibration episode measures its median first-update
    change ``||dw||_1`` for the report (so the two rates can be compared).
    """
    from .controller_factory import DEFAULT_ETA, make_controller

    settings = replace_kind(cfg.controller, kind)
    report: dict = {"procedure": "median first-update weight change = target", "target": cfg.tuning.target}
    if kind == "adm" and settings.eta is not None:
        report.update(enabled=False, eta=settings.eta, note="controller.eta given: used as it is, not tuned")
        return settings, report
    if kind not in ("adm", "bdm") or not cfg.tuning.enabled:
        report["enabled"] = False
        if kind == "adm":
            settings = dataclasses.replace(settings, eta=DEFAULT_ETA)
            report["eta"] = DEFAULT_ETA
        return settings, report
    env = build_env(cfg.plant, kind, settings, wind="turbulent", duration=cfg.tuning.seconds)
    adapter = make_controller(kind, env, settings, case=cfg.plant.case)
    sens = adapter.calibrate(env, seed=cfg.tuning.seed)
    s = np.asarray([v for v in sens if math.isfinite(v) and v > 0])
    report.update(n_updates=int(s.size), median_change_per_unit=float(np.median(s)) if s.size else None)
    if kind == "adm":
        if s.size == 0:
            report["eta"] = DEFAULT_ETA
            report["note"] = "no informative update in the calibration episode; the default eta used"
            return dataclasses.replace(settings, eta=DEFAULT_ETA), report
        eta = cfg.tuning.target / float(np.median(s))
        report["eta"] = eta
        return dataclasses.replace(settings, eta=eta), report
    report["median_first_update_change"] = report.pop("median_change_per_unit")
    return settings, report


def check_resume(manifest: dict, kind: str, cfg: MPPTConfig) -> None:
    """Check that resuming the run of ``manifest`` (``trainers.checkpoint.read_run_manifest``) as
    controller ``kind`` with configuration ``cfg`` continues what the checkpoint saved.

    The controller kind must be the checkpoint's, and every configuration value the checkpoint's,
    except ``plant.duration``: a longer duration extends the run; one shorter than the
    checkpoint's simulated time is refused. ``controller.eta = None`` (not given) stands for the
    learning rate the run used.

    Raises
    ------
    ResumeError
        The kind, a configuration value or the duration contradicts the checkpoint; the message
        names both values.
    CheckpointError
        The checkpoint does not say which controller and configuration wrote it.
    """
    from .checkpoint import CheckpointError, ResumeError
    from .config import to_dict

    where = manifest.get("path", "the checkpoint")
    if not all(k in manifest for k in ("controller", "config", "eta", "time")):
        raise CheckpointError(f"{where}: the checkpoint does not name the controller and configuration of its run "
                              f"(expected a checkpoint written by a run of run_controller / torchmpc run)")
    if kind != manifest["controller"]:
        raise ResumeError(f"resume {where}: controller {kind!r} was given, but the checkpoint is of a "
                          f"{manifest['controller']!r} run (resume it with its own controller: leave out "
                          f"--controller or give --controller {manifest['controller']})")
    controller = replace_kind(cfg.controller, kind)
    if controller.eta is None:      # not given: the learning rate the run used
        controller = dataclasses.replace(controller, eta=manifest["eta"])
    given = _flatten(to_dict(dataclasses.replace(cfg, controller=controller)))
    saved = _flatten(manifest["config"])
    absent = "<absent>"
    diffs = [f"{k}: checkpoint {saved.get(k, absent)!r}, given {given.get(k, absent)!r}"
             for k in sorted(set(given) | set(saved))
             if k != "plant.duration" and given.get(k, absent) != saved.get(k, absent)]
    if diffs:
        raise ResumeError(f"resume {where}: the configuration differs from the checkpoint's (a resumed run keeps "
                          f"its configuration; only plant.duration may be longer): " + "; ".join(diffs))
    t = float(manifest["time"])
    if cfg.plant.duration < t - 1e-9:
        raise ResumeError(f"resume {where}: plant.duration {cfg.plant.duration:g} s is shorter than the checkpoint's "
                          f"simulated time {t:g} s (expected a duration of at least {t:g} s; a longer one extends "
                          f"the run)")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def _last_checkpoint(folder: Path) -> Optional[dict]:
    """The newest checkpoint of a run folder for ``status.json`` (None: none readable)."""
    from .checkpoint import CHECKPOINT_SUBDIR, CheckpointError, read_run_manifest

    try:
        man = read_run_manifest(folder / CHECKPOINT_SUBDIR)
    except CheckpointError:
        return None
    return {"path": str(Path(man["path"]).relative_to(folder)), "step": man["step"], "time": man.get("time")}


def run_controller(kind: str, cfg: MPPTConfig, *, experiment: str = "mppt", resume: Optional[str] = None,
                   progress: Optional[bool] = None, sample_times=(), on_step: Optional[Callable] = None,
                   on_report: Optional[Callable] = None, report_every_s: float = 1.0) -> RunRecord:
    """One closed-loop run of ``kind`` with logging, checkpoints, metrics, figure and status file.

    Nothing is written before the inputs are checked and the plant and controller are built: a
    new run checks that ``cfg.run.logdir`` can take a run folder (``trainers.validation.check_output_dir``)
    before the rate tuning, and claims its folder (``trainers.logger.run_dir``) only then. Every
    checkpoint carries the experiment, ``kind``, the full configuration, the tuning report and
    the learning rate the run uses (``trainers.checkpoint.read_run_manifest``). The folder's
    ``status.json`` says ``running`` during the run, then ``completed``, ``interrupted`` or
    ``failed`` (with the reason, the last simulated time and the newest checkpoint; the events
    written so far are flushed and kept), or ``stopped`` when ``on_step`` or ``on_report`` ended
    the run with ``trainers.loop.StopEpisode`` (reason: its message; logs, metrics and a
    checkpoint kept).

    ``resume``: a run folder or checkpoint file; the run continues from its newest checkpoint
    with the checkpoint's learning rate, after :func:`check_resume` (same kind and configuration;
    ``plant.duration`` may be longer). Its TensorBoard log is cut to the checkpoint's step first,
    so every step is logged once. ``on_step``, ``on_report`` and ``report_every_s`` are passed to
    ``trainers.loop.run_episode``.
    """
    from . import config as cfgmod
    from .checkpoint import read_run_manifest
    from .controller_factory import make_controller
    from .logger import RunLogger, run_dir, write_status
    from .validation import check_output_dir
    from .loop import run_episode
    from .progress import SimProgress

    manifest = None
    bar = SimProgress(cfg.plant.duration, label=f"{experiment}/{kind}", enabled=progress)
    try:
        if resume is not None:
            manifest = read_run_manifest(resume)
            check_resume(manifest, kind, cfg)
            folder = Path(manifest["path"]).parent.parent
            tuning = manifest["tuning"]
            settings = dataclasses.replace(replace_kind(cfg.controller, kind), eta=manifest["eta"])
        else:
            check_output_dir(cfg.run.logdir, "run.logdir")
            bar.phase("tuning the learning rate")
            settings, tuning = tune_rate(kind, cfg)
            folder = None
        bar.phase("building the plant and the controller")
        env = build_env(cfg.plant, kind, settings)
        adapter = make_controller(kind, env, settings, case=cfg.plant.case)
    except BaseException:
        bar.close()       # the error's message on a line of its own
        raise
    if folder is None:
        folder = run_dir(cfg.run.logdir, experiment, kind, cfg.run.seed)
    # what the run uses: its own controller kind (``--controller all`` runs one folder per kind)
    # and the eta it runs with (tuned or given), so that a replay of config.json runs it again
    used = dataclasses.replace(cfg, controller=settings)
    meta = {"experiment": experiment, "controller": kind, "config": cfgmod.to_dict(used), "tuning": tuning,
            "eta": settings.eta}
    ident = {"experiment": experiment, "controller": kind}
    logger = RunLogger(folder, tensorboard=cfg.run.tensorboard,
                       resume_step=None if manifest is None else manifest["step"])
    try:
        write_status(folder, "running", **ident, time=0.0 if manifest is None else manifest["time"],
                     resumed_from=None if manifest is None else _last_checkpoint(folder))
        cfgmod.save_json(used, folder / "config.json")
        logger.write_json("tuning.json", tuning)
        logger.text("config", cfgmod.markdown_table(used), step=0 if manifest is None else manifest["step"])
        logger.hparams({"controller": kind, **_flatten(meta["config"])})   # the kind first: HParams shows the first names
        if manifest is None:
            logger.text("tuning", "\n".join(f"- `{k}`: {v}" for k, v in tuning.items()))
        result = run_episode(env, adapter, logger, seed=cfg.run.seed, log_every=cfg.run.log_every,
                             checkpoint_every_s=cfg.run.checkpoint_every_s,
                             resume_from=None if manifest is None else manifest["path"],
                             sample_times=sample_times, progress=bar, on_step=on_step, checkpoint_meta=meta,
                             on_report=on_report, report_every_s=report_every_s)
        bar.close()
        m = dict(result.metrics)
        m["controller"] = kind
        m["tuning"] = tuning
        m["gain_kind"] = getattr(adapter, "gain_kind", None)
        if hasattr(adapter, "move_weight"):      # the W_u used and how it was chosen (trainers/tuning.md)
            m["move_weight"] = {k: list(v) if isinstance(v, tuple) else v for k, v in adapter.move_weight.items()}
        if hasattr(adapter, "bank_info"):
            m["bank"] = adapter.bank_info.summary()
        m["table1"] = _table1(m.get("samples", {}))
        logger.write_json("metrics.json", m)
        if cfg.run.figures:
            _figure(logger, result.history, kind, m)
    except BaseException as exc:
        bar.close()
        logger.close()
        write_status(folder, "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed", **ident,
                     reason=f"{type(exc).__name__}: {exc}", time=env.t, checkpoint=_last_checkpoint(folder))
        raise
    logger.close()
    status = "interrupted" if m["reason"] == "interrupted" else "stopped" if result.stopped else "completed"
    write_status(folder, status, **ident,
                 reason=m["reason"], terminated=m["terminated"], time=m["duration_s"], steps=m["steps"],
                 checkpoint=_last_checkpoint(folder))
    return RunRecord(kind, folder, m, result.history)


def _table1(samples: dict) -> list:
    from envs.wind import TABLE1_SETPOINTS, TABLE1_TIMES

    rows = []
    for t, sp in zip(TABLE1_TIMES, TABLE1_SETPOINTS):
        rec = samples.get(str(float(t)))
        if rec is None or "p_total" not in rec:
            continue
        pt, pr = float(rec["p_total"][0]), float(rec["pref"][0])
        rows.append({"t": t, "setpoint_paper": sp, "pref": pr, "p_total": pt, "p_err": pr - pt})
    return rows


def _figure(logger, hist: dict, kind: str, metrics: dict) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        logger.text("notes", "matplotlib is not installed (extra `plot`): no figure")
        return
    if "t" not in hist:
        return
    t = hist["t"]
    rows = 4 if "weights" in hist else 3
    fig, ax = plt.subplots(rows, 1, figsize=(7, 1.8 * rows), sharex=True)
    ax[0].plot(t, hist["p_ref"], label="Psref")
    ax[0].plot(t, hist["p_out"], label="Ps")
    if "p_total" in hist:
        ax[0].plot(t, hist["p_total"], label="P = Ps + Pr", lw=0.8)
    ax[0].set_ylabel("pu")
    ax[0].legend(fontsize=7)
    ax[1].plot(t, hist["q_ref"], label="Qsref")
    ax[1].plot(t, hist["q_out"], label="Qs")
    ax[1].set_ylabel("pu")
    ax[1].legend(fontsize=7)
    if "vdc" in hist:
        ax[2].plot(t, hist["vdc"])
        ax[2].set_ylabel("Vdc (V)")
        ax[2].ticklabel_format(axis="y", useOffset=False, style="plain")   # Vdc in volts, not "+1.15e3"
    if "weights" in hist:
        W = np.asarray(hist["weights"])
        slips = (metrics.get("bank") or {}).get("slips") or [None] * W.shape[1]
        for j in range(W.shape[1]):
            ax[3].plot(t[:len(W)], W[:, j], label=f"model {j}" if slips[j] is None else f"S = {slips[j]:+.2f}")
        ax[3].set_ylabel("weight")
        ax[3].legend(fontsize=6, ncol=5, title="bank model slip", title_fontsize=6)
    ax[-1].set_xlabel("t (s)")
    fig.suptitle(f"{kind}: p_rmse {metrics['p_rmse']:.2e} pu", fontsize=9)
    fig.tight_layout()
    fig.savefig(Path(logger.path) / "figure.png", dpi=80)
    logger.figure("figures/run", fig)



# ============================================================================ command line
def cli_overrides(cfg, args) -> list:
    """``--case/--duration/--seed/--logdir`` as dotted overrides onto whichever field exists."""
    from .config import to_dict

    d = to_dict(cfg)
    out = []
    import json

    for value, paths in ((args.case, ("plant.case", "case")), (args.duration, ("plant.duration", "duration")),
                         (args.seed, ("run.seed", "seed")), (args.logdir, ("run.logdir", "logdir"))):
        if value is None:
            continue
        for path in paths:
            node, ok = d, True
            for part in path.split("."):
                if isinstance(node, dict) and part in node:
                    node = node[part]
                else:
                    ok = False
                    break
            if ok:
                out.append(f"{path}={json.dumps(value)}")
                break
        else:
            from .config import ConfigError

            raise ConfigError(f"this experiment's configuration has no field for {paths[-1]} ({paths[0]})")
    ctrl = d.get("controller")
    if args.seed is not None and isinstance(ctrl, dict) and "seed" in ctrl:
        out.append(f"controller.seed={json.dumps(args.seed)}")   # the network's initial parameters too
    return out


def _fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def summary_table(records: list, experiment: str, logdir: str) -> str:
    """The end-of-run summary (markdown-like plain text)."""
    lines = ["| controller | p_rmse | q_rmse | p_max_abs_err | vdc_max_v | sim s | wall s | x real time | end | run folder |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        m = r.metrics
        end = m.get("reason") or ("terminated" if m.get("terminated") else "ok")
        lines.append(f"| {r.controller} | {_fmt(m.get('p_rmse'))} | {_fmt(m.get('q_rmse'))} | "
                     f"{_fmt(m.get('p_max_abs_err'))} | {_fmt(m.get('vdc_max_v'), '.1f')} | "
                     f"{_fmt(m.get('duration_s'), '.1f')} | {_fmt(m.get('wall_s'), '.1f')} | "
                     f"{_fmt(m.get('real_time_factor'), '.2f')} | {end} | {r.run_dir} |")
    rows = [(r.controller, {row["t"]: row for row in r.metrics.get("table1") or []}) for r in records]
    times = sorted({t for _, tab in rows for t in tab})
    if times:
        lines += ["", "Table 1 analogue: P = Ps + Pr (pu, machine base) at the sample times "
                  "('-': the run ended before)",
                  "| t (s) | set point (paper) | Pref (plant) | " + " | ".join(f"P {c}" for c, _ in rows) + " |",
                  "|---|---|---|" + "---|" * len(rows)]
        for t in times:
            first = next(tab[t] for _, tab in rows if t in tab)
            vals = " | ".join(f"{tab[t]['p_total']:.4f}" if t in tab else "-" for _, tab in rows)
            lines.append(f"| {t:.0f} | {first['setpoint_paper']:.4f} | {first['pref']:.4f} | {vals} |")
    lines += ["", f"tensorboard --logdir {Path(logdir) / experiment}"]
    return "\n".join(lines)


def cli_run(args) -> int:
    """``torchmpc run``: the experiment's configuration, its validation, then the run.

    Exit codes: 0 the run finished; 2 bad input, found before any work and with nothing written
    (an unknown experiment, controller, case, generator, line or bus name, a bad configuration
    value or ``--set``, an output path that is a file or not writable, a ``--resume`` folder that
    does not exist or conflicts); 1 a run-time failure (a plant or controller error during the
    run); 130 interrupted. Errors are one line on standard error, no traceback.
    """
    import sys

    import torch

    from . import config as cfgmod
    from .checkpoint import CheckpointError
    from .controller_factory import ControllerError
    from .validation import check_resume_folder

    try:
        exp = get(args.experiment)
    except UnknownExperimentError as exc:
        print(f"torchmpc run: {exc}", file=sys.stderr)
        return 2
    if args.threads < 1:
        print(f"torchmpc run {args.experiment}: ConfigError: --threads: expected a positive number of threads, "
              f"got {args.threads}", file=sys.stderr)
        return 2
    torch.set_num_threads(int(args.threads))
    bad_input = (ValueError, KeyError, TypeError, OSError, CheckpointError)
    try:
        if args.resume:
            cfg = cfgmod.load_json(exp.config_cls, check_resume_folder(args.resume) / "config.json")
        elif args.config:
            cfg = cfgmod.load_json(exp.config_cls, args.config)
        else:
            cfg = exp.config_cls()
        cfg = cfgmod.apply_overrides(cfg, cli_overrides(cfg, args) + list(args.set or []))
        opts = RunOptions(controllers=tuple(args.controller or ()), resume=args.resume,
                          progress=False if args.no_progress else None)
        exp.validate(cfg, opts)
    except bad_input as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"torchmpc run {args.experiment}: {type(exc).__name__}: {msg}", file=sys.stderr)
        return 2
    try:
        records = exp.run_fn(cfg, opts)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a clear one-line message instead of a traceback
        from envs.errors import CaseError, PowerFlowError, SimulationError, UnknownNameError
        from torchmpc.errors import ModelBankError

        known = (ControllerError, CheckpointError, cfgmod.ConfigError, CaseError, UnknownNameError,
                 PowerFlowError, SimulationError, ModelBankError, ValueError, KeyError, OSError)
        if isinstance(exc, known):
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
            print(f"torchmpc run {args.experiment}: {type(exc).__name__}: {msg}", file=sys.stderr)
            return 1
        raise
    records = list(records or [])
    logdir = getattr(getattr(cfg, "run", cfg), "logdir", "runs")
    if records and all(isinstance(r, RunRecord) for r in records):
        own = [r for r in records if r.summary]
        for r in own:
            print(f"{r.summary}\n\nrun folder: {r.run_dir}")
        if len(own) < len(records):
            print(summary_table([r for r in records if not r.summary], exp.name, logdir))
        elif own:
            print(f"\ntensorboard --logdir {Path(logdir) / exp.name}")
    interrupted = [r for r in records if isinstance(r, RunRecord) and r.metrics.get("reason") == "interrupted"]
    for r in interrupted:
        print(f"interrupted at t = {r.metrics.get('duration_s', 0.0):.3f} s; resume with: "
              f"torchmpc run {exp.name} --resume {r.run_dir}", file=sys.stderr)
    return 130 if interrupted else 0


def cli_list(args) -> int:
    """``torchmpc list``: the registered experiments, then the registered controllers, with
    one-line descriptions (``trainers.registry``)."""
    from .registry import controller, controller_names

    rows = describe()
    ctrl = [(n, f"{controller(n).label}: {controller(n).description}") for n in controller_names()]
    width = max((len(n) for n, _ in rows + ctrl), default=0)
    for n, d in rows:
        print(f"{n:<{width}}  {d}")
    print("\ncontrollers (--controller):")
    for n, d in ctrl:
        print(f"{n:<{width}}  {d}")
    return 0
