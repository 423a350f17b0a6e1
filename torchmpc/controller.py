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

import math
from typing import Any, Iterable, Optional

import torch
from torch import Tensor

from . import compiled
from .bank import ModelBank
from .controller_base import BACKENDS, BankController, ControllerConfig, StepResult, _nograd
from .errors import NonFiniteError, ShapeError, UnknownOptionError
from .estimation import NoiseModel
from .learning import GRADIENT_PATHS, cotangent_pairs, jacobian_sign, momentum_sgd, one_step_gains, path_cotangents
from .weighting import (BayesianWeighting, BPWeightingNetwork, SlipPriorTempering, default_prior_width,
                        n_weighting_features, slip_prior)

__all__ = ["ControllerConfig", "StepResult", "ADMMPC", "BDMMPC", "BACKENDS"]


class ADMMPC(BankController):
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

    # registered buffers (nn.Module attributes typed for mypy)
    J_sign: Tensor
    p_feat: Tensor
    p_x: Tensor
    p_up: Tensor
    p_hx: Tensor
    p_hy: Tensor
    p_R: Tensor
    p_valid: Tensor
    u_prev: Tensor
    # plain attributes set with object.__setattr__ (no nn.Module registration)
    _fscale: Tensor
    _net: BPWeightingNetwork
    _graph: Any                      # (w, res) of the pending prediction, or None

    def __init__(self, bank: ModelBank, batch: int = 1, config: ControllerConfig = ControllerConfig(), *,
                 noise: NoiseModel = NoiseModel(), u0: Optional[Tensor] = None):
        super().__init__(bank, batch, config, noise=noise, u0=u0)
        M = n_weighting_features(self.ny, self.n)
        self._n_features = M
        prior = None
        if config.prior_width is not None:
            width = default_prior_width(bank.slips) if config.prior_width == "auto" else float(config.prior_width)  # type: ignore[arg-type]  # a number or "auto"
            prior = SlipPriorTempering(tuple(float(v) for v in bank.slips), width, 0, config.slip_scale)
        self.network = BPWeightingNetwork(M, config.n_hidden, self.n, hidden=config.hidden, output=config.output,
                                          w_min=config.w_min, n_networks=batch if config.per_generator_networks else 1,
                                          seed=config.seed, dtype=bank.dtype, prior=prior,
                                          output_bound=config.output_bound)
        if config.jacobian_sign is None:
            J = jacobian_sign(one_step_gains(bank, config.gain_kind))
        else:
            J = torch.tensor(config.jacobian_sign, dtype=bank.dtype)
            if tuple(J.shape) != (self.ny, self.nu):
                raise ShapeError(f"config.jacobian_sign: expected ({self.ny}, {self.nu}) (ny, nu), got {tuple(J.shape)}")
        self.register_buffer("J_sign", J)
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
        if config.output_constraint is not None:       # the measured current of the last prediction
            self.register_buffer("p_i", torch.zeros(B, self.ni, dtype=dt))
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

    def init_weights_from_slip(self, slip: Any, y: Any, r: Any, *, kind: str = "linear", mix: float = 0.05) -> None:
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

    def _predict(self, feat, x, up, hx, hy, R, i_T=None):
        """Weights and MPC solve with the autograd graph from the network parameters; ``(w, res)``
        (``i_T``: the measured current, for an output constraint only)."""
        with torch.enable_grad():
            w = self._net(feat)
            if i_T is None:
                res = self._mpc(w, x, up, hx, hy, R, models=self._models)
            else:
                res = self._mpc(w, x, up, hx, hy, R, models=self._models, i_meas=i_T)
        return w, res

    def _decide(self, y, R, slip, e, x, h_x, h_y, features=None, i_T=None):
        feat = self.features(y, R, slip, e) if features is None else features
        bf = self._buffers
        up = bf["u_prev"]
        oc = self._mpc.output_constraint is not None
        w, res = self._predict(feat, x, up, h_x, h_y, R, i_T if oc else None)
        object.__setattr__(self, "_graph", (w, res))   # (nn.Module.__setattr__ costs ~3 us)
        # stored by reference: none of these tensors is modified in place afterwards
        bf["p_feat"], bf["p_x"], bf["p_up"], bf["p_hx"], bf["p_hy"] = feat, x, up, h_x, h_y
        bf["p_R"] = R.clone()             # the caller's reference tensor may be changed in place
        if oc:
            bf["p_i"] = i_T.clone()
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

    def learn_guarded(self, y: Tensor, grad_limit: float = math.inf) -> tuple[Optional[Tensor], float, str]:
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
        self._net._parameters["theta"].grad = grad  # type: ignore[union-attr]  # registered in __init__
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

    def record_gradient_paths(self, paths: Iterable[str] = ()) -> None:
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
            self._graph = self._predict(self.p_feat, self.p_x, self.p_up, self.p_hx, self.p_hy, self.p_R,
                                        self.p_i if "p_i" in self._buffers else None)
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
        # the "model" path solves with the members' predictions (record_gradient_paths): ym1 is set
        yb1 = torch.bmm(w.detach().unsqueeze(1), ym1.detach()).squeeze(1) if path == "model" else res.y_bar[:, 0]  # type: ignore[union-attr]
        E, cu, cy, cw = path_cotangents(y, yb1, bf["J_sign"], path, y_models1=ym1)
        theta: Tensor = self._net._parameters["theta"]  # type: ignore[assignment]  # registered in __init__
        outs, cots = cotangent_pairs(res.u, res.y_bar, w, cu, cy, cw)
        with torch.enable_grad():   # one autograd call: the path's vector-Jacobian product
            (grad,) = torch.autograd.grad(outs, theta, grad_outputs=cots, retain_graph=retain)
        return E, grad


class BDMMPC(BankController):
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

    def kernel_unsupported(self) -> list:
        """Those of the bank controllers, and frozen weights (:meth:`freeze_weights`; the kernel
        computes the Bayesian update itself)."""
        bad = super().kernel_unsupported()
        if self.weighting.frozen:
            bad.append("frozen weights")
        return bad

    def freeze_weights(self, weights) -> None:
        """Step with the model weights held at ``weights`` ((n,) or (B, n);
        ``BayesianWeighting.freeze``), on the torch backend, until :meth:`unfreeze_weights`
        (the eig study's frozen controller, the move-weight procedure's one-model controller)."""
        self.weighting.freeze(weights)
        self.backend = "torch"

    def unfreeze_weights(self) -> None:
        """End :meth:`freeze_weights`: the Bayesian update again, on the configured backend."""
        self.weighting.unfreeze()
        self.backend = self.config.backend

    def _decide(self, y, R, slip, e, x, h_x, h_y, features=None, i_T=None):
        w = self.weighting.update(e)
        mpc = self._modules["mpc"]
        with torch.no_grad():
            if mpc.output_constraint is None:
                res = mpc(w, x, self._buffers["u_prev"], h_x, h_y, R)
            else:
                res = mpc(w, x, self._buffers["u_prev"], h_x, h_y, R, i_meas=i_T)
        return w, None, res
