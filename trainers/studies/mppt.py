"""The ``mppt`` experiment (paper Sec. 4.2, Table 1).

600 s on ``rps`` under the paper wind profile (``envs.wind.paper_wind_profile``: six plateaus
whose MPPT set points are Table 1's, half-cosine ramps; the plateau winds include the DFIG's
steady losses, :func:`trainers.experiments.paper_profile_with_losses`), ADM-MPC by default, ``--controller all``
for every registered DFIG controller (ADM-MPC, BDM-MPC, the fixed-weight MMPC, PI:
``trainers.registry``). Each controller gets its own run folder
``<logdir>/mppt/<stamp>_<controller>_s<seed>/`` with ``config.json``, ``metrics.json``, the
TensorBoard events, checkpoints and a figure. The DFIG starts at the steady state of the first
plateau (slip ``1 - mppt_speed(v(0))``).

Control sample: the default ``plant.control_dt`` of ``mppt`` is 10 ms, NOT the issue's 1 ms:
ADM-MPC with online learning in this loop costs ~0.55 ms of wall time per sample (plant ~0.17 ms,
adapter + controller ~0.38 ms; ``python -m trainers.benchmarks``, README "Speed"), so 600 s at
1 ms takes ~6 min, outside "a few minutes"; at 10 ms the same run takes ~1-2 min. The 1 ms
setting is ``--set plant.control_dt=0.001`` (the bank is then built at 1 ms; Np = 10 samples is
then a 10 ms horizon).

``metrics.json`` keys: those of ``trainers.loop.METRIC_KEYS`` plus ``table1`` (rows ``t``,
``setpoint_paper`` (Table 1), ``pref`` (the plant's MPPT set point at that time), ``p_total``
(``Ps + Pr``, pu machine base), ``p_err`` = ``pref - p_total``), ``tuning`` (what the
rate-tuning procedure measured and chose), ``bank`` (the bank summary), ``controller``,
``move_weight`` (MPC runs: the move weight used and how it was chosen, ``trainers/tuning.md``).

The sections ``plant``, ``run``, ``tuning`` and the closed-loop run with its logging, checkpoints,
Table 1 rows and figure (:func:`trainers.experiments.run_controller`) are the shared run
infrastructure of ``trainers.experiments``.
"""
from __future__ import annotations

from dataclasses import dataclass

from trainers.controller_factory import ControllerSettings
from trainers.experiments import (PlantConfig, RunConfig, RunOptions, TuningConfig, check_resume, register,
                                  run_controller)

__all__ = ["MPPTConfig", "run_mppt", "validate_mppt"]


@dataclass(frozen=True)
class MPPTConfig:
    """Configuration of the ``mppt`` experiment (sections ``plant``, ``controller``, ``run``,
    ``tuning``)."""

    plant: PlantConfig = PlantConfig()
    controller: ControllerSettings = ControllerSettings()
    run: RunConfig = RunConfig()
    tuning: TuningConfig = TuningConfig()


def validate_mppt(cfg: MPPTConfig, opts: RunOptions = RunOptions()) -> MPPTConfig:
    """The checks of an ``mppt`` run before any work (``trainers.validation``); writes nothing.

    Types (no NaN or infinity), the controllers (adm, bdm, pi, all; one for ``--resume``, by
    default the checkpoint's), the case (loaded and validated), positive durations and samples,
    slips on the MPPT characteristic, the controller settings against the case, and
    ``run.logdir`` (writable, not a file) or, for ``--resume``, the run folder and its checkpoint
    (:func:`check_resume`: the same controller and configuration, a duration not shorter).
    """
    return _validated(cfg, opts)[0]


def _validated(cfg: MPPTConfig, opts: RunOptions) -> tuple:
    """:func:`validate_mppt`'s checks; returns the checked configuration and the controllers."""
    from trainers.checkpoint import read_run_manifest
    from trainers.config import check
    from trainers.controller_factory import ControllerError
    from trainers.registry import controller_names
    from trainers.validation import (check_case, check_number, check_output_dir, check_resume_folder, check_settings,
                                     check_slip, expand_controllers)

    cfg = check(cfg)
    manifest = None
    every = controller_names("dfig")       # the registered DFIG controllers (``all``)
    kinds = expand_controllers(opts.controllers, default=("adm",), every=every)
    if opts.resume is not None:
        if len(kinds) != 1:
            raise ControllerError(f"--resume continues one run: give the controller of that run, got "
                                  f"{', '.join(kinds)}")
        check_resume_folder(opts.resume)
        manifest = read_run_manifest(opts.resume)
        if not opts.controllers:    # a resumed run continues with the controller its checkpoint names
            kinds = expand_controllers((manifest.get("controller"),), default=("adm",), every=every)
        check_resume(manifest, kinds[0], cfg)
    case = check_case(cfg.plant.case, "plant.case")
    p = cfg.plant
    for key, v in (("plant.duration", p.duration), ("plant.control_dt", p.control_dt), ("plant.dt", p.dt),
                   ("tuning.seconds", cfg.tuning.seconds), ("tuning.target", cfg.tuning.target)):
        check_number(v, key, minimum=0.0, low_open=True, none=key == "plant.dt")
    if p.slip0 is not None:
        check_slip(p.slip0, "plant.slip0")
    check_number(cfg.run.log_every, "run.log_every", minimum=1, integer=True)
    check_number(cfg.run.checkpoint_every_s, "run.checkpoint_every_s", minimum=0.0)
    check_settings(cfg.controller, case, "controller", kinds)
    if manifest is None:
        check_output_dir(cfg.run.logdir, "run.logdir")
    return cfg, kinds


def run_mppt(cfg: MPPTConfig, opts: RunOptions = RunOptions()) -> list:
    """The ``mppt`` experiment (module docstring): one run per controller; returns RunRecords.
    :func:`validate_mppt` first."""
    from envs.wind import TABLE1_TIMES

    cfg, kinds = _validated(cfg, opts)
    times = [t for t in TABLE1_TIMES if t <= cfg.plant.duration + 1e-9] if cfg.plant.wind == "paper" else []
    return [run_controller(k, cfg, experiment="mppt", resume=opts.resume, progress=opts.progress,
                           sample_times=times, on_report=opts.on_report, report_every_s=opts.report_every_s)
            for k in kinds]


register("mppt", "600 s of the paper wind profile on rps: ADM-MPC (or --controller all: every registered DFIG "
         "controller), Table 1 analogue, tracking errors, Vdc, weights", MPPTConfig, run_mppt, validate_mppt)
