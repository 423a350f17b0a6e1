"""Interaction measurement model of one generator (paper Sec. 3.1, Eq. 16-23).

The small-signal model of generator ``i`` (paper Eq. 9) is

    dX_i/dt = A1_ii X_i + A2_ii dI_Ti + B_ii U_i + dt_i
    Y_i     = C1_ii X_i + C2_ii dI_Ti

and the network ties every stator current to every state, ``dI_T = M X`` (Eq. 18). Splitting
row block ``i`` of ``M`` into its diagonal block and the rest (Eq. 20),
``dI_Ti = M_ii X_i + sum_{k != i} M_ik X_k``, and substituting into Eq. 9 gives Eq. 21-22:

    dX_i/dt = A_ii X_i + B_i U_i + h_xi + dt_i,      A_ii = A1_ii + A2_ii M_ii
    Y_i     = C_ii X_i + h_yi,                        C_ii = C1_ii + C2_ii M_ii

with the coupling ("interaction") terms of Eq. 23,

    h_xi = A2_ii sum_{k != i} M_ik X_k = A2_ii (dI_Ti - M_ii X_i)
    h_yi = C2_ii sum_{k != i} M_ik X_k = C2_ii (dI_Ti - M_ii X_i).

The right-hand forms use only *local* signals: the measured stator-current deviation
``dI_Ti`` and the machine's own state deviation ``X_i`` (in a controller, its estimate). That is
the point of the method: Eq. 22 driven by the true ``h`` reproduces the multi-machine system's
trajectory for machine ``i`` exactly (tested in ``tests/test_interaction.py``).

Conventions
-----------
* All quantities are deviations from the operating point at which the blocks were taken
  (``x_op``, ``u_op``, ``y_op``, ``i_op`` carried by the model; zero by default).
* Component order and units are the plant's (``envs/README.md``): ``dI_T = [dIq, dId]``,
  DFIG ``x = [omega_r, E'q, E'd]``, ``u = [Vqr, Vdr]``, ``y = [Ps, Qs]``; SG
  ``x = [delta, E'q, omega]``, ``u = [Efd]``, ``y = [Pe, Qe]``. The library never imports the
  plant; it only needs the matrices.
* Shapes are batch first; every function broadcasts over leading dimensions. float64 by default.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Optional

import numpy as np
import torch
from torch import Tensor

from .errors import NonFiniteError, ShapeError

__all__ = ["InteractionModel", "coupling_terms", "as_tensor"]


def as_tensor(name: str, value: Any, dtype: torch.dtype = torch.float64, ndim: Optional[int] = None) -> Tensor:
    """Convert numpy / torch / nested lists to a torch tensor of ``dtype`` and check it.

    Raises
    ------
    ShapeError
        If ``ndim`` is given and the array does not have that many dimensions.
    NonFiniteError
        If the array contains NaN or infinity.
    """
    if isinstance(value, Tensor):
        t = value.detach().to(dtype=dtype)
    else:
        t = torch.as_tensor(np.asarray(value, dtype=np.float64), dtype=dtype)
    if ndim is not None and t.dim() != ndim:
        raise ShapeError(f"{name}: expected a {ndim}-d array, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise NonFiniteError(f"{name} contains NaN or infinity")
    return t


def _expect(name: str, t: Tensor, shape: tuple) -> None:
    if tuple(t.shape) != tuple(shape):
        raise ShapeError(f"{name}: expected shape {tuple(shape)}, got {tuple(t.shape)}")


@dataclass(frozen=True, eq=False)
class InteractionModel:
    """Interaction measurement model of one generator at one operating point (Eq. 9, 22-23).

    Attributes
    ----------
    A1 : Tensor (nx, nx)
        State matrix of Eq. 9 (per unit on the machine base, time in seconds).
    A2 : Tensor (nx, ni)
        Stator-current input matrix of Eq. 9.
    B : Tensor (nx, nu)
        Control input matrix of Eq. 9 (``B_ii``, written ``B_i`` in Eq. 22).
    C1 : Tensor (ny, nx)
        Output matrix of Eq. 9.
    C2 : Tensor (ny, ni)
        Stator-current feed-through of Eq. 9.
    M_ii : Tensor (ni, nx)
        Diagonal block of the network matrix ``M`` of Eq. 18-19 (``dI_T = M X``).
    x_op, u_op, y_op, i_op : Tensor (nx,), (nu,), (ny,), (ni,)
        Operating point (absolute values, machine per unit) at which the blocks were taken;
        ``i_op`` is the stator current ``I_T0 = [Iq0, Id0]``. Zero means deviation coordinates.
    Bd : Tensor (nx, nw) or None
        Disturbance input matrix: ``dt_i = Bd w`` in Eq. 9 (the wind disturbance enters through
        the mechanical torque, i.e. the speed row; for a DFIG in seconds and the generator
        convention ``Bd = [[1/(2H)], [0], [0]]`` with ``w = dT_m`` in pu). ``None`` if the plant
        supplies none; the model bank then cannot add a torque-disturbance state.
    """

    A1: Tensor
    A2: Tensor
    B: Tensor
    C1: Tensor
    C2: Tensor
    M_ii: Tensor
    x_op: Tensor
    u_op: Tensor
    y_op: Tensor
    i_op: Tensor
    Bd: Optional[Tensor] = None

    def __post_init__(self) -> None:
        for f in ("A1", "A2", "B", "C1", "C2", "M_ii"):
            t = getattr(self, f)
            if not isinstance(t, Tensor) or t.dim() != 2:
                raise ShapeError(f"{f}: expected a 2-d tensor, got {type(t).__name__} "
                                 f"of shape {tuple(getattr(t, 'shape', ()))}")
        nx = self.A1.shape[0]
        ni = self.A2.shape[1]
        nu = self.B.shape[1]
        ny = self.C1.shape[0]
        _expect("A1", self.A1, (nx, nx))
        _expect("A2", self.A2, (nx, ni))
        _expect("B", self.B, (nx, nu))
        _expect("C1", self.C1, (ny, nx))
        _expect("C2", self.C2, (ny, ni))
        _expect("M_ii", self.M_ii, (ni, nx))
        _expect("x_op", self.x_op, (nx,))
        _expect("u_op", self.u_op, (nu,))
        _expect("y_op", self.y_op, (ny,))
        _expect("i_op", self.i_op, (ni,))
        if self.Bd is not None:
            if self.Bd.dim() != 2 or self.Bd.shape[0] != nx:
                raise ShapeError(f"Bd: expected shape ({nx}, nw), got {tuple(self.Bd.shape)}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_blocks(cls, A1: Any, A2: Any, B: Any, C1: Any, C2: Any, M_ii: Any, *, x_op: Any = None,
                    u_op: Any = None, y_op: Any = None, i_op: Any = None, Bd: Any = None, dtype: torch.dtype = torch.float64) -> "InteractionModel":
        """Build the model from numpy or torch blocks (copied to ``dtype``).

        Parameters
        ----------
        A1, A2, B, C1, C2 : array_like
            The generator's small-signal blocks of Eq. 9, shapes (nx, nx), (nx, ni), (nx, nu),
            (ny, nx), (ny, ni).
        M_ii : array_like (ni, nx)
            Diagonal block of the network matrix of Eq. 18.
        x_op, u_op, y_op, i_op : array_like, optional
            Operating point (absolute); zeros if omitted.
        Bd : array_like (nx, nw), optional
            Disturbance input matrix (see the class docstring).

        Raises
        ------
        ShapeError
            If any block has an inconsistent shape (the message gives expected and received).
        NonFiniteError
            If any block contains NaN or infinity.
        """
        blocks = {k: as_tensor(k, v, dtype, ndim=2) for k, v in
                  dict(A1=A1, A2=A2, B=B, C1=C1, C2=C2, M_ii=M_ii).items()}
        nx, ni = blocks["A2"].shape
        nu = blocks["B"].shape[1]
        ny = blocks["C1"].shape[0]
        ops = {}
        for k, v, n in (("x_op", x_op, nx), ("u_op", u_op, nu), ("y_op", y_op, ny), ("i_op", i_op, ni)):
            ops[k] = torch.zeros(n, dtype=dtype) if v is None else as_tensor(k, v, dtype, ndim=1)
        bd = None if Bd is None else as_tensor("Bd", Bd, dtype, ndim=2)
        return cls(**blocks, **ops, Bd=bd)

    def to(self, dtype: torch.dtype) -> "InteractionModel":
        """A copy with every tensor cast to ``dtype``."""
        kw: dict[str, Any] = {f.name: (getattr(self, f.name).to(dtype) if getattr(self, f.name) is not None else None)
              for f in fields(self)}
        return replace(self, **kw)

    # ------------------------------------------------------------------ sizes
    @property
    def nx(self) -> int:
        """Number of machine states."""
        return self.A1.shape[0]

    @property
    def nu(self) -> int:
        """Number of control inputs."""
        return self.B.shape[1]

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.C1.shape[0]

    @property
    def ni(self) -> int:
        """Number of stator-current components (2: [q, d])."""
        return self.A2.shape[1]

    # ------------------------------------------------------------------ Eq. 22
    @property
    def A(self) -> Tensor:
        """``A_ii = A1_ii + A2_ii M_ii`` (Eq. 22), shape (nx, nx)."""
        return self.A1 + self.A2 @ self.M_ii

    @property
    def C(self) -> Tensor:
        """``C_ii = C1_ii + C2_ii M_ii`` (Eq. 22), shape (ny, nx)."""
        return self.C1 + self.C2 @ self.M_ii

    # ------------------------------------------------------------------ Eq. 23
    def coupling(self, dI: Tensor, x_dev: Tensor) -> tuple[Tensor, Tensor]:
        """Coupling terms ``(h_x, h_y)`` of Eq. 23 from local signals.

        Parameters
        ----------
        dI : Tensor (..., ni)
            Measured stator-current deviation from ``i_op``.
        x_dev : Tensor (..., nx)
            Local state deviation from ``x_op`` (its estimate in a controller).

        Returns
        -------
        h_x : Tensor (..., nx)
            ``A2_ii (dI - M_ii x_dev)``.
        h_y : Tensor (..., ny)
            ``C2_ii (dI - M_ii x_dev)``.
        """
        if dI.shape[-1:] != (self.ni,):
            raise ShapeError(f"dI: expected shape (..., {self.ni}), got {tuple(dI.shape)}")
        if x_dev.shape[-1:] != (self.nx,):
            raise ShapeError(f"x_dev: expected shape (..., {self.nx}), got {tuple(x_dev.shape)}")
        r = dI - x_dev @ self.M_ii.transpose(-1, -2)
        return r @ self.A2.transpose(-1, -2), r @ self.C2.transpose(-1, -2)

    def h_x(self, dI: Tensor, x_dev: Tensor) -> Tensor:
        """``h_x = A2_ii (dI - M_ii x_dev)`` (Eq. 23), shape (..., nx)."""
        return self.coupling(dI, x_dev)[0]

    def h_y(self, dI: Tensor, x_dev: Tensor) -> Tensor:
        """``h_y = C2_ii (dI - M_ii x_dev)`` (Eq. 23), shape (..., ny)."""
        return self.coupling(dI, x_dev)[1]

    def derivative(self, x_dev: Tensor, u_dev: Tensor, h_x: Tensor, w: Optional[Tensor] = None) -> Tensor:
        """Right-hand side of Eq. 22 in deviation coordinates: ``A x + B u + h_x (+ Bd w)``."""
        dx = x_dev @ self.A.transpose(-1, -2) + u_dev @ self.B.transpose(-1, -2) + h_x
        if w is not None:
            if self.Bd is None:
                raise ShapeError("w given but the model has no disturbance input matrix Bd")
            dx = dx + w @ self.Bd.transpose(-1, -2)
        return dx

    def output(self, x_dev: Tensor, h_y: Tensor) -> Tensor:
        """Output of Eq. 22 in deviation coordinates: ``C x + h_y``."""
        return x_dev @ self.C.transpose(-1, -2) + h_y


def coupling_terms(A2: Tensor, C2: Tensor, M_ii: Tensor, dI: Tensor, x_dev: Tensor) -> tuple[Tensor, Tensor]:
    """Eq. 23 evaluated for a bank of ``n`` models at once.

    Parameters
    ----------
    A2 : Tensor (n, nx, ni)
    C2 : Tensor (n, ny, ni)
    M_ii : Tensor (n, ni, nx)
    dI : Tensor (..., n, ni)
        Stator-current deviation from each model's operating current.
    x_dev : Tensor (..., n, nx)
        State deviation from each model's operating state.

    Returns
    -------
    h_x : Tensor (..., n, nx)
    h_y : Tensor (..., n, ny)
    """
    if A2.dim() != 3 or C2.dim() != 3 or M_ii.dim() != 3:
        raise ShapeError("A2, C2, M_ii: expected (n, ., .) stacks, got "
                         f"{tuple(A2.shape)}, {tuple(C2.shape)}, {tuple(M_ii.shape)}")
    n, nx, ni = A2.shape
    ny = C2.shape[1]
    _expect("C2", C2, (n, ny, ni))
    _expect("M_ii", M_ii, (n, ni, nx))
    if dI.shape[-2:] != (n, ni):
        raise ShapeError(f"dI: expected shape (..., {n}, {ni}), got {tuple(dI.shape)}")
    if x_dev.shape[-2:] != (n, nx):
        raise ShapeError(f"x_dev: expected shape (..., {n}, {nx}), got {tuple(x_dev.shape)}")
    r = dI - torch.einsum("nik,...nk->...ni", M_ii, x_dev)
    return torch.einsum("nxi,...ni->...nx", A2, r), torch.einsum("nyi,...ni->...ny", C2, r)
