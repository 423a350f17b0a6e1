"""Y-bus, Kron reduction and real forms against independent constructions."""
import numpy as np
import pytest

from envs.case import case_from_dict, load_case
from envs.errors import SingularNetworkError
from envs.faults import reduce_network
from envs.network import build_ybus, complex_to_real, complex_vec_to_real, kron_reduce, real_to_complex_vec
from envs.powerflow import solve_power_flow
from test_powerflow import independent_ybus

CASES = [("rps", {}), ("cps", {}), ("rps-farm", {}), ("rps-farm", {"n_dfig": 3})]


@pytest.fixture(scope="module", params=CASES, ids=lambda p: f"{p[0]}{p[1] or ''}")
def solved(request):
    name, kw = request.param
    case = load_case(name, **kw)
    return case, solve_power_flow(case)


def dynamic_ybus_by_hand(case, pf):
    Y = independent_ybus(case)
    for ld in case.loads:
        k = case.bus_index(ld.bus)
        Y[k, k] += complex(ld.mw, -ld.mvar) / 100 / abs(pf.V[k]) ** 2
    return Y


def test_ybus_equals_incidence_construction(solved):
    case, pf = solved
    Y0 = independent_ybus(case)
    scale = np.max(np.abs(Y0))  # entries reach 1e4 pu for the aggregated collector cables
    assert np.max(np.abs(build_ybus(case) - Y0)) < 1e-14 * scale
    Yd = build_ybus(case, load_admittance_from=pf)
    assert np.max(np.abs(Yd - dynamic_ybus_by_hand(case, pf))) < 1e-14 * scale
    # the constant-admittance loads draw exactly the power-flow load at the power-flow voltage
    S_inj = pf.V * np.conj(Yd @ pf.V)
    gen = np.zeros(case.n_bus, dtype=complex)
    gen[list(case.gen_bus_idx)] = pf.S_gen
    assert np.max(np.abs(S_inj - gen)) < 1e-9


def full_solve_currents(Y, gen_nodes, V_gen):
    """Solve the whole network with the generator voltages imposed and zero injection elsewhere:
    rows of the generator nodes replaced by V_k = V_gen_k; then I = Y V at the generators."""
    n = Y.shape[0]
    M = Y.copy()
    rhs = np.zeros(n, dtype=complex)
    for k, node in enumerate(gen_nodes):
        M[node, :] = 0
        M[node, node] = 1
        rhs[node] = V_gen[k]
    V = np.linalg.solve(M, rhs)
    return (Y @ V)[list(gen_nodes)], V


def test_kron_reduced_currents_equal_full_network_solve(solved):
    case, pf = solved
    red = reduce_network(case, pf)
    Y = dynamic_ybus_by_hand(case, pf)
    rng = np.random.default_rng(0)
    for V_gen in (pf.V_gen, rng.normal(size=case.n_gen) + 1j * rng.normal(size=case.n_gen)):
        I_full, V_full = full_solve_currents(Y, case.gen_bus_idx, V_gen)
        assert np.max(np.abs(red.Y_red @ V_gen - I_full)) < 1e-10 * max(1, np.max(np.abs(I_full)))
        assert np.max(np.abs(red.reconstruct_voltages(V_gen)[:case.n_bus] - V_full)) < 1e-10
    # at the operating point the reduced network reproduces the generators' power-flow currents
    assert np.max(np.abs(red.Y_red @ pf.V_gen - pf.I_gen)) < 1e-9
    assert np.max(np.abs(red.reconstruct_voltages(pf.V_gen) - pf.V)) < 1e-10


def test_kron_reduce_function_matches_reduce_network(solved):
    case, pf = solved
    Y = build_ybus(case, load_admittance_from=pf)
    assert np.max(np.abs(kron_reduce(Y, case.gen_bus_idx) - reduce_network(case, pf).Y_red)) < 1e-10


def test_real_form_equals_complex_product(solved):
    case, pf = solved
    red = reduce_network(case, pf)
    rng = np.random.default_rng(1)
    V = rng.normal(size=case.n_gen) + 1j * rng.normal(size=case.n_gen)
    I = red.Y_red @ V
    x = np.empty(2 * case.n_gen)
    x[0::2], x[1::2] = V.real, V.imag  # [X1, Y1, X2, Y2, ...] by hand
    y = red.Y_xy @ x
    assert np.max(np.abs(y[0::2] - I.real)) < 1e-10 and np.max(np.abs(y[1::2] - I.imag)) < 1e-10
    G, B = red.Y_red[0, 1].real, red.Y_red[0, 1].imag
    assert np.array_equal(red.Y_xy[0:2, 2:4], np.array([[G, -B], [B, G]]))
    assert red.Z_F is not None
    assert np.max(np.abs(red.Z_F @ red.Y_xy - np.eye(2 * case.n_gen))) < 1e-9
    assert np.allclose(real_to_complex_vec(complex_vec_to_real(V)), V, atol=0)
    assert np.allclose(complex_to_real(np.atleast_2d(2 + 3j)), [[2, -3], [3, 2]])


def test_off_nominal_transformer_ratio():
    """Ideal t:1 at the from side then series y: I_from = y (V_f/t - V_t)/t, I_to = y (V_t - V_f/t)."""
    t, z = 1.05, 0.01 + 0.1j
    case = case_from_dict({
        "buses": [{"name": "A", "kv": 230, "type": "slack"}, {"name": "B", "kv": 20, "type": "PQ"}],
        "branches": [{"name": "T", "kind": "transformer", "from": "A", "to": "B", "mva": 100,
                      "r": z.real, "x": z.imag, "ratio": t}],
        "loads": [{"bus": "B", "mw": 50, "mvar": 10}],
        "generators": [{"name": "G", "kind": "sg", "bus": "A", "mva": 100, "dispatch": {"p_mw": 0, "v_pu": 1.0}}]})
    Y = build_ybus(case)
    V = np.array([1.02 * np.exp(0.1j), 0.97 * np.exp(-0.05j)])
    I = Y @ V
    assert I[0] == pytest.approx((V[0] / t - V[1]) / z / t, abs=1e-12)
    assert I[1] == pytest.approx((V[1] - V[0] / t) / z, abs=1e-12)
    # and the power flow uses it: |V_B| solves the load equation behind the ideal transformer
    pf = solve_power_flow(case)
    Vb = pf.V[1]
    assert (pf.V[0] / t - Vb) / z == pytest.approx(np.conj(complex(0.5, 0.1) / Vb), abs=1e-9)


def test_singular_network_raises():
    Y = np.array([[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, 0.0]], dtype=complex)
    with pytest.raises(SingularNetworkError):
        kron_reduce(Y, [0])
    with pytest.raises(ValueError, match="distinct"):
        kron_reduce(Y, [0, 0])


def test_rps_farm_with_zero_cables_is_the_rps_farm_in_parallel():
    """With zero-length cables the N units behind their unit transformers and the split T1 are
    the aggregated farm behind the rps T1: equal unit voltages give the rps currents (the SGs'
    unchanged, the units' summing to the farm's) and the same power flow."""
    rps = load_case("rps")
    farm = load_case("rps-farm", n_dfig=6, n_per_string=3, section_km=0.0, feeder_km=0.0)
    pf_a, pf_b = solve_power_flow(rps), solve_power_flow(farm)
    assert np.max(np.abs(pf_a.S_gen[:2] - pf_b.S_gen[:2])) < 1e-10
    red_a, red_b = reduce_network(rps, pf_a), reduce_network(farm, pf_b)
    rng = np.random.default_rng(2)
    V = rng.normal(size=3) + 1j * rng.normal(size=3)
    I_a = red_a.Y_red @ V
    I_b = red_b.Y_red @ np.concatenate([V[:2], np.full(6, V[2])])
    assert np.max(np.abs(I_b[:2] - I_a[:2])) < 1e-9
    assert abs(np.sum(I_b[2:]) - I_a[2]) < 1e-9


def test_ordering_of_reduced_network_is_generator_order(solved):
    case, pf = solved
    red = reduce_network(case, pf)
    assert red.gen_nodes == case.gen_bus_idx
    assert red.node_names[: case.n_bus] == case.bus_names
    assert red.Y_red.shape == (case.n_gen, case.n_gen) and red.Y_xy.shape == (2 * case.n_gen,) * 2


def test_impedance_form_is_the_real_form_of_the_complex_inverse(solved):
    """Eq. 7-8: Z_F has blocks [[R, -X], [X, R]] of Z = inv(Y_red) = R + jX."""
    case, pf = solved
    red = reduce_network(case, pf)
    Z = np.linalg.inv(red.Y_red)
    assert np.max(np.abs(red.Z_F - complex_to_real(Z))) < 1e-9 * np.max(np.abs(Z))
    # V = Z_F I recovers the terminal voltages from the power-flow currents
    x = red.Z_F @ complex_vec_to_real(pf.I_gen)
    assert np.max(np.abs(real_to_complex_vec(x) - pf.V_gen)) < 1e-9
