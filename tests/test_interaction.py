"""Interaction measurement model (Eq. 16-23) on a synthetic multi-machine linear system."""
import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.integrate import solve_ivp

from torchmpc.errors import NonFiniteError, ShapeError
from torchmpc.interaction import InteractionModel, coupling_terms

# two DFIG-sized machines (nx 3, nu 2, ny 2, ni 2) and one SG-sized one (nx 3, nu 1, ny 2, ni 2)
SIZES = [(3, 2, 2, 2), (3, 2, 2, 2), (3, 1, 2, 2)]


@pytest.fixture(scope="module")
def system():
    """Block-diagonal machine blocks (Eq. 12), a random network matrix M (Eq. 18) and the models."""
    rng = np.random.default_rng(42)
    blocks = []
    for nx, nu, ny, ni in SIZES:
        blocks.append(dict(A1=rng.normal(size=(nx, nx)) - 2 * np.eye(nx), A2=rng.normal(size=(nx, ni)),
                           B=rng.normal(size=(nx, nu)), C1=rng.normal(size=(ny, nx)), C2=rng.normal(size=(ny, ni))))
    NX = sum(s[0] for s in SIZES)
    NI = sum(s[3] for s in SIZES)
    M = 0.4 * rng.normal(size=(NI, NX))
    bd = lambda k: scipy.linalg.block_diag(*[b[k] for b in blocks])
    A1, A2, B, C1, C2 = (bd(k) for k in ("A1", "A2", "B", "C1", "C2"))
    xs = np.cumsum([0] + [s[0] for s in SIZES])
    iss = np.cumsum([0] + [s[3] for s in SIZES])
    us = np.cumsum([0] + [s[1] for s in SIZES])
    ys = np.cumsum([0] + [s[2] for s in SIZES])
    models = [InteractionModel.from_blocks(**b, M_ii=M[iss[i]:iss[i + 1], xs[i]:xs[i + 1]])
              for i, b in enumerate(blocks)]
    return dict(A1=A1, A2=A2, B=B, C1=C1, C2=C2, M=M, xs=xs, iss=iss, us=us, ys=ys, models=models, blocks=blocks)


def test_folded_matrices_are_eq22(system):
    for b, m in zip(system["blocks"], system["models"]):
        np.testing.assert_allclose(m.A.numpy(), b["A1"] + b["A2"] @ m.M_ii.numpy(), rtol=0, atol=1e-15)
        np.testing.assert_allclose(m.C.numpy(), b["C1"] + b["C2"] @ m.M_ii.numpy(), rtol=0, atol=1e-15)


def test_local_coupling_equals_sum_over_other_machines(system):
    """h from local signals, A2 (dI_i - M_ii X_i), equals A2 sum_{k != i} M_ik X_k (Eq. 23)."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, system["A1"].shape[0]))  # a batch of 6 full states
    dI = X @ system["M"].T  # Eq. 18
    xs, iss = system["xs"], system["iss"]
    for i, m in enumerate(system["models"]):
        Xi = torch.tensor(X[:, xs[i]:xs[i + 1]])
        dIi = torch.tensor(dI[:, iss[i]:iss[i + 1]])
        h_x, h_y = m.coupling(dIi, Xi)
        others = sum(X[:, xs[k]:xs[k + 1]] @ system["M"][iss[i]:iss[i + 1], xs[k]:xs[k + 1]].T
                     for k in range(len(SIZES)) if k != i)
        np.testing.assert_allclose(h_x.numpy(), others @ m.A2.numpy().T, rtol=0, atol=1e-12)
        np.testing.assert_allclose(h_y.numpy(), others @ m.C2.numpy().T, rtol=0, atol=1e-12)
        torch.testing.assert_close(m.h_x(dIi, Xi), h_x, rtol=0, atol=0)
        torch.testing.assert_close(m.h_y(dIi, Xi), h_y, rtol=0, atol=0)


def test_local_model_plus_h_equals_full_derivative_and_output(system):
    """Eq. 22 + Eq. 23 is an exact rewrite of Eq. 12 with dI = M X (pointwise identity)."""
    rng = np.random.default_rng(1)
    NX, NU = system["A1"].shape[0], system["B"].shape[1]
    X = rng.normal(size=(5, NX))
    U = rng.normal(size=(5, NU))
    M = system["M"]
    dI = X @ M.T
    Xdot = X @ system["A1"].T + dI @ system["A2"].T + U @ system["B"].T
    Y = X @ system["C1"].T + dI @ system["C2"].T
    xs, iss, us, ys = system["xs"], system["iss"], system["us"], system["ys"]
    for i, m in enumerate(system["models"]):
        Xi = torch.tensor(X[:, xs[i]:xs[i + 1]])
        h_x, h_y = m.coupling(torch.tensor(dI[:, iss[i]:iss[i + 1]]), Xi)
        xdot_i = m.derivative(Xi, torch.tensor(U[:, us[i]:us[i + 1]]), h_x)
        np.testing.assert_allclose(xdot_i.numpy(), Xdot[:, xs[i]:xs[i + 1]], rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.output(Xi, h_y).numpy(), Y[:, ys[i]:ys[i + 1]], rtol=0, atol=1e-12)


def test_local_model_driven_by_true_h_reproduces_full_trajectory(system):
    """Each local Eq. 22, integrated alone with h(t) from its local signals, tracks the full system.

    The full linear system is solved exactly (matrix exponential, constant input); each machine's
    local ODE is integrated by DOP853 at rtol = atol = 1e-12, so agreement is at integrator
    accuracy. Without h (h = 0) the local model departs from the trajectory: the check can fail.
    """
    rng = np.random.default_rng(2)
    A1, A2, B, M = system["A1"], system["A2"], system["B"], system["M"]
    Afull = A1 + A2 @ M
    NX, NU = Afull.shape[0], B.shape[1]
    X0 = rng.normal(size=NX)
    U = rng.normal(size=NU)
    big = np.zeros((NX + 1, NX + 1))
    big[:NX, :NX] = Afull
    big[:NX, NX] = B @ U

    def X_full(t):
        return (scipy.linalg.expm(big * t) @ np.append(X0, 1.0))[:NX]

    t_eval = np.linspace(0.0, 2.0, 11)
    ref = np.array([X_full(t) for t in t_eval])
    xs, iss, us = system["xs"], system["iss"], system["us"]
    for i, m in enumerate(system["models"]):
        A = m.A.numpy()
        Bi = m.B.numpy()
        ui = U[us[i]:us[i + 1]]

        def rhs(t, xi, with_h=True):
            X = X_full(t)
            dIi = (M @ X)[iss[i]:iss[i + 1]]  # the "measured" stator current
            h = m.h_x(torch.tensor(dIi), torch.tensor(xi)).numpy() if with_h else 0.0
            return A @ xi + Bi @ ui + h

        sol = solve_ivp(rhs, (0.0, 2.0), X0[xs[i]:xs[i + 1]], method="DOP853", t_eval=t_eval,
                        rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sol.y.T, ref[:, xs[i]:xs[i + 1]], rtol=0, atol=1e-9)
        sol0 = solve_ivp(lambda t, x: rhs(t, x, False), (0.0, 2.0), X0[xs[i]:xs[i + 1]], method="DOP853",
                         t_eval=t_eval, rtol=1e-12, atol=1e-12)
        assert np.max(np.abs(sol0.y.T - ref[:, xs[i]:xs[i + 1]])) > 1e-3


def test_batched_over_bank_models_equals_per_model_loop():
    rng = np.random.default_rng(3)
    n, nx, ny, ni = 4, 3, 2, 2
    A2 = torch.tensor(rng.normal(size=(n, nx, ni)))
    C2 = torch.tensor(rng.normal(size=(n, ny, ni)))
    M_ii = torch.tensor(rng.normal(size=(n, ni, nx)))
    dI = torch.tensor(rng.normal(size=(7, n, ni)))
    X = torch.tensor(rng.normal(size=(7, n, nx)))
    h_x, h_y = coupling_terms(A2, C2, M_ii, dI, X)
    assert h_x.shape == (7, n, nx) and h_y.shape == (7, n, ny)
    for j in range(n):
        r = dI[:, j] - X[:, j] @ M_ii[j].T
        torch.testing.assert_close(h_x[:, j], r @ A2[j].T, rtol=0, atol=1e-14)
        torch.testing.assert_close(h_y[:, j], r @ C2[j].T, rtol=0, atol=1e-14)


def test_from_blocks_accepts_numpy_and_torch_and_casts(system):
    b = system["blocks"][0]
    m_np = system["models"][0]
    m_t = InteractionModel.from_blocks(*(torch.tensor(b[k]) for k in ("A1", "A2", "B", "C1", "C2")),
                                       m_np.M_ii, dtype=torch.float32)
    assert m_t.A1.dtype == torch.float32 and m_np.A1.dtype == torch.float64
    torch.testing.assert_close(m_t.A.double(), m_np.A, rtol=1e-6, atol=1e-6)
    assert m_np.to(torch.float32).M_ii.dtype == torch.float32
    assert (m_np.nx, m_np.nu, m_np.ny, m_np.ni) == (3, 2, 2, 2)
    assert torch.count_nonzero(m_np.x_op) == 0 and m_np.i_op.shape == (2,)


def test_bad_blocks_raise_typed_errors():
    z = np.zeros
    ok = dict(A1=z((3, 3)), A2=z((3, 2)), B=z((3, 2)), C1=z((2, 3)), C2=z((2, 2)), M_ii=z((2, 3)))
    with pytest.raises(ShapeError, match=r"M_ii: expected shape \(2, 3\), got \(3, 2\)"):
        InteractionModel.from_blocks(**{**ok, "M_ii": z((3, 2))})
    with pytest.raises(ShapeError, match="C2"):
        InteractionModel.from_blocks(**{**ok, "C2": z((2, 3))})
    with pytest.raises(ShapeError, match="2-d"):
        InteractionModel.from_blocks(**{**ok, "B": z(3)})
    with pytest.raises(ShapeError, match="x_op"):
        InteractionModel.from_blocks(**ok, x_op=z(2))
    with pytest.raises(ShapeError, match="Bd"):
        InteractionModel.from_blocks(**ok, Bd=z((2, 1)))
    with pytest.raises(NonFiniteError, match="A2"):
        InteractionModel.from_blocks(**{**ok, "A2": np.full((3, 2), np.inf)})
    m = InteractionModel.from_blocks(**ok)
    with pytest.raises(ShapeError, match="dI"):
        m.coupling(torch.zeros(4, 3, dtype=torch.float64), torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="dI"):
        coupling_terms(torch.zeros(2, 3, 2), torch.zeros(2, 2, 2), torch.zeros(2, 2, 3),
                       torch.zeros(5, 3, 2), torch.zeros(5, 2, 3))
