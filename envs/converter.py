"""Back-to-back converter: DC link (the paper's Eq. 37) and the grid-side converter (GSC).

Per unit on the DFIG machine base ``S`` (one turbine or the farm), DC voltage in pu of
``vdc_nom`` (1150 V), time in seconds, currents in the DFIG's [q, d] frame (the synchronous
network frame, theta = 0), generator convention (positive = delivered to the grid).

DC link (Eq. 37). The paper writes ``C dVdc/dt = (Pc - Pr)/Vdc``; with our signs (``Pr`` = power
delivered BY the rotor INTO the DC link, ``Pc`` = power taken FROM the DC link by the GSC) the
energy balance of the capacitor is ``d(C Vdc^2/2)/dt = Pr - Pc``. In per unit::

    2 H_dc vdc dvdc/dt = Pr - Pc_dc,    H_dc = C vdc_nom^2 / (2 S)               (s)
    Pc_dc = Vq igq + Vd igd + R_g |i_g|^2      (grid power plus the choke loss)

Per turbine C = 10 000 uF = 0.01 F (the paper's value, the GE demo's) at 1150 V on 1.5/0.9 MVA:
``H_dc = 3.97 ms``. An aggregated farm of n turbines has n capacitors in parallel (n C) on an n
times larger base, so H_dc, hence the per-unit dynamics, are unchanged.

DC chopper (``envs.frt``): its power ``P_ch`` leaves the link beside ``Pc_dc``::

    2 H_dc vdc dvdc/dt = Pr - Pc_dc - P_ch

GSC. A PI on the DC-voltage error gives the active-current reference; an optional feed-forward
``Pr/|V|`` (off by default: the GE-demo-style voltage regulator is a pure PI). The current is
resolved along the measured terminal voltage (voltage orientation)::

    e      = vdc - vdc_ref
    i_p*   = Kp e + Ki xi (+ Pr/|V|),      dxi/dt = e
    i_g*   = i_p* [Vq, Vd]/|V| + i_r* [-Vd, Vq]/|V|       (i_r* = q_current, reactive; 0 default)
    T_g di_g/dt = i_g* - i_g                               (first-order current loop)

so ``i_g`` is a STATE and enters the network solve as a known current source. Gains by pole
placement on the linearised DC loop with the current loop taken as instantaneous and ``|V| = 1``:
``2 H_dc s^2 + Kp s + Ki = 0`` matched to ``s^2 + 2 zeta omega_n s + omega_n^2`` gives
``Kp = 4 zeta omega_n H_dc``, ``Ki = 2 omega_n^2 H_dc``. Defaults: current loop T_g = 5 ms
(200 rad/s), DC loop omega_n = 40 rad/s (a factor five slower), zeta = 0.7.

With the GSC current limit of ``envs.frt`` in force, ``(i_p*, i_r*)`` is limited to
``|i_g*| <= i_gsc_max`` (reactive first) and ``xi`` is held while the limit cuts ``i_p*`` and
``e`` would push it further (conditional integration).

State ``z = [vdc, xi, igq, igd]`` (pu, pu s, pu, pu). Protection: the DFIG trips when
Vdc > 1900 V (the paper, Sec. 4.3): :func:`dc_overvoltage`.

Public API
----------
``ConverterParams``, ``converter_derivatives(z, v_t, pr, p, frt=None, p_ch=0.0)``, ``gsc_current(z)``,
``gsc_power(z, v_t)``, ``gsc_dc_power(z, v_t, p)``, ``converter_initialise(v_t, pr, p)``,
``dc_overvoltage(z, p)``.
Compiled scalar equations (``envs.scalar``; the plant kernel ``envs.plant_kernel`` calls them):
``converter_derivatives_s``, ``gsc_dc_power_s``, ``dc_overvoltage_s``, on
``ConverterParams.packed`` (``C_*`` positions) and ``envs.frt.FRTParams.packed``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from envs.dfig import _check_positive, _finite_scalar, _finite_vec, _flt, _one, _out, stator_power
from envs.scalar import elementwise, njit, python_form
from envs.errors import CaseError
from envs.frt import F_IGLIM, F_IGMAX, FRTParams, current_limit_s

__all__ = ["ConverterParams", "converter_derivatives", "gsc_current", "gsc_power", "gsc_dc_power",
           "converter_initialise", "dc_overvoltage",
           "converter_derivatives_s", "gsc_dc_power_s", "dc_overvoltage_s"]


@dataclass(frozen=True)
class ConverterParams:
    """DC link and grid-side converter of one DFIG (or an aggregated farm)."""

    c_farad: float = 0.01
    """DC-link capacitance per turbine (F): the paper's C = 0.01 F; GE demo 10 000 uF."""
    vdc_nom: float = 1150.0
    """Nominal DC voltage (V), the base of vdc. GE demo."""
    vdc_trip: float = 1900.0
    """Protection threshold (V): the DFIG trips above it (the paper, Sec. 4.3)."""
    s_rated_mva: float = 1.5 / 0.9
    """Machine base of one turbine (MVA); the farm scales C and S together."""
    r_choke: float = 0.003
    """GSC choke resistance (pu, machine base). GE demo."""
    x_choke: float = 0.3
    """GSC choke reactance (pu). GE demo. Not used by the current-source model (documented only)."""
    t_current: float = 0.005
    """Time constant of the GSC current loop (s), *chosen* (200 rad/s bandwidth)."""
    dc_omega_n: float = 40.0
    """Natural frequency of the DC-voltage loop (rad/s), *chosen*: five times below the current loop."""
    dc_zeta: float = 0.7
    """Damping ratio of the DC-voltage loop."""
    vdc_ref: float = 1.0
    """DC voltage reference (pu of vdc_nom)."""
    q_current: float = 0.0
    """Reactive current reference of the GSC (pu; positive delivers Q). 0: unity power factor."""
    feedforward: bool = False
    """Add ``Pr/|V|`` to the active-current reference."""

    def __post_init__(self):
        _check_positive(self, ["c_farad", "vdc_nom", "vdc_trip", "s_rated_mva", "x_choke",
                               "t_current", "dc_omega_n", "dc_zeta", "vdc_ref"])
        _check_positive(self, ["r_choke"], allow_zero=True)
        if not math.isfinite(self.q_current):
            raise CaseError(f"ConverterParams.q_current must be finite, got {self.q_current!r}")

    @cached_property
    def h_dc(self) -> float:
        """Stored-energy constant of the DC link ``C vdc_nom^2/(2 S)`` (s)."""
        return 0.5 * self.c_farad * self.vdc_nom ** 2 / (self.s_rated_mva * 1e6)

    @cached_property
    def packed(self) -> np.ndarray:
        """The parameter vector of the compiled equations (read-only float64, at the ``C_*``
        indices): ``vdc_ref, Kp, Ki``, feed-forward (1.0/0.0), ``q_current, r_choke, 2 H_dc,
        t_current, vdc_nom, vdc_trip``."""
        v = np.array([self.vdc_ref, self.kp, self.ki, 1.0 if self.feedforward else 0.0, self.q_current,
                      self.r_choke, 2.0 * self.h_dc, self.t_current, self.vdc_nom, self.vdc_trip])
        v.flags.writeable = False
        return v

    @cached_property
    def kp(self) -> float:
        """DC-loop proportional gain ``4 zeta omega_n H_dc`` (pu current per pu voltage)."""
        return 4.0 * self.dc_zeta * self.dc_omega_n * self.h_dc

    @cached_property
    def ki(self) -> float:
        """DC-loop integral gain ``2 omega_n^2 H_dc`` (pu current per pu voltage per s)."""
        return 2.0 * self.dc_omega_n ** 2 * self.h_dc


def gsc_current(z):
    """GSC current ``[igq, igd]`` in the DFIG frame (machine pu, delivered to the grid)."""
    return np.asarray(z)[..., 2:4]


def gsc_power(z, v_t):
    """``[Pc, Qc]`` delivered to the grid at the terminal (machine pu; ``envs.dfig.stator_power``
    of the terminal voltage and the GSC current)."""
    return stator_power(v_t, np.asarray(z, dtype=float)[..., 2:4])


def gsc_dc_power(z, v_t, p: ConverterParams):
    """Power drawn from the DC link: grid power plus the choke loss ``R_g |i_g|^2``."""
    z = np.asarray(z, dtype=float)
    v_t = np.asarray(v_t, dtype=float)
    return python_form(gsc_dc_power_s)(z[..., 2], z[..., 3], v_t[..., 0], v_t[..., 1], p.packed)


C_VDC_REF, C_KP, C_KI, C_FF, C_IQ, C_RCH, C_HDC2, C_TCUR, C_VDC_NOM, C_VDC_TRIP = range(10)
"""Positions in :attr:`ConverterParams.packed`."""


@njit
def gsc_dc_power_s(iq, id_, vq, vd, c):
    """:func:`gsc_dc_power` on scalars: ``Vq igq + Vd igd + R_g (igq^2 + igd^2)``."""
    return vq * iq + vd * id_ + c[C_RCH] * (iq * iq + id_ * id_)


@njit
def converter_derivatives_s(vdc, xi, iq, id_, vq, vd, pr, p_ch, c, f):
    """:func:`converter_derivatives` on scalars; ``c`` = :attr:`ConverterParams.packed`, ``f`` =
    ``envs.frt.FRTParams.packed`` (the GSC current limit), ``p_ch`` the chopper's power."""
    vm = np.sqrt(vq * vq + vd * vd)
    e = vdc - c[C_VDC_REF]
    ip = c[C_KP] * e + c[C_KI] * xi
    if c[C_FF] != 0.0:
        ip = ip + pr / vm
    ir = c[C_IQ]
    de = e
    if f[F_IGLIM] != 0.0:
        ip, ir, held, _ = current_limit_s(ip, ir, f[F_IGMAX])
        if held * e > 0.0:      # conditional integration: no push further into the limit
            de = 0.0
    iq_ref = (ip * vq - ir * vd) / vm
    id_ref = (ip * vd + ir * vq) / vm
    pc = gsc_dc_power_s(iq, id_, vq, vd, c)
    return ((pr - pc - p_ch) / (c[C_HDC2] * vdc), de, (iq_ref - iq) / c[C_TCUR], (id_ref - id_) / c[C_TCUR])


@njit
def dc_overvoltage_s(vdc, c):
    """:func:`dc_overvoltage` on one DC voltage ``vdc`` (pu of ``vdc_nom``)."""
    return vdc * c[C_VDC_NOM] > c[C_VDC_TRIP]


def converter_derivatives(z, v_t, pr, p: ConverterParams, frt: FRTParams | None = None, p_ch=0.0):
    """``dz/dt`` for ``z = [vdc, xi, igq, igd]``.

    Parameters
    ----------
    z : (..., 4) state.
    v_t : (..., 2) terminal voltage ``[Vq, Vd]`` (DFIG frame).
    pr : float or (...) rotor power into the DC link (machine pu), ``envs.dfig.dfig_rotor_power``.
    frt : ``envs.frt.FRTParams`` (its GSC current limit); None: no limit.
    p_ch : float or (...) power taken by the DC chopper (machine pu, ``envs.frt.chopper_power``).
    """
    z = np.asarray(z, dtype=float)
    v_t = np.asarray(v_t, dtype=float)
    f = (frt or _NO_FRT).packed
    if _one(z) and _one(v_t) and np.size(pr) == 1 and np.size(p_ch) == 1:
        vdc, xi, iq, id_ = z.ravel().tolist()
        vq, vd = v_t.ravel().tolist()
        return _out(converter_derivatives_s(vdc, xi, iq, id_, vq, vd, _flt(pr), _flt(p_ch), p.packed, f),
                    z.shape[:-1], True)
    cols = (z[..., 0], z[..., 1], z[..., 2], z[..., 3], v_t[..., 0], v_t[..., 1], np.asarray(pr, dtype=float),
            np.asarray(p_ch, dtype=float))
    if f[F_IGLIM] != 0.0:    # the limit branches on values: one element at a time
        return _out(elementwise(python_form(converter_derivatives_s), *cols, const=(p.packed, f)), None, False)
    return _out(python_form(converter_derivatives_s)(*cols, p.packed, f), None, False)


_NO_FRT = FRTParams()


def converter_initialise(v_t, pr, p: ConverterParams) -> np.ndarray:
    """Steady state with ``vdc = vdc_ref`` and ``Pc_dc = Pr`` (the GSC passes the rotor power).

    The active current solves ``R_g (i_p^2 + i_r^2) + |V| i_p = Pr``; then
    ``xi = (i_p - feed-forward)/Ki`` and ``i_g = i_p [Vq, Vd]/|V| + i_r [-Vd, Vq]/|V|``.
    """
    v = _finite_vec("v_t", v_t, 2)
    pr = _finite_scalar("pr", pr)
    vm = math.hypot(v[0], v[1])
    if vm < 1e-9:
        raise ValueError(f"terminal voltage must be non-zero to initialise the GSC, got {v}")
    ir = p.q_current
    r = p.r_choke
    if r > 0:
        disc = vm * vm + 4.0 * r * (pr - r * ir * ir)
        if disc < 0:
            raise ValueError(f"rotor power {pr} cannot be passed at |V| = {vm} through R = {r}")
        ip = (-vm + math.sqrt(disc)) / (2.0 * r)
    else:
        ip = pr / vm
    ff = pr / vm if p.feedforward else 0.0
    xi = (ip - ff) / p.ki
    ig = np.array([ip * v[0] - ir * v[1], ip * v[1] + ir * v[0]]) / vm
    return np.array([p.vdc_ref, xi, ig[0], ig[1]])


def dc_overvoltage(z, p: ConverterParams):
    """True where the DC voltage exceeds the trip level ``vdc_trip`` (1900 V)."""
    return python_form(dc_overvoltage_s)(np.asarray(z)[..., 0], p.packed)
