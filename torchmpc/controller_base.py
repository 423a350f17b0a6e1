"""The bank controllers' configuration, step result and shared structure (``torchmpc.controller``).

:class:`ControllerConfig` configures :class:`~torchmpc.controller.ADMMPC` and
:class:`~torchmpc.controller.BDMMPC`; :class:`StepResult` is what one step returns;
:class:`BankController` is their common structure (input checks, the Kalman bank and its
coupling terms, the step and its backends, reset and checkpoint). The step's sequence and
timing choices are in the module docstring of :mod:`torchmpc.controller`.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import NamedTuple, Optional, cast

import torch
from torch import Tensor

from . import compiled
from .bank import ModelBank
from .errors import NonFiniteError, ShapeError, UnknownOptionError
from .estimation import KalmanBank, NoiseModel
from .learning import GRADIENT_PATHS
from .mpc import MPCResult, MultipleModelMPC, OutputConstraint
from .storage import RebindCounted
from .weighting import BayesianWeighting, check_output_bound

__all__ = ["ControllerConfig", "StepResult", "BankController", "BACKENDS"]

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
        (``torchmpc.testing.synthetic_model_bank``) the one-step prediction errors are ~1e-3 pu, so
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
    jacobian_sign : tuple of tuples or None
        ADM-MPC: the plant-Jacobian sign matrix of Eq. 36 given explicitly, ``ny`` rows of ``nu``
        entries each -1, 0 or +1 (e.g. a majority sign where the bank's gains share no pattern).
        None (default): the common sign pattern of the ``gain_kind`` gains
        (``torchmpc.learning.jacobian_sign``; raises if the members differ).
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
    output_constraint : torchmpc.mpc.OutputConstraint or None
        Beyond the paper: soft bounds on combinations of each member's predicted state and stator
        current (e.g. the DFIG's rotor current; ``torchmpc.mpc`` module docstring, "Output
        constraints"). None (default): none. The compiled kernel does not cover it (``"auto"``
        runs torch).
    backend : str
        The online step of ADM-MPC and BDM-MPC: ``"compiled"`` (the numba kernel of
        :mod:`torchmpc.kernel`, in place on the module's parameters and buffers), ``"torch"`` (the
        reference: ``KalmanBank``, the weighting and ``MultipleModelMPC.forward``, ADM-MPC's
        gradient by autograd) or ``"auto"`` (default: compiled where the configuration is
        supported, :meth:`~torchmpc.controller.ADMMPC.kernel_unsupported`; else torch). An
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
    jacobian_sign: Optional[tuple] = None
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
    output_constraint: Optional[OutputConstraint] = None
    backend: str = "auto"

    def __post_init__(self):
        if self.output_constraint is not None and not isinstance(self.output_constraint, OutputConstraint):
            raise ShapeError(f"output_constraint: expected None or a torchmpc.mpc.OutputConstraint, got "
                             f"{type(self.output_constraint).__name__}")
        if self.backend not in BACKENDS:
            raise UnknownOptionError(f"backend: expected one of {BACKENDS}, got {self.backend!r}")
        if self.path not in GRADIENT_PATHS:
            raise UnknownOptionError(f"path: expected one of {GRADIENT_PATHS}, got {self.path!r}")
        pw = self.prior_width
        if pw is not None and pw != "auto" and not (isinstance(pw, (int, float)) and math.isfinite(pw) and pw > 0):
            raise UnknownOptionError(f"prior_width: expected None, 'auto' or a positive slip, got {pw!r}")
        check_output_bound(self.output_bound)
        js = self.jacobian_sign
        if js is not None:
            try:
                rows = tuple(tuple(float(v) for v in row) for row in js)
            except (TypeError, ValueError):
                rows = None
            if not rows or any(len(r) != len(rows[0]) or any(v not in (-1.0, 0.0, 1.0) for v in r) for r in rows):
                raise UnknownOptionError(f"jacobian_sign: expected None or rows of equal length with entries "
                                         f"-1, 0 or +1, got {js!r}")
            object.__setattr__(self, "jacobian_sign", rows)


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


class BankController(RebindCounted):
    """Shared structure of ADM-MPC and BDM-MPC (``torchmpc.controller``'s module docstring)."""

    learns = False
    _n_features = 0

    # registered submodules and buffers (nn.Module attributes typed for mypy)
    _buffers: dict[str, Tensor]  # type: ignore[assignment]  # no buffer of these modules is registered as None
    kalman: KalmanBank
    mpc: MultipleModelMPC
    u_prev: Tensor
    h_x_prev: Tensor
    k: Tensor
    _Hc: Tensor
    _Mall: Tensor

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
                                              x_ref=config.x_ref, output_constraint=config.output_constraint)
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
        kb = cast(KalmanBank, self._modules["kalman"])     # (direct access: see _shape)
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

    def _decide(self, y: Tensor, R: Tensor, slip: Optional[Tensor], e: Tensor, x: Tensor, h_x: Tensor,
                h_y: Tensor, features: Optional[Tensor] = None,
                i_T: Optional[Tensor] = None) -> tuple[Tensor, Optional[Tensor], MPCResult]:  # pragma: no cover - abstract
        """The weights and the MPC's decision of the torch step: ``(w (B, n), the network's features
        or None, MPCResult)``."""
        raise NotImplementedError

    def _learn(self, y: Tensor) -> Optional[Tensor]:  # pragma: no cover - abstract
        """The online update with ``y(k)`` of a controller that :attr:`learns`: ``E(k)`` or None."""
        raise NotImplementedError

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
        kb: Optional[compiled.KernelBinding] = self.__dict__.get("_kbind")
        if kb is not None and res.u is kb.views[0]:     # the compiled step's persistent views: copies
            res = StepResult(*kb.output_copies(), loss)
        return res

    def step_trusted(self, y: Tensor, i_T: Tensor, R: Tensor, slip: Optional[Tensor] = None) -> StepResult:
        """:meth:`step` with ``learn=False`` for inputs that are right by construction (hot path).

        No shape, dtype or finiteness checks: ``y (B, ny)``, ``i_T (B, ni)``, ``R (B, Np, ny)`` (a
        held reference: an expanded view is fine, it is copied where it is stored), ``slip (B,)``,
        all finite, of the bank's dtype and without autograd history. For a caller that validated
        its buffers once and checks finiteness itself (``trainers.mpc_adapter.MPCAdapter``); the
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
        layer's), an output constraint."""
        bad = []
        if self.mpc.output_constraint is not None:
            bad.append("output_constraint")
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
        w, feat, res = self._decide(y, R, slip, e, x, h_x, h_y, features, i_T)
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
        weighting = getattr(self, "weighting", None)
        if isinstance(weighting, BayesianWeighting):
            weighting.reset()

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
        self.note_rebind()    # the compiled binding copies the constant buffers: derive it again after the load
        self.load_state_dict(ckpt["module"])
        for k, o in self._optimizers().items():
            o.load_state_dict(copy.deepcopy(ckpt["optimizers"][k]))
        self._graph = None
