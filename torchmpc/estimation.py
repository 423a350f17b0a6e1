"""State estimation bank: one steady-state Kalman filter per bank model (paper Sec. 3.2.2, Eq. 28).

Each member ``j`` of a :class:`~torchmpc.bank.ModelBank` is the discrete model of Eq. 27 with
additive Gaussian noise::

    xa_{k+1} = F xa_k + G u_k + E h_x,k + f + w_k,     w_k ~ N(0, Q)
    y_k      = H xa_k + g + h_y,k + v_k,               v_k ~ N(0, R)

The paper's disturbance noise ``G_d n_d`` of Eq. 26 is the disturbance block of ``w``. Its filter
(Eq. 28) uses the steady-state gain from the *filtering* discrete algebraic Riccati equation,
solved independently for every member::

    P = F P F' - F P H' (H P H' + R)^-1 H P F' + Q       (P: a-priori covariance)
    S = H P H' + R,   L = P H' S^-1,   P_post = P - L S L'

(``scipy.linalg.solve_discrete_are(F', H', Q, R)``), accepted only if the filter is stabilising
with a stated margin (:func:`steady_state_gains`, :mod:`torchmpc.stability`). Predictor /
corrector (Eq. 28)::

    x_{k|k-1} = F x_{k-1|k-1} + G u_{k-1} + E h_x,k-1 + f                   (predict)
    e_k       = y_k - (H x_{k|k-1} + g + h_y,k)                             (innovation)
    x_{k|k}   = x_{k|k-1} + L e_k                                           (correct)
    log p_j(y_k) = log N(e_k; 0, S) = -1/2 (e' S^-1 e + ny log 2 pi + log det S)

The paper's Eq. 28 writes ``y_k - H x_{k|k-1}``; the output offset ``g`` of the affine model and
the coupling term ``h_y`` belong to the predicted output and are included here (otherwise the
innovation of a member linearised away from zero would never vanish).

Which pair the gain is designed on (``gain_model``). In the decentralised controller the coupling
terms are computed from the measured stator current and the filter's *own* estimate (Eq. 23 with
``X_i`` = its estimate; :meth:`KalmanBank.step_measured`). The estimation error then does not
evolve with ``(F, H)`` but with ``(F - E A2 M_ii S_x, H - C2 M_ii S_x)``: the generator's Eq. 9
with the current as a measured input (:func:`estimator_pair`). Default ``"measured_current"``
designs the DARE gain on that pair; ``"interaction"`` uses ``(F, H)`` (the literal Eq. 28; right
when ``h`` is exogenous). The difference matters: for a DFIG on an infinite bus the
``"interaction"`` gain used with estimate-based ``h`` gives unstable error dynamics at four of
the five bank slips (spectral radius up to 1.68), the ``"measured_current"`` gain is stable at all.

Noise covariances (defaults of :class:`NoiseModel`, *assumptions*, tunable): small process noise
on the machine states (the models are trusted over one step), larger on the disturbance states
(they are the estimator's way to absorb the unknown wind torque and model mismatch), measurement
noise from the sensors (0.1 % of rating standard deviation, a typical power-transducer accuracy
class). All are per-step variances in (per unit)^2.

All members are filtered in one batched pass: the filter state is ``(batch, n, nxa)``. The module
keeps its whole state in buffers, so ``state_dict()`` / ``load_state_dict()`` checkpoint and
resume a run exactly. The filter is *not* part of any autograd graph: every run-time input is
detached (the paper's gradient chain, Eq. 36, does not pass through the estimator, and a long run
would otherwise chain every step's graph into the next).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from .bank import ModelBank
from .errors import ModelBankError, NonFiniteError, ShapeError, UnknownOptionError
from .interaction import coupling_terms
from .stability import DEFAULT_STABILITY_MARGIN, check_margin, require_schur_stable, undetectable_modes
from .storage import RebindCounted

__all__ = ["GAIN_MODELS", "NoiseModel", "KalmanBank", "estimator_pair", "steady_state_gains"]

#: Which pair (F, H) the steady-state gain is designed on (see :func:`estimator_pair`).
GAIN_MODELS = ("measured_current", "interaction")


@dataclass(frozen=True)
class NoiseModel:
    """Default noise covariances of the Kalman bank (diagonal, per step).

    Attributes
    ----------
    q_machine : float
        Process-noise variance on each machine state, pu^2 per step. Default 1e-8.
    q_disturbance : float
        Process-noise variance of each integrating disturbance state (torque and output
        disturbances), pu^2 per step. Default 1e-6.
    r : float
        Measurement-noise variance of each output, pu^2. Default 1e-6 (0.001 pu std).
    """

    q_machine: float = 1e-8
    q_disturbance: float = 1e-6
    r: float = 1e-6

    def matrices(self, nx: int, nxa: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
        """``Q (nxa, nxa)`` and ``R (ny, ny)`` as numpy arrays."""
        for k in ("q_machine", "q_disturbance", "r"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ModelBankError(f"NoiseModel.{k}: expected a finite variance >= 0, got {v!r}")
        if self.r <= 0:
            raise ModelBankError(f"NoiseModel.r: expected > 0 (R must be positive definite), got {self.r!r}")
        q = np.full(nxa, self.q_disturbance)
        q[:nx] = self.q_machine
        return np.diag(q), self.r * np.eye(ny)


def _per_model(name: str, M, n: int, shape: tuple) -> np.ndarray:
    a = np.asarray(M.detach().cpu().numpy() if isinstance(M, Tensor) else M, dtype=np.float64)
    if a.shape == shape:
        a = np.broadcast_to(a, (n,) + shape).copy()
    if a.shape != (n,) + shape:
        raise ShapeError(f"{name}: expected shape {shape} or {(n,) + shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise NonFiniteError(f"{name} contains NaN or infinity")
    return a


def steady_state_gains(F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray,
                       margin: float = DEFAULT_STABILITY_MARGIN
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Steady-state Kalman filter of one model: ``(P, P_post, L, S)`` (float64 numpy).

    Accepted only if the filter is stabilising with ``margin``: the pair ``(F, H)`` has no
    unobservable mode with ``|lambda| > 1 - margin`` (checked before the DARE, so the answer does
    not depend on what the solver makes of an ill-posed equation) and the error dynamics of the
    filter as it is run, ``e+ = (I - L H) F e`` (the a-posteriori error; the a-priori error
    ``F - F L H`` has the same eigenvalues), have spectral radius at most ``1 - margin``
    (:func:`torchmpc.stability.require_schur_stable`).

    Raises
    ------
    ModelBankError
        An undetectable mode (named by its eigenvalue), no DARE solution, a solution that is not
        finite / symmetric positive semi-definite or has a large residual, or error dynamics
        outside the margin (each offending eigenvalue, its modulus and by how much).
    """
    bad = undetectable_modes(F, H, margin)
    if bad:
        modes = "; ".join(f"lambda = {lam:.10g} (|lambda| = {abs(lam):.16g}, "
                          f"{abs(lam) - (1.0 - margin):.3g} above 1 - margin)" for lam in bad)
        raise ModelBankError(f"filtering DARE has no stabilising solution with margin {margin:g}: "
                             f"unobservable mode(s) of (F, H) that no gain moves: {modes}")
    try:
        P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ModelBankError(f"filtering DARE has no stabilising solution: {exc}") from exc
    if not np.all(np.isfinite(P)):
        raise ModelBankError("filtering DARE solution is not finite")
    P = 0.5 * (P + P.T)
    S = H @ P @ H.T + R
    L = np.linalg.solve(S, H @ P).T  # P H' S^-1 (S symmetric)
    require_schur_stable((np.eye(F.shape[0]) - L @ H) @ F, margin,
                         "filtering DARE: the filter error dynamics (I - L H) F")
    resid = F @ P @ F.T - F @ L @ S @ L.T @ F.T + Q - P
    scale = max(1.0, float(np.linalg.norm(P)), float(np.linalg.norm(Q)))
    if np.linalg.norm(resid) > 1e-8 * scale:
        raise ModelBankError(f"filtering DARE residual {np.linalg.norm(resid):.3g} too large "
                             f"(relative to {scale:.3g}): ill-conditioned")
    if np.min(np.linalg.eigvalsh(P)) < -1e-10 * scale:
        raise ModelBankError("filtering DARE solution is not positive semi-definite")
    P_post = P - L @ S @ L.T
    return P, 0.5 * (P_post + P_post.T), L, S


def estimator_pair(bank: ModelBank, gain_model: str = "measured_current") -> tuple[np.ndarray, np.ndarray]:
    """The pair ``(F_est, H_est)`` (n, nxa, nxa), (n, ny, nxa) on which the Kalman gain is designed.

    ``"interaction"``: the bank's ``(F, H)``, the literal reading of Eq. 28; right when ``h_x, h_y``
    are exogenous (do not depend on the filter's estimate).

    ``"measured_current"`` (default): in the decentralised controller ``h`` is computed from the
    measured current and the filter's *own* estimate (Eq. 23 with ``X_i`` its estimate,
    :meth:`KalmanBank.step_measured`). Then ``E h_x = E A2 dI - E A2 M_ii S_x x + const`` and
    ``h_y = C2 dI - C2 M_ii S_x x + const`` (``S_x`` selects the machine states), so the estimation
    error evolves with::

        F_est = F - E A2 M_ii S_x,      H_est = H - C2 M_ii S_x  (= [C1, 0, S_y])

    i.e. the generator's own Eq. 9 with the stator current as a measured input. A gain designed on
    ``(F, H)`` but used this way can give unstable error dynamics (it does at four of the five
    bank slips of a DFIG on an infinite bus, ``tests/test_estimation.py``); the gain designed on
    this pair is the optimal steady-state filter of that loop.
    """
    if gain_model not in GAIN_MODELS:
        raise UnknownOptionError(f"gain_model: expected one of {GAIN_MODELS}, got {gain_model!r}")
    F = bank.F.double().numpy()
    H = bank.H.double().numpy()
    if gain_model == "interaction":
        return F, H
    nx = bank.nx
    E = bank.E.double().numpy()
    A2M = bank.A2.double().numpy() @ bank.M_ii.double().numpy()  # (n, nx, nx)
    C2M = bank.C2.double().numpy() @ bank.M_ii.double().numpy()  # (n, ny, nx)
    F_est = F.copy()
    H_est = H.copy()
    F_est[:, :, :nx] -= E @ A2M
    H_est[:, :, :nx] -= C2M
    return F_est, H_est


class KalmanBank(RebindCounted):
    """Bank of steady-state Kalman filters, one per bank model, batched over ``(batch, n)`` (Eq. 28).

    Parameters
    ----------
    bank : ModelBank
        The models (their F, G, E, f, H, g are copied into buffers).
    batch : int
        Number of independent controllers (e.g. turbines of a farm) filtered at once.
    noise : NoiseModel
        Default diagonal covariances, used where ``Q`` / ``R`` are not given.
    Q : array_like (nxa, nxa) or (n, nxa, nxa), optional
        Process-noise covariance per step (overrides ``noise``).
    R : array_like (ny, ny) or (n, ny, ny), optional
        Measurement-noise covariance (overrides ``noise``).
    x0 : Tensor (batch, n, nxa) or (n, nxa), optional
        Initial posterior estimate; default each member's operating point with zero disturbances.
    gain_model : {"measured_current", "interaction"}
        Pair the steady-state gain is designed on (:func:`estimator_pair`). Use
        ``"measured_current"`` (default) when ``h`` is computed from the filter's own estimate
        (:meth:`step_measured`, or :meth:`coupling` fed to predict / correct); ``"interaction"``
        when ``h`` is exogenous.
    stability_margin : float in (0, 1)
        Every member's filter is accepted only if its error dynamics have spectral radius at
        most ``1 - stability_margin`` and no undetectable mode lies outside that radius
        (:func:`steady_state_gains`; default
        :data:`torchmpc.stability.DEFAULT_STABILITY_MARGIN`, whose choice is explained in
        :mod:`torchmpc.stability`).

    Raises
    ------
    ModelBankError
        A member without an accepted filter: the message names the member (index and slip), the
        offending mode (eigenvalue) and by how much it misses the margin.

    Attributes (buffers)
    --------------------
    F_est, H_est : (n, nxa, nxa), (n, ny, nxa)   pair the gain was designed on
    P, P_post : (n, nxa, nxa)   steady-state a-priori / a-posteriori covariances
    L : (n, nxa, ny)            steady-state Kalman gain (Eq. 28's ``L``)
    S : (n, ny, ny)             innovation covariance
    x_prior, x_post : (batch, n, nxa)   latest predicted / corrected estimates
    e : (batch, n, ny)          latest innovations
    loglik : (batch, n)         latest log N(e; 0, S)
    steps : () int64            number of corrections since reset
    """

    # registered buffers (nn.Module attributes typed for mypy)
    F: Tensor
    G: Tensor
    E: Tensor
    f: Tensor
    H: Tensor
    g: Tensor
    x_op: Tensor
    i_op: Tensor
    A2: Tensor
    C2: Tensor
    M_ii: Tensor
    F_est: Tensor
    H_est: Tensor
    Q: Tensor
    R: Tensor
    P: Tensor
    P_post: Tensor
    L: Tensor
    S: Tensor
    S_chol: Tensor
    S_logdet: Tensor
    x_prior: Tensor
    x_post: Tensor
    e: Tensor
    loglik: Tensor
    steps: Tensor

    def __init__(self, bank: ModelBank, batch: int = 1, noise: NoiseModel = NoiseModel(), *,
                 Q=None, R=None, x0: Optional[Tensor] = None,
                 gain_model: str = "measured_current",
                 stability_margin: float = DEFAULT_STABILITY_MARGIN) -> None:
        super().__init__()
        if gain_model not in GAIN_MODELS:
            raise UnknownOptionError(f"gain_model: expected one of {GAIN_MODELS}, got {gain_model!r}")
        self.gain_model = gain_model
        self.stability_margin = check_margin(stability_margin)
        if not isinstance(bank, ModelBank):
            raise ModelBankError(f"bank: expected a ModelBank, got {type(bank).__name__}")
        if not (isinstance(batch, int) and batch >= 1):
            raise ShapeError(f"batch: expected a positive int, got {batch!r}")
        n, nxa, nx, ny = bank.n, bank.nxa, bank.nx, bank.ny
        self.n, self.nxa, self.nx, self.nu, self.ny = n, nxa, nx, bank.nu, ny
        dtype = bank.dtype
        Qd, Rd = noise.matrices(nx, nxa, ny)
        Qn = _per_model("Q", Qd if Q is None else Q, n, (nxa, nxa))
        Rn = _per_model("R", Rd if R is None else R, n, (ny, ny))
        F_est, H_est = estimator_pair(bank, gain_model)
        out = []
        for j in range(n):
            try:
                out.append(steady_state_gains(F_est[j], H_est[j], Qn[j], Rn[j], self.stability_margin))
            except ModelBankError as exc:
                raise ModelBankError(f"model {j} (slip {float(bank.slips[j])}, gain_model "
                                     f"{gain_model!r}): {exc}") from exc
        P, P_post, L, S = (np.stack(a) for a in zip(*out))
        T = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)
        for name, t in (("F", bank.F), ("G", bank.G), ("E", bank.E), ("f", bank.f), ("H", bank.H),
                        ("g", bank.g), ("x_op", bank.x_op), ("i_op", bank.i_op), ("A2", bank.A2),
                        ("C2", bank.C2), ("M_ii", bank.M_ii)):
            self.register_buffer(name, t.clone())
        self.register_buffer("F_est", T(F_est))
        self.register_buffer("H_est", T(H_est))
        S_chol = np.linalg.cholesky(S)
        logdet = 2.0 * np.log(np.diagonal(S_chol, axis1=1, axis2=2)).sum(-1)
        for name, a in (("Q", Qn), ("R", Rn), ("P", P), ("P_post", P_post), ("L", L), ("S", S),
                        ("S_chol", S_chol), ("S_logdet", logdet)):
            self.register_buffer(name, T(a))
        self.register_buffer("x_prior", torch.zeros(batch, n, nxa, dtype=dtype))
        self.register_buffer("x_post", torch.zeros(batch, n, nxa, dtype=dtype))
        self.register_buffer("e", torch.zeros(batch, n, ny, dtype=dtype))
        self.register_buffer("loglik", torch.zeros(batch, n, dtype=dtype))
        self.register_buffer("steps", torch.zeros((), dtype=torch.int64))
        self.reset(x0)

    # ------------------------------------------------------------------ helpers
    @property
    def batch(self) -> int:
        """Number of independent controllers filtered at once."""
        return self.x_post.shape[0]

    def _check(self, name: str, t, tail: tuple, batch: Optional[int] = None) -> Tensor:
        b = self.batch if batch is None else batch
        if not isinstance(t, Tensor):
            raise ShapeError(f"{name}: expected a tensor of shape {(b,) + tail}, got {type(t).__name__}")
        if tuple(t.shape) != (b,) + tuple(tail):
            raise ShapeError(f"{name}: expected shape {(b,) + tuple(tail)}, got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise NonFiniteError(f"{name} contains NaN or infinity")
        return t.detach().to(self.x_post.dtype)

    @property
    def x_hat(self) -> Tensor:
        """The latest corrected estimates ``x_{k|k}`` (batch, n, nxa) (alias of ``x_post``)."""
        return self.x_post

    def reset(self, x0: Optional[Tensor] = None, batch: Optional[int] = None) -> None:
        """Reset the estimates (posterior = prior = ``x0``; default the operating points).

        ``batch`` changes the number of controllers (the state buffers are reallocated).
        """
        if batch is not None:
            if not (isinstance(batch, int) and batch >= 1):
                raise ShapeError(f"batch: expected a positive int, got {batch!r}")
            dtype = self.x_post.dtype
            self.x_post = torch.zeros(batch, self.n, self.nxa, dtype=dtype)
            self.x_prior = torch.zeros(batch, self.n, self.nxa, dtype=dtype)
            self.e = torch.zeros(batch, self.n, self.ny, dtype=dtype)
            self.loglik = torch.zeros(batch, self.n, dtype=dtype)
        b = self.x_post.shape[0]
        if x0 is None:
            x = torch.zeros_like(self.x_post)
            x[:, :, :self.nx] = self.x_op
        else:
            if isinstance(x0, Tensor) and x0.dim() == 2:
                x0 = x0.unsqueeze(0).expand(b, -1, -1)
            x = self._check("x0", x0, (self.n, self.nxa), b).clone()
        self.x_post = x
        self.x_prior = x.clone()
        self.e = torch.zeros_like(self.e)
        self.loglik = torch.zeros_like(self.loglik)
        self.steps = torch.zeros_like(self.steps)

    # ------------------------------------------------------------------ Eq. 28
    def predict(self, u_prev: Tensor, h_x: Optional[Tensor] = None) -> Tensor:
        """Predictor of Eq. 28: ``x_{k|k-1} = F x_{k-1|k-1} + G u_{k-1} + E h_x,k-1 + f``.

        ``u_prev`` (batch, nu), ``h_x`` (batch, n, nx) (zero if omitted). Returns ``x_prior``
        (batch, n, nxa).
        """
        u = self._check("u_prev", u_prev, (self.nu,))
        x = (torch.einsum("nab,Bnb->Bna", self.F, self.x_post) + torch.einsum("nau,Bu->Bna", self.G, u)
             + self.f)
        if h_x is not None:
            x = x + torch.einsum("nax,Bnx->Bna", self.E, self._check("h_x", h_x, (self.n, self.nx)))
        self.x_prior = x
        return x

    def correct(self, y: Tensor, h_y: Optional[Tensor] = None) -> Tensor:
        """Corrector of Eq. 28 with the steady-state gain; also sets ``e`` and ``loglik``.

        ``y`` (batch, ny) measured output (absolute), ``h_y`` (batch, n, ny) (zero if omitted).
        Returns ``x_post`` (batch, n, nxa).
        """
        y = self._check("y", y, (self.ny,))
        y_hat = torch.einsum("nya,Bna->Bny", self.H, self.x_prior) + self.g
        if h_y is not None:
            y_hat = y_hat + self._check("h_y", h_y, (self.n, self.ny))
        e = y.unsqueeze(1) - y_hat
        self.e = e
        self.loglik = self.log_likelihood(e)
        self.x_post = self.x_prior + torch.einsum("nay,Bny->Bna", self.L, e)
        self.steps = self.steps + 1
        return self.x_post

    def step(self, y: Tensor, u_prev: Tensor, h_x: Optional[Tensor] = None,
             h_y: Optional[Tensor] = None) -> Tensor:
        """``predict(u_prev, h_x)`` then ``correct(y, h_y)``; returns ``x_post`` (batch, n, nxa)."""
        self.predict(u_prev, h_x)
        return self.correct(y, h_y)

    def coupling(self, i_meas: Tensor, posterior: bool = True) -> tuple[Tensor, Tensor]:
        """Eq. 23 from the measured current and the filter's own estimate, for every member.

        ``i_meas`` (batch, ni) absolute stator current; uses ``x_post`` (or ``x_prior``).
        Returns ``h_x`` (batch, n, nx), ``h_y`` (batch, n, ny).
        """
        i = self._check("i_meas", i_meas, (self.i_op.shape[1],))
        x = self.x_post if posterior else self.x_prior
        return coupling_terms(self.A2, self.C2, self.M_ii, i.unsqueeze(1) - self.i_op,
                              x[..., :self.nx] - self.x_op)

    def step_measured(self, y: Tensor, u_prev: Tensor, i_prev: Tensor, i_meas: Tensor) -> Tensor:
        """One decentralised filter step with ``h`` from local signals (Eq. 23 + Eq. 28).

        ``h_x,k-1`` from the current ``i_prev`` measured at k-1 and ``x_{k-1|k-1}``;
        ``h_y,k`` from the current ``i_meas`` measured at k and ``x_{k|k-1}``. Pair it with
        ``gain_model="measured_current"``.

        Parameters
        ----------
        y : Tensor (batch, ny)
        u_prev : Tensor (batch, nu)
        i_prev, i_meas : Tensor (batch, ni)
            Absolute stator currents at k-1 and k.

        Returns
        -------
        Tensor (batch, n, nxa)
            ``x_post``.
        """
        h_x, _ = self.coupling(i_prev, posterior=True)
        self.predict(u_prev, h_x)
        _, h_y = self.coupling(i_meas, posterior=False)
        return self.correct(y, h_y)

    def log_likelihood(self, e: Tensor) -> Tensor:
        """``log N(e_j; 0, S_j)`` for innovations ``e`` (batch, n, ny) -> (batch, n)."""
        z = torch.linalg.solve_triangular(self.S_chol, e.unsqueeze(-1), upper=False).squeeze(-1)
        return -0.5 * ((z * z).sum(-1) + self.ny * math.log(2.0 * math.pi) + self.S_logdet)

    def output(self, h_y: Optional[Tensor] = None, posterior: bool = True) -> Tensor:
        """Estimated output of each member ``H x + g (+ h_y)`` (Eq. 28, third line), (batch, n, ny)."""
        x = self.x_post if posterior else self.x_prior
        y = torch.einsum("nya,Bna->Bny", self.H, x) + self.g
        if h_y is not None:
            y = y + self._check("h_y", h_y, (self.n, self.ny))
        return y
