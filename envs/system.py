"""The assembled dynamic plant: machines, controls, turbines, converters and the network.

See the section "The assembled plant" of ``envs/README.md`` for the state layout, the solve, the
fused kernel, the integrator's step and the choices made.

Stator-network solve (``envs/README.md``, "Generator-terminal network")
----------------------------------------------------------------------
Every generator ``k`` is an EMF behind a real 2x2 impedance in its own [q, d] frame (Eq. 10):
``E'_k = V_k + Z_dq,k I_k`` (machine base). In the network frame (system base) with
``T_k = T(theta_k)`` this is ``E'_XY,k = V_XY,k + Z_XY,k I_XY,k`` with
``Z_XY,k = T_k Z_dq,k T_k * S_BASE / S_k`` and ``I_XY,k`` in system pu. The Kron-reduced network
(Eq. 7-8 inverted: the paper writes ``V = Z_F I``; we use the admittance form) gives the current
injected at each generator terminal, ``I_net = Y_red V``. The injection at a DFIG terminal is the
stator current plus the grid-side-converter current ``I_gsc`` (a known current source at the time
of the evaluation, because the GSC current is a state); at an SG terminal it is the stator
current. Eliminating ``V = E' - Z I``:

    (1 + Y_red Z_XY) I = Y_red E'_XY - I_src,                                  (S1)

one real linear solve of size ``2 n_gen`` per evaluation, exact (no iteration).

Speed: ``T Z T`` with ``T(theta) = R(theta) D`` (``R`` the rotation by theta, ``D = diag(1, -1)``)
equals ``R W R^T`` with ``W = D Z D``. Split ``W`` into its rotation-invariant part
``a 1 + b J`` and its symmetric traceless part ``[[p, q], [q, -p]]``; the latter rotates by
``2 theta``:
``R W R^T = a 1 + b J + cos(2 theta) [[p, q], [q, -p]] + sin(2 theta) [[-q, p], [p, q]]``.
So the system matrix of (S1) is ``M = M0 + sum_k (cos 2theta_k C_k + sin 2theta_k S_k)`` with
``M0, C_k, S_k`` precomputed once per network topology; only a weighted sum and one dense solve
remain per evaluation. DFIG frames are fixed (theta = 0), so with no rotating machine ``M0`` is
factorised (inverted) once per topology.

Public API
----------
``Plant.from_case(case="rps", slip=None, external=None, fast=True) -> Plant``;
``plant.layout`` (:class:`StateLayout`), ``plant.x0``, ``plant.rhs(t, x, actions=None)``,
``plant.segment_rhs(a, b, actions=None)``, ``plant.set_events(events)``,
``plant.switching_times``, ``plant.set_wind_speed(v)``, ``plant.wind_speed``/``wind_speed0``,
``plant.slip0``, ``plant.action_names``/``action0``, ``plant.check_action(a)``,
``plant.measure(t, x, a)``/``measure_flat``/``measure_history``, ``plant.measurement_names``,
``plant.network_solution(x, t) -> (I_T, V_T)``, ``plant.jacobian(x, t, actions)``,
``plant.eigenvalues()``, ``plant.checked_step(dt)``/``step_check(dt)``,
``plant.angle_spread_deg(x)``, ``plant.vdc_volts(x)``, ``plant.termination_reason(x)``,
``plant.validity_reason(x)``, ``plant.turbulent_wind(duration, rng)``; per-unit objects
``plant.dfig_units``/``plant.sg_units`` (parameters ``.p`` and operating point ``.op``);
:class:`StatorNetworkSolver` and :func:`rotation_t`.
"""
from __future__ import annotations

import math
from math import cos, exp, sin, sqrt

import numpy as np
from scipy.linalg.lapack import dgesv as _dgesv  # LAPACK directly: ~1 us against ~7 us for np.linalg.solve at 6x6

from envs.constants import OMEGA0
from envs.errors import SingularNetworkError

__all__ = ["Plant", "StateLayout", "StatorNetworkSolver", "rotation_t"]


def rotation_t(theta: np.ndarray | float) -> np.ndarray:
    """The dq <-> XY matrix ``T(theta) = [[cos, sin], [sin, -cos]]`` (its own inverse); shape (..., 2, 2)."""
    c = np.cos(theta)
    s = np.sin(theta)
    return np.stack([np.stack([c, s], -1), np.stack([s, -c], -1)], -2)


class StatorNetworkSolver:
    """Solves (S1) for one network topology.

    Parameters
    ----------
    y_xy : (2n, 2n) float array
        Kron-reduced admittance in the real interleaved layout ``[X1, Y1, X2, Y2, ...]`` (system pu).
    z_dq : (n, 2, 2) float array
        Each generator's stator impedance in its own [q, d] frame, **system** base.
    rotating : (n,) bool array
        True for a generator whose frame angle theta varies (an SG, theta = delta); False for a
        DFIG (theta = 0).

    Notes
    -----
    :meth:`solve` takes ``e_dq (n, 2)`` (``[E'q, E'd]`` per generator), the angles ``theta (n,)``
    (only the rotating entries are used) and the source currents ``i_src (2n,)`` in XY (system
    pu), and returns the stator currents in XY (system pu).
    """

    def __init__(self, y_xy: np.ndarray, z_dq: np.ndarray, rotating: np.ndarray):
        y_xy = np.asarray(y_xy, dtype=float)
        z_dq = np.asarray(z_dq, dtype=float)
        rot = np.asarray(rotating, dtype=bool)
        n = z_dq.shape[0]
        if y_xy.shape != (2 * n, 2 * n) or z_dq.shape != (n, 2, 2) or rot.shape != (n,):
            raise ValueError(f"shapes: y_xy {y_xy.shape}, z_dq {z_dq.shape}, rotating {rot.shape}; "
                             f"expected ({2 * n}, {2 * n}), ({n}, 2, 2), ({n},)")
        self.n = n
        self.y_xy = y_xy
        self.z_dq = z_dq
        self.rot_idx = np.flatnonzero(rot)
        d = np.diag([1.0, -1.0])
        m0 = np.eye(2 * n)
        cs = []
        sn = []
        for k in range(n):
            blk = slice(2 * k, 2 * k + 2)
            w = d @ z_dq[k] @ d
            if rot[k]:
                a = 0.5 * (w[0, 0] + w[1, 1])
                b = 0.5 * (w[0, 1] - w[1, 0])
                p = 0.5 * (w[0, 0] - w[1, 1])
                q = 0.5 * (w[0, 1] + w[1, 0])
                inv = np.array([[a, b], [-b, a]])
                m0[:, blk] += y_xy[:, blk] @ inv
                c_k = np.zeros((2 * n, 2 * n))
                s_k = np.zeros((2 * n, 2 * n))
                c_k[:, blk] = y_xy[:, blk] @ np.array([[p, q], [q, -p]])
                s_k[:, blk] = y_xy[:, blk] @ np.array([[-q, p], [p, q]])
                cs.append(c_k)
                sn.append(s_k)
            else:  # theta = 0: T = D, Z_XY = D Z D
                m0[:, blk] += y_xy[:, blk] @ w
        self.m0 = m0
        n_rot = self.rot_idx.size
        self.stack = np.concatenate([np.asarray(cs), np.asarray(sn)]).reshape(2 * n_rot, -1) if n_rot else None
        self.m0_inv = None
        if n_rot == 0:
            try:
                self.m0_inv = np.linalg.inv(m0)
            except np.linalg.LinAlgError as exc:
                raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular") from exc
            if not np.all(np.isfinite(self.m0_inv)) or np.linalg.cond(m0) > 1e14:
                raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular")
        self._coef = np.empty(2 * n_rot)
        # for the fused kernel: [Y_red, -1] (rhs of S1 from [E'_XY, I_src]) and [m0; C_k; S_k]
        self.y_src = np.hstack([y_xy, -np.eye(2 * n)])
        self.stack_ext = None if self.stack is None else np.vstack([m0.reshape(1, -1), self.stack])

    def matrix(self, theta: np.ndarray) -> np.ndarray:
        """The system matrix ``1 + Y_red Z_XY(theta)`` of (S1), shape (2n, 2n)."""
        theta = np.asarray(theta, dtype=float)
        return self._matrix_cs(np.cos(theta), np.sin(theta))

    def _matrix_cs(self, c: np.ndarray, s: np.ndarray) -> np.ndarray:
        if self.stack is None:
            return self.m0.copy()
        cr = c[self.rot_idx]
        sr = s[self.rot_idx]
        r = cr.size
        self._coef[:r] = cr * cr - sr * sr  # cos 2 theta
        self._coef[r:] = 2.0 * sr * cr  # sin 2 theta
        return self.m0 + (self._coef @ self.stack).reshape(self.m0.shape)

    def solve(self, e_dq: np.ndarray, theta: np.ndarray, i_src: np.ndarray | None = None) -> np.ndarray:
        """Stator currents ``I_XY`` (2n,) in system pu from (S1).

        Parameters
        ----------
        e_dq : (n, 2) ``[E'q, E'd]`` per generator (its own frame).
        theta : (n,) frame angles (rad); only the rotating generators' entries are used by the
            matrix, all of them by the EMF rotation (give 0 for a DFIG).
        i_src : (2n,) source currents in XY, system pu, or None.
        """
        theta = np.asarray(theta, dtype=float)
        return self.solve_cs(np.asarray(e_dq, dtype=float), np.cos(theta), np.sin(theta), i_src)

    def solve_cs(self, e_dq, c, s, i_src=None):
        """:meth:`solve` with ``cos theta``, ``sin theta`` given (the hot path)."""
        eq = e_dq[:, 0]
        ed = e_dq[:, 1]
        e_xy = np.empty(2 * self.n)
        e_xy[0::2] = c * eq + s * ed
        e_xy[1::2] = s * eq - c * ed
        rhs = self.y_xy @ e_xy
        if i_src is not None:
            rhs = rhs - i_src
        if self.m0_inv is not None:
            return self.m0_inv @ rhs
        try:
            return np.linalg.solve(self._matrix_cs(c, s), rhs)
        except np.linalg.LinAlgError as exc:
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state") from exc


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




# ------------------------------------------------------------------------------------------
# The plant
# ------------------------------------------------------------------------------------------
_SG_NAMES = ("delta", "Eq", "omega")
_DFIG_NAMES = ("omega_r", "Eq", "Ed")
_RSC_NAMES = ("rsc_xi_p", "rsc_xi_q", "rsc_xi_v", "rsc_xi_ip", "rsc_xi_in", "rsc_pr_f")
_CONV_NAMES = ("vdc", "dc_xi", "igq", "igd")
_PITCH_NAMES = ("beta", "pitch_xi")


def _params_from_case(cls, gen, block, **extra):
    """A component-parameter dataclass from a case generator's parameter block ``block``
    (``Generator.overrides``: validated by ``envs.case``) on top of the defaults, plus ``extra``
    fields the plant sets itself (ratings, modes)."""
    from envs.errors import CaseError

    kw = {**gen.overrides(block), **extra}
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:
        raise CaseError(f"generator {gen.name}: bad {block} parameters for {cls.__name__}: {exc}") from None


class _Topology:
    """What the hot path needs for one network configuration (computed once per configuration)."""

    __slots__ = ("network", "solver")

    def __init__(self, network, z_dq_sys, rotating):
        self.network = network
        self.solver = StatorNetworkSolver(network.Y_xy, z_dq_sys, rotating)


class _DfigUnit:
    """One DFIG with its turbine, pitch, converter and (built-in) rotor-side PI."""

    kind = "dfig"

    def __init__(self, name, pos, params, turbine, pitch, conv, rsc, external):
        self.name, self.pos = name, pos
        self.p, self.tp, self.pp, self.cp, self.rp = params, turbine, pitch, conv, rsc
        self.external = external
        self.act = None  # (i_vqr, i_vdr) into the action vector when external

    def blocks(self):
        b = [(f"{self.name}/dfig", _DFIG_NAMES)]
        if not self.external:
            b.append((f"{self.name}/rsc", _RSC_NAMES))
        b += [(f"{self.name}/conv", _CONV_NAMES), (f"{self.name}/pitch", _PITCH_NAMES)]
        return b

    def bind(self, layout):
        self.i_m = layout.block(f"{self.name}/dfig")
        self.i_r = layout.block(f"{self.name}/rsc") if not self.external else None
        self.i_c = layout.block(f"{self.name}/conv")
        self.i_p = layout.block(f"{self.name}/pitch")


class _SgUnit:
    """One synchronous machine with exciter/AVR, optional PSS and optional governor (``governor``
    None: constant mechanical power ``p_ref``)."""

    kind = "sg"

    def __init__(self, name, pos, params, exciter, pss, governor, external):
        self.name, self.pos = name, pos
        self.p, self.ep, self.sp, self.gp = params, exciter, pss, governor
        self.external = external
        self.act = None  # index of Efd in the action vector when external

    def blocks(self):
        b = [(f"{self.name}/sg", _SG_NAMES)]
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


class Plant:
    """The renewable power system as ``dx/dt = f(t, x, u)``: machines, controls and network.

    Build it with :meth:`from_case`. The state vector is laid out by :attr:`layout`
    (:class:`StateLayout`); :attr:`x0` is the initialised operating point, at rest with the
    built-in controls. :meth:`rhs` solves the stator and network equations exactly at every
    evaluation (Eq. S1 of the module docstring).

    Attributes
    ----------
    case : Case
    pf : PowerFlowResult
        The (pre-fault) power flow the plant was initialised from.
    gen_names, gen_kinds : tuple of str
        Generators in case order; kind ``"dfig"`` or ``"sg"``.
    layout : StateLayout
    x0 : (n_x,) array
    external : tuple of str
        Generators whose inputs come from the action (``actions`` in :meth:`rhs`).
    action_names : tuple of str
        ``"<gen>.Vqr", "<gen>.Vdr"`` per external DFIG, ``"<gen>.Efd"`` per external SG, in case
        generator order.
    action0 : (n_action,) array
        The operating-point values of the actions (holding them keeps the plant at rest).
    wind_speed : (n_dfig,) array
        The wind speed (m/s) applied to each DFIG now; ``wind_speed0`` the initial one.
    slip0 : (n_dfig,) array
        Initial slip of each DFIG.
    slip_iterations : int
        Passes of the slip fixed point of :meth:`from_case` (0 without ``slip``).
    switching_times : tuple of float
        Times (s) at which the network changes under the current events.
    fast : bool
        Whether :meth:`rhs` uses the fused scalar kernel (default) or the reference path that
        calls the component modules (``envs.dfig``, ``envs.rsc_pi``, ...) directly. The two are
        equal to rounding (``tests/test_system.py``).
    """

    CHOKE_LOSS_TOL = 1e-14
    """Both choke-loss fixed points of the initialisation (the DFIG operating point, and
    :meth:`from_case` with ``slip``) stop when the loss (pu, machine base, ~1e-5) changes by less
    than this between passes. Reachable in float64: the loss moves by ~1e-3 of a change of the
    power-flow solution, which repeats to the bit once the dispatch does (measured: 0 after 4-5
    passes on ``rps`` at S = -0.2 ... 0.2). The initial slip then equals the requested one to the
    power flow's accuracy (1e-12 on ``rps``: its 1e-10 pu mismatch tolerance), not better."""

    SLIP_MAX_ITER = 20
    """Passes of the :meth:`from_case` slip fixed point before a ``PowerFlowError``."""

    DEFAULT_DT = 0.002
    """Default RK4 step (s); every run checks it against the fastest mode (``checked_step``)."""

    BUILTIN_CONTROLS = {"dfig": ("pi",), "sg": ("avr-pss", "avr")}
    """Case ``control`` names the plant implements (besides ``external``): the rotor-side PI
    cascade for a DFIG; exciter/AVR with (``avr-pss``) or without (``avr``) the PSS for an SG. The
    governor follows the case (``"governor": null`` in a generator's entry: none), whatever the
    control."""

    DFIG_MEASUREMENTS = ("Ps", "Qs", "Vt", "Iq", "Id", "omega_r", "Vdc", "Pref", "Psref", "Qsref")
    SG_MEASUREMENTS = ("Pe", "Qe", "Vt", "Iq", "Id", "omega")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_case(cls, case="rps", slip=None, external=None, fast: bool = True) -> "Plant":
        """Build and initialise the plant of a case.

        Parameters
        ----------
        case : str, path or Case
            A built-in name (``rps``, ``cps``, ``rps-farm``), a JSON path, or a loaded case.
        slip : float or sequence of float, optional
            Start the DFIGs at this slip ``S = 1 - omega_r`` (one value for all or one per DFIG):
            the DFIG dispatch becomes the MPPT power at that speed, and the wind speed that holds
            it there is solved for (``envs.turbine``). Default: the case dispatch, at the speed
            the MPPT characteristic gives for it.
        external : sequence of str, optional
            Generators driven by actions (default: those whose case control is ``external``).
        fast : bool
            Use the fused kernel in :meth:`rhs` (see the class docstring).
        """
        from envs.case import Case, load_case
        from envs.powerflow import solve_power_flow

        c = case if isinstance(case, Case) else load_case(case)
        if slip is None:
            return cls(c, solve_power_flow(c), external=external, fast=fast)
        # the requested speed fixes Ps + Pr = Pref(omega_r); the power flow sees that minus the
        # GSC choke loss, which depends on the solution: a short fixed point on the loss (~1e-5
        # pu; it contracts by ~1e-3 per pass), stopped when the loss repeats to CHOKE_LOSS_TOL
        from envs.errors import PowerFlowError

        target = cls._slip_targets(c, slip)
        loss = np.zeros(len(target))
        for it in range(1, cls.SLIP_MAX_ITER + 1):
            c2 = cls._case_at_slip(c, target, loss)
            plant = cls(c2, solve_power_flow(c2), external=external, fast=fast)
            new = np.array([u.choke_loss for u in plant.dfig_units])
            if np.max(np.abs(new - loss)) < cls.CHOKE_LOSS_TOL:
                plant.slip_iterations = it
                return plant
            loss = new
        raise PowerFlowError(f"slip {list(target)}: the choke-loss fixed point did not settle in "
                             f"{cls.SLIP_MAX_ITER} passes (last change {np.max(np.abs(new - loss)):.2e} "
                             f"pu, tolerance {cls.CHOKE_LOSS_TOL:g})")

    @staticmethod
    def _slip_targets(case, slip):
        from envs.turbine import TurbineParams

        idx = case.dfig_idx
        if not idx:
            raise ValueError(f"slip given but case {case.name!r} has no DFIG")
        s = np.atleast_1d(np.asarray(slip, dtype=float))
        if s.size == 1:
            s = np.repeat(s, len(idx))
        if s.shape != (len(idx),) or not np.all(np.isfinite(s)):
            raise ValueError(f"slip must be one finite number or one per DFIG ({len(idx)}), got {slip!r}")
        tp = TurbineParams()
        for sk in s:
            w = 1.0 - sk
            if not (tp.speed_a < w < tp.speed_d):
                raise ValueError(f"slip {sk} gives omega_r = {w}, outside the MPPT range "
                                 f"({tp.speed_a}, {tp.speed_d}) of the tracking characteristic")
        return s

    @staticmethod
    def _case_at_slip(case, slips, losses):
        from envs.turbine import TurbineParams, mppt_power

        tp = TurbineParams()
        for k, sk, lk in zip(case.dfig_idx, slips, losses):
            case = case.replace_generator(case.generators[k].name, p_pu=float(mppt_power(1.0 - sk, tp)) - float(lk))
        return case

    def __init__(self, case, pf, *, external=None, fast: bool = True):
        from envs.constants import S_BASE
        from envs.converter import ConverterParams, converter_initialise
        from envs.dfig import DFIGParams, dfig_initialise_total, dfig_z_dq
        from envs.errors import UnknownNameError
        from envs.rsc_pi import RSCPIParams, rsc_pi_initialise
        from envs.sg import SGParams, sg_initialise, sg_terminal_voltage, sg_z_dq
        from envs.sg_controls import (ExciterParams, GovernorParams, PSSParams, exciter_initialise,
                                      governor_initialise, pss_initialise)
        from envs.turbine import PitchParams, TurbineParams, mppt_power, mppt_speed, pitch_initialise, wind_for_power

        self.case = case
        self.pf = pf
        self.fast = bool(fast)
        gens = case.generators
        self.gen_names = tuple(g.name for g in gens)
        self.gen_kinds = tuple(g.kind for g in gens)
        n = self.n_gen = len(gens)
        ext = {g.name for g in gens if g.control == "external"} if external is None else set(external)
        unknown = sorted(ext - set(self.gen_names))
        if unknown:
            raise UnknownNameError(f"unknown generator(s) {unknown} in external; known: {list(self.gen_names)}")
        self.external = tuple(g for g in self.gen_names if g in ext)
        for g in gens:
            allowed = self.BUILTIN_CONTROLS[g.kind]
            if g.name not in ext and g.control not in allowed:
                from envs.errors import CaseError

                raise CaseError(f"generator {g.name} ({g.kind}): unknown control {g.control!r}; "
                                f"built-in controls: {', '.join(allowed)}, or 'external'")
        self.dfig_pos = np.array(case.dfig_idx, dtype=int)
        self.sg_pos = np.array(case.sg_idx, dtype=int)
        self.dfig_names = tuple(self.gen_names[k] for k in self.dfig_pos)
        self.sg_names = tuple(self.gen_names[k] for k in self.sg_pos)
        self.s_mach = np.array([g.mva for g in gens], dtype=float)
        v_gen = pf.V[list(case.gen_bus_idx)]
        s_gen = pf.S_gen * S_BASE / self.s_mach  # machine base

        # ---- units, parameters and operating point
        self.units = []
        self.dfig_units, self.sg_units = [], []
        x0_parts = {}
        nd = self.dfig_pos.size
        self.wind_speed0 = np.zeros(nd)
        self.slip0 = np.zeros(nd)
        self.slip_iterations = 0
        for k, g in enumerate(gens):
            v = v_gen[k]
            if g.kind == "dfig":
                nt = g.n_turbines
                if nt is not None and float(nt).is_integer():
                    st = g.turbine_mva or g.mva / nt
                    p = _params_from_case(DFIGParams, g, "params", n_turbines=int(nt), s_rated_mva=st)
                else:  # a fractional aggregate: one "turbine" of the whole rating (same per-unit model)
                    st = g.turbine_mva or g.mva
                    p = _params_from_case(DFIGParams, g, "params", n_turbines=1, s_rated_mva=g.mva)
                tp, pp = TurbineParams(), PitchParams()
                cp_ = _params_from_case(ConverterParams, g, "converter", s_rated_mva=st)
                if g.q_mode == "voltage":
                    rp = _params_from_case(RSCPIParams, g, "rsc", mode="voltage")
                else:
                    rp = _params_from_case(RSCPIParams, g, "rsc", mode="pf", power_factor=abs(g.pf),
                                           pf_sign=1.0 if g.pf > 0 else -1.0)
                u = _DfigUnit(g.name, k, p, tp, pp, cp_, rp, g.name in ext)
                v_qd = np.array([v.real, -v.imag])
                p_grid = s_gen[k].real  # Ps + Pc at the terminal (the power flow's P)
                # The GSC delivers Pc = Pr - R_g |i_g|^2 with Q = 0 (q_current = 0), so Qs = Q_gen
                # and Ps + Pr = p_grid + R_g |i_g|^2; under MPPT Ps + Pr = Pref(omega_r). A fixed
                # point on the small choke loss (a few iterations; 1e-14 pu).
                loss = 0.0
                for _ in range(50):
                    pe = p_grid + loss
                    omega = mppt_speed(wind_for_power(pe, tp, 0.0), tp, 0.0)
                    op = dfig_initialise_total(v_qd, pe, s_gen[k].imag, omega, p)
                    zc = converter_initialise(op.v_t, op.pr, cp_)
                    new = cp_.r_choke * (zc[2] ** 2 + zc[3] ** 2)
                    if abs(new - loss) < self.CHOKE_LOSS_TOL:
                        break
                    loss = new
                j = len(self.dfig_units)
                self.wind_speed0[j] = wind_for_power(pe, tp, op.tm * omega - pe)
                self.slip0[j] = 1.0 - omega
                u.op = op
                u.choke_loss = loss
                x0_parts[f"{g.name}/dfig"] = op.x
                x0_parts[f"{g.name}/conv"] = zc
                x0_parts[f"{g.name}/pitch"] = pitch_initialise(0.0, omega, pp)
                if not u.external:
                    ri = rsc_pi_initialise(op, p, rp)
                    x0_parts[f"{g.name}/rsc"] = ri.w
                    u.v_ref = ri.v_ref
                else:
                    u.v_ref = float(np.hypot(*op.v_t))
                u.z_sys = dfig_z_dq(p) * S_BASE / g.mva
                self.dfig_units.append(u)
            else:
                p = _params_from_case(SGParams, g, "params", s_mva=g.mva)
                ep = _params_from_case(ExciterParams, g, "exciter")
                sp = _params_from_case(PSSParams, g, "pss") if g.control == "avr-pss" else None
                gp = None if g.overrides("governor") is None else _params_from_case(GovernorParams, g, "governor")
                u = _SgUnit(g.name, k, p, ep, sp, gp, g.name in ext)
                op = sg_initialise([v.real, v.imag], s_gen[k].real, s_gen[k].imag, p)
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
                self.sg_units.append(u)
            self.units.append(u)
        self.wind_speed = self.wind_speed0.copy()
        self.pref0 = np.array([mppt_power(1.0 - s, u.tp) for s, u in zip(self.slip0, self.dfig_units)])
        self.vdc_trip_v = min((u.cp.vdc_trip for u in self.dfig_units), default=None)

        # ---- layout and initial state
        blocks = [b for u in self.units for b in u.blocks()]
        self.layout = L = StateLayout(blocks)
        for u in self.units:
            u.bind(L)
        x0 = np.zeros(L.size)
        for name, val in x0_parts.items():
            x0[L.block(name)] = val
        self.x0 = x0

        # ---- actions
        names, a0 = [], []
        for u in self.units:
            if not u.external:
                continue
            if u.kind == "dfig":
                u.act = (len(names), len(names) + 1)
                names += [f"{u.name}.Vqr", f"{u.name}.Vdr"]
                a0 += [float(u.op.u[0]), float(u.op.u[1])]
            else:
                u.act = len(names)
                names.append(f"{u.name}.Efd")
                a0.append(float(u.op.u[0]))
        self.action_names = tuple(names)
        self.action0 = np.array(a0, dtype=float)

        # ---- network
        self._z_sys = np.stack([u.z_sys for u in self.units])
        self._rotating = np.array([u.kind == "sg" for u in self.units])
        self._to_mach = S_BASE / self.s_mach  # I_mach = I_sys * S_BASE / S_mach
        self._delta_idx = np.array([u.i_m.start for u in self.sg_units], dtype=int)
        self._vdc_idx = np.array([u.i_c.start for u in self.dfig_units], dtype=int)
        self._vdc_nom = np.array([u.cp.vdc_nom for u in self.dfig_units], dtype=float)
        self._build_fast()
        # for terminates() and set_wind_speed()
        self._delta_idx_l = self._delta_idx.tolist()
        self._vdc_chk = tuple((u.i_c.start, float(u.cp.vdc_nom), float(u.cp.vdc_trip)) for u in self.dfig_units)
        self._eig0 = None
        self.set_events(())

    # ------------------------------------------------------------------ events and topology
    def set_events(self, events=()) -> None:
        """Apply fault events (``envs.faults.LineFault`` / ``BusFault``): the reduced network of
        every configuration is computed once, here (``envs.faults.network_schedule``)."""
        from envs.faults import network_schedule

        events = tuple(events)
        sched = network_schedule(self.case, self.pf, events)
        built = {}
        topos = []
        for net in sched.networks:
            if id(net) not in built:
                built[id(net)] = _Topology(net, self._z_sys, self._rotating)
            topos.append(built[id(net)])
        self.schedule = sched
        self.events = events
        self._topos = topos
        self.switching_times = tuple(sched.times)

    def topology_index(self, t: float) -> int:
        """Index of the network configuration in force at ``t`` (right-continuous)."""
        return self.schedule.index(t)

    def fault_active(self, t: float) -> bool:
        """Whether any fault event is on at ``t`` (``t_on <= t < t_clear``)."""
        return any(ev.t_on <= t < ev.t_clear for ev in self.events)

    # ------------------------------------------------------------------ inputs
    def check_action(self, actions) -> np.ndarray | None:
        """Validate an action vector (shape ``(n_action,)``, finite); raises ``ActionError``."""
        from envs.errors import ActionError

        n = len(self.action_names)
        if actions is None:
            return None
        try:
            a = np.asarray(actions, dtype=float)
        except (TypeError, ValueError):
            raise ActionError(f"expected a float array of shape ({n},) for {list(self.action_names)}, "
                              f"got {type(actions).__name__}") from None
        if a.shape != (n,):
            raise ActionError(f"expected an action of shape ({n},) for {list(self.action_names)}, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ActionError(f"the action has non-finite entries (expected shape ({n},), all finite): {a}")
        return a

    def set_wind_speed(self, v) -> None:
        """Set the wind speed (m/s) of every DFIG (one value for all, or one per DFIG)."""
        ws = self.wind_speed
        if (type(v) is np.ndarray and v.shape == ws.shape and ws.shape[0] and v.dtype == np.float64
                and np.isfinite(v).all() and v.min() > 0):
            ws[:] = v      # hot path (one value per DFIG given, all valid): the same checks, fewer calls
            return
        v = np.broadcast_to(np.asarray(v, dtype=float), self.wind_speed.shape)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"wind speeds must be finite and > 0 m/s, got {v}")
        self.wind_speed[:] = v

    def turbulent_wind(self, duration: float, rng, params=None):
        """A seeded effective-wind signal ``v(t) -> (n_dfig,)`` (m/s) around :attr:`wind_speed0`
        (``envs.wind.turbulent_wind``, one independent series per DFIG, all from ``rng``)."""
        from envs.wind import TurbulenceParams, turbulent_wind

        p = params or TurbulenceParams()
        series = [turbulent_wind(duration, float(v), p, rng) for v in self.wind_speed0]
        return lambda t: np.array([float(s(t)) for s in series])

    # ------------------------------------------------------------------ right-hand side
    def rhs(self, t: float, x: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """``dx/dt`` at time ``t`` (the network in force at ``t``, right-continuous).

        ``actions``: the inputs of the external generators (:attr:`action_names`); None holds their
        operating-point values :attr:`action0`. Built-in controls act on the other generators. The
        wind speed is :attr:`wind_speed`. This is the function to differentiate for a
        linearisation (LIN: ``envs.linearize``).
        """
        solver = self._topos[self.schedule.index(t)].solver
        x = np.asarray(x, dtype=float)
        return self._evaluate_fast(x, actions, solver) if self.fast else self._evaluate_ref(x, actions, solver)

    def segment_rhs(self, a: float, b: float, actions: np.ndarray | None = None):
        """``f(t, x)`` with the network of the open interval ``(a, b)`` fixed (for ``integrate``)."""
        solver = self._topos[self.schedule.index(0.5 * (a + b))].solver
        ev = self._evaluate_fast if self.fast else self._evaluate_ref
        return lambda t, x: ev(x, actions, solver)

    def network_solution(self, x: np.ndarray, t: float = 0.0):
        """The stator-network solve at ``(t, x)``: ``(I_T, V_T)`` per generator, each ``(n_gen, 2)``
        in the machine's own [q, d] frame (currents on the machine base)."""
        out: dict = {}
        self._evaluate_ref(np.asarray(x, dtype=float), None, self._topos[self.schedule.index(t)].solver, out)
        return out["i_t"], out["v_t"]

    def _network_ref(self, x, solver):
        from envs.constants import S_BASE
        from envs.converter import gsc_current
        from envs.dfig import dfig_emf
        from envs.sg import sg_emf

        n = self.n_gen
        e = np.zeros((n, 2))
        theta = np.zeros(n)
        isrc = np.zeros(2 * n)
        for u in self.units:
            xm = x[u.i_m]
            if u.kind == "dfig":
                e[u.pos] = dfig_emf(xm, u.p)
                ig = gsc_current(x[u.i_c]) * (self.s_mach[u.pos] / S_BASE)
                isrc[2 * u.pos] = ig[0]       # [X, Y] = T(0) [q, d] = [q, -d]
                isrc[2 * u.pos + 1] = -ig[1]
            else:
                e[u.pos] = sg_emf(xm, u.p)
                theta[u.pos] = xm[0]
        i_xy = solver.solve(e, theta, isrc).reshape(n, 2)
        t = rotation_t(theta)
        i_t = np.einsum("nij,nj->ni", t, i_xy) * self._to_mach[:, None]
        return i_t, e

    def _evaluate_ref(self, x, actions, solver, out=None):
        """Reference right-hand side: every component through its own module's functions."""
        from envs.converter import converter_derivatives
        from envs.dfig import dfig_derivatives, dfig_rotor_power, dfig_terminal_voltage
        from envs.rsc_pi import rsc_pi_evaluate
        from envs.sg import sg_derivatives, sg_terminal_voltage
        from envs.sg_controls import (exciter_derivatives, exciter_efd, governor_derivatives, pss_derivatives,
                                      pss_output)
        from envs.turbine import aero_torque, mppt_power, pitch_derivatives

        i_t, _ = self._network_ref(x, solver)
        dx = np.zeros_like(x)
        a = self.action0 if actions is None else np.asarray(actions, dtype=float)
        v_t = np.zeros((self.n_gen, 2))
        rec = {}
        for j, u in enumerate(self.dfig_units):
            it = i_t[u.pos]
            xm = x[u.i_m]
            omega = xm[0]
            vt = dfig_terminal_voltage(xm, it, u.p)
            pref = float(mppt_power(omega, u.tp))
            if u.external:
                uu = a[list(u.act)]
                pr_f = None
            else:
                w = x[u.i_r]
                uu, dw = rsc_pi_evaluate(w, xm, it, vt, pref, u.v_ref, u.p, u.rp)
                dx[u.i_r] = dw
                pr_f = w[5]
            pr = float(dfig_rotor_power(xm, it, uu, u.p))
            zc = x[u.i_c]
            dx[u.i_c] = converter_derivatives(zc, vt, pr, u.cp)
            zp = x[u.i_p]
            tm = float(aero_torque(omega, self.wind_speed[j], zp[0], u.tp))
            dx[u.i_p] = pitch_derivatives(zp, omega, u.pp)
            dx[u.i_m] = dfig_derivatives(xm, it, uu, tm, u.p)
            v_t[u.pos] = vt
            rec[u.name] = (pref, pr if pr_f is None else pr_f, uu, x[u.i_r] if not u.external else None)
        for u in self.sg_units:
            it = i_t[u.pos]
            xm = x[u.i_m]
            omega = xm[2]
            vt = sg_terminal_voltage(xm, it, u.p)
            if u.external:
                efd = float(a[u.act])
            else:
                za = x[u.i_a]
                if u.sp is not None:
                    zs = x[u.i_s]
                    vs = float(pss_output(zs, omega, u.sp))
                    dx[u.i_s] = pss_derivatives(zs, omega, u.sp)
                else:
                    vs = 0.0
                efd = float(exciter_efd(za, vs, u.v_ref, u.ep))
                dx[u.i_a] = exciter_derivatives(za, float(np.hypot(vt[0], vt[1])), u.ep)
            if u.gp is not None:
                zg = x[u.i_g]
                dx[u.i_g] = governor_derivatives(zg, omega, u.p_ref, u.gp)
                pm = zg[1]
            else:
                pm = u.p_ref
            dx[u.i_m] = sg_derivatives(xm, it, np.array([efd]), pm, u.p)
            v_t[u.pos] = vt
            rec[u.name] = (efd, pm)
        if out is not None:
            out.update(i_t=i_t, v_t=v_t, rec=rec)
        return dx

    # ------------------------------------------------------------------ the fused kernel
    def _build_fast(self):
        """Constants of the fused kernel, read once from the component parameter objects.

        The kernel (:meth:`_evaluate_fast`) re-states, in scalar float arithmetic, exactly the
        equations of ``envs.dfig``, ``envs.rsc_pi``, ``envs.converter``, ``envs.turbine``,
        ``envs.sg`` and ``envs.sg_controls`` (see their docstrings); it exists only for speed
        (a numpy call costs about a microsecond, the plant has about 300 scalar operations). The
        test ``test_fast_kernel_equals_the_component_modules`` compares it with
        :meth:`_evaluate_ref` at random states, so a change in a component that is not carried
        over here fails.
        """
        from envs.constants import OMEGA0, S_BASE
        from envs.rsc_pi import rsc_pi_gains
        from envs.turbine import cp_max

        self._fd = []
        for j, u in enumerate(self.dfig_units):
            p, tp, pp, cp_, rp = u.p, u.tp, u.pp, u.cp, u.rp
            g = rsc_pi_gains(p, rp)
            lam_n, cp_n = cp_max(tp)
            c1, c2, c3, c4, c5, c6 = tp.c
            k = tp.k_opt
            self._fd.append(dict(
                j=j, pos=u.pos, m=u.i_m.start, r=None if u.external else u.i_r.start, c=u.i_c.start,
                pt=u.i_p.start, act=u.act, ext=u.external,
                # machine
                a=1.0 / p.t0p, xd=p.xss - p.xp, k=OMEGA0 * p.xm / p.xrr, inv2h=0.5 / p.h, f=p.f, rs=p.rs,
                xp=p.xp, xm=p.xm, g=p.xm / p.xrr, kff=p.xrr / p.xm,
                # MPPT characteristic
                pm=tp.p_rated_mach, sa=tp.speed_a, sb=tp.speed_b, sc=tp.speed_c, sd=tp.speed_d, kopt=k,
                pb=k * tp.speed_b ** 3, pc=k * tp.speed_c ** 3, pdd=tp.power_d,
                # aerodynamics
                lam_k=lam_n * tp.v_base / tp.omega_base, cc=(c1, c2, c3, c4, c5, c6),
                paero=tp.p_rated_mach * tp.p_base_wind / (cp_n * tp.v_base ** 3),
                # pitch
                kp_b=pp.kp, ki_b=pp.ki, wref=pp.omega_ref, bmax=pp.beta_max, rate=pp.rate_max, tser=pp.t_servo,
                # converter
                vdc_ref=cp_.vdc_ref, kp_dc=cp_.kp, ki_dc=cp_.ki, ff=bool(cp_.feedforward), iqc=cp_.q_current,
                rch=cp_.r_choke, hdc2=2.0 * cp_.h_dc, tcur=cp_.t_current,
                src=self.s_mach[u.pos] / S_BASE,
                # rotor-side PI
                pf=rp.mode == "pf", tanphi=rp.tan_phi, xdr=rp.x_droop, vref=u.v_ref,
                kp_i=g.kp_i, ki_i=g.ki_i, kp_o=g.kp_o, ki_o=g.ki_o, kp_v=g.kp_v, ki_v=g.ki_v, tpr=rp.t_pr,
                vdc_nom=cp_.vdc_nom,
            ))
        self._fs = []
        for u in self.sg_units:
            p, ep, sp, gp = u.p, u.ep, u.sp, u.gp
            self._fs.append(dict(
                pos=u.pos, m=u.i_m.start, av=None if u.external else u.i_a.start,
                ps=None if u.i_s is None else u.i_s.start, gv=None if u.i_g is None else u.i_g.start,
                act=u.act, ext=u.external,
                a=1.0 / p.td0p, xdd=p.xd - p.xdp, xqd=p.xq - p.xdp, inv2h=0.5 / p.h, d=p.d, xdp=p.xdp, xq=p.xq,
                ka=ep.ka, tr=ep.tr, emax=ep.efd_max, emin=ep.efd_min, vref=u.v_ref,
                pss=sp is not None,
                kst=sp.kstab if sp else 0.0, tw=sp.tw if sp else 1.0, r1=sp.t1 / sp.t2 if sp else 0.0,
                t2=sp.t2 if sp else 1.0, r2=sp.t3 / sp.t4 if sp else 0.0, t4=sp.t4 if sp else 1.0,
                vsmax=sp.vs_max if sp else 0.0,
                pref=u.p_ref, rdroop=gp.r if gp else 1.0, tg=gp.tg if gp else 1.0, tt=gp.tt if gp else 1.0,
                gmax=gp.p_max if gp else 0.0, gmin=gp.p_min if gp else 0.0,
            ))
        # the kernel unpacks each unit's constants from a tuple in this (insertion) order
        self._fd_t = [tuple(q.values()) for q in self._fd]
        self._fs_t = [tuple(q.values()) for q in self._fs]
        self._n_rot = len(self.sg_units)
        self._fd_pre = [(q["m"], 2 * q["pos"], q["c"] + 2, q["src"]) for q in self._fd]
        self._fs_pre = [(q["m"], 2 * q["pos"], q["pos"]) for q in self._fs]
        self._cs0 = [1.0] * self.n_gen
        self._sn0 = [0.0] * self.n_gen
        self._to_mach_l = self._to_mach.tolist()

    def _evaluate_fast(self, x, actions, solver, meas=None, as_list=False):
        """The fused kernel: the same right-hand side as :meth:`_evaluate_ref` (see
        :meth:`_build_fast`). One numpy solve of (S1); the rest in float arithmetic. ``x`` may be
        a list of floats; ``as_list`` returns ``dx`` as a list (:meth:`advance`)."""
        xl = x if type(x) is list else x.tolist()
        n2 = 2 * self.n_gen
        # [E'_XY, I_src] side by side: the right-hand side of (S1) is [Y_red, -1] @ this
        v = [0.0] * (2 * n2)
        for m, i2, ig, sc in self._fd_pre:
            v[i2] = xl[m + 1]          # T(0) [E'q, E'd] = [E'q, -E'd]
            v[i2 + 1] = -xl[m + 2]
            v[n2 + i2] = xl[ig] * sc   # GSC current, [X, Y] = [igq, -igd], system base
            v[n2 + i2 + 1] = -xl[ig + 1] * sc
        cs = self._cs0[:]
        sn = self._sn0[:]
        coef = [1.0]
        c2 = []
        for m, i2, pos in self._fs_pre:
            dl = xl[m]
            c = cos(dl)
            s = sin(dl)
            cs[pos] = c
            sn[pos] = s
            v[i2] = c * xl[m + 1]      # T(delta) [E'q, 0]
            v[i2 + 1] = s * xl[m + 1]
            coef.append(c * c - s * s)  # cos 2 delta
            c2.append(2.0 * s * c)      # sin 2 delta
        rhs = solver.y_src @ np.array(v)
        if solver.m0_inv is not None:
            ixy = (solver.m0_inv @ rhs).tolist()
        else:
            mat = (np.array(coef + c2) @ solver.stack_ext).reshape(n2, n2)
            _, _, sol, info = _dgesv(mat, rhs, overwrite_a=1, overwrite_b=1)
            if info != 0:
                raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state")
            ixy = sol.tolist()
        tm_ = self._to_mach_l
        dx = [0.0] * len(xl)
        a = self.action0 if actions is None else actions
        wind = self.wind_speed

        for q in self._fd_t:
            (q_j, q_pos, q_m, q_r, q_c, q_pt, q_act, q_ext, q_a, q_xd, q_k, q_inv2h, q_f, q_rs, q_xp, q_xm,
             q_g, q_kff, q_pm, q_sa, q_sb, q_sc, q_sd, q_kopt, q_pb, q_pc, q_pdd, q_lam_k, q_cc, q_paero,
             q_kp_b, q_ki_b, q_wref, q_bmax, q_rate, q_tser, q_vdc_ref, q_kp_dc, q_ki_dc, q_ff, q_iqc,
             q_rch, q_hdc2, q_tcur, q_src, q_pf, q_tanphi, q_xdr, q_vref, q_kp_i, q_ki_i, q_kp_o, q_ki_o,
             q_kp_v, q_ki_v, q_tpr, q_vdc_nom) = q
            pos, m = q_pos, q_m
            ix, iy = ixy[2 * pos], ixy[2 * pos + 1]
            iq = ix * tm_[pos]
            id_ = -iy * tm_[pos]
            w, eq, ed = xl[m], xl[m + 1], xl[m + 2]
            vq = eq - q_rs * iq - q_xp * id_
            vd = ed + q_xp * iq - q_rs * id_
            # MPPT set point
            if w < q_sa:
                ch = 0.0
            elif w < q_sb:
                ch = q_pb * (w - q_sa) / (q_sb - q_sa)
            elif w < q_sc:
                ch = q_kopt * w * w * w
            elif w < q_sd:
                ch = q_pc + (q_pdd - q_pc) * (w - q_sc) / (q_sd - q_sc)
            else:
                ch = q_pdd
            pref = q_pm * ch
            # rotor current (into the rotor)
            iqr = -ed / q_xm + q_g * iq
            idr = eq / q_xm + q_g * id_
            if q_ext:
                i0, i1 = q_act
                vqr, vdr = float(a[i0]), float(a[i1])
            else:
                r = q_r
                vm = sqrt(vq * vq + vd * vd)
                cq, cd = vq / vm, vd / vm
                ps = vq * iq + vd * id_
                qs = vq * id_ - vd * iq
                ps_ref = pref - xl[r + 5]
                if q_pf:
                    qs_ref = q_tanphi * pref
                    e_v = 0.0
                else:
                    e_v = q_vref - vm - q_xdr * qs
                    qs_ref = q_kp_v * e_v + q_ki_v * xl[r + 2]
                e_p = ps_ref - ps
                e_q = qs_ref - qs
                irp_ref = q_kp_o * e_p + q_ki_o * xl[r]
                irn_ref = q_kp_o * e_q + q_ki_o * xl[r + 1]
                irp = iqr * cq + idr * cd
                irn = -iqr * cd + idr * cq
                kff = (1.0 - w) * q_kff
                e_ip = irp_ref - irp
                e_in = irn_ref - irn
                vrp = q_kp_i * e_ip + q_ki_i * xl[r + 3]
                vrn = q_kp_i * e_in + q_ki_i * xl[r + 4]
                vqr = vrp * cq - vrn * cd + kff * eq
                vdr = vrp * cd + vrn * cq + kff * ed
            pr = -(vqr * iqr + vdr * idr)
            if not q_ext:
                r = q_r
                dx[r] = e_p
                dx[r + 1] = e_q
                dx[r + 2] = e_v
                dx[r + 3] = e_ip
                dx[r + 4] = e_in
                dx[r + 5] = (pr - xl[r + 5]) / q_tpr
            # DC link and GSC
            c0 = q_c
            vdc, xi, igq, igd = xl[c0], xl[c0 + 1], xl[c0 + 2], xl[c0 + 3]
            vmag = sqrt(vq * vq + vd * vd)
            e = vdc - q_vdc_ref
            ip = q_kp_dc * e + q_ki_dc * xi
            if q_ff:
                ip = ip + pr / vmag
            ir = q_iqc
            pc = vq * igq + vd * igd + q_rch * (igq * igq + igd * igd)
            dx[c0] = (pr - pc) / (q_hdc2 * vdc)
            dx[c0 + 1] = e
            dx[c0 + 2] = ((ip * vq - ir * vd) / vmag - igq) / q_tcur
            dx[c0 + 3] = ((ip * vd + ir * vq) / vmag - igd) / q_tcur
            # aerodynamics and pitch
            p0 = q_pt
            beta, bxi = xl[p0], xl[p0 + 1]
            v = float(wind[q_j])
            lam = q_lam_k * w / v
            c1, c2, c3, c4, c5, c6 = q_cc
            inv_li = 1.0 / (lam + 0.08 * beta) - 0.035 / (beta * beta * beta + 1.0)
            cpv = c1 * (c2 * inv_li - c3 * beta - c4) * exp(-c5 * inv_li) + c6 * lam
            tmech = q_paero * cpv * v * v * v / w
            eb = w - q_wref
            raw = q_kp_b * eb + bxi
            hold = (raw >= q_bmax and eb > 0) or (raw <= 0.0 and eb < 0)
            cmd = 0.0 if raw < 0.0 else (q_bmax if raw > q_bmax else raw)
            db = (cmd - beta) / q_tser
            rate = q_rate
            dx[p0] = rate if db > rate else (-rate if db < -rate else db)
            dx[p0 + 1] = 0.0 if hold else q_ki_b * eb
            # machine
            s0 = (1.0 - w) * OMEGA0
            dx[m] = (tmech - eq * iq - ed * id_ - q_f * w) * q_inv2h
            dx[m + 1] = -q_a * (eq + q_xd * id_) - s0 * ed + q_k * vdr
            dx[m + 2] = -q_a * (ed - q_xd * iq) + s0 * eq - q_k * vqr
            if meas is not None:  # the DFIG_MEASUREMENTS, as in measure_flat's reference path
                ps = vq * iq + vd * id_
                qs = vq * id_ - vd * iq
                if q_ext or q_pf:
                    qref = q_tanphi * pref
                else:
                    qref = q_kp_v * (q_vref - vmag - q_xdr * qs) + q_ki_v * xl[q_r + 2]
                meas[pos] = (ps, qs, vmag, iq, id_, w, vdc * q_vdc_nom, pref,
                             pref - (pr if q_ext else xl[q_r + 5]), qref)

        for q in self._fs_t:
            (q_pos, q_m, q_av, q_ps, q_gv, q_act, q_ext, q_a, q_xdd, q_xqd, q_inv2h, q_d, q_xdp, q_xq,
             q_ka, q_tr, q_emax, q_emin, q_vref, q_pss, q_kst, q_tw, q_r1, q_t2, q_r2, q_t4, q_vsmax,
             q_pref, q_rdroop, q_tg, q_tt, q_gmax, q_gmin) = q
            pos, m = q_pos, q_m
            ix, iy = ixy[2 * pos], ixy[2 * pos + 1]
            c, s = cs[pos], sn[pos]
            iq = (c * ix + s * iy) * tm_[pos]
            id_ = (s * ix - c * iy) * tm_[pos]
            eq, w = xl[m + 1], xl[m + 2]
            dw = w - 1.0
            if q_ext:
                efd = float(a[q_act])
            else:
                vq = eq - q_xdp * id_
                vd = q_xq * iq
                vmag = sqrt(vq * vq + vd * vd)
                if q_pss:
                    s0 = q_ps
                    xw, x1, x2 = xl[s0], xl[s0 + 1], xl[s0 + 2]
                    u0 = q_kst * dw
                    y1 = u0 - xw
                    y2 = q_r1 * y1 + (1.0 - q_r1) * x1
                    y3 = q_r2 * y2 + (1.0 - q_r2) * x2
                    lim = q_vsmax
                    vs = lim if y3 > lim else (-lim if y3 < -lim else y3)
                    dx[s0] = (u0 - xw) / q_tw
                    dx[s0 + 1] = (y1 - x1) / q_t2
                    dx[s0 + 2] = (y2 - x2) / q_t4
                else:
                    vs = 0.0
                av = q_av
                efd = q_ka * (q_vref - xl[av] + vs)
                efd = q_emax if efd > q_emax else (q_emin if efd < q_emin else efd)
                dx[av] = (vmag - xl[av]) / q_tr
            g0 = q_gv
            if g0 is None:  # no governor
                pm = q_pref
            else:
                gv, pm = xl[g0], xl[g0 + 1]
                dgv = (q_pref - dw / q_rdroop - gv) / q_tg
                if (gv >= q_gmax and dgv > 0) or (gv <= q_gmin and dgv < 0):
                    dgv = 0.0
                dx[g0] = dgv
                dx[g0 + 1] = (gv - pm) / q_tt
            pe = (eq + q_xqd * id_) * iq
            dx[m] = OMEGA0 * dw
            dx[m + 1] = (efd - eq - q_xdd * id_) * q_a
            dx[m + 2] = (pm - pe - q_d * dw) * q_inv2h
            if meas is not None:  # the SG_MEASUREMENTS (Eq. 5-6)
                vq = eq - q_xdp * id_
                vd = q_xq * iq
                qe = eq * id_ - q_xdp * id_ * id_ - q_xq * iq * iq
                meas[pos] = (pe, qe, sqrt(vq * vq + vd * vd), iq, id_, w)
        return dx if as_list else np.array(dx)

    # ------------------------------------------------------------------ measurements
    @property
    def measurement_names(self) -> dict[str, tuple[str, ...]]:
        """Per generator, the names of its local measurements (units: ``envs.env`` docstring)."""
        return {u.name: (self.DFIG_MEASUREMENTS if u.kind == "dfig" else self.SG_MEASUREMENTS) for u in self.units}

    @property
    def measurement_slices(self) -> dict[str, slice]:
        """Per generator, its block of the flat measurement vector."""
        out, i = {}, 0
        for g, names in self.measurement_names.items():
            out[g] = slice(i, i + len(names))
            i += len(names)
        return out

    @property
    def measurement_names_flat(self) -> tuple[str, ...]:
        """``"<gen>.<measurement>"`` for every entry of the flat measurement vector."""
        return tuple(f"{g}.{m}" for g, names in self.measurement_names.items() for m in names)

    def measure(self, t: float, x: np.ndarray, actions=None) -> dict[str, dict[str, float]]:
        """Local measurements of every generator at ``(t, x)`` (network in force at ``t``)."""
        flat = self.measure_flat(t, x, actions)
        return {g: dict(zip(self.measurement_names[g], flat[sl].tolist())) for g, sl in self.measurement_slices.items()}

    def measure_flat(self, t: float, x: np.ndarray, actions=None) -> np.ndarray:
        """The measurements as one flat vector (order :attr:`measurement_names_flat`).

        DFIG: ``Ps, Qs`` (Eq. 3), ``Vt = |V_T|``, ``Iq, Id``, ``omega_r``, ``Vdc`` in volts,
        ``Pref = mppt_power(omega_r)``, ``Psref = Pref - Pr`` (``Pr`` through the RSC's
        measurement filter; the unfiltered ``Pr`` for an external DFIG), ``Qsref`` (the RSC's
        reactive reference: ``tan(phi) Pref`` in pf mode). SG: ``Pe, Qe`` (Eq. 6), ``Vt``,
        ``Iq, Id``, ``omega``. Computed by the fused kernel when :attr:`fast` (tested equal to
        :meth:`_measure_ref`, which uses the component modules).
        """
        x = np.asarray(x, dtype=float)
        solver = self._topos[self.schedule.index(t)].solver
        if self.fast:
            meas = [()] * self.n_gen          # filled by position (= case order = self.units order)
            self._evaluate_fast(x, actions, solver, meas)
            return np.array([v for m in meas for v in m], dtype=float)
        return self._measure_ref(x, actions, solver)

    def _measure_ref(self, x, actions, solver) -> np.ndarray:
        """:meth:`measure_flat` through the component modules (the reference the kernel is tested on)."""
        from envs.dfig import stator_power
        from envs.rsc_pi import rsc_pi_gains
        from envs.sg import sg_outputs

        out: dict = {}
        self._evaluate_ref(x, actions, solver, out)
        i_t, v_t, rec = out["i_t"], out["v_t"], out["rec"]
        vals = []
        for u in self.units:
            it, vt = i_t[u.pos], v_t[u.pos]
            vm = float(np.hypot(vt[0], vt[1]))
            if u.kind == "dfig":
                pref, pr_meas, _, w = rec[u.name]
                ps, qs = stator_power(vt, it)
                if u.external or u.rp.mode == "pf":
                    qref = u.rp.tan_phi * pref
                else:
                    g = rsc_pi_gains(u.p, u.rp)
                    qref = g.kp_v * (u.v_ref - vm - u.rp.x_droop * qs) + g.ki_v * w[2]
                vals += [ps, qs, vm, it[0], it[1], x[u.i_m.start], x[u.i_c.start] * u.cp.vdc_nom,
                         pref, pref - pr_meas, qref]
            else:
                pe, qe = sg_outputs(x[u.i_m], it, u.p)
                vals += [pe, qe, vm, it[0], it[1], x[u.i_m.start + 2]]
        return np.array(vals, dtype=float)

    def measure_history(self, ts, xs, actions=None) -> dict[str, dict[str, np.ndarray]]:
        """Measurements along a trajectory: ``{gen: {name: (m,) array}}``."""
        m = np.array([self.measure_flat(t, x, actions) for t, x in zip(ts, xs)])
        return {g: {name: m[:, sl.start + i] for i, name in enumerate(self.measurement_names[g])}
                for g, sl in self.measurement_slices.items()}

    # ------------------------------------------------------------------ monitors
    def angle_spread_deg(self, x: np.ndarray) -> float:
        """Spread (max - min) of the SG rotor angles, degrees (0 with fewer than two SGs)."""
        if self._delta_idx.size < 2:
            return 0.0
        d = x[self._delta_idx]
        return float(np.degrees(d.max() - d.min()))

    def vdc_volts(self, x: np.ndarray) -> np.ndarray:
        """DC-link voltage of every DFIG, V."""
        return x[self._vdc_idx] * self._vdc_nom

    ADVANCE_MAX_STATES = 64
    """Largest state for which :meth:`advance` steps on Python lists (beyond it numpy is faster)."""

    def advance(self, x: np.ndarray, t0: float, t1: float, dt: float, actions=None):
        """Integrate one control interval ``[t0, t1]`` with the fused kernel on Python lists.

        Exactly ``envs.integrate.integrate_final(lambda a, b: self.segment_rhs(a, b, actions), x,
        t0, t1, dt, breakpoints=self.switching_times, callback=lambda t, x: self.terminates(x))``:
        the same segments and steps, the classical RK4 stages in the same floating-point
        operations (``x + (h/2) k1``, ..., ``x + h/6 (k1 + 2 (k2 + k3) + k4)`` elementwise, here on
        lists: numpy's elementwise float64 arithmetic is IEEE double, as Python's), the same
        non-finite error and the stop after the first step at which :meth:`terminates`. Without
        the per-stage array conversions and numpy calls it is ~7 us cheaper per RK4 step at
        ``rps`` size. Returns ``(t, x)``, or None when it does not apply (reference kernel
        ``fast = False``, or more than :attr:`ADVANCE_MAX_STATES` states): the caller then uses
        ``integrate_final``. Tested bit-identical (``tests/test_speed_paths.py``).
        """
        if not self.fast or x.shape[0] > self.ADVANCE_MAX_STATES:
            return None
        from envs.errors import SimulationError
        from envs.integrate import segment_grid

        ev = self._evaluate_fast
        xl = x.tolist()
        t_new = float(t0)
        for a, b, n in segment_grid(t0, t1, dt, self.switching_times):
            solver = self._topos[self.schedule.index(0.5 * (a + b))].solver
            h = (b - a) / n
            hh, h6 = 0.5 * h, h / 6.0
            for k in range(n):
                k1 = ev(xl, actions, solver, None, True)
                k2 = ev([xi + hh * ki for xi, ki in zip(xl, k1)], actions, solver, None, True)
                k3 = ev([xi + hh * ki for xi, ki in zip(xl, k2)], actions, solver, None, True)
                k4 = ev([xi + h * ki for xi, ki in zip(xl, k3)], actions, solver, None, True)
                xl = [xi + h6 * (a1 + 2.0 * (a2 + a3) + a4) for xi, a1, a2, a3, a4 in zip(xl, k1, k2, k3, k4)]
                t_new = b if k == n - 1 else a + (k + 1) * h
                if not math.isfinite(sum(xl)) and not all(map(math.isfinite, xl)):   # (sum: overflow only)
                    raise SimulationError(f"the state became non-finite at t = {t_new:.6g} s")
                if self.terminates(xl):
                    return t_new, np.array(xl)
        return t_new, np.array(xl)

    def terminates(self, x: np.ndarray) -> bool:
        """``termination_reason(x) is not None``, fast (the integrator calls it after every step).

        The same tests on the same products (``x[vdc] * vdc_nom`` against ``vdc_trip`` and
        against ``VDC_COLLAPSE * vdc_nom``); the angle spread only near its limit goes through
        :meth:`termination_reason` (below 3 rad, 172 deg, it cannot exceed 180 deg). A
        ``termination_reason`` or ``validity_reason`` replaced on the instance or overridden in a
        subclass (``trainers.studies.fault`` does so) is always called instead.
        """
        d = self.__dict__
        if ("termination_reason" in d or "validity_reason" in d or "VDC_COLLAPSE" in d
                or type(self).termination_reason is not Plant.termination_reason
                or type(self).validity_reason is not Plant.validity_reason):
            return self.termination_reason(np.asarray(x, dtype=float)) is not None
        di = self._delta_idx_l
        if len(di) >= 2:
            dl = [float(x[i]) for i in di]
            if max(dl) - min(dl) > 3.0:
                return self.termination_reason(np.asarray(x, dtype=float)) is not None
        lows = self.VDC_COLLAPSE
        for i, nom, trip in self._vdc_chk:
            vg = float(x[i]) * nom
            if vg > trip or vg < lows * nom:
                return True
        return False

    def termination_reason(self, x: np.ndarray) -> str | None:
        """Why an episode must end at ``x``, or None: loss of synchronism (SG rotor-angle spread
        above 180 degrees) or a protection trip (a DC-link voltage above its trip level, 1900 V)."""
        spread = self.angle_spread_deg(x)
        if spread > 180.0:
            return f"loss of synchronism: SG rotor-angle spread {spread:.1f} deg > 180 deg"
        from envs.converter import dc_overvoltage

        for u in self.dfig_units:
            if dc_overvoltage(x[u.i_c], u.cp):  # the converter's protection flag
                vg = x[u.i_c.start] * u.cp.vdc_nom
                return f"protection trip: DC-link voltage of {u.name} {vg:.0f} V > {u.cp.vdc_trip:.0f} V"
        return self.validity_reason(x)

    VDC_COLLAPSE = 0.1
    """Fraction of the nominal DC voltage below which the converter model is no longer valid."""

    def validity_reason(self, x: np.ndarray) -> str | None:
        """Why ``x`` is outside the model's validity, or None: a DC-link voltage below
        :attr:`VDC_COLLAPSE` of nominal (Eq. 37 divides by Vdc; a real link would be held by the
        converter's diodes and its protection long before)."""
        for u, vg in zip(self.dfig_units, self.vdc_volts(x)):
            if vg < self.VDC_COLLAPSE * u.cp.vdc_nom:
                return (f"DC-link collapse: Vdc of {u.name} {vg:.0f} V < {self.VDC_COLLAPSE:.0%} of "
                        f"{u.cp.vdc_nom:.0f} V (outside the converter model)")
        return None

    # ------------------------------------------------------------------ linearisation and step
    def jacobian(self, x: np.ndarray | None = None, t: float = 0.0, actions=None, rel_step: float = 1e-6) -> np.ndarray:
        """Central-difference Jacobian ``d rhs / d x`` at ``(t, x)`` (default :attr:`x0`)."""
        from envs.integrate import numerical_jacobian

        x = self.x0 if x is None else np.asarray(x, dtype=float)
        return numerical_jacobian(lambda y: self.rhs(t, y, actions), x, rel_step)

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues (1/s) of the Jacobian at :attr:`x0` with the pre-fault network (cached)."""
        if self._eig0 is None:
            from envs.integrate import numerical_jacobian

            solver = _Topology(self.schedule.pre, self._z_sys, self._rotating).solver
            self._eig0 = np.linalg.eigvals(numerical_jacobian(lambda y: self._evaluate_ref(y, None, solver), self.x0))
        return self._eig0

    def step_check(self, dt: float):
        """:func:`envs.integrate.check_step` of ``dt`` against :meth:`eigenvalues` (never raises)."""
        from envs.integrate import check_step

        return check_step(self.eigenvalues(), dt, on_fail="ignore")

    def checked_step(self, dt: float | None = None, on_fail: str = "raise") -> float:
        """The RK4 step to use: ``dt`` (default :attr:`DEFAULT_DT`) checked against the fastest mode
        of the linearisation at the operating point; ``SimulationError`` if it is outside the RK4
        stability region (``on_fail="warn"`` only warns)."""
        from envs.integrate import check_step

        h = self.DEFAULT_DT if dt is None else dt
        check_step(self.eigenvalues(), h, on_fail=on_fail)
        return float(h)

    def __repr__(self) -> str:
        return (f"Plant(case={self.case.name!r}, generators={list(zip(self.gen_names, self.gen_kinds))}, "
                f"states={self.layout.size}, external={list(self.external)})")
