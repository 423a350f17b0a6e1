"""The assembled dynamic plant: machines, controls, turbines, converters and the network.

See the "Plant" section of ``envs/README.md`` for the state layout, the solve and the choices.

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
``M0, C_k, S_k`` precomputed once per network topology; only a weighted sum and one dense solve
remain per evaluation. DFIG frames are fixed (theta = 0), so with no rotating machine ``M0`` is
factorised (inverted) once per topology.
"""
from __future__ import annotations

import numpy as np

from envs.errors import SingularNetworkError

__all__ = ["StatorNetworkSolver", "rotation_t"]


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
        self.stack = np.concatenate([np.asarray(cs), np.asarray(sn)]).reshape(2 * n_rot, -1) if n_rot else None
        self.m0_inv = None
        if n_rot == 0:
            try:
                self.m0_inv = np.linalg.inv(m0)
            except np.linalg.LinAlgError as exc:
                raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular") from exc
            if not np.all(np.isfinite(self.m0_inv)) or np.linalg.cond(m0) > 1e14:
                raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular")
        self._coef = np.empty(2 * n_rot)

    def matrix(self, theta: np.ndarray) -> np.ndarray:
        """The system matrix ``1 + Y_red Z_XY(theta)`` of (S1), shape (2n, 2n)."""
        if self.stack is None:
            return self.m0.copy()
        t2 = 2.0 * np.asarray(theta, dtype=float)[self.rot_idx]
        r = t2.size
        self._coef[:r] = np.cos(t2)
        self._coef[r:] = np.sin(t2)
        return self.m0 + (self._coef @ self.stack).reshape(self.m0.shape)

    def solve(self, e_dq: np.ndarray, theta: np.ndarray, i_src: np.ndarray | None = None) -> np.ndarray:
        """Stator currents ``I_XY`` (2n,) in system pu from (S1)."""
        c = np.cos(theta)
        s = np.sin(theta)
        eq = e_dq[:, 0]
        ed = e_dq[:, 1]
        e_xy = np.empty(2 * self.n)
        e_xy[0::2] = c * eq + s * ed
        e_xy[1::2] = s * eq - c * ed
        rhs = self.y_xy @ e_xy
        if i_src is not None:
            rhs = rhs - i_src
        if self.m0_inv is not None:
            return self.m0_inv @ rhs
        try:
            return np.linalg.solve(self.matrix(theta), rhs)
        except np.linalg.LinAlgError as exc:
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state") from exc
