"""The lock-out of the ADM weights and its fix, the bounded network outputs (issue 13).

``BPWeightingNetwork(output_bound=c)``: ``net^O = c tanh((W^O O^H + b^O) / c)`` (+ ``log pi``).
Checked: the formula by hand, the fused back-propagation against autograd and gradcheck, the
initialisation at the prior, the guarantee that no weight falls below ``e^{-2c}`` times its prior
share (which the paper's unbounded network violates after the parameter step measured in the
lock-out), the diagnostics hook ``ADMMPC.record_gradient_paths``, and (slow) the lock-out itself
on the closed loop of ``trainers/studies/lockout.md``: seed 8 of 600 s turbulent wind.
"""
import math

import pytest
import torch

from torchmpc.testing import AffinePlant, synthetic_model_bank
from torchmpc.controller import ADMMPC, ControllerConfig
from torchmpc.errors import UnknownOptionError
from torchmpc.weighting import BPWeightingNetwork, SlipPriorTempering

DT = torch.float64
SLIPS = (0.2, 0.1, 0.01, -0.1, -0.2)


def _net(c, N=1, w_min=0.0, prior=True, seed=3, init_scale=2.0):
    p = SlipPriorTempering(SLIPS, 0.05, feature_index=0, feature_scale=0.2) if prior else None
    return BPWeightingNetwork(6, 4, 5, w_min=w_min, n_networks=N, seed=seed, init_scale=init_scale, prior=p,
                              output_bound=c)


def _prior_share(x):
    slip = 0.2 * x[:, 0]
    return torch.softmax(-0.5 * ((slip[:, None] - torch.tensor(SLIPS, dtype=DT)) / 0.05) ** 2, 1)


def test_bounded_outputs_by_hand():
    net, plain = _net(1.5), _net(None, prior=False)        # same parameters (same seed)
    x = torch.randn(7, 6, dtype=DT, generator=torch.Generator().manual_seed(0))
    raw = plain.layers(x)[2]
    v = 1.5 * torch.tanh(raw / 1.5)
    torch.testing.assert_close(net.layers(x)[2], v + net.log_prior(x), rtol=1e-13, atol=1e-14)
    torch.testing.assert_close(net(x), torch.softmax(v + net.log_prior(x), 1), rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(net.output_layer(plain.layers(x)[1]), raw, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("N,w_min,prior", [(1, 0.0, True), (3, 0.01, True), (3, 0.0, False)])
def test_bounded_network_gradient_equals_finite_differences(N, w_min, prior):
    net = _net(0.8, N=N, w_min=w_min, prior=prior)
    x = torch.randn(3, 6, generator=torch.Generator().manual_seed(5), dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda th, xx: net.layers(xx, th)[3],
                                    (net.theta.detach().clone().requires_grad_(), x))


def test_no_weight_below_its_bounded_share_after_the_measured_step():
    """The lock-out step of seed 8 (``lockout.md``): one update of 2-norm 36 along the gradient that
    raises the S = -0.2 model's weight, at features of slip -0.0955. The paper's network becomes
    one-hot on that model (the others below 1e-12) and its gradient vanishes with the softmax's
    (locked: no later update can move it); with the bound every weight keeps at least ``e^{-2c}``
    of its share under the prior alone, and the gradient stays."""
    x = torch.tensor([[-0.0955 / 0.2, 0.8, 0.1, 0.0, 0.0, 0.1]], dtype=DT)
    up4 = torch.tensor([[0.0, 0.0, 0.0, 0.0, -1.0]], dtype=DT)       # descent raises w_4
    probe = torch.randn(1, 5, generator=torch.Generator().manual_seed(4), dtype=DT)
    for c in (None, 2.0):
        net = _net(c, init_scale=1.0)
        gt = torch.autograd.grad(net(x), net.theta, grad_outputs=up4)[0]
        with torch.no_grad():
            net.theta.sub_(36.0 * gt / torch.linalg.vector_norm(gt))
        w = net(x).detach()[0]
        g_after = float(torch.linalg.vector_norm(torch.autograd.grad(net(x), net.theta, grad_outputs=probe)[0]))
        if c is None:
            assert float(w[4]) > 1 - 1e-12 and float(w[:4].max()) < 1e-12
            assert g_after < 1e-10
        else:
            assert float((w / _prior_share(x)[0]).min()) >= math.exp(-2 * c)
            assert g_after > 1e-3


def test_bounded_init_from_prior_and_errors():
    bank, _ = synthetic_model_bank(n=5)
    ctrl = ADMMPC(bank, batch=2, config=ControllerConfig(prior_width="auto", output_bound=2.0))
    slip = torch.tensor([0.1, -0.05], dtype=DT)
    y = torch.zeros(2, bank.ny, dtype=DT)
    ctrl.init_weights_from_slip(slip, y, y)
    x0 = ctrl.features(y, y.unsqueeze(1), slip, torch.zeros(2, bank.n, bank.ny, dtype=DT))
    torch.testing.assert_close(ctrl.network(x0).detach(), torch.softmax(ctrl.network.log_prior(x0), 1),
                               rtol=1e-10, atol=1e-12)
    # the paper's initialisation (no tempering prior) asks for log-weights far outside (-c, c)
    plain = ADMMPC(bank, batch=1, config=ControllerConfig(output_bound=1.0))
    with pytest.raises(ValueError, match="output_bound"):
        plain.init_weights_from_slip(torch.tensor([0.1], dtype=DT), y[:1], y[:1])
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="output_bound"):
            ControllerConfig(output_bound=bad)
        with pytest.raises(ValueError, match="output_bound"):
            BPWeightingNetwork(6, 4, 5, output_bound=bad)
    with pytest.raises(UnknownOptionError, match="softmax"):
        BPWeightingNetwork(6, 4, 5, output="normalized_g", output_bound=1.0)
    from trainers.controller_factory import ControllerError, ControllerSettings

    assert ControllerSettings().output_bound == 2.0 and ControllerSettings(output_bound=None).output_bound is None
    for bad in (0.0, -1.0, math.inf, math.nan, True):
        with pytest.raises(ControllerError, match="output_bound"):
            ControllerSettings(output_bound=bad)


def test_record_gradient_paths_leaves_the_run_unchanged():
    """The diagnostics hook records the paths' gradients of every update; the configured path's
    recorded gradient is the one applied, and the closed loop is bit for bit the one without it."""
    bank = synthetic_model_bank()[0]
    cfg = ControllerConfig(eta=300.0, seed=2, prior_width="auto", output_bound=2.0)
    a, b = ADMMPC(bank, batch=1, config=cfg), ADMMPC(bank, batch=1, config=cfg)
    a.record_gradient_paths(("paper", "model", "full"))
    pa, pb = (AffinePlant(bank, [0, 0.3, 0.7, 0, 0], batch=1) for _ in range(2))
    r = torch.tensor([[0.5, 0.1]], dtype=DT)
    for k in range(6):
        y, i_T, slip = pa.measure()
        th = a.network.theta.detach().clone()
        ra = a.step(y, i_T, r, slip=slip)
        rb = b.step(*pb.measure()[:2], r, slip=pb.measure()[2])
        for u, v in zip(ra[:6], rb[:6]):
            assert torch.equal(u, v)
        if k > 0:
            rec = a.last_path_gradients
            assert set(rec) == {"paper", "model", "full"}
            assert torch.equal(rec["paper"], a.network.theta.grad)
            assert not torch.equal(rec["model"], rec["paper"])
            assert not torch.equal(a.network.theta.detach(), th)
        pa.step(ra.u)
        pb.step(rb.u)
    with pytest.raises(UnknownOptionError, match="record_gradient_paths"):
        a.record_gradient_paths(("plant",))


@pytest.mark.slow
def test_paper_rule_locks_out_and_the_bounded_rule_does_not():
    """Seed 8 of the 600 s turbulent ``mppt`` run, the first 1.2 s (``lockout.md``): the paper's
    network (``output_bound`` None) saturates on one model -- the others below 1e-20 -- and the
    DC link collapses; with the default bound the run goes on and every weight keeps at least
    ``e^{-2c}`` of its prior share."""
    from trainers.controller_factory import ControllerSettings
    from trainers.studies.lockout import trace

    # measured with the deadbeat move weight, the plant's Ps reference and no FRT (lockout.md); with
    # the FRT in force the DC link does not collapse in these 1.2 s (trainers/tuning.md)
    old = ("controller.W_u=[0.1,0.1]", "controller.ps_reference=raw", "plant.frt=false")
    paper = trace(8, sets=("controller.output_bound=null",) + old, max_s=1.2)
    assert paper["meta"]["reason"] is not None and "DC-link" in paper["meta"]["reason"]
    assert paper["w"][-1].min() < 1e-20 and paper["w"][-1].max() > 1 - 1e-12
    c = ControllerSettings().output_bound
    fixed = trace(8, sets=old, max_s=1.2)
    assert fixed["meta"]["reason"] is None and fixed["meta"]["duration_s"] == pytest.approx(1.2)
    share = torch.softmax(torch.as_tensor(fixed["log_prior"]), 1).numpy()
    assert (fixed["w"] / share).min() >= math.exp(-2 * c) * (1 - 1e-9)
