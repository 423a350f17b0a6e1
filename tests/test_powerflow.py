"""Newton power flow: mismatch of the built-ins recomputed independently, closed-form small
systems, non-convergence, the command line."""
import json
import math

import numpy as np
import pytest

from envs.case import case_from_dict, load_case
from envs.errors import CaseError, PowerFlowError
from envs.powerflow import solve_power_flow
from trainers.cli import main


def independent_ybus(case):
    """Y = A^T diag(y) A + shunts, from the incidence matrix (no code shared with envs.network);
    our cases have nominal ratios only, which this construction assumes (checked)."""
    n, m = case.n_bus, len(case.branches)
    A = np.zeros((m, n))
    y = np.zeros(m, dtype=complex)
    sh = np.zeros(n, dtype=complex)
    for k, br in enumerate(case.branches):
        assert br.ratio == 1.0
        i, j = case.bus_index(br.from_bus), case.bus_index(br.to_bus)
        A[k, i], A[k, j] = 1.0, -1.0
        y[k] = 1.0 / complex(br.r, br.x)
        sh[i] += 0.5j * br.b
        sh[j] += 0.5j * br.b
    for s in case.shunts:
        sh[case.bus_index(s.bus)] += complex(s.mw, s.mvar) / 100.0
    return A.T @ np.diag(y) @ A + np.diag(sh)


def specified_injections(case):
    P = np.zeros(case.n_bus)
    Q = np.zeros(case.n_bus)
    for ld in case.loads:
        k = case.bus_index(ld.bus)
        P[k] -= ld.mw / 100.0
        Q[k] -= ld.mvar / 100.0
    for g in case.generators:
        k = case.bus_index(g.bus)
        P[k] += g.p_mw / 100.0
        if g.q_mode == "pf":
            Q[k] += g.p_mw / 100.0 * math.tan(math.acos(abs(g.pf))) * np.sign(g.pf)
    return P, Q


@pytest.mark.parametrize("name, kw", [("rps", {}), ("cps", {}), ("rps-farm", {}),
                                      ("rps-farm", {"n_dfig": 3}), ("rps", {"n_turbines": 150})])
def test_mismatch_of_builtin_cases_recomputed_independently(name, kw):
    case = load_case(name, **kw)
    pf = solve_power_flow(case)
    S = pf.V * np.conj(independent_ybus(case) @ pf.V)
    P, Q = specified_injections(case)
    types = np.array([b.type for b in case.buses])
    assert np.max(np.abs(S.real - P)[types != "slack"]) < 1e-9
    assert np.max(np.abs(S.imag - Q)[types == "PQ"]) < 1e-9
    for g in case.generators:
        if g.q_mode == "voltage":
            assert abs(pf.V[case.bus_index(g.bus)]) == pytest.approx(g.v_pu, abs=1e-12)
    assert np.angle(pf.V[[b.type for b in case.buses].index("slack")]) == 0.0
    # generator output = injection + local load at its bus, for every generator
    for i, g in enumerate(case.generators):
        k = case.bus_index(g.bus)
        load = sum(complex(ld.mw, ld.mvar) / 100 for ld in case.loads if ld.bus == g.bus)
        assert pf.S_gen[i] == pytest.approx(S[k] + load, abs=1e-9)


def test_energy_balance_and_branch_flows():
    case = load_case("rps")
    pf = solve_power_flow(case)
    total_load = sum(complex(ld.mw, ld.mvar) for ld in case.loads) / 100
    total_shunt = sum(abs(pf.V[case.bus_index(s.bus)]) ** 2 * complex(s.mw, -s.mvar) for s in case.shunts) / 100
    # generation = load + shunt consumption + branch losses (from independent branch currents)
    assert np.sum(pf.S_gen) == pytest.approx(total_load + total_shunt + pf.losses, abs=1e-9)
    for br in case.branches:
        Vf, Vt = pf.V[case.bus_index(br.from_bus)], pf.V[case.bus_index(br.to_bus)]
        I_series = (Vf - Vt) / complex(br.r, br.x)
        s_from = Vf * np.conj(I_series + 0.5j * br.b * Vf)
        assert pf.flow(br.name)[0] == pytest.approx(s_from, abs=1e-12)


def test_default_operating_point_is_physically_reasonable():
    pf = solve_power_flow(load_case("rps"))
    assert np.all((pf.vm > 0.95) & (pf.vm < 1.05))
    p = dict(zip(pf.case.generator_names, pf.p_gen_mw))
    share = p["WF"] / sum(p.values())
    assert 0.18 < share < 0.34
    for name in ("L3-1", "L3-2"):  # the 50 km corridor carries a sensible share
        assert 50 < abs(pf.flow(name)[0].real * 100) < 400
    for name in ("L1-1", "L1-2"):
        assert 100 < abs(pf.flow(name)[0].real * 100) < 600
    assert 0 < pf.losses_mw < 0.02 * sum(p.values())


def two_bus(z, load=None, pv=None, v1=1.0):
    buses = [{"name": "S", "kv": 230, "type": "slack"}, {"name": "R", "kv": 230, "type": "PV" if pv else "PQ"}]
    gens = [{"name": "G", "kind": "sg", "bus": "S", "mva": 1000, "dispatch": {"p_mw": 0, "v_pu": v1}}]
    if pv:
        gens.append({"name": "H", "kind": "sg", "bus": "R", "mva": 1000,
                     "dispatch": {"p_mw": pv[0] * 100, "v_pu": pv[1]}})
    return case_from_dict({"name": "two-bus", "buses": buses,
                           "branches": [{"name": "L", "kind": "line", "from": "S", "to": "R",
                                         "r": z.real, "x": z.imag, "b": 0.0}],
                           "loads": [] if load is None else [{"bus": "R", "mw": load.real * 100, "mvar": load.imag * 100}],
                           "generators": gens})


@pytest.mark.parametrize("z, s", [(0.02 + 0.2j, 1.5 + 0.5j), (0.0 + 0.1j, 3.0 - 0.4j), (0.05 + 0.1j, 0.8 + 0.6j)])
def test_two_bus_pq_closed_form(z, s):
    """Receiving-end voltage of a load P + jQ fed through R + jX from 1 pu:
    V^4 + (2(PR + QX) - V1^2) V^2 + (P^2 + Q^2)(R^2 + X^2) = 0 (the upper root)."""
    pf = solve_power_flow(two_bus(z, load=s))
    P, Q, R, X = s.real, s.imag, z.real, z.imag
    bq = 2 * (P * R + Q * X) - 1.0
    v2 = math.sqrt((-bq + math.sqrt(bq * bq - 4 * (P * P + Q * Q) * (R * R + X * X))) / 2)
    assert abs(pf.V[1]) == pytest.approx(v2, rel=1e-10)
    # V1 = V2 + Z conj(S/V2) with V2 on the real axis gives the angle of V1 ahead of V2
    v1_rel = v2 + z * np.conj(s / v2)
    assert np.angle(pf.V[0]) - np.angle(pf.V[1]) == pytest.approx(np.angle(v1_rel), abs=1e-10)
    i2 = abs(s) / v2
    assert pf.S_gen[0].real == pytest.approx(P + i2 * i2 * R, abs=1e-10)
    assert pf.S_gen[0].imag == pytest.approx(Q + i2 * i2 * X, abs=1e-10)


def test_two_bus_pv_closed_form():
    """Lossless PV bus: P = V1 V2 sin(d) / X, Q2 = (V2^2 - V1 V2 cos d) / X."""
    X, P, V1, V2 = 0.25, 2.0, 1.02, 0.98
    pf = solve_power_flow(two_bus(complex(0, X), pv=(P, V2), v1=V1))
    d = math.asin(P * X / (V1 * V2))
    assert np.angle(pf.V[1]) == pytest.approx(d, abs=1e-12)
    assert pf.S_gen[1].imag == pytest.approx((V2 * V2 - V1 * V2 * math.cos(d)) / X, abs=1e-10)
    assert pf.S_gen[0].real == pytest.approx(-P, abs=1e-10)


def test_overloaded_case_raises_power_flow_error():
    d = load_case("rps").to_dict()
    for ld in d["loads"]:
        ld["mw"] *= 8
    with pytest.raises(PowerFlowError, match=r"did not converge in \d+ iterations|diverged|singular") as exc:
        solve_power_flow(case_from_dict(d))
    assert "mismatch" in str(exc.value)
    with pytest.raises(PowerFlowError, match="did not converge in 1 iterations"):
        solve_power_flow(load_case("rps"), max_iter=1)


def test_cli_prints_tables_and_writes_json(tmp_path, capsys):
    out = tmp_path / "pf.json"
    assert main(["pflow", "--case", "rps", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "B3-1" in text and "WF" in text and "|V| pu" in text
    d = json.loads(out.read_text())
    pf = solve_power_flow(load_case("rps"))
    assert [b["vm_pu"] for b in d["buses"]] == pytest.approx(list(pf.vm), abs=1e-12)
    assert [g["p_mw"] for g in d["generators"]] == pytest.approx(list(pf.p_gen_mw), abs=1e-9)


@pytest.mark.parametrize("arg, msg", [("ieee14", "unknown case"), ("nowhere/x.json", "cannot read")])
def test_cli_bad_case_exits_2_without_traceback(arg, msg, capsys):
    assert main(["pflow", "--case", arg]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err


def test_cli_non_convergence_exits_1(tmp_path, capsys):
    d = load_case("rps").to_dict()
    for ld in d["loads"]:
        ld["mw"] *= 8
    path = tmp_path / "heavy.json"
    path.write_text(json.dumps(d))
    assert main(["pflow", "--case", str(path)]) == 1
    assert "power flow" in capsys.readouterr().err


def test_reactive_limit_switches_pv_to_pq_closed_form():
    """A PV generator that would need more Q than q_max is held at q_max; its bus voltage then
    solves the PQ closed form with the generator as a negative load -(P + j q_max)."""
    X, P, V1, V2, qmax = 0.25, 2.0, 1.0, 1.08, 30.0
    case = two_bus(complex(0.01, X), pv=(P, V2), v1=V1)
    free = solve_power_flow(case)
    assert free.q_gen_mvar[1] > qmax  # the limit binds
    d = case.to_dict()
    d["generators"][1]["dispatch"]["q_max_mvar"] = qmax
    lim_case = case_from_dict(d)
    assert solve_power_flow(lim_case).q_gen_mvar[1] == pytest.approx(free.q_gen_mvar[1])  # off by default
    pf = solve_power_flow(lim_case, enforce_q_limits=True)
    assert pf.q_limited == ("H",)
    assert pf.q_gen_mvar[1] == pytest.approx(qmax, abs=1e-8)
    s = -complex(P, qmax / 100)
    R = 0.01
    bq = 2 * (s.real * R + s.imag * X) - V1 * V1
    v2 = math.sqrt((-bq + math.sqrt(bq * bq - 4 * abs(s) ** 2 * (R * R + X * X))) / 2)
    assert abs(pf.V[1]) == pytest.approx(v2, rel=1e-10) and abs(pf.V[1]) < V2
    d["generators"][1]["dispatch"]["q_min_mvar"] = 40.0
    with pytest.raises(CaseError, match="q_max_mvar"):
        case_from_dict(d)


@pytest.mark.parametrize("pf_value", [0.95, -0.9])
def test_dfig_power_factor_mode(pf_value):
    case = load_case("rps").replace_generator("WF", pf=pf_value)
    pf = solve_power_flow(case)
    p, q = pf.p_gen[2], pf.q_gen[2]
    assert p == pytest.approx(case.generator("WF").p_mw / 100, abs=1e-10)
    assert p / math.hypot(p, q) == pytest.approx(abs(pf_value), abs=1e-10)
    assert np.sign(q) == np.sign(pf_value)


def test_dfig_voltage_mode_on_a_pv_bus():
    case = load_case("rps").replace_generator("WF", q_mode="voltage", v_pu=1.0)
    assert case.bus("WF").type == "PV"
    pf = solve_power_flow(case)
    assert abs(pf.V[case.bus_index("WF")]) == pytest.approx(1.0, abs=1e-12)
    S = pf.V * np.conj(independent_ybus(case) @ pf.V)
    P, _ = specified_injections(case)
    assert np.max(np.abs(S.real - P)[1:]) < 1e-9
