"""Closed-loop speed: ``python -m trainers.benchmarks [--seconds S] [--repeat R] [--threads N]``.

Prints the real-time factor (simulated seconds per wall second) of ADM-MPC with online learning
in the trainer's closed loop (``trainers.loop.run_episode``: adapter + plant + metrics, history
every 10 samples, no logger, no checkpoints) on

* ``rps`` (one aggregated farm, one DFIG controller) at a 1 ms control sample (the issue's
  setting) and at 10 ms (the ``mppt`` default),
* ``rps-farm`` with 20 individually controlled turbines (one batched ADMMPC of batch 20) at 1 ms,

and the same run split into its parts, timed inside that run: the plant (``env.step``: RK4 at the
plant step ``min(control dt, 2 ms)``, the default of ``envs.system.Plant.DEFAULT_DT``, plus the
measurement), the controller (``adapter.act``: online update, Kalman bank, weights, bounded MPC)
and the rest of the loop (metrics, history). Constant wind at the start slip 0.1; the bank,
calibration and start-up are not timed. One torch thread by default (fastest at these sizes; the
runs of ``torchmpc run`` use the same). The 600 s study needs a factor >= 10 to finish in 60 s.

The machine is shared: every row is the best (shortest wall time) of ``--repeat`` fresh runs, and
the load average is printed before and after the table; ``cpu x`` is the factor by the process's
CPU time (what the run would take on an idle core, up to cache effects of the other load).
"""
from __future__ import annotations

import argparse
import time
import warnings


def _env(case, names, control_dt, duration):
    from envs.env import RPSEnv

    return RPSEnv(case, duration=duration, control_dt=control_dt, external=names, slip=0.1)


def _timed(fn, acc: list):
    """``fn`` wrapped so that its wall time accumulates in ``acc[0]``."""
    clock = time.perf_counter

    def wrapped(*a):
        t = clock()
        out = fn(*a)
        acc[0] += clock() - t
        return out

    return wrapped


def measure_once(case, case_name, names, control_dt, seconds, kind="adm") -> dict:
    """One timed closed-loop run (fresh env and adapter); returns the figures."""
    from .controllers import ControllerSettings, make_controller
    from .loop import run_episode

    settings = ControllerSettings(eta=1.0, warm_start_s=0.0)
    env = _env(case, names, control_dt, seconds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad = make_controller(kind, env, settings, case=case)
    t_ctrl, t_plant = [0.0], [0.0]
    ad.act = _timed(ad.act, t_ctrl)          # instance attributes: what run_episode calls
    env.step = _timed(env.step, t_plant)
    c0 = time.process_time()
    t0 = time.perf_counter()
    r = run_episode(env, ad, None, seed=0, log_every=10, checkpoint_every_s=0.0)
    loop = time.perf_counter() - t0
    cpu = time.process_time() - c0
    sim = r.metrics["duration_s"]
    n = max(1, r.metrics["steps"])
    return {"case": case_name, "control_dt": control_dt, "sim_s": sim, "steps": r.metrics["steps"], "wall_s": loop,
            "cpu_s": cpu, "rtf": sim / loop, "rtf_cpu": sim / cpu, "loop_us_per_step": 1e6 * loop / n,
            "plant_us_per_step": 1e6 * t_plant[0] / n, "ctrl_us_per_step": 1e6 * t_ctrl[0] / n,
            "rest_us_per_step": 1e6 * (loop - t_plant[0] - t_ctrl[0]) / n,
            "terminated": r.metrics["terminated"], "reason": r.metrics["reason"]}


def measure(case_name: str, n_dfig: int | None, control_dt: float, seconds: float, kind: str = "adm",
            repeat: int = 3) -> dict:
    """The best (shortest wall time) of ``repeat`` runs of :func:`measure_once`."""
    from envs.case import load_case

    case = load_case(case_name, n_dfig=n_dfig) if n_dfig else load_case(case_name)
    names = [case.generators[k].name for k in case.dfig_idx]
    label = case_name if not n_dfig else f"{case_name} ({n_dfig} DFIGs)"
    runs = [measure_once(case, label, names, control_dt, seconds, kind) for _ in range(max(1, repeat))]
    return min(runs, key=lambda r: r["wall_s"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m trainers.benchmarks", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per run (default 2)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per row, the best is shown (default 3)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--kind", default="adm", choices=("adm", "bdm"))
    args = ap.parse_args(argv)
    import os

    import torch

    torch.set_num_threads(args.threads)
    cases = [("rps", None, 1e-3), ("rps", None, 1e-2), ("rps-farm", 20, 1e-3)]
    la = os.getloadavg()
    print(f"closed loop, {args.kind.upper()}-MPC with online learning, {args.seconds:g} s simulated per run, "
          f"best of {args.repeat}, torch threads {args.threads}, load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    print("| case | control dt (ms) | steps | wall (s) | x real time | cpu x real time | loop us/step | "
          "plant us/step | controller us/step | rest us/step | 600 s study (min) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, n, dt in cases:
        r = measure(name, n, dt, args.seconds, args.kind, args.repeat)
        end = "" if not r["terminated"] else f" (terminated: {r['reason']})"
        print(f"| {r['case']} | {1e3 * dt:g} | {r['steps']} | {r['wall_s']:.2f} | {r['rtf']:.2f} | {r['rtf_cpu']:.2f} | "
              f"{r['loop_us_per_step']:.0f} | {r['plant_us_per_step']:.0f} | {r['ctrl_us_per_step']:.0f} | "
              f"{r['rest_us_per_step']:.0f} | {600 / r['rtf'] / 60:.1f}{end} |", flush=True)
    la = os.getloadavg()
    print(f"load average after: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
