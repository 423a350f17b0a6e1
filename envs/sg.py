"""Synchronous generator: the subtransient two-axis model with d- and q-axis damper circuits
(Sauer-Pai, Sec. 6.10 / 7.x; GENROU type without saturation) and the one-axis model of the
paper (Eq. 4-6) as its reduction; generator convention.

Per unit on the machine's own base (Kundur's 900 MVA machines), time in seconds,
``OMEGA0 = 2 pi 60`` rad/s. Frame: the rotor [q, d] frame, q axis at angle ``delta`` from the
network X axis (``[X, Y] = T(delta) [q, d]``, ``envs/README.md``). Stator transients neglected and
``omega = 1`` in the stator voltage equations (Sauer-Pai's "sub-transient model").

Models (``SGParams.model``) and state orders (fixed; SYS and LIN rely on them: the first three
are common)::

    "subtransient":  x = [delta, E'q, omega, E'd, psi1d, psi2q]
    "one-axis":      x = [delta, E'q, omega]
    u   = [Efd]       field voltage (pu, on the Xadu base: Efd = E'q + (Xd - X'd) Id in steady state)
    I_T = [Iq, Id]    stator current leaving the machine (pu, machine base)
    V_T = [Vq, Vd]
    y   = [Pe, Qe]

Equations (subtransient; ``Xl`` the leakage reactance)::

    E''q = (X''d - Xl)/(X'd - Xl) E'q + (X'd - X''d)/(X'd - Xl) psi1d         (= psi''d)
    E''d = (X''q - Xl)/(X'q - Xl) E'd - (X'q - X''q)/(X'q - Xl) psi2q         (= -psi''q)
    [E''q, E''d] = V_T + [[Ra, X''d], [-X''q, Ra]] I_T                        (stator)
    Te = E''q Iq + E''d Id + (X''q - X''d) Id Iq   (air-gap power, = Pe + Ra |I|^2)
    d delta/dt  = OMEGA0 (omega - 1)
    2 H d omega/dt = Pm - Te - D (omega - 1)
    T'd0  dE'q/dt  = Efd - E'q - (Xd - X'd) [Id - (X'd - X''d)/(X'd - Xl)^2 (psi1d + (X'd - Xl) Id - E'q)]
    T''d0 dpsi1d/dt = -psi1d + E'q - (X'd - Xl) Id
    T'q0  dE'd/dt  = -E'd + (Xq - X'q) [Iq - (X'q - X''q)/(X'q - Xl)^2 (psi2q + (X'q - Xl) Iq + E'd)]
    T''q0 dpsi2q/dt = -psi2q - E'd - (X'q - Xl) Iq
    Pe = Vq Iq + Vd Id,   Qe = Vq Id - Vd Iq

(Sauer-Pai's Eq. 6.110-6.116 with their ``Vd = -psi_q``, ``Vq = psi_d`` for ``Rs = 0``, which is
this module's ``[q, d]`` frame: ``V_X + j V_Y = e^{j delta} (Vq - j Vd)``.)

The one-axis model (the paper's Eq. 4-6) is the same equations with ``X''d = X'd``,
``X''q = X'q = Xq`` and ``Ra = 0``: ``E''q = E'q``, ``E''d = E'd = 0`` for all time (its
derivative is ``-E'd/T'q0``), psi1d and psi2q do not enter, so those three states are dropped::

    T'd0 dE'q/dt = Efd - E'q - (Xd - X'd) Id,   Vq = E'q - X'd Id,   Vd = Xq Iq          (Eq. 4-5)
    Pe = (E'q + (Xq - X'd) Id) Iq,   Qe = E'q Id - X'd Id^2 - Xq Iq^2                    (Eq. 6)

Differences from the printed paper (one-axis), each deliberate: (i) Eq. 4's E'q equation lacks
the armature-reaction term ``-(Xd - X'd) Id``; the paper's own Appendix-A A2 contains it, and the
one-axis model requires it (Kundur, Sec. 12.3), so we keep it. (ii) The swing equation is in pu
speed with ``2H`` (Kundur's H = 6.5 s is the stored-energy constant); the paper writes
``omega0/H`` with omega in rad/s. D is per unit power per pu speed deviation. (iii) Qe: the
printed Eq. 6 has ``Xq Iq`` (no square) and the opposite overall sign; we use ``Qe = Vq Id - Vd Iq``
(same as the DFIG), so an over-excited machine delivers Q > 0. (iv) The air-gap power is used in
the swing equation in place of the air-gap torque (``Te omega`` with omega ~ 1), as the paper;
the one-axis model has no armature resistance, so there it equals Pe.

Both models are one set of compiled scalar functions on one packed parameter vector
(:attr:`SGParams.packed`): the one-axis model is its packing with the reduction above.

Public API
----------
``SGParams``, ``SG_MODELS``, ``sg_emf(x, p)``, ``sg_emf_rows(p)``, ``sg_z_dq(p)``,
``sg_derivatives(x, i_t, u, pm, p)``, ``sg_terminal_voltage(x, i_t, p)``, ``sg_outputs(x, i_t, p)``,
``sg_initialise(v_xy, pe, qe, p)``, ``sg_small_signal(x0, i0, u0, p)``, ``sg_pm_column(p)``.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``sg_emf_s``, ``sg_terminal_voltage_s``, ``sg_outputs_s``, ``sg_derivatives_s``, on
``SGParams.packed`` (``S_*`` positions); the states a model does not have are passed as 0.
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

__all__ = ["SGParams", "SG_MODELS", "SGOperatingPoint", "sg_emf", "sg_emf_rows", "sg_z_dq", "sg_derivatives",
           "sg_terminal_voltage", "sg_outputs", "sg_initialise", "sg_small_signal", "sg_pm_column",
           "sg_emf_s", "sg_terminal_voltage_s", "sg_outputs_s", "sg_derivatives_s"]

SG_MODELS = {"subtransient": ("delta", "Eq", "omega", "Ed", "psi1d", "psi2q"),
             "one-axis": ("delta", "Eq", "omega")}
"""The machine models and the names of their states (the order of ``x``)."""

SUBTRANSIENT_FIELDS = ("xqp", "xdpp", "xqpp", "xl", "ra", "tq0p", "td0pp", "tq0pp")
"""The parameters only the subtransient model reads (the one-axis model ignores them)."""


@dataclass(frozen=True)
class SGParams:
    """Synchronous machine, machine base. Defaults: Kundur, Example 12.6 (G1/G2), the machines
    of the MATLAB 'power_PSS' demo; ``reference-data.md`` section 4."""

    model: str = "subtransient"
    """``"subtransient"`` (d- and q-axis damper circuits, 6 states) or ``"one-axis"`` (the paper's
    Eq. 4-6, 3 states)."""
    xd: float = 1.8
    """Synchronous d-axis reactance Xd (pu)."""
    xq: float = 1.7
    """Synchronous q-axis reactance Xq (pu); in the one-axis model (no q-axis rotor circuit) Xq
    stands behind E'd = 0."""
    xdp: float = 0.3
    """Transient d-axis reactance X'd (pu)."""
    xqp: float = 0.55
    """Transient q-axis reactance X'q (pu; subtransient model)."""
    xdpp: float = 0.25
    """Subtransient d-axis reactance X''d (pu; subtransient model)."""
    xqpp: float = 0.25
    """Subtransient q-axis reactance X''q (pu; subtransient model)."""
    xl: float = 0.2
    """Leakage reactance Xl (pu; subtransient model)."""
    ra: float = 0.0025
    """Armature resistance Ra (pu; subtransient model; the one-axis model neglects it)."""
    td0p: float = 8.0
    """d-axis open-circuit transient time constant T'd0 (s)."""
    tq0p: float = 0.4
    """q-axis open-circuit transient time constant T'q0 (s; subtransient model)."""
    td0pp: float = 0.03
    """d-axis open-circuit subtransient time constant T''d0 (s; subtransient model)."""
    tq0pp: float = 0.05
    """q-axis open-circuit subtransient time constant T''q0 (s; subtransient model)."""
    h: float = 6.5
    """Inertia constant H (s) on the machine base (G1, G2: 6.5; G3, G4: 6.175)."""
    d: float = 0.0
    """Damping D (pu power per pu speed deviation). Kundur Ex. 12.6: 0."""
    s_mva: float = 900.0
    """Machine base (MVA)."""
    v_rated_kv: float = 20.0
    """Rated terminal voltage (kV)."""

    def __post_init__(self):
        if self.model not in SG_MODELS:
            raise CaseError(f"SGParams.model must be one of {', '.join(map(repr, SG_MODELS))}, got {self.model!r}")
        _check_positive(self, ["xd", "xq", "xdp", "td0p", "h", "s_mva", "v_rated_kv"])
        _check_positive(self, ["d"], allow_zero=True)
        if self.xdp > self.xd:
            raise CaseError(f"SGParams.xdp must not exceed xd, got xdp={self.xdp}, xd={self.xd}")
        if self.model == "subtransient":
            _check_positive(self, ["xqp", "xdpp", "xqpp", "xl", "tq0p", "td0pp", "tq0pp"])
            _check_positive(self, ["ra"], allow_zero=True)
            for lo, hi in (("xl", "xdpp"), ("xdpp", "xdp"), ("xl", "xqpp"), ("xqpp", "xqp"), ("xqp", "xq")):
                a, b = getattr(self, lo), getattr(self, hi)
                if not (a < b if lo == "xl" else a <= b):
                    rel = "<" if lo == "xl" else "<="
                    raise CaseError(f"SGParams: expected {lo} {rel} {hi} (Xl < X'' <= X' <= X), got "
                                    f"{lo}={a}, {hi}={b}")
            for lo, hi in (("td0pp", "td0p"), ("tq0pp", "tq0p")):
                if not getattr(self, lo) < getattr(self, hi):
                    raise CaseError(f"SGParams: expected {lo} < {hi}, got {lo}={getattr(self, lo)}, "
                                    f"{hi}={getattr(self, hi)}")

    @property
    def state_names(self) -> tuple:
        """Names of the machine states (:data:`SG_MODELS`)."""
        return SG_MODELS[self.model]

    @property
    def n_states(self) -> int:
        """Number of machine states (6 subtransient, 3 one-axis)."""
        return len(SG_MODELS[self.model])

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64, at the ``S_*``
        indices; the one-axis model packed as the reduction of the module docstring)."""
        if self.model == "subtransient":
            xdl, xql = self.xdp - self.xl, self.xqp - self.xl
            v = [1.0 / self.td0p, self.xd - self.xdp, 0.5 / self.h, self.d, self.xdpp, self.xqpp, self.ra,
                 (self.xdpp - self.xl) / xdl, (self.xdp - self.xdpp) / xdl,
                 (self.xqpp - self.xl) / xql, (self.xqp - self.xqpp) / xql,
                 (self.xdp - self.xdpp) / xdl ** 2, (self.xqp - self.xqpp) / xql ** 2, xdl, xql,
                 self.xq - self.xqp, 1.0 / self.tq0p, 1.0 / self.td0pp, 1.0 / self.tq0pp, self.xq, self.xdp]
        else:
            v = [1.0 / self.td0p, self.xd - self.xdp, 0.5 / self.h, self.d, self.xdp, self.xq, 0.0,
                 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, self.xq, self.xdp]
        v = np.array(v, dtype=float)
        v.flags.writeable = False
        return v


(S_A, S_XDD, S_INV2H, S_D, S_XDPP, S_XQPP, S_RA, S_CD1, S_CD2, S_CQ1, S_CQ2, S_KD, S_KQ, S_XDL, S_XQL,
 S_XQQ, S_AQ, S_BD, S_BQ, S_XQ, S_XDP) = range(21)
"""Positions in :attr:`SGParams.packed`: ``1/T'd0, Xd - X'd, 1/(2H), D``, the stator reactances
``X''d, X''q`` and ``Ra``, the EMF weights ``(X''d - Xl)/(X'd - Xl), (X'd - X''d)/(X'd - Xl)``
(and the q-axis pair), the damper couplings ``(X'd - X''d)/(X'd - Xl)^2`` (and q),
``X'd - Xl, X'q - Xl, Xq - X'q``, ``1/T'q0, 1/T''d0, 1/T''q0``, ``Xq``, ``X'd``."""


class SGOperatingPoint(NamedTuple):
    """A steady operating point of one SG (machine base)."""

    x: np.ndarray
    """(n_states,) state (:data:`SG_MODELS` order, omega = 1)."""
    u: np.ndarray
    """(1,) [Efd]."""
    i_t: np.ndarray
    """(2,) [Iq, Id] in the rotor frame."""
    v_t: np.ndarray
    """(2,) [Vq, Vd] in the rotor frame."""
    pm: float
    """Mechanical power (= the air-gap power in steady state with omega = 1)."""
    pe: float
    qe: float


def sg_z_dq(p: SGParams) -> np.ndarray:
    """``Z_dq = [[Ra, X''d], [-X''q, Ra]]`` (the stator written as E'' = V_T + Z_dq I_T; one-axis:
    ``[[0, X'd], [-Xq, 0]]``, the paper's Eq. 5)."""
    c = p.packed
    return np.array([[c[S_RA], c[S_XDPP]], [-c[S_XQPP], c[S_RA]]])


def _states(x):
    """``(E'q, omega, E'd, psi1d, psi2q)`` of ``x`` (..., 3 or 6); zeros for the states of the
    subtransient model a one-axis ``x`` does not have."""
    if x.shape[-1] == 6:
        return x[..., 1], x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    z = np.zeros_like(x[..., 1])
    return x[..., 1], x[..., 2], z, z, z


def _check_x(x, p: SGParams):
    if x.shape[-1] != p.n_states:
        raise ValueError(f"the {p.model} SG has {p.n_states} states {p.state_names}, got x of shape {x.shape}")


@njit
def sg_emf_s(eq, ed, p1, p2, c):
    """``(E''q, E''d)`` on scalars (the source behind ``Z_dq``); ``c`` = :attr:`SGParams.packed`."""
    return c[S_CD1] * eq + c[S_CD2] * p1, c[S_CQ1] * ed - c[S_CQ2] * p2


@njit
def sg_terminal_voltage_s(eq, ed, p1, p2, iq, id_, c):
    """The stator on scalars: ``(Vq, Vd) = (E''q - Ra Iq - X''d Id, E''d + X''q Iq - Ra Id)``."""
    e1, e2 = sg_emf_s(eq, ed, p1, p2, c)
    return e1 - c[S_RA] * iq - c[S_XDPP] * id_, e2 + c[S_XQPP] * iq - c[S_RA] * id_


@njit
def sg_outputs_s(eq, ed, p1, p2, iq, id_, c):
    """``(Pe, Qe) = (Vq Iq + Vd Id, Vq Id - Vd Iq)`` on scalars (one-axis: Eq. 6)."""
    vq, vd = sg_terminal_voltage_s(eq, ed, p1, p2, iq, id_, c)
    return vq * iq + vd * id_, vq * id_ - vd * iq


@njit
def sg_derivatives_s(eq, w, ed, p1, p2, iq, id_, efd, pm, c):
    """The state equations on scalars: ``(ddelta, dE'q, domega, dE'd, dpsi1d, dpsi2q)/dt`` (the
    last three are 0 in the one-axis packing)."""
    e1, e2 = sg_emf_s(eq, ed, p1, p2, c)
    te = e1 * iq + e2 * id_ + (c[S_XQPP] - c[S_XDPP]) * id_ * iq
    dw = w - 1.0
    deq = (efd - eq - c[S_XDD] * (id_ - c[S_KD] * (p1 + c[S_XDL] * id_ - eq))) * c[S_A]
    ded = (-ed + c[S_XQQ] * (iq - c[S_KQ] * (p2 + c[S_XQL] * iq + ed))) * c[S_AQ]
    dp1 = (-p1 + eq - c[S_XDL] * id_) * c[S_BD]
    dp2 = (-p2 - ed - c[S_XQL] * iq) * c[S_BQ]
    return OMEGA0 * dw, deq, (pm - te - c[S_D] * dw) * c[S_INV2H], ded, dp1, dp2


def sg_emf(x: np.ndarray, p: SGParams) -> np.ndarray:
    """``[E''q, E''d]`` (one-axis: ``[E'q, 0]``), shape (..., 2)."""
    x = np.asarray(x, dtype=float)
    _check_x(x, p)
    eq, _, ed, p1, p2 = _states(x)
    return np.stack(python_form(sg_emf_s)(eq, ed, p1, p2, p.packed), axis=-1)


def sg_emf_rows(p: SGParams) -> np.ndarray:
    """``d[E''q, E''d]/dx`` (2, n_states): the EMF is linear in the state."""
    c = p.packed
    rows = np.zeros((2, 6))
    rows[0, 1], rows[0, 4] = c[S_CD1], c[S_CD2]
    rows[1, 3], rows[1, 5] = c[S_CQ1], -c[S_CQ2]
    return rows[:, :p.n_states].copy()


def _stator(fn, x, i_t, p: SGParams):
    """``fn(E'q, E'd, psi1d, psi2q, Iq, Id, packed)`` (a compiled stator function) on one point
    (scalar call) or on arrays (its plain-Python form), shape (..., 2)."""
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    _check_x(x, p)
    if _one(x) and _one(i_t):
        eq, _, ed, p1, p2 = (float(v) for v in _states(x.ravel()))
        iq, id_ = i_t.ravel().tolist()
        return _out(fn(eq, ed, p1, p2, iq, id_, p.packed), x.shape[:-1], True)
    eq, _, ed, p1, p2 = _states(x)
    return _out(python_form(fn)(eq, ed, p1, p2, i_t[..., 0], i_t[..., 1], p.packed), None, False)


def sg_terminal_voltage(x: np.ndarray, i_t: np.ndarray, p: SGParams) -> np.ndarray:
    """``V_T = E'' - Z_dq I_T`` (one-axis: ``Vq = E'q - X'd Id``, ``Vd = Xq Iq``, Eq. 5)."""
    return _stator(sg_terminal_voltage_s, x, i_t, p)


def sg_outputs(x: np.ndarray, i_t: np.ndarray, p: SGParams) -> np.ndarray:
    """``y = [Pe, Qe]`` (one-axis: Eq. 6 in our sign convention), shape (..., 2)."""
    return _stator(sg_outputs_s, x, i_t, p)


def sg_derivatives(x: np.ndarray, i_t: np.ndarray, u, pm, p: SGParams) -> np.ndarray:
    """``dx/dt`` (1/s), shape of ``x``.

    Parameters
    ----------
    x : (..., n_states) in the order of :data:`SG_MODELS`.
    i_t : (..., 2) ``[Iq, Id]`` (rotor frame, machine pu, leaving the machine).
    u : (..., 1) array ``[Efd]`` (or a plain float Efd).
    pm : float or (...) mechanical power (pu).
    """
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    u = np.asarray(u, dtype=float)
    _check_x(x, p)
    n = p.n_states
    if _one(x) and _one(i_t) and u.size == 1 and np.size(pm) == 1:
        eq, w, ed, p1, p2 = (float(v) for v in _states(x.ravel()))
        iq, id_ = i_t.ravel().tolist()
        return _out(sg_derivatives_s(eq, w, ed, p1, p2, iq, id_, _flt(u), _flt(pm), p.packed)[:n],
                    x.shape[:-1], True)
    efd = u[..., 0] if u.ndim else u
    eq, w, ed, p1, p2 = _states(x)
    d = python_form(sg_derivatives_s)(eq, w, ed, p1, p2, i_t[..., 0], i_t[..., 1], efd,
                                      np.asarray(pm, dtype=float), p.packed)
    return _out(tuple(np.broadcast_to(v, eq.shape) for v in d[:n]), None, False)


def sg_initialise(v_xy, pe, qe, p: SGParams) -> SGOperatingPoint:
    """Steady state from the power-flow solution at the terminal (machine base).

    Procedure (Sauer-Pai Sec. 7.6.3): ``I = conj((Pe + j Qe)/V)`` (network phasors
    ``V = V_X + j V_Y``); the q axis lies along ``E_Q = V + (Ra + j Xq) I``, so
    ``delta = angle(E_Q)``; rotate into the rotor frame with ``[q, d] = T(delta) [X, Y]``; then
    ``E'd = (Xq - X'q) Iq``, ``psi2q = -E'd - (X'q - Xl) Iq``, ``E'q = Vq + Ra Iq + X'd Id``,
    ``psi1d = E'q - (X'd - Xl) Id``, ``Efd = E'q + (Xd - X'd) Id``, ``Pm = Pe + Ra |I|^2`` and
    ``omega = 1`` (one-axis: ``Ra = 0``, ``E_Q = V + j Xq I``, only delta, E'q, omega).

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
    c_ = p.packed
    ra = c_[S_RA]
    ic = ((pe + 1j * qe) / vc).conjugate()
    eQ = vc + (ra + 1j * c_[S_XQ]) * ic
    delta = math.atan2(eQ.imag, eQ.real)
    c, s = math.cos(delta), math.sin(delta)
    T = np.array([[c, s], [s, -c]])
    v_t = T @ v
    i_t = T @ np.array([ic.real, ic.imag])
    iq, id_ = i_t
    ed = c_[S_XQQ] * iq
    p2 = -ed - c_[S_XQL] * iq
    eq = v_t[0] + ra * iq + c_[S_XDP] * id_
    p1 = eq - c_[S_XDL] * id_
    efd = eq + c_[S_XDD] * id_
    x = np.array([delta, eq, 1.0, ed, p1, p2])[:p.n_states]
    pm = pe + ra * (iq * iq + id_ * id_)
    return SGOperatingPoint(x=x, u=np.array([efd]), i_t=i_t, v_t=v_t, pm=pm, pe=pe, qe=qe)


def sg_pm_column(p: SGParams) -> np.ndarray:
    """Column of ``dPm`` in ``d(dx)/dt``: ``[0, 0, 1/(2H), 0, ...]^T`` (n_states, 1)."""
    col = np.zeros((p.n_states, 1))
    col[2, 0] = 0.5 / p.h
    return col


def sg_small_signal(x0, i0, u0, p: SGParams) -> SmallSignalBlocks:
    """Analytic Eq. 9-10 blocks of the SG at ``(x0, I_T0)`` (seconds), ``dE'' = dV_T + Z_dq dI_T``
    with ``E''`` = :func:`sg_emf_rows` ``@ x``.

    With ``e1, e2 = E''q0, E''d0``, ``V_T0 = [Vq0, Vd0]``, ``xg = X''q - X''d``, the packed
    coefficients of :attr:`SGParams.packed` (``cd1, cd2, cq1, cq2, kd, kq, Xdl = X'd - Xl,
    Xql = X'q - Xl, Xqq = Xq - X'q`` and the inverse time constants ``a, aq, bd, bq``), and the
    state order ``[delta, E'q, omega, E'd, psi1d, psi2q]``::

        A1 rows: delta   [0, 0, OMEGA0, 0, 0, 0]
                 E'q     a [0, -1 - Xdd kd, 0, 0, Xdd kd, 0]
                 omega   -1/(2H) [0, cd1 Iq0, D, cq1 Id0, cd2 Iq0, -cq2 Id0]
                 E'd     aq [0, 0, 0, -1 - Xqq kq, 0, -Xqq kq]
                 psi1d   bd [0, 1, 0, 0, -1, 0]
                 psi2q   bq [0, 0, 0, -1, 0, -1]
        A2 rows (d/d[Iq, Id]): E'q [0, -a Xdd (1 - kd Xdl)]; omega -1/(2H) [e1 + xg Id0, e2 + xg Iq0];
                 E'd [aq Xqq (1 - kq Xql), 0]; psi1d [0, -bd Xdl]; psi2q [-bq Xql, 0]
        B  = a e_{E'q}
        C1 = [Iq0, Id0; Id0, -Iq0] @ sg_emf_rows
        C2 = [[Vq0 - Ra Iq0 + X''q Id0,  Vd0 - X''d Iq0 - Ra Id0],
              [-Vd0 - Ra Id0 - X''q Iq0, Vq0 + Ra Iq0 - X''d Id0]]
        Z_dq = sg_z_dq(p)

    The one-axis model's blocks are the first three rows and columns (its packing; Eq. 9-10 of
    the paper: ``A2[omega] = -[E'q0 + (Xq - X'd) Id0, (Xq - X'd) Iq0]/(2H)``, ``C2 = [[E'q0 +
    (Xq - X'd) Id0, (Xq - X'd) Iq0], [-2 Xq Iq0, E'q0 - 2 X'd Id0]]``). The paper's Appendix A
    (garbled) has the same A1/A2 structure with H in place of 2H and omega in rad/s; its C2's
    second row carries its opposite Q sign. ``B`` is (n, 1) for ``u = [Efd]`` (the paper pads
    U = [0, dEfd]). The mechanical-power column is :func:`sg_pm_column`; the rotor-angle
    dependence of I_T enters through the network (Eq. 14-15).
    """
    n = p.n_states
    x0 = _finite_vec("x0", x0, n)
    i0 = _finite_vec("i0", i0, 2)
    _finite_vec("u0", u0, 1)
    c = p.packed
    a, xdd, inv2h, d, xdpp, xqpp, ra = (c[S_A], c[S_XDD], c[S_INV2H], c[S_D], c[S_XDPP], c[S_XQPP], c[S_RA])
    cd1, cd2, cq1, cq2, kd, kq = c[S_CD1], c[S_CD2], c[S_CQ1], c[S_CQ2], c[S_KD], c[S_KQ]
    xdl, xql, xqq, aq, bd, bq = c[S_XDL], c[S_XQL], c[S_XQQ], c[S_AQ], c[S_BD], c[S_BQ]
    iq, id_ = i0
    x6 = np.zeros(6)
    x6[:n] = x0
    e1, e2 = sg_emf_s(x6[1], x6[3], x6[4], x6[5], c)
    vq, vd = sg_terminal_voltage_s(x6[1], x6[3], x6[4], x6[5], iq, id_, c)
    xg = xqpp - xdpp
    A1 = np.array([[0.0, 0.0, OMEGA0, 0.0, 0.0, 0.0],
                   [0.0, -a * (1.0 + xdd * kd), 0.0, 0.0, a * xdd * kd, 0.0],
                   [0.0, -cd1 * iq * inv2h, -d * inv2h, -cq1 * id_ * inv2h, -cd2 * iq * inv2h, cq2 * id_ * inv2h],
                   [0.0, 0.0, 0.0, -aq * (1.0 + xqq * kq), 0.0, -aq * xqq * kq],
                   [0.0, bd, 0.0, 0.0, -bd, 0.0],
                   [0.0, 0.0, 0.0, -bq, 0.0, -bq]])
    A2 = np.array([[0.0, 0.0],
                   [0.0, -a * xdd * (1.0 - kd * xdl)],
                   [-(e1 + xg * id_) * inv2h, -(e2 + xg * iq) * inv2h],
                   [aq * xqq * (1.0 - kq * xql), 0.0],
                   [0.0, -bd * xdl],
                   [-bq * xql, 0.0]])
    B = np.zeros((6, 1))
    B[1, 0] = a
    C1 = np.array([[iq, id_], [id_, -iq]]) @ sg_emf_rows(p)
    C2 = np.array([[vq - ra * iq + xqpp * id_, vd - xdpp * iq - ra * id_],
                   [-vd - ra * id_ - xqpp * iq, vq + ra * iq - xdpp * id_]])
    return SmallSignalBlocks(A1=A1[:n, :n].copy(), A2=A2[:n].copy(), B=B[:n].copy(), C1=C1, C2=C2, Z_dq=sg_z_dq(p))
