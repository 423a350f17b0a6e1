"""The closed loop of an online-adaptation run: plant (``envs.env.RPSEnv``) + controller adapter.

Per control sample ``k`` (``run_episode``)::

    a(k) = adapter.act(obs(k))      # ADM-MPC: online update with y(k) first (E(k), Eq. 34-36),
                                    # then Kalman bank, weights, MPC (trainers.controller_factory)
    obs(k+1), ... = env.step(a(k))  # the plant integrated over one control interval, a held
    accumulate metrics; every ``log_every`` samples record the tag scheme; every
    ``checkpoint_every_s`` simulated seconds write a checkpoint

Tags (``trainers.logger``; for a farm, of turbine 0, plus ``*_farm`` means over the turbines):

==========================  ==============================================================
``weights/model_<j>``        weight of bank model j (ADM/BDM)
``tracking/p_ref, p_out``    ``Psref`` and ``Ps`` (pu, machine base); ``p_err = Psref - Ps``
``tracking/q_ref, q_out``    ``Qsref`` and ``Qs``; ``q_err = Qsref - Qs``
``tracking/p_err_farm``      mean over the turbines of ``|Psref - Ps|`` (farm only; also q)
``model/mismatch``           ``E(k)`` of the last online update (ADM)
``model/innovation_<j>``     ``||y(k) - yhat_j(k|k-1)||`` of model j (ADM/BDM)
``plant/slip``               ``1 - omega_r``
``plant/vt``, ``plant/vdc``  terminal voltage (pu), DC-link voltage (V)
``plant/wind``               effective wind speed (m/s)
``plant/p_total``            ``P = Ps + Pr = Ps + Pref - Psref`` (pu; exact for an external DFIG,
                             with the RSC's filtered ``Pr`` under PI)
``plant/pref``               MPPT set point ``Pref(omega_r)`` (pu)
``train/grad_norm``          gradient norm of the last online update
``train/skipped``            skipped updates so far (NaN / oversized gradients)
``train/qp_fallback``        bounded MPC solves so far that took the safe fallback (iteration cap)
``tracking/p_rmse, q_rmse``  the metrics ``p_rmse``, ``q_rmse`` at the run's last step (the
                             RunLogger's HParams metrics)
==========================  ==============================================================

For a case without DFIGs (an SG controller on ``cps``) the tracking tags are those of the first
controlled SG: ``p_out = Pe``, ``q_out = Qe``, references = the values at t = 0. The logger is told the
controller, the control interval and the bank's slips first (``RunLogger.describe_run``): it draws
each set point with its output and the weights by slip.

Metrics (``EpisodeResult.metrics``, documented keys, every sample counted): ``p_rmse``,
``q_rmse`` (RMS of the tracking errors over all samples and turbines, pu), ``p_max_abs_err``,
``q_max_abs_err`` (pu), ``vdc_max_v``, ``vdc_min_v`` (V), ``vt_min`` (pu), ``skipped_updates``,
``skipped_nonfinite``, ``skipped_limit``, ``updates``, ``qp_fallbacks`` (bounded MPC solves that
took the safe fallback at the QP's iteration cap, ``torchmpc.mpc``; 0 without an MPC),
``mean_mismatch`` (mean E(k) of the
updates), ``final_weights`` (list per turbine, or None), ``duration_s`` (simulated), ``steps``,
``wall_s``, ``real_time_factor`` (simulated / wall), ``terminated``, ``reason`` (None,
``"interrupted"``, the plant's termination reason or the message of a callback's ``StopEpisode``), ``samples`` (values at requested times).

Checkpoints (``trainers.checkpoint``) hold everything the rest of the run depends on: the plant
state, time and step counter, the env's random generator state, the last observation, the
controller (``adapter.checkpoint()``: network, momentum, filter states, previous input and the
stored inputs of the last prediction), the metric accumulators and the figure history, as
tensors and plain containers (``torch.load(weights_only=True)``), with ``checkpoint_meta`` and the
simulated time as the checkpoint's ``meta``. Resuming
(``resume_from``) rebuilds the env with ``env.reset(seed)`` (the same wind series) and overwrites
that state (``env.unwrapped.set_state``, the counterpart of the checkpoint's ``get_state``): the
rest of the run is bit-identical to the uninterrupted one (tested).

Ctrl-C: the loop runs inside ``trainers.checkpoint.InterruptGuard``; the first SIGINT ends the run
at the next sample with a checkpoint, ``reason="interrupted"`` and the logs closed by the caller.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from .checkpoint import CHECKPOINT_SUBDIR, InterruptGuard, load_checkpoint, save_checkpoint

__all__ = ["EpisodeResult", "run_episode", "METRIC_KEYS", "StopEpisode", "RUNNING_METRIC_KEYS"]

METRIC_KEYS = ("p_rmse", "q_rmse", "p_max_abs_err", "q_max_abs_err", "vdc_max_v", "vdc_min_v", "vt_min",
               "skipped_updates", "skipped_nonfinite", "skipped_limit", "updates", "qp_fallbacks", "mean_mismatch",
               "final_weights", "duration_s", "steps", "wall_s", "real_time_factor", "terminated", "reason",
               "samples")


#: the metrics ``on_report`` receives during the episode (the same as at its end, over the samples so far)
RUNNING_METRIC_KEYS = ("p_rmse", "q_rmse", "p_max_abs_err", "q_max_abs_err")


class StopEpisode(Exception):
    """Raised by an ``on_step`` or ``on_report`` callback of :func:`run_episode` to end the
    episode cleanly after this sample: a checkpoint is written and ``metrics["reason"]`` is the
    exception's message (for example a Tune scheduler stopping a trial, ``trainers.sweep``)."""


def _running(acc: dict) -> dict:
    n = max(acc["n"], 1)
    return {"p_rmse": math.sqrt(acc["sp2"] / n), "q_rmse": math.sqrt(acc["sq2"] / n),
            "p_max_abs_err": acc["pmax"], "q_max_abs_err": acc["qmax"]}


@dataclass
class EpisodeResult:
    """What :func:`run_episode` returns: ``metrics`` (documented keys), the decimated ``history``
    (numpy arrays keyed ``t, p_ref, p_out, q_ref, q_out, p_total, pref, vdc, vt, slip, wind``,
    ``weights`` (N, n) when the controller has them), the checkpoint folder, and whether a
    callback's :class:`StopEpisode` ended the episode (``stopped``)."""

    metrics: dict
    history: dict
    checkpoint_dir: Optional[Path] = None
    final_obs: Optional[np.ndarray] = None
    stopped: bool = False


class _Signals:
    """Precomputed observation indices of the tracked generators (no per-step dict building)."""

    def __init__(self, env, adapter):
        plant = env.plant
        sl, mn = env.observation_slices, plant.measurement_names
        dfigs = [g for g, k in zip(plant.gen_names, plant.gen_kinds) if k == "dfig"]
        ctrl = [g for g in getattr(adapter, "generators", [])]
        if ctrl and all(g in dfigs for g in ctrl):
            gens, self.dfig = ctrl, True
        elif dfigs and not ctrl:
            gens, self.dfig = dfigs, True
        else:
            gens = ctrl or [plant.gen_names[0]]
            self.dfig = all(g in dfigs for g in gens)

        def ix(name):
            return np.array([sl[g].start + mn[g].index(name) for g in gens], dtype=np.intp)

        self.gens = gens
        self.B = len(gens)
        if self.dfig:
            self.ps, self.qs, self.psref, self.qsref = ix("Ps"), ix("Qs"), ix("Psref"), ix("Qsref")
            self.w, self.vt, self.vdc, self.pref = ix("omega_r"), ix("Vt"), ix("Vdc"), ix("Pref")
            self.wind_pos = np.array([plant.dfig_names.index(g) if hasattr(plant, "dfig_names")
                                      else [u.name for u in plant.dfig_units].index(g) for g in gens])
        else:
            self.ps, self.qs = ix("Pe"), ix("Qe")
            self.w, self.vt = ix("omega"), ix("Vt")
            self.psref = self.qsref = self.vdc = self.pref = None
            self.wind_pos = None
        self.p0 = self.q0 = None
        # the same indices as Python ints (the per-sample metrics work on obs.tolist())
        self.lists = tuple(None if i is None else i.tolist() for i in (self.ps, self.qs, self.psref, self.qsref,
                                                                      self.vt, self.vdc))

    def refs(self, obs):
        if self.dfig:
            return obs[self.psref], obs[self.qsref]
        if self.p0 is None:
            self.p0, self.q0 = obs[self.ps].copy(), obs[self.qs].copy()
        return self.p0, self.q0


def _new_acc(B: int) -> dict:
    return {"n": 0, "sp2": 0.0, "sq2": 0.0, "pmax": 0.0, "qmax": 0.0, "vdc_max": -math.inf, "vdc_min": math.inf,
            "vt_min": math.inf, "loss_sum": 0.0, "loss_n": 0, "samples": {}, "wall": 0.0}


def _accumulate(acc: dict, sig: _Signals, o: list, loss) -> None:
    """One sample into the metric accumulators (``o``: the observation as a list of floats;
    ``loss``: the adapter's E(k) per turbine or None): the sums of squared tracking errors, the
    largest error (a non-finite one sticks), the voltage extremes and the mismatch sum."""
    ps, qs, psref, qsref, vt, vdc = sig.lists
    if sig.dfig:
        pr, qr = [o[i] for i in psref], [o[i] for i in qsref]
    else:
        if sig.p0 is None:
            sig.refs(np.asarray(o))
        pr, qr = sig.p0.tolist(), sig.q0.tolist()
    acc["n"] += sig.B
    sp2, sq2, pmax, qmax = acc["sp2"], acc["sq2"], acc["pmax"], acc["qmax"]
    for ip, iq, rp, rq in zip(ps, qs, pr, qr):
        e_p, e_q = rp - o[ip], rq - o[iq]
        sp2 += e_p * e_p
        sq2 += e_q * e_q
        a = abs(e_p)
        if a > pmax or not math.isfinite(a):
            pmax = a
        a = abs(e_q)
        if a > qmax or not math.isfinite(a):
            qmax = a
    acc["sp2"], acc["sq2"], acc["pmax"], acc["qmax"] = sp2, sq2, pmax, qmax
    for i in vt:
        if o[i] < acc["vt_min"]:
            acc["vt_min"] = o[i]
    if vdc is not None:
        for i in vdc:
            v = o[i]
            if v > acc["vdc_max"]:
                acc["vdc_max"] = v
            if v < acc["vdc_min"]:
                acc["vdc_min"] = v
    if loss is not None:
        ll = loss.tolist()
        acc["loss_sum"] += sum(ll) / len(ll)
        acc["loss_n"] += 1


def run_episode(env, adapter, logger=None, *, seed: int = 0, log_every: int = 10, checkpoint_every_s: float = 5.0,
                checkpoint_dir: Optional[str | Path] = None, resume_from: Optional[str | Path] = None,
                sample_times: Sequence[float] = (), progress=None, guard: Optional[InterruptGuard] = None,
                max_steps: Optional[int] = None, history_every: Optional[int] = None,
                on_step: Optional[Callable] = None, checkpoint_meta: Optional[dict] = None,
                on_report: Optional[Callable] = None, report_every_s: float = 1.0) -> EpisodeResult:
    """Run the closed loop to the end of the env's scenario (module docstring).

    Parameters
    ----------
    env : envs.env.RPSEnv
        Or a Gymnasium wrapper of one (``envs.gym_env.RPSGymEnv``, e.g.
        ``gymnasium.wrappers.RecordEpisodeStatistics``): the loop steps it through ``reset`` and
        ``step`` and reads the rest from ``env.unwrapped`` (its layout, ``t``, ``get_state``,
        ``set_state``).
    adapter : trainers.adapter.Adapter
    logger : trainers.logger.RunLogger, optional
        Receives the tags every ``log_every`` samples (None: no logging).
    seed : int
        ``env.reset(seed)``: the wind series and every other random draw of the episode.
    log_every : int
        Logging period in control samples (keep event files small).
    checkpoint_every_s : float
        Simulated seconds between checkpoints (0 or inf: only at an interrupt).
    checkpoint_dir : path, optional
        Where checkpoints go (default ``<logger.path>/checkpoints``; None without a logger: none).
    checkpoint_meta : dict, optional
        Stored in every checkpoint's ``meta`` (``trainers.checkpoint.read_run_manifest``) with the
        simulated ``time`` of the checkpoint; plain values only (numbers, strings, lists, dicts).
    resume_from : path, optional
        A checkpoint file or folder (``latest.pt``) of the same configuration.
    sample_times : sequence of float
        Simulated times (s) at which ``P = Ps + Pr``, ``Pref``, ``Ps`` and ``Psref`` are recorded
        into ``metrics["samples"]`` (first sample at or after each time).
    progress : trainers.progress.SimProgress, optional
    guard : InterruptGuard, optional
        An outer guard (else one is installed here).
    max_steps : int, optional
        Stop after this many samples of this call (tests; the checkpoint then allows resuming).
    history_every : int, optional
        Decimation of the figure history (default ``log_every``).
    on_step : callable, optional
        ``on_step(k, t, obs, action, info)`` after every env step (studies that record more).
        It may raise :class:`StopEpisode` to end the episode after this sample.
    on_report : callable, optional
        ``on_report(t, metrics)`` every ``report_every_s`` simulated seconds and at the last
        sample, with the running metrics (:data:`RUNNING_METRIC_KEYS`, over the samples so far;
        e.g. a sweep reporting to its scheduler). It may raise :class:`StopEpisode`.
    report_every_s : float
        Simulated seconds between ``on_report`` calls (positive).

    Returns
    -------
    EpisodeResult
    """
    if log_every < 1:
        raise ValueError(f"log_every must be a positive number of samples, got {log_every!r}")
    if on_report is not None and not (isinstance(report_every_s, (int, float)) and report_every_s > 0
                                      and math.isfinite(report_every_s)):
        raise ValueError(f"report_every_s: expected a positive finite number of simulated seconds, "
                         f"got {report_every_s!r}")
    history_every = history_every or log_every
    ckdir = Path(checkpoint_dir) if checkpoint_dir is not None else (
        Path(logger.path) / CHECKPOINT_SUBDIR if logger is not None else None)
    # the env's static description from the environment itself (``unwrapped``); its dynamics only
    # through reset/step (so wrappers see every step) and get_state/set_state (checkpoints)
    base = env.unwrapped
    sig = _Signals(base, adapter)
    B = sig.B
    obs, info = env.reset(seed=seed)
    done = False
    acc = _new_acc(B)
    hist: dict = {k: [] for k in ("t", "p_ref", "p_out", "q_ref", "q_out", "p_total", "pref", "vdc", "vt", "slip",
                                  "wind", "weights", "mismatch")}
    step = 0
    reason = None
    terminated = False
    if resume_from is not None:
        step, payload = load_checkpoint(resume_from)
        base.set_state(payload["env"])
        obs = np.array(payload["obs"], dtype=float)
        adapter.restore(payload["adapter"])
        acc = payload["acc"]
        hist = payload["hist"]
        if "p0" in payload and payload["p0"] is not None:
            sig.p0, sig.q0 = (np.array(v) for v in payload["p0"])
        if payload["env"]["done"]:
            terminated = done = True
    dt = base.control_dt
    report_steps = max(1, int(round(report_every_s / dt))) if on_report is not None else 0
    ck_steps = int(round(checkpoint_every_s / dt)) if (checkpoint_every_s and math.isfinite(checkpoint_every_s)) else 0
    pending_samples = sorted(float(t) for t in sample_times if str(float(t)) not in acc["samples"])
    n_models = getattr(adapter, "n_models", 0)
    t_wall0 = time.perf_counter()
    wall_before = acc["wall"]
    own_guard = guard is None
    guard = guard or InterruptGuard()
    steps_here = 0
    stop_requested = False
    info = {}

    def checkpoint(k):
        if ckdir is None:
            return
        payload = {"env": base.get_state(), "obs": obs.copy(), "adapter": adapter.checkpoint(),
                   "acc": {**acc, "wall": wall_before + time.perf_counter() - t_wall0}, "hist": hist,
                   "p0": None if sig.p0 is None else (sig.p0.copy(), sig.q0.copy())}
        save_checkpoint(ckdir, k, payload, meta={**(checkpoint_meta or {}), "time": float(base.t)})

    if logger is not None:
        bank = getattr(adapter, "bank_info", None)
        logger.describe_run(adapter.kind, dt, slips=bank.slips if bank is not None else (), dfig=sig.dfig)
    if progress is not None:
        progress.update(base.t)     # the loop's start: the rate (and so the ETA) is measured from here
    ps_i, pref_i = sig.ps, sig.pref
    ctx = guard if own_guard else _null()
    with ctx:
        while not done:
            if guard.stop:
                reason = "interrupted"
                checkpoint(step)
                break
            if max_steps is not None and steps_here >= max_steps:
                checkpoint(step)
                break
            action = adapter.act(obs)
            obs, _, term, trunc, info = env.step(action)
            done = term or trunc
            step += 1
            steps_here += 1
            li = adapter.learn_info
            _accumulate(acc, sig, obs.tolist(), li["loss"])
            t = info["t"]
            if pending_samples and t >= pending_samples[0] - 1e-9:
                ts = pending_samples.pop(0)
                rec = {"t": t, "ps": obs[ps_i].tolist()}
                if sig.dfig:
                    rec.update(pref=obs[pref_i].tolist(), psref=obs[sig.psref].tolist(),
                               p_total=(obs[ps_i] + obs[pref_i] - obs[sig.psref]).tolist())
                acc["samples"][str(ts)] = rec
            try:
                if on_step is not None:
                    on_step(step, t, obs, action, info)
                if report_steps and (step % report_steps == 0 or done):
                    on_report(t, _running(acc))
            except StopEpisode as exc:
                if not done:        # at the last sample the episode has ended anyway
                    reason = str(exc) or "stopped"
                    stop_requested = True
            # ---- logging
            if step % log_every == 0 or term or trunc:
                pr, qr = sig.refs(obs)
                ep = pr - obs[ps_i]
                eq = qr - obs[sig.qs]
                if logger is not None:
                    _log(logger, sig, obs, pr, qr, ep, eq, li, base, n_models, B, step)
                if step % history_every == 0 or term or trunc:
                    _hist(hist, sig, obs, pr, qr, li, base, t)
            if progress is not None:
                progress.update(t)
            if ck_steps and step % ck_steps == 0 and not (term or trunc):
                checkpoint(step)
            if term:
                terminated = True
                reason = info.get("reason")
            if stop_requested and not done:
                checkpoint(step)
                break
    wall = wall_before + time.perf_counter() - t_wall0
    acc["wall"] = wall
    if progress is not None:
        progress.update(base.t)
    li = adapter.learn_info
    w = li.get("weights")
    metrics = {
        **_running(acc),
        "vdc_max_v": acc["vdc_max"] if math.isfinite(acc["vdc_max"]) else None,
        "vdc_min_v": acc["vdc_min"] if math.isfinite(acc["vdc_min"]) else None,
        "vt_min": acc["vt_min"] if math.isfinite(acc["vt_min"]) else None,
        "skipped_updates": int(li["skipped"]), "skipped_nonfinite": int(li["skipped_nonfinite"]),
        "skipped_limit": int(li["skipped_limit"]), "updates": int(li["updates"]),
        "qp_fallbacks": int(li.get("qp_fallbacks", 0)),
        "mean_mismatch": acc["loss_sum"] / acc["loss_n"] if acc["loss_n"] else None,
        "final_weights": None if w is None else w.numpy().tolist(),
        "duration_s": float(base.t), "steps": int(step), "wall_s": wall,
        "real_time_factor": float(base.t) / wall if wall > 0 else None,
        "terminated": bool(terminated), "reason": reason, "samples": acc["samples"],
    }
    if logger is not None:
        logger.record("tracking/p_rmse", metrics["p_rmse"])
        logger.record("tracking/q_rmse", metrics["q_rmse"])
        logger.dump(step)
    history = {k: np.asarray(v) for k, v in hist.items() if len(v)}
    return EpisodeResult(metrics=metrics, history=history, checkpoint_dir=ckdir, final_obs=obs, stopped=stop_requested)


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _log(logger, sig, obs, pr, qr, ep, eq, li, env, n_models, B, step):
    rec = logger.record
    rec("tracking/p_ref", pr[0])
    rec("tracking/p_out", obs[sig.ps[0]])
    rec("tracking/p_err", ep[0])
    rec("tracking/q_ref", qr[0])
    rec("tracking/q_out", obs[sig.qs[0]])
    rec("tracking/q_err", eq[0])
    if B > 1:
        rec("tracking/p_err_farm", float(np.mean(np.abs(ep))))
        rec("tracking/q_err_farm", float(np.mean(np.abs(eq))))
    w = li["weights"]
    if w is not None:
        w0 = w[0].tolist()
        for j in range(n_models):
            rec(f"weights/model_{j}", w0[j])
    e = li["innovations"]
    if e is not None:
        en = e[0].norm(dim=1).tolist()
        for j in range(n_models):
            rec(f"model/innovation_{j}", en[j])
    loss = li["loss"]
    if loss is not None:
        rec("model/mismatch", loss[0])
        if B > 1:
            rec("model/mismatch_farm", float(loss.mean()))
    rec("plant/slip", 1.0 - obs[sig.w[0]])
    rec("plant/vt", obs[sig.vt[0]])
    if sig.dfig:
        rec("plant/vdc", obs[sig.vdc[0]])
        rec("plant/wind", float(np.asarray(env.plant.wind_speed)[sig.wind_pos[0]]))
        rec("plant/pref", obs[sig.pref[0]])
        rec("plant/p_total", obs[sig.ps[0]] + obs[sig.pref[0]] - obs[sig.psref[0]])
    if n_models:
        rec("train/grad_norm", li["grad_norm"])
        rec("train/skipped", li["skipped"])
        rec("train/qp_fallback", li.get("qp_fallbacks", 0))
    logger.dump(step)


def _hist(hist, sig, obs, pr, qr, li, env, t):
    hist["t"].append(t)
    hist["p_ref"].append(float(pr[0]))
    hist["p_out"].append(float(obs[sig.ps[0]]))
    hist["q_ref"].append(float(qr[0]))
    hist["q_out"].append(float(obs[sig.qs[0]]))
    hist["vt"].append(float(obs[sig.vt[0]]))
    hist["slip"].append(float(1.0 - obs[sig.w[0]]))
    if sig.dfig:
        hist["p_total"].append(float(obs[sig.ps[0]] + obs[sig.pref[0]] - obs[sig.psref[0]]))
        hist["pref"].append(float(obs[sig.pref[0]]))
        hist["vdc"].append(float(obs[sig.vdc[0]]))
        hist["wind"].append(float(np.asarray(env.plant.wind_speed)[sig.wind_pos[0]]))
    w = li["weights"]
    if w is not None:
        hist["weights"].append(w[0].tolist())
    loss = li["loss"]
    hist["mismatch"].append(float(loss[0]) if loss is not None else math.nan)
