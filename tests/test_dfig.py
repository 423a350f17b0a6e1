"""DFIG third-order model (Eq. 1-3): small-signal blocks, initialisation, power balance, errors."""

from functools import partial

import numpy as np
import pytest

from envs.constants import OMEGA0
from envs.dfig import (DFIGParams, dfig_derivatives, dfig_electrical_torque, dfig_emf,
                       dfig_initialise, dfig_initialise_total, dfig_outputs, dfig_rotor_current,
                       dfig_rotor_power, dfig_small_signal, dfig_terminal_voltage,
                       dfig_torque_column, dfig_z_dq, stator_power)
from envs.errors import CaseError
from numjac import central_jacobian

P = DFIGParams()
SLIPS = [0.2, 0.1, 0.01, -0.1, -0.2]


num_jac = partial(central_jacobian, h=1e-6, relative=True)


def op_at_slip(s, v=(1.02, -0.08), qs=0.12):
    w = 1.0 - s
    ps = 0.73 * 0.9 * (w / 1.2) ** 3  # a cubic MPPT-like loading, independent of envs.turbine
    return dfig_initialise(np.array(v), ps, qs, w, P)


def rel_err(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


def test_derived_parameters_match_reference_data():
    # reference-data.md section 3: Xss 3.08, Xrr 3.06, X' 0.332, T0' 0.507 s
    assert P.xss == pytest.approx(3.08)
    assert P.xrr == pytest.approx(3.06)
    assert P.xp == pytest.approx(3.08 - 2.9 ** 2 / 3.06)
    assert P.xp == pytest.approx(0.332, abs=5e-4)
    assert P.t0p == pytest.approx(3.06 / (OMEGA0 * 0.016))
    assert P.t0p == pytest.approx(0.507, abs=1e-3)


@pytest.mark.parametrize("s", SLIPS)
def test_initialisation_is_a_steady_state(s):
    op = op_at_slip(s)
    dx = dfig_derivatives(op.x, op.i_t, op.u, op.tm, P)
    assert np.max(np.abs(dx)) < 1e-10
    # the outputs reproduce the requested powers and the voltage the requested terminal voltage
    assert np.allclose(dfig_outputs(op.x, op.i_t, P), [op.ps, op.qs], atol=1e-12)
    assert np.allclose(stator_power(op.v_t, op.i_t), [op.ps, op.qs], atol=1e-12)
    assert np.allclose(dfig_terminal_voltage(op.x, op.i_t, P), op.v_t, atol=1e-12)
    assert np.allclose(dfig_emf(op.x), op.x[1:], atol=0)


@pytest.mark.parametrize("s", SLIPS)
def test_analytic_blocks_equal_numerical_jacobian(s):
    op = op_at_slip(s)
    blk = dfig_small_signal(op.x, op.i_t, op.u, P)
    A1 = num_jac(lambda x: dfig_derivatives(x, op.i_t, op.u, op.tm, P), op.x)
    A2 = num_jac(lambda i: dfig_derivatives(op.x, i, op.u, op.tm, P), op.i_t)
    B = num_jac(lambda u: dfig_derivatives(op.x, op.i_t, u, op.tm, P), op.u)
    E = num_jac(lambda t: dfig_derivatives(op.x, op.i_t, op.u, t[0], P), [op.tm])
    C1 = num_jac(lambda x: dfig_outputs(x, op.i_t, P), op.x)
    # C2 from the *physical* route: V_T = E' - Z I, then Ps, Qs = stator_power(V_T, I)
    C2 = num_jac(lambda i: stator_power(dfig_terminal_voltage(op.x, i, P), i), op.i_t)
    for name, ana, num in [("A1", blk.A1, A1), ("A2", blk.A2, A2), ("B", blk.B, B),
                           ("C1", blk.C1, C1), ("C2", blk.C2, C2), ("E", dfig_torque_column(P), E)]:
        assert rel_err(ana, num) < 1e-6, name
    # Eq. 10: dE' = dV_T + Z_dq dI_T, checked on the terminal-voltage function
    Zv = -num_jac(lambda i: dfig_terminal_voltage(op.x, i, P), op.i_t)
    assert rel_err(blk.Z_dq, Zv) < 1e-8
    assert np.array_equal(blk.Z_dq, dfig_z_dq(P))


@pytest.mark.parametrize("s", SLIPS)
def test_power_balance_in_steady_state(s):
    """Ps + Pr = Tm w - F w^2 - Rs |I|^2 - Rr |i_r|^2 (derived in components.md section 1.4)."""
    op = op_at_slip(s)
    ir = dfig_rotor_current(op.x, op.i_t, P)
    w = op.x[0]
    lhs = op.ps + op.pr
    rhs = op.tm * w - P.f * w ** 2 - P.rs * op.i_t @ op.i_t - P.rr * ir @ ir
    assert lhs == pytest.approx(rhs, abs=1e-12)
    # and the rotor power has the sign of -S (absorbs when sub-synchronous) for these loadings
    assert np.sign(op.pr) == -np.sign(s)


def test_rotor_current_from_flux_relations():
    """Independent route: complex fluxes. i_r = (psi_r - Xm i_s)/Xrr with psi_r from E'."""
    op = op_at_slip(0.1)
    eq, ed = op.x[1:]
    e_c = ed + 1j * eq                      # d-real complex E'
    psi_r = e_c / (1j * P.xm / P.xrr)       # E' = j (Xm/Xrr) psi_r
    i_s = -(op.i_t[1] + 1j * op.i_t[0])     # motor convention stator current
    i_r = (psi_r - P.xm * i_s) / P.xrr
    ir = dfig_rotor_current(op.x, op.i_t, P)
    assert ir[0] == pytest.approx(i_r.imag, abs=1e-12)
    assert ir[1] == pytest.approx(i_r.real, abs=1e-12)
    # steady rotor voltage equation v_r = Rr i_r + j S psi_r (motor convention, complex)
    s = 1.0 - op.x[0]
    v_r = P.rr * i_r + 1j * s * psi_r
    assert op.u[0] == pytest.approx(v_r.imag, abs=1e-12)
    assert op.u[1] == pytest.approx(v_r.real, abs=1e-12)
    # stator voltage equation v_s = Rs i_s + j psi_s
    psi_s = P.xss * i_s + P.xm * i_r
    v_s = P.rs * i_s + 1j * psi_s
    assert op.v_t[0] == pytest.approx(v_s.imag, abs=1e-12)
    assert op.v_t[1] == pytest.approx(v_s.real, abs=1e-12)
    # torque: air-gap power Re(j psi_s i_s*) (motoring) is minus Te
    assert dfig_electrical_torque(op.x, op.i_t) == pytest.approx(-(1j * psi_s * np.conj(i_s)).real)


def test_batched_evaluation_matches_loop():
    """The float path (one machine) and the numpy path (a batch) of every hot function agree."""
    ops = [op_at_slip(s) for s in SLIPS]
    X = np.stack([o.x for o in ops]) + 0.01
    I = np.stack([o.i_t for o in ops]); U = np.stack([o.u for o in ops])
    TM = np.array([o.tm for o in ops])
    V = dfig_terminal_voltage(X, I, P)
    batched = {
        "deriv": dfig_derivatives(X, I, U, TM, P), "vt": V, "y": dfig_outputs(X, I, P),
        "ir": dfig_rotor_current(X, I, P), "pr": dfig_rotor_power(X, I, U, P),
        "sp": stator_power(V, I), "te": dfig_electrical_torque(X, I)}
    assert batched["deriv"].shape == (5, 3) and batched["pr"].shape == (5,)
    for k in range(5):
        for sl in (np.s_[k], np.s_[k:k + 1]):          # shape (3,) and (1, 3)
            x, i, u, tm = X[sl], I[sl], U[sl], TM[sl]
            single = {"deriv": dfig_derivatives(x, i, u, tm, P), "vt": dfig_terminal_voltage(x, i, P),
                      "y": dfig_outputs(x, i, P), "ir": dfig_rotor_current(x, i, P),
                      "pr": dfig_rotor_power(x, i, u, P), "sp": stator_power(V[sl], i),
                      "te": dfig_electrical_torque(x, i)}
            for name, val in single.items():
                assert np.shape(val) == np.shape(batched[name][sl]), name
                assert np.allclose(val, batched[name][sl], rtol=1e-14, atol=1e-15), name
    # a plain-float torque with a (3,) state
    assert np.allclose(dfig_derivatives(X[0], I[0], U[0], float(TM[0]), P), batched["deriv"][0])


def test_initialise_total_meets_total_power():
    v = np.array([1.0, 0.05])
    for s in SLIPS:
        op = dfig_initialise_total(v, 0.5, 0.0, 1.0 - s, P)
        assert op.ps + op.pr == pytest.approx(0.5, abs=1e-10)


def test_slip_mode_frequency():
    """Open-circuit (I = 0) E' dynamics rotate at the slip frequency S*OMEGA0 and decay at 1/T0'."""
    op = op_at_slip(0.2)
    ev = np.linalg.eigvals(dfig_small_signal(op.x, op.i_t, op.u, P).A1[1:, 1:])
    assert np.allclose(sorted(ev.imag), [-0.2 * OMEGA0, 0.2 * OMEGA0])
    assert np.allclose(ev.real, -1.0 / P.t0p)


@pytest.mark.parametrize("field,value", [("xm", -1.0), ("xls", 0.0), ("rr", float("nan")),
                                         ("h", -5.0), ("rs", -0.1), ("n_turbines", 0)])
def test_bad_parameters_raise(field, value):
    with pytest.raises(CaseError, match=field):
        DFIGParams(**{field: value})


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="v_qd"):
        dfig_initialise([1.0, float("nan")], 0.5, 0.0, 1.0, P)
    with pytest.raises(ValueError, match="v_qd"):
        dfig_initialise([1.0, 0.0, 0.0], 0.5, 0.0, 1.0, P)
    with pytest.raises(ValueError, match="non-zero"):
        dfig_initialise([0.0, 0.0], 0.5, 0.0, 1.0, P)
    with pytest.raises(ValueError, match="x0"):
        dfig_small_signal([1.0, 1.0], [0, 0], [0, 0], P)


def test_losses_helper():
    from envs.dfig import dfig_losses
    op = op_at_slip(0.1)
    ir = dfig_rotor_current(op.x, op.i_t, P)
    w = op.x[0]
    assert dfig_losses(op) == pytest.approx(P.f * w ** 2 + P.rs * op.i_t @ op.i_t + P.rr * ir @ ir, abs=1e-12)


@pytest.mark.parametrize("s", [0.2, 0.01, -0.2])
def test_third_order_follows_fifth_order_flux_model(s):
    """Independent dynamic check of the signs: the full flux model (stator and rotor flux
    dynamics, complex d-real form, motor convention, stiff bus, fixed speed) after a rotor-voltage
    step. Once the neglected stator transients (decay ~ Rs OMEGA0 / X' = 26 1/s) have died out,
    the E' of the two models agree to 1 % of the excursion."""
    from scipy.integrate import solve_ivp
    w = 1.0 - s
    op = dfig_initialise(np.array([1.0, 0.0]), 0.5, 0.05, w, P)
    V, Z = op.v_t, dfig_z_dq(P)
    u1 = op.u + np.array([0.01, -0.005])

    def f3(t, e):
        i = np.linalg.solve(Z, e - V)
        return dfig_derivatives(np.r_[w, e], i, u1, op.tm, P)[1:]

    vs, vr = V[1] + 1j * V[0], u1[1] + 1j * u1[0]
    Li = np.linalg.inv(np.array([[P.xss, P.xm], [P.xm, P.xrr]]))
    ir = dfig_rotor_current(op.x, op.i_t, P)
    i_s0 = -(op.i_t[1] + 1j * op.i_t[0])
    psi_r0 = (op.x[2] + 1j * op.x[1]) / (1j * P.xm / P.xrr)
    psi_s0 = P.xss * i_s0 + P.xm * (ir[1] + 1j * ir[0])

    def f5(t, y, vr=vr):
        ps, pr = y[0] + 1j * y[1], y[2] + 1j * y[3]
        i_s = Li[0, 0] * ps + Li[0, 1] * pr
        i_r = Li[1, 0] * ps + Li[1, 1] * pr
        dps = OMEGA0 * (vs - P.rs * i_s - 1j * ps)
        dpr = OMEGA0 * (vr - P.rr * i_r - 1j * s * pr)
        return [dps.real, dps.imag, dpr.real, dpr.imag]

    y0 = [psi_s0.real, psi_s0.imag, psi_r0.real, psi_r0.imag]
    # the third-order steady state is a steady state of the flux model (with the old rotor voltage)
    assert np.max(np.abs(f5(0.0, y0, op.u[1] + 1j * op.u[0]))) < 1e-9
    te = np.array([0.3, 0.5, 1.0])
    s3 = solve_ivp(f3, (0, 1.0), op.x[1:], t_eval=te, rtol=1e-10, atol=1e-12)
    s5 = solve_ivp(f5, (0, 1.0), y0, t_eval=te, rtol=1e-10, atol=1e-12, method="DOP853")
    e5 = (1j * P.xm / P.xrr) * (s5.y[2] + 1j * s5.y[3])
    d3 = s3.y - op.x[1:, None]
    d5 = np.vstack([e5.imag, e5.real]) - op.x[1:, None]
    assert np.max(np.abs(d5)) > 0.01                    # a real excursion
    assert np.max(np.abs(d3 - d5)) < 0.01 * np.max(np.abs(d5))
