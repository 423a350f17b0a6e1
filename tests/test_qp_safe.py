"""The bounded MPC solve always returns: exact on hard box QPs, a counted safe fallback at its cap.

The hard problems are strictly convex box QPs in 6 variables built with a known solution: dense
(non-M-matrix) Hessians up to condition 1e8, and degenerate solutions (variables at a bound with a
zero multiplier, several at one bound). They are posed to the MPC layer itself: a one-member
"bank" with a square ``Theta`` whose Hessian ``K = Theta' Theta`` is ``Cs' Q Cs`` (so the layer's QP
in the cumulative inputs is exactly ``Q``) and the reference chosen so that its linear term is ``q``.
"""
from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
import torch

from torchmpc.errors import UnknownOptionError
from torchmpc.mpc import MultipleModelMPC, QPNotConvergedError, box_qp

warnings.filterwarnings("ignore", category=UserWarning)

DT = torch.float64
NP, NU, NU_IN, NY = 3, 3, 2, 2          # P = Np*ny = 6 = m = Nu*nu: a square Theta
M = NU * NU_IN
LB, UB = -0.5, 0.5


def hard_problems(n: int, seed: int = 0, p_zero: float = 0.4):
    """``(Q (n, m, m), q (n, m), v* (n, m))``: random strictly convex box QPs with solution ``v*``.

    Four Hessian families in turn (Gram matrices with a small ridge; eigenvalues log-spaced to a
    random condition 1e2-1e8 or to 1e3 in a random orthogonal basis); ``v*`` has random variables at
    a random bound, each of whose multiplier is zero with probability ``p_zero`` (degenerate); ``q``
    follows from the KKT conditions ``Q v* - q = -mu``. A random overall scale 1e-2..1e4."""
    g = np.random.default_rng(seed)
    Qs, qs, vs = [], [], []
    for t in range(n):
        kind = t % 4
        A = g.standard_normal((M, M))
        if kind == 0:
            Q = A @ A.T + 1e-3 * np.eye(M)
        elif kind == 1:
            U = np.linalg.qr(A)[0]
            Q = U @ np.diag(np.logspace(0, g.uniform(2, 8), M)) @ U.T
        elif kind == 2:
            U = np.linalg.qr(A)[0]
            Q = U @ np.diag(np.logspace(0, 3, M)) @ U.T
        else:
            Q = A @ A.T + 1e-6 * np.eye(M)
        Q = 0.5 * (Q + Q.T)
        s = g.integers(-1, 2, M)
        v = np.where(s > 0, UB, np.where(s < 0, LB, g.uniform(LB, UB, M)))
        mu = g.exponential(1.0, M) * s * (g.random(M) >= p_zero)      # mu >= 0 at ub, <= 0 at lb
        q = Q @ v + mu
        scale = 10 ** g.uniform(-2, 4)
        Qs.append(scale * Q)
        qs.append(scale * q)
        vs.append(v)
    return np.array(Qs), np.array(qs), np.array(vs)


def layer_for(Q: np.ndarray, q: np.ndarray, **kw):
    """A bounded MPC layer whose QP in the cumulative inputs is ``(Q[b], q[b])`` for entry b
    (u_prev = 0, zero free response); returns ``(mpc, inputs of forward)``."""
    B = Q.shape[0]
    Cs = np.kron(np.tril(np.ones((NU, NU))), np.eye(NU_IN))
    K = np.einsum("ji,bjk,kl->bil", Cs, Q, Cs)                       # Cs' Q Cs
    # one member per problem: Theta_b' Theta_b = K_b (upper Cholesky factor), weights one-hot
    Th = np.linalg.cholesky(K).transpose(0, 2, 1)
    R = np.linalg.solve(Th.transpose(0, 2, 1), np.einsum("ji,bj->bi", Cs, q)[..., None])[..., 0]  # Theta'R = Cs'q
    z = np.zeros
    mpc = MultipleModelMPC(z((B, M, 1)), Th, z((B, M, NU_IN)), z((B, M, 1)), z((B, M)), z((B, 1, 1)),
                           Np=NP, Nu=NU, W_y=[1.0, 1.0], W_u=[0.0, 0.0],
                           u_min=[LB] * NU_IN, u_max=[UB] * NU_IN, **kw)
    w = torch.eye(B, dtype=DT)
    ins = (w, torch.zeros(B, B, 1, dtype=DT), torch.zeros(B, NU_IN, dtype=DT), torch.zeros(B, B, 1, dtype=DT),
           torch.zeros(B, B, NY, dtype=DT), torch.tensor(R, dtype=DT).view(B, NP, NY))
    return mpc, ins


def cumulative(dU: torch.Tensor) -> np.ndarray:
    return torch.cumsum(dU, 1).reshape(dU.shape[0], -1).detach().numpy()


def enumerate_box_qp(Q, q):
    """The minimiser by trying all 3^m active sets (independent reference)."""
    best, best_f = None, np.inf
    for s in itertools.product((-1, 0, 1), repeat=M):
        s = np.array(s)
        fx = s != 0
        v = np.where(s > 0, UB, np.where(s < 0, LB, 0.0))
        fr = ~fx
        if fr.any():
            v[fr] = np.linalg.solve(Q[np.ix_(fr, fr)], q[fr] - Q[np.ix_(fr, fx)] @ v[fx])
        if (v < LB - 1e-9).any() or (v > UB + 1e-9).any():
            continue
        f = 0.5 * v @ Q @ v - q @ v
        if f < best_f:
            best, best_f = v, f
    return best


HARD = hard_problems(100, seed=0)


def test_bounded_solve_reaches_the_exact_solution_of_hard_degenerate_problems():
    """100 hard problems in one batch: every entry converged, at the known solution (and at the
    enumerated one for 8 of them); the active set reported is that of a KKT point."""
    Q, q, vstar = HARD
    mpc, ins = layer_for(Q, q)
    with torch.no_grad():
        res = mpc(*ins)
    assert res.converged is not None and bool(res.converged.all())
    assert mpc.qp_fallbacks == 0
    v = cumulative(res.dU)
    np.testing.assert_allclose(v, vstar, atol=1e-8, rtol=0)
    for b in range(0, 100, 13):
        np.testing.assert_allclose(v[b], enumerate_box_qp(Q[b], q[b]), atol=1e-8, rtol=0)
    # multipliers of the reported active set have the binding sign (KKT), free ones are inside
    act = res.active.reshape(100, -1).numpy()
    mu = q - np.einsum("bij,bj->bi", Q, v)
    size = np.abs(q) + np.einsum("bij,bj->bi", np.abs(Q), np.abs(v))
    assert (mu[act > 0] >= -1e-10 * size[act > 0]).all() and (mu[act < 0] <= 1e-10 * size[act < 0]).all()
    assert ((v >= LB - 1e-12) & (v <= UB + 1e-12)).all()


def test_box_qp_iterations_on_hard_problems():
    """The solver itself on 400 more hard problems: converged, exact, in at most 20 iterations
    (14 measured; the layer's default cap is 50)."""
    Q, q, vstar = (torch.tensor(a) for a in hard_problems(400, seed=1, p_zero=0.5))
    lb, ub = torch.full((M,), LB, dtype=DT), torch.full((M,), UB, dtype=DT)
    r = box_qp(Q, q, lb, ub, torch.linalg.solve(Q, q), 50)
    assert bool(r.converged.all()) and r.iterations <= 20
    torch.testing.assert_close(r.v, vstar, atol=1e-8, rtol=0)


def test_box_qp_converges_in_float32():
    """The KKT test's tolerance follows the dtype (64 units in the last place in float32): the
    well-conditioned hard problems (condition below 1e4) in float32 all reach a KKT point, inside
    the box to that tolerance."""
    Q, q, _ = hard_problems(400, seed=3)
    sel = [i for i in range(400) if i % 4 in (0, 2) and np.linalg.cond(Q[i]) < 1e4]
    Q, q = (torch.tensor(a[sel], dtype=torch.float32) for a in (Q, q))
    r = box_qp(Q, q, torch.full((M,), LB), torch.full((M,), UB), torch.linalg.solve(Q, q), 50)
    assert len(sel) > 100 and bool(r.converged.all())
    tol = 64 * torch.finfo(torch.float32).eps * (1 + UB)
    assert bool(((r.v >= LB - tol) & (r.v <= UB + tol)).all())


def test_fallback_at_the_iteration_cap_is_feasible_counted_and_differentiable():
    """qp_max_iter = 1: the entries without a KKT point get the last projected iterate (feasible,
    objective no worse than the projected unconstrained solution), flagged and counted, with a
    finite gradient; ``on_qp_failure="raise"`` raises instead."""
    Q, q, vstar = HARD
    mpc, ins = layer_for(Q, q, qp_max_iter=1)
    R = ins[5].clone().requires_grad_(True)
    res = mpc(*ins[:5], R)
    conv = res.converged.numpy()
    n_fail = int((~conv).sum())
    assert n_fail > 0 and mpc.qp_fallbacks == n_fail
    v = cumulative(res.dU)
    assert ((v >= LB - 1e-12) & (v <= UB + 1e-12)).all()           # (rounding of cumsum(D v))
    f = lambda Q_, q_, v_: 0.5 * v_ @ Q_ @ v_ - q_ @ v_          # noqa: E731
    for b in np.flatnonzero(~conv):
        vp = np.clip(np.linalg.solve(Q[b], q[b]), LB, UB)      # projected unconstrained solution
        assert f(Q[b], q[b], v[b]) <= f(Q[b], q[b], vp) + 1e-12 * abs(f(Q[b], q[b], vp))
    np.testing.assert_allclose(v[conv], vstar[conv], atol=1e-8, rtol=0)
    (g,) = torch.autograd.grad(res.u.sum(), R)
    assert torch.isfinite(g).all()
    # a second call counts again
    with torch.no_grad():
        mpc(*ins)
    assert mpc.qp_fallbacks == 2 * n_fail

    strict, ins = layer_for(Q, q, qp_max_iter=1, on_qp_failure="raise")
    with pytest.raises(QPNotConvergedError, match="no KKT point after 1"):
        strict(*ins)
    with pytest.raises(UnknownOptionError):
        layer_for(Q[:1], q[:1], on_qp_failure="ignore")
    with pytest.raises(ValueError):
        layer_for(Q[:1], q[:1], qp_max_iter=0)


def test_closed_loop_counts_qp_fallbacks_in_metrics_and_tensorboard(tmp_path):
    """A short ADM-MPC run (0.1 s) with binding rotor-voltage bounds and the QP capped at one iteration:
    the run ends normally, ``qp_fallbacks`` in the metrics equals the layer's count and is > 0,
    and ``train/qp_fallback`` is logged."""
    from envs.env import RPSEnv
    from trainers.controller_factory import ControllerSettings, make_controller
    from trainers.logger import RunLogger, read_scalars
    from trainers.loop import METRIC_KEYS, run_episode

    env = RPSEnv("rps", duration=0.1, control_dt=0.01, external=["WF"], slip=0.1, wind="turbulent")
    # |Vr| <= 0.05 pu is below the operating rotor voltage (0.11 pu): the bounds bind every sample
    ad = make_controller("adm", env, ControllerSettings(eta=20.0, v_rotor_max=0.05, W_u=(0.1, 0.1)))
    ad.ctrl.mpc.qp_max_iter = 1
    logger = RunLogger(tmp_path / "run")
    r = run_episode(env, ad, logger, seed=0, log_every=5, checkpoint_every_s=0)
    logger.close()
    assert "qp_fallbacks" in METRIC_KEYS
    assert r.metrics["qp_fallbacks"] == ad.ctrl.mpc.qp_fallbacks
    assert r.metrics["qp_fallbacks"] > 0, "test needs binding bounds"
    tags = read_scalars(tmp_path / "run")
    pts = [v for _, v in tags["train/qp_fallback"]]
    assert pts[-1] == r.metrics["qp_fallbacks"] and pts == sorted(pts)
    assert r.metrics["steps"] == 10 and "safe fallback" in ad.last_error


def test_bounded_solve_converges_on_dfig_bank_hessians_with_saturated_weights():
    """The QPs of the rps DFIG bank's MPC (default settings, the move weight W_u = 0.1) at saturated weights (softmax of
    logits of spread 30, as a locked-out network gives) with u_prev at or inside its 0.5 pu bound:
    every entry converges to the enumerated solution."""
    from envs.env import RPSEnv
    from trainers.controller_factory import ControllerSettings, make_controller

    env = RPSEnv("rps", duration=0.02, control_dt=0.01, external=["WF"], slip=0.1)
    real = make_controller("adm", env, ControllerSettings(eta=1.0, W_u=(0.1, 0.1))).ctrl.mpc
    assert float(real.ub[0]) == UB and float(real.lb[0]) == LB and real.m == M
    g = torch.Generator().manual_seed(0)
    B = 200
    w = torch.softmax(30 * torch.randn(B, real.n, generator=g, dtype=DT), 1)
    Th = torch.einsum("bn,npm->bpm", w, real.Theta)
    wy = torch.cat((real.W_y.repeat(real.Np), real.W_x.repeat(real.Np)))
    K = Th.transpose(1, 2) @ (wy[:, None] * Th) + torch.diag(real.W_u.repeat(real.Nu))
    up = torch.rand(B, NU_IN, generator=g, dtype=DT) - 0.5
    up = torch.where(torch.rand(B, NU_IN, generator=g, dtype=DT) < 0.5, UB * torch.sign(up), up)
    b = 10 ** (3 * torch.rand(B, 1, generator=g, dtype=DT) - 1) * torch.randn(B, M, generator=g, dtype=DT)
    D = real.D
    Q = D.T @ K @ D
    q = b @ D + (Q @ up.repeat(1, NU).unsqueeze(2)).squeeze(2)          # D'b + Q v0
    mpc, ins = layer_for(Q.numpy(), q.numpy())
    with torch.no_grad():
        res = mpc(*ins)
    assert res.converged is not None and bool(res.converged.all())
    v = cumulative(res.dU)
    for i in range(0, B, 25):
        np.testing.assert_allclose(v[i], enumerate_box_qp(Q[i].numpy(), q[i].numpy()), atol=1e-8, rtol=0)
