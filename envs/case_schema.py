"""Validation of a case dictionary (the JSON schema of ``envs/cases/README.md``) into the frozen
:class:`envs.case_model.Case`: :func:`case_from_dict` and its field checks.

The conventions and errors are described in :mod:`envs.case` (every name is importable from there).
"""
from __future__ import annotations

import copy
import dataclasses
import math
from typing import Any, Mapping

from envs.constants import F_NOMINAL, S_BASE
from envs.errors import CaseError

from envs.case_model import (BUS_TYPES, GEN_KINDS, GENERATOR_BLOCKS, Q_MODES, TURBINE_MVA, Branch, Bus, Case,
                             FrozenMap, Generator, Load, Shunt, StaticGenerator, _freeze, _unknown)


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


def _check_keys(d: Mapping, allowed: set[str], path: str) -> None:
    for k in d:
        if k not in allowed:
            raise CaseError(f"{path}.{k}: {_unknown('field', k, allowed)}")


def _block_schema() -> dict:
    """Per generator kind, each parameter block: (component dataclass, {field: why the case may
    not set it}). The fields left are exactly what the plant reads from the block."""
    from envs.converter import ConverterParams
    from envs.dfig import DFIGParams
    from envs.frt import FRTParams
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
                                                 "current-source GSC model"}),
                 "frt": (FRTParams, {"vdc_nom": "set by the converter block's vdc_nom",
                                     "v_stator_kv": "the DFIG's rated stator voltage"})},
    }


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
        elif isinstance(fields[name].default, str):
            if not isinstance(v, str):
                raise CaseError(f"{path}.{k}: expected a string, got {v!r}")
            out[name] = v
        else:
            if not _is_number(v):
                raise CaseError(f"{path}.{k}: expected a number, got {v!r}")
            out[name] = float(v)
    try:
        made = cls(**out)  # the component's own range checks
    except (ValueError, TypeError) as exc:
        raise CaseError(f"{path}: {exc}") from None
    if kind == "sg" and block == "params":
        _check_sg_model_fields(made, out, path)
    return FrozenMap(out)


def _check_sg_model_fields(p, given: Mapping, path: str) -> None:
    """A machine parameter the chosen SG model does not read is an error (it would be ignored)."""
    from envs.sg import SUBTRANSIENT_FIELDS

    if p.model != "subtransient":
        unused = [k for k in SUBTRANSIENT_FIELDS if k in given]
        if unused:
            raise CaseError(f"{path}.{unused[0]}: a parameter of the 'subtransient' SG model, which "
                            f"model {p.model!r} does not read (its parameters: xd, xq, xdp, td0p, h, d)")


def _obj(v: Any, path: str) -> Mapping:
    if not isinstance(v, Mapping):
        raise CaseError(f"{path}: expected an object, got {v!r}")
    return v


_TOP_KEYS = {"name", "description", "s_base_mva", "frequency_hz", "buses", "branches", "loads",
             "shunts", "static_generators", "generators", "notes"}
_BUS_KEYS = {"name", "kv", "type", "notes"}
_LINE_PU = ("r", "x", "b")
_LINE_PU_KM = ("r_per_km", "x_per_km", "b_per_km")
_LINE_PHYS = ("r_ohm_per_km", "l_h_per_km", "c_f_per_km")
_BRANCH_KEYS = ({"name", "kind", "from", "to", "length_km", "mva", "mva_of", "ratio", "notes"}
                | set(_LINE_PU) | set(_LINE_PU_KM) | set(_LINE_PHYS))
_LOAD_KEYS = {"name", "bus", "mw", "mvar", "notes"}
_SHUNT_KEYS = {"name", "bus", "mvar", "mw", "notes"}
_SGEN_KEYS = {"name", "bus", "mw", "mvar", "notes"}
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
    f_hz = _num(d, "frequency_hz", "case", kind="positive", default=F_NOMINAL)
    z_to_sys = S_BASE / s_base  # line impedance in pu on s_base_mva -> pu on S_BASE (charging: inverse)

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
        params = {k: v if isinstance(v, str) else float(v)
                  for k, v in _obj(raw.get("params", {}), f"{p}.params").items() if k != "notes"}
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
                r = _num(raw, "r", p, kind="nonneg") * z_to_sys
                x = _num(raw, "x", p, kind="positive") * z_to_sys
                b = _num(raw, "b", p, kind="nonneg", default=0.0) / z_to_sys
            else:
                if length is None:
                    raise CaseError(f"{p}.length_km: missing (expected a positive number with per-km data)")
                if form is _LINE_PU_KM:
                    r = _num(raw, "r_per_km", p, kind="nonneg") * length * z_to_sys
                    x = _num(raw, "x_per_km", p, kind="positive") * length * z_to_sys
                    b = _num(raw, "b_per_km", p, kind="nonneg", default=0.0) * length / z_to_sys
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
    sgens = []
    sgen_names: set[str] = set()
    for i, raw in enumerate(_list(d, "static_generators", required=False)):
        p = f"static_generators[{i}]"
        raw = _obj(raw, p)
        _check_keys(raw, _SGEN_KEYS, p)
        sname = _str(raw, "name", p, default=f"sgen{i}")
        if sname in sgen_names:
            raise CaseError(f"{p}.name: duplicate static generator name {sname!r}")
        sgen_names.add(sname)
        sgens.append(StaticGenerator(bus_ref(raw, "bus", p), _num(raw, "mw", p), _num(raw, "mvar", p, default=0.0),
                                     sname))
    if not gens:
        raise CaseError("generators: expected at least one generator, got an empty list")

    src = copy.deepcopy(dict(d))
    src["name"] = case_name
    return Case(case_name, description, tuple(buses), tuple(branches), tuple(loads), tuple(shunts),
                tuple(gens), s_base, f_hz, _freeze(src), tuple(sgens))
