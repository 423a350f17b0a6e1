"""Aerodynamics, MPPT characteristic and its inverses, pitch loop."""
import math

import numpy as np
import pytest

from envs.errors import CaseError
from envs.turbine import (PitchParams, TurbineParams, aero_power, aero_torque,
                          aero_torque_partials, cp, cp_max, cp_partials, mppt_power,
                          mppt_power_slope, mppt_speed, pitch_command, pitch_derivatives,
                          pitch_for_power, pitch_gains, pitch_initialise, tip_speed_ratio,
                          turbine_operating_point, wind_for_power, wind_for_slip)

TP = TurbineParams()


def test_cp_max_about_048_at_lambda_81():
    lam_n, cp_n = cp_max(TP)
    assert cp_n == pytest.approx(0.48, abs=0.005)
    assert lam_n == pytest.approx(8.1, abs=0.05)
    # independent: dense grid search on the hand-written formula
    lam = np.linspace(2, 15, 130001)
    inv = 1 / lam - 0.035
    c = 0.5176 * (116 * inv - 5) * np.exp(-21 * inv) + 0.0068 * lam
    assert cp_n == pytest.approx(c.max(), abs=1e-9)
    assert lam_n == pytest.approx(lam[c.argmax()], abs=2e-4)
    # pitching reduces Cp at the optimum
    assert cp(lam_n, 5.0) < cp(lam_n, 0.0)


def test_cp_and_torque_partials_against_finite_differences():
    h = 1e-6
    for lam, beta in [(8.0, 0.0), (6.0, 3.0), (10.0, 12.0)]:
        dl, db = cp_partials(lam, beta)
        assert dl == pytest.approx((cp(lam + h, beta) - cp(lam - h, beta)) / (2 * h), rel=1e-6, abs=1e-9)
        assert db == pytest.approx((cp(lam, beta + h) - cp(lam, beta - h)) / (2 * h), rel=1e-6, abs=1e-9)
    for w, v, b in [(1.0, 10.0, 0.0), (1.21, 16.0, 3.0), (0.8, 7.0, 1.0)]:
        dw, dv, db = aero_torque_partials(w, v, b)
        assert dw == pytest.approx((aero_torque(w + h, v, b) - aero_torque(w - h, v, b)) / (2 * h), rel=1e-6)
        assert dv == pytest.approx((aero_torque(w, v + h, b) - aero_torque(w, v - h, b)) / (2 * h), rel=1e-6)
        assert db == pytest.approx((aero_torque(w, v, b + h) - aero_torque(w, v, b - h)) / (2 * h), rel=1e-6)


def test_base_wind_point():
    # at 12 m/s and 1.2 pu speed: 0.73 pu of the turbine = 0.657 pu of the machine
    assert tip_speed_ratio(1.2, 12.0) == pytest.approx(cp_max(TP)[0])
    assert aero_power(1.2, 12.0, 0.0) == pytest.approx(0.73 * 0.9)
    # cubic law along optimal lambda
    assert aero_power(0.9, 9.0, 0.0) == pytest.approx(0.73 * 0.9 * (9 / 12) ** 3)


def test_tracking_characteristic_shape():
    assert mppt_power(0.6) == 0.0
    assert mppt_power(1.0) == pytest.approx(0.9 * 0.73 / 1.2 ** 3)
    assert mppt_power(1.3) == pytest.approx(0.9)
    w = np.linspace(0.69, 1.25, 2001)
    pw = mppt_power(w)
    assert np.all(np.diff(pw) >= -1e-15)           # monotone
    assert np.max(np.abs(np.diff(pw))) < 0.02       # continuous at the breakpoints
    # slope equals finite differences away from breakpoints
    for wi in [0.705, 0.9, 1.1, 1.205]:
        fd = (mppt_power(wi + 1e-7) - mppt_power(wi - 1e-7)) / 2e-7
        assert mppt_power_slope(wi) == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("s", [0.2, 0.1, 0.01, -0.1, -0.2, 0.25, -0.205])
def test_wind_for_slip_round_trips(s):
    v = wind_for_slip(s)
    w = mppt_speed(v)
    assert w == pytest.approx(1.0 - s, abs=1e-10)
    # the equilibrium is real: aero power equals the set point there
    assert aero_power(w, v, 0.0) == pytest.approx(mppt_power(w), abs=1e-12)


@pytest.mark.parametrize("pref", [0.2484, 0.4134, 0.5304, 0.5501, 0.8981, 0.2769])
def test_wind_for_power_round_trips(pref):
    v = wind_for_power(pref)
    assert mppt_power(mppt_speed(v)) == pytest.approx(pref, abs=1e-10)


def test_losses_shift_the_equilibrium():
    v0 = wind_for_slip(0.1)
    v1 = wind_for_slip(0.1, p_loss=0.01)
    assert v1 > v0
    assert mppt_speed(v1, p_loss=0.01) == pytest.approx(0.9, abs=1e-10)


def test_above_rated_and_below_cut_in():
    with pytest.raises(ValueError, match="rated"):
        mppt_speed(20.0)
    with pytest.raises(ValueError, match="cut-in"):
        mppt_speed(2.0)
    with pytest.raises(ValueError, match="MPPT range"):
        wind_for_slip(-0.3)
    op = turbine_operating_point(16.0)
    assert op.omega == TP.speed_d and op.beta > 0
    assert aero_power(op.omega, 16.0, op.beta) == pytest.approx(0.9, abs=1e-10)
    op2 = turbine_operating_point(9.0)
    assert op2.beta == 0.0 and op2.omega == pytest.approx(mppt_speed(9.0))


def test_pitch_gains_formula_and_defaults():
    kp, ki = pitch_gains()
    pp = PitchParams()
    assert pp.kp == pytest.approx(kp, rel=1e-3)
    assert pp.ki == pytest.approx(ki, rel=1e-3)
    # closed-loop poles of the design model: s^2 - g Kp s - g Ki, g = dTm/dbeta / 2H
    beta0 = pitch_for_power(1.21, 16.0, 0.9)
    g = aero_torque_partials(1.21, 16.0, beta0)[2] / (2 * (0.685 + 4.32))
    ev = np.linalg.eigvals(np.array([[0.0, 1.0], [g * ki, g * kp]]))
    wn = np.sqrt(np.prod(np.abs(ev)))
    zeta = -ev.real[0] / wn
    assert wn == pytest.approx(0.6, rel=1e-9) and zeta == pytest.approx(0.7, rel=1e-9)


def test_pitch_loop_steady_states_and_antiwindup():
    pp = PitchParams()
    z = pitch_initialise(0.0, 1.1, pp)
    assert np.allclose(pitch_derivatives(z, 1.1, pp), 0.0)  # below rated: held at 0
    z = pitch_initialise(3.0, pp.omega_ref, pp)
    assert np.allclose(pitch_derivatives(z, pp.omega_ref, pp), 0.0)
    assert pitch_command(z, pp.omega_ref, pp) == pytest.approx(3.0)
    # rate limit
    d = pitch_derivatives(np.array([0.0, 0.0]), pp.omega_ref + 0.1, pp)
    assert d[0] == pytest.approx(pp.rate_max)
    # at the upper limit with positive error the integrator stops
    d = pitch_derivatives(np.array([45.0, 45.0]), pp.omega_ref + 0.01, pp)
    assert d[1] == 0.0


def test_bad_parameters_raise():
    with pytest.raises(CaseError, match="v_base"):
        TurbineParams(v_base=-1.0)
    with pytest.raises(CaseError, match="speed_a"):
        TurbineParams(speed_b=0.6)
    with pytest.raises(CaseError, match="c must"):
        TurbineParams(c=(1.0, 2.0))
    with pytest.raises(CaseError, match="kp"):
        PitchParams(kp=float("nan"))
    with pytest.raises(ValueError, match="finite"):
        wind_for_slip(float("nan"))
    with pytest.raises(ValueError, match="power set point"):
        wind_for_power(0.95)


def test_float_and_batch_paths_agree():
    W = np.array([0.65, 0.705, 0.9, 1.1, 1.205, 1.25])
    Vw = np.array([6.0, 7.5, 9.0, 11.0, 14.0, 16.0])
    B = np.array([0.0, 0.0, 1.0, 0.0, 2.0, 5.0])
    T = aero_torque(W, Vw, B); Pm = mppt_power(W)
    pp = PitchParams()
    Z = np.array([[0.0, 0.0], [1.0, 2.0], [45.0, 45.0], [3.0, -1.0], [0.5, 0.4], [2.0, 2.0]])
    Om = np.array([1.1, 1.22, 1.3, 1.2, 1.21, 1.25])
    D = pitch_derivatives(Z, Om, pp)
    for k in range(W.size):
        assert aero_torque(W[k], Vw[k], B[k]) == pytest.approx(T[k], rel=1e-14)
        assert aero_torque(float(W[k]), float(Vw[k]), float(B[k])) == pytest.approx(T[k], rel=1e-14)
        assert np.shape(aero_torque(W[k:k + 1], Vw[k:k + 1], B[k:k + 1])) == (1,)
        assert mppt_power(W[k]) == pytest.approx(Pm[k], rel=1e-14, abs=1e-15)
        assert np.shape(mppt_power(W[k:k + 1])) == (1,)
        assert np.allclose(pitch_derivatives(Z[k], Om[k], pp), D[k], rtol=1e-14)
        assert pitch_derivatives(Z[k:k + 1], Om[k:k + 1], pp).shape == (1, 2)


def test_two_mass_drive_train():
    from envs.constants import OMEGA0
    from envs.dfig import DFIGParams, dfig_derivatives, dfig_initialise
    from envs.turbine import TwoMassParams, shaft_torque, two_mass_derivatives, two_mass_initialise
    tm2 = TwoMassParams()
    dp = DFIGParams(h=tm2.h_gen)
    # a steady DFIG state at omega 0.9 with the aero torque as Tm (losses included by Tm itself)
    op = dfig_initialise(np.array([1.0, 0.0]), 0.3, 0.0, 0.9, dp)
    z = two_mass_initialise(0.9, op.tm, tm2)
    tsh = shaft_torque(z, 0.9, tm2)
    assert tsh == pytest.approx(op.tm)
    assert np.allclose(two_mass_derivatives(z, 0.9, op.tm, tm2), 0.0)
    assert np.allclose(dfig_derivatives(op.x, op.i_t, op.u, tsh, dp), 0.0, atol=1e-10)
    # torsional mode with constant Te and constant T_aero: states [omega_t, theta, omega_r]

    def f(s):
        zt, wr = s[:2], s[2]
        d = two_mass_derivatives(zt, wr, op.tm, tm2)
        dwr = (shaft_torque(zt, wr, tm2) - op.tm) / (2 * tm2.h_gen)
        return np.r_[d, dwr]

    s0 = np.r_[z, 0.9]
    J = np.zeros((3, 3))
    for j in range(3):
        e = np.zeros(3); e[j] = 1e-6
        J[:, j] = (f(s0 + e) - f(s0 - e)) / 2e-6
    ev = np.linalg.eigvals(J)
    osc = np.sort_complex(ev[np.abs(ev.imag) > 1e-6])
    m = 1 / (2 * tm2.h_turbine) + 1 / (2 * tm2.h_gen)
    ref = np.sort_complex(np.roots([1.0, tm2.d_shaft * m, OMEGA0 * tm2.k_shaft * m]))
    assert np.allclose(osc, ref, rtol=1e-6)
    assert abs(ref[0].imag) / (2 * math.pi) == pytest.approx(3.0, abs=0.2)
