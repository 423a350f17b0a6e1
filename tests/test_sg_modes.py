"""The subtransient SG's modes: the nonlinear machine's ring-down on an infinite bus against the
eigenvalues of its analytic small-signal model (frequency and damping of the electromechanical
mode), and what the damper windings do to that mode.

System: one Kundur machine (``SGParams()``, reference-data.md section 4) on an infinite bus through
``X_E = 0.65`` pu (transformer 0.15 + line 0.5, the network of Kundur's Examples 12.2-12.3 on the
machine base), dispatched at P = 0.9, Q = 0.3 pu with Et = 1.0 pu (the same examples' operating
point), constant field voltage and mechanical power, D = 0.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from envs.sg import SGParams, sg_derivatives, sg_emf, sg_initialise, sg_small_signal, sg_z_dq
from numjac import central_jacobian

XE = 0.65
P_OP, Q_OP, ET = 0.9, 0.3, 1.0


def smib(p):
    """``(op, currents, f, A)``: operating point, the stator currents of a state, the nonlinear
    right-hand side and the analytic state matrix ``A1 + A2 dI/dx`` of the machine on the bus."""
    op = sg_initialise(np.array([ET, 0.0]), P_OP, Q_OP, p)
    it = ((P_OP + 1j * Q_OP) / ET).conjugate()
    vinf = ET - 1j * XE * it                     # the infinite bus behind j X_E
    zxy = np.array([[0.0, -XE], [XE, 0.0]])      # j X_E in real [X, Y] form

    def currents(x):
        c, s = math.cos(x[0]), math.sin(x[0])
        T = np.array([[c, s], [s, -c]])
        # E'' = V_T + Z_dq I_T with V_T = T (Vinf + j X_E I_XY), I_XY = T I_T
        return np.linalg.solve(sg_z_dq(p) + T @ zxy @ T, sg_emf(x, p) - T @ np.array([vinf.real, vinf.imag]))

    assert np.allclose(currents(op.x), op.i_t, atol=1e-12)
    f = lambda x: sg_derivatives(x, currents(x), op.u, op.pm, p)  # noqa: E731
    blk = sg_small_signal(op.x, op.i_t, op.u, p)
    A = blk.A1 + blk.A2 @ central_jacobian(currents, op.x, h=1e-6, relative=True)
    return op, currents, f, A


def em_mode(A):
    """The electromechanical eigenvalue (the only one with 0.3 < f < 3 Hz, upper half plane) and
    its eigenvector."""
    ev, V = np.linalg.eig(A)
    k = [i for i in range(ev.size) if ev[i].imag > 2 * math.pi * 0.3 and ev[i].imag < 2 * math.pi * 3.0]
    assert len(k) == 1, ev
    return ev[k[0]], V[:, k[0]]


def ring_down(p, eps):
    """Nonlinear response from ``x0 + eps Re(v)`` (v the EM eigenvector scaled to a unit rotor-angle
    entry): the linear model answers with that mode alone, so the speed deviation is one damped
    sinusoid. Returns ``(lam, sigma, omega_d)``: the linear eigenvalue and the decay rate and damped
    frequency measured on the nonlinear trajectory (zero crossings and peaks of omega - 1)."""
    op, _, f, A = smib(p)
    lam, v = em_mode(A)
    v = v / v[0]
    x0 = op.x + eps * v.real
    T_end = 3 * 2 * math.pi / lam.imag
    sol = solve_ivp(lambda t, x: f(x), (0.0, T_end), x0, method="DOP853", rtol=1e-11, atol=1e-13,
                    dense_output=True)
    assert sol.success
    t = np.linspace(0.0, T_end, 301)         # ~50 points per half period: brackets every crossing
    dw = sol.sol(t)[2] - 1.0
    acc = np.array([f(sol.sol(ti))[2] for ti in t])       # d omega / dt
    zc = [brentq(lambda s: sol.sol(s)[2] - 1.0, t[i], t[i + 1], xtol=1e-14)
          for i in range(t.size - 1) if dw[i] * dw[i + 1] < 0]
    pk = [brentq(lambda s: f(sol.sol(s))[2], t[i], t[i + 1], xtol=1e-14)
          for i in range(t.size - 1) if acc[i] * acc[i + 1] < 0]
    omega_d = math.pi / np.mean(np.diff(zc))
    peaks = np.array([sol.sol(s)[2] - 1.0 for s in pk])
    # successive peaks alternate in sign, half a period apart: |x_{k+1} / x_k| = exp(sigma pi / omega_d)
    sigma = np.mean(np.log(np.abs(peaks[1:] / peaks[:-1]))) * omega_d / math.pi
    return lam, sigma, omega_d


@pytest.mark.parametrize("model", ["subtransient", "one-axis"])
def test_ring_down_matches_the_linear_electromechanical_mode(model):
    """Tolerance: an oscillation's frequency and decay depend on its amplitude at second order
    (the shift is even in the amplitude), here rotor-angle amplitude eps = 1e-3 rad; the
    coefficients are O(1) (sin(delta) = delta - delta^3/6, products of state deviations) times
    omega_d < 10 rad/s, so the bound 100 eps^2 = 1e-4 relative, on the frequency and on the decay
    rate (in units of omega_d). Integration (rtol 1e-11) and the crossing search (1e-14 s) are far
    below it. A linear model off by 1 % in one coupling moves the mode by more than that."""
    eps = 1e-3
    lam, sigma, omega_d = ring_down(SGParams(model=model), eps)
    assert omega_d == pytest.approx(lam.imag, rel=100 * eps ** 2)
    assert abs(sigma - lam.real) < 100 * eps ** 2 * lam.imag


def test_damper_windings_damp_the_electromechanical_mode():
    """With D = 0 and constant Efd the only damping of the swing is the rotor circuits': the
    damper windings add to the field winding's, so the subtransient machine's mode is better
    damped than the one-axis machine's (Kundur Sec. 12.3-12.4: the amortisseurs' damping torque).
    Here (Kundur data, X_E = 0.65): damping ratio 0.037 against 0.029, 0.75 Hz."""
    z = {}
    for model in ("subtransient", "one-axis"):
        lam, _ = em_mode(smib(SGParams(model=model))[3])
        z[model] = -lam.real / abs(lam)
    assert z["one-axis"] > 0.0
    assert z["subtransient"] > z["one-axis"]
