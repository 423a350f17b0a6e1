"""Fault ride-through of a DFIG: crowbar, DC chopper, converter current limits and the rotor
voltage limited by the DC-link voltage.

Per unit on the DFIG machine base (one turbine or the aggregated farm; ``envs/dfig.py``), DC
voltage in pu of ``vdc_nom``, rotor quantities referred to the stator, [q, d] frame, time in
seconds. Values and sources: ``envs/components.md`` section 9.

Parts (each switched by its own flag; :attr:`FRTParams.enabled` switches the whole set; all off
by default, so a case without an ``frt`` block is the plant without fault ride-through)::

    crowbar   rotor shorted through R_cb while it conducts:  v_r = -R_cb i_r  (motor convention,
              i_r into the rotor; the RSC is blocked: no rotor power reaches the DC link, the
              DFIG runs as a cage machine with rotor resistance Rr + R_cb).
              Fires when |i_r| > i_cb_on or vdc > vdc_cb_on; releases once it has conducted for
              t_cb_hold and |i_r| < i_cb_off and vdc < vdc_cb_on.
              Power into the resistor: P_cb = R_cb |i_r|^2.
    chopper   braking resistor across the DC link, P_ch = g_ch vdc^2 (g_ch = p_chopper, the
              power taken at nominal Vdc); on above vdc_ch_on, off below vdc_ch_off (hysteresis).
    RSC limit the rotor-side PI's rotor-current reference limited to |i_r*| <= i_rotor_max,
              reactive (magnetising) component first; conditional integration of its outer
              integrators (``envs.rsc_pi``). An external (MPC) action sets the rotor voltage, not
              the current: in the third-order model i_r follows from E' and the network, so no
              voltage clip can bound it at once; the crowbar is what protects the RSC then.
    GSC limit the grid-side current reference limited to |i_g*| <= i_gsc_max, reactive current
              first; conditional integration of the DC-voltage PI (``envs.converter``).
    Q support (beyond the paper; off unless ``reactive_support``) during a dip |V| < v_dip the
              rotor-side PI adds the reactive stator current K (v_dip - |V|) to its reference
              (as rotor current, times Xss/Xm) and holds its reactive-power integrator.
    Vr limit  |v_r| <= k_vr vdc (modulation index: the RSC's phase peak is at most
              m_max Vdc/2, i.e. a line-to-line rms of sqrt(3/8) m_max Vdc, referred to the
              stator by Ns/Nr and to the stator voltage base), applied to the PI's output (with
              conditional integration of its inner integrators) and to an external action alike,
              by scaling the vector: :func:`rotor_voltage_limit_s`.

The crowbar and chopper have discrete states, kept in the plant state vector (block
``<gen>/frt``: ``cb_on`` (0/1), ``cb_time`` (s conducted), ``ch_on`` (0/1)). Their switching is
decided at the start of every integration step of ``envs.plant_kernel.plant_advance`` (from the
state and the network solution at that instant, :func:`frt_switch_s`) and held over the step;
within the step the right-hand side has ``d cb_on/dt = d ch_on/dt = 0`` and
``d cb_time/dt = cb_on``. So the switching instants lie on the step grid (an error of at most one
RK4 step, 2 ms by default) and a run does not depend on the stage at which a threshold is
crossed. ``Plant.rhs`` (and everything built on it: the linearisation, ``envs.simulate``) holds
the switches as they are in the state it is given.

Public API
----------
``FRTParams`` (frozen dataclass; ``packed`` at the ``F_*`` positions), ``N_STATES``,
``crowbar_power(i_r, p)``, ``chopper_power(vdc, p)``, ``rotor_voltage_max(vdc, p)``.
Compiled scalar equations (``envs.scalar``; ``envs.plant_kernel``, ``envs.rsc_pi`` and
``envs.converter`` call them): ``crowbar_voltage_s``, ``crowbar_power_s``, ``chopper_power_s``,
``rotor_voltage_limit_s``, ``current_limit_s``, ``frt_switch_s``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from envs.errors import CaseError
from envs.scalar import njit, python_form

__all__ = ["FRTParams", "N_STATES", "STATE_NAMES", "crowbar_power", "chopper_power", "rotor_voltage_max",
           "crowbar_voltage_s", "crowbar_power_s", "chopper_power_s", "rotor_voltage_limit_s",
           "current_limit_s", "frt_switch_s"]

N_STATES = 3
STATE_NAMES = ("cb_on", "cb_time", "ch_on")
"""The discrete states of the ``<gen>/frt`` block (present when the crowbar or the chopper is on)."""


@dataclass(frozen=True)
class FRTParams:
    """Fault ride-through of one DFIG (or an aggregated farm): switches and parameters."""

    enabled: bool = False
    """Master switch: False (default) switches every part off, whatever the flags below."""
    crowbar: bool = True
    """Crowbar (with ``enabled``)."""
    chopper: bool = True
    """DC chopper (with ``enabled``)."""
    rotor_current_limit: bool = True
    """Limit of the rotor-side PI's rotor-current reference, with anti-windup (with ``enabled``)."""
    gsc_current_limit: bool = True
    """Limit of the grid-side current reference, with anti-windup of the DC-voltage PI."""
    rotor_voltage_limit: bool = True
    """Rotor voltage limited by the DC-link voltage (modulation index), PI and external action."""
    reactive_support: bool = False
    """Reactive-current support of the rotor-side PI during a voltage dip (beyond the paper; off
    unless set, also with ``enabled``)."""
    r_crowbar: float = 0.2
    """Crowbar resistance (pu, machine base, stator referred): 12.5 Rr, inside the 10-50 Rr of the
    DFIG literature; R_cb |i_r| at the trigger current (0.4 pu) stays below the rotor voltage the
    RSC can hold at nominal Vdc (:attr:`k_vr` = 0.48 pu)."""
    i_crowbar_on: float = 2.0
    """Rotor over-current trigger (pu); literature 1.5-2 pu."""
    vdc_crowbar_on: float = 1.2
    """DC over-voltage trigger (pu of vdc_nom); literature 1.1-1.2 pu, above the chopper's on level."""
    t_crowbar_hold: float = 0.06
    """Minimum conduction time (s); literature 50-120 ms (IEC 61400-27-1 type 3B: crowbar duration)."""
    i_crowbar_off: float = 1.0
    """Release level of the rotor current (pu) once the hold time is over."""
    p_chopper: float = 0.5
    """Chopper power at nominal Vdc (pu of the machine rating): the converter rating."""
    vdc_chopper_on: float = 1.1
    """Chopper on above this DC voltage (pu)."""
    vdc_chopper_off: float = 1.05
    """Chopper off below this DC voltage (pu)."""
    i_rotor_max: float = 1.5
    """Rotor-current limit of the RSC (pu, stator referred); literature 1.1-1.5 pu of the rating."""
    i_gsc_max: float = 0.5
    """Current limit of the GSC (pu of the machine rating): the converter rating."""
    modulation_max: float = 2.0 / math.sqrt(3.0)
    """Largest modulation index m (phase peak / (Vdc/2)) of the RSC: space-vector PWM, linear range."""
    turns_ratio: float = 1.0 / 0.34
    """Rotor-to-stator turns ratio Nr/Ns (the 2 MW DFIG of Abad et al. 2011: Ns/Nr = 0.34)."""
    vdc_nom: float = 1150.0
    """Nominal DC voltage (V) (``ConverterParams.vdc_nom``, GE demo)."""
    v_stator_kv: float = 0.575
    """Rated stator line voltage (kV), the base of the referred rotor voltage (GE demo)."""
    k_reactive: float = 2.0
    """Reactive-current support gain K: extra reactive stator current ``K (v_dip - |V|)`` (pu per
    pu of voltage); grid codes ask K >= 2 (e.g. the German VDE-AR-N 4120 / former E.ON code)."""
    v_dip: float = 0.9
    """Voltage below which the support acts (pu): the grid codes' 10 % dead band."""

    def __post_init__(self):
        for name in ("enabled", "crowbar", "chopper", "rotor_current_limit", "gsc_current_limit",
                     "rotor_voltage_limit", "reactive_support"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise CaseError(f"FRTParams.{name} must be true or false, got {getattr(self, name)!r}")
        for name in ("r_crowbar", "i_crowbar_on", "vdc_crowbar_on", "i_crowbar_off", "p_chopper",
                     "vdc_chopper_on", "vdc_chopper_off", "i_rotor_max", "i_gsc_max", "modulation_max",
                     "turns_ratio", "vdc_nom", "v_stator_kv", "k_reactive", "v_dip"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(v)) or v <= 0:
                raise CaseError(f"FRTParams.{name} must be a finite number > 0, got {v!r}")
        v = self.t_crowbar_hold
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise CaseError(f"FRTParams.t_crowbar_hold must be a finite number >= 0, got {v!r}")
        if self.vdc_chopper_off >= self.vdc_chopper_on:
            raise CaseError(f"FRTParams: vdc_chopper_off ({self.vdc_chopper_off}) must be below "
                            f"vdc_chopper_on ({self.vdc_chopper_on}) (hysteresis)")
        if self.i_crowbar_off >= self.i_crowbar_on:
            raise CaseError(f"FRTParams: i_crowbar_off ({self.i_crowbar_off}) must be below "
                            f"i_crowbar_on ({self.i_crowbar_on})")

    def on(self, part: str) -> bool:
        """Whether ``part`` (``"crowbar"``, ``"chopper"``, ``"rotor_current_limit"``,
        ``"gsc_current_limit"``, ``"rotor_voltage_limit"``, ``"reactive_support"``) is in force."""
        return bool(self.enabled and getattr(self, part))

    @property
    def has_states(self) -> bool:
        """Whether the unit carries the ``frt`` state block (crowbar or chopper in force)."""
        return self.on("crowbar") or self.on("chopper")

    @cached_property
    def k_vr(self) -> float:
        """Largest rotor voltage per pu of Vdc (pu, stator referred):
        ``sqrt(3/8) m_max vdc_nom / (Nr/Ns) / V_stator`` (0.48 pu at the defaults)."""
        return math.sqrt(3.0 / 8.0) * self.modulation_max * self.vdc_nom / self.turns_ratio / (1e3 * self.v_stator_kv)

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64, at the ``F_*``
        indices): the five switches in force (1.0/0.0), ``R_cb, i_cb_on, vdc_cb_on, t_cb_hold,
        i_cb_off, g_ch, vdc_ch_on, vdc_ch_off, i_rotor_max, i_gsc_max, k_vr``, the reactive
        support (1.0/0.0), ``K, v_dip``."""
        v = np.array([float(self.on("crowbar")), float(self.on("chopper")), float(self.on("rotor_current_limit")),
                      float(self.on("gsc_current_limit")), float(self.on("rotor_voltage_limit")),
                      self.r_crowbar, self.i_crowbar_on, self.vdc_crowbar_on, self.t_crowbar_hold,
                      self.i_crowbar_off, self.p_chopper, self.vdc_chopper_on, self.vdc_chopper_off,
                      self.i_rotor_max, self.i_gsc_max, self.k_vr, float(self.on("reactive_support")),
                      self.k_reactive, self.v_dip])
        v.flags.writeable = False
        return v


(F_CB, F_CH, F_IRLIM, F_IGLIM, F_VRLIM, F_RCB, F_ICB_ON, F_VCB_ON, F_TCB, F_ICB_OFF, F_GCH, F_VCH_ON,
 F_VCH_OFF, F_IRMAX, F_IGMAX, F_KVR, F_QSUP, F_KQ, F_VDIP) = range(19)
"""Positions in :attr:`FRTParams.packed`."""

S_CB_ON, S_CB_TIME, S_CH_ON = range(3)
"""Offsets of the discrete states in the ``frt`` block."""


@njit
def crowbar_voltage_s(iqr, idr, f):
    """The rotor voltage while the crowbar conducts, ``v_r = -R_cb i_r`` (pu)."""
    return -f[F_RCB] * iqr, -f[F_RCB] * idr


@njit
def crowbar_power_s(iqr, idr, f):
    """Power into the crowbar resistor ``R_cb |i_r|^2`` (pu; while it conducts)."""
    return f[F_RCB] * (iqr * iqr + idr * idr)


@njit
def chopper_power_s(vdc, f):
    """Power into the chopper resistor ``g_ch vdc^2`` (pu; while it is on)."""
    return f[F_GCH] * vdc * vdc


@njit
def rotor_voltage_limit_s(vqr, vdr, vdc, f):
    """``(Vqr, Vdr, limited)``: the rotor voltage scaled onto ``|v_r| <= k_vr vdc`` when the
    limit is in force and exceeded (``limited`` 1.0), else as given (0.0)."""
    if f[F_VRLIM] == 0.0:
        return vqr, vdr, 0.0
    vmax = f[F_KVR] * max(vdc, 0.0)
    m = np.sqrt(vqr * vqr + vdr * vdr)
    if m <= vmax:
        return vqr, vdr, 0.0
    s = vmax / m
    return vqr * s, vdr * s, 1.0


@njit
def current_limit_s(ia, ir, imax):
    """``(ia, ir, held_a, held_r)``: a current reference with active part ``ia`` and reactive
    part ``ir`` limited to ``|i| <= imax``, the reactive part first (``|ir| <= imax``, then
    ``|ia| <= sqrt(imax^2 - ir^2)``); ``held_*`` is 1.0 where the limit cut that component in the
    direction of its sign (its integrator must not push further: conditional integration)."""
    hr = 0.0
    if ir > imax:
        ir, hr = imax, 1.0
    elif ir < -imax:
        ir, hr = -imax, -1.0
    amax = np.sqrt(max(imax * imax - ir * ir, 0.0))
    ha = 0.0
    if ia > amax:
        ia, ha = amax, 1.0
    elif ia < -amax:
        ia, ha = -amax, -1.0
    return ia, ir, ha, hr


@njit
def frt_switch_s(cb_on, cb_time, ch_on, ir_mag, vdc, f):
    """The switches of the next integration step ``(cb_on, cb_time, ch_on)`` from those of the
    last one, the rotor-current magnitude ``ir_mag`` and the DC voltage ``vdc`` at the step's
    start. Crowbar: fires (``cb_time`` restarts at 0) when ``|i_r| > i_cb_on`` or
    ``vdc > vdc_cb_on``; releases when it has conducted ``t_cb_hold`` and ``|i_r| < i_cb_off``
    and ``vdc < vdc_cb_on``. Chopper: on above ``vdc_ch_on``, off below ``vdc_ch_off``."""
    if f[F_CB] != 0.0:
        if cb_on == 0.0:
            if ir_mag > f[F_ICB_ON] or vdc > f[F_VCB_ON]:
                cb_on, cb_time = 1.0, 0.0
        elif cb_time >= f[F_TCB] and ir_mag < f[F_ICB_OFF] and vdc < f[F_VCB_ON]:
            cb_on = 0.0
    if f[F_CH] != 0.0:
        if ch_on == 0.0 and vdc > f[F_VCH_ON]:
            ch_on = 1.0
        elif ch_on != 0.0 and vdc < f[F_VCH_OFF]:
            ch_on = 0.0
    return cb_on, cb_time, ch_on


def crowbar_power(i_r, p: FRTParams):
    """``R_cb |i_r|^2`` for rotor currents ``i_r`` (..., 2) (pu)."""
    i_r = np.asarray(i_r, dtype=float)
    return python_form(crowbar_power_s)(i_r[..., 0], i_r[..., 1], p.packed)


def chopper_power(vdc, p: FRTParams):
    """``g_ch vdc^2`` (pu) for DC voltages ``vdc`` (pu)."""
    return python_form(chopper_power_s)(np.asarray(vdc, dtype=float), p.packed)


def rotor_voltage_max(vdc, p: FRTParams):
    """The largest rotor voltage ``k_vr vdc`` (pu) at DC voltage ``vdc`` (pu)."""
    return p.k_vr * np.maximum(np.asarray(vdc, dtype=float), 0.0)
