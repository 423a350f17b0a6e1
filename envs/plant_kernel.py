"""The compiled plant: the right-hand side over all units, the RK4 step of a control interval and
the termination test, composed of the components' compiled scalar equations.

Nothing here states a component equation: every machine, control, converter and turbine equation
is the component module's scalar function (``envs.dfig``, ``envs.frt``, ``envs.rsc_pi``, ``envs.converter``,
``envs.turbine``, ``envs.sg``, ``envs.sg_controls``); the stator-network solve (S1) is
``envs.stator_network.network_currents``. This module only wires them: which state feeds which
function, where each derivative goes. ``envs.system.Plant`` builds the tables (:class:`Units`)
once and calls :func:`plant_rhs`, :func:`plant_advance` and :func:`plant_termination`; the
same functions run as plain Python with ``NUMBA_DISABLE_JIT=1`` (``tests/test_plant_kernel.py``).

Tables (one row per unit, in the plant's DFIG / SG order)
--------------------------------------------------------
``d_idx`` (nd, 8) int64: generator position, first index of the machine, RSC (-1: external),
converter and pitch blocks, the two action indices (-1: built-in control) and the first index
of the fault-ride-through states (``envs.frt``; -1: none);
``d_par``: the packed parameters of the machine (``DFIGParams.packed``), RSC
(``rsc_pi_pack``), converter (``ConverterParams.packed``), turbine (``TurbineParams.packed``)
and pitch (``PitchParams.packed``), each (nd, k); ``d_aux`` (nd, 2): ``S_mach/S_BASE`` and the
RSC's voltage reference; ``d_frt`` (nd, k): ``FRTParams.packed``. ``s_idx`` (ns, 7): position,
machine, AVR (-1: external), PSS (-1: none), governor (-1: none), action index (-1), number of
machine states (6 subtransient, 3 one-axis); ``s_par``: ``SGParams``, ``ExciterParams``,
``PSSParams``, ``GovernorParams`` packed (zeros where absent); ``s_aux`` (ns, 2): voltage
reference and mechanical-power reference. ``to_mach`` (n_gen,): ``S_BASE/S_mach``. ``m_off``
(n_gen,): each generator's first entry in the measurement vector.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from envs.converter import C_VDC_NOM, converter_derivatives_s, dc_overvoltage_s
from envs.integrate import rk4_combine, rk4_stage
from envs.dfig import (dfig_derivatives_s, dfig_rotor_current_s, dfig_rotor_power_s, dfig_terminal_voltage_s,
                        stator_power_s)
from envs.frt import S_CB_ON, S_CB_TIME, S_CH_ON, chopper_power_s, crowbar_voltage_s, frt_switch_s, rotor_voltage_limit_s
from envs.rsc_pi import rsc_pi_blocked_s, rsc_pi_q_reference_s, rsc_pi_s
from envs.scalar import njit
from envs.sg import sg_derivatives_s, sg_emf_s, sg_outputs_s, sg_terminal_voltage_s
from envs.sg_controls import exciter_derivatives_s, exciter_efd_s, governor_derivatives_s, pss_s
from envs.stator_network import network_currents
from envs.turbine import aero_torque_s, mppt_power_s, pitch_derivatives_s

__all__ = ["Units", "Networks", "pack_plant", "unpack_plant", "plant_rhs", "plant_units_rhs", "plant_advance", "plant_advance_batch",
           "plant_measure_batch", "plant_termination",
           "frt_switch",
           "OK", "TERMINATED", "NON_FINITE", "SINGULAR",
           "NONE", "SYNCHRONISM", "TRIP", "COLLAPSE"]

OK, TERMINATED, NON_FINITE, SINGULAR = 0, 1, 2, 3
"""Status of :func:`plant_rhs` / :func:`plant_advance`: done; stopped by the termination test;
the state became non-finite; the network matrix is singular."""

NONE, SYNCHRONISM, TRIP, COLLAPSE = 0, 1, 2, 3
"""Codes of :func:`plant_termination`: none; SG rotor-angle spread above 180 degrees; a DC-link
voltage above its trip level; a DC-link voltage below the model's validity."""


class Units(NamedTuple):
    """The unit tables of the module docstring (numpy arrays, read by the compiled functions)."""

    d_idx: np.ndarray
    d_dfig: np.ndarray
    d_rsc: np.ndarray
    d_conv: np.ndarray
    d_turb: np.ndarray
    d_pitch: np.ndarray
    d_aux: np.ndarray
    s_idx: np.ndarray
    s_sg: np.ndarray
    s_exc: np.ndarray
    s_pss: np.ndarray
    s_gov: np.ndarray
    s_aux: np.ndarray
    to_mach: np.ndarray
    m_off: np.ndarray
    d_frt: np.ndarray


class Networks(NamedTuple):
    """Every network configuration of the event schedule, stacked on the first axis
    (``envs.stator_network.StatorNetworkSolver`` of each): ``y_src`` (nt, 2n, 4n), ``m0_inv``
    (nt, 2n, 2n; zeros where not factorised), ``g_rot`` (nt, 2 n_rot, 2n, 2), ``stack``
    (nt, 1 + 2 n_rot, 4 n^2), ``has_inv``
    (nt,) bool, and the positions ``rot`` (n_rot,) of the rotating generators."""

    y_src: np.ndarray
    m0_inv: np.ndarray
    g_rot: np.ndarray
    stack: np.ndarray
    has_inv: np.ndarray
    rot: np.ndarray


_N_FLOAT = 17    # float tables: the 13 of Units (field order), then y_src, m0_inv, g_rot, stack of Networks
_N_INT = 5       # int tables: d_idx, s_idx, m_off of Units, then has_inv, rot of Networks


def pack_plant(units: Units, nets: Networks):
    """``(fp, ip)``: every table of ``units`` and ``nets`` in one float64 and one int64 vector
    (a compiled call checks the type of each argument, ~0.3 us per array: two vectors instead of
    twenty). ``ip`` starts with a header: ``(offset, rows, columns)`` of each float table in
    ``fp`` and of each int table in ``ip``, then ``(n_topologies, 2 n_gen, 1 + 2 n_rot)``;
    :func:`unpack_plant` returns the views."""
    def two_d(t):
        return t if t.ndim == 2 else t.reshape(1, t.size) if t.ndim == 1 else t.reshape(t.shape[0], t[0].size)

    ftabs = [two_d(t) for t in units if t.dtype.kind == "f"]
    ftabs += [two_d(nets.y_src), two_d(nets.m0_inv), two_d(nets.g_rot), two_d(nets.stack)]
    itabs = [two_d(t) for t in units if t.dtype.kind != "f"]
    itabs += [two_d(nets.has_inv.astype(np.int64)), two_d(nets.rot)]
    if len(ftabs) != _N_FLOAT or len(itabs) != _N_INT:
        raise TypeError(f"pack_plant: expected {_N_FLOAT} float and {_N_INT} int tables, got {len(ftabs)} "
                        f"and {len(itabs)}")
    head, off = [], 0
    for t in ftabs:
        head += [off, t.shape[0], t.shape[1]]
        off += t.size
    ioff = 3 * (_N_FLOAT + _N_INT + 1)
    for t in itabs:
        head += [ioff, t.shape[0], t.shape[1]]
        ioff += t.size
    head += [nets.y_src.shape[0], nets.y_src.shape[1], nets.stack.shape[1]]
    fp = np.concatenate([np.ascontiguousarray(t, dtype=float).ravel() for t in ftabs])
    ip = np.concatenate([np.array(head, dtype=np.int64)]
                        + [np.ascontiguousarray(t, dtype=np.int64).ravel() for t in itabs])
    return fp, ip


@njit
def _ftab(fp, ip, i):
    o, r, c = ip[3 * i], ip[3 * i + 1], ip[3 * i + 2]
    return fp[o:o + r * c].reshape((r, c))


@njit
def _itab(ip, j):
    h = 3 * (_N_FLOAT + j)
    o, r, c = ip[h], ip[h + 1], ip[h + 2]
    return ip[o:o + r * c].reshape((r, c))


@njit
def unpack_plant(fp, ip):
    """``(Units, Networks)``: views into the vectors of :func:`pack_plant`."""
    h = 3 * (_N_FLOAT + _N_INT)
    nt, n2, nk = ip[h], ip[h + 1], ip[h + 2]
    u = Units(_itab(ip, 0), _ftab(fp, ip, 0), _ftab(fp, ip, 1), _ftab(fp, ip, 2), _ftab(fp, ip, 3),
              _ftab(fp, ip, 4), _ftab(fp, ip, 5), _itab(ip, 1), _ftab(fp, ip, 6), _ftab(fp, ip, 7),
              _ftab(fp, ip, 8), _ftab(fp, ip, 9), _ftab(fp, ip, 10), _ftab(fp, ip, 11)[0], _itab(ip, 2)[0],
              _ftab(fp, ip, 12))
    nr = (nk - 1) // 2
    net = Networks(_ftab(fp, ip, 13).reshape((nt, n2, 2 * n2)), _ftab(fp, ip, 14).reshape((nt, n2, n2)),
                   _ftab(fp, ip, 15).reshape((nt, 2 * nr, n2, 2)), _ftab(fp, ip, 16).reshape((nt, nk, n2 * n2)),
                   _itab(ip, 3)[0] != 0, _itab(ip, 4)[0])
    return u, net


@njit
def plant_rhs(x, a, wind, fp, ip, k, dx, meas, rec, want):
    """``dx/dt`` of the plant at ``x`` with the network configuration ``k`` into ``dx``.

    ``a`` the actions, ``wind`` (nd,) the wind speeds (m/s), ``fp, ip`` the tables of
    :func:`pack_plant`. With ``want`` true, also the measurements into ``meas`` (order
    ``Plant.measurement_names_flat``) and ``[Iq, Id, Vq, Vd]`` of every generator (machine
    frame, machine base) into ``rec`` (n_gen, 4). Returns :data:`OK` or :data:`SINGULAR`.
    """
    u, net = unpack_plant(fp, ip)
    return plant_units_rhs(x, a, wind, u, net, k, dx, meas, rec, want)


@njit
def plant_units_rhs(x, a, wind, u, net, k, dx, meas, rec, want):
    """:func:`plant_rhs` on the unpacked tables ``u`` (:class:`Units`) and ``net``
    (:class:`Networks`): the composition of the component functions."""
    n = u.to_mach.shape[0]
    cs = np.ones(n)
    sn = np.zeros(n)
    e_src = np.zeros(4 * n)              # [E'_XY, I_src] (system base); (S1): (1 + Y Z) I = [Y, -1] e_src
    d_idx = u.d_idx
    for j in range(d_idx.shape[0]):
        pos, m, cb = d_idx[j, 0], d_idx[j, 1], d_idx[j, 3]
        e_src[2 * pos] = x[m + 1]        # T(0) [E'q, E'd] = [E'q, -E'd]
        e_src[2 * pos + 1] = -x[m + 2]
        sc = u.d_aux[j, 0]
        e_src[2 * n + 2 * pos] = x[cb + 2] * sc        # GSC current [X, Y] = [igq, -igd]
        e_src[2 * n + 2 * pos + 1] = -x[cb + 3] * sc
    s_idx = u.s_idx
    for i in range(s_idx.shape[0]):
        pos, m = s_idx[i, 0], s_idx[i, 1]
        c = np.cos(x[m])
        s = np.sin(x[m])
        cs[pos] = c
        sn[pos] = s
        sub = s_idx[i, 6] == 6
        e1, e2 = sg_emf_s(x[m + 1], x[m + 3] if sub else 0.0, x[m + 4] if sub else 0.0,
                          x[m + 5] if sub else 0.0, u.s_sg[i])
        e_src[2 * pos] = c * e1 + s * e2     # T(delta) [E''q, E''d]
        e_src[2 * pos + 1] = s * e1 - c * e2
    ixy = np.empty(2 * n)
    if not network_currents(e_src, cs, sn, net.rot, net.y_src[k], net.m0_inv[k], net.g_rot[k], net.stack[k],
                            net.has_inv[k], ixy):
        return 3
    tm = u.to_mach

    for j in range(d_idx.shape[0]):
        pos, m, r, cb, pt, a0, a1, fb = (d_idx[j, 0], d_idx[j, 1], d_idx[j, 2], d_idx[j, 3], d_idx[j, 4],
                                         d_idx[j, 5], d_idx[j, 6], d_idx[j, 7])
        dc = u.d_dfig[j]
        rc = u.d_rsc[j]
        cc = u.d_conv[j]
        tc = u.d_turb[j]
        fc = u.d_frt[j]
        iq = ixy[2 * pos] * tm[pos]
        id_ = -ixy[2 * pos + 1] * tm[pos]
        w, eq, ed = x[m], x[m + 1], x[m + 2]
        vq, vd = dfig_terminal_voltage_s(eq, ed, iq, id_, dc)
        pref = mppt_power_s(w, tc)
        crowbar = fb >= 0 and x[fb + S_CB_ON] != 0.0
        if crowbar:     # the RSC blocked, the rotor shorted through R_cb: no rotor power to the DC link
            iqr, idr = dfig_rotor_current_s(eq, ed, iq, id_, dc)
            vqr, vdr = crowbar_voltage_s(iqr, idr, fc)
            if r >= 0:
                dx[r], dx[r + 1], dx[r + 2], dx[r + 3], dx[r + 4], dx[r + 5] = rsc_pi_blocked_s(x[r + 5], rc)
            pr = 0.0
        else:
            if r < 0:
                vqr, vdr, _ = rotor_voltage_limit_s(a[a0], a[a1], x[cb], fc)
            else:
                vqr, vdr, dx[r], dx[r + 1], dx[r + 2], dx[r + 3], dx[r + 4], dx[r + 5] = rsc_pi_s(
                    x[r], x[r + 1], x[r + 2], x[r + 3], x[r + 4], x[r + 5], w, eq, ed, iq, id_, vq, vd, pref,
                    u.d_aux[j, 1], x[cb], dc, rc, fc)
            pr = dfig_rotor_power_s(eq, ed, iq, id_, vqr, vdr, dc)
        p_ch = 0.0
        if fb >= 0:     # the switches are held over the step (plant_advance decides them)
            if x[fb + S_CH_ON] != 0.0:
                p_ch = chopper_power_s(x[cb], fc)
            dx[fb + S_CB_ON] = 0.0
            dx[fb + S_CB_TIME] = 1.0 if crowbar else 0.0
            dx[fb + S_CH_ON] = 0.0
        dx[cb], dx[cb + 1], dx[cb + 2], dx[cb + 3] = converter_derivatives_s(
            x[cb], x[cb + 1], x[cb + 2], x[cb + 3], vq, vd, pr, p_ch, cc, fc)
        tmech = aero_torque_s(w, wind[j], x[pt], tc)
        dx[pt], dx[pt + 1] = pitch_derivatives_s(x[pt], x[pt + 1], w, u.d_pitch[j])
        dx[m], dx[m + 1], dx[m + 2] = dfig_derivatives_s(w, eq, ed, iq, id_, vqr, vdr, tmech, dc)
        if want:    # Plant.DFIG_MEASUREMENTS (and DfigUnit.FRT_MEASUREMENTS)
            ps, qs = stator_power_s(vq, vd, iq, id_)
            vm = np.sqrt(vq * vq + vd * vd)
            qref = rsc_pi_q_reference_s(pref, u.d_aux[j, 1], vm, qs, x[r + 2] if r >= 0 else 0.0,
                                        r >= 0 and rc[0] != 0.0, rc)[0]
            o = u.m_off[pos]
            meas[o], meas[o + 1], meas[o + 2], meas[o + 3], meas[o + 4] = ps, qs, vm, iq, id_
            meas[o + 5], meas[o + 6], meas[o + 7] = w, x[cb] * cc[C_VDC_NOM], pref
            meas[o + 8] = pref - (pr if r < 0 else x[r + 5])
            meas[o + 9] = qref
            if fb >= 0:
                meas[o + 10], meas[o + 11] = x[fb + S_CB_ON], x[fb + S_CH_ON]
            rec[pos, 0], rec[pos, 1], rec[pos, 2], rec[pos, 3] = iq, id_, vq, vd

    for i in range(s_idx.shape[0]):
        pos, m, av, ps_, gv, act = s_idx[i, 0], s_idx[i, 1], s_idx[i, 2], s_idx[i, 3], s_idx[i, 4], s_idx[i, 5]
        sc_ = u.s_sg[i]
        ix, iy = ixy[2 * pos], ixy[2 * pos + 1]
        c, s = cs[pos], sn[pos]
        iq = (c * ix + s * iy) * tm[pos]            # [q, d] = T(delta) [X, Y]
        id_ = (s * ix - c * iy) * tm[pos]
        eq, w = x[m + 1], x[m + 2]
        sub = s_idx[i, 6] == 6
        ed, p1, p2 = (x[m + 3], x[m + 4], x[m + 5]) if sub else (0.0, 0.0, 0.0)
        vq, vd = sg_terminal_voltage_s(eq, ed, p1, p2, iq, id_, sc_)
        if av < 0:
            efd = a[act]
        else:
            vs = 0.0
            if ps_ >= 0:
                vs, dx[ps_], dx[ps_ + 1], dx[ps_ + 2] = pss_s(x[ps_], x[ps_ + 1], x[ps_ + 2], w, u.s_pss[i])
            efd = exciter_efd_s(x[av], vs, u.s_aux[i, 0], u.s_exc[i])
            dx[av] = exciter_derivatives_s(x[av], np.sqrt(vq * vq + vd * vd), u.s_exc[i])
        if gv < 0:
            pm = u.s_aux[i, 1]
        else:
            pm = x[gv + 1]
            dx[gv], dx[gv + 1] = governor_derivatives_s(x[gv], pm, w, u.s_aux[i, 1], u.s_gov[i])
        dd, deq, dw, ded, dp1, dp2 = sg_derivatives_s(eq, w, ed, p1, p2, iq, id_, efd, pm, sc_)
        dx[m], dx[m + 1], dx[m + 2] = dd, deq, dw
        if sub:
            dx[m + 3], dx[m + 4], dx[m + 5] = ded, dp1, dp2
        if want:    # Plant.SG_MEASUREMENTS
            pe, qe = sg_outputs_s(eq, ed, p1, p2, iq, id_, sc_)
            o = u.m_off[pos]
            meas[o], meas[o + 1], meas[o + 2] = pe, qe, np.sqrt(vq * vq + vd * vd)
            meas[o + 3], meas[o + 4], meas[o + 5] = iq, id_, w
            rec[pos, 0], rec[pos, 1], rec[pos, 2], rec[pos, 3] = iq, id_, vq, vd
    return 0


@njit
def plant_termination(x, fp, ip, delta_idx, collapse, protection, synchronism):
    """``(code, unit)``: why an episode must end at ``x`` (the codes :data:`NONE`,
    :data:`SYNCHRONISM`, :data:`TRIP`, :data:`COLLAPSE`) and the DFIG row concerned (-1).

    In this order: the SG rotor-angle spread above 180 degrees (``synchronism``), a DC-link
    voltage above its trip level (``protection``, ``envs.converter.dc_overvoltage_s``), a
    DC-link voltage below ``collapse`` times nominal (always: outside the converter model).
    """
    return _termination(x, unpack_plant(fp, ip)[0], delta_idx, collapse, protection, synchronism)


@njit
def _termination(x, u, delta_idx, collapse, protection, synchronism):
    """:func:`plant_termination` on the unpacked tables."""
    if synchronism and delta_idx.shape[0] >= 2:
        lo = x[delta_idx[0]]
        hi = lo
        for i in delta_idx:
            lo = min(lo, x[i])
            hi = max(hi, x[i])
        if (hi - lo) * (180.0 / np.pi) > 180.0:
            return 1, -1
    d_idx = u.d_idx
    if protection:
        for j in range(d_idx.shape[0]):
            if dc_overvoltage_s(x[d_idx[j, 3]], u.d_conv[j]):
                return 2, j
    for j in range(d_idx.shape[0]):
        nom = u.d_conv[j, C_VDC_NOM]
        if x[d_idx[j, 3]] * nom < collapse * nom:
            return 3, j
    return 0, -1


@njit
def frt_switch(x, u, rec):
    """Decide the fault-ride-through switches of every DFIG that has them (``envs.frt.frt_switch_s``)
    from the state ``x`` and the stator currents ``rec[:, :2]`` (:func:`plant_units_rhs`'s record)
    at the start of an integration step; writes them into ``x``; returns whether any changed."""
    changed = False
    d_idx = u.d_idx
    for j in range(d_idx.shape[0]):
        fb = d_idx[j, 7]
        if fb < 0:
            continue
        pos, m, cb = d_idx[j, 0], d_idx[j, 1], d_idx[j, 3]
        iqr, idr = dfig_rotor_current_s(x[m + 1], x[m + 2], rec[pos, 0], rec[pos, 1], u.d_dfig[j])
        on, t, ch = frt_switch_s(x[fb + S_CB_ON], x[fb + S_CB_TIME], x[fb + S_CH_ON], np.sqrt(iqr * iqr + idr * idr),
                                 x[cb], u.d_frt[j])
        if on != x[fb + S_CB_ON] or t != x[fb + S_CB_TIME] or ch != x[fb + S_CH_ON]:
            changed = True
            x[fb + S_CB_ON], x[fb + S_CB_TIME], x[fb + S_CH_ON] = on, t, ch
    return changed


@njit
def _rk4_work(u, nx):
    """The scratch arrays of :func:`_rk4_step` for tables ``u`` and ``nx`` states: the four
    stages, the stage point, the (empty) measurement and record arrays of a plain evaluation, the
    full ones of the switching evaluation, and whether any DFIG has fault-ride-through switches."""
    switching = False
    for j in range(u.d_idx.shape[0]):
        if u.d_idx[j, 7] >= 0:
            switching = True
    n_meas = 0
    for p in range(u.m_off.shape[0]):
        n_meas = max(n_meas, u.m_off[p] + 12)
    meas = np.empty(0)
    rec = np.empty((0, 4))
    meas1 = np.empty(n_meas) if switching else meas
    rec1 = np.empty((u.m_off.shape[0], 4)) if switching else rec
    return (np.empty(nx), np.empty(nx), np.empty(nx), np.empty(nx), np.empty(nx), meas, rec, meas1, rec1,
            switching)


@njit
def _rk4_step(out, a, wind, u, net, k, h, work):
    """One classical RK4 step of size ``h`` with network configuration ``k``, in place on ``out``
    (``envs.integrate.rk4_stage`` / ``rk4_combine``; the fault-ride-through switches decided at
    its start, :func:`frt_switch`). ``work`` is :func:`_rk4_work`'s. Returns :data:`OK` or
    :data:`SINGULAR`."""
    k1, k2, k3, k4, xs, meas, rec, meas1, rec1, switching = work
    hh = 0.5 * h
    if switching:
        if plant_units_rhs(out, a, wind, u, net, k, k1, meas1, rec1, True) != 0:
            return 3
        if frt_switch(out, u, rec1) and plant_units_rhs(out, a, wind, u, net, k, k1, meas, rec, False) != 0:
            return 3
    elif plant_units_rhs(out, a, wind, u, net, k, k1, meas, rec, False) != 0:
        return 3
    rk4_stage(out, hh, k1, xs)
    if plant_units_rhs(xs, a, wind, u, net, k, k2, meas, rec, False) != 0:
        return 3
    rk4_stage(out, hh, k2, xs)
    if plant_units_rhs(xs, a, wind, u, net, k, k3, meas, rec, False) != 0:
        return 3
    rk4_stage(out, h, k3, xs)
    if plant_units_rhs(xs, a, wind, u, net, k, k4, meas, rec, False) != 0:
        return 3
    rk4_combine(out, h, k1, k2, k3, k4, xs)
    out[:] = xs
    return 0


@njit
def _step_status(out, u, delta_idx, collapse, protection, synchronism):
    """After a step: :data:`NON_FINITE` if ``out`` has a non-finite entry, :data:`TERMINATED` if
    :func:`plant_termination` gives a reason, else :data:`OK`."""
    for i in range(out.shape[0]):
        if not np.isfinite(out[i]):
            return 2
    if _termination(out, u, delta_idx, collapse, protection, synchronism)[0] != 0:
        return 1
    return 0


@njit
def plant_advance(x, a, wind, fp, ip, segs, delta_idx, collapse, protection, synchronism, out):
    """Classical RK4 over the segments ``segs[i] = (a, b, n, k)`` (``n`` equal steps from ``a``
    to ``b`` with network configuration ``k``; ``envs.integrate.segment_grid``), from ``x`` into
    ``out``, by ``envs.integrate.rk4_stage`` / ``rk4_combine`` (as ``envs.integrate.rk4_step``). After every step: a
    non-finite state stops with :data:`NON_FINITE`, a :func:`plant_termination` reason with
    :data:`TERMINATED`. Returns ``(status, t)``, ``t`` the time reached.
    """
    u, net = unpack_plant(fp, ip)
    work = _rk4_work(u, x.shape[0])
    out[:] = x
    t_new = segs[0, 0]
    for g in range(segs.shape[0]):
        ta, tb, ns, k = segs[g, 0], segs[g, 1], int(segs[g, 2]), int(segs[g, 3])
        h = (tb - ta) / ns
        for step in range(ns):
            if _rk4_step(out, a, wind, u, net, k, h, work) != 0:
                return 3, t_new
            t_new = tb if step == ns - 1 else ta + (step + 1) * h
            st = _step_status(out, u, delta_idx, collapse, protection, synchronism)
            if st != 0:
                return st, t_new
    return 0, t_new


@njit
def plant_advance_batch(x, a, wind, fp, f_off, ip, i_off, segs, s_off, delta_idx, collapse, protection,
                        synchronism, active, save_every, rec_x, rec_t, n_rec, status, t_end):
    """:func:`plant_advance` of ``B`` independent scenarios in one call, in place on ``x`` (B, nx).

    Scenario ``b`` has its own state ``x[b]``, actions ``a[b]``, wind speeds ``wind[b]``, tables
    ``fp[f_off[b]:f_off[b + 1]]``, ``ip[i_off[b]:i_off[b + 1]]`` (:func:`pack_plant`) and
    segments ``segs[s_off[b]:s_off[b + 1]]``; ``delta_idx``, ``collapse``, ``protection`` and
    ``synchronism`` are common (one case). Only scenarios with ``active[b]`` are stepped; one
    that stops (status :data:`TERMINATED`, :data:`NON_FINITE`, :data:`SINGULAR`) is marked
    inactive and the others go on. ``status[b]`` and ``t_end[b]`` get each stepped scenario's
    ``(status, t)`` of :func:`plant_advance`.

    Recording (``rec_x`` (B, m, nx), ``rec_t`` (B, m), ``m`` may be 0 for none): the state after
    every ``save_every``-th step of a segment, after a segment's last step and at a stop is
    appended at row ``n_rec[b]`` (``envs.integrate.integrate``'s rule), ``n_rec[b]`` counting on.
    """
    m = rec_x.shape[1]
    for b in range(x.shape[0]):
        if not active[b]:
            continue
        u, net = unpack_plant(fp[f_off[b]:f_off[b + 1]], ip[i_off[b]:i_off[b + 1]])
        out = x[b]
        ab = a[b]
        wb = wind[b]
        work = _rk4_work(u, out.shape[0])
        st = 0
        t_new = segs[s_off[b], 0]
        for g in range(s_off[b], s_off[b + 1]):
            ta, tb, ns, k = segs[g, 0], segs[g, 1], int(segs[g, 2]), int(segs[g, 3])
            h = (tb - ta) / ns
            for step in range(ns):
                if _rk4_step(out, ab, wb, u, net, k, h, work) != 0:
                    st = 3
                    break
                t_new = tb if step == ns - 1 else ta + (step + 1) * h
                st = _step_status(out, u, delta_idx, collapse, protection, synchronism)
                if m > 0 and (st != 0 or step == ns - 1 or (step + 1) % save_every == 0):
                    r = n_rec[b]
                    rec_x[b, r] = out
                    rec_t[b, r] = t_new
                    n_rec[b] = r + 1
                if st != 0:
                    break
            if st != 0:
                break
        status[b] = st
        t_end[b] = t_new
        if st != 0:
            active[b] = False


@njit
def plant_measure_batch(x, k, a, wind, fp, f_off, ip, i_off, p_off, meas):
    """The measurements (:func:`plant_rhs` with ``want``) of many states of ``B`` scenarios:
    rows ``p_off[b]:p_off[b + 1]`` of ``x`` (m, nx) and ``k`` (m,) (each state's network
    configuration) belong to scenario ``b`` (its tables, actions ``a[b]``, wind ``wind[b]``, as
    in :func:`plant_advance_batch`); the measurement vectors go to the same rows of ``meas``.
    Returns :data:`OK` or :data:`SINGULAR`."""
    dx = np.empty(x.shape[1])
    for b in range(f_off.shape[0] - 1):
        u, net = unpack_plant(fp[f_off[b]:f_off[b + 1]], ip[i_off[b]:i_off[b + 1]])
        rec = np.empty((u.to_mach.shape[0], 4))
        for i in range(p_off[b], p_off[b + 1]):
            if plant_units_rhs(x[i], a[b], wind[b], u, net, k[i], dx, meas[i], rec, True) != 0:
                return 3
    return 0
