"""The ``cct`` study: critical clearing time by bisection (paper Sec. 4.3, Case 2, Tables 2-3).

The paper applies a three-phase ground fault at bus B3-1 at ``t = 0+`` and finds the critical
clearing time (CCT) of the conventional system (CPS: the farm replaced by a synchronous machine
equal to SG2; AVR+PSS on every machine against BDM-MPC / ADM-MPC on the replacing machine) and of
the renewable system (RPS: rotor-side PI against BDM-MPC / ADM-MPC on the DFIG). Its Tables 2-3:
CPS 0.6103 / 0.6502 / 0.6525 s, RPS 0.6432 / 0.6651 / 0.6684 s; the "increase of CCT" is
relative to CPS with AVR+PSS.

Procedure (choices documented in ``trainers/studies/cct.md``):

* fault: :class:`envs.faults.BusFault` at ``bus`` (B3-1), resistance 0 (bolted), on at
  ``t = 0`` and cleared at ``t_clear`` (the clearing time is the fault duration); the network
  returns to the pre-fault topology (no line is tripped: a bus fault clears without switching
  a line out, as the paper describes none);
* one simulation per candidate clearing time, of ``t_clear + post_fault_window`` seconds, wind
  held (``run_controlled`` in :mod:`trainers.studies.fault`);
* **instability**: loss of synchronism, i.e. the spread (max - min) of the synchronous machines'
  rotor angles exceeds 180 degrees at any time of the run (the run stops there); a run that
  leaves the plant model's validity (the DC link of a DFIG collapses below 10 % of nominal,
  where Eq. 37 divides by Vdc) is also counted as *not stable*, and its reason is kept: the
  result then says which mechanism bounds the clearing time (``limiting_mechanism``);
* **bisection** (:func:`bisect_clearing_time`) on ``[lower, upper]``: both ends are simulated
  first; if the upper end is stable the CCT is reported as ``> upper`` (status ``"> bracket"``),
  if the lower end is unstable as ``< lower``; otherwise the bracket is halved until it is at
  most ``tol`` (1 ms) wide. The CCT reported is the largest clearing time *found stable*
  (``cct_s = lower end of the final bracket``), with the first unstable one beside it.

The DC-link protection (1900 V) is not acted on (the paper's runs do not model it); the first
time it would have tripped in the run at the CCT is reported.

MPC objectives: ``bdm`` / ``adm`` track the outputs (Eq. 30, the trainer's adapter);
``bdm-eq38`` / ``adm-eq38`` are the Eq. 38 state regulator and ``bdm-trk38`` / ``adm-trk38`` the
tracking objective on the same controller structure (``trainers.studies.fault.run_controlled``);
the state weights come from one baseline run of a reference fault (:class:`CCTConfig`,
``eq38_scales``, ``eq38_reference_clearing_s``). Every MPC is built and warm-started on the
plant without the fault (the fault is on at t = 0).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

__all__ = [
    "BisectionResult",
    "bisect_clearing_time",
    "CCTConfig",
    "PAPER_CCT",
    "paper_system",
    "classify_run",
    "critical_clearing_time",
    "run_cct",
    "quick_config",
    "markdown_table",
    "cli_cct",
]

#: the MPC controller names (``trainers.studies.fault.MPC_KINDS``)
MPC_KINDS = ("bdm", "adm", "bdm-eq38", "adm-eq38", "bdm-trk38", "adm-trk38")
#: the paper's Tables 2-3, seconds (its transient MPC is the Eq. 38 reading of its objective, so an
#: ``-eq38`` row is compared with the same paper number as its plain row)
PAPER_CCT = {("cps", "avr-pss"): 0.6103, ("cps", "bdm"): 0.6502, ("cps", "adm"): 0.6525,
             ("rps", "pi"): 0.6432, ("rps", "bdm"): 0.6651, ("rps", "adm"): 0.6684}


def paper_system(case: str) -> str:
    """The paper's system a built-in case reconstructs (``"rps"`` or ``"cps"``: its prefix;
    ``rps-sg2w`` and ``rps-t1`` are readings of the same RPS, ``envs/cases/README.md``), or the
    name itself for another case (no paper number)."""
    return case.split("-")[0] if case.split("-")[0] in ("rps", "cps") else case


@dataclass(frozen=True)
class BisectionResult:
    """Outcome of :func:`bisect_clearing_time`.

    Attributes
    ----------
    status : str
        ``"ok"`` (bracketed), ``"> bracket"`` (stable at the upper end), ``"< bracket"``
        (unstable at the lower end).
    cct_s : float or None
        Largest clearing time found stable (s); None when ``"< bracket"``.
    first_unstable_s : float or None
        Smallest clearing time found not stable (s); None when ``"> bracket"``.
    width_s : float or None
        ``first_unstable_s - cct_s`` (s): the CCT's uncertainty.
    converged : bool
        Whether the width reached ``tol`` within the evaluation budget.
    evaluations : tuple
        ``(t_clear, stable, reason)`` of every simulation, in order.
    """

    status: str
    cct_s: float | None
    first_unstable_s: float | None
    width_s: float | None
    converged: bool
    evaluations: tuple

    def describe(self) -> str:
        """``"0.6103 s (+/- 0.5 ms)"``, ``"> 1.5 s"`` or ``"< 0.02 s"``."""
        if self.status == "> bracket":
            return f"> {self.cct_s:g} s (bracket)"
        if self.status == "< bracket":
            return f"< {self.first_unstable_s:g} s (bracket)"
        return f"{self.cct_s:.4f} s (next unstable {self.first_unstable_s:.4f} s)"


def bisect_clearing_time(is_stable: Callable[[float], Any], lower: float, upper: float, tol: float = 1e-3,
                         max_evaluations: int | None = None) -> BisectionResult:
    """Find the critical clearing time of a monotone stability test by bisection.

    Parameters
    ----------
    is_stable : callable
        ``is_stable(t_clear) -> bool`` or ``-> (bool, reason)``; assumed stable below the CCT and
        unstable above it.
    lower, upper : float
        The bracket, s (``0 <= lower < upper``).
    tol : float
        Width of the final bracket, s (default 1 ms).
    max_evaluations : int, optional
        Budget of calls including the two ends (at least 2); ``converged`` is False if it stops
        the search before ``tol``.

    Returns
    -------
    BisectionResult
    """
    for name, v in (("lower", lower), ("upper", upper), ("tol", tol)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise ValueError(f"{name} must be a finite number of seconds, got {v!r}")
    if not (0 <= lower < upper):
        raise ValueError(f"expected 0 <= lower < upper, got lower={lower!r}, upper={upper!r}")
    if tol <= 0:
        raise ValueError(f"tol must be > 0 s, got {tol!r}")
    if max_evaluations is not None and max_evaluations < 2:
        raise ValueError(f"max_evaluations must be at least 2 (the two ends), got {max_evaluations!r}")
    evals = []

    def test(t):
        out = is_stable(float(t))
        ok, reason = (out if isinstance(out, tuple) else (out, None))
        evals.append((float(t), bool(ok), reason))
        return bool(ok)

    if test(upper):
        return BisectionResult("> bracket", float(upper), None, None, False, tuple(evals))
    if not test(lower):
        return BisectionResult("< bracket", None, float(lower), None, False, tuple(evals))
    lo, hi = float(lower), float(upper)
    while hi - lo > tol and (max_evaluations is None or len(evals) < max_evaluations):
        mid = 0.5 * (lo + hi)
        if test(mid):
            lo = mid
        else:
            hi = mid
    return BisectionResult("ok", lo, hi, hi - lo, hi - lo <= tol, tuple(evals))


@dataclass(frozen=True)
class CCTConfig:
    """Configuration of the CCT study.

    Attributes
    ----------
    runs : tuple of (str, str)
        (case, controller) pairs: a built-in case (``envs.case.list_cases()``) or a case file
        (e.g. one written by ``torchmpc import``) with its built-in
        control (``pi`` with a DFIG, ``avr-pss`` without: ``trainers.studies.fault_run.builtin_control``)
        or an MPC on its controlled generator (``controlled_generator``: the DFIG, or SG3 of
        ``cps``): ``bdm`` / ``adm``, ``bdm-eq38`` / ``adm-eq38`` (the same MPCs with the Eq. 38
        state-regulator objective), ``bdm-trk38`` / ``adm-trk38`` (``trainers.studies.fault.run_controlled``;
        cct.md). The rows of every ``rps*`` (``cps*``) case are compared with the paper's RPS
        (CPS) numbers (:func:`paper_system`).
    bus : str
        Faulted bus (B3-1).
    resistance : float
        Fault resistance, pu on 100 MVA (0 = bolted).
    lower, upper : float
        Bisection bracket of the clearing time, s.
    tol : float
        Bisection tolerance, s (1 ms).
    max_evaluations : int or None
        Budget of simulations per (case, controller) (None: until ``tol``).
    post_fault_window : float
        Simulated time after clearing, s, within which loss of synchronism is looked for.
    control_dt : float
        Control interval of the MPC closed loop, s.
    dt : float or None
        Plant RK4 step, s (None: the plant's default).
    eq38_scales : str
        Scales of the Eq. 38 state weights (``W_x,i = 1/scale_i^2``): ``"baseline"`` each
        regulated state's largest excursion under the built-in control (AVR+PSS / PI) in the
        reference fault (below); ``"unit"`` 1 pu for every state.
    eq38_reference_clearing_s : float
        Clearing time of the reference fault (the study's fault, cleared after this many seconds,
        simulated for ``post_fault_window`` more) whose baseline run gives the ``"baseline"``
        scales; one set of weights for the whole bisection (weights that moved with the
        candidate clearing time would make the stability test non-monotone).
    sensitivity_sg3_mw : float or None
        Also compute the CPS AVR+PSS CCT with SG3 dispatched at this many MW (default 700: SG2's
        dispatch, the other reading of "the same parameters with SG2"); reported as a separate,
        labelled row (a sensitivity, not a result). None: skip.
    logdir : str
        Root of the run folder (``torchmpc run cct``).
    frt : bool
        Every DFIG's fault ride-through in force (``envs.frt``), the same for every controller
        (default on).
    batch : bool
        Run the built-in control's bisection (AVR+PSS / PI) through the batched compiled plant
        (``trainers.studies.fault_run.run_builtin_batch``, one plant built per case and shared by
        the evaluations; the same trajectories as ``batch=False``, ``tests/test_batch.py``;
        default on: measured faster, ``torchmpc bench --only batch``). The MPC runs are not
        batched.
    """

    runs: tuple[tuple[str, str], ...] = (("cps", "avr-pss"), ("cps", "bdm"), ("cps", "adm"), ("cps", "bdm-eq38"), ("cps", "adm-eq38"),
                   ("cps", "bdm-trk38"), ("cps", "adm-trk38"),
                   ("rps", "pi"), ("rps", "bdm"), ("rps", "adm"), ("rps", "bdm-eq38"), ("rps", "adm-eq38"),
                   ("rps-sg2w", "pi"), ("rps-sg2w", "bdm"), ("rps-sg2w", "adm"),
                   ("rps-t1-sg2w", "pi"), ("rps-t1-sg2w", "bdm"), ("rps-t1-sg2w", "adm"),
                   ("cps-sg2w", "avr-pss"))
    bus: str = "B3-1"
    resistance: float = 0.0
    lower: float = 0.01
    upper: float = 1.5
    tol: float = 1e-3
    max_evaluations: int | None = None
    post_fault_window: float = 10.0
    control_dt: float = 0.001
    dt: float | None = None
    eq38_scales: str = "baseline"
    eq38_reference_clearing_s: float = 0.1
    sensitivity_sg3_mw: float | None = 700.0
    logdir: str = "runs"
    batch: bool = True
    frt: bool = True

    def __post_init__(self):
        for name in ("batch", "frt"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"CCTConfig.{name}: expected a bool, got {getattr(self, name)!r}")
        try:
            runs = tuple((str(c), str(k)) for c, k in self.runs)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"CCTConfig.runs: expected (case, controller) pairs, got {self.runs!r}") from exc
        from envs.case import load_case
        from envs.errors import CaseError

        from trainers.studies.fault_run import builtin_control

        bad = []
        for c, k in runs:
            try:
                ok = k in MPC_KINDS or k == builtin_control(load_case(c))
            except (CaseError, OSError, KeyError, ValueError):
                ok = False
            if not ok:
                bad.append((c, k))
        if bad or not runs:
            raise ValueError(f"CCTConfig.runs: unsupported (case, controller) pairs {bad}; expected a built-in case "
                             f"(envs.case.list_cases()) or a case file with its built-in control (pi for a case with a DFIG, "
                             f"avr-pss without) or one of {', '.join(MPC_KINDS)}")
        object.__setattr__(self, "runs", runs)
        for name in ("resistance", "lower", "upper", "tol", "post_fault_window", "control_dt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"CCTConfig.{name}: expected a finite number >= 0, got {v!r}")
        if not self.lower < self.upper:
            raise ValueError(f"CCTConfig: expected lower < upper, got {self.lower!r}, {self.upper!r}")
        if self.tol <= 0 or self.post_fault_window <= 0:
            raise ValueError("CCTConfig: tol and post_fault_window must be > 0")
        if self.eq38_scales not in ("baseline", "unit"):
            raise ValueError(f"CCTConfig.eq38_scales: expected 'baseline' or 'unit', got {self.eq38_scales!r}")
        r = self.eq38_reference_clearing_s
        if not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise ValueError(f"CCTConfig.eq38_reference_clearing_s: expected a positive number of seconds, got {r!r}")


def classify_run(traj) -> tuple[bool, str | None]:
    """(stable, reason) of one post-fault run: stable iff it completed with SG spread <= 180 deg."""
    s = traj.summary()
    if s["stable"]:
        return True, None
    if s["max_angle_spread_deg"] > 180.0:
        return False, "loss of synchronism"
    reason = s.get("stop_reason") or "did not complete"
    if "DC-link collapse" in reason:
        return False, "DC-link collapse (plant model validity)"
    return False, reason


def critical_clearing_time(case: str, controller: str, config: CCTConfig | None = None, *,
                           controller_config=None, simulator: Callable | None = None) -> dict[str, Any]:
    """The CCT of one (case, controller) by bisection; returns a JSON-ready dict.

    Parameters
    ----------
    case, controller : str
        See :class:`CCTConfig`.
    config : CCTConfig
    controller_config : optional
        Passed to the MPC adapters.
    simulator : callable, optional
        ``simulator(t_clear) -> Trajectory`` replacing the plant run (tests).

    Returns
    -------
    dict
        ``cct_s``, ``first_unstable_s``, ``width_s``, ``status``, ``converged``,
        ``limiting_mechanism`` (reason of the first unstable run at the final upper end),
        ``evaluations`` (t_clear, stable, reason, max_angle_spread_deg, wall_s),
        ``protection_trip_time_at_cct_s``, ``max_angle_spread_at_cct_deg``, ``wall_s``, ``paper_cct_s``.
    """
    from envs.faults import BusFault
    from trainers.studies.fault import (REGULATED_STATES, builtin_control, controlled_generator, run_builtin_batch,
                                        run_controlled, split_kind, state_scales)

    cfg = config or CCTConfig()
    details: dict[float, dict] = {}
    cname = case if isinstance(case, str) else case.name
    base_kind, objective = split_kind(controller)
    scales = None
    if objective == "eq38" and simulator is None:
        gen = controlled_generator(case)
        machine = "dfig" if builtin_control(case) == "pi" else "sg"
        states = REGULATED_STATES[machine]
        if cfg.eq38_scales == "unit":
            scales = (1.0,) * len(states)
        else:   # the built-in control's excursions in the reference fault
            from envs.simulate import simulate

            tr = cfg.eq38_reference_clearing_s
            from trainers.experiments import case_with_frt

            ref = simulate(case_with_frt(case, cfg.frt), events=[BusFault(cfg.bus, cfg.resistance, t_on=0.0, t_clear=tr)],
                           duration=tr + cfg.post_fault_window)
            scales = state_scales(ref, gen, states)
    meta: dict = {}
    batched = cfg.batch and controller in ("pi", "avr-pss")
    plants: dict = {}

    def sim(tc):
        if simulator is not None:
            return simulator(tc)
        ev = BusFault(cfg.bus, cfg.resistance, t_on=0.0, t_clear=tc)
        if batched:
            traj = run_builtin_batch(case, controller, [([ev], None)], tc + cfg.post_fault_window, dt=cfg.dt,
                                     stop_on_instability=True, plants=plants, frt=cfg.frt)[0]
            if isinstance(traj, Exception):
                raise traj
            return traj
        traj = run_controlled(case, controller, [ev], tc + cfg.post_fault_window, control_dt=cfg.control_dt,
                              dt=cfg.dt, stop_on_instability=True, controller_config=controller_config,
                              state_scales_pu=scales, frt=cfg.frt)
        if "eq38" in traj.meta and not meta:
            meta.update(traj.meta["eq38"], control_dt_s=traj.meta["control_dt_s"])
        return traj

    def is_stable(tc):
        t0 = time.perf_counter()
        traj = sim(tc)
        ok, reason = classify_run(traj)
        s = traj.summary()
        details[tc] = {"t_clear_s": tc, "stable": ok, "reason": reason,
                       "max_angle_spread_deg": s["max_angle_spread_deg"],
                       "protection_trip_time_s": s["protection_trip_time_s"],
                       "t_end_s": s["t_end_s"], "wall_s": time.perf_counter() - t0}
        return ok, reason

    t0 = time.perf_counter()
    res = bisect_clearing_time(is_stable, cfg.lower, cfg.upper, cfg.tol, cfg.max_evaluations)
    wall = time.perf_counter() - t0
    evals = [details[t] for t, _, _ in res.evaluations]
    at_cct = details.get(res.cct_s, {}) if res.cct_s is not None else {}
    at_unstable = details.get(res.first_unstable_s, {}) if res.first_unstable_s is not None else {}
    return {
        "case": case if isinstance(case, str) else case.name, "controller": controller, "status": res.status, "cct_s": res.cct_s,
        "first_unstable_s": res.first_unstable_s, "width_s": res.width_s, "converged": res.converged,
        "tol_s": cfg.tol, "bracket_s": [cfg.lower, cfg.upper],
        "limiting_mechanism": at_unstable.get("reason"),
        "protection_trip_time_at_cct_s": at_cct.get("protection_trip_time_s"),
        "max_angle_spread_at_cct_deg": at_cct.get("max_angle_spread_deg"),
        "evaluations": evals, "n_evaluations": len(evals), "wall_s": wall,
        "mean_wall_per_simulation_s": wall / max(1, len(evals)),
        "paper_cct_s": PAPER_CCT.get((paper_system(cname), base_kind)),
        "describe": res.describe(),
        **({"eq38": meta} if meta else {}),
    }


def run_cct(config: CCTConfig | None = None, out_dir: str | Path = "runs/cct", *, logger=None,
            controller_config=None, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run every (case, controller) of the study; write ``metrics.json`` and ``cct.png``
    (:func:`validate` first: a bad configuration, e.g. an unknown bus, raises before ``out_dir`` is
    created).

    A controller that cannot be built (``ControllerUnavailable``) or whose simulation raises (a
    controller error mid-run) is recorded under ``not_run`` with the reason; the others go on.
    """
    import json

    from trainers.config import to_dict
    from trainers.logger import jsonable
    from trainers.studies.fault import ControllerUnavailable

    cfg = validate(config or CCTConfig(), out_dir=out_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results, not_run = [], {}
    for case, kind in cfg.runs:
        try:
            r = critical_clearing_time(case, kind, cfg, controller_config=controller_config)
        except ControllerUnavailable as exc:
            not_run[f"{case}/{kind}"] = str(exc)
            continue
        except Exception as exc:  # a controller / plant error in one of its simulations
            not_run[f"{case}/{kind}"] = f"failed: {type(exc).__name__}: {exc}"
            if progress:
                progress(f"cct {case} {kind}: FAILED {type(exc).__name__}: {exc}")
            continue
        results.append(r)
        if progress:
            progress(f"cct {case} {kind}: {r['describe']} [{r['limiting_mechanism']}] "
                     f"({r['n_evaluations']} simulations, {r['wall_s']:.1f} s)")
    if cfg.sensitivity_sg3_mw is not None and ("cps", "avr-pss") in cfg.runs:
        from envs.case import load_case

        variant = load_case("cps").replace_generator("SG3", p_mw=float(cfg.sensitivity_sg3_mw))
        r = critical_clearing_time(variant, "avr-pss", cfg)
        r["case"] = "cps"
        r["variant"] = f"SG3 at {cfg.sensitivity_sg3_mw:g} MW (sensitivity)"
        results.append(r)
        if progress:
            progress(f"cct cps avr-pss, {r['variant']}: {r['describe']}")
    base = next((r["cct_s"] for r in results if (r["case"], r["controller"]) == ("cps", "avr-pss")
                 and r["status"] == "ok" and not r.get("variant")), None)
    for r in results:
        comparable = r["status"] == "ok" and r["limiting_mechanism"] == "loss of synchronism" and not r.get("variant")
        r["increase_vs_cps_avr_pss"] = (r["cct_s"] / base - 1.0) if (base and comparable) else None
    figures = []
    if results:
        figures.append(plot_cct(results, out / "cct.png").name)
    metrics = {"study": "cct", "config": to_dict(cfg), "results": results, "not_run": not_run,
               "figures": figures, "units": {"cct_s": "s", "width_s": "s"}}
    if logger is not None:
        logger.write_json("metrics.json", metrics)
    else:
        (out / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2, sort_keys=True) + "\n")
    return metrics


def plot_cct(results: list, path: Path, dpi: int = 70) -> Path:
    """Bars of our CCTs beside the paper's (Tables 2-3); '>' bars hatched at the bracket end."""
    from trainers.studies.fault import LABELS, _plt

    plt = _plt()
    import textwrap

    fig, ax = plt.subplots(figsize=(max(7.5, 1.0 * len(results) + 1.5), 4.2))
    xs, labels = [], []
    for i, r in enumerate(results):
        ours = r["cct_s"] if r["cct_s"] is not None else 0.0
        comparable = r["status"] == "ok" and r["limiting_mechanism"] == "loss of synchronism"
        ax.bar(i - 0.2, ours, 0.4, color="C0", hatch=None if comparable else "//", alpha=1.0 if comparable else 0.5,
               label="ours" if i == 0 else None)
        if not comparable:
            if r["status"] == "> bracket":
                txt = f"> {r['cct_s']:g}"
            elif r["status"] == "< bracket":
                txt = f"< {r['first_unstable_s']:g}"
            else:
                txt = f"{ours:.3f}"
            ax.text(i - 0.2, ours + 0.02, txt + "\n(DC link)" if "DC-link" in (r["limiting_mechanism"] or "") else txt,
                    ha="center", fontsize=7)
        if r["paper_cct_s"] is not None:
            ax.bar(i + 0.2, r["paper_cct_s"], 0.4, color="C7", label="paper" if i == 0 else None)
        xs.append(i)
        var = "\nSG3 " + r["variant"].split(" at ")[1].split(" (")[0] if r.get("variant") else ""
        name = textwrap.fill(LABELS.get(r["controller"], r["controller"]), 12)
        labels.append(f"{r['case'].upper()}\n{name}{var}")
    ax.set_xticks(xs, labels, fontsize=7)
    ax.set_ylabel("CCT (s)", fontsize=9)
    ax.set_title("CCT, bolted fault at B3-1 (hatched: not a loss-of-synchronism CCT, not comparable)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def markdown_table(metrics: dict) -> str:
    """Our CCTs beside the paper's."""
    from trainers.studies.fault import LABELS

    lines = ["| system | controller | paper CCT (s) | ours (s) | ours - paper | bracket width (ms) | limited by | "
             "increase vs CPS AVR+PSS (paper / ours) | simulations | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    paper_base = PAPER_CCT[("cps", "avr-pss")]
    for r in metrics["results"]:
        p = r["paper_cct_s"]
        ours = (f"{r['cct_s']:.4f}" if r["status"] == "ok" else
                (f"> {r['cct_s']:g}" if r["status"] == "> bracket" else f"< {r['first_unstable_s']:g}"))
        inc_p = f"{(p / paper_base - 1) * 100:.2f} %" if p else "-"
        inc_o = f"{r['increase_vs_cps_avr_pss'] * 100:.2f} %" if r.get("increase_vs_cps_avr_pss") is not None else "-"
        width = f"{r['width_s'] * 1e3:.2f}" if r["width_s"] is not None else "-"
        comparable = r["status"] == "ok" and r["limiting_mechanism"] == "loss of synchronism"
        diff = (f"{r['cct_s'] - p:+.4f} s ({(r['cct_s'] / p - 1) * 100:+.1f} %)" if (p and comparable)
                else "not comparable")
        system = r["case"].upper() + (f", {r['variant']}" if r.get("variant") else "")
        lines.append(f"| {system} | {LABELS.get(r['controller'], r['controller'])} | "
                     f"{p if p is not None else '-'} | {ours} | {diff} | {width} | {r['limiting_mechanism'] or '-'} | "
                     f"{inc_p} / {inc_o} | {r['n_evaluations']} | {r['wall_s']:.1f} |")
    return "\n".join(lines)


def quick_config() -> CCTConfig:
    """A reduced study for tests and ``reproduce --quick``: a 0.5 s window, 3 simulations each, every
    (case, controller) of the paper and one of each study variant (ADM-MPC Eq. 38 on CPS and RPS,
    BDM-MPC tracking on the Eq. 38 structure on CPS)."""
    runs = (("cps", "avr-pss"), ("cps", "bdm"), ("cps", "adm"), ("cps", "adm-eq38"), ("cps", "bdm-trk38"),
            ("rps", "pi"), ("rps", "bdm"), ("rps", "adm"), ("rps", "adm-eq38"))
    return CCTConfig(runs=runs, post_fault_window=0.5, max_evaluations=3)


def validate(cfg: CCTConfig, opts=None, *, out_dir=None) -> CCTConfig:
    """The checks of ``torchmpc run cct`` before any work (``trainers.validation``); writes nothing.

    Types (no NaN or infinity), the controllers (``opts.controllers``, ``--controller``: those of
    ``cfg.runs``, ``all`` = every pair; only their pairs are kept), every case and the faulted
    ``bus`` in it (else the nearest and the list), ``max_evaluations`` (null or >= 2),
    ``sensitivity_sg3_mw`` (null or positive), positive ``dt``, and ``logdir`` (writable, not a
    file). Returns the configuration the study runs.
    With ``out_dir`` (the study's own runner, :func:`run_cct`) that folder is checked
    instead of ``logdir``.
    """
    import dataclasses

    from trainers.config import check
    from trainers.validation import check_case, check_name, check_number, check_study_output, expand_controllers

    cfg = check(cfg)
    wanted = tuple(getattr(opts, "controllers", ()) or ())
    if wanted:
        present = tuple(dict.fromkeys(k for _, k in cfg.runs))
        kinds = expand_controllers(wanted, default=present, every=present)
        cfg = dataclasses.replace(cfg, runs=tuple(r for r in cfg.runs if r[1] in kinds))
    for case in dict.fromkeys(c for c, _ in cfg.runs):
        check_name("bus", cfg.bus, check_case(case, "runs").bus_names, "bus")
    check_number(cfg.max_evaluations, "max_evaluations", minimum=2, integer=True, none=True)
    check_number(cfg.sensitivity_sg3_mw, "sensitivity_sg3_mw", minimum=0.0, low_open=True, none=True)
    check_number(cfg.dt, "dt", minimum=0.0, low_open=True, none=True)
    check_number(cfg.control_dt, "control_dt", minimum=0.0, low_open=True)
    check_study_output(cfg.logdir, out_dir)
    return cfg


def run_experiment(cfg: CCTConfig, opts=None) -> list:
    """``torchmpc run cct``: the study in one run folder; returns one ``RunRecord``.

    :func:`validate` first; ``opts.controllers`` (``--controller``) keeps only the (case,
    controller) pairs of those controllers (``all``: every pair of ``cfg.runs``).
    """
    from trainers.config import markdown_table as cfg_table, save_json
    from trainers.experiments import RunRecord
    from trainers.logger import RunLogger, run_dir

    cfg = validate(cfg, opts)
    runs = cfg.runs
    label = "-".join(dict.fromkeys(k for _, k in runs))
    folder = run_dir(cfg.logdir, "cct", label, 0)
    with RunLogger(folder) as lg:
        save_json(cfg, folder / "config.json")
        lg.text("config", cfg_table(cfg))
        metrics = run_cct(cfg, folder, logger=lg)
        for name in metrics["figures"]:
            lg.image_file(f"cct/{Path(name).stem}", folder / name)
        table = markdown_table(metrics)
        lg.text("cct/table", table)
    return [RunRecord(label, folder, {"reason": None, "cct": {f"{r['case']}/{r['controller']}": r["cct_s"]
                                                              for r in metrics["results"]}}, summary=table)]


def cli_cct(args) -> int:
    """Run the study from parsed arguments (``out``, ``quick``); returns an exit code."""
    cfg = quick_config() if getattr(args, "quick", False) else CCTConfig()
    metrics = run_cct(cfg, getattr(args, "out", "runs/cct"), progress=print)
    print(markdown_table(metrics))
    return 0


# registered with the trainer's experiment registry (``torchmpc run cct`` / ``torchmpc list``)
from trainers.experiments import register  # noqa: E402  (the registry imports this module)

register("cct", "critical clearing time by bisection, bolted fault at B3-1: CPS (AVR+PSS, BDM-MPC, ADM-MPC "
         "on SG3) and RPS (PI, BDM-MPC, ADM-MPC on the DFIG) (paper Tables 2-3)", CCTConfig, run_experiment,
         validate)
