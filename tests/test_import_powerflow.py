"""Case import (envs.io): MATPOWER files, pandapower networks and a wind case, their power flows
against pandapower and PYPOWER, and the export to both (the round trip)."""
from __future__ import annotations

import copy
import functools
import importlib
import logging
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from envs.case import case_from_dict, load_case
from envs.errors import CaseError
from envs.io import case_dict_from_pandapower, case_to_ppc, import_case, parse_matpower, to_pandapower
from envs.powerflow import solve_power_flow

DATA = Path(__file__).parent / "data"
TOL = 1e-8  # pu: the agreement the importer promises (the solvers meet at ~1e-14)


def need(module: str):
    """The optional oracle ``module``; outside CI a missing one skips the test with the reason,
    in CI (``CI`` set; it installs ``.[test]``) it is an error."""
    try:
        return importlib.import_module(module)
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"{module} is not installed (pip install '.[test]' or '.[import]')")


@pytest.fixture(autouse=True)
def _quiet():
    logging.disable(logging.WARNING)  # pandapower's conversion notes
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield
    logging.disable(logging.NOTSET)


@functools.lru_cache(maxsize=None)
def _network(name: str):
    pn = need("pandapower.networks")
    return pn.create_cigre_network_mv(with_der="pv_wind") if name == "cigre-mv" else getattr(pn, name)()


def network(name: str):
    """A fresh copy of pandapower's network ``name`` (built once: pandapower reads it from JSON)."""
    return copy.deepcopy(_network(name))


def pandapower_V(net, *, angles=True) -> dict[str, complex]:
    pp = need("pandapower")
    pp.runpp(net, init="dc", tolerance_mva=1e-11, max_iteration=30, calculate_voltage_angles=angles,
              numba=False)  # (numba: seconds of compilation per process for a 40-bus case)
    V = net.res_bus.vm_pu.values * np.exp(1j * np.radians(net.res_bus.va_degree.values))
    return dict(zip(net.bus.index, V))


def pypower_V(ppc) -> np.ndarray:
    need("pypower")
    from pypower.api import ppoption, runpf

    res, ok = runpf(ppc, ppoption(VERBOSE=0, OUT_ALL=0, PF_TOL=1e-11))[:2]
    assert ok == 1
    return res["bus"][:, 7] * np.exp(1j * np.radians(res["bus"][:, 8]))


def ours(case, names) -> np.ndarray:
    pf = solve_power_flow(case, tol=1e-12)
    return np.array([pf.V[case.bus_index(str(n))] for n in names])


@pytest.mark.parametrize("name", ["case9", "case39"])
def test_a_matpower_file_imports_to_the_power_flow_of_pypower_and_pandapower(name):
    case = import_case(DATA / f"{name}.m")
    assert case.name == name and case.s_base == 100 and case.f_hz == 60
    need("pypower")
    ppc = getattr(importlib.import_module(f"pypower.{name}"), name)()
    np.testing.assert_allclose(ours(case, [int(b) for b in ppc["bus"][:, 0]]), pypower_V(ppc), rtol=0, atol=TOL)
    net = network(name)
    ref = pandapower_V(net)
    got = ours(case, [int(net.bus.name.at[b]) for b in ref])  # pandapower keeps the MATPOWER numbers as names
    np.testing.assert_allclose(got, np.array(list(ref.values())), rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ["case9", "case39"])
def test_a_pandapower_network_imports_to_its_own_power_flow(name):
    net = network(name)
    case = import_case(net)
    ref = pandapower_V(net)
    np.testing.assert_allclose(ours(case, [net.bus.name.at[b] for b in ref]), np.array(list(ref.values())),
                               rtol=0, atol=TOL)
    assert len(case.branches) == len(net.line) + len(net.trafo)


def test_the_wind_case_imports_with_its_base_frequency_and_static_generators():
    """CIGRE MV with wind and PV (pandapower): 50 Hz, sn_mva 1, nine sgens, 30-degree transformers."""
    net = network("cigre-mv")
    with pytest.raises(CaseError, match="SHIFT 30 deg"):
        import_case(net)
    case = import_case(net, phase_shift="ignore")
    assert case.s_base == 1.0 and case.f_hz == 50.0
    in_service = net.sgen[net.sgen.in_service]
    assert len(case.static_generators) == len(in_service) == 9
    assert sum(s.mw for s in case.static_generators) == pytest.approx(float(in_service.p_mw.sum()), abs=1e-12)
    ref = pandapower_V(net, angles=False)
    got = ours(case, [net.bus.name.at[b] for b in ref])
    np.testing.assert_allclose(np.abs(got), np.abs(np.array(list(ref.values()))), rtol=0, atol=TOL)


@pytest.mark.parametrize("name", ["rps", "cps"])
def test_the_export_to_pandapower_and_pypower_gives_our_power_flow(name):
    case = load_case(name)
    pf = solve_power_flow(case, tol=1e-12)
    net = to_pandapower(case)
    assert list(net.bus.name) == list(case.bus_names) and net.f_hz == case.f_hz
    ref = pandapower_V(net)
    np.testing.assert_allclose(np.array([ref[b] for b in net.bus.index]), pf.V, rtol=0, atol=TOL)
    np.testing.assert_allclose(pypower_V(case_to_ppc(case)), pf.V, rtol=0, atol=TOL)


def test_the_round_trip_keeps_another_base_and_static_generators():
    """rps at s_base 50 MVA with a static generator: export -> pandapower -> import -> our power
    flow equals pandapower's, and equals the case's own."""
    d = load_case("rps").to_dict()
    d["s_base_mva"] = 50
    d["static_generators"] = [{"name": "PV1", "bus": "B3-1", "mw": 40.0, "mvar": 5.0}]
    case = case_from_dict(d)
    net = to_pandapower(case)
    assert net.sn_mva == 50 and len(net.sgen) == 2  # the DFIG at unity power factor and PV1
    ref = pandapower_V(net)
    pf = solve_power_flow(case, tol=1e-12)
    np.testing.assert_allclose(np.array([ref[b] for b in net.bus.index]), pf.V, rtol=0, atol=TOL)
    back = case_from_dict(case_dict_from_pandapower(net))
    np.testing.assert_allclose(ours(back, list(case.bus_names)), pf.V, rtol=0, atol=TOL)


def test_matpower_text_maps_taps_charging_shunts_and_pq_generators():
    """A transformer's tap and charging, a bus shunt, a generator at a PQ bus and an
    out-of-service branch, against PYPOWER on the same data."""
    text = (DATA / "case9.m").read_text()
    ppc = parse_matpower(text)
    ppc["branch"][0, [4, 8]] = [0.2, 1.05]  # 1-4: tap 1.05 with charging 0.2 pu
    ppc["bus"][6, [4, 5]] = [3.0, 20.0]  # bus 7: Gs 3 MW, Bs 20 Mvar
    ppc["gen"] = np.vstack([ppc["gen"], [5, 15.0, -4.0, 0, 0, 1.0, 100, 1, 50, 0]])  # at PQ bus 5
    ppc["branch"][2, 10] = 0  # 5-6 out of service
    case = import_case(ppc)
    assert case.branch("1-4").kind == "transformer" and case.branch("1-4").ratio == 1.05
    assert [s.bus for s in case.static_generators] == ["5"] and "5-6" not in [b.name for b in case.branches]
    np.testing.assert_allclose(ours(case, range(1, 10)), pypower_V(ppc), rtol=0, atol=TOL)


@pytest.mark.parametrize("edit, msg", [
    (lambda p: p["branch"].__setitem__((0, 9), 30.0), "branch 1-4 (row 0): SHIFT 30 deg"),
    (lambda p: p.__setitem__("gen", np.vstack([p["gen"], p["gen"][1]])), "two generators in service on bus 2"),
    (lambda p: p["bus"].__setitem__((3, 1), 4), "bus 4 (row 3): BUS_TYPE 4 (isolated)"),
    (lambda p: p["bus"].__setitem__((3, 9), 0.0), "bus 4 (row 3): BASE_KV"),
    (lambda p: p["branch"].__setitem__((0, 1), 99), "branch row 0: unknown bus 99"),
])
def test_what_the_schema_cannot_represent_is_an_error_naming_it(edit, msg):
    ppc = parse_matpower((DATA / "case9.m").read_text())
    edit(ppc)
    with pytest.raises(CaseError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        import_case(ppc)


@pytest.mark.parametrize("text, msg", [
    ("mpc.baseMVA = 100;\nmpc.bus = [1 3 0 0 0 0 1 1 0 345 1 1.1 0.9];\nmpc.gen = [1 0 0 0 0 1 100 1 0 0];",
     "mpc.branch: missing"),
    ("mpc.baseMVA = x;", "mpc.baseMVA: expected a number, got 'x'"),
    ("mpc.baseMVA = 100; mpc.bus = [1 3 0; 1 2];", "mpc.bus: rows of unequal length"),
    ("mpc.version = '1';", "mpc.version: expected '2'"),
])
def test_a_malformed_matpower_file_is_a_case_error(text, msg):
    with pytest.raises(CaseError, match=msg):
        parse_matpower(text)


def test_a_pandapower_load_that_is_not_constant_power_is_refused():
    net = network("case9")
    net.load.loc[0, "const_z_p_percent"] = 50.0
    with pytest.raises(CaseError, match=r"net.load\[0\].const_z_p_percent: 50"):
        import_case(net)
