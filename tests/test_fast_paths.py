"""The fast paths of the controller and the MPC layer equal the general (autograd) paths.

The ADM-MPC step learns by the hand-written vector-Jacobian products (``mpc._mpc_vjp``,
``weighting._bp_vjp``) without the autograd engine when the MPC is unconstrained
(``ADMMPC.fast``); ``fast = False`` records the graph and calls ``torch.autograd.grad``. Both must
give the same gradients, parameters and inputs, step after step, for every gradient path and
network variant; the MPC's graph-free solve must equal its forward; checkpoint/restore stays
bit-identical on the fast path.
"""
import pytest
import torch

from torchmpc.benchmarks import AffinePlant, synthetic_bank, synthetic_model_bank
from torchmpc.controller import ADMMPC, BDMMPC, ControllerConfig
from torchmpc.learning import GRADIENT_PATHS
from torchmpc.mpc import MultipleModelMPC, _mpc_vjp
from torchmpc.weighting import BPWeightingNetwork, _bp_vjp

DT = torch.float64
TOL = 1e-12


@pytest.fixture(scope="module")
def bank():
    return synthetic_model_bank()[0]


def ref(k, B):
    ph = (k // 10) % 2
    return torch.tensor([[0.5 + 0.1 * ph, 0.1 + 0.1 * (1 - ph)]], dtype=DT).expand(B, 2)


def close(a, b, tol=TOL):
    return float((a - b).abs().max()) <= tol * (1.0 + float(b.abs().max()))


@pytest.mark.parametrize("path", GRADIENT_PATHS)
@pytest.mark.parametrize("output,w_min,per_gen,B", [("softmax", 0.0, True, 1), ("softmax", 0.02, True, 3),
                                                     ("normalized_g", 0.0, False, 2), ("raw_g", 0.0, True, 2)])
def test_fast_learning_equals_autograd_learning(bank, path, output, w_min, per_gen, B):
    cfg = ControllerConfig(path=path, output=output, w_min=w_min, per_generator_networks=per_gen, eta=300.0, seed=4)
    fast, slow = ADMMPC(bank, batch=B, config=cfg), ADMMPC(bank, batch=B, config=cfg)
    slow.fast = False
    assert fast._fast_ok() and not slow._fast_ok()
    plant = AffinePlant(bank, [0, 0.3, 0.7, 0, 0], batch=B)
    moved = 0.0
    theta0 = fast.network.theta.detach().clone()
    for k in range(12):
        y, i_T, slip = plant.measure()
        rf, rs = fast.step(y, i_T, ref(k, B), slip=slip), slow.step(y, i_T, ref(k, B), slip=slip)
        assert isinstance(fast._graph[2], tuple) and slow._graph[2] is None
        if k > 0:
            assert close(fast.network.theta.grad, slow.network.theta.grad)
            if k == 1:
                assert float(fast.network.theta.grad.abs().max()) > 0
            assert close(rf.loss, rs.loss)
        for a, b in zip(rf[:6], rs[:6]):
            assert close(a, b)
        assert close(fast.network.theta.detach(), slow.network.theta.detach())
        plant.step(rs.u)
    moved = float((fast.network.theta.detach() - theta0).abs().max())
    assert moved > 1e-9          # the learning did change the parameters (the test can fail)


def test_fast_path_is_off_for_bounded_inputs_and_learning_still_runs(bank):
    cfg = ControllerConfig(u_min=(-0.05, -0.05), u_max=(0.05, 0.05), eta=300.0)
    ctrl = ADMMPC(bank, batch=1, config=cfg)
    assert not ctrl._fast_ok()
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0])
    for k in range(3):
        y, i_T, slip = plant.measure()
        res = ctrl.step(y, i_T, ref(k, 1), slip=slip)
        assert ctrl._graph[2] is None
        plant.step(res.u)
    assert res.loss is not None and ctrl.network.theta.grad is not None


def test_fast_path_checkpoint_restore_bit_identical_with_graph_rebuild(bank):
    cfg = ControllerConfig(eta=300.0)
    a = ADMMPC(bank, batch=2, config=cfg)
    plant = AffinePlant(bank, [0, 0, 0.5, 0.5, 0], batch=2)
    ins = []
    for k in range(16):
        y, i_T, slip = plant.measure()
        ins.append((y, i_T, ref(k, 2), slip))
        plant.step(a.step(*ins[-1][:3], slip=slip).u if k < 8 else torch.zeros(2, 2, dtype=DT) + 0.01 * k)
    a = ADMMPC(bank, batch=2, config=cfg)
    for k in range(8):
        a.step(*ins[k][:3], slip=ins[k][3])
    ck = a.checkpoint()
    b = ADMMPC(bank, batch=2, config=cfg)
    b.restore(ck)                      # b rebuilds the pending prediction from the stored inputs
    for k in range(8, 16):
        ra, rb = a.step(*ins[k][:3], slip=ins[k][3]), b.step(*ins[k][:3], slip=ins[k][3])
        assert torch.equal(ra.u, rb.u) and torch.equal(ra.loss, rb.loss)
        assert torch.equal(a.network.theta, b.network.theta)


def test_restore_of_an_unstepped_checkpoint_into_a_stepped_controller_keeps_learning(bank):
    """Regression: ``p_valid`` was aliased to shared flag tensors that ``load_state_dict`` wrote into."""
    ctrl = ADMMPC(bank, batch=1)
    ck0 = ctrl.checkpoint()                 # p_valid False
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0])
    for k in range(3):
        y, i_T, slip = plant.measure()
        plant.step(ctrl.step(y, i_T, ref(k, 1), slip=slip).u)
    ctrl.restore(ck0)
    y, i_T, slip = plant.measure()
    assert ctrl.step(y, i_T, ref(0, 1), slip=slip).loss is None      # nothing pending after restore
    y, i_T, slip = plant.measure()
    assert ctrl.step(y, i_T, ref(1, 1), slip=slip).loss is not None  # learning resumes


def random_problem(bank, B, seed):
    g = torch.Generator().manual_seed(seed)
    w = torch.softmax(torch.randn(B, bank.n, generator=g, dtype=DT), 1)
    x = torch.randn(B, bank.n, bank.nxa, generator=g, dtype=DT)
    up = torch.randn(B, bank.nu, generator=g, dtype=DT)
    hx = 0.1 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=DT)
    hy = 0.1 * torch.randn(B, bank.n, bank.ny, generator=g, dtype=DT)
    r = torch.randn(B, bank.Np, bank.ny, generator=g, dtype=DT)
    return g, w, x, up, hx, hy, r


@pytest.mark.parametrize("B", [1, 4])
@pytest.mark.parametrize("W_u", [(0.1, 0.2), (0.0, 0.1)])
def test_mpc_solve_saved_and_vjp_equal_forward_and_autograd(B, W_u):
    sb = synthetic_bank(seed=5)
    mpc = MultipleModelMPC.from_bank(sb, W_y=[1.0, 2.0], W_u=list(W_u))
    g, w, x, up, hx, hy, r = random_problem(sb, B, 3 + B)
    res, saved = mpc.solve_saved(w, x, up, hx, hy, r, models=True)
    ref_res = mpc(w, x, up, hx, hy, r, models=True)
    for a, b in zip(res[:5], ref_res[:5]):
        assert close(a, b)
    gu = torch.randn(B, sb.nu, generator=g, dtype=DT)
    gyb = torch.randn(B, sb.Np * sb.ny, generator=g, dtype=DT)
    wg = w.clone().requires_grad_(True)
    out = mpc(wg, x, up, hx, hy, r)
    need = (True,) + (False,) * 7
    for cu, cy in ((gu, None), (None, gyb), (gu, gyb)):
        outs, cots = [], []
        if cu is not None:
            outs, cots = outs + [out.u], cots + [cu]
        if cy is not None:
            outs, cots = outs + [out.y_bar], cots + [cy.view_as(out.y_bar)]
        (ga,) = torch.autograd.grad(outs, wg, grad_outputs=cots, retain_graph=True)
        assert close(mpc.vjp_weights(saved, cu, cy), ga)
        if B > 1:     # the batched layout is the autograd node's own backward
            assert close(_mpc_vjp(saved, False, False, need, None, cy, None, cu)[0], ga)


@pytest.mark.parametrize("output,hidden,w_min,N", [("softmax", "tanh", 0.0, 1), ("softmax", "sigmoid", 0.05, 3),
                                                   ("normalized_g", "tanh", 0.0, 3), ("raw_g", "tanh", 0.0, 1)])
def test_network_forward_saved_and_vjp_equal_autograd(output, hidden, w_min, N):
    net = BPWeightingNetwork(6, 4, 5, hidden=hidden, output=output, w_min=w_min, n_networks=N, seed=2, init_scale=2.0)
    g = torch.Generator().manual_seed(9)
    x = torch.randn(3, 6, generator=g, dtype=DT)
    gw = torch.randn(3, 5, generator=g, dtype=DT)
    w, o_h, s = net.forward_saved(x)
    net.fused = False                   # plain autograd graph of Eq. 32-33
    wa = net(x)
    (ga,) = torch.autograd.grad(wa, net.theta, grad_outputs=gw)
    assert close(w, wa.detach())
    assert close(_bp_vjp(net, net.theta, x, o_h, s, gw)[0], ga)


def test_bdm_step_unchanged_by_inference_mode(bank):
    a, b = BDMMPC(bank, batch=2), BDMMPC(bank, batch=2)
    plant = AffinePlant(bank, [0, 1.0, 0, 0, 0], batch=2)
    for k in range(5):
        y, i_T, _ = plant.measure()
        ra = a.step(y, i_T, ref(k, 2))
        with torch.no_grad():
            rb = b.step(y, i_T, ref(k, 2))
        assert torch.equal(ra.u, rb.u) and torch.equal(ra.weights, rb.weights)
        plant.step(ra.u)


@pytest.mark.parametrize("models", [False, True])
def test_batch1_two_d_solve_equals_the_batched_solve(models):
    """The batch-1 products (``_core1``, ``_solve_saved1``, ``_vjp1``) against row 0 of a batch of 2
    (the batched ``_core`` / ``_mpc_vjp``), values and weight gradients."""
    sb = synthetic_bank(seed=8)
    mpc = MultipleModelMPC.from_bank(sb, W_y=[1.0, 2.0], W_u=[0.05, 0.1])
    g, w, x, up, hx, hy, r = random_problem(sb, 2, 21)
    with torch.no_grad():
        full = mpc(w, x, up, hx, hy, r, models=models)
        one = mpc(w[:1], x[:1], up[:1], hx[:1], hy[:1], r[:1], models=models)
    res1, saved1 = mpc.solve_saved(w[:1], x[:1], up[:1], hx[:1], hy[:1], r[:1], models=models)
    res2, saved2 = mpc.solve_saved(w, x, up, hx, hy, r, models=models)
    assert saved1[0] is None and saved2[0] is not None
    for a, b, c in zip(one[:5], res1[:5], full[:5]):
        if c is not None:
            assert close(a, c[:1]) and close(b, c[:1])
    gu = torch.randn(2, sb.nu, generator=g, dtype=DT)
    gyb = torch.randn(2, sb.Np * sb.ny, generator=g, dtype=DT)
    for cu, cy in ((gu, None), (None, gyb), (gu, gyb)):
        g2 = mpc.vjp_weights(saved2, cu, cy)
        g1 = mpc.vjp_weights(saved1, None if cu is None else cu[:1], None if cy is None else cy[:1])
        assert close(g1, g2[:1])


def test_batch1_weight_gradient_node_equals_plain_autograd():
    """Batch 1 with only the weights requiring grad uses ``_MPCSolve1``; every output's gradient in
    the weights equals the plain autograd composition (``fused = False``), and ``gradcheck``."""
    sb = synthetic_bank(seed=12)
    mpc = MultipleModelMPC.from_bank(sb, W_y=[1.0, 2.0], W_u=[0.05, 0.1])
    plain = MultipleModelMPC.from_bank(sb, W_y=[1.0, 2.0], W_u=[0.05, 0.1])
    plain.fused = False
    g, w, x, up, hx, hy, r = random_problem(sb, 1, 30)
    cots = [torch.randn(1, *s, generator=g, dtype=DT) for s in ((sb.Nu, sb.nu), (sb.nu,), (sb.Np, sb.ny), (sb.Np, sb.ny))]
    for mask in ((1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1), (1, 1, 1, 1)):
        grads = []
        for m_ in (mpc, plain):
            wg = w.clone().requires_grad_(True)
            res = m_(wg, x, up, hx, hy, r)
            loss = sum(k * (c * o).sum() for k, c, o in zip(mask, cots, (res.dU, res.u, res.y_bar, res.y_free)))
            grads.append(torch.autograd.grad(loss, wg)[0])
        assert res.dU.grad_fn is not None
        assert close(grads[0], grads[1])
    wg = w.clone().requires_grad_(True)
    assert type(mpc(wg, x, up, hx, hy, r).u.grad_fn).__name__.startswith("_MPCSolve1")
    assert torch.autograd.gradcheck(lambda ww: mpc(ww, x, up, hx, hy, r)[:3], (wg,))


@pytest.mark.parametrize("cls", [ADMMPC, BDMMPC])
def test_batch1_fused_estimation_equals_kalman_and_bank_methods(bank, cls):
    """The batch-1 row-form filter step equals ``KalmanBank.predict / coupling / correct``."""
    a, b = cls(bank, batch=1), cls(bank, batch=1)
    b.fused = False
    plant = AffinePlant(bank, [0, 0.3, 0.7, 0, 0], batch=1)
    for k in range(10):
        y, i_T, slip = plant.measure()
        ra, rb = a.step(y, i_T, ref(k, 1), slip=slip), b.step(y, i_T, ref(k, 1), slip=slip)
        assert close(ra.innovations, rb.innovations, 1e-13) and close(a.kalman.x_post, b.kalman.x_post, 1e-13)
        assert close(a.kalman.x_prior, b.kalman.x_prior, 1e-13) and close(ra.u, rb.u, 1e-11)
        plant.step(rb.u)
