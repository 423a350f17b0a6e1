"""The box-constrained QP of the bounded multiple-model MPC (``torchmpc.mpc``, "Input bounds").

``min 1/2 v'Qv - q'v`` s.t. ``lb <= v <= ub`` for symmetric positive definite ``Q``, batched:
:func:`box_qp`, a projected Newton method (Bertsekas 1982) with two candidate faces per iterate
and an exact termination test (its docstring has the algorithm and the convergence argument).
The constants below are shared with the compiled controller kernel (``torchmpc.kernel``).
"""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["QPNotConvergedError", "BoxQPResult", "box_qp", "N_ALPHA", "ARMIJO_SIGMA", "EPS_BIND", "KKT_RTOL"]


class QPNotConvergedError(RuntimeError):
    """The box-constrained QP's active-set iteration did not settle within ``qp_max_iter``."""



#: Step lengths of the projection-arc search, ``1, 1/2, ..., 2^-39`` (all evaluated at once).
N_ALPHA = 40
#: Armijo constant of the arc search (Bertsekas 1982, Eq. 29: ``0 < sigma < 1/2``).
ARMIJO_SIGMA = 1e-4
#: Largest epsilon of the epsilon-binding set (units of ``v``).
EPS_BIND = 1e-3
#: Relative rounding tolerance of the KKT test (feasibility of ``v_I``, sign of the multipliers);
#: at least 64 units in the last place of the dtype (7.6e-6 in float32).
KKT_RTOL = 1e-12


class BoxQPResult(NamedTuple):
    """Result of :func:`box_qp` (batch first).

    Attributes
    ----------
    v : Tensor (B, m)
        The KKT point where ``converged``; elsewhere the last projected iterate (feasible, the
        lowest objective of all iterates, at most that of the start point).
    at_lower, at_upper : Tensor (B, m) of bool
        The active set of the KKT point (bounds whose multiplier has the binding sign); where not
        converged, the variables of ``v`` at their bound.
    converged : Tensor (B,) of bool
        A KKT point was found within ``max_iter`` iterations.
    iterations : int
        Iterations run (the batch's maximum).
    """

    v: Tensor
    at_lower: Tensor
    at_upper: Tensor
    converged: Tensor
    iterations: int


def box_qp(Q: Tensor, q: Tensor, lb: Tensor, ub: Tensor, v: Tensor, max_iter: int) -> BoxQPResult:
    """``min 1/2 v'Qv - q'v`` s.t. ``lb <= v <= ub``, batched, for symmetric positive definite ``Q``.

    Projected Newton method of Bertsekas (1982) with the Armijo rule along the projection arc,
    plus an exact termination test; no autograd (the caller differentiates the equality-constrained
    problem on the returned active set).

    Parameters
    ----------
    Q : (B, m, m) symmetric positive definite
    q : (B, m)
    lb, ub : (m,) bounds (``-inf`` / ``inf`` allowed), ``lb <= ub``
    v : (B, m) start point (projected onto the box first)
    max_iter : int
        Iteration cap (each iteration: one batched factorisation of the two candidate systems and
        one 40-point arc search).

    Algorithm. At the iterate ``v`` (feasible) with gradient ``g = Q v - q``:

    1. epsilon-binding set ``A``: ``v_i <= lb_i + eps, g_i > 0`` or ``v_i >= ub_i - eps,
       g_i < 0``, with ``eps = min(eps0, ||v - P(v - g)||_inf)``, ``eps0 = 1e-3``; ``I`` the rest.
       Near set ``N``: every variable within ``eps`` of a bound (at the nearer bound).
    2. Candidates, one per set ``S`` in ``(A, N)``: ``v_S`` at its bounds, ``v_F = Q_FF^-1 (q_F -
       Q_FS v_S)`` on the rest (the minimiser on that face). The first that satisfies the KKT
       conditions to rounding is returned: ``lb - t <= v_F <= ub + t`` and the multipliers
       ``mu = q - Q v`` have the binding sign on ``S`` (``mu >= -t`` at an upper, ``mu <= t`` at a
       lower bound), ``t`` = 1e-12 times the size of the terms (``1 + |v|``; ``|q| + |Q||v|``),
       or 64 units in the last place where that is larger (float32: 7.6e-6).
    3. Otherwise the projected Newton step: ``d_I = -Q_II^-1 g_I`` (the reduced Newton direction),
       ``d_A = -g_A / diag(Q)_A`` (a diagonal scaling on the binding set), and the first
       ``alpha`` in ``1, 1/2, ..., 2^-39`` with the Armijo decrease along the projection arc
       ``v(alpha) = P(v + alpha d)``::

           f(v) - f(v(alpha)) >= sigma (-alpha g_I'd_I + g_A'(v_A - v_A(alpha))),  sigma = 1e-4.

       If no grid step satisfies it ``v`` is kept (seen only within rounding of the minimiser). A
       failed factorisation (possible only by rounding: ``Q_FF`` is a principal submatrix of a
       positive definite matrix) gives a non-finite candidate and step, which fail every test.

    Convergence (exact arithmetic). The scaling ``diag(Q_II^-1, diag(Q)_A^-1)`` is positive
    definite, diagonal on the binding set, with eigenvalues in ``[1/lambda_max(Q), 1/lambda_min(Q)]``
    (Cauchy interlacing), so Bertsekas 1982, Prop. 2, applies: ``f`` decreases monotonically and
    every limit point of the iterates is stationary. ``f`` is strictly convex with bounded level
    sets, so the iterates converge to the unique minimiser ``v*``. Let ``S*`` be its strictly
    active bounds (multiplier nonzero) and ``Z`` all its variables at a bound. (a) For any set
    ``S`` with ``S* <= S <= Z``, ``v*`` is the minimiser on the face of ``S`` (it lies on the face,
    its gradient is zero on the other variables, and the face problem is strictly convex).
    (b) Near ``v*`` both candidate sets lie between ``S*`` and ``Z``: a strictly active ``i`` (at
    ``lb``, ``g_i -> g*_i > 0``) has ``v_i - lb_i <= min(v_i - lb_i, g_i) <= ||v - P(v - g)||_inf``
    once ``v_i - lb_i < g_i``, so it is within ``eps`` and in both sets; a variable strictly inside
    the box at ``v*`` keeps a positive distance to its bounds while ``eps <= ||v - P(v - g)||_inf
    -> 0``, so it is in neither. Hence after finitely many iterations a candidate is ``v*`` and
    passes the test: the method stops at the exact solution, for any positive definite ``Q`` (no
    M-matrix property is needed, unlike primal-dual active-set iterations) and in degenerate cases
    (ties, zero multipliers, ``u_prev`` at a bound). The near set is what makes this fast there:
    a variable at its bound with a (nearly) zero multiplier has a gradient of either sign, so it
    may stay out of the binding set while the Newton step pushes it against the bound and the arc
    search makes only short steps (measured: up to 165 iterations on ill-conditioned degenerate
    problems with the binding-set candidate alone, at most 14 with both). In floating point the
    tolerances of step 2 absorb the rounding of the candidate; the cap ``max_iter`` bounds the
    work, and :attr:`BoxQPResult.converged` reports what happened. Non-finite ``q`` never
    converges (the caller decides what to do).
    """
    B, m = q.shape
    dt, dev = q.dtype, q.device
    rtol = max(KKT_RTOL, 64 * torch.finfo(dt).eps)
    v = torch.minimum(torch.maximum(v, lb), ub)
    alphas = 0.5 ** torch.arange(N_ALPHA, dtype=dt, device=dev)                  # (na,)
    eye = torch.eye(m, dtype=dt, device=dev)
    dQ = torch.diagonal(Q, dim1=1, dim2=2)                                          # (B, m) > 0
    Q2, q2 = Q.repeat(2, 1, 1), q.repeat(2, 1)            # the two candidate systems, stacked
    Qa2, qa2 = Q2.abs(), q2.abs()
    q2x = (2.0 * q).unsqueeze(1)
    zero = torch.zeros_like(q2)
    done = torch.zeros(B, dtype=torch.bool, device=dev)
    at_l = torch.zeros(B, m, dtype=torch.bool, device=dev)
    at_u = torch.zeros_like(at_l)
    arange_b = torch.arange(B, device=dev)
    it = 0
    for it in range(1, max_iter + 1):
        g = torch.baddbmm(q.unsqueeze(2), Q, v.unsqueeze(2), beta=-1).squeeze(2)    # Q v - q
        eps = torch.clamp((v - torch.minimum(torch.maximum(v - g, lb), ub)).abs().amax(1, keepdim=True),
                          max=EPS_BIND)
        nl, nu_ = v <= lb + eps, v >= ub - eps
        Al, Au = nl & (g > 0), nu_ & (g < 0)            # 1. the binding set
        Nl = nl & (v - lb <= ub - v)                     # the near set, at the nearer bound
        Nu = nu_ & ~Nl
        # 2. both candidate faces in one batched factorisation of 2B matrices (Q_FF and I: SPD)
        Cl, Cu = torch.cat((Al, Nl)), torch.cat((Au, Nu))
        CA = Cl | Cu
        CI = ~CA
        L = torch.linalg.cholesky_ex(Q2 * (CI.unsqueeze(2) & CI.unsqueeze(1)) + eye * CA.unsqueeze(2))[0]
        vb = torch.where(Cu, ub, torch.where(Cl, lb, zero))
        rhs = torch.where(CI, torch.baddbmm(q2.unsqueeze(2), Q2, vb.unsqueeze(2), beta=1, alpha=-1).squeeze(2), vb)
        vs = torch.cholesky_solve(rhs.unsqueeze(2), L)                               # (2B, m, 1)
        mu = torch.baddbmm(q2.unsqueeze(2), Q2, vs, alpha=-1).squeeze(2)            # q - Q v
        t_mu = torch.baddbmm(qa2.unsqueeze(2), Qa2, vs.abs()).squeeze(2).mul_(rtol)
        vs = vs.squeeze(2)
        t_v = (vs.abs() + 1.0).mul_(rtol)
        # NaN-safe form (a NaN candidate fails every test)
        ok2 = (((vs >= lb - t_v) & (vs <= ub + t_v)) | CA).all(1) & \
              ((mu >= -t_mu) | ~Cu).all(1) & ((mu <= t_mu) | ~Cl).all(1)
        k1 = ok2[:B] & ~done
        kkt = k1 | (ok2[B:] & ~done)
        if kkt.any():
            c1, c2 = k1.unsqueeze(1), kkt.unsqueeze(1)
            v = torch.where(c1, vs[:B], torch.where(c2, vs[B:], v))
            at_l = torch.where(c1, Al, torch.where(c2, Nl, at_l))
            at_u = torch.where(c1, Au, torch.where(c2, Nu, at_u))
            done = done | kkt
            if done.all():
                break
        # 3. projected Newton step, Armijo rule on the projection arc (first grid step that passes)
        In = ~(Al | Au)
        gI = torch.where(In, g, zero[:B])
        dI = torch.cholesky_solve(gI.unsqueeze(2), L[:B]).squeeze(2)                 # Q_II^-1 g_I
        d = torch.where(In, dI, g / dQ).neg_()
        V = torch.minimum(torch.maximum(torch.addcmul(v.unsqueeze(1), alphas[:, None], d.unsqueeze(1)), lb), ub)
        fV = 0.5 * ((V @ Q - q2x) * V).sum(2)                                         # (B, na)
        f0 = 0.5 * ((g - q) * v).sum(1, keepdim=True)                                 # f(v)
        pred = (gI * dI).sum(1, keepdim=True) * alphas + ((g - gI).unsqueeze(1) * (v.unsqueeze(1) - V)).sum(2)
        ok = (f0 - fV) >= ARMIJO_SIGMA * pred                                        # (B, na)
        step = ok.any(1) & ~done
        v = torch.where(step.unsqueeze(1), V[arange_b, ok.to(torch.int8).argmax(1)], v)
    if not bool(done.all()):
        keep = ~done.unsqueeze(1)
        at_l = torch.where(keep, v <= lb, at_l)
        at_u = torch.where(keep, v >= ub, at_u)
    return BoxQPResult(v, at_l, at_u, done, it)
