"""Online learning rule: Eq. 34 values, Eq. 35 momentum by hand, the sign matrix and its check."""
import numpy as np
import pytest
import torch

from torchmpc.testing import synthetic_bank
from torchmpc.errors import ModelBankError, UnknownOptionError
from torchmpc.learning import (GRADIENT_PATHS, SignPatternWarning, jacobian_sign, momentum_sgd,
                               one_step_gains, prediction_loss)

DT = torch.float64


def test_momentum_update_is_eq35_by_hand():
    eta, alpha = 0.05, 0.7
    rng = np.random.default_rng(0)
    W0 = rng.standard_normal((3, 4))
    A = rng.standard_normal((4, 4))
    W = torch.nn.Parameter(torch.tensor(W0))
    opt = momentum_sgd([W], eta, alpha)
    Wh = W0.copy()
    dW = np.zeros_like(W0)                      # dW(0) = 0
    for k in range(6):
        x = rng.standard_normal(4)
        t = rng.standard_normal(3)
        # E = 1/2 ||W tanh(A x) - t||^2, gradient by hand
        h = np.tanh(A @ x)
        grad = np.outer(Wh @ h - t, h)
        dW = -eta * grad + alpha * dW           # Eq. 35
        Wh = Wh + dW
        opt.zero_grad()
        E = 0.5 * ((W @ torch.tensor(np.tanh(A @ x)) - torch.tensor(t)) ** 2).sum()
        E.backward()
        opt.step()
        np.testing.assert_allclose(W.detach().numpy(), Wh, rtol=0, atol=1e-14)
    with pytest.raises(ValueError):
        momentum_sgd([W], 0.1, 1.0)


def test_every_path_has_the_value_of_eq34():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(3, 2, generator=g, dtype=DT)
    yb = torch.randn(3, 2, generator=g, dtype=DT, requires_grad=True)
    u = torch.randn(3, 2, generator=g, dtype=DT, requires_grad=True)
    w = torch.softmax(torch.randn(3, 4, generator=g, dtype=DT), 1)
    ym = torch.randn(3, 4, 2, generator=g, dtype=DT)
    yb_model = torch.einsum("bn,bny->by", w, ym)
    S = torch.tensor([[1.0, -1.0], [0.0, 1.0]], dtype=DT)
    for path in GRADIENT_PATHS:
        E = prediction_loss(y, yb if path != "model" else yb_model, u, S, path, weights=w, y_models=ym)
        ref = yb if path != "model" else yb_model
        torch.testing.assert_close(E, 0.5 * ((y - ref) ** 2).sum(1), rtol=0, atol=1e-15)
    with pytest.raises(UnknownOptionError):
        prediction_loss(y, yb, u, S, "chain")


def test_sign_matrix_from_bank_and_mismatch_check():
    bank = synthetic_bank(seed=1)
    G = one_step_gains(bank)
    S = jacobian_sign(G)
    np.testing.assert_array_equal(S.numpy(), np.sign(bank.Theta[0, :2, :2].numpy()))
    # the weighted sign is the same when all patterns agree
    w = torch.softmax(torch.randn(4, bank.n, dtype=DT), 1)
    np.testing.assert_array_equal(jacobian_sign(G, w).numpy(), np.broadcast_to(S.numpy(), (4, 2, 2)))
    H = jacobian_sign(one_step_gains(bank, "horizon"))
    assert H.shape == (2, 2)
    bad = G.clone()
    bad[2, 0, 1] *= -1
    with pytest.raises(ModelBankError):
        jacobian_sign(bad)
    with pytest.warns(SignPatternWarning):
        jacobian_sign(bad, on_mismatch="warn")
    with pytest.raises(UnknownOptionError):
        one_step_gains(bank, "bogus")
