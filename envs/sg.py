"""Synchronous generator: one-axis model with saliency (the paper's Eq. 4-6), generator convention.

Per unit on the machine's own base (Kundur's 900 MVA machines), time in seconds,
``OMEGA0 = 2 pi 60`` rad/s. Frame: the rotor [q, d] frame, q axis at angle ``delta`` from the
network X axis (``[X, Y] = T(delta) [q, d]``, ``envs/README.md``). Armature resistance neglected
(as the README and the paper's Z_dq).

Orders (fixed; SYS and LIN rely on them)::

    x   = [delta, E'q, omega]     rotor angle (rad), q-axis transient EMF (pu), speed (pu)
    u   = [Efd]                   field voltage (pu, on the Xadu base: Efd = E'q + (Xd - X'd) Id
                                  in steady state)
    I_T = [Iq, Id]                stator current leaving the machine (pu, machine base)
    V_T = [Vq, Vd]
    y   = [Pe, Qe]

Equations::

    d delta/dt = OMEGA0 (omega - 1)                                                      (Eq. 4)
    2 H d omega/dt = Pm - Pe - D (omega - 1)                                             (Eq. 4)
    T'd0 dE'q/dt = Efd - E'q - (Xd - X'd) Id                                             (Eq. 4)
    Vd = Xq Iq,   Vq = E'q - X'd Id   <=>   [E'q, 0] = V_T + [[0, X'd], [-Xq, 0]] I_T    (Eq. 5)
    Pe = Vq Iq + Vd Id = (E'q + (Xq - X'd) Id) Iq                                        (Eq. 6)
    Qe = Vq Id - Vd Iq = E'q Id - X'd Id^2 - Xq Iq^2                                     (Eq. 6)

Differences from the printed paper, each deliberate: (i) Eq. 4's E'q equation lacks the
armature-reaction term ``-(Xd - X'd) Id``; the paper's own Appendix-A A2 contains it, and the
one-axis model requires it (Kundur, Sec. 12.3), so we keep it. (ii) The swing equation is in pu
speed with ``2H`` (Kundur's H = 6.5 s is the stored-energy constant); the paper writes
``omega0/H`` with omega in rad/s. D is per unit power per pu speed deviation. (iii) Qe: the
printed Eq. 6 has ``Xq Iq`` (no square) and the opposite overall sign; we use ``Qe = Vq Id - Vd Iq``
(same as the DFIG), so an over-excited machine delivers Q > 0. (iv) Pe is used in the swing
equation in place of the air-gap torque (Pe = Te omega with omega ~ 1), as the paper.

Public API
----------
``SGParams``, ``sg_emf(x, p)``, ``sg_z_dq(p)``, ``sg_derivatives(x, i_t, u, pm, p)``,
``sg_terminal_voltage(x, i_t, p)``, ``sg_outputs(x, i_t, p)``, ``sg_initialise(v_xy, pe, qe, p)``,
``sg_small_signal(x0, i0, u0, p)``, ``sg_pm_column(p)``.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``sg_terminal_voltage_s``, ``sg_outputs_s``, ``sg_derivatives_s``, on ``SGParams.packed`` (``S_*``
positions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from envs.constants import OMEGA0
from envs.dfig import SmallSignalBlocks, _check_positive, _finite_scalar, _finite_vec, _flt, _one, _out
from envs.scalar import njit, python_form
from envs.errors import CaseError

__all__ = ["SGParams", "SGOperatingPoint", "sg_emf", "sg_z_dq", "sg_derivatives",
           "sg_terminal_voltage", "sg_outputs", "sg_initialise", "sg_small_signal", "sg_pm_column",
           "sg_terminal_voltage_s", "sg_outputs_s", "sg_derivatives_s"]


@dataclass(frozen=True)
class SGParams:
    """One-axis synchronous machine, machine base. Defaults: Kundur, Example 12.6 (G1/G2);
    ``reference-data.md`` section 4."""

    xd: float = 1.8
    """Synchronous d-axis reactance Xd (pu)."""
    xq: float = 1.7
    """Synchronous q-axis reactance Xq (pu); the one-axis model has no q-axis rotor circuit, so
    Xq (not X'q) stands behind E'd = 0."""
    xdp: float = 0.3
    """Transient d-axis reactance X'd (pu)."""
    td0p: float = 8.0
    """d-axis open-circuit transient time constant T'd0 (s)."""
    h: float = 6.5
    """Inertia constant H (s) on the machine base (G1, G2: 6.5; G3, G4: 6.175)."""
    d: float = 0.0
    """Damping D (pu power per pu speed deviation). Kundur Ex. 12.6: 0."""
    s_mva: float = 900.0
    """Machine base (MVA)."""
    v_rated_kv: float = 20.0
    """Rated terminal voltage (kV)."""

    def __post_init__(self):
        _check_positive(self, ["xd", "xq", "xdp", "td0p", "h", "s_mva", "v_rated_kv"])
        _check_positive(self, ["d"], allow_zero=True)
        if self.xdp > self.xd:
            raise CaseError(f"SGParams.xdp must not exceed xd, got xdp={self.xdp}, xd={self.xd}")

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64, at the ``S_*``
        indices): ``1/T'd0, Xd - X'd, Xq - X'd, 1/(2H), D, X'd, Xq``."""
        v = np.array([1.0 / self.td0p, self.xd - self.xdp, self.xq - self.xdp, 0.5 / self.h, self.d,
                      self.xdp, self.xq])
        v.flags.writeable = False
        return v


S_A, S_XDD, S_XQD, S_INV2H, S_D, S_XDP, S_XQ = range(7)
"""Positions in :attr:`SGParams.packed`."""


class SGOperatingPoint(NamedTuple):
    """A steady operating point of one SG (machine base)."""

    x: np.ndarray
    """(3,) state [delta, E'q, omega=1]."""
    u: np.ndarray
    """(1,) [Efd]."""
    i_t: np.ndarray
    """(2,) [Iq, Id] in the rotor frame."""
    v_t: np.ndarray
    """(2,) [Vq, Vd] in the rotor frame."""
    pm: float
    """Mechanical power (= Pe in steady state with omega = 1)."""
    pe: float
    qe: float


def sg_z_dq(p: SGParams) -> np.ndarray:
    """``Z_dq = [[0, X'd], [-Xq, 0]]`` (Eq. 5 written as E' = V_T + Z_dq I_T; equals the paper's)."""
    return np.array([[0.0, p.xdp], [-p.xq, 0.0]])


def sg_emf(x: np.ndarray, p: SGParams | None = None) -> np.ndarray:
    """``[E'q, E'd] = [x[..., 1], 0]`` (one-axis: no q-axis rotor circuit), shape (..., 2)."""
    x = np.asarray(x)
    eq = x[..., 1]
    return np.stack([eq, np.zeros_like(eq)], axis=-1)


def sg_terminal_voltage(x: np.ndarray, i_t: np.ndarray, p: SGParams) -> np.ndarray:
    """``V_T = E' - Z_dq I_T``: ``Vq = E'q - X'd Id``, ``Vd = Xq Iq`` (Eq. 5)."""
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    if _one(x) and _one(i_t):
        eq = x.ravel().tolist()[1]
        iq, id_ = i_t.ravel().tolist()
        return _out(sg_terminal_voltage_s(eq, iq, id_, p.packed), x.shape[:-1], True)
    return _out(python_form(sg_terminal_voltage_s)(x[..., 1], i_t[..., 0], i_t[..., 1], p.packed), None, False)


@njit
def sg_terminal_voltage_s(eq, iq, id_, c):
    """Eq. 5 on scalars: ``(Vq, Vd) = (E'q - X'd Id, Xq Iq)``; ``c`` = :attr:`SGParams.packed`."""
    return eq - c[S_XDP] * id_, c[S_XQ] * iq


@njit
def sg_outputs_s(eq, iq, id_, c):
    """Eq. 6 on scalars: ``(Pe, Qe) = ((E'q + (Xq - X'd) Id) Iq, E'q Id - X'd Id^2 - Xq Iq^2)``."""
    return (eq + c[S_XQD] * id_) * iq, eq * id_ - c[S_XDP] * id_ * id_ - c[S_XQ] * iq * iq


@njit
def sg_derivatives_s(eq, w, iq, id_, efd, pm, c):
    """Eq. 4 on scalars: ``(ddelta/dt, dE'q/dt, domega/dt)``."""
    dw = w - 1.0
    pe = sg_outputs_s(eq, iq, id_, c)[0]
    return OMEGA0 * dw, (efd - eq - c[S_XDD] * id_) * c[S_A], (pm - pe - c[S_D] * dw) * c[S_INV2H]


def sg_outputs(x: np.ndarray, i_t: np.ndarray, p: SGParams) -> np.ndarray:
    """``y = [Pe, Qe]`` (Eq. 6 in our sign convention), shape (..., 2)."""
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    if _one(x) and _one(i_t):
        eq = x.ravel().tolist()[1]
        iq, id_ = i_t.ravel().tolist()
        return _out(sg_outputs_s(eq, iq, id_, p.packed), x.shape[:-1], True)
    return _out(python_form(sg_outputs_s)(x[..., 1], i_t[..., 0], i_t[..., 1], p.packed), None, False)


def sg_derivatives(x: np.ndarray, i_t: np.ndarray, u, pm, p: SGParams) -> np.ndarray:
    """``dx/dt`` (1/s) of Eq. 4.

    Parameters
    ----------
    x : (..., 3) ``[delta, E'q, omega]``.
    i_t : (..., 2) ``[Iq, Id]`` (rotor frame, machine pu, leaving the machine).
    u : (..., 1) array ``[Efd]`` (or a plain float Efd).
    pm : float or (...) mechanical power (pu).
    """
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    u = np.asarray(u, dtype=float)
    if _one(x) and _one(i_t) and u.size == 1 and np.size(pm) == 1:
        _, eq, w = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        return _out(sg_derivatives_s(eq, w, iq, id_, _flt(u), _flt(pm), p.packed), x.shape[:-1], True)
    efd = u[..., 0] if u.ndim else u
    return _out(python_form(sg_derivatives_s)(x[..., 1], x[..., 2], i_t[..., 0], i_t[..., 1], efd,
                                              np.asarray(pm, dtype=float), p.packed), None, False)


def sg_initialise(v_xy, pe, qe, p: SGParams) -> SGOperatingPoint:
    """Steady state from the power-flow solution at the terminal (machine base).

    Procedure: ``I = conj((Pe + j Qe)/V)`` (network phasors ``V = V_X + j V_Y``); the q axis lies
    along ``E_Q = V + j Xq I`` (from Eq. 5 with ``E'd = 0``), so ``delta = angle(E_Q)``; rotate
    into the rotor frame with ``[q, d] = T(delta) [X, Y]``; then ``E'q = Vq + X'd Id``,
    ``Efd = E'q + (Xd - X'd) Id``, ``Pm = Pe`` and ``omega = 1``.

    Parameters
    ----------
    v_xy : (2,) terminal voltage ``[V_X, V_Y]`` in the network frame (pu).
    pe, qe : delivered active and reactive power on the MACHINE base (pu).
    """
    v = _finite_vec("v_xy", v_xy, 2)
    pe = _finite_scalar("pe", pe)
    qe = _finite_scalar("qe", qe)
    vc = complex(v[0], v[1])
    if abs(vc) < 1e-9:
        raise ValueError(f"terminal voltage must be non-zero to initialise an SG, got {v}")
    ic = ((pe + 1j * qe) / vc).conjugate()
    eQ = vc + 1j * p.xq * ic
    delta = math.atan2(eQ.imag, eQ.real)
    c, s = math.cos(delta), math.sin(delta)
    T = np.array([[c, s], [s, -c]])
    v_t = T @ v
    i_t = T @ np.array([ic.real, ic.imag])
    eq = v_t[0] + p.xdp * i_t[1]
    efd = eq + (p.xd - p.xdp) * i_t[1]
    x = np.array([delta, eq, 1.0])
    return SGOperatingPoint(x=x, u=np.array([efd]), i_t=i_t, v_t=v_t, pm=pe, pe=pe, qe=qe)


def sg_pm_column(p: SGParams) -> np.ndarray:
    """Column of ``dPm`` in ``d(dx)/dt``: ``[0, 0, 1/(2H)]^T`` (3, 1)."""
    return np.array([[0.0], [0.0], [0.5 / p.h]])


def sg_small_signal(x0, i0, u0, p: SGParams) -> SmallSignalBlocks:
    """Analytic Eq. 9-10 blocks of the one-axis SG at ``(x0, I_T0)`` (seconds)::

        A1 = [[0, 0,               OMEGA0  ],
              [0, -1/T'd0,         0       ],
              [0, -Iq0/(2H),       -D/(2H) ]]
        A2 = [[0,                              0                    ],
              [0,                              -(Xd - X'd)/T'd0     ],
              [-(E'q0 + (Xq - X'd) Id0)/(2H),  -(Xq - X'd) Iq0/(2H) ]]
        B  = [[0], [1/T'd0], [0]]
        C1 = [[0, Iq0, 0], [0, Id0, 0]]
        C2 = [[E'q0 + (Xq - X'd) Id0,  (Xq - X'd) Iq0   ],
              [-2 Xq Iq0,              E'q0 - 2 X'd Id0 ]]
        Z_dq = [[0, X'd], [-Xq, 0]]

    The paper's Appendix A (garbled) has the same A1/A2 structure with H in place of 2H and
    omega in rad/s; its C2's second row carries its opposite Q sign. ``B`` is (3, 1) for
    ``u = [Efd]`` (the paper pads U = [0, dEfd]). The mechanical-power column is
    :func:`sg_pm_column`; the rotor-angle dependence of I_T enters through the network (Eq. 14-15).
    """
    x0 = _finite_vec("x0", x0, 3)
    i0 = _finite_vec("i0", i0, 2)
    _finite_vec("u0", u0, 1)
    a, xdd, xqd, inv2h, d, xdp, xq = p.packed.tolist()
    eq = x0[1]
    iq, id_ = i0
    A1 = np.array([[0.0, 0.0, OMEGA0],
                   [0.0, -a, 0.0],
                   [0.0, -iq * inv2h, -d * inv2h]])
    A2 = np.array([[0.0, 0.0],
                   [0.0, -xdd * a],
                   [-(eq + xqd * id_) * inv2h, -xqd * iq * inv2h]])
    B = np.array([[0.0], [a], [0.0]])
    C1 = np.array([[0.0, iq, 0.0], [0.0, id_, 0.0]])
    C2 = np.array([[eq + xqd * id_, xqd * iq],
                   [-2.0 * xq * iq, eq - 2.0 * xdp * id_]])
    return SmallSignalBlocks(A1=A1, A2=A2, B=B, C1=C1, C2=C2, Z_dq=sg_z_dq(p))
