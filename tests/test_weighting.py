"""Weighting: BP network on the simplex (Eq. 32-33), Bayesian recursion, slip prior, baselines."""
import math

import numpy as np
import pytest
import torch

from torchmpc.errors import ShapeError, UnknownOptionError
from torchmpc.weighting import (BayesianWeighting, BPWeightingNetwork, FixedWeighting,
                                SlipScheduledWeighting, n_weighting_features, slip_prior,
                                weighting_features)

DT = torch.float64
SLIPS = [0.2, 0.1, 0.01, -0.1, -0.2]


@pytest.mark.parametrize("output", ["softmax", "normalized_g"])
@pytest.mark.parametrize("hidden", ["tanh", "sigmoid"])
@pytest.mark.parametrize("w_min", [0.0, 0.05])
def test_network_weights_on_simplex(output, hidden, w_min):
    net = BPWeightingNetwork(7, 6, 5, hidden=hidden, output=output, w_min=w_min, init_scale=5.0)
    x = 10 * torch.randn(200, 7, dtype=DT, generator=torch.Generator().manual_seed(1))
    w = net(x)
    assert net.on_simplex
    torch.testing.assert_close(w.sum(1), torch.ones(200, dtype=DT), rtol=0, atol=1e-14)
    assert (w >= w_min - 1e-15).all() and (w <= 1 - 4 * w_min + 1e-15).all()


def test_raw_g_is_not_on_simplex_and_says_so():
    net = BPWeightingNetwork(7, 6, 5, output="raw_g", init_scale=5.0)
    assert not net.on_simplex
    w = net(torch.randn(50, 7, dtype=DT, generator=torch.Generator().manual_seed(2)))
    assert ((w > 0) & (w < 1)).all()
    assert (w.sum(1) - 1).abs().max() > 1e-3


def test_network_is_eq32_written_by_hand():
    net = BPWeightingNetwork(4, 3, 5, hidden="tanh", output="normalized_g", w_min=0.02)
    x = torch.randn(2, 4, dtype=DT)
    WH, bH, WO, bO = (p[0].detach().numpy() for p in (net.W_H, net.b_H, net.W_O, net.b_O))
    for b in range(2):
        oh = np.tanh(WH @ x[b].numpy() + bH)
        s = 1 / (1 + np.exp(-(WO @ oh + bO)))
        w = 0.02 + (1 - 5 * 0.02) * s / s.sum()
        np.testing.assert_allclose(net(x)[b].detach().numpy(), w, rtol=0, atol=1e-14)


@pytest.mark.parametrize("output", ["softmax", "normalized_g", "raw_g"])
def test_slip_prior_initialisation_gives_the_prior(output):
    w_min = 0.0 if output == "raw_g" else 0.01
    net = BPWeightingNetwork(n_weighting_features(2, 5), 8, 5, output=output, w_min=w_min)
    slip = torch.tensor([0.05], dtype=DT)
    prior = slip_prior(slip, SLIPS, kind="gaussian")
    if output != "raw_g":
        prior = 0.9 * prior + 0.1 / 5  # keep inside the reachable set (> w_min)
    x0 = weighting_features(slip, torch.tensor([[0.5, 0.1]], dtype=DT), torch.tensor([[0.5, 0.1]], dtype=DT),
                            torch.zeros(1, 5, 2, dtype=DT))
    net.init_from_prior(x0, prior)
    torch.testing.assert_close(net(x0), prior, rtol=0, atol=1e-12)


def test_slip_prior_linear_interpolation():
    p = slip_prior(torch.tensor([0.2, 0.055, -0.15, 0.5, -1.0], dtype=DT), SLIPS, kind="linear")
    expect = np.zeros((5, 5))
    expect[0, 0] = 1
    t = (0.055 - 0.01) / (0.1 - 0.01)       # between 0.01 (model 2) and 0.1 (model 1)
    expect[1, 1], expect[1, 2] = t, 1 - t
    expect[2, 3], expect[2, 4] = 0.5, 0.5
    expect[3, 0] = 1
    expect[4, 4] = 1
    np.testing.assert_allclose(p.numpy(), expect, atol=1e-14)
    w = SlipScheduledWeighting(SLIPS)(torch.tensor([0.055], dtype=DT))
    np.testing.assert_allclose(w.numpy()[0], expect[1], atol=1e-14)


def bayes_numpy(E, K, delta, floor_tol, p0):
    """Hand-written recursion of reference-data.md section 6 (probability space, float64)."""
    p = p0.copy()
    out = []
    n = p.size
    for e in E:  # e (n, ny)
        lik = np.exp(-0.5 * np.einsum("ni,ij,nj->n", e, K, e))
        p = lik * p / np.sum(lik * p)
        p = (1 - n * delta) * p + delta
        above = p > delta * (1 + floor_tol)
        w = np.where(above, p, 0.0)
        out.append((p.copy(), w / w.sum()))
    return out


def test_bayesian_equals_numpy_and_recovers_after_switch():
    rng = np.random.default_rng(0)
    n, ny = 5, 2
    preds = rng.standard_normal((n, ny))            # each model's (constant) prediction
    K = np.diag([4.0, 4.0])
    bw = BayesianWeighting(n, K=torch.tensor(K), delta=1e-3)
    E = []
    truth = [0] * 40 + [2] * 40                      # the data come from model 1, then model 3
    for t in truth:
        y = preds[t] + 0.05 * rng.standard_normal(ny)
        E.append(y[None] - preds)
    ref = bayes_numpy(E, K, 1e-3, 1e-3, np.full(n, 1 / n))
    steps_to_recover = None
    for k, e in enumerate(E):
        w = bw.update(torch.tensor(e)[None])
        np.testing.assert_allclose(bw.p[0].numpy(), ref[k][0], rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(w[0].numpy(), ref[k][1], rtol=1e-10, atol=1e-15)
        if k >= 40 and steps_to_recover is None and w[0, 2] > 0.9:
            steps_to_recover = k - 40 + 1
        if k == 39:
            assert w[0, 0] > 0.99 and bw.p[0, 2] >= 1e-3 - 1e-15   # model 3 at the floor, not 0
    # recovery bound: from the floor delta, log-odds grow by >= 1/2 e'Ke gap per step
    gap = 0.5 * min(np.sum((preds[2] - preds[j]) @ K @ (preds[2] - preds[j])) for j in range(n) if j != 2)
    bound = math.ceil((math.log(1 / 1e-3) + math.log(9 * n)) / (0.5 * gap)) + 2
    assert steps_to_recover is not None and steps_to_recover <= bound
    # checkpointable: probabilities are buffers
    assert "log_p" in bw.state_dict()


def test_bayesian_scalar_K_and_errors():
    bw = BayesianWeighting(3, K=2.0, delta=0.01, batch=2)
    e = torch.zeros(2, 3, 2, dtype=DT)
    e[:, 1] = 1.0
    w = bw.update(e)
    p = np.array([1.0, math.exp(-2.0), 1.0])
    p = p / p.sum()
    p = (1 - 3 * 0.01) * p + 0.01
    np.testing.assert_allclose(bw.p.numpy(), np.stack([p, p]), rtol=1e-12)
    with pytest.raises(ShapeError):
        bw.update(torch.zeros(2, 4, 2, dtype=DT))
    with pytest.raises(ValueError):
        BayesianWeighting(5, delta=0.3)


def test_fixed_and_options():
    f = FixedWeighting([1.0, 3.0])
    np.testing.assert_allclose(f(3).numpy(), [[0.25, 0.75]] * 3)
    with pytest.raises(UnknownOptionError):
        BPWeightingNetwork(3, 2, 2, hidden="relu")
    with pytest.raises(UnknownOptionError):
        BPWeightingNetwork(3, 2, 2, output="sparsemax")
    with pytest.raises(ShapeError):
        BPWeightingNetwork(3, 2, 2)(torch.zeros(1, 4, dtype=DT))


@pytest.mark.parametrize("output", ["softmax", "normalized_g", "raw_g"])
@pytest.mark.parametrize("hidden", ["tanh", "sigmoid"])
@pytest.mark.parametrize("N", [1, 3])
def test_network_gradient_equals_finite_differences(output, hidden, N):
    w_min = 0.0 if output == "raw_g" else 0.03
    net = BPWeightingNetwork(4, 5, 6, hidden=hidden, output=output, w_min=w_min, n_networks=N, seed=1,
                             init_scale=3.0)
    x = torch.randn(3, 4, dtype=DT, generator=torch.Generator().manual_seed(4), requires_grad=True)
    torch.testing.assert_close(net(x), net.layers(x)[3], rtol=0, atol=0)
    assert torch.autograd.gradcheck(lambda th, xx: net.layers(xx, th)[3],
                                    (net.theta.detach().clone().requires_grad_(True), x))


def test_bayesian_per_model_K():
    rng = np.random.default_rng(3)
    n, ny = 4, 2
    A = rng.standard_normal((n, ny, ny))
    K = A @ np.transpose(A, (0, 2, 1)) + np.eye(ny)
    bw = BayesianWeighting(n, K=torch.tensor(K), delta=1e-3, batch=2)
    p = np.full((2, n), 1 / n)
    for _ in range(5):
        e = rng.standard_normal((2, n, ny))
        bw.update(torch.tensor(e))
        lik = np.exp(-0.5 * np.einsum("bni,nij,bnj->bn", e, K, e))
        p = lik * p / (lik * p).sum(1, keepdims=True)
        p = (1 - n * 1e-3) * p + 1e-3
        np.testing.assert_allclose(bw.p.numpy(), p, rtol=1e-10)


@pytest.mark.parametrize("kind", ["linear", "gaussian"])
def test_slip_prior_of_a_one_member_bank_is_one(kind):
    # a synchronous machine's bank has a single member; the prior must not divide by a zero spacing
    P = slip_prior(torch.tensor([0.0, 0.3], dtype=torch.float64), [0.1], kind)
    assert torch.equal(P, torch.ones(2, 1, dtype=torch.float64))


def test_frozen_bayesian_weighting_holds_its_weights_and_probabilities():
    """``freeze(w)``: ``update`` returns ``w`` and leaves the probabilities; ``unfreeze`` resumes
    the Bayesian update from them; malformed held weights raise typed errors."""
    bw = BayesianWeighting(3, K=1.0, batch=2)
    e = torch.tensor([[[0.1, 0.0], [0.5, 0.2], [1.0, 1.0]]] * 2, dtype=torch.float64)
    bw.update(e)
    lp = bw.log_p.clone()
    w = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64)
    bw.freeze(w)
    assert bw.frozen
    for _ in range(3):
        assert torch.equal(bw.update(e), w.expand(2, 3))
    assert torch.equal(bw.log_p, lp) and torch.equal(bw.weights(), w.expand(2, 3))
    bw.unfreeze()
    assert not bw.frozen
    ref = BayesianWeighting(3, K=1.0, batch=2)
    ref.log_p.copy_(lp)
    assert torch.equal(bw.update(e), ref.update(e))
    with pytest.raises(ShapeError, match="n=3"):
        bw.freeze([0.5, 0.5])
    with pytest.raises(ValueError, match="summing to one"):
        bw.freeze([0.5, 0.6, -0.1])


def test_bdm_freeze_weights_steps_with_the_held_weights_on_torch():
    """``BDMMPC.freeze_weights``: every step returns the held weights (the compiled kernel, which
    computes the Bayesian update, is not used meanwhile: ``backend`` torch, and assigning
    "compiled" is refused); ``unfreeze_weights`` returns to the configured backend and update."""
    from torchmpc.testing import AffinePlant, synthetic_model_bank
    from torchmpc.controller import BDMMPC

    bank, _ = synthetic_model_bank()
    c = BDMMPC(bank, batch=1)
    assert c.backend == "compiled"
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0])
    w = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    c.freeze_weights(w)
    assert c.backend == "torch"
    with pytest.raises(UnknownOptionError, match="frozen weights"):
        c.backend = "compiled"
    for _ in range(5):
        y, i_T, slip = plant.measure()
        res = c.step(y, i_T, y + 0.01, slip)
        assert torch.equal(res.weights, w)
        plant.step(res.u)
    c.unfreeze_weights()
    assert c.backend == "compiled" and not c.weighting.frozen
    y, i_T, slip = plant.measure()
    assert not torch.equal(c.step(y, i_T, y + 0.01, slip).weights, w)
