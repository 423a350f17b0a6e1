"""The assembled plant: the stator-network solve, the operating point, rest, faults, speed paths."""
import numpy as np
import pytest

from envs.system import StatorNetworkSolver, rotation_t


def _random_network(rng, n_bus, gen_buses):
    """A random connected meshed network (complex Y-bus with line charging and shunt loads)."""
    y = np.zeros((n_bus, n_bus), dtype=complex)
    edges = [(i, i + 1) for i in range(n_bus - 1)] + [(0, n_bus - 1), (1, n_bus - 2)]
    for i, j in edges:
        ys = 1.0 / complex(rng.uniform(0.001, 0.02), rng.uniform(0.02, 0.3))
        b = rng.uniform(0.0, 0.1)
        y[i, i] += ys + 0.5j * b
        y[j, j] += ys + 0.5j * b
        y[i, j] -= ys
        y[j, i] -= ys
    for i in range(n_bus):
        if i not in gen_buses:
            y[i, i] += complex(rng.uniform(0.5, 5.0), -rng.uniform(0.0, 1.0))
    return y


def _real(yc):
    n = yc.shape[0]
    out = np.zeros((2 * n, 2 * n))
    out[0::2, 0::2] = yc.real
    out[0::2, 1::2] = -yc.imag
    out[1::2, 0::2] = yc.imag
    out[1::2, 1::2] = yc.real
    return out


def _full_network_currents(y_bus, gen_buses, z_xy_blocks, e_xy, i_src):
    """Independent solve on ALL buses: unknowns V (every bus, XY) and I (generators, XY).

    Y_real V = P^T (I + I_src) (current injected into the network at each bus; zero at load and
    junction buses) and P V + Z_XY I = E'_XY (each stator), with P selecting the generator buses.
    """
    nb = y_bus.shape[0]
    ng = len(gen_buses)
    p = np.zeros((2 * ng, 2 * nb))
    for k, b in enumerate(gen_buses):
        p[2 * k, 2 * b] = 1.0
        p[2 * k + 1, 2 * b + 1] = 1.0
    z = np.zeros((2 * ng, 2 * ng))
    for k in range(ng):
        z[2 * k:2 * k + 2, 2 * k:2 * k + 2] = z_xy_blocks[k]
    a = np.block([[_real(y_bus), -p.T], [p, z]])
    rhs = np.concatenate([p.T @ i_src, e_xy])
    sol = np.linalg.solve(a, rhs)
    return sol[2 * nb:], sol[:2 * nb]


def _kron(y_bus, keep):
    drop = [i for i in range(y_bus.shape[0]) if i not in keep]
    yaa = y_bus[np.ix_(keep, keep)]
    yab = y_bus[np.ix_(keep, drop)]
    ybb = y_bus[np.ix_(drop, drop)]
    return yaa - yab @ np.linalg.solve(ybb, yab.T)


def test_rotation_matrix_is_its_own_inverse_and_maps_q_to_angle_theta():
    t = rotation_t(0.7)
    np.testing.assert_allclose(t @ t, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(t @ [1.0, 0.0], [np.cos(0.7), np.sin(0.7)], atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stator_network_solve_equals_an_all_bus_solve(seed):
    rng = np.random.default_rng(seed)
    gen_buses = [0, 3, 5]
    y_bus = _random_network(rng, 8, gen_buses)
    y_red = _kron(y_bus, gen_buses)
    # one DFIG-like generator (fixed frame, resistive-inductive Z) and two salient SG-like ones
    z_dq = np.array([[[0.02, 0.3], [-0.3, 0.02]], [[0.0, 0.05], [-0.2, 0.0]], [[0.0, 0.03], [-0.15, 0.0]]])
    rotating = np.array([False, True, True])
    theta = np.array([0.0, rng.uniform(-2, 2), rng.uniform(-2, 2)])
    e_dq = rng.uniform(0.5, 1.2, size=(3, 2))
    e_dq[1:, 1] = 0.0
    i_src = np.zeros(6)
    i_src[0:2] = rng.normal(size=2) * 0.1  # a converter current at the DFIG terminal
    solver = StatorNetworkSolver(_real(y_red), z_dq, rotating)
    i_xy = solver.solve(e_dq, theta, i_src)
    # independent: rotate every Z and E' explicitly, solve on all buses without Kron reduction
    t = rotation_t(theta)
    z_xy = [t[k] @ z_dq[k] @ t[k] for k in range(3)]
    e_xy = np.concatenate([t[k] @ e_dq[k] for k in range(3)])
    i_ref, v_all = _full_network_currents(y_bus, gen_buses, z_xy, e_xy, i_src)
    np.testing.assert_allclose(i_xy, i_ref, rtol=1e-10, atol=1e-12)
    # and the direct (1 + Y Z) matrix is what the precomputed trigonometric form builds
    z_full = np.zeros((6, 6))
    for k in range(3):
        z_full[2 * k:2 * k + 2, 2 * k:2 * k + 2] = z_xy[k]
    np.testing.assert_allclose(solver.matrix(theta), np.eye(6) + _real(y_red) @ z_full, atol=1e-12)


def test_fixed_frame_solver_uses_the_precomputed_inverse():
    rng = np.random.default_rng(5)
    y_bus = _random_network(rng, 5, [0, 2])
    y_red = _real(_kron(y_bus, [0, 2]))
    z = np.array([[[0.02, 0.3], [-0.3, 0.02]]] * 2)
    solver = StatorNetworkSolver(y_red, z, np.array([False, False]))
    e = rng.normal(size=(2, 2))
    i = solver.solve(e, np.zeros(2))
    zf = np.zeros((4, 4))
    d = np.diag([1.0, -1.0])
    for k in range(2):
        zf[2 * k:2 * k + 2, 2 * k:2 * k + 2] = d @ z[k] @ d
    e_xy = np.concatenate([d @ e[k] for k in range(2)])
    np.testing.assert_allclose(i, np.linalg.solve(np.eye(4) + y_red @ zf, y_red @ e_xy), rtol=1e-12)
