"""Power-system cases: loading, validation and the frozen case objects.

A *case* is the static description of a power system: buses, branches (lines and transformers),
loads, shunts and generators with their dispatch. It is read from JSON (``envs/cases/*.json``,
schema in ``envs/cases/README.md``) or from a dict, validated field by field, converted to per
unit on the system base ``S_BASE = 100`` MVA, and returned as a frozen :class:`Case`.

Public API
----------
``load_case(name_or_path, **overrides) -> Case``
    ``name_or_path`` is a built-in name (``list_cases()``), a path to a JSON file, or a dict with
    the JSON schema. Overrides: ``n_turbines=`` (every aggregated DFIG gets this many turbines; its
    rating and every transformer whose rating follows it (``"mva_of"``) scale with it; a DFIG
    dispatched in ``p_pu`` keeps its per-unit dispatch, so its MW scale too); for ``rps-farm``
    the arguments of :func:`make_farm_case` (``n_dfig=``, ``n_per_string=``, ...). Unknown
    overrides raise :class:`TypeError`.
``list_cases() -> tuple[str, ...]``
    The built-in case names.
``make_farm_case(n_dfig=20, ...) -> dict``
    The ``rps-farm`` case dictionary: the ``rps`` system with the farm as ``n_dfig`` DFIG units
    each on its own terminal bus (unit transformer, collector strings, substation transformer).

Ordering (fixed; every per-generator array of the project follows it)
--------------------------------------------------------------------
* ``case.buses``: file order; ``case.bus_index(name)`` gives the row of the Y-bus.
* ``case.generators``: file order; ``case.gen_bus_idx`` the bus index of each.
* ``case.branches``: file order.

Errors
------
A malformed file or dict raises :class:`envs.errors.CaseError` naming the first bad field
(``branches[3].x: expected a positive number, got -0.1``); a reference to an unknown bus raises
``CaseError`` naming it; an unknown built-in name raises :class:`envs.errors.UnknownNameError`
listing the built-ins.

Conventions
-----------
Per unit on ``S_BASE`` = 100 MVA and each bus's nominal kV for the network; generator ratings
(``mva``) are the base of the machine's own per-unit parameters (``params``). Line charging ``b``
is the *total* shunt susceptance of the pi section (``b/2`` at each end). A transformer's ``r``,
``x`` are given on its own rating ``mva`` and converted by ``z_sys = z_own * S_BASE / mva``.
Generator convention: ``p_mw`` and ``q`` leave the generator.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from envs.constants import F_NOMINAL, S_BASE
from envs.errors import CaseError, UnknownNameError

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
    params : Mapping[str, float]
        Machine-model overrides on the machine's own base, as written in the case (read-only;
        names are fields of ``envs.sg.SGParams`` / ``envs.dfig.DFIGParams``, case-insensitive,
        e.g. ``H``, ``Xd``). :meth:`overrides` gives them under the model's field names.
    blocks : Mapping[str, Mapping[str, float] or None]
        Every parameter block of the generator (:data:`GENERATOR_BLOCKS`: ``params`` and, for a
        synchronous machine, ``exciter``, ``pss``, ``governor``; for a DFIG ``rsc``,
        ``converter``) under the component's field names: the overrides the case gives (empty:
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
        System base in MVA (always 100: ``envs.constants.S_BASE``).
    f_hz : float
        Nominal frequency in Hz (always 60: ``envs.constants.F_NOMINAL``, the frequency of the
        plant's models).
    source : Mapping
        The validated dictionary the case was built from (read-only; ``to_dict()`` gives a
        mutable deep copy).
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
        d = self.to_dict()
        d.update(copy.deepcopy(changes))
        return case_from_dict(d)


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------
def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _num(d: Mapping, key: str, path: str, *, kind: str = "any", default: Any = ...) -> Any:
    """Read the number ``d[key]``; ``kind`` in any / positive / nonneg. ``default=...`` means
    required."""
    if key not in d:
        if default is ...:
            raise CaseError(f"{path}.{key}: missing (expected a number)")
        return default
    v = d[key]
    want = {"any": "a number", "positive": "a positive number",
            "nonneg": "a non-negative number"}[kind]
    if not _is_number(v):
        raise CaseError(f"{path}.{key}: expected {want}, got {v!r}")
    if kind == "positive" and not v > 0:
        raise CaseError(f"{path}.{key}: expected {want}, got {v!r}")
    if kind == "nonneg" and v < 0:
        raise CaseError(f"{path}.{key}: expected {want}, got {v!r}")
    return float(v)


def _str(d: Mapping, key: str, path: str, *, choices: tuple[str, ...] | None = None,
         default: Any = ...) -> str:
    if key not in d:
        if default is ...:
            raise CaseError(f"{path}.{key}: missing (expected a string)")
        return default
    v = d[key]
    if not isinstance(v, str) or not v:
        raise CaseError(f"{path}.{key}: expected a non-empty string, got {v!r}")
    if choices is not None and v not in choices:
        raise CaseError(f"{path}.{key}: expected one of {', '.join(choices)}, got {v!r}")
    return v


def _list(d: Mapping, key: str, *, required: bool = True) -> list:
    if key not in d:
        if required:
            raise CaseError(f"{key}: missing (expected a list)")
        return []
    v = d[key]
    if not isinstance(v, list):
        raise CaseError(f"{key}: expected a list, got {type(v).__name__}")
    return v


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


def _check_keys(d: Mapping, allowed: set[str], path: str) -> None:
    for k in d:
        if k not in allowed:
            raise CaseError(f"{path}.{k}: {_unknown('field', k, allowed)}")


def _block_schema() -> dict:
    """Per generator kind, each parameter block: (component dataclass, {field: why the case may
    not set it}). The fields left are exactly what the plant reads from the block."""
    from envs.converter import ConverterParams
    from envs.dfig import DFIGParams
    from envs.rsc_pi import RSCPIParams
    from envs.sg import SGParams
    from envs.sg_controls import ExciterParams, GovernorParams, PSSParams

    rated = "set by the generator's mva (and n_turbines, turbine_mva)"
    return {
        "sg": {"params": (SGParams, {"s_mva": rated, "v_rated_kv": "not used by the plant (the "
                                     "terminal bus kv is the voltage base)"}),
               "exciter": (ExciterParams, {}), "pss": (PSSParams, {}), "governor": (GovernorParams, {})},
        "dfig": {"params": (DFIGParams, {"s_rated_mva": rated, "n_turbines": rated,
                                         "v_rated_kv": "not used by the plant (the terminal bus kv "
                                         "is the voltage base)"}),
                 "rsc": (RSCPIParams, {"mode": "set by dispatch.q_mode", "power_factor": "set by dispatch.pf",
                                       "pf_sign": "set by dispatch.pf"}),
                 "converter": (ConverterParams, {"s_rated_mva": rated, "x_choke": "not used by the "
                                                 "current-source GSC model"})},
    }


GENERATOR_BLOCKS = {"sg": ("params", "exciter", "pss", "governor"),
                    "dfig": ("params", "rsc", "converter")}
"""Parameter blocks a generator of each kind may carry in its JSON entry. ``params``: the machine
model (``envs.sg.SGParams`` / ``envs.dfig.DFIGParams``); ``exciter``, ``pss``, ``governor``:
``envs.sg_controls.ExciterParams``, ``PSSParams``, ``GovernorParams``; ``rsc``: the rotor-side PI
(``envs.rsc_pi.RSCPIParams``); ``converter``: DC link and grid-side converter
(``envs.converter.ConverterParams``). Only ``governor`` may be ``null`` (no governor: constant
mechanical power); the exciter, PSS and rotor-side PI are chosen by ``control``."""

_NULLABLE_BLOCKS = {"governor"}
_RSC_VOLTAGE_LOOP = {"alpha_v", "x_droop", "x_th"}
"""Rotor-side PI fields only the voltage loop (``q_mode: "voltage"``) reads."""
_BLOCK_USED_BY = {"pss": ("avr-pss",), "rsc": ("pi",)}
"""Blocks the plant builds only for these controls (a block given for another control would be
ignored, so it is an error)."""


def _read_block(raw: Any, kind: str, block: str, path: str, control: str) -> FrozenMap | None:
    """Validate one parameter block of a generator: a JSON object of overrides (field names of the
    component, case-insensitive; ``notes`` allowed) or None where the block may be switched off.
    Returns the overrides under the component's field names."""
    cls, barred = _block_schema()[kind][block]
    if raw is None:
        if block not in _NULLABLE_BLOCKS:
            raise CaseError(f"{path}: expected an object of {cls.__name__} fields, got null (only "
                            f"{', '.join(sorted(_NULLABLE_BLOCKS))} can be switched off with null)")
        return None
    raw = _obj(raw, path)
    if block in _BLOCK_USED_BY and raw and control not in _BLOCK_USED_BY[block]:
        raise CaseError(f"{path}: the plant builds this block only for control "
                        f"{' or '.join(map(repr, _BLOCK_USED_BY[block]))}, got control {control!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in barred}
    lower = {n.lower(): n for n in fields}
    out: dict[str, Any] = {}
    for k, v in raw.items():
        if k == "notes":
            continue
        if str(k) in barred or str(k).lower() in barred:
            raise CaseError(f"{path}.{k}: not a case parameter ({barred.get(k, barred.get(str(k).lower()))})")
        name = lower.get(str(k).lower())
        if name is None:
            home = [b for b, (c, bar) in _block_schema()[kind].items() if b != block
                    and str(k).lower() in {f.name for f in dataclasses.fields(c)} - set(bar)]
            where = f"; {k!r} is a field of the {home[0]!r} block" if home else ""
            raise CaseError(f"{path}.{k}: {_unknown(f'{cls.__name__} field', k, fields)}{where}")
        if name in out:
            raise CaseError(f"{path}.{k}: {name!r} given twice")
        if isinstance(fields[name].default, bool):
            if not isinstance(v, bool):
                raise CaseError(f"{path}.{k}: expected true or false, got {v!r}")
            out[name] = v
        else:
            if not _is_number(v):
                raise CaseError(f"{path}.{k}: expected a number, got {v!r}")
            out[name] = float(v)
    try:
        cls(**out)  # the component's own range checks
    except (ValueError, TypeError) as exc:
        raise CaseError(f"{path}: {exc}") from None
    return FrozenMap(out)


def _obj(v: Any, path: str) -> Mapping:
    if not isinstance(v, Mapping):
        raise CaseError(f"{path}: expected an object, got {v!r}")
    return v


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


_TOP_KEYS = {"name", "description", "s_base_mva", "frequency_hz", "buses", "branches", "loads",
             "shunts", "generators", "notes"}
_BUS_KEYS = {"name", "kv", "type", "notes"}
_LINE_PU = ("r", "x", "b")
_LINE_PU_KM = ("r_per_km", "x_per_km", "b_per_km")
_LINE_PHYS = ("r_ohm_per_km", "l_h_per_km", "c_f_per_km")
_BRANCH_KEYS = ({"name", "kind", "from", "to", "length_km", "mva", "mva_of", "ratio", "notes"}
                | set(_LINE_PU) | set(_LINE_PU_KM) | set(_LINE_PHYS))
_LOAD_KEYS = {"name", "bus", "mw", "mvar", "notes"}
_SHUNT_KEYS = {"name", "bus", "mvar", "mw", "notes"}
_GEN_KEYS = {"name", "kind", "bus", "mva", "n_turbines", "turbine_mva", "dispatch", "control",
             "notes"}
_DISPATCH_KEYS = {"p_mw", "p_pu", "v_pu", "q_mode", "pf", "wind_ms", "q_min_mvar", "q_max_mvar"}


def case_from_dict(d: Mapping[str, Any], *, name: str | None = None) -> Case:
    """Validate a case dictionary (the JSON schema of ``envs/cases/README.md``) and build the
    frozen :class:`Case`. Raises :class:`CaseError` naming the first bad field."""
    d = _obj(d, "case")
    _check_keys(d, _TOP_KEYS, "case")
    case_name = name if name is not None else d.get("name", "case")
    if not isinstance(case_name, str):
        raise CaseError(f"name: expected a string, got {case_name!r}")
    description = d.get("description", "")
    if not isinstance(description, str):
        raise CaseError(f"description: expected a string, got {description!r}")
    s_base = _num(d, "s_base_mva", "case", kind="positive", default=S_BASE)
    if s_base != S_BASE:
        raise CaseError(f"case.s_base_mva: expected {S_BASE:g} (the project's system base, "
                        f"envs.constants.S_BASE), got {s_base:g}")
    f_hz = _num(d, "frequency_hz", "case", kind="positive", default=F_NOMINAL)
    if f_hz != F_NOMINAL:
        raise CaseError(f"case.frequency_hz: expected {F_NOMINAL:g} (the plant's machine, converter "
                        f"and control models are written for OMEGA0 = 2 pi {F_NOMINAL:g} rad/s, "
                        f"envs.constants), got {f_hz:g}")

    # ---- buses --------------------------------------------------------------------------
    buses: list[Bus] = []
    kv_of: dict[str, float] = {}
    for i, raw in enumerate(_list(d, "buses")):
        p = f"buses[{i}]"
        raw = _obj(raw, p)
        _check_keys(raw, _BUS_KEYS, p)
        bname = _str(raw, "name", p)
        if bname in kv_of:
            raise CaseError(f"{p}.name: duplicate bus name {bname!r}")
        kv = _num(raw, "kv", p, kind="positive")
        btype = _str(raw, "type", p, choices=BUS_TYPES)
        buses.append(Bus(bname, kv, btype))
        kv_of[bname] = kv
    if not buses:
        raise CaseError("buses: expected at least one bus, got an empty list")

    def bus_ref(raw: Mapping, key: str, p: str) -> str:
        bn = _str(raw, key, p)
        if bn not in kv_of:
            raise CaseError(f"{p}.{key}: {_unknown('bus', bn, kv_of)}")
        return bn

    # ---- generators first (transformers may take their rating from one) -----------------
    gens: list[Generator] = []
    gen_mva: dict[str, float] = {}
    gen_on_bus: dict[str, str] = {}
    for i, raw in enumerate(_list(d, "generators")):
        p = f"generators[{i}]"
        raw = _obj(raw, p)
        kind = _str(raw, "kind", p, choices=GEN_KINDS)
        _check_keys(raw, _GEN_KEYS | set(GENERATOR_BLOCKS[kind]), p)
        gname = _str(raw, "name", p)
        if gname in gen_mva:
            raise CaseError(f"{p}.name: duplicate generator name {gname!r}")
        gbus = bus_ref(raw, "bus", p)
        if gbus in gen_on_bus:
            raise CaseError(f"{p}.bus: bus {gbus!r} already has generator {gen_on_bus[gbus]!r} "
                            "(one generator per terminal bus)")
        n_turb = None
        t_mva = None
        if kind == "dfig" and "n_turbines" in raw:
            nt = raw["n_turbines"]
            if not _is_number(nt) or nt <= 0:
                raise CaseError(f"{p}.n_turbines: expected a positive number, got {nt!r}")
            n_turb = int(nt) if float(nt).is_integer() else float(nt)
            t_mva = _num(raw, "turbine_mva", p, kind="positive", default=TURBINE_MVA)
            if "mva" in raw:
                mva = _num(raw, "mva", p, kind="positive")
                if abs(mva - n_turb * t_mva) > 1e-9 * mva:
                    raise CaseError(f"{p}.mva: {mva:g} contradicts n_turbines * turbine_mva = "
                                    f"{n_turb * t_mva:g}; give one of them")
            mva = n_turb * t_mva
        else:
            if kind == "sg" and "n_turbines" in raw:
                raise CaseError(f"{p}.n_turbines: only a dfig has turbines")
            if "turbine_mva" in raw:
                raise CaseError(f"{p}.turbine_mva: only with n_turbines")
            mva = _num(raw, "mva", p, kind="positive")
        disp = _obj(raw.get("dispatch", {}), f"{p}.dispatch")
        pd = f"{p}.dispatch"
        _check_keys(disp, _DISPATCH_KEYS, pd)
        if "p_mw" in disp and "p_pu" in disp:
            raise CaseError(f"{pd}.p_pu: give p_mw or p_pu, not both")
        if "p_pu" in disp:
            p_mw = _num(disp, "p_pu", pd) * mva
        else:
            p_mw = _num(disp, "p_mw", pd)
        q_mode = _str(disp, "q_mode", pd, choices=Q_MODES, default="voltage" if kind == "sg" else "pf")
        if kind == "sg" and q_mode != "voltage":
            raise CaseError(f"{pd}.q_mode: a synchronous machine regulates its voltage; expected 'voltage', got {q_mode!r}")
        pf = _num(disp, "pf", pd, default=1.0)
        if not (0.0 < abs(pf) <= 1.0):
            raise CaseError(f"{pd}.pf: expected a power factor with 0 < |pf| <= 1, got {pf!r}")
        v_pu = _num(disp, "v_pu", pd, kind="positive", default=None)
        btype = next(b.type for b in buses if b.name == gbus)
        if q_mode == "voltage":
            if btype == "PQ":
                raise CaseError(f"{p}.bus: generator {gname!r} regulates voltage but bus {gbus!r} is PQ (expected PV or slack)")
            if v_pu is None:
                raise CaseError(f"{pd}.v_pu: missing (a voltage-regulating generator needs a set point)")
            if not 0.5 <= v_pu <= 1.5:
                raise CaseError(f"{pd}.v_pu: expected a set point between 0.5 and 1.5 pu, got {v_pu!r}")
        elif btype != "PQ":
            raise CaseError(f"{p}.bus: generator {gname!r} has q_mode 'pf' but bus {gbus!r} is {btype} (expected PQ)")
        control = _str(raw, "control", p, default="external")
        blocks = {b: _read_block(raw.get(b, {}), kind, b, f"{p}.{b}", control) for b in GENERATOR_BLOCKS[kind]}
        params = {k: float(v) for k, v in _obj(raw.get("params", {}), f"{p}.params").items() if k != "notes"}
        wind = _num(disp, "wind_ms", pd, kind="positive", default=None)
        if wind is not None and kind != "dfig":
            raise CaseError(f"{pd}.wind_ms: only a dfig has a wind speed")
        q_min = _num(disp, "q_min_mvar", pd, default=None)
        q_max = _num(disp, "q_max_mvar", pd, default=None)
        if (q_min is not None or q_max is not None) and q_mode != "voltage":
            raise CaseError(f"{pd}.q_min_mvar: reactive limits apply to a voltage-regulating generator only")
        if q_min is not None and q_max is not None and not q_min < q_max:
            raise CaseError(f"{pd}.q_max_mvar: expected q_max_mvar > q_min_mvar = {q_min:g}, got {q_max:g}")
        if kind == "dfig" and q_mode != "voltage" and blocks["rsc"]:
            unused = sorted(set(blocks["rsc"]) & _RSC_VOLTAGE_LOOP)
            if unused:
                raise CaseError(f"{p}.rsc.{unused[0]}: a parameter of the voltage loop, which "
                                f"dispatch.q_mode {q_mode!r} does not have (only 'voltage')")
        gens.append(Generator(gname, kind, gbus, mva, p_mw, v_pu, q_mode, pf, control,
                              FrozenMap(params), n_turb, t_mva, wind, q_min, q_max, FrozenMap(blocks)))
        gen_mva[gname] = mva
        gen_on_bus[gbus] = gname

    # ---- buses vs generators ------------------------------------------------------------
    n_slack = sum(b.type == "slack" for b in buses)
    if n_slack != 1:
        raise CaseError(f"buses: expected exactly one slack bus, got {n_slack}")
    for i, b in enumerate(buses):
        if b.type in ("slack", "PV") and b.name not in gen_on_bus:
            raise CaseError(f"buses[{i}].type: bus {b.name!r} is {b.type} but has no generator")

    # ---- branches -----------------------------------------------------------------------
    branches: list[Branch] = []
    names: set[str] = set()
    for i, raw in enumerate(_list(d, "branches")):
        p = f"branches[{i}]"
        raw = _obj(raw, p)
        _check_keys(raw, _BRANCH_KEYS, p)
        brname = _str(raw, "name", p)
        if brname in names:
            raise CaseError(f"{p}.name: duplicate branch name {brname!r}")
        kind = _str(raw, "kind", p, choices=("line", "transformer"))
        fb = bus_ref(raw, "from", p)
        tb = bus_ref(raw, "to", p)
        if fb == tb:
            raise CaseError(f"{p}.to: a branch must join two different buses, got {fb!r} twice")
        if kind == "line":
            for k in ("mva", "mva_of", "ratio"):
                if k in raw:
                    raise CaseError(f"{p}.{k}: only a transformer has this field")
            if kv_of[fb] != kv_of[tb]:
                raise CaseError(f"{p}.to: a line joins buses of equal kV, got {kv_of[fb]:g} kV "
                                f"({fb}) and {kv_of[tb]:g} kV ({tb}); use a transformer")
            forms = [f for f in (_LINE_PU, _LINE_PU_KM, _LINE_PHYS) if any(k in raw for k in f)]
            if len(forms) != 1:
                raise CaseError(f"{p}: expected exactly one of the parameter forms (r, x, b), "
                                "(r_per_km, x_per_km, b_per_km) with length_km, or "
                                "(r_ohm_per_km, l_h_per_km, c_f_per_km) with length_km; got "
                                f"{len(forms)}")
            form = forms[0]
            length = _num(raw, "length_km", p, kind="positive", default=None)
            if form is _LINE_PU:
                r = _num(raw, "r", p, kind="nonneg")
                x = _num(raw, "x", p, kind="positive")
                b = _num(raw, "b", p, kind="nonneg", default=0.0)
            else:
                if length is None:
                    raise CaseError(f"{p}.length_km: missing (expected a positive number with per-km data)")
                if form is _LINE_PU_KM:
                    r = _num(raw, "r_per_km", p, kind="nonneg") * length
                    x = _num(raw, "x_per_km", p, kind="positive") * length
                    b = _num(raw, "b_per_km", p, kind="nonneg", default=0.0) * length
                else:
                    zb = kv_of[fb] ** 2 / S_BASE
                    w = 2.0 * math.pi * f_hz
                    r = _num(raw, "r_ohm_per_km", p, kind="nonneg") * length / zb
                    x = w * _num(raw, "l_h_per_km", p, kind="positive") * length / zb
                    b = w * _num(raw, "c_f_per_km", p, kind="nonneg", default=0.0) * length * zb
            branches.append(Branch(brname, "line", fb, tb, r, x, b, 1.0, length, None))
        else:
            for k in _LINE_PU_KM + _LINE_PHYS + ("b", "length_km"):
                if k in raw:
                    raise CaseError(f"{p}.{k}: only a line has this field")
            if ("mva" in raw) == ("mva_of" in raw):
                raise CaseError(f"{p}.mva: give the rating mva or mva_of (a generator name), exactly one")
            if "mva" in raw:
                mva = _num(raw, "mva", p, kind="positive")
            else:
                ref = _str(raw, "mva_of", p)
                if ref not in gen_mva:
                    raise CaseError(f"{p}.mva_of: {_unknown('generator', ref, gen_mva)}")
                mva = gen_mva[ref]
            r = _num(raw, "r", p, kind="nonneg")
            x = _num(raw, "x", p, kind="positive")
            ratio = _num(raw, "ratio", p, kind="positive", default=1.0)
            branches.append(Branch(brname, "transformer", fb, tb, r * S_BASE / mva,
                                   x * S_BASE / mva, 0.0, ratio, None, mva))
        names.add(brname)

    # ---- loads and shunts ---------------------------------------------------------------
    loads = []
    for i, raw in enumerate(_list(d, "loads", required=False)):
        p = f"loads[{i}]"
        raw = _obj(raw, p)
        _check_keys(raw, _LOAD_KEYS, p)
        loads.append(Load(bus_ref(raw, "bus", p), _num(raw, "mw", p), _num(raw, "mvar", p, default=0.0),
                          _str(raw, "name", p, default=f"load{i}")))
    shunts = []
    for i, raw in enumerate(_list(d, "shunts", required=False)):
        p = f"shunts[{i}]"
        raw = _obj(raw, p)
        _check_keys(raw, _SHUNT_KEYS, p)
        shunts.append(Shunt(bus_ref(raw, "bus", p), _num(raw, "mvar", p), _num(raw, "mw", p, default=0.0),
                            _str(raw, "name", p, default=f"shunt{i}")))
    if not gens:
        raise CaseError("generators: expected at least one generator, got an empty list")

    src = copy.deepcopy(dict(d))
    src["name"] = case_name
    return Case(case_name, description, tuple(buses), tuple(branches), tuple(loads), tuple(shunts),
                tuple(gens), S_BASE, f_hz, _freeze(src))


# --------------------------------------------------------------------------------------------
# The generated wind-farm case
# --------------------------------------------------------------------------------------------
def make_farm_case(n_dfig: int = 20, *, n_per_string: int = 5, turbines_per_dfig: float | None = None,
                   n_turbines: float | None = None, collector_kv: float = 34.5,
                   section_km: float = 0.5, feeder_km: float = 2.0,
                   cable_r_ohm_per_km: float = 0.078, cable_l_h_per_km: float = 0.35e-3,
                   cable_c_f_per_km: float = 0.30e-6, p_pu: float | None = None,
                   control: str = "pi") -> dict:
    """The ``rps-farm`` case: ``rps`` with its aggregated farm split into ``n_dfig`` DFIG units.

    Layout: each unit ``WTk`` (575 V terminal bus ``WTk``) has a unit transformer ``TUk``
    (575 V / ``collector_kv``) to its collector node ``Ck``; the units are daisy-chained in
    radial strings of ``n_per_string`` by cable sections of ``section_km``; the first node of each
    string is fed from the substation bus ``CS`` by a cable of ``feeder_km``; the substation
    transformer ``T1`` (``collector_kv`` / 230 kV, rated the whole farm) joins ``CS`` to ``B4``.

    Aggregation: a unit of ``m = turbines_per_dfig`` turbines stands for ``m`` identical farms
    of individual turbines in parallel, so its cables have ``1/m`` of the impedance and ``m``
    times the charging of the physical cable (each physical cable carries one turbine's current
    whatever the aggregation); with ``m = 1`` the cables are the physical ones.

    Impedances: the paper's T1 (230 kV / 575 V, Appendix A) is split at its windings: its
    575-V-side leakage (``r = 0.00208``, ``x = 0.0625`` pu on the ~10 MVA rating the paper's data
    imply) becomes each unit transformer on the unit's rating, its 230-kV-side leakage
    (``r = 0.000694``, ``x = 0.0208``) the substation transformer on the farm rating. With
    zero-length cables the n units in parallel are exactly the ``rps`` farm behind the ``rps``
    T1, so ``rps`` is the limit of ``rps-farm``.

    Parameters
    ----------
    n_dfig : int
        Number of DFIG units (each with its own terminal bus and generator entry).
    n_per_string : int
        Units per radial collector string.
    turbines_per_dfig : float, optional
        Turbines aggregated in each unit (1 = literally individual 1.5 MW turbines). Default:
        ``n_turbines / n_dfig`` so the farm's total equals the ``rps`` farm.
    n_turbines : float, optional
        Total number of turbines when ``turbines_per_dfig`` is not given (default: that of
        ``rps``).
    collector_kv : float
        Collector voltage in kV.
    section_km, feeder_km : float
        Cable length between consecutive units of a string, and from the substation to the first
        unit of each string, in km (>= 0; 0 removes the cable by merging its nodes).
    cable_r_ohm_per_km, cable_l_h_per_km, cable_c_f_per_km : float
        Cable data (default: a 34.5 kV XLPE aluminium cable of about 500 mm^2, typical values).
    p_pu : float, optional
        Each unit's dispatch in pu of its rating (default: that of the ``rps`` farm).
    control : str
        Each unit's controller name.
    """
    if not isinstance(n_dfig, int) or isinstance(n_dfig, bool) or n_dfig < 1:
        raise CaseError(f"n_dfig: expected a positive integer, got {n_dfig!r}")
    if not isinstance(n_per_string, int) or isinstance(n_per_string, bool) or n_per_string < 1:
        raise CaseError(f"n_per_string: expected a positive integer, got {n_per_string!r}")
    for nm, v in (("section_km", section_km), ("feeder_km", feeder_km)):
        if not _is_number(v) or v < 0:
            raise CaseError(f"{nm}: expected a non-negative number, got {v!r}")
    for nm, v in (("collector_kv", collector_kv), ("cable_l_h_per_km", cable_l_h_per_km)):
        if not _is_number(v) or v <= 0:
            raise CaseError(f"{nm}: expected a positive number, got {v!r}")
    base = json.loads((CASES_DIR / "rps.json").read_text())
    farm = next(g for g in base["generators"] if g["kind"] == "dfig")
    t1 = next(b for b in base["branches"] if b["name"] == "T1")
    hv_bus = t1["to"] if t1["from"] == farm["bus"] else t1["from"]
    if turbines_per_dfig is None:
        total = farm["n_turbines"] if n_turbines is None else n_turbines
        if not _is_number(total) or total <= 0:
            raise CaseError(f"n_turbines: expected a positive number, got {total!r}")
        turbines_per_dfig = total / n_dfig
    elif not _is_number(turbines_per_dfig) or turbines_per_dfig <= 0:
        raise CaseError(f"turbines_per_dfig: expected a positive number, got {turbines_per_dfig!r}")
    if p_pu is None:
        p_pu = farm["dispatch"]["p_pu"]
    # drop the aggregated farm, its bus and T1
    d = base
    d["name"] = "rps-farm"
    d["description"] = (f"rps with the farm as {n_dfig} DFIG units of {turbines_per_dfig:g} turbines "
                        f"each on a {collector_kv:g} kV collector ({n_per_string} per string)")
    d["buses"] = [b for b in d["buses"] if b["name"] != farm["bus"]]
    d["branches"] = [b for b in d["branches"] if b["name"] != "T1"]
    d["generators"] = [g for g in d["generators"] if g is not farm]
    # the paper's T1 split at its windings (see docstring); values on the rating of the winding
    r_lv, x_lv, r_hv, x_hv = T1_LV_R, T1_LV_X, T1_HV_R, T1_HV_X
    farm_mva = n_dfig * turbines_per_dfig * TURBINE_MVA
    d["buses"].append({"name": "CS", "kv": collector_kv, "type": "PQ"})
    d["branches"].append({"name": "T1", "kind": "transformer", "from": "CS", "to": hv_bus,
                          "mva": farm_mva, "r": r_hv, "x": x_hv})
    # A unit of m turbines stands for m identical farms in parallel (each with individual
    # turbines on real cables): the aggregated cable has 1/m the impedance and m times the
    # charging, so every real cable carries one turbine's share whatever the aggregation.
    m = float(turbines_per_dfig)
    cable = {"r_ohm_per_km": cable_r_ohm_per_km / m, "l_h_per_km": cable_l_h_per_km / m,
             "c_f_per_km": cable_c_f_per_km * m}
    n_strings = -(-n_dfig // n_per_string)
    k = 0
    for s in range(n_strings):
        prev = "CS"
        prev_len = feeder_km
        for j in range(n_per_string):
            if k >= n_dfig:
                break
            k += 1
            node = f"C{k}"
            if prev_len > 0:
                d["buses"].append({"name": node, "kv": collector_kv, "type": "PQ"})
                d["branches"].append({"name": f"K{k}", "kind": "line", "from": prev, "to": node,
                                      "length_km": prev_len, **cable})
            else:
                node = prev  # zero-length cable: the unit sits on the previous node
            d["buses"].append({"name": f"WT{k}", "kv": 0.575, "type": "PQ"})
            d["branches"].append({"name": f"TU{k}", "kind": "transformer", "from": f"WT{k}",
                                  "to": node, "mva_of": f"WT{k}", "r": r_lv, "x": x_lv})
            gen = copy.deepcopy(farm)
            gen["name"] = f"WT{k}"
            gen["bus"] = f"WT{k}"
            gen["n_turbines"] = turbines_per_dfig
            gen["control"] = control
            gen["dispatch"]["p_pu"] = p_pu
            d["generators"].append(gen)
            prev = node
            prev_len = section_km
    return d


# The paper's T1 (Appendix A): 230 kV side R1 = 3.674 ohm, L1 = 0.292 H; 575 V side
# R2 = 6.89e-5 ohm, L2 = 5.482e-6 H; 60 Hz. In pu on the 100 MVA base (Zb = 529 ohm and
# 3.306e-3 ohm): r1 = 0.006945, x1 = 0.2081, r2 = 0.02084, x2 = 0.6250. Total x = 0.833 pu on
# 100 MVA = 0.0833 pu on 10 MVA: the rating that makes it a standard ~8 % transformer and the
# rating of 6 turbines of 1.6667 MVA (the 9 MW MATLAB demo farm). We therefore take the paper's
# T1 as rated T1_REF_MVA = 10 MVA and keep its per-unit values on its own rating when the farm
# (and T1's rating) is scaled.
T1_REF_MVA = 10.0
_ZB_HV = 230.0 ** 2 / S_BASE
_ZB_LV = 0.575 ** 2 / S_BASE
_W = 2.0 * math.pi * F_NOMINAL
T1_HV_R = 3.674 / _ZB_HV * T1_REF_MVA / S_BASE
T1_HV_X = _W * 0.292 / _ZB_HV * T1_REF_MVA / S_BASE
T1_LV_R = 6.89e-5 / _ZB_LV * T1_REF_MVA / S_BASE
T1_LV_X = _W * 5.482e-6 / _ZB_LV * T1_REF_MVA / S_BASE
T1_R = T1_HV_R + T1_LV_R
"""The paper's T1 resistance in pu on its own (10 MVA) rating (both windings)."""
T1_X = T1_HV_X + T1_LV_X
"""The paper's T1 leakage reactance in pu on its own (10 MVA) rating (both windings)."""


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------
_BUILTIN_FILES = {"rps": "rps.json", "cps": "cps.json"}
_GENERATED = {"rps-farm": make_farm_case}


def list_cases() -> tuple[str, ...]:
    """Names of the built-in cases."""
    return tuple(_BUILTIN_FILES) + tuple(_GENERATED)


def _apply_n_turbines(d: dict, n_turbines: Any) -> None:
    if not _is_number(n_turbines) or n_turbines <= 0:
        raise CaseError(f"n_turbines: expected a positive number, got {n_turbines!r}")
    found = False
    for g in d.get("generators", []):
        if isinstance(g, dict) and g.get("kind") == "dfig" and "n_turbines" in g:
            g["n_turbines"] = n_turbines
            g.pop("mva", None)
            found = True
    if not found:
        raise CaseError("n_turbines: the case has no aggregated DFIG (a dfig generator with n_turbines)")


def load_case(name_or_path: "str | Path | Mapping[str, Any] | Case", **overrides: Any) -> Case:
    """Load and validate a case.

    Parameters
    ----------
    name_or_path : str, Path, dict or Case
        A built-in name (``list_cases()``: ``rps``, ``cps``, ``rps-farm``), a path to a JSON file
        (anything ending in ``.json`` or containing a path separator is taken as a path), a
        case dictionary, or an already loaded :class:`Case` (returned as is without overrides).
    **overrides
        ``n_turbines`` (all cases with an aggregated DFIG): turbines of every aggregated DFIG.
        ``rps-farm`` only: the keyword arguments of :func:`make_farm_case` (``n_dfig``,
        ``n_per_string``, ``turbines_per_dfig``, ``n_turbines``, ...).

    Returns
    -------
    Case

    Raises
    ------
    UnknownNameError
        Unknown built-in name (the message lists the built-ins).
    CaseError
        Malformed data (the message names the first bad field), unreadable file or JSON.
    TypeError
        Unknown override keyword.
    """
    if isinstance(name_or_path, Case):
        if not overrides:
            return name_or_path
        return load_case(name_or_path.to_dict(), **overrides)
    if isinstance(name_or_path, Mapping):
        d = copy.deepcopy(dict(name_or_path))
        name = d.get("name", "case") if isinstance(d.get("name", "case"), str) else "case"
    else:
        s = str(name_or_path)
        if s in _GENERATED:
            import inspect
            allowed = set(inspect.signature(_GENERATED[s]).parameters)
            bad = sorted(set(overrides) - allowed)
            if bad:
                raise TypeError(f"load_case({s!r}): unknown override(s) {', '.join(bad)}; "
                                f"allowed: {', '.join(sorted(allowed))}")
            return case_from_dict(_GENERATED[s](**overrides), name=s)
        if s in _BUILTIN_FILES:
            path = CASES_DIR / _BUILTIN_FILES[s]
            name = s
        elif isinstance(name_or_path, Path) or s.endswith(".json") or "/" in s or "\\" in s:
            path = Path(s)
            name = path.stem
        else:
            raise UnknownNameError(_unknown("case", s, list_cases()) + "; or give a path to a JSON file")
        try:
            text = path.read_text()
        except OSError as exc:
            raise CaseError(f"{path}: cannot read the case file ({exc.strerror or exc})") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise CaseError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
        if not isinstance(d, dict):
            raise CaseError(f"{path}: expected a JSON object at the top level, got {type(d).__name__}")
        if isinstance(d.get("name"), str) and path.parent != CASES_DIR:
            name = d["name"]
    allowed = {"n_turbines"}
    bad = sorted(set(overrides) - allowed)
    if bad:
        raise TypeError(f"load_case: unknown override(s) {', '.join(bad)}; allowed: {', '.join(sorted(allowed))}")
    if "n_turbines" in overrides:
        _apply_n_turbines(d, overrides["n_turbines"])
    return case_from_dict(d, name=name)
