"""Slip-prior tempering of the BP network (``BPWeightingNetwork(prior=...)``, beyond the paper).

``w_l ∝ pi_l(S) exp(net^O_l)`` with the Gaussian prior ``pi_l(S) = exp(-(S - S_l)^2 / 2 width^2)``:
checked against the formula written out by hand, the fused back-propagation against autograd
(parameters and input), gradcheck, the initialisation, and the typed errors.
"""
import math

import pytest
import torch

from torchmpc.controller import ADMMPC, ControllerConfig
from torchmpc.testing import synthetic_model_bank
from torchmpc.errors import ShapeError, UnknownOptionError
from torchmpc.weighting import BPWeightingNetwork, SlipPriorTempering, default_prior_width

DT = torch.float64
SLIPS = (0.2, 0.1, 0.01, -0.1, -0.2)


def _net(N=1, w_min=0.0, width=0.05, seed=3):
    prior = SlipPriorTempering(SLIPS, width, feature_index=0, feature_scale=0.2)
    return BPWeightingNetwork(6, 4, 5, w_min=w_min, n_networks=N, seed=seed, init_scale=2.0, prior=prior)


def test_default_width_is_half_the_mean_spacing():
    assert default_prior_width(SLIPS) == pytest.approx(0.05)
    assert default_prior_width((0.0, 0.3)) == pytest.approx(0.15)


@pytest.mark.parametrize("w_min", [0.0, 0.02])
def test_tempered_weights_equal_prior_times_exp_by_hand(w_min):
    net = _net(w_min=w_min)
    plain = BPWeightingNetwork(6, 4, 5, w_min=0.0, seed=3, init_scale=2.0)   # same parameters, no prior
    x = torch.randn(7, 6, dtype=DT, generator=torch.Generator().manual_seed(0))
    w = net(x)
    net_o = plain.layers(x)[2]
    slip = 0.2 * x[:, 0]
    pi = torch.exp(-(slip[:, None] - torch.tensor(SLIPS, dtype=DT)) ** 2 / (2 * 0.05 ** 2))
    wp = pi * torch.exp(net_o)
    wp = wp / wp.sum(1, keepdim=True)
    torch.testing.assert_close(w, w_min + (1 - 5 * w_min) * wp, rtol=1e-12, atol=1e-14)


def test_far_members_are_suppressed_unless_the_network_overrides():
    net = _net()
    with torch.no_grad():
        net.theta.zero_()                      # network contribution zero: w = prior
    x = torch.zeros(1, 6, dtype=DT)
    x[0, 0] = 0.03 / 0.2                       # measured slip 0.03
    w = net(x)[0].detach()
    e = [math.exp(-(0.03 - S) ** 2 / (2 * 0.05 ** 2)) for S in SLIPS]
    torch.testing.assert_close(w, torch.tensor(e, dtype=DT) / sum(e), rtol=1e-12, atol=0)
    assert w[4] < 3e-5 and w[2] > 0.65          # S = -0.2: 1.9e-5; S = 0.01 (nearest): 0.69


@pytest.mark.parametrize("N", [1, 3])
def test_network_gradient_with_the_prior_equals_finite_differences(N):
    net = _net(N=N, w_min=0.01)
    x = torch.randn(3, 6, generator=torch.Generator().manual_seed(5), dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda th, xx: net.layers(xx, th)[3],
                                    (net.theta.detach().clone().requires_grad_(), x))


def test_gradcheck_through_the_prior():
    net = _net()
    x = torch.randn(2, 6, dtype=DT, generator=torch.Generator().manual_seed(8), requires_grad=True)
    assert torch.autograd.gradcheck(lambda th, xx: net.layers(xx, th)[3], (net.theta.detach().clone().requires_grad_(),
                                                                          x))
    assert torch.autograd.gradcheck(lambda xx: net(xx), (x,))


def test_controller_init_sets_the_network_contribution_to_zero():
    bank, _ = synthetic_model_bank(n=5)
    cfg = ControllerConfig(prior_width="auto")
    ctrl = ADMMPC(bank, batch=2, config=cfg)
    slip = torch.tensor([0.1, -0.05], dtype=DT)
    y = torch.zeros(2, bank.ny, dtype=DT)
    ctrl.init_weights_from_slip(slip, y, y)
    x0 = ctrl.features(y, y.unsqueeze(1), slip, torch.zeros(2, bank.n, bank.ny, dtype=DT))
    w = ctrl.network(x0).detach()
    S = bank.slips.to(DT)
    width = default_prior_width([float(v) for v in S])
    pi = torch.softmax(-0.5 * ((slip[:, None] - S[None]) / width) ** 2, 1)
    torch.testing.assert_close(w, pi, rtol=1e-10, atol=1e-12)
    # and the network part of net^O is zero there: the logits are exactly log pi + const
    with torch.no_grad():
        net_o = ctrl.network.layers(x0)[2] - ctrl.network.log_prior(x0)
    assert float((net_o - net_o.mean(1, keepdim=True)).abs().max()) < 1e-12


def test_typed_errors():
    prior = SlipPriorTempering(SLIPS, 0.05)
    with pytest.raises(UnknownOptionError, match="softmax"):
        BPWeightingNetwork(6, 4, 5, output="normalized_g", prior=prior)
    with pytest.raises(ShapeError, match="5 bank slips"):
        BPWeightingNetwork(6, 4, 5, prior=SlipPriorTempering(SLIPS[:3], 0.05))
    with pytest.raises(ShapeError, match="feature_index"):
        BPWeightingNetwork(6, 4, 5, prior=SlipPriorTempering(SLIPS, 0.05, feature_index=6))
    for bad in (0.0, -1.0, math.nan, "wide"):
        with pytest.raises(UnknownOptionError, match="prior_width"):
            ControllerConfig(prior_width=bad)
