"""MATPOWER case files (``.m``) and PYPOWER case dicts into the case schema.

:func:`parse_matpower` reads the text of a MATPOWER version-2 case file (no MATLAB or Octave:
the ``mpc.baseMVA``, ``mpc.bus``, ``mpc.gen``, ``mpc.branch`` assignments and an optional
``mpc.bus_name`` cell array; other fields such as ``gencost`` are skipped) into a PYPOWER-style
dict of numpy arrays. :func:`case_dict_from_ppc` maps such a dict (also what PYPOWER's case
functions and pandapower's ``to_ppc`` give) onto the case schema of ``envs/cases/README.md``:

===============================  ===========================================================
MATPOWER                         case schema
===============================  ===========================================================
``baseMVA``                      ``s_base_mva`` (line data stay in pu on it)
bus ``BUS_TYPE`` 3 / 2 / 1        ``slack`` / ``PV`` (``PQ`` when no generator is in service
                                 there, as MATPOWER does) / ``PQ``; 4 (isolated): error
bus ``PD``, ``QD``               a load ``L<bus>``
bus ``GS``, ``BS``               a shunt ``SH<bus>`` (``mw`` = GS, ``mvar`` = BS)
gen at a PV or slack bus         an ``sg`` generator: ``p_mw`` = ``PG``, ``v_pu`` = ``VG``,
                                 reactive limits ``QMIN`` < ``QMAX`` when both are finite;
                                 ``mva`` = ``MBASE`` (``baseMVA`` when absent) for a generator
                                 with ``.dyr`` data (they are on MBASE), else the larger of
                                 ``MBASE`` and a finite ``PMAX`` below 1e9 (its machine data
                                 are the per-unit defaults, which then carry ``PMAX`` at 1 pu,
                                 within the governor's valve limit)
gen at a PQ bus                  a static generator (``PG``, ``QG``), MATPOWER's meaning
branch, ``TAP`` 0, equal kV      a line ``r, x, b`` (pu on ``baseMVA``)
branch, ``TAP`` != 0 or kV       a transformer on ``mva`` = ``baseMVA`` with ``ratio`` = TAP
differ                           (1 for 0); its charging ``b`` (if any) as two shunts,
                                 ``b/(2 TAP^2)`` at the from bus and ``b/2`` at the to bus
                                 (MATPOWER's pi model, exact)
``BR_STATUS`` 0, ``GEN_STATUS``  left out
0
===============================  ===========================================================

What the schema cannot say is a :class:`envs.errors.CaseError` naming the row: a phase shift
(``SHIFT`` != 0), two generators in service on one bus, an isolated bus, a non-positive
``BASE_KV``. The generators get ``control`` ``"avr-pss"`` and ``"governor": {}`` (the built-in
cases' choice: the SGParams, ExciterParams, PSSParams and GovernorParams defaults on the
generator's own rating) unless a PSS/E ``.dyr`` file says otherwise (:mod:`envs.io.dyr`).
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from envs.errors import CaseError

__all__ = ["parse_matpower", "read_matpower", "case_dict_from_ppc"]

# MATPOWER column indices (0-based), caseformat.m
BUS_I, BUS_TYPE, PD, QD, GS, BS, BASE_KV = 0, 1, 2, 3, 4, 5, 9
GEN_BUS, PG, QG, QMAX, QMIN, VG, MBASE, GEN_STATUS, PMAX = 0, 1, 2, 3, 4, 5, 6, 7, 8
F_BUS, T_BUS, BR_R, BR_X, BR_B, TAP, SHIFT, BR_STATUS = 0, 1, 2, 3, 4, 8, 9, 10
_NO_LIMIT = 1e9
"""A ``PMAX`` at or above this is no limit (pandapower's default for an unset one)."""
_MIN_COLS = {"bus": BASE_KV + 1, "gen": GEN_STATUS + 1, "branch": BR_STATUS + 1}

_ASSIGN = re.compile(r"mpc\.(\w+)\s*=\s*", re.S)


def _strip_comments(text: str) -> str:
    out = []
    for line in text.splitlines():
        q = False
        for i, ch in enumerate(line):  # a % inside a quoted string is not a comment
            if ch == "'":
                q = not q
            elif ch == "%" and not q:
                line = line[:i]
                break
        out.append(line)
    return "\n".join(out)


def _matrix(body: str, field: str, source: str) -> np.ndarray:
    rows = []
    for r, chunk in enumerate(re.split(r"[;\n]", body)):
        toks = chunk.replace(",", " ").split()
        if not toks:
            continue
        try:
            rows.append([float(t) for t in toks])  # float() reads Inf, -Inf and NaN as MATLAB does
        except ValueError:
            bad = next(t for t in toks if not _is_float(t))
            raise CaseError(f"{source}: mpc.{field}: expected numbers, got {bad!r}") from None
    if not rows:
        return np.zeros((0, _MIN_COLS.get(field, 0)))
    width = {len(r) for r in rows}
    if len(width) != 1:
        raise CaseError(f"{source}: mpc.{field}: rows of unequal length ({sorted(width)} columns)")
    return np.array(rows, dtype=float)


def _is_float(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


def parse_matpower(text: str, *, source: str = "MATPOWER text") -> dict:
    """Parse the text of a MATPOWER version-2 case file into a PYPOWER-style dict: ``baseMVA``
    (float), ``bus``, ``gen``, ``branch`` (2-D float arrays), ``bus_name`` (list of str, when
    the file has it). Raises :class:`CaseError` for a missing or malformed field."""
    text = _strip_comments(text)
    ppc: dict[str, Any] = {}
    for m in _ASSIGN.finditer(text):
        field, rest = m.group(1), text[m.end():]
        if field in ("baseMVA", "version"):
            val = rest.split(";", 1)[0].strip().strip("'\"")
            if field == "version":
                ppc["version"] = val
                continue
            try:
                ppc["baseMVA"] = float(val)
            except ValueError:
                raise CaseError(f"{source}: mpc.baseMVA: expected a number, got {val!r}") from None
        elif field in ("bus", "gen", "branch"):
            if not rest.startswith("["):
                raise CaseError(f"{source}: mpc.{field}: expected a matrix [ ... ]")
            end = rest.find("]")
            if end < 0:
                raise CaseError(f"{source}: mpc.{field}: no closing ']'")
            ppc[field] = _matrix(rest[1:end], field, source)
        elif field == "bus_name":
            end = rest.find("}")
            if not rest.startswith("{") or end < 0:
                raise CaseError(f"{source}: mpc.bus_name: expected a cell array {{ ... }}")
            ppc["bus_name"] = re.findall(r"'((?:[^']|'')*)'", rest[1:end])
    if ppc.get("version", "2") != "2":
        raise CaseError(f"{source}: mpc.version: expected '2' (the MATPOWER version-2 format), got "
                        f"{ppc['version']!r}")
    for k in ("baseMVA", "bus", "gen", "branch"):
        if k not in ppc:
            raise CaseError(f"{source}: mpc.{k}: missing")
    for k, n in _MIN_COLS.items():
        if ppc[k].shape[1] < n:
            raise CaseError(f"{source}: mpc.{k}: expected at least {n} columns, got {ppc[k].shape[1]}")
    return ppc


def read_matpower(path: "str | Path") -> dict:
    """:func:`parse_matpower` of a file; an unreadable file is a :class:`CaseError`."""
    from envs.io.text import read_text

    return parse_matpower(read_text(path, "MATPOWER file"), source=str(path))


def _fmt(v: float) -> "int | float":
    return int(v) if float(v).is_integer() else float(v)


def case_dict_from_ppc(ppc: Mapping[str, Any], *, name: str = "case", f_hz: float = 60.0,
                       source: str = "ppc", rated_at_mbase: "Iterable[str]" = ()) -> dict:
    """The case dictionary (schema of ``envs/cases/README.md``) of a PYPOWER/MATPOWER case
    dict, mapped as the module docstring says. ``f_hz``: the system frequency (MATPOWER files
    do not state it). ``rated_at_mbase``: names of the buses whose generators are rated at
    ``MBASE`` alone (their dynamic data come on it, :func:`envs.io.dyr.apply_dyr`). Raises
    :class:`CaseError` for what the schema cannot represent."""
    at_mbase = set(rated_at_mbase)
    base = float(ppc["baseMVA"])
    if not (math.isfinite(base) and base > 0):
        raise CaseError(f"{source}: baseMVA: expected a positive number, got {base!r}")
    bus = np.asarray(ppc["bus"], dtype=float)
    gen = np.asarray(ppc["gen"], dtype=float)
    branch = np.asarray(ppc["branch"], dtype=float)
    names = list(ppc.get("bus_name") or [str(_fmt(b)) for b in bus[:, BUS_I]])
    if len(names) != len(bus) or len(set(names)) != len(names):
        raise CaseError(f"{source}: bus_name: expected {len(bus)} distinct names, got {len(names)} "
                        f"({len(set(names))} distinct)")
    row_of = {}
    for i, b in enumerate(bus[:, BUS_I]):
        if b in row_of:
            raise CaseError(f"{source}: bus row {i}: duplicate bus number {_fmt(b)}")
        row_of[b] = i

    def bus_name(num: float, what: str) -> str:
        if num not in row_of:
            raise CaseError(f"{source}: {what}: unknown bus {_fmt(num)}")
        return names[row_of[num]]

    on = [g for g in range(len(gen)) if gen[g, GEN_STATUS] > 0]
    gen_at: dict[float, int] = {}
    for g in on:
        b = gen[g, GEN_BUS]
        bus_name(b, f"gen row {g}")
        if b in gen_at and bus[row_of[b], BUS_TYPE] != 1:
            raise CaseError(f"{source}: gen rows {gen_at[b]} and {g}: two generators in service on bus "
                            f"{_fmt(b)} (the case schema has one generator per bus: merge them)")
        gen_at.setdefault(b, g)

    buses, loads, shunts, gens, sgens = [], [], [], [], []
    for i, row in enumerate(bus):
        nm = names[i]
        kv = row[BASE_KV]
        if not kv > 0:
            raise CaseError(f"{source}: bus {nm} (row {i}): BASE_KV: expected a positive voltage, got {kv:g}")
        t = int(row[BUS_TYPE])
        if t == 4:
            raise CaseError(f"{source}: bus {nm} (row {i}): BUS_TYPE 4 (isolated) is not supported; remove "
                            "the bus and what connects to it")
        if t not in (1, 2, 3):
            raise CaseError(f"{source}: bus {nm} (row {i}): BUS_TYPE: expected 1, 2, 3 or 4, got {row[BUS_TYPE]:g}")
        has_gen = row[BUS_I] in gen_at
        if t == 3 and not has_gen:
            raise CaseError(f"{source}: bus {nm} (row {i}): the reference bus has no generator in service")
        btype = {3: "slack", 2: "PV" if has_gen else "PQ", 1: "PQ"}[t]
        buses.append({"name": nm, "kv": _fmt(kv), "type": btype})
        if row[PD] != 0 or row[QD] != 0:
            loads.append({"name": f"L{nm}", "bus": nm, "mw": _fmt(row[PD]), "mvar": _fmt(row[QD])})
        if row[GS] != 0 or row[BS] != 0:
            shunts.append({"name": f"SH{nm}", "bus": nm, "mvar": _fmt(row[BS]), "mw": _fmt(row[GS])})
    for g in on:
        row = gen[g]
        nm = bus_name(row[GEN_BUS], f"gen row {g}")
        if bus[row_of[row[GEN_BUS]], BUS_TYPE] == 1:
            sgens.append({"name": f"S{nm}" if g == gen_at[row[GEN_BUS]] else f"S{nm}#{g}", "bus": nm,
                          "mw": _fmt(row[PG]), "mvar": _fmt(row[QG])})
            continue
        mva = row[MBASE] if math.isfinite(row[MBASE]) and row[MBASE] > 0 else base
        pmax = float(f"{row[PMAX]:.10g}")  # (pandapower's to_ppc widens its limits by 1e-10)
        if nm not in at_mbase and pmax < _NO_LIMIT and pmax > mva:
            mva = pmax
        disp: dict[str, Any] = {"p_mw": _fmt(row[PG]), "v_pu": _fmt(row[VG])}
        if math.isfinite(row[QMIN]) and math.isfinite(row[QMAX]) and row[QMIN] < row[QMAX]:
            disp.update(q_min_mvar=_fmt(row[QMIN]), q_max_mvar=_fmt(row[QMAX]))
        gens.append({"name": f"G{nm}", "kind": "sg", "bus": nm, "mva": _fmt(mva), "control": "avr-pss",
                     "governor": {}, "dispatch": disp})
    branches, seen = [], {}
    for k, row in enumerate(branch):
        if row[BR_STATUS] <= 0:
            continue
        fb, tb = bus_name(row[F_BUS], f"branch row {k}"), bus_name(row[T_BUS], f"branch row {k}")
        base_name = f"{fb}-{tb}"
        seen[base_name] = seen.get(base_name, 0) + 1
        brname = base_name if seen[base_name] == 1 else f"{base_name}#{seen[base_name]}"
        if row[SHIFT] != 0:
            raise CaseError(f"{source}: branch {brname} (row {k}): SHIFT {row[SHIFT]:g} deg: the case schema "
                            "has no phase-shifting transformer")
        kv_f, kv_t = bus[row_of[row[F_BUS]], BASE_KV], bus[row_of[row[T_BUS]], BASE_KV]
        if row[TAP] == 0 and kv_f == kv_t:
            branches.append({"name": brname, "kind": "line", "from": fb, "to": tb, "r": _fmt(row[BR_R]),
                             "x": _fmt(row[BR_X]), "b": _fmt(row[BR_B])})
            continue
        tap = row[TAP] if row[TAP] != 0 else 1.0
        tr = {"name": brname, "kind": "transformer", "from": fb, "to": tb, "mva": _fmt(base),
              "r": _fmt(row[BR_R]), "x": _fmt(row[BR_X])}
        if tap != 1.0:
            tr["ratio"] = _fmt(tap)
        branches.append(tr)
        if row[BR_B] != 0:  # MATPOWER: y_ff = (y_s + jb/2)/t^2, y_tt = y_s + jb/2 -> exact shunts
            shunts.append({"name": f"SH{brname}-from", "bus": fb, "mvar": _fmt(row[BR_B] / 2 / tap**2 * base)})
            shunts.append({"name": f"SH{brname}-to", "bus": tb, "mvar": _fmt(row[BR_B] / 2 * base)})
    d = {"name": name, "description": f"imported from {source}", "s_base_mva": _fmt(base),
         "frequency_hz": _fmt(f_hz), "buses": buses, "branches": branches, "loads": loads,
         "shunts": shunts, "generators": gens}
    if sgens:
        d["static_generators"] = sgens
    return d
