"""Faults and the switching schedule of the network.

A fault changes the network, not the machines: it adds an admittance to ground at a point of the
network for ``t_on <= t < t_clear``. The reduced network of :mod:`envs.network` is computed once
for every distinct configuration (before, during, after each event), and
:meth:`NetworkSchedule.at` returns the right one for a time ``t`` by a bisection over the switching
times, so an integrator pays nothing per step and can step exactly onto ``schedule.times``.

Public API
----------
``LineFault(line, location=0.5, resistance=0.0, *, t_on, t_clear, trip_line=False)``
    Three-phase-to-ground fault at the fraction ``location`` of the named line measured from its
    ``from`` bus, through ``resistance`` (pu on 100 MVA; 0 = bolted).
``BusFault(bus, resistance=0.0, *, t_on, t_clear)``
    Three-phase-to-ground fault at a bus.
``network_schedule(case, pf, events) -> NetworkSchedule``
    ``schedule.at(t) -> ReducedNetwork``, ``schedule.times`` (sorted switching instants),
    ``schedule.networks`` (one per interval), ``schedule.intervals``.
``faulted_nodal_matrix(case, pf, faults=(), tripped=()) -> (Y_full, node_names, grounded)``
    The nodal matrix with the faults inserted.
``reduce_network(case, pf, *, faults=(), tripped=()) -> ReducedNetwork``
    The dynamic network (loads as admittances, optional faults and open lines) reduced to the
    generator terminal buses in case generator order.

Modelling
---------
* **Mid-line fault.** The line's pi section (total ``r, x, b``) is split at the fault point into
  two nominal pi sections with fractions ``a`` and ``1 - a`` of ``r``, ``x`` and ``b`` and a new
  node ``"@<line>:<a>"`` between them (appended after the case buses). Several faults on one line
  split it at every point. ``location = 0`` (``1``) puts the fault at the from (to) bus, i.e. it
  is exactly a :class:`BusFault` there.
* **Fault impedance.** ``resistance > 0``: a shunt conductance ``1/R`` at the fault node.
  ``resistance = 0``: the node is held at zero voltage (removed from the solve; the exact limit
  ``R -> 0``). A bolted fault at a *generator terminal* is refused (the reduced admittance would
  be infinite): give a small positive resistance.
* **Clearing.** At ``t_clear`` the fault admittance is removed and the line is back in service
  (the paper's "the faults were cleared after 0.1 s" read as a self-clearing fault or a fast
  auto-reclose: the post-fault network equals the pre-fault one). With ``trip_line=True`` the line
  is opened at ``t_clear`` instead and stays open.
* **Times** are absolute, in seconds; the network is right-continuous: at ``t = t_on`` the
  faulted network applies, at ``t = t_clear`` the cleared one.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import KW_ONLY, dataclass
from typing import Sequence

import numpy as np

from envs.case import Case
from envs.network import (ReducedNetwork, SeriesElement, assemble_ybus, case_elements,
                          reduce_nodal, shunt_vector)


def _finite(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v!r}")
    return float(v)


def _check_times(obj) -> None:
    t_on = _finite("t_on", obj.t_on)
    t_clear = _finite("t_clear", obj.t_clear)
    if not t_clear > t_on:
        raise ValueError(f"t_clear: expected a clearing time after t_on = {t_on:g} s, got {t_clear:g} s")
    r = _finite("resistance", obj.resistance)
    if r < 0:
        raise ValueError(f"resistance: expected a non-negative fault resistance in pu, got {r:g}")


@dataclass(frozen=True)
class LineFault:
    """Three-phase-to-ground fault on a line.

    Attributes
    ----------
    line : str
        Line name (``case.line_names``).
    location : float
        Fraction of the line from its ``from`` bus, in [0, 1] (0.5 = mid-line).
    resistance : float
        Fault resistance in pu on 100 MVA (>= 0; 0 = bolted).
    t_on, t_clear : float
        Absolute fault and clearing times in s (keyword-only, ``t_clear > t_on``).
    trip_line : bool
        False (default): the line is back in service after clearing. True: the line is opened at
        ``t_clear`` and stays open.
    """

    line: str
    location: float = 0.5
    resistance: float = 0.0
    _: KW_ONLY
    t_on: float
    t_clear: float
    trip_line: bool = False

    def __post_init__(self):
        if not isinstance(self.line, str):
            raise ValueError(f"line: expected a line name, got {self.line!r}")
        loc = _finite("location", self.location)
        if not 0.0 <= loc <= 1.0:
            raise ValueError(f"location: expected a fraction of the line in [0, 1], got {loc:g}")
        _check_times(self)

    @property
    def duration(self) -> float:
        return self.t_clear - self.t_on


@dataclass(frozen=True)
class BusFault:
    """Three-phase-to-ground fault at a bus.

    Attributes
    ----------
    bus : str
        Bus name.
    resistance : float
        Fault resistance in pu on 100 MVA (>= 0; 0 = bolted).
    t_on, t_clear : float
        Absolute fault and clearing times in s (keyword-only, ``t_clear > t_on``).
    """

    bus: str
    resistance: float = 0.0
    _: KW_ONLY
    t_on: float
    t_clear: float

    def __post_init__(self):
        if not isinstance(self.bus, str):
            raise ValueError(f"bus: expected a bus name, got {self.bus!r}")
        _check_times(self)

    @property
    def duration(self) -> float:
        return self.t_clear - self.t_on


def _validate_event(case: Case, ev) -> None:
    if isinstance(ev, LineFault):
        case.line(ev.line)  # UnknownNameError listing the lines
    elif isinstance(ev, BusFault):
        case.bus_index(ev.bus)  # UnknownNameError listing the buses
    else:
        raise TypeError(f"events: expected LineFault or BusFault, got {type(ev).__name__}")


def faulted_nodal_matrix(case: Case, pf, *, faults: Sequence = (), tripped: Sequence[str] = ()):
    """The dynamic nodal admittance matrix with faults inserted.

    Parameters
    ----------
    case : Case
    pf : PowerFlowResult
        Voltages for the constant-admittance loads.
    faults : sequence of LineFault / BusFault
        Faults present simultaneously (their times are ignored here).
    tripped : sequence of str
        Open branches (a fault in the interior of an open line has no effect).

    Returns
    -------
    Y_full : np.ndarray
        Complex ``(n_nodes, n_nodes)``; nodes are the case buses in case order, then one node
        per distinct interior fault point, named ``"@<line>:<location>"``.
    node_names : tuple[str, ...]
    grounded : tuple[int, ...]
        Nodes with a bolted (zero-resistance) fault.
    """
    tripped = tuple(tripped)
    for name in tripped:
        case.branch(name)
    for ev in faults:
        _validate_event(case, ev)
    names = list(case.bus_names)
    # fault points: node -> total fault admittance (inf = bolted)
    fault_y: dict[int, float] = {}
    # interior points per line
    points: dict[str, list[float]] = {}
    node_of: dict[tuple[str, float], int] = {}

    def add_fault(node: int, resistance: float) -> None:
        y = math.inf if resistance == 0 else 1.0 / resistance
        fault_y[node] = fault_y.get(node, 0.0) + y

    for ev in faults:
        if isinstance(ev, BusFault):
            add_fault(case.bus_index(ev.bus), ev.resistance)
            continue
        br = case.line(ev.line)
        if ev.location == 0.0:
            add_fault(case.bus_index(br.from_bus), ev.resistance)
        elif ev.location == 1.0:
            add_fault(case.bus_index(br.to_bus), ev.resistance)
        elif ev.line in tripped:
            continue
        else:
            key = (ev.line, float(ev.location))
            if key not in node_of:
                node_of[key] = len(names)
                names.append(f"@{ev.line}:{ev.location:g}")
                points.setdefault(ev.line, []).append(float(ev.location))
            add_fault(node_of[key], ev.resistance)

    elements = case_elements(case, exclude=set(tripped) | set(points))
    for line, locs in points.items():
        br = case.line(line)
        chain = [0.0] + sorted(locs) + [1.0]
        nodes = ([case.bus_index(br.from_bus)] + [node_of[(line, a)] for a in sorted(locs)]
                 + [case.bus_index(br.to_bus)])
        for k in range(len(chain) - 1):
            frac = chain[k + 1] - chain[k]
            elements.append(SeriesElement(nodes[k], nodes[k + 1], br.z * frac, br.b * frac, 1.0,
                                          f"{line}[{chain[k]:g}-{chain[k + 1]:g}]"))
    n = len(names)
    ysh = shunt_vector(case, pf, n_nodes=n)
    grounded = []
    for node, y in fault_y.items():
        if math.isinf(y):
            grounded.append(node)
        else:
            ysh[node] += y
    Y = assemble_ybus(n, elements, ysh)
    return Y, tuple(names), tuple(sorted(grounded))


def _describe(active: Sequence, tripped: Sequence[str]) -> str:
    parts = []
    for ev in active:
        if isinstance(ev, LineFault):
            parts.append(f"fault on {ev.line} at {ev.location:g}, R={ev.resistance:g}")
        else:
            parts.append(f"fault at bus {ev.bus}, R={ev.resistance:g}")
    if tripped:
        parts.append("open: " + ", ".join(tripped))
    return "; ".join(parts) if parts else "pre-fault"


@dataclass(frozen=True, eq=False)
class NetworkSchedule:
    """Piecewise-constant reduced network over time.

    Attributes
    ----------
    times : tuple[float, ...]
        Sorted distinct switching instants in s.
    networks : tuple[ReducedNetwork, ...]
        ``len(times) + 1`` networks: ``networks[0]`` before ``times[0]``, ``networks[k]`` on
        ``[times[k-1], times[k])``, ``networks[-1]`` after the last switch. Intervals with the same
        configuration share one object.
    events : tuple
        The events the schedule was built from.
    """

    times: tuple[float, ...]
    networks: tuple[ReducedNetwork, ...]
    events: tuple = ()

    def index(self, t: float) -> int:
        """Interval index of time ``t`` (right-continuous at the switching instants)."""
        return bisect.bisect_right(self.times, t)

    def at(self, t: float) -> ReducedNetwork:
        """The reduced network in force at time ``t`` in s."""
        return self.networks[bisect.bisect_right(self.times, t)]

    @property
    def pre(self) -> ReducedNetwork:
        """The network before the first event."""
        return self.networks[0]

    @property
    def post(self) -> ReducedNetwork:
        """The network after the last event."""
        return self.networks[-1]

    @property
    def intervals(self) -> tuple[tuple[float, float, ReducedNetwork], ...]:
        """``(t_start, t_end, network)`` for every interval (``-inf``/``inf`` at the ends)."""
        edges = (-math.inf,) + self.times + (math.inf,)
        return tuple((edges[k], edges[k + 1], self.networks[k]) for k in range(len(self.networks)))

    def next_switch(self, t: float) -> float:
        """The first switching instant strictly after ``t`` (``inf`` if none)."""
        k = bisect.bisect_right(self.times, t)
        return self.times[k] if k < len(self.times) else math.inf


def reduce_network(case: Case, pf, *, faults: Sequence = (), tripped: Sequence[str] = (),
                   description: str = "") -> ReducedNetwork:
    """The dynamic network of ``case`` (loads as constant admittances at the voltages of the
    power flow ``pf``) reduced to the generator terminal buses in case generator order.

    Parameters
    ----------
    case : Case
    pf : PowerFlowResult
        Supplies the load admittances ``(P - jQ)/|V|^2``.
    faults : sequence of envs.faults.LineFault / BusFault
        Faults applied simultaneously (see :func:`faulted_nodal_matrix`).
    tripped : sequence of str
        Names of open branches.
    description : str
        Stored in the result.
    """
    Y_full, names, grounded = faulted_nodal_matrix(case, pf, faults=faults, tripped=tripped)
    if not description:
        description = _describe(tuple(faults), tuple(tripped))
    return reduce_nodal(Y_full, case.gen_bus_idx, names, grounded=grounded, description=description)


def network_schedule(case: Case, pf, events: Sequence = ()) -> NetworkSchedule:
    """Precompute the reduced network for every interval between switching events.

    Parameters
    ----------
    case : Case
    pf : PowerFlowResult
        The pre-fault power flow (load admittances).
    events : sequence of LineFault / BusFault
        May overlap; each is on for ``t_on <= t < t_clear``; a ``LineFault`` with
        ``trip_line=True`` opens its line from ``t_clear`` on.

    Returns
    -------
    NetworkSchedule

    Raises
    ------
    UnknownNameError
        A line or bus name that the case does not have (the message lists the known ones).
    SingularNetworkError
        A configuration whose eliminated block is singular, or a bolted fault at a generator
        terminal.
    """
    events = tuple(events)
    for ev in events:
        _validate_event(case, ev)
    times = tuple(sorted({ev.t_on for ev in events} | {ev.t_clear for ev in events}))
    cache: dict[tuple, ReducedNetwork] = {}
    networks = []
    probes = [(-math.inf if not times else times[0] - 1.0)] + list(times)
    for t in probes:
        on = tuple(k for k, ev in enumerate(events) if ev.t_on <= t < ev.t_clear)
        active = tuple(events[k] for k in on)
        tripped = tuple(sorted({ev.line for ev in events
                                if isinstance(ev, LineFault) and ev.trip_line and t >= ev.t_clear}))
        key = (on, tripped)
        if key not in cache:
            cache[key] = reduce_network(case, pf, faults=active, tripped=tripped)
        networks.append(cache[key])
    return NetworkSchedule(times, tuple(networks), events)
