"""Rotor-side PI cascade: tuning formulas give the documented poles; init is steady; the loop on
the real DFIG (stiff bus) is stable with modes near the design."""
import math

from functools import partial

import numpy as np
import pytest

from envs.constants import OMEGA0
from envs.dfig import (DFIGParams, dfig_derivatives, dfig_initialise, dfig_outputs, dfig_rotor_power,
                       dfig_z_dq)
from envs.errors import CaseError
from envs.rsc_pi import (RSCPIParams, rsc_pi_derivatives, rsc_pi_evaluate, rsc_pi_gains,
                          rsc_pi_initialise, rsc_pi_output)
from numjac import central_jacobian

DP = DFIGParams()
PP = RSCPIParams()


num_jac = partial(central_jacobian, h=1e-7)


def test_gain_formulas():
    g = rsc_pi_gains(DP, PP)
    sig = DP.xrr - DP.xm ** 2 / DP.xss
    assert g.l_i == pytest.approx(sig / OMEGA0)
    assert g.kp_i == pytest.approx(100.0 * sig / OMEGA0)
    assert g.ki_i == pytest.approx(100.0 * DP.rr)
    assert g.kp_o == pytest.approx(10.0 / (DP.xm / DP.xss * 100.0))


def test_inner_and_cascade_poles_by_eig():
    """Linear loop built by hand: plant L di/dt = v - R i, inner PI, outer PI on y = k_o i."""
    g = rsc_pi_gains(DP, PP)
    L, R, k = g.l_i, g.r_i, g.k_o
    # inner only: states [i, xi_i], v = Kp (r - i) + Ki xi, r = 0
    A_in = np.array([[(-R - g.kp_i) / L, g.ki_i / L], [-1.0, 0.0]])
    assert np.allclose(np.sort(np.linalg.eigvals(A_in).real), np.sort([-PP.alpha_i, -R / L]))
    # cascade: states [i, xi_i, xi_o], r = Kp_o (0 - k i) + Ki_o xi_o
    # v = Kp_i (r - i) + Ki_i xi_i
    A = np.zeros((3, 3))
    dr_di, dr_dxo = -g.kp_o * k, g.ki_o
    A[0, 0] = (-R + g.kp_i * (dr_di - 1.0)) / L
    A[0, 1] = g.ki_i / L
    A[0, 2] = g.kp_i * dr_dxo / L
    A[1] = [dr_di - 1.0, 0.0, dr_dxo]
    A[2] = [-k, 0.0, 0.0]
    ev = np.sort(np.linalg.eigvals(A).real)
    assert np.allclose(ev, np.sort([-PP.alpha_i, -PP.alpha_o, -R / L]), rtol=1e-8)
    assert np.allclose(np.linalg.eigvals(A).imag, 0.0, atol=1e-6)


def _op(s, qs=0.0, v=(1.0, -0.1)):
    w = 1 - s
    ps = 0.6 * (w / 1.2) ** 3
    return dfig_initialise(np.array(v), ps, qs, w, DP)


@pytest.mark.parametrize("mode", ["pf", "voltage"])
@pytest.mark.parametrize("s", [0.2, 0.01, -0.2])
def test_initialisation_is_steady(mode, s):
    p = RSCPIParams(mode=mode)
    op = _op(s, qs=0.0 if mode == "pf" else 0.15)
    ini = rsc_pi_initialise(op, DP, p)
    u, dw = rsc_pi_evaluate(ini.w, op.x, op.i_t, op.v_t, ini.p_ref, ini.v_ref, DP, p)
    assert np.allclose(u, op.u, atol=1e-12)
    assert np.max(np.abs(dw)) < 1e-10
    assert ini.p_ref == pytest.approx(op.ps + op.pr)


def test_pf_mode_rejects_inconsistent_q():
    with pytest.raises(ValueError, match="pf mode"):
        rsc_pi_initialise(_op(0.1, qs=0.2), DP, RSCPIParams())


def _closed_loop(s, mode="pf"):
    """DFIG + PI on a stiff bus V (fixed); Tm constant; Pref follows a cubic MPPT law
    Pref0 (omega/omega0)^3 (with Pref constant the speed mode is unstable: a constant-power load on
    a constant-torque shaft, d(-P/omega)/domega = P/omega^2 > 0). Returns the Jacobian and state."""
    p = RSCPIParams(mode=mode)
    op = _op(s)
    ini = rsc_pi_initialise(op, DP, p)
    Z = dfig_z_dq(DP)

    def f(z):
        x, w = z[:3], z[3:]
        i = np.linalg.solve(Z, x[1:] - op.v_t)
        pref = ini.p_ref * (x[0] / op.x[0]) ** 3
        u, dw = rsc_pi_evaluate(w, x, i, op.v_t, pref, ini.v_ref, DP, p)
        return np.r_[dfig_derivatives(x, i, u, op.tm, DP), dw]

    z0 = np.r_[op.x, ini.w]
    return num_jac(f, z0), f, z0


@pytest.mark.parametrize("s", [0.2, 0.1, 0.01, -0.1, -0.2])
def test_closed_loop_on_stiff_bus_has_design_modes(s):
    A, f, z0 = _closed_loop(s)
    assert np.max(np.abs(f(z0))) < 1e-10
    ev = np.linalg.eigvals(A)
    # stable (xi_v is a frozen state in pf mode: exactly one zero eigenvalue)
    nonzero = ev[np.abs(ev) > 1e-6]
    assert nonzero.size == ev.size - 1
    assert np.all(nonzero.real < 0)
    # the design modes -alpha_o (P and Q channels) and -alpha_i appear within 15 %
    # (Rs and the stator resistance drop make psi_s not exactly constant)
    for target in [PP.alpha_o, PP.alpha_i]:
        d = np.min(np.abs(nonzero + target)) / target
        assert d < 0.15, (target, np.sort_complex(nonzero))


def test_power_step_tracks_with_outer_time_constant():
    """Closed-loop step response (linearised, stiff bus): Ps follows a Pref step with ~1/alpha_o."""
    from scipy.linalg import expm
    s = 0.1
    A, f, z0 = _closed_loop(s)
    # B column: derivative of f with respect to p_ref, by finite difference via a shifted ref
    p = RSCPIParams()
    op = _op(s)
    ini = rsc_pi_initialise(op, DP, p)
    Z = dfig_z_dq(DP)

    def g(pref):
        x, w = z0[:3], z0[3:]
        i = np.linalg.solve(Z, x[1:] - op.v_t)
        u, dw = rsc_pi_evaluate(w, x, i, op.v_t, pref, None, DP, p)
        return np.r_[dfig_derivatives(x, i, u, op.tm, DP), dw]

    b = (g(ini.p_ref + 1e-6) - g(ini.p_ref - 1e-6)) / 2e-6
    # output Ps + Pr, linearised
    def y(z):
        x, w = z[:3], z[3:]
        i = np.linalg.solve(Z, x[1:] - op.v_t)
        u, _ = rsc_pi_evaluate(w, x, i, op.v_t, ini.p_ref, None, DP, p)
        return dfig_outputs(x, i, DP)[0] + dfig_rotor_power(x, i, u, DP)
    c = num_jac(y, z0)[0]
    # speed is held by Tm constant -> drop the mechanical state to keep the response electrical
    keep = np.r_[1:A.shape[0]]
    Ak, bk, ck = A[np.ix_(keep, keep)], b[keep], c[keep]
    def step(t):
        n = Ak.shape[0]
        M = np.zeros((n + 1, n + 1)); M[:n, :n] = Ak; M[:n, n] = bk
        return ck @ expm(M * t)[:n, n]
    # at t = 1/alpha_o the response reaches 1 - 1/e within 10 %; at 0.5 s it is within 2 % of 1
    assert step(1 / PP.alpha_o) == pytest.approx(1 - math.exp(-1), rel=0.1)
    assert step(0.5) == pytest.approx(1.0, abs=0.02)


def test_bad_parameters():
    with pytest.raises(CaseError, match="mode"):
        RSCPIParams(mode="q")
    with pytest.raises(CaseError, match="alpha_i"):
        RSCPIParams(alpha_i=-1.0)
    with pytest.raises(CaseError, match="power_factor"):
        RSCPIParams(power_factor=1.5)


@pytest.mark.parametrize("mode", ["pf", "voltage"])
def test_float_and_batch_paths_agree(mode):
    p = RSCPIParams(mode=mode)
    ops = [_op(s, qs=0.0 if mode == "pf" else 0.1) for s in (0.2, 0.0, -0.15)]
    inis = [rsc_pi_initialise(o, DP, p) for o in ops]
    W = np.stack([i.w for i in inis]) + 0.01
    X = np.stack([o.x for o in ops]) + 0.005
    I = np.stack([o.i_t for o in ops]); V = np.stack([o.v_t for o in ops])
    PREF = np.array([i.p_ref for i in inis]); VREF = np.array([i.v_ref for i in inis])
    U, DW = rsc_pi_evaluate(W, X, I, V, PREF, VREF, DP, p)
    assert U.shape == (3, 2) and DW.shape == (3, 6)
    assert np.array_equal(rsc_pi_output(W, X, I, V, PREF, VREF, DP, p), U)
    assert np.array_equal(rsc_pi_derivatives(W, X, I, V, PREF, VREF, DP, p), DW)
    for k in range(3):
        for sl in (np.s_[k], np.s_[k:k + 1]):
            u, dw = rsc_pi_evaluate(W[sl], X[sl], I[sl], V[sl], PREF[sl], VREF[sl], DP, p)
            assert u.shape == U[sl].shape and dw.shape == DW[sl].shape
            assert np.allclose(u, U[sl], rtol=1e-13, atol=1e-14)
            assert np.allclose(dw, DW[sl], rtol=1e-13, atol=1e-14)
    # the rotor power fed to the filter is the DFIG's own rotor power of the output voltage
    pr = dfig_rotor_power(X, I, U, DP)
    assert np.allclose(DW[:, 5], (pr - W[:, 5]) / p.t_pr, rtol=1e-12)


@pytest.mark.parametrize("s", [0.2, 0.1, 0.01, -0.1, -0.2])
def test_voltage_mode_on_thevenin_bus_is_stable(s):
    """Voltage regulation through X_th = 0.25 (the design value of x_th): steady init and a stable
    closed loop (the MPPT cubic reference holds the speed mode)."""
    p = RSCPIParams(mode="voltage")
    zth = np.array([[0.0, 0.25], [-0.25, 0.0]])   # V_T = V_inf + Zth I (generator convention)
    Z = dfig_z_dq(DP)
    op = _op(s, qs=0.1)
    vinf = op.v_t - zth @ op.i_t
    ini = rsc_pi_initialise(op, DP, p)
    assert ini.v_ref == pytest.approx(np.hypot(*op.v_t) + p.x_droop * op.qs)

    def f(z, vinf=vinf):
        x, w = z[:3], z[3:]
        i = np.linalg.solve(Z + zth, x[1:] - vinf)
        v = x[1:] - Z @ i
        pref = ini.p_ref * (x[0] / op.x[0]) ** 3
        u, dw = rsc_pi_evaluate(w, x, i, v, pref, ini.v_ref, DP, p)
        return np.r_[dfig_derivatives(x, i, u, op.tm, DP), dw]

    z0 = np.r_[op.x, ini.w]
    assert np.max(np.abs(f(z0))) < 1e-10
    ev = np.linalg.eigvals(num_jac(f, z0))
    assert np.all(ev.real < 0)
