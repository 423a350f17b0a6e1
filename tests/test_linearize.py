"""Small-signal model (envs/linearize.py): analytic network blocks (Eq. 14-18) against numerical
derivatives of the exact stator-network solve, on a synthetic network and on the real cases."""

import numpy as np
import pytest

from envs.errors import SingularNetworkError
from envs.integrate import numerical_jacobian
from envs.modal import modal_analysis
from envs.linearize import (
    J_ROT,
    block_diag_2,
    network_blocks,
    real_network,
    rotation,
    rotation_derivative,
    selection_matrices,
    stator_network_solve,
)


def rel_err(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), 1e-300))


# ----------------------------------------------------------------------------- synthetic network
def synthetic_system(seed=0):
    """One DFIG (100 MVA farm... on its own base) and two SGs on a meshed 3-terminal network."""
    rng = np.random.default_rng(seed)
    n = 3
    Y = np.zeros((n, n), dtype=complex)
    for i, k in [(0, 1), (1, 2), (0, 2)]:
        z = complex(rng.uniform(0.002, 0.01), rng.uniform(0.03, 0.1))
        y = 1 / z
        Y[i, i] += y
        Y[k, k] += y
        Y[i, k] -= y
        Y[k, i] -= y
    Y += np.diag(rng.uniform(0.5, 2.0, n) - 1j * rng.uniform(0.1, 0.5, n))  # constant-admittance loads
    Z_dq = np.array([
        [[0.023, 0.332], [-0.332, 0.023]],  # DFIG, generator convention (envs/README.md)
        [[0.0, 0.3], [-1.7, 0.0]],           # SG, one-axis: [[0, X'd], [-Xq, 0]]
        [[0.0, 0.3], [-1.7, 0.0]],
    ])
    s_ratio = np.array([1.0, 9.0, 9.0])
    E = np.array([[0.9, 0.25], [1.1, 0.0], [1.05, 0.0]])
    theta = np.array([0.0, 0.35, 0.2])
    has_angle = np.array([False, True, True])
    return Y, Z_dq, s_ratio, E, theta, has_angle


def test_rotation_is_its_own_inverse_and_its_derivative_is_minus_T_J():
    for th in (0.0, 0.3, -2.1):
        T = rotation(th)
        np.testing.assert_allclose(T @ T, np.eye(2), atol=1e-15)
        num = (rotation(th + 1e-6) - rotation(th - 1e-6)) / 2e-6
        np.testing.assert_allclose(rotation_derivative(th), num, atol=1e-9)
        np.testing.assert_allclose(rotation_derivative(th), -T @ J_ROT, atol=1e-15)


def test_real_network_layout_is_the_complex_product():
    rng = np.random.default_rng(3)
    Y = rng.standard_normal((3, 3)) + 1j * rng.standard_normal((3, 3))
    V = rng.standard_normal(3) + 1j * rng.standard_normal(3)
    I = Y @ V
    Vr = np.column_stack([V.real, V.imag]).reshape(-1)
    Ir = real_network(Y) @ Vr
    np.testing.assert_allclose(Ir[0::2], I.real, atol=1e-12)
    np.testing.assert_allclose(Ir[1::2], I.imag, atol=1e-12)


def test_exact_solve_satisfies_stator_and_network_equations():
    Y, Z_dq, s, E, theta, _ = synthetic_system()
    I_T, V_T = stator_network_solve(Y, E, theta, Z_dq, s)
    # Eq. 10 per machine
    for i in range(3):
        np.testing.assert_allclose(E[i], V_T[i] + Z_dq[i] @ I_T[i], atol=1e-12)
    # the network in XY, complex form, system base: I_sys = Y V
    V_c = np.array([complex(*(rotation(theta[i]) @ V_T[i])) for i in range(3)])
    I_c = np.array([complex(*(rotation(theta[i]) @ I_T[i])) * s[i] for i in range(3)])
    np.testing.assert_allclose(I_c, Y @ V_c, atol=1e-12)


def _blocks_at(seed=0):
    Y, Z_dq, s, E, theta, has_angle = synthetic_system(seed)
    I_T0, V_T0 = stator_network_solve(Y, E, theta, Z_dq, s)
    nb = network_blocks(Y, theta, V_T0, I_T0, Z_dq, s, has_angle)
    return Y, Z_dq, s, E, theta, has_angle, I_T0, V_T0, nb


@pytest.mark.parametrize("seed", [0, 1])
def test_Zt_and_KZ_equal_the_numerical_derivative_of_the_network(seed):
    """Eq. 15: V_T(I_T, theta) = T(theta) Z_F s T(theta) I_T, differentiated numerically."""
    Y, Z_dq, s, E, theta, has_angle, I_T0, V_T0, nb = _blocks_at(seed)
    Z_F = np.linalg.inv(real_network(Y))

    def v_of(z):
        I = z[:6].reshape(3, 2)
        th = theta.copy()
        th[has_angle] = z[6:]
        I_xy = np.concatenate([rotation(th[i]) @ I[i] * s[i] for i in range(3)])
        V_xy = Z_F @ I_xy
        return np.concatenate([rotation(th[i]) @ V_xy[2 * i:2 * i + 2] for i in range(3)])

    z0 = np.concatenate([I_T0.reshape(-1), theta[has_angle]])
    np.testing.assert_allclose(v_of(z0), V_T0.reshape(-1), atol=1e-12)
    Jn = numerical_jacobian(v_of, z0)
    assert rel_err(nb.Z_t, Jn[:, :6]) < 1e-6
    assert rel_err(nb.K_Z[:, has_angle], Jn[:, 6:]) < 1e-6
    assert np.all(nb.K_Z[:, ~has_angle] == 0.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_M1_M2_equal_the_numerical_derivative_of_the_exact_current_solve(seed):
    """Eq. 16: I_T(E', delta) from the exact stator-network solve, differentiated numerically."""
    Y, Z_dq, s, E, theta, has_angle, I_T0, V_T0, nb = _blocks_at(seed)

    def i_of(z):
        th = theta.copy()
        th[has_angle] = z[6:]
        return stator_network_solve(Y, z[:6].reshape(3, 2), th, Z_dq, s)[0].reshape(-1)

    z0 = np.concatenate([E.reshape(-1), theta[has_angle]])
    Jn = numerical_jacobian(i_of, z0)
    assert rel_err(nb.M1, Jn[:, :6]) < 1e-6
    assert rel_err(nb.M2[:, has_angle], Jn[:, 6:]) < 1e-6
    # the two algebraic forms of Eq. 16 agree: (Z_t + Z_dq)^-1 without / with Y_red^-1
    Zdq = block_diag_2(list(Z_dq))
    M1_paper = np.linalg.inv(nb.Z_t + Zdq)
    assert rel_err(nb.M1, M1_paper) < 1e-10
    assert rel_err(nb.M2, -M1_paper @ nb.K_Z) < 1e-10


def test_a_wrong_frame_sign_is_detected():
    """The check above can fail: flipping J (the sign of the angle derivative) breaks M2."""
    Y, Z_dq, s, E, theta, has_angle, I_T0, V_T0, nb = _blocks_at(0)
    bad = network_blocks(Y, theta, V_T0, I_T0, Z_dq, s, has_angle)
    M2_flipped = -np.linalg.solve(np.eye(6) + bad.Y_t @ block_diag_2(list(Z_dq)),
                                  bad.Y_t @ (-bad.V_D0) + bad.I_D0)

    def i_of(d):
        th = theta.copy()
        th[has_angle] = d
        return stator_network_solve(Y, E, th, Z_dq, s)[0].reshape(-1)

    Jn = numerical_jacobian(i_of, theta[has_angle])
    assert rel_err(M2_flipped[:, has_angle], Jn) > 0.1


def test_MX_equals_the_linearised_current_change_for_random_perturbations():
    """Eq. 17-18 with DFIG x = [omega_r, E'q, E'd] and SG x = [delta, E'q, omega]."""
    Y, Z_dq, s, E, theta, has_angle, I_T0, V_T0, nb = _blocks_at(0)
    M3, M4 = selection_matrices([3, 3, 3], [1, 1, 1], [2, None, None], [None, 0, 0])
    M = nb.M1 @ M3 + nb.M2 @ M4
    x0 = np.array([1.1, E[0, 0], E[0, 1], theta[1], E[1, 0], 1.0, theta[2], E[2, 0], 1.0])

    def currents(x):
        E_ = np.array([[x[1], x[2]], [x[4], 0.0], [x[7], 0.0]])
        th = np.array([0.0, x[3], x[6]])
        return stator_network_solve(Y, E_, th, Z_dq, s)[0].reshape(-1)

    np.testing.assert_allclose(currents(x0), I_T0.reshape(-1), atol=1e-12)
    rng = np.random.default_rng(7)
    for _ in range(5):
        dx = 1e-5 * rng.standard_normal(9)
        dI = (currents(x0 + dx) - currents(x0 - dx)) / 2.0  # central: O(|dx|^3) error
        assert rel_err(M @ dx, dI) < 1e-6
    # speed states do not enter the currents
    assert np.all(M[:, [0, 5, 8]] == 0.0)


def test_singular_network_and_bad_shapes_raise():
    Y, Z_dq, s, E, theta, has_angle = synthetic_system()
    I_T0, V_T0 = stator_network_solve(Y, E, theta, Z_dq, s)
    Ysing = np.ones((3, 3), dtype=complex)
    with pytest.raises(SingularNetworkError, match="singular"):
        network_blocks(Ysing, theta, V_T0, I_T0, Z_dq, s, has_angle)
    with pytest.raises(ValueError, match="theta"):
        network_blocks(Y, theta[:2], V_T0, I_T0, Z_dq, s, has_angle)
    with pytest.raises(ValueError, match="non-finite"):
        stator_network_solve(Y, E, np.array([0.0, np.nan, 0.1]), Z_dq, s)
    with pytest.raises(ValueError, match="s_ratio"):
        stator_network_solve(Y, E, theta, Z_dq, -s)


# ----------------------------------------------------------------------------- machine-only model
def test_machine_only_A_sys_equals_the_jacobian_of_dfigs_on_a_synthetic_network():
    """A1 + A2 M (Eq. 12 + 18) and C1 + C2 M against the numerical Jacobian of the machine
    equations (envs/dfig.py) closed through the exact stator-network solve. Not an equilibrium:
    the Jacobian identity holds at any point."""
    from envs.dfig import DFIGParams
    from envs.linearize import assemble, dfig_machine, machine_only_model

    Y, _, _, _, _, _ = synthetic_system(2)
    params = [DFIGParams(n_turbines=60), DFIGParams(n_turbines=300, h=4.0), DFIGParams(n_turbines=120, rs=0.01)]
    X0 = np.array([1.1, 0.9, 0.25, 0.95, 0.85, 0.3, 1.2, 1.0, 0.1])
    # currents at X0 from the exact solve (any u0, tm0)
    z = np.stack([np.array([[p.rs, p.xp], [-p.xp, p.rs]]) for p in params])
    s = np.array([p.s_mva / 100.0 for p in params])
    I0, _ = stator_network_solve(Y, X0.reshape(3, 3)[:, 1:3], np.zeros(3), z, s)
    pairs = [dfig_machine(p, X0[3 * i:3 * i + 3], I0[i], np.array([0.01, -0.04]), 0.6, name=f"W{i}")
             for i, p in enumerate(params)]
    model = assemble([mb for mb, _ in pairs], Y, case="synthetic")
    f = machine_only_model([mf for _, mf in pairs], Y, model.x_offsets)
    J_x = numerical_jacobian(lambda X: f(X)[0], X0)
    J_y = numerical_jacobian(lambda X: f(X)[1], X0)
    J_i = numerical_jacobian(lambda X: f(X)[2].reshape(-1), X0)
    assert rel_err(model.M, J_i) < 1e-6
    assert rel_err(model.A_sys, J_x) < 1e-6
    assert rel_err(model.C_sys, J_y) < 1e-6
    # the local accessor returns the blocks of Eq. 21-23
    loc = model.local(1)
    np.testing.assert_array_equal(loc["M_ii"], model.M[2:4, 3:6])
    np.testing.assert_array_equal(model.M_row("W1"), model.M[2:4, :])
    A_ii = loc["A1"] + loc["A2"] @ loc["M_ii"]
    np.testing.assert_allclose(A_ii, model.A_sys[3:6, 3:6], atol=1e-12)
    with pytest.raises(KeyError, match="unknown generator"):
        model.local("nope")
    with pytest.raises(IndexError):
        model.local(3)


def test_machine_only_A_sys_equals_the_jacobian_with_dfig_and_sgs():
    """Mixed system (one DFIG farm, a subtransient and a salient one-axis SG): A1 + A2 M,
    C1 + C2 M and M against the numerical Jacobians of envs/dfig.py + envs/sg.py closed through
    the exact network solve."""
    from envs.dfig import DFIGParams
    from envs.linearize import assemble, dfig_machine, machine_only_model, sg_machine
    from envs.sg import SGParams, sg_emf, sg_z_dq

    Y, _, _, _, _, _ = synthetic_system(0)
    pd = DFIGParams(n_turbines=100)
    ps = [SGParams(), SGParams(model="one-axis", h=6.175, d=1.0)]
    X0 = np.array([1.1, 0.9, 0.25, 0.35, 1.1, 1.0, 0.3, 0.9, -0.5, 0.2, 1.05, 1.001])
    z = np.stack([np.array([[pd.rs, pd.xp], [-pd.xp, pd.rs]])] + [sg_z_dq(p) for p in ps])
    s = np.array([pd.s_mva, ps[0].s_mva, ps[1].s_mva]) / 100.0
    E = np.array([[0.9, 0.25], sg_emf(X0[3:9], ps[0]), sg_emf(X0[9:12], ps[1])])
    th = np.array([0.0, 0.35, 0.2])
    i_src = np.array([0.05, -0.02, 0.0, 0.0, 0.0, 0.0])  # a GSC-like injection at the DFIG terminal
    I0, _ = stator_network_solve(Y, E, th, z, s, i_src)
    pairs = [dfig_machine(pd, X0[0:3], I0[0], np.array([0.01, -0.04]), 0.6, name="WF"),
             sg_machine(ps[0], X0[3:9], I0[1], np.array([2.0]), 7.0, name="G1"),
             sg_machine(ps[1], X0[9:12], I0[2], np.array([1.8]), 6.5, name="G2")]
    model = assemble([mb for mb, _ in pairs], Y, case="synthetic")
    f = machine_only_model([mf for _, mf in pairs], Y, model.x_offsets, i_src_xy=i_src)
    np.testing.assert_allclose(f(X0)[2], I0, atol=1e-12)
    J_x = numerical_jacobian(lambda X: f(X)[0], X0)
    J_y = numerical_jacobian(lambda X: f(X)[1], X0)
    J_i = numerical_jacobian(lambda X: f(X)[2].reshape(-1), X0)
    assert rel_err(model.M, J_i) < 1e-6
    assert rel_err(model.A_sys, J_x) < 1e-6
    assert rel_err(model.C_sys, J_y) < 1e-6
    # the SG rows of M4 pick delta, the DFIG row is zero (Eq. 14: no DFIG angle deviation)
    np.testing.assert_array_equal(model.M4[0], np.zeros(12))
    assert model.M4[1, 3] == 1.0 and model.M4[2, 9] == 1.0


# ----------------------------------------------------------------------------- the real cases
@pytest.fixture(scope="module")
def rps_model():
    from envs.linearize import linearize

    return linearize("rps", slip=0.1)


@pytest.fixture(scope="module")
def rps_plant():
    from envs.system import Plant

    return Plant.from_case("rps", slip=0.1)


def _plant_currents(plant, x):
    """Stator currents [Iq, Id] per generator from the PLANT's own solver (envs/system.py)."""
    meas = plant.measure(0.0, x)
    return np.array([[meas[g]["Iq"], meas[g]["Id"]] for g in plant.gen_names]).reshape(-1)


def test_operating_point_currents_agree_with_the_plant_solver(rps_model, rps_plant):
    np.testing.assert_allclose(rps_model.I_T0.reshape(-1), _plant_currents(rps_plant, rps_plant.x0), atol=1e-10)
    # the plant is at rest there
    assert np.max(np.abs(rps_plant.rhs(0.0, rps_plant.x0))) < 1e-8


def test_M_equals_the_plant_current_sensitivity(rps_model, rps_plant):
    """Eq. 18 on the real case: dI_T/dX by central differences of the plant's own network solve
    (controls, GSC current and every non-machine state held)."""
    L = rps_plant.layout
    idx = [L.index(n) for n in rps_model.state_names_machine]
    x0 = rps_plant.x0

    def currents(X):
        x = x0.copy()
        x[idx] = X
        return _plant_currents(rps_plant, x)

    Jn = numerical_jacobian(currents, x0[idx])
    assert rel_err(rps_model.M, Jn) < 1e-6
    rng = np.random.default_rng(11)
    for _ in range(3):
        dX = 1e-5 * rng.standard_normal(len(idx))
        dI = (currents(x0[idx] + dX) - currents(x0[idx] - dX)) / 2.0
        assert rel_err(rps_model.M @ dX, dI) < 1e-6


def test_A_sys_equals_the_machine_only_jacobian_of_the_case(rps_model, rps_plant):
    from envs.linearize import machine_only_model, plant_machines

    pairs, i_src = plant_machines(rps_plant)
    f = machine_only_model([mf for _, mf in pairs], rps_plant.schedule.pre.Y_red, rps_model.x_offsets, i_src_xy=i_src)
    X0 = np.concatenate(rps_model.x0)
    np.testing.assert_allclose(f(X0)[0], 0.0, atol=1e-8)  # the machines are at rest at u0, Tm0
    assert rel_err(rps_model.A_sys, numerical_jacobian(lambda X: f(X)[0], X0)) < 1e-6
    assert rel_err(rps_model.C_sys, numerical_jacobian(lambda X: f(X)[1], X0)) < 1e-6
    # and the machine rows of the plant's Jacobian with the controls' states excluded agree on
    # the SG rows (an SG here has no control that feeds back its own states)
    L = rps_plant.layout
    for g in ("SG1", "SG2"):
        rows = [L.index(f"{g}.{s}") for s in ("delta", "Eq", "omega")]
        cols = [L.index(n) for n in rps_model.state_names_machine]
        k = rps_model.gen_names.index(g)
        a = rps_model.x_offsets[k]
        if not any(n.startswith(f"{g}.") and n.split(".")[1] not in ("delta", "Eq", "omega") for n in L.names):
            assert rel_err(rps_model.A_full[np.ix_(rows, cols)], rps_model.A_sys[a:a + 3]) < 1e-6


def test_local_blocks_of_the_case(rps_model):
    loc = rps_model.local("WF")
    assert loc["kind"] == "dfig" and loc["A1"].shape == (3, 3) and loc["M_ii"].shape == (2, 3)
    assert loc["x0"][0] == pytest.approx(0.9, abs=1e-4)  # slip 0.1
    k = rps_model.gen_names.index("WF")
    np.testing.assert_array_equal(rps_model.M_row("WF"), rps_model.M[2 * k:2 * k + 2])
    a, b = rps_model.x_offsets[k], rps_model.x_offsets[k + 1]
    np.testing.assert_array_equal(loc["M_ii"], rps_model.M[2 * k:2 * k + 2, a:b])


def test_bad_input_raises_typed_errors():
    from envs.errors import UnknownNameError
    from envs.linearize import linearize

    with pytest.raises(UnknownNameError):
        linearize("no-such-case")
    with pytest.raises(ValueError, match="finite"):
        linearize("rps", slip=float("nan"))
    with pytest.raises(ValueError):
        linearize("rps", slip=0.9)  # outside the MPPT speed range


# ----------------------------------------------------------------------------- stability at rest
def zero_modes(A, names, tol=1e-6):
    """The documented zero modes of a plant Jacobian: (a) states whose row AND column are exactly
    zero (an integrator that is inactive at this operating point, e.g. the RSC voltage integrator
    in power-factor mode or the pitch integrator below rated speed) and (b) the angle-reference
    mode: |lambda| < tol with more than 90 % of its participation in the SG rotor angles (there
    is no infinite bus, so a common rotation of every SG angle -- with the matching rotation of
    the DFIG quantities -- is an equilibrium again)."""
    ma = modal_analysis(A, names)
    structural = [k for k in range(A.shape[0]) if not A[k].any() and not A[:, k].any()]
    angle = []
    for i, lam in enumerate(ma.eigenvalues):
        if abs(lam) < tol:
            share = sum(ma.participation_abs[k, i] for k, n in enumerate(names) if n.endswith(".delta"))
            if share > 0.9:
                angle.append(i)
    return ma, structural, angle


@pytest.mark.parametrize("case, slip", [
    ("rps", 0.2), ("rps", 0.1), ("rps-farm", 0.1), ("rps", 0.01), ("rps", -0.1), ("rps", -0.2), ("cps", None)])
def test_whole_system_is_stable_at_rest_except_documented_zero_modes(case, slip):
    from envs.linearize import linearize

    model = linearize(case, slip=slip)
    if slip is not None:  # the operating point is at the requested slip (MPPT wind solved for)
        for k, x in zip(model.kinds, model.x0):
            if k == "dfig":
                assert 1.0 - x[0] == pytest.approx(slip, abs=1e-4)
    ma, structural, angle = zero_modes(model.A_full, model.state_names_full)
    assert len(angle) <= 1, "more than one angle-reference mode"
    n_sg = sum(k == "sg" for k in model.kinds)
    if n_sg == 0:
        assert not angle
    # the structural zeros are eigenvalues exactly 0; remove one per structural state
    lam = list(ma.eigenvalues)
    for i in sorted(angle, reverse=True):
        lam.pop(i)
    lam = np.array(lam)
    exact0 = np.flatnonzero(lam == 0)
    assert exact0.size == len(structural)
    rest = np.delete(lam, exact0)
    assert np.all(rest.real < -1e-6), (case, slip, rest[rest.real >= -1e-6],
                                        [model.state_names_full[k] for k in structural])


def test_plant_jacobian_with_external_inputs_contains_the_paper_model():
    """With every generator driven by actions (no built-in control feeding machine states back),
    the machine rows/columns of the plant's Jacobian are exactly Eq. 12 + 18, A1 + A2 M, and the
    DFIG rotor-voltage columns of B_full are Eq. 9's B (envs/dfig.py) -- two independent codes."""
    from envs.linearize import linearize

    from envs.system import Plant
    from envs.turbine import TurbineParams, aero_torque_partials

    model = linearize("rps", slip=-0.1, external=("SG1", "SG2", "WF"))
    names = model.state_names_full
    idx = [names.index(n) for n in model.state_names_machine]
    # The one difference: in the plant Tm = P_aero(omega_r, v, beta)/omega_r depends on the speed;
    # Eq. 9 treats the DFIG's mechanical torque as a measured disturbance (App. A), held fixed.
    plant = Plant.from_case("rps", slip=-0.1, external=("SG1", "SG2", "WF"))
    w = plant.x0[names.index("WF.omega_r")]
    beta = plant.x0[names.index("WF.beta")]
    dtm_dw = aero_torque_partials(w, plant.wind_speed0[0], beta, TurbineParams())[0]
    k = model.gen_names.index("WF")
    expected = model.A_sys.copy()
    i_w = model.state_names_machine.index("WF.omega_r")
    H = plant.dfig_units[0].p.h if hasattr(plant, "dfig_units") else plant.dfig_params[0].h
    expected[i_w, i_w] += float(dtm_dw) / (2.0 * H)
    assert rel_err(model.A_full[np.ix_(idx, idx)], expected) < 1e-6
    a, b = model.x_offsets[k], model.x_offsets[k + 1]
    cols = [model.action_names.index(f"WF.{u}") for u in ("Vqr", "Vdr")]
    rows = [names.index(f"WF.{s}") for s in ("omega_r", "Eq", "Ed")]
    assert rel_err(model.B_full[np.ix_(rows, cols)], model.B_ii[k]) < 1e-6
    # measured Ps, Qs against C1 + C2 M of Eq. 12 + 18 (the measurement holds every other state)
    meas = [model.measurement_names.index(f"WF.{m}") for m in ("Ps", "Qs")]
    assert rel_err(model.C_full[np.ix_(meas, idx)], model.C_sys[2 * k:2 * k + 2]) < 1e-6
    assert model.B_full.shape == (len(names), len(model.action_names))


def test_local_blocks_drive_the_interaction_model_of_the_controller_library(rps_model):
    """Issue 3 builds torchmpc.interaction.InteractionModel from model.local(i): with the true
    coupling dI_Ti = M_row(i) X (Eq. 19-23) each generator's local model reproduces its rows of
    the machine-only system A_sys X + B U (Eq. 12 + 18)."""
    torch = pytest.importorskip("torch")
    from torchmpc.interaction import InteractionModel

    m = rps_model
    rng = np.random.default_rng(4)
    X = rng.standard_normal(m.A_sys.shape[0])
    U = rng.standard_normal(m.B.shape[1])
    full = m.A_sys @ X + m.B @ U
    u_off = 0
    for i in range(m.n_gen):
        loc = m.local(i)
        im = InteractionModel.from_blocks(loc["A1"], loc["A2"], loc["B"], loc["C1"], loc["C2"], loc["M_ii"],
                                          x_op=loc["x0"], u_op=loc["u0"], y_op=loc["y0"], i_op=loc["I_T0"])
        a, b = m.x_offsets[i], m.x_offsets[i + 1]
        nu = loc["B"].shape[1]
        xi = torch.as_tensor(X[a:b])
        ui = torch.as_tensor(U[u_off:u_off + nu])
        dI = torch.as_tensor(m.M_row(i) @ X)
        h_x, h_y = im.coupling(dI, xi)
        dx = im.derivative(xi, ui, h_x).numpy()
        np.testing.assert_allclose(dx, full[a:b], rtol=1e-10, atol=1e-10 * np.abs(full).max())
        y = im.output(xi, h_y).numpy()
        np.testing.assert_allclose(y, (m.C_sys @ X)[2 * i:2 * i + 2], rtol=1e-10, atol=1e-10)
        u_off += nu


def test_Zt_and_KZ_of_the_case_equal_the_derivative_of_the_network_impedance_form(rps_model, rps_plant):
    """Eq. 15 on rps with NET's own impedance matrix Z_F = Y_xy^-1 (envs/network.py):
    V_T(I_T, delta) = T(delta) Z_F s T(delta) I_T differentiated numerically."""
    net = rps_plant.schedule.pre
    assert net.Z_F is not None
    Z_F = np.asarray(net.Z_F)
    m = rps_model
    n = m.n_gen
    s = m.s_mach / 100.0
    has = np.array([k == "sg" for k in m.kinds])
    from envs.linearize import plant_machines

    _, i_src = plant_machines(rps_plant)  # the GSC current injected at the DFIG terminal (held)

    def v_of(z):
        I = z[:2 * n].reshape(n, 2)
        th = m.delta0.copy()
        th[has] = z[2 * n:]
        I_xy = np.concatenate([rotation(th[i]) @ I[i] * s[i] for i in range(n)])
        V_xy = Z_F @ (I_xy + i_src)
        return np.concatenate([rotation(th[i]) @ V_xy[2 * i:2 * i + 2] for i in range(n)])

    z0 = np.concatenate([m.I_T0.reshape(-1), m.delta0[has]])
    np.testing.assert_allclose(v_of(z0), m.V_T0.reshape(-1), atol=1e-10)
    Jn = numerical_jacobian(v_of, z0)
    assert rel_err(m.Z_t, Jn[:, :2 * n]) < 1e-6
    assert rel_err(m.K_Z[:, has], Jn[:, 2 * n:]) < 1e-6


def test_model_arrays_are_read_only_and_accessors_return_copies(rps_model):
    with pytest.raises(ValueError):
        rps_model.A_sys[0, 0] = 1.0
    with pytest.raises(ValueError):
        rps_model.A1_ii[0][0, 0] = 1.0
    loc = rps_model.local(0)
    loc["A1"][0, 0] = 123.0  # a copy: the model is unchanged
    assert rps_model.A1_ii[0][0, 0] != 123.0


def test_the_fault_ride_through_holds_its_switches_in_the_small_signal_model():
    """With FRT in force but inactive at the operating point (crowbar and chopper off, no limit
    reached), the whole-system model holds the switched states: it has the states and the
    eigenvalues of the plant without FRT (no zero eigenvalue from the switches)."""
    from envs.case import load_case
    from envs.linearize import linearize

    off = linearize("rps", slip=0.1)
    on = linearize(load_case("rps", frt=True), slip=0.1)
    assert on.state_names_full == off.state_names_full
    assert on.x_full0 == pytest.approx(off.x_full0, abs=1e-12)
    ev_on = np.sort_complex(np.linalg.eigvals(on.A_full))
    ev_off = np.sort_complex(np.linalg.eigvals(off.A_full))
    assert np.abs(ev_on - ev_off).max() < 1e-6 * np.abs(ev_off).max()
