"""Power-system cases: loading, validation and the frozen case objects.

A *case* is the static description of a power system: buses, branches (lines and transformers),
loads, shunts, static generators and generators with their dispatch. It is read from JSON
(``envs/cases/*.json``, schema in ``envs/cases/README.md``) or from a dict, validated field by
field, converted to per unit on the project's base ``S_BASE = 100`` MVA (from the case's own
``s_base_mva``), and returned as a frozen :class:`Case`. MATPOWER, pandapower and PSS/E data are
imported by :mod:`envs.io`.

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
Per unit on ``S_BASE`` = 100 MVA and each bus's nominal kV for the network (a case's line data in
pu are on its ``s_base_mva``, default 100, and converted to ``S_BASE``); generator ratings
(``mva``) are the base of the machine's own per-unit parameters (``params``). Line charging ``b``
is the *total* shunt susceptance of the pi section (``b/2`` at each end). A transformer's ``r``,
``x`` are given on its own rating ``mva`` and converted by ``z_sys = z_own * S_BASE / mva``.
Generator convention: ``p_mw`` and ``q`` leave the generator.

Modules
-------
Every name above is importable from here. This module loads cases (:func:`load_case`,
:func:`list_cases`); :mod:`envs.case_model` holds the frozen objects (:class:`Case` and its
parts), :mod:`envs.case_schema` the validation (:func:`case_from_dict`), :mod:`envs.case_farm`
the generated ``rps-farm`` case (:func:`make_farm_case`).
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any, Mapping

from envs.case_farm import T1_R, T1_REF_MVA, T1_X, make_farm_case
from envs.case_model import (BUS_TYPES, CASES_DIR, GEN_KINDS, GENERATOR_BLOCKS, Q_MODES, TURBINE_MVA, TURBINE_MW,
                             Branch, Bus, Case, FrozenMap, Generator, Load, Shunt, StaticGenerator, _unknown,
                             nearest_name)
from envs.case_schema import _is_number, case_from_dict
from envs.constants import S_BASE
from envs.errors import CaseError, UnknownNameError

__all__ = ["load_case", "list_cases", "case_from_dict", "make_farm_case", "nearest_name", "Case", "Bus", "Branch",
           "Load", "Shunt", "StaticGenerator", "Generator", "FrozenMap", "GENERATOR_BLOCKS", "TURBINE_MW", "TURBINE_MVA", "CASES_DIR",
           "BUS_TYPES", "GEN_KINDS", "Q_MODES", "S_BASE", "T1_R", "T1_X", "T1_REF_MVA"]


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------
_BUILTIN_FILES = {"rps": "rps.json", "cps": "cps.json", "rps-t1": "rps-t1.json", "rps-sg2w": "rps-sg2w.json",
                  "rps-t1-sg2w": "rps-t1-sg2w.json", "cps-sg2w": "cps-sg2w.json", "kundur-2area": "kundur-2area.json"}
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


def _apply_frt(d: dict, frt: Any) -> None:
    if isinstance(frt, bool):
        frt = {"enabled": frt}
    if not isinstance(frt, Mapping):
        raise CaseError(f"frt: expected true, false or an object of envs.frt.FRTParams fields, got {frt!r}")
    found = False
    for g in d.get("generators", []):
        if isinstance(g, dict) and g.get("kind") == "dfig":
            base = g.get("frt")
            g["frt"] = {**(base if isinstance(base, Mapping) else {}), **dict(frt)}
            found = True
    if not found:
        raise CaseError("frt: the case has no DFIG")


def load_case(name_or_path: "str | Path | Mapping[str, Any] | Case", **overrides: Any) -> Case:
    """Load and validate a case.

    Parameters
    ----------
    name_or_path : str, Path, dict or Case
        A built-in name (``list_cases()``: ``rps``, ``cps``, ``rps-t1``, ``rps-sg2w``,
        ``rps-t1-sg2w``, ``cps-sg2w``, ``rps-farm``), a path to a JSON file
        (anything ending in ``.json`` or containing a path separator is taken as a path), a
        case dictionary, or an already loaded :class:`Case` (returned as is without overrides).
    **overrides
        ``n_turbines`` (all cases with an aggregated DFIG): turbines of every aggregated DFIG.
        ``frt`` (all cases with a DFIG, not ``rps-farm``): the fault ride-through of every DFIG,
        ``True`` (``{"enabled": true}``: every part in force, ``envs.frt``), ``False``, or an
        ``frt`` block (merged over the case's own).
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
    allowed = {"n_turbines", "frt"}
    bad = sorted(set(overrides) - allowed)
    if bad:
        raise TypeError(f"load_case: unknown override(s) {', '.join(bad)}; allowed: {', '.join(sorted(allowed))}")
    if "n_turbines" in overrides:
        _apply_n_turbines(d, overrides["n_turbines"])
    if "frt" in overrides:
        _apply_frt(d, overrides["frt"])
    return case_from_dict(d, name=name)
