"""Small-signal model of the whole system at an operating point (the paper's Eq. 9-18, App. A).

The derivation in our conventions (``envs/README.md``) is written out in ``envs/linearize.md``;
this docstring is its summary.

Machines (Eq. 9-10, from ``envs/dfig.py`` / ``envs/sg.py``, machine-local frames and bases)::

    dx_i/dt = A1_ii dx_i + A2_ii dI_Ti + B_ii du_i           (9)
    dy_i    = C1_ii dx_i + C2_ii dI_Ti
    dE'_i   = dV_Ti + Z_dq_i dI_Ti                             (10)

with ``I_T = [Iq, Id]`` and ``V_T = [Vq, Vd]`` in the machine's own [q, d] frame, the current on
the machine's own MVA base. Stacking them gives the block-diagonal Eq. 12-13.

Frames (Eq. 14). ``[X, Y] = T(theta) [q, d]`` with ``T(theta) = [[cos, sin], [sin, -cos]]``
(its own inverse; ``theta = delta`` for an SG, ``theta = 0`` fixed for a DFIG). Since
``dT/dtheta = -T J`` with ``J = [[0, -1], [1, 0]]``::

    dV_XY = T0 (dV_T - J V_T0 dtheta),   dI_XY = s T0 (dI_T - J I_T0 dtheta)       (14)

where ``s_i = S_mach_i / S_BASE`` converts machine-base current to the 100 MVA system base. The
paper's ``V_D0`` and ``I_D0`` are the 2N x N block matrices with column ``i`` equal to
``J V_T0,i = [-Vd0, Vq0]`` and ``J I_T0,i = [-Id0, Iq0]`` in rows ``2i, 2i+1``.

Network (Eq. 11, 15). The Kron-reduced network ``I_XY = Y_red V_XY`` (system base, real
interleaved form) becomes, in machine frames and bases, ``dI_T - I_D0 dtheta = Y_t (dV_T -
V_D0 dtheta)`` with ``Y_t = s^-1 T0 Y_red T0``, hence::

    dV_T = Z_t dI_T + K_Z ddelta,   Z_t = Y_t^-1 = T0 Z_F s T0,   K_Z = V_D0 - Z_t I_D0   (15)

(the paper's ``Z_t = T Z_F T`` and ``K_Z`` up to the base conversion ``s``). ``ddelta`` has one
entry per generator and is 0 for a DFIG (the paper's Eq. 14): the DFIG columns of ``K_Z`` are
set to zero.

Currents (Eq. 16-18). With Eq. 13::

    dI_T = M1 dE' + M2 ddelta,   M1 = (Z_t + Z_dq)^-1,   M2 = -(Z_t + Z_dq)^-1 K_Z      (16)
    dE'  = M3 X,  ddelta = M4 X                                                        (17)
    dI_T = (M1 M3 + M2 M4) X = M X                                                     (18)

``M1`` and ``M2`` are computed in the equivalent form that needs no inverse of ``Y_red``:
``M1 = (1 + Y_t Z_dq)^-1 Y_t``, ``M2 = -(1 + Y_t Z_dq)^-1 (Y_t V_D0 - I_D0)``; the tests check
that the two forms agree and that both equal the numerical derivative of the exact
stator-network solve ``(1 + Y_red Z_XY) I_XY = Y_red E'_XY``.

Machine-only system (Eq. 12 + 18): ``A_sys = A1 + A2 M``. The whole-system state matrix with
every control is a central-difference Jacobian of the plant right-hand side (see
:func:`linearize`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from envs.errors import SingularNetworkError

#: ``J`` with ``dT/dtheta = -T(theta) J`` (a 90-degree rotation in [q, d] components).
J_ROT = np.array([[0.0, -1.0], [1.0, 0.0]])


def rotation(theta: float) -> np.ndarray:
    """The single dq -> XY matrix of ``envs/README.md``: ``T = [[cos, sin], [sin, -cos]]``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, s], [s, -c]])


def rotation_derivative(theta: float) -> np.ndarray:
    """``dT/dtheta = [[-sin, cos], [cos, sin]] = -T(theta) @ J_ROT``."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[-s, c], [c, s]])


def block_diag_2(blocks: Sequence[np.ndarray]) -> np.ndarray:
    """Block-diagonal matrix of arbitrary-shape blocks (like ``scipy.linalg.block_diag``)."""
    blocks = [np.atleast_2d(np.asarray(b, dtype=float)) for b in blocks]
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


def real_network(Y: np.ndarray) -> np.ndarray:
    """Real interleaved form ``[[G, -B], [B, G]]`` blocks of a complex N x N admittance matrix.

    A real 2N x 2N input is returned unchanged (it is taken to be in that form already).
    """
    Y = np.asarray(Y)
    if Y.ndim != 2 or Y.shape[0] != Y.shape[1]:
        raise ValueError(f"the network matrix must be square, got shape {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise ValueError("the network matrix has non-finite entries")
    if np.iscomplexobj(Y):
        n = Y.shape[0]
        out = np.empty((2 * n, 2 * n))
        out[0::2, 0::2] = Y.real
        out[0::2, 1::2] = -Y.imag
        out[1::2, 0::2] = Y.imag
        out[1::2, 1::2] = Y.real
        return out
    if Y.shape[0] % 2:
        raise ValueError(f"a real network matrix must be 2N x 2N (interleaved X, Y), got {Y.shape}")
    return np.array(Y, dtype=float)


def _check_gen_arrays(Y_xy, theta, Z_dq, s_ratio):
    n = Y_xy.shape[0] // 2
    theta = np.asarray(theta, dtype=float).reshape(-1)
    Z_dq = np.asarray(Z_dq, dtype=float)
    s_ratio = np.asarray(s_ratio, dtype=float).reshape(-1)
    if theta.shape != (n,):
        raise ValueError(f"theta must have one angle per generator ({n}), got shape {theta.shape}")
    if Z_dq.shape != (n, 2, 2):
        raise ValueError(f"Z_dq must have shape ({n}, 2, 2), got {Z_dq.shape}")
    if s_ratio.shape != (n,) or np.any(~np.isfinite(s_ratio)) or np.any(s_ratio <= 0):
        raise ValueError(f"s_ratio (S_mach / S_BASE) must be {n} positive numbers, got {s_ratio}")
    for name, a in (("theta", theta), ("Z_dq", Z_dq)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has non-finite entries")
    return n, theta, Z_dq, s_ratio


def stator_network_solve(Y_red: np.ndarray, E_qd: np.ndarray, theta: np.ndarray, Z_dq: np.ndarray,
                         s_ratio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact stator + network solve (``envs/README.md``): machine currents and terminal voltages.

    Solves ``(1 + Y_red Z_XY) I_XY = Y_red E'_XY`` on the system base with
    ``E'_XY,i = T(theta_i) E'_i`` and ``Z_XY,i = T(theta_i) Z_dq,i T(theta_i) / s_i``, then maps
    back: ``I_T,i = T(theta_i) I_XY,i / s_i`` (machine base), ``V_T,i = E'_i - Z_dq,i I_T,i``.

    Parameters
    ----------
    Y_red : (N, N) complex or (2N, 2N) real
        Kron-reduced admittance at the generator terminals, pu on S_BASE.
    E_qd : (N, 2)
        Internal EMFs ``[E'q, E'd]`` in each machine's frame, pu.
    theta : (N,)
        Frame angles (rad): ``delta`` for an SG, 0 for a DFIG.
    Z_dq : (N, 2, 2)
        Stator impedances on the machine bases (Eq. 10).
    s_ratio : (N,)
        ``S_mach / S_BASE``.

    Returns
    -------
    I_T, V_T : (N, 2) each, machine frames, currents on machine bases.
    """
    Yx = real_network(Y_red)
    n, theta, Z_dq, s_ratio = _check_gen_arrays(Yx, theta, Z_dq, s_ratio)
    E_qd = np.asarray(E_qd, dtype=float)
    if E_qd.shape != (n, 2):
        raise ValueError(f"E_qd must have shape ({n}, 2), got {E_qd.shape}")
    Ts = [rotation(t) for t in theta]
    E_xy = np.concatenate([Ts[i] @ E_qd[i] for i in range(n)])
    Z_xy = block_diag_2([Ts[i] @ Z_dq[i] @ Ts[i] / s_ratio[i] for i in range(n)])
    Amat = np.eye(2 * n) + Yx @ Z_xy
    try:
        I_xy = np.linalg.solve(Amat, Yx @ E_xy)
    except np.linalg.LinAlgError as exc:
        raise SingularNetworkError(f"the stator-network matrix (1 + Y_red Z_XY) is singular: {exc}") from exc
    I_T = np.stack([Ts[i] @ I_xy[2 * i:2 * i + 2] / s_ratio[i] for i in range(n)])
    V_T = E_qd - np.einsum("nij,nj->ni", Z_dq, I_T)
    return I_T, V_T


@dataclass(frozen=True)
class NetworkBlocks:
    """The network part of the small-signal model (Eq. 14-16), machine frames and bases.

    Attributes
    ----------
    Y_t : (2N, 2N)
        ``s^-1 T0 Y_red T0``: ``dI_T - I_D0 ddelta = Y_t (dV_T - V_D0 ddelta)``, pu (machine base
        current per pu voltage).
    Z_t : (2N, 2N)
        ``Y_t^-1`` (Eq. 15), pu on the machine bases (row block i: machine i's voltage; column
        block k: machine k's current on machine k's base).
    K_Z : (2N, N)
        ``V_D0 - Z_t I_D0`` (Eq. 15), pu voltage per rad; DFIG columns are zero.
    V_D0, I_D0 : (2N, N)
        Column i holds ``J V_T0,i = [-Vd0, Vq0]`` / ``J I_T0,i`` in rows 2i, 2i+1.
    M1 : (2N, 2N)
        ``(Z_t + Z_dq)^-1`` (Eq. 16), machine-base current per pu EMF.
    M2 : (2N, N)
        ``-(Z_t + Z_dq)^-1 K_Z`` (Eq. 16), machine-base current per rad.
    """

    Y_t: np.ndarray
    Z_t: np.ndarray
    K_Z: np.ndarray
    V_D0: np.ndarray
    I_D0: np.ndarray
    M1: np.ndarray
    M2: np.ndarray


def network_blocks(Y_red: np.ndarray, theta0: np.ndarray, V_T0: np.ndarray, I_T0: np.ndarray,
                   Z_dq: np.ndarray, s_ratio: np.ndarray, has_angle: np.ndarray) -> NetworkBlocks:
    """Analytic network matrices ``Z_t, K_Z, M1, M2`` of Eq. 15-16 at an operating point.

    Parameters
    ----------
    Y_red : (N, N) complex or (2N, 2N) real
        Kron-reduced admittance (system base).
    theta0 : (N,)
        Operating frame angles (rad).
    V_T0, I_T0 : (N, 2)
        Operating terminal voltages and currents ``[q, d]`` in machine frames (currents on the
        machine bases).
    Z_dq : (N, 2, 2)
        Stator impedances (machine bases).
    s_ratio : (N,)
        ``S_mach / S_BASE``.
    has_angle : (N,) bool
        True for a machine whose frame angle is a state (SG); False for a DFIG (``ddelta = 0``).

    Returns
    -------
    NetworkBlocks

    Raises
    ------
    SingularNetworkError
        If ``Y_red`` (for ``Z_t``) or ``1 + Y_t Z_dq`` (for ``M1``) is singular.
    """
    Yx = real_network(Y_red)
    n, theta0, Z_dq, s_ratio = _check_gen_arrays(Yx, theta0, Z_dq, s_ratio)
    V_T0 = np.asarray(V_T0, dtype=float)
    I_T0 = np.asarray(I_T0, dtype=float)
    has_angle = np.asarray(has_angle, dtype=bool).reshape(-1)
    for name, a in (("V_T0", V_T0), ("I_T0", I_T0)):
        if a.shape != (n, 2) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be a finite ({n}, 2) array, got shape {a.shape}")
    if has_angle.shape != (n,):
        raise ValueError(f"has_angle must have {n} entries, got {has_angle.shape}")
    T0 = block_diag_2([rotation(t) for t in theta0])
    s_inv = np.repeat(1.0 / s_ratio, 2)
    Y_t = s_inv[:, None] * (T0 @ Yx @ T0)
    V_D0 = np.zeros((2 * n, n))
    I_D0 = np.zeros((2 * n, n))
    for i in range(n):
        if has_angle[i]:
            V_D0[2 * i:2 * i + 2, i] = J_ROT @ V_T0[i]
            I_D0[2 * i:2 * i + 2, i] = J_ROT @ I_T0[i]
    Zdq = block_diag_2(list(Z_dq))
    eye = np.eye(2 * n)
    cond_y = np.linalg.cond(Y_t)
    if not np.isfinite(cond_y) or cond_y > 1e13:
        raise SingularNetworkError(
            f"the reduced network Y_red is singular (cond {cond_y:.3g}): Z_F = Y_red^-1 (Eq. 8) does not exist")
    Z_t = np.linalg.solve(Y_t, eye)
    K_Z = V_D0 - Z_t @ I_D0
    G = eye + Y_t @ Zdq
    cond_g = np.linalg.cond(G)
    if not np.isfinite(cond_g) or cond_g > 1e13:
        raise SingularNetworkError(f"the stator-network matrix 1 + Y_t Z_dq is singular (cond {cond_g:.3g})")
    M1 = np.linalg.solve(G, Y_t)
    M2 = -np.linalg.solve(G, Y_t @ V_D0 - I_D0)
    return NetworkBlocks(Y_t=Y_t, Z_t=Z_t, K_Z=K_Z, V_D0=V_D0, I_D0=I_D0, M1=M1, M2=M2)


def selection_matrices(n_states: Sequence[int], eq_index: Sequence[int | None], ed_index: Sequence[int | None],
                       angle_index: Sequence[int | None]) -> tuple[np.ndarray, np.ndarray]:
    """``M3`` and ``M4`` of Eq. 17: ``dE' = M3 X`` and ``ddelta = M4 X``.

    Parameters
    ----------
    n_states : per generator, its number of machine states
    eq_index, ed_index : per generator, the local index of ``E'q`` / ``E'd`` in its state vector,
        or None where that EMF is not a state (an SG's ``E'd = 0``)
    angle_index : per generator, the local index of its rotor angle ``delta`` or None (DFIG)

    Returns
    -------
    M3 : (2N, n_x), M4 : (N, n_x)
    """
    n = len(n_states)
    if not (len(eq_index) == len(ed_index) == len(angle_index) == n):
        raise ValueError("n_states, eq_index, ed_index and angle_index must have one entry per generator")
    offsets = np.concatenate([[0], np.cumsum(n_states)]).astype(int)
    nx = int(offsets[-1])
    M3 = np.zeros((2 * n, nx))
    M4 = np.zeros((n, nx))
    for i in range(n):
        for row, idx in ((2 * i, eq_index[i]), (2 * i + 1, ed_index[i])):
            if idx is not None:
                if not 0 <= idx < n_states[i]:
                    raise ValueError(f"generator {i}: EMF index {idx} outside its {n_states[i]} states")
                M3[row, offsets[i] + idx] = 1.0
        if angle_index[i] is not None:
            if not 0 <= angle_index[i] < n_states[i]:
                raise ValueError(f"generator {i}: angle index {angle_index[i]} outside its {n_states[i]} states")
            M4[i, offsets[i] + angle_index[i]] = 1.0
    return M3, M4
