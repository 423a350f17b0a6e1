"""Synchronous machine, both models (subtransient and the one-axis Eq. 4-6): blocks vs numerical
Jacobian, initialisation, the one-axis reduction, errors."""
import dataclasses
import math

from functools import partial

import numpy as np
import pytest

from envs.constants import OMEGA0
from envs.errors import CaseError
from envs.sg import (SGParams, sg_derivatives, sg_emf, sg_initialise, sg_outputs, sg_pm_column,
                     sg_small_signal, sg_terminal_voltage, sg_z_dq)
from envs.dfig import stator_power
from numjac import central_jacobian

P6 = SGParams()
P1 = SGParams(model="one-axis")
P = P1
MODELS = pytest.mark.parametrize("P", [P6, P1], ids=["subtransient", "one-axis"])


num_jac = partial(central_jacobian, h=1e-6, relative=True)


def rel_err(a, b):
    return np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)


# Kundur-like dispatch: 700 MW, 185 Mvar on 900 MVA at 1.03 pu, angle 20 degrees
V = 1.03 * np.array([math.cos(math.radians(20.0)), math.sin(math.radians(20.0))])
OPS = [(V, 700 / 900, 185 / 900), (np.array([1.0, 0.0]), 0.5, -0.1), (np.array([0.98, -0.3]), 0.9, 0.3)]


@MODELS
@pytest.mark.parametrize("v,pe,qe", OPS)
def test_initialisation_is_a_steady_state(v, pe, qe, P):
    op = sg_initialise(v, pe, qe, P)
    dx = sg_derivatives(op.x, op.i_t, op.u, op.pm, P)
    assert np.max(np.abs(dx)) < 1e-10
    assert np.allclose(sg_outputs(op.x, op.i_t, P), [pe, qe], atol=1e-12)
    assert np.allclose(stator_power(op.v_t, op.i_t), [pe, qe], atol=1e-12)
    assert np.allclose(sg_terminal_voltage(op.x, op.i_t, P), op.v_t, atol=1e-12)
    # Eq. 10: E'' = V_T + Z_dq I_T
    assert np.allclose(sg_emf(op.x, P), op.v_t + sg_z_dq(P) @ op.i_t, atol=1e-12)
    # independent phasor check: the EMF behind Ra + j Xq is aligned with the q axis
    vc = complex(*v)
    ic = ((pe + 1j * qe) / vc).conjugate()
    ra = P.ra if P.model == "subtransient" else 0.0
    eQ = vc + (ra + 1j * P.xq) * ic
    assert op.x[0] == pytest.approx(math.atan2(eQ.imag, eQ.real))
    # back to XY with the README's T(delta): the same voltage phasor
    c, s = math.cos(op.x[0]), math.sin(op.x[0])
    T = np.array([[c, s], [s, -c]])
    assert np.allclose(T @ op.v_t, v, atol=1e-12)
    # steady field voltage: Efd = E_Q magnitude + (Xd - Xq) Id (classical phasor result)
    assert op.u[0] == pytest.approx(abs(eQ) + (P.xd - P.xq) * op.i_t[1], abs=1e-12)


@MODELS
@pytest.mark.parametrize("v,pe,qe", OPS)
def test_analytic_blocks_equal_numerical_jacobian(v, pe, qe, P):
    op = sg_initialise(v, pe, qe, P)
    # off the operating point (speed, damper fluxes) so that D, omega and every coupling is exercised
    x0 = op.x + np.array([0.0, 0.0, 0.01, 0.02, -0.03, 0.04])[:P.n_states]
    Pd = dataclasses.replace(P, d=2.0)
    blk = sg_small_signal(x0, op.i_t, op.u, Pd)
    A1 = num_jac(lambda x: sg_derivatives(x, op.i_t, op.u, op.pm, Pd), x0)
    A2 = num_jac(lambda i: sg_derivatives(x0, i, op.u, op.pm, Pd), op.i_t)
    B = num_jac(lambda u: sg_derivatives(x0, op.i_t, u, op.pm, Pd), op.u)
    E = num_jac(lambda t: sg_derivatives(x0, op.i_t, op.u, t[0], Pd), [op.pm])
    C1 = num_jac(lambda x: sg_outputs(x, op.i_t, Pd), x0)
    C2 = num_jac(lambda i: stator_power(sg_terminal_voltage(x0, i, Pd), i), op.i_t)
    for name, ana, num in [("A1", blk.A1, A1), ("A2", blk.A2, A2), ("B", blk.B, B),
                           ("C1", blk.C1, C1), ("C2", blk.C2, C2), ("E", sg_pm_column(Pd), E)]:
        assert rel_err(ana, num) < 1e-6, name
    assert rel_err(blk.Z_dq, -num_jac(lambda i: sg_terminal_voltage(x0, i, Pd), op.i_t)) < 1e-8


def test_smib_synchronising_torque_positive():
    """Classical check: on an infinite bus through X_e, the A1 + A2 M system has an electromechanical
    pair with frequency close to sqrt(OMEGA0 K1 / (2H)), K1 the synchronising coefficient."""
    xe = 0.5
    op = sg_initialise(np.array([1.0, 0.0]), 0.7, 0.1, P)  # terminal = bus; recompute with Vinf
    # infinite bus behind xe: Vinf = Vt - j xe I
    vt = complex(*(np.array([[math.cos(op.x[0]), math.sin(op.x[0])],
                             [math.sin(op.x[0]), -math.cos(op.x[0])]]) @ op.v_t))
    it = ((0.7 + 0.1j) / vt).conjugate()
    vinf = vt - 1j * xe * it

    def currents(x):
        # solve E' = V + Z I with V = T(delta)(Vinf + j xe I_XY) in the rotor frame
        d = x[0]
        c, s = math.cos(d), math.sin(d)
        T = np.array([[c, s], [s, -c]])
        Zxy = np.array([[0.0, -xe], [xe, 0.0]])  # j xe in real form
        # V_dq = T (Vinf_xy + Zxy T I_dq)  => (Z_dq + T Zxy T) I = E' - T Vinf_xy
        M = sg_z_dq(P) + T @ Zxy @ T
        return np.linalg.solve(M, sg_emf(x, P) - T @ np.array([vinf.real, vinf.imag]))

    i0 = currents(op.x)
    assert np.allclose(i0, op.i_t, atol=1e-10)
    f = lambda x: sg_derivatives(x, currents(x), op.u, op.pm, P)
    A = num_jac(f, op.x)
    blk = sg_small_signal(op.x, op.i_t, op.u, P)
    Mx = num_jac(currents, op.x)
    assert rel_err(blk.A1 + blk.A2 @ Mx, A) < 1e-6
    ev = np.linalg.eigvals(A)
    osc = ev[np.abs(ev.imag) > 1.0]
    assert osc.size == 2
    # K1 = dPe/ddelta at constant E'q (numerical), independent of the blocks
    pe = lambda dl: sg_outputs(np.array([dl, op.x[1], 1.0]), currents(np.array([dl, op.x[1], 1.0])), P)[0]
    k1 = (pe(op.x[0] + 1e-6) - pe(op.x[0] - 1e-6)) / 2e-6
    assert k1 > 0
    assert abs(osc[0].imag) == pytest.approx(math.sqrt(OMEGA0 * k1 / (2 * P.h)), rel=0.05)


@pytest.mark.parametrize("field,value", [("xd", -1.0), ("xdp", float("nan")), ("h", 0.0),
                                         ("d", -1.0), ("xdp", 2.0)])
def test_bad_parameters_raise(field, value):
    with pytest.raises(CaseError, match=field):
        SGParams(**{field: value})


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="v_xy"):
        sg_initialise([1.0, float("inf")], 0.5, 0.0, P)
    with pytest.raises(ValueError, match="non-zero"):
        sg_initialise([0.0, 0.0], 0.5, 0.0, P)
    with pytest.raises(ValueError, match="pe"):
        sg_initialise([1.0, 0.0], "a", 0.0, P)


@MODELS
def test_float_and_batch_paths_agree(P):
    ops = [sg_initialise(v, pe, qe, P) for v, pe, qe in OPS]
    X = np.stack([o.x for o in ops]) + np.array([0.01, 0.02, 0.003, 0.01, -0.02, 0.01])[:P.n_states]
    I = np.stack([o.i_t for o in ops]); U = np.stack([o.u for o in ops]); PM = np.array([o.pm for o in ops])
    D = sg_derivatives(X, I, U, PM, P); Y = sg_outputs(X, I, P); V = sg_terminal_voltage(X, I, P)
    for k in range(len(ops)):
        for sl in (np.s_[k], np.s_[k:k + 1]):
            assert np.allclose(sg_derivatives(X[sl], I[sl], U[sl], PM[sl], P), D[sl], rtol=1e-14, atol=1e-15)
            assert np.allclose(sg_outputs(X[sl], I[sl], P), Y[sl], rtol=1e-14, atol=1e-15)
            assert np.allclose(sg_terminal_voltage(X[sl], I[sl], P), V[sl], rtol=1e-14, atol=1e-15)
            assert sg_derivatives(X[sl], I[sl], U[sl], PM[sl], P).shape == D[sl].shape
    assert np.allclose(sg_derivatives(X[0], I[0], float(U[0, 0]), float(PM[0]), P), D[0])


def test_one_axis_is_the_reduction_of_the_subtransient_equations():
    """The one-axis model (Eq. 4-6) equals the subtransient equations with X''d = X'd,
    X''q = X'q = Xq and Ra = 0, where E'd = 0 stays 0 and psi1d, psi2q do not enter."""
    red = SGParams(xdpp=P1.xdp, xqp=P1.xq, xqpp=P1.xq, ra=0.0)
    rng = np.random.default_rng(0)
    for v, pe, qe in OPS:
        op1, op6 = sg_initialise(v, pe, qe, P1), sg_initialise(v, pe, qe, red)
        assert np.allclose(op6.x[:3], op1.x, atol=1e-14) and op6.x[3] == 0.0
        assert op6.u[0] == pytest.approx(op1.u[0], abs=1e-14) and op6.pm == pytest.approx(op1.pm, abs=1e-14)
        x1 = op1.x + rng.normal(scale=0.05, size=3)
        i_t = op1.i_t + rng.normal(scale=0.05, size=2)
        x6 = np.concatenate([x1, [0.0], rng.normal(size=2)])   # any damper fluxes
        assert np.allclose(sg_derivatives(x6, i_t, op1.u, op1.pm, red)[:4],
                           np.append(sg_derivatives(x1, i_t, op1.u, op1.pm, P1), 0.0), rtol=1e-13, atol=1e-14)
        assert np.allclose(sg_outputs(x6, i_t, red), sg_outputs(x1, i_t, P1), rtol=1e-13, atol=1e-14)
        assert np.allclose(sg_emf(x6, red), sg_emf(x1, P1), atol=1e-14)
    assert np.allclose(sg_z_dq(red), sg_z_dq(P1))


def test_subtransient_stator_is_a_source_behind_the_subtransient_reactance():
    """Kundur's data have X''d = X''q: Z_dq = [[Ra, X''], [-X'', Ra]] commutes with the
    rotation, i.e. the stator is the phasor source E'' behind Ra + j X'' (no saliency)."""
    z = sg_z_dq(P6)
    assert np.array_equal(z, [[P6.ra, P6.xdpp], [-P6.xqpp, P6.ra]])
    J = np.array([[0.0, -1.0], [1.0, 0.0]])
    assert np.allclose(z @ J, J @ z)
    assert P1.n_states == 3 and P6.n_states == 6
    assert P6.state_names == ("delta", "Eq", "omega", "Ed", "psi1d", "psi2q")


@pytest.mark.parametrize("kw,match", [({"model": "two-axis"}, "model"), ({"xdpp": 0.35}, "xdpp <= xdp"),
                                      ({"xl": 0.3}, "xl < xdpp"), ({"xqp": 1.8}, "xqp <= xq"),
                                      ({"td0pp": 9.0}, "td0pp < td0p"), ({"ra": -0.1}, "ra"),
                                      ({"tq0pp": 0.0}, "tq0pp")])
def test_bad_subtransient_parameters_raise(kw, match):
    with pytest.raises(CaseError, match=match):
        SGParams(**kw)


def test_state_of_the_wrong_model_raises():
    op = sg_initialise(V, 0.7, 0.1, P6)
    with pytest.raises(ValueError, match="6 states"):
        sg_derivatives(op.x[:3], op.i_t, op.u, op.pm, P6)
    with pytest.raises(ValueError, match="3 states"):
        sg_outputs(op.x, op.i_t, P1)
