"""Exciter/AVR, PSS and governor: frequency response vs scipy, steady states, SMIB damping."""
import math

from functools import partial

import numpy as np
import pytest
from scipy import signal
from scipy.optimize import fsolve

from envs.errors import CaseError
from envs.sg import SGParams, sg_derivatives, sg_emf, sg_initialise, sg_z_dq
from envs.sg_controls import (ExciterParams, GovernorParams, PSSParams, exciter_derivatives,
                              exciter_efd, exciter_initialise, governor_derivatives,
                              governor_initialise, pss_derivatives, pss_initialise, pss_output,
                              pss_transfer_function)
from numjac import central_jacobian


num_jac = partial(central_jacobian, h=1e-6)


def test_pss_frequency_response_equals_scipy():
    p = PSSParams()
    z0 = pss_initialise(p)
    w0 = 1.0
    # the PSS code is linear inside its limits: extract (A, B, C, D) by differentiation
    A = num_jac(lambda z: pss_derivatives(z, w0, p), z0)
    B = num_jac(lambda w: pss_derivatives(z0, 1.0 + w[0], p), [0.0])
    C = num_jac(lambda z: np.atleast_1d(pss_output(z, w0, p)), z0)
    D = num_jac(lambda w: np.atleast_1d(pss_output(z0, 1.0 + w[0], p)), [0.0])
    omegas = np.logspace(-3, 3, 200)
    H = np.array([(C @ np.linalg.solve(1j * w * np.eye(3) - A, B) + D)[0, 0] for w in omegas])
    # independent: scipy's response of the hand-written transfer function
    num = 20.0 * 10.0 * np.polymul(np.polymul([1.0, 0.0], [0.05, 1.0]), [3.0, 1.0])
    den = np.polymul(np.polymul([10.0, 1.0], [0.02, 1.0]), [5.4, 1.0])
    _, Hs = signal.freqs(num, den, worN=omegas)
    assert np.max(np.abs(H - Hs) / np.abs(Hs)) < 1e-6
    n2, d2 = pss_transfer_function(p)
    assert np.allclose(n2, num) and np.allclose(d2, den)
    # phase lead of the first stage near 1/sqrt(T1 T2) = 31.6 rad/s is positive
    assert np.angle(H[np.argmin(np.abs(omegas - 31.6))]) > 0


def test_pss_limit():
    p = PSSParams()
    assert pss_output(np.zeros(3), 1.1, p) == pytest.approx(0.2)
    assert pss_output(np.zeros(3), 0.9, p) == pytest.approx(-0.2)


def test_exciter_steady_state():
    p = ExciterParams()
    z, vref = exciter_initialise(1.03, 2.2, p)
    assert np.allclose(exciter_derivatives(z, 1.03, p), 0.0)
    assert exciter_efd(z, 0.0, vref, p) == pytest.approx(2.2)
    assert vref - 1.03 == pytest.approx(2.2 / 200.0)
    assert exciter_efd(z, 0.0, vref + 1.0, p) == pytest.approx(7.0)  # limited
    with pytest.raises(ValueError, match="limits"):
        exciter_initialise(1.0, 9.0, p)


def test_governor_droop_and_time_constants():
    p = GovernorParams()
    z, pref = governor_initialise(0.7, p)
    assert np.allclose(governor_derivatives(z, 1.0, pref, p), 0.0)
    # new equilibrium at omega = 1.002: Pm = 0.7 - 0.002/0.05 = 0.66 (solved, not assumed)
    zs = fsolve(lambda z: governor_derivatives(z, 1.002, pref, p), z)
    assert zs[1] == pytest.approx(0.7 - 0.002 / 0.05, abs=1e-10)
    A = num_jac(lambda z: governor_derivatives(z, 1.0, pref, p), z)
    assert np.allclose(np.sort(np.linalg.eigvals(A).real), [-1 / 0.2, -1 / 0.5])
    # limit holding
    d = governor_derivatives(np.array([p.p_max, p.p_max]), 0.9, p.p_max, p)
    assert d[0] == 0.0


def _smib(with_pss, model, xe=0.5, pe=0.7, qe=0.2):
    """SG + exciter (+ PSS) on an infinite bus behind xe (machine pu); states
    [machine states, v_m, (x_w, x_1, x_2)]."""
    sp, ep, pp = SGParams(model=model, d=0.0), ExciterParams(), PSSParams()
    n = sp.n_states
    op = sg_initialise(np.array([1.0, 0.0]), pe, qe, sp)
    c, s = math.cos(op.x[0]), math.sin(op.x[0])
    vt = complex(*(np.array([[c, s], [s, -c]]) @ op.v_t))
    it = ((pe + 1j * qe) / vt).conjugate()
    vinf = vt - 1j * xe * it
    zx, vref = exciter_initialise(abs(vt), op.u[0], ep)
    Zxy = np.array([[0.0, -xe], [xe, 0.0]])

    def f(z):
        x = z[:n]
        c, s = math.cos(x[0]), math.sin(x[0])
        T = np.array([[c, s], [s, -c]])
        i = np.linalg.solve(sg_z_dq(sp) + T @ Zxy @ T, sg_emf(x, sp) - T @ np.array([vinf.real, vinf.imag]))
        v = sg_emf(x, sp) - sg_z_dq(sp) @ i
        vs = pss_output(z[n + 1:n + 4], x[2], pp) if with_pss else 0.0
        efd = exciter_efd(z[n:n + 1], vs, vref, ep)
        out = [sg_derivatives(x, i, np.array([efd]), op.pm, sp), exciter_derivatives(z[n:n + 1], np.hypot(*v), ep)]
        if with_pss:
            out.append(pss_derivatives(z[n + 1:n + 4], x[2], pp))
        return np.concatenate(out)

    z0 = np.r_[op.x, zx, np.zeros(3) if with_pss else []]
    return f, z0


def _em_mode_damping(f, z0):
    ev = np.linalg.eigvals(num_jac(f, z0))
    osc = ev[(np.abs(ev.imag) > 2.0) & (np.abs(ev.imag) < 20.0)]
    lam = osc[np.argmax(osc.real)]   # the least-damped oscillation: the electromechanical mode
    return -lam.real / abs(lam), ev


@pytest.mark.parametrize("model", ["subtransient", "one-axis"])
def test_avr_steady_state_and_pss_adds_damping(model):
    f, z0 = _smib(False, model)
    assert np.max(np.abs(f(z0))) < 1e-10
    f2, z2 = _smib(True, model)
    assert np.max(np.abs(f2(z2))) < 1e-10
    zeta_avr, _ = _em_mode_damping(f, z0)
    zeta_pss, ev = _em_mode_damping(f2, z2)
    # the classic result: a high-gain static exciter erodes the electromechanical damping; the
    # speed PSS restores it
    assert zeta_pss > zeta_avr + 0.05
    assert np.all(ev.real < 0)


def test_bad_parameters():
    with pytest.raises(CaseError, match="ka"):
        ExciterParams(ka=-1)
    with pytest.raises(CaseError, match="efd_min"):
        ExciterParams(efd_min=8.0)
    with pytest.raises(CaseError, match="tw"):
        PSSParams(tw=float("nan"))
    with pytest.raises(CaseError, match="r"):
        GovernorParams(r=0.0)
