"""The solves of the multiple-model MPC layer (``torchmpc.mpc``): the SPD solve, the box QP and
the bounded solve on its active set.

:func:`spd_solve` solves ``K x = b`` by Cholesky with a hand-written backward. The box QP
``min 1/2 v'Qv - q'v`` s.t. ``lb <= v <= ub`` for symmetric positive definite ``Q``, batched:
:func:`box_qp`, a projected Newton method (Bertsekas 1982) with two candidate faces per iterate
and an exact termination test (its docstring has the algorithm and the convergence argument).
The constants below are shared with the compiled controller kernel (``torchmpc.kernel``).

Input bounds (beyond the paper; :func:`bounded_solve`)
-----------------------------------------------------
Optional box bounds ``u_min <= u(k+i) <= u_max`` on the cumulative inputs of all ``Nu`` moves
(rotor-voltage limits). In the variables ``v = Cs dU + 1_Nu kron u_prev`` (the cumulative
inputs, ``Cs`` the lower block-triangular ones matrix) the constraint is a box, and the QP
``min 1/2 v'Qv - q'v, lb <= v <= ub`` with ``Q = D'KD``, ``q = D'b + Q v0``, ``D = Cs^-1`` is
solved by :func:`torchmpc.qp.box_qp`, a batched projected Newton method (Bertsekas 1982) started at the
projection of the unconstrained solution: at each iterate two candidate faces (the
epsilon-binding set, i.e. variables at a bound whose gradient pushes outward, and the near set,
every variable within epsilon of a bound) are solved exactly as equality-constrained problems and
a candidate that satisfies the KKT conditions to rounding is returned; otherwise a projected
Newton step is taken with the Armijo rule along the projection arc ``P(v + alpha d)``. For a
strictly convex box QP this stops after finitely many iterations at the exact solution, for any
positive definite ``Q`` and in degenerate cases (the argument is in :func:`box_qp`'s docstring;
tested on 1600 random problems up to condition 1e8 with zero multipliers, at most 14
iterations; the default cap ``qp_max_iter`` is 50). The iterations run without autograd; one final differentiable solve of the equality-constrained problem on the converged
active set ``A`` (``v_A`` = its bounds, ``v_I = Q_II^-1 (q_I - Q_IA v_A)``) carries the gradient.

Safe fallback. If an entry has no KKT point after ``qp_max_iter`` iterations (for finite data
only a cap below the iterations needed can cause this), the layer (``MultipleModelMPC``) by default (``on_qp_failure="fallback"``) returns
for that entry the last projected iterate: feasible, and the lowest objective of all iterates
(the arc search descends monotonically from the projection of the unconstrained solution, so it
is never worse than that projection); where the iterate is not finite (infinite QP data), the
held input ``u_prev`` projected onto the box (``dU`` = the moves to it). Its derivative (for the online learning,
which must not fail either) is that of the equality-constrained problem on the face of the
bounds the fallback point is at, the same rule as for a converged entry (zero for a non-finite
one); ``MPCResult.converged`` is False for it, and :attr:`MultipleModelMPC.qp_fallbacks`
counts it. ``on_qp_failure="raise"`` raises :class:`QPNotConvergedError` instead.

Gradient, exactly: where no bound is active (in the whole batch) the unconstrained solution is
returned, so its gradient is the unconstrained one. Where bounds are active the gradient is that
of the equality-constrained problem on the active set, i.e. the derivative of the solution map
with the active set held fixed (the bounds are constants: their derivative is zero). This is the
true derivative wherever the active set is locally constant (strict complementarity); at a
point where a multiplier is exactly zero the solution map is not differentiable and this is one
of its one-sided derivatives.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .errors import NonFiniteError, SingularProblemError

__all__ = ["QPNotConvergedError", "BoxQPResult", "box_qp", "spd_solve", "bounded_solve", "N_ALPHA", "ARMIJO_SIGMA", "EPS_BIND", "KKT_RTOL"]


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


def _raise_not_pd(info: Tensor, K: Optional[Tensor] = None) -> None:
    """Raise the error that explains a failed Cholesky factorisation of ``K`` (error path only)."""
    bad = torch.nonzero(info).flatten().tolist()
    if K is not None and not bool(torch.isfinite(K).all()):
        raise NonFiniteError(
            f"MPC Hessian has NaN or infinite entries for batch entries {bad[:10]}: the weights, cost "
            "weights or bank matrices passed in are not finite (expected finite model weights)")
    raise SingularProblemError(
        "MPC Hessian Theta_bar' Wy Theta_bar + Wu is not positive definite for batch entries "
        f"{bad[:10]} (zero move weights with a rank-deficient Theta_bar, or negative weights); "
        "expected a symmetric positive definite matrix")


class _SPDSolve(torch.autograd.Function):
    """``x = K^-1 b`` for symmetric positive definite ``K`` (batched), by Cholesky.

    Hand-written backward (4 ops instead of the generic Cholesky backward):
    ``grad_b = K^-1 grad_x``, ``grad_K = -grad_b x'``. The latter is the derivative with all
    entries of ``K`` treated as independent; for a ``K`` built symmetrically it gives the same
    total derivative as the symmetrised form.
    """

    @staticmethod
    def forward(ctx, K: Tensor, b: Tensor) -> Tensor:  # noqa: D401
        L, info = torch.linalg.cholesky_ex(K)
        if info.any():
            _raise_not_pd(info, K)
        x = torch.cholesky_solve(b, L)
        ctx.save_for_backward(L, x)
        return x

    @staticmethod
    @once_differentiable
    def backward(ctx, gx: Tensor):
        L, x = ctx.saved_tensors
        gb = torch.cholesky_solve(gx, L)
        gK = -gb @ x.transpose(-1, -2) if ctx.needs_input_grad[0] else None
        return gK, gb


def spd_solve(K: Tensor, b: Tensor) -> Tensor:
    """Solve ``K x = b`` for batched SPD ``K`` (..., m, m), ``b`` (..., m, r); differentiable.

    Raises
    ------
    SingularProblemError
        If the Cholesky factorisation fails for any batch entry.
    """
    return _SPDSolve.apply(K, b)


def _active_set_solve(Q: Tensor, q: Tensor, lb: Tensor, ub: Tensor, v: Tensor, qp_max_iter: int,
                      on_qp_failure: str, safe, what: str, scale: Optional[Tensor] = None):
    """The box QP ``min 1/2 x'Qx - q'x, lb <= x <= ub`` of a bounded solve: :func:`box_qp` on the
    detached data from the start ``v`` (B, m), then one differentiable solve of the
    equality-constrained problem on its active set (``Q``, ``q`` carry the graph); entries without
    a KKT point get the safe fallback (the last projected iterate, or ``safe()`` (B, m) where it is
    not finite) or ``QPNotConvergedError`` (``on_qp_failure="raise"``; ``what`` names the QP).
    ``scale`` (m,) > 0: :func:`box_qp` iterates on the scaled variables ``scale * x`` (the same
    problem and solution, other units for its epsilon and Newton scaling).
    Returns ``(x (B, m, 1), at_upper, at_lower (B, m) bool, converged (B,) bool, fallbacks)``."""
    B, m = q.shape
    with torch.no_grad():
        if scale is None:
            sol = box_qp(Q.detach(), q.detach(), lb, ub, v, qp_max_iter)
        else:
            sol = box_qp(Q.detach() / (scale.unsqueeze(1) * scale), q.detach() / scale, lb * scale, ub * scale,
                         v * scale, qp_max_iter)
            sol = sol._replace(v=sol.v / scale)
        conv = sol.converged
        n_fail = 0 if sol.iterations < qp_max_iter else int((~conv).sum())
        if n_fail:
            if on_qp_failure == "raise":
                raise QPNotConvergedError(
                    f"{what}: no KKT point after {qp_max_iter} projected-Newton "
                    f"iterations for {n_fail} of {B} batch entries; expected convergence (increase "
                    "qp_max_iter, or on_qp_failure='fallback' for the safe action)")
            # safe action: the last projected iterate (lowest objective so far); where it is
            # not finite, the caller's safe point
            vf = sol.v
            bad = ~torch.isfinite(vf).all(1, keepdim=True)
            if bad.any():
                vf = torch.where(bad, safe(), vf)
            keep = conv.unsqueeze(1)
            act_u = torch.where(keep, sol.at_upper, vf >= ub)
            act_l = torch.where(keep, sol.at_lower, (vf <= lb) & (vf < ub))
        else:
            act_u, act_l = sol.at_upper, sol.at_lower
    # One differentiable solve on the converged active set (fallback entries: on the face of
    # the bounds the fallback point is at, for the derivative only).
    A = act_u | act_l
    In = ~A
    vb = torch.where(act_u, ub, torch.where(act_l, lb, torch.zeros_like(v)))
    eye = torch.eye(m, dtype=Q.dtype, device=Q.device)
    M = Q * (In.unsqueeze(2) & In.unsqueeze(1)) + eye * A.unsqueeze(2)
    rhs = torch.where(In, q - (Q @ vb.unsqueeze(2)).squeeze(2), vb)
    if n_fail:
        rhs = torch.where(bad, torch.zeros_like(rhs), rhs)              # no NaN into the graph
        vs = spd_solve(M, rhs.unsqueeze(2))
        # fallback entries: the value of the fallback point, the derivative of that face's solve
        x = torch.where(conv.view(B, 1, 1), vs, vf.unsqueeze(2) + (vs - vs.detach()))
    else:
        x = spd_solve(M, rhs.unsqueeze(2))                               # (B, m, 1)
    return x, act_u, act_l, conv, n_fail


def bounded_solve(K: Tensor, b: Tensor, dU: Tensor, u_prev: Tensor, Cs: Tensor, D: Tensor, lb: Tensor, ub: Tensor,
                  Nu: int, qp_max_iter: int, on_qp_failure: str):
    """The bounded MPC solve (module docstring, "Input bounds"): for the unconstrained solution
    ``dU = K^-1 b`` (B, m, 1) of the moves, the box QP in the cumulative inputs ``v = Cs dU + v0``
    (``D = Cs^-1``, bounds ``lb, ub`` (m,)) by :func:`box_qp`, then one differentiable solve on its
    active set; entries without a KKT point get the safe fallback (or ``QPNotConvergedError`` with
    ``on_qp_failure="raise"``).
    Returns ``(dU (B, m, 1), active (B, Nu, nu) int8, converged (B,) bool or None, fallbacks)``."""
    B, m = K.shape[0], K.shape[1]
    nu = m // Nu
    v0 = u_prev.repeat(1, Nu)                                            # (B, m)
    with torch.no_grad():
        v = (Cs @ dU.detach()).squeeze(2) + v0.detach()
        if not ((v > ub).any() or (v < lb).any()):
            return dU, torch.zeros(B, Nu, nu, dtype=torch.int8, device=K.device), None, 0
    Q = D.T @ K @ D
    q = (D.T @ b).squeeze(2) + (Q @ v0.unsqueeze(2)).squeeze(2)
    v, act_u, act_l, conv, n_fail = _active_set_solve(
        Q, q, lb, ub, v, qp_max_iter, on_qp_failure,
        lambda: torch.minimum(torch.maximum(v0.detach(), lb), ub), "box-constrained MPC QP")
    dU = D @ (v - v0.unsqueeze(2))
    active = (act_u.to(torch.int8) - act_l.to(torch.int8)).view(B, Nu, nu)
    return dU, active, conv, n_fail


def output_constrained_solve(K: Tensor, b: Tensor, dU: Tensor, u_prev: Tensor, Cs: Tensor, D: Tensor, lb: Tensor,
                             ub: Tensor, Nu: int, Gz: Tensor, zf: Tensor, z_lo: Tensor, z_hi: Tensor, rho: Tensor,
                             qp_max_iter: int, on_qp_failure: str):
    """The MPC solve with soft output constraints (module docstring, "Output constraints").

    ``dU = K^-1 b`` (B, m, 1) is the unconstrained solution, ``z = zf + Gz dU`` (``zf`` (B, c),
    ``Gz`` (B, c, m)) the constrained rows, ``z_lo <= z <= z_hi`` (c,) their soft bounds with the
    weights ``rho`` (c,) > 0, ``lb <= v <= ub`` (m,) the hard input box on ``v = Cs dU + v0``
    (infinite without input bounds). The box QP in ``(v, w)`` (``w`` in ``[z_lo, z_hi]``) is solved
    by :func:`box_qp` and differentiated on its active set (:func:`_active_set_solve`).
    Returns ``(dU (B, m, 1), active (B, Nu, nu) int8, z_active (B, c) int8, converged (B,) bool or
    None, fallbacks)``; where ``v`` and ``z`` of the unconstrained solution are inside their bounds
    in the whole batch, that solution itself (``converged`` None)."""
    B, m = K.shape[0], K.shape[1]
    nu, c = m // Nu, zf.shape[1]
    v0 = u_prev.repeat(1, Nu)                                            # (B, m)
    with torch.no_grad():
        v = (Cs @ dU.detach()).squeeze(2) + v0.detach()
        z = zf.detach() + (Gz.detach() @ dU.detach()).squeeze(2)
        if not ((v > ub).any() or (v < lb).any() or (z > z_hi).any() or (z < z_lo).any()):
            return (dU, torch.zeros(B, Nu, nu, dtype=torch.int8, device=K.device),
                    torch.zeros(B, c, dtype=torch.int8, device=K.device), None, 0)
    Q = D.T @ K @ D
    q = (D.T @ b).squeeze(2) + (Q @ v0.unsqueeze(2)).squeeze(2)
    A = Gz @ D                                                           # z = A v + h
    h = zf - (A @ v0.unsqueeze(2)).squeeze(2)
    rA = rho.unsqueeze(1) * A                                            # (B, c, m)
    H = torch.cat((torch.cat((Q + A.transpose(1, 2) @ rA, -rA.transpose(1, 2)), 2),
                   torch.cat((-rA, torch.diag(rho).expand(B, c, c)), 2)), 1)
    qa = torch.cat((q - (rA.transpose(1, 2) @ h.unsqueeze(2)).squeeze(2), rho * h), 1)
    lo, hi = torch.cat((lb, z_lo)), torch.cat((ub, z_hi))

    def safe():
        vs = torch.minimum(torch.maximum(v0.detach(), lb), ub)
        zs = torch.nan_to_num((A.detach() @ vs.unsqueeze(2)).squeeze(2) + h.detach())
        return torch.cat((vs, torch.minimum(torch.maximum(zs, z_lo), z_hi)), 1)

    # iterated in Jacobi-scaled variables: the rows' weights rho make the w block's curvature
    # orders of magnitude above the inputs' (measured on the DFIG in a fault: stalls unscaled,
    # 3 iterations scaled)
    scale = torch.diagonal(H.detach(), dim1=1, dim2=2).mean(0).sqrt()
    x, act_u, act_l, conv, n_fail = _active_set_solve(H, qa, lo, hi, torch.cat((v, z), 1), qp_max_iter,
                                                      on_qp_failure, safe, "output-constrained MPC QP", scale)
    dU = D @ (x[:, :m] - v0.unsqueeze(2))
    act = act_u.to(torch.int8) - act_l.to(torch.int8)
    return dU, act[:, :m].reshape(B, Nu, nu), act[:, m:], conv, n_fail
