"""The composed controllers (ADM-MPC, BDM-MPC) in closed loop on synthetic plants built from a bank."""
import numpy as np
import pytest
import torch

from torchmpc.testing import AffinePlant, synthetic_model_bank
from torchmpc.controller import ADMMPC, BDMMPC, ControllerConfig
from torchmpc.errors import NonFiniteError, ShapeError

DT = torch.float64


@pytest.fixture(scope="module")
def bank():
    return synthetic_model_bank()[0]


def square_reference(k, B, amp=0.1, period=50):
    ph = (k // (period // 2)) % 2
    return torch.tensor([[0.5 + amp * ph, 0.1 + amp * (1 - ph)]], dtype=DT).expand(B, 2)


def run(ctrl, plant, T, ref=square_reference, learn=True, record=None):
    out = []
    for k in range(T):
        y, i_T, slip = plant.measure()
        res = ctrl.step(y, i_T, ref(k, plant.B), slip=slip, learn=learn)
        out.append((y.clone(), res))
        plant.step(res.u)
    return out


@pytest.mark.parametrize("cls", [ADMMPC, BDMMPC])
@pytest.mark.parametrize("v", [[1, 0, 0, 0, 0], [0, 0, 0.5, 0.5, 0]])
def test_closed_loop_tracking_converges(bank, cls, v):
    """Offset-free tracking of a constant reference (integrating disturbance states in the bank)."""
    B = 2
    ctrl = cls(bank, batch=B)
    plant = AffinePlant(bank, v, batch=B)
    r = torch.tensor([[0.55, 0.15]], dtype=DT).expand(B, 2)
    out = run(ctrl, plant, 300, ref=lambda k, B: r)
    y0 = out[0][0]
    err_end = torch.stack([(y - r).abs().max() for y, _ in out[-30:]]).max()
    step = (y0 - r).abs().max()
    assert step > 0.02                     # there was something to track
    assert err_end < 0.01 * step, f"tracking error {float(err_end):.3g} after 300 steps vs step {float(step):.3g}"


@pytest.mark.parametrize("path", ["model", "full"])
def test_online_learning_moves_weights_to_the_data_generating_model(bank, path):
    """Plant = bank member 0; learning (vs the same run with frozen weights) lowers E(k) on average
    and puts the largest weight on member 0."""
    cfg = ControllerConfig(path=path, eta=100.0, alpha=0.5)
    Es = {}
    for learn in (False, True):
        ctrl = ADMMPC(bank, batch=1, config=cfg)
        plant = AffinePlant(bank, [1, 0, 0, 0, 0], batch=1)
        out = run(ctrl, plant, 500, learn=learn)
        preds = [res.y_pred for _, res in out]
        E = [0.5 * float(((out[k][0] - preds[k - 1]) ** 2).sum()) for k in range(1, len(out))]
        Es[learn] = np.mean(E[len(E) // 2:])
        w_end = out[-1][1].weights[0]
        w_start = out[0][1].weights[0]
        if learn:
            assert int(w_end.argmax()) == 0
            assert w_end[0] > w_start[0] + 0.3
            losses = [res.loss for _, res in out if res.loss is not None]
            assert len(losses) == len(out) - 1
    assert Es[True] < 0.5 * Es[False], Es


@pytest.mark.parametrize("backend", ["compiled", "torch"])
def test_checkpoint_resume_is_bit_identical(bank, backend):
    cfg = ControllerConfig(path="full", eta=50.0, alpha=0.7, backend=backend)
    B = 3
    ref = ADMMPC(bank, batch=B, config=cfg)
    plant = AffinePlant(bank, [0, 0.2, 0.8, 0, 0], batch=B)
    run(ref, plant, 20)
    ckpt = ref.checkpoint()
    plant_x, plant_t = plant.x.clone(), plant.t
    cont = run(ref, plant, 20)
    # fresh controller (different seed: its initial parameters differ), restored from the checkpoint
    new = ADMMPC(bank, batch=B, config=ControllerConfig(path="full", eta=50.0, alpha=0.7, seed=99, backend=backend))
    new.restore(ckpt)
    plant.x, plant.t = plant_x, plant_t
    resumed = run(new, plant, 20)
    for (ya, ra), (yb, rb) in zip(cont, resumed):
        assert torch.equal(ya, yb)
        for k in ("u", "y_pred", "weights", "innovations", "dU", "loss"):
            assert torch.equal(getattr(ra, k), getattr(rb, k)), k
    assert torch.equal(ref.network.theta, new.network.theta)
    assert torch.equal(ref.optimizer.state[ref.network.theta]["momentum_buffer"],
                       new.optimizer.state[new.network.theta]["momentum_buffer"])


def test_restore_of_an_unstepped_checkpoint_into_a_stepped_controller_keeps_learning(bank):
    """``p_valid`` must not alias shared flag tensors that ``load_state_dict`` writes into."""
    for backend in ("compiled", "torch"):
        ctrl = ADMMPC(bank, batch=1, config=ControllerConfig(backend=backend))
        ck0 = ctrl.checkpoint()                 # p_valid False
        plant = AffinePlant(bank, [0, 0, 1.0, 0, 0])
        for k in range(3):
            y, i_T, slip = plant.measure()
            plant.step(ctrl.step(y, i_T, square_reference(k, 1), slip=slip).u)
        ctrl.restore(ck0)
        y, i_T, slip = plant.measure()
        assert ctrl.step(y, i_T, square_reference(0, 1), slip=slip).loss is None      # nothing pending
        y, i_T, slip = plant.measure()
        assert ctrl.step(y, i_T, square_reference(1, 1), slip=slip).loss is not None  # learning resumes


def test_backends_switch_in_the_middle_of_a_run(bank):
    """Both backends read and write the same state: a run that alternates them every few samples
    stays with the run on one backend (to rounding) and keeps learning."""
    cfg = ControllerConfig(eta=300.0, u_min=(-0.3, -0.3), u_max=(0.3, 0.3), prior_width="auto", output_bound=2.0,
                           backend="compiled")
    a, b = ADMMPC(bank, batch=2, config=cfg), ADMMPC(bank, batch=2, config=cfg)     # a: compiled throughout
    pa, pb = (AffinePlant(bank, [0, 0, 0.5, 0.5, 0], batch=2) for _ in range(2))
    theta0 = a.network.theta.detach().clone()
    for k in range(24):
        b.backend = "torch" if (k // 3) % 2 else "compiled"
        assert b.kernel_unsupported() == [] and (b.backend == "torch") == bool((k // 3) % 2)
        ra = a.step(*pa.measure()[:2], square_reference(k, 2, period=8), slip=pa.measure()[2])
        rb = b.step(*pb.measure()[:2], square_reference(k, 2, period=8), slip=pb.measure()[2])
        torch.testing.assert_close(rb.u, ra.u, rtol=1e-12, atol=1e-14)
        pa.step(ra.u)
        pb.step(rb.u)
    torch.testing.assert_close(b.network.theta, a.network.theta, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(b.kalman.x_post, a.kalman.x_post, rtol=1e-12, atol=1e-14)
    assert not torch.equal(a.network.theta.detach(), theta0)


def test_bdm_step_unchanged_by_inference_mode(bank):
    a, b = BDMMPC(bank, batch=2), BDMMPC(bank, batch=2)
    plant = AffinePlant(bank, [0, 1.0, 0, 0, 0], batch=2)
    for k in range(5):
        y, i_T, _ = plant.measure()
        ra = a.step(y, i_T, square_reference(k, 2))
        with torch.no_grad():
            rb = b.step(y, i_T, square_reference(k, 2))
        assert torch.equal(ra.u, rb.u) and torch.equal(ra.weights, rb.weights)
        plant.step(ra.u)


def test_bdm_checkpoint_includes_probabilities(bank):
    a = BDMMPC(bank, batch=1)
    plant = AffinePlant(bank, [0, 0, 0, 1, 0], batch=1)
    run(a, plant, 10)
    ck = a.checkpoint()
    assert "weighting.log_p" in ck["module"] and "kalman.x_post" in ck["module"]
    b = BDMMPC(bank, batch=1)
    b.restore(ck)
    y, i_T, s = plant.measure()
    ra, rb = a.step(y, i_T, square_reference(0, 1)), b.step(y, i_T, square_reference(0, 1))
    assert torch.equal(ra.u, rb.u) and torch.equal(ra.weights, rb.weights)


def test_bad_measurements_raise_typed_errors(bank):
    c = ADMMPC(bank, batch=2)
    y = torch.full((2, 2), 0.5, dtype=DT)
    i_T = torch.zeros(2, 2, dtype=DT)
    r = torch.zeros(2, 2, dtype=DT)
    s = torch.zeros(2, dtype=DT)
    bad = y.clone()
    bad[1, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="y"):
        c.step(bad, i_T, r, slip=s)
    with pytest.raises(ShapeError):
        c.step(y[:1], i_T, r, slip=s)
    with pytest.raises(ShapeError):
        c.step(y, i_T[:, :1], r, slip=s)
    with pytest.raises(ShapeError):
        c.step(y, i_T, r, slip=None)          # ADM-MPC needs the slip for its features
    with pytest.raises(NonFiniteError):
        c.learn(bad)
    c.step(y, i_T, r, slip=s)                 # a good step still works afterwards


def test_estimation_sequence_is_kalman_step_measured(bank):
    """The controller's filter states follow KalmanBank.step_measured fed with the same signals."""
    from torchmpc.estimation import KalmanBank

    c = BDMMPC(bank, batch=2)
    kb = KalmanBank(bank, batch=2)
    plant = AffinePlant(bank, [0, 0, 0.4, 0.6, 0], batch=2)
    i_prev, u_prev = None, c.u_prev.clone()
    for k in range(12):
        y, i_T, s = plant.measure()
        res = c.step(y, i_T, square_reference(k, 2))
        if k == 0:
            _, h_y = kb.coupling(i_T, posterior=False)
            kb.correct(y, h_y)
        else:
            kb.step_measured(y, u_prev, i_prev, i_T)
        torch.testing.assert_close(c.kalman.x_post, kb.x_post, rtol=0, atol=1e-13)
        torch.testing.assert_close(res.innovations, kb.e, rtol=0, atol=1e-13)
        i_prev, u_prev = i_T, res.u
        plant.step(res.u)


def test_bounded_inputs_respected_in_closed_loop(bank):
    """With rotor-voltage bounds every applied input stays inside them and learning still runs."""
    free = ADMMPC(bank, batch=1)
    plant = AffinePlant(bank, [1, 0, 0, 0, 0], batch=1)
    us = torch.stack([res.u for _, res in run(free, plant, 60, ref=lambda k, B: square_reference(k, B, amp=0.3))])
    lo = us.min(0).values[0] + 0.3 * (us.max(0).values[0] - us.min(0).values[0])
    hi = us.max(0).values[0] - 0.3 * (us.max(0).values[0] - us.min(0).values[0])
    cfg = ControllerConfig(u_min=tuple(lo.tolist()), u_max=tuple(hi.tolist()), path="full")
    c = ADMMPC(bank, batch=1, config=cfg)
    plant = AffinePlant(bank, [1, 0, 0, 0, 0], batch=1)
    out = run(c, plant, 60, ref=lambda k, B: square_reference(k, B, amp=0.3))
    U = torch.stack([res.u[0] for _, res in out])
    assert (U >= lo - 1e-12).all() and (U <= hi + 1e-12).all()
    assert ((U - lo).abs() < 1e-9).any() or ((U - hi).abs() < 1e-9).any()   # the bounds were active
    assert all(res.loss is not None and torch.isfinite(res.loss).all() for _, res in out[1:])


def test_controller_features_are_weighting_features(bank):
    from torchmpc.weighting import weighting_features

    c = ADMMPC(bank, batch=2)
    g = torch.Generator().manual_seed(0)
    y, r, s, e = (torch.randn(*sh, generator=g, dtype=DT) for sh in ((2, 2), (2, 10, 2), (2,), (2, 5, 2)))
    torch.testing.assert_close(c.features(y, r, s, e), weighting_features(s, y, r[:, 0], e), rtol=1e-15, atol=1e-15)


def test_user_features_replace_the_default(bank):
    a, b = ADMMPC(bank, batch=1), ADMMPC(bank, batch=1)
    plant = AffinePlant(bank, [0, 1, 0, 0, 0], batch=1)
    y, i_T, s = plant.measure()
    r = square_reference(0, 1)
    ra = a.step(y, i_T, r, slip=s)
    feat = b.features(y, r.unsqueeze(1).expand(1, 10, 2), s, a.kalman.e)
    rb = b.step(y, i_T, r, features=feat)
    assert torch.equal(ra.u, rb.u) and torch.equal(ra.weights, rb.weights)
    with pytest.raises(ShapeError):
        b.step(y, i_T, r, features=feat[:, :3])


def test_init_weights_from_slip_prior(bank):
    from torchmpc.weighting import slip_prior

    c = ADMMPC(bank, batch=2)
    y = torch.tensor([[0.5, 0.1], [0.45, 0.12]], dtype=DT)
    r = y + 0.01
    slip = torch.tensor([0.05, -0.15], dtype=DT)
    with pytest.raises(ValueError):      # a prior with negative entries is outside the reachable set
        c.init_weights_from_slip(slip, y, r, mix=-1.0)
    c.init_weights_from_slip(slip, y, r)
    w = c.network(c.features(y, r.unsqueeze(1).expand(2, 10, 2), slip, torch.zeros(2, 5, 2, dtype=DT)))
    prior = 0.95 * slip_prior(slip, bank.slips) + 0.05 / 5
    torch.testing.assert_close(w, prior, rtol=0, atol=1e-12)


def test_bdm_weights_identify_the_data_generating_model(bank):
    """BDM-MPC with the default K = S_j^-1: the generating member ends with the largest weight."""
    for true in (0, 3):
        c = BDMMPC(bank, batch=1)
        plant = AffinePlant(bank, np.eye(5)[true], batch=1)
        out = run(c, plant, 300)
        w = out[-1][1].weights[0]
        assert int(w.argmax()) == true and w[true] > 0.9, w


@pytest.mark.parametrize("cls", [ADMMPC, BDMMPC])
def test_reset_starts_a_new_run(bank, cls):
    """After reset, a fresh run equals a new controller's run (ADM: with the learned parameters)."""
    c = cls(bank, batch=1)
    run(c, AffinePlant(bank, [0, 0, 1, 0, 0], batch=1), 15)
    c.reset()
    fresh = cls(bank, batch=1)
    if cls is ADMMPC:
        with torch.no_grad():
            fresh.network.theta.copy_(c.network.theta)
    a = run(c, AffinePlant(bank, [0, 0, 1, 0, 0], batch=1), 5, learn=False)
    b = run(fresh, AffinePlant(bank, [0, 0, 1, 0, 0], batch=1), 5, learn=False)
    for (_, ra), (_, rb) in zip(a, b):
        assert torch.equal(ra.u, rb.u) and torch.equal(ra.weights, rb.weights)


def test_float32_controllers_run_and_stay_close_to_float64(bank):
    b32 = bank.to(torch.float32)
    r = torch.tensor([[0.55, 0.15]], dtype=DT)
    for cls, tol in ((BDMMPC, 1e-4), (ADMMPC, 1e-2)):
        c32, c64 = cls(b32, batch=1), cls(bank, batch=1)
        p32, p64 = AffinePlant(bank, [0, 0, 1, 0, 0]), AffinePlant(bank, [0, 0, 1, 0, 0])
        for k in range(100):
            y, i_T, s = p32.measure()
            a = c32.step(y.float(), i_T.float(), r.float(), slip=s.float())
            p32.step(a.u.double())
            y, i_T, s = p64.measure()
            b = c64.step(y, i_T, r, slip=s)
            p64.step(b.u)
        assert a.u.dtype == torch.float32
        assert (a.u.double() - b.u).abs().max() < tol, cls.__name__
