"""Speed and accuracy of the plant: ``python -m envs.benchmarks``.

Prints, for a case (``rps`` by default) at the plant's default RK4 step:

- the step check (fastest mode of the numerical linearisation, the largest stable step);
- the cost of one right-hand-side evaluation and of ``Plant.advance`` over one 1 ms control
  interval (medians of repeated timings);
- the **real-time factor** (simulated seconds per wall-clock second) of the plant alone, for a
  run without events and for a run with a 0.1 s mid-line fault on ``L3-1`` (RK4 only: no
  measurement post-processing, one core);
- the largest state error of RK4 (at the default step and at half of it) against
  ``scipy.integrate.solve_ivp(method="Radau", rtol=1e-10, atol=1e-12)`` on the same right-hand
  side over a 2 s fault run (restarted at the switching times), for the test case (0.02 pu fault
  resistance at S = 0.1) and for a bolted fault at the case dispatch, with the largest real part
  of the Jacobian eigenvalues during the fault (the trajectory's own sensitivity).

Numbers depend on the machine; the README quotes one run with its command.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from envs.integrate import integrate, reference_solve


def _median_time(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(case: str = "rps", duration: float = 5.0, dt: float | None = None, fault_line: str = "L3-1",
        ref_duration: float = 2.0, out=sys.stdout) -> dict:
    """Run the benchmark and print it; returns the numbers as a dict."""
    from envs.faults import LineFault
    from envs.system import Plant

    t_build = time.perf_counter()
    plant = Plant.from_case(case)
    t_build = time.perf_counter() - t_build
    plant.set_events(())
    h = plant.checked_step(dt)
    chk = plant.step_check(h)
    res = {"case": case, "n_states": plant.layout.size, "dt_s": h, "build_s": t_build,
           "lambda_max": [chk.lambda_max.real, chk.lambda_max.imag], "dt_max_s": chk.dt_max}
    print(f"case {case}: {plant.layout.size} states, {len(plant.gen_names)} generators "
          f"({', '.join(f'{g}:{k}' for g, k in zip(plant.gen_names, plant.gen_kinds))}); built in {t_build:.3f} s",
          file=out)
    print(f"step {h * 1e3:.4g} ms; fastest mode {chk.lambda_max.real:.4g}{chk.lambda_max.imag:+.4g}j 1/s, "
          f"dt*|lambda_max| = {chk.z_max:.3g}; largest RK4-stable step {chk.dt_max * 1e3:.4g} ms", file=out)

    f = plant.segment_rhs(0.0, 1.0, None)
    x0 = plant.x0
    n_rep = 2000
    t_rhs = _median_time(lambda: [f(0.0, x0) for _ in range(n_rep)], 5) / n_rep
    res["rhs_us"] = t_rhs * 1e6
    print(f"one rhs evaluation: {t_rhs * 1e6:.1f} us (4 per RK4 step)", file=out)
    t_adv = _median_time(lambda: [plant.advance(x0, 0.0, 1e-3, h) for _ in range(n_rep)], 5) / n_rep
    res["advance_1ms_us"] = t_adv * 1e6
    print(f"Plant.advance over one 1 ms control interval: {t_adv * 1e6:.1f} us", file=out)

    def timed(events, T):
        plant.set_events(events)
        t0 = time.perf_counter()
        ts, xs = integrate(lambda a, b: plant.segment_rhs(a, b, None), plant.x0, 0.0, T, h,
                           breakpoints=plant.switching_times, save_every=1)
        return time.perf_counter() - t0, ts, xs

    wall0, _, _ = timed((), duration)
    fault = [LineFault(line=fault_line, location=0.5, t_on=0.1, t_clear=0.2)]
    wall1, _, _ = timed(fault, duration)
    res["rtf_no_event"] = duration / wall0
    res["rtf_fault"] = duration / wall1
    print(f"real-time factor, {duration:g} s without events: {duration / wall0:.1f}x "
          f"({wall0:.3f} s wall)", file=out)
    print(f"real-time factor, {duration:g} s with a 0.1 s fault on {fault_line}: {duration / wall1:.1f}x "
          f"({wall1:.3f} s wall)", file=out)

    # the environment: one episode, 10 ms control interval, the farm driven by its held
    # operating-point rotor voltages (observations computed every interval)
    from envs.env import RPSEnv

    env = RPSEnv(case, duration=duration, control_dt=0.01, dt=h, external=[plant.dfig_names[0]] if plant.dfig_names else None)
    env.reset(seed=0)
    a0 = env.plant.action0.copy() if env.action_shape[0] else None
    t0 = time.perf_counter()
    done = False
    while not done:
        _, _, term, trunc, _ = env.step(a0)
        done = term or trunc
    wall2 = time.perf_counter() - t0
    res["rtf_env"] = duration / wall2
    print(f"RPSEnv, {duration:g} s episode at 10 ms control interval (observations every step): "
          f"{duration / wall2:.1f}x real time", file=out)

    # accuracy: the same right-hand side integrated by Radau at rtol 1e-10, restarted at the
    # switching times; at the default step and at half of it (to separate integration error from
    # the sensitivity of the trajectory itself)
    cases = [("L3-1 mid-line, R = 0.02 pu, S = 0.1 (the test case)", 0.1, 0.02),
             (f"{fault_line} mid-line, bolted, case dispatch", None, 0.0)]
    for label, slip, r in cases:
        p2 = Plant.from_case(case, slip=slip)
        p2.set_events([LineFault(line=fault_line, location=0.5, resistance=r, t_on=0.1, t_clear=0.2)])
        errs = []
        for step in (h, h / 2):
            ts, xs = integrate(lambda a, b: p2.segment_rhs(a, b, None), p2.x0, 0.0, ref_duration, step,
                               breakpoints=p2.switching_times, save_every=1)
            t0 = time.perf_counter()
            ref = reference_solve(lambda a, b: p2.segment_rhs(a, b, None), p2.x0, 0.0, ref_duration, ts,
                                  breakpoints=p2.switching_times, method="Radau", rtol=1e-10, atol=1e-12)
            t_ref = time.perf_counter() - t0
            err = np.abs(xs - ref)
            worst = p2.layout.names[int(np.unravel_index(np.argmax(err), err.shape)[1])]
            errs.append(float(err.max()))
            print(f"{label}: RK4 at {step * 1e3:.4g} ms vs solve_ivp Radau (rtol 1e-10, atol 1e-12; "
                  f"{t_ref:.1f} s) over {ref_duration:g} s: max |error| {err.max():.3g} (worst {worst})", file=out)
        # the largest real part of the Jacobian eigenvalues along the fault-on trajectory: a
        # positive value means neighbouring trajectories separate (any solver's error grows)
        ts, xs = integrate(lambda a, b: p2.segment_rhs(a, b, None), p2.x0, 0.0, 0.2, h,
                           breakpoints=p2.switching_times, save_every=5)
        growth = max(float(np.max(np.linalg.eigvals(p2.jacobian(x, t=t)).real)) for t, x in zip(ts, xs) if 0.1 < t < 0.2)
        print(f"  largest real eigenvalue of the Jacobian during the fault: {growth:.3g} 1/s", file=out)
        res[f"max_error_vs_radau[{label}]"] = errs
        res[f"max_growth_rate_during_fault[{label}]"] = growth
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m envs.benchmarks", description=__doc__.splitlines()[0])
    p.add_argument("--case", default="rps")
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--dt", type=float, default=None)
    p.add_argument("--fault", default="L3-1")
    args = p.parse_args(argv)
    run(args.case, args.duration, args.dt, args.fault)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
