"""Wind turbine: aerodynamics Cp(lambda, beta), the MPPT tracking characteristic, pitch control.

Per-unit turbine model (the form of the MathWorks "Wind Turbine" block; ``reference-data.md``
section 5)::

    Cp(lambda, beta) = c1 (c2/li - c3 beta - c4) exp(-c5/li) + c6 lambda,
    1/li = 1/(lambda + 0.08 beta) - 0.035/(beta^3 + 1),        beta in DEGREES
    c1..c6 = 0.5176, 116, 0.4, 5, 21, 0.0068

    lambda   = lambda_nom (omega_r/omega_base) (v_base/v)          (tip-speed ratio)
    P_turb   = p_base_wind (Cp/Cp_nom) (v/v_base)^3                (pu of turbine rating)
    P_aero   = p_rated_mach * P_turb                               (pu of the MACHINE base)
    Tm       = P_aero / omega_r                                    (pu torque, machine base)

``lambda_nom, Cp_nom`` = argmax / max of ``Cp(., 0)`` (computed, ~8.1 and ~0.48). At the base wind
``v_base = 12 m/s`` and ``omega_r = omega_base = 1.2`` the turbine runs at lambda_nom and gives
``p_base_wind = 0.73`` of its rating (GE 1.5 MW demo data, *unverified*). ``p_rated_mach = 0.9``:
the turbine's 1.5 MW on the generator's 1.5/0.9 MVA base (``envs/components.md`` section 3
explains why Table 1's 0.8981 pu reads naturally on this base). For an aggregated farm the
per-unit model is unchanged.

MPPT tracking characteristic (GE type, the demo's points A-D; pu of turbine rating vs omega_r)::

    omega < A            : 0
    A <= omega < B       : linear 0 -> K_opt B^3
    B <= omega < C       : K_opt omega^3,   K_opt = p_base_wind / omega_base^3  (optimal lambda)
    C <= omega < D       : linear K_opt C^3 -> power_d
    omega >= D           : power_d
    A, B, C, D = 0.7, 0.71, 1.2, 1.21 pu;  power_d = 1.0

``mppt_power(omega) = p_rated_mach * char(omega)`` is the electrical set point ``Pref`` (machine
pu) for ``Ps + Pr``; the paper's stator reference is ``Psref = Pref - Pr``. Note the kink at
C = 1.2 pu = the bank slip S = -0.2 (slopes 1.64 and 24.3 pu/pu on the machine base).

Steady state under MPPT: ``P_aero(omega, v) = mppt_power(omega) + p_loss`` (``p_loss`` the
electrical + friction losses, default 0; SYS can pass the DFIG's losses and iterate). Inverses:
``mppt_speed(v)``, ``wind_for_power(P)``, ``wind_for_slip(S)``.

Pitch: a PI on the speed error ``omega_r - omega_ref`` (``omega_ref = D``) with conditional
integration (anti-windup), a first-order servo with rate limit; gains from :func:`pitch_gains`
(documented pole placement on the linearised speed loop at a design wind).

Public API
----------
``TurbineParams``, ``cp(lam, beta, p)``, ``cp_partials(lam, beta, p)``, ``cp_max(p)``,
``tip_speed_ratio(omega, v, p)``, ``aero_power(omega, v, beta, p)``,
``aero_torque(omega, v, beta, p)``, ``aero_torque_partials(omega, v, beta, p)``,
``mppt_power(omega, p)``, ``mppt_power_slope(omega, p)``, ``mppt_speed(v, p, p_loss=0)``,
``wind_for_power(P, p, p_loss=0)``, ``wind_for_slip(S, p, p_loss=0)``,
``pitch_for_power(omega, v, p_target, p)``, ``turbine_operating_point(v, p, p_loss=0)``,
``PitchParams``, ``pitch_derivatives(z, omega, p)``, ``pitch_initialise(beta0, omega0, p)``,
``pitch_gains(tp, v_design, omega_n, zeta, h)``; optional two-mass drive train:
``TwoMassParams``, ``shaft_torque(z, omega_r, p)``, ``two_mass_derivatives(z, omega_r, t_aero, p)``,
``two_mass_initialise(omega_r, tm, p)``.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``cp_s``, ``tip_speed_ratio_s``, ``aero_power_s``, ``aero_torque_s``, ``mppt_power_s``,
``pitch_command_s``, ``pitch_derivatives_s``, on ``TurbineParams.packed`` (``T_*``) and
``PitchParams.packed`` (``P_*``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from envs.dfig import _flt
from envs.errors import CaseError
from envs.scalar import elementwise, njit, python_form

__all__ = ["TurbineParams", "cp", "cp_partials", "cp_max", "tip_speed_ratio", "aero_power",
           "aero_torque", "aero_torque_partials", "mppt_power", "mppt_power_slope",
           "mppt_speed", "wind_for_power", "wind_for_slip", "pitch_for_power",
           "TurbineOperatingPoint", "turbine_operating_point", "PitchParams",
           "pitch_derivatives", "pitch_initialise", "pitch_command", "pitch_gains",
           "TwoMassParams", "shaft_torque", "two_mass_derivatives", "two_mass_initialise",
           "cp_s", "tip_speed_ratio_s", "aero_power_s", "aero_torque_s", "mppt_power_s", "pitch_command_s", "pitch_derivatives_s"]

HEIER_C = (0.5176, 116.0, 0.4, 5.0, 21.0, 0.0068)


@dataclass(frozen=True)
class TurbineParams:
    """Per-unit wind turbine (GE 1.5 MW demo data, ``reference-data.md`` sections 3 and 5)."""

    c: tuple = HEIER_C
    """Cp coefficients c1..c6 (MathWorks Wind Turbine block, after Heier)."""
    v_base: float = 12.0
    """Base wind speed (m/s) at which the turbine gives ``p_base_wind`` at ``omega_base``."""
    p_base_wind: float = 0.73
    """Maximum power at base wind (pu of turbine rating). GE demo, *unverified*."""
    omega_base: float = 1.2
    """Rotor speed at base wind, optimal lambda (pu of generator synchronous speed). GE demo."""
    p_rated_mach: float = 0.9
    """Turbine rating on the generator base: 1.5 MW / (1.5/0.9 MVA) = 0.9 pu."""
    speed_a: float = 0.7
    """Tracking characteristic point A (pu speed): below it Pref = 0."""
    speed_b: float = 0.71
    """Point B: start of the optimal (cubic) segment."""
    speed_c: float = 1.2
    """Point C: end of the cubic segment (= omega_base in the GE demo)."""
    speed_d: float = 1.21
    """Point D: rated power reached; pitch speed reference."""
    power_d: float = 1.0
    """Power at D and above (pu of turbine rating)."""

    def __post_init__(self):
        if len(self.c) != 6 or not all(math.isfinite(float(ci)) for ci in self.c):
            raise CaseError(f"TurbineParams.c must be six finite numbers, got {self.c!r}")
        for name in ["v_base", "p_base_wind", "omega_base", "p_rated_mach", "speed_a", "speed_b",
                     "speed_c", "speed_d", "power_d"]:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise CaseError(f"TurbineParams.{name} must be a finite number > 0, got {v!r}")
        if not (self.speed_a < self.speed_b < self.speed_c < self.speed_d):
            raise CaseError("TurbineParams: tracking points must satisfy speed_a < speed_b < "
                            f"speed_c < speed_d, got {self.speed_a}, {self.speed_b}, "
                            f"{self.speed_c}, {self.speed_d}")
        if self.k_opt * self.speed_c ** 3 >= self.power_d:
            raise CaseError(f"TurbineParams: power at C ({self.k_opt * self.speed_c ** 3:.4f}) "
                            f"must be below power_d ({self.power_d})")

    @property
    def k_opt(self) -> float:
        """Optimal-lambda coefficient K_opt = p_base_wind/omega_base^3 (turbine pu / pu speed^3)."""
        return self.p_base_wind / self.omega_base ** 3

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64, at the ``T_*``
        indices): ``c1..c6``, ``lambda_nom v_base/omega_base`` (tip-speed ratio per
        ``omega_r/v``), ``p_rated_mach p_base_wind/(Cp_nom v_base^3)`` (aerodynamic power per
        ``Cp v^3``), ``p_rated_mach``, the tracking points ``A, B, C, D``, ``K_opt``,
        ``K_opt B^3``, ``K_opt C^3`` and ``power_d``."""
        lam_n, cp_n = cp_max(self)
        k = self.k_opt
        v = np.array([*self.c, lam_n * self.v_base / self.omega_base,
                      self.p_rated_mach * self.p_base_wind / (cp_n * self.v_base ** 3), self.p_rated_mach,
                      self.speed_a, self.speed_b, self.speed_c, self.speed_d, k, k * self.speed_b ** 3,
                      k * self.speed_c ** 3, self.power_d], dtype=float)
        v.flags.writeable = False
        return v


(T_C1, T_C2, T_C3, T_C4, T_C5, T_C6, T_LAM, T_PAERO, T_PRATED, T_A, T_B, T_C, T_D, T_KOPT, T_PB, T_PC,
 T_PD) = range(17)
"""Positions in :attr:`TurbineParams.packed`."""


# --------------------------------------------------------------------------- aerodynamics
@njit
def cp_s(lam, beta, c):
    """Power coefficient Cp(lambda, beta) on scalars (beta in degrees); ``c`` = :attr:`TurbineParams.packed`."""
    inv_li = 1.0 / (lam + 0.08 * beta) - 0.035 / (beta * beta * beta + 1.0)
    return c[T_C1] * (c[T_C2] * inv_li - c[T_C3] * beta - c[T_C4]) * np.exp(-c[T_C5] * inv_li) + c[T_C6] * lam


@njit
def tip_speed_ratio_s(omega, v, c):
    """``lambda = lambda_nom (omega/omega_base) (v_base/v)`` on scalars."""
    return c[T_LAM] * omega / v


@njit
def aero_power_s(omega, v, beta, c):
    """Aerodynamic power on the machine base (pu) on scalars: ``p_rated_mach p_base_wind
    (Cp/Cp_nom) (v/v_base)^3``."""
    return c[T_PAERO] * cp_s(tip_speed_ratio_s(omega, v, c), beta, c) * v * v * v


@njit
def aero_torque_s(omega, v, beta, c):
    """Mechanical torque ``Tm = P_aero/omega_r`` (pu) on scalars."""
    return aero_power_s(omega, v, beta, c) / omega


def cp(lam, beta, p: TurbineParams = TurbineParams()):
    """Power coefficient Cp(lambda, beta) (beta in degrees); vectorised (:func:`cp_s`)."""
    return python_form(cp_s)(np.asarray(lam, dtype=float), np.asarray(beta, dtype=float), p.packed)


def cp_partials(lam, beta, p: TurbineParams = TurbineParams()):
    """``(dCp/dlambda, dCp/dbeta)`` analytically (chain rule through 1/li)."""
    c1, c2, c3, c4, c5, c6 = p.c
    lam = np.asarray(lam, dtype=float)
    beta = np.asarray(beta, dtype=float)
    den = lam + 0.08 * beta
    inv_li = 1.0 / den - 0.035 / (beta ** 3 + 1.0)
    ex = np.exp(-c5 * inv_li)
    dcp_di = c1 * ex * (c2 - c5 * (c2 * inv_li - c3 * beta - c4))
    di_dl = -1.0 / den ** 2
    di_db = -0.08 / den ** 2 + 0.105 * beta ** 2 / (beta ** 3 + 1.0) ** 2
    return dcp_di * di_dl + c6, dcp_di * di_db - c1 * c3 * ex


@lru_cache(maxsize=32)
def cp_max(p: TurbineParams = TurbineParams()) -> tuple:
    """``(lambda_nom, Cp_nom)``: the maximiser and maximum of Cp(., beta=0) (bounded search)."""
    c = np.array([*p.c], dtype=float)   # the Cp coefficients lead TurbineParams.packed (T_C1..T_C6)
    res = minimize_scalar(lambda l: -float(cp_s(l, 0.0, c)), bounds=(2.0, 20.0), method="bounded",
                          options={"xatol": 1e-10})
    return float(res.x), float(-res.fun)


def tip_speed_ratio(omega, v, p: TurbineParams = TurbineParams()):
    """``lambda = lambda_nom (omega/omega_base) (v_base/v)``."""
    return python_form(tip_speed_ratio_s)(np.asarray(omega, float), np.asarray(v, float), p.packed)


def aero_power(omega, v, beta, p: TurbineParams = TurbineParams()):
    """Aerodynamic (mechanical) power on the machine base (pu); vectorised."""
    if np.size(omega) == 1 and np.size(v) == 1 and np.size(beta) == 1:
        r = aero_power_s(_flt(omega), _flt(v), _flt(beta), p.packed)
        return np.full(np.shape(omega), r) if np.ndim(omega) else r
    return python_form(aero_power_s)(np.asarray(omega, float), np.asarray(v, float), np.asarray(beta, float),
                                     p.packed)


def aero_torque(omega, v, beta, p: TurbineParams = TurbineParams()):
    """Mechanical torque on the generator shaft ``Tm = P_aero/omega_r`` (pu, machine base)."""
    if np.size(omega) == 1 and np.size(v) == 1 and np.size(beta) == 1:
        t = aero_torque_s(_flt(omega), _flt(v), _flt(beta), p.packed)
        return np.full(np.shape(omega), t) if np.ndim(omega) else t
    return python_form(aero_torque_s)(np.asarray(omega, float), np.asarray(v, float), np.asarray(beta, float),
                                      p.packed)


def aero_torque_partials(omega, v, beta, p: TurbineParams = TurbineParams()):
    """``(dTm/domega, dTm/dv, dTm/dbeta)`` analytically (per pu speed, per m/s, per degree)."""
    lam_n, cp_n = cp_max(p)
    omega = np.asarray(omega, float)
    v = np.asarray(v, float)
    lam = tip_speed_ratio(omega, v, p)
    c = cp(lam, beta, p)
    dcl, dcb = cp_partials(lam, beta, p)
    k3 = p.p_rated_mach * p.p_base_wind / (cp_n * p.v_base ** 3)
    pw = k3 * c * v ** 3
    dp_dw = k3 * v ** 3 * dcl * lam / omega
    dp_dv = k3 * (3.0 * v ** 2 * c - v ** 3 * dcl * lam / v)
    dp_db = k3 * v ** 3 * dcb
    return dp_dw / omega - pw / omega ** 2, dp_dv / omega, dp_db / omega


# --------------------------------------------------------------------------- MPPT
@njit
def mppt_power_s(omega, c):
    """Tracking characteristic ``Pref(omega_r)`` (machine pu) on a scalar; ``c`` =
    :attr:`TurbineParams.packed`."""
    if omega < c[T_A]:
        ch = 0.0
    elif omega < c[T_B]:
        ch = c[T_PB] * (omega - c[T_A]) / (c[T_B] - c[T_A])
    elif omega < c[T_C]:
        ch = c[T_KOPT] * omega * omega * omega
    elif omega < c[T_D]:
        ch = c[T_PC] + (c[T_PD] - c[T_PC]) * (omega - c[T_C]) / (c[T_D] - c[T_C])
    else:
        ch = c[T_PD]
    return c[T_PRATED] * ch


def mppt_power(omega, p: TurbineParams = TurbineParams()):
    """Tracking characteristic ``Pref(omega_r)`` (machine pu): the set point for Ps + Pr
    (:func:`mppt_power_s`).

    A float for a float (or 0-d) input, else an array of the input's shape."""
    if np.size(omega) == 1:
        r = mppt_power_s(_flt(omega), p.packed)
        return np.full(np.shape(omega), r) if np.ndim(omega) else r
    return elementwise(mppt_power_s, omega, const=(p.packed,))


def mppt_power_slope(omega, p: TurbineParams = TurbineParams()):
    """``dPref/domega_r`` (machine pu per pu speed); right derivative at the breakpoints."""
    w = np.asarray(omega, dtype=float)
    k = p.k_opt
    pb, pc = k * p.speed_b ** 3, k * p.speed_c ** 3
    s = np.where(w < p.speed_a, 0.0,
        np.where(w < p.speed_b, pb / (p.speed_b - p.speed_a),
        np.where(w < p.speed_c, 3.0 * k * w ** 2,
        np.where(w < p.speed_d, (p.power_d - pc) / (p.speed_d - p.speed_c), 0.0))))
    r = p.p_rated_mach * s
    return float(r) if np.ndim(r) == 0 else r


def _speed_for_pref(pref: float, p: TurbineParams) -> float:
    """The speed on the characteristic with ``mppt_power(omega) = pref`` (strictly increasing
    between A and D)."""
    pt = pref / p.p_rated_mach
    if not (0.0 < pt < p.power_d):
        raise ValueError(f"power set point must lie in (0, {p.p_rated_mach * p.power_d}) machine pu "
                         f"(the rising part of the tracking characteristic), got {pref}")
    k = p.k_opt
    pb, pc = k * p.speed_b ** 3, k * p.speed_c ** 3
    if pt < pb:
        return p.speed_a + (p.speed_b - p.speed_a) * pt / pb
    if pt < pc:
        return (pt / k) ** (1.0 / 3.0)
    return p.speed_c + (p.speed_d - p.speed_c) * (pt - pc) / (p.power_d - pc)


def _wind_at(omega: float, target: float, p: TurbineParams) -> float:
    """Wind speed with ``aero_power(omega, v, 0) = target`` (searched on the low-lambda side
    lambda <= 1.5 lambda_nom, where P rises with v)."""
    lam_n, _ = cp_max(p)
    v_lo = p.v_base * (omega / p.omega_base) / 1.5   # lambda = 1.5 lambda_nom
    v_hi = 4.0 * p.v_base
    f = lambda v: float(aero_power(omega, v, 0.0, p)) - target
    if f(v_lo) > 0 or f(v_hi) < 0:
        raise ValueError(f"no wind speed in [{v_lo:.2f}, {v_hi:.2f}] m/s gives {target} pu at "
                         f"omega_r = {omega}")
    return brentq(f, v_lo, v_hi, xtol=1e-13, rtol=1e-15)


def wind_for_power(pref, p: TurbineParams = TurbineParams(), p_loss: float = 0.0) -> float:
    """Wind speed (m/s) whose MPPT steady state delivers the set point ``pref`` (machine pu).

    ``omega`` from the characteristic, then ``v`` solving ``P_aero(omega, v, 0) = pref + p_loss``.
    """
    pref = float(pref)
    if not math.isfinite(pref):
        raise ValueError(f"pref must be finite, got {pref}")
    w = _speed_for_pref(pref, p)
    return _wind_at(w, pref + p_loss, p)


def wind_for_slip(slip, p: TurbineParams = TurbineParams(), p_loss: float = 0.0) -> float:
    """Wind speed (m/s) that gives the slip ``S = 1 - omega_r`` in MPPT steady state (beta = 0).

    Valid for ``omega_r`` on the rising characteristic, A < omega_r < D (S in (-0.21, 0.3)).
    """
    s = float(slip)
    if not math.isfinite(s):
        raise ValueError(f"slip must be finite, got {slip}")
    w = 1.0 - s
    if not (p.speed_a < w < p.speed_d):
        raise ValueError(f"slip {s} gives omega_r = {w}, outside the MPPT range "
                         f"({p.speed_a}, {p.speed_d}) of the tracking characteristic")
    return _wind_at(w, mppt_power(w, p) + p_loss, p)


def mppt_speed(v, p: TurbineParams = TurbineParams(), p_loss: float = 0.0) -> float:
    """Steady rotor speed (pu) under MPPT at wind ``v`` (m/s), beta = 0: the root of
    ``P_aero(omega, v, 0) - p_loss = mppt_power(omega)`` on (A, D).

    Raises ``ValueError`` above rated wind (the speed would pass D: the pitch region, see
    :func:`turbine_operating_point`) or below cut-in (no root above A).
    """
    v = float(v)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"wind speed must be finite and > 0, got {v}")
    g = lambda w: float(aero_power(w, v, 0.0, p)) - p_loss - mppt_power(w, p)
    lo, hi = p.speed_a + 1e-9, p.speed_d
    if g(hi) >= 0:
        raise ValueError(f"wind {v} m/s is at or above rated for MPPT (speed reaches D = "
                         f"{p.speed_d}); use turbine_operating_point for the pitch region")
    if g(lo) <= 0:
        raise ValueError(f"wind {v} m/s is below cut-in (no MPPT equilibrium above A = {p.speed_a})")
    return brentq(g, lo, hi, xtol=1e-14, rtol=1e-15)


def pitch_for_power(omega, v, p_target, p: TurbineParams = TurbineParams(), beta_max: float = 45.0) -> float:
    """Pitch angle (deg) in [0, beta_max] with ``aero_power(omega, v, beta) = p_target``."""
    f = lambda b: float(aero_power(omega, v, b, p)) - p_target
    if f(0.0) < 0:
        raise ValueError(f"wind {v} m/s cannot give {p_target} pu at omega {omega} even at beta = 0")
    if f(beta_max) > 0:
        raise ValueError(f"pitch above {beta_max} deg needed at wind {v} m/s")
    return brentq(f, 0.0, beta_max, xtol=1e-12)


class TurbineOperatingPoint(NamedTuple):
    omega: float
    """Steady rotor speed (pu)."""
    beta: float
    """Pitch angle (deg)."""
    pref: float
    """Electrical set point from the characteristic (machine pu)."""
    p_aero: float
    """Aerodynamic power (machine pu) = pref + p_loss."""


def turbine_operating_point(v, p: TurbineParams = TurbineParams(), p_loss: float = 0.0) -> TurbineOperatingPoint:
    """Steady state at wind ``v``: MPPT (beta = 0) below rated; above rated the pitch holds the
    speed at D and the power at ``power_d`` (beta from :func:`pitch_for_power`)."""
    try:
        w = mppt_speed(v, p, p_loss)
        return TurbineOperatingPoint(w, 0.0, mppt_power(w, p), mppt_power(w, p) + p_loss)
    except ValueError as exc:
        if "rated" not in str(exc):
            raise
    w = p.speed_d
    pref = p.p_rated_mach * p.power_d
    return TurbineOperatingPoint(w, pitch_for_power(w, v, pref + p_loss, p), pref, pref + p_loss)


# --------------------------------------------------------------------------- pitch control
def pitch_gains(tp: TurbineParams = TurbineParams(), v_design: float = 16.0, omega_n: float = 0.6,
                zeta: float = 0.7, h: float = 0.685 + 4.32) -> tuple:
    """PI gains (deg/pu, deg/(pu s)) by pole placement on the linearised speed loop.

    At the design wind above rated, speed held at D with the equilibrium pitch beta0::

        2H dw/dt = (dTm/dbeta) dbeta + (dTm/domega - dTe/domega) dw,   dTe/domega ~ 0 (power at D
        is flat on the characteristic; the RSC holds P) and dTm/domega neglected (conservative)
        dbeta = Kp dw + Ki int dw
        => s^2 + (-g Kp) s + (-g Ki) = 0,  g = (dTm/dbeta)/(2H) < 0

    matched to ``s^2 + 2 zeta omega_n s + omega_n^2``: ``Kp = -2 zeta omega_n / g``,
    ``Ki = -omega_n^2 / g``. Defaults: 16 m/s, omega_n 0.6 rad/s, zeta 0.7 (a loop about ten
    times slower than the 0.1 s servo; *chosen*, not from the GE demo).
    """
    w = tp.speed_d
    beta0 = pitch_for_power(w, v_design, tp.p_rated_mach * tp.power_d, tp)
    _, _, dtdb = aero_torque_partials(w, v_design, beta0, tp)
    g = float(dtdb) / (2.0 * h)
    return -2.0 * zeta * omega_n / g, -omega_n ** 2 / g


@dataclass(frozen=True)
class PitchParams:
    """Pitch controller and actuator."""

    kp: float = 392.3
    """Proportional gain (deg per pu speed error); ``pitch_gains()`` at its defaults (rounded)."""
    ki: float = 168.1
    """Integral gain (deg per pu speed error per s); ``pitch_gains()`` at its defaults (rounded)."""
    omega_ref: float = 1.21
    """Speed reference (pu) = tracking point D."""
    beta_max: float = 45.0
    """Maximum pitch angle (deg). GE demo 45 deg (*unverified*)."""
    rate_max: float = 10.0
    """Pitch rate limit (deg/s). GE demo 10 deg/s (*unverified*)."""
    t_servo: float = 0.1
    """Servo time constant (s), *chosen*."""

    def __post_init__(self):
        for name in ["kp", "ki", "omega_ref", "beta_max", "rate_max", "t_servo"]:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise CaseError(f"PitchParams.{name} must be a finite number > 0, got {v!r}")

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64, at the ``P_*``
        indices): ``kp, ki, omega_ref, beta_max, rate_max, t_servo``."""
        v = np.array([self.kp, self.ki, self.omega_ref, self.beta_max, self.rate_max, self.t_servo], dtype=float)
        v.flags.writeable = False
        return v


P_KP, P_KI, P_WREF, P_BMAX, P_RATE, P_TSERVO = range(6)
"""Positions in :attr:`PitchParams.packed`."""


@njit
def pitch_command_s(xi, omega, c):
    """``(raw, beta_cmd)``: the unclipped command ``Kp (omega - omega_ref) + xi`` and the command
    clipped to ``[0, beta_max]`` (deg); ``c`` = :attr:`PitchParams.packed`."""
    raw = c[P_KP] * (omega - c[P_WREF]) + xi
    bmax = c[P_BMAX]
    return raw, (0.0 if raw < 0.0 else (bmax if raw > bmax else raw))


@njit
def pitch_derivatives_s(beta, xi, omega, c):
    """:func:`pitch_derivatives` on scalars: ``(dbeta/dt, dxi/dt)``."""
    e = omega - c[P_WREF]
    raw, cmd = pitch_command_s(xi, omega, c)
    hold = (raw >= c[P_BMAX] and e > 0) or (raw <= 0.0 and e < 0)
    db = (cmd - beta) / c[P_TSERVO]
    rate = c[P_RATE]
    return (rate if db > rate else (-rate if db < -rate else db)), (0.0 if hold else c[P_KI] * e)


def pitch_command(z, omega, p: PitchParams):
    """Commanded pitch ``clip(Kp (omega - omega_ref) + xi, 0, beta_max)`` (deg); ``z = [beta, xi]``."""
    z = np.asarray(z, dtype=float)
    return elementwise(pitch_command_s, z[..., 1], omega, const=(p.packed,))[1]


def pitch_derivatives(z, omega, p: PitchParams):
    """``d[beta, xi]/dt`` of the pitch loop; states ``z = [beta (deg), xi (deg)]``.

    ``dxi/dt = Ki e`` unless the unclipped command is beyond a limit and ``e`` pushes further
    (conditional integration); ``dbeta/dt = clip((beta_cmd - beta)/T_servo, +-rate_max)``
    (:func:`pitch_derivatives_s`).
    """
    z = np.asarray(z, dtype=float)
    if z.size == 2 and np.size(omega) == 1:
        beta, xi = z.ravel().tolist()
        return np.array(pitch_derivatives_s(beta, xi, _flt(omega), p.packed)).reshape(z.shape)
    return np.stack(elementwise(pitch_derivatives_s, z[..., 0], z[..., 1], omega, const=(p.packed,)), axis=-1)


def pitch_initialise(beta0: float, omega0: float, p: PitchParams) -> np.ndarray:
    """Steady pitch-loop state: ``[beta0, xi0]``. Below rated (beta0 = 0, omega0 < omega_ref):
    ``xi0 = 0`` (command clipped at 0, integrator held). Above rated: ``omega0 = omega_ref`` and
    ``xi0 = beta0``."""
    if beta0 < 0 or beta0 > p.beta_max or not math.isfinite(beta0):
        raise ValueError(f"beta0 must lie in [0, {p.beta_max}] deg, got {beta0}")
    if beta0 == 0.0:
        return np.array([0.0, min(0.0, -p.kp * (omega0 - p.omega_ref))])
    return np.array([beta0, beta0 - p.kp * (omega0 - p.omega_ref)])


# --------------------------------------------------------------------------- two-mass drive train
@dataclass(frozen=True)
class TwoMassParams:
    """Optional two-mass drive train (turbine rotor - flexible shaft - generator), machine base.

    Use with ``DFIGParams(h=h_gen)`` so the DFIG's swing equation is the generator mass alone and
    pass the shaft torque as the DFIG's ``tm``::

        2 H_t domega_t/dt = T_aero(omega_t) - T_sh,   T_sh = K theta + D (omega_t - omega_r)
        dtheta/dt = OMEGA0 (omega_t - omega_r)                  (twist, electrical rad)
        2 H_g domega_r/dt = T_sh - Te - F omega_r               (envs.dfig with h = H_g)

    GE demo data (*unverified*, ``reference-data.md`` section 3): H_t 4.32 s, H_g 0.685 s,
    K 1.11 pu torque/rad, D 1.5 pu torque/pu speed. Torsional mode
    ``s^2 + D (1/(2H_t) + 1/(2H_g)) s + OMEGA0 K (1/(2H_t) + 1/(2H_g)) = 0`` (about 3 Hz).
    """

    h_turbine: float = 4.32
    """Turbine-rotor inertia constant (s)."""
    h_gen: float = 0.685
    """Generator inertia constant (s); set ``DFIGParams.h`` to this."""
    k_shaft: float = 1.11
    """Shaft stiffness (pu torque per electrical rad)."""
    d_shaft: float = 1.5
    """Shaft mutual damping (pu torque per pu speed difference)."""

    def __post_init__(self):
        for name in ["h_turbine", "h_gen", "k_shaft"]:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise CaseError(f"TwoMassParams.{name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.d_shaft) and self.d_shaft >= 0):
            raise CaseError(f"TwoMassParams.d_shaft must be finite and >= 0, got {self.d_shaft!r}")


def shaft_torque(z, omega_r, p: TwoMassParams):
    """``T_sh = K theta + D (omega_t - omega_r)``; ``z = [omega_t, theta]``. Pass it as the DFIG's tm."""
    z = np.asarray(z, dtype=float)
    return p.k_shaft * z[..., 1] + p.d_shaft * (z[..., 0] - np.asarray(omega_r))


def two_mass_derivatives(z, omega_r, t_aero, p: TwoMassParams):
    """``d[omega_t, theta]/dt``; ``t_aero`` = :func:`aero_torque` at ``omega_t`` (pu)."""
    from envs.constants import OMEGA0

    z = np.asarray(z, dtype=float)
    tsh = shaft_torque(z, omega_r, p)
    return np.stack([(np.asarray(t_aero) - tsh) / (2.0 * p.h_turbine),
                     OMEGA0 * (z[..., 0] - np.asarray(omega_r))], axis=-1)


def two_mass_initialise(omega_r: float, tm: float, p: TwoMassParams) -> np.ndarray:
    """Steady state ``[omega_t, theta] = [omega_r, Tm/K]`` (shaft carries the steady torque Tm)."""
    if not (math.isfinite(omega_r) and math.isfinite(tm)):
        raise ValueError(f"omega_r and tm must be finite, got {omega_r}, {tm}")
    return np.array([float(omega_r), float(tm) / p.k_shaft])
