"""The fused-backward check of the weighting network shared by its tests."""
import torch

from torchmpc.weighting import _bp_vjp

DT = torch.float64


def assert_fused_backward_equals_autograd(net, seed=5):
    """The network's fused autograd node, its plain autograd graph (``fused = False``) and the
    controller's hand-written VJP (``_bp_vjp``) give the same weights and gradients (parameters
    and input) on a seeded batch of 3; returns ``(x, gw)``, the input and cotangent used."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, 6, generator=g, dtype=DT, requires_grad=True)
    gw = torch.randn(3, 5, generator=g, dtype=DT)
    w = net(x)                                 # fused autograd node
    gt, gx = torch.autograd.grad(w, (net.theta, x), grad_outputs=gw)
    net.fused = False                          # plain autograd graph of layers()
    wa = net(x)
    gta, gxa = torch.autograd.grad(wa, (net.theta, x), grad_outputs=gw)
    torch.testing.assert_close(w, wa, rtol=0, atol=1e-15)
    torch.testing.assert_close(gt, gta, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(gx, gxa, rtol=1e-12, atol=1e-14)
    _, o_h, s = net.forward_saved(x.detach())
    torch.testing.assert_close(_bp_vjp(net, net.theta, x.detach(), o_h, s, gw)[0], gta, rtol=1e-12, atol=1e-14)
    return x, gw
