"""What the case schema gained for the import (another ``s_base``, the frequency, static
generators), the PSS/E ``.dyr`` mapping, ``torchmpc import``, and an imported case with a DFIG
in the ADM-MPC loop."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from envs.case import case_from_dict, load_case
from envs.errors import CaseError
from envs.io import DYR_MODELS, apply_dyr, import_case, parse_dyr, parse_matpower
from envs.network import shunt_vector
from envs.powerflow import solve_power_flow
from envs.system import Plant
from trainers.cli import main

DATA = Path(__file__).parent / "data"


def _rps_at_base(s_base: float) -> dict:
    """rps with its lines in pu on ``s_base`` (the same physical data)."""
    d = load_case("rps").to_dict()
    case = load_case("rps")
    d["s_base_mva"] = s_base
    for raw in d["branches"]:
        if raw["kind"] == "line":
            br = case.branch(raw["name"])
            for k in ("length_km", "r_ohm_per_km", "l_h_per_km", "c_f_per_km"):
                raw.pop(k, None)
            raw.update(r=br.r * s_base / 100, x=br.x * s_base / 100, b=br.b * 100 / s_base)
    return d


def test_a_case_on_another_base_has_the_same_power_flow():
    ref = solve_power_flow(load_case("rps"), tol=1e-12)
    case = case_from_dict(_rps_at_base(250.0))
    assert case.s_base == 250.0
    pf = solve_power_flow(case, tol=1e-12)
    np.testing.assert_allclose(pf.V, ref.V, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pf.p_gen_mw, ref.p_gen_mw, rtol=0, atol=1e-9)


def test_a_50_hz_case_converts_its_physical_lines_at_50_hz_and_the_plant_refuses_it():
    d = load_case("rps").to_dict()
    d["frequency_hz"] = 50
    case = case_from_dict(d)
    assert case.f_hz == 50.0
    ref = load_case("rps")
    assert case.line("L4").x == pytest.approx(ref.line("L4").x * 50 / 60, rel=1e-14)
    assert case.line("L4").b == pytest.approx(ref.line("L4").b * 50 / 60, rel=1e-14)
    solve_power_flow(case)  # the steady state holds at any frequency
    with pytest.raises(CaseError, match="frequency_hz 50: the plant's machine, converter and control models "
                                        "are written for 60 Hz"):
        Plant.from_case(case)


def test_a_static_generator_is_a_negative_load_in_the_power_flow_and_the_dynamic_network():
    base = load_case("rps").to_dict()
    with_sgen = {**base, "static_generators": [{"name": "PV", "bus": "G2", "mw": 50.0, "mvar": 10.0},
                                               {"name": "PV2", "bus": "B3-1", "mw": 30.0, "mvar": -5.0}]}
    as_load = {**base, "loads": base["loads"] + [{"name": "nPV", "bus": "G2", "mw": -50.0, "mvar": -10.0},
                                                 {"name": "nPV2", "bus": "B3-1", "mw": -30.0, "mvar": 5.0}]}
    a, b = case_from_dict(with_sgen), case_from_dict(as_load)
    assert [s.name for s in a.static_generators] == ["PV", "PV2"]
    pa, pb = solve_power_flow(a, tol=1e-12), solve_power_flow(b, tol=1e-12)
    np.testing.assert_allclose(pa.V, pb.V, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pa.S_gen, pb.S_gen, rtol=0, atol=1e-12)  # SG2 is not credited with PV
    np.testing.assert_allclose(shunt_vector(a, pa), shunt_vector(b, pb), rtol=0, atol=1e-12)
    assert not np.allclose(pa.V, solve_power_flow(load_case("rps"), tol=1e-12).V)


@pytest.mark.parametrize("raw, msg", [
    ({"bus": "B9", "mw": 1.0}, "static_generators[0].bus: unknown bus 'B9'"),
    ({"bus": "B1", "mw": "x"}, "static_generators[0].mw: expected a number"),
    ({"bus": "B1", "mw": 1.0, "pf": 0.9}, "static_generators[0].pf: unknown field"),
])
def test_a_bad_static_generator_names_its_field(raw, msg):
    with pytest.raises(CaseError, match=msg.replace("[", r"\[").replace("]", r"\]")):
        case_from_dict({**load_case("rps").to_dict(), "static_generators": [raw]})


# ---- PSS/E .dyr ------------------------------------------------------------------------------
def test_the_dyr_records_map_onto_the_blocks_by_name():
    case = import_case(DATA / "case9.m", dyr=DATA / "case9.dyr")
    g1, g2, g3 = case.generators
    assert (g1.control, g2.control, g3.control) == ("avr-pss", "avr", "avr-pss")
    p1 = g1.overrides("params")
    assert p1["model"] == "subtransient" and p1["xdpp"] == p1["xqpp"] == 0.05 and p1["tq0p"] == 0.31
    assert g1.overrides("exciter") == {"ka": 200.0, "tr": 0.02, "efd_min": -6.4, "efd_max": 7.0}
    # STAB1: K/T T T1/T3 T3 T2/T4 T4 HLIM = 20 10 1.0 0.05 1.0 3.0 0.2
    assert g1.overrides("pss") == {"kstab": 20.0, "tw": 10.0, "t1": 0.05, "t2": 0.05, "t3": 3.0, "t4": 3.0,
                                   "vs_max": 0.2}
    assert g2.overrides("governor") == {"r": 0.05, "tg": 0.3, "tt": 0.6, "p_max": 2.0, "p_min": 0.0}
    assert g2.overrides("params")["d"] == 0.5  # TGOV1's Dt
    assert g3.overrides("params") == {"model": "one-axis", "h": 3.01, "d": 0.0, "xd": 0.3, "xq": 0.3, "xdp": 0.3}
    assert g3.overrides("governor") is None  # no governor record: constant Pm
    plant = Plant.from_case(case)
    assert plant.sg_units[0].ep.ka == 200.0 and plant.sg_units[1].p.xdpp == 0.1


def test_a_generator_is_rated_at_mbase_with_dyr_data_and_to_carry_pmax_without():
    """case39 (MBASE 100, up to 1000 MW): without .dyr data the default machine is rated at PMAX,
    so the plant builds (its governor's valve holds the dispatch); with them, at MBASE."""
    case = import_case(DATA / "case39.m")
    assert case.generator("G39").mva == 1100 and case.generator("G30").mva == 1040
    plant = Plant.from_case(case)
    assert plant.n_gen == 10
    case9 = import_case(DATA / "case9.m", dyr=DATA / "case9.dyr")
    assert [g.mva for g in case9.generators] == [100, 100, 100]
    assert [g.mva for g in import_case(DATA / "case9.m").generators] == [250, 300, 270]


def test_stab1_is_our_pss_transfer_function():
    """STAB1's K s/(1+sT) (1+sT1)/(1+sT3) (1+sT2)/(1+sT4) at a few frequencies against the
    mapped PSSParams' own transfer function."""
    from envs.sg_controls import PSSParams, pss_transfer_function

    K, T, T1, T3, T2, T4 = 2.0, 10.0, 0.3, 0.05, 1.5, 3.0
    rec = parse_dyr(f"1 'STAB1' 1 {K / T} {T} {T1 / T3} {T3} {T2 / T4} {T4} 0.2 /")
    d = apply_dyr({"generators": [{"name": "G", "kind": "sg", "bus": "1", "control": "avr"}]},
                  parse_dyr("1 'GENCLS' 1 5 0 /") + rec)
    num, den = pss_transfer_function(PSSParams(**d["generators"][0]["pss"]))
    for w in (0.1, 1.0, 7.0):
        s = 1j * w
        want = K * s / (1 + s * T) * (1 + s * T1) / (1 + s * T3) * (1 + s * T2) / (1 + s * T4)
        assert np.polyval(num, s) / np.polyval(den, s) == pytest.approx(want, rel=1e-12)


def _gen_case() -> dict:
    return {"generators": [{"name": "G1", "kind": "sg", "bus": "1", "control": "avr-pss"}]}


@pytest.mark.parametrize("text, msg", [
    ("1 'GENSAE' 1 1 2 3 /", "unknown PSS/E model 'GENSAE' at bus 1 (the models the plant has: GENCLS, GENROU, "
                             "SEXS, STAB1, TGOV1)"),
    ("7 'GENCLS' 1 5 0 /", "GENCLS: bus 7 has no generator in the case"),
    ("1 'GENCLS' 1 5 /", "GENCLS: expected 2 CONs (H D), got 1"),
    ("1 'GENROU' 1 8 .03 .4 .05 6.5 0 1.8 1.7 .3 .55 .25 .2 0.1 0.3 /", "saturation S(1.0) = 0.1"),
    ("1 'GENCLS' 1 5 0 /\n1 'SEXS' 1 0.1 10 200 .02 -5 5 /", "SEXS at bus 1: TA/TB = 0.1"),
    ("1 'GENCLS' 1 5 0 /\n1 'TGOV1' 1 .05 .2 1.1 0 1.0 .5 0 /", "TGOV1 at bus 1: T2 = 1"),
    ("1 'GENCLS' 1 5 0 /\n1 'GENCLS' 2 5 0 /", "machine ids '1' and '2'"),
    ("1 'SEXS' 1 1 10 200 .02 -5 5 /", "SEXS without a machine model"),
    ("1 'GENCLS' 1 5 0", "record not terminated by '/'"),
])
def test_a_dyr_record_that_cannot_be_mapped_is_an_error_naming_it(text, msg):
    with pytest.raises(CaseError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        apply_dyr(_gen_case(), parse_dyr(text))


def test_genrou_saturation_is_dropped_only_when_asked():
    rec = parse_dyr("1 'GENROU' 1 8 .03 .4 .05 6.5 0 1.8 1.7 .3 .55 .25 .2 0.1 0.3 /")
    d = apply_dyr(_gen_case(), rec, ignore_saturation=True)
    assert d["generators"][0]["params"]["xd"] == 1.8 and set(DYR_MODELS) >= {"GENROU", "SEXS"}


def test_a_dyr_record_spans_lines_and_skips_what_follows_the_slash():
    recs = parse_dyr("1 'GENROU' 1 8 .03 .4 .05\n 6.5 0 1.8 1.7 .3 .55 .25 .2 0 0 / comment\n2 'GENCLS' '1' 3 0 /",
                     source="x.dyr")
    assert [(r.bus, r.model, r.machine_id, len(r.cons), r.where) for r in recs] == [
        (1, "GENROU", "1", 14, "x.dyr:1"), (2, "GENCLS", "1", 2, "x.dyr:3")]


# ---- torchmpc import ---------------------------------------------------------------------------
def test_torchmpc_import_writes_a_case_that_loads_and_solves(tmp_path, capsys):
    out = tmp_path / "case39.json"
    assert main(["import", str(DATA / "case39.m"), "--out", str(out)]) == 0
    case = load_case(out)
    assert case.name == "case39" and case.n_bus == 39 and case.n_gen == 10 and len(case.branches) == 46
    assert "39 buses" in capsys.readouterr().out
    gen = parse_matpower((DATA / "case39.m").read_text())["gen"]
    pf = solve_power_flow(case, tol=1e-12)
    assert gen[9, 0] == 39 and pf.vm[case.bus_index("39")] == pytest.approx(gen[9, 5], abs=1e-12)  # its set point
    assert main(["pflow", "--case", str(out)]) == 0


def test_the_imported_case39_runs_torchmpc_run(tmp_path, capsys):
    """``torchmpc import case39.m`` then ``torchmpc run cct`` on it (AVR+PSS on its machines, a
    bolted fault at bus 16): the study runs and brackets a clearing time by loss of synchronism."""
    out = tmp_path / "case39.json"
    assert main(["import", str(DATA / "case39.m"), "--out", str(out)]) == 0
    rc = main(["run", "cct", "--logdir", str(tmp_path / "runs"), "--set", f'runs=[["{out}","avr-pss"]]',
               "--set", 'bus="16"', "--set", "max_evaluations=3", "--set", "sensitivity_sg3_mw=null",
               "--set", "post_fault_window=2"])
    assert rc == 0
    (folder,) = (tmp_path / "runs" / "cct").iterdir()
    (res,) = json.loads((folder / "metrics.json").read_text())["results"]
    assert res["controller"] == "avr-pss" and len(res["evaluations"]) == 3
    assert any(e["reason"] == "loss of synchronism" for e in res["evaluations"])


@pytest.mark.parametrize("args, msg", [
    (["case39.raw"], "expected a MATPOWER case file ending in .m"),
    ([str(DATA / "case9.m"), "--dyr", str(DATA / "missing.dyr")], "cannot read the .dyr file"),
])
def test_torchmpc_import_bad_input_exits_2(tmp_path, capsys, args, msg):
    assert main(["import", *args, "--out", str(tmp_path / "c.json")]) == 2
    assert msg in capsys.readouterr().err and not (tmp_path / "c.json").exists()


@pytest.mark.slow
def test_an_imported_case_with_a_dfig_runs_the_adm_mpc_loop(tmp_path):
    """IEEE 9-bus from MATPOWER with its .dyr machines and a 33 MVA DFIG farm behind a unit
    transformer at bus 5: ``torchmpc run mppt --controller adm`` for 0.3 s."""
    d = import_case(DATA / "case9.m", dyr=DATA / "case9.dyr").to_dict()
    d["buses"].append({"name": "W", "kv": 0.575, "type": "PQ"})
    d["branches"].append({"name": "TW", "kind": "transformer", "from": "W", "to": "5", "mva_of": "WF",
                          "r": 0.0028, "x": 0.083})
    d["generators"].append({"name": "WF", "kind": "dfig", "bus": "W", "n_turbines": 20, "control": "pi",
                            "dispatch": {"p_pu": 0.5, "q_mode": "pf", "pf": 1.0}})
    path = tmp_path / "case9-wind.json"
    path.write_text(json.dumps(d))
    rc = main(["run", "mppt", "--controller", "adm", "--case", str(path), "--duration", "0.3", "--logdir",
               str(tmp_path), "--set", "tuning.seconds=0.2", "--set", "run.log_every=5", "--set",
               "run.figures=false", "--no-progress"])
    assert rc == 0
    (run,) = (tmp_path / "mppt").glob("*_adm_s0*")
    m = json.loads((run / "metrics.json").read_text())
    assert m["steps"] == 30 and not m["terminated"]
    assert m["duration_s"] == pytest.approx(0.3) and math.isfinite(m["p_rmse"]) and m["p_rmse"] < 0.01
