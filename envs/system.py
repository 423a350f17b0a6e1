"""The assembled dynamic plant: machines, controls, turbines, converters and the network.

See the "Plant" section of ``envs/README.md`` for the state layout, the solve and the choices.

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
"""
from __future__ import annotations

import numpy as np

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


def _params_from_case(cls, gen, **extra):
    """A machine-parameter dataclass from a case generator: ``params`` overrides (case-insensitive
    field names) on top of the defaults, plus ``extra`` fields."""
    import dataclasses

    from envs.errors import CaseError

    fields = {f.name: f.name for f in dataclasses.fields(cls)}
    lower = {k.lower(): k for k in fields}
    kw = dict(extra)
    for k, v in dict(gen.params).items():
        name = lower.get(str(k).lower())
        if name is None:
            continue  # parameters of other components (controls, converter) are read there
        kw[name] = v
    try:
        return cls(**kw)
    except TypeError as exc:
        raise CaseError(f"generator {gen.name}: bad parameters for {cls.__name__}: {exc}") from None


class _Topology:
    """What the hot path needs for one network configuration (computed once per configuration)."""

    __slots__ = ("network", "solver")

    def __init__(self, network, z_dq_sys, rotating):
        self.network = network
        self.solver = StatorNetworkSolver(network.Y_xy, z_dq_sys, rotating)


class _Group:
    """Machines of one kind with identical parameters: evaluated together (batched)."""

    def __init__(self, members, params, index):
        self.members = np.asarray(members, dtype=int)  # positions in the kind's list
        self.params = params  # tuple of parameter objects
        self.index = index  # dict: component -> (n_members, n_states) int array into x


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
    switching_times : tuple of float
        Times (s) at which the network changes under the current events.
    """

    DEFAULT_DT = 0.005
    """Default RK4 step (s); every run checks it against the fastest mode (``checked_step``)."""

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_case(cls, case="rps", slip=None, external=None) -> "Plant":
        """Build and initialise the plant of a case.

        Parameters
        ----------
        case : str, path or Case
            A built-in name (``rps``, ``cps``, ``rps-farm``), a JSON path, or a loaded case.
        slip : float or sequence of float, optional
            Start the DFIGs at this slip ``S = 1 - omega_r`` (one value for all or one per DFIG):
            the DFIG dispatch is set to the MPPT power at that speed and the wind speed that
            holds it there is solved for (``envs.turbine``). Default: the case dispatch, with the
            speed from the MPPT characteristic.
        external : sequence of str, optional
            Generators driven by actions (default: those whose case control is ``external``).
        """
        from envs.case import Case, load_case
        from envs.powerflow import solve_power_flow

        c = case if isinstance(case, Case) else load_case(case)
        if slip is not None:
            c = cls._case_at_slip(c, slip)
        return cls(c, solve_power_flow(c), external=external)

    @staticmethod
    def _case_at_slip(case, slip):
        from envs.dfig import DFIGParams, dfig_initialise_total
        from envs.turbine import TurbineParams, mppt_power

        idx = case.dfig_idx
        if not idx:
            raise ValueError(f"slip given but case {case.name!r} has no DFIG")
        s = np.atleast_1d(np.asarray(slip, dtype=float))
        if s.size == 1:
            s = np.repeat(s, len(idx))
        if s.shape != (len(idx),) or not np.all(np.isfinite(s)):
            raise ValueError(f"slip must be one finite number or one per DFIG ({len(idx)}), got {slip!r}")
        tp = TurbineParams()
        for k, sk in zip(idx, s):
            w = 1.0 - sk
            if not (tp.speed_a < w < tp.speed_d):
                raise ValueError(f"slip {sk} gives omega_r = {w}, outside the MPPT range "
                                 f"({tp.speed_a}, {tp.speed_d}) of the tracking characteristic")
            g = case.generators[k]
            case = case.replace_generator(g.name, p_pu=float(mppt_power(w, tp)))
        return case

    def __init__(self, case, pf, *, external=None):
        from envs.constants import S_BASE
        from envs.converter import ConverterParams, converter_initialise
        from envs.dfig import DFIGParams, dfig_initialise_total, dfig_z_dq
        from envs.errors import UnknownNameError
        from envs.rsc_pi import RSCPIParams, rsc_pi_initialise
        from envs.sg import SGParams, sg_initialise, sg_z_dq
        from envs.turbine import (PitchParams, TurbineParams, mppt_power, mppt_speed, pitch_initialise,
                                  wind_for_power)

        self.case = case
        self.pf = pf
        gens = case.generators
        self.gen_names = tuple(g.name for g in gens)
        self.gen_kinds = tuple(g.kind for g in gens)
        n = len(gens)
        self.n_gen = n
        ext = {g.name for g in gens if g.control == "external"} if external is None else set(external)
        unknown = sorted(ext - set(self.gen_names))
        if unknown:
            raise UnknownNameError(f"unknown generator(s) {unknown} in external; known: {list(self.gen_names)}")
        self.external = tuple(g for g in self.gen_names if g in ext)
        self.dfig_pos = np.array(case.dfig_idx, dtype=int)
        self.sg_pos = np.array(case.sg_idx, dtype=int)
        self.dfig_names = tuple(self.gen_names[k] for k in self.dfig_pos)
        self.sg_names = tuple(self.gen_names[k] for k in self.sg_pos)
        self.s_mach = np.array([g.mva for g in gens], dtype=float)

        # ---- parameters
        self.dfig_params, self.turbine_params, self.pitch_params, self.conv_params = [], [], [], []
        self.rsc_params = []
        for k in self.dfig_pos:
            g = gens[k]
            nt = g.n_turbines
            if nt is not None and float(nt).is_integer():
                st = g.turbine_mva or g.mva / nt
                p = _params_from_case(DFIGParams, g, n_turbines=int(nt), s_rated_mva=st)
            else:  # a fractional aggregate: one "turbine" of the whole rating (same per-unit model)
                st = g.turbine_mva or g.mva
                p = _params_from_case(DFIGParams, g, n_turbines=1, s_rated_mva=g.mva)
            self.dfig_params.append(p)
            self.turbine_params.append(TurbineParams())
            self.pitch_params.append(PitchParams())
            self.conv_params.append(_params_from_case(ConverterParams, g, s_rated_mva=st))
            if g.q_mode == "voltage":
                self.rsc_params.append(RSCPIParams(mode="voltage"))
            else:
                self.rsc_params.append(RSCPIParams(mode="pf", power_factor=abs(g.pf), pf_sign=1.0 if g.pf > 0 else -1.0))
        self.sg_params = [_params_from_case(SGParams, gens[k], s_mva=gens[k].mva) for k in self.sg_pos]
        self.vdc_trip_v = min((c.vdc_trip for c in self.conv_params), default=None)

        # ---- operating point
        v_gen = pf.V[list(case.gen_bus_idx)]
        s_gen = pf.S_gen * S_BASE / self.s_mach  # machine base
        self.sg_op = [sg_initialise([v_gen[k].real, v_gen[k].imag], s_gen[k].real, s_gen[k].imag, self.sg_params[j])
                      for j, k in enumerate(self.sg_pos)]
        nd = self.dfig_pos.size
        self.dfig_op, self.conv0, self.pitch0, self.rsc0 = [], [], [], []
        self.wind_speed0 = np.zeros(nd)
        self.slip0 = np.zeros(nd)
        for j, k in enumerate(self.dfig_pos):
            p, tp, cp_ = self.dfig_params[j], self.turbine_params[j], self.conv_params[j]
            v_qd = np.array([v_gen[k].real, -v_gen[k].imag])
            p_grid = s_gen[k].real  # Ps + Pc at the terminal (power flow)
            # The GSC delivers Pc = Pr - R_g |i_g|^2 and Q = 0 (q_current = 0), so Qs = Q_gen and
            # Ps + Pr = p_grid + R_g |i_g|^2; under MPPT Ps + Pr = Pref(omega_r). Fixed point on
            # the small choke loss (converges in a few iterations; tolerance 1e-14 pu).
            loss = 0.0
            for _ in range(50):
                pe = p_grid + loss
                omega = mppt_speed(wind_for_power(pe, tp, 0.0), tp, 0.0)
                op = dfig_initialise_total(v_qd, pe, s_gen[k].imag, omega, p)
                z0 = converter_initialise(op.v_t, op.pr, cp_)
                new = cp_.r_choke * (z0[2] ** 2 + z0[3] ** 2)
                if abs(new - loss) < 1e-14:
                    break
                loss = new
            p_aero = op.tm * omega
            self.wind_speed0[j] = wind_for_power(pe, tp, p_aero - pe)
            self.slip0[j] = 1.0 - omega
            self.dfig_op.append(op)
            self.conv0.append(z0)
            self.pitch0.append(pitch_initialise(0.0, omega, self.pitch_params[j]))
            self.rsc0.append(rsc_pi_initialise(op, p, self.rsc_params[j]))
        self.wind_speed = self.wind_speed0.copy()
        self.pref0 = np.array([mppt_power(1.0 - s, tp) for s, tp in zip(self.slip0, self.turbine_params)])

        # ---- stator impedances (system base) and frames
        z = np.zeros((n, 2, 2))
        for j, k in enumerate(self.dfig_pos):
            z[k] = dfig_z_dq(self.dfig_params[j]) * S_BASE / self.s_mach[k]
        for j, k in enumerate(self.sg_pos):
            z[k] = sg_z_dq(self.sg_params[j]) * S_BASE / self.s_mach[k]
        self._z_sys = z
        self._rotating = np.zeros(n, dtype=bool)
        self._rotating[self.sg_pos] = True
        self._to_mach = S_BASE / self.s_mach  # I_mach = I_sys * S_BASE / S_mach

        # ---- state layout: per generator, its machine then its controls
        blocks = []
        for g in gens:
            if g.kind == "dfig":
                blocks += [(f"{g.name}/dfig", _DFIG_NAMES), (f"{g.name}/rsc", _RSC_NAMES),
                           (f"{g.name}/conv", _CONV_NAMES), (f"{g.name}/pitch", _PITCH_NAMES)]
            else:
                blocks += [(f"{g.name}/sg", _SG_NAMES)]
        self.layout = L = StateLayout(blocks)
        x0 = np.zeros(L.size)
        for j, name in enumerate(self.dfig_names):
            x0[L.block(f"{name}/dfig")] = self.dfig_op[j].x
            x0[L.block(f"{name}/rsc")] = self.rsc0[j].w
            x0[L.block(f"{name}/conv")] = self.conv0[j]
            x0[L.block(f"{name}/pitch")] = self.pitch0[j]
        for j, name in enumerate(self.sg_names):
            x0[L.block(f"{name}/sg")] = self.sg_op[j].x
        self.x0 = x0

        # ---- actions
        names, a0 = [], []
        self._act_dfig = np.full((nd, 2), -1, dtype=int)
        self._act_sg = np.full(self.sg_pos.size, -1, dtype=int)
        for k, g in enumerate(gens):
            if g.name not in ext:
                continue
            if g.kind == "dfig":
                j = self.dfig_names.index(g.name)
                self._act_dfig[j] = [len(names), len(names) + 1]
                names += [f"{g.name}.Vqr", f"{g.name}.Vdr"]
                a0 += list(self.dfig_op[j].u)
            else:
                j = self.sg_names.index(g.name)
                self._act_sg[j] = len(names)
                names += [f"{g.name}.Efd"]
                a0 += list(self.sg_op[j].u)
        self.action_names = tuple(names)
        self.action0 = np.array(a0, dtype=float)

        self._build_hot_path()
        self._topo_cache = {}
        self.set_events(())

    # ------------------------------------------------------------------ hot-path tables
    def _build_hot_path(self):
        L = self.layout
        n = self.n_gen
        self._eq_idx = np.zeros(n, dtype=int)
        for j, name in enumerate(self.dfig_names):
            self._eq_idx[self.dfig_pos[j]] = L.index(f"{name}.Eq")
        for j, name in enumerate(self.sg_names):
            self._eq_idx[self.sg_pos[j]] = L.index(f"{name}.Eq")
        self._ed_idx = np.array([L.index(f"{nm}.Ed") for nm in self.dfig_names], dtype=int)
        self._delta_idx = np.array([L.index(f"{nm}.delta") for nm in self.sg_names], dtype=int)
        self._igq_idx = np.array([L.index(f"{nm}.igq") for nm in self.dfig_names], dtype=int)
        self._igd_idx = np.array([L.index(f"{nm}.igd") for nm in self.dfig_names], dtype=int)
        self._dfig_src_scale = self.s_mach[self.dfig_pos] / 100.0  # machine -> system current
        from envs.constants import S_BASE

        self._dfig_src_scale = self.s_mach[self.dfig_pos] / S_BASE

        def groups(names, params_list, comps):
            out = []
            keys = []
            for j, prm in enumerate(params_list):
                for gi, key in enumerate(keys):
                    if key == prm:
                        out[gi][0].append(j)
                        break
                else:
                    keys.append(prm)
                    out.append(([j], prm))
            res = []
            for members, prm in out:
                index = {c: np.array([[L.index(f"{names[j]}.{s}") for s in states] for j in members], dtype=int)
                         for c, states in comps.items()}
                res.append(_Group(members, prm, index))
            return res

        self._dfig_groups = groups(
            self.dfig_names,
            list(zip(self.dfig_params, self.turbine_params, self.pitch_params, self.conv_params, self.rsc_params)),
            {"dfig": _DFIG_NAMES, "rsc": _RSC_NAMES, "conv": _CONV_NAMES, "pitch": _PITCH_NAMES})
        self._sg_groups = groups(self.sg_names, [(p,) for p in self.sg_params], {"sg": _SG_NAMES})
        self._u_dfig0 = np.array([op.u for op in self.dfig_op]).reshape(-1, 2)
        self._efd0 = np.array([op.u[0] for op in self.sg_op])
        self._pm0 = np.array([op.pm for op in self.sg_op])
        self._vref_dfig = np.array([r.v_ref for r in self.rsc0], dtype=float)
        self._any_ext_dfig = bool(np.any(self._act_dfig >= 0))
        self._any_ext_sg = bool(np.any(self._act_sg >= 0))
        self._theta = np.zeros(self.n_gen)
        self._e = np.zeros((self.n_gen, 2))
        self._isrc = np.zeros(2 * self.n_gen)

    # ------------------------------------------------------------------ events and topology
    def set_events(self, events=()) -> None:
        """Apply fault events (``envs.faults.LineFault`` / ``BusFault``): the reduced network of
        every configuration is computed once here (``envs.faults.network_schedule``)."""
        from envs.faults import network_schedule

        sched = network_schedule(self.case, self.pf, tuple(events))
        built = {}
        topos = []
        for net in sched.networks:
            key = id(net)
            if key not in built:
                built[key] = _Topology(net, self._z_sys, self._rotating)
            topos.append(built[key])
        self.schedule = sched
        self.events = tuple(events)
        self._topos = topos
        self.switching_times = tuple(sched.times)

    def topology_index(self, t: float) -> int:
        """Index of the network configuration in force at ``t`` (right-continuous)."""
        return self.schedule.index(t)

    def fault_active(self, t: float) -> bool:
        """Whether any fault event is on at ``t``."""
        return any(ev.t_on <= t < ev.t_clear for ev in self.events)

    # ------------------------------------------------------------------ inputs
    def check_action(self, actions) -> np.ndarray | None:
        """Validate an action vector: shape ``(n_action,)``, finite; raises ``ActionError``."""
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
        v = np.broadcast_to(np.asarray(v, dtype=float), self.wind_speed.shape)
        if not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(f"wind speeds must be finite and > 0 m/s, got {v}")
        self.wind_speed[:] = v

    # ------------------------------------------------------------------ right-hand side
    def rhs(self, t: float, x: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """``dx/dt`` at time ``t`` (network in force at ``t``, right-continuous).

        ``actions``: the inputs of the external generators (``action_names``); None holds their
        operating-point values. Built-in controls act on the other generators. The wind speed is
        :attr:`wind_speed`. This is the function to differentiate for a linearisation.
        """
        return self._evaluate(np.asarray(x, dtype=float), actions, self._topos[self.schedule.index(t)].solver)

    def segment_rhs(self, a: float, b: float, actions: np.ndarray | None = None):
        """``f(t, x)`` with the network of the open interval ``(a, b)`` fixed (for ``integrate``)."""
        solver = self._topos[self.schedule.index(0.5 * (a + b))].solver
        ev = self._evaluate
        return lambda t, x: ev(x, actions, solver)

    def _evaluate(self, x, actions, solver, out=None):
        """The hot path: one stator-network solve, then every machine and control (batched per
        group of identical machines). ``out``: a dict to fill with the algebraic quantities."""
        from envs.converter import converter_derivatives
        from envs.dfig import dfig_derivatives, dfig_rotor_power, dfig_terminal_voltage
        from envs.rsc_pi import rsc_pi_evaluate
        from envs.sg import sg_derivatives
        from envs.turbine import aero_torque, mppt_power, pitch_derivatives

        e = self._e
        theta = self._theta
        e[:, 0] = x[self._eq_idx]
        e[self.dfig_pos, 1] = x[self._ed_idx]
        theta[self.sg_pos] = x[self._delta_idx]
        c = np.cos(theta)
        s = np.sin(theta)
        isrc = self._isrc
        # GSC current (DFIG frame, machine base) as a known source in XY on the system base:
        # [X, Y] = T(0) [q, d] = [igq, -igd]
        isrc[2 * self.dfig_pos] = x[self._igq_idx] * self._dfig_src_scale
        isrc[2 * self.dfig_pos + 1] = -x[self._igd_idx] * self._dfig_src_scale
        i_xy = solver.solve_cs(e, c, s, isrc)
        ix = i_xy[0::2]
        iy = i_xy[1::2]
        i_t = np.empty((self.n_gen, 2))
        i_t[:, 0] = (c * ix + s * iy) * self._to_mach
        i_t[:, 1] = (s * ix - c * iy) * self._to_mach
        dx = np.empty_like(x)
        a = None if actions is None else np.asarray(actions, dtype=float)

        for grp in self._dfig_groups:
            p, tp, pp, cp_, rp = grp.params
            mem = grp.members
            it = i_t[self.dfig_pos[mem]]
            idx = grp.index
            xd = x[idx["dfig"]]
            w_rsc = x[idx["rsc"]]
            z_c = x[idx["conv"]]
            z_p = x[idx["pitch"]]
            omega = xd[:, 0]
            vt = dfig_terminal_voltage(xd, it, p)
            pref = mppt_power(omega, tp)
            u, dw = rsc_pi_evaluate(w_rsc, xd, it, vt, pref, self._vref_dfig[mem], p, rp)
            if a is not None or self._any_ext_dfig:
                ext = self._act_dfig[mem]
                rows = ext[:, 0] >= 0
                if np.any(rows):
                    src = self.action0 if a is None else a
                    u = u.copy()
                    u[rows] = src[ext[rows]]
            pr = dfig_rotor_power(xd, it, u, p)
            tm = aero_torque(omega, self.wind_speed[mem], z_p[:, 0], tp)
            dx[idx["dfig"]] = dfig_derivatives(xd, it, u, tm, p)
            dx[idx["rsc"]] = dw
            dx[idx["conv"]] = converter_derivatives(z_c, vt, pr, cp_)
            dx[idx["pitch"]] = pitch_derivatives(z_p, omega, pp)
            if out is not None:
                out.setdefault("dfig", []).append((mem, it, vt, u, pr, pref, w_rsc, z_c, xd, tm))

        for grp in self._sg_groups:
            (p,) = grp.params
            mem = grp.members
            it = i_t[self.sg_pos[mem]]
            idx = grp.index
            xs = x[idx["sg"]]
            efd = self._efd0[mem]
            if a is not None or self._any_ext_sg:
                ext = self._act_sg[mem]
                rows = ext >= 0
                if np.any(rows):
                    src = self.action0 if a is None else a
                    efd = efd.copy()
                    efd[rows] = src[ext[rows]]
            pm = self._pm0[mem]
            dx[idx["sg"]] = sg_derivatives(xs, it, efd[:, None], pm, p)
            if out is not None:
                out.setdefault("sg", []).append((mem, it, xs, efd, pm))
        return dx

    # ------------------------------------------------------------------ measurements
    DFIG_MEASUREMENTS = ("Ps", "Qs", "Vt", "Iq", "Id", "omega_r", "Vdc", "Pref", "Psref", "Qsref")
    SG_MEASUREMENTS = ("Pe", "Qe", "Vt", "Iq", "Id", "omega")

    @property
    def measurement_names(self) -> dict[str, tuple[str, ...]]:
        """Per generator, the names of its local measurements (units: ``envs.env`` docstring)."""
        return {g: (self.DFIG_MEASUREMENTS if k == "dfig" else self.SG_MEASUREMENTS)
                for g, k in zip(self.gen_names, self.gen_kinds)}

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
        return {g: dict(zip(self.measurement_names[g], flat[sl])) for g, sl in self.measurement_slices.items()}

    def measure_flat(self, t: float, x: np.ndarray, actions=None) -> np.ndarray:
        """The measurements as one flat vector (order :attr:`measurement_names_flat`)."""
        from envs.dfig import stator_power
        from envs.sg import sg_outputs

        out: dict = {}
        x = np.asarray(x, dtype=float)
        self._evaluate(x, actions, self._topos[self.schedule.index(t)].solver, out)
        res = {}
        for mem, it, vt, u, pr, pref, w_rsc, z_c, xd, tm in out.get("dfig", []):
            pq = stator_power(vt, it)
            for r, j in enumerate(mem):
                rp = self.rsc_params[j]
                if rp.mode == "pf":
                    qref = rp.tan_phi * pref[r]
                else:
                    vm = float(np.hypot(vt[r, 0], vt[r, 1]))
                    from envs.rsc_pi import rsc_pi_gains

                    g = rsc_pi_gains(self.dfig_params[j], rp)
                    qref = g.kp_v * (self._vref_dfig[j] - vm - rp.x_droop * pq[r, 1]) + g.ki_v * w_rsc[r, 2]
                res[self.dfig_names[j]] = [pq[r, 0], pq[r, 1], float(np.hypot(vt[r, 0], vt[r, 1])), it[r, 0], it[r, 1],
                                           xd[r, 0], z_c[r, 0] * self.conv_params[j].vdc_nom, pref[r],
                                           pref[r] - w_rsc[r, 5], qref]
        for mem, it, xs, efd, pm in out.get("sg", []):
            for r, j in enumerate(mem):
                p = self.sg_params[j]
                pe, qe = sg_outputs(xs[r], it[r], p)
                vq = xs[r, 1] - p.xdp * it[r, 1]
                vd = p.xq * it[r, 0]
                res[self.sg_names[j]] = [pe, qe, float(np.hypot(vq, vd)), it[r, 0], it[r, 1], xs[r, 2]]
        return np.array([v for g in self.gen_names for v in res[g]], dtype=float)

    def measure_history(self, ts, xs, actions=None) -> dict[str, dict[str, np.ndarray]]:
        """Measurements along a trajectory: ``{gen: {name: (m,) array}}``."""
        m = np.array([self.measure_flat(t, x, actions) for t, x in zip(ts, xs)])
        out = {}
        for g, sl in self.measurement_slices.items():
            out[g] = {name: m[:, sl.start + i] for i, name in enumerate(self.measurement_names[g])}
        return out

    # ------------------------------------------------------------------ monitors
    def angle_spread_deg(self, x: np.ndarray) -> float:
        """Spread (max - min) of the SG rotor angles, degrees (0 with fewer than two SGs)."""
        if self._delta_idx.size < 2:
            return 0.0
        d = x[self._delta_idx]
        return float(np.degrees(d.max() - d.min()))

    def vdc_volts(self, x: np.ndarray) -> np.ndarray:
        """DC-link voltage of every DFIG, V."""
        vdc_idx = [self.layout.index(f"{g}.vdc") for g in self.dfig_names]
        return np.array([x[i] * c.vdc_nom for i, c in zip(vdc_idx, self.conv_params)])

    def termination_reason(self, x: np.ndarray) -> str | None:
        """Why an episode must end at ``x``, or None: loss of synchronism (SG angle spread above
        180 degrees) or a protection trip (a DC-link voltage above its trip level)."""
        spread = self.angle_spread_deg(x)
        if spread > 180.0:
            return f"loss of synchronism: SG rotor-angle spread {spread:.1f} deg > 180 deg"
        if self.dfig_names:
            v = self.vdc_volts(x)
            for g, vg, c in zip(self.dfig_names, v, self.conv_params):
                if vg > c.vdc_trip:
                    return f"protection trip: DC-link voltage of {g} {vg:.0f} V > {c.vdc_trip:.0f} V"
        return None

    # ------------------------------------------------------------------ linearisation and step
    def jacobian(self, x: np.ndarray | None = None, t: float = 0.0, actions=None, rel_step: float = 1e-6) -> np.ndarray:
        """Central-difference Jacobian ``d rhs / d x`` at ``x`` (default :attr:`x0`)."""
        from envs.integrate import numerical_jacobian

        x = self.x0 if x is None else np.asarray(x, dtype=float)
        solver = self._topos[self.schedule.index(t)].solver
        return numerical_jacobian(lambda y: self._evaluate(y, actions, solver), x, rel_step)

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues (1/s) of the Jacobian at the operating point, pre-fault network (cached)."""
        if getattr(self, "_eig0", None) is None:
            solver = self._pre_solver()
            from envs.integrate import numerical_jacobian

            self._eig0 = np.linalg.eigvals(numerical_jacobian(lambda y: self._evaluate(y, None, solver), self.x0))
        return self._eig0

    def _pre_solver(self):
        return _Topology(self.schedule.pre, self._z_sys, self._rotating).solver

    def step_check(self, dt: float):
        """``envs.integrate.check_step`` of ``dt`` against :meth:`eigenvalues` (no raise)."""
        from envs.integrate import check_step

        return check_step(self.eigenvalues(), dt, on_fail="ignore")

    def checked_step(self, dt: float | None = None, on_fail: str = "raise") -> float:
        """The RK4 step to use: ``dt`` (default :attr:`DEFAULT_DT`), checked against the fastest
        mode of the linearisation at the operating point; ``SimulationError`` if it is outside
        the RK4 stability region (``on_fail="warn"`` only warns)."""
        from envs.integrate import check_step

        h = self.DEFAULT_DT if dt is None else dt
        check_step(self.eigenvalues(), h, on_fail=on_fail)
        return float(h)

    def turbulent_wind(self, duration: float, rng):
        """A seeded effective-wind function ``v(t) -> (n_dfig,)`` around :attr:`wind_speed0`."""
        raise NotImplementedError("pending envs.wind")
