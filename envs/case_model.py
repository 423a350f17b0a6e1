"""The frozen case objects (:class:`Case` and its buses, branches, loads, shunts and generators)
and the constants they use.

Built by :func:`envs.case_schema.case_from_dict`; loading, the schema's conventions and the
public API are described in :mod:`envs.case` (every name is importable from there).
"""
from __future__ import annotations

import copy
import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from envs.constants import F_NOMINAL, S_BASE
from envs.errors import UnknownNameError


CASES_DIR = Path(__file__).resolve().parent / "cases"

TURBINE_MW = 1.5
"""Rated active power of one GE-type DFIG turbine in MW (reference-data.md section 3)."""

TURBINE_MVA = 1.5 / 0.9
"""Rating of one turbine in MVA (1.5 MW / 0.9, as in MATLAB's ``power_wind_dfig`` demo): the
machine base of the DFIG's per-unit parameters; rated power is 0.9 pu of it."""

BUS_TYPES = ("slack", "PV", "PQ")
GEN_KINDS = ("sg", "dfig")
Q_MODES = ("voltage", "pf")


# --------------------------------------------------------------------------------------------
# Frozen case objects
# --------------------------------------------------------------------------------------------
class FrozenMap(Mapping):
    """A read-only, hashable, picklable mapping (the case's dictionaries: generator ``params``
    and control blocks, ``Case.source``). Equal to any mapping with the same items."""

    __slots__ = ("_d",)

    def __init__(self, items: Mapping | None = None):
        object.__setattr__(self, "_d", dict(items or {}))

    def __getitem__(self, key: Any) -> Any:
        return self._d[key]

    def __iter__(self) -> Iterator:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __hash__(self) -> int:
        return hash(tuple(sorted(self._d.items(), key=lambda kv: str(kv[0]))))

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("FrozenMap is read-only")

    def __reduce__(self):
        return (FrozenMap, (self._d,))

    def __repr__(self) -> str:
        return f"FrozenMap({self._d!r})"


@dataclass(frozen=True)
class Bus:
    """A network bus.

    Attributes
    ----------
    name : str
        Unique name.
    kv : float
        Nominal line-to-line voltage in kV (the voltage base of the bus).
    type : str
        ``"slack"``, ``"PV"`` or ``"PQ"`` (power-flow bus type).
    """

    name: str
    kv: float
    type: str


@dataclass(frozen=True)
class Branch:
    """A pi-section branch (line) or a series-impedance transformer, in pu on S_BASE.

    Attributes
    ----------
    name : str
        Unique name (faults refer to lines by it).
    kind : str
        ``"line"`` or ``"transformer"``.
    from_bus, to_bus : str
        Bus names. A line's fault ``location`` is measured from ``from_bus``; a transformer's
        off-nominal ``ratio`` sits at ``from_bus``.
    r, x : float
        Series resistance and reactance in pu on S_BASE (transformers converted from their own
        rating).
    b : float
        Total shunt (charging) susceptance in pu on S_BASE, ``b/2`` at each end (0 for
        transformers: their magnetising branch is neglected).
    ratio : float
        Off-nominal turns ratio ``t`` at the from side (1.0 nominal): the ideal transformer
        ``t:1`` is followed by the series impedance.
    length_km : float or None
        Line length in km (None when not given or for transformers).
    mva : float or None
        Transformer rating in MVA (the base of its own-rating data); None for lines.
    """

    name: str
    kind: str
    from_bus: str
    to_bus: str
    r: float
    x: float
    b: float = 0.0
    ratio: float = 1.0
    length_km: float | None = None
    mva: float | None = None

    @property
    def z(self) -> complex:
        """Series impedance ``r + jx`` in pu on S_BASE."""
        return complex(self.r, self.x)

    @property
    def is_line(self) -> bool:
        return self.kind == "line"


@dataclass(frozen=True)
class Load:
    """A load: constant power ``mw + j mvar`` in the power flow, constant admittance in dynamics
    (``y = (P - jQ) / |V|^2`` with V from the power flow).

    Attributes
    ----------
    bus : str
    mw, mvar : float
        Consumed active (MW) and reactive (Mvar, positive = inductive) power.
    name : str
    """

    bus: str
    mw: float
    mvar: float
    name: str = ""

    @property
    def s_pu(self) -> complex:
        """Consumed complex power in pu on S_BASE."""
        return complex(self.mw, self.mvar) / S_BASE


@dataclass(frozen=True)
class Shunt:
    """A fixed shunt admittance (capacitor bank or reactor), included in the Y-bus.

    Attributes
    ----------
    bus : str
    mvar : float
        Reactive power *generated* at 1 pu voltage (positive = capacitor).
    mw : float
        Active power consumed at 1 pu voltage.
    name : str
    """

    bus: str
    mvar: float
    mw: float = 0.0
    name: str = ""

    @property
    def y_pu(self) -> complex:
        """Shunt admittance ``g + jb`` in pu on S_BASE (``g = mw/S``, ``b = mvar/S``)."""
        return complex(self.mw, self.mvar) / S_BASE


@dataclass(frozen=True)
class StaticGenerator:
    """A static generator (a converter-interfaced source without a dynamic model, pandapower's
    ``sgen``, a MATPOWER generator at a PQ bus): a constant power ``mw + j mvar`` injected in the
    power flow, a constant admittance ``-(P - jQ)/|V|^2`` (a negative load, with V from the power
    flow) in dynamics.

    Attributes
    ----------
    bus : str
    mw, mvar : float
        Injected active (MW) and reactive (Mvar, positive = generated) power.
    name : str
    """

    bus: str
    mw: float
    mvar: float = 0.0
    name: str = ""

    @property
    def s_pu(self) -> complex:
        """Injected complex power in pu on S_BASE."""
        return complex(self.mw, self.mvar) / S_BASE


@dataclass(frozen=True)
class Generator:
    """A generator: a synchronous machine (``sg``) or a DFIG (``dfig``, one turbine or an
    aggregated group of ``n_turbines`` identical turbines).

    Attributes
    ----------
    name : str
    kind : str
        ``"sg"`` or ``"dfig"``.
    bus : str
        Terminal bus (the LV side of its step-up transformer). One generator per bus.
    mva : float
        Rating in MVA: the base of the machine's own per-unit parameters. For a DFIG
        ``mva = n_turbines * turbine_mva``.
    p_mw : float
        Dispatched active power in MW (at a slack bus only the initial guess: the power flow
        decides).
    v_pu : float or None
        Voltage set point in pu (PV and slack buses; DFIG in ``q_mode = "voltage"``).
    q_mode : str
        ``"voltage"`` (regulates ``v_pu``: a PV or slack bus) or ``"pf"`` (DFIG only: fixed power
        factor ``pf``, a PQ bus).
    pf : float
        Power factor for ``q_mode = "pf"`` (default 1.0): ``Q = P tan(acos|pf|)``, positive pf
        = lagging (Q generated), negative = leading (Q absorbed).
    control : str
        Name of the built-in controller (``"pi"``, ``"avr-pss"``, ``"avr"``, ``"external"``):
        checked and interpreted by the dynamic plant (``envs.system.Plant.BUILTIN_CONTROLS``).
    params : Mapping[str, float or str]
        Machine-model overrides on the machine's own base, as written in the case (read-only;
        names are fields of ``envs.sg.SGParams`` / ``envs.dfig.DFIGParams``, case-insensitive,
        e.g. ``H``, ``Xd``; an SG's ``model`` is a string, ``"subtransient"`` or ``"one-axis"``).
        :meth:`overrides` gives them under the model's field names.
    blocks : Mapping[str, Mapping[str, float] or None]
        Every parameter block of the generator (:data:`GENERATOR_BLOCKS`: ``params`` and, for a
        synchronous machine, ``exciter``, ``pss``, ``governor``; for a DFIG ``rsc``,
        ``converter``, ``frt``) under the component's field names: the overrides the case gives (empty:
        the component's defaults), or None for a block the case switches off
        (``"governor": null``).
    n_turbines : int or None
        DFIG only: number of aggregated turbines.
    turbine_mva : float or None
        DFIG only: rating of one turbine in MVA.
    wind_ms : float or None
        DFIG only, optional: the wind speed in m/s the dispatch corresponds to (informational;
        the power flow always uses ``p_mw``).
    q_min_mvar, q_max_mvar : float or None
        Optional reactive limits of a voltage-regulating generator in Mvar, enforced by
        ``solve_power_flow(..., enforce_q_limits=True)`` (PV -> PQ switching).
    """

    name: str
    kind: str
    bus: str
    mva: float
    p_mw: float
    v_pu: float | None = None
    q_mode: str = "voltage"
    pf: float = 1.0
    control: str = "external"
    params: Mapping[str, float] = field(default_factory=FrozenMap)
    n_turbines: int | None = None
    turbine_mva: float | None = None
    wind_ms: float | None = None
    q_min_mvar: float | None = None
    q_max_mvar: float | None = None
    blocks: Mapping[str, Mapping[str, float] | None] = field(default_factory=FrozenMap)

    def overrides(self, block: str) -> dict | None:
        """The field overrides of parameter block ``block`` (a dict, empty for the defaults), or
        None when the case switches the block off. ``block`` is one of
        ``GENERATOR_BLOCKS[kind]``."""
        if block not in GENERATOR_BLOCKS[self.kind]:
            raise UnknownNameError(f"generator {self.name} ({self.kind}) has no parameter block "
                                   f"{block!r}; its blocks: {', '.join(GENERATOR_BLOCKS[self.kind])}")
        v = self.blocks.get(block, FrozenMap())
        return None if v is None else dict(v)

    @property
    def p_pu(self) -> float:
        """Dispatch in pu on S_BASE."""
        return self.p_mw / S_BASE

    @property
    def p_own_pu(self) -> float:
        """Dispatch in pu on the generator's own rating."""
        return self.p_mw / self.mva

    @property
    def q_pf_pu(self) -> float:
        """Reactive power in pu on S_BASE for ``q_mode = "pf"`` (``P tan(acos|pf|)``, signed)."""
        a = abs(self.pf)
        q = self.p_pu * math.sqrt(max(1.0 - a * a, 0.0)) / a
        return q if self.pf > 0 else -q


@dataclass(frozen=True)
class Case:
    """A validated power-system case in per unit on ``s_base`` MVA.

    Attributes
    ----------
    name : str
    description : str
    buses, branches, loads, shunts, generators : tuple
        In file order (generator order = the order of every per-generator array).
    s_base : float
        The case's own system base ``s_base_mva`` in MVA: the base of the per-unit line data it
        was written in (and of its export, :func:`envs.io.to_pandapower`). The objects of the
        case (branches, ``p_pu``, ...) are in pu on ``envs.constants.S_BASE`` = 100 MVA whatever
        ``s_base``: the line data are converted when the case is read.
    f_hz : float
        Nominal frequency in Hz (``frequency_hz``, default 60): converts the physical line data
        (``l_h_per_km``, ``c_f_per_km``) and is the frequency of the export. The dynamic plant's
        models are written for ``envs.constants.F_NOMINAL`` = 60 Hz and refuse another
        (:class:`envs.system.Plant` raises ``CaseError``); the power flow holds at any.
    source : Mapping
        The validated dictionary the case was built from (read-only; ``to_dict()`` gives a
        mutable deep copy).
    static_generators : tuple[StaticGenerator, ...]
        Constant-power injections without a dynamic model, in file order.
    """

    name: str
    description: str
    buses: tuple[Bus, ...]
    branches: tuple[Branch, ...]
    loads: tuple[Load, ...]
    shunts: tuple[Shunt, ...]
    generators: tuple[Generator, ...]
    s_base: float = S_BASE
    f_hz: float = F_NOMINAL
    source: Mapping[str, Any] = field(default_factory=FrozenMap, repr=False, compare=False)
    static_generators: tuple[StaticGenerator, ...] = ()

    # ---- look-ups ---------------------------------------------------------------------------
    @property
    def n_bus(self) -> int:
        return len(self.buses)

    @property
    def n_gen(self) -> int:
        return len(self.generators)

    @property
    def bus_names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.buses)

    @property
    def line_names(self) -> tuple[str, ...]:
        return tuple(br.name for br in self.branches if br.kind == "line")

    @property
    def generator_names(self) -> tuple[str, ...]:
        return tuple(g.name for g in self.generators)

    def bus_index(self, name: str) -> int:
        """Index of bus ``name`` (its row in the Y-bus); UnknownNameError lists the buses."""
        for i, b in enumerate(self.buses):
            if b.name == name:
                return i
        raise UnknownNameError(_unknown("bus", name, self.bus_names))

    def bus(self, name: str) -> Bus:
        return self.buses[self.bus_index(name)]

    def branch(self, name: str) -> Branch:
        """The branch called ``name``; UnknownNameError lists the branches."""
        for br in self.branches:
            if br.name == name:
                return br
        raise UnknownNameError(_unknown("branch", name, [b.name for b in self.branches]))

    def line(self, name: str) -> Branch:
        """The line called ``name``; UnknownNameError lists the lines."""
        for br in self.branches:
            if br.name == name and br.kind == "line":
                return br
        raise UnknownNameError(_unknown("line", name, self.line_names))

    def generator(self, name: str) -> Generator:
        for g in self.generators:
            if g.name == name:
                return g
        raise UnknownNameError(_unknown("generator", name, self.generator_names))

    def generator_index(self, name: str) -> int:
        return self.generators.index(self.generator(name))

    @property
    def gen_bus_idx(self) -> tuple[int, ...]:
        """Bus index of each generator's terminal, in generator order."""
        return tuple(self.bus_index(g.bus) for g in self.generators)

    @property
    def dfig_idx(self) -> tuple[int, ...]:
        """Generator indices of the DFIGs."""
        return tuple(i for i, g in enumerate(self.generators) if g.kind == "dfig")

    @property
    def sg_idx(self) -> tuple[int, ...]:
        """Generator indices of the synchronous machines."""
        return tuple(i for i, g in enumerate(self.generators) if g.kind == "sg")

    # ---- derived cases ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """A mutable deep copy of the validated case dictionary (JSON schema)."""
        return _thaw(self.source)

    def replace_generator(self, name: str, **changes: Any) -> "Case":
        """A new case with generator ``name``'s JSON fields changed.

        ``changes`` are keys of the generator's JSON entry (``mva``, ``n_turbines``, ``p_mw``,
        ``p_pu``, ``v_pu``, ``q_mode``, ``pf``, ``control``, ``params`` and the other parameter
        blocks of :data:`GENERATOR_BLOCKS`, ``kind``, ``bus``, ``wind_ms``, ...). Setting ``p_mw`` drops a ``p_pu`` dispatch and vice versa; a DFIG's
        ``n_turbines`` rescales its rating and every transformer rated by ``mva_of`` it; changing
        ``q_mode`` also switches its (non-slack) terminal bus between PV (``"voltage"``) and PQ
        (``"pf"``). A value of None removes the field, except for a block that can be switched
        off (``governor=None``: no governor). The result is validated like a file.
        """
        from envs.case_schema import _DISPATCH_KEYS, _NULLABLE_BLOCKS, case_from_dict

        d = self.to_dict()
        for g in d["generators"]:
            if g.get("name") == name:
                break
        else:
            raise UnknownNameError(_unknown("generator", name, self.generator_names))
        disp = g.setdefault("dispatch", {})
        for key, value in changes.items():
            if key in _DISPATCH_KEYS:
                if key == "p_mw":
                    disp.pop("p_pu", None)
                if key == "p_pu":
                    disp.pop("p_mw", None)
                if value is None:
                    disp.pop(key, None)
                else:
                    disp[key] = value
            elif key == "n_turbines":
                g["n_turbines"] = value
                g.pop("mva", None)
            elif value is None and key not in _NULLABLE_BLOCKS:
                g.pop(key, None)
            else:
                g[key] = value
        if "q_mode" in changes:  # keep the terminal bus type consistent with the new mode
            for b in d["buses"]:
                if b.get("name") == g.get("bus") and b.get("type") != "slack":
                    b["type"] = "PV" if changes["q_mode"] == "voltage" else "PQ"
        return case_from_dict(d)

    def replace(self, **changes: Any) -> "Case":
        """A new case with top-level JSON fields replaced (``buses``, ``loads``, ...)."""
        from envs.case_schema import case_from_dict

        d = self.to_dict()
        d.update(copy.deepcopy(changes))
        return case_from_dict(d)


def nearest_name(name: Any, known: "Iterable[str]", cutoff: float = 0.4) -> str | None:
    """The known name closest to ``name`` (``difflib.get_close_matches`` with ``cutoff``), or None."""
    m = difflib.get_close_matches(str(name), [str(k) for k in known], n=1, cutoff=cutoff)
    return m[0] if m else None


def _unknown(what: str, name: Any, known: "Iterable[str]") -> str:
    """``unknown <what> 'x'; did you mean 'y'? (known: ...)``."""
    known = sorted(known)
    near = nearest_name(name, known)
    hint = f"; did you mean {near!r}?" if near is not None else ""
    return f"unknown {what} {name!r}{hint} (known: {', '.join(known)})"


GENERATOR_BLOCKS = {"sg": ("params", "exciter", "pss", "governor"),
                    "dfig": ("params", "rsc", "converter", "frt")}
"""Parameter blocks a generator of each kind may carry in its JSON entry. ``params``: the machine
model (``envs.sg.SGParams`` / ``envs.dfig.DFIGParams``); ``exciter``, ``pss``, ``governor``:
``envs.sg_controls.ExciterParams``, ``PSSParams``, ``GovernorParams``; ``rsc``: the rotor-side PI
(``envs.rsc_pi.RSCPIParams``); ``converter``: DC link and grid-side converter
(``envs.converter.ConverterParams``); ``frt``: fault ride-through (``envs.frt.FRTParams``:
crowbar, chopper, converter limits; all off unless ``enabled``). Only ``governor`` may be ``null`` (no governor: constant
mechanical power); the exciter, PSS and rotor-side PI are chosen by ``control``."""


def _freeze(v: Any) -> Any:
    if isinstance(v, Mapping):
        return FrozenMap({k: _freeze(x) for k, x in v.items()})
    if isinstance(v, (list, tuple)):
        return tuple(_freeze(x) for x in v)
    return v


def _thaw(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _thaw(x) for k, x in v.items()}
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    return v
