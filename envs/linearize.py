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
from envs.network import complex_to_real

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
        return complex_to_real(Y)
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
                         s_ratio: np.ndarray, i_src_xy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact stator + network solve (``envs/README.md``): machine currents and terminal voltages.

    Solves ``(1 + Y_red Z_XY) I_XY = Y_red E'_XY - I_src`` on the system base with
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
    i_src_xy : (2N,), optional
        Extra current injected at the terminals in XY, system base (the DFIG grid-side converter,
        ``envs/system.py`` Eq. S1); zero if omitted. In the small-signal model it is held at its
        operating value (its dynamics belong to the whole-system Jacobian).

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
    rhs = Yx @ E_xy
    if i_src_xy is not None:
        i_src_xy = np.asarray(i_src_xy, dtype=float).reshape(-1)
        if i_src_xy.shape != (2 * n,) or not np.all(np.isfinite(i_src_xy)):
            raise ValueError(f"i_src_xy must be a finite ({2 * n},) vector, got shape {i_src_xy.shape}")
        rhs = rhs - i_src_xy
    try:
        I_xy = np.linalg.solve(Amat, rhs)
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


# ----------------------------------------------------------------------------- the model
@dataclass(frozen=True)
class MachineBlocks:
    """One generator's small-signal blocks and operating point (input to :func:`assemble`).

    Attributes
    ----------
    name : str
        Generator name (case order).
    kind : str
        ``"dfig"`` or ``"sg"``.
    s_mach : float
        Machine (or aggregated farm) rating in MVA; the base of its currents.
    A1, A2, B, C1, C2, Z_dq : numpy.ndarray
        Eq. 9-10 on the machine's own base and frame, shapes ``(nx, nx), (nx, 2), (nx, nu),
        (ny, nx), (ny, 2), (2, 2)``; time in s.
    x0, u0, y0 : numpy.ndarray
        Operating state, input and output (absolute values, machine units).
    I_T0, V_T0 : numpy.ndarray, shape (2,)
        Operating stator current ``[Iq, Id]`` (machine base) and terminal voltage ``[Vq, Vd]``.
    delta0 : float
        Frame angle in rad (``delta`` for an SG, 0 for a DFIG).
    state_names : tuple of str
        Names of the nx machine states, e.g. ``("DFIG1.omega_r", "DFIG1.Eq", "DFIG1.Ed")``.
    eq_index, ed_index, angle_index : int or None
        Local indices of ``E'q``, ``E'd`` and the rotor angle in ``x`` (None where absent).
    emf_rows : numpy.ndarray (2, nx) or None
        ``dE'/dx`` where the source EMF behind ``Z_dq`` is a linear combination of states (an
        SG: ``envs.sg.sg_emf_rows``); None: the EMF is the states at ``eq_index``/``ed_index``.
    """

    name: str
    kind: str
    s_mach: float
    A1: np.ndarray
    A2: np.ndarray
    B: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    Z_dq: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    y0: np.ndarray
    I_T0: np.ndarray
    V_T0: np.ndarray
    delta0: float
    state_names: tuple
    eq_index: int | None
    ed_index: int | None
    angle_index: int | None
    emf_rows: np.ndarray | None = None


@dataclass(frozen=True)
class SmallSignalModel:
    """Small-signal model of the whole system at one operating point (Eq. 9-18).

    Every array is a plain float64 numpy array. Deviations are from the operating point stored
    here. Frames: each machine's own [q, d] frame (``envs/README.md``); bases: each machine's
    own MVA (``s_mach``) for currents, pu voltages; angles in rad, time in s.

    Attributes
    ----------
    case : str
        Case name (or file).
    slip : float, tuple of float, or None
        The DFIG operating slip requested (one for all DFIGs or one per DFIG; None: the case
        dispatch). The slip reached is ``1 - x0[i][0]`` for each DFIG.
    gen_names, kinds : tuple of str, length N
        Generators in case order and ``"dfig"`` / ``"sg"``.
    s_mach : (N,)
        Machine ratings in MVA.
    A1_ii, A2_ii, B_ii, C1_ii, C2_ii, Z_dq_i : tuple of N arrays
        Per-machine blocks of Eq. 9-10 (from ``envs/dfig.py`` / ``envs/sg.py``).
    x0, u0, y0 : tuple of N arrays
        Per-machine operating state / input / output.
    I_T0, V_T0 : (N, 2)
        Operating stator currents (machine base) and terminal voltages, ``[q, d]``.
    delta0 : (N,)
        Frame angles (rad), 0 for DFIGs.
    x_offsets : (N + 1,) int
        Machine ``i``'s states are ``X[x_offsets[i]:x_offsets[i+1]]``.
    A1, A2, B, C1, C2, Z_dq : block-diagonal stacks (Eq. 12-13)
        ``(nX, nX), (nX, 2N), (nX, nU), (nY, nX), (nY, 2N), (2N, 2N)``.
    Y_t, Z_t : (2N, 2N)
        Network in machine frames/bases (Eq. 15): ``dV_T = Z_t dI_T + K_Z ddelta``.
    K_Z : (2N, N)
        Angle sensitivity of the terminal voltages (pu/rad); DFIG columns zero.
    M1 : (2N, 2N), M2 : (2N, N)
        Eq. 16: ``dI_T = M1 dE' + M2 ddelta``.
    M3 : (2N, nX), M4 : (N, nX)
        Eq. 17 selections: ``dE' = M3 X``, ``ddelta = M4 X``.
    M : (2N, nX)
        Eq. 18: ``dI_T = M X`` (machine-base currents).
    A_sys : (nX, nX)
        Machine-only state matrix ``A1 + A2 M`` (Eq. 12 + 18; inputs u held, I_src held).
    eig_sys : (nX,) complex
        Its eigenvalues.
    state_names_machine : tuple of str, length nX
    A_full : (n, n) or None
        Whole-system state matrix (every control, converter, turbine): central-difference
        Jacobian of the plant right-hand side at ``x_full0``, without the switched states of the
        fault ride-through (``Plant.switched_states``: crowbar and chopper, held at their
        operating values, off).
    x_full0 : (n,) or None
        The plant's equilibrium state (without the switched states).
    state_names_full : tuple of str
    eig_full : (n,) complex or None
    jacobian_rel_step : float
        Relative step of the central differences (component ``j`` moves by
        ``rel_step * max(1, |x_j|)``).
    B_full : (n, n_action) or None
        ``d rhs / d action`` at ``action0`` for the generators driven externally (empty when
        every generator runs its built-in control).
    C_full : (n_meas, n) or None, D_full : (n_meas, n_action) or None
        Jacobians of the plant's local measurements (``plant.measure_flat``) w.r.t. the state and
        the action.
    action_names, measurement_names : tuple of str
        The plant's names for the columns of ``B_full`` / rows of ``C_full``.
    action0 : (n_action,), y_full0 : (n_meas,)
        The operating-point action and measurements.
    """

    case: str
    slip: float | None
    gen_names: tuple
    kinds: tuple
    s_mach: np.ndarray
    A1_ii: tuple
    A2_ii: tuple
    B_ii: tuple
    C1_ii: tuple
    C2_ii: tuple
    Z_dq_i: tuple
    x0: tuple
    u0: tuple
    y0: tuple
    I_T0: np.ndarray
    V_T0: np.ndarray
    delta0: np.ndarray
    x_offsets: np.ndarray
    A1: np.ndarray
    A2: np.ndarray
    B: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    Z_dq: np.ndarray
    Y_t: np.ndarray
    Z_t: np.ndarray
    K_Z: np.ndarray
    M1: np.ndarray
    M2: np.ndarray
    M3: np.ndarray
    M4: np.ndarray
    M: np.ndarray
    A_sys: np.ndarray
    eig_sys: np.ndarray
    state_names_machine: tuple
    A_full: np.ndarray | None = None
    x_full0: np.ndarray | None = None
    state_names_full: tuple = ()
    eig_full: np.ndarray | None = None
    jacobian_rel_step: float = 1e-6
    B_full: np.ndarray | None = None
    C_full: np.ndarray | None = None
    D_full: np.ndarray | None = None
    action_names: tuple = ()
    action0: np.ndarray | None = None
    measurement_names: tuple = ()
    y_full0: np.ndarray | None = None

    @property
    def n_gen(self) -> int:
        """Number of generators N."""
        return len(self.gen_names)

    @property
    def C_sys(self) -> np.ndarray:
        """Machine-only output matrix ``C1 + C2 M`` (Eq. 12 + 18), ``(nY, nX)``."""
        return self.C1 + self.C2 @ self.M

    def _index(self, i) -> int:
        if isinstance(i, str):
            if i not in self.gen_names:
                from envs.errors import UnknownNameError
                raise UnknownNameError(f"unknown generator {i!r}; known: {list(self.gen_names)}")
            return self.gen_names.index(i)
        if not isinstance(i, (int, np.integer)) or not 0 <= int(i) < self.n_gen:
            raise IndexError(f"generator index {i!r} out of range 0..{self.n_gen - 1}")
        return int(i)

    def M_row(self, i) -> np.ndarray:
        """Row block ``i`` of Eq. 19: ``dI_Ti = M_row(i) @ X``, shape ``(2, nX)``."""
        k = self._index(i)
        return self.M[2 * k:2 * k + 2, :].copy()

    def local(self, i) -> dict:
        """Generator ``i``'s blocks for the interaction model (Eq. 21-23).

        Returns
        -------
        dict with ``A1, A2, B, C1, C2`` (Eq. 9), ``M_ii`` (the diagonal block of Eq. 19, shape
        ``(2, nx_i)``), ``x0, u0, y0, I_T0`` (operating point), plus ``name``, ``kind``,
        ``s_mach`` and ``state_names``. Pass to ``torchmpc.interaction.InteractionModel.from_blocks``.
        """
        k = self._index(i)
        a, b = int(self.x_offsets[k]), int(self.x_offsets[k + 1])
        return {
            "name": self.gen_names[k],
            "kind": self.kinds[k],
            "s_mach": float(self.s_mach[k]),
            "A1": self.A1_ii[k].copy(),
            "A2": self.A2_ii[k].copy(),
            "B": self.B_ii[k].copy(),
            "C1": self.C1_ii[k].copy(),
            "C2": self.C2_ii[k].copy(),
            "M_ii": self.M[2 * k:2 * k + 2, a:b].copy(),
            "x0": self.x0[k].copy(),
            "u0": self.u0[k].copy(),
            "y0": self.y0[k].copy(),
            "I_T0": self.I_T0[k].copy(),
            "state_names": self.state_names_machine[a:b],
        }


def assemble(machines: Sequence[MachineBlocks], Y_red: np.ndarray, *, case: str = "", slip: float | None = None,
             A_full: np.ndarray | None = None, x_full0: np.ndarray | None = None,
             state_names_full: Sequence[str] = (), jacobian_rel_step: float = 1e-6,
             **full_extra) -> SmallSignalModel:
    """Stack per-machine blocks (Eq. 12-13), add the network (Eq. 14-18), form ``A1 + A2 M``.

    Parameters
    ----------
    machines : sequence of MachineBlocks, in the order of ``Y_red``'s rows
    Y_red : (N, N) complex or (2N, 2N) real
        Kron-reduced network admittance on S_BASE.
    case, slip, A_full, x_full0, state_names_full, jacobian_rel_step, **full_extra
        Stored as given (see :class:`SmallSignalModel`; ``full_extra``: ``B_full``, ``C_full``,
        ``D_full``, ``action_names``, ``action0``, ``measurement_names``, ``y_full0``).
    """
    from envs.constants import S_BASE

    machines = list(machines)
    if not machines:
        raise ValueError("assemble needs at least one machine")
    n = len(machines)
    f = lambda a: np.array(a, dtype=float)  # a copy (the model marks its arrays read-only)  # noqa: E731
    for m in machines:
        nx = f(m.A1).shape[0]
        shapes = {"A1": (nx, nx), "A2": (nx, 2), "C2": (f(m.C1).shape[0], 2), "Z_dq": (2, 2), "I_T0": (2,), "V_T0": (2,)}
        for key, shp in shapes.items():
            arr = f(getattr(m, key))
            if arr.shape != shp or not np.all(np.isfinite(arr)):
                raise ValueError(f"machine {m.name}: {key} must be a finite array of shape {shp}, got {arr.shape}")
        if f(m.B).shape[0] != nx or f(m.C1).shape[1] != nx or f(m.x0).shape != (nx,):
            raise ValueError(f"machine {m.name}: B, C1 and x0 must match its {nx} states")
    s_ratio = np.array([m.s_mach / S_BASE for m in machines])
    theta0 = np.array([float(m.delta0) for m in machines])
    has_angle = np.array([m.angle_index is not None for m in machines])
    I_T0 = np.stack([f(m.I_T0) for m in machines])
    V_T0 = np.stack([f(m.V_T0) for m in machines])
    Z_dq_i = tuple(f(m.Z_dq) for m in machines)
    nb = network_blocks(Y_red, theta0, V_T0, I_T0, np.stack(Z_dq_i), s_ratio, has_angle)
    n_states = [f(m.A1).shape[0] for m in machines]
    M3, M4 = selection_matrices(n_states, [m.eq_index for m in machines], [m.ed_index for m in machines],
                                [m.angle_index for m in machines])
    offs = np.concatenate([[0], np.cumsum(n_states)]).astype(int)
    for i, m in enumerate(machines):
        if m.emf_rows is not None:
            rows = f(m.emf_rows)
            if rows.shape != (2, n_states[i]) or m.eq_index is not None or m.ed_index is not None:
                raise ValueError(f"machine {m.name}: emf_rows must be (2, {n_states[i]}) and replace "
                                 f"eq_index/ed_index (both None), got shape {rows.shape}")
            M3[2 * i:2 * i + 2, offs[i]:offs[i + 1]] = rows
    M = nb.M1 @ M3 + nb.M2 @ M4
    A1 = block_diag_2([m.A1 for m in machines])
    A2 = block_diag_2([m.A2 for m in machines])
    A_sys = A1 + A2 @ M
    names = tuple(s for m in machines for s in m.state_names)
    if len(names) != A1.shape[0]:
        raise ValueError("state_names must name every machine state")
    return _read_only(SmallSignalModel(
        case=str(case), slip=slip,
        gen_names=tuple(m.name for m in machines), kinds=tuple(m.kind for m in machines),
        s_mach=np.array([float(m.s_mach) for m in machines]),
        A1_ii=tuple(f(m.A1) for m in machines), A2_ii=tuple(f(m.A2) for m in machines),
        B_ii=tuple(f(m.B) for m in machines), C1_ii=tuple(f(m.C1) for m in machines),
        C2_ii=tuple(f(m.C2) for m in machines), Z_dq_i=Z_dq_i,
        x0=tuple(f(m.x0) for m in machines), u0=tuple(f(m.u0) for m in machines),
        y0=tuple(f(m.y0) for m in machines),
        I_T0=I_T0, V_T0=V_T0, delta0=theta0,
        x_offsets=np.concatenate([[0], np.cumsum(n_states)]).astype(int),
        A1=A1, A2=A2, B=block_diag_2([m.B for m in machines]),
        C1=block_diag_2([m.C1 for m in machines]), C2=block_diag_2([m.C2 for m in machines]),
        Z_dq=block_diag_2(list(Z_dq_i)),
        Y_t=nb.Y_t, Z_t=nb.Z_t, K_Z=nb.K_Z, M1=nb.M1, M2=nb.M2, M3=M3, M4=M4, M=M,
        A_sys=A_sys, eig_sys=np.linalg.eigvals(A_sys), state_names_machine=names,
        A_full=None if A_full is None else f(A_full),
        x_full0=None if x_full0 is None else f(x_full0),
        state_names_full=tuple(state_names_full),
        eig_full=None if A_full is None else np.linalg.eigvals(f(A_full)),
        jacobian_rel_step=float(jacobian_rel_step),
        **full_extra,
    ))


def _read_only(model: SmallSignalModel) -> SmallSignalModel:
    """Mark every array of the (frozen) model read-only; ``local()`` and ``M_row()`` return copies."""
    import dataclasses

    for f in dataclasses.fields(model):
        v = getattr(model, f.name)
        items = v if isinstance(v, tuple) else (v,)
        for a in items:
            if isinstance(a, np.ndarray):
                a.flags.writeable = False
    return model


# ----------------------------------------------------------------------------- machine-only nonlinear model
@dataclass(frozen=True)
class MachineFunctions:
    """The nonlinear machine equations of one generator with its inputs frozen.

    Used to build the machine-only nonlinear model (machines + exact stator-network solve, inputs
    ``u`` and mechanical torque held) whose numerical Jacobian checks ``A1 + A2 M``.

    Attributes
    ----------
    derivatives : callable ``(x, i_t) -> dx/dt``
        Machine state derivatives (1/s) given the stator current (machine base).
    outputs : callable ``(x, i_t) -> y``
        Machine outputs (e.g. ``[P, Q]``).
    emf : callable ``x -> [E'q, E'd]``
    angle : callable ``x -> theta`` (rad; constant 0 for a DFIG)
    z_dq : (2, 2)
    s_mach : float, MVA
    """

    derivatives: object
    outputs: object
    emf: object
    angle: object
    z_dq: np.ndarray
    s_mach: float


def machine_only_model(machines: Sequence[MachineFunctions], Y_red: np.ndarray, x_offsets: Sequence[int],
                       i_src_xy: np.ndarray | None = None):
    """The machine-only nonlinear model ``X -> (dX/dt, Y, I_T)`` with the exact network solve.

    Parameters
    ----------
    machines : per generator, :class:`MachineFunctions`
    Y_red : reduced network (system base)
    x_offsets : (N + 1,) state offsets
    i_src_xy : optional constant extra terminal injection (XY, system base), e.g. the GSC current

    Returns
    -------
    callable ``f(X) -> (dXdt (nX,), Y (nY,), I_T (N, 2))``
    """
    from envs.constants import S_BASE

    Yx = real_network(Y_red)
    z = np.stack([np.asarray(m.z_dq, dtype=float) for m in machines])
    s = np.array([m.s_mach / S_BASE for m in machines])
    off = [int(o) for o in x_offsets]

    def f(X):
        X = np.asarray(X, dtype=float)
        xs = [X[off[i]:off[i + 1]] for i in range(len(machines))]
        E = np.stack([np.asarray(m.emf(x), dtype=float) for m, x in zip(machines, xs)])
        th = np.array([float(m.angle(x)) for m, x in zip(machines, xs)])
        I_T, _ = stator_network_solve(Yx, E, th, z, s, i_src_xy)
        dx = np.concatenate([np.asarray(m.derivatives(x, I_T[i]), dtype=float) for i, (m, x) in enumerate(zip(machines, xs))])
        y = np.concatenate([np.asarray(m.outputs(x, I_T[i]), dtype=float) for i, (m, x) in enumerate(zip(machines, xs))])
        return dx, y, I_T

    return f


def dfig_machine(p, x0, i0, u0, tm0: float, name: str = "DFIG", delta0: float = 0.0):
    """DFIG adapter: ``(MachineBlocks, MachineFunctions)`` from ``envs.dfig`` at ``(x0, I_T0, u0)``.

    The rotor voltage ``u`` and the mechanical torque ``Tm`` are held at ``u0`` and ``tm0`` in
    the machine functions (the machine-only model).
    """
    from envs import dfig

    x0 = np.asarray(x0, dtype=float)
    i0 = np.asarray(i0, dtype=float)
    u0 = np.asarray(u0, dtype=float)
    blk = dfig.dfig_small_signal(x0, i0, u0, p)
    z = np.asarray(blk.Z_dq, dtype=float)
    v0 = x0[1:3] - z @ i0
    mb = MachineBlocks(
        name=name, kind="dfig", s_mach=float(p.s_mva),
        A1=blk.A1, A2=blk.A2, B=blk.B, C1=blk.C1, C2=blk.C2, Z_dq=z,
        x0=x0, u0=u0, y0=np.asarray(dfig.dfig_outputs(x0, i0, p), dtype=float),
        I_T0=i0, V_T0=v0, delta0=0.0,
        state_names=(f"{name}.omega_r", f"{name}.Eq", f"{name}.Ed"),
        eq_index=1, ed_index=2, angle_index=None,
    )
    mf = MachineFunctions(
        derivatives=lambda x, i: dfig.dfig_derivatives(x, i, u0, tm0, p),
        outputs=lambda x, i: dfig.dfig_outputs(x, i, p),
        emf=lambda x: np.asarray(x)[1:3],
        angle=lambda x: 0.0,
        z_dq=z, s_mach=float(p.s_mva),
    )
    return mb, mf


def sg_machine(p, x0, i0, u0, pm0: float, name: str = "SG"):
    """SG adapter: ``(MachineBlocks, MachineFunctions)`` from ``envs.sg`` at ``(x0, I_T0, u0)``.

    ``Efd`` and ``Pm`` are held at ``u0`` and ``pm0`` in the machine functions.
    """
    from envs import sg

    x0 = np.asarray(x0, dtype=float)
    i0 = np.asarray(i0, dtype=float)
    u0 = np.asarray(u0, dtype=float).reshape(-1)
    blk = sg.sg_small_signal(x0, i0, u0, p)
    z = np.asarray(blk.Z_dq, dtype=float)
    v0 = np.asarray(sg.sg_emf(x0, p), dtype=float) - z @ i0
    mb = MachineBlocks(
        name=name, kind="sg", s_mach=float(p.s_mva),
        A1=blk.A1, A2=blk.A2, B=blk.B, C1=blk.C1, C2=blk.C2, Z_dq=z,
        x0=x0, u0=u0, y0=np.asarray(sg.sg_outputs(x0, i0, p), dtype=float),
        I_T0=i0, V_T0=v0, delta0=float(x0[0]),
        state_names=tuple(f"{name}.{s}" for s in p.state_names),
        eq_index=None, ed_index=None, angle_index=0, emf_rows=sg.sg_emf_rows(p),
    )
    mf = MachineFunctions(
        derivatives=lambda x, i: sg.sg_derivatives(x, i, u0, pm0, p),
        outputs=lambda x, i: sg.sg_outputs(x, i, p),
        emf=lambda x: sg.sg_emf(np.asarray(x), p),
        angle=lambda x: float(np.asarray(x)[0]),
        z_dq=z, s_mach=float(p.s_mva),
    )
    return mb, mf


# ----------------------------------------------------------------------------- the plant
def _plant_from(case_or_plant, slip, external=None):
    from envs.system import Plant

    if isinstance(case_or_plant, Plant):
        if slip is not None or external is not None:
            raise ValueError("slip and external apply when building the plant from a case; "
                             "a Plant is already built at its operating point")
        return case_or_plant
    if slip is not None:
        s = np.atleast_1d(np.asarray(slip, dtype=float))
        if not np.all(np.isfinite(s)):
            raise ValueError(f"slip must be finite, got {slip!r}")
    return Plant.from_case(case_or_plant, slip=slip, external=external)


def _plant_units(plant):
    """``[(kind, name, pos, params, op), ...]`` in case generator order, for both layouts of
    ``envs.system.Plant`` (per-unit objects ``dfig_units``/``sg_units`` with ``.p``/``.op``, or
    the parallel lists ``dfig_params``/``dfig_op``)."""
    out = []
    if hasattr(plant, "dfig_units"):
        for u in plant.dfig_units:
            out.append(("dfig", u.name, int(u.pos), u.p, u.op))
        for u in plant.sg_units:
            out.append(("sg", u.name, int(u.pos), u.p, u.op))
    else:
        for j, name in enumerate(plant.dfig_names):
            out.append(("dfig", name, int(plant.dfig_pos[j]), plant.dfig_params[j], plant.dfig_op[j]))
        for j, name in enumerate(plant.sg_names):
            out.append(("sg", name, int(plant.sg_pos[j]), plant.sg_params[j], plant.sg_op[j]))
    return sorted(out, key=lambda r: r[2])


def plant_machines(plant, x=None):
    """Per generator ``(MachineBlocks, MachineFunctions)`` of a plant at state ``x`` (default its
    operating point ``plant.x0``), pre-fault network, plus the GSC injection ``i_src_xy``.

    The machine inputs are the plant's operating-point values (DFIG ``op.u`` and ``op.tm``; SG
    ``op.u`` = Efd and ``op.pm``): the machine-only model holds them (Eq. 9 with ``U = 0``).
    The stator currents are solved from ``x`` with :func:`stator_network_solve` (independent of the
    plant's own solver; the tests compare the two).
    """
    from envs.constants import S_BASE
    from envs.sg import sg_emf, sg_z_dq

    x = plant.x0 if x is None else np.asarray(x, dtype=float)
    L = plant.layout
    net = plant.schedule.pre
    n = plant.n_gen
    units = _plant_units(plant)
    E = np.zeros((n, 2))
    th = np.zeros(n)
    z = np.zeros((n, 2, 2))
    s = np.asarray(plant.s_mach, dtype=float) / S_BASE
    i_src = np.zeros(2 * n)
    for kind, name, k, p, _ in units:
        if kind == "dfig":
            E[k] = [x[L.index(f"{name}.Eq")], x[L.index(f"{name}.Ed")]]
            z[k] = [[p.rs, p.xp], [-p.xp, p.rs]]
            # GSC current [igq, igd] (machine base, DFIG frame = T(0)) -> XY system base
            i_src[2 * k] = x[L.index(f"{name}.igq")] * s[k]
            i_src[2 * k + 1] = -x[L.index(f"{name}.igd")] * s[k]
        else:
            xs = x[L.block(f"{name}/sg")]
            E[k] = sg_emf(xs, p)
            th[k] = xs[0]
            z[k] = sg_z_dq(p)
    I_T, _ = stator_network_solve(net.Y_red, E, th, z, s, i_src)
    out = [None] * n
    for kind, name, k, p, op in units:
        if kind == "dfig":
            out[k] = dfig_machine(p, x[L.block(f"{name}/dfig")], I_T[k], op.u, float(op.tm), name=name)
        else:
            out[k] = sg_machine(p, x[L.block(f"{name}/sg")], I_T[k], op.u, float(op.pm), name=name)
    return out, i_src


def linearize(case_or_plant="rps", slip=None, *, external=None, rel_step: float = 1e-6,
              full: bool = True) -> SmallSignalModel:
    """The small-signal model of a case (or plant) at its operating point.

    Parameters
    ----------
    case_or_plant : str, path, Case or envs.system.Plant
        A built-in case name (``rps``, ``cps``, ``rps-farm``), a JSON path, a loaded case, or a
        built plant (then ``slip`` must be None).
    slip : float or sequence of float, optional
        DFIG operating slip ``S = 1 - omega_r``: the plant is built with
        ``Plant.from_case(case, slip=slip)``, which dispatches each DFIG at the MPPT power of that
        speed and solves for the wind speed that holds it there.
    external : sequence of str, optional
        Generators whose inputs are actions instead of their built-in control (passed to
        ``Plant.from_case``); ``B_full``/``D_full`` are the Jacobians w.r.t. those actions. With
        an external DFIG its RSC PI is absent from the state. Default: the case's choice.
    rel_step : float
        Relative central-difference step for the whole-system Jacobian (state ``j`` moves by
        ``rel_step * max(1, |x_j|)``; truncation ``O(h^2)``, rounding ``O(eps/h)``).
    full : bool
        Also compute the whole-system Jacobian (``A_full``); False skips it.

    Returns
    -------
    SmallSignalModel
        Machine-level blocks (Eq. 9-18) with ``A_sys = A1 + A2 M``, and ``A_full``: the
        Jacobian of ``plant.rhs`` (every control, converter, turbine) at ``plant.x0`` on the
        pre-fault network, with the plant's state names.

    Raises
    ------
    envs.errors.UnknownNameError
        Unknown case name.
    ValueError
        A non-finite or out-of-range slip, or a Plant together with a slip.
    envs.errors.PowerFlowError, envs.errors.SingularNetworkError
        From the power flow / network.
    """
    from envs.integrate import numerical_jacobian

    plant = _plant_from(case_or_plant, slip, external)
    pairs, _ = plant_machines(plant)
    extra = {}
    A_full = None
    # the switched states (crowbar, chopper: envs.frt) are held at their operating values
    keep = np.setdiff1d(np.arange(plant.x0.size), plant.switched_states)
    if full:
        # a time at which the pre-fault network is in force
        t_pre = plant.switching_times[0] - 1.0 if plant.switching_times else 0.0
        x0 = plant.x0
        a0 = np.asarray(plant.action0, dtype=float)
        act = a0 if a0.size else None
        A_full = plant.jacobian(x0, t=t_pre, actions=act, rel_step=rel_step)[np.ix_(keep, keep)]
        n = keep.size
        if a0.size:
            B_full = numerical_jacobian(lambda a: plant.rhs(t_pre, x0, a), a0, rel_step)[keep]
            D_full = numerical_jacobian(lambda a: plant.measure_flat(t_pre, x0, a), a0, rel_step)
        else:
            y0 = plant.measure_flat(t_pre, x0)
            B_full = np.zeros((n, 0))
            D_full = np.zeros((y0.size, 0))
        C_full = numerical_jacobian(lambda x: plant.measure_flat(t_pre, x, act), x0, rel_step)[:, keep]
        extra = dict(B_full=B_full, C_full=C_full, D_full=D_full, action_names=tuple(plant.action_names),
                     action0=a0.copy(), measurement_names=tuple(plant.measurement_names_flat),
                     y_full0=np.asarray(plant.measure_flat(t_pre, x0, act), dtype=float))
    if slip is None:
        slip_rec = None
    elif np.ndim(slip) == 0:
        slip_rec = float(slip)
    else:
        slip_rec = tuple(float(v) for v in slip)
    return assemble([mb for mb, _ in pairs], plant.schedule.pre.Y_red,
                    case=str(getattr(plant.case, "name", case_or_plant)), slip=slip_rec,
                    A_full=A_full, x_full0=plant.x0[keep].copy(),
                    state_names_full=tuple(plant.layout.names[i] for i in keep),
                    jacobian_rel_step=rel_step, **extra)


__all__ = [
    "J_ROT",
    "MachineBlocks",
    "MachineFunctions",
    "NetworkBlocks",
    "SmallSignalModel",
    "assemble",
    "block_diag_2",
    "dfig_machine",
    "linearize",
    "machine_only_model",
    "network_blocks",
    "plant_machines",
    "real_network",
    "rotation",
    "rotation_derivative",
    "selection_matrices",
    "sg_machine",
    "stator_network_solve",
]
