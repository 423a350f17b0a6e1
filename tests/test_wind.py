"""Wind: seeded turbulence (reproducible, designed variance and spectrum) and the paper profile."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

from envs.errors import CaseError
from envs.turbine import TurbineParams, mppt_power, mppt_speed
from envs.wind import (TABLE1_SETPOINTS, TABLE1_TIMES, TurbulenceParams, effective_turbulence,
                       kaimal_psd, paper_wind_profile, turbulence_amplitudes, turbulent_wind)

TP = TurbulenceParams()


def test_kaimal_integrates_to_sigma_squared():
    val, _ = quad(lambda f: kaimal_psd(f, 1.3, 12.0, 340.2), 0, np.inf, limit=500)
    assert val == pytest.approx(1.3 ** 2, rel=1e-6)


def test_same_seed_same_series_different_seeds_differ():
    w1 = turbulent_wind(600.0, 11.0, TP, np.random.default_rng(7))
    w2 = turbulent_wind(600.0, 11.0, TP, np.random.default_rng(7))
    w3 = turbulent_wind(600.0, 11.0, TP, np.random.default_rng(8))
    t = np.linspace(0, 600, 1001)
    assert np.array_equal(w1(t), w2(t))
    assert np.max(np.abs(w1(t) - w3(t))) > 0.1
    assert np.isscalar(w1(3.3)) or np.ndim(w1(3.3)) == 0


def test_variance_matches_design_within_sampling_error():
    """Each series' sample variance is sum A_k^2 (a_k^2 + b_k^2)/2: mean sum A_k^2, variance
    sum A_k^4. Over M seeds the average lies within 4 standard errors of the design."""
    v = 12.0
    duration = 600.0
    M = 200
    t, _ = effective_turbulence(duration, v, TP, np.random.default_rng(0))
    f, a = turbulence_amplitudes(t.size, TP.dt, v, TP)
    var_design = np.sum(a ** 2)
    se = math.sqrt(np.sum(a ** 4) / M)
    rng = np.random.default_rng(123)
    sv = [np.mean(effective_turbulence(duration, v, TP, rng)[1] ** 2) for _ in range(M)]
    assert abs(np.mean(sv) - var_design) < 4 * se
    # the filtered variance is the Kaimal variance reduced by the rotor filter: an independent
    # quadrature of S(f)/(1 + (2 pi f tau)^2) over the synthesised band [f_1 - df/2, f_K + df/2]
    # (the design sum is its midpoint rule; 0.4 % apart at df = 1/600 Hz)
    sigma = TP.intensity * v
    df = f[1] - f[0]
    band, _ = quad(lambda x: kaimal_psd(x, sigma, v, TP.length_scale)
                   / (1 + (2 * math.pi * x * TP.rotor_tau) ** 2), f[0] - df / 2, f[-1] + df / 2,
                   limit=2000, points=np.linspace(f[0], f[0] + 0.05, 20))
    assert var_design == pytest.approx(band, rel=0.01)
    assert var_design < sigma ** 2
    # zero mean (no DC component)
    assert abs(np.mean(effective_turbulence(duration, v, TP, rng)[1])) < 1e-12


def test_spectrum_shape_by_ensemble_periodogram():
    v, duration, M = 10.0, 300.0, 100
    rng = np.random.default_rng(5)
    t, _ = effective_turbulence(duration, v, TP, rng)
    f, a = turbulence_amplitudes(t.size, TP.dt, v, TP)
    P = np.zeros(a.size)
    for _ in range(M):
        u = effective_turbulence(duration, v, TP, rng)[1]
        c = np.fft.rfft(u)[1:1 + a.size] * (2.0 / u.size)
        P += np.abs(c) ** 2 / M
    # E|c_k|^2 = 2 A_k^2, each an average of M exponentials: relative s.e. 1/sqrt(M)
    idx = [2, 10, 50, 200]
    for k in idx:
        assert P[k] / (2 * a[k] ** 2) == pytest.approx(1.0, abs=4 / math.sqrt(M))


def test_paper_profile_hits_table1():
    prof = paper_wind_profile()
    for tk, pk in zip(TABLE1_TIMES, TABLE1_SETPOINTS):
        v = prof(tk)
        assert abs(mppt_power(mppt_speed(v)) - pk) < 1e-3
        # and the set point is settled: the wind has been constant for the last 75 s
        assert prof(tk - 74.0) == pytest.approx(v, abs=1e-12)
    # the profile spans sub- and super-synchronous operation
    speeds = [mppt_speed(prof(tk)) for tk in TABLE1_TIMES]
    assert min(speeds) < 1.0 < max(speeds)


def test_paper_profile_is_smooth():
    prof = paper_wind_profile()
    t = np.linspace(0, 600, 600001)
    v = prof(t)
    dv = np.diff(v) / np.diff(t)
    assert np.max(np.abs(np.diff(v))) < 1e-3          # continuous
    assert np.max(np.abs(np.diff(dv))) < 1e-3         # C1: no jumps in the slope
    # ramp peak slope = pi/2 * dv / T (half cosine)
    dvmax = max(abs(b - a) for a, b in zip(prof.plateaus[:-1], prof.plateaus[1:]))
    assert np.max(np.abs(dv)) == pytest.approx(math.pi / 2 * dvmax / 20.0, rel=1e-4)


def test_turbulence_around_profile():
    prof = paper_wind_profile()
    w = turbulent_wind(600.0, 11.0, TP, np.random.default_rng(1), mean=prof)
    t = np.linspace(0, 600, 101)
    assert np.std(w(t) - prof(t)) > 0.1


def test_bad_inputs():
    with pytest.raises(TypeError, match="Generator"):
        effective_turbulence(10.0, 10.0, TP, 42)
    with pytest.raises(ValueError, match="duration"):
        effective_turbulence(float("nan"), 10.0, TP, np.random.default_rng(0))
    with pytest.raises(ValueError, match="mean wind"):
        effective_turbulence(10.0, -1.0, TP, np.random.default_rng(0))
    with pytest.raises(CaseError, match="intensity"):
        TurbulenceParams(intensity=-0.1)


def _stiff_bus_mppt_plant():
    """DFIG + RSC PI + DC link/GSC + pitch + aerodynamics on a stiff bus V = 1 (components only)."""
    from envs.converter import ConverterParams, converter_derivatives, converter_initialise
    from envs.dfig import (DFIGParams, dfig_derivatives, dfig_initialise_total, dfig_losses,
                           dfig_rotor_power, dfig_z_dq)
    from envs.rsc_pi import RSCPIParams, rsc_pi_evaluate, rsc_pi_initialise
    from envs.turbine import (PitchParams, aero_torque, mppt_power, pitch_derivatives,
                              pitch_initialise)
    dp, rp, cp_, pp, tp = DFIGParams(), RSCPIParams(), ConverterParams(), PitchParams(), TurbineParams()
    V = np.array([1.0, 0.0])
    Z = dfig_z_dq(dp)
    from envs.turbine import _speed_for_pref

    def op_at(pref):
        return dfig_initialise_total(V, pref, 0.0, _speed_for_pref(pref, tp), dp)

    def loss(pref):
        return dfig_losses(op_at(pref))

    def f(t, s, wind):
        x, w, zc, zp = s[:3], s[3:9], s[9:13], s[13:15]
        i = np.linalg.solve(Z, x[1:] - V)
        u, dw = rsc_pi_evaluate(w, x, i, V, mppt_power(x[0], tp), None, dp, rp)
        pr = dfig_rotor_power(x, i, u, dp)
        tm = aero_torque(x[0], wind(t), zp[0], tp)
        return np.r_[dfig_derivatives(x, i, u, tm, dp), dw,
                     converter_derivatives(zc, V, pr, cp_), pitch_derivatives(zp, x[0], pp)]

    def state0(pref):
        op = op_at(pref)
        return np.r_[op.x, rsc_pi_initialise(op, dp, rp).w, converter_initialise(V, op.pr, cp_),
                     pitch_initialise(0.0, op.x[0], pp)]

    def p_elec(s):
        x = s[:3]
        i = np.linalg.solve(Z, x[1:] - V)
        u, _ = rsc_pi_evaluate(s[3:9], x, i, V, mppt_power(x[0], tp), None, dp, rp)
        return (V @ i) + dfig_rotor_power(x, i, u, dp)  # Ps + Pr (V = [1, 0])

    return f, state0, loss, p_elec


def test_closed_loop_mppt_reproduces_table1_setpoints():
    """The components in closed loop (stiff bus) under the paper profile, with the plateau winds
    computed with the DFIG's own losses: the electrical output Ps + Pr (= the set point, tracked)
    at t = 100 ... 600 s is within 1e-3 of Table 1, and the DC link stays at 1 pu."""
    from scipy.integrate import solve_ivp
    f, state0, loss, p_elec = _stiff_bus_mppt_plant()
    prof = paper_wind_profile(p_loss=loss)
    s0 = state0(TABLE1_SETPOINTS[0])
    assert np.max(np.abs(f(0.0, s0, prof))) < 1e-9
    sol = solve_ivp(f, (0.0, 600.0), s0, args=(prof,), method="LSODA", rtol=1e-8, atol=1e-10,
                    t_eval=np.array(TABLE1_TIMES), max_step=1.0)
    assert sol.status == 0
    for k, pk in enumerate(TABLE1_SETPOINTS):
        assert abs(p_elec(sol.y[:, k]) - pk) < 1e-3, (k, p_elec(sol.y[:, k]), pk)
        assert abs(sol.y[9, k] - 1.0) < 1e-3


def test_paper_profile_scalar_path_equals_the_array_path():
    """The float path (one call per control sample) is the same arithmetic as the array path."""
    import numpy as np

    from envs.wind import paper_wind_profile

    w = paper_wind_profile()
    ts = np.linspace(-5.0, 650.0, 20001)
    arr = w(ts)
    assert all(w(float(t)) == a for t, a in zip(ts, arr))
    assert w(np.float64(123.4)) == w(np.array([123.4]))[0] and isinstance(w(100), float)
