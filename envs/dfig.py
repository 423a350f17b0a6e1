"""Doubly fed induction generator: third-order model (the paper's Eq. 1-3), generator convention.

All quantities are per unit on the machine's own base (one turbine or the aggregated farm), time
in seconds, ``OMEGA0 = 2 pi 60`` rad/s (``envs/constants.py``). Frame: the synchronously rotating
network frame with theta = 0 (``envs/README.md``), components ordered ``[q, d]``.

Orders (fixed; SYS and LIN rely on them)::

    x   = [omega_r, E'q, E'd]     rotor speed (pu of synchronous), transient EMF (pu)
    u   = [Vqr, Vdr]              rotor voltage referred to the stator (pu)
    I_T = [Iqs, Ids]              stator current, positive OUT of the machine (pu, machine base)
    V_T = [Vqs, Vds]              stator terminal voltage (pu)
    y   = [Ps, Qs]                stator active / reactive power delivered to the network (pu)

Derivation (see ``envs/components.md`` section 1 for the long form)
--------------------------------------------------------------------
Complex space vectors ``f = f_d + j f_q`` (q leads d by 90 degrees), motor convention, frame at
OMEGA0, per-unit reactances ``X = OMEGA0 L``::

    v_s = Rs i_s + (1/OMEGA0) dpsi_s/dt + j psi_s        (stator transients neglected: dpsi_s/dt = 0)
    v_r = Rr i_r + (1/OMEGA0) dpsi_r/dt + j S psi_r      S = 1 - omega_r
    psi_s = Xss i_s + Xm i_r,   psi_r = Xm i_s + Xrr i_r,   Xss = Xls + Xm, Xrr = Xlr + Xm

Eliminating ``i_r`` gives ``v_s = (Rs + j X') i_s + E'`` with ``X' = Xss - Xm^2/Xrr`` and the
transient EMF ``E' = j (Xm/Xrr) psi_r`` (``E'd = -(Xm/Xrr) psi_qr``, ``E'q = (Xm/Xrr) psi_dr``).
Switching to the generator convention ``I = -i_s``::

    E' = V_T + (Rs + j X') I          ->   [E'q, E'd] = [Vq, Vd] + Z_dq [Iq, Id],
                                           Z_dq = [[Rs, X'], [-X', Rs]]                    (Eq. 2)
    dE'q/dt = -(E'q + (Xss - X') Id)/T0' - S OMEGA0 E'd + OMEGA0 (Xm/Xrr) Vdr
    dE'd/dt = -(E'd - (Xss - X') Iq)/T0' + S OMEGA0 E'q - OMEGA0 (Xm/Xrr) Vqr             (Eq. 1)
    T0' = Xrr / (OMEGA0 Rr)

The paper's Eq. 1 is this in per-unit time (divide by OMEGA0) with its stator current in the
motor convention (the sign of the ``Iqs``/``Ids`` terms); its Appendix-A A1 rows 2-3 agree with
the slip-coupling signs above. Swing equation, single mass (generator + turbine inertia)::

    2 H domega_r/dt = Tm - Te - F omega_r,    Te = E'q Iq + E'd Id                         (Eq. 1)

(``Te`` is the braking air-gap torque = air-gap power at synchronous speed; the paper's
``Te - Tm`` ordering and ``omega0/H`` factor are its rad/s, motor-sign form.) Stator powers
(generator convention, phasor ``V = Vq - j Vd``, ``S = V I*``)::

    Ps = Vq Iq + Vd Id,   Qs = Vq Id - Vd Iq                                              (Eq. 3)

(the paper prints ``Qs = Vd Iq - Vq Id``: the opposite reactive sign; with ours an
over-excited machine delivers Q > 0, as for the SG.) Rotor current (motor convention, into the
rotor) from the flux relations: ``i_r = (psi_r - Xm i_s)/Xrr`` with ``psi_r = -j (Xrr/Xm) E'``::

    iqr = -E'd/Xm + (Xm/Xrr) Iq,    idr = E'q/Xm + (Xm/Xrr) Id
    Pr  = -(Vqr iqr + Vdr idr)        rotor power delivered to the rotor-side converter

Steady-state balance (tested): ``Ps + Pr = Tm omega_r - F omega_r^2 - Rs |I|^2 - Rr |i_r|^2``.

Public API
----------
``DFIGParams`` (frozen dataclass), ``dfig_emf(x, p)``, ``dfig_z_dq(p)``,
``dfig_derivatives(x, i_t, u, tm, p)``, ``dfig_terminal_voltage(x, i_t, p)``,
``dfig_outputs(x, i_t, p)``, ``stator_power(v_t, i_t)``, ``dfig_rotor_current(x, i_t, p)``,
``dfig_rotor_power(x, i_t, u, p)``, ``dfig_electrical_torque(x, i_t)``,
``dfig_initialise(v_qd, ps, qs, omega_r, p)``,
``dfig_initialise_total(v_qd, p_total, qs, omega_r, p)``, ``dfig_losses(op)``,
``dfig_small_signal(x0, i0, u0, p)``, ``dfig_torque_column(p)``. Every array argument may carry leading batch dimensions
(``x (..., 3)``, ``i_t (..., 2)``, ``u (..., 2)``), except the initialisation and small-signal
functions, which are per machine.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``dfig_terminal_voltage_s``, ``stator_power_s``, ``dfig_outputs_s``, ``dfig_derivatives_s``,
``dfig_rotor_current_s``, ``dfig_rotor_power_s``, on ``DFIGParams.packed`` (``D_*`` positions).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from envs.constants import OMEGA0
from envs.errors import CaseError
from envs.scalar import njit, python_form

__all__ = [
    "DFIGParams", "DFIGOperatingPoint", "SmallSignalBlocks",
    "dfig_emf", "dfig_z_dq", "dfig_derivatives", "dfig_terminal_voltage", "dfig_outputs",
    "stator_power", "dfig_rotor_current", "dfig_rotor_power", "dfig_electrical_torque",
    "dfig_initialise", "dfig_initialise_total", "dfig_losses", "dfig_small_signal",
    "dfig_torque_column",
           "dfig_terminal_voltage_s", "stator_power_s", "dfig_outputs_s", "dfig_derivatives_s", "dfig_rotor_current_s", "dfig_rotor_power_s"]


def _check_positive(obj, names, allow_zero=False):
    for name in names:
        v = getattr(obj, name)
        if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(float(v)):
            raise CaseError(f"{type(obj).__name__}.{name} must be a finite number, got {v!r}")
        if (v < 0.0) if allow_zero else (v <= 0.0):
            bound = ">= 0" if allow_zero else "> 0"
            raise CaseError(f"{type(obj).__name__}.{name} must be {bound}, got {v!r}")


@dataclass(frozen=True)
class DFIGParams:
    """Parameters of one DFIG (or an aggregated farm of identical turbines), machine base.

    Defaults: GE 1.5 MW turbine as in the MATLAB ``power_wind_dfig`` demo
    (``reference-data.md`` section 3); pu on ``s_rated_mva`` at 575 V, 60 Hz.
    """

    rs: float = 0.023
    """Stator resistance Rs (pu). GE 1.5 MW demo."""
    xls: float = 0.18
    """Stator leakage reactance Xls = OMEGA0 Lls (pu). GE demo (Lls 0.18 pu)."""
    rr: float = 0.016
    """Rotor resistance Rr' referred to the stator (pu). GE demo."""
    xlr: float = 0.16
    """Rotor leakage reactance Xlr' (pu). GE demo (Llr' 0.16 pu)."""
    xm: float = 2.9
    """Magnetising reactance Xm (pu). GE demo (Lm 2.9 pu)."""
    h: float = 0.685 + 4.32
    """Inertia constant H of generator + turbine, single-mass drive train (s, machine base).
    GE demo: generator 0.685 s, turbine 4.32 s, added as given. If the demo's turbine H is on the
    1.5 MW mechanical base (its shaft data are in "pu of nominal mechanical torque"), the
    machine-base sum would be 0.685 + 0.9 * 4.32 = 4.573 s (9 % lower); *unverified*."""
    f: float = 0.01
    """Friction coefficient F, friction torque F omega_r (pu torque / pu speed). GE demo,
    *unverified*."""
    s_rated_mva: float = 1.5 / 0.9
    """Rating of one turbine's generator (MVA). GE demo: 1.5 MW at 0.9 power factor."""
    n_turbines: int = 1
    """Number of identical turbines aggregated into this machine (the per-unit model is the same;
    only the base ``s_mva = n_turbines * s_rated_mva`` scales)."""
    v_rated_kv: float = 0.575
    """Rated stator line voltage (kV). GE demo."""

    def __post_init__(self):
        _check_positive(self, ["xls", "xlr", "xm", "h", "s_rated_mva", "v_rated_kv"])
        _check_positive(self, ["rs", "f"], allow_zero=True)
        _check_positive(self, ["rr"])
        if not isinstance(self.n_turbines, (int, np.integer)) or self.n_turbines < 1:
            raise CaseError(f"DFIGParams.n_turbines must be an integer >= 1, got {self.n_turbines!r}")

    @cached_property
    def xss(self) -> float:
        """Stator self reactance Xss = Xls + Xm (pu)."""
        return self.xls + self.xm

    @cached_property
    def xrr(self) -> float:
        """Rotor self reactance Xrr = Xlr + Xm (pu)."""
        return self.xlr + self.xm

    @cached_property
    def xp(self) -> float:
        """Transient reactance X' = Xss - Xm^2/Xrr (pu)."""
        return self.xss - self.xm ** 2 / self.xrr

    @cached_property
    def t0p(self) -> float:
        """Rotor open-circuit transient time constant T0' = Xrr/(OMEGA0 Rr) (s)."""
        return self.xrr / (OMEGA0 * self.rr)

    @cached_property
    def s_mva(self) -> float:
        """Machine base (MVA) = n_turbines * s_rated_mva."""
        return self.n_turbines * self.s_rated_mva

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64), entries at the
        module's ``D_*`` indices: ``1/T0'``, ``Xss - X'``, ``OMEGA0 Xm/Xrr``, ``1/(2H)``, ``F``,
        ``Rs``, ``X'``, ``Xm``, ``Xm/Xrr``, ``Xrr/Xm``, ``Xss/Xm``."""
        v = np.array([1.0 / self.t0p, self.xss - self.xp, OMEGA0 * self.xm / self.xrr, 0.5 / self.h,
                      self.f, self.rs, self.xp, self.xm, self.xm / self.xrr, self.xrr / self.xm, self.xss / self.xm])
        v.flags.writeable = False
        return v


D_A, D_XD, D_K, D_INV2H, D_F, D_RS, D_XP, D_XM, D_G, D_KFF, D_XSM = range(11)
"""Positions in :attr:`DFIGParams.packed`."""


class DFIGOperatingPoint(NamedTuple):
    """A steady operating point of one DFIG (machine base, [q, d] order)."""

    x: np.ndarray
    """(3,) state [omega_r, E'q, E'd]."""
    u: np.ndarray
    """(2,) rotor voltage [Vqr, Vdr]."""
    i_t: np.ndarray
    """(2,) stator current [Iqs, Ids], generator convention."""
    v_t: np.ndarray
    """(2,) terminal voltage [Vqs, Vds]."""
    tm: float
    """Mechanical torque Tm (pu) that holds the speed constant."""
    ps: float
    """Stator active power (pu)."""
    qs: float
    """Stator reactive power (pu)."""
    pr: float
    """Rotor power delivered to the rotor-side converter (pu)."""


class SmallSignalBlocks(NamedTuple):
    """The machine's Eq. 9-10 blocks: ``dx' = A1 dx + A2 dI_T + B du``, ``dy = C1 dx + C2 dI_T``,
    ``dE' = dV_T + Z_dq dI_T``."""

    A1: np.ndarray
    A2: np.ndarray
    B: np.ndarray
    C1: np.ndarray
    C2: np.ndarray
    Z_dq: np.ndarray


def dfig_z_dq(p: DFIGParams) -> np.ndarray:
    """Stator impedance in the generator convention, ``Z_dq = [[Rs, X'], [-X', Rs]]`` (machine pu)."""
    return np.array([[p.rs, p.xp], [-p.xp, p.rs]])


def dfig_emf(x: np.ndarray, p: DFIGParams | None = None) -> np.ndarray:
    """The EMF behind Z_dq, ``[E'q, E'd] = x[..., 1:3]`` (a view; ``p`` unused, kept for symmetry)."""
    return np.asarray(x)[..., 1:3]


# Array front ends. Every equation is one compiled scalar function (``*_s``, ``envs.scalar``); a
# single machine (one leading element) calls it on floats, a batch applies its plain-Python form
# to the columns (the equations have no branch).
def _one(a: np.ndarray) -> bool:
    return a.ndim == 0 or a.size == a.shape[-1]


def _flt(v) -> float:
    return v if isinstance(v, float) else float(np.asarray(v, dtype=float).ravel()[0])


def _out(vals, lead_shape, single):
    """Pack the core's results: a tuple -> (..., k) array; a single value -> (...) array/scalar."""
    if single:
        if isinstance(vals, tuple):
            return np.array(vals).reshape(tuple(lead_shape) + (len(vals),))
        return np.float64(vals) if len(lead_shape) == 0 else np.full(lead_shape, vals)
    return np.stack(vals, axis=-1) if isinstance(vals, tuple) else vals


@njit
def dfig_terminal_voltage_s(eq, ed, iq, id_, c):
    """Eq. 2 on scalars: ``(Vq, Vd) = E' - Z_dq I_T``; ``c`` = :attr:`DFIGParams.packed`."""
    return (eq - c[D_RS] * iq - c[D_XP] * id_, ed + c[D_XP] * iq - c[D_RS] * id_)


def dfig_terminal_voltage(x: np.ndarray, i_t: np.ndarray, p: DFIGParams) -> np.ndarray:
    """Stator voltage ``V_T = E' - Z_dq I_T`` (Eq. 2), shape (..., 2)."""
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    if _one(x) and _one(i_t):
        _, eq, ed = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        return _out(dfig_terminal_voltage_s(eq, ed, iq, id_, p.packed), x.shape[:-1], True)
    return _out(python_form(dfig_terminal_voltage_s)(x[..., 1], x[..., 2], i_t[..., 0], i_t[..., 1], p.packed),
                None, False)


@njit
def stator_power_s(vq, vd, iq, id_):
    """Eq. 3 on scalars: ``(P, Q) = (Vq Iq + Vd Id, Vq Id - Vd Iq)``."""
    return (vq * iq + vd * id_, vq * id_ - vd * iq)


def stator_power(v_t: np.ndarray, i_t: np.ndarray) -> np.ndarray:
    """``[P, Q] = [Vq Iq + Vd Id, Vq Id - Vd Iq]`` (Eq. 3, generator convention), shape (..., 2).

    Valid for any machine or converter terminal in a [q, d] frame.
    """
    v_t = np.asarray(v_t, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    if _one(v_t) and _one(i_t):
        vq, vd = v_t.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        return _out(stator_power_s(vq, vd, iq, id_), v_t.shape[:-1], True)
    return _out(python_form(stator_power_s)(v_t[..., 0], v_t[..., 1], i_t[..., 0], i_t[..., 1]), None, False)


@njit
def dfig_outputs_s(eq, ed, iq, id_, c):
    """:func:`dfig_outputs` on scalars."""
    i2 = iq * iq + id_ * id_
    return (eq * iq + ed * id_ - c[D_RS] * i2, eq * id_ - ed * iq - c[D_XP] * i2)


def dfig_outputs(x: np.ndarray, i_t: np.ndarray, p: DFIGParams) -> np.ndarray:
    """``y = [Ps, Qs]`` with ``V_T`` eliminated through Eq. 2::

        Ps = E'q Iq + E'd Id - Rs (Iq^2 + Id^2)
        Qs = E'q Id - E'd Iq - X' (Iq^2 + Id^2)
    """
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    if _one(x) and _one(i_t):
        _, eq, ed = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        return _out(dfig_outputs_s(eq, ed, iq, id_, p.packed), x.shape[:-1], True)
    return _out(python_form(dfig_outputs_s)(x[..., 1], x[..., 2], i_t[..., 0], i_t[..., 1], p.packed), None, False)


def dfig_electrical_torque(x: np.ndarray, i_t: np.ndarray) -> np.ndarray:
    """Braking electromagnetic torque ``Te = E'q Iq + E'd Id`` (pu), shape (...)."""
    x = np.asarray(x)
    i_t = np.asarray(i_t)
    return x[..., 1] * i_t[..., 0] + x[..., 2] * i_t[..., 1]


@njit
def dfig_derivatives_s(w, eq, ed, iq, id_, vqr, vdr, tm, c):
    """Eq. 1 on scalars: ``(domega_r/dt, dE'q/dt, dE'd/dt)``; ``c`` = :attr:`DFIGParams.packed`."""
    a = c[D_A]
    xd = c[D_XD]
    k = c[D_K]
    s0 = (1.0 - w) * OMEGA0
    return ((tm - eq * iq - ed * id_ - c[D_F] * w) * c[D_INV2H],
            -a * (eq + xd * id_) - s0 * ed + k * vdr,
            -a * (ed - xd * iq) + s0 * eq - k * vqr)


def dfig_derivatives(x: np.ndarray, i_t: np.ndarray, u: np.ndarray, tm, p: DFIGParams) -> np.ndarray:
    """State derivatives ``dx/dt`` in 1/s (Eq. 1 in seconds, generator convention).

    Parameters
    ----------
    x : (..., 3) array, ``[omega_r, E'q, E'd]``.
    i_t : (..., 2) array, stator current ``[Iqs, Ids]`` leaving the machine (machine pu).
    u : (..., 2) array, rotor voltage ``[Vqr, Vdr]`` (pu).
    tm : float or (...) array, mechanical (driving) torque on the shaft (pu).
    p : DFIGParams.

    Returns
    -------
    (..., 3) array ``[domega_r/dt, dE'q/dt, dE'd/dt]``.
    """
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    u = np.asarray(u, dtype=float)
    if _one(x) and _one(i_t) and _one(u) and np.size(tm) == 1:
        w, eq, ed = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        vqr, vdr = u.ravel().tolist()
        return _out(dfig_derivatives_s(w, eq, ed, iq, id_, vqr, vdr, _flt(tm), p.packed), x.shape[:-1], True)
    return _out(python_form(dfig_derivatives_s)(x[..., 0], x[..., 1], x[..., 2], i_t[..., 0], i_t[..., 1],
                                                u[..., 0], u[..., 1], np.asarray(tm, dtype=float), p.packed),
                None, False)


@njit
def dfig_rotor_current_s(eq, ed, iq, id_, c):
    """:func:`dfig_rotor_current` on scalars: ``(iqr, idr)``."""
    return (-ed / c[D_XM] + c[D_G] * iq, eq / c[D_XM] + c[D_G] * id_)


def dfig_rotor_current(x: np.ndarray, i_t: np.ndarray, p: DFIGParams) -> np.ndarray:
    """Rotor current ``[iqr, idr]`` (pu, referred to the stator, motor convention: into the rotor).

    ``iqr = -E'd/Xm + (Xm/Xrr) Iq``, ``idr = E'q/Xm + (Xm/Xrr) Id`` (from the flux relations).
    """
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    if _one(x) and _one(i_t):
        _, eq, ed = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        return _out(dfig_rotor_current_s(eq, ed, iq, id_, p.packed), x.shape[:-1], True)
    return _out(python_form(dfig_rotor_current_s)(x[..., 1], x[..., 2], i_t[..., 0], i_t[..., 1], p.packed),
                None, False)


@njit
def dfig_rotor_power_s(eq, ed, iq, id_, vqr, vdr, c):
    """:func:`dfig_rotor_power` on scalars."""
    iqr, idr = dfig_rotor_current_s(eq, ed, iq, id_, c)
    return -(vqr * iqr + vdr * idr)


def dfig_rotor_power(x: np.ndarray, i_t: np.ndarray, u: np.ndarray, p: DFIGParams) -> np.ndarray:
    """Rotor power delivered by the rotor to the rotor-side converter,
    ``Pr = -(Vqr iqr + Vdr idr)`` (pu). Negative when sub-synchronous (the rotor absorbs)."""
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    u = np.asarray(u, dtype=float)
    if _one(x) and _one(i_t) and _one(u):
        _, eq, ed = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        vqr, vdr = u.ravel().tolist()
        return _out(dfig_rotor_power_s(eq, ed, iq, id_, vqr, vdr, p.packed), x.shape[:-1], True)
    ir = python_form(dfig_rotor_current_s)(x[..., 1], x[..., 2], i_t[..., 0], i_t[..., 1], p.packed)
    return -(u[..., 0] * ir[0] + u[..., 1] * ir[1])


def _finite_vec(name, v, n):
    a = np.asarray(v, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a}")
    return a


def _finite_scalar(name, v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return f


def dfig_initialise(v_qd, ps, qs, omega_r, p: DFIGParams) -> DFIGOperatingPoint:
    """Steady state from the terminal voltage, the stator powers and the rotor speed.

    Procedure (closed form): ``I_T`` from ``[Ps, Qs] = [[Vq, Vd], [-Vd, Vq]] I_T``;
    ``E' = V_T + Z_dq I_T``; the rotor voltages that make ``dE'/dt = 0``::

        Vdr = ((E'q + (Xss - X') Id)/T0' + S OMEGA0 E'd) / (OMEGA0 Xm/Xrr)
        Vqr = (-(E'd - (Xss - X') Iq)/T0' + S OMEGA0 E'q) / (OMEGA0 Xm/Xrr)

    and ``Tm = Te + F omega_r`` (``domega_r/dt = 0``).

    Parameters
    ----------
    v_qd : (2,) terminal voltage ``[Vq, Vd]`` in the DFIG frame (``Vq = V_X``, ``Vd = -V_Y``).
    ps, qs : stator active and reactive power delivered (machine pu).
    omega_r : rotor speed (pu), slip ``S = 1 - omega_r``.
    p : DFIGParams.
    """
    v = _finite_vec("v_qd", v_qd, 2)
    ps = _finite_scalar("ps", ps)
    qs = _finite_scalar("qs", qs)
    w = _finite_scalar("omega_r", omega_r)
    v2 = v[0] ** 2 + v[1] ** 2
    if v2 < 1e-12:
        raise ValueError(f"terminal voltage must be non-zero to initialise a DFIG, got {v}")
    if w <= 0.0:
        raise ValueError(f"omega_r must be > 0, got {w}")
    iq = (v[0] * ps - v[1] * qs) / v2
    id_ = (v[1] * ps + v[0] * qs) / v2
    i_t = np.array([iq, id_])
    e = v + dfig_z_dq(p) @ i_t
    c = p.packed
    a, xd, k, f = c[D_A], c[D_XD], c[D_K], c[D_F]
    s0 = (1.0 - w) * OMEGA0
    vdr = (a * (e[0] + xd * id_) + s0 * e[1]) / k
    vqr = (-a * (e[1] - xd * iq) + s0 * e[0]) / k
    x = np.array([w, e[0], e[1]])
    u = np.array([vqr, vdr])
    te = float(dfig_electrical_torque(x, i_t))
    tm = te + f * w
    pr = float(dfig_rotor_power(x, i_t, u, p))
    return DFIGOperatingPoint(x=x, u=u, i_t=i_t, v_t=v.copy(), tm=tm, ps=ps, qs=qs, pr=pr)


def dfig_initialise_total(v_qd, p_total, qs, omega_r, p: DFIGParams, tol: float = 1e-12,
                          max_iter: int = 50) -> DFIGOperatingPoint:
    """Steady state given the TOTAL active power ``Ps + Pr`` (what a power flow sees at the bus when
    the grid-side converter passes the rotor power through losslessly, ``Pc = Pr``).

    Solves ``Ps + Pr(Ps) = p_total`` for Ps by the secant method, starting from
    ``Ps = p_total/(1 - S)`` (since ``Pr ~ -S Ps``). Raises ``PowerFlowError`` if it does not
    converge in ``max_iter`` iterations.
    """
    from envs.errors import PowerFlowError

    pt = _finite_scalar("p_total", p_total)
    w = _finite_scalar("omega_r", omega_r)

    def resid(ps):
        op = dfig_initialise(v_qd, ps, qs, w, p)
        return op.ps + op.pr - pt, op

    x0 = pt / max(w, 1e-3)
    x1 = x0 * 1.01 + 1e-3
    r0, _ = resid(x0)
    for it in range(max_iter):
        r1, op = resid(x1)
        if abs(r1) < tol:
            return op
        if r1 == r0:
            break
        x0, x1, r0 = x1, x1 - r1 * (x1 - x0) / (r1 - r0), r1
    raise PowerFlowError(f"dfig_initialise_total: Ps + Pr = {pt} not met after {max_iter} secant "
                         f"iterations (last residual {r1:.3e})")


def dfig_losses(op: DFIGOperatingPoint) -> float:
    """Steady-state losses the turbine must cover beyond the electrical output,
    ``Tm omega_r - (Ps + Pr) = F omega_r^2 + Rs |I|^2 + Rr |i_r|^2`` (machine pu; Section 1.4 of
    ``envs/components.md``). Pass it as ``p_loss`` to the MPPT inverses of ``envs.turbine``."""
    return float(op.tm * op.x[0] - op.ps - op.pr)


def dfig_torque_column(p: DFIGParams) -> np.ndarray:
    """The disturbance column of Eq. 9 for the mechanical torque: ``d(dx)/dt += E dTm``,
    ``E = [1/(2H), 0, 0]^T`` (3, 1). (The paper's ``dt_i = [dTm omega0/H, 0, 0]^T`` in rad/s.)"""
    return np.array([[0.5 / p.h], [0.0], [0.0]])


def dfig_small_signal(x0, i0, u0, p: DFIGParams) -> SmallSignalBlocks:
    """Analytic Eq. 9-10 blocks of the DFIG at ``(x0, I_T0, u0)`` (generator convention, seconds).

    With ``a = 1/T0'``, ``Xd = Xss - X'``, ``k = OMEGA0 Xm/Xrr``, ``S0 = 1 - omega_r0``::

        A1 = [[-F/(2H),      -Iq0/(2H),   -Id0/(2H)],
              [ OMEGA0 E'd0, -a,          -S0 OMEGA0],
              [-OMEGA0 E'q0,  S0 OMEGA0,  -a        ]]
        A2 = [[-E'q0/(2H), -E'd0/(2H)],
              [ 0,          -a Xd    ],
              [ a Xd,        0       ]]
        B  = [[0, 0], [0, k], [-k, 0]]
        C1 = [[0, Iq0, Id0], [0, Id0, -Iq0]]
        C2 = [[E'q0 - 2 Rs Iq0,  E'd0 - 2 Rs Id0],
              [-E'd0 - 2 X' Iq0, E'q0 - 2 X' Id0]]
        Z_dq = [[Rs, X'], [-X', Rs]]

    (``C1, C2`` differentiate ``dfig_outputs``, i.e. ``y`` with ``V_T`` eliminated by Eq. 10.)
    Compared with the paper's Appendix A: A1 here is in seconds (the paper's rows 2-3 omit
    OMEGA0 and its row 1 is in rad/s), A2 and C2 differ in the sign of the current (the paper's
    motor convention) and in Q's sign (see the module docstring). ``u0`` does not enter (the model
    is affine in u); it is accepted so every machine has the same signature.
    The mechanical-torque column is :func:`dfig_torque_column`.
    """
    x0 = _finite_vec("x0", x0, 3)
    i0 = _finite_vec("i0", i0, 2)
    _finite_vec("u0", u0, 2)
    c = p.packed
    a, xd, k, inv2h, f, rs, xp = (c[D_A], c[D_XD], c[D_K], c[D_INV2H], c[D_F], c[D_RS], c[D_XP])
    w, eq, ed = x0
    iq, id_ = i0
    s0 = (1.0 - w) * OMEGA0
    A1 = np.array([[-f * inv2h, -iq * inv2h, -id_ * inv2h],
                   [OMEGA0 * ed, -a, -s0],
                   [-OMEGA0 * eq, s0, -a]])
    A2 = np.array([[-eq * inv2h, -ed * inv2h],
                   [0.0, -a * xd],
                   [a * xd, 0.0]])
    B = np.array([[0.0, 0.0], [0.0, k], [-k, 0.0]])
    C1 = np.array([[0.0, iq, id_], [0.0, id_, -iq]])
    C2 = np.array([[eq - 2 * rs * iq, ed - 2 * rs * id_],
                   [-ed - 2 * xp * iq, eq - 2 * xp * id_]])
    return SmallSignalBlocks(A1=A1, A2=A2, B=B, C1=C1, C2=C2, Z_dq=dfig_z_dq(p))
