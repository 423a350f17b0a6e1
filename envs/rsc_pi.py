"""Rotor-side converter PI control: the paper's baseline (Sec. 3.2, Fig. 2 with PI in place of MPC).

A standard cascade in the stator-voltage-oriented frame: outer PI loops on the stator active and
reactive power give rotor-current references, inner PI loops on the rotor current give the rotor
voltage ``u = [Vqr, Vdr]`` of ``envs/dfig.py``. The paper's stator reference
``Psref = Pref - Pr`` (``Pref`` from the MPPT characteristic, ``Pr`` the rotor power measured
through a first-order filter, which also breaks the algebraic loop Pr(u)). Reactive modes:

* ``"pf"``: constant power factor, ``Qs_ref = tan(phi) Pref`` (``phi = acos(power_factor)``;
  unity by default: ``Qs_ref = 0``; the GSC runs at unity power factor, so Qs is the total Q).
* ``"voltage"``: terminal-voltage regulation with droop, ``Qs_ref = Kp_v e_v + Ki_v xi_v``,
  ``e_v = V_ref - |V| - X_droop Qs``.

Frames. ``e_p = [Vq, Vd]/|V|`` and ``e_n = [-Vd, Vq]/|V|`` in [q, d] components (the measured
terminal voltage plays the PLL). For a stiff terminal (``psi_s`` constant, Rs neglected) the
flux relations of ``envs/dfig.py`` give, with the rotor current ``i_r`` (into the rotor)::

    Ps = (Xm/Xss) |V| i_rp,     Qs = (Xm/Xss) |V| i_rn - |V|^2/Xss,     i_rp = i_r . e_p, ...
    (sigma Xrr / OMEGA0) di_r/dt = v_r - Rr i_r - j S psi_r,   sigma Xrr = Xrr - Xm^2/Xss

The slip term ``j S psi_r = S (Xrr/Xm) [E'q, E'd]`` (exact in the third-order model) is fed
forward, so the inner plant is ``1/(L s + R)`` with ``L = sigma Xrr/OMEGA0``, ``R = Rr``.

Tuning (internal-model control, Harnefors & Nee 1998; documented, not hand-picked)::

    inner:  Kp_i = alpha_i L,  Ki_i = alpha_i R            -> i_r/i_r* = alpha_i/(s + alpha_i)
    outer:  Kp_o = alpha_o/(k_o alpha_i),  Ki_o = alpha_o/k_o,  k_o = Xm |V_design|/Xss
            -> open loop alpha_o/s, P/P* = alpha_o/(s + alpha_o)
    voltage: Kp_v = 0, Ki_v = alpha_v/(X_th + X_droop)     (dV ~ X_th dQ)

Closed-loop eigenvalues of the linear cascade: ``-R/L`` (the inner PI zero cancels the plant
pole, which stays as a mode), ``-alpha_i``, ``-alpha_o``. Defaults: ``alpha_i = 100 rad/s``
(well below OMEGA0, where the third-order model's neglect of stator transients holds),
``alpha_o = alpha_i/10``, ``alpha_v = alpha_o/5``, Pr filter ``T_pr = 1/(alpha_i)``.

Fault ride-through (``envs.frt``, when the case puts it in force): the rotor-current reference
is limited to ``|i_r*| <= i_rotor_max`` (reactive part first) and the rotor voltage to
``|v_r| <= k_vr vdc``, each with conditional integration of the integrators it saturates;
with ``reactive_support`` a dip below ``v_dip`` adds ``K (v_dip - |V|) Xss/Xm`` to the reactive
rotor-current reference and holds ``xi_q``;
while the crowbar conducts the RSC is blocked (:func:`rsc_pi_blocked_s`).

State ``w = [xi_p, xi_q, xi_v, xi_ip, xi_in, pr_f]`` (six entries in every mode; xi_v is frozen in
``"pf"`` mode).

Public API
----------
``RSCPIParams``, ``rsc_pi_gains(dp, p)``, ``rsc_pi_evaluate(w, x, i_t, v_t, p_ref, v_ref, dp, p, vdc=1.0, frt=None)
-> (u, dw)``, ``rsc_pi_output(...) -> u``, ``rsc_pi_derivatives(...) -> dw``,
``rsc_pi_initialise(op, dp, p) -> RSCPIInit``.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``rsc_pi_s``, ``rsc_pi_q_reference_s``, ``rsc_pi_blocked_s``, on ``rsc_pi_pack(dp, p)`` (``R_*``
positions) and ``envs.frt.FRTParams.packed``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from envs.constants import OMEGA0
from envs.dfig import D_KFF, D_XSM, DFIGOperatingPoint, DFIGParams, _flt, _one, _out, dfig_rotor_current, dfig_rotor_current_s
from envs.errors import CaseError
from envs.frt import (F_IRLIM, F_IRMAX, F_KQ, F_QSUP, F_VDIP, F_VRLIM, FRTParams, current_limit_s,
                      rotor_voltage_limit_s)
from envs.scalar import elementwise, njit, python_form

__all__ = ["RSCPIParams", "RSCPIGains", "RSCPIInit", "rsc_pi_gains", "rsc_pi_evaluate",
           "rsc_pi_output", "rsc_pi_derivatives", "rsc_pi_initialise", "N_STATES", "rsc_pi_pack",
           "rsc_pi_s", "rsc_pi_q_reference_s", "rsc_pi_blocked_s"]

N_STATES = 6
MODES = ("pf", "voltage")


@dataclass(frozen=True)
class RSCPIParams:
    """Rotor-side PI cascade: bandwidths (the gains follow from :func:`rsc_pi_gains`)."""

    alpha_i: float = 100.0
    """Inner rotor-current loop bandwidth (rad/s)."""
    alpha_o: float = 10.0
    """Outer power loop bandwidth (rad/s): a decade below the inner loop."""
    alpha_v: float = 2.0
    """Voltage loop bandwidth (rad/s), voltage mode only."""
    mode: str = "pf"
    """Reactive mode: ``"pf"`` (constant power factor) or ``"voltage"`` (voltage regulation)."""
    power_factor: float = 1.0
    """Power factor in ``"pf"`` mode, in (0, 1]; Q has the sign of ``pf_sign``."""
    pf_sign: float = 1.0
    """+1: deliver Q (lagging); -1: absorb."""
    x_droop: float = 0.02
    """Voltage droop (pu V per pu Q), voltage mode. GE demo value 0.02."""
    x_th: float = 0.25
    """Assumed Thevenin reactance seen from the terminal (machine pu), for the voltage-loop gain
    only; *chosen* (the T1 transformer plus a stiff grid)."""
    v_design: float = 1.0
    """Terminal-voltage magnitude used in the outer-loop gain (pu)."""
    t_pr: float = 0.01
    """Time constant of the rotor-power measurement filter (s)."""

    def __post_init__(self):
        for name in ["alpha_i", "alpha_o", "alpha_v", "x_th", "v_design", "t_pr"]:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise CaseError(f"RSCPIParams.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.x_droop, (int, float)) and math.isfinite(self.x_droop) and self.x_droop >= 0):
            raise CaseError(f"RSCPIParams.x_droop must be finite and >= 0, got {self.x_droop!r}")
        if self.mode not in MODES:
            raise CaseError(f"RSCPIParams.mode must be one of {MODES}, got {self.mode!r}")
        if not (0.0 < self.power_factor <= 1.0):
            raise CaseError(f"RSCPIParams.power_factor must lie in (0, 1], got {self.power_factor!r}")
        if self.pf_sign not in (1.0, -1.0, 1, -1):
            raise CaseError(f"RSCPIParams.pf_sign must be +1 or -1, got {self.pf_sign!r}")

    @property
    def tan_phi(self) -> float:
        return self.pf_sign * math.tan(math.acos(self.power_factor))


class RSCPIGains(NamedTuple):
    kp_i: float
    ki_i: float
    kp_o: float
    ki_o: float
    kp_v: float
    ki_v: float
    l_i: float
    """Inner plant inductance sigma Xrr / OMEGA0 (pu s)."""
    r_i: float
    """Inner plant resistance Rr (pu)."""
    k_o: float
    """Outer plant gain Xm |V|/Xss."""


def rsc_pi_gains(dp: DFIGParams, p: RSCPIParams) -> RSCPIGains:
    """The IMC gains of the module docstring."""
    sig_xrr = dp.xrr - dp.xm ** 2 / dp.xss
    l_i = sig_xrr / OMEGA0
    r_i = dp.rr
    k_o = dp.xm * p.v_design / dp.xss
    return RSCPIGains(kp_i=p.alpha_i * l_i, ki_i=p.alpha_i * r_i,
                      kp_o=p.alpha_o / (k_o * p.alpha_i), ki_o=p.alpha_o / k_o,
                      kp_v=0.0, ki_v=p.alpha_v / (p.x_th + p.x_droop),
                      l_i=l_i, r_i=r_i, k_o=k_o)


R_VMODE, R_TANPHI, R_XDROOP, R_KP_I, R_KI_I, R_KP_O, R_KI_O, R_KP_V, R_KI_V, R_TPR = range(10)
"""Positions in :func:`rsc_pi_pack`."""


def rsc_pi_pack(dp: DFIGParams, p: RSCPIParams) -> np.ndarray:
    """The parameter vector of :func:`rsc_pi_s` (read-only float64, at the ``R_*`` indices):
    voltage mode (1.0) or pf mode (0.0), ``tan(phi)``, ``X_droop`` and the gains of
    :func:`rsc_pi_gains` ``Kp_i, Ki_i, Kp_o, Ki_o, Kp_v, Ki_v``, then ``T_pr``."""
    g = rsc_pi_gains(dp, p)
    v = np.array([1.0 if p.mode == "voltage" else 0.0, p.tan_phi, p.x_droop, g.kp_i, g.ki_i, g.kp_o,
                  g.ki_o, g.kp_v, g.ki_v, p.t_pr])
    v.flags.writeable = False
    return v


_PACKED: dict = {}


def _packed(dp, p):
    """``rsc_pi_pack`` memoised by object identity (cheaper than hashing two dataclasses)."""
    hit = _PACKED.get((id(dp), id(p)))
    if hit is not None and hit[0] is dp and hit[1] is p:
        return hit[2]
    if len(_PACKED) > 256:
        _PACKED.clear()
    c = rsc_pi_pack(dp, p)
    _PACKED[(id(dp), id(p))] = (dp, p, c)
    return c


@njit
def rsc_pi_q_reference_s(p_ref, v_ref, vm, qs, xi_v, voltage_mode, rc):
    """The reactive-power reference and the voltage-loop error ``(Qs_ref, e_v)``: voltage mode
    (``voltage_mode`` true) ``e_v = V_ref - |V| - X_droop Qs``, ``Qs_ref = Kp_v e_v + Ki_v xi_v``;
    else ``Qs_ref = tan(phi) Pref`` and ``e_v = 0``."""
    if voltage_mode:
        e_v = v_ref - vm - rc[R_XDROOP] * qs
        return rc[R_KP_V] * e_v + rc[R_KI_V] * xi_v, e_v
    return rc[R_TANPHI] * p_ref, 0.0 * qs


@njit
def rsc_pi_s(xi_p, xi_q, xi_v, xi_ip, xi_in, pr_f, om, eq, ed, iq, id_, vq, vd, p_ref, v_ref, vdc, dc, rc, f):
    """The cascade on scalars: ``(Vqr, Vdr, dxi_p, dxi_q, dxi_v, dxi_ip, dxi_in, dpr_f)``;
    ``dc`` = ``DFIGParams.packed``, ``rc`` = :func:`rsc_pi_pack`, ``f`` =
    ``envs.frt.FRTParams.packed`` (its rotor-current and rotor-voltage limits, at the DC
    voltage ``vdc``, pu)."""
    vm = np.sqrt(vq * vq + vd * vd)
    cq, cd = vq / vm, vd / vm            # e_p = [cq, cd], e_n = [-cd, cq]
    ps = vq * iq + vd * id_
    qs = vq * id_ - vd * iq
    ps_ref = p_ref - pr_f
    qs_ref, e_v = rsc_pi_q_reference_s(p_ref, v_ref, vm, qs, xi_v, rc[R_VMODE] != 0.0, rc)
    e_p = ps_ref - ps
    e_q = qs_ref - qs
    irp_ref = rc[R_KP_O] * e_p + rc[R_KI_O] * xi_p
    irn_ref = rc[R_KP_O] * e_q + rc[R_KI_O] * xi_q
    de_p, de_q = e_p, e_q
    if f[F_QSUP] != 0.0 and vm < f[F_VDIP]:    # dip: reactive stator current K (v_dip - |V|)
        irn_ref = irn_ref + f[F_KQ] * (f[F_VDIP] - vm) * dc[D_XSM]
        de_q = 0.0
    if f[F_IRLIM] != 0.0:     # |i_r*| <= i_rotor_max, magnetising (reactive) part first
        irp_ref, irn_ref, hp, hn = current_limit_s(irp_ref, irn_ref, f[F_IRMAX])
        if hp * e_p > 0.0:    # conditional integration
            de_p = 0.0
        if hn * e_q > 0.0:
            de_q = 0.0
    iqr, idr = dfig_rotor_current_s(eq, ed, iq, id_, dc)
    irp = iqr * cq + idr * cd
    irn = -iqr * cd + idr * cq
    kff = (1.0 - om) * dc[D_KFF]
    e_ip = irp_ref - irp
    e_in = irn_ref - irn
    vrp = rc[R_KP_I] * e_ip + rc[R_KI_I] * xi_ip
    vrn = rc[R_KP_I] * e_in + rc[R_KI_I] * xi_in
    vqr = vrp * cq - vrn * cd + kff * eq
    vdr = vrp * cd + vrn * cq + kff * ed
    de_ip, de_in = e_ip, e_in
    if f[F_VRLIM] != 0.0:     # |v_r| <= k_vr vdc; hold the inner integrator pushing outwards
        vqr_l, vdr_l, lim = rotor_voltage_limit_s(vqr, vdr, vdc, f)
        if lim != 0.0:
            if e_ip * (vqr * cq + vdr * cd) > 0.0:
                de_ip = 0.0
            if e_in * (-vqr * cd + vdr * cq) > 0.0:
                de_in = 0.0
        vqr, vdr = vqr_l, vdr_l
    pr = -(vqr * iqr + vdr * idr)
    return vqr, vdr, de_p, de_q, e_v, de_ip, de_in, (pr - pr_f) / rc[R_TPR]


@njit
def rsc_pi_blocked_s(pr_f, rc):
    """The cascade's derivatives while the RSC is blocked (the crowbar conducts, ``envs.frt``):
    every integrator held, the rotor-power filter following the converter's rotor power, 0."""
    return 0.0, 0.0, 0.0, 0.0, 0.0, -pr_f / rc[R_TPR]


_NO_FRT = FRTParams()


def rsc_pi_evaluate(w, x, i_t, v_t, p_ref, v_ref, dp: DFIGParams, p: RSCPIParams, vdc=1.0,
                    frt: FRTParams | None = None):
    """Rotor voltage and controller derivatives in one pass (:func:`rsc_pi_s`).

    Parameters
    ----------
    w : (..., 6) controller state ``[xi_p, xi_q, xi_v, xi_ip, xi_in, pr_f]``.
    x, i_t, v_t : DFIG state (..., 3), stator current (..., 2) and terminal voltage (..., 2),
        machine pu, DFIG [q, d] frame (the measurements).
    p_ref : float or (...) total power set point Pref (machine pu), e.g. ``mppt_power(omega_r)``.
    v_ref : float or (...) terminal-voltage reference (voltage mode); ignored (may be None) in
        ``"pf"`` mode.
    vdc : float or (...) DC-link voltage (pu), read by the rotor-voltage limit only.
    frt : ``envs.frt.FRTParams`` (the rotor-current and rotor-voltage limits); None: none.

    Returns
    -------
    u : (..., 2) ``[Vqr, Vdr]``; dw : (..., 6) ``dw/dt``.
    """
    rc = _packed(dp, p)
    dc = dp.packed
    f = (frt or _NO_FRT).packed
    w = np.asarray(w, dtype=float)
    x = np.asarray(x, dtype=float)
    i_t = np.asarray(i_t, dtype=float)
    v_t = np.asarray(v_t, dtype=float)
    if _one(w) and _one(x) and _one(i_t) and _one(v_t) and np.size(p_ref) == 1 and np.size(vdc) == 1:
        xi_p, xi_q, xi_v, xi_ip, xi_in, pr_f = w.ravel().tolist()
        om, eq, ed = x.ravel().tolist()
        iq, id_ = i_t.ravel().tolist()
        vq, vd = v_t.ravel().tolist()
        vr = 0.0 if (v_ref is None or p.mode == "pf") else _flt(v_ref)
        r = rsc_pi_s(xi_p, xi_q, xi_v, xi_ip, xi_in, pr_f, om, eq, ed, iq, id_, vq, vd, _flt(p_ref), vr,
                     _flt(vdc), dc, rc, f)
        lead = x.shape[:-1]
        return _out(r[:2], lead, True), _out(r[2:], lead, True)
    cols = (w[..., 0], w[..., 1], w[..., 2], w[..., 3], w[..., 4], w[..., 5], x[..., 0], x[..., 1], x[..., 2],
            i_t[..., 0], i_t[..., 1], v_t[..., 0], v_t[..., 1], np.asarray(p_ref, dtype=float),
            0.0 if p.mode == "pf" else np.asarray(v_ref, dtype=float), np.asarray(vdc, dtype=float))
    if f[F_IRLIM] != 0.0 or f[F_VRLIM] != 0.0:    # the limits branch on values: one element at a time
        r = elementwise(python_form(rsc_pi_s), *cols, const=(dc, rc, f))
    else:
        r = python_form(rsc_pi_s)(*cols, dc, rc, f)
    return _out(r[:2], None, False), _out(r[2:], None, False)


def rsc_pi_output(w, x, i_t, v_t, p_ref, v_ref, dp: DFIGParams, p: RSCPIParams, vdc=1.0, frt=None):
    """Rotor voltage ``u = [Vqr, Vdr]`` (see :func:`rsc_pi_evaluate`)."""
    return rsc_pi_evaluate(w, x, i_t, v_t, p_ref, v_ref, dp, p, vdc, frt)[0]


def rsc_pi_derivatives(w, x, i_t, v_t, p_ref, v_ref, dp: DFIGParams, p: RSCPIParams, vdc=1.0, frt=None):
    """``dw/dt`` (see :func:`rsc_pi_evaluate`)."""
    return rsc_pi_evaluate(w, x, i_t, v_t, p_ref, v_ref, dp, p, vdc, frt)[1]


class RSCPIInit(NamedTuple):
    w: np.ndarray
    """(6,) controller state consistent with the operating point."""
    p_ref: float
    """The power set point that holds it: ``Ps0 + Pr0``."""
    qs_ref: float
    """The stator reactive power reference implied (pf mode: must equal Qs0 for a steady state)."""
    v_ref: float
    """Voltage reference that holds it (voltage mode: ``|V0| + X_droop Qs0``; pf mode: ``|V0|``)."""


def rsc_pi_initialise(op: DFIGOperatingPoint, dp: DFIGParams, p: RSCPIParams) -> RSCPIInit:
    """Integrator states for a steady operating point (``envs.dfig.dfig_initialise``): all errors
    zero, outputs equal to ``op.u``.

    ``xi_p = i_rp0/Ki_o``, ``xi_q = i_rn0/Ki_o``, ``xi_v = Qs0/Ki_v`` (voltage mode, else 0),
    ``xi_ip = (v_rp0 - ff_p0)/Ki_i``, ``xi_in = (v_rn0 - ff_n0)/Ki_i``, ``pr_f = Pr0``.
    In ``"pf"`` mode the point is steady only if ``Qs0 = tan(phi) (Ps0 + Pr0)``; a mismatch raises
    ``ValueError`` (set the power-flow Q of the DFIG bus accordingly).
    """
    g = rsc_pi_gains(dp, p)
    v = np.asarray(op.v_t, float)
    vm = math.hypot(v[0], v[1])
    cq, cd = v[0] / vm, v[1] / vm
    ir = dfig_rotor_current(op.x, op.i_t, dp)
    irp = ir[0] * cq + ir[1] * cd
    irn = -ir[0] * cd + ir[1] * cq
    s = 1.0 - op.x[0]
    ff = s * dp.xrr / dp.xm * op.x[1:3]
    du = op.u - ff
    vrp = du[0] * cq + du[1] * cd
    vrn = -du[0] * cd + du[1] * cq
    p_ref = op.ps + op.pr
    if p.mode == "pf":
        qs_ref = p.tan_phi * p_ref
        if abs(qs_ref - op.qs) > 1e-9:
            raise ValueError(f"pf mode with power factor {p.power_factor}: the operating point needs "
                             f"Qs = {qs_ref:.6g}, got {op.qs:.6g}")
        xi_v, v_ref = 0.0, vm
    else:
        qs_ref = op.qs
        xi_v = op.qs / g.ki_v
        v_ref = vm + p.x_droop * op.qs
    w = np.array([irp / g.ki_o, irn / g.ki_o, xi_v, vrp / g.ki_i, vrn / g.ki_i, op.pr])
    return RSCPIInit(w=w, p_ref=p_ref, qs_ref=qs_ref, v_ref=v_ref)
