"""The assembled dynamic plant: machines, controls, turbines, converters and the network.

See the section "The assembled plant" of ``envs/README.md`` for the state layout, the solve, the
compiled kernel, the integrator's step and the choices made.

The stator-network solve (S1) is ``envs.stator_network``; the compiled right-hand side, RK4
step and termination test that compose the components' equations are ``envs.plant_kernel``.

Public API
----------
``Plant.from_case(case="rps", slip=None, external=None, fast=True) -> Plant``;
``plant.layout`` (:class:`StateLayout`), ``plant.x0``, ``plant.rhs(t, x, actions=None)``,
``plant.segment_rhs(a, b, actions=None)``, ``plant.set_events(events)``,
``plant.switching_times``, ``plant.set_wind_speed(v)``, ``plant.wind_speed``/``wind_speed0``,
``plant.slip0``, ``plant.action_names``/``action0``, ``plant.check_action(a)``,
``plant.measure(t, x, a)``/``measure_flat``/``measure_history``/``measurement_dict``, ``plant.measurement_names``,
``plant.network_solution(x, t) -> (I_T, V_T)``, ``plant.jacobian(x, t, actions)``,
``plant.eigenvalues()``, ``plant.checked_step(dt)``/``step_check(dt)``,
``plant.advance(x, t0, t1, dt, actions)``/``advance_reason``, ``plant.angle_spread_deg(x)``, ``plant.vdc_volts(x)``,
``plant.terminates(x)``, ``plant.termination_reason(x)``, ``plant.validity_reason(x)``,
``plant.set_termination(protection, synchronism)``/``termination``, ``plant.switched_states``,
``plant.turbulent_wind(duration, rng)``;
``plant.with_events(events)``, ``plant.network_index(t)``, ``plant.segments(t0, t1, dt)``, ``plant.kernel_tables()`` (what
``envs.plant_batch`` hands the compiled kernel); per-unit objects
``plant.dfig_units``/``plant.sg_units`` (parameters ``.p`` and operating point ``.op``);
:class:`StatorNetworkSolver` and :func:`rotation_t` (from ``envs.stator_network``).
"""
from __future__ import annotations

import math

import numpy as np

from envs.errors import SimulationError, SingularNetworkError
from envs.integrate import segment_grid
from envs.plant_kernel import (COLLAPSE, SINGULAR, SYNCHRONISM, TRIP, pack_plant, plant_advance, plant_rhs,
                               plant_termination, plant_units_rhs, unpack_plant)
from envs.plant_units import DfigUnit, SgUnit, StateLayout, networks, unit_tables
from envs.scalar import python_form
from envs.stator_network import StatorNetworkSolver, rotation_t

__all__ = ["Plant", "StateLayout", "StatorNetworkSolver", "rotation_t"]


class _Topology:
    """What the hot path needs for one network configuration (computed once per configuration)."""

    __slots__ = ("network", "solver")

    def __init__(self, network, z_dq_sys, rotating):
        self.network = network
        self.solver = StatorNetworkSolver(network.Y_xy, z_dq_sys, rotating)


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
        Whether :meth:`rhs`, :meth:`measure_flat` and :meth:`advance` run the compiled plant
        kernel (``envs.plant_kernel``, default) or, for reading and stepping through in a
        debugger, its Python form: :meth:`rhs` and :meth:`measure_flat` run the composition of
        the component functions (``plant_units_rhs``) in Python, :meth:`advance` runs the RK4
        loop in Python around the compiled evaluations. ``NUMBA_DISABLE_JIT=1`` runs everything
        in Python.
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
            Generators driven by actions, besides those whose case control is ``external``
            (which have no built-in control and are always external).
        fast : bool
            Run the compiled plant kernel (default), else its Python form (see the class docstring).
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
        from envs.constants import F_NOMINAL, S_BASE
        from envs.errors import CaseError, UnknownNameError
        from envs.turbine import mppt_power

        if case.f_hz != F_NOMINAL:
            raise CaseError(f"case {case.name!r}: frequency_hz {case.f_hz:g}: the plant's machine, converter and "
                            f"control models are written for {F_NOMINAL:g} Hz (envs.constants.OMEGA0); its "
                            "power flow and export hold at any frequency, its dynamics only at "
                            f"{F_NOMINAL:g} Hz")
        self.case = case
        self.pf = pf
        self.fast = bool(fast)
        gens = case.generators
        self.gen_names = tuple(g.name for g in gens)
        self.gen_kinds = tuple(g.kind for g in gens)
        n = self.n_gen = len(gens)
        given = set() if external is None else set(external)
        unknown = sorted(given - set(self.gen_names))
        if unknown:
            raise UnknownNameError(f"unknown generator(s) {unknown} in external; known: {list(self.gen_names)}")
        # a generator whose case control is "external" has no built-in control: always external
        ext = given | {g.name for g in gens if g.control == "external"}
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
                u = DfigUnit.initialise(g, k, v, s_gen[k], g.name in ext, self.CHOKE_LOSS_TOL)
                j = len(self.dfig_units)
                self.wind_speed0[j], self.slip0[j] = u.wind0, u.slip0
                self.dfig_units.append(u)
            else:
                u = SgUnit.initialise(g, k, v, s_gen[k], g.name in ext)
                self.sg_units.append(u)
            x0_parts.update(u.x0_parts)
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
        self._delta_idx = np.array([u.i_m.start for u in self.sg_units], dtype=np.int64)
        self._vdc_idx = np.array([u.i_c.start for u in self.dfig_units], dtype=int)
        self._vdc_nom = np.array([u.cp.vdc_nom for u in self.dfig_units], dtype=float)
        self._n_meas = sum(len(v) for v in self.measurement_names.values())
        self._units = unit_tables(self)
        self._protection = True
        self._synchronism = True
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
        unique = list(built.values())
        self.schedule = sched
        self.events = events
        self._topos = topos
        self._topo_k = [next(i for i, t in enumerate(unique) if t is tp) for tp in topos]
        self._nets = networks([t.solver for t in unique])
        self._fp, self._ip = pack_plant(self._units, self._nets)
        self.switching_times = tuple(sched.times)

    def with_events(self, events=()) -> "Plant":
        """A plant of the same case and operating point (sharing this one's units, layout, tables
        and :attr:`x0`, which are not changed after construction, and the :meth:`eigenvalues` of the
        operating point, computed here once) with its own ``events`` (:meth:`set_events`), wind
        speed and termination settings: a scenario of a batch (``envs.plant_batch``) without
        building the plant again."""
        import copy

        self.eigenvalues()
        new = copy.copy(self)
        new.wind_speed = self.wind_speed.copy()
        new.set_events(events)
        return new

    def network_index(self, t: float) -> int:
        """Index of the network configuration in force at ``t`` (right-continuous) among the
        compiled kernel's configurations (the ``k`` of ``envs.plant_kernel``)."""
        return self._topo_k[self.schedule.index(t)]

    def segments(self, t0: float, t1: float, dt: float) -> np.ndarray:
        """The RK4 grid of ``[t0, t1]``: rows ``(a, b, n_steps, k)`` of ``envs.integrate.segment_grid(t0,
        t1, dt, self.switching_times)`` with the network configuration :meth:`network_index` of each
        segment (the ``segs`` of ``envs.plant_kernel.plant_advance``)."""
        return np.array([(a, b, n, self.network_index(0.5 * (a + b)))
                         for a, b, n in segment_grid(t0, t1, dt, self.switching_times)], dtype=float)

    def kernel_tables(self) -> tuple:
        """``(fp, ip, delta_idx)``: the packed tables of the current events (``envs.plant_kernel.pack_plant``;
        new arrays at every :meth:`set_events`) and the SG rotor-angle indices, as the compiled
        kernel takes them."""
        return self._fp, self._ip, self._delta_idx

    def topology_index(self, t: float) -> int:
        """Index of the network configuration in force at ``t`` (right-continuous)."""
        return self.schedule.index(t)

    def fault_active(self, t: float) -> bool:
        """Whether any fault event is on at ``t`` (``t_on <= t < t_clear``)."""
        return any(ev.t_on <= t < ev.t_clear for ev in self.events)

    # ------------------------------------------------------------------ inputs
    def check_action(self, actions) -> np.ndarray | None:
        """Validate an action vector (shape ``(n_action,)``, finite); raises ``ActionError``.
        ``None`` passes (the operating-point actions); a float64 vector is returned as it is."""
        from envs.errors import ActionError

        if actions is None:
            return None
        n = len(self.action_names)
        try:
            a = np.asarray(actions, dtype=float)
        except (TypeError, ValueError):
            raise ActionError(f"expected a float array of shape ({n},) for {list(self.action_names)}, "
                              f"got {type(actions).__name__}") from None
        if a.shape != (n,):
            raise ActionError(f"expected an action of shape ({n},) for {list(self.action_names)}, got shape {a.shape}")
        vals = a.tolist()
        if not all(map(math.isfinite, vals)):
            bad = [name for name, v in zip(self.action_names, vals) if not math.isfinite(v)]
            raise ActionError(f"the action has non-finite entries for {bad} (expected shape ({n},), all finite)")
        return a

    def set_wind_speed(self, v) -> None:
        """Set the wind speed (m/s) of every DFIG (one value for all, or one per DFIG)."""
        ws = self.wind_speed
        v = np.asarray(v, dtype=float)
        if v.shape != ws.shape:
            v = np.broadcast_to(v, ws.shape)
        if not all(0.0 < s < math.inf for s in v.tolist()):
            raise ValueError(f"wind speeds must be finite and > 0 m/s, got {v}")
        ws[:] = v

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
        return self._evaluate(x, actions, (self._fp, self._ip), self.network_index(t))[0]

    def segment_rhs(self, a: float, b: float, actions: np.ndarray | None = None):
        """``f(t, x)`` with the network of the open interval ``(a, b)`` fixed (for ``integrate``)."""
        k = self.network_index(0.5 * (a + b))
        packed = (self._fp, self._ip)
        return lambda t, x: self._evaluate(x, actions, packed, k)[0]

    def network_solution(self, x: np.ndarray, t: float = 0.0):
        """The stator-network solve at ``(t, x)``: ``(I_T, V_T)`` per generator, each ``(n_gen, 2)``
        in the machine's own [q, d] frame (currents on the machine base)."""
        rec = self._evaluate(x, None, (self._fp, self._ip), self.network_index(t), want=True)[2]
        return rec[:, :2].copy(), rec[:, 2:].copy()

    def _actions(self, actions) -> np.ndarray:
        return self.action0 if actions is None else np.ascontiguousarray(actions, dtype=float)

    def _evaluate(self, x, actions, packed, k, want=False):
        """``(dx, meas, rec)`` of ``envs.plant_kernel.plant_rhs`` (compiled, or its Python form when
        not :attr:`fast`) at ``x`` with network configuration ``k`` of ``packed``
        (``pack_plant``'s ``(fp, ip)``)."""
        x = np.ascontiguousarray(x, dtype=float)
        dx = np.zeros(x.shape)
        meas = np.empty(self._n_meas if want else 0)
        rec = np.zeros((self.n_gen if want else 0, 4))
        a = self._actions(actions)
        if self.fast:
            status = plant_rhs(x, a, self.wind_speed, *packed, k, dx, meas, rec, want)
        else:   # the composition of the component functions, run by Python
            u, net = unpack_plant(*packed)
            status = python_form(plant_units_rhs)(x, a, self.wind_speed, u, net, k, dx, meas, rec, want)
        if status == SINGULAR:
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state")
        return dx, meas, rec

    # ------------------------------------------------------------------ measurements
    @property
    def measurement_names(self) -> dict[str, tuple[str, ...]]:
        """Per generator, the names of its local measurements (units: ``envs.env`` docstring)."""
        return {u.name: (self.DFIG_MEASUREMENTS + u.extra_measurements if u.kind == "dfig" else self.SG_MEASUREMENTS)
                for u in self.units}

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
        ``Iq, Id``, ``omega`` (``envs.plant_kernel.plant_rhs``).
        """
        return self._evaluate(x, actions, (self._fp, self._ip), self.network_index(t), want=True)[1]

    def measure_history(self, ts, xs, actions=None) -> dict[str, dict[str, np.ndarray]]:
        """Measurements along a trajectory: ``{gen: {name: (m,) array}}``."""
        return self.measurement_dict(np.array([self.measure_flat(t, x, actions) for t, x in zip(ts, xs)]))

    def measurement_dict(self, m: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """Rows of flat measurement vectors ``m`` (m, n_meas) as ``{gen: {name: (m,) array}}``."""
        return {g: {name: m[:, sl.start + i] for i, name in enumerate(self.measurement_names[g])}
                for g, sl in self.measurement_slices.items()}

    # ------------------------------------------------------------------ monitors
    def angle_spread_deg(self, x: np.ndarray) -> float:
        """Spread (max - min) of the SG rotor angles, degrees (0 with fewer than two SGs; NaN if
        an angle is NaN)."""
        if self._delta_idx.size < 2:
            return 0.0
        d = x[self._delta_idx].tolist()
        if not all(v == v for v in d):
            return math.nan
        return math.degrees(max(d) - min(d))

    def vdc_volts(self, x: np.ndarray) -> np.ndarray:
        """DC-link voltage of every DFIG, V."""
        return x[self._vdc_idx] * self._vdc_nom

    def advance(self, x: np.ndarray, t0: float, t1: float, dt: float, actions=None):
        """Integrate one control interval ``[t0, t1]``: ``(t, x)`` of :meth:`advance_reason`."""
        t, out, _ = self.advance_reason(x, t0, t1, dt, actions)
        return t, out

    def advance_reason(self, x: np.ndarray, t0: float, t1: float, dt: float, actions=None):
        """Integrate one control interval ``[t0, t1]``: ``envs.plant_kernel.plant_advance``, one
        call of the compiled kernel (or its Python form when not :attr:`fast`).

        The segments and steps of ``envs.integrate.segment_grid(t0, t1, dt,
        self.switching_times)``, classical RK4 with the stage arithmetic of
        ``envs.integrate.rk4_step``, and a stop after the first step at which :meth:`terminates`.
        Returns ``(t, x, reason)``: the time reached, the new state (``x`` is not modified) and
        :meth:`termination_reason` of the new state (None when the kernel's test after the last
        step passed, so it is not repeated).

        Raises
        ------
        SimulationError
            When the state becomes non-finite (the message gives the time).
        SingularNetworkError
            When the stator-network matrix is singular.
        """
        segs = self.segments(t0, t1, dt)
        x = np.ascontiguousarray(x, dtype=float)
        out = np.empty(x.shape)
        fn = plant_advance if self.fast else python_form(plant_advance)
        status, t = fn(x, self._actions(actions), self.wind_speed, self._fp, self._ip, segs, self._delta_idx,
                       float(self.VDC_COLLAPSE), self._protection, self._synchronism, out)
        if status == SINGULAR:
            raise SingularNetworkError("the stator-network matrix (1 + Y_red Z) is singular at this state")
        if status == 2:
            raise SimulationError(f"the state became non-finite at t = {t:.6g} s")
        return float(t), out, (self.termination_reason(out) if status == 1 else None)

    def set_termination(self, protection: bool = True, synchronism: bool = True) -> None:
        """Choose what ends an episode (:meth:`termination_reason`): the protection trip (a
        DC-link voltage above its trip level) and/or loss of synchronism (SG rotor-angle spread
        above 180 degrees). The model-validity limit (:meth:`validity_reason`) always applies."""
        for name, v in (("protection", protection), ("synchronism", synchronism)):
            if not isinstance(v, (bool, np.bool_)):
                raise TypeError(f"set_termination: {name} must be a bool, got {v!r}")
        self._protection = bool(protection)
        self._synchronism = bool(synchronism)

    @property
    def switched_states(self) -> np.ndarray:
        """Positions of the discrete states (the crowbar and chopper switches of ``envs.frt`` and
        the crowbar's conduction time, blocks ``<gen>/frt``): constant between switchings, held
        at their operating values by the small-signal model (``envs.linearize.linearize``)."""
        idx = [np.arange(u.i_f.start, u.i_f.stop) for u in self.dfig_units if u.i_f is not None]
        return np.concatenate(idx) if idx else np.zeros(0, dtype=int)

    @property
    def termination(self) -> tuple[bool, bool]:
        """``(protection, synchronism)``: what ends an episode, as set by :meth:`set_termination`."""
        return self._protection, self._synchronism

    def _termination(self, x, protection, synchronism):
        x = np.ascontiguousarray(x, dtype=float)
        return plant_termination(x, self._fp, self._ip, self._delta_idx, float(self.VDC_COLLAPSE), protection,
                                 synchronism)

    def terminates(self, x: np.ndarray) -> bool:
        """``termination_reason(x) is not None`` (the compiled test that :meth:`advance` applies
        after every step, ``envs.plant_kernel.plant_termination``)."""
        return self._termination(x, self._protection, self._synchronism)[0] != 0

    def termination_reason(self, x: np.ndarray) -> str | None:
        """Why an episode must end at ``x``, or None: loss of synchronism (SG rotor-angle spread
        above 180 degrees) or a protection trip (a DC-link voltage above its trip level, 1900 V),
        as chosen by :meth:`set_termination`, or :meth:`validity_reason`."""
        code, j = self._termination(x, self._protection, self._synchronism)
        return self._reason(x, code, j)

    def _reason(self, x, code, j) -> str | None:
        if code == SYNCHRONISM:
            spread = self.angle_spread_deg(x)
            return f"loss of synchronism: SG rotor-angle spread {spread:.1f} deg > 180 deg"
        if code == TRIP:
            u = self.dfig_units[j]
            vg = x[u.i_c.start] * u.cp.vdc_nom
            return f"protection trip: DC-link voltage of {u.name} {vg:.0f} V > {u.cp.vdc_trip:.0f} V"
        if code == COLLAPSE:
            u = self.dfig_units[j]
            vg = x[u.i_c.start] * u.cp.vdc_nom
            return (f"DC-link collapse: Vdc of {u.name} {vg:.0f} V < {self.VDC_COLLAPSE:.0%} of "
                    f"{u.cp.vdc_nom:.0f} V (outside the converter model)")
        return None

    VDC_COLLAPSE = 0.1
    """Fraction of the nominal DC voltage below which the converter model is no longer valid."""

    def validity_reason(self, x: np.ndarray) -> str | None:
        """Why ``x`` is outside the model's validity, or None: a DC-link voltage below
        :attr:`VDC_COLLAPSE` of nominal (Eq. 37 divides by Vdc; a real link would be held by the
        converter's diodes and its protection long before)."""
        code, j = self._termination(x, False, False)
        return self._reason(x, code, j)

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

            packed = pack_plant(self._units, networks([_Topology(self.schedule.pre, self._z_sys,
                                                                        self._rotating).solver]))
            self._eig0 = np.linalg.eigvals(numerical_jacobian(lambda y: self._evaluate(y, None, packed, 0)[0], self.x0))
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
