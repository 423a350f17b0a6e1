"""Time-domain simulation of the plant with its built-in controls, and ``torchmpc simulate``.

:func:`simulate` builds the :class:`envs.system.Plant` of a case, applies the fault events (their
networks computed once, ``envs.faults.network_schedule``), steps it with the plant's one stepper
(``envs.plant_batch.simulate_batch`` of one scenario: the compiled RK4 of ``envs.plant_kernel``,
the step checked by ``Plant.checked_step``, the fault ride-through switches of ``envs.frt`` where
a case has them, the recording and measurements in compiled calls) and returns a :class:`Trajectory` with the states, every generator's
measurements and a stability summary.

Stability summary (``Trajectory.summary()``, written to ``summary.json`` by the command):

- ``stable``: no loss of synchronism, i.e. the spread of the SG rotor angles stayed at or below
  180 degrees over the whole run (the same test that terminates an ``RPSEnv`` episode), and the
  run reached its end;
- ``max_angle_spread_deg``: the largest spread (max - min) of the SG rotor angles, degrees;
- ``min_terminal_voltage_pu``: the smallest terminal-voltage magnitude of any generator, pu;
- ``max_vdc_v``: the largest DC-link voltage of any DFIG, V;
- ``protection_trip_time_s``: the first time a DC-link voltage exceeded the trip level (None if
  never). As in the paper's fault runs, the protection is *not* acted on in a simulation (the
  DFIG stays connected so the full response is visible); ``RPSEnv`` terminates on it instead.
"""
from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np


__all__ = ["Trajectory", "simulate", "cli_simulate"]


@dataclass(frozen=True)
class Trajectory:
    """The result of :func:`simulate`.

    Attributes
    ----------
    t : (m,) array, s
        Recorded times (every ``save_every``-th step, every switching time, the end).
    x : (m, n_x) array
        States, layout ``state_names`` (``envs.system.StateLayout``).
    state_names : tuple of str
        Name of every state, ``"<generator>.<state>"``.
    gen_names, gen_kinds : tuple of str
        Generators in case order and their kind (``"dfig"`` / ``"sg"``).
    measurements : dict
        ``measurements[gen][name]`` is an (m,) array (names and units: ``envs.env`` docstring).
    wind_speed : (m, n_dfig) array, m/s
        Wind speed of every DFIG over the step that ends at each recorded time (at ``t = 0``: the
        initial one).
    switching_times : tuple of float, s
        Times at which the network changes (fault on, fault cleared).
    completed : bool
        Whether the run reached ``t_end`` (False if it stopped: loss of synchronism with
        ``stop_on_instability``, or a state outside the model's validity, see ``meta["stop_reason"]``).
    meta : dict
        ``dt_s``, ``slip``, ``wind_speed_ms``, ``stop_reason`` (copied into the summary).
    """

    t: np.ndarray
    x: np.ndarray
    state_names: tuple[str, ...]
    gen_names: tuple[str, ...]
    gen_kinds: tuple[str, ...]
    measurements: dict[str, dict[str, np.ndarray]]
    wind_speed: np.ndarray
    switching_times: tuple[float, ...]
    completed: bool = True
    meta: dict[str, Any] = field(default_factory=dict)

    def state(self, name: str) -> np.ndarray:
        """The (m,) history of one named state."""
        from envs.errors import UnknownNameError

        try:
            return self.x[:, self.state_names.index(name)]
        except ValueError:
            raise UnknownNameError(f"unknown state {name!r}; known: {list(self.state_names)}") from None

    @property
    def angle_spread_deg(self) -> np.ndarray:
        """Spread (max - min) of the SG rotor angles at every recorded time, degrees (0 with < 2 SGs)."""
        idx = [self.state_names.index(f"{g}.delta") for g, k in zip(self.gen_names, self.gen_kinds) if k == "sg"]
        if len(idx) < 2:
            return np.zeros(self.t.size)
        d = np.degrees(self.x[:, idx])
        return d.max(axis=1) - d.min(axis=1)

    def summary(self) -> dict[str, Any]:
        """The stability summary (see the module docstring)."""
        spread = self.angle_spread_deg
        vt = [self.measurements[g]["Vt"] for g in self.gen_names]
        vdc = [self.measurements[g]["Vdc"] for g, k in zip(self.gen_names, self.gen_kinds) if k == "dfig"]
        trip = self.meta.get("vdc_trip_v")
        trip_time = None
        if vdc and trip is not None:
            over = np.flatnonzero(np.max(np.stack(vdc), axis=0) > trip)
            trip_time = float(self.t[over[0]]) if over.size else None
        max_spread = float(spread.max()) if spread.size else 0.0
        return {
            "stable": bool(self.completed and max_spread <= 180.0),
            "max_angle_spread_deg": max_spread,
            "min_terminal_voltage_pu": float(np.min(np.stack(vt))),
            "max_vdc_v": float(np.max(np.stack(vdc))) if vdc else None,
            "protection_trip_time_s": trip_time,
            "t_end_s": float(self.t[-1]),
            "completed": bool(self.completed),
            **{k: v for k, v in self.meta.items() if k != "vdc_trip_v"},
        }

    def save_npz(self, path: str) -> None:
        """Write ``time``, ``states`` (with ``state_names``) and ``<gen>/<measurement>`` arrays."""
        arrays = {"time": self.t, "states": self.x, "state_names": np.array(self.state_names),
                  "gen_names": np.array(self.gen_names), "gen_kinds": np.array(self.gen_kinds),
                  "wind_speed": self.wind_speed, "switching_times": np.array(self.switching_times, dtype=float)}
        for g, d in self.measurements.items():
            for name, arr in d.items():
                arrays[f"{g}/{name}"] = arr
        with open(path, "wb") as fh:  # the exact name (np.savez on a name would append .npz)
            np.savez_compressed(fh, **arrays)


def simulate(case: Any = "rps", events: Sequence[Any] = (), duration: float = 5.0, dt: float | None = None,
             slip: float | None = None, external: Sequence[str] | None = None,
             actions: np.ndarray | None = None, save_every: int = 1, stop_on_instability: bool = False,
             plant=None, wind=None, wind_dt: float = 0.05) -> Trajectory:
    """Simulate a case with its built-in controls (external generators hold ``actions``).

    Parameters
    ----------
    case : str or Case
        Built-in case name or a loaded case (ignored if ``plant`` is given).
    events : sequence of fault events
        ``envs.faults.LineFault`` / ``BusFault``.
    duration : float
        Simulated time, s.
    dt : float, optional
        RK4 step, s (default: the plant's default step); checked against the fastest mode of the
        linearisation at the initial point (``SimulationError`` if outside the stability region).
    slip : float, optional
        DFIG operating slip (the wind speed is solved for under MPPT).
    external : sequence of str, optional
        Generators driven by ``actions`` instead of their built-in control.
    actions : (n_action,) array, optional
        Held inputs of the external generators (default: their operating-point values).
    save_every : int
        Record every n-th step.
    stop_on_instability : bool
        Stop as soon as the SG angle spread exceeds 180 degrees.
    plant : Plant, optional
        An already-built plant (its events are replaced by ``events``).
    wind : None, float, (n_dfig,) array or callable
        Wind speed in m/s: None holds the plant's current :attr:`~envs.system.Plant.wind_speed`
        (the operating point's for a new plant); a number or array is held; a callable
        ``wind(t) -> float or (n_dfig,)`` (e.g. ``envs.wind.PaperWindProfile``) is sampled every
        ``wind_dt`` seconds and held in between (the integration restarts at those instants, so
        the right-hand side stays smooth within each step).
    wind_dt : float
        Sampling interval of a wind callable, s.
    """
    from envs.plant_batch import simulate_batch
    from envs.system import Plant

    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    if plant is None:
        plant = Plant.from_case(case, slip=slip, external=external)
    plant.set_events(events)
    if wind is not None and not callable(wind):
        plant.set_wind_speed(wind)
    acts = None if actions is None else plant.check_action(actions)[None, :]
    out = simulate_batch([plant], duration, dt=dt, save_every=save_every, stop_on_instability=stop_on_instability,
                         actions=acts, wind=wind if callable(wind) else None, wind_dt=wind_dt)[0]
    if isinstance(out, Exception):
        raise out
    return out


def _events_from_args(args) -> list:
    from envs.faults import BusFault, LineFault

    events = []
    start = float(getattr(args, "fault_start", 0.1))
    clear = float(getattr(args, "clear", 0.1))
    r = float(getattr(args, "fault_resistance", 0.0))
    if getattr(args, "fault", None) and getattr(args, "fault_bus", None):
        raise ValueError("give either --fault LINE or --fault-bus BUS, not both")
    if getattr(args, "fault", None):
        events.append(LineFault(line=args.fault, location=float(args.fault_location), t_on=start,
                                t_clear=start + clear, resistance=r))
    elif getattr(args, "fault_bus", None):
        events.append(BusFault(bus=args.fault_bus, t_on=start, t_clear=start + clear, resistance=r))
    return events


def cli_simulate(args) -> int:
    """``torchmpc simulate``: run, print a short summary, write ``summary.json`` and ``trajectory.npz``.

    The inputs (``--out``, the fault and time arguments, the case, the slip, the step) are checked
    before the integration starts. Errors print one line on stderr and return 2 for bad input,
    1 for a failed run (``envs.errors.exit_code``); a failed run writes nothing.
    """
    from envs.errors import SimulationError, exit_code
    from envs.paths import check_output_path, write_atomic
    from envs.system import Plant

    out = getattr(args, "out", None)
    case_arg = getattr(args, "case", "rps")
    try:
        if out is not None:
            check_output_path(out, "dir")
        events = _events_from_args(args)
        duration = float(getattr(args, "duration", 5.0))
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"--duration must be a positive number of seconds, got {duration!r}")
        dt = getattr(args, "dt", None)
        plant = Plant.from_case(case_arg, slip=getattr(args, "slip", None))
        plant.set_events(events)
        try:
            plant.checked_step(dt)
        except SimulationError as exc:  # the step the user gave does not fit the plant
            raise ValueError(f"--dt {dt}: {exc}") from None
    except Exception as exc:  # the CLI boundary: one clear line
        print(f"torchmpc simulate: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exit_code(exc)
    try:
        traj = simulate(events=events, duration=duration, dt=dt, plant=plant)
        summ = traj.summary()
        summ["case"] = str(case_arg)
        summ["events"] = [repr(e) for e in events]
        print(f"case {summ['case']}: {len(traj.t) - 1} recorded steps to t = {summ['t_end_s']:.3f} s "
              f"(dt {summ['dt_s'] * 1e3:.3g} ms); events: {', '.join(summ['events']) or 'none'}")
        print(f"stable: {summ['stable']}; max SG angle spread {summ['max_angle_spread_deg']:.2f} deg; "
              f"min terminal voltage {summ['min_terminal_voltage_pu']:.4f} pu; "
              + (f"max Vdc {summ['max_vdc_v']:.1f} V" if summ["max_vdc_v"] is not None else "no DFIG")
              + (f"; Vdc above the trip level at t = {summ['protection_trip_time_s']:.4f} s (not acted on)"
                 if summ["protection_trip_time_s"] is not None else ""))
    except Exception as exc:  # the CLI boundary: one clear line
        print(f"torchmpc simulate: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    if out is not None:
        made = not os.path.isdir(out)
        try:
            os.makedirs(out, exist_ok=True)
            write_atomic(os.path.join(out, "trajectory.npz"), traj.save_npz)
            write_atomic(os.path.join(out, "summary.json"), lambda tmp: _write_json(tmp, summ))
        except OSError as exc:
            for name in ("trajectory.npz", "summary.json"):
                if made and os.path.exists(os.path.join(out, name)):
                    os.unlink(os.path.join(out, name))
            if made and os.path.isdir(out) and not os.listdir(out):
                os.rmdir(out)
            print(f"torchmpc simulate: error: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
            return 1
        print(f"wrote {os.path.join(out, 'summary.json')} and {os.path.join(out, 'trajectory.npz')}")
    return 0


def _write_json(path: str, doc: Any) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
