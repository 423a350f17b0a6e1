"""The compiled controller kernel (``torchmpc.kernel``) equals the torch reference (``backend="torch"``).

One closed loop per configuration on the synthetic bank (``torchmpc.testing``), both backends
side by side on the same plant inputs: the inputs, weights, innovations, predictions, network
parameters, momentum buffers and filter states agree to 1e-12 relative (to each quantity's own
magnitude over the run) at every sample. The run visits active input bounds and samples without,
updates skipped by ``grad_limit`` and several turbines. The same for BDM-MPC (the Bayesian
weights, ``BayesianWeighting.update``, in the kernel) and for the filter bank alone
(``filter_step``, the trainer's warm start).

The momentum buffer is compared by the step it makes on the parameters (``eta * buf`` against
``theta``): it is a sum of raw gradients, each formed from the prediction error ``y - ybar``
(~1e-6 against outputs of ~0.5 here), whose relative rounding is that of ``ybar`` magnified by
``|y| / |y - ybar|``; no two summation orders agree closer than that.
"""
import math

import pytest
import torch

from torchmpc.testing import AffinePlant, synthetic_model_bank
from torchmpc.controller import ADMMPC, BDMMPC, ControllerConfig
from torchmpc.errors import UnknownOptionError

LIM = 0.3
CONFIGS = {
    # the trainer's defaults: box bounds, slip prior, output bound, sign path, one network per turbine
    "defaults": (3, 200, 1.5e-6, dict(u_min=(-LIM, -LIM), u_max=(LIM, LIM), prior_width="auto", output_bound=2.0,
                                      eta=1e3)),
    # a shared network, the full path, w_min, sigmoid hidden units, the state regulator
    "full-shared": (2, 200, 1.5e-6, dict(u_min=(-LIM, -LIM), u_max=(LIM, LIM), path="full", per_generator_networks=False,
                                         w_min=0.01, hidden="sigmoid", W_x=(0.1, 0.1), x_states=(0, 1), eta=1e3)),
    # model matching
    "model": (1, 200, 1e-5, dict(u_min=(-LIM, -LIM), u_max=(LIM, LIM), path="model", output_bound=1.0, eta=1e3)),
}


def _reference(k, B):
    ph = torch.arange(B, dtype=torch.float64)
    return torch.stack((0.5 + 0.1 * torch.sin(k / 25 + ph), 0.1 + 0.1 * torch.cos(k / 40 + 2 * ph)), 1)


def _active(u_prev, dU):
    """Whether an input bound is active in the solution (u(k) or a later cumulative input)."""
    cum = u_prev.unsqueeze(1) + dU[:, 1:].cumsum(1)
    return bool((u_prev.abs() >= LIM - 1e-12).any() or (cum.abs() >= LIM - 1e-12).any())


def _assert_equal(rows, names, scales=None):
    """Each quantity of the reference (``row[0]``) and the kernel (``row[1]``) over the run agree to
    1e-12 relative to the reference's magnitude over the run (or ``scales[name]``)."""
    for q, qname in enumerate(names):
        a = torch.stack([r[0][q] for r in rows])
        b = torch.stack([r[1][q] for r in rows])
        scale = (scales or {}).get(qname) or float(a.abs().max())
        assert scale > 0, qname
        err = float((a - b).abs().max())
        assert err <= 1e-12 * scale, f"{qname}: max difference {err:.3g} at magnitude {scale:.3g}"


def _run(B, steps, grad_limit, cfg):
    bank, _ = synthetic_model_bank()
    ctrls = [ADMMPC(bank, batch=B, config=ControllerConfig(**cfg, backend=be)) for be in ("torch", "compiled")]
    assert [c.backend for c in ctrls] == ["torch", "compiled"]
    plants = [AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=B) for _ in ctrls]
    rows, statuses, active = [], [], 0
    for k in range(steps):
        r = _reference(k, B)
        row = []
        for ctrl, plant in zip(ctrls, plants):
            y, i_T, slip = plant.measure()
            E, gn, status = ctrl.learn_guarded(y, grad_limit)
            res = ctrl.step(y, i_T, r, slip, learn=False)
            plant.step(res.u)
            theta = ctrl.network.theta
            buf = ctrl.optimizer.state.get(theta, {}).get("momentum_buffer")
            kb = ctrl.kalman
            row.append([res.u, res.weights, res.innovations, res.y_bar, res.dU, theta.detach(),
                        torch.zeros_like(theta) if buf is None else buf, kb.x_post, kb.x_prior, ctrl.u_prev,
                        ctrl.h_x_prev, torch.zeros(B) if E is None else E])
            row[-1] = [t.clone() for t in row[-1]]
            statuses.append(status)
        active += _active(row[0][9], row[0][4])
        rows.append(row)
    return rows, statuses, active


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)      # the reference's small ops crawl with threads on a shared machine
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name,steps", [(k, None) for k in CONFIGS]
                         + [pytest.param("defaults", 1000, marks=pytest.mark.slow)])
def test_compiled_kernel_equals_the_torch_reference_in_closed_loop(name, steps, one_thread):
    B, n_steps, grad_limit, cfg = CONFIGS[name]
    steps = steps or n_steps
    rows, statuses, active = _run(B, steps, grad_limit, cfg)
    ref, com = statuses[0::2], statuses[1::2]
    assert ref == com                                   # the same update decisions at every sample
    assert ref.count("limit") > 0 and ref.count("updated") > 0       # skipped and taken updates
    assert 0 < active < steps                                        # bounds active at some samples only
    names = ("u", "weights", "innovations", "y_bar", "dU", "theta", "momentum", "x_post", "x_prior", "u_prev",
             "h_x_prev", "E")
    for r in rows:                 # the momentum buffer by the step eta * buf on theta (module docstring)
        r[0][6], r[1][6] = r[0][6] * cfg["eta"], r[1][6] * cfg["eta"]
    _assert_equal(rows, names, {"momentum": float(torch.stack([r[0][5] for r in rows]).abs().max())})
    # the learning moved the parameters (the comparison above is not of a frozen network)
    moved = float((rows[-1][0][5] - rows[0][0][5]).abs().max())
    assert moved > 1e-3 * float(rows[0][0][5].abs().max())


def test_backend_option_is_checked():
    bank, _ = synthetic_model_bank()
    with pytest.raises(UnknownOptionError, match="backend"):
        ControllerConfig(backend="numba")
    assert ADMMPC(bank, config=ControllerConfig(output="normalized_g")).backend == "torch"    # auto: supported only
    with pytest.raises(UnknownOptionError, match="output='normalized_g'"):
        ADMMPC(bank, config=ControllerConfig(output="normalized_g", backend="compiled"))
    assert ADMMPC(bank).backend == "compiled"
    ctrl = ADMMPC(bank, config=ControllerConfig(backend="torch"))
    assert ctrl.backend == "torch"
    with pytest.raises(UnknownOptionError, match="backend"):
        ctrl.backend = "fast"
    assert math.isfinite(float(ctrl.step(torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(1, 2), torch.zeros(1)).u.sum()))


@pytest.mark.parametrize("bayes_K", [None, 3e4])
def test_compiled_bdm_equals_the_torch_reference_in_closed_loop(bayes_K, one_thread):
    """BDM-MPC on both backends side by side (per-model K = S_j^-1, and a scalar K): inputs,
    weights, innovations, predictions, log-probabilities and filter states to 1e-12 relative, over
    a run with active bounds at some samples, models at the probability floor and weights that move.

    The log-probabilities are compared at the magnitude of the un-normalised update
    ``log p - e' K e / 2`` they are formed from (up to ~1e4 here, against ~7 after normalisation):
    its rounding is what two summation orders of ``e' K e`` leave in them."""
    B, steps = 3, 150
    bank, _ = synthetic_model_bank()
    cfg = dict(u_min=(-LIM, -LIM), u_max=(LIM, LIM), bayes_K=bayes_K)
    ctrls = [BDMMPC(bank, batch=B, config=ControllerConfig(**cfg, backend=be)) for be in ("torch", "compiled")]
    assert [c.backend for c in ctrls] == ["torch", "compiled"]
    plants = [AffinePlant(bank, [0, 0.5, 0.5, 0, 0], batch=B) for _ in ctrls]
    rows, active, lp_scale = [], 0, 0.0
    for k in range(steps):
        row = []
        lp0 = ctrls[0].weighting.log_p.clone()
        for ctrl, plant in zip(ctrls, plants):
            y, i_T, _ = plant.measure()
            res = ctrl.step(y, i_T, _reference(k, B))
            plant.step(res.u)
            kb = ctrl.kalman
            row.append([t.clone() for t in (res.u, res.weights, res.innovations, res.y_bar, res.dU,
                                            ctrl.weighting.log_p, kb.x_post, kb.x_prior, ctrl.u_prev, ctrl.h_x_prev)])
        active += _active(row[0][8], row[0][4])
        rows.append(row)
        e, K = row[0][2], ctrls[0].weighting.K
        quad = torch.einsum("bni,nij,bnj->bn", e, K, e) if K.dim() == 3 else K * (e * e).sum(2)
        lp_scale = max(lp_scale, float((lp0 - 0.5 * quad).abs().max()))
    assert 0 < active < steps
    w = torch.stack([r[0][1] for r in rows])
    assert bool((w == 0).any()) and float((w[-1] - w[0]).abs().max()) > 0.1     # the floor, and moving weights
    _assert_equal(rows, ("u", "weights", "innovations", "y_bar", "dU", "log_p", "x_post", "x_prior", "u_prev",
                         "h_x_prev"), {"log_p": lp_scale})


@pytest.mark.parametrize("cls", [ADMMPC, BDMMPC])
def test_compiled_filter_step_equals_the_torch_reference(cls):
    """``filter_step`` (the trainer's warm start) on both backends: the filter states, the coupling
    memory and the counters agree, and so does the first decision after it; the compiled filter
    writes the bank's own storage in place."""
    B = 2
    bank, _ = synthetic_model_bank()
    ctrls = [cls(bank, batch=B, config=ControllerConfig(backend=be)) for be in ("torch", "compiled")]
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=B)
    y, i_T, slip = plant.measure()
    x_post = None
    for k in range(30):
        for c in ctrls:
            c.filter_step(y + 1e-3 * math.sin(k / 3), i_T)
        x_post = ctrls[1].kalman.x_post if x_post is None else x_post
    assert ctrls[1].kalman.x_post is x_post              # in place: the same tensor after 29 more steps
    rows = [[[t.clone() for t in (c.kalman.x_post, c.kalman.x_prior, c.kalman.e, c.h_x_prev)] for c in ctrls]]
    _assert_equal(rows, ("x_post", "x_prior", "e", "h_x_prev"))
    assert [int(c.k) for c in ctrls] == [30, 30] and [int(c.kalman.steps) for c in ctrls] == [30, 30]
    res = [c.step(y, i_T, _reference(0, B), slip, learn=False) for c in ctrls]
    _assert_equal([[[r.u, r.weights] for r in res]], ("u", "weights"))


def test_compiled_step_sees_state_assigned_from_outside():
    """A state tensor assigned anew from outside (``ctrl.u_prev = t``, ``ctrl.kalman.x_post = t``,
    as a study does to start from a given state) is what the next compiled step uses."""
    B = 2
    bank, _ = synthetic_model_bank()
    ctrls = [ADMMPC(bank, batch=B, config=ControllerConfig(backend=be)) for be in ("torch", "compiled")]
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=B)
    y, i_T, slip = plant.measure()
    for c in ctrls:
        for k in range(3):
            c.step(y, i_T, _reference(k, B), slip)
    x = ctrls[0].kalman.x_post + 0.01
    u = ctrls[0].u_prev - 0.05
    for c in ctrls:
        c.kalman.x_post = x.clone()
        c.u_prev = u.clone()
    res = [c.step(y, i_T, _reference(3, B), slip) for c in ctrls]
    _assert_equal([[[r.u, r.weights, r.innovations] for r in res]], ("u", "weights", "innovations"))


def test_compiled_outputs_step_copies_step_trusted_views():
    """``step`` returns tensors of its own; ``step_trusted`` the controller's output storage, which
    the next step overwrites (``torchmpc.compiled``)."""
    bank, _ = synthetic_model_bank()
    c = ADMMPC(bank, batch=1)
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=1)
    y, i_T, slip = plant.measure()
    R = _reference(0, 1).unsqueeze(1).expand(1, c.Np, c.ny)
    r1 = c.step(y, i_T, _reference(0, 1), slip)
    u1 = r1.u.clone()
    t1 = c.step_trusted(y + 0.01, i_T, R, slip)
    tu = t1.u.clone()
    t2 = c.step_trusted(y - 0.01, i_T, R, slip)
    assert torch.equal(r1.u, u1)                                  # step's result: not overwritten
    assert t2.u is t1.u and not torch.equal(t1.u, tu)             # step_trusted's: the same storage, overwritten


def test_compiled_restore_loads_the_constants_of_the_checkpoint(one_thread):
    """``restore`` of a checkpoint whose state reference differs from the controller's: the
    compiled step (whose binding packs the constants as copies) uses the checkpoint's, as the
    torch reference does."""
    B, _, _, cfg = CONFIGS["full-shared"]
    bank, _ = synthetic_model_bank()
    ctrls = [ADMMPC(bank, batch=B, config=ControllerConfig(**cfg, backend=be)) for be in ("torch", "compiled")]
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=B)
    y, i_T, slip = plant.measure()
    r = _reference(0, B)
    outs = []
    for ctrl in ctrls:
        ctrl.mpc.set_state_reference(torch.tensor([0.2, -0.1], dtype=torch.float64))
        ckpt = ctrl.checkpoint()
        ctrl.mpc.set_state_reference(torch.tensor([-3.0, 4.0], dtype=torch.float64))
        ctrl.step(y, i_T, r, slip, learn=False)         # the compiled binding derived with the second reference
        ctrl.restore(ckpt)
        outs.append(ctrl.step(y, i_T, r, slip, learn=False).dU)
    assert float(ctrls[1].mpc.reference_rows[0, 0]) == 0.2
    err = float((outs[0] - outs[1]).abs().max())
    assert err <= 1e-12 * float(outs[0].abs().max()), err
