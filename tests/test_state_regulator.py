"""The state-regulator term of the multiple-model MPC (paper Eq. 38) against independent computations.

Independent references: each member's states simulated step by step with numpy
(``x+ = F x + G u + E h_x + f``), the stacked least-squares problem solved by
``scipy.linalg.lstsq`` (unconstrained) and ``scipy.optimize.lsq_linear`` (input bounds), and
finite differences (``torch.autograd.gradcheck``).
"""
import warnings
from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import torch

from torchmpc.testing import synthetic_model_bank
from torchmpc.controller import ADMMPC, BDMMPC, ControllerConfig
from torchmpc.errors import NonFiniteError, ShapeError, SingularProblemError
from torchmpc.mpc import MultipleModelMPC

DT = torch.float64
W_Y = np.array([1.0, 2.5])
W_U = np.array([0.05, 0.2])
STATES = (0, 2, 3)              # two machine states and the torque-disturbance state
W_X = np.array([3.0, 0.7, 1.5])


@pytest.fixture(scope="module")
def bank():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return synthetic_model_bank(seed=4)[0]


def sim_states(bank, j, x0, u_prev, hx, dU):
    """Member j's augmented states x(k+1..k+Np) by stepping Eq. 27 with numpy (moves after Nu zero)."""
    F, G, E, f = (getattr(bank, k)[j].numpy() for k in ("F", "G", "E", "f"))
    nu = G.shape[1]
    x, u, xs = x0.copy(), u_prev.copy(), []
    for i in range(bank.Np):
        if i < bank.Nu:
            u = u + dU[i * nu:(i + 1) * nu]
        x = F @ x + G @ u + E @ hx + f
        xs.append(x.copy())
    return np.stack(xs)                                   # (Np, nxa)


def sim_outputs(bank, j, x0, u_prev, hx, hy, dU):
    H, g = bank.H[j].numpy(), bank.g[j].numpy()
    return np.concatenate([H @ x + g + hy for x in sim_states(bank, j, x0, u_prev, hx, dU)])


def stacked(bank, w, x, up, hx, hy, states):
    """Weighted outputs and selected states, affine in dU: (Yf, Ty, Xf, Tx), built by simulation."""
    m = bank.Nu * bank.nu

    def both(d):
        Y = sum(w[j] * sim_outputs(bank, j, x[j], up, hx[j], hy[j], d) for j in range(bank.n))
        X = sum(w[j] * sim_states(bank, j, x[j], up, hx[j], d)[:, states].reshape(-1) for j in range(bank.n))
        return Y, X

    Yf, Xf = both(np.zeros(m))
    cy, cx = [], []
    for i in range(m):
        e = np.zeros(m)
        e[i] = 1.0
        Y, X = both(e)
        cy.append(Y - Yf)
        cx.append(X - Xf)
    return Yf, np.stack(cy, 1), Xf, np.stack(cx, 1)


def inputs(bank, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.softmax(torch.randn(B, bank.n, generator=g, dtype=DT), 1)
    x = bank.initial_state(B) + 0.05 * torch.randn(B, bank.n, bank.nxa, generator=g, dtype=DT)
    up = bank.u_op.mean(0) + 0.05 * torch.randn(B, bank.nu, generator=g, dtype=DT)
    hx = 0.01 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=DT)
    hy = 0.01 * torch.randn(B, bank.n, bank.ny, generator=g, dtype=DT)
    r = bank.y_op.mean(0) + 0.05 * torch.randn(B, bank.Np, bank.ny, generator=g, dtype=DT)
    xr = 0.1 * torch.randn(B, len(STATES), generator=g, dtype=DT)
    return w, x, up, hx, hy, r, xr


def lstsq_solution(bank, w, x, up, hx, hy, r, xr, W_y, W_x, W_u):
    Yf, Ty, Xf, Tx = stacked(bank, w, x, up, hx, hy, list(STATES))
    wy, wx, wu = np.tile(W_y, bank.Np), np.tile(W_x, bank.Np), np.tile(W_u, bank.Nu)
    R, XR = r.reshape(-1), np.tile(xr, bank.Np)
    A = np.vstack([np.sqrt(wy)[:, None] * Ty, np.sqrt(wx)[:, None] * Tx, np.diag(np.sqrt(wu))])
    b = np.concatenate([np.sqrt(wy) * (R - Yf), np.sqrt(wx) * (XR - Xf), np.zeros(wu.size)])
    return A, b, scipy.linalg.lstsq(A, b)[0], (Yf, Ty, Xf, Tx)


def test_state_prediction_matrices_equal_a_rollout(bank):
    sp = bank.state_prediction(STATES)
    w, x, up, hx, hy, r, xr = inputs(bank, 2, seed=5)
    dU = 0.1 * torch.randn(2, bank.Nu * bank.nu, dtype=DT, generator=torch.Generator().manual_seed(1))
    Eh = torch.einsum("nax,Bnx->Bna", bank.E, hx)
    X = (torch.einsum("nra,Bna->Bnr", sp.Phi, x) + torch.einsum("nru,Bu->Bnr", sp.Lam, up)
         + torch.einsum("nrm,Bm->Bnr", sp.Theta, dU) + torch.einsum("nra,Bna->Bnr", sp.Psi, Eh) + sp.c)
    # the same inputs through the bank's own step-by-step rollout (torch) and through numpy
    U = up.unsqueeze(1) + torch.cumsum(dU.view(2, bank.Nu, bank.nu), 1)
    U = torch.cat((U, U[:, -1:].expand(2, bank.Np - bank.Nu, bank.nu)), 1)
    roll = bank.rollout_states(x, U, hx)[..., list(STATES)]
    torch.testing.assert_close(X.view(2, bank.n, bank.Np, len(STATES)), roll, rtol=0, atol=1e-12)
    for j in range(bank.n):
        ref = sim_states(bank, j, x[0, j].numpy(), up[0].numpy(), hx[0, j].numpy(), dU[0].numpy())[:, list(STATES)]
        np.testing.assert_allclose(X[0, j].numpy(), ref.reshape(-1), rtol=0, atol=1e-12)


@pytest.mark.parametrize("B", [1, 3])
def test_solution_equals_independent_least_squares(bank, B):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, x_states=STATES, W_x=W_X)
    w, x, up, hx, hy, r, xr = inputs(bank, B, seed=B)
    mpc.set_state_reference(xr)
    res = mpc(w, x, up, hx, hy, r, models=True)
    for b in range(B):
        A, rhs, dU, (Yf, Ty, Xf, Tx) = lstsq_solution(bank, w[b].numpy(), x[b].numpy(), up[b].numpy(),
                                                      hx[b].numpy(), hy[b].numpy(), r[b].numpy(), xr[b].numpy(),
                                                      W_Y, W_X, W_U)
        np.testing.assert_allclose(res.dU[b].reshape(-1).numpy(), dU, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.y_bar[b].reshape(-1).numpy(), Yf + Ty @ dU, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.x_bar[b].reshape(-1).numpy(), Xf + Tx @ dU, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.y_free[b].reshape(-1).numpy(), Yf, rtol=0, atol=1e-10)
        # the state term matters: the output-only solution is a different point here
        only_y = np.linalg.lstsq(np.vstack([np.sqrt(np.tile(W_Y, bank.Np))[:, None] * Ty,
                                            np.diag(np.sqrt(np.tile(W_U, bank.Nu)))]),
                                 np.concatenate([np.sqrt(np.tile(W_Y, bank.Np)) * (r[b].numpy().reshape(-1) - Yf),
                                                 np.zeros(bank.Nu * bank.nu)]), rcond=None)[0]
        assert np.abs(only_y - dU).max() > 1e-4
        # each member's predicted states are that member's own simulation under dU (Eq. 29 for states)
        for j in range(bank.n):
            ref = sim_states(bank, j, x[b, j].numpy(), up[b].numpy(), hx[b, j].numpy(), dU)[:, list(STATES)]
            np.testing.assert_allclose(res.x_models[b, j].numpy(), ref, rtol=0, atol=1e-10)
    torch.testing.assert_close(torch.einsum("bn,bnps->bps", w, res.x_models), res.x_bar, rtol=0, atol=1e-12)


def test_pure_state_regulator_with_zero_output_weights(bank):
    # W_y = 0: J = ||Wx^1/2 (xbar - x_ref)||^2 + ||Wu^1/2 dU||^2 only (the Eq. 38 regulator)
    mpc = MultipleModelMPC.from_bank(bank, W_y=[0.0, 0.0], W_u=W_U, x_states=STATES, W_x=W_X)
    w, x, up, hx, hy, r, xr = inputs(bank, 1, seed=7)
    res = mpc(w, x, up, hx, hy, r, x_ref=xr[0])
    _, _, dU, _ = lstsq_solution(bank, w[0].numpy(), x[0].numpy(), up[0].numpy(), hx[0].numpy(), hy[0].numpy(),
                                 r[0].numpy(), xr[0].numpy(), np.zeros(2), W_X, W_U)
    np.testing.assert_allclose(res.dU[0].reshape(-1).numpy(), dU, rtol=0, atol=1e-10)
    # the references r do not matter then
    res2 = mpc(w, x, up, hx, hy, r + 1.0, x_ref=xr[0])
    torch.testing.assert_close(res2.dU, res.dU, rtol=0, atol=1e-13)


def test_zero_state_weights_give_the_output_tracking_solution(bank):
    old = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    new = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, x_states=STATES, W_x=np.zeros(3))
    for B in (1, 4):
        w, x, up, hx, hy, r, xr = inputs(bank, B, seed=10 + B)
        a, b = old(w, x, up, hx, hy, r, models=True), new(w, x, up, hx, hy, r, x_ref=xr, models=True)
        for k in ("dU", "u", "y_bar", "y_free", "y_models"):
            torch.testing.assert_close(getattr(b, k), getattr(a, k), rtol=1e-13, atol=1e-15)
        assert a.x_bar is None and b.x_bar.shape == (B, bank.Np, 3)


def test_default_has_no_state_term_and_is_unchanged(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    assert mpc.ns == 0 and mpc.Pi == mpc.P and mpc.x_ref is None
    assert set(mpc.state_dict()) == {"Z", "c", "Zc", "_one", "Theta", "Theta_flat", "W_y", "W_u", "_wy_full", "_Wu_diag"}


def test_gradcheck_through_the_weights_and_the_reference(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, x_states=STATES, W_x=W_X)
    for B in (1, 2):
        w, x, up, hx, hy, r, xr = inputs(bank, B, seed=20 + B)
        lg = torch.log(w).requires_grad_(True)

        def f(lg_):
            res = mpc(torch.softmax(lg_, 1), x, up, hx, hy, r, x_ref=xr)
            return res.u, res.y_bar, res.x_bar

        assert torch.autograd.gradcheck(f, (lg,), atol=1e-8, rtol=1e-6)
        xrr = xr.clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda a: mpc(w, x, up, hx, hy, r, x_ref=a).dU, (xrr,), atol=1e-8, rtol=1e-6)


def test_bounded_qp_with_state_term_equals_scipy(bank):
    lim = 0.02
    lo, hi = bank.u_op.mean(0) - lim, bank.u_op.mean(0) + lim
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, x_states=STATES, W_x=100 * W_X,
                                     u_min=lo.tolist(), u_max=hi.tolist())
    w, x, up, hx, hy, r, xr = inputs(bank, 3, seed=40)
    up = bank.u_op.mean(0).expand(3, -1).clone()
    xr = 5 * xr                                                 # a far reference: bounds become active
    mpc.set_state_reference(xr)
    res = mpc(w, x, up, hx, hy, r)
    assert (res.active != 0).any()
    m, nu = bank.Nu * bank.nu, bank.nu
    Cs = np.kron(np.tril(np.ones((bank.Nu, bank.Nu))), np.eye(nu))
    D = np.linalg.inv(Cs)
    for b in range(3):
        A, rhs, _, _ = lstsq_solution(bank, w[b].numpy(), x[b].numpy(), up[b].numpy(), hx[b].numpy(), hy[b].numpy(),
                                      r[b].numpy(), xr[b].numpy(), W_Y, 100 * W_X, W_U)
        v0 = np.tile(up[b].numpy(), bank.Nu)
        sol = scipy.optimize.lsq_linear(A @ D, rhs + A @ D @ v0, bounds=(np.tile(lo.numpy(), bank.Nu),
                                                                          np.tile(hi.numpy(), bank.Nu)),
                                        tol=1e-14, lsmr_tol="auto", max_iter=10_000)
        dU = D @ (sol.x - v0)
        np.testing.assert_allclose(res.dU[b].reshape(-1).numpy(), dU, rtol=0, atol=1e-8)
    # the gradient through the weights on the active set still exists and matches finite differences
    lg = torch.log(w).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: mpc(torch.softmax(a, 1), x, up, hx, hy, r).x_bar, (lg,),
                                    atol=1e-7, rtol=1e-5)


def test_controllers_with_the_state_term_learn_as_the_autograd_path(bank):
    nxo = bank.x_op.mean(0)
    cfg = ControllerConfig(W_y=(0.0, 0.0), W_u=(0.05, 0.05), W_x=(1.0, 2.0), x_states=(0, 1),
                           x_ref=tuple(float(v) for v in nxo[:2]), eta=50.0)
    a, b = ADMMPC(bank, 2, cfg), ADMMPC(bank, 2, replace(cfg, backend="torch"))
    assert a.backend == "compiled"
    g = torch.Generator().manual_seed(3)
    y0, i0, s = bank.y_op.mean(0), bank.i_op.mean(0), torch.full((2,), 0.05, dtype=DT)
    for k in range(6):
        y = y0 + 0.01 * torch.randn(2, bank.ny, generator=g, dtype=DT)
        iT = i0 + 0.01 * torch.randn(2, bank.ni, generator=g, dtype=DT)
        ra, rb = a.step(y, iT, y0.expand(2, -1), s), b.step(y, iT, y0.expand(2, -1), s)
        torch.testing.assert_close(ra.u, rb.u, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.network.theta, b.network.theta, rtol=0, atol=1e-12)
    assert a.mpc.ns == 2 and a.mpc.x_ref.shape == (1, 2)
    # BDM-MPC builds and steps with the same configuration
    c = BDMMPC(bank, 1, cfg)
    assert torch.isfinite(c.step(y0.unsqueeze(0), i0.unsqueeze(0), y0.unsqueeze(0)).u).all()


def test_bad_state_regulator_input_is_rejected(bank):
    mk = MultipleModelMPC.from_bank
    with pytest.raises(ShapeError, match="one weight per regulated state"):
        mk(bank, W_Y, W_U, x_states=(0, 1), W_x=(1.0,))
    with pytest.raises(ShapeError, match="without W_x"):
        mk(bank, W_Y, W_U, x_states=(0,))
    with pytest.raises(ShapeError, match="distinct indices"):
        mk(bank, W_Y, W_U, x_states=(0, 0), W_x=(1.0, 1.0))
    with pytest.raises(ShapeError, match="distinct indices"):
        mk(bank, W_Y, W_U, x_states=(bank.nxa,), W_x=(1.0,))
    with pytest.raises(SingularProblemError, match=">= 0"):
        mk(bank, W_Y, W_U, x_states=(0,), W_x=(-1.0,))
    with pytest.raises(NonFiniteError):
        mk(bank, W_Y, W_U, x_states=(0,), W_x=(float("nan"),))
    mpc = mk(bank, W_Y, W_U, x_states=(0, 1), W_x=(1.0, 1.0))
    with pytest.raises(ShapeError, match="x_ref"):
        mpc.set_state_reference([1.0, 2.0, 3.0])
    with pytest.raises(NonFiniteError):
        mpc.set_state_reference([1.0, float("inf")])
    w, x, up, hx, hy, r, _ = inputs(bank, 2)
    mpc.set_state_reference(torch.zeros(3, 2, dtype=DT))          # set for batch 3, called with batch 2
    with pytest.raises(ShapeError, match="batch"):
        mpc(w, x, up, hx, hy, r)
    plain = mk(bank, W_Y, W_U)
    with pytest.raises(ShapeError, match="no state-regulator"):
        plain(w, x, up, hx, hy, r, x_ref=torch.zeros(2, 1, dtype=DT))
    with pytest.raises(ShapeError, match="no state-regulator"):
        plain.set_state_reference([0.0])
    with pytest.raises(ShapeError, match="state_prediction"):
        MultipleModelMPC(bank.Phi, bank.Theta, bank.Lam, bank.Psi, bank.c, bank.E, Np=bank.Np, Nu=bank.Nu,
                         W_y=W_Y, W_u=W_U, W_x=(1.0,), x_ref=(0.0,))


def test_default_reference_is_the_members_mean_operating_point(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, x_states=(2, 0, 3), W_x=(1.0, 1.0, 1.0))
    ref = torch.stack([bank.x_op[:, 2].mean(), bank.x_op[:, 0].mean(), torch.zeros((), dtype=DT)])
    torch.testing.assert_close(mpc.x_ref[0], ref, rtol=0, atol=0)


def test_cost_overrides_and_learnable_cost_keep_the_state_rows(bank):
    ref = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, x_states=STATES, W_x=W_X)
    learn = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, x_states=STATES, W_x=W_X, learn_cost=True)
    w, x, up, hx, hy, r, xr = inputs(bank, 3, seed=50)
    a = ref(w, x, up, hx, hy, r, x_ref=xr)
    b = learn(w, x, up, hx, hy, r, x_ref=xr)
    c = ref(w, x, up, hx, hy, r, x_ref=xr, W_y=torch.tensor(W_Y, dtype=DT).expand(3, -1),
            W_u=torch.tensor(W_U, dtype=DT).expand(3, -1))
    for o in (b, c):
        torch.testing.assert_close(o.dU, a.dU, rtol=0, atol=1e-12)
        torch.testing.assert_close(o.x_bar, a.x_bar, rtol=0, atol=1e-12)
    # the learnable output weights get a gradient that feels the state term
    b.dU.sum().backward()
    assert torch.isfinite(learn.W_y.grad).all() and learn.W_y.grad.abs().sum() > 0
