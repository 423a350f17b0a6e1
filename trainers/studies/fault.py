"""The ``fault`` study: mid-line three-phase faults with stepped resistance (paper Sec. 4.3, Case 1).

The paper (Sec. 4.3, Case 1, Figs. 6-7) applies three-phase ground faults "with ground resistance
decreasing step by step" in the middle of line L3-1 (DFIG at slip S = 0.1) and of line L1-1
(S = -0.02), cleared after 0.1 s, and overlays the DFIG's active power, DC-link voltage, terminal
voltage and transient EMF E' = [E'q, E'd] for ADM-MPC, BDM-MPC and the rotor-side PI controller.
The wind speed is held constant during the transient (the paper says so: the machine dynamics
are much faster than the wind's). The paper does not model the DFIG protection; here the DFIG's
fault ride-through (``envs.frt``) is in force for every controller (``FaultConfig.frt``; fault.md).

What this module runs, for every scenario (line, slip), fault resistance and controller:

* the case ``rps`` at the scenario's slip (``Plant.from_case(case, slip=S)``: the wind speed that
  gives that slip under MPPT is solved for and then held);
* a :class:`envs.faults.LineFault` at ``location`` (0.5 = mid-line) with resistance ``R`` (pu on
  100 MVA), on at ``t_on`` and cleared ``fault_duration`` later (the paper's fault is at
  ``t = 0+``; we start it at ``t_on = 0.1 s`` so the figures show the pre-fault steady state: the
  plant is at rest before it, so this only shifts the time axis);
* the controller: ``pi`` (the plant's built-in rotor-side PI,
  :func:`~trainers.studies.fault_run.builtin_run`), ``bdm`` / ``adm`` (the DFIG external, driven through the
  trainer's controller adapter ``trainers.controller_factory.make_controller`` in a closed loop over
  :class:`envs.env.RPSEnv`, see :func:`run_controlled`).

Protection trip: as in the paper, the DC-link over-voltage trip (1900 V) is *not acted on*; its
first crossing time is recorded (``protection_trip_time_s``). For the closed loop over ``RPSEnv`` (which terminates on a trip) :func:`run_controlled` replaces the
plant instance's termination test by one without the trip (loss of synchronism only when asked,
and the model-validity check, DC-link collapse, always).

Metrics (``metrics.json``, one entry per run in ``runs`` and the same numbers nested in
``table[scenario][controller][resistance]``):

``min_terminal_voltage_pu``
    the smallest DFIG terminal-voltage magnitude over the run (pu);
``eprime_excursion_pu``
    ``max_t |E'(t) - E'(0)|`` with ``E' = [E'q, E'd]`` the DFIG's transient EMF vector (pu,
    Euclidean norm of the vector difference: the paper's "sudden change of the transient
    electromotive force vector from its steady value");
``eprime_magnitude_excursion_pu``
    ``max_t | |E'(t)| - |E'(0)| |`` (pu), the excursion of the magnitude only (frame-invariant);
``eprime_vt_frame_excursion_pu``
    ``max_t |E'v(t) - E'v(0)|`` with ``E'v = E' e^{-j angle(V_T)}`` the EMF in the frame of the
    DFIG's terminal voltage (frame-invariant: magnitude and angle relative to the terminal);
    ``V_T`` from the measured stator power and current by Eq. 3. ``eprime_excursion_pu`` is
    measured in the network's fixed frame and so also counts the whole system's angle drift
    after the fault: the comparison of controllers uses the two frame-invariant measures;
``peak_vdc_v``
    the largest DC-link voltage (V);
``protection_trip_time_s``
    the first time Vdc exceeded the trip level (None if never; not acted on);
``min_any_terminal_voltage_pu``, ``max_angle_spread_deg``, ``completed``, ``stop_reason``,
``t_end_s`` (where the run ended: a run stops early when the DC link collapses, i.e. leaves the
converter model's validity, and its metrics then cover only the part before), ``wall_s``
(wall-clock seconds of the run), ``frt`` (the ride-through in force); MPC runs also
``qp_fallbacks`` (samples whose box QP took the safe fallback), ``controller_error`` (the
adapter's last error, None if none), ``W_u``, ``W_u_rule`` and ``power_rise_time_s`` (the move
weight and its rise time, ``trainers/tuning.md``).

Modelling choices and their reasons are in ``trainers/studies/fault.md``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .fault_report import LABELS, _plt, _rkey, fault_metrics, markdown_table, plot_metrics_vs_resistance, plot_responses
from .fault_run import (EQ38_SCALES, MPC_KINDS, REGULATED_STATES,
                        SG_EQ38_CONTROL_DT, SG_EQ38_HORIZON_PERIODS, ControllerUnavailable, capture_state_reference,
                        builtin_control, controlled_generator, run_builtin_batch, run_controlled, sg_horizon_steps, split_kind, state_regulator_settings, state_scales)

__all__ = [
    "FaultConfig",
    "FaultScenario",
    "ControllerUnavailable",
    "builtin_control",
    "controlled_generator",
    "run_controlled",
    "run_builtin_batch",
    "fault_metrics",
    "run_fault",
    "cli_fault",
    "quick_config",
    "markdown_table",
    "plot_responses",
    "MPC_KINDS",
    "REGULATED_STATES",
    "split_kind",
    "state_scales",
    "state_regulator_settings",
    "sg_horizon_steps",
    "capture_state_reference",
    "LABELS",
    "SG_EQ38_CONTROL_DT",
    "SG_EQ38_HORIZON_PERIODS",
    "EQ38_SCALES",
    "plot_metrics_vs_resistance",
]


@dataclass(frozen=True)
class FaultScenario:
    """One fault scenario of the paper's Case 1.

    Attributes
    ----------
    line : str
        The faulted line (a case line name).
    slip : float
        DFIG operating slip S (pu, ``S = 1 - omega_r``); the wind speed that gives it is held.
    """

    line: str = "L3-1"
    slip: float = 0.1

    @property
    def key(self) -> str:
        """A short name, e.g. ``L3-1_S+0.10``."""
        return f"{self.line}_S{self.slip:+.2f}"


@dataclass(frozen=True)
class FaultConfig:
    """Configuration of the fault study.

    Attributes
    ----------
    case : str
        Case name (``rps``).
    scenarios : tuple of (str, float)
        (line, slip) pairs; default the paper's L3-1 at S = 0.1 and L1-1 at S = -0.02
        (:attr:`scenario_list` gives them as :class:`FaultScenario`).
    resistances : tuple of float
        Fault resistances, pu on 100 MVA (1 pu = 529 ohm at 230 kV), stepped from high to bolted.
    location : float
        Fault location as a fraction of the line from its from-bus (0.5 = mid-line).
    t_on : float
        Fault-on time, s.
    fault_duration : float
        Time from fault on to clearing, s (the paper: 0.1 s).
    duration : float
        Simulated time of each run, s.
    controllers : tuple of str
        ``pi``, ``bdm``, ``adm`` (output tracking, the trainer's adapter as configured),
        ``bdm-eq38``, ``adm-eq38`` (the Eq. 38 state regulator, :func:`run_controlled`).
    eq38_scales : str
        Scales of the Eq. 38 state weights ``W_x,i = 1/scale_i^2`` (fault.md): ``"baseline"``
        (default) each state's largest excursion under the PI in the same fault; ``"unit"``
        1 pu for every state (the weight 1 pu^-2 of the outputs).
    control_dt : float
        Control interval of the MPC closed loop, s (the built-in PI is continuous).
    dt : float or None
        Plant RK4 step, s (None: the plant's default, 2 ms).
    figure_resistance : float or None
        Resistance whose responses are overlaid in the Fig. 6-7 analogues (None: the smallest
        resistance at which every controller's run completed, else the largest; fault.md).
    logdir : str
        Root of the run folder (``torchmpc run fault``: ``<logdir>/fault/<stamp>_<controllers>_s0``).
    batch : bool
        Run the built-in PI's runs of every scenario and resistance as one batch
        (:func:`trainers.studies.fault_run.run_builtin_batch`; the same trajectories as one run
        after another, ``tests/test_batch.py``; default on: measured faster, ``torchmpc bench
        --only batch``). Each batched run's ``wall_s`` is its share of the batch's time.
    frt : bool
        The DFIG's fault ride-through in force (``envs.frt``), the same for every controller
        (:func:`run_controlled`; fault.md). False: the case as it is (no protection).
    """

    case: str = "rps"
    scenarios: tuple[tuple[str, float], ...] = (("L3-1", 0.1), ("L1-1", -0.02))
    resistances: tuple[float, ...] = (0.1, 0.05, 0.02, 0.01, 0.0)
    location: float = 0.5
    t_on: float = 0.1
    fault_duration: float = 0.1
    duration: float = 3.0
    controllers: tuple[str, ...] = ("pi", "bdm", "adm", "bdm-eq38", "adm-eq38")
    eq38_scales: str = "baseline"
    control_dt: float = 0.001
    dt: float | None = None
    figure_resistance: float | None = None
    logdir: str = "runs"
    batch: bool = True
    frt: bool = True

    def __post_init__(self):
        if not isinstance(self.batch, bool):
            raise TypeError(f"FaultConfig.batch: expected a bool, got {self.batch!r}")
        try:
            scen = tuple((str(line), float(slip)) for line, slip in self.scenarios)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"FaultConfig.scenarios: expected (line, slip) pairs, got {self.scenarios!r}") from exc
        if not scen or any(not math.isfinite(s) for _, s in scen):
            raise ValueError(f"FaultConfig.scenarios: expected at least one (line, finite slip) pair, got {self.scenarios!r}")
        object.__setattr__(self, "scenarios", scen)
        for name in ("t_on", "fault_duration", "duration", "control_dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FaultConfig.{name}: expected a finite number of seconds >= 0, got {v!r}")
        if self.duration <= self.t_on + self.fault_duration:
            raise ValueError(f"FaultConfig.duration ({self.duration} s) must exceed t_on + fault_duration "
                             f"({self.t_on + self.fault_duration} s)")
        if not self.resistances or any(not (isinstance(r, (int, float)) and math.isfinite(r) and r >= 0)
                                       for r in self.resistances):
            raise ValueError(f"FaultConfig.resistances: expected finite values >= 0 (pu), got {self.resistances!r}")
        object.__setattr__(self, "resistances", tuple(float(r) for r in self.resistances))
        object.__setattr__(self, "controllers", tuple(self.controllers))
        bad = [c for c in self.controllers if c not in ("pi",) + MPC_KINDS]
        if bad or not self.controllers:
            raise ValueError(f"FaultConfig.controllers: expected some of {('pi',) + MPC_KINDS}, got {self.controllers!r}")
        if self.eq38_scales not in EQ38_SCALES:
            raise ValueError(f"FaultConfig.eq38_scales: expected one of {EQ38_SCALES}, got {self.eq38_scales!r}")

    @property
    def scenario_list(self) -> tuple:
        """The scenarios as :class:`FaultScenario` objects."""
        return tuple(FaultScenario(line, slip) for line, slip in self.scenarios)


# --------------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------------
def _figure_resistance(cfg: FaultConfig, trajs_by_r: dict) -> float | None:
    """The resistance whose responses are overlaid: ``cfg.figure_resistance`` if given, else the
    smallest resistance at which every controller's run completed (the most severe fault that
    still compares whole responses), else the largest one run."""
    if not trajs_by_r:
        return None
    if cfg.figure_resistance is not None:
        r = float(cfg.figure_resistance)
        return r if r in trajs_by_r else None
    n = max(len(d) for d in trajs_by_r.values())
    complete = [r for r, d in trajs_by_r.items() if len(d) == n and all(t.completed for t in d.values())]
    return min(complete) if complete else max(trajs_by_r)


def run_fault(config: FaultConfig | None = None, out_dir: str | Path = "runs/fault", *, logger=None,
              controller_config=None, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the fault study, write figures and ``metrics.json`` into ``out_dir``, return the metrics
    (:func:`validate` first: a bad configuration, e.g. an unknown line, raises before ``out_dir`` is
    created).

    A controller that cannot be built (:class:`ControllerUnavailable`) is recorded under
    ``not_run`` with the reason instead of stopping the study; a run that raises (a controller
    error mid-run, a plant error) is recorded under ``failed`` (scenario, controller,
    resistance, error) and the study goes on.

    Parameters
    ----------
    config : FaultConfig
    out_dir : path
        Folder for ``metrics.json``, ``fault_<scenario>.png`` and ``fault_<scenario>_metrics.png``.
    logger : trainers.logger.RunLogger, optional
        If given, the figures are also added to TensorBoard and the metrics written through it.
    controller_config : optional
        Passed to the MPC adapters.
    progress : callable, optional
        Called with a one-line message after each run.
    """
    from envs.faults import LineFault

    cfg = validate(config or FaultConfig(), out_dir=out_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs, table, not_run, figures, failed = [], {}, {}, [], []
    fig_rs = {}

    def fault_event(sc, r):
        return LineFault(sc.line, cfg.location, float(r), t_on=cfg.t_on, t_clear=cfg.t_on + cfg.fault_duration)

    batched, batch_wall = {}, 0.0
    if cfg.batch and "pi" in cfg.controllers and builtin_control(cfg.case) == "pi":
        keys = [(sc, float(r)) for sc in cfg.scenario_list for r in cfg.resistances]
        t0 = time.perf_counter()
        trajs = run_builtin_batch(cfg.case, "pi", [([fault_event(sc, r)], sc.slip) for sc, r in keys], cfg.duration,
                                  dt=cfg.dt, frt=cfg.frt)
        batch_wall = (time.perf_counter() - t0) / len(keys)
        batched = {(sc.key, r): traj for (sc, r), traj in zip(keys, trajs)}
    for sc in cfg.scenario_list:
        table[sc.key] = {}
        trajs_by_r: dict = {}
        for kind in cfg.controllers:
            for r in cfg.resistances:
                ev = fault_event(sc, r)
                t0 = time.perf_counter()
                scales = (1.0,) * 3 if (cfg.eq38_scales == "unit" and kind.endswith("-eq38")) else None
                try:
                    traj = batched.get((sc.key, float(r))) if kind == "pi" else None
                    if isinstance(traj, Exception):
                        raise traj
                    if traj is None:
                        traj = run_controlled(cfg.case, kind, [ev], cfg.duration, slip=sc.slip,
                                              control_dt=cfg.control_dt, dt=cfg.dt,
                                              controller_config=controller_config, state_scales_pu=scales,
                                              frt=cfg.frt)
                    else:
                        t0 -= batch_wall
                except ControllerUnavailable as exc:
                    not_run[kind] = str(exc)
                    break
                except Exception as exc:  # a controller or plant failure in one run: record it, go on
                    failed.append({"scenario": sc.key, "controller": kind, "resistance_pu": float(r),
                                   "error": f"{type(exc).__name__}: {exc}"})
                    if progress:
                        progress(f"fault {sc.key} {kind} R={r:g}: FAILED {type(exc).__name__}: {exc}")
                    continue
                wall = time.perf_counter() - t0
                m = fault_metrics(traj)
                m.update(scenario=sc.key, line=sc.line, slip=sc.slip, resistance_pu=float(r), controller=kind,
                         wall_s=wall, frt=traj.meta["frt"])
                if kind != "pi":
                    mw = traj.meta["move_weight"]
                    m.update(qp_fallbacks=traj.meta["qp_fallbacks"], controller_error=traj.meta["controller_error"],
                             W_u=list(mw["W_u"]), W_u_rule=mw["rule"], power_rise_time_s=mw.get("tau_s"))
                if "eq38" in traj.meta:
                    m["eq38"] = traj.meta["eq38"]
                runs.append(m)
                table[sc.key].setdefault(kind, {})[_rkey(r)] = m
                trajs_by_r.setdefault(float(r), {})[kind] = traj
                if progress:
                    progress(f"fault {sc.key} {kind} R={r:g}: min Vt {m['min_terminal_voltage_pu']:.3f} pu, "
                             f"E' exc (V_T frame) {m['eprime_vt_frame_excursion_pu'] or float('nan'):.3f} pu, peak Vdc {m['peak_vdc_v']:.0f} V "
                             f"({wall:.1f} s)")
        fig_r = _figure_resistance(cfg, trajs_by_r)
        if fig_r is not None:
            fig_rs[sc.key] = fig_r
            title = (f"fault mid-line {sc.line}, S = {sc.slip:g}, R = {fig_r:g} pu, cleared after "
                     f"{cfg.fault_duration:g} s")
            p = plot_responses(trajs_by_r[fig_r], title, out / f"fault_{sc.key}.png")
            figures.append(p.name)
            # the transient at a readable scale: 50 ms before the fault to 300 ms after clearing
            t_clear = cfg.t_on + cfg.fault_duration
            p = plot_responses(trajs_by_r[fig_r], title + " (zoom)", out / f"fault_{sc.key}_zoom.png",
                               window=(max(0.0, cfg.t_on - 0.05), min(cfg.duration, t_clear + 0.3)))
            figures.append(p.name)
        del trajs_by_r
        if table[sc.key]:
            p = plot_metrics_vs_resistance(table[sc.key], sc.key, out / f"fault_{sc.key}_metrics.png")
            figures.append(p.name)
    from trainers.config import to_dict

    metrics = {"study": "fault", "config": to_dict(cfg), "figure_resistance_pu": fig_rs, "runs": runs,
               "table": table, "not_run": not_run, "failed": failed, "figures": figures,
               "units": {"min_terminal_voltage_pu": "pu", "eprime_excursion_pu": "pu", "peak_vdc_v": "V",
                         "resistance_pu": "pu on 100 MVA", "protection_trip_time_s": "s"}}
    if logger is not None:
        logger.write_json("metrics.json", metrics)
        plt = _plt()
        import matplotlib.image as mpimg

        for name in figures:
            fig, ax = plt.subplots(figsize=(9, 7))
            ax.imshow(mpimg.imread(out / name))
            ax.axis("off")
            logger.figure(f"fault/{name[:-4]}", fig)
    else:
        from trainers.logger import jsonable
        import json

        (out / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2, sort_keys=True) + "\n")
    return metrics


def validate(cfg: FaultConfig, opts=None, *, out_dir=None) -> FaultConfig:
    """The checks of ``torchmpc run fault`` before any work (``trainers.validation``); writes nothing.

    Types (no NaN or infinity), the controllers (``opts.controllers``, ``--controller``: pi and
    :data:`MPC_KINDS`, ``all`` = ``cfg.controllers``; they replace ``cfg.controllers``), the case,
    every scenario's line (a line of the case, else the nearest and the list) and slip (on the
    MPPT characteristic), ``location`` in [0, 1], positive ``control_dt`` and ``dt``,
    ``figure_resistance`` one of ``resistances``, and ``logdir`` (writable, not a file). Returns
    the configuration the study runs.
    With ``out_dir`` (the study's own runner, :func:`run_fault`) that folder is checked
    instead of ``logdir``.
    """
    import dataclasses

    from trainers.config import ConfigError, check
    from trainers.validation import check_case, check_name, check_number, check_study_output, check_slip, \
        expand_controllers

    cfg = check(cfg)
    kinds = expand_controllers(getattr(opts, "controllers", ()) or (), default=cfg.controllers,
                               every=cfg.controllers, allowed=("pi",) + MPC_KINDS)
    cfg = dataclasses.replace(cfg, controllers=kinds)
    case = check_case(cfg.case, "case")
    for i, (line, slip) in enumerate(cfg.scenarios):
        check_name("line", line, case.line_names, f"scenarios[{i}][0]")
        check_slip(slip, f"scenarios[{i}][1]")
    check_number(cfg.location, "location", minimum=0.0, maximum=1.0)
    check_number(cfg.control_dt, "control_dt", minimum=0.0, low_open=True)
    check_number(cfg.dt, "dt", minimum=0.0, low_open=True, none=True)
    if cfg.figure_resistance is not None and float(cfg.figure_resistance) not in cfg.resistances:
        raise ConfigError(f"figure_resistance: expected null or one of resistances {list(cfg.resistances)}, "
                          f"got {cfg.figure_resistance!r}")
    check_study_output(cfg.logdir, out_dir)
    return cfg


def run_experiment(cfg: FaultConfig, opts=None) -> list:
    """``torchmpc run fault``: the study in one run folder; returns one ``RunRecord``.

    :func:`validate` first; ``opts.controllers`` (``--controller``) replaces ``cfg.controllers``
    (``all``: ``cfg.controllers``). The folder holds ``config.json``, ``metrics.json``, the figures
    and TensorBoard events with the configuration as text and the figures as images.
    """
    from trainers.config import markdown_table as cfg_table, save_json
    from trainers.experiments import RunRecord
    from trainers.logger import RunLogger, run_dir

    cfg = validate(cfg, opts)
    kinds = cfg.controllers
    folder = run_dir(cfg.logdir, "fault", "-".join(kinds), 0)
    with RunLogger(folder) as lg:
        save_json(cfg, folder / "config.json")
        lg.text("config", cfg_table(cfg))
        metrics = run_fault(cfg, folder, logger=lg)
        table = markdown_table(metrics)
        lg.text("fault/table", table)
    worst = min((r["min_terminal_voltage_pu"] for r in metrics["runs"]), default=None)
    return [RunRecord("-".join(kinds), folder, {"vt_min": worst, "runs": len(metrics["runs"]),
                                                "reason": None, "vdc_max_v": max((r["peak_vdc_v"] for r in metrics["runs"]), default=None)},
                      summary=table)]


def cli_fault(args) -> int:
    """Run the study from parsed arguments (``out``, ``quick``); returns an exit code."""
    cfg = FaultConfig()
    if getattr(args, "quick", False):
        cfg = quick_config()
    metrics = run_fault(cfg, getattr(args, "out", "runs/fault"), progress=print)
    print(markdown_table(metrics))
    return 0


def quick_config() -> FaultConfig:
    """A reduced study for tests and ``reproduce --quick``: 0.4 s runs, two resistances, PI, BDM-MPC,
    ADM-MPC and ADM-MPC (Eq. 38)."""
    return FaultConfig(resistances=(0.05, 0.02), duration=0.4, controllers=("pi", "bdm", "adm", "adm-eq38"))


# registered with the trainer's experiment registry (``torchmpc run fault`` / ``torchmpc list``)
from trainers.experiments import register  # noqa: E402  (the registry imports this module)

register("fault", "mid-line three-phase faults on L3-1 (S = 0.1) and L1-1 (S = -0.02) with stepped "
         "resistance, PI / BDM-MPC / ADM-MPC overlaid (paper Sec. 4.3, Figs. 6-7)", FaultConfig, run_experiment,
         validate)
