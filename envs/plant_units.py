"""What the plant is made of: the state layout, the units (one generator with its controls) and
the tables the compiled kernel reads.

Public API
----------
:class:`StateLayout`, :class:`DfigUnit`, :class:`SgUnit`, :func:`params_from_case`,
:func:`unit_tables`, :func:`networks`.
"""
from __future__ import annotations

import numpy as np

from envs.plant_kernel import Networks, Units

__all__ = ["StateLayout", "DfigUnit", "SgUnit", "params_from_case", "unit_tables", "networks"]


class StateLayout:
    """Names and slices of the flat state vector.

    The state is one float64 array; every generator owns one contiguous block, made of the
    blocks of its components in a fixed order (machine first, then its controls). Every entry is
    named ``"<generator>.<state>"`` (e.g. ``"WF.omega_r"``, ``"G1.delta"``).

    Parameters
    ----------
    blocks : sequence of (block name, tuple of state names)
        Block names are ``"<generator>/<component>"`` (e.g. ``"WF/dfig"``, ``"G1/avr"``).
    """

    def __init__(self, blocks):
        self.blocks: dict[str, slice] = {}
        names: list[str] = []
        for block, states in blocks:
            if block in self.blocks:
                raise ValueError(f"duplicate state block {block!r}")
            gen = block.split("/")[0]
            start = len(names)
            names.extend(f"{gen}.{s}" for s in states)
            self.blocks[block] = slice(start, len(names))
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"duplicate state names {dup}")
        self.names: tuple[str, ...] = tuple(names)
        self._index = {n: i for i, n in enumerate(names)}

    @property
    def size(self) -> int:
        """Number of states."""
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of state ``name`` (``"<generator>.<state>"``)."""
        from envs.errors import UnknownNameError

        try:
            return self._index[name]
        except KeyError:
            raise UnknownNameError(f"unknown state {name!r}; known states: {', '.join(self.names)}") from None

    def block(self, name: str) -> slice:
        """Slice of block ``name`` (``"<generator>/<component>"``)."""
        from envs.errors import UnknownNameError

        try:
            return self.blocks[name]
        except KeyError:
            raise UnknownNameError(f"unknown state block {name!r}; known blocks: {', '.join(self.blocks)}") from None

    def generator_slice(self, gen: str) -> slice:
        """The contiguous slice of every state of generator ``gen``."""
        sl = [s for b, s in self.blocks.items() if b.split("/")[0] == gen]
        if not sl:
            from envs.errors import UnknownNameError

            raise UnknownNameError(f"unknown generator {gen!r} in the state layout")
        return slice(sl[0].start, sl[-1].stop)

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"StateLayout({len(self.names)} states: {', '.join(self.blocks)})"




_DFIG_NAMES = ("omega_r", "Eq", "Ed")
_RSC_NAMES = ("rsc_xi_p", "rsc_xi_q", "rsc_xi_v", "rsc_xi_ip", "rsc_xi_in", "rsc_pr_f")
_CONV_NAMES = ("vdc", "dc_xi", "igq", "igd")
_PITCH_NAMES = ("beta", "pitch_xi")


def params_from_case(cls, gen, block, **extra):
    """A component-parameter dataclass from a case generator's parameter block ``block``
    (``Generator.overrides``: validated by ``envs.case``) on top of the defaults, plus ``extra``
    fields the plant sets itself (ratings, modes)."""
    from envs.errors import CaseError

    kw = {**gen.overrides(block), **extra}
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:
        raise CaseError(f"generator {gen.name}: bad {block} parameters for {cls.__name__}: {exc}") from None


class DfigUnit:
    """One DFIG with its turbine, pitch, converter, (built-in) rotor-side PI and fault
    ride-through (``envs.frt``; ``frt`` its parameters)."""

    kind = "dfig"

    FRT_MEASUREMENTS = ("crowbar", "chopper")
    """Measurements added after ``Plant.DFIG_MEASUREMENTS`` when the unit has the crowbar or the
    chopper: their switch states (1.0 on, 0.0 off)."""

    def __init__(self, name, pos, params, turbine, pitch, conv, rsc, external, frt=None):
        from envs.frt import FRTParams

        self.name, self.pos = name, pos
        self.p, self.tp, self.pp, self.cp, self.rp = params, turbine, pitch, conv, rsc
        self.frt = FRTParams() if frt is None else frt
        self.external = external
        self.act = None  # (i_vqr, i_vdr) into the action vector when external

    @property
    def extra_measurements(self) -> tuple:
        """:attr:`FRT_MEASUREMENTS` when the unit has the crowbar or the chopper, else ()."""
        return self.FRT_MEASUREMENTS if self.frt.has_states else ()

    @classmethod
    def initialise(cls, g, k, v, s, external, choke_tol):
        """The unit of case generator ``g`` (position ``k``) at its power-flow terminal voltage
        ``v`` (complex, system frame) and power ``s`` (complex, machine base): parameters,
        operating point ``op``, wind speed ``wind0`` and slip ``slip0`` that hold it, the RSC
        voltage reference ``v_ref``, the initial state blocks ``x0_parts`` and the stator
        impedance ``z_sys`` on the system base. ``choke_tol``: ``Plant.CHOKE_LOSS_TOL``."""
        from envs.constants import S_BASE
        from envs.converter import ConverterParams, converter_initialise
        from envs.dfig import DFIGParams, dfig_initialise_total, dfig_z_dq
        from envs.frt import N_STATES as N_FRT, FRTParams
        from envs.rsc_pi import RSCPIParams, rsc_pi_initialise
        from envs.turbine import PitchParams, TurbineParams, mppt_speed, pitch_initialise, wind_for_power

        x0_parts = {}
        nt = g.n_turbines
        if nt is not None and float(nt).is_integer():
            st = g.turbine_mva or g.mva / nt
            p = params_from_case(DFIGParams, g, "params", n_turbines=int(nt), s_rated_mva=st)
        else:  # a fractional aggregate: one "turbine" of the whole rating (same per-unit model)
            st = g.turbine_mva or g.mva
            p = params_from_case(DFIGParams, g, "params", n_turbines=1, s_rated_mva=g.mva)
        tp, pp = TurbineParams(), PitchParams()
        cp_ = params_from_case(ConverterParams, g, "converter", s_rated_mva=st)
        if g.q_mode == "voltage":
            rp = params_from_case(RSCPIParams, g, "rsc", mode="voltage")
        else:
            rp = params_from_case(RSCPIParams, g, "rsc", mode="pf", power_factor=abs(g.pf),
                                   pf_sign=1.0 if g.pf > 0 else -1.0)
        fp = params_from_case(FRTParams, g, "frt", vdc_nom=cp_.vdc_nom, v_stator_kv=p.v_rated_kv)
        u = cls(g.name, k, p, tp, pp, cp_, rp, external, fp)
        v_qd = np.array([v.real, -v.imag])
        p_grid = s.real  # Ps + Pc at the terminal (the power flow's P)
        # The GSC delivers Pc = Pr - R_g |i_g|^2 with Q = 0 (q_current = 0), so Qs = Q_gen
        # and Ps + Pr = p_grid + R_g |i_g|^2; under MPPT Ps + Pr = Pref(omega_r). A fixed
        # point on the small choke loss (a few iterations; 1e-14 pu).
        loss = 0.0
        for _ in range(50):
            pe = p_grid + loss
            omega = mppt_speed(wind_for_power(pe, tp, 0.0), tp, 0.0)
            op = dfig_initialise_total(v_qd, pe, s.imag, omega, p)
            zc = converter_initialise(op.v_t, op.pr, cp_)
            new = cp_.r_choke * (zc[2] ** 2 + zc[3] ** 2)
            if abs(new - loss) < choke_tol:
                break
            loss = new
        u.wind0 = wind_for_power(pe, tp, op.tm * omega - pe)
        u.slip0 = 1.0 - omega
        u.op = op
        u.choke_loss = loss
        x0_parts[f"{g.name}/dfig"] = op.x
        x0_parts[f"{g.name}/conv"] = zc
        x0_parts[f"{g.name}/pitch"] = pitch_initialise(0.0, omega, pp)
        if fp.has_states:   # crowbar and chopper off at the operating point
            x0_parts[f"{g.name}/frt"] = np.zeros(N_FRT)
        if not u.external:
            ri = rsc_pi_initialise(op, p, rp)
            x0_parts[f"{g.name}/rsc"] = ri.w
            u.v_ref = ri.v_ref
        else:
            u.v_ref = float(np.hypot(*op.v_t))
        u.z_sys = dfig_z_dq(p) * S_BASE / g.mva
        u.x0_parts = x0_parts
        return u

    def blocks(self):
        b = [(f"{self.name}/dfig", _DFIG_NAMES)]
        if not self.external:
            b.append((f"{self.name}/rsc", _RSC_NAMES))
        b += [(f"{self.name}/conv", _CONV_NAMES), (f"{self.name}/pitch", _PITCH_NAMES)]
        if self.frt.has_states:
            from envs.frt import STATE_NAMES

            b.append((f"{self.name}/frt", STATE_NAMES))
        return b

    def bind(self, layout):
        self.i_m = layout.block(f"{self.name}/dfig")
        self.i_r = layout.block(f"{self.name}/rsc") if not self.external else None
        self.i_c = layout.block(f"{self.name}/conv")
        self.i_p = layout.block(f"{self.name}/pitch")
        self.i_f = layout.block(f"{self.name}/frt") if self.frt.has_states else None


class SgUnit:
    """One synchronous machine with exciter/AVR, optional PSS and optional governor (``governor``
    None: constant mechanical power ``p_ref``)."""

    kind = "sg"

    def __init__(self, name, pos, params, exciter, pss, governor, external):
        self.name, self.pos = name, pos
        self.p, self.ep, self.sp, self.gp = params, exciter, pss, governor
        self.external = external
        self.act = None  # index of Efd in the action vector when external

    @classmethod
    def initialise(cls, g, k, v, s, external):
        """The unit of case generator ``g`` (position ``k``) at its power-flow terminal voltage
        ``v`` and power ``s`` (machine base): parameters, operating point ``op``, the AVR voltage
        reference ``v_ref``, the mechanical-power reference ``p_ref``, the initial state blocks
        ``x0_parts`` and the stator impedance ``z_sys`` on the system base."""
        from envs.constants import S_BASE
        from envs.sg import SGParams, sg_initialise, sg_terminal_voltage, sg_z_dq
        from envs.sg_controls import (ExciterParams, GovernorParams, PSSParams, exciter_initialise,
                                      governor_initialise, pss_initialise)

        x0_parts = {}
        p = params_from_case(SGParams, g, "params", s_mva=g.mva)
        ep = params_from_case(ExciterParams, g, "exciter")
        sp = params_from_case(PSSParams, g, "pss") if g.control == "avr-pss" else None
        gp = None if g.overrides("governor") is None else params_from_case(GovernorParams, g, "governor")
        u = cls(g.name, k, p, ep, sp, gp, external)
        op = sg_initialise([v.real, v.imag], s.real, s.imag, p)
        u.op = op
        x0_parts[f"{g.name}/sg"] = op.x
        u.v_ref = 0.0
        if not u.external:
            vmag = float(np.hypot(*sg_terminal_voltage(op.x, op.i_t, p)))
            za, u.v_ref = exciter_initialise(vmag, float(op.u[0]), ep)
            x0_parts[f"{g.name}/avr"] = za
            if sp is not None:
                x0_parts[f"{g.name}/pss"] = pss_initialise(sp)
        if gp is not None:
            zg, u.p_ref = governor_initialise(float(op.pm), gp)
            x0_parts[f"{g.name}/gov"] = zg
        else:  # no governor: the mechanical power stays at its operating-point value
            u.p_ref = float(op.pm)
        u.z_sys = sg_z_dq(p) * S_BASE / g.mva
        u.x0_parts = x0_parts
        return u

    def blocks(self):
        b = [(f"{self.name}/sg", self.p.state_names)]
        if not self.external:
            b.append((f"{self.name}/avr", ("avr_vm",)))
            if self.sp is not None:
                b.append((f"{self.name}/pss", ("pss_xw", "pss_x1", "pss_x2")))
        if self.gp is not None:
            b.append((f"{self.name}/gov", ("gov_pgv", "gov_pm")))
        return b

    def bind(self, layout):
        self.i_m = layout.block(f"{self.name}/sg")
        self.i_a = layout.block(f"{self.name}/avr") if not self.external else None
        self.i_s = layout.block(f"{self.name}/pss") if (not self.external and self.sp is not None) else None
        self.i_g = layout.block(f"{self.name}/gov") if self.gp is not None else None


def unit_tables(plant) -> Units:
    """The kernel's unit tables (``envs.plant_kernel.Units``) of a plant, built from each
    component's packed parameters (a defaults object gives a table's width when no unit has it)."""
    from envs.constants import S_BASE
    from envs.converter import ConverterParams
    from envs.dfig import DFIGParams
    from envs.frt import FRTParams
    from envs.rsc_pi import RSCPIParams, rsc_pi_pack
    from envs.sg import SGParams
    from envs.sg_controls import ExciterParams, GovernorParams, PSSParams
    from envs.turbine import PitchParams, TurbineParams

    def table(vals, default):
        return np.array(vals, dtype=float).reshape(len(vals), len(default))

    dfig, sg = plant.dfig_units, plant.sg_units
    d_idx = [(u.pos, u.i_m.start, -1 if u.external else u.i_r.start, u.i_c.start, u.i_p.start,
              *(u.act if u.external else (-1, -1)), -1 if u.i_f is None else u.i_f.start) for u in dfig]
    s_idx = [(u.pos, u.i_m.start, -1 if u.i_a is None else u.i_a.start, -1 if u.i_s is None else u.i_s.start,
              -1 if u.i_g is None else u.i_g.start, u.act if u.external else -1, u.p.n_states) for u in sg]
    pss0, gov0 = PSSParams().packed, GovernorParams().packed
    m_off = np.zeros(plant.n_gen, dtype=np.int64)
    for g, sl in plant.measurement_slices.items():
        m_off[plant.gen_names.index(g)] = sl.start
    return Units(
        d_idx=np.array(d_idx, dtype=np.int64).reshape(len(dfig), 8),
        d_dfig=table([u.p.packed for u in dfig], DFIGParams().packed),
        d_rsc=table([rsc_pi_pack(u.p, u.rp) for u in dfig], rsc_pi_pack(DFIGParams(), RSCPIParams())),
        d_conv=table([u.cp.packed for u in dfig], ConverterParams().packed),
        d_turb=table([u.tp.packed for u in dfig], TurbineParams().packed),
        d_pitch=table([u.pp.packed for u in dfig], PitchParams().packed),
        d_aux=table([(plant.s_mach[u.pos] / S_BASE, u.v_ref) for u in dfig], (0.0, 0.0)),
        s_idx=np.array(s_idx, dtype=np.int64).reshape(len(sg), 7),
        s_sg=table([u.p.packed for u in sg], SGParams().packed),
        s_exc=table([u.ep.packed for u in sg], ExciterParams().packed),
        s_pss=table([u.sp.packed if u.sp is not None else np.zeros_like(pss0) for u in sg], pss0),
        s_gov=table([u.gp.packed if u.gp is not None else np.zeros_like(gov0) for u in sg], gov0),
        s_aux=table([(u.v_ref, u.p_ref) for u in sg], (0.0, 0.0)),
        to_mach=np.ascontiguousarray(plant._to_mach, dtype=float), m_off=m_off,
        d_frt=table([u.frt.packed for u in dfig], FRTParams().packed))


def networks(solvers) -> Networks:
    """The kernel's stacked network configurations (``envs.plant_kernel.Networks``)."""
    n2 = solvers[0].y_src.shape[0]
    return Networks(
        y_src=np.stack([s.y_src for s in solvers]),
        m0_inv=np.stack([s.m0_inv if s.m0_inv is not None else np.zeros((n2, n2)) for s in solvers]),
        g_rot=np.stack([s.g_rot for s in solvers]),
        stack=np.stack([s.stack_ext for s in solvers]),
        has_inv=np.array([s.m0_inv is not None for s in solvers], dtype=np.bool_),
        rot=np.ascontiguousarray(solvers[0].rot_idx, dtype=np.int64))
