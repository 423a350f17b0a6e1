"""The compiled online step of ADM-MPC: one numba kernel, in place on the controller's storage.

:class:`torchmpc.controller.ADMMPC` is the reference and the public API: its torch path
(``backend="torch"``) computes the step with ``KalmanBank``, ``BPWeightingNetwork.forward``,
``MultipleModelMPC.forward`` and autograd. With ``backend="compiled"`` (the default where the
configuration is supported, :func:`unsupported_options`) the same step runs here, written once,
on numpy views of the module's own parameter and buffer tensors (``Tensor.numpy()`` shares
memory), so ``state_dict``, checkpoints and TensorBoard read the same state.

Three entry points, called by ``ADMMPC`` through :mod:`torchmpc.compiled`:

:func:`adm_learn`
    Eq. 34-36 with ``y(k)`` against the pending prediction ``ybar(k|k-1)``: the prediction is
    recomputed from its stored inputs (``p_feat, p_x, p_up, p_hx, p_hy, p_R``: the same
    arithmetic as when it was made), the gradient of the configured path is formed by the
    vector-Jacobian product of the network and the MPC solve (below), tested (finite, 2-norm at
    most ``grad_limit``) and only then applied as one momentum step of ``torch.optim.SGD``
    semantics (``buf = alpha buf + g`` (``buf = g`` at the first step), ``theta -= eta buf``).
:func:`filter_step`
    The filter bank alone (the first part of :func:`adm_step`): the trainer's warm start.
:func:`adm_step`
    Kalman correct/predict with the coupling terms as one affine operator
    (``ADMMPC._estimation_operator``, the composition of ``KalmanBank``'s matrices, computed once
    by the controller; the first step uses the bank's ``H, g, L`` and the coupling operator), the
    features, the network forward (slip prior, ``output_bound``, ``w_min``), the weighted
    prediction and the MPC solve: unconstrained where its inputs are within the box, else the box
    QP of :func:`torchmpc.qp.box_qp` (projected Newton, two candidate faces, Armijo arc search,
    the same tolerances and the same safe fallback) and one solve on its active set.

Gradient of the solve. With ``K = Th' W Th + Wu``, ``b = Th' W (R - yf)``, ``ybar = yf + Th dU``
(``Th = sum_j w_j Theta_j``, ``yf = sum_j w_j Yf_j``) and the active-set solution
``dU = D_I (D_I' K D_I)^-1 D_I' (b - K c) + c`` (``D`` the difference matrix of the cumulative
inputs, ``I`` the free ones; ``I`` = all without an active bound, then ``dU = K^-1 b``), the
upstream ``gdU, gybar`` give ``a = D_I (D_I' K D_I)^-1 D_I' (gdU + Th' gybar)`` and::

    gTh  = gybar dU' + W (R - yf - Th dUs) a' - W Th a dUs',     gyf = gybar - W Th a
    gw_j = <Theta_j, gTh> + <Yf_j, gyf>

with ``dUs`` the face's solution (``= dU`` except for a safe-fallback entry, whose value is the
fallback point and whose derivative is that of the face it is on, as in ``MultipleModelMPC``).
The network's back-propagation is that of Eq. 32 (``torchmpc.weighting``).

Rules: ``@numba.njit(cache=True)``, no ``parallel``, no ``fastmath`` (IEEE arithmetic; results
independent of the thread count). Each batch entry is solved on its own (its active set is its
own); the torch layer decides "unconstrained or QP" for the whole batch, which changes a feasible
entry's answer by rounding only.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .qp import ARMIJO_SIGMA, EPS_BIND, KKT_RTOL, N_ALPHA

__all__ = ["adm_step", "adm_learn", "filter_step", "all_finite", "PATH_CODES", "STATUS", "CONSTS", "STATE", "N_IOPT"]

#: gradient path -> code of the kernel
PATH_CODES = {"paper": 0, "paper-literal": 1, "full": 2, "model": 3}
#: learning status codes of :func:`adm_learn`
STATUS = {0: "none", 1: "updated", 2: "nonfinite", 3: "limit"}

# int options (iopt): 0 hidden (0 tanh, 1 sigmoid), 1 path code, 2 prior (0/1), 3 prior feature
# index, 4 bounded (0/1), 5 qp_max_iter, 8 features given (in p_feat), 9 raise on a QP fallback (0/1), 10 Q (hidden units),
# 11 weighting (0 the network, 1 Bayesian: BDM-MPC), 12 kind of the Bayesian factor K (:func:`_bayes`)
# float options (fopt): 0 output bound c (0 = none), 1 w_min, 2 prior width, 3 prior feature scale, 4 Bayesian
# floor delta, 5 its floor tolerance

#: the constant arrays of the entry points, packed in this order in one float64 vector ``C``
#: (:class:`torchmpc.compiled.KernelBinding`), each with its number of dimensions; ``iopt[N_IOPT:]``
#: holds their layout, four integers per array: the offset in ``C`` and up to three dimensions
#: (one argument for all of them: numba's call costs per array argument)
CONSTS = (("MallT", 3), ("Hc", 3), ("H", 3), ("g", 2), ("L", 3), ("fscale", 1), ("ZT", 3), ("c", 2), ("Theta", 3),
          ("wy", 1), ("wu", 1), ("lb", 1), ("ub", 1), ("xr", 2), ("prior_S", 1), ("J_sign", 2), ("fopt", 1))
#: the float64 state of the entry points, views of one storage ``S`` (the controller's buffers are
#: views of it, :class:`torchmpc.compiled.KernelBinding`), in this order, with their number of
#: dimensions (``p_R`` as (B, Np*ny)); their layout follows that of :data:`CONSTS` in ``iopt``
STATE = (("x_post", 3), ("x_prior", 3), ("e", 3), ("u_prev", 2), ("h_x_prev", 3), ("p_feat", 2), ("p_x", 3),
         ("p_up", 2), ("p_hx", 3), ("p_hy", 3), ("p_R", 2), ("log_p", 2))
#: the number of int options before the layout of the constants and the state in ``iopt``
N_IOPT = 13

_RTOL = max(KKT_RTOL, 64 * float(np.finfo(np.float64).eps))     # box_qp's tolerance in float64


@numba.njit(cache=True)
def _c1(C, iopt, j):
    """The array ``j`` of :data:`CONSTS` + :data:`STATE` (one dimension): a view of ``C`` (the
    constants' or the state's vector)."""
    o = iopt[N_IOPT + 4 * j]
    return C[o:o + iopt[N_IOPT + 4 * j + 1]]


@numba.njit(cache=True)
def _c2(C, iopt, j):
    """As :func:`_c1`, two dimensions."""
    i = N_IOPT + 4 * j
    d0, d1 = iopt[i + 1], iopt[i + 2]
    return C[iopt[i]:iopt[i] + d0 * d1].reshape((d0, d1))


@numba.njit(cache=True)
def _c3(C, iopt, j):
    """As :func:`_c1`, three dimensions."""
    i = N_IOPT + 4 * j
    d0, d1, d2 = iopt[i + 1], iopt[i + 2], iopt[i + 3]
    return C[iopt[i]:iopt[i] + d0 * d1 * d2].reshape((d0, d1, d2))


@numba.njit(cache=True)
def _filter_state(S, iopt):
    """``x_post, x_prior, e, u_prev, h_x_prev`` of :data:`STATE`."""
    j = len(CONSTS)
    return _c3(S, iopt, j), _c3(S, iopt, j + 1), _c3(S, iopt, j + 2), _c2(S, iopt, j + 3), _c3(S, iopt, j + 4)


@numba.njit(cache=True)
def _pending_state(S, iopt):
    """``p_feat, p_x, p_up, p_hx, p_hy, p_R`` of :data:`STATE` (the stored prediction inputs)."""
    j = len(CONSTS) + 5
    return (_c2(S, iopt, j), _c3(S, iopt, j + 1), _c2(S, iopt, j + 2), _c3(S, iopt, j + 3), _c3(S, iopt, j + 4),
            _c2(S, iopt, j + 5))


@numba.njit(cache=True)
def _filter_consts(C, iopt):
    """``MallT, Hc, H, g, L`` of :data:`CONSTS`."""
    return _c3(C, iopt, 0), _c3(C, iopt, 1), _c3(C, iopt, 2), _c2(C, iopt, 3), _c3(C, iopt, 4)


@numba.njit(cache=True)
def _mpc_consts(C, iopt):
    """``ZT, c, Theta, wy, wu, lb, ub, xr, prior_S, fopt`` of :data:`CONSTS`."""
    return (_c3(C, iopt, 6), _c2(C, iopt, 7), _c3(C, iopt, 8), _c1(C, iopt, 9), _c1(C, iopt, 10), _c1(C, iopt, 11),
            _c1(C, iopt, 12), _c2(C, iopt, 13), _c1(C, iopt, 14), _c1(C, iopt, 16))


@numba.njit(cache=True)
def _finite(a):
    for v in a.flat:
        if not math.isfinite(v):
            return False
    return True


@numba.njit(cache=True)
def all_finite(a, b, c, d):
    """Whether every entry of the four arrays is finite (the controller's input test)."""
    return _finite(a) and _finite(b) and _finite(c) and _finite(d)


@numba.njit(cache=True)
def _matmul(A, B, C):
    """``C = A B`` (the sum over ``k`` in increasing order)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            a = 0.0
            for k in range(A.shape[1]):
                a += A[i, k] * B[k, j]
            C[i, j] = a


@numba.njit(cache=True)
def _chol(A, L):
    """Cholesky ``A = L L'`` (lower); False if ``A`` is not positive definite (then ``L`` is NaN)."""
    m = A.shape[0]
    for i in range(m):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    L[:, :] = np.nan
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, m):
            L[i, j] = 0.0
    return True


@numba.njit(cache=True)
def _chol_solve(L, b, x):
    """``x = (L L')^-1 b``."""
    m = L.shape[0]
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(m - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, m):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@numba.njit(cache=True)
def _network(th, x, iopt, fopt, prior_S, M, Q, n, o_h, raw, s, w):
    """Eq. 32-33 for one input ``x`` (M,) with parameters ``th`` (P,): hidden outputs ``o_h``,
    the output layer before bound and prior ``raw``, the softmax ``s`` and the weights ``w``."""
    oWO, obH = Q * M, Q * M + n * Q
    obO = obH + Q
    for q in range(Q):
        o_h[q] = th[obH + q]
    for i in range(M):
        xi = x[i]
        for q in range(Q):
            o_h[q] += th[q * M + i] * xi
    for q in range(Q):
        a = o_h[q]
        o_h[q] = math.tanh(a) if iopt[0] == 0 else 1.0 / (1.0 + math.exp(-a))
    c = fopt[0]
    mx = -np.inf
    for l in range(n):
        a = th[obO + l]
        for q in range(Q):
            a += th[oWO + l * Q + q] * o_h[q]
        raw[l] = a
        v = c * math.tanh(a / c) if c > 0.0 else a
        if iopt[2]:
            d = (x[iopt[3]] * fopt[3] - prior_S[l]) / fopt[2]
            v += -0.5 * (d * d)
        s[l] = v
        if v > mx:
            mx = v
    tot = 0.0
    for l in range(n):
        s[l] = math.exp(s[l] - mx)
        tot += s[l]
    wm = fopt[1]
    for l in range(n):
        s[l] = s[l] / tot
        w[l] = wm + (1.0 - n * wm) * s[l] if wm != 0.0 else s[l]


@numba.njit(cache=True)
def _network_vjp(th, x, o_h, raw, s, gw, iopt, fopt, n, M, Q, gth):
    """Back-propagation of Eq. 32 for one sample: adds ``dE/dtheta`` to ``gth`` (P,)."""
    wm, c = fopt[0 + 1], fopt[0]
    g = np.empty(n)
    for l in range(n):
        g[l] = gw[l] * (1.0 - n * wm) if wm != 0.0 else gw[l]
    gs = 0.0
    for l in range(n):
        gs += g[l] * s[l]
    gno = np.empty(n)
    for l in range(n):
        gno[l] = s[l] * (g[l] - gs)
        if c > 0.0:
            t = math.tanh(raw[l] / c)
            gno[l] = gno[l] * (1.0 - t * t)
    oWO, obH = Q * M, Q * M + n * Q
    obO = obH + Q
    for q in range(Q):
        a = 0.0
        for l in range(n):
            a += gno[l] * th[oWO + l * Q + q]
        d = 1.0 - o_h[q] * o_h[q] if iopt[0] == 0 else o_h[q] * (1.0 - o_h[q])
        gnh = a * d
        for i in range(M):
            gth[q * M + i] += gnh * x[i]
        gth[obH + q] += gnh
    for l in range(n):
        for q in range(Q):
            gth[oWO + l * Q + q] += gno[l] * o_h[q]
        gth[obO + l] += gno[l]


@numba.njit(cache=True)
def _box_qp(Q, q, lb, ub, v, max_iter, at_l, at_u):
    """:func:`torchmpc.qp.box_qp` for one problem (same steps, sets and tolerances); ``v`` is the
    start point on entry and the result on exit. Returns True where a KKT point was found."""
    m = q.shape[0]
    rtol = _RTOL
    for i in range(m):
        v[i] = min(max(v[i], lb[i]), ub[i])
    dQ = np.empty(m)
    for i in range(m):
        dQ[i] = Q[i, i]
    g = np.empty(m)
    Al, Au, Nl, Nu = (np.zeros(m, np.bool_), np.zeros(m, np.bool_), np.zeros(m, np.bool_),
                      np.zeros(m, np.bool_))
    Mm = np.empty((m, m))
    L1 = np.empty((m, m))
    L2 = np.empty((m, m))
    vs = np.empty(m)
    rhs = np.empty(m)
    vb = np.empty(m)
    dI = np.empty(m)
    gI = np.empty(m)
    d = np.empty(m)
    V = np.empty(m)
    for it in range(1, max_iter + 1):
        for i in range(m):
            a = 0.0
            for j in range(m):
                a += Q[i, j] * v[j]
            g[i] = a - q[i]
        eps = 0.0
        for i in range(m):
            p = abs(v[i] - min(max(v[i] - g[i], lb[i]), ub[i]))
            if p > eps or p != p:
                eps = p
        eps = min(eps, EPS_BIND) if eps == eps else eps
        for i in range(m):
            nl, nu_ = v[i] <= lb[i] + eps, v[i] >= ub[i] - eps
            Al[i], Au[i] = nl and g[i] > 0, nu_ and g[i] < 0
            Nl[i] = nl and (v[i] - lb[i] <= ub[i] - v[i])
            Nu[i] = nu_ and not Nl[i]
        for cand in range(2):
            Cl, Cu = (Al, Au) if cand == 0 else (Nl, Nu)
            L = L1 if cand == 0 else L2
            for i in range(m):
                for j in range(m):
                    fi = not (Cl[i] or Cu[i])
                    fj = not (Cl[j] or Cu[j])
                    Mm[i, j] = Q[i, j] if (fi and fj) else (1.0 if (i == j and not fi) else 0.0)
                vb[i] = ub[i] if Cu[i] else (lb[i] if Cl[i] else 0.0)
            _chol(Mm, L)
            for i in range(m):
                if Cl[i] or Cu[i]:
                    rhs[i] = vb[i]
                else:
                    a = q[i]
                    for j in range(m):
                        a -= Q[i, j] * vb[j]
                    rhs[i] = a
            _chol_solve(L, rhs, vs)
            ok = True
            for i in range(m):
                mu = q[i]
                tm = abs(q[i])
                for j in range(m):
                    mu -= Q[i, j] * vs[j]
                    tm += abs(Q[i, j]) * abs(vs[j])
                tm *= rtol
                tv = (abs(vs[i]) + 1.0) * rtol
                if not (Cl[i] or Cu[i]) and not (vs[i] >= lb[i] - tv and vs[i] <= ub[i] + tv):
                    ok = False
                if Cu[i] and not mu >= -tm:
                    ok = False
                if Cl[i] and not mu <= tm:
                    ok = False
            if ok:
                for i in range(m):
                    v[i] = vs[i]
                    at_l[i], at_u[i] = Cl[i], Cu[i]
                return True
        # projected Newton step, Armijo rule on the projection arc
        for i in range(m):
            gI[i] = g[i] if not (Al[i] or Au[i]) else 0.0
        _chol_solve(L1, gI, dI)
        for i in range(m):
            d[i] = -(dI[i] if not (Al[i] or Au[i]) else g[i] / dQ[i])
        f0 = 0.0
        gIdI = 0.0
        for i in range(m):
            f0 += (g[i] - q[i]) * v[i]
            gIdI += gI[i] * dI[i]
        f0 *= 0.5
        for k in range(N_ALPHA):
            al = 0.5 ** k
            for i in range(m):
                V[i] = min(max(v[i] + al * d[i], lb[i]), ub[i])
            fV = 0.0
            for j in range(m):
                a = 0.0
                for i in range(m):
                    a += V[i] * Q[i, j]
                fV += (a - 2.0 * q[j]) * V[j]
            fV *= 0.5
            pred = gIdI * al
            pa = 0.0
            for i in range(m):
                pa += (g[i] - gI[i]) * (v[i] - V[i])
            pred += pa
            if (f0 - fV) >= ARMIJO_SIGMA * pred:
                for i in range(m):
                    v[i] = V[i]
                break
    for i in range(m):
        at_l[i], at_u[i] = v[i] <= lb[i], v[i] >= ub[i]
    return False


@numba.njit(cache=True)
def _solve(w, x, up, hx, hy, R, xr, ZT, c, Theta, wy, wu, lb, ub, iopt,
           Yf, yf, Th, WTh, Lk, dU, dUs, yb, act, Dm):
    """The weighted multiple-model MPC solve of one batch entry (``MultipleModelMPC.forward``).

    Fills the free responses ``Yf`` (n, Pi), ``yf``, ``Th``, ``W Th``, the factor ``Lk`` of the
    system whose (projected) inverse the gradient needs, ``dU`` (the value), ``dUs`` (the face's
    solution), ``yb``, ``act`` (-1/0/+1 per move) and ``Dm`` (the difference matrix, bounded
    only). Returns 0 (the unconstrained solution), 1 (the box QP's KKT point), 3 (the box QP's
    safe fallback) or -1 (a system not positive definite).
    """
    n, Pi, m = Theta.shape
    P = R.shape[0]
    nxa, nx, ny = x.shape[1], hx.shape[1], hy.shape[1]
    nu = up.shape[0]
    for j in range(n):
        Yj = Yf[j]
        for p in range(Pi):
            Yj[p] = c[j, p]
        for k in range(nxa + nu + nx + ny):
            if k < nxa:
                zk = x[j, k]
            elif k < nxa + nu:
                zk = up[k - nxa]
            elif k < nxa + nu + nx:
                zk = hx[j, k - nxa - nu]
            else:
                zk = hy[j, k - nxa - nu - nx]
            Zk = ZT[j, k]
            for p in range(Pi):
                Yj[p] += Zk[p] * zk
    for p in range(Pi):
        yf[p] = 0.0
    Thf = Th.reshape(Pi * m)
    for i in range(Pi * m):
        Thf[i] = 0.0
    for j in range(n):
        wj = w[j]
        Yj = Yf[j]
        for p in range(Pi):
            yf[p] += wj * Yj[p]
        Tj = Theta[j].reshape(Pi * m)
        for i in range(Pi * m):
            Thf[i] += wj * Tj[i]
    for p in range(Pi):
        for q in range(m):
            WTh[p, q] = wy[p] * Th[p, q]
    K = np.zeros((m, m))
    b = np.zeros(m)
    e0 = np.empty(Pi)
    for i in range(m):
        K[i, i] = wu[i]
    for p in range(Pi):
        e0[p] = (R[p] if p < P else xr[p - P]) - yf[p]
    for p in range(Pi):
        Tp, Wp, ep = Th[p], WTh[p], e0[p]
        for i in range(m):
            ti = Tp[i]
            Ki = K[i]
            for jj in range(m):
                Ki[jj] += ti * Wp[jj]
            b[i] += Wp[i] * ep
    if not _chol(K, Lk):
        return -1
    _chol_solve(Lk, b, dU)
    for i in range(m):
        dUs[i] = dU[i]
        act[i] = 0
    status = 0
    if iopt[4]:
        Nu = m // nu
        feasible = True
        for jj in range(nu):
            cs = 0.0
            for i in range(Nu):
                cs = dU[i * nu + jj] if i == 0 else cs + dU[i * nu + jj]
                vv = up[jj] + cs
                if vv > ub[i * nu + jj] or vv < lb[i * nu + jj]:
                    feasible = False
        if not feasible:
            # the QP in the cumulative inputs v = Cs dU + v0 (torchmpc.mpc, "Input bounds")
            for i in range(m):
                for j in range(m):
                    Dm[i, j] = 1.0 if i == j else (-1.0 if j == i - nu else 0.0)
            v0 = np.empty(m)
            for i in range(m):
                v0[i] = up[i % nu]
            Qm = np.empty((m, m))
            KD = np.empty((m, m))
            _matmul(K, Dm, KD)
            _matmul(Dm.T, KD, Qm)                   # Q = D' K D
            qv = np.empty(m)
            for i in range(m):
                a = 0.0
                for k in range(m):
                    a += Dm[k, i] * b[k]
                a2 = 0.0
                for k in range(m):
                    a2 += Qm[i, k] * v0[k]
                qv[i] = a + a2
            v = np.empty(m)
            for i in range(m):          # Cs dU + v0
                jj = i % nu
                a = 0.0
                for k in range(i // nu + 1):
                    a += dU[k * nu + jj]
                v[i] = a + v0[i]
            at_l = np.zeros(m, np.bool_)
            at_u = np.zeros(m, np.bool_)
            conv = _box_qp(Qm, qv, lb, ub, v, iopt[5], at_l, at_u)
            status = 1
            bad = False
            if not conv:
                status = 3
                for i in range(m):
                    if not math.isfinite(v[i]):
                        bad = True
                if bad:
                    for i in range(m):
                        v[i] = min(max(v0[i], lb[i]), ub[i])
                for i in range(m):
                    at_u[i] = v[i] >= ub[i]
                    at_l[i] = v[i] <= lb[i] and v[i] < ub[i]
            # one solve on the active set (fallback: for the derivative only)
            Mm = np.empty((m, m))
            rhs = np.empty(m)
            vb = np.empty(m)
            for i in range(m):
                vb[i] = ub[i] if at_u[i] else (lb[i] if at_l[i] else 0.0)
            for i in range(m):
                fi = not (at_u[i] or at_l[i])
                for j in range(m):
                    fj = not (at_u[j] or at_l[j])
                    Mm[i, j] = Qm[i, j] if (fi and fj) else (1.0 if (i == j and not fi) else 0.0)
                if fi:
                    a = 0.0
                    for k in range(m):
                        a += Qm[i, k] * vb[k]
                    rhs[i] = qv[i] - a
                else:
                    rhs[i] = vb[i]
                if bad:
                    rhs[i] = 0.0
            if not _chol(Mm, Lk):
                return -1
            vs = np.empty(m)
            _chol_solve(Lk, rhs, vs)
            for i in range(m):
                a = 0.0
                a2 = 0.0
                for k in range(m):
                    a += Dm[i, k] * (vs[k] - v0[k])
                    a2 += Dm[i, k] * (v[k] - v0[k])
                dUs[i] = a
                dU[i] = a if conv else a2
                act[i] = 1 if at_u[i] else (-1 if at_l[i] else 0)
    for p in range(Pi):
        a = yf[p]
        for q in range(m):
            a += Th[p, q] * dU[q]
        yb[p] = a
    return status


@numba.njit(cache=True)
def _solve_vjp(code, gdU, gyb, R, xr, wy, Yf, yf, Th, WTh, Lk, dU, dUs, act, Dm, Theta, gw):
    """``gw_j += d(<gdU, dU> + <gyb, ybar>)/dw_j`` at a :func:`_solve` point of status ``code``
    (module docstring, "Gradient of the solve")."""
    n, Pi, m = Theta.shape
    P = R.shape[0]
    g1 = np.empty(m)
    for i in range(m):
        a = gdU[i]
        for p in range(Pi):
            a += Th[p, i] * gyb[p]
        g1[i] = a
    lam = np.empty(m)
    if code & 1:
        # a = D (M^-1 (mask_I . D' g1)), M the active-set system factored in Lk
        gv = np.empty(m)
        for i in range(m):
            a = 0.0
            for k in range(m):
                a += Dm[k, i] * g1[k]
            gv[i] = a if act[i] == 0 else 0.0
        lv = np.empty(m)
        _chol_solve(Lk, gv, lv)
        for i in range(m):
            if act[i] != 0:
                lv[i] = 0.0
        for i in range(m):
            a = 0.0
            for k in range(m):
                a += Dm[i, k] * lv[k]
            lam[i] = a
    else:
        _chol_solve(Lk, g1, lam)
    WTa = np.empty(Pi)
    We = np.empty(Pi)
    for p in range(Pi):
        s1 = 0.0
        s2 = 0.0
        for q in range(m):
            s1 += WTh[p, q] * lam[q]
            s2 += Th[p, q] * dUs[q]
        WTa[p] = s1
        We[p] = wy[p] * ((R[p] if p < P else xr[p - P]) - yf[p] - s2)
    for j in range(n):
        a = 0.0
        for p in range(Pi):
            a += Yf[j, p] * (gyb[p] - WTa[p])
            for q in range(m):
                a += Theta[j, p, q] * (gyb[p] * dU[q] + We[p] * lam[q] - WTa[p] * dUs[q])
        gw[j] += a


@numba.njit(cache=True)
def _bayes(lp0, est, nxa, ny, K, kind, delta, floor_tol, lp, w):
    """``BayesianWeighting.update`` for one batch entry: the log-probabilities ``lp0`` (n,) and the
    innovations ``est[j, nxa:nxa+ny]`` give the new log-probabilities ``lp`` and the weights ``w``.
    ``K`` is the flattened convergence factor of ``kind`` 0 (scalar), 1 (ny,), 2 (ny, ny) or
    3 (n, ny, ny). False where an innovation is not finite (the reference raises)."""
    n = lp0.shape[0]
    for j in range(n):
        q = 0.0
        for i in range(ny):
            ei = est[j, nxa + i]
            if not math.isfinite(ei):
                return False
            if kind == 0:
                q += ei * ei
            elif kind == 1:
                q += ei * ei * K[i]
            else:
                o = 0 if kind == 2 else j * ny * ny
                a = 0.0
                for l in range(ny):
                    a += K[o + i * ny + l] * est[j, nxa + l]
                q += ei * a
        if kind == 0:
            q = K[0] * q
        lp[j] = lp0[j] - 0.5 * q
    mx = -np.inf
    for j in range(n):
        if lp[j] > mx:
            mx = lp[j]
    tot = 0.0
    for j in range(n):
        tot += math.exp(lp[j] - mx)
    lse = mx + math.log(tot)
    a0, ld = math.log1p(-n * delta), math.log(delta)
    tot = 0.0
    for j in range(n):
        a = lp[j] - lse + a0                 # exact floor: logaddexp(log(1 - n d) + log p, log d)
        m = max(a, ld)
        v = m + math.log1p(math.exp(-abs(a - ld)))
        lp[j] = v
        p = math.exp(v)
        w[j] = p if p > delta * (1.0 + floor_tol) else 0.0
        tot += w[j]
    for j in range(n):
        w[j] = w[j] / tot
    return True


@numba.njit(cache=True)
def _predict(b, theta, feat, x, up, hx, hy, R, xr, ZT, c, Theta, wy, wu, lb, ub, prior_S, iopt, fopt, ws):
    """Network forward and MPC solve of batch entry ``b`` (the ADM-MPC decision); ``ws`` is the
    workspace tuple of :func:`_workspace`. Returns the solve's status (:func:`_solve`)."""
    o_h, raw, s, w, Yf, yf, Th, WTh, Lk, dU, dUs, yb, act, Dm = ws
    n, M, Q = w.shape[0], feat.shape[0], o_h.shape[0]
    th = theta[0] if theta.shape[0] == 1 else theta[b]
    _network(th, feat, iopt, fopt, prior_S, M, Q, n, o_h, raw, s, w)
    xrb = xr[0] if xr.shape[0] == 1 else xr[b]
    return _solve(w, x, up, hx, hy, R, xrb, ZT, c, Theta, wy, wu, lb, ub, iopt,
                  Yf, yf, Th, WTh, Lk, dU, dUs, yb, act, Dm)


@numba.njit(cache=True)
def _workspace(n, Q, Pi, m):
    return (np.empty(Q), np.empty(n), np.empty(n), np.empty(n), np.empty((n, Pi)), np.empty(Pi),
            np.empty((Pi, m)), np.empty((Pi, m)), np.empty((m, m)), np.empty(m), np.empty(m), np.empty(Pi),
            np.zeros(m, np.int8), np.zeros((m, m)))


@numba.njit(cache=True)
def _estimate(y, iT, first, MallT, Hc, H, g, L, x_post, x_prior, u_prev, h_x_prev):
    """The filter step of every batch entry and model: ``est (B, n, R)`` with the stacked
    ``[x_{k|k-1}; e_k; x_{k|k}; h_x,k; h_y,k]`` (the operator of ``BankController._estimation_operator``;
    at the first step, without a prediction, from ``x_prior`` and the coupling operator ``Hc``)."""
    B, n, nxa = x_post.shape
    ny, nu, ni, nx = y.shape[1], u_prev.shape[1], iT.shape[1], h_x_prev.shape[2]
    Rr = MallT.shape[2]
    est = np.empty((B, n, Rr))
    z = np.empty(MallT.shape[1])
    for b in range(B):
        for j in range(n):
            if not first:
                # z = [x_{k-1|k-1}, u(k-1), h_x,k-1, 1, I_T(k), y(k)]
                o = 0
                for i in range(nxa):
                    z[o + i] = x_post[b, j, i]
                o += nxa
                for i in range(nu):
                    z[o + i] = u_prev[b, i]
                o += nu
                for i in range(nx):
                    z[o + i] = h_x_prev[b, j, i]
                o += nx
                z[o] = 1.0
                o += 1
                for i in range(ni):
                    z[o + i] = iT[b, i]
                o += ni
                for i in range(ny):
                    z[o + i] = y[b, i]
                eb = est[b, j]
                for r in range(Rr):
                    eb[r] = 0.0
                for i in range(z.shape[0]):
                    zi = z[i]
                    Mi = MallT[j, i]
                    for r in range(Rr):
                        eb[r] += Mi[r] * zi
            else:
                # no prediction: correct x_prior with h_y from I_T(k) and x_prior, then the coupling
                nc = Hc.shape[2]
                for i in range(nxa):
                    est[b, j, i] = x_prior[b, j, i]
                for i in range(ny):
                    a = 0.0
                    for q in range(ni):
                        a += Hc[j, nx + i, q] * iT[b, q]
                    for q in range(nx):
                        a += Hc[j, nx + i, ni + q] * x_prior[b, j, q]
                    a += Hc[j, nx + i, nc - 1]
                    hxp = 0.0
                    for q in range(nxa):
                        hxp += H[j, i, q] * x_prior[b, j, q]
                    est[b, j, nxa + i] = y[b, i] - hxp - g[j, i] - a
                for i in range(nxa):
                    a = 0.0
                    for q in range(ny):
                        a += L[j, i, q] * est[b, j, nxa + q]
                    est[b, j, nxa + ny + i] = x_prior[b, j, i] + a
                o = nxa + ny + nxa
                for i in range(nx + ny):
                    a = 0.0
                    for q in range(ni):
                        a += Hc[j, i, q] * iT[b, q]
                    for q in range(nx):
                        a += Hc[j, i, ni + q] * est[b, j, nxa + ny + q]
                    a += Hc[j, i, nc - 1]
                    est[b, j, o + i] = a
    return est


@numba.njit(cache=True)
def _commit_filter(est, first, x_post, x_prior, e, h_x_prev):
    """Write the filter state of :func:`_estimate`'s result: ``x_{k|k-1}`` (from the second step),
    ``x_{k|k}``, the innovations and ``h_x,k``."""
    B, n, nxa = x_post.shape
    ny, nx = e.shape[2], h_x_prev.shape[2]
    for b in range(B):
        for j in range(n):
            for i in range(nxa):
                if not first:
                    x_prior[b, j, i] = est[b, j, i]
                x_post[b, j, i] = est[b, j, nxa + ny + i]
            for i in range(ny):
                e[b, j, i] = est[b, j, nxa + i]
            for i in range(nx):
                h_x_prev[b, j, i] = est[b, j, 2 * nxa + ny + i]


@numba.njit(cache=True)
def filter_step(y, iT, k, steps, C, S, iopt):
    """The filter bank alone for one sample with the input held (``BankController.filter_step``):
    :func:`_estimate`, its state written, the step counters advanced (``C, S, iopt``: the packed
    constants, the state and their layout, :data:`CONSTS`, :data:`STATE`)."""
    MallT, Hc, H, g, L = _filter_consts(C, iopt)
    x_post, x_prior, e, u_prev, h_x_prev = _filter_state(S, iopt)
    first = k[0] == 0
    est = _estimate(y, iT, first, MallT, Hc, H, g, L, x_post, x_prior, u_prev, h_x_prev)
    _commit_filter(est, first, x_post, x_prior, e, h_x_prev)
    k[0] += 1
    steps[0] += 1


@numba.njit(cache=True)
def adm_step(y, iT, slip, k, steps, C, S, theta, K, iopt, p_valid, out):
    """One ADM-MPC step (without learning) for the batch, in place (module docstring); ``C, S,
    iopt``: the packed constants, the state and their layout (:data:`CONSTS`, :data:`STATE`).

    ``p_R`` (B, Np*ny) holds the reference of this step on entry (and ``p_feat`` the features if
    ``iopt[8]``). ``out`` receives, per entry
    concatenated over the batch: ``u (B, nu)``, ``w (B, n)``, ``e (B, n, ny)``, ``dU (B, m)``,
    ``ybar (B, Np*ny)``. Nothing is written before every entry has succeeded. Returns the number
    of safe fallbacks of the box QP, or -1 (a system not positive definite: the caller's
    reference path raises the error), or -2 (a fallback with ``iopt[9]`` = raise on fallback).
    """
    MallT, Hc, H, g, L = _filter_consts(C, iopt)
    fscale = _c1(C, iopt, 5)
    ZT, c, Theta, wy, wu, lb, ub, xr, prior_S, fopt = _mpc_consts(C, iopt)
    x_post, x_prior, e, u_prev, h_x_prev = _filter_state(S, iopt)
    p_feat, p_x, p_up, p_hx, p_hy, p_R = _pending_state(S, iopt)
    log_p = _c2(S, iopt, len(CONSTS) + 11)
    B, n, nxa = x_post.shape
    ny, nu, nx = y.shape[1], u_prev.shape[1], h_x_prev.shape[2]
    Pi, m = Theta.shape[1], Theta.shape[2]
    P = p_R.shape[1]
    M, Q = fscale.shape[0], iopt[10]
    first = k[0] == 0
    est = _estimate(y, iT, first, MallT, Hc, H, g, L, x_post, x_prior, u_prev, h_x_prev)
    # features, network, MPC
    ws = _workspace(n, Q, Pi, m)
    w_all = np.empty((B, n))
    dU_all = np.empty((B, m))
    yb_all = np.empty((B, Pi))
    feat_all = np.empty((B, M))
    nfail = 0
    xb = np.empty((n, nxa))
    hxb = np.empty((n, nx))
    hyb = np.empty((n, ny))
    for b in range(B):
        f = feat_all[b]
        if iopt[8]:                  # the caller's features, in p_feat on entry
            for i in range(M):
                f[i] = p_feat[b, i]
    bayes = iopt[11] == 1
    lp_all = np.empty((B, n))
    for b in range(B if not (iopt[8] or bayes) else 0):
        f = feat_all[b]
        f[0] = slip[b] * fscale[0]
        for i in range(ny):
            f[1 + i] = y[b, i] * fscale[1 + i]
            f[1 + ny + i] = (p_R[b, i] - y[b, i]) * fscale[1 + ny + i]
        for j in range(n):
            a = 0.0
            for i in range(ny):
                a += est[b, j, nxa + i] * est[b, j, nxa + i]
            f[1 + 2 * ny + j] = math.sqrt(a) * fscale[1 + 2 * ny + j]
    for b in range(B):
        f = feat_all[b]
        for j in range(n):
            for i in range(nxa):
                xb[j, i] = est[b, j, nxa + ny + i]
            for i in range(nx):
                hxb[j, i] = est[b, j, 2 * nxa + ny + i]
            for i in range(ny):
                hyb[j, i] = est[b, j, 2 * nxa + ny + nx + i]
        if bayes:
            if not _bayes(log_p[b], est[b], nxa, ny, K, iopt[12], fopt[4], fopt[5], lp_all[b], ws[3]):
                return -1
            code = _solve(ws[3], xb, u_prev[b], hxb, hyb, p_R[b], xr[0] if xr.shape[0] == 1 else xr[b], ZT, c, Theta,
                          wy, wu, lb, ub, iopt, ws[4], ws[5], ws[6], ws[7], ws[8], ws[9], ws[10], ws[11], ws[12], ws[13])
        else:
            code = _predict(b, theta, f, xb, u_prev[b], hxb, hyb, p_R[b], xr, ZT, c, Theta, wy, wu, lb, ub, prior_S,
                            iopt, fopt, ws)
        if code < 0:
            return -1
        if code == 3:
            nfail += 1
            if iopt[9]:
                return -2
        w_all[b] = ws[3]
        dU_all[b] = ws[9]
        yb_all[b] = ws[11]
    # commit: state, stored prediction inputs, outputs
    ou, ow = 0, B * nu
    oe = ow + B * n
    od = oe + B * n * ny
    oy = od + B * m
    _commit_filter(est, first, x_post, x_prior, e, h_x_prev)
    if bayes:
        for b in range(B):
            for j in range(n):
                log_p[b, j] = lp_all[b, j]
    for b in range(B):
        for j in range(n):
            for i in range(nxa):
                p_x[b, j, i] = est[b, j, nxa + ny + i]
            for i in range(ny):
                out[oe + (b * n + j) * ny + i] = est[b, j, nxa + i]
                p_hy[b, j, i] = est[b, j, 2 * nxa + ny + nx + i]
            for i in range(nx):
                p_hx[b, j, i] = est[b, j, 2 * nxa + ny + i]
            out[ow + b * n + j] = w_all[b, j]
        for i in range(M):
            p_feat[b, i] = feat_all[b, i]
        for i in range(nu):
            p_up[b, i] = u_prev[b, i]
            u_prev[b, i] = u_prev[b, i] + dU_all[b, i]
            out[ou + b * nu + i] = u_prev[b, i]
        for i in range(m):
            out[od + b * m + i] = dU_all[b, i]
        for i in range(P):
            out[oy + b * P + i] = yb_all[b, i]
    k[0] += 1
    steps[0] += 1
    p_valid[0] = True
    return nfail


@numba.njit(cache=True)
def adm_learn(y, grad_limit, lr, mom, first_buf, apply, C, S, theta, iopt, p_valid, buf, grad, E):
    """Eq. 34-36 with ``y(k)`` (B, ny) against the pending prediction, guarded (module docstring);
    ``C, S, iopt``: the packed constants, the state and their layout (:data:`CONSTS`, :data:`STATE`).

    Writes ``E`` (B,); on an update ``grad``, ``buf`` (the momentum buffer; ``first_buf``: it
    holds no step yet, so ``buf = g``) and ``theta`` in place and clears ``p_valid``. With
    ``apply`` False only ``E`` and ``grad`` are written (the gradient of the path ``iopt[1]``,
    diagnostics) and the status is "none".
    Returns ``(status, grad_norm)``, status as :data:`STATUS`.
    """
    if not p_valid[0]:
        return 0, np.nan
    ZT, c, Theta, wy, wu, lb, ub, xr, prior_S, fopt = _mpc_consts(C, iopt)
    J_sign = _c2(C, iopt, 15)
    p_feat, p_x, p_up, p_hx, p_hy, p_R = _pending_state(S, iopt)
    B, n = p_x.shape[0], p_x.shape[1]
    ny, nu = y.shape[1], p_up.shape[1]
    Pi, m = Theta.shape[1], Theta.shape[2]
    Q = iopt[10]
    M = p_feat.shape[1]
    N, Pth = theta.shape
    path = iopt[1]
    ws = _workspace(n, Q, Pi, m)
    o_h, raw, s, w, Yf, yf, Th, WTh, Lk, dU, dUs, yb, act, Dm = ws
    G = np.zeros((N, Pth))
    gdU = np.zeros(m)
    gyb = np.zeros(Pi)
    gw = np.empty(n)
    e_ = np.empty(ny)
    for b in range(B):
        code = _predict(b, theta, p_feat[b], p_x[b], p_up[b], p_hx[b], p_hy[b], p_R[b], xr, ZT, c, Theta, wy, wu,
                        lb, ub, prior_S, iopt, fopt, ws)
        if code < 0:
            return 2, np.nan
        for i in range(n):
            gw[i] = 0.0
        if path == 3:
            # model matching: yhat_j(k|k-1) = Yf_j + Theta_j dU (first ny rows), ybar = sum_j w_j yhat_j
            ym = np.empty((n, ny))
            for j in range(n):
                for i in range(ny):
                    a = Yf[j, i]
                    for q in range(m):
                        a += Theta[j, i, q] * dU[q]
                    ym[j, i] = a
            Eb = 0.0
            for i in range(ny):
                a = 0.0
                for j in range(n):
                    a += w[j] * ym[j, i]
                e_[i] = y[b, i] - a
                Eb += e_[i] * e_[i]
            E[b] = 0.5 * Eb
            for j in range(n):
                a = 0.0
                for i in range(ny):
                    a += ym[j, i] * e_[i]
                gw[j] = -a
        else:
            Eb = 0.0
            for i in range(ny):
                e_[i] = y[b, i] - yb[i]
                Eb += e_[i] * e_[i]
            E[b] = 0.5 * Eb
            sgn = -1.0 if path == 1 else 1.0
            for q in range(m):
                gdU[q] = 0.0
            for u in range(nu):
                a = 0.0
                for i in range(ny):
                    a += e_[i] * J_sign[i, u]
                gdU[u] = sgn * a
            for p in range(Pi):
                gyb[p] = -e_[p] if (path == 2 and p < ny) else 0.0
            _solve_vjp(code, gdU, gyb, p_R[b], xr[0] if xr.shape[0] == 1 else xr[b], wy, Yf, yf, Th, WTh, Lk,
                       dU, dUs, act, Dm, Theta, gw)
        th = theta[0] if N == 1 else theta[b]
        _network_vjp(th, p_feat[b], o_h, raw, s, gw, iopt, fopt, n, M, Q, G[0] if N == 1 else G[b])
    ss = 0.0
    tot = 0.0
    for a in range(N):
        for i in range(Pth):
            ss += G[a, i] * G[a, i]
            tot += G[a, i]
    gn = math.sqrt(ss)
    if not apply:
        for a in range(N):
            for i in range(Pth):
                grad[a, i] = G[a, i]
        return 0, gn
    if not (gn <= grad_limit and gn < 1e300):
        if not math.isfinite(tot):
            return 2, np.nan
        if not gn <= grad_limit:
            p_valid[0] = False
            return 3, gn
    for a in range(N):
        for i in range(Pth):
            grad[a, i] = G[a, i]
            bi = G[a, i] if first_buf else buf[a, i] * mom + G[a, i]
            buf[a, i] = bi
            theta[a, i] = theta[a, i] + (-lr) * bi
    p_valid[0] = False
    return 1, gn
