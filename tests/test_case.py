"""Case loading and validation: built-ins, unit conversions, farm scaling, typed errors."""
import json
import math

import pytest

from envs.case import (TURBINE_MVA, Case, case_from_dict, list_cases, load_case, make_farm_case)
from envs.errors import CaseError, UnknownNameError

W = 2 * math.pi * 60
ZB230 = 230.0**2 / 100.0


def rps_dict():
    return load_case("rps").to_dict()


def test_builtins_load_and_list():
    assert set(list_cases()) == {"rps", "cps", "rps-t1", "rps-sg2w", "rps-t1-sg2w", "cps-sg2w", "kundur-2area",
                                 "rps-farm"}
    for name in list_cases():
        case = load_case(name)
        assert isinstance(case, Case) and case.name == name


def test_generator_order_is_file_order():
    raw = json.loads(open(load_case.__globals__["CASES_DIR"] / "rps.json").read())
    case = load_case("rps")
    assert case.generator_names == tuple(g["name"] for g in raw["generators"])
    assert case.gen_bus_idx == tuple(case.bus_index(g["bus"]) for g in raw["generators"])
    assert [case.generators[i].kind for i in case.dfig_idx] == ["dfig"]


def test_rps_has_the_papers_lines_and_the_cct_bus():
    case = load_case("rps")
    assert set(case.line_names) == {"L1-1", "L1-2", "L2", "L3-1", "L3-2", "L4"}
    case.bus_index("B3-1")
    lengths = {br.name: br.length_km for br in case.branches if br.is_line}
    assert lengths == {"L1-1": 10, "L1-2": 10, "L2": 3, "L3-1": 50, "L3-2": 50, "L4": 20}


def test_physical_line_data_converted_per_unit():
    # hand conversion of the paper's 0.053 ohm/km, 1.4 mH/km, 11.33 nF/km on 100 MVA / 230 kV
    br = load_case("rps").line("L3-1")
    assert br.r == pytest.approx(0.053 * 50 / ZB230, rel=1e-12)
    assert br.x == pytest.approx(W * 1.4e-3 * 50 / ZB230, rel=1e-12)
    assert br.b == pytest.approx(W * 11.33e-9 * 50 * ZB230, rel=1e-12)
    # and the table of reference-data.md section 2 (3 significant digits)
    assert (round(br.r, 5), round(br.x, 5), round(br.b, 4)) == (0.00501, 0.04989, 0.1130)


def test_three_line_forms_agree():
    d = rps_dict()
    br = load_case("rps").line("L4")
    d["branches"] = [b for b in d["branches"] if b["name"] != "L4"] + [
        {"name": "L4", "kind": "line", "from": "B4", "to": "B3-1", "length_km": 20,
         "r_per_km": br.r / 20, "x_per_km": br.x / 20, "b_per_km": br.b / 20}]
    a = load_case(d).line("L4")
    d["branches"][-1] = {"name": "L4", "kind": "line", "from": "B4", "to": "B3-1",
                         "r": br.r, "x": br.x, "b": br.b}
    b = load_case(d).line("L4")
    for k in ("r", "x", "b"):
        assert getattr(a, k) == pytest.approx(getattr(br, k), rel=1e-12)
        assert getattr(b, k) == pytest.approx(getattr(br, k), rel=1e-12)


def test_transformer_converted_from_own_rating():
    case = load_case("rps")
    t2 = case.branch("T2")
    # paper: L1 = 0.024 H at 230 kV -> 0.0171 pu on 100 MVA
    assert t2.x == pytest.approx(W * 0.024 / ZB230, rel=1e-3)
    assert t2.x == pytest.approx(0.1539 * 100 / 900, rel=1e-12)
    # paper's T1: 3.674 ohm + 0.292 H (230 kV side), 6.89e-5 ohm + 5.482e-6 H (575 V side)
    t1 = case.branch("T1")
    wf = case.generator("WF")
    x_own_ref = (W * 0.292 / ZB230 + W * 5.482e-6 / (0.575**2 / 100)) / 10.0  # on 10 MVA
    assert t1.x * t1.mva / 100 == pytest.approx(x_own_ref, rel=1e-9)
    assert t1.mva == pytest.approx(wf.mva)


@pytest.mark.parametrize("n", [60, 150, 420])
def test_farm_size_scales_rating_dispatch_and_t1(n):
    base = load_case("rps")
    case = load_case("rps", n_turbines=n)
    wf, wf0 = case.generator("WF"), base.generator("WF")
    assert wf.n_turbines == n and wf.mva == pytest.approx(n * TURBINE_MVA)
    assert wf.p_mw == pytest.approx(wf0.p_own_pu * n * TURBINE_MVA)
    t1, t10 = case.branch("T1"), base.branch("T1")
    # per unit on its own rating unchanged; on the system base inversely proportional to the size
    assert t1.x * t1.mva == pytest.approx(t10.x * t10.mva, rel=1e-12)
    assert t1.x == pytest.approx(t10.x * wf0.n_turbines / n, rel=1e-12)
    assert t1.mva == pytest.approx(wf.mva)


def test_replace_generator():
    case = load_case("rps")
    c2 = case.replace_generator("WF", p_mw=123.0)
    assert c2.generator("WF").p_mw == 123.0 and case.generator("WF").p_mw != 123.0
    c3 = case.replace_generator("WF", n_turbines=100)
    assert c3.branch("T1").mva == pytest.approx(100 * TURBINE_MVA)
    c4 = case.replace_generator("SG2", v_pu=1.02, params={"H": 5.0})
    assert c4.generator("SG2").v_pu == 1.02 and c4.generator("SG2").params["H"] == 5.0
    with pytest.raises(UnknownNameError, match="SG1, SG2, WF"):
        case.replace_generator("nope", p_mw=1.0)


def test_cps_replaces_the_farm_by_a_copy_of_sg2():
    cps, rps = load_case("cps"), load_case("rps")
    assert [g.kind for g in cps.generators] == ["sg", "sg", "sg"]
    sg2, sg3 = cps.generator("SG2"), cps.generator("SG3")
    assert (sg3.mva, dict(sg3.params), sg3.control) == (sg2.mva, dict(sg2.params), sg2.control)
    assert sg3.p_mw == pytest.approx(rps.generator("WF").p_mw)
    assert cps.line_names == rps.line_names


def test_json_file_roundtrip(tmp_path):
    case = load_case("rps")
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(case.to_dict()))
    again = load_case(path)
    assert again.buses == case.buses and again.branches == case.branches
    assert again.generators == case.generators and again.loads == case.loads


def test_rps_farm_sizes_and_one_bus_per_dfig():
    for n in (1, 3, 20, 50):
        case = load_case("rps-farm", n_dfig=n)
        dfigs = [case.generators[i] for i in case.dfig_idx]
        assert len(dfigs) == n
        assert len({g.bus for g in dfigs}) == n
        assert sum(g.mva for g in dfigs) == pytest.approx(load_case("rps").generator("WF").mva)
    lit = load_case("rps-farm", n_dfig=20, turbines_per_dfig=1)
    assert all(lit.generators[i].mva == pytest.approx(TURBINE_MVA) for i in lit.dfig_idx)
    with pytest.raises(CaseError, match="n_dfig"):
        make_farm_case(0)
    with pytest.raises(TypeError, match="n_dfigs"):
        load_case("rps-farm", n_dfigs=3)


# ---- errors ---------------------------------------------------------------------------------
def test_unknown_case_name_lists_builtins():
    with pytest.raises(UnknownNameError) as exc:
        load_case("ieee14")
    assert all(n in str(exc.value) for n in ("rps", "cps", "rps-farm"))


def _bad(mutate):
    d = rps_dict()
    mutate(d)
    with pytest.raises(CaseError) as exc:
        case_from_dict(d)
    return str(exc.value)


def _branch(d, name):
    return next(b for b in d["branches"] if b["name"] == name)


def test_negative_reactance_names_the_field():
    d = rps_dict()
    i = next(k for k, b in enumerate(d["branches"]) if b["name"] == "L1-1")
    d["branches"][i] = {"name": "L1-1", "kind": "line", "from": "B1", "to": "B3-2",
                        "r": 0.001, "x": -0.1, "b": 0.02}
    with pytest.raises(CaseError) as exc:
        case_from_dict(d)
    assert str(exc.value) == f"branches[{i}].x: expected a positive number, got -0.1"


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["loads"][0].update(bus="B9"), "loads[0].bus: unknown bus 'B9'"),
    (lambda d: d["branches"][0].update(to="nowhere"), "branches[0].to: unknown bus 'nowhere'"),
    (lambda d: d["buses"][1].update(kv=0), "buses[1].kv: expected a positive number"),
    (lambda d: d["buses"][1].update(type="PX"), "buses[1].type: expected one of slack, PV, PQ"),
    (lambda d: d["buses"][1].pop("name"), "buses[1].name: missing"),
    (lambda d: d["generators"][0].update(kind="pv"), "generators[0].kind: expected one of sg, dfig"),
    (lambda d: d["generators"][1]["dispatch"].update(p_mw="lots"), "generators[1].dispatch.p_mw: expected a number"),
    (lambda d: d["generators"][1]["dispatch"].pop("v_pu"), "generators[1].dispatch.v_pu: missing"),
    (lambda d: d["generators"][2]["dispatch"].update(pf=1.5), "generators[2].dispatch.pf"),
    (lambda d: d["generators"][0].update(bus="B1"), "generators[0].bus"),
    (lambda d: d["loads"][1].update(mw=float("nan")), "loads[1].mw: expected a number"),
    (lambda d: _branch(d, "L2").update(length_km=-3), "length_km: expected a positive number"),
    (lambda d: _branch(d, "L2").update(to="G2"), "a line joins buses of equal kV"),
    (lambda d: _branch(d, "T1").update(mva_of="WTX"), "mva_of: unknown generator 'WTX'"),
    (lambda d: _branch(d, "T2").update(mva=-900), "mva: expected a positive number"),
    (lambda d: d["buses"][0].update(type="PV"), "expected exactly one slack bus, got 0"),
    (lambda d: d["branches"][0].update(colour="red"), "branches[0].colour: unknown field"),
    (lambda d: d.update(buses={}), "buses: expected a list"),
    (lambda d: d["loads"][0].update(name=3), "loads[0].name: expected a non-empty string"),
    (lambda d: d["generators"][2]["dispatch"].update(p_mw=300), "generators[2].dispatch.p_pu: give p_mw or p_pu"),
    (lambda d: d["generators"][0]["params"].update(H="big") if "params" in d["generators"][0]
     else d["generators"][0].update(params={"H": "big"}), "generators[0].params.H: expected a number"),
])
def test_bad_fields_raise_case_error_naming_them(mutate, field):
    assert field in _bad(mutate)


def test_pf_mode_on_pv_bus_rejected():
    msg = _bad(lambda d: d["buses"][2].update(type="PV"))
    assert "generators[2].bus" in msg and "expected PQ" in msg


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(CaseError, match="cannot read"):
        load_case(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(CaseError, match="not valid JSON"):
        load_case(bad)


def test_unknown_override_and_lookup_errors():
    with pytest.raises(TypeError, match="n_turbine"):
        load_case("rps", n_turbine=3)
    case = load_case("rps")
    with pytest.raises(UnknownNameError, match="L3-1"):
        case.line("L9")
    with pytest.raises(UnknownNameError, match="B3-1"):
        case.bus_index("B9")


def test_default_farm_dispatch_is_the_mppt_power_at_slip_minus_0_1():
    """rps.json documents its farm dispatch as the tracking characteristic at omega_r = 1.1."""
    turbine = pytest.importorskip("envs.turbine")
    wf = load_case("rps").generator("WF")
    assert wf.p_own_pu == pytest.approx(turbine.mppt_power(1.1), rel=1e-9)
    assert load_case("cps").generator("SG3").p_mw == pytest.approx(wf.p_mw, rel=1e-12)


def test_load_case_accepts_a_case():
    case = load_case("rps")
    assert load_case(case) is case
    assert load_case(case, n_turbines=100).generator("WF").n_turbines == 100
