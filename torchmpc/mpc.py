"""Multiple-model MPC layer (paper Sec. 3.2.3, Eq. 29-31, Appendix B), batched and differentiable.

Prediction (Eq. 29, Appendix B)
-------------------------------
Every bank model ``j`` predicts the stacked outputs ``Y_j = [y(k+1|k); ...; y(k+Np|k)]``
(``P = Np*ny`` entries, output index inner) from its own state estimate ``x_j = x_j(k|k)``
(augmented with the disturbance state, ``nxa`` entries), the previous input ``u_prev = u(k-1)``,
its coupling terms ``h_x,j`` and ``h_y,j`` (held over the horizon) and the moves
``dU = [du(k); ...; du(k+Nu-1)]`` (``m = Nu*nu`` entries; moves after ``Nu`` are zero)::

    Y_j = Phi_j x_j + Lam_j u_prev + Theta_j dU + Psi_j (E_j h_x,j) + c_j + (1_Np kron h_y,j)

with the precomputed prediction matrices of the bank (``torchmpc.bank``): ``Phi_j`` (block p:
``H F^p``), ``Lam_j`` (response to holding ``u_prev``), ``Theta_j`` (response to the moves through
the cumulative move matrix ``Se``), ``Psi_j`` (response to a constant additive state term),
``c_j`` (affine operating-point terms). The MPC averages the models' *predictions* with the
weights ``w`` (Eq. 29), never the models' matrices::

    Ybar = sum_j w_j Y_j = Yfree_bar + Theta_bar dU,
    Theta_bar = sum_j w_j Theta_j,     Yfree_bar = sum_j w_j (Y_j at dU = 0).

Correspondence with the paper's Appendix B (Eq. A4), ``Ybar = Sx + Sc Se dU + Sc U0 + S_hx + S_d
+ S_hy``:

* ``Sx   = sum_j w_j Phi_j x_j``                 (state free response),
* ``Sc Se = Theta_bar`` with ``Se`` the (Np x Nu block) cumulative move matrix (``I`` on and
  below the block diagonal; its last block row repeats, i.e. moves after ``Nu`` are zero),
* ``Sc U0 = sum_j w_j Lam_j u_prev``            (holding the previous input),
* ``S_hx = sum_j w_j Psi_j E_j h_x,j``           (network coupling through the state),
* ``S_d``: the wind-disturbance prediction. Here the disturbance is a state of the augmented
  model (inside ``x_j``, so inside ``Sx``); the driving noise ``n_d`` is zero mean, so its
  prediction ``S_d`` over the horizon is zero,
* ``S_hy = sum_j w_j (1_Np kron h_y,j)``         (network coupling in the output),
* ``c_bar = sum_j w_j c_j``: the affine terms of models linearised at different operating
  points (absolute coordinates, see design.md); the paper's deviation form has none.

Solution (Eq. 30-31)
--------------------
``J = (R - Ybar)' Wy (R - Ybar) + dU' Wu dU`` (Eq. 30), ``Wy = diag(1_Np kron W_y)``,
``Wu = diag(1_Nu kron W_u)``. Setting the gradient to zero::

    dU = (Theta_bar' Wy Theta_bar + Wu)^-1 Theta_bar' Wy (R - Yfree_bar)

which is the paper's Eq. 31, ``dU = (Se'Sc'WySc Se + Wu)^-1 Se'Sc'Wy (R - Sx - Sc U0) - G_i`` with
``G_i = (...)^-1 Se'Sc'Wy (S_hx + S_d + S_hy)`` (the "coordination" term: the network coupling's
effect on the control law), and with ``c_bar`` added to the free response. The applied input is
``u(k) = u(k-1) + du(k)`` (Eq. A2). The Hessian ``K = Theta_bar' Wy Theta_bar + Wu`` is factored
by Cholesky; a failed factorisation (e.g. zero move weights with a rank-deficient
``Theta_bar``) raises :class:`~torchmpc.errors.SingularProblemError`.

State regulator (Eq. 38; optional, off by default)
--------------------------------------------------
For its transient studies (Sec. 4.3) the paper rewrites the objective "into a state regulator":
with the wind constant, the variation of ``X_i = [d omega, d E'q, d E'd]`` from its pre-fault
steady state is minimised (Eq. 38). The layer optionally adds that term to Eq. 30::

    J = (R - Ybar)' Wy (R - Ybar) + (Xr - Xbar)' Wx (Xr - Xbar) + dU' Wu dU

with ``Xbar = sum_j w_j Xs_j`` the weighted average of the members' predicted *selected*
states (the averaging Eq. 29 applies to the outputs), ``Xs_j = [S x_j(k+1|k); ...; S x_j(k+Np|k)]
= Phis_j x_j + Lams_j u_prev + Thetas_j dU + Psis_j E_j h_x,j + cs_j`` (``ModelBank.state_prediction``:
Appendix B with the selector ``S`` in place of ``H``, no output offset ``g``, no ``h_y``),
``Xr = 1_Np kron x_ref`` and ``Wx = diag(1_Np kron W_x)``.

Derivation. ``Xbar = Xfree_bar + Thetas_bar dU`` is affine in ``dU`` exactly as ``Ybar`` is, so
``J`` is the least squares of Eq. 30 with extra rows: stacking ``Yt = [Ybar; Xbar]``,
``Rt = [R; Xr]``, ``Wt = diag(Wy, Wx)``, ``Theta_t = [Theta_bar; Thetas_bar]``, the same
stationarity condition as Eq. 31 gives::

    dU = (Theta_t' Wt Theta_t + Wu)^-1 Theta_t' Wt (Rt - Yt_free)
       = (Theta_bar' Wy Theta_bar + Thetas_bar' Wx Thetas_bar + Wu)^-1
         (Theta_bar' Wy (R - Yfree_bar) + Thetas_bar' Wx (Xr - Xfree_bar)).

Implementation: the state rows are appended below the ``P = Np*ny`` output rows of every
operator (``Z, c, Zc, Theta``; ``Pi = P + Np*ns`` rows in all), so the analytic solve, the
bounded QP (it only sees ``K`` and ``b``) and the compiled kernel (``torchmpc.kernel``) are the
unchanged code on the stacked rows. ``y_bar``/``y_free``/``y_models`` are the output rows;
``x_bar``/``x_models`` the state rows. The ADM gradient chain (Eq. 36: cotangents on ``u`` and
``ybar``) goes through the weights as before, with a zero cotangent on the state rows; the state
term still shapes that gradient through ``K`` and ``dU``. ``W_y = 0`` is the pure regulator of
Eq. 38. (Eq. 38 writes the same quadratic form as ``(-Ybar)' Wy (-Ybar) = Sx' Wy* Sx + ...`` on
the state free response; here the states are weighted directly, ``Wx`` playing the role of its
``Wy*`` restricted to a diagonal on the selected states.) ``x_ref`` is the pre-fault (operating)
value of the selected states: ``from_bank`` defaults it to the mean of the members' ``x_op``
(exact for a one-member bank), :meth:`MultipleModelMPC.set_state_reference` sets it (``(ns,)``
or ``(B, ns)``), ``forward(x_ref=...)`` overrides it for one call. With ``W_x`` empty (default)
nothing changes (the code path is the old one); with ``W_x = 0`` the solution equals the
output-tracking one to rounding (tested).

Input bounds (beyond the paper)
-------------------------------
Optional box bounds ``u_min <= u(k+i) <= u_max`` on the cumulative inputs of all ``Nu`` moves
(rotor-voltage limits): the box QP in the cumulative inputs, its safe fallback and its gradient
are :func:`torchmpc.qp.bounded_solve` (the "Input bounds" section of :mod:`torchmpc.qp`).

Output constraints (beyond the paper; :class:`OutputConstraint`)
---------------------------------------------------------------
Optional soft bounds ``z_min <= zbar(k+p) <= z_max`` on ``nz`` linear combinations of each
member's predicted machine state and stator current, at the prediction steps ``p`` in ``steps``
(default: every step ``1..Np``), on the weighted prediction (Eq. 29) like the outputs::

    z_j(k+p) = T_x x_j(k+p|k) + T_i i_j(k+p|k),    zbar(k+p) = sum_j w_j z_j(k+p),
    i_j(k+p|k) = i_meas + M_ii,j (x_j(k+p|k) - x_j(k|k))

``rows = [T_x, T_i]`` (nz, nx + ni); the stator current of member ``j`` is predicted by its own
interaction model (Eq. 20: the measured current plus the response of its own state, the other
machines' part held over the horizon as ``h_x``, ``h_y`` are), so ``z_j(k|k)`` is
``T_x x_j(k|k) + T_i i_meas`` exactly. For the DFIG the rotor current ``i_r = [-E'd/Xm + (Xm/Xrr)
Iq, E'q/Xm + (Xm/Xrr) Id]`` is such a combination (``trainers.plant_banks.rotor_current_constraint``:
a polygon inscribed in ``|i_r| <= I_max``). ``zbar = Zfree_bar + Gz dU`` is affine in ``dU`` with
the members' state prediction (``ModelBank.state_prediction``) mapped by the rows.

Soft, as MATLAB's MPC toolbox makes output constraints by default: the violation ``s = z - w``,
``w`` the nearest point of ``[z_min, z_max]``, is weighted by ``rho`` in the objective, ``J +
sum s' diag(rho) s`` (the same convention as ``Wy``), per row and step. The QP stays feasible in
any fault (the input box alone is always feasible); a row's violation at the optimum is its
multiplier divided by ``rho`` (zero when the bound is not reached). Default ``rho = 1e5`` times
the largest cost weight (MATLAB's default ECR weight rule; MATLAB uses one scalar slack for all
rows, here each row and step has its own). In the variables ``(v, w)`` (``v`` the cumulative
inputs of "Input bounds", ``z = A v + h``) the problem is the box QP::

    min 1/2 v'Qv - q'v + 1/2 (A v + h - w)' diag(rho) (A v + h - w),   lb <= v <= ub,  z_min <= w <= z_max

with the positive definite Hessian ``[[Q + A'RA, -A'R], [-RA, R]]`` (its Schur complement is
``Q``), solved by the same :func:`torchmpc.qp.box_qp` with its exact termination, safe fallback
and active-set gradient (:func:`torchmpc.qp.output_constrained_solve`); where the unconstrained
solution meets every bound the answer is that solution. ``MPCResult.z_bar`` is ``zbar`` at the
steps, ``z_active`` marks the rows at a bound (-1 lower, +1 upper: the rows whose violation is
weighted). Without an ``OutputConstraint`` none of this code runs.

Conventions: float64 by default; batch first; cost weights are the diagonals of ``Wy`` (per
output) and ``Wu`` (per input move), each tiled over its horizon.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import torch
from torch import Tensor, nn

from .errors import NonFiniteError, ShapeError, SingularProblemError, UnknownOptionError
from .qp import BoxQPResult, QPNotConvergedError, bounded_solve, box_qp, output_constrained_solve, spd_solve
from .storage import RebindCounted

__all__ = ["MultipleModelMPC", "MPCResult", "OutputConstraint", "QPNotConvergedError", "BoxQPResult", "box_qp",
           "spd_solve"]

#: the default soft-constraint weight, relative to the largest cost weight (module docstring)
DEFAULT_ECR_FACTOR = 1e5


@dataclass(frozen=True)
class OutputConstraint:
    """Soft bounds on linear combinations of the predicted state and stator current (module
    docstring, "Output constraints").

    Attributes
    ----------
    rows : tuple of tuple of float (nz, nx + ni)
        ``[T_x, T_i]``: row ``r`` gives ``z_r = T_x[r] x + T_i[r] i`` of a member's machine state
        ``x`` (bank order) and stator current ``i``.
    z_min, z_max : tuple of float (nz,)
        The bounds (``-inf`` / ``inf`` allowed, ``z_min <= z_max``).
    steps : tuple of int
        Prediction steps ``p`` (1..Np) where the bounds hold; empty (default): every step.
    weight : float, tuple of float (nz,) or None
        Weight ``rho`` > 0 of the squared violation (units of ``Wy``: per unit^-2 of ``z``); None
        (default): ``1e5`` times the largest entry of ``W_y``, ``W_u`` and ``W_x``.

    Raises
    ------
    ShapeError
        Rows not a non-empty finite matrix, bounds or weights not one per row, ``z_min > z_max``,
        NaN bounds, non-positive or non-finite weights, steps not distinct integers >= 1.
    """

    rows: tuple
    z_min: tuple
    z_max: tuple
    steps: tuple = ()
    weight: Optional[object] = None

    def __post_init__(self):
        try:
            rows = torch.as_tensor(self.rows, dtype=torch.float64)
            lo = torch.as_tensor(self.z_min, dtype=torch.float64)
            hi = torch.as_tensor(self.z_max, dtype=torch.float64)
        except (TypeError, ValueError, RuntimeError):
            raise ShapeError(f"OutputConstraint: expected numeric rows (nz, nx + ni) and bounds (nz,), got "
                             f"rows={self.rows!r}, z_min={self.z_min!r}, z_max={self.z_max!r}") from None
        if rows.dim() != 2 or rows.numel() == 0 or not bool(torch.isfinite(rows).all()):
            raise ShapeError(f"OutputConstraint.rows: expected a non-empty finite matrix (nz, nx + ni), got {self.rows!r}")
        nz = rows.shape[0]
        if lo.shape != (nz,) or hi.shape != (nz,):
            raise ShapeError(f"OutputConstraint.z_min / z_max: expected {nz} bounds each (one per row), got shapes "
                             f"{tuple(lo.shape)} and {tuple(hi.shape)}")
        if bool(torch.isnan(lo).any() | torch.isnan(hi).any() | (lo > hi).any()):
            raise ShapeError(f"OutputConstraint: expected z_min <= z_max without NaN, got {lo.tolist()}, {hi.tolist()}")
        st = tuple(self.steps)
        if any(isinstance(p, bool) or not isinstance(p, int) or p < 1 for p in st) or len(set(st)) != len(st):
            raise ShapeError(f"OutputConstraint.steps: expected distinct prediction steps >= 1, got {self.steps!r}")
        if self.weight is not None:
            try:
                w = torch.as_tensor(self.weight, dtype=torch.float64).reshape(-1)
            except (TypeError, ValueError, RuntimeError):
                raise ShapeError(f"OutputConstraint.weight: expected None, a float or {nz} floats, got {self.weight!r}") from None
            if w.numel() not in (1, nz) or not bool(torch.isfinite(w).all()) or bool((w <= 0).any()):
                raise ShapeError(f"OutputConstraint.weight: expected None, a positive float or {nz} positive floats, "
                                 f"got {self.weight!r}")

    @property
    def nz(self) -> int:
        """Number of constrained combinations (rows)."""
        return len(self.rows)


class MPCResult(NamedTuple):
    """Result of one multiple-model MPC solve (batch first).

    Attributes
    ----------
    dU : Tensor (B, Nu, nu)
        Optimal moves ``du(k), ..., du(k+Nu-1)`` (Eq. 31).
    u : Tensor (B, nu)
        Applied input ``u(k) = u(k-1) + du(k)`` (Eq. A2).
    y_bar : Tensor (B, Np, ny)
        Weighted-average predicted outputs ``ybar(k+p|k)``, p = 1..Np (Eq. 29) under ``dU``.
    y_free : Tensor (B, Np, ny)
        Weighted-average free response (``dU = 0``).
    y_models : Tensor (B, n, Np, ny) or None
        Each model's own prediction under ``dU`` (only if requested with ``models=True``).
    active : Tensor (B, Nu, nu) of int8 or None
        -1 / +1 where the lower / upper input bound is active, 0 elsewhere (``None`` without
        bounds).
    x_bar : Tensor (B, Np, ns) or None
        With the state-regulator term (``W_x`` given): the weighted-average predicted regulated
        states ``xbar(k+p|k) = sum_j w_j S x_j(k+p|k)``, p = 1..Np, under ``dU``; else None.
    x_models : Tensor (B, n, Np, ns) or None
        Each model's predicted regulated states under ``dU`` (with ``models=True`` and ``W_x``).
    converged : Tensor (B,) of bool or None
        With bounds, where the box QP was iterated: True where its KKT point was found, False
        where the safe fallback was returned (``on_qp_failure="fallback"``, module docstring).
        None: no QP was iterated (no bounds, or the unconstrained solution feasible in the whole
        batch; the answer is then exact).
    z_bar : Tensor (B, len(steps), nz) or None
        With an :class:`OutputConstraint`: the weighted prediction of the constrained rows at its
        steps under ``dU``; else None.
    z_active : Tensor (B, len(steps), nz) of int8 or None
        With an :class:`OutputConstraint`: -1 / +1 where the row is at its lower / upper bound in
        the QP's solution (its violation weighted), 0 elsewhere.
    """

    dU: Tensor
    u: Tensor
    y_bar: Tensor
    y_free: Tensor
    y_models: Optional[Tensor] = None
    active: Optional[Tensor] = None
    x_bar: Optional[Tensor] = None
    x_models: Optional[Tensor] = None
    converged: Optional[Tensor] = None
    z_bar: Optional[Tensor] = None
    z_active: Optional[Tensor] = None


def _shape(name: str, t: Tensor, shape: tuple) -> None:
    if t.shape != shape:          # torch.Size is a tuple: no conversion needed
        raise ShapeError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")


class MultipleModelMPC(RebindCounted):
    """Weighted multiple-model MPC with the analytic solution of Eq. 31 (see module docstring).

    Parameters
    ----------
    Phi, Theta, Lam, Psi, c, E : array-like
        Bank prediction matrices: ``Phi (n, Np*ny, nxa)``, ``Theta (n, Np*ny, Nu*nu)``,
        ``Lam (n, Np*ny, nu)``, ``Psi (n, Np*ny, nxa)``, ``c (n, Np*ny)``, ``E (n, nxa, nx)``.
    Np, Nu : int
        Prediction and control horizons (steps).
    W_y : array-like (ny,)
        Output weights (diagonal of ``Wy`` per output, tiled over ``Np``), >= 0.
    W_u : array-like (nu,)
        Move weights (diagonal of ``Wu`` per input, tiled over ``Nu``), >= 0.
    u_min, u_max : array-like (nu,), optional
        Box bounds on every cumulative input ``u(k+i)``, i < Nu (``-inf`` / ``inf`` allowed).
    learn_cost : bool
        If True, ``W_y`` and ``W_u`` are ``nn.Parameter`` (differentiable); else buffers (``W_x``
        is always a buffer).
    state_prediction : torchmpc.bank.StatePrediction, optional
        Prediction matrices of the regulated states (``ModelBank.state_prediction``): ``Phi
        (n, Np*ns, nxa)``, ``Theta (n, Np*ns, Nu*nu)``, ``Lam (n, Np*ns, nu)``, ``Psi
        (n, Np*ns, nxa)``, ``c (n, Np*ns)``. Needed when ``W_x`` is given.
    W_x : array-like (ns,), optional
        State-regulator weights (diagonal of ``Wx`` per regulated state, tiled over ``Np``),
        >= 0; None or empty (default): no state term, the solution is the output-tracking one.
    x_ref : array-like (ns,) or (B, ns), optional
        The states' reference (pre-fault / operating values); required with ``W_x``
        (:meth:`from_bank` supplies a default; :meth:`set_state_reference` changes it).
    qp_max_iter : int
        Iteration cap of the bounded solve (:func:`box_qp`; >= 1).
    on_qp_failure : {"fallback", "raise"}
        What the bounded solve does for a batch entry without a KKT point after ``qp_max_iter``
        iterations: ``"fallback"`` (default) returns the documented safe action (module docstring,
        "Input bounds"), flags it in :attr:`MPCResult.converged` and counts it in
        :attr:`qp_fallbacks`; ``"raise"`` raises :class:`QPNotConvergedError`.
    output_constraint : OutputConstraint, optional
        Soft bounds on combinations of the members' predicted state and stator current (module
        docstring, "Output constraints"); needs ``constraint_prediction`` and ``M_ii``.
    constraint_prediction : torchmpc.bank.StatePrediction, optional
        The members' prediction of their machine states ``0..nx-1``
        (``ModelBank.state_prediction(range(nx))``).
    M_ii : array-like (n, ni, nx), optional
        Each member's own-state-to-current block (Eq. 20; ``ModelBank.M_ii``).
    dtype : torch.dtype
        float64 by default.
    """

    # registered buffers (nn.Module attributes typed for mypy); W_y, W_u are parameters with
    # learn_cost; lb, ub, Cs, D exist with bounds or an output constraint, Zz_c ... z_rho with the
    # constraint, _wy_full and _Wu_diag without learn_cost
    _buffers: dict[str, Tensor]  # type: ignore[assignment]  # no buffer of this module is registered as None
    Z: Tensor
    c: Tensor
    Zc: Tensor
    _one: Tensor
    Theta: Tensor
    Theta_flat: Tensor
    W_x: Tensor
    _wx_full: Tensor
    _xr: Tensor
    W_y: Tensor
    W_u: Tensor
    _wy_full: Tensor
    _Wu_diag: Tensor
    lb: Tensor
    ub: Tensor
    Cs: Tensor
    D: Tensor
    Zz_c: Tensor
    Theta_z_flat: Tensor
    z_lo: Tensor
    z_hi: Tensor
    z_rho: Tensor

    def __init__(self, Phi, Theta, Lam, Psi, c, E, *, Np: int, Nu: int, W_y, W_u,
                 u_min=None, u_max=None, learn_cost: bool = False, qp_max_iter: int = 50,
                 on_qp_failure: str = "fallback", state_prediction=None, W_x=None, x_ref=None,
                 output_constraint: Optional[OutputConstraint] = None, constraint_prediction=None, M_ii=None,
                 dtype: torch.dtype = torch.float64):
        super().__init__()
        t = lambda a: torch.as_tensor(a, dtype=dtype).detach().clone()  # noqa: E731
        Phi, Theta, Lam, Psi, c, E = map(t, (Phi, Theta, Lam, Psi, c, E))
        if Phi.dim() != 3:
            raise ShapeError(f"Phi: expected (n, Np*ny, nxa), got {tuple(Phi.shape)}")
        n, P, nxa = Phi.shape
        if Np < 1 or Nu < 1 or Nu > Np or P % Np:
            raise ShapeError(f"horizons: need 1 <= Nu <= Np and Np dividing Phi's rows; got "
                             f"Np={Np}, Nu={Nu}, rows={P}")
        ny = P // Np
        if Lam.dim() != 3 or Lam.shape[:2] != (n, P):
            raise ShapeError(f"Lam: expected (n={n}, {P}, nu), got {tuple(Lam.shape)}")
        nu = Lam.shape[2]
        m = Nu * nu
        _shape("Theta", Theta, (n, P, m))
        _shape("Psi", Psi, (n, P, nxa))
        _shape("c", c, (n, P))
        if E.dim() != 3 or E.shape[:2] != (n, nxa):
            raise ShapeError(f"E: expected (n={n}, nxa={nxa}, nx), got {tuple(E.shape)}")
        nx = E.shape[2]
        for name, a in (("Phi", Phi), ("Theta", Theta), ("Lam", Lam), ("Psi", Psi), ("c", c), ("E", E)):
            if not torch.isfinite(a).all():
                raise NonFiniteError(f"{name} contains NaN or infinity")
        # State-regulator rows (Eq. 38, module docstring): appended below the P output rows.
        W_x = None if W_x is None else t(W_x).reshape(-1)
        ns = 0 if W_x is None else int(W_x.numel())
        Ty = torch.eye(ny, dtype=dtype).repeat(Np, 1).expand(n, P, ny)
        if ns:
            if state_prediction is None:
                raise ShapeError("W_x given without state_prediction: pass the regulated states' prediction "
                                 "matrices (ModelBank.state_prediction) or use MultipleModelMPC.from_bank(..., x_states=)")
            Phx, Thx, Lmx, Psx, cx = (t(getattr(state_prediction, k)) for k in ("Phi", "Theta", "Lam", "Psi", "c"))
            Px = Np * ns
            _shape("state_prediction.Phi", Phx, (n, Px, nxa))
            _shape("state_prediction.Theta", Thx, (n, Px, m))
            _shape("state_prediction.Lam", Lmx, (n, Px, nu))
            _shape("state_prediction.Psi", Psx, (n, Px, nxa))
            _shape("state_prediction.c", cx, (n, Px))
            for name, a in (("Phi", Phx), ("Theta", Thx), ("Lam", Lmx), ("Psi", Psx), ("c", cx)):
                if not torch.isfinite(a).all():
                    raise NonFiniteError(f"state_prediction.{name} contains NaN or infinity")
            if x_ref is None:
                raise ShapeError(f"x_ref: the state regulator needs the states' reference, shape ({ns},); got None")
            Phi, Theta, Lam, Psi = (torch.cat(p, 1) for p in ((Phi, Phx), (Theta, Thx), (Lam, Lmx), (Psi, Psx)))
            c = torch.cat((c, cx), 1)
            Ty = torch.cat((Ty, torch.zeros(n, Px, ny, dtype=dtype)), 1)     # h_y does not enter the states
        self.n, self.P, self.nxa, self.nx, self.ny, self.nu = n, P, nxa, nx, ny, nu
        #: number of regulated states (0: no state-regulator term) and internal rows P + Np*ns
        self.ns, self.Pi = ns, P + Np * ns
        self.Np, self.Nu, self.m = int(Np), int(Nu), m
        if isinstance(qp_max_iter, bool) or int(qp_max_iter) != qp_max_iter or qp_max_iter < 1:
            raise ValueError(f"qp_max_iter: expected an integer >= 1, got {qp_max_iter!r}")
        if on_qp_failure not in ("fallback", "raise"):
            raise UnknownOptionError(f"on_qp_failure: expected 'fallback' or 'raise', got {on_qp_failure!r}")
        #: iteration cap of the bounded solve and what happens when it is reached (see Parameters)
        self.qp_max_iter, self.on_qp_failure = int(qp_max_iter), on_qp_failure
        #: number of batch entries that got the safe fallback of the bounded solve so far
        self.qp_fallbacks = 0
        P = self.Pi           # below: the stacked (outputs + regulated states) rows
        # Free-response operator on z = [x_j, u_prev, h_x,j, h_y,j]: one einsum per call.
        Z = torch.cat((Phi, Lam, Psi @ E, Ty), dim=2)
        self.nz = Z.shape[2] + 1
        self.register_buffer("Z", Z.contiguous())
        self.register_buffer("c", c.contiguous())
        # Zc (1, n*nz, P): row j*nz + k holds [Z_j, c_j][:, k]; used with w_j z_j stacked.
        self.register_buffer("Zc", torch.cat((Z, c.unsqueeze(2)), 2).transpose(1, 2).reshape(1, n * self.nz, P).contiguous())
        self.register_buffer("_one", torch.ones(1, 1, 1, dtype=dtype))
        self.register_buffer("Theta", Theta.contiguous())
        self.register_buffer("Theta_flat", Theta.reshape(1, n, P * m).contiguous())
        W_y, W_u = t(W_y), t(W_u)
        _shape("W_y", W_y, (ny,))
        _shape("W_u", W_u, (nu,))
        self._check_cost(W_y, W_u)
        W_x = torch.zeros(0, dtype=dtype) if W_x is None else W_x
        self._check_cost(W_x, W_u)
        # (W_x is configuration, rebuilt by the constructor; the reference is state when present)
        self.register_buffer("W_x", W_x, persistent=False)
        self.register_buffer("_wx_full", W_x.repeat(Np).unsqueeze(1), persistent=False)   # (Np*ns, 1)
        self.register_buffer("_xr", torch.zeros(1, 0, dtype=dtype), persistent=bool(ns))
        if ns:
            self.set_state_reference(x_ref)
        if learn_cost:
            self.W_y = nn.Parameter(W_y)
            self.W_u = nn.Parameter(W_u)
        else:
            self.register_buffer("W_y", W_y)
            self.register_buffer("W_u", W_u)
            self.register_buffer("_wy_full", torch.cat((W_y.repeat(Np), W_x.repeat(Np))).unsqueeze(1))
            self.register_buffer("_Wu_diag", torch.diag(W_u.repeat(Nu)))
        self.learn_cost = bool(learn_cost)
        self._rank_check = bool((W_u == 0).any())
        # Bounds.
        self.bounded = u_min is not None or u_max is not None
        if self.bounded:
            lo = t(u_min) if u_min is not None else torch.full((nu,), -torch.inf, dtype=dtype)
            hi = t(u_max) if u_max is not None else torch.full((nu,), torch.inf, dtype=dtype)
            _shape("u_min", lo, (nu,))
            _shape("u_max", hi, (nu,))
            if torch.isnan(lo).any() or torch.isnan(hi).any() or (lo > hi).any():
                raise ShapeError(f"bounds: expected u_min <= u_max without NaN, got {lo.tolist()}, {hi.tolist()}")
            self.register_buffer("lb", lo.repeat(Nu))
            self.register_buffer("ub", hi.repeat(Nu))
            Cs = torch.kron(torch.tril(torch.ones(Nu, Nu, dtype=dtype)), torch.eye(nu, dtype=dtype))
            self.register_buffer("Cs", Cs)
            self.register_buffer("D", torch.linalg.inv(Cs).round())  # exact difference matrix
        self.output_constraint = output_constraint
        if output_constraint is not None:
            self._init_output_constraint(output_constraint, constraint_prediction, M_ii, E, W_y, W_u, W_x, t)

    def _init_output_constraint(self, oc, sp, M_ii, E, W_y, W_u, W_x, t) -> None:
        """The operators of the constrained rows (module docstring, "Output constraints")."""
        if not isinstance(oc, OutputConstraint):
            raise ShapeError(f"output_constraint: expected an OutputConstraint, got {type(oc).__name__}")
        if sp is None or M_ii is None:
            raise ShapeError("output_constraint given without constraint_prediction and M_ii: pass the members' "
                             "machine-state prediction (ModelBank.state_prediction(range(nx))) and ModelBank.M_ii, "
                             "or use MultipleModelMPC.from_bank")
        n, nx, nxa, nu, m, Np = self.n, self.nx, self.nxa, self.nu, self.m, self.Np
        M_ii = t(M_ii)
        if M_ii.dim() != 3 or M_ii.shape[0] != n or M_ii.shape[2] != nx:
            raise ShapeError(f"M_ii: expected (n={n}, ni, nx={nx}), got {tuple(M_ii.shape)}")
        ni = M_ii.shape[1]
        rows = t(oc.rows)
        nz = rows.shape[0]
        if rows.shape[1] != nx + ni:
            raise ShapeError(f"OutputConstraint.rows: expected {nz} rows of nx + ni = {nx + ni} entries ([x; i]), "
                             f"got {tuple(rows.shape)}")
        steps = tuple(oc.steps) or tuple(range(1, Np + 1))
        if max(steps) > Np:
            raise ShapeError(f"OutputConstraint.steps: expected prediction steps in 1..Np={Np}, got {oc.steps!r}")
        Phs, Ths, Lms, Pss, cs = (t(getattr(sp, k)) for k in ("Phi", "Theta", "Lam", "Psi", "c"))
        for name, a, cols in (("Phi", Phs, nxa), ("Theta", Ths, m), ("Lam", Lms, nu), ("Psi", Pss, nxa)):
            _shape(f"constraint_prediction.{name}", a, (n, Np * nx, cols))
        _shape("constraint_prediction.c", cs, (n, Np * nx))
        Tx, Ti = rows[:, :nx], rows[:, nx:]
        Cz = Tx + Ti @ M_ii                                         # (n, nz, nx): z = Cz x + Ti (i - M_ii x(k|k))
        sel = torch.tensor([p - 1 for p in steps])
        ns = len(steps)

        def rows_of(a):                                             # (n, Np*nx, k) -> (n, ns*nz, k)
            a = a.reshape(n, Np, nx, -1)[:, sel]
            return torch.einsum("nzx,nsxk->nszk", Cz, a).reshape(n, ns * nz, -1)

        Phz = rows_of(Phs)
        Phz[:, :, :nx] -= (Ti @ M_ii).repeat(1, ns, 1)               # the held current term's state part
        Zz = torch.cat((Phz, rows_of(Lms), rows_of(Pss) @ E, Ti.expand(n, nz, ni).repeat(1, ns, 1)), 2)
        cz = rows_of(cs.unsqueeze(2)).squeeze(2)
        #: constrained rows per step, the current size and the constrained prediction steps
        self.nzc, self.ni_z, self.z_steps = nz, ni, steps
        self.register_buffer("Zz_c", torch.cat((Zz, cz.unsqueeze(2)), 2).transpose(1, 2)
                             .reshape(1, n * (Zz.shape[2] + 1), ns * nz).contiguous(), persistent=False)
        self.register_buffer("Theta_z_flat", rows_of(Ths).reshape(1, n, ns * nz * m).contiguous(), persistent=False)
        lo, hi = t(oc.z_min), t(oc.z_max)
        if oc.weight is None:
            wmax = max(float(W_y.max()), float(W_u.max()), float(W_x.max()) if W_x is not None and W_x.numel() else 0.0)
            if not wmax > 0:
                raise ShapeError("OutputConstraint.weight: the default (1e5 x the largest cost weight) needs a "
                                 "positive cost weight; give the weight")
            rho = torch.full((nz,), DEFAULT_ECR_FACTOR * wmax, dtype=lo.dtype)
        else:
            rho = t(oc.weight).reshape(-1).expand(nz).clone()
        self.register_buffer("z_lo", lo.repeat(ns), persistent=False)
        self.register_buffer("z_hi", hi.repeat(ns), persistent=False)
        self.register_buffer("z_rho", rho.repeat(ns), persistent=False)
        if not self.bounded:
            inf = torch.full((m,), math.inf, dtype=lo.dtype)
            self.register_buffer("lb", -inf, persistent=False)
            self.register_buffer("ub", inf.clone(), persistent=False)
            Cs = torch.kron(torch.tril(torch.ones(self.Nu, self.Nu, dtype=lo.dtype)), torch.eye(nu, dtype=lo.dtype))
            self.register_buffer("Cs", Cs, persistent=False)
            self.register_buffer("D", torch.linalg.inv(Cs).round(), persistent=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_bank(cls, bank, W_y, W_u, *, x_states=(), W_x=(), x_ref=None,
                  output_constraint: Optional[OutputConstraint] = None, **kwargs) -> "MultipleModelMPC":
        """Build from a model bank exposing ``Phi, Theta, Lam, Psi, c, E, Np, Nu`` (``torchmpc.bank.ModelBank``).

        The dtype defaults to the bank's.

        State regulator (Eq. 38, module docstring): ``x_states`` (indices into the augmented
        state, e.g. ``(0, 1, 2)`` = ``[omega_r, E'q, E'd]`` of a DFIG) and their weights ``W_x``
        (same length) add the term ``sum_p ||Wx^1/2 (xbar(k+p|k) - x_ref)||^2``; the prediction
        matrices come from ``bank.state_prediction(x_states)``. ``x_ref`` (ns,) defaults to the
        mean over the members of their operating points ``x_op`` at those states (0 for a
        disturbance state): exact for a one-member bank; for a multi-member bank set the actual
        pre-fault state with :meth:`set_state_reference`. Empty ``W_x`` (default): no state term.

        ``output_constraint`` (module docstring, "Output constraints") takes its prediction from
        ``bank.state_prediction(range(bank.nx))`` and ``bank.M_ii``.
        """
        kwargs.setdefault("dtype", getattr(bank, "dtype", bank.Phi.dtype))
        W_x = tuple(float(v) for v in torch.as_tensor(W_x, dtype=torch.float64).reshape(-1).tolist())
        x_states = tuple(x_states)
        sp = None
        if W_x:
            if len(x_states) != len(W_x):
                raise ShapeError(f"x_states / W_x: expected one weight per regulated state, got "
                                 f"{len(x_states)} states and {len(W_x)} weights")
            sp = bank.state_prediction(x_states)
            if x_ref is None:
                nx = int(bank.x_op.shape[1])
                x_ref = torch.stack([bank.x_op[:, i].mean() if i < nx else bank.x_op.new_zeros(())
                                     for i in sp.states])
        elif x_states:
            raise ShapeError(f"x_states {x_states} given without W_x: give one weight per state")
        if output_constraint is not None:
            kwargs.update(output_constraint=output_constraint, M_ii=bank.M_ii,
                          constraint_prediction=bank.state_prediction(range(int(bank.nx))))
        return cls(bank.Phi, bank.Theta, bank.Lam, bank.Psi, bank.c, bank.E,
                   Np=int(bank.Np), Nu=int(bank.Nu), W_y=W_y, W_u=W_u,
                   state_prediction=sp, W_x=W_x if W_x else None, x_ref=x_ref, **kwargs)

    def set_state_reference(self, x_ref) -> None:
        """Set the regulated states' reference ``x_ref``: (ns,) for every batch entry or (B, ns).

        Raises
        ------
        ShapeError
            No state-regulator term, or a wrong shape.
        NonFiniteError
            NaN or infinite entries.
        """
        if not self.ns:
            raise ShapeError("set_state_reference: this MPC has no state-regulator term (W_x empty)")
        xr = torch.as_tensor(x_ref, dtype=self._wx_full.dtype).detach().clone()
        if xr.dim() == 1:
            xr = xr.unsqueeze(0)
        if xr.dim() != 2 or xr.shape[1] != self.ns:
            raise ShapeError(f"x_ref: expected shape ({self.ns},) or (B, {self.ns}), got {tuple(torch.as_tensor(x_ref).shape)}")
        if not torch.isfinite(xr).all():
            raise NonFiniteError("x_ref contains NaN or infinity")
        self._xr = xr.repeat(1, self.Np).contiguous()         # (1 or B, Np*ns), state index inner

    @property
    def reference_rows(self) -> Tensor:
        """The regulated states' reference tiled over the horizon, (1 or B, Np*ns) ((1, 0) without
        the state term): the rows below the outputs of the stacked reference."""
        return self._buffers["_xr"]

    def kernel_operators(self) -> dict:
        """The layer's operators as the compiled controller kernel takes them (``torchmpc.kernel``),
        float64 numpy arrays over the stacked rows (outputs, then regulated states): ``Z`` (n, Pi,
        nxa+nu+nx+ny) and ``c`` (n, Pi) of the free response, ``Theta`` (n, Pi, m), the tiled cost
        diagonals ``wy`` (Pi,) and ``wu`` (m,), the bounds ``lb, ub`` (m,) (infinite without bounds).

        Raises
        ------
        UnknownOptionError
            Learned cost weights (``learn_cost``): the kernel takes them as constants.
        """
        if self.learn_cost:
            raise UnknownOptionError("kernel_operators: learn_cost=True has no compiled kernel (backend='torch')")
        bf = self._buffers
        a = lambda t: t.detach().to(torch.float64).contiguous().numpy()  # noqa: E731
        inf = torch.full((self.m,), torch.inf, dtype=torch.float64)
        return {"Z": a(bf["Z"]), "c": a(bf["c"]), "Theta": a(bf["Theta"]),
                "wy": a(bf["_wy_full"].reshape(-1)), "wu": a(torch.diagonal(bf["_Wu_diag"])),
                "lb": a(bf["lb"]) if self.bounded else a(-inf), "ub": a(bf["ub"]) if self.bounded else a(inf)}

    @property
    def x_ref(self) -> Optional[Tensor]:
        """The regulated states' reference, (1 or B, ns), or None without the state term."""
        return self._xr[:, :self.ns] if self.ns else None

    def _state_rows(self, B: int, x_ref: Optional[Tensor]) -> Tensor:
        """The reference rows of the regulated states, (B, Np*ns)."""
        if x_ref is None:
            xr = self._buffers["_xr"]
            if xr.shape[0] != B:
                if xr.shape[0] != 1:
                    raise ShapeError(f"x_ref: set for batch {xr.shape[0]}, called with batch {B}")
                xr = xr.expand(B, -1)
            return xr
        if x_ref.dim() == 1:
            x_ref = x_ref.unsqueeze(0).expand(B, -1)
        _shape("x_ref", x_ref, (B, self.ns))
        return x_ref.repeat(1, self.Np)

    @staticmethod
    def _check_cost(W_y: Tensor, W_u: Tensor) -> None:
        if not (torch.isfinite(W_y).all() and torch.isfinite(W_u).all()):
            raise NonFiniteError("cost weights W_y, W_u contain NaN or infinity")
        if (W_y < 0).any() or (W_u < 0).any():
            raise SingularProblemError(f"cost weights must be >= 0; got W_y={W_y.tolist()}, W_u={W_u.tolist()}")

    # ------------------------------------------------------------------ pieces
    def free_response(self, x: Tensor, u_prev: Tensor, h_x: Tensor, h_y: Tensor) -> Tensor:
        """Each model's free response (``dU = 0``), shape (B, n, Np*ny)."""
        Yf = self._free_all(x, u_prev, h_x, h_y)
        return Yf[..., :self.P] if self.ns else Yf

    def _free_all(self, x: Tensor, u_prev: Tensor, h_x: Tensor, h_y: Tensor) -> Tensor:
        """Each model's free response over the stacked rows (outputs, then regulated states), (B, n, Pi)."""
        B = x.shape[0]
        z = torch.cat((x, u_prev.unsqueeze(1).expand(B, self.n, self.nu), h_x, h_y), dim=2)
        return torch.einsum("npz,bnz->bnp", self.Z, z) + self.c

    def _models(self, x, u_prev, h_x, h_y, dU: Tensor, B: int):
        """``(y_models (B, n, Np, ny), x_models (B, n, Np, ns) or None)`` under ``dU`` (B, m)."""
        A = self._free_all(x, u_prev, h_x, h_y) + torch.einsum("npm,bm->bnp", self.Theta, dU)
        if not self.ns:
            return A.view(B, self.n, self.Np, self.ny), None
        return (A[..., :self.P].reshape(B, self.n, self.Np, self.ny),
                A[..., self.P:].reshape(B, self.n, self.Np, self.ns))

    def _split(self, yb: Tensor, B: int):
        """Stacked rows (B, Pi) -> ``(y (B, Np, ny), x (B, Np, ns) or None)``."""
        if not self.ns:
            return yb.view(B, self.Np, self.ny), None
        return yb[:, :self.P].reshape(B, self.Np, self.ny), yb[:, self.P:].reshape(B, self.Np, self.ns)

    def one_step_gain(self) -> Tensor:
        """Each model's one-step input-output gain ``d y(k+1|k) / d u(k) = H_j G_j``, shape (n, ny, nu)."""
        return self.Theta[:, : self.ny, : self.nu]

    # ------------------------------------------------------------------ forward
    def forward(self, weights: Tensor, x: Tensor, u_prev: Tensor, h_x: Tensor, h_y: Tensor,
                r: Tensor, *, W_y: Optional[Tensor] = None, W_u: Optional[Tensor] = None,
                models: bool = False, x_ref: Optional[Tensor] = None,
                i_meas: Optional[Tensor] = None) -> MPCResult:
        """Solve Eq. 30 for a batch.

        Parameters
        ----------
        weights : (B, n)   model weights ``w_j`` (Eq. 29); not required to sum to one.
        x : (B, n, nxa)     each model's state estimate ``x_j(k|k)`` (with disturbance state).
        u_prev : (B, nu)    previous input ``u(k-1)``.
        h_x : (B, n, nx)    each model's state coupling term (Eq. 23).
        h_y : (B, n, ny)    each model's output coupling term (Eq. 23).
        r : (B, Np, ny) or (B, ny)   references over the horizon (a (B, ny) reference is held).
        W_y, W_u : optional (ny,) / (nu,) or (B, ny) / (B, nu)
            Cost weights overriding the module's (differentiable if they require grad).
        models : bool
            Also return each model's prediction under ``dU`` (``y_models``; ``x_models`` with
            the state term).
        x_ref : optional (ns,) or (B, ns)
            The regulated states' reference for this call (default: the module's,
            :meth:`set_state_reference`); only with the state-regulator term.
        i_meas : optional (B, ni)
            The measured stator current ``i(k)`` (absolute, the bank's frame); required with an
            :class:`OutputConstraint` (module docstring), else not accepted.

        Returns
        -------
        MPCResult
        """
        B = weights.shape[0]
        n, P, m, nu = self.n, self.P, self.m, self.nu
        ns = self.ns
        if weights.dim() != 2 or weights.shape[1] != n:
            raise ShapeError(f"weights: expected (B, n={n}), got {tuple(weights.shape)}")
        _shape("x", x, (B, n, self.nxa))
        _shape("u_prev", u_prev, (B, nu))
        _shape("h_x", h_x, (B, n, self.nx))
        _shape("h_y", h_y, (B, n, self.ny))
        if r.dim() == 2:
            _shape("r", r, (B, self.ny))
            R = r.repeat(1, self.Np)
        else:
            _shape("r", r, (B, self.Np, self.ny))
            R = r.reshape(B, P)
        if ns:            # stacked reference [R; 1_Np kron x_ref] (module docstring, Eq. 38)
            R = torch.cat((R, self._state_rows(B, x_ref)), 1)
            P = self.Pi
        elif x_ref is not None:
            raise ShapeError("x_ref given, but this MPC has no state-regulator term (W_x empty)")
        # cost weights
        bf = self._buffers            # direct access: Module attribute lookup costs ~0.6 us each
        if W_y is None and W_u is None and not self.learn_cost:
            wy, Wu, rank_check = bf["_wy_full"], bf["_Wu_diag"], self._rank_check
        else:
            W_y = self.W_y if W_y is None else W_y
            W_u = self.W_u if W_u is None else W_u
            wy = W_y.repeat(self.Np).unsqueeze(1) if W_y.dim() == 1 else W_y.repeat(1, self.Np).unsqueeze(2)
            if ns:
                wx = bf["_wx_full"]
                wy = torch.cat((wy, wx), 0) if wy.dim() == 2 else torch.cat((wy, wx.expand(B, -1, -1)), 1)
            Wu = torch.diag_embed(W_u.repeat(self.Nu) if W_u.dim() == 1 else W_u.repeat(1, self.Nu))
            rank_check = bool((W_u.detach() == 0).any())
        if rank_check:
            with torch.no_grad():
                Th0 = torch.bmm(weights.detach().unsqueeze(0), self.Theta_flat).view(B, P, m)
                self._check_rank(torch.baddbmm(Wu.detach(), Th0.transpose(1, 2), wy.detach() * Th0))
        # Weighted free response in one product: yf = sum_j w_j (Z_j z_j + c_j) with
        # z_j = [x_j, u_prev, h_x,j, h_y,j, 1]; then Eq. 31 (or the box QP), differentiated by autograd.
        z = torch.cat((x, u_prev.unsqueeze(1).expand(B, n, nu), h_x, h_y, bf["_one"].expand(B, n, 1)), 2)
        yf = torch.bmm((weights.unsqueeze(2) * z).view(1, B, n * self.nz), self.Zc).view(B, P)
        Th = torch.bmm(weights.unsqueeze(0), self.Theta_flat).view(B, P, m)     # Theta_bar
        WTh = wy * Th                                                           # Wy Theta_bar
        K = torch.baddbmm(Wu, Th.transpose(1, 2), WTh)                          # (B, m, m)
        b = torch.bmm(WTh.transpose(1, 2), (R - yf).unsqueeze(2))               # (B, m, 1)
        active = converged = z_bar = z_active = None
        dU = spd_solve(K, b)                                                    # (B, m, 1)
        if self.output_constraint is not None:
            dU, active, converged, z_bar, z_active = self._constrained(weights, x, u_prev, h_x, i_meas, K, b, dU, B)
        elif i_meas is not None:
            raise ShapeError("i_meas given, but this MPC has no output constraint")
        elif self.bounded:
            dU, active, converged, n_fail = bounded_solve(K, b, dU, u_prev, self.Cs, self.D, self.lb, self.ub,
                                                          self.Nu, self.qp_max_iter, self.on_qp_failure)
            self.qp_fallbacks += n_fail
        y_bar, x_bar = self._split(torch.baddbmm(yf.unsqueeze(2), Th, dU).squeeze(2), B)
        dU = dU.view(B, self.Nu, nu)
        u = u_prev + dU[:, 0]
        y_models = x_models = None
        if models:
            y_models, x_models = self._models(x, u_prev, h_x, h_y, dU.reshape(B, m), B)
        return MPCResult(dU=dU, u=u, y_bar=y_bar, y_free=self._split(yf, B)[0],
                         y_models=y_models, active=active, x_bar=x_bar, x_models=x_models,
                         converged=converged,
                         z_bar=z_bar, z_active=z_active)

    def _constrained(self, weights, x, u_prev, h_x, i_meas, K, b, dU, B):
        """The solve with the output constraint (module docstring, "Output constraints"):
        ``(dU, active or None, converged or None, z_bar (B, steps, nz), z_active)``."""
        n, nu, m = self.n, self.nu, self.m
        ni, ns, nz = self.ni_z, len(self.z_steps), self.nzc
        if i_meas is None:
            raise ShapeError(f"i_meas: the output constraint needs the measured stator current, shape ({B}, {ni}); "
                             "got None")
        _shape("i_meas", i_meas, (B, ni))
        bf = self._buffers
        zz = torch.cat((x, u_prev.unsqueeze(1).expand(B, n, nu), h_x, i_meas.unsqueeze(1).expand(B, n, ni),
                        bf["_one"].expand(B, n, 1)), 2)
        zf = torch.bmm((weights.unsqueeze(2) * zz).view(1, B, n * zz.shape[2]), bf["Zz_c"]).view(B, ns * nz)
        Gz = torch.bmm(weights.unsqueeze(0), bf["Theta_z_flat"]).view(B, ns * nz, m)
        dU, active, z_act, conv, n_fail = output_constrained_solve(
            K, b, dU, u_prev, bf["Cs"], bf["D"], bf["lb"], bf["ub"], self.Nu, Gz, zf, bf["z_lo"], bf["z_hi"],
            bf["z_rho"], self.qp_max_iter, self.on_qp_failure)
        self.qp_fallbacks += n_fail
        z_bar = torch.baddbmm(zf.unsqueeze(2), Gz, dU).view(B, ns, nz)
        return dU, active if self.bounded else None, conv, z_bar, z_act.view(B, ns, nz)

    @staticmethod
    def _check_rank(K: Tensor) -> None:
        """Relative eigenvalue test when some move weight is zero (Cholesky may pass on rounding)."""
        with torch.no_grad():
            ev = torch.linalg.eigvalsh(K)
            bad = ev[:, 0] <= 1e-12 * ev[:, -1].clamp_min(torch.finfo(K.dtype).tiny)
            if bad.any():
                raise SingularProblemError(
                    "MPC Hessian is singular (zero move weights with a rank-deficient Theta_bar) for "
                    f"batch entries {torch.nonzero(bad).flatten().tolist()[:10]}: smallest/largest "
                    f"eigenvalue {float((ev[:, 0] / ev[:, -1]).min()):.3g}; expected > 1e-12")
