"""Online learning of the weighting network (paper Eq. 34-36) and its gradient paths.

Performance index (Eq. 34), per generator::

    E(k) = 1/2 || y(k) - ybar(k|k-1) ||^2,     ybar(k|k-1) = sum_j w_j(k-1) yhat_j(k|k-1)

where ``ybar(k|k-1)`` is the MPC's first predicted output (Eq. 29) made at step ``k-1`` with the
weights ``w(k-1)`` = network output and the applied input ``u(k-1) = u(k-2) + du(k-1)``, itself a
function of the weights through Eq. 31. Update (Eq. 35), per parameter::

    dW(k) = -eta dE(k)/dW + alpha dW(k-1),   dW(0) = 0,   W <- W + dW(k)

which is exactly ``torch.optim.SGD(lr=eta, momentum=alpha, dampening=0, nesterov=False)``
(:func:`momentum_sgd`; verified by hand in ``tests/test_learning.py``).

Gradient paths (Eq. 36)
-----------------------
Write ``theta`` for the network parameters, ``w(theta)`` the weights, ``u(theta)`` the applied
input (Eq. 31 through ``w``), ``yhat_j(u)`` model j's one-step prediction (affine in ``u`` with
gain ``H_j G_j``) and ``S`` the sign matrix of the plant Jacobian ``dy/du`` (``ny x nu``, see
:func:`jacobian_sign`). The full derivative of E has three paths: (a) through the weights inside
``ybar = sum_j w_j yhat_j``; (b) through the models' dependence on the applied input,
``dybar/du = sum_j w_j H_j G_j``; (c) through the plant output's dependence on the applied input,
``dy/du``, unknown and replaced by ``S``. Each named path is the exact gradient of one defined
scalar function, computed by one autograd call (straight-through surrogates: value = the actual
signal, derivative = ``S``):

``"paper"`` (default) -- the paper's chain ``dE/dybar * dybar/du * du/dO * dO/dW`` read as
    design.md reads it: the factor in the position of ``dybar/du`` is "the Jacobian matrix of
    DFIG", i.e. the *plant's* ``dy/du``, replaced by its sign ``S`` through the straight-through
    surrogate ``y_st = y.detach() + S (u - u.detach())`` (value = the measurement, derivative =
    ``S``) with ``ybar`` held fixed, so E is differentiated through the plant output::

        dE/dtheta = (y - ybar)' S du/dtheta

    This is the template of the BP-PID with the sign-of-Jacobian trick (reference-data.md sec. 6),
    where the error is differentiated through the output of the plant that the network's action
    drives. Paths (a) and (b) are not part of the chain.

``"paper-literal"`` -- the same factors with the printed sign, the error differentiated through
    ``ybar`` (``dE/dybar = ybar - y``) and the plant Jacobian's sign in place of ``dybar/du``::

        dE/dtheta = (ybar - y)' S du/dtheta          (the opposite sign of "paper")

    = the gradient of ``1/2 || y - ybar_st ||^2`` with ``ybar_st = ybar.detach() + S (u - u.detach())``.
    Kept for reproduction: in closed loop on a synthetic bank it *raises* the prediction error at
    every learning rate tried and moves the weights away from the generating model
    (``torchmpc bench --only learning``), which is why it is not the default.

``"model"`` -- model matching: only path (a), the outputs ``yhat_j`` held fixed::

        dE/dtheta = -(y - ybar)' sum_l yhat_l dw_l/dtheta

``"full"`` -- all three paths, ``dy/du`` replaced by ``S``::

        dE/dtheta = (y - ybar)' (S du/dtheta - dybar/dtheta),
        dybar/dtheta = sum_l yhat_l dw_l/dtheta + (sum_j w_j H_j G_j) du/dtheta

    = the gradient of ``1/2 || y_st - ybar ||^2`` with the surrogate above.

The sign question: the printed Eq. 36 writes ``dE/dybar`` but names the next factor the DFIG's
Jacobian, which only exists for the plant output ``y``; the two readings differ by a sign. We
take design.md's (through ``y``) as "paper" and offer the literal one by name.

Implementation: :func:`prediction_loss` returns ``E0 + (d - d.detach())`` with ``E0`` the value
of Eq. 34 and ``d`` linear in the differentiated signal with the path's coefficient (value exactly
``E0``; gradient exactly that of the function above at the current point, with fewer autograd
nodes). :func:`path_cotangents` gives the same gradient as cotangents of the graph outputs
``(u, ybar, w)`` for one ``torch.autograd.grad(outputs, theta, grad_outputs)`` call (what the
controller uses; tested equal).
"""
from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Iterable, Optional

import torch
from torch import Tensor

from .errors import ModelBankError, ShapeError, UnknownOptionError

if TYPE_CHECKING:
    from .bank import ModelBank

__all__ = ["GRADIENT_PATHS", "prediction_loss", "path_cotangents", "cotangent_pairs", "jacobian_sign", "one_step_gains", "momentum_sgd", "MomentumSGD",
           "SignPatternWarning"]

GRADIENT_PATHS = ("paper", "paper-literal", "model", "full")


class SignPatternWarning(UserWarning):
    """The bank models' input-output gains do not share one sign pattern."""


class MomentumSGD(torch.optim.SGD):
    """``torch.optim.SGD`` whose parameter groups are set up without torch's ``torch.compile``
    guard: the guard imports ``torch._dynamo`` at the first optimiser construction (~3 s at
    start-up, for a compiler this library does not use). Steps, state and ``state_dict`` are
    SGD's; the state dict has the same layout."""

    def add_param_group(self, param_group: dict) -> None:
        # the guarded method's undecorated body (functools.wraps' __wrapped__)
        add = torch.optim.Optimizer.add_param_group
        getattr(add, "__wrapped__", add)(self, param_group)


def momentum_sgd(params: Iterable[Tensor], eta: float, alpha: float) -> torch.optim.SGD:
    """Eq. 35 as an optimiser: ``SGD(lr=eta, momentum=alpha, dampening=0, nesterov=False)``
    (:class:`MomentumSGD`).

    torch's momentum buffer ``b(k) = alpha b(k-1) + g(k)`` and step ``W -= eta b(k)`` give
    ``dW(k) = -eta g(k) + alpha dW(k-1)`` with ``dW(0) = 0``, Eq. 35 exactly.
    """
    if eta <= 0 or not 0 <= alpha < 1:
        raise ValueError(f"learning rate eta > 0 and momentum 0 <= alpha < 1 expected; got {eta}, {alpha}")
    return MomentumSGD(params, lr=eta, momentum=alpha, dampening=0.0, nesterov=False, weight_decay=0.0)


def one_step_gains(bank: ModelBank, kind: str = "one_step") -> Tensor:
    """Each model's input-output gain (n, ny, nu) from its prediction matrices.

    ``kind="one_step"`` (default): ``d y(k+1|k) / d u(k) = H_j G_j`` (first block of ``Theta``).
    This is the Jacobian the learning rule needs: E(k) depends on ``u(k-1)`` only through the
    one-step response. ``kind="horizon"``: the response ``y(k+Np)`` to an input step held over
    the horizon (last block of ``Lam``), a DC-gain proxy that stays defined with the bank's
    integrating disturbance states (for which ``(I - F)`` is singular, so the augmented model's DC
    gain does not exist). ``kind="dc"``: ``ModelBank.gain("dc")``, the machine part's
    steady-state gain with the disturbance states held.
    """
    ny, nu = int(bank.ny), int(bank.nu)
    if kind == "one_step":
        return bank.Theta[:, :ny, :nu]
    if kind == "horizon":
        return bank.Lam[:, -ny:, :]
    if kind == "dc" and hasattr(bank, "gain"):
        return bank.gain("dc")
    raise UnknownOptionError(f"gain kind: expected 'one_step', 'horizon' or 'dc' (ModelBank only), got {kind!r}")


def jacobian_sign(gains: Tensor, weights: Optional[Tensor] = None, *, rtol: float = 1e-9,
                  on_mismatch: str = "raise") -> Tensor:
    """The sign matrix ``S`` of the plant Jacobian from the bank's gains, with a consistency check.

    Parameters
    ----------
    gains : Tensor (n, ny, nu)
        Each model's gain (:func:`one_step_gains`).
    weights : Tensor (B, n), optional
        If given, the sign of the *weighted* gain ``sum_j w_j gains_j`` per batch entry is
        returned (B, ny, nu); otherwise the common pattern (ny, nu).
    rtol : float
        Entries with ``|gain| <= rtol * max|gain_j|`` count as zero.
    on_mismatch : {"raise", "warn"}
        What to do if the models do not all share the same sign pattern (then the sign trick is
        ill-founded somewhere in the operating range).

    Raises
    ------
    ModelBankError
        If the sign patterns differ and ``on_mismatch="raise"``.
    """
    if on_mismatch not in ("raise", "warn"):
        raise UnknownOptionError(f"on_mismatch: expected 'raise' or 'warn', got {on_mismatch!r}")
    if gains.dim() != 3:
        raise ShapeError(f"gains: expected (n, ny, nu), got {tuple(gains.shape)}")
    scale = gains.abs().amax(dim=(1, 2), keepdim=True)
    s = torch.where(gains.abs() <= rtol * scale, torch.zeros_like(gains), torch.sign(gains))
    if not (s == s[:1]).all():
        bad = torch.nonzero((s != s[:1]).any(0)).tolist()
        msg = (f"the bank models' gains do not share one sign pattern (entries [output, input] {bad} "
               f"differ); patterns per model: {s.tolist()}; expected identical patterns")
        if on_mismatch == "raise":
            raise ModelBankError(msg)
        warnings.warn(msg, SignPatternWarning, stacklevel=2)
    if weights is None:
        return s[0].clone()
    return torch.sign(torch.einsum("bn,nyu->byu", weights, gains))


def prediction_loss(y_meas: Tensor, y_bar: Tensor, u: Tensor, J_sign: Tensor, path: str = "paper", *,
                    weights: Optional[Tensor] = None, y_models: Optional[Tensor] = None) -> Tensor:
    """The per-generator loss ``E(k)`` (Eq. 34) whose gradient is the named path (module docstring).

    Parameters
    ----------
    y_meas : Tensor (B, ny)
        Measured output ``y(k)`` (treated as data: detached).
    y_bar : Tensor (B, ny)
        The weighted prediction ``ybar(k|k-1)`` with its graph to the network parameters.
    u : Tensor (B, nu)
        The applied input ``u(k-1)`` with its graph.
    J_sign : Tensor (ny, nu) or (B, ny, nu)
        Sign matrix ``S`` of the plant Jacobian.
    path : {"paper", "paper-literal", "model", "full"}
    weights : Tensor (B, n), required for ``"model"``
        The weights ``w(k-1)`` with their graph.
    y_models : Tensor (B, n, ny), required for ``"model"``
        Each model's one-step prediction ``yhat_j(k|k-1)`` (detached here).

    Returns
    -------
    Tensor (B,)
        ``E(k)`` per generator; its value is ``1/2 ||y - ybar||^2`` for every path. Sum it before
        ``backward()``; with one network per generator each gets its own gradient.
    """
    if path not in GRADIENT_PATHS:
        raise UnknownOptionError(f"gradient path: expected one of {GRADIENT_PATHS}, got {path!r}")
    y = y_meas.detach()
    # Each path as a first-order surrogate: E = E0 + (d - d.detach()) with E0 = 1/2||y - ybar||^2
    # (no graph) and d linear in the differentiated signal with the path's coefficient; the value
    # is E0 exactly and the gradient that of the function in the table (fewest autograd nodes).
    if path == "model":
        if weights is None or y_models is None:
            raise ShapeError("path 'model' needs weights (B, n) and y_models (B, n, ny)")
        yb = torch.bmm(weights.unsqueeze(1), y_models.detach()).squeeze(1)      # sum_j w_j yhat_j
        e = y - yb.detach()
        d = -(e * yb).sum(1)
        return 0.5 * (e * e).sum(1) + (d - d.detach())
    e = y - y_bar.detach()
    E0 = 0.5 * (e * e).sum(1)
    if path == "paper-literal":   # (ybar - y)' S du
        cu = -(J_sign.transpose(-1, -2) @ e.unsqueeze(2)).squeeze(2)
        d = (cu * u).sum(1)
    elif path == "paper":         # (y - ybar)' S du
        cu = (J_sign.transpose(-1, -2) @ e.unsqueeze(2)).squeeze(2)
        d = (cu * u).sum(1)
    else:                         # full: (y - ybar)' (S du - dybar)
        cu = (J_sign.transpose(-1, -2) @ e.unsqueeze(2)).squeeze(2)
        d = (cu * u).sum(1) - (e * y_bar).sum(1)
    return E0 + (d - d.detach())


def path_cotangents(y_meas: Tensor, y_bar1: Tensor, J_sign: Tensor, path: str, *,
                    y_models1: Optional[Tensor] = None
                    ) -> tuple[Tensor, Optional[Tensor], Optional[Tensor], Optional[Tensor]]:
    """The path's gradient as cotangents of the graph outputs (a vector-Jacobian product).

    ``dE/dtheta = cu' du/dtheta + cy' dybar(k|k-1)/dtheta + cw' dw/dtheta`` with, for
    ``e = y - ybar``:

    * ``"paper"``: ``cu = S' e``, ``cy = cw = None``;
    * ``"paper-literal"``: ``cu = -S' e``;
    * ``"full"``: ``cu = S' e``, ``cy = -e``;
    * ``"model"``: ``cw_j = -<yhat_j, e'>`` with ``e' = y - sum_j w_j yhat_j`` (needs ``y_models1``
      (B, n, ny) and, for ``e'``, the weights: pass ``y_bar1 = sum_j w_j yhat_j``).

    One ``torch.autograd.grad(outputs, theta, grad_outputs)`` call with these gives exactly the
    gradient of :func:`prediction_loss` for the same path (tested) without building the loss
    graph. Returns ``(E0 (B,), cu (B, nu) or None, cy (B, ny) or None, cw (B, n) or None)``.
    """
    if path not in GRADIENT_PATHS:
        raise UnknownOptionError(f"gradient path: expected one of {GRADIENT_PATHS}, got {path!r}")
    # (detach only what carries a graph: each op costs ~1-3 us at batch 1)
    e = (y_meas.detach() if y_meas.requires_grad else y_meas) - (y_bar1.detach() if y_bar1.requires_grad else y_bar1)
    E0 = 0.5 * (e * e).sum(1)
    if path == "model":
        if y_models1 is None:
            raise ShapeError("path 'model' needs y_models1 (B, n, ny)")
        return E0, None, None, -torch.bmm(y_models1.detach(), e.unsqueeze(2)).squeeze(2)
    # S' e per batch entry; for one (ny, nu) S as the row product e S (the same dot products)
    Se = e @ J_sign if J_sign.dim() == 2 else (J_sign.transpose(-1, -2) @ e.unsqueeze(2)).squeeze(2)
    if path == "paper":
        return E0, Se, None, None
    if path == "paper-literal":
        return E0, -Se, None, None
    return E0, Se, -e, None


def cotangent_pairs(u: Tensor, y_bar: Tensor, w: Tensor, cu: Optional[Tensor], cy: Optional[Tensor],
                    cw: Optional[Tensor]) -> tuple[list[Tensor], list[Tensor]]:
    """The graph outputs and their cotangents for one ``torch.autograd.grad`` call from the
    cotangents of :func:`path_cotangents`: ``u`` (B, nu) with ``cu``, the predicted outputs
    ``y_bar`` (B, Np, ny) with ``cy`` on its first step (zeros after), the weights ``w`` with
    ``cw``; the ``None`` ones are left out. Returns ``(outputs, grad_outputs)`` lists."""
    outs: list[Tensor] = []
    cots: list[Tensor] = []
    if cu is not None:
        outs.append(u)
        cots.append(cu)
    if cy is not None:
        outs.append(y_bar)
        cots.append(torch.cat((cy.unsqueeze(1), torch.zeros_like(y_bar[:, 1:])), 1))
    if cw is not None:
        outs.append(w)
        cots.append(cw)
    return outs, cots
