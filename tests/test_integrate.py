"""The fixed-step integrator: RK4 order, the stability-region check, exact switching times."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from envs.errors import SimulationError
from envs.integrate import (
    check_step,
    integrate,
    max_stable_step,
    numerical_jacobian,
    reference_solve,
    rk4_amplification,
    rk4_step,
    segment_grid,
)


def pendulum(t, x):
    # a smooth nonlinear, time-varying test system (forced damped pendulum)
    return np.array([x[1], -np.sin(x[0]) - 0.1 * x[1] + 0.3 * np.cos(1.3 * t)])


def test_rk4_error_falls_as_h_to_the_fourth():
    ref = solve_ivp(pendulum, (0.0, 2.0), [1.0, 0.0], method="Radau", rtol=1e-12, atol=1e-13).y[:, -1]
    errors = []
    steps = [0.1, 0.05, 0.025]
    for h in steps:
        _, xs = integrate(lambda a, b: pendulum, np.array([1.0, 0.0]), 0.0, 2.0, h)
        errors.append(np.max(np.abs(xs[-1] - ref)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all(np.abs(orders - 4.0) < 0.3), orders


def test_one_rk4_step_matches_the_taylor_polynomial_on_a_linear_system():
    a = np.array([[-1.0, 2.0], [-3.0, -0.5]])
    x0 = np.array([0.3, -0.7])
    h = 0.1
    taylor = sum(np.linalg.matrix_power(h * a, k) / np.prod(range(1, k + 1)) for k in range(5)) @ x0
    np.testing.assert_allclose(rk4_step(lambda t, x: a @ x, 0.0, x0, h), taylor, rtol=1e-14, atol=1e-15)


def test_amplification_is_the_truncated_exponential():
    z = np.array([-1.0, 0.5j, -0.2 + 0.4j])
    expected = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    np.testing.assert_allclose(rk4_amplification(z), expected, rtol=1e-15)
    # textbook boundary points of the RK4 region
    assert abs(abs(rk4_amplification(-2.7853)) - 1.0) < 1e-3
    assert abs(abs(rk4_amplification(2j * np.sqrt(2))) - 1.0) < 1e-12


def test_step_check_passes_inside_and_refuses_outside_the_region():
    lam = np.array([-100.0, -5 + 30j, -5 - 30j])
    ok = check_step(lam, 0.02)  # z = -2 on the real axis
    assert ok.ok and abs(ok.lambda_max - (-100.0)) < 1e-12
    with pytest.raises(SimulationError, match="stability region"):
        check_step(lam, 0.03)  # z = -3
    with pytest.warns(RuntimeWarning):
        res = check_step(lam, 0.03, on_fail="warn")
    assert not res.ok
    # the largest stable step is where the real-axis mode reaches -2.7853
    assert abs(max_stable_step(lam) - 2.78529 / 100.0) < 1e-5
    # an undamped fast oscillation: RK4 stable up to |z| = 2 sqrt 2
    assert check_step(np.array([100j, -100j]), 0.028).ok
    assert not check_step(np.array([100j, -100j]), 0.029, on_fail="ignore").ok


def test_step_check_rejects_bad_steps():
    with pytest.raises(SimulationError):
        check_step(np.array([-1.0]), 0.0)
    with pytest.raises(SimulationError):
        check_step(np.array([-1.0]), float("nan"))


def test_numerical_jacobian_matches_the_analytic_one():
    x = np.array([0.7, -0.2])
    jac = numerical_jacobian(lambda y: pendulum(0.0, y), x)
    np.testing.assert_allclose(jac, [[0.0, 1.0], [-np.cos(0.7), -0.1]], atol=1e-9)


def test_steps_land_exactly_on_switching_times():
    grid = segment_grid(0.0, 1.0, 0.03, breakpoints=[0.1, 0.2, 0.2, 5.0])
    assert [(a, b) for a, b, _ in grid] == [(0.0, 0.1), (0.1, 0.2), (0.2, 1.0)]
    assert all((b - a) / n <= 0.03 + 1e-15 for a, b, n in grid)
    # 1.0 s at dt = 0.1 s is exactly 10 steps, not 11
    assert segment_grid(0.0, 1.0, 0.1)[0][2] == 10


def test_a_piecewise_constant_rhs_is_integrated_exactly_across_breakpoints():
    # x' = 1 before t = 0.1234, -2 after: RK4 is exact for a constant right-hand side only if no
    # step straddles the switch
    def rhs_for(a, b):
        slope = 1.0 if 0.5 * (a + b) < 0.1234 else -2.0
        return lambda t, x: np.array([slope])

    ts, xs = integrate(rhs_for, np.array([0.0]), 0.0, 0.5, 0.01, breakpoints=[0.1234])
    exact = np.where(ts < 0.1234, ts, 0.1234 - 2.0 * (ts - 0.1234))
    np.testing.assert_allclose(xs[:, 0], exact, atol=1e-14)
    assert 0.1234 in ts


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_non_finite_state_is_reported_with_the_time():
    with pytest.raises(SimulationError, match="non-finite"):
        integrate(lambda a, b: (lambda t, x: x**2), np.array([1.0]), 0.0, 2.0, 0.01)


def test_callback_stops_the_run():
    ts, xs = integrate(lambda a, b: (lambda t, x: np.ones(1)), np.zeros(1), 0.0, 1.0, 0.01,
                       callback=lambda t, x: x[0] >= 0.25)
    assert abs(ts[-1] - 0.25) < 1e-12 and len(ts) == 26


def test_reference_solve_restarts_at_breakpoints_and_agrees_with_rk4():
    def rhs_for(a, b):
        k = 1.0 if 0.5 * (a + b) < 0.3 else 3.0
        return lambda t, x: np.array([x[1], -k * np.sin(x[0])])

    ts, xs = integrate(rhs_for, np.array([0.5, 0.0]), 0.0, 1.0, 1e-3, breakpoints=[0.3])
    ref = reference_solve(rhs_for, np.array([0.5, 0.0]), 0.0, 1.0, ts, breakpoints=[0.3])
    assert np.max(np.abs(xs - ref)) < 1e-9  # Radau at rtol 1e-10 is the larger error here
