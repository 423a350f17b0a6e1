"""Closed-loop speed: ``python -m trainers.benchmarks [--seconds S] [--threads N]``.

Prints the real-time factor (simulated seconds per wall second) of ADM-MPC with online learning
in the trainer's closed loop (``trainers.loop.run_episode``: adapter + plant + metrics, logging
every 10 samples to an in-memory logger-less run) on

* ``rps`` (one aggregated farm, one DFIG controller) at a 1 ms control sample (the issue's
  setting) and at 10 ms (the ``mppt`` default),
* ``rps-farm`` with 20 individually controlled turbines (one batched ADMMPC of batch 20) at 1 ms,

and, for orientation, the same runs split into their parts: the plant alone (``RPSEnv.step``
with the operating action held) and the controller alone (``adapter.act`` on a fixed
observation). Constant wind at the start slip 0.1; the bank, calibration and start-up are not
timed. One torch thread by default (fastest at these sizes; the runs of ``torchmpc run`` use the
same). The 600 s study needs a factor >= 10 to finish in 60 s.
"""
from __future__ import annotations

import argparse
import time
import warnings


def _env(case, names, control_dt, duration):
    from envs.env import RPSEnv

    return RPSEnv(case, duration=duration, control_dt=control_dt, external=names, slip=0.1)


def measure(case_name: str, n_dfig: int | None, control_dt: float, seconds: float, kind: str = "adm") -> dict:
    """Wall time of ``seconds`` of closed loop and of its parts; returns the figures."""
    import numpy as np

    from envs.case import load_case

    from .controllers import ControllerSettings, make_controller
    from .loop import run_episode

    case = load_case(case_name, n_dfig=n_dfig) if n_dfig else load_case(case_name)
    names = [case.generators[k].name for k in case.dfig_idx]
    settings = ControllerSettings(eta=1.0, warm_start_s=0.0)
    env = _env(case, names, control_dt, seconds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad = make_controller(kind, env, settings, case=case)
    t0 = time.perf_counter()
    r = run_episode(env, ad, None, seed=0, log_every=10, checkpoint_every_s=0.0)
    loop = time.perf_counter() - t0
    # plant alone
    env2 = _env(case, names, control_dt, seconds)
    a0 = np.asarray(env2.plant.action0, dtype=float)
    env2.reset(seed=0)
    t0 = time.perf_counter()
    done = False
    n = 0
    while not done:
        _, _, te, tr, _ = env2.step(a0)
        done = te or tr
        n += 1
    plant = time.perf_counter() - t0
    # controller alone, on the last observation
    obs = r.final_obs
    m = min(n, 500)
    t0 = time.perf_counter()
    for _ in range(m):
        ad.act(obs)
    ctrl = (time.perf_counter() - t0) / m
    sim = r.metrics["duration_s"]
    return {"case": case_name if not n_dfig else f"{case_name} ({n_dfig} DFIGs)", "control_dt": control_dt,
            "sim_s": sim, "steps": r.metrics["steps"], "wall_s": loop, "rtf": sim / loop,
            "plant_us_per_step": 1e6 * plant / n, "ctrl_us_per_step": 1e6 * ctrl,
            "loop_us_per_step": 1e6 * loop / max(1, r.metrics["steps"]), "terminated": r.metrics["terminated"],
            "reason": r.metrics["reason"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainers.benchmarks", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per measurement (default 2)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--kind", default="adm", choices=("adm", "bdm"))
    args = ap.parse_args(argv)
    import os

    import torch

    torch.set_num_threads(args.threads)
    cases = [("rps", None, 1e-3), ("rps", None, 1e-2), ("rps-farm", 20, 1e-3)]
    print(f"closed loop, {args.kind.upper()}-MPC with online learning, {args.seconds:g} s simulated per row, "
          f"torch threads {args.threads}, load average {os.getloadavg()[0]:.2f}")
    print("| case | control dt (ms) | steps | wall (s) | x real time | loop us/step | plant us/step | "
          "controller us/step | 600 s study (min) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, n, dt in cases:
        r = measure(name, n, dt, args.seconds, args.kind)
        end = "" if not r["terminated"] else f" (terminated: {r['reason']})"
        print(f"| {r['case']} | {1e3 * dt:g} | {r['steps']} | {r['wall_s']:.2f} | {r['rtf']:.2f} | "
              f"{r['loop_us_per_step']:.0f} | {r['plant_us_per_step']:.0f} | {r['ctrl_us_per_step']:.0f} | "
              f"{600 / r['rtf'] / 60:.1f}{end} |", flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
