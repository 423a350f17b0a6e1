"""The benchmark command: ``torchmpc bench`` (also ``python -m trainers.benchmarks``).

One run prints every speed figure of issue 9 beside its target (``TARGETS``), one table per
section, on one torch thread, with the load average before and after (the machine is shared:
compare figures of one run with each other, not across runs):

``layer``
    The MPC layer (:func:`torchmpc.benchmarks.bench_mpc`) at batch 1 and 1024 against the bare
    kernel floor of the same problem (:func:`torchmpc.benchmarks.cholesky_floor`: LAPACK's 6x6
    Cholesky factorisation and solve) and against mpc.pytorch (:mod:`torchmpc.benchmarks_peers`,
    run in the peer environment given by ``--peer-python``; skipped with the reason otherwise).
``controller``
    ``ADMMPC.step`` and the adapter's calls (``learn_guarded`` + ``step_trusted``) on the
    synthetic DFIG-sized bank for 1, 10 and 100 turbines (one batched controller;
    :func:`torchmpc.benchmarks.bench_controller`).
``plant``
    ``RPSEnv.step`` (RK4 over one 1 ms control interval and the measurement) of ``rps-farm``
    with 1, 10 and 100 DFIG units, every DFIG external with its operating-point action held.
``loop``
    The closed-loop real-time factor (simulated seconds per wall second) of the trainer's loop
    (``trainers.loop.run_episode``: adapter, plant, metrics, no logger, no checkpoints) with
    ADM-MPC learning every sample at 1 ms and 10 ms on ``rps``, ``rps-farm`` (20 units) and
    ``rps-farm`` with 100 units, and the built-in PI on ``rps`` at 1 ms.
``faults``
    The throughput of fault scenarios (``trainers.studies.fault.run_controlled``, ADM-MPC,
    ``rps``, a mid-line fault on L3-1 with the resistance and clearing time varied per scenario)
    run one after another, and the batched figure where a batched scenario API exists.
``batch``
    The per-scenario throughput of a batch of 32 fault scenarios (the fault study's built-in PI
    runs, ``rps``, a mid-line fault on L3-1, resistance and clearing time varied) in one batch
    (``trainers.studies.fault_run.run_builtin_batch``: ``envs.plant_batch``, one compiled call)
    against the same 32 run one after another (``run_controlled``), side by side, with the
    split of the batch's time (scenario set-up, compiled stepping, compiled measurements, the
    rest).
``startup``
    Seconds from the start of a fresh process to the first closed-loop step of the main job
    (``rps``, ADM-MPC, 1 ms), twice: the second start is the one with compiled code cached.
``learning`` (only when named in ``--only``)
    Not a timing: :func:`torchmpc.benchmarks.learning_experiment` for every gradient path.

Each figure is the median (the minimum beside it) of repeats, or for whole runs the best of
``--repeat`` runs. ``--quick`` shortens every section to seconds (fewer repeats, shorter runs,
the 100-unit farm left out) for a smoke test; its figures are not the measurement.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

SECTIONS = ("layer", "controller", "plant", "loop", "faults", "batch", "startup")
EXTRA_SECTIONS = ("learning",)
ROOT = Path(__file__).resolve().parent.parent

#: The targets of issue 9 ("Targets"), by the figure they apply to.
TARGETS = {
    "controller_us_per_turbine": 15.0,     # the compiled step, called from Python
    "rtf_adm_rps_1ms": 20.0,
    "rtf_pi_rps_1ms": 40.0,
    "rtf_adm_farm100_1ms": 1.0,
    "batch32_speedup": 8.0,
    "second_start_s": 3.0,
}


class BenchError(ValueError):
    """Bad input to the benchmark command (exit code 2)."""


# --------------------------------------------------------------------------- printing
class Table:
    """One section's table: ``| figure | measured | target | verdict |`` rows, printed as they come."""

    HEADER = "| figure | measured | target | verdict |\n|---|---|---|---|"

    def __init__(self, title: str, note: str = "", out=None):
        self.out = out or sys.stdout
        print(f"\n### {title}", file=self.out)
        if note:
            print(note, file=self.out)
        print(self.HEADER, file=self.out, flush=True)

    def row(self, figure: str, measured: str, target: str = "-", verdict: str = "-") -> None:
        print(f"| {figure} | {measured} | {target} | {verdict} |", file=self.out, flush=True)


def verdict(value: float, target: float, *, at_most: bool = False) -> str:
    """``met`` / ``not met`` of ``value`` against ``target`` (at least it, or ``at_most``)."""
    ok = value <= target if at_most else value >= target
    return "met" if ok else "not met"


def _us(t) -> str:
    return f"{t.median_us:.1f} us (min {t.min_us:.1f})"


# --------------------------------------------------------------------------- backend option
def backend_kwargs(cls, backend: str | None) -> dict:
    """``{"backend": backend}`` for a configuration dataclass ``cls`` that has that field, ``{}``
    without a backend; :class:`BenchError` when one is asked for and ``cls`` has no such field."""
    if backend is None:
        return {}
    if "backend" not in {f.name for f in dataclasses.fields(cls)}:
        raise BenchError(f"--backend {backend}: {cls.__module__}.{cls.__name__} has no 'backend' option in "
                         "this build; run without --backend")
    return {"backend": backend}


# --------------------------------------------------------------------------- sections
class Bench:
    """The state of one run of the command: options, and the environments built so far (a
    100-unit farm takes a minute to build, so the plant and loop sections share them)."""

    def __init__(self, args, out=None):
        self.a = args
        self.out = out or sys.stdout
        self.quick = bool(args.quick)
        self._envs: dict = {}

    # ------------------------------------------------------------------ helpers
    def reps(self, full: int, quick: int) -> int:
        return quick if self.quick else full

    def farm_sizes(self) -> tuple[int, ...]:
        return (1, 10) if self.quick else (1, 10, 100)

    def env(self, case_name: str, n_dfig: int | None, control_dt: float, external: bool = True):
        """The closed-loop environment of a case (built once per run of the command)."""
        from envs.case import load_case
        from envs.env import RPSEnv

        key = (case_name, n_dfig, control_dt, external)
        if key not in self._envs:
            case = load_case(case_name, n_dfig=n_dfig) if n_dfig else load_case(case_name)
            names = [case.generators[k].name for k in case.dfig_idx] if external else []
            self._envs[key] = (case, RPSEnv(case, duration=3600.0, control_dt=control_dt, external=names, slip=0.1))
        return self._envs[key]

    def settings(self, **values):
        """The trainer's ``ControllerSettings`` with ``values`` and the ``--backend`` option."""
        from .controller_factory import ControllerSettings

        return ControllerSettings(**values, **backend_kwargs(ControllerSettings, self.a.backend))

    # ------------------------------------------------------------------ layer
    def layer(self) -> None:
        from torchmpc.benchmarks import bench_mpc, cholesky_floor

        t = Table("MPC layer (synthetic bank: n = 5 models, 5 augmented states, 2 inputs, 2 outputs, "
                  "Np = 10, Nu = 3; float64)", out=self.out)
        reps = self.reps(300, 30)
        floor, err = cholesky_floor(self.reps(3000, 300))
        big = 64 if self.quick else 1024
        (_, f1, b1, _), (_, fB, bB, _) = bench_mpc((1, big), reps)
        (_, fb1, bb1, frac), = bench_mpc((1,), reps, bounded=True)
        t.row("bare kernel floor: 6x6 Cholesky factor + solve (LAPACK dpotrf/dpotrs on numpy), batch 1",
              _us(floor), "-", f"same problem: max abs dU diff vs the layer {err:.1e}")
        t.row("layer forward, unconstrained, batch 1", _us(f1), "-",
              f"{f1.median_us / floor.median_us:.0f}x the floor")
        t.row("layer forward+backward, unconstrained, batch 1", _us(b1), "-",
              f"{b1.median_us / floor.median_us:.0f}x the floor")
        t.row(f"layer forward, box bounds +-1.5 (active in {100 * frac:.0f} % of problems), batch 1", _us(fb1),
              "-", f"{fb1.median_us / floor.median_us:.0f}x the floor")
        t.row("layer forward+backward, box bounds +-1.5, batch 1", _us(bb1), "-",
              f"{bb1.median_us / floor.median_us:.0f}x the floor")
        t.row(f"layer forward, unconstrained, batch {big}, per problem",
              f"{fB.median_us / big:.2f} us", "-", f"{fB.median_us / big / floor.median_us:.2f}x the floor")
        t.row(f"layer forward+backward, unconstrained, batch {big}, per problem",
              f"{bB.median_us / big:.2f} us", "-", f"{bB.median_us / big / floor.median_us:.2f}x the floor")
        self._peers(t, (1, big))

    def _peers(self, t: Table, batches) -> None:
        py = self.a.peer_python
        if not py:
            t.row("mpc.pytorch", "skipped", "-", "no peer environment: give --peer-python PATH (torchmpc.benchmarks_peers)")
            return
        cmd = [py, "-m", "torchmpc.benchmarks_peers", "--batches", *map(str, batches),
               "--reps", str(self.reps(20, 3)), "--budget", str(0.2 if self.quick else 2.0)]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
                   OMP_NUM_THREADS="1")
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=1800)
        except OSError as exc:
            t.row("mpc.pytorch", "skipped", "-", f"cannot run {py}: {exc}")
            return
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or ["no output"])[-1]
            t.row("mpc.pytorch", "skipped", "-", f"the peer run failed (exit {p.returncode}): {last}")
            return
        res = json.loads(p.stdout)
        for tool, why in res["skipped"].items():
            t.row(tool, "skipped", "-", f"not installed in the peer environment ({why})")
        ours = {r["batch"]: r for r in res["rows"] if r["tool"] == "torchmpc"}
        for r in res["rows"]:
            B = r["batch"]
            fig = f"{r['tool']} (torch {res['torch']}, numpy {res['numpy']}), batch {B}: forward / forward+backward"
            meas = f"{r['fwd_us'] / B:.1f} / {r['fwdbwd_us'] / B:.1f} us per problem"
            if r["tool"] == "torchmpc":
                t.row(fig, meas, "-", "the reference of the peer rows")
            else:
                o = ours[B]
                t.row(fig, meas, "-", f"{r['fwd_us'] / o['fwd_us']:.0f}x / {r['fwdbwd_us'] / o['fwdbwd_us']:.0f}x ours; "
                      f"max abs diff dU {r['du_diff']:.1e}, gradient {r['grad_diff']:.1e}")

    # ------------------------------------------------------------------ controller
    def controller(self) -> None:
        from torchmpc.benchmarks import bench_controller
        from torchmpc.controller import ControllerConfig

        cfg = ControllerConfig(**backend_kwargs(ControllerConfig, self.a.backend))
        backend = getattr(cfg, "backend", "torch (the only one in this build)")
        t = Table(f"controller step (ADMMPC.step: Kalman bank, network, MPC, online update; synthetic "
                  f"DFIG-sized bank; backend {backend})", out=self.out)
        target = TARGETS["controller_us_per_turbine"]
        for N, tm, tt in bench_controller((1, 10, 100), self.reps(300, 20), cfg):
            per, per_t = tm.median_us / N, tt.median_us / N
            name = f"{N} turbine{'s' if N > 1 else ''}, per turbine"
            t.row(f"{name}, ADMMPC.step (with input checks)", f"{per:.1f} us; a step {_us(tm)}", "-", "-")
            t.row(f"{name}, learn_guarded + step_trusted (the adapter's calls)", f"{per_t:.1f} us; a step {_us(tt)}",
                  f"<= {target:g} us per turbine (compiled step)", verdict(per_t, target, at_most=True))

    # ------------------------------------------------------------------ plant
    def plant(self) -> None:
        import numpy as np

        from torchmpc.benchmarks import time_call

        t = Table("plant step (RPSEnv.step at a 1 ms control interval: RK4 at the plant's step and the "
                  "measurement; rps-farm, every DFIG external, operating-point action held)", out=self.out)
        for n in self.farm_sizes():
            _, env = self.env("rps-farm", n, 1e-3)
            env.reset(seed=0)
            a0 = np.array(env.plant.action0, dtype=float)
            tm = time_call(lambda: env.step(a0), self.reps(300 if n < 100 else 60, 20), warmup=5)
            target, v = "-", "-"
            if n == 100:
                target = "implied by 100 turbines at >= 1x real time: plant + controller <= 1000 us"
                v = verdict(tm.median_us, 1000.0, at_most=True)
            t.row(f"{n} DFIG unit{'s' if n > 1 else ''} ({env.plant.layout.size} states)", _us(tm), target, v)
        if self.quick:
            t.row("100 DFIG units", "skipped", "-", "--quick (building the 100-unit farm takes about a minute)")

    # ------------------------------------------------------------------ loop
    def run_loop(self, case_name: str, n_dfig: int | None, control_dt: float, kind: str) -> dict:
        """The best (shortest wall time) of ``--repeat`` closed-loop runs of ``--seconds`` simulated."""
        from .controller_factory import make_controller
        from .loop import run_episode

        case, env = self.env(case_name, n_dfig, control_dt, external=kind != "pi")
        settings = self.settings(eta=1.0, warm_start_s=0.0)
        seconds = 0.1 if self.quick else self.a.seconds if n_dfig != 100 else min(self.a.seconds, 0.5)
        steps = max(1, int(round(seconds / control_dt)))
        best = None
        for _ in range(1 if self.quick else max(1, self.a.repeat)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ad = make_controller(kind, env, settings, case=case)
            c0, t0 = time.process_time(), time.perf_counter()
            r = run_episode(env, ad, None, seed=0, log_every=10, checkpoint_every_s=0.0, max_steps=steps)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            run = dict(sim=r.metrics["duration_s"], steps=r.metrics["steps"], wall=wall, cpu=cpu,
                       end=r.metrics["reason"] if r.metrics["terminated"] else None)
            if best is None or run["wall"] < best["wall"]:
                best = run
        return best

    def loop(self) -> None:
        rows = [("rps", None, 1e-3, "adm", "rtf_adm_rps_1ms"), ("rps", None, 1e-3, "pi", "rtf_pi_rps_1ms"),
                ("rps", None, 1e-2, "adm", None), ("rps-farm", 20, 1e-3, "adm", None),
                ("rps-farm", 20, 1e-2, "adm", None), ("rps-farm", 100, 1e-3, "adm", "rtf_adm_farm100_1ms"),
                ("rps-farm", 100, 1e-2, "adm", None)]
        reps = 1 if self.quick else self.a.repeat
        sim = "0.1 s simulated per run" if self.quick else f"{self.a.seconds:g} s simulated per run, 0.5 s on 100 units"
        t = Table(f"closed loop (trainers.loop.run_episode, online learning every sample; {sim}; best of {reps})",
                  out=self.out)
        for case_name, n, dt, kind, key in rows:
            label = f"{'PI' if kind == 'pi' else 'ADM-MPC'}, {case_name}{f' ({n} units)' if n else ''}, {1e3 * dt:g} ms"
            if self.quick and n == 100:
                t.row(label, "skipped", "-", "--quick")
                continue
            r = self.run_loop(case_name, n, dt, kind)
            rtf = r["sim"] / r["wall"]
            end = f"; terminated: {r['end']}" if r["end"] else ""
            meas = (f"{rtf:.2f}x real time (cpu {r['sim'] / r['cpu']:.2f}x; "
                    f"{1e6 * r['wall'] / max(1, r['steps']):.0f} us per step{end})")
            if key:
                t.row(label, meas, f">= {TARGETS[key]:g}x", verdict(rtf, TARGETS[key]))
            else:
                t.row(label, meas)

    # ------------------------------------------------------------------ faults
    def faults(self) -> None:
        from envs.faults import LineFault

        from .studies.fault import run_controlled

        n = 2 if self.quick else 32
        duration = 0.3 if self.quick else 1.0
        t = Table(f"fault scenarios (run_controlled: rps, ADM-MPC at 1 ms, a mid-line fault on L3-1 at 0.1 s, "
                  f"{duration:g} s each, resistance and clearing time varied)", out=self.out)
        scen = [(0.1 * (k % 8) / 7, 0.05 + 0.05 * (k // 8)) for k in range(n)]    # (R pu, fault duration s)
        cfg = self.settings() if self.a.backend else None          # None: the study's default
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for R, fd in scen:
                run_controlled("rps", "adm", [LineFault(line="L3-1", location=0.5, resistance=R, t_on=0.1,
                                                        t_clear=0.1 + fd)], duration, slip=0.1,
                               controller_config=cfg)
        wall = time.perf_counter() - t0
        t.row(f"{n} scenarios one after another", f"{n / wall * 60:.1f} scenarios per minute "
              f"({wall / n:.2f} s each, {n * duration / wall:.2f}x real time)", "-", "the baseline of the batch")
        t.row("a batch of 32 ADM-MPC scenarios in one process", "not available", f">= {TARGETS['batch32_speedup']:g}x "
              "the sequential throughput", "not met: the MPC closed loop is not batched in this build (the "
              "built-in PI's batch: section batch)")

    # ------------------------------------------------------------------ batch
    def batch(self) -> None:
        import numpy as np

        from envs.faults import LineFault
        from envs.plant_batch import PlantBatch
        from envs.system import Plant

        from .studies.fault_run import run_builtin_batch, run_controlled

        n = 4 if self.quick else 32
        duration = 0.3 if self.quick else 3.0
        target = TARGETS["batch32_speedup"]
        t = Table(f"a batch of {n} fault scenarios (the fault study's PI runs: rps at S = 0.1, a mid-line fault on "
                  f"L3-1 at 0.1 s, {duration:g} s each, 2 ms RK4 step, resistance and clearing time varied; best "
                  f"of {1 if self.quick else max(1, self.a.repeat)} side-by-side pairs)", out=self.out)
        runs = [([LineFault(line="L3-1", location=0.5, resistance=0.1 * (k % 8) / 7, t_on=0.1,
                            t_clear=0.15 + 0.05 * (k // 8))], 0.1) for k in range(n)]
        run_builtin_batch("rps", "pi", runs[:1], 0.01)        # loads the compiled code once (not timed)
        seq = bat = math.inf
        for _ in range(1 if self.quick else max(1, self.a.repeat)):
            t0 = time.perf_counter()
            for ev, slip in runs:
                run_controlled("rps", "pi", ev, duration, slip=slip)
            seq = min(seq, time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_builtin_batch("rps", "pi", runs, duration)
            bat = min(bat, time.perf_counter() - t0)
        t.row(f"{n} scenarios one after another (run_controlled)", f"{n / seq:.1f} scenarios/s ({seq / n * 1e3:.0f} ms "
              f"each)", "-", "the baseline")
        ratio = seq / bat
        t.row(f"a batch of {n} (run_builtin_batch, one process, one compiled call)",
              f"{n / bat:.1f} scenarios/s ({bat / n * 1e3:.0f} ms each): {ratio:.1f}x",
              f">= {target:g}x the sequential throughput",
              verdict(ratio, target) + ("" if n == 32 else f" (--quick: {n} scenarios, not the measurement)"))
        # where the batch's time goes: the same scenarios' set-up, stepping and measurements, timed apart
        t0 = time.perf_counter()
        base = Plant.from_case("rps", slip=0.1)
        plants = [base.with_events(ev) for ev, _ in runs]
        h = base.checked_step(None)
        t_set = time.perf_counter() - t0
        pb = PlantBatch(plants, protection=False, synchronism=False)
        x = np.ascontiguousarray(np.array([p.x0 for p in plants]))
        steps = int(sum(g[:, 2].sum() for g in (p.segments(0.0, duration, h) for p in plants)))
        t0 = time.perf_counter()
        rec_t, rec_x, n_rec = pb.advance(x, 0.0, duration, h, record=steps // n + 8)
        t_step = time.perf_counter() - t0
        xs = [rec_x[b, :n_rec[b]] for b in range(n)]
        t0 = time.perf_counter()
        pb.measure(xs, [rec_t[b, :n_rec[b]] for b in range(n)])
        t_meas = time.perf_counter() - t0
        tot = t_set + t_step + t_meas
        t.row("the batch's time, split (one more pass, timed in parts)",
              f"set-up (plant, events: network reductions) {t_set / tot:.0%}, compiled stepping {t_step / tot:.0%} "
              f"({t_step / steps * 1e6:.1f} us per RK4 step), compiled measurements {t_meas / tot:.0%}", "-",
              "the stepping is one scenario after another (no parallel, IEEE-exact): the gain is the Python "
              "per-step work of the sequential runs that it removes")

    # ------------------------------------------------------------------ startup
    def startup(self) -> None:
        t = Table("start-up of the main job (a fresh process: imports, rps plant, ADM-MPC adapter, first "
                  "closed-loop step at 1 ms)", out=self.out)
        target = TARGETS["second_start_s"]
        code = ("import time, torch; torch.set_num_threads(1); import trainers.benchmarks as b; "
                f"b.first_step({self.a.backend!r}); print(time.time())")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
        for k, label in enumerate(("first start", "second start")):
            t0 = time.time()
            p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env,
                               timeout=600)
            if p.returncode != 0:
                t.row(label, "failed", "-", (p.stderr.strip().splitlines() or ["no output"])[-1])
                return
            s = float(p.stdout.strip().splitlines()[-1]) - t0
            if k == 0:
                t.row(label, f"{s:.2f} s", "-", "fills the on-disk cache of compiled code, where there is any")
            else:
                t.row(label, f"{s:.2f} s", f"< {target:g} s", verdict(s, target, at_most=True))

    # ------------------------------------------------------------------ learning
    def learning(self) -> None:
        from torchmpc.benchmarks import learning_experiment

        print("\n### online learning on the synthetic plant (member 0; not a timing)", file=self.out)
        print("| path | eta | mean E frozen | mean E learned | weight of the true member start -> end |", file=self.out)
        print("|---|---|---|---|---|", file=self.out)
        for path in ("paper", "paper-literal", "model", "full"):
            for eta in (10.0, 100.0, 1000.0):
                e0, e1, w0, w1 = learning_experiment(path, eta, steps=60 if self.quick else 600)
                print(f"| {path} | {eta:g} | {e0:.3g} | {e1:.3g} | {float(w0[0]):.2f} -> {float(w1[0]):.2f} |",
                      file=self.out, flush=True)


def first_step(backend: str | None = None) -> None:
    """The main job's start: the ``rps`` plant at a 1 ms control interval, the ADM-MPC adapter,
    one closed-loop step (what ``startup`` times in a fresh process)."""
    from .controller_factory import ControllerSettings, make_controller
    from .loop import run_episode

    from envs.case import load_case
    from envs.env import RPSEnv

    case = load_case("rps")
    env = RPSEnv(case, duration=1.0, control_dt=1e-3, external=[case.generators[k].name for k in case.dfig_idx])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad = make_controller("adm", env, ControllerSettings(**backend_kwargs(ControllerSettings, backend)), case=case)
    run_episode(env, ad, None, seed=0, checkpoint_every_s=0.0, max_steps=1)


# --------------------------------------------------------------------------- command
def parse_sections(only: str | None) -> tuple[str, ...]:
    """The sections named by ``--only`` (all of :data:`SECTIONS` without it)."""
    if only is None:
        return SECTIONS
    names = tuple(s.strip() for s in only.split(",") if s.strip())
    known = SECTIONS + EXTRA_SECTIONS
    bad = [s for s in names if s not in known]
    if bad or not names:
        raise BenchError(f"--only: expected a comma-separated list of {', '.join(known)}, got {only!r}")
    return names


def run(args, out=None) -> int:
    """Run the sections of ``args`` and print them; returns the exit code."""
    import numpy as np
    import torch

    from torchmpc.benchmarks import loadavg

    sections = parse_sections(args.only)
    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise BenchError(f"--seconds: expected a positive number of simulated seconds, got {args.seconds!r}")
    if args.repeat < 1:
        raise BenchError(f"--repeat: expected a positive number of runs, got {args.repeat!r}")
    if args.peer_python and not Path(args.peer_python).is_file():
        raise BenchError(f"--peer-python: expected the path of a python executable, got {args.peer_python!r} "
                         "(no such file)")
    if args.backend:       # the configurations the chosen sections use must have the option
        from torchmpc.controller import ControllerConfig

        from .controller_factory import ControllerSettings

        if "controller" in sections:
            backend_kwargs(ControllerConfig, args.backend)
        if {"loop", "faults", "startup"} & set(sections):
            backend_kwargs(ControllerSettings, args.backend)
    out = out or sys.stdout
    torch.set_num_threads(1)
    b = Bench(args, out)
    print(f"torchmpc bench{' --quick (not the measurement)' if b.quick else ''}: sections {', '.join(sections)}; "
          f"torch {torch.__version__} (1 thread), numpy {np.__version__}, python {sys.version.split()[0]}, "
          f"{os.cpu_count()} cores", file=out)
    print(f"load average at start (1/5/15 min): {loadavg()}", file=out, flush=True)
    for s in sections:
        getattr(b, s)()
    print(f"\nload average at end: {loadavg()}", file=out)
    return 0


def cli_bench(args) -> int:
    """Runner of ``torchmpc bench``."""
    try:
        return run(args)
    except BenchError as exc:
        print(f"torchmpc bench: {exc}", file=sys.stderr)
        return 2


def main(argv=None) -> int:
    """``python -m trainers.benchmarks [OPTIONS]`` is ``torchmpc bench [OPTIONS]``."""
    from .cli import main as cli_main

    return cli_main(["bench", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
