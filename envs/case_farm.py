"""The generated ``rps-farm`` case: ``rps`` with its aggregated farm split into DFIG units
(:func:`make_farm_case`), and the paper's T1 transformer data it uses.
"""
from __future__ import annotations

import copy
import json
import math

from envs.constants import F_NOMINAL, S_BASE
from envs.errors import CaseError

from envs.case_model import CASES_DIR, TURBINE_MVA
from envs.case_schema import _is_number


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
