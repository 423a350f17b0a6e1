"""Synchronous-machine controls: exciter/AVR, PSS, governor with turbine (Kundur Example 12.6).

Per unit on the machine base, time in seconds, speed in pu (``omega``, deviation ``omega - 1``).

Exciter / AVR (thyristor exciter with terminal-voltage transducer; Kundur Ex. 12.6: KA = 200,
TR = 0.01 s)::

    TR dv_m/dt = |V_t| - v_m
    Efd = clip(KA (V_ref - v_m + v_s), Efd_min, Efd_max)        (algebraic, static exciter)

State ``[v_m]``. Limits Efd_max = 7.0, Efd_min = -6.4 pu (typical ST1A-type values, *unverified*
for Ex. 12.6, which gives no limits). Steady state: ``V_ref - |V_t| = Efd/KA``.

PSS (speed input; Kundur Ex. 12.6: KSTAB 20, TW 10 s, T1 0.05, T2 0.02, T3 3.0, T4 5.4 s)::

    v_s = clip( KSTAB sTW/(1 + sTW) (1 + sT1)/(1 + sT2) (1 + sT3)/(1 + sT4) (omega - 1), +-vs_max )

realised as washout and two lead-lags, states ``[x_w, x_1, x_2]``::

    y1 = KSTAB dw - x_w,                  TW dx_w/dt = KSTAB dw - x_w
    y2 = (T1/T2) y1 + (1 - T1/T2) x_1,    T2 dx_1/dt = y1 - x_1
    y3 = (T3/T4) y2 + (1 - T3/T4) x_2,    T4 dx_2/dt = y2 - x_2
    v_s = clip(y3, -vs_max, vs_max),      vs_max = 0.2 (*chosen*)

Governor with a first-order turbine (droop R = 5 %)::

    Tg dP_gv/dt = P_ref - (omega - 1)/R - P_gv       (held at the limits [0, P_max])
    Tt dPm/dt   = P_gv - Pm

Tg = 0.2 s (governor/valve), Tt = 0.5 s (turbine), P_max = 1.1 pu: *chosen* typical values (the
paper points to the MATLAB power_PSS demo, which we do not have). States ``[P_gv, Pm]``.

Public API
----------
``ExciterParams``, ``exciter_efd(z, v_s, v_ref, p)``, ``exciter_derivatives(z, v_mag, p)``,
``exciter_initialise(v_mag, efd, p) -> (z, v_ref)``;
``PSSParams``, ``pss_output(z, omega, p)``, ``pss_derivatives(z, omega, p)``,
``pss_initialise(p)``, ``pss_transfer_function(p) -> (num, den)``;
``GovernorParams``, ``governor_derivatives(z, omega, p_ref, p)``,
``governor_initialise(pm, p) -> (z, p_ref)``.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``exciter_efd_s``, ``exciter_derivatives_s``, ``pss_s``, ``governor_derivatives_s``, on
``ExciterParams.packed`` (``E_*``), ``PSSParams.packed`` (``X_*``), ``GovernorParams.packed``
(``G_*``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from envs.dfig import _check_positive
from envs.errors import CaseError
from envs.scalar import elementwise, njit, python_form

__all__ = ["ExciterParams", "exciter_efd", "exciter_derivatives", "exciter_initialise",
           "PSSParams", "pss_output", "pss_derivatives", "pss_initialise", "pss_transfer_function",
           "GovernorParams", "governor_derivatives", "governor_initialise",
           "exciter_efd_s", "exciter_derivatives_s", "pss_s", "governor_derivatives_s"]


@dataclass(frozen=True)
class ExciterParams:
    """Thyristor exciter with AVR (Kundur Ex. 12.6)."""

    ka: float = 200.0
    """Exciter gain KA (pu/pu)."""
    tr: float = 0.01
    """Terminal-voltage transducer time constant TR (s)."""
    efd_max: float = 7.0
    """Upper field-voltage limit (pu), *unverified* typical value."""
    efd_min: float = -6.4
    """Lower field-voltage limit (pu), *unverified* typical value."""

    def __post_init__(self):
        _check_positive(self, ["ka", "tr"])
        for n in ["efd_max", "efd_min"]:
            if not math.isfinite(getattr(self, n)):
                raise CaseError(f"ExciterParams.{n} must be finite, got {getattr(self, n)!r}")
        if not self.efd_min < self.efd_max:
            raise CaseError(f"ExciterParams: efd_min ({self.efd_min}) must be below efd_max ({self.efd_max})")

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations: ``[ka, tr, efd_max, efd_min]`` (``E_*``)."""
        v = np.array([self.ka, self.tr, self.efd_max, self.efd_min], dtype=float)
        v.flags.writeable = False
        return v


E_KA, E_TR, E_MAX, E_MIN = range(4)
"""Positions in :attr:`ExciterParams.packed`."""


@njit
def exciter_efd_s(v_m, v_s, v_ref, c):
    """:func:`exciter_efd` on scalars."""
    efd = c[E_KA] * (v_ref - v_m + v_s)
    return c[E_MAX] if efd > c[E_MAX] else (c[E_MIN] if efd < c[E_MIN] else efd)


@njit
def exciter_derivatives_s(v_m, v_mag, c):
    """:func:`exciter_derivatives` on scalars: ``dv_m/dt``."""
    return (v_mag - v_m) / c[E_TR]


def exciter_efd(z, v_s, v_ref, p: ExciterParams):
    """Field voltage ``Efd = clip(KA (V_ref - v_m + v_s), Efd_min, Efd_max)``; ``z = [v_m]``."""
    z = np.asarray(z, dtype=float)
    return elementwise(exciter_efd_s, z[..., 0], v_s, v_ref, const=(p.packed,))


def exciter_derivatives(z, v_mag, p: ExciterParams):
    """``d[v_m]/dt = (|V_t| - v_m)/TR``; shape (..., 1)."""
    z = np.asarray(z, dtype=float)
    return python_form(exciter_derivatives_s)(z[..., 0], np.asarray(v_mag, dtype=float), p.packed)[..., None]


def exciter_initialise(v_mag: float, efd: float, p: ExciterParams):
    """Steady state ``z = [|V_t|]`` and ``V_ref = |V_t| + Efd/KA`` (PSS output 0). Raises
    ``ValueError`` if Efd is outside the limits (no steady state with this exciter)."""
    if not (math.isfinite(v_mag) and math.isfinite(efd)):
        raise ValueError(f"v_mag and efd must be finite, got {v_mag}, {efd}")
    if not (p.efd_min <= efd <= p.efd_max):
        raise ValueError(f"Efd = {efd} is outside the exciter limits [{p.efd_min}, {p.efd_max}]")
    return np.array([float(v_mag)]), float(v_mag) + efd / p.ka


@dataclass(frozen=True)
class PSSParams:
    """Speed-input PSS: washout and two lead-lags (Kundur Ex. 12.6)."""

    kstab: float = 20.0
    """Gain KSTAB (pu Efd-reference per pu speed)."""
    tw: float = 10.0
    """Washout time constant TW (s)."""
    t1: float = 0.05
    """First lead time constant (s)."""
    t2: float = 0.02
    """First lag time constant (s)."""
    t3: float = 3.0
    """Second lead time constant (s)."""
    t4: float = 5.4
    """Second lag time constant (s)."""
    vs_max: float = 0.2
    """Output limit (pu), *chosen* typical value."""

    def __post_init__(self):
        _check_positive(self, ["kstab", "tw", "t1", "t2", "t3", "t4", "vs_max"])

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of :func:`pss_s` (``X_*``): ``KSTAB, TW, T1/T2, T2, T3/T4, T4, vs_max``."""
        v = np.array([self.kstab, self.tw, self.t1 / self.t2, self.t2, self.t3 / self.t4, self.t4, self.vs_max],
                     dtype=float)
        v.flags.writeable = False
        return v


X_KST, X_TW, X_R1, X_T2, X_R2, X_T4, X_VSMAX = range(7)
"""Positions in :attr:`PSSParams.packed`."""


@njit
def pss_s(x_w, x_1, x_2, omega, c):
    """The PSS chain on scalars: ``(v_s, dx_w/dt, dx_1/dt, dx_2/dt)``; ``c`` = :attr:`PSSParams.packed`."""
    u0 = c[X_KST] * (omega - 1.0)
    y1 = u0 - x_w
    y2 = c[X_R1] * y1 + (1.0 - c[X_R1]) * x_1
    y3 = c[X_R2] * y2 + (1.0 - c[X_R2]) * x_2
    lim = c[X_VSMAX]
    vs = lim if y3 > lim else (-lim if y3 < -lim else y3)
    return vs, (u0 - x_w) / c[X_TW], (y1 - x_1) / c[X_T2], (y2 - x_2) / c[X_T4]


def _pss(z, omega, p: PSSParams):
    z = np.asarray(z, dtype=float)
    return elementwise(pss_s, z[..., 0], z[..., 1], z[..., 2], omega, const=(p.packed,))


def pss_output(z, omega, p: PSSParams):
    """Stabilising signal ``v_s`` (pu), limited to +-vs_max; ``z = [x_w, x_1, x_2]``."""
    return _pss(z, omega, p)[0]


def pss_derivatives(z, omega, p: PSSParams):
    """``dz/dt`` of the PSS chain; shape (..., 3)."""
    return np.stack(_pss(z, omega, p)[1:], axis=-1)


def pss_initialise(p: PSSParams | None = None) -> np.ndarray:
    """Steady state at omega = 1: all zeros."""
    return np.zeros(3)


def pss_transfer_function(p: PSSParams):
    """``(num, den)`` polynomials in s (highest power first) of the unlimited PSS, from Δω to v_s."""
    num = np.polymul(np.polymul([p.kstab * p.tw, 0.0], [p.t1, 1.0]), [p.t3, 1.0])
    den = np.polymul(np.polymul([p.tw, 1.0], [p.t2, 1.0]), [p.t4, 1.0])
    return num, den


@dataclass(frozen=True)
class GovernorParams:
    """Speed governor with droop and a first-order turbine."""

    r: float = 0.05
    """Droop R (pu speed per pu power): 5 %."""
    tg: float = 0.2
    """Governor/valve time constant (s), *chosen*."""
    tt: float = 0.5
    """Turbine time constant (s), *chosen*."""
    p_max: float = 1.1
    """Valve upper limit (pu of machine base), *chosen*: no source gives one for Kundur's machines;
    1.1 pu leaves headroom above the highest steady dispatch of the study cases (the slack SG of
    ``rps`` at slip 0.2 needs 1.018 pu)."""
    p_min: float = 0.0
    """Valve lower limit (pu)."""

    def __post_init__(self):
        _check_positive(self, ["r", "tg", "tt", "p_max"])
        if not (math.isfinite(self.p_min) and self.p_min < self.p_max):
            raise CaseError(f"GovernorParams.p_min must be finite and below p_max, got {self.p_min!r}")

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of :func:`governor_derivatives_s` (``G_*``): ``r, tg, tt, p_max, p_min``."""
        v = np.array([self.r, self.tg, self.tt, self.p_max, self.p_min], dtype=float)
        v.flags.writeable = False
        return v


G_R, G_TG, G_TT, G_PMAX, G_PMIN = range(5)
"""Positions in :attr:`GovernorParams.packed`."""


@njit
def governor_derivatives_s(p_gv, pm, omega, p_ref, c):
    """:func:`governor_derivatives` on scalars: ``(dP_gv/dt, dPm/dt)``; ``c`` = :attr:`GovernorParams.packed`."""
    dgv = (p_ref - (omega - 1.0) / c[G_R] - p_gv) / c[G_TG]
    if (p_gv >= c[G_PMAX] and dgv > 0) or (p_gv <= c[G_PMIN] and dgv < 0):
        dgv = 0.0
    return dgv, (p_gv - pm) / c[G_TT]


def governor_derivatives(z, omega, p_ref, p: GovernorParams):
    """``d[P_gv, Pm]/dt``; the valve is held at its limits (no integration beyond them)."""
    z = np.asarray(z, dtype=float)
    return np.stack(elementwise(governor_derivatives_s, z[..., 0], z[..., 1], omega, p_ref, const=(p.packed,)),
                    axis=-1)


def governor_initialise(pm: float, p: GovernorParams):
    """Steady state ``z = [Pm, Pm]`` and ``P_ref = Pm`` (omega = 1)."""
    if not (math.isfinite(pm) and p.p_min <= pm <= p.p_max):
        raise ValueError(f"Pm = {pm} must lie within the valve limits [{p.p_min}, {p.p_max}]")
    return np.array([pm, pm]), float(pm)
