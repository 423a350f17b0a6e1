"""The stator-network solve of the plant: the generators' EMFs behind their stator impedances,
joined by the Kron-reduced network.

Stator-network solve (``envs/README.md``, "Generator-terminal network")
----------------------------------------------------------------------
Every generator ``k`` is an EMF behind a real 2x2 impedance in its own [q, d] frame (Eq. 10):
``E'_k = V_k + Z_dq,k I_k`` (machine base). In the network frame (system base) with
``T_k = T(theta_k)`` this is ``E'_XY,k = V_XY,k + Z_XY,k I_XY,k`` with
``Z_XY,k = T_k Z_dq,k T_k * S_BASE / S_k`` and ``I_XY,k`` in system pu. The Kron-reduced network
(Eq. 7-8 inverted: the paper writes ``V = Z_F I``; we use the admittance form) gives the current
injected at each generator terminal, ``I_net = Y_red V``. The injection at a DFIG terminal is the
stator current plus the grid-side-converter current ``I_gsc`` (a known current source at the time
of the evaluation, because the GSC current is a state); at an SG terminal it is the stator
current. Eliminating ``V = E' - Z I``:

    (1 + Y_red Z_XY) I = Y_red E'_XY - I_src,                                  (S1)

one real linear solve of size ``2 n_gen`` per evaluation, exact (no iteration).

Speed: ``T Z T`` with ``T(theta) = R(theta) D`` (``R`` the rotation by theta, ``D = diag(1, -1)``)
equals ``R W R^T`` with ``W = D Z D``. Split ``W`` into its rotation-invariant part
``a 1 + b J`` and its symmetric traceless part ``[[p, q], [q, -p]]``; the latter rotates by
``2 theta``:
``R W R^T = a 1 + b J + cos(2 theta) [[p, q], [q, -p]] + sin(2 theta) [[-q, p], [p, q]]``.
So the system matrix of (S1) is ``M = M0 + sum_k (cos 2theta_k C_k + sin 2theta_k S_k)`` with
``M0, C_k, S_k`` precomputed once per network topology. ``C_k, S_k`` are non-zero only on the
two columns of generator k, so with ``M0`` factorised once (inverted) ``M = M0 (1 + G)`` needs
one solve of size ``2 n_rot`` per evaluation (:func:`network_currents`). DFIG frames are fixed
(theta = 0), so with no rotating machine ``M = M0``.

The per-evaluation part, ``M = M0 + sum_k (cos 2theta_k C_k + sin 2theta_k S_k)`` and the solve
(or the product with ``M0^-1``), is the compiled :func:`network_currents`, called by the plant
kernel (``envs.plant_kernel``); :class:`StatorNetworkSolver` builds ``M0, C_k, S_k`` once per
topology and calls the same function.

Public API
----------
:class:`StatorNetworkSolver`, :func:`network_currents`, :func:`network_matrix`, :func:`lu_solve`,
:func:`rotation_t`.
"""
from __future__ import annotations

import numpy as np

from envs.errors import SingularNetworkError
from envs.scalar import njit

__all__ = ["StatorNetworkSolver", "network_currents", "network_matrix", "lu_solve", "rotation_t"]


@njit
def lu_solve(a, b):
    """Solve ``a z = b`` in place by Gaussian elimination with partial pivoting (``a`` is
    overwritten by its factors, ``b`` by ``z``); False when a pivot is exactly zero or not finite
    (the matrix is singular)."""
    n = a.shape[0]
    for col in range(n):
        piv = col
        big = abs(a[col, col])
        for i in range(col + 1, n):
            if abs(a[i, col]) > big:
                big = abs(a[i, col])
                piv = i
        if not (big > 0.0) or not np.isfinite(big):
            return False
        if piv != col:
            for j in range(n):
                a[col, j], a[piv, j] = a[piv, j], a[col, j]
            b[col], b[piv] = b[piv], b[col]
        d = a[col, col]
        for i in range(col + 1, n):
            f = a[i, col] / d
            if f != 0.0:
                for j in range(col + 1, n):
                    a[i, j] -= f * a[col, j]
                b[i] -= f * b[col]
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, n):
            acc -= a[i, j] * b[j]
        b[i] = acc / a[i, i]
    return True


@njit
def network_currents(e_src, cos_t, sin_t, rot, y_src, m0_inv, g_rot, stack, has_inv, out):
    """The stator currents ``I_XY`` (2n,) of (S1) into ``out``; False if the matrix is singular.

    ``e_src`` (4n,) is ``[E'_XY, I_src]`` (system pu); ``cos_t, sin_t`` (n,) the frame angles'
    cosines and sines (only the rotating generators ``rot`` enter the matrix); ``y_src``
    ``[Y_red, -1]``. With ``has_inv`` (``M0`` invertible): ``m0_inv`` is ``M0^-1`` and ``g_rot``
    (2 n_rot, 2n, 2) holds ``M0^-1 C_k`` and ``M0^-1 S_k`` on the two columns of rotating
    generator k (the only non-zero ones): ``M = M0 (1 + G)`` with ``G`` non-zero on those
    ``q = 2 n_rot`` columns ``P`` only, so ``(1 + G) z = M0^-1 rhs`` is one ``q x q`` solve for
    ``z_P`` and ``z = M0^-1 rhs - G[:, P] z_P``. Without: ``stack`` ``[M0; C_k...; S_k...]``
    flattened row-wise (1 + 2 n_rot, 4 n^2), summed (:func:`network_matrix`) and solved
    (:func:`lu_solve`).
    """
    n2 = y_src.shape[0]
    rhs = np.zeros(n2)
    for i in range(n2):
        acc = 0.0
        for j in range(y_src.shape[1]):
            acc += y_src[i, j] * e_src[j]
        rhs[i] = acc
    nr = rot.shape[0]
    if has_inv:
        for i in range(n2):
            acc = 0.0
            for j in range(n2):
                acc += m0_inv[i, j] * rhs[j]
            out[i] = acc
        if nr == 0:
            return True
        q = 2 * nr
        gp = np.empty((n2, q))              # G[:, P]
        for r in range(nr):
            c = cos_t[rot[r]]
            s = sin_t[rot[r]]
            c2 = c * c - s * s              # cos 2 theta
            s2 = 2.0 * s * c                # sin 2 theta
            for i in range(n2):
                for j in range(2):
                    gp[i, 2 * r + j] = c2 * g_rot[r, i, j] + s2 * g_rot[nr + r, i, j]
        small = np.empty((q, q))            # 1 + G[P, P]
        zp = np.empty(q)
        for a in range(q):
            ia = 2 * rot[a // 2] + a % 2
            zp[a] = out[ia]
            for b in range(q):
                small[a, b] = gp[ia, b] + (1.0 if a == b else 0.0)
        if not lu_solve(small, zp):
            return False
        for i in range(n2):
            acc = out[i]
            for b in range(q):
                acc -= gp[i, b] * zp[b]
            out[i] = acc
        return True
    mat = np.empty(n2 * n2)
    network_matrix(cos_t, sin_t, rot, stack, mat)
    ok = lu_solve(mat.reshape((n2, n2)), rhs)
    out[:] = rhs
    return ok


@njit
def network_matrix(cos_t, sin_t, rot, stack, out):
    """The system matrix of (S1), ``M0 + sum_k (cos 2theta_k C_k + sin 2theta_k S_k)``, flattened
    row-wise into ``out`` (4 n^2,); ``stack`` as in :func:`network_currents`."""
    nr = rot.shape[0]
    out[:] = stack[0]
    for r in range(nr):
        c = cos_t[rot[r]]
        s = sin_t[rot[r]]
        c2 = c * c - s * s          # cos 2 theta
        s2 = 2.0 * s * c            # sin 2 theta
        ck = stack[1 + r]
        sk = stack[1 + nr + r]
        for q in range(out.shape[0]):
            out[q] += c2 * ck[q] + s2 * sk[q]


def rotation_t(theta: np.ndarray | float) -> np.ndarray:
    """The dq <-> XY matrix ``T(theta) = [[cos, sin], [sin, -cos]]`` (its own inverse); shape (..., 2, 2)."""
    c = np.cos(theta)
    s = np.sin(theta)
    return np.stack([np.stack([c, s], -1), np.stack([s, -c], -1)], -2)


class StatorNetworkSolver:
    """Solves (S1) for one network topology.

    Parameters
    ----------
    y_xy : (2n, 2n) float array
        Kron-reduced admittance in the real interleaved layout ``[X1, Y1, X2, Y2, ...]`` (system pu).
    z_dq : (n, 2, 2) float array
        Each generator's stator impedance in its own [q, d] frame, **system** base.
    rotating : (n,) bool array
        True for a generator whose frame angle theta varies (an SG, theta = delta); False for a
        DFIG (theta = 0).

    Notes
    -----
    :meth:`solve` takes ``e_dq (n, 2)`` (``[E'q, E'd]`` per generator), the angles ``theta (n,)``
    (only the rotating entries are used) and the source currents ``i_src (2n,)`` in XY (system
    pu), and returns the stator currents in XY (system pu).
    """

    def __init__(self, y_xy: np.ndarray, z_dq: np.ndarray, rotating: np.ndarray):
        y_xy = np.asarray(y_xy, dtype=float)
        z_dq = np.asarray(z_dq, dtype=float)
        rot = np.asarray(rotating, dtype=bool)
        n = z_dq.shape[0]
        if y_xy.shape != (2 * n, 2 * n) or z_dq.shape != (n, 2, 2) or rot.shape != (n,):
            raise ValueError(f"shapes: y_xy {y_xy.shape}, z_dq {z_dq.shape}, rotating {rot.shape}; "
                             f"expected ({2 * n}, {2 * n}), ({n}, 2, 2), ({n},)")
        self.n = n
        self.y_xy = y_xy
        self.z_dq = z_dq
        self.rot_idx = np.flatnonzero(rot)
        d = np.diag([1.0, -1.0])
        m0 = np.eye(2 * n)
        cs = []
        sn = []
        for k in range(n):
            blk = slice(2 * k, 2 * k + 2)
            w = d @ z_dq[k] @ d
            if rot[k]:
                a = 0.5 * (w[0, 0] + w[1, 1])
                b = 0.5 * (w[0, 1] - w[1, 0])
                p = 0.5 * (w[0, 0] - w[1, 1])
                q = 0.5 * (w[0, 1] + w[1, 0])
                inv = np.array([[a, b], [-b, a]])
                m0[:, blk] += y_xy[:, blk] @ inv
                c_k = np.zeros((2 * n, 2 * n))
                s_k = np.zeros((2 * n, 2 * n))
                c_k[:, blk] = y_xy[:, blk] @ np.array([[p, q], [q, -p]])
                s_k[:, blk] = y_xy[:, blk] @ np.array([[-q, p], [p, q]])
                cs.append(c_k)
                sn.append(s_k)
            else:  # theta = 0: T = D, Z_XY = D Z D
                m0[:, blk] += y_xy[:, blk] @ w
        self.m0 = m0
        n_rot = self.rot_idx.size
        stack = np.concatenate([np.asarray(cs), np.asarray(sn)]).reshape(2 * n_rot, -1) if n_rot else None
        # M0^-1 when M0 is well conditioned (always needed without a rotating machine: M = M0)
        self.m0_inv = None
        try:
            inv = np.linalg.inv(m0)
            if np.all(np.isfinite(inv)) and np.linalg.cond(m0) <= 1e14:
                self.m0_inv = inv
        except np.linalg.LinAlgError:
            pass
        if n_rot == 0 and self.m0_inv is None:
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular")
        # M0^-1 C_k and M0^-1 S_k on generator k's two columns (network_currents)
        self.g_rot = np.zeros((2 * n_rot, 2 * n, 2))
        if self.m0_inv is not None:
            for r, k in enumerate(self.rot_idx):
                blk = slice(2 * k, 2 * k + 2)
                self.g_rot[r] = self.m0_inv @ cs[r][:, blk]
                self.g_rot[n_rot + r] = self.m0_inv @ sn[r][:, blk]
        # the compiled solve's operands: [Y_red, -1] (rhs of S1 from [E'_XY, I_src]), [M0; C_k; S_k]
        self.y_src = np.hstack([y_xy, -np.eye(2 * n)])
        self.stack_ext = m0.reshape(1, -1) if stack is None else np.vstack([m0.reshape(1, -1), stack])

    def matrix(self, theta: np.ndarray) -> np.ndarray:
        """The system matrix ``1 + Y_red Z_XY(theta)`` of (S1), shape (2n, 2n) (:func:`network_matrix`)."""
        theta = np.asarray(theta, dtype=float)
        out = np.empty(4 * self.n * self.n)
        network_matrix(np.cos(theta), np.sin(theta), self.rot_idx, self.stack_ext, out)
        return out.reshape(2 * self.n, 2 * self.n)

    def solve(self, e_dq: np.ndarray, theta: np.ndarray, i_src: np.ndarray | None = None) -> np.ndarray:
        """Stator currents ``I_XY`` (2n,) in system pu from (S1) (:func:`network_currents`).

        Parameters
        ----------
        e_dq : (n, 2) ``[E'q, E'd]`` per generator (its own frame).
        theta : (n,) frame angles (rad); only the rotating generators' entries are used by the
            matrix, all of them by the EMF rotation (give 0 for a DFIG).
        i_src : (2n,) source currents in XY, system pu, or None.
        """
        theta = np.asarray(theta, dtype=float)
        e_dq = np.asarray(e_dq, dtype=float)
        c, s = np.cos(theta), np.sin(theta)
        n = self.n
        e_src = np.zeros(4 * n)
        e_src[0:2 * n:2] = c * e_dq[:, 0] + s * e_dq[:, 1]     # T(theta) [E'q, E'd]
        e_src[1:2 * n:2] = s * e_dq[:, 0] - c * e_dq[:, 1]
        if i_src is not None:
            e_src[2 * n:] = i_src
        out = np.empty(2 * n)
        m0_inv = self.m0_inv if self.m0_inv is not None else np.zeros((2 * n, 2 * n))
        if not network_currents(e_src, c, s, self.rot_idx, self.y_src, m0_inv, self.g_rot, self.stack_ext,
                                self.m0_inv is not None, out):
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state")
        return out
