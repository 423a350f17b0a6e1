"""The multiple-model MPC layer (Eq. 29-31) against independent numpy/scipy solutions."""
import itertools

import numpy as np
import pytest
import scipy.linalg
import torch

from torchmpc.testing import synthetic_bank
from torchmpc.errors import NonFiniteError, ShapeError, SingularProblemError
from torchmpc.mpc import MultipleModelMPC

DT = torch.float64


def simulate(bank, j, x0, u_prev, hx, hy, dU):
    """Model j's outputs y(k+1..k+Np) by stepping x+ = F x + G u + E h_x + f, y = H x + g + h_y."""
    F, G, E, f, H, g = (getattr(bank, k)[j].numpy() for k in ("F", "G", "E", "f", "H", "g"))
    nu = G.shape[1]
    x = x0.copy()
    u = u_prev.copy()
    ys = []
    for i in range(bank.Np):
        if i < bank.Nu:
            u = u + dU[i * nu:(i + 1) * nu]
        x = F @ x + G @ u + E @ hx + f
        ys.append(H @ x + g + hy)
    return np.concatenate(ys)


def stacked_problem(bank, w, x, up, hx, hy):
    """Independent weighted prediction Ybar(dU) = Yf + Th dU, built by simulation (linear in dU)."""
    m = bank.Nu * bank.nu
    Yf = sum(w[j] * simulate(bank, j, x[j], up, hx[j], hy[j], np.zeros(m)) for j in range(bank.n))
    cols = []
    for i in range(m):
        e = np.zeros(m)
        e[i] = 1.0
        cols.append(sum(w[j] * simulate(bank, j, x[j], up, hx[j], hy[j], e) for j in range(bank.n)) - Yf)
    return Yf, np.stack(cols, 1)


def random_inputs(bank, B, seed=0, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    w = torch.softmax(torch.randn(B, bank.n, generator=g, dtype=DT), 1)
    x = torch.randn(B, bank.n, bank.nxa, generator=g, dtype=DT)
    up = torch.randn(B, bank.nu, generator=g, dtype=DT)
    hx = 0.3 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=DT)
    hy = 0.3 * torch.randn(B, bank.n, bank.ny, generator=g, dtype=DT)
    r = scale * torch.randn(B, bank.Np, bank.ny, generator=g, dtype=DT)
    return w, x, up, hx, hy, r


@pytest.fixture(scope="module")
def bank():
    return synthetic_bank(seed=3)


W_Y = np.array([1.0, 2.5])
W_U = np.array([0.05, 0.2])


def test_solution_equals_independent_least_squares(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    B = 4
    w, x, up, hx, hy, r = random_inputs(bank, B)
    res = mpc(w, x, up, hx, hy, r)
    wy = np.tile(W_Y, bank.Np)
    wu = np.tile(W_U, bank.Nu)
    for b in range(B):
        Yf, Th = stacked_problem(bank, w[b].numpy(), x[b].numpy(), up[b].numpy(), hx[b].numpy(), hy[b].numpy())
        R = r[b].numpy().reshape(-1)
        Als = np.vstack([np.sqrt(wy)[:, None] * Th, np.diag(np.sqrt(wu))])
        bls = np.concatenate([np.sqrt(wy) * (R - Yf), np.zeros(len(wu))])
        dU = scipy.linalg.lstsq(Als, bls)[0]
        np.testing.assert_allclose(res.dU[b].reshape(-1).numpy(), dU, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.u[b].numpy(), up[b].numpy() + dU[:bank.nu], rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.y_bar[b].reshape(-1).numpy(), Yf + Th @ dU, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.y_free[b].reshape(-1).numpy(), Yf, rtol=0, atol=1e-10)

        def J(d):
            e = R - Yf - Th @ d
            return e @ (wy * e) + d @ (wu * d)

        rng = np.random.default_rng(b)
        J0 = J(dU)
        for _ in range(20):
            assert J(dU + 1e-3 * rng.standard_normal(dU.size)) > J0


def test_per_model_predictions_are_each_models_simulation(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    w, x, up, hx, hy, r = random_inputs(bank, 2, seed=1)
    res = mpc(w, x, up, hx, hy, r, models=True)
    for b in range(2):
        for j in range(bank.n):
            Yj = simulate(bank, j, x[b, j].numpy(), up[b].numpy(), hx[b, j].numpy(), hy[b, j].numpy(),
                          res.dU[b].reshape(-1).numpy())
            np.testing.assert_allclose(res.y_models[b, j].reshape(-1).numpy(), Yj, atol=1e-10, rtol=0)
    # Eq. 29: the weighted average of the models' predictions is y_bar
    np.testing.assert_allclose(torch.einsum("bn,bnpy->bpy", w, res.y_models).numpy(), res.y_bar.numpy(), atol=1e-12)


def test_gradcheck_weights_references_and_cost(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    w, x, up, hx, hy, r = random_inputs(bank, 2, seed=2)
    logits = torch.log(w).requires_grad_(True)

    def f_w(lg):
        res = mpc(torch.softmax(lg, 1), x, up, hx, hy, r)
        return (res.u ** 2).sum() + (res.y_bar ** 2).sum(), res.dU

    assert torch.autograd.gradcheck(lambda lg: f_w(lg), (logits,), atol=1e-7, rtol=1e-6)
    rr = r.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda r_: mpc(w, x, up, hx, hy, r_).dU, (rr,), atol=1e-7, rtol=1e-6)
    wy = torch.tensor(W_Y, dtype=DT, requires_grad=True)
    wu = torch.tensor(W_U, dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, c: mpc(w, x, up, hx, hy, r, W_y=a, W_u=c).dU, (wy, wu),
                                    atol=1e-7, rtol=1e-6)
    # learnable cost weights get gradients through the module parameters too
    mpc2 = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, learn_cost=True)
    mpc2(w, x, up, hx, hy, r).dU.sum().backward()
    assert mpc2.W_y.grad is not None and torch.isfinite(mpc2.W_u.grad).all()


def test_zero_move_weights_rank_deficient_raise(bank):
    Theta = bank.Theta.clone()
    Theta[:, :, 1::2] = Theta[:, :, 0::2]          # both inputs act identically: rank deficient
    mpc = MultipleModelMPC(bank.Phi, Theta, bank.Lam, bank.Psi, bank.c, bank.E, Np=bank.Np, Nu=bank.Nu,
                           W_y=W_Y, W_u=[0.0, 0.0])
    w, x, up, hx, hy, r = random_inputs(bank, 2)
    with pytest.raises(SingularProblemError):
        mpc(w, x, up, hx, hy, r)
    # full-rank Theta with zero move weights is fine (Eq. 31 then is the least-squares inverse)
    ok = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=[0.0, 0.0])
    assert torch.isfinite(ok(w, x, up, hx, hy, r).dU).all()
    with pytest.raises(SingularProblemError):
        MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=[-1.0, 0.1])


@pytest.mark.parametrize("B", [1, 3])
def test_nan_weights_are_named_not_blamed_on_the_hessian(bank, B):
    # a NaN weight makes the Hessian NaN; the error must say the inputs are not finite
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    w, x, up, hx, hy, r = random_inputs(bank, B)
    w = w.clone()
    w[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="not finite"):
        mpc(w, x, up, hx, hy, r)


def test_shape_errors(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    w, x, up, hx, hy, r = random_inputs(bank, 2)
    with pytest.raises(ShapeError):
        mpc(w[:, :3], x, up, hx, hy, r)
    with pytest.raises(ShapeError):
        mpc(w, x[:, :, :2], up, hx, hy, r)
    with pytest.raises(ShapeError):
        mpc(w, x, up, hx, hy, r[:, :3])
    with pytest.raises(ShapeError):
        MultipleModelMPC.from_bank(bank, W_y=[1.0], W_u=W_U)


# ---------------------------------------------------------------- bounded inputs
def brute_force_box_qp(Kd, bd, up, Nu, lb, ub):
    """min dU'K dU - 2 b'dU s.t. lb <= u_prev + cumsum(dU) <= ub, by enumerating all active sets."""
    nu = up.size
    m = Kd.shape[0]
    Cs = np.kron(np.tril(np.ones((Nu, Nu))), np.eye(nu))
    v0 = np.tile(up, Nu)
    best, best_J, best_set = None, np.inf, None
    for s in itertools.product((-1, 0, 1), repeat=m):
        s = np.array(s)
        fixed = s != 0
        # variables v; dU = D (v - v0); fix v_i at bounds where s != 0
        D = np.linalg.inv(Cs)
        Q = D.T @ Kd @ D
        q = D.T @ bd + Q @ v0
        v = np.where(s > 0, ub, np.where(s < 0, lb, 0.0))
        if np.any(~np.isfinite(v[fixed])):
            continue
        free = ~fixed
        if free.any():
            v[free] = np.linalg.solve(Q[np.ix_(free, free)], q[free] - Q[np.ix_(free, fixed)] @ v[fixed])
        if np.any(v < lb - 1e-12) or np.any(v > ub + 1e-12):
            continue
        d = D @ (v - v0)
        J = d @ Kd @ d - 2 * bd @ d
        if J < best_J - 1e-14:
            best, best_J, best_set = d, J, s
    return best, best_set


def test_bounded_solution_equals_brute_force_and_unbounded_when_inactive(bank):
    lo, hi = np.array([-0.4, -0.3]), np.array([0.5, 0.35])
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, u_min=lo, u_max=hi)
    free = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    B = 6
    w, x, up, hx, hy, r = random_inputs(bank, B, seed=5, scale=3.0)
    up = 0.1 * up
    res = mpc(w, x, up, hx, hy, r)
    ref = free(w, x, up, hx, hy, r)
    wy = np.tile(W_Y, bank.Np)
    wu = np.tile(W_U, bank.Nu)
    n_active = 0
    for b in range(B):
        Yf, Th = stacked_problem(bank, w[b].numpy(), x[b].numpy(), up[b].numpy(), hx[b].numpy(), hy[b].numpy())
        Kd = Th.T @ (wy[:, None] * Th) + np.diag(wu)
        bd = Th.T @ (wy * (r[b].numpy().reshape(-1) - Yf))
        d, s = brute_force_box_qp(Kd, bd, up[b].numpy(), bank.Nu, np.tile(lo, bank.Nu), np.tile(hi, bank.Nu))
        np.testing.assert_allclose(res.dU[b].reshape(-1).numpy(), d, atol=1e-10, rtol=0)
        np.testing.assert_array_equal(res.active[b].reshape(-1).numpy(), s)
        n_active += int(np.any(s != 0))
    assert n_active >= 3, "test needs active bounds"
    # a problem with no active bound returns exactly the unconstrained solution
    w2, x2, up2, hx2, hy2, r2 = random_inputs(bank, 3, seed=6, scale=0.01)
    x2 = 0.01 * x2
    up2 = 0.0 * up2
    a = mpc(w2, x2, up2, 0 * hx2, 0 * hy2, r2)
    assert (a.active == 0).all()
    torch.testing.assert_close(a.dU, free(w2, x2, up2, 0 * hx2, 0 * hy2, r2).dU, rtol=0, atol=0)
    assert not torch.equal(res.dU, ref.dU)


def test_bounded_gradient_is_active_set_problem_gradient(bank):
    lo, hi = np.array([-0.4, -0.3]), np.array([0.5, 0.35])
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U, u_min=lo, u_max=hi)
    w, x, up, hx, hy, r = random_inputs(bank, 6, seed=5, scale=3.0)
    up = 0.1 * up
    act = mpc(w, x, up, hx, hy, r).active
    assert (act != 0).any()
    logits = torch.log(w).requires_grad_(True)
    rr = r.clone().requires_grad_(True)
    # gradcheck = central finite differences of the bounded solver itself (the active set is
    # locally constant at these points: strict complementarity), i.e. of the active-set problem
    assert torch.autograd.gradcheck(lambda lg, r_: mpc(torch.softmax(lg, 1), x, up, hx, hy, r_).dU,
                                    (logits, rr), atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(mpc(torch.softmax(logits, 1), x, up, hx, hy, rr).active, act)

    # independent: finite differences of the brute-force solution w.r.t. the reference of entry b
    b = int(torch.nonzero((act != 0).flatten(1).any(1))[0])
    wy = np.tile(W_Y, bank.Np)
    wu = np.tile(W_U, bank.Nu)
    Yf, Th = stacked_problem(bank, w[b].numpy(), x[b].numpy(), up[b].numpy(), hx[b].numpy(), hy[b].numpy())
    Kd = Th.T @ (wy[:, None] * Th) + np.diag(wu)

    def sol(Rv):
        bd = Th.T @ (wy * (Rv - Yf))
        return brute_force_box_qp(Kd, bd, up[b].numpy(), bank.Nu, np.tile(lo, bank.Nu), np.tile(hi, bank.Nu))[0]

    R0 = r[b].numpy().reshape(-1)
    h = 1e-6
    k = 3
    e = np.zeros_like(R0)
    e[k] = h
    fd = (sol(R0 + e) - sol(R0 - e)) / (2 * h)
    rr = r.clone().requires_grad_(True)
    out = mpc(w, x, up, hx, hy, rr).dU[b].reshape(-1)
    jac = torch.stack([torch.autograd.grad(out[i], rr, retain_graph=True)[0][b].reshape(-1)[k] for i in range(out.numel())])
    np.testing.assert_allclose(jac.numpy(), fd, atol=1e-7, rtol=0)


def test_from_model_bank_predictions_equal_bank_predict_stack():
    """Contract with torchmpc.bank: the layer's per-model predictions are ModelBank.predict_stack."""
    from torchmpc.testing import synthetic_model_bank

    mb, _ = synthetic_model_bank()
    mpc = MultipleModelMPC.from_bank(mb, W_y=W_Y, W_u=W_U)
    w, x, up, hx, hy, r = random_inputs(mb, 3, seed=12)
    res = mpc(w, x, up, hx, hy, r, models=True)
    ref = mb.predict_stack(x, up, res.dU.reshape(3, -1), hx, hy)
    torch.testing.assert_close(res.y_models.reshape(3, mb.n, -1), ref, rtol=0, atol=1e-12)
