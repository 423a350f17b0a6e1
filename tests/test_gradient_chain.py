"""The gradient chain of Eq. 36, factor by factor, for every gradient path.

For each path the autograd gradient (one call through network -> MPC -> loss) must equal the
explicit product of the factors, each computed separately by hand in numpy:
dE/dybar analytically, the sign matrix S, du/dw from the implicit derivative of Eq. 31, dw/dO and
dO/dW from the back-propagation formulas of Eq. 32, for the output AND the hidden layer; and it
must equal central finite differences of the function the path is the exact gradient of.
"""
import numpy as np
import pytest
import torch

from torchmpc.testing import synthetic_bank
from torchmpc.learning import GRADIENT_PATHS, jacobian_sign, one_step_gains, prediction_loss
from torchmpc.mpc import MultipleModelMPC
from torchmpc.weighting import BPWeightingNetwork

DT = torch.float64
W_Y = np.array([1.0, 3.0])
W_U = np.array([0.02, 0.05])
W_MIN = 0.01


@pytest.fixture(scope="module")
def setup():
    bank = synthetic_bank(seed=7)
    mpc = MultipleModelMPC.from_bank(bank, W_y=W_Y, W_u=W_U)
    net = BPWeightingNetwork(6, 4, bank.n, hidden="tanh", output="softmax", w_min=W_MIN, seed=3, init_scale=2.0)
    g = torch.Generator().manual_seed(11)
    feat = torch.randn(1, 6, generator=g, dtype=DT)
    x = torch.randn(1, bank.n, bank.nxa, generator=g, dtype=DT)
    up = torch.randn(1, bank.nu, generator=g, dtype=DT)
    hx = 0.3 * torch.randn(1, bank.n, bank.nx, generator=g, dtype=DT)
    hy = 0.3 * torch.randn(1, bank.n, bank.ny, generator=g, dtype=DT)
    r = torch.randn(1, bank.Np, bank.ny, generator=g, dtype=DT)
    y = torch.randn(1, bank.ny, generator=g, dtype=DT)
    S = jacobian_sign(one_step_gains(bank))
    return bank, mpc, net, feat, x, up, hx, hy, r, y, S


def np_forward(bank, params, feat, x, up, hx, hy, r):
    """Network (Eq. 32-33) and MPC (Eq. 29-31) by hand; returns everything the factors need."""
    WH, bH, WO, bO = params
    n, nu, ny = bank.n, bank.nu, bank.ny
    net_h = WH @ feat + bH
    oh = np.tanh(net_h)
    net_o = WO @ oh + bO
    O = np.exp(net_o - net_o.max())
    O /= O.sum()
    w = W_MIN + (1 - n * W_MIN) * O
    Phi, Theta, Lam, Psi, c, E = (getattr(bank, k).numpy() for k in ("Phi", "Theta", "Lam", "Psi", "c", "E"))
    Yf = np.stack([Phi[j] @ x[j] + Lam[j] @ up + Psi[j] @ E[j] @ hx[j] + c[j] + np.tile(hy[j], bank.Np)
                   for j in range(n)])
    Thb = np.einsum("j,jpm->pm", w, Theta)
    yfb = w @ Yf
    wy = np.tile(W_Y, bank.Np)
    K = Thb.T @ (wy[:, None] * Thb) + np.diag(np.tile(W_U, bank.Nu))
    R = r.reshape(-1)
    dU = np.linalg.solve(K, Thb.T @ (wy * (R - yfb)))
    Y = Yf + np.einsum("jpm,m->jp", Theta, dU)          # each model's prediction under dU
    ybar = w @ Y
    return dict(net_h=net_h, oh=oh, net_o=net_o, O=O, w=w, K=K, wy=wy, dU=dU, Y=Y, ybar=ybar, R=R,
                u=up + dU[:nu], Theta=Theta, Thb=Thb)


def factors(bank, params, f, y, S):
    """The factors of Eq. 36 by hand."""
    WH, bH, WO, bO = params
    n, nu, ny = bank.n, bank.nu, bank.ny
    # dE/dybar for E = 1/2 ||y - ybar||^2 (ybar = first predicted output)
    ybar1 = f["ybar"][:ny]
    dE_dybar = ybar1 - y
    # du/dw from the implicit derivative of Eq. 31: K dU = Thb' Wy (R - yfb) =>
    # d dU / d w_l = K^-1 [Theta_l' Wy (R - Ybar) - Thb' Wy Y_l]
    e = f["R"] - f["ybar"]
    dU_dw = np.stack([np.linalg.solve(f["K"], f["Theta"][l].T @ (f["wy"] * e) - f["Thb"].T @ (f["wy"] * f["Y"][l]))
                      for l in range(n)], 1)            # (m, n)
    du_dw = dU_dw[:nu]                                   # (nu, n)
    # dw/dO (floor) and dO/dnet_o (softmax)
    O = f["O"]
    dw_dneto = (1 - n * W_MIN) * (np.diag(O) - np.outer(O, O))        # (n, n)
    # back-propagation of Eq. 32 to the parameters: d w / d theta as (n, n_theta) per parameter
    oh = f["oh"]
    M = WH.shape[1]
    Q = WH.shape[0]
    dw_dWO = np.einsum("la,b->lab", dw_dneto, oh).reshape(n, -1)       # (n, n*Q)
    dw_dbO = dw_dneto                                                  # (n, n)
    dneto_doh = WO                                                     # (n, Q)
    doh_dneth = 1 - oh ** 2                                            # tanh'
    dw_dneth = dw_dneto @ dneto_doh * doh_dneth[None, :]               # (n, Q)
    dw_dWH = np.einsum("lc,d->lcd", dw_dneth, f["feat"]).reshape(n, -1)  # (n, Q*M)
    dw_dbH = dw_dneth
    yhat1 = f["Y"][:, :ny]                                             # (n, ny) one-step predictions
    HG_bar = np.einsum("j,jyu->yu", f["w"], f["Theta"][:, :ny, :nu])   # dybar/du of the models
    return dict(dE_dybar=dE_dybar, du_dw=du_dw, dw=dict(W_O=dw_dWO, b_O=dw_dbO, W_H=dw_dWH, b_H=dw_dbH),
                yhat1=yhat1, HG_bar=HG_bar, shapes=dict(W_O=(n, Q), b_O=(n,), W_H=(Q, M), b_H=(Q,)))


def explicit_gradient(path, fac, y, S):
    """The product of the factors for each path (learning.py docstring)."""
    out = {}
    for name, dw in fac["dw"].items():
        du_dth = fac["du_dw"] @ dw                          # (nu, n_theta)
        dybar_dth_direct = fac["yhat1"].T @ dw              # path (a): sum_l yhat_l dw_l/dtheta
        if path == "paper-literal":  # dE/dybar * S * du/dO * dO/dW
            g = fac["dE_dybar"] @ S @ du_dth
        elif path == "model":    # dE/dybar * dybar/dw * dw/dO * dO/dW
            g = fac["dE_dybar"] @ dybar_dth_direct
        elif path == "paper":    # dE/dy * S * du/dO * dO/dW, dE/dy = y - ybar = -dE/dybar
            g = -fac["dE_dybar"] @ S @ du_dth
        else:                    # full: (y - ybar)' (S du - dybar), dybar = direct + HG_bar du
            g = -fac["dE_dybar"] @ (S @ du_dth - dybar_dth_direct - fac["HG_bar"] @ du_dth)
        out[name] = g.reshape(fac["shapes"][name])
    return out


def np_path_function(path, bank, params, feat, x, up, hx, hy, r, y, S, ref):
    """The scalar function whose exact gradient each path is (ref = values at the base point)."""
    f = np_forward(bank, params, feat, x, up, hx, hy, r)
    ny = bank.ny
    if path == "paper-literal":
        yb = ref["ybar"][:ny] + S @ (f["u"] - ref["u"])
        return 0.5 * np.sum((y - yb) ** 2)
    if path == "model":
        return 0.5 * np.sum((y - f["w"] @ ref["Y"][:, :ny]) ** 2)
    if path == "paper":
        return 0.5 * np.sum((y + S @ (f["u"] - ref["u"]) - ref["ybar"][:ny]) ** 2)
    return 0.5 * np.sum((y + S @ (f["u"] - ref["u"]) - f["ybar"][:ny]) ** 2)


@pytest.mark.parametrize("path", GRADIENT_PATHS)
def test_autograd_equals_product_of_factors_and_finite_differences(setup, path):
    bank, mpc, net, feat, x, up, hx, hy, r, y, S = setup
    names = ["W_H", "b_H", "W_O", "b_O"]
    params = [getattr(net, k) for k in names]
    # one autograd call
    w = net(feat)
    res = mpc(w, x, up, hx, hy, r, models=True)
    E = prediction_loss(y, res.y_bar[:, 0], res.u, S, path, weights=w, y_models=res.y_models[:, :, 0])
    grads = net.unflatten(torch.autograd.grad(E.sum(), net.theta)[0])
    # hand-written factors
    P = [p[0].detach().numpy() for p in params]
    args = (feat[0].numpy(), x[0].numpy(), up[0].numpy(), hx[0].numpy(), hy[0].numpy(), r[0].numpy())
    f = np_forward(bank, P, *args)
    f["feat"] = args[0]
    np.testing.assert_allclose(res.u[0].detach().numpy(), f["u"], atol=1e-12)   # same forward
    np.testing.assert_allclose(E.item(), 0.5 * np.sum((y[0].numpy() - f["ybar"][:bank.ny]) ** 2), atol=1e-12)
    fac = factors(bank, P, f, y[0].numpy(), S.numpy())
    expl = explicit_gradient(path, fac, y[0].numpy(), S.numpy())
    for k in names:
        g = grads[k][0].numpy()
        assert np.abs(expl[k]).max() > 1e-6, f"{path}/{k}: degenerate test"
        np.testing.assert_allclose(g, expl[k], rtol=0, atol=1e-10 * max(1.0, np.abs(expl[k]).max()),
                                   err_msg=f"{path}: {k}")
    # central finite differences of the function the path differentiates
    rng = np.random.default_rng(0)
    h = 1e-6
    for pi, k in enumerate(names):
        for _ in range(3):
            idx = tuple(rng.integers(0, s) for s in P[pi].shape)
            Pp = [a.copy() for a in P]
            Pm = [a.copy() for a in P]
            Pp[pi][idx] += h
            Pm[pi][idx] -= h
            fd = (np_path_function(path, bank, Pp, *args, y[0].numpy(), S.numpy(), f)
                  - np_path_function(path, bank, Pm, *args, y[0].numpy(), S.numpy(), f)) / (2 * h)
            np.testing.assert_allclose(grads[k][0].numpy()[idx], fd, atol=1e-7, rtol=1e-6, err_msg=f"{path}/{k}{idx}")


def test_paper_and_literal_paper_paths_have_opposite_signs(setup):
    bank, mpc, net, feat, x, up, hx, hy, r, y, S = setup
    gs = {}
    for path in ("paper", "paper-literal"):
        w = net(feat)
        res = mpc(w, x, up, hx, hy, r)
        E = prediction_loss(y, res.y_bar[:, 0], res.u, S, path)
        gs[path] = torch.autograd.grad(E.sum(), net.theta)[0]
    torch.testing.assert_close(gs["paper"], -gs["paper-literal"], rtol=0, atol=1e-15)


def test_per_generator_networks_learn_from_their_own_error(setup):
    """A batch of 2 generators with one network each: each gradient is its own B = 1 gradient."""
    bank, mpc, net, feat, x, up, hx, hy, r, y, S = setup
    net2 = BPWeightingNetwork(6, 4, bank.n, w_min=W_MIN, n_networks=2, seed=5)
    with torch.no_grad():
        for k in ("W_H", "b_H", "W_O", "b_O"):
            getattr(net2, k)[0] = getattr(net, k)[0]
    cat = lambda a, s=1.0: torch.cat([a, s * a + 0.1], 0)  # noqa: E731
    w = net2(cat(feat))
    res = mpc(w, cat(x), cat(up), cat(hx), cat(hy), cat(r), models=True)
    E = prediction_loss(cat(y), res.y_bar[:, 0], res.u, S, "full")
    g2 = net2.unflatten(torch.autograd.grad(E.sum(), net2.theta)[0])["W_O"]
    w1 = net(feat)
    res1 = mpc(w1, x, up, hx, hy, r)
    g1 = net.unflatten(torch.autograd.grad(prediction_loss(y, res1.y_bar[:, 0], res1.u, S, "full").sum(),
                                           net.theta)[0])["W_O"]
    torch.testing.assert_close(g2[0], g1[0], rtol=0, atol=1e-13)


@pytest.mark.parametrize("path", GRADIENT_PATHS)
def test_cotangent_form_equals_loss_form(setup, path):
    """The controller's vector-Jacobian form of each path equals the gradient of prediction_loss."""
    from torchmpc.learning import cotangent_pairs, path_cotangents

    bank, mpc, net, feat, x, up, hx, hy, r, y, S = setup
    w = net(feat)
    res = mpc(w, x, up, hx, hy, r, models=True)
    ym1 = res.y_models[:, :, 0]
    E = prediction_loss(y, res.y_bar[:, 0], res.u, S, path, weights=w, y_models=ym1)
    g_loss = torch.autograd.grad(E.sum(), net.theta, retain_graph=True)[0]
    yb1 = torch.bmm(w.detach().unsqueeze(1), ym1.detach()).squeeze(1) if path == "model" else res.y_bar[:, 0]
    E0, cu, cy, cw = path_cotangents(y, yb1, S, path, y_models1=ym1)
    outs, cots = cotangent_pairs(res.u, res.y_bar, w, cu, cy, cw)
    g_cot = torch.autograd.grad(outs, net.theta, grad_outputs=cots)[0]
    torch.testing.assert_close(g_cot, g_loss, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(E0, E.detach(), rtol=1e-12, atol=0)
