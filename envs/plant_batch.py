"""Batched scenarios: ``B`` independent runs of one case stepped by one compiled call.

A scenario is a :class:`envs.system.Plant` with its own fault events, operating point and wind
speed (``Plant.with_events`` makes one from a built plant without building it again).
:class:`PlantBatch` hands the compiled kernel every scenario's own packed tables, state,
actions, wind speeds and RK4 grid (``envs.plant_kernel.plant_advance_batch``: a loop over the
scenarios that takes the same RK4 steps as ``Plant.advance``, through the same component
functions), so one call advances all of them; a scenario that stops (termination test,
non-finite state, singular network) drops out and the others go on. Each scenario's result
equals its sequential run's (``tests/test_batch.py``).

:func:`simulate_batch` is :func:`envs.simulate.simulate` for ``B`` scenarios of one case at once
(built-in controls, constant wind): every run's RK4 grid, recording, stopping rule,
measurements and :class:`envs.simulate.Trajectory` are those of ``simulate``.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from envs.errors import SimulationError, SingularNetworkError
from envs.plant_kernel import NON_FINITE, SINGULAR, TERMINATED, plant_advance_batch, plant_measure_batch

__all__ = ["PlantBatch", "simulate_batch", "wind_edges"]


def _offsets(sizes) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


class PlantBatch:
    """``B`` scenarios of one case (``plants``: one :class:`envs.system.Plant` each, the same
    state layout and actions) advanced together by one compiled call per interval.

    The tables of each plant's current events are taken at construction (a later
    ``set_events`` of a plant is not seen: build a new batch). :meth:`advance` steps the
    scenarios that are still active; :attr:`active`, :attr:`status` and :attr:`t` tell which
    stopped, why (``envs.plant_kernel`` status codes) and when.

    Attributes
    ----------
    actions : (B, n_action) array
        Each scenario's held inputs of the external generators (initially ``Plant.action0``);
        a closed loop writes its row before each :meth:`advance`.
    wind : (B, n_dfig) array
        Each scenario's wind speeds, m/s (initially the plants' ``wind_speed``).
    active : (B,) bool array
        Which scenarios :meth:`advance` steps (cleared when one stops; may be set by the caller).
    status, t : (B,) arrays
        The last :meth:`advance`'s ``(status, time reached)`` of each stepped scenario.
    """

    def __init__(self, plants: Sequence[Any], *, protection: bool = True, synchronism: bool = True):
        plants = list(plants)
        if not plants:
            raise ValueError("PlantBatch: expected at least one plant, got none")
        p0 = plants[0]
        for i, p in enumerate(plants):
            if p.layout.names != p0.layout.names or p.action_names != p0.action_names:
                raise ValueError(f"PlantBatch: plant {i} ({p.case.name!r}) has another state layout or action set "
                                 f"than plant 0 ({p0.case.name!r}); a batch holds scenarios of one case")
        for name, v in (("protection", protection), ("synchronism", synchronism)):
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"PlantBatch: {name} must be a bool, got {v!r}")
        self.plants = plants
        self.B = B = len(plants)
        tabs = [p.kernel_tables() for p in plants]
        self._fp = np.concatenate([t[0] for t in tabs])
        self._ip = np.concatenate([t[1] for t in tabs])
        self._f_off = _offsets([t[0].size for t in tabs])
        self._i_off = _offsets([t[1].size for t in tabs])
        self._delta_idx = tabs[0][2]
        self._collapse = float(p0.VDC_COLLAPSE)
        self.protection, self.synchronism = bool(protection), bool(synchronism)
        self.wind = np.array([p.wind_speed for p in plants], dtype=float).reshape(B, -1)
        self.actions = np.array([p.action0 for p in plants], dtype=float).reshape(B, -1)
        self.active = np.ones(B, dtype=np.bool_)
        self.status = np.zeros(B, dtype=np.int64)
        self.t = np.zeros(B)

    def advance(self, x: np.ndarray, t0: float, t1: float, dt: float, *, save_every: int = 1, record: int = 0):
        """Integrate every active scenario over ``[t0, t1]`` (each on its own grid,
        ``Plant.segments``), in place on ``x`` (B, n_x), with :attr:`actions` and :attr:`wind`.

        With ``record`` > 0, up to that many states per scenario are recorded
        (``plant_advance_batch``'s rule); returns ``(rec_t, rec_x, n_rec)``, else None.
        """
        if x.shape != (self.B, self.plants[0].layout.size) or x.dtype != np.float64 or not x.flags.c_contiguous:
            raise ValueError(f"PlantBatch.advance: expected a C-contiguous float64 state array of shape "
                             f"({self.B}, {self.plants[0].layout.size}), got {x.dtype} {x.shape}")
        segs = [p.segments(t0, t1, dt) for p in self.plants]
        seg = np.concatenate(segs)
        s_off = _offsets([s.shape[0] for s in segs])
        rec_x = np.empty((self.B, record, x.shape[1]))
        rec_t = np.empty((self.B, record))
        n_rec = np.zeros(self.B, dtype=np.int64)
        plant_advance_batch(x, self.actions, self.wind, self._fp, self._f_off, self._ip, self._i_off, seg, s_off,
                            self._delta_idx, self._collapse, self.protection, self.synchronism, self.active,
                            int(save_every), rec_x, rec_t, n_rec, self.status, self.t)
        return (rec_t, rec_x, n_rec) if record else None

    def measure(self, xs: Sequence[np.ndarray], ts: Sequence[np.ndarray]) -> list:
        """The flat measurements (``Plant.measure_flat``: the network in force at each time) of the
        states ``xs[b]`` (m_b, n_x) at times ``ts[b]`` of every scenario, with :attr:`actions` and
        :attr:`wind`: a list of (m_b, n_meas) arrays, computed in one compiled call."""
        ks = []
        for p, t in zip(self.plants, ts):
            times = np.asarray(p.switching_times, dtype=float)
            kmap = np.array([p.network_index(-math.inf)] + [p.network_index(s) for s in times], dtype=np.int64)
            ks.append(kmap[np.searchsorted(times, np.asarray(t, dtype=float), side="right")])
        x = np.ascontiguousarray(np.concatenate(xs), dtype=float)
        k = np.concatenate(ks).astype(np.int64)
        p_off = _offsets([len(t) for t in ts])
        meas = np.empty((x.shape[0], len(self.plants[0].measurement_names_flat)))
        if plant_measure_batch(x, k, self.actions, self.wind, self._fp, self._f_off, self._ip, self._i_off, p_off,
                               meas) == SINGULAR:
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state")
        return [meas[p_off[b]:p_off[b + 1]] for b in range(self.B)]


def wind_edges(duration: float, wind: Any, wind_dt: float) -> list[float]:
    """The instants at which a wind callable is sampled (every ``wind_dt`` seconds from 0, and the
    end): ``[0, duration]`` when ``wind`` is not callable."""
    if not callable(wind):
        return [0.0, float(duration)]
    if not (isinstance(wind_dt, (int, float)) and math.isfinite(wind_dt) and wind_dt > 0):
        raise ValueError(f"wind_dt must be a positive number of seconds, got {wind_dt!r}")
    n_chunks = max(1, math.ceil(float(duration) / wind_dt - 1e-9))
    return [min(k * wind_dt, float(duration)) for k in range(n_chunks)] + [float(duration)]


def simulate_batch(plants: Sequence[Any], duration: float, *, dt: float | None = None, save_every: int = 1,
                   stop_on_instability: bool = False, actions: Any = None, wind: Any = None,
                   wind_dt: float = 0.05) -> list:
    """Simulate every plant (a scenario: its events, operating point and wind speed; built-in
    controls, external generators holding ``actions``) at once; :func:`envs.simulate.simulate` is
    this function for one plant.

    Parameters
    ----------
    plants : sequence of envs.system.Plant
        One per scenario, of one case (``Plant.with_events`` gives one per event set from a
        built plant). While the run lasts their termination is ``simulate``'s rule
        (``Plant.set_termination``: the protection trip reported, not acted on; loss of
        synchronism only with ``stop_on_instability``; the model-validity limit always), restored
        afterwards.
    duration, dt, save_every, stop_on_instability
        As in :func:`envs.simulate.simulate` (``dt`` checked against each plant's fastest mode).
    actions : (B, n_action) array, optional
        Held inputs of each scenario's external generators (default: their operating-point values).
    wind : callable, optional
        ``wind(t) -> float or (n_dfig,)`` for every scenario, sampled every ``wind_dt`` seconds and
        held in between (:func:`wind_edges`); None holds each plant's :attr:`~envs.system.Plant.wind_speed`.

    Returns
    -------
    list
        Per scenario, its :class:`envs.simulate.Trajectory`, or the exception the run raised
        (``SimulationError`` for a non-finite state, ``SingularNetworkError``); the other
        scenarios are not affected by one that fails.
    """
    from envs.simulate import Trajectory

    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
    if not (isinstance(save_every, int) and save_every >= 1):
        raise ValueError(f"save_every must be a positive integer, got {save_every!r}")
    if wind is not None and not callable(wind):
        raise TypeError(f"simulate_batch: wind must be None or a callable wind(t), got {type(wind).__name__} "
                        f"(set a held wind speed with Plant.set_wind_speed)")
    duration = float(duration)
    edges = wind_edges(duration, wind, wind_dt)
    stop = bool(stop_on_instability)
    saved = [p.termination for p in plants]
    try:
        for p in plants:
            p.set_termination(protection=False, synchronism=stop)
        batch = PlantBatch(plants, protection=False, synchronism=stop)
        B = batch.B
        if actions is not None:
            rows = np.asarray(actions, dtype=float).reshape(B, -1)
            batch.actions[:] = [p.check_action(r) for p, r in zip(batch.plants, rows)]
        hs = [p.checked_step(dt) for p in batch.plants]
        if len(set(hs)) != 1:
            raise ValueError(f"simulate_batch: the plants' steps differ ({sorted(set(hs))}); expected one dt")
        h = hs[0]
        x = np.ascontiguousarray(np.array([p.x0 for p in batch.plants], dtype=float))
        if callable(wind):
            for b, p in enumerate(batch.plants):
                p.set_wind_speed(wind(0.0))
                batch.wind[b] = p.wind_speed
        ts = [[np.zeros(1)] for _ in range(B)]
        xs = [[x[b][None, :].copy()] for b in range(B)]
        ms = [[m] for m in batch.measure([x[b][None, :] for b in range(B)], [np.zeros(1)] * B)]
        ws = [[batch.wind[b][None, :].copy()] for b in range(B)]
        failed = np.zeros(B, dtype=bool)
        for a_t, b_t in zip(edges[:-1], edges[1:]):
            if b_t <= a_t:
                continue
            if not batch.active.any():
                break
            if callable(wind):
                for b, p in enumerate(batch.plants):
                    p.set_wind_speed(wind(a_t))
                    batch.wind[b] = p.wind_speed
            stepped = batch.active.copy()
            cap = max(int(sum(math.ceil(n / save_every) + 1 for n in p.segments(a_t, b_t, h)[:, 2]))
                      for p in batch.plants)
            rec_t, rec_x, n_rec = batch.advance(x, a_t, b_t, h, save_every=save_every, record=cap)
            failed |= stepped & np.isin(batch.status, (NON_FINITE, SINGULAR))
            keep = [n_rec[b] if stepped[b] and not failed[b] else 0 for b in range(B)]
            meas = batch.measure([rec_x[b, :keep[b]] for b in range(B)], [rec_t[b, :keep[b]] for b in range(B)])
            for b in range(B):
                if keep[b]:
                    ts[b].append(rec_t[b, :keep[b]])
                    xs[b].append(rec_x[b, :keep[b]])
                    ms[b].append(meas[b])
                    ws[b].append(np.repeat(batch.wind[b][None, :], keep[b], axis=0))
        out: list = [None] * B
        for b, p in enumerate(batch.plants):
            st, t_b = int(batch.status[b]), float(batch.t[b])
            if failed[b] and st == NON_FINITE:
                out[b] = SimulationError(f"the state became non-finite at t = {t_b:.6g} s")
                continue
            if failed[b]:
                out[b] = SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state")
                continue
            t, xb, w = np.concatenate(ts[b]), np.concatenate(xs[b]), np.concatenate(ws[b])
            reason = None
            if st == TERMINATED:   # simulate's rule: model validity first, then synchronism
                reason = p.validity_reason(xb[-1]) or p.termination_reason(xb[-1])
            out[b] = Trajectory(t=t, x=xb, state_names=p.layout.names, gen_names=p.gen_names,
                                gen_kinds=p.gen_kinds, measurements=p.measurement_dict(np.concatenate(ms[b])),
                                wind_speed=w, switching_times=tuple(p.switching_times),
                                completed=bool(abs(t[-1] - duration) <= 1e-9 * max(1.0, duration)),
                                meta={"dt_s": h, "vdc_trip_v": p.vdc_trip_v, "slip": [float(s) for s in p.slip0],
                                      "wind_speed_ms": [float(v) for v in w[0]], "stop_reason": reason})
        return out
    finally:
        for p, (prot, sync) in zip(plants, saved):
            p.set_termination(protection=prot, synchronism=sync)
