"""The compiled ADM-MPC kernel (``torchmpc.kernel``) equals the torch reference (``backend="torch"``).

One closed loop per configuration on the synthetic bank (``torchmpc.benchmarks``), both backends
side by side on the same plant inputs: the inputs, weights, innovations, predictions, network
parameters, momentum buffers and filter states agree to 1e-12 relative (to each quantity's own
magnitude over the run) at every sample. The run visits active input bounds and samples without,
updates skipped by ``grad_limit`` and several turbines.

The momentum buffer is compared by the step it makes on the parameters (``eta * buf`` against
``theta``): it is a sum of raw gradients, each formed from the prediction error ``y - ybar``
(~1e-6 against outputs of ~0.5 here), whose relative rounding is that of ``ybar`` magnified by
``|y| / |y - ybar|``; no two summation orders agree closer than that.
"""
import math

import pytest
import torch

from torchmpc.benchmarks import AffinePlant, synthetic_model_bank
from torchmpc.controller import ADMMPC, ControllerConfig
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


def _run(B, steps, grad_limit, cfg):
    bank, _ = synthetic_model_bank()
    ctrls = [ADMMPC(bank, batch=B, config=ControllerConfig(**cfg, backend=be)) for be in ("torch", "compiled")]
    assert [c.backend for c in ctrls] == ["torch", "compiled"]
    plants = [AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=B) for _ in ctrls]
    rows, statuses, active = [], [], 0
    ph = torch.arange(B, dtype=torch.float64)
    for k in range(steps):
        r = torch.stack((0.5 + 0.1 * torch.sin(k / 25 + ph), 0.1 + 0.1 * torch.cos(k / 40 + 2 * ph)), 1)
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
        cum = row[0][9].unsqueeze(1) + row[0][4][:, 1:].cumsum(1)
        active += bool((row[0][0].abs() >= LIM - 1e-12).any() or (cum.abs() >= LIM - 1e-12).any())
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
    for q, qname in enumerate(names):
        a = torch.stack([r[0][q] for r in rows])
        b = torch.stack([r[1][q] for r in rows])
        if qname == "momentum":                 # the step eta * buf on theta (module docstring)
            a, b = a * cfg["eta"], b * cfg["eta"]
            scale = float(torch.stack([r[0][5] for r in rows]).abs().max())
        else:
            scale = float(a.abs().max())
        assert scale > 0, qname
        err = float((a - b).abs().max())
        assert err <= 1e-12 * scale, f"{qname}: max difference {err:.3g} at magnitude {scale:.3g}"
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
