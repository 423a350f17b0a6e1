"""Lock-out diagnosis of ADM-MPC under turbulent wind (issue 13; findings in ``lockout.md``).

Runs the ``mppt`` closed loop (``rps``, turbulent wind, the experiment's own rate tuning) and
records at every control sample what drives the weighting network:

* ``t``, ``slip`` (measured, ``1 - omega_r``), ``vdc`` (V),
* ``w`` (n,) the weights used, ``net_o`` (n,) the network's pre-softmax outputs (with the
  tempering prior's ``log pi`` when configured), ``log_prior`` (n,),
* ``innov`` (n,) each bank member's one-step prediction error ``||y(k) - yhat_j(k|k-1)||``,
* ``E`` the loss of the update, ``eta``, ``dtheta`` the 2-norm of the parameter change of the
  update, ``dw`` the 1-norm of the weight change it makes at the same features,
* per gradient path of Eq. 36 (``paper`` = the sign-of-Jacobian path, ``model`` = the weights
  path, ``full`` = both with the models' input path): the 2-norm of its gradient ``g_<path>``
  and its output-bias part ``gb_<path>`` (n,) (the direct push on ``net^O``; the applied step on
  ``b^O`` is ``-eta`` times it, plus momentum),

through public means only (``ADMMPC.record_gradient_paths``, ``network.layers``, the adapter's
``learn_info``). The wind series depends on ``plant.duration`` (one spectral draw per episode),
so a failure seen in a 600 s run is reproduced with the 600 s configuration and ``max_s``.

``python -m trainers.studies.lockout --seed 8 --max-s 1.2 [--set controller.eta=3e5 ...]
[--out trace.npz]`` prints a summary (the end, the largest updates, the path norms) and saves the
trace.
"""
from __future__ import annotations

import argparse
import math
from typing import Optional

import numpy as np

__all__ = ["trace", "summary", "main"]

PATHS = ("paper", "model", "full")


def _config(seed: int, sets: tuple = ()):
    from trainers.config import apply_overrides
    from trainers.studies.mppt import MPPTConfig

    cfg = MPPTConfig()
    cfg = apply_overrides(cfg, ["plant.wind=turbulent", "run.figures=false", "run.tensorboard=false",
                                f"run.seed={seed}", f"controller.seed={seed}", *sets])
    return cfg


def trace(seed: int, *, sets: tuple = (), max_s: Optional[float] = None) -> dict:
    """Run ADM-MPC on seed ``seed`` (``--set`` style overrides ``sets``) up to ``max_s`` simulated
    seconds (None: the whole duration) and return the trace (module docstring) as arrays, with
    ``meta`` (eta, tuning, end reason)."""
    import torch

    from trainers.controller_factory import make_controller
    from trainers.experiments import build_env, tune_rate
    from trainers.loop import run_episode

    cfg = _config(seed, sets)
    settings, tuning = tune_rate("adm", cfg)
    env = build_env(cfg.plant, "adm", settings)
    adapter = make_controller("adm", env, settings, case=cfg.plant.case)
    ctrl = adapter.ctrl
    ctrl.record_gradient_paths(PATHS)
    net = ctrl.network
    sl, mn = env.observation_slices, env.plant.measurement_names
    g = adapter.generators[0]
    i_w, i_vdc = sl[g].start + mn[g].index("omega_r"), sl[g].start + mn[g].index("Vdc")
    # positions of the output biases b^O in theta (the layout through the public unflatten)
    pos = net.unflatten(torch.arange(net.theta.shape[1], dtype=torch.float64).unsqueeze(0))["b_O"]
    bO = None if pos is None else pos[0].long()
    rec: dict = {k: [] for k in ("t", "slip", "vdc", "w", "net_o", "log_prior", "innov", "E", "eta", "dtheta", "dw",
                                 *[f"g_{p}" for p in PATHS], *[f"gb_{p}" for p in PATHS])}
    state = {"theta": net.theta.detach().clone()}

    def on_step(k, t, obs, action, info):
        li = adapter.learn_info
        th = net.theta.detach()
        feat = ctrl.p_feat
        with torch.no_grad():
            _, _, net_o, w = net.layers(feat)
            w_old = net.layers(feat, state["theta"])[3]
        rec["t"].append(t)
        rec["slip"].append(1.0 - float(obs[i_w]))
        rec["vdc"].append(float(obs[i_vdc]))
        rec["w"].append(w[0].tolist())
        rec["net_o"].append(net_o[0].tolist())
        rec["log_prior"].append(net.log_prior(feat)[0].tolist())
        rec["innov"].append(torch.linalg.vector_norm(li["innovations"][0], dim=1).tolist())
        rec["E"].append(math.nan if li["loss"] is None else float(li["loss"].sum()))
        rec["eta"].append(float(ctrl.optimizer.param_groups[0]["lr"]))
        rec["dtheta"].append(float(torch.linalg.vector_norm(th - state["theta"])))
        rec["dw"].append(float((w - w_old).abs().sum()))
        grads = ctrl.last_path_gradients if li["loss"] is not None else {}
        for p in PATHS:
            gp = grads.get(p)
            rec[f"g_{p}"].append(math.nan if gp is None else float(torch.linalg.vector_norm(gp)))
            rec[f"gb_{p}"].append([math.nan] * net.n if gp is None or bO is None else gp[0, bO].tolist())
        state["theta"] = th.clone()

    max_steps = None if max_s is None else int(round(max_s / env.control_dt))
    res = run_episode(env, adapter, None, seed=cfg.run.seed, on_step=on_step, max_steps=max_steps)
    out = {k: np.asarray(v, dtype=float) for k, v in rec.items()}
    out["meta"] = {"seed": seed, "sets": list(sets), "eta": settings.eta, "tuning": tuning,
                   "reason": res.metrics["reason"], "duration_s": res.metrics["duration_s"],
                   "p_rmse": res.metrics["p_rmse"], "skipped": res.metrics["skipped_updates"],
                   "bank_slips": list(settings.bank_slips)}
    return out


def summary(tr: dict, top: int = 8) -> str:
    """Text summary of a :func:`trace`: the end, the largest updates and the path norms."""
    m = tr["meta"]
    t, w, no = tr["t"], tr["w"], tr["net_o"]
    S = np.asarray(m["bank_slips"])
    near = np.abs(tr["slip"][:, None] - S[None]).argmin(1)
    lines = [f"seed {m['seed']} sets {m['sets']}: eta {m['eta']:.3g}, end {m['duration_s']:.2f} s, "
             f"reason {m['reason']}, skipped {m['skipped']}, p_rmse {m['p_rmse']:.3g}"]
    lines.append(f"final w {np.array2string(w[-1], precision=3)}  net_o {np.array2string(no[-1], precision=3)}"
                 f"  slip {tr['slip'][-1]:.4f}")
    spread = no.max(1) - no.min(1)
    wmax = w.max(1)
    for lvl in (0.9, 0.99, 0.999999):
        i = np.nonzero(wmax >= lvl)[0]
        if i.size:
            j = int(i[0])
            lines.append(f"max w >= {lvl}: first at t = {t[j]:.2f} s on model {int(w[j].argmax())} "
                         f"(nearest-slip model {int(near[j])}, slip {tr['slip'][j]:.4f})")
    lines.append(f"net_o spread (max - min): median {np.median(spread):.3g}, max {spread.max():.3g}")
    lines.append(f"time on nearest-slip model (argmax w): {np.mean(w.argmax(1) == near):.3f}")
    ok = np.isfinite(tr["E"])
    for p in PATHS:
        gp = tr[f"g_{p}"][ok]
        lines.append(f"|g_{p}|: median {np.median(gp):.3g}, p99 {np.percentile(gp, 99):.3g}, max {gp.max():.3g}")
    dw = tr["dw"]
    lines.append(f"update |dw|_1: median {np.median(dw[ok]):.3g}, p99 {np.percentile(dw[ok], 99):.3g}, "
                 f"max {dw.max():.3g}; |dtheta| median {np.median(tr['dtheta'][ok]):.3g}, max {tr['dtheta'].max():.3g}")
    inn = tr["innov"]
    lines.append(f"one-step error per model, median: {np.array2string(np.median(inn, 0), precision=3)}")
    lines.append(f"{'t':>8} {'slip':>8} {'E':>9} {'|dw|1':>8} {'|g_paper|':>10} {'|g_model|':>10}  argmax w  "
                 f"w[argmax]   best model (min error)")
    for j in sorted(np.argsort(-dw)[:top]):
        lines.append(f"{t[j]:8.2f} {tr['slip'][j]:8.4f} {tr['E'][j]:9.2e} {dw[j]:8.3f} {tr['g_paper'][j]:10.3e} "
                     f"{tr['g_model'][j]:10.3e}  {int(w[j].argmax()):8d}  {w[j].max():9.3g}   {int(inn[j].argmin())}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainers.studies.lockout", description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=8)
    ap.add_argument("--max-s", type=float, default=None, help="stop after this many simulated seconds")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override key=value")
    ap.add_argument("--out", default=None, help="save the trace (.npz)")
    a = ap.parse_args(argv)
    tr = trace(a.seed, sets=tuple(a.sets), max_s=a.max_s)
    print(summary(tr))
    if a.out:
        meta = tr.pop("meta")
        np.savez_compressed(a.out, meta=np.asarray(repr(meta)), **tr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
