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
offset-free choice, ``torchmpc/bank.py``); for an SG ``DisturbanceModel(torque=True, output=())``.

Operating points of an SG bank: the slips move the DFIG dispatch of the case (so an SG of ``rps``
sees different loadings of the wind area); a case without DFIGs has a single operating point
(``slips=None``: a one-member bank at the case dispatch).

Caching: the linearisations (about 0.1-0.5 s each) are cached in this process only
(``functools.lru_cache`` keyed on the case name, the slip and the generator) when the case is
given by name; nothing is written to disk. :func:`clear_cache` empties it.
"""
from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

__all__ = ["BankInfo", "LocalModel", "build_bank", "local_model", "clear_cache", "DEFAULT_BANK_SLIPS"]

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
        ``A1, A2, B, C1, C2, M_ii, x0, u0, y0, I_T0, Bd`` (Eq. 9, 18-19; machine base).
    s_mach : float
        Machine rating, MVA.
    state_names : tuple of str
    wind_speed : tuple of float
        The wind speeds (m/s) of every DFIG at this operating point.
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

    def summary(self) -> dict:
        """JSON-ready summary (without the matrices)."""
        return {
            "case": self.case, "generator": self.generator, "kind": self.kind, "slips": list(self.slips),
            "slips_reached": list(self.slips_reached), "Ts": self.Ts, "Np": self.Np, "Nu": self.Nu,
            "u_names": list(self.u_names), "y_names": list(self.y_names), "i_names": list(self.i_names),
            "u_op": [list(u) for u in self.u_op], "y_op": [list(y) for y in self.y_op],
            "i_op": [list(i) for i in self.i_op], "max_real_eig": list(self.max_real_eig),
            "warnings": list(self.warnings),
        }


def _mech_column(kind: str, p, x0, i0, u0, m0: float) -> np.ndarray:
    """``d(dx/dt)/d(mechanical input)`` by a central difference (affine: exact to rounding)."""
    h = 1e-3 * max(1.0, abs(m0))
    if kind == "dfig":
        from envs.dfig import dfig_derivatives as f
    else:
        from envs.sg import sg_derivatives as f
    d = (np.asarray(f(x0, i0, u0, m0 + h, p)) - np.asarray(f(x0, i0, u0, m0 - h, p))) / (2 * h)
    return d.reshape(-1, 1)


def _unit(plant, generator: str):
    for u in list(plant.dfig_units) + list(plant.sg_units):
        if u.name == generator:
            return u
    from envs.errors import UnknownNameError
    raise UnknownNameError(f"unknown generator {generator!r}; known: {list(plant.gen_names)}")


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
               Ts: float = 1e-3, Np: int = 10, Nu: int = 3, disturbance=None, unstable: str = "warn"):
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
        Default: torque + Qs output disturbance for a DFIG, torque only for an SG.
    unstable : {"warn", "error", "ignore"}
        Passed to ``ModelBank.from_continuous``.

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
    if disturbance is None:
        disturbance = DisturbanceModel(torque=True, output=(1,)) if kind == "dfig" else DisturbanceModel(torque=True)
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
        u_names, y_names = ("Efd",), ("Pe", "Qe")
    info = BankInfo(
        case=locs[0].case, generator=generator, kind=kind, slips=tuple(labels),
        slips_reached=tuple(lm.slip_reached for lm in locs), Ts=float(Ts), Np=int(Np), Nu=int(Nu),
        u_names=u_names, y_names=y_names, i_names=("Iq", "Id"),
        u_op=tuple(tuple(float(v) for v in lm.blocks["u0"]) for lm in locs),
        y_op=tuple(tuple(float(v) for v in lm.blocks["y0"]) for lm in locs),
        i_op=tuple(tuple(float(v) for v in lm.blocks["I_T0"]) for lm in locs),
        max_real_eig=max_re, warnings=msgs, models=tuple(locs),
    )
    del torch
    return bank, info
