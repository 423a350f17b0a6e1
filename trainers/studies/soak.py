"""The ``soak`` study: every DFIG controller over many seeds of turbulent wind (issue 13).

``torchmpc run soak`` runs the ``mppt`` closed loop (``rps``, 10 ms, ``plant.wind=turbulent``) for
each controller of :attr:`SoakConfig.controllers` on each seed of :attr:`SoakConfig.seeds`, and
reports per controller

* the runs that complete ``duration`` seconds, and how the others end (reason, time);
* RMS and maximum |P error| (pu), over the completed runs (median, worst) and per run;
* the DC-link voltage range (V) and the smallest terminal voltage;
* the weights (MPC controllers): the normalised entropy ``H(w) / log n`` (1 = uniform,
  0 = one-hot), the share of logged samples whose largest weight is on the bank member nearest
  in slip to the measured operating slip, the share with a largest weight above 0.99 on a member
  that is not the nearest (the lock-out signature), and the mean weight on the nearest member;
* skipped online updates and bounded-QP fallbacks,

as a table (``soak.md`` beside ``metrics.json``), a figure (``soak.png``) and TensorBoard
scalars (``study/soak/<controller>/<metric>`` with the seed as the step).

Controllers: ``pi``, ``bdm``, ``adm`` (the trainer's defaults, including the bound on the
network's outputs, ``controller.output_bound``) and ``adm-paper``: ADM-MPC with the paper's literal
rule (``controller.output_bound=null``), so the study shows the lock-out and its fix on the same
seeds. The ADM learning rate is tuned once per ADM variant by the ``mppt`` experiment's own
procedure (``trainers.experiments.tune_rate``; its calibration episode has a fixed seed, so every
run would get the same rate) and given to every run.

Seeds: the bound was chosen on seeds 0-9 (``trainers/studies/lockout.md``); the default seeds
100-119 were not used for any choice.

Each run is an ordinary ``mppt``-style run folder (config, checkpoints, events, metrics) under
the study's work folder; ``workers`` > 1 runs them in parallel processes (each run is
deterministic given its seed, so the result does not depend on ``workers``).

Resuming: each finished run's row (and each tuned rate) is also written to ``<work>/rows/`` with
the job's key in its name and content (the configuration fields that shape the run, the seed, the rate, and a hash of
the package's source and case files). Invoked again on the same work folder (after Ctrl-C, a
crash, or with more seeds), the study reuses every row whose key matches and runs the rest; a
change of code or configuration changes the key, so no stale row is reused.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np

__all__ = ["SoakConfig", "SOAK_CONTROLLERS", "weight_statistics", "run_soak", "summarise", "markdown_table",
           "quick_config", "validate", "run_experiment"]

#: the study's controller names; ``adm-paper`` is ADM-MPC with ``controller.output_bound=null``
SOAK_CONTROLLERS = ("pi", "bdm", "adm", "adm-paper")
LABELS = {"pi": "PI", "bdm": "BDM-MPC", "adm": "ADM-MPC", "adm-paper": "ADM-MPC, paper rule (no output bound)"}
#: a largest weight above this counts as locked onto one member
LOCK_WEIGHT = 0.99


@dataclass(frozen=True)
class SoakConfig:
    """Configuration of the ``soak`` study.

    Attributes
    ----------
    case : str
        Built-in case or case file (a DFIG case).
    duration : float
        Simulated seconds per run.
    control_dt : float
        Control sample time, s.
    seeds : tuple of int
        One run per seed and controller (wind series and network initialisation).
    controllers : tuple of str
        Some of :data:`SOAK_CONTROLLERS`.
    workers : int
        Parallel processes (1: in this process).
    logdir : str
        Root of the study folder (``torchmpc run soak``).
    log_every : int
        Logging period of each run, in control samples (also the decimation of the weight
        statistics).
    tensorboard : bool
        TensorBoard events of each run (the study's own summary events are always written by
        ``torchmpc run soak``).
    """

    case: str = "rps"
    duration: float = 600.0
    control_dt: float = 0.01
    seeds: tuple[int, ...] = tuple(range(100, 120))
    controllers: tuple[str, ...] = SOAK_CONTROLLERS
    workers: int = 1
    logdir: str = "runs"
    log_every: int = 10
    tensorboard: bool = True


def quick_config() -> SoakConfig:
    """A reduced study for tests and ``reproduce --quick``: one seed of 0.5 s."""
    return SoakConfig(duration=0.5, seeds=(100,), tensorboard=False)


def weight_statistics(weights, slip, member_slips) -> dict:
    """Statistics of a weight history.

    Parameters
    ----------
    weights : (T, n) array
        The weights used at the logged samples.
    slip : (T,) array
        The measured operating slip at the same samples.
    member_slips : (n,) sequence
        The bank members' slips.

    Returns
    -------
    dict
        ``entropy_mean``, ``entropy_min`` (``H(w) / log n``), ``nearest_argmax_share`` (share of
        samples whose largest weight is on the member nearest in slip), ``nearest_weight_mean``,
        ``locked_share`` (largest weight above :data:`LOCK_WEIGHT`), ``locked_far_share`` (the same on a
        member that is not the nearest); all None for an empty history.
    """
    W = np.asarray(weights, dtype=float)
    s = np.asarray(slip, dtype=float)
    m = np.asarray(member_slips, dtype=float)
    if W.ndim != 2 or W.shape[1] != m.size or s.shape != (W.shape[0],):
        raise ValueError(f"weight_statistics: expected weights (T, {m.size}) and slip (T,), got "
                         f"{W.shape} and {s.shape}")
    keys = ("entropy_mean", "entropy_min", "nearest_argmax_share", "nearest_weight_mean", "locked_share",
            "locked_far_share")
    if W.shape[0] == 0:
        return dict.fromkeys(keys)
    p = np.clip(W, 0.0, None)
    p = p / p.sum(1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(p > 0, p * np.log(p), 0.0).sum(1) / math.log(m.size) if m.size > 1 else np.zeros(len(p))
    nearest = np.abs(s[:, None] - m[None, :]).argmin(1)
    rows = np.arange(len(p))
    on_nearest = p.argmax(1) == nearest
    locked = p.max(1) > LOCK_WEIGHT
    return {"entropy_mean": float(h.mean()), "entropy_min": float(h.min()),
            "nearest_argmax_share": float(on_nearest.mean()),
            "nearest_weight_mean": float(p[rows, nearest].mean()),
            "locked_share": float(locked.mean()), "locked_far_share": float((locked & ~on_nearest).mean())}


def _mppt_config(cfg: SoakConfig, kind: str, seed: int, work: Path, eta: Optional[float]):
    """The ``mppt`` configuration of one run of the study."""
    from trainers.config import apply_overrides
    from trainers.studies.mppt import MPPTConfig

    sets = [f"plant.case={cfg.case}", f"plant.duration={cfg.duration!r}", f"plant.control_dt={cfg.control_dt!r}",
            "plant.wind=turbulent", f"run.seed={seed}", f"controller.seed={seed}", f"run.logdir={work}",
            f"run.log_every={cfg.log_every}", f"run.tensorboard={'true' if cfg.tensorboard else 'false'}",
            "run.figures=false", "run.checkpoint_every_s=60.0"]
    if kind == "adm-paper":
        sets.append("controller.output_bound=null")
    if eta is not None:
        sets.append(f"controller.eta={eta!r}")
    return apply_overrides(MPPTConfig(), sets)


def _base_kind(kind: str) -> str:
    return "adm" if kind.startswith("adm") else kind


def _one_run(job: tuple) -> dict:
    """One run of the study (module level: picklable for the worker processes)."""
    cfg, kind, seed, work, eta = job
    from trainers.experiments import run_controller

    mcfg = _mppt_config(cfg, kind, seed, Path(work), eta)
    rec = run_controller(_base_kind(kind), mcfg, experiment=f"soak-{kind}", progress=False)
    m = rec.metrics
    row = {"controller": kind, "seed": seed, "run_dir": str(rec.run_dir), "completed": not m["terminated"]
           and m["duration_s"] >= cfg.duration - 1e-9, "end_s": m["duration_s"], "reason": m["reason"],
           "p_rmse": m["p_rmse"], "p_max_abs_err": m["p_max_abs_err"], "q_rmse": m["q_rmse"],
           "vdc_min_v": m["vdc_min_v"], "vdc_max_v": m["vdc_max_v"], "vt_min": m["vt_min"],
           "skipped_updates": m["skipped_updates"], "qp_fallbacks": m["qp_fallbacks"],
           "final_weights": m["final_weights"], "wall_s": m["wall_s"], "eta": eta}
    hist = rec.history
    if "weights" in hist and "bank" in m:
        W = np.asarray(hist["weights"])
        row.update(weight_statistics(W, np.asarray(hist["slip"])[:len(W)], m["bank"]["slips"]))
    return row


def _tuned_etas(cfg: SoakConfig, work: Path, code: str) -> dict:
    """``{kind: eta}`` for the ADM variants, by the ``mppt`` tuning procedure (module docstring);
    a rate saved under ``work/rows`` with the same key is reused."""
    from trainers.experiments import tune_rate

    etas = {}
    for kind in cfg.controllers:
        if _base_kind(kind) == "adm":
            key = _key(cfg, kind, None, None, code)
            path = _row_path(work, f"eta_{kind}", key)
            eta = _load_row(path, key)
            if eta is None:
                settings, _ = tune_rate("adm", _mppt_config(cfg, kind, cfg.seeds[0], work, None))
                eta = float(settings.eta)
                _save_row(path, key, eta)
            etas[kind] = float(eta)
    return etas


_SOURCES = ("envs", "torchmpc", "trainers")


def source_hash() -> str:
    """A hash of the package's Python sources and case files (``envs``, ``torchmpc``, ``trainers``):
    part of every job key, so that a row computed by other code is never reused."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for pkg in _SOURCES:
        for f in sorted((root / pkg).rglob("*")):
            if f.suffix in (".py", ".json") and "__pycache__" not in f.parts:
                h.update(f.relative_to(root).as_posix().encode())
                h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:16]


def _key(cfg: SoakConfig, kind: str, seed, eta, code: str) -> dict:
    return {"case": cfg.case, "duration": cfg.duration, "control_dt": cfg.control_dt, "log_every": cfg.log_every,
            "tensorboard": cfg.tensorboard, "controller": kind, "seed": seed, "eta": eta, "code": code}


def _row_path(work: Path, name: str, key: dict) -> Path:
    """``work/rows/<name>_<hash of key>.json``: rows of other configurations or code sit beside it."""
    h = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
    return work / "rows" / f"{name}_{h}.json"


def _load_row(path: Path, key: dict):
    """The saved row at ``path`` if its key is ``key`` (else None)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc.get("row") if isinstance(doc, dict) and doc.get("key") == key else None


def _save_row(path: Path, key: dict, row) -> None:
    """Write atomically (a crash leaves the old file or the new one, never half of one)."""
    from trainers.logger import jsonable

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(jsonable({"key": key, "row": row}), indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _median(v):
    return float(np.median(v)) if len(v) else None


def summarise(rows: list, controllers: tuple) -> dict:
    """Per controller: runs, completed, the end of the others, RMS/max P error over the completed
    runs, Vdc range, weight statistics (medians over the runs), skipped updates, QP fallbacks."""
    out = {}
    for kind in controllers:
        rs = [r for r in rows if r["controller"] == kind]
        done = [r for r in rs if r["completed"]]
        s = {"runs": len(rs), "completed": len(done),
             "failed": [{"seed": r["seed"], "end_s": r["end_s"], "reason": r["reason"]} for r in rs if not r["completed"]],
             "p_rmse_median": _median([r["p_rmse"] for r in done]),
             "p_rmse_worst": max((r["p_rmse"] for r in done), default=None),
             "p_max_abs_err_worst": max((r["p_max_abs_err"] for r in done), default=None),
             "vdc_min_v": min((r["vdc_min_v"] for r in rs if r["vdc_min_v"] is not None), default=None),
             "vdc_max_v": max((r["vdc_max_v"] for r in rs if r["vdc_max_v"] is not None), default=None),
             "skipped_updates": int(sum(r["skipped_updates"] for r in rs)),
             "qp_fallbacks": int(sum(r["qp_fallbacks"] for r in rs))}
        for key in ("entropy_mean", "nearest_argmax_share", "nearest_weight_mean", "locked_share", "locked_far_share"):
            vals = [r[key] for r in rs if r.get(key) is not None]
            s[key + "_median"] = _median(vals)
        out[kind] = s
    return out


def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def markdown_table(metrics: dict) -> str:
    """The per-controller summary as a Markdown table."""
    lines = ["| controller | completed | others end (seed: s, reason) | median RMS P err (pu) | worst RMS P err | "
             "worst max abs P err | Vdc range (V) | weight entropy | nearest-slip argmax | locked on a far member | "
             "skipped updates | QP fallbacks |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for kind, s in metrics["summary"].items():
        fails = "; ".join(f"{f['seed']}: {f['end_s']:.1f} s, {f['reason']}" for f in s["failed"]) or "-"
        lines.append(f"| {LABELS.get(kind, kind)} | {s['completed']} / {s['runs']} | {fails} | "
                     f"{_fmt(s['p_rmse_median'])} | {_fmt(s['p_rmse_worst'])} | {_fmt(s['p_max_abs_err_worst'])} | "
                     f"{_fmt(s['vdc_min_v'], '.0f')}-{_fmt(s['vdc_max_v'], '.0f')} | "
                     f"{_fmt(s['entropy_mean_median'], '.2f')} | {_fmt(s['nearest_argmax_share_median'], '.2f')} | "
                     f"{_fmt(s['locked_far_share_median'], '.2f')} | {s['skipped_updates']} | {s['qp_fallbacks']} |")
    return "\n".join(lines)


def _figure(rows: list, controllers: tuple, path: Path) -> Optional[str]:
    """RMS P error per seed (completed runs) and the end time of every run, per controller."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, kind in enumerate(controllers):
        rs = [r for r in rows if r["controller"] == kind]
        x = [r["seed"] + (i - len(controllers) / 2) * 0.12 for r in rs]
        ax[0].scatter([xi for xi, r in zip(x, rs) if r["completed"]], [r["p_rmse"] for r in rs if r["completed"]],
                      s=12, label=LABELS.get(kind, kind))
        ax[1].scatter(x, [r["end_s"] for r in rs], s=12, marker="o")
    ax[0].set_yscale("log")
    ax[0].set_ylabel("RMS P error (pu)\ncompleted runs")
    ax[0].legend(fontsize=7)
    ax[1].set_ylabel("end of run (s)")
    ax[1].set_xlabel("seed")
    fig.suptitle("soak: turbulent wind, one run per seed and controller", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def validate(cfg: SoakConfig, opts=None, *, out_dir=None) -> SoakConfig:
    """The checks of ``torchmpc run soak`` before any work; writes nothing. ``opts.controllers``
    (``--controller``) keeps only those controllers (``all``: every one of the configuration)."""
    from trainers.config import check
    from trainers.validation import check_case, check_name, check_number, check_study_output, expand_controllers

    cfg = check(cfg)
    for kind in cfg.controllers:
        check_name("controller", kind, SOAK_CONTROLLERS, "controllers")
    if not cfg.controllers:
        raise ValueError(f"controllers: expected some of {', '.join(SOAK_CONTROLLERS)}, got none")
    wanted = tuple(getattr(opts, "controllers", ()) or ())
    if wanted:
        kinds = expand_controllers(wanted, default=cfg.controllers, every=cfg.controllers)
        cfg = dataclasses.replace(cfg, controllers=tuple(k for k in cfg.controllers if k in kinds))
    case = check_case(cfg.case, "case")
    if not case.dfig_idx:
        raise ValueError(f"case: the soak study runs DFIG controllers; {cfg.case!r} has no DFIG")
    if not cfg.seeds:
        raise ValueError("seeds: expected at least one seed")
    for s in cfg.seeds:
        check_number(s, "seeds", minimum=0, integer=True)
    if len(set(cfg.seeds)) != len(cfg.seeds):
        raise ValueError(f"seeds: expected distinct seeds, got {list(cfg.seeds)}")
    check_number(cfg.duration, "duration", minimum=0.0, low_open=True)
    check_number(cfg.control_dt, "control_dt", minimum=0.0, low_open=True)
    check_number(cfg.workers, "workers", minimum=1, integer=True)
    check_number(cfg.log_every, "log_every", minimum=1, integer=True)
    check_study_output(cfg.logdir, out_dir)
    return cfg


def run_soak(cfg: SoakConfig, out_dir, *, work_dir=None, logger=None,
             progress: Optional[Callable[[str], None]] = None) -> dict:
    """Run the study; write ``metrics.json``, ``soak.md`` and ``soak.png`` into ``out_dir``.

    ``work_dir``: where the run folders go (default ``out_dir/runs``). ``logger``: a
    ``trainers.logger.RunLogger`` for the summary scalars and the table. Returns the metrics.
    """
    from trainers.logger import jsonable

    cfg = validate(cfg, out_dir=out_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(work_dir) if work_dir is not None else out / "runs"
    work.mkdir(parents=True, exist_ok=True)
    code = source_hash()
    etas = _tuned_etas(cfg, work, code)
    jobs = [(cfg, kind, seed, str(work), etas.get(kind)) for kind in cfg.controllers for seed in cfg.seeds]
    keys = [_key(cfg, kind, seed, eta, code) for cfg, kind, seed, _, eta in jobs]
    paths = [_row_path(work, f"{j[1]}_s{j[2]}", k) for j, k in zip(jobs, keys)]
    rows = [_load_row(p, k) for p, k in zip(paths, keys)]
    todo = [i for i, r in enumerate(rows) if r is None]
    if progress and len(todo) < len(jobs):
        progress(f"soak: {len(jobs) - len(todo)} of {len(jobs)} runs reused from {work / 'rows'}")

    def done(i, row):
        rows[i] = row
        _save_row(paths[i], keys[i], row)
        if progress:
            progress(f"soak: {row['controller']} seed {row['seed']}: {'completed' if row['completed'] else row['reason']}")

    if cfg.workers == 1:
        for i in todo:
            done(i, _one_run(jobs[i]))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(cfg.workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            futures = {ex.submit(_one_run, jobs[i]): i for i in todo}
            for f in as_completed(futures):
                done(futures[f], f.result())
    summary = summarise(rows, cfg.controllers)
    metrics = {"study": "soak", "case": cfg.case, "duration_s": cfg.duration, "control_dt_s": cfg.control_dt,
               "seeds": list(cfg.seeds), "eta": etas, "summary": summary, "runs": rows}
    fig = _figure(rows, cfg.controllers, out / "soak.png")
    metrics["figures"] = [fig] if fig else []
    (out / "metrics.json").write_text(json.dumps(jsonable(metrics), indent=2, sort_keys=True) + "\n")
    (out / "soak.md").write_text(markdown_table(metrics) + "\n")
    if logger is not None:
        for seed in cfg.seeds:
            for r in (r for r in rows if r["seed"] == seed):
                for key in ("p_rmse", "p_max_abs_err", "end_s", "entropy_mean", "nearest_argmax_share",
                            "locked_far_share"):
                    if r.get(key) is not None:
                        logger.record(f"study/soak/{r['controller']}/{key}", r[key])
            logger.dump(seed)
        logger.text("soak/table", markdown_table(metrics))
    return metrics


def run_experiment(cfg: SoakConfig, opts=None) -> list:
    """``torchmpc run soak``: the study in one run folder; returns one ``RunRecord``."""
    from trainers.config import markdown_table as cfg_table, save_json
    from trainers.experiments import RunRecord
    from trainers.logger import RunLogger, run_dir

    cfg = validate(cfg, opts)
    label = "-".join(cfg.controllers)
    folder = run_dir(cfg.logdir, "soak", label, cfg.seeds[0])
    with RunLogger(folder) as lg:
        save_json(cfg, folder / "config.json")
        lg.text("config", cfg_table(cfg))
        metrics = run_soak(cfg, folder, logger=lg, progress=print)
        for name in metrics["figures"]:
            lg.image_file(f"soak/{Path(name).stem}", folder / name)
    return [RunRecord(label, folder, {"reason": None, **{f"{k}_completed": f"{s['completed']}/{s['runs']}"
                                                         for k, s in metrics["summary"].items()}},
                      summary=markdown_table(metrics))]


from trainers.experiments import register  # noqa: E402  (the registry imports this module)

register("soak", "every DFIG controller (PI, BDM-MPC, ADM-MPC, ADM-MPC with the paper's rule) over 20 seeds "
         "of 600 s turbulent wind on rps: completion, P error, Vdc, weight statistics", SoakConfig,
         run_experiment, validate)
