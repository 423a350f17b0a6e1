"""Model banks of the plant's generators, built from its small-signal model (paper Sec. 3.1-3.2).

For each bank operating point (a DFIG slip, paper Sec. 4.1: S = 0.2, 0.1, 0.01, -0.1, -0.2) the
plant is built at that slip with the chosen generator driven externally
(``envs.system.Plant.from_case(case, slip=s, external=[generator])``) and linearised
(``envs.linearize.linearize(plant, full=False)``: the machine-level blocks of Eq. 9-18, no
whole-system Jacobian). The generator's local blocks (``model.local(generator)``: ``A1, A2, B,
C1, C2, M_ii`` and the operating point ``x0, u0, y0, I_T0``) become one
:class:`torchmpc.interaction.InteractionModel` (Eq. 21-23), and the members are discretised and
augmented by :meth:`torchmpc.bank.ModelBank.from_continuous` (Eq. 24-27).

Conventions (``envs/README.md``): a DFIG has ``x = [omega_r, E'q, E'd]``, ``u = [Vqr, Vdr]``,
``y = [Ps, Qs]``, ``I_T = [Iq, Id]``; an SG ``x = [delta, E'q, omega]``, ``u = [Efd]``,
``y = [Pe, Qe]``; all on the machine's own MVA base, time in seconds.

Disturbance column ``Bd`` (Eq. 9's ``dt_i``, the wind / mechanical input): the derivative of the
machine's state equations with respect to its mechanical input, computed here by a central
difference of ``envs.dfig.dfig_derivatives`` in ``Tm`` (DFIG; equals
``envs.dfig.dfig_torque_column`` = ``[1/(2H), 0, 0]``, tested) or of ``envs.sg.sg_derivatives``
in ``Pm`` (SG). The equations are affine in that input, so the difference is exact to rounding.

Default disturbance model: for a DFIG ``DisturbanceModel(torque=True, output=(1,))`` (a random-walk
torque state plus an integrating disturbance on Qs: two integrators for two outputs, the
offset-free choice, ``torchmpc/bank.py``); for an SG it depends on the SG model (below).

SG local model (``sg_model``; the filter's detectability decides it)
--------------------------------------------------------------------
The controller's Kalman gain is designed on the *measured-current* pair
(``torchmpc.estimation.estimator_pair``: the machine's Eq. 9 with the stator current ``I_T`` as a
measured input). For an SG in its rotor frame (``envs/README.md``: ``Iq, Id`` in the rotor frame)
that pair sees only ``E'q``: with the current given, ``Pe`` and ``Qe`` depend on ``E'q`` alone
(``C1 = [0, c, 0]``), ``delta`` appears in no equation but its own (``A1``'s delta column is zero)
and ``omega`` only in ``d delta/dt``. So ``delta``, ``omega`` and the random-walk torque state
that drives ``omega`` are *unobservable*, with eigenvalues on the unit circle (pure
integrators, ``D = 0``), and carry process noise: the filtering DARE has no stabilising solution
(in exact arithmetic none exists; ``torchmpc.estimation.KalmanBank`` rejects such a member at
every sample time, naming the unobservable eigenvalue 1, by the PBH test with its stability margin,
``torchmpc/stability.py``; left to itself, ``scipy.linalg.solve_discrete_are`` may raise or
return a numerically "converged" P, depending on the sample time and the CPU's rounding, whose
gains on the unobservable states are meaningless: about -650 on ``delta`` and -0.8 on the
torque at 1 ms; with such a gain in the closed loop (cps, bolted
B3-1 fault, filter warm-started before it) the first fault sample moves the delta estimate by
600 rad and the speed estimate to 1.6 pu, 50 ms later they are 1.3e4 rad and 13 pu, and the
MPC follows them: this, not the objective, is why the SG MPC lost synchronism for any fault).
No disturbance model can fix that (the unobservable modes are the machine's own), so
``sg_model`` changes the *states and outputs* of the SG member instead:

``"electrical"`` (default): ``x = [E'q]``, ``y = [Pe, Qe]``, no disturbance state. Only what the
    local signals observe. The mechanical states do not influence the held-current prediction
    of ``Pe, Qe`` at all (``A1``'s E'q row and ``C1`` have no delta/omega entries); what is lost
    is the current's response to the rotor angle over the horizon (``M_ii``'s delta column),
    which the measured current re-supplies every sample (Eq. 23).
``"speed"``: ``x = [E'q, omega]``, ``y = [Pe, Qe, omega]`` (the measured rotor speed added as an
    output, the signal every PSS uses; the plant measures it), a random-walk torque state on
    the speed row (observable through the speed: the governor's and load's mechanical-power
    changes). Needed for a speed regulator (Eq. 38). ``delta`` is still dropped (it stays
    unobservable and an estimation error in it has no effect on the held-current prediction:
    ``A1 e_delta = 0``, ``C1 e_delta = 0``).
``"full"``: ``x = [delta, E'q, omega]``, ``y = [Pe, Qe]``, torque disturbance: kept for
    comparison of the banks; its filter DARE is ill-posed (above) and ``KalmanBank`` (so any
    controller) rejects it with ``ModelBankError``.
``"electrical"`` and ``"speed"`` have no unobservable unit-circle mode on either pair (PBH test);
their DAREs have stabilising solutions at 1 ms and 10 ms and the filter's error dynamics with the
measured current are strictly stable; ``"full"`` fails the PBH test on the measured-current pair
(``tests/test_plant_banks.py``).

Operating points of an SG bank: the slips move the DFIG dispatch of the case (so an SG of ``rps``
sees different loadings of the wind area); a case without DFIGs has a single operating point
(``slips=None``: a one-member bank at the case dispatch).

Voltage-oriented frame (``build_bank(..., voltage_angle=phi_ref)``, used by the trainer's MPC
adapter; default None keeps the plant's fixed [q, d] frame). Why: in ``rps`` the synchronous
machines have no governor, so the system frequency drifts whenever the farm's power changes and
every DFIG phasor (V_T, I_T, E', rotor voltage) keeps rotating in the plant's fixed 60 Hz frame;
a member linearised in that frame around its own power-flow angle then sees its input gains point
the wrong way after some tens of degrees (the first-ramp collapse of ``mppt``, README "Running
experiments"). The DFIG equations are equivariant under one rotation of every [q, d] pair (the
stator power ``[Ps, Qs]`` of Eq. 3 is a dot and a cross product; Eq. 1 couples q and d only
through ``J = [[0, 1], [-1, 0]]``, which commutes with rotations), so a member can be written in
any frame rotated by a constant angle. Member ``j`` is rotated by
``phi_j = theta_j0 - phi_ref``, ``theta_j0 = atan2(Vd0, Vq0)`` the angle of its operating terminal
voltage in the plant frame (:func:`voltage_angle`), with ``r = R(-phi_j)``,
``R(a) = [[cos a, -sin a], [sin a, cos a]]`` acting on [q, d] column vectors (``R(-theta) V_T`` has
zero d component) and ``T = blockdiag(1, r)`` on ``x = [omega_r, E'q, E'd]``::

    A1' = T A1 T',  A2' = T A2 r',  B' = T B r',  C1' = C1 T',  C2' = C2 r',  M_ii' = r M_ii T',
    Bd' = T Bd,  x0' = T x0,  u0' = r u0,  I_T0' = r I_T0,  y0' = y0.

In its frame every member's operating terminal voltage lies at the same angle ``phi_ref``
(``phi_ref = 0``: along the q axis). The transform is a similarity (same eigenvalues, same
input-output behaviour up to the input rotation; tested). SG members are unchanged (their frame
is their rotor). The controller must then see the measured current and apply its rotor voltage in
the frame that puts the *measured* terminal voltage at ``phi_ref`` (``trainers.controller_factory``).

Rotor current (beyond the paper; :func:`rotor_current_constraint`). A DFIG member's blocks carry
``Kr`` (2, nx + ni): the rotor current ``i_r = Kr [x; I_T]`` of ``envs.dfig.dfig_rotor_current``
(``iqr = -E'd/Xm + (Xm/Xrr) Iq``, ``idr = E'q/Xm + (Xm/Xrr) Id``: linear, so its Jacobian by a
central difference is exact to rounding), in the member's frame (``Kr' = r Kr blockdiag(T', r')``;
both parts commute with the rotation, so ``Kr`` is the same in every frame).
:func:`rotor_current_constraint` turns it into the MPC's soft output constraint
(``torchmpc.mpc.OutputConstraint``) on a regular polygon of ``sides`` sides inscribed in the
circle ``|i_r| <= I_max``: ``sides/2`` two-sided rows ``|[cos a_k, sin a_k] i_r| <= I_max cos(pi/sides)``,
``a_k = 2 pi k / sides``.

Caching: the linearisations (about 0.1-0.5 s each) are cached in this process only
(``functools.lru_cache`` keyed on the case name, the slip and the generator) when the case is
given by name; nothing is written to disk. :func:`clear_cache` empties it.
"""
from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

__all__ = ["BankInfo", "LocalModel", "build_bank", "local_model", "clear_cache", "DEFAULT_BANK_SLIPS",
           "voltage_angle", "rotation", "voltage_frame", "SG_MODELS", "sg_variant", "rotor_current_constraint"]

#: The paper's bank slips (Sec. 4.1).
DEFAULT_BANK_SLIPS = (0.2, 0.1, 0.01, -0.1, -0.2)


@dataclass(frozen=True)
class LocalModel:
    """One generator's local small-signal model at one operating point (numpy, read-only copies).

    Attributes
    ----------
    case : str
        Case name.
    generator, kind : str
        Generator name and ``"dfig"`` / ``"sg"``.
    slip : float or None
        Requested DFIG slip of the operating point (None: case dispatch).
    slip_reached : float or None
        For a DFIG ``1 - omega_r0``; None for an SG.
    blocks : dict
        ``A1, A2, B, C1, C2, M_ii, x0, u0, y0, I_T0, Bd`` (Eq. 9, 18-19; machine base); a DFIG's
        also ``Kr``, its rotor current on ``[x; I_T]`` (module docstring).
    s_mach : float
        Machine rating, MVA.
    state_names : tuple of str
    wind_speed : tuple of float
        The wind speeds (m/s) of every DFIG at this operating point.
    frame_angle : float
        Angle ``phi`` (rad) of the [q, d] frame of ``blocks`` from the plant's fixed frame:
        ``[q, d]_blocks = R(-phi) [q, d]_plant`` (0: the plant frame; :func:`voltage_frame`).
    """

    case: str
    generator: str
    kind: str
    slip: Optional[float]
    slip_reached: Optional[float]
    blocks: dict
    s_mach: float
    state_names: tuple
    wind_speed: tuple
    frame_angle: float = 0.0


@dataclass(frozen=True)
class BankInfo:
    """What :func:`build_bank` built (for logs and ``metrics.json``).

    Attributes
    ----------
    case, generator, kind : str
    slips : tuple of float
        Bank member labels (requested slips; ``(0.0,)`` for a one-point SG bank).
    slips_reached : tuple
        ``1 - omega_r0`` of each member (DFIG) or None (SG).
    Ts : float
        Sample time, s.
    Np, Nu : int
        Horizons.
    u_names, y_names, i_names : tuple of str
        Input, output and stator-current names in bank order.
    u_op, y_op, i_op : tuple of tuple of float
        Per-member operating points (pu, machine base).
    max_real_eig : tuple of float
        Largest real part of each member's continuous ``A = A1 + A2 M_ii`` (1/s): positive means
        the local model has a right-half-plane mode (e.g. the rps DFIG at S = -0.1, -0.2).
    warnings : tuple of str
        ``ModelBankWarning`` messages raised while building.
    models : tuple of LocalModel
        The members as built (in the bank's frame: see ``frame_angle`` of each).
    voltage_angle : float or None
        ``phi_ref`` (rad) of a voltage-oriented bank (module docstring); None: plant frame.
    member_angles : tuple
        ``theta_j0`` (rad): each member's operating terminal-voltage angle in the plant's fixed
        frame (DFIG), None for an SG. ``u_op``, ``i_op`` are in the bank's frame.
    """

    case: str
    generator: str
    kind: str
    slips: tuple
    slips_reached: tuple
    Ts: float
    Np: int
    Nu: int
    u_names: tuple
    y_names: tuple
    i_names: tuple
    u_op: tuple
    y_op: tuple
    i_op: tuple
    max_real_eig: tuple
    warnings: tuple = ()
    models: tuple = field(default=(), repr=False)
    voltage_angle: Optional[float] = None
    member_angles: tuple = ()

    def summary(self) -> dict:
        """JSON-ready summary (without the matrices)."""
        return {
            "case": self.case, "generator": self.generator, "kind": self.kind, "slips": list(self.slips),
            "slips_reached": list(self.slips_reached), "Ts": self.Ts, "Np": self.Np, "Nu": self.Nu,
            "u_names": list(self.u_names), "y_names": list(self.y_names), "i_names": list(self.i_names),
            "u_op": [list(u) for u in self.u_op], "y_op": [list(y) for y in self.y_op],
            "i_op": [list(i) for i in self.i_op], "max_real_eig": list(self.max_real_eig),
            "warnings": list(self.warnings), "voltage_angle": self.voltage_angle,
            "member_angles": list(self.member_angles),
        }


def voltage_angle(ps, qs, iq, id_):
    """Terminal-voltage angle ``atan2(Vd, Vq)`` (rad) from the stator power and current.

    Inverts Eq. 3, ``[Ps, Qs] = [[Iq, Id], [Id, -Iq]] [Vq, Vd]`` (``envs.dfig.stator_power``)::

        Vq = (Iq Ps + Id Qs) / |I|^2,   Vd = (Id Ps - Iq Qs) / |I|^2,

    and the common positive factor ``1/|I|^2`` drops out of the ``atan2``. Singular where
    ``|Ps + j Qs| = |V_T| |I_T|`` is zero (no current or no voltage): the caller decides what to do
    there (the MPC adapter holds its last angle). Works on floats and on numpy arrays alike.
    """
    return np.arctan2(id_ * ps - iq * qs, iq * ps + id_ * qs)


_angle = voltage_angle   # (build_bank's argument of the same name shadows the function)


def rotation(phi: float) -> np.ndarray:
    """``R(phi) = [[cos phi, -sin phi], [sin phi, cos phi]]`` on a [q, d] column vector."""
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def voltage_frame(lm: LocalModel, reference: float = 0.0) -> LocalModel:
    """``lm`` rotated so its operating terminal voltage lies at angle ``reference`` (rad).

    DFIG only (an SG model is returned unchanged): the rotation angle is
    ``phi = theta_0 - reference`` with ``theta_0 = voltage_angle(y0, I_T0)``; the blocks are
    transformed as in the module docstring and ``frame_angle`` records ``lm.frame_angle + phi``.
    """
    import dataclasses

    if lm.kind != "dfig":
        return lm
    b = lm.blocks
    th0 = float(voltage_angle(b["y0"][0], b["y0"][1], b["I_T0"][0], b["I_T0"][1]))
    phi = th0 - float(reference)
    r = rotation(-phi)
    T = np.eye(3)
    T[1:, 1:] = r
    nb = dict(A1=T @ b["A1"] @ T.T, A2=T @ b["A2"] @ r.T, B=T @ b["B"] @ r.T, C1=b["C1"] @ T.T,
              C2=b["C2"] @ r.T, M_ii=r @ b["M_ii"] @ T.T, x0=T @ b["x0"], u0=r @ b["u0"],
              y0=np.array(b["y0"], dtype=float), I_T0=r @ b["I_T0"], Bd=T @ b["Bd"])
    if "Kr" in b:
        nb["Kr"] = r @ b["Kr"] @ np.block([[T.T, np.zeros((3, 2))], [np.zeros((2, 3)), r.T]])
    for v in nb.values():
        v.setflags(write=False)
    return dataclasses.replace(lm, blocks=nb, frame_angle=float(lm.frame_angle + phi))


def _mech_column(kind: str, p, x0, i0, u0, m0: float) -> np.ndarray:
    """``d(dx/dt)/d(mechanical input)`` by a central difference (affine: exact to rounding)."""
    h = 1e-3 * max(1.0, abs(m0))
    if kind == "dfig":
        from envs.dfig import dfig_derivatives as f
    else:
        from envs.sg import sg_derivatives as f
    d = (np.asarray(f(x0, i0, u0, m0 + h, p)) - np.asarray(f(x0, i0, u0, m0 - h, p))) / (2 * h)
    return d.reshape(-1, 1)


def _rotor_current_rows(p, x0, i0) -> np.ndarray:
    """``d i_r / d[x; I_T]`` (2, nx + 2) of ``envs.dfig.dfig_rotor_current`` by central differences
    (the map is linear: exact to rounding)."""
    from envs.dfig import dfig_rotor_current

    z0 = np.concatenate([np.asarray(x0, dtype=float), np.asarray(i0, dtype=float)])
    nx = len(x0)
    cols = []
    for k in range(len(z0)):
        e = np.zeros_like(z0)
        e[k] = 1e-3
        zp, zm = z0 + e, z0 - e
        cols.append((np.asarray(dfig_rotor_current(zp[:nx], zp[nx:], p))
                     - np.asarray(dfig_rotor_current(zm[:nx], zm[nx:], p))) / 2e-3)
    return np.stack(cols, 1)


def rotor_current_constraint(info, limit: float, sides: int = 8, steps=(), weight=None):
    """The MPC's soft rotor-current constraint ``|i_r| <= limit`` (module docstring) for the DFIG
    bank of ``info`` (:class:`BankInfo` of :func:`build_bank`): a ``torchmpc.mpc.OutputConstraint``
    with the polygon of ``sides`` sides inscribed in the circle, at the prediction ``steps``
    (empty: every step) with the violation weight ``weight`` (None: the layer's default).

    Raises
    ------
    ValueError
        Not a DFIG bank, members whose rotor-current rows differ, ``limit`` not positive and
        finite, ``sides`` not an even integer >= 4.
    """
    from torchmpc.mpc import OutputConstraint

    if info.kind != "dfig":
        raise ValueError(f"rotor_current_constraint: expected a DFIG bank, got a {info.kind!r} bank")
    if not (isinstance(limit, (int, float)) and math.isfinite(limit) and limit > 0):
        raise ValueError(f"rotor_current_constraint: expected a positive finite current limit (pu), got {limit!r}")
    if isinstance(sides, bool) or not isinstance(sides, int) or sides < 4 or sides % 2:
        raise ValueError(f"rotor_current_constraint: expected an even number of sides >= 4, got {sides!r}")
    Kr = info.models[0].blocks["Kr"]
    for lm in info.models[1:]:
        if not np.allclose(lm.blocks["Kr"], Kr, rtol=1e-9, atol=1e-12):
            raise ValueError("rotor_current_constraint: the members' rotor-current rows differ (members of "
                             "different machines)")
    a = 2 * np.pi * np.arange(sides // 2) / sides
    rows = np.stack([np.cos(a), np.sin(a)], 1) @ Kr
    bound = float(limit) * math.cos(math.pi / sides)
    k = sides // 2
    return OutputConstraint(rows=tuple(map(tuple, rows.tolist())), z_min=(-bound,) * k, z_max=(bound,) * k,
                            steps=tuple(steps), weight=weight)


def _unit(plant, generator: str):
    for u in list(plant.dfig_units) + list(plant.sg_units):
        if u.name == generator:
            return u
    from envs.errors import UnknownNameError
    raise UnknownNameError(f"unknown generator {generator!r}; known: {list(plant.gen_names)}")


#: SG local models of :func:`build_bank` (module docstring): kept states, added measured outputs
SG_MODELS = {"electrical": (("Eq",), ()), "speed": (("Eq", "omega"), ("omega",)), "full": (("delta", "Eq", "omega"), ())}


def sg_variant(lm: LocalModel, sg_model: str) -> LocalModel:
    """The SG local model ``lm`` reduced to the states of ``sg_model`` and with its measured outputs.

    Keeps the rows/columns of the named states in ``A1, A2, B, C1, M_ii, x0, Bd`` (the dropped
    states' influence through ``M_ii`` is left to the measured current, Eq. 23) and appends, for
    every added output, the row ``C1 = e_state``, ``C2 = 0`` with operating value ``x0[state]``.
    A DFIG model is returned unchanged.

    Raises
    ------
    ValueError
        Unknown ``sg_model``.
    """
    import dataclasses

    if sg_model not in SG_MODELS:
        raise ValueError(f"sg_model: expected one of {tuple(SG_MODELS)}, got {sg_model!r}")
    if lm.kind != "sg" or sg_model == "full":
        return lm
    keep, extra = SG_MODELS[sg_model]
    short = [n.split(".", 1)[-1] for n in lm.state_names]
    k = [short.index(n) for n in keep]
    b = lm.blocks
    C1 = b["C1"][:, k]
    C2, y0 = b["C2"], b["y0"]
    for name in extra:
        row = np.zeros((1, len(k)))
        row[0, keep.index(name)] = 1.0
        C1 = np.vstack([C1, row])
        C2 = np.vstack([C2, np.zeros((1, C2.shape[1]))])
        y0 = np.append(y0, b["x0"][short.index(name)])
    nb = dict(A1=b["A1"][np.ix_(k, k)], A2=b["A2"][k], B=b["B"][k], C1=C1, C2=C2, M_ii=b["M_ii"][:, k],
              x0=b["x0"][k], u0=np.array(b["u0"], dtype=float), y0=np.asarray(y0, dtype=float),
              I_T0=np.array(b["I_T0"], dtype=float), Bd=b["Bd"][k])
    for v in nb.values():
        v.setflags(write=False)
    return dataclasses.replace(lm, blocks=nb, state_names=tuple(lm.state_names[i] for i in k))


def _compute_local(case, slip: Optional[float], generator: str) -> LocalModel:
    from envs.linearize import linearize
    from envs.system import Plant

    plant = Plant.from_case(case, slip=slip, external=[generator])
    unit = _unit(plant, generator)
    model = linearize(plant, full=False)
    loc = model.local(generator)
    kind = loc["kind"]
    m0 = float(unit.op.tm) if kind == "dfig" else float(unit.op.pm)
    Bd = _mech_column(kind, unit.p, loc["x0"], loc["I_T0"], loc["u0"], m0)
    blocks = {k: np.array(loc[k], dtype=float) for k in ("A1", "A2", "B", "C1", "C2", "M_ii", "x0", "u0", "y0", "I_T0")}
    blocks["Bd"] = Bd
    if kind == "dfig":
        blocks["Kr"] = _rotor_current_rows(unit.p, loc["x0"], loc["I_T0"])
    for v in blocks.values():
        v.setflags(write=False)
    return LocalModel(
        case=str(getattr(plant.case, "name", case)), generator=generator, kind=kind,
        slip=None if slip is None else float(slip),
        slip_reached=float(1.0 - loc["x0"][0]) if kind == "dfig" else None,
        blocks=blocks, s_mach=float(loc["s_mach"]), state_names=tuple(loc["state_names"]),
        wind_speed=tuple(float(v) for v in np.atleast_1d(plant.wind_speed0)),
    )


@functools.lru_cache(maxsize=256)
def _cached_local(case: str, slip: Optional[float], generator: str) -> LocalModel:
    return _compute_local(case, slip, generator)


def local_model(case, slip: Optional[float], generator: str) -> LocalModel:
    """The local model of ``generator`` with the plant at DFIG slip ``slip`` (cached by name).

    Parameters
    ----------
    case : str or envs.case.Case
        A built-in case name or JSON path (cached), or a loaded case (not cached).
    slip : float or None
        DFIG slip of the operating point; None = the case dispatch.
    generator : str
        Generator name (e.g. ``"WF"``, ``"SG1"``, ``"WT3"``).
    """
    s = None if slip is None else float(slip)
    if isinstance(case, str):
        return _cached_local(case, s, generator)
    return _compute_local(case, s, generator)


def clear_cache() -> None:
    """Forget the cached linearisations."""
    _cached_local.cache_clear()


def build_bank(case="rps", generator: str = "WF", slips: Optional[Sequence[float]] = DEFAULT_BANK_SLIPS,
               Ts: float = 1e-3, Np: int = 10, Nu: int = 3, disturbance=None, unstable: str = "warn",
               voltage_angle: Optional[float] = None, sg_model: str = "electrical"):
    """Build the model bank of one generator (module docstring).

    Parameters
    ----------
    case : str or Case
        Case (``"rps"``, ``"cps"``, ``"rps-farm"``, a JSON path, or a loaded case).
    generator : str
        The generator the bank models.
    slips : sequence of float or None
        DFIG slips of the bank's operating points (paper: 0.2, 0.1, 0.01, -0.1, -0.2). None: one
        member at the case dispatch (the only choice for a case without DFIGs).
    Ts : float
        Control sample time, s.
    Np, Nu : int
        Prediction and control horizons (samples).
    disturbance : torchmpc.bank.DisturbanceModel, optional
        Default: torque + Qs output disturbance for a DFIG; for an SG none with
        ``sg_model="electrical"``, torque with ``"speed"`` and ``"full"``.
    unstable : {"warn", "error", "ignore"}
        Passed to ``ModelBank.from_continuous``.
    voltage_angle : float or None
        None (default): every member in the plant's fixed [q, d] frame. A float ``phi_ref`` (rad):
        every DFIG member in its own voltage-oriented frame with the operating terminal voltage at
        angle ``phi_ref`` (:func:`voltage_frame`, module docstring).
    sg_model : {"electrical", "speed", "full"}
        States and outputs of an SG member (module docstring): ``x = [E'q]``, ``y = [Pe, Qe]``
        (default); ``x = [E'q, omega]``, ``y = [Pe, Qe, omega]``; or ``x = [delta, E'q, omega]``,
        ``y = [Pe, Qe]`` (ill-posed filter: ``KalmanBank`` rejects it). Ignored for a DFIG.

    Returns
    -------
    (ModelBank, BankInfo)

    Raises
    ------
    envs.errors.UnknownNameError
        Unknown case or generator.
    ValueError
        A slip outside the MPPT range, or slips for a case without DFIGs.
    torchmpc.errors.ModelBankError
        Undetectable or ill-conditioned members.
    """
    import torch
    from torchmpc.bank import DisturbanceModel, ModelBank, ModelBankWarning
    from torchmpc.interaction import InteractionModel

    pts = [None] if slips is None else [float(s) for s in slips]
    if slips is not None and len(pts) == 0:
        raise ValueError("slips: expected at least one bank slip (or None for the case dispatch)")
    locs = [local_model(case, s, generator) for s in pts]
    kind = locs[0].kind
    if sg_model not in SG_MODELS:
        raise ValueError(f"sg_model: expected one of {tuple(SG_MODELS)}, got {sg_model!r}")
    locs = [sg_variant(lm, sg_model) for lm in locs]
    member_angles = tuple(float(_angle(lm.blocks["y0"][0], lm.blocks["y0"][1], lm.blocks["I_T0"][0],
                                              lm.blocks["I_T0"][1])) if lm.kind == "dfig" else None
                          for lm in locs)
    if voltage_angle is not None:
        if not np.isfinite(voltage_angle):
            raise ValueError(f"voltage_angle: expected a finite angle in rad or None, got {voltage_angle!r}")
        locs = [voltage_frame(lm, float(voltage_angle)) for lm in locs]
    if disturbance is None:
        if kind == "dfig":
            disturbance = DisturbanceModel(torque=True, output=(1,))
        else:
            disturbance = DisturbanceModel(torque=sg_model != "electrical")
    models = []
    for lm in locs:
        b = lm.blocks
        models.append(InteractionModel.from_blocks(b["A1"], b["A2"], b["B"], b["C1"], b["C2"], b["M_ii"],
                                                   x_op=b["x0"], u_op=b["u0"], y_op=b["y0"], i_op=b["I_T0"],
                                                   Bd=b["Bd"]))
    labels = [0.0] if slips is None else pts
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ModelBankWarning)
        bank = ModelBank.from_continuous(models, Ts, Np, Nu, slips=labels, disturbance=disturbance,
                                         unstable=unstable)
    msgs = tuple(str(w.message) for w in caught if issubclass(w.category, ModelBankWarning))
    for w in caught:  # re-emit (the caller's filters decide)
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    max_re = tuple(float(np.max(np.linalg.eigvals(m.A.numpy()).real)) for m in models)
    if kind == "dfig":
        u_names, y_names = ("Vqr", "Vdr"), ("Ps", "Qs")
    else:
        u_names, y_names = ("Efd",), ("Pe", "Qe") + SG_MODELS[sg_model][1]
    info = BankInfo(
        case=locs[0].case, generator=generator, kind=kind, slips=tuple(labels),
        slips_reached=tuple(lm.slip_reached for lm in locs), Ts=float(Ts), Np=int(Np), Nu=int(Nu),
        u_names=u_names, y_names=y_names, i_names=("Iq", "Id"),
        u_op=tuple(tuple(float(v) for v in lm.blocks["u0"]) for lm in locs),
        y_op=tuple(tuple(float(v) for v in lm.blocks["y0"]) for lm in locs),
        i_op=tuple(tuple(float(v) for v in lm.blocks["I_T0"]) for lm in locs),
        max_real_eig=max_re, warnings=msgs, models=tuple(locs),
        voltage_angle=None if voltage_angle is None or kind != "dfig" else float(voltage_angle),
        member_angles=member_angles,
    )
    del torch
    return bank, info
