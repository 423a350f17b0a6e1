"""pandapower networks to and from the case schema (steady state).

:func:`case_dict_from_pandapower` converts a network through pandapower's own PYPOWER export
(``pandapower.converter.pypower.to_ppc``: lines, two- and three-winding transformers with their
taps, switches, loads, shunts, ``gen`` and ``ext_grid``, per unit on ``net.sn_mva``) and
:func:`envs.io.matpower.case_dict_from_ppc`, then writes each in-service ``sgen`` as a static
generator (``p_mw``, ``q_mvar`` times ``scaling``). ``s_base_mva`` is ``net.sn_mva``,
``frequency_hz`` is ``net.f_hz``. Bus names are ``net.bus.name`` when those are distinct and
set, the bus index otherwise (a star bus of a three-winding transformer: ``star<row>``).

Not representable, a :class:`envs.errors.CaseError` that names the element: voltage-dependent
loads (``const_z_*_percent``, ``const_i_*_percent`` not 0), an asymmetric ``impedance`` or one with
shunt parts (a symmetric one is a line, or a transformer at ratio 1 between voltage levels),
in-service ``ward``, ``xward``, ``dcline``, ``svc``, ``tcsc``, ``ssc`` and ``vsc`` elements, a
transformer phase shift
(``phase_shift="ignore"`` drops the shifts instead, as pandapower's
``calculate_voltage_angles=False`` does: exact for the magnitudes and flows when no shifter
lies on a loop; the angles behind a shifter then differ by its shift).

:func:`case_to_ppc` writes a :class:`envs.case_model.Case` as a PYPOWER case dict (pu on the
case's ``s_base``; a DFIG in ``q_mode: "pf"`` and a static generator are generators at a PQ
bus); :func:`to_pandapower` makes a pandapower network of it with
``pandapower.converter.pypower.from_ppc`` (a PQ-bus generator becomes an ``sgen``, a transformer
at ratio 1 between voltage levels an ``impedance``, one at ratio 1 within a level a ``line``),
bus names and frequency set. Its power flow (``pandapower.runpp``) equals :func:`envs.powerflow.solve_power_flow`.
"""
from __future__ import annotations

import copy
from typing import Any, Iterable

import numpy as np

from envs.errors import CaseError
from envs.io.matpower import case_dict_from_ppc

__all__ = ["case_dict_from_pandapower", "case_to_ppc", "to_pandapower"]

_UNSUPPORTED = ("ward", "xward", "dcline", "svc", "tcsc", "ssc", "vsc")


def _require_pandapower():
    try:
        import pandapower  # noqa: F401
    except ImportError:
        raise ImportError("pandapower is not installed: pip install 'torchmpc[import]' (or pandapower)") from None
    return pandapower


def case_dict_from_pandapower(net: Any, *, name: str | None = None, phase_shift: str = "error",
                              rated_at_mbase: "Iterable[str]" = ()) -> dict:
    """The case dictionary of pandapower network ``net`` (see the module docstring).

    Parameters
    ----------
    net : pandapower.pandapowerNet
    name : str, optional
        Case name (default ``net.name`` or ``"pandapower"``).
    phase_shift : str
        ``"error"`` (default): a transformer phase shift is a :class:`CaseError`; ``"ignore"``:
        the shifts are dropped.
    rated_at_mbase : iterable of str
        As :func:`envs.io.matpower.case_dict_from_ppc` (a ``gen``'s ``sn_mva`` is its MBASE).
    """
    _require_pandapower()
    from pandapower.converter.pypower.to_ppc import to_ppc

    if phase_shift not in ("error", "ignore"):
        raise ValueError(f"phase_shift: expected 'error' or 'ignore', got {phase_shift!r}")
    if not hasattr(net, "bus") or not hasattr(net, "sn_mva"):
        raise TypeError(f"expected a pandapower network, got {type(net).__name__}")
    for table in _UNSUPPORTED:
        df = net.get(table) if hasattr(net, "get") else None
        if df is not None and len(df) and bool(np.any(df["in_service"].values)):
            raise CaseError(f"net.{table}: in-service {table} elements are not representable in the case schema")
    imp = net.get("impedance") if hasattr(net, "get") else None
    if imp is not None and len(imp):
        for i in imp.index[imp["in_service"].values]:
            asym = [(a, b) for a, b in (("rft_pu", "rtf_pu"), ("xft_pu", "xtf_pu"), ("gf_pu", "gt_pu"),
                                        ("bf_pu", "bt_pu")) if a in imp and imp.at[i, a] != imp.at[i, b]]
            shunt = [c for c in ("gf_pu", "bf_pu") if c in imp and imp.at[i, c] != 0]
            if asym or shunt:
                what = f"{asym[0][0]} != {asym[0][1]}" if asym else f"{shunt[0]} = {imp.at[i, shunt[0]]:g}"
                raise CaseError(f"net.impedance[{i}]: {what}: the case schema's series branches are symmetric "
                                "and without shunt parts")
    for col in ("const_z_p_percent", "const_z_q_percent", "const_i_p_percent", "const_i_q_percent",
                "const_z_percent", "const_i_percent"):
        if col in net.load and len(net.load):
            bad = net.load.index[(net.load[col].fillna(0).values != 0) & net.load["in_service"].values]
            if len(bad):
                raise CaseError(f"net.load[{bad[0]}].{col}: {net.load.at[bad[0], col]:g}: the case's loads are "
                                "constant power in the power flow (expected 0)")
    work = copy.deepcopy(net)
    work.sgen["in_service"] = False  # written as static generators below
    ppc = to_ppc(work, init="flat", calculate_voltage_angles=phase_shift == "error")
    lookup = work._pd2ppc_lookups["bus"]
    names_pp = net.bus["name"]
    use_names = bool(names_pp.notna().all()) and names_pp.astype(str).is_unique
    row_name: dict[int, str] = {}
    for b in net.bus.index:  # the first pandapower bus of a fused group names the row
        row = int(lookup[b])
        row_name.setdefault(row, str(names_pp.at[b]) if use_names else str(b))
    n_rows = ppc["bus"].shape[0]
    ppc["bus_name"] = [row_name.get(r, f"star{r}") for r in range(n_rows)]
    if len(set(ppc["bus_name"])) != n_rows:
        raise CaseError(f"net.bus.name: a bus is named like a three-winding transformer's star bus "
                        f"(star<row>): {sorted(set(ppc['bus_name']) & set(row_name.values()))}")
    case_name = name if name is not None else (net.name if isinstance(getattr(net, "name", None), str)
                                               and net.name else "pandapower")
    d = case_dict_from_ppc(ppc, name=case_name, f_hz=float(net.f_hz), source="pandapower network",
                           rated_at_mbase=rated_at_mbase)
    sgens = d.setdefault("static_generators", [])
    for i in net.sgen.index:
        if not bool(net.sgen.at[i, "in_service"]):
            continue
        s = float(net.sgen.at[i, "scaling"]) if "scaling" in net.sgen else 1.0
        sname = net.sgen.at[i, "name"]
        sgens.append({"name": str(sname) if isinstance(sname, str) and sname else f"sgen{i}",
                      "bus": ppc["bus_name"][int(lookup[net.sgen.at[i, "bus"]])],
                      "mw": float(net.sgen.at[i, "p_mw"]) * s, "mvar": float(net.sgen.at[i, "q_mvar"]) * s})
    seen: dict[str, int] = {}
    for sg in sgens:  # names must be distinct
        seen[sg["name"]] = seen.get(sg["name"], 0) + 1
        if seen[sg["name"]] > 1:
            sg["name"] = f"{sg['name']}#{seen[sg['name']]}"
    if not sgens:
        del d["static_generators"]
    return d


def case_to_ppc(case) -> dict:
    """The PYPOWER case dict of ``case`` (version 2, ``baseMVA`` = ``case.s_base``; bus numbers
    1..n in case order, ``bus_name`` the case's names). PYPOWER's ``runpf`` and pandapower's
    ``from_ppc`` read it."""
    from envs.constants import S_BASE

    base = case.s_base
    k = base / S_BASE  # pu on S_BASE -> pu on base: z * k, b / k
    n = case.n_bus
    bus = np.zeros((n, 13))
    bus[:, 0] = np.arange(1, n + 1)
    bus[:, 1] = [{"slack": 3, "PV": 2, "PQ": 1}[b.type] for b in case.buses]
    bus[:, 6] = 1
    bus[:, 7] = 1.0
    bus[:, 9] = [b.kv for b in case.buses]
    bus[:, 10] = 1
    bus[:, 11], bus[:, 12] = 2.0, 0.0
    for ld in case.loads:
        i = case.bus_index(ld.bus)
        bus[i, 2] += ld.mw
        bus[i, 3] += ld.mvar
    for sh in case.shunts:
        i = case.bus_index(sh.bus)
        bus[i, 4] += sh.mw
        bus[i, 5] += sh.mvar
    gens = []
    for g in case.generators:
        i = case.bus_index(g.bus)
        if g.q_mode == "pf":
            gens.append([i + 1, g.p_mw, g.q_pf_pu * S_BASE, 0, 0, 1.0, g.mva, 1, 1e9, -1e9])
        else:
            qmax = g.q_max_mvar if g.q_max_mvar is not None else 1e9
            qmin = g.q_min_mvar if g.q_min_mvar is not None else -1e9
            gens.append([i + 1, g.p_mw, 0.0, qmax, qmin, g.v_pu, g.mva, 1, 1e9, -1e9])
            bus[i, 7] = g.v_pu
    for sg in case.static_generators:
        gens.append([case.bus_index(sg.bus) + 1, sg.mw, sg.mvar, 0, 0, 1.0, base, 1, 1e9, -1e9])
    branch = np.zeros((len(case.branches), 13))
    for j, br in enumerate(case.branches):
        branch[j, :5] = [case.bus_index(br.from_bus) + 1, case.bus_index(br.to_bus) + 1, br.r * k, br.x * k, br.b / k]
        branch[j, 8] = 0.0 if br.is_line else br.ratio
        branch[j, 10] = 1
        branch[j, 11], branch[j, 12] = -360, 360
    return {"version": "2", "baseMVA": float(base), "bus": bus, "gen": np.array(gens, dtype=float).reshape(-1, 10),
            "branch": branch, "bus_name": list(case.bus_names)}


def to_pandapower(case) -> Any:
    """A pandapower network of ``case`` for the power flow (``pandapower.runpp(net)``): buses
    named as in the case, ``sn_mva`` = ``case.s_base``, ``f_hz`` = ``case.f_hz``; generators at
    PV and slack buses as ``gen`` and ``ext_grid``, a DFIG in ``q_mode: "pf"`` and the static
    generators as ``sgen``. The case's dynamic blocks are not exported."""
    _require_pandapower()
    from pandapower.converter.pypower.from_ppc import from_ppc

    from envs.case import load_case

    case = load_case(case)
    ppc = case_to_ppc(case)
    net = from_ppc(ppc, f_hz=case.f_hz, check_costs=False)
    net.bus["name"] = list(case.bus_names)
    net.name = case.name
    return net
