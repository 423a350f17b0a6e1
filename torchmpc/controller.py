"""The per-generator controllers: ADM-MPC (ANN weights, Eq. 32-36) and BDM-MPC (Bayesian weights).

One call per sampling step composes, batched over ``B`` generators (a wind farm of ``B``
turbines is one call with batch ``B``)::

    y(k), I_T(k), r, slip                       local measurements and references
      -> [learn]  E(k) = 1/2 ||y(k) - ybar(k|k-1)||^2, one optimiser step (Eq. 34-36)   (ADM-MPC)
      -> Kalman bank: predict x_j(k|k-1) with u(k-1), h_x(k-1)   (Eq. 28, torchmpc.estimation)
      -> correct with y(k), h_y from I_T(k), x_j(k|k-1): x_j(k|k), innovations e_j(k)   (Eq. 23, 28)
      -> coupling h_x,j(k), h_y,j(k) from I_T(k) and x_j(k|k)    (Eq. 23)
      -> weights w(k): network(features) (ADM) or Bayesian(e) (BDM)   (Eq. 32-33 / sec. 6)
      -> MPC: dU, u(k) = u(k-1) + du(k), ybar(k+1|k)              (Eq. 29-31, torchmpc.mpc)

Timing choices (the paper leaves them open), those of ``KalmanBank.step_measured`` (whose default
gain is designed for them): the correction uses ``h_y,k`` from ``I_T(k)`` and the prior
``x_j(k|k-1)``; the MPC (holding them over the horizon, Appendix B) and the next prediction use
``h_x,k, h_y,k`` from ``I_T(k)`` and the posterior ``x_j(k|k)``.
Learning happens at the start of the next step, when ``y(k)`` is known; the graph from the
network parameters to ``ybar(k|k-1)`` and ``u(k-1)`` is kept from the previous step, or rebuilt
from the stored inputs after :meth:`restore` (bit-identical: same operations on the same inputs).

Checkpointing: :meth:`checkpoint` returns a dict with the module state (network parameters,
filter states, previous input and coupling term, the stored inputs of the last prediction, the
step counter) and the optimiser state (momentum buffers); :meth:`restore` loads it, after which
the run continues bit for bit as if uninterrupted.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np
import torch
from torch import Tensor, nn

from . import compiled
from .bank import ModelBank
from .errors import NonFiniteError, ShapeError, UnknownOptionError
from .estimation import KalmanBank, NoiseModel
from .learning import GRADIENT_PATHS, cotangent_pairs, jacobian_sign, momentum_sgd, one_step_gains, path_cotangents
from .mpc import MultipleModelMPC
from .storage import RebindCounted
from .weighting import (BayesianWeighting, BPWeightingNetwork, SlipPriorTempering, check_output_bound,
                        default_prior_width, n_weighting_features, slip_prior)

__all__ = ["ControllerConfig", "StepResult", "ADMMPC", "BDMMPC", "BACKENDS"]

#: the choices of ``ControllerConfig.backend``
BACKENDS = ("auto", "compiled", "torch")


@dataclass(frozen=True)
class ControllerConfig:
    """Configuration of :class:`ADMMPC` / :class:`BDMMPC`.

    Attributes
    ----------
    W_y : tuple of float
        Output weights per output (``Wy`` diagonal, per unit^-2). Default (1, 1).
    W_u : tuple of float
        Move weights per input (``Wu`` diagonal, per unit^-2 of rotor voltage). Default (0.1, 0.1).
    u_min, u_max : tuple of float or None
        Box bounds on the inputs over the control horizon (pu); None = unbounded.
    eta : float
        Learning rate of Eq. 35 (per unit^-2 of output error). Default 100: on the synthetic bank
        (``benchmarks.synthetic_model_bank``) the one-step prediction errors are ~1e-3 pu, so
        E(k) ~ 1e-6 and smaller rates barely move the weights; retune on the plant.
    alpha : float
        Momentum factor of Eq. 35.
    path : str
        Gradient path (``torchmpc.learning``): "paper" (default), "paper-literal", "model", "full".
    n_hidden : int
        Hidden units ``Q`` of the weighting network.
    hidden, output : str
        Activations of the network (``torchmpc.weighting.BPWeightingNetwork``).
    w_min : float
        Minimum model weight of the network.
    per_generator_networks : bool
        One network per generator (decentralised; default) or one shared by the batch.
    gain_kind : str
        Gain whose sign is the plant-Jacobian sign matrix: "one_step" (H G, default), "horizon"
        or "dc" (``torchmpc.learning.one_step_gains``).
    slip_scale, y_scale, innovation_scale : float
        Feature normalisation (``weighting_features``), in pu.
    bayes_K : float or None
        Convergence factor of the Bayesian weights (BDM-MPC), per unit^-2. None (default): each
        model's inverse innovation covariance ``S_j^-1`` from the Kalman bank (the Gaussian
        likelihood ratio without the determinant factor). A scalar such as 100 is far too small
        for innovations of ~1e-3 pu: the weights then barely move (observed on the synthetic bank).
    bayes_delta : float
        Probability floor of the Bayesian weights.
    W_x : tuple of float
        State-regulator weights (paper Eq. 38; ``torchmpc.mpc`` module docstring), one per entry of
        ``x_states``, per unit^-2 of the state. Empty (default): no state term (output tracking
        only, the results of the paper's Eq. 30).
    x_states : tuple of int
        Indices into the bank's augmented state of the regulated states (e.g. ``(0, 1, 2)`` =
        ``[omega_r, E'q, E'd]`` of a DFIG, ``(1, 0)`` = ``[omega, E'q]`` of an SG bank
        with ``x = [E'q, omega]``).
    x_ref : tuple of float or None
        The regulated states' reference (pre-fault values, pu). None: the mean of the members'
        operating points (``MultipleModelMPC.from_bank``); change it at run time with
        ``ctrl.mpc.set_state_reference``.
    seed : int
        Seed of the network's initial parameters.
    prior_width : float or None
        ADM-MPC only, beyond the paper: temper the network's softmax with a Gaussian slip prior
        of this standard deviation (slip units; ``torchmpc.weighting.SlipPriorTempering``), so
        ``w_l ∝ pi_l(S) exp(net^O_l)``. ``"auto"`` = half the mean bank-slip spacing
        (``default_prior_width``). None (default): the paper's network.
    output_bound : float or None
        ADM-MPC only, beyond the paper: bound the network's own pre-softmax outputs to
        ``(-c, c)`` (``torchmpc.weighting.BPWeightingNetwork(output_bound=c)``), so the weights
        cannot saturate on one model. None (default): the paper's unbounded outputs.
    backend : str
        The online step of ADM-MPC and BDM-MPC: ``"compiled"`` (the numba kernel of
        :mod:`torchmpc.kernel`, in place on the module's parameters and buffers), ``"torch"`` (the
        reference: ``KalmanBank``, the weighting and ``MultipleModelMPC.forward``, ADM-MPC's
        gradient by autograd) or ``"auto"`` (default: compiled where the configuration is
        supported, :meth:`ADMMPC.kernel_unsupported`; else torch). An
        explicit ``"compiled"`` on an unsupported configuration raises
        :class:`~torchmpc.errors.UnknownOptionError` naming the option.
    """

    W_y: tuple = (1.0, 1.0)
    W_u: tuple = (0.1, 0.1)
    u_min: Optional[tuple] = None
    u_max: Optional[tuple] = None
    eta: float = 100.0
    alpha: float = 0.5
    path: str = "paper"
    n_hidden: int = 8
    hidden: str = "tanh"
    output: str = "softmax"
    w_min: float = 0.0
    per_generator_networks: bool = True
    gain_kind: str = "one_step"
    slip_scale: float = 0.2
    y_scale: float = 1.0
    innovation_scale: float = 0.05
    bayes_K: Optional[float] = None
    bayes_delta: float = 1e-3
    W_x: tuple = ()
    x_states: tuple = ()
    x_ref: Optional[tuple] = None
    seed: int = 0
    prior_width: Optional[object] = None
    output_bound: Optional[float] = None
    backend: str = "auto"

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise UnknownOptionError(f"backend: expected one of {BACKENDS}, got {self.backend!r}")
        if self.path not in GRADIENT_PATHS:
            raise UnknownOptionError(f"path: expected one of {GRADIENT_PATHS}, got {self.path!r}")
        pw = self.prior_width
        if pw is not None and pw != "auto" and not (isinstance(pw, (int, float)) and math.isfinite(pw) and pw > 0):
            raise UnknownOptionError(f"prior_width: expected None, 'auto' or a positive slip, got {pw!r}")
        check_output_bound(self.output_bound)


class StepResult(NamedTuple):
    """What one controller step returns (all detached, batch first).

    u : (B, nu) the input to apply now, ``u(k)``.
    y_pred : (B, ny) ``ybar(k+1|k)``, the weighted prediction of the next output.
    weights : (B, n) the model weights used, ``w(k)``.
    innovations : (B, n, ny) each model's innovation ``y(k) - yhat_j(k|k-1)``.
    dU : (B, Nu, nu) the optimal moves.
    y_bar : (B, Np, ny) the predicted outputs over the horizon.
    loss : (B,) or None, ``E(k)`` of the learning update made in this step (None if none).
    """

    u: Tensor
    y_pred: Tensor
    weights: Tensor
    innovations: Tensor
    dU: Tensor
    y_bar: Tensor
    loss: Optional[Tensor]


def _nograd(t: Tensor) -> Tensor:
    """``t.detach()`` if it carries a graph, else ``t`` itself (each op costs ~1 us at batch 1)."""
    return t.detach() if t.requires_grad else t


class _BankController(RebindCounted):
    """Shared structure of ADM-MPC and BDM-MPC (module docstring)."""

    learns = False
    _n_features = 0

    def __init__(self, bank: ModelBank, batch: int = 1, config: ControllerConfig = ControllerConfig(),
                 *, noise: NoiseModel = NoiseModel(), u0: Optional[Tensor] = None):
        super().__init__()
        if not isinstance(batch, int) or batch < 1:
            raise ShapeError(f"batch: expected a positive int, got {batch!r}")
        self.bank, self.config, self.B = bank, config, batch
        self.n, self.nu, self.ny, self.ni, self.Np = bank.n, bank.nu, bank.ny, bank.ni, int(bank.Np)
        self.mpc = MultipleModelMPC.from_bank(bank, W_y=config.W_y, W_u=config.W_u,
                                              u_min=config.u_min, u_max=config.u_max,
                                              x_states=tuple(config.x_states), W_x=tuple(config.W_x),
                                              x_ref=config.x_ref)
        self.kalman = KalmanBank(bank, batch=batch, noise=noise)
        dt = bank.dtype
        u0 = bank.u_op.mean(0).expand(batch, -1) if u0 is None else torch.as_tensor(u0, dtype=dt).expand(batch, self.nu)
        self.register_buffer("u_prev", u0.clone())
        self.register_buffer("h_x_prev", torch.zeros(batch, self.n, bank.nx, dtype=dt))
        self.register_buffer("k", torch.zeros((), dtype=torch.int64))
        self._graph = None
        self.__dict__["_compiled"], self.__dict__["_kbind"] = False, None    # the backend: set by the subclass
        # The compiled kernel's estimation operators (torchmpc.kernel; derived, not checkpointed):
        # the coupling operator and the composition of a whole filter step (_estimation_operator)
        kb = self.kalman
        nx, nxa, ni, ny = bank.nx, bank.nxa, self.ni, self.ny
        A2C2 = torch.cat((bank.A2, bank.C2), 1)                                   # (n, nx+ny, ni)
        c0 = -(bank.i_op - (bank.M_ii @ bank.x_op.unsqueeze(2)).squeeze(2))      # (n, ni)
        Hc = A2C2 @ torch.cat((torch.eye(ni, dtype=dt).expand(self.n, ni, ni), -bank.M_ii, c0.unsqueeze(2)), 2)
        self.register_buffer("_Hc", Hc.contiguous(), persistent=False)            # (n, nx+ny, ni+nx+1)
        self.register_buffer("_Mall", self._estimation_operator(kb, Hc, nx, nxa, ni, ny).contiguous(),
                             persistent=False)

    # ------------------------------------------------------------------ checks
    def _shape(self, name: str, t, tail: tuple) -> Tensor:
        dt = self._buffers["u_prev"].dtype       # (Module attribute lookup costs ~0.6 us)
        if not isinstance(t, Tensor):
            t = torch.as_tensor(t, dtype=dt)
        if t.shape != (self.B,) + tail:
            raise ShapeError(f"{name}: expected shape {(self.B,) + tail}, got {tuple(t.shape)}")
        if t.dtype != dt:
            t = t.to(dt)
        return t.detach() if t.requires_grad else t

    def _inputs(self, y, i_T, r, slip):
        y = self._shape("y", y, (self.ny,))
        i_T = self._shape("i_T", i_T, (self.ni,))
        r2 = isinstance(r, Tensor) and r.dim() == 2
        r = self._shape("r", r, (self.ny,) if r2 else (self.Np, self.ny))
        if slip is not None:
            slip = self._shape("slip", slip, ())
        if r2:     # the held reference over the horizon (a view), kept while the caller passes the same tensor
            rc = self.__dict__.get("_held")
            if rc is None or rc[0] is not r:
                rc = self.__dict__["_held"] = (r, r.unsqueeze(1).expand(self.B, self.Np, self.ny))
            R = rc[1]
        else:
            R = r
        if self.__dict__.get("_compiled", False):        # one check for all inputs
            ok = compiled.binding(self).inputs_finite(y, i_T, R, slip)
        else:
            parts = (y, i_T, R.reshape(self.B, -1)) + (() if slip is None else (slip.unsqueeze(1),))
            ok = bool(torch.isfinite(torch.cat(parts, 1)).all())
        if not ok:
            for name, t in zip(("y", "i_T", "r", "slip"), (y, i_T, R, slip)):
                if t is not None and not bool(torch.isfinite(t).all()):
                    raise NonFiniteError(f"{name} contains NaN or infinity (measurements and references "
                                         "must be finite)")
        return y, i_T, R, slip

    # ------------------------------------------------------------------ estimation
    def estimate(self, y: Tensor, i_T: Tensor):
        """Kalman predict and correct (Eq. 28) with coupling terms from local signals (Eq. 23).

        The sequence of ``KalmanBank.step_measured`` (whose default gain is designed for it):
        predict ``x_{k|k-1}`` with ``u(k-1)`` and ``h_x,k-1`` (from ``I_T(k-1)`` and
        ``x_{k-1|k-1}``; no prediction at the first step); correct with ``y(k)`` and ``h_y,k`` from
        ``I_T(k)`` and ``x_{k|k-1}``; then the MPC's (and the next prediction's) ``h_x,k, h_y,k``
        from ``I_T(k)`` and ``x_{k|k}``. Returns ``(h_x, h_y, x_{k|k}, e_k)``; the step counter and
        ``h_x_prev`` are the caller's (:meth:`filter_step`, :meth:`step`).
        """
        kb = self._modules["kalman"]
        if int(self._buffers["k"]) > 0:
            kb.predict(self._buffers["u_prev"], self._buffers["h_x_prev"])
        _, h_y_prior = kb.coupling(i_T, posterior=False)
        kb.correct(y, h_y_prior)
        h_x, h_y = kb.coupling(i_T, posterior=True)
        return h_x, h_y, kb.x_post, kb.e

    def filter_step(self, y: Tensor, i_T: Tensor) -> None:
        """The filter bank alone for one sample (:meth:`estimate`) with the input held: the coupling
        memory and the step counter advance as in :meth:`step`, no decision is made (a warm start
        of the filters on a plant at rest). ``y (B, ny)`` and ``i_T (B, ni)`` are trusted (finite,
        the bank's dtype), as for :meth:`step_trusted`."""
        if self.__dict__.get("_compiled", False):
            compiled.binding(self).filter_step(y, i_T)
            return
        h_x, _, _, _ = self.estimate(y, i_T)
        bf = self._buffers
        bf["h_x_prev"] = _nograd(h_x)
        bf["k"].add_(1)
        self.note_rebind()

    @staticmethod
    def _estimation_operator(kb, Hc, nx, nxa, ni, ny):
        """One affine operator for a whole filter step (steps k >= 1).

        On ``z = [x_{k-1|k-1}, u(k-1), h_x,k-1, 1, I_T(k), y(k)]`` it returns the stacked
        ``[x_{k|k-1}; e_k; x_{k|k}; h_x,k; h_y,k]``: every quantity of the step is affine in ``z``
        (predict, coupling from the prior, innovation, correction, coupling from the posterior), so
        the compiled kernel (``torchmpc.kernel``) takes the composition, computed once here from
        the Kalman bank's matrices, instead of restating them.
        """
        F, G, E, f, H, g, L = kb.F, kb.G, kb.E, kb.f, kb.H, kb.g, kb.L
        n = F.shape[0]
        nu = G.shape[2]
        K1 = nxa + nu + nx + 1
        K = K1 + ni + ny
        c1 = K1 - 1                                            # column of the constant 1
        XP = torch.zeros(n, nxa, K, dtype=F.dtype)
        XP[:, :, :K1] = torch.cat((F, G, E, f.unsqueeze(2)), 2)
        Cy_i, Cy_x, cy0 = Hc[:, nx:, :ni], Hc[:, nx:, ni:ni + nx], Hc[:, nx:, -1]
        Hb = H.clone()
        Hb[:, :, :nx] += Cy_x
        EE = -(Hb @ XP)
        EE[:, :, c1] -= g + cy0
        EE[:, :, K1:K1 + ni] -= Cy_i
        EE[:, :, K1 + ni:] += torch.eye(ny, dtype=F.dtype)
        XQ = XP + L @ EE
        HH = Hc[:, :, ni:ni + nx] @ XQ[:, :nx]
        HH[:, :, c1] += Hc[:, :, -1]
        HH[:, :, K1:K1 + ni] += Hc[:, :, :ni]
        return torch.cat((XP, EE, XQ, HH), 1)

    def _weights(self, y, R, slip, e):  # pragma: no cover - abstract
        raise NotImplementedError

    def _after(self, w, res, feat, x, h_x, h_y, R):
        pass

    def step(self, y, i_T, r, slip=None, *, learn: bool = True, features=None) -> StepResult:
        """One sampling step (module docstring).

        Parameters
        ----------
        y : (B, ny)    measured outputs ``y(k)`` ([Ps, Qs], pu, absolute).
        i_T : (B, ni)  measured stator current ``I_T(k)`` ([Iq, Id], pu, absolute).
        r : (B, ny) or (B, Np, ny)   references (held over the horizon if (B, ny)).
        slip : (B,)    rotor slip (features of the ADM network; optional for BDM-MPC).
        learn : bool   ADM-MPC: take the online learning step with ``y(k)`` first.
        features : (B, M), optional
            ADM-MPC: the network inputs, replacing the default ``weighting_features(slip, y,
            r(k+1), innovations)`` (then ``slip`` may be omitted; M must be the network's).

        Raises
        ------
        ShapeError, NonFiniteError
            Wrong shapes; NaN or infinite measurements.
        """
        y, i_T, R, slip = self._inputs(y, i_T, r, slip)
        if features is not None:
            features = self._shape("features", features, (self._n_features,))
            if not bool(torch.isfinite(features).all()):
                raise NonFiniteError("features contain NaN or infinity")
        loss = self._learn(y) if (learn and self.learns) else None
        res = self._step_core(y, i_T, R, slip, features, loss)
        kb = self.__dict__.get("_kbind")
        if kb is not None and res.u is kb.views[0]:     # the compiled step's persistent views: copies
            res = StepResult(*kb.output_copies(), loss)
        return res

    def step_trusted(self, y: Tensor, i_T: Tensor, R: Tensor, slip: Optional[Tensor] = None) -> StepResult:
        """:meth:`step` with ``learn=False`` for inputs that are right by construction (hot path).

        No shape, dtype or finiteness checks: ``y (B, ny)``, ``i_T (B, ni)``, ``R (B, Np, ny)`` (a
        held reference: an expanded view is fine, it is copied where it is stored), ``slip (B,)``,
        all finite, of the bank's dtype and without autograd history. For a caller that validated
        its buffers once and checks finiteness itself (``trainers.controllers.MPCAdapter``); the
        arithmetic is that of :meth:`step` (the same code after the checks), so the results are
        identical. On the compiled backend the returned tensors are views of the controller's
        output storage, overwritten by the next step (:mod:`torchmpc.compiled`; copy what you keep);
        :meth:`step` returns copies.
        """
        return self._step_core(y, i_T, R, slip, None, None)

    # ------------------------------------------------------------------ compiled backend
    @property
    def backend(self) -> str:
        """The backend of the online step: ``"compiled"`` or ``"torch"`` (``ControllerConfig.backend``).
        Assigning ``"auto"``, ``"compiled"`` or ``"torch"`` switches it (also in the middle of a run:
        both read and write the same parameters and buffers)."""
        return "compiled" if self.__dict__["_compiled"] else "torch"

    @backend.setter
    def backend(self, name: str) -> None:
        if name not in BACKENDS:
            raise UnknownOptionError(f"backend: expected one of {BACKENDS}, got {name!r}")
        bad = self.kernel_unsupported() if name != "torch" else []
        if name == "compiled" and bad:
            raise UnknownOptionError(f"backend 'compiled' does not support {', '.join(bad)}; expected "
                                     "backend 'torch' or 'auto' for this configuration")
        self.__dict__["_compiled"] = name != "torch" and not bad
        self.__dict__["_kbind"] = None

    def kernel_unsupported(self) -> list:
        """The options of this controller that the compiled kernel does not cover (empty: supported):
        a bank dtype other than float64, a zero move weight (its singularity test is the torch
        layer's)."""
        bad = []
        if self.bank.dtype != torch.float64:
            bad.append(f"dtype={self.bank.dtype}")
        if self.mpc.learn_cost:
            bad.append("learn_cost=True")
        elif bool((self.mpc.W_u == 0).any()):
            bad.append("a zero entry of W_u")
        return bad

    def _kernel_step(self, y: Tensor, i_T: Tensor, R: Tensor, slip: Optional[Tensor], features: Optional[Tensor],
                     loss) -> StepResult:
        """:meth:`_torch_step` by the compiled kernel (``torchmpc.kernel.adm_step``); the outputs are
        the binding's persistent views (:mod:`torchmpc.compiled`)."""
        kb = compiled.binding(self)
        nfail = kb.step(y, i_T, R, slip, features)
        if nfail < 0:     # the reference path raises the error (nothing was written)
            return self._torch_step(y, i_T, R, slip, features, loss)
        if nfail:
            kb.mpc.qp_fallbacks += nfail
        self.__dict__["_graph"] = None
        return StepResult(*kb.views, loss)

    def _step_core(self, y, i_T, R, slip, features, loss) -> StepResult:
        if self.__dict__["_compiled"]:
            return self._kernel_step(y, i_T, R, slip, features, loss)
        return self._torch_step(y, i_T, R, slip, features, loss)

    def _torch_step(self, y, i_T, R, slip, features, loss) -> StepResult:
        """The reference step: ``KalmanBank``, the weighting and ``MultipleModelMPC.forward``."""
        h_x, h_y, x, e = self.estimate(y, i_T)
        w, feat, res = self._decide(y, R, slip, e, x, h_x, h_y, features)
        bf = self._buffers
        u = bf["u_prev"] = _nograd(res.u)
        bf["h_x_prev"] = _nograd(h_x)
        bf["k"].add_(1)
        self.note_rebind()
        y_bar = _nograd(res.y_bar)
        return StepResult(u=u, y_pred=y_bar[:, 0], weights=_nograd(w),
                          innovations=e.clone(), dU=_nograd(res.dU), y_bar=y_bar, loss=loss)

    def learn(self, y: Tensor) -> Optional[Tensor]:
        """Online update with ``y(k)`` (ADM-MPC); BDM-MPC has none and returns None."""
        return None

    def reset(self, u0: Optional[Tensor] = None) -> None:
        """Start a new run: filter estimates at the operating points, previous input ``u0``
        (default: mean of the bank's operating inputs), zero coupling memory, step counter 0, no
        pending prediction; Bayesian probabilities uniform (BDM-MPC). The network parameters and
        the optimiser state (ADM-MPC) are kept: learning continues across runs."""
        bf = self._buffers
        dt = bf["u_prev"].dtype
        u0 = self.bank.u_op.mean(0) if u0 is None else torch.as_tensor(u0, dtype=dt)
        bf["u_prev"] = u0.expand(self.B, self.nu).clone()
        bf["h_x_prev"] = torch.zeros_like(bf["h_x_prev"])
        bf["k"] = torch.zeros_like(bf["k"])
        self.kalman.reset()
        if "p_valid" in bf:
            bf["p_valid"] = torch.zeros((), dtype=torch.bool)
        self.note_rebind()
        self._graph = None
        if isinstance(getattr(self, "weighting", None), BayesianWeighting):
            self.weighting.reset()

    # ------------------------------------------------------------------ checkpoint
    def _optimizers(self):
        return {}

    def checkpoint(self) -> dict:
        """Everything needed to resume exactly: module state (incl. filters) and optimiser state."""
        return {"module": {k: v.clone() for k, v in self.state_dict().items()},
                "optimizers": {k: copy.deepcopy(o.state_dict()) for k, o in self._optimizers().items()}}

    def restore(self, ckpt: dict) -> None:
        """Load a :meth:`checkpoint` (same bank, batch and configuration)."""
        bf = self._buffers
        if "p_valid" in bf:   # the step aliases it to shared flag tensors: never load into those
            bf["p_valid"] = bf["p_valid"].clone()
            self.note_rebind()
        self.load_state_dict(ckpt["module"])
        for k, o in self._optimizers().items():
            o.load_state_dict(copy.deepcopy(ckpt["optimizers"][k]))
        self._graph = None


class ADMMPC(_BankController):
    """ADM-MPC: multiple-model MPC with ANN weights learned online (Eq. 29-36).

    Submodules: ``network`` (:class:`~torchmpc.weighting.BPWeightingNetwork`), ``mpc``
    (:class:`~torchmpc.mpc.MultipleModelMPC`), ``kalman`` (:class:`~torchmpc.estimation.KalmanBank`).
    The optimiser is Eq. 35 (``torch.optim.SGD`` with momentum) on the network's parameters.

    Parameters
    ----------
    bank : ModelBank
    batch : int
        Number of generators controlled in one call.
    config : ControllerConfig
    noise : NoiseModel
        Kalman bank noise model.
    u0 : (nu,) or (B, nu), optional
        Initial previous input (default: mean of the bank's operating inputs).
    """

    learns = True

    def __init__(self, bank: ModelBank, batch: int = 1, config: ControllerConfig = ControllerConfig(), *,
                 noise: NoiseModel = NoiseModel(), u0: Optional[Tensor] = None):
        super().__init__(bank, batch, config, noise=noise, u0=u0)
        M = n_weighting_features(self.ny, self.n)
        self._n_features = M
        prior = None
        if config.prior_width is not None:
            width = default_prior_width(bank.slips) if config.prior_width == "auto" else float(config.prior_width)
            prior = SlipPriorTempering(tuple(float(v) for v in bank.slips), width, 0, config.slip_scale)
        self.network = BPWeightingNetwork(M, config.n_hidden, self.n, hidden=config.hidden, output=config.output,
                                          w_min=config.w_min, n_networks=batch if config.per_generator_networks else 1,
                                          seed=config.seed, dtype=bank.dtype, prior=prior,
                                          output_bound=config.output_bound)
        gains = one_step_gains(bank, config.gain_kind)
        self.register_buffer("J_sign", jacobian_sign(gains))
        c = config
        object.__setattr__(self, "_fscale", torch.tensor(
            [1 / c.slip_scale] + [1 / c.y_scale] * (2 * self.ny) + [1 / c.innovation_scale] * self.n, dtype=bank.dtype))
        self.optimizer = momentum_sgd(self.network.parameters(), config.eta, config.alpha)
        # plain (unregistered) references for the hot path: Module attribute lookup is slow
        object.__setattr__(self, "_net", self.network)
        object.__setattr__(self, "_mpc", self.mpc)
        self._path, self._models = config.path, config.path == "model"
        self._record: tuple = ()        # record_gradient_paths
        self.last_path_gradients: dict = {}
        dt = bank.dtype
        B, n = batch, self.n
        # stored inputs of the last prediction (to rebuild its graph after restore)
        self.register_buffer("p_feat", torch.zeros(B, M, dtype=dt))
        self.register_buffer("p_x", torch.zeros(B, n, bank.nxa, dtype=dt))
        self.register_buffer("p_up", torch.zeros(B, self.nu, dtype=dt))
        self.register_buffer("p_hx", torch.zeros(B, n, bank.nx, dtype=dt))
        self.register_buffer("p_hy", torch.zeros(B, n, self.ny, dtype=dt))
        self.register_buffer("p_R", torch.zeros(B, self.Np, self.ny, dtype=dt))
        self.register_buffer("p_valid", torch.zeros((), dtype=torch.bool))
        self._true, self._false = torch.ones((), dtype=torch.bool), torch.zeros((), dtype=torch.bool)
        self._graph = None
        self.backend = config.backend

    # ------------------------------------------------------------------ compiled backend
    def kernel_unsupported(self) -> list:
        """The options of this controller that the compiled kernel does not cover (empty: supported):
        those of the bank controllers (a bank dtype other than float64, a zero move weight) and a
        network ``output`` other than softmax."""
        bad = super().kernel_unsupported()
        if self.network.output != "softmax":
            bad.insert(0, f"output={self.network.output!r}")
        return bad

    def _kernel_learn(self, y: Tensor, grad_limit: float):
        """:meth:`learn_guarded` by the compiled kernel (``torchmpc.kernel.adm_learn``)."""
        E, gn, status, rec = compiled.binding(self).learn(y, grad_limit, self.optimizer, self._record)
        if rec is not None:
            self.last_path_gradients = rec
        return E, gn, status

    def _step_core(self, y, i_T, R, slip, features, loss) -> StepResult:
        if self.__dict__["_compiled"]:
            if slip is None and features is None:
                raise ShapeError("slip: ADM-MPC needs the rotor slip (B,) for its network features")
            return self._kernel_step(y, i_T, R, slip, features, loss)
        return self._torch_step(y, i_T, R, slip, features, loss)

    def _optimizers(self):
        return {"network": self.optimizer}

    def features(self, y: Tensor, R: Tensor, slip: Tensor, e: Tensor) -> Tensor:
        """The network inputs (``weighting_features`` with the configured scales)."""
        if slip is None:
            raise ShapeError("slip: ADM-MPC needs the rotor slip (B,) for its network features")
        # = weighting_features(slip, y, R[:, 0], e, scales) (tested), in 6 ops
        return torch.cat((slip.unsqueeze(1), y, R[:, 0] - y, torch.linalg.vector_norm(e, dim=2)), 1) * self._fscale

    def init_weights_from_slip(self, slip, y, r, *, kind: str = "linear", mix: float = 0.05) -> None:
        """Initialise the network so that its weights at the operating point equal a slip prior.

        The prior is ``(1 - mix) slip_prior(slip) + mix / n`` (kept inside the reachable set),
        evaluated with the features at ``y``, ``r`` and zero innovations. With a tempering prior
        (``config.prior_width``) the target is instead that Gaussian prior itself, i.e. the
        network's own contribution to ``net^O`` is set to zero at the operating point (``kind``
        and ``mix`` are then unused): the biases must not cancel ``log pi``, or its slope in the
        slip would push the weights away from the near members as the slip moves.
        """
        slip = torch.as_tensor(slip, dtype=self.u_prev.dtype).reshape(-1).expand(self.B)
        y = torch.as_tensor(y, dtype=self.u_prev.dtype).expand(self.B, self.ny)
        r = torch.as_tensor(r, dtype=self.u_prev.dtype).expand(self.B, self.ny)
        x0 = self.features(y, r.unsqueeze(1), slip, torch.zeros(self.B, self.n, self.ny, dtype=y.dtype))
        if self.network.prior is not None:
            prior = torch.softmax(self.network.log_prior(x0), 1)
        else:
            prior = (1 - mix) * slip_prior(slip, self.bank.slips, kind) + mix / self.n
        prior = self.config.w_min + (1 - self.n * self.config.w_min) * prior
        if self.network.N == 1:
            x0, prior = x0[:1], prior[:1]
        self.network.init_from_prior(x0, prior)

    def _predict(self, feat, x, up, hx, hy, R):
        """Weights and MPC solve with the autograd graph from the network parameters; ``(w, res)``."""
        with torch.enable_grad():
            w = self._net(feat)
            res = self._mpc(w, x, up, hx, hy, R, models=self._models)
        return w, res

    def _decide(self, y, R, slip, e, x, h_x, h_y, features=None):
        feat = self.features(y, R, slip, e) if features is None else features
        bf = self._buffers
        up = bf["u_prev"]
        w, res = self._predict(feat, x, up, h_x, h_y, R)
        object.__setattr__(self, "_graph", (w, res))   # (nn.Module.__setattr__ costs ~3 us)
        # stored by reference: none of these tensors is modified in place afterwards
        bf["p_feat"], bf["p_x"], bf["p_up"], bf["p_hx"], bf["p_hy"] = feat, x, up, h_x, h_y
        bf["p_R"] = R.clone()             # the caller's reference tensor may be changed in place
        bf["p_valid"] = self._true
        self.note_rebind()
        return w, feat, res

    def learn(self, y: Tensor) -> Optional[Tensor]:
        """Eq. 34-35 through the configured gradient path: one optimiser step; returns E(k) (B,).

        Uses the prediction ``ybar(k|k-1)`` of the previous step (None before the first step).
        """
        y = self._shape("y", y, (self.ny,))
        if not bool(torch.isfinite(y).all()):
            raise NonFiniteError("y contains NaN or infinity (measurements must be finite)")
        return self._learn(y)

    def learn_guarded(self, y: Tensor, grad_limit: float = math.inf):
        """The online update with ``y(k)`` (Eq. 34-35), taken only if its gradient is admissible.

        The gradient of the configured path is computed first; the optimiser step is taken only if
        the gradient is finite and its 2-norm is at most ``grad_limit``, so a skipped update never
        touches the parameters or the momentum buffer (no snapshot and rollback). ``y`` is trusted
        (shape ``(B, ny)``, finite, the bank's dtype; what :meth:`learn` checks). One host sync
        (the norm) per update.

        Returns
        -------
        (E, grad_norm, status)
            ``E`` (B,) or None; ``grad_norm`` (float, NaN when no gradient was formed or it is not
            finite); ``status``: ``"none"`` (no pending prediction), ``"updated"``, ``"nonfinite"``
            (the update :meth:`learn` would refuse with :class:`NonFiniteError`; ``E`` None) or
            ``"limit"`` (finite, norm above ``grad_limit``; ``E`` given). On the compiled backend
            ``E`` is a view overwritten by the next update (:meth:`learn` returns a copy).

        The decisions are those of :meth:`learn` followed by the norm test: non-finite means a
        non-finite gradient sum (as :meth:`_learn` tests); then ``grad_norm <= grad_limit``.
        """
        if self.__dict__["_compiled"]:
            return self._kernel_learn(y, grad_limit)
        g = self._gradient(y)
        if g is None:
            return None, math.nan, "none"
        E, grad = g
        gn = torch.linalg.vector_norm(grad).item()
        if not (gn <= grad_limit and gn < 1e300):
            # rare path, exactly the old order of tests: is the sum finite (learn's test)? then the norm
            # (below 1e300 the sum of the entries cannot overflow, so the fast test above is the same)
            if not math.isfinite(grad.sum().item()):
                return None, math.nan, "nonfinite"
            if not gn <= grad_limit:
                self._buffers["p_valid"] = self._false
                self.note_rebind()
                return _nograd(E), gn, "limit"
        self._apply_gradient(grad)
        return _nograd(E), gn, "updated"

    def _apply_gradient(self, grad: Tensor) -> None:
        """Eq. 35: one momentum step with ``grad`` on theta; the prediction is consumed."""
        self._net._parameters["theta"].grad = grad
        self.optimizer.step()
        self._buffers["p_valid"] = self._false
        self.note_rebind()

    def _learn(self, y: Tensor) -> Optional[Tensor]:
        if self.__dict__["_compiled"]:
            E, _, status = self._kernel_learn(y, math.inf)
            if status == "nonfinite":
                raise NonFiniteError("online learning produced a non-finite gradient; update skipped")
            return None if E is None else E.clone()
        g = self._gradient(y)
        if g is None:
            return None
        E, grad = g
        if not math.isfinite(grad.sum().item()):
            raise NonFiniteError("online learning produced a non-finite gradient; update skipped")
        self._apply_gradient(grad)
        return _nograd(E)

    def record_gradient_paths(self, paths=()) -> None:
        """Diagnostics: at each online update also form the gradients of ``paths`` (names of
        ``torchmpc.learning.GRADIENT_PATHS``), without applying them; after the update they are in
        :attr:`last_path_gradients` (``{path: dE/dtheta (N, P)}``, the layout of
        ``network.theta``). The configured path's update is unchanged (the recorded gradients
        are formed from the same prediction). Empty (default): nothing recorded.

        Raises
        ------
        UnknownOptionError
            A name that is not a gradient path.
        """
        paths = tuple(paths)
        bad = [p for p in paths if p not in GRADIENT_PATHS]
        if bad:
            raise UnknownOptionError(f"record_gradient_paths: expected names of {GRADIENT_PATHS}, got {bad!r}")
        self._record = paths
        # the "model" path needs each member's one-step prediction from the MPC solve
        self._models = self._path == "model" or "model" in paths
        self.last_path_gradients = {}

    def _gradient(self, y: Tensor):
        """``(E (B,), dE/dtheta)`` of the pending prediction through the configured path, or None
        when there is none (before the first step, or already learned from)."""
        bf = self._buffers
        pv = bf["p_valid"]     # the step sets the shared flags _true/_false: test identity first (no sync)
        if pv is self._false or (pv is not self._true and not pv.item()):
            return None
        if self._graph is None:  # after restore: rebuild the graph from the stored inputs
            self._graph = self._predict(self.p_feat, self.p_x, self.p_up, self.p_hx, self.p_hy, self.p_R)
        w, res = self._graph
        object.__setattr__(self, "_graph", None)
        if self._record:
            self.last_path_gradients = {p: self._path_gradient(y, w, res, p, retain=True)[1]
                                        for p in self._record}
        return self._path_gradient(y, w, res, self._path)

    def _path_gradient(self, y: Tensor, w, res, path: str, retain: bool = False):
        """``(E, dE/dtheta)`` of the prediction ``(w, res)`` through ``path`` (one autograd call)."""
        bf = self._buffers
        ym1 = None if res.y_models is None else res.y_models[:, :, 0]
        yb1 = torch.bmm(w.detach().unsqueeze(1), ym1.detach()).squeeze(1) if path == "model" else res.y_bar[:, 0]
        E, cu, cy, cw = path_cotangents(y, yb1, bf["J_sign"], path, y_models1=ym1)
        theta = self._net._parameters["theta"]
        outs, cots = cotangent_pairs(res.u, res.y_bar, w, cu, cy, cw)
        with torch.enable_grad():   # one autograd call: the path's vector-Jacobian product
            (grad,) = torch.autograd.grad(outs, theta, grad_outputs=cots, retain_graph=retain)
        return E, grad


class BDMMPC(_BankController):
    """BDM-MPC: the same structure with Bayesian model weights (reference-data.md section 6).

    The probabilities are updated each step with the Kalman innovations (convergence factor
    ``config.bayes_K``, floor ``config.bayes_delta``); no online learning.
    """

    def __init__(self, bank: ModelBank, batch: int = 1, config: ControllerConfig = ControllerConfig(), *,
                 noise: NoiseModel = NoiseModel(), u0: Optional[Tensor] = None):
        super().__init__(bank, batch, config, noise=noise, u0=u0)
        K = torch.linalg.inv(self.kalman.S) if config.bayes_K is None else config.bayes_K
        self.weighting = BayesianWeighting(self.n, K=K, delta=config.bayes_delta, batch=batch, dtype=bank.dtype)
        self.backend = config.backend

    def _decide(self, y, R, slip, e, x, h_x, h_y, features=None):
        w = self.weighting.update(e)
        with torch.no_grad():
            res = self._modules["mpc"](w, x, self._buffers["u_prev"], h_x, h_y, R)
        return w, None, res
