"""Model weighting: the BP network of ADM-MPC (Eq. 32-33) and the baselines.

* :class:`BPWeightingNetwork` -- the paper's one-hidden-layer back-propagation network (Eq. 32)
  whose outputs are the model weights (Eq. 33), trained online (``torchmpc.learning``).
* :class:`BayesianWeighting` -- BDM-MPC's Bayesian probabilities (reference-data.md section 6).
* :class:`FixedWeighting`, :class:`SlipScheduledWeighting` -- further baselines.

Every weighting module also offers ``weigh(features=None, innovations=None, slip=None)`` with the
same keywords, so a controller can hold any of them; each uses only what it needs.

Shapes are batch first; ``n`` is the number of bank models. float64 by default.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional, Sequence

import torch
from torch import Tensor, nn

from .errors import NonFiniteError, ShapeError, UnknownOptionError
from .storage import RebindCounted

__all__ = ["BPWeightingNetwork", "SlipPriorTempering", "default_prior_width", "check_output_bound", "BayesianWeighting",
           "FixedWeighting", "SlipScheduledWeighting",
           "weighting_features", "n_weighting_features", "slip_prior"]

DT = torch.float64


# ---------------------------------------------------------------------- features
def n_weighting_features(ny: int, n: int) -> int:
    """Length of the :func:`weighting_features` vector: ``1 + 2 ny + n``."""
    return 1 + 2 * ny + n


def weighting_features(slip: Tensor, y: Tensor, r: Tensor, innovations: Tensor, *,
                       slip_scale: float = 0.2, y_scale: float = 1.0,
                       innovation_scale: float = 0.05) -> Tensor:
    """Local input features of the weighting network (the ``x_j`` of Eq. 32), normalised.

    The paper does not list its network inputs; we use only local signals, each scaled to order
    one:

    ``[slip / slip_scale, y / y_scale, (r - y) / y_scale, |e_j| / innovation_scale]``

    * ``slip`` (B,): rotor slip ``S = 1 - omega_r`` (the scheduling variable of the bank; bank
      slips span +-0.2, hence ``slip_scale = 0.2``),
    * ``y`` (B, ny): measured outputs ``[Ps, Qs]`` in pu (``y_scale`` 1 pu),
    * ``r`` (B, ny): their references (tracking errors ``r - y``),
    * ``innovations`` (B, n, ny): each bank model's innovation ``y(k) - yhat_j(k|k-1)``; its
      Euclidean norm per model, divided by ``innovation_scale`` (pu), tells the network which
      model currently predicts best.

    Returns
    -------
    Tensor (B, 1 + 2 ny + n)
    """
    if slip.dim() == 2 and slip.shape[1] == 1:
        slip = slip[:, 0]
    B = y.shape[0]
    if slip.shape != (B,) or r.shape != y.shape or innovations.dim() != 3 or innovations.shape[0] != B \
            or innovations.shape[2] != y.shape[1]:
        raise ShapeError(f"weighting_features: expected slip (B,), y (B, ny), r (B, ny), innovations "
                         f"(B, n, ny); got {tuple(slip.shape)}, {tuple(y.shape)}, {tuple(r.shape)}, "
                         f"{tuple(innovations.shape)}")
    en = torch.linalg.vector_norm(innovations, dim=2) / innovation_scale
    return torch.cat(((slip / slip_scale).unsqueeze(1), y / y_scale, (r - y) / y_scale, en), 1)


def slip_prior(slip: Tensor, bank_slips: Sequence[float] | Tensor, kind: str = "linear",
               width: Optional[float] = None) -> Tensor:
    """A slip-scheduled prior over the bank models, shape (B, n) (rows on the simplex).

    ``kind="linear"``: linear interpolation between the two bank slips nearest to ``slip``
    (weights ``1 - t`` and ``t``; clamped to the end model outside the bank's range).
    ``kind="gaussian"``: ``exp(-(slip - S_j)^2 / (2 width^2))`` normalised (``width`` defaults to
    half the mean bank spacing).
    """
    S = torch.as_tensor(bank_slips, dtype=DT).reshape(-1)
    slip = torch.as_tensor(slip, dtype=DT).reshape(-1)
    if kind not in ("linear", "gaussian"):
        raise UnknownOptionError(f"slip_prior kind: expected 'linear' or 'gaussian', got {kind!r}")
    if len(S) == 1:  # a one-member bank: all weight on it (no interpolation, no width)
        return torch.ones(slip.shape[0], 1, dtype=DT)
    if kind == "gaussian":
        if width is None:
            width = 0.5 * float((S.max() - S.min()) / max(1, len(S) - 1))
        lw = -0.5 * ((slip[:, None] - S[None]) / width) ** 2
        return torch.softmax(lw, 1)
    order = torch.argsort(S)
    Ss = S[order]
    s = slip.clamp(Ss[0], Ss[-1])
    hi = torch.searchsorted(Ss, s).clamp(1, len(Ss) - 1)
    lo = hi - 1
    t = ((s - Ss[lo]) / (Ss[hi] - Ss[lo])).clamp(0, 1)
    P = torch.zeros(slip.shape[0], len(S), dtype=DT)
    ar = torch.arange(slip.shape[0])
    P[ar, order[lo]] += 1 - t
    P[ar, order[hi]] += t
    return P


# ---------------------------------------------------------------------- BP network
class SlipPriorTempering(NamedTuple):
    """Gaussian slip prior that tempers the network's softmax (``BPWeightingNetwork(prior=...)``).

    ``pi_l(S) ∝ exp(-(S - S_l)^2 / (2 width^2))`` with ``S = x[:, feature_index] * feature_scale``
    the rotor slip read from the network input (the default features of
    :func:`weighting_features` hold ``S / slip_scale`` in column 0, so ``feature_index = 0`` and
    ``feature_scale = slip_scale``).

    Attributes
    ----------
    bank_slips : tuple of float
        ``S_l`` of the bank members (dimensionless slip), one per network output.
    width : float
        Standard deviation of the prior (slip). :func:`default_prior_width` gives half the mean
        spacing of the bank slips, the same default as :func:`slip_prior`'s Gaussian kind.
    feature_index : int
        Column of the network input that holds the scaled slip.
    feature_scale : float
        ``S = x[:, feature_index] * feature_scale``.
    """

    bank_slips: tuple
    width: float
    feature_index: int = 0
    feature_scale: float = 0.2


def check_output_bound(c: object) -> Optional[float]:
    """An ``output_bound`` (:class:`BPWeightingNetwork`) as a float, or None; ``ValueError`` unless
    it is None or a positive finite number."""
    if c is None:
        return None
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not (math.isfinite(c) and c > 0):
        raise ValueError(f"output_bound: expected None or a positive finite number, got {c!r}")
    return float(c)


def default_prior_width(bank_slips: Sequence[float] | Tensor) -> float:
    """Half the mean spacing of the bank slips (the default width of :func:`slip_prior`)."""
    S = sorted(float(v) for v in bank_slips)
    if len(S) < 2:
        return 1.0
    return 0.5 * (S[-1] - S[0]) / (len(S) - 1)
_HIDDEN = {"tanh": torch.tanh, "sigmoid": torch.sigmoid}
_OUTPUTS = ("softmax", "normalized_g", "raw_g")


class BPWeightingNetwork(RebindCounted):
    """The paper's BP network (Eq. 32): ``x -> O^H = f(W^H x + b^H) -> O^O = g(W^O O^H + b^O)``.

    Its outputs are the model weights ``w_l = O^O_l`` (Eq. 33), optionally with a floor:
    ``w = w_min + (1 - n w_min) w'``.

    Parameters
    ----------
    n_features : int
        ``M``, the input size (see :func:`weighting_features`).
    n_hidden : int
        ``Q``, the hidden-layer size.
    n_models : int
        ``n``, the number of bank models (the output size).
    hidden : {"tanh", "sigmoid"}
        Hidden activation ``f``.
    output : {"softmax", "normalized_g", "raw_g"}
        Output map to the weights. ``"softmax"`` (default): ``w' = softmax(net^O)``, on the
        simplex. ``"normalized_g"``: the paper's ``g`` = sigmoid, normalised,
        ``w' = sigmoid(net^O) / sum sigmoid(net^O)``, on the simplex. ``"raw_g"``: the paper's
        printed Eq. 32-33 literally, ``w' = sigmoid(net^O)``, which is NOT on the simplex (the
        weights need not sum to one; kept for reproduction).
    w_min : float
        Minimum weight, ``0 <= w_min < 1/n`` (only for the simplex outputs).
    bias : bool
        Biases ``b^H, b^O`` (the paper's Eq. 32 has none; we keep them, which the slip-prior
        initialisation needs).
    n_networks : int
        Number of independent networks: 1 (one network shared by the whole batch) or the batch
        size (one network per generator, each learning from its own error: the decentralised
        reading; parameters then have a leading dimension ``n_networks``).
    seed : int
        Seed of the initial weights (uniform in +-1/sqrt(fan_in) scaled by ``init_scale``).
    init_scale : float
        Scale of the random initial weights.
    prior : SlipPriorTempering, optional
        A slip prior that tempers the softmax (beyond the paper; ``output="softmax"`` only):
        ``w' = softmax(net^O + log pi(S))``, i.e. ``w'_l ∝ pi_l(S) exp(net^O_l)`` with ``pi`` the
        Gaussian slip prior of :class:`SlipPriorTempering` evaluated at the slip read from the
        network input. The network then learns a correction of the prior instead of the weights
        from scratch: members linearised far from the measured slip keep a weight of order
        ``exp(-(S - S_l)^2 / (2 width^2))`` unless the error gradient pushes hard and long.
        ``log pi`` depends on the input only, so the back-propagation formulas of Eq. 32 are
        unchanged (``s`` = the tempered softmax); the input gradient gains the prior's slip
        derivative. None (default): the paper's network.
    output_bound : float, optional
        A bound ``c > 0`` on the network's own pre-softmax outputs (beyond the paper;
        ``output="softmax"`` only): ``net^O = c tanh((W^O O^H + b^O) / c)`` (+ ``log pi(S)`` with a
        prior), so ``|net^O_l| < c`` and no weight can fall below ``e^{-2c}`` times its share
        under the prior alone: the softmax cannot saturate on one model, and the learning cannot
        lock the others out (``trainers/studies/lockout.md`` for the lock-out this prevents).
        The back-propagation gains the factor ``1 - (net^O / c)^2``. None
        (default): the paper's unbounded outputs.
    """

    def __init__(self, n_features: int, n_hidden: int, n_models: int, *, hidden: str = "tanh",
                 output: str = "softmax", w_min: float = 0.0, bias: bool = True, n_networks: int = 1,
                 seed: int = 0, init_scale: float = 1.0, dtype: torch.dtype = DT,
                 prior: Optional["SlipPriorTempering"] = None, output_bound: Optional[float] = None):
        super().__init__()
        if hidden not in _HIDDEN:
            raise UnknownOptionError(f"hidden activation: expected one of {sorted(_HIDDEN)}, got {hidden!r}")
        if output not in _OUTPUTS:
            raise UnknownOptionError(f"output activation: expected one of {_OUTPUTS}, got {output!r}")
        if not 0.0 <= w_min < 1.0 / n_models:
            raise ValueError(f"w_min: expected 0 <= w_min < 1/n = {1.0 / n_models:.4g}, got {w_min}")
        if output == "raw_g" and w_min:
            raise UnknownOptionError("w_min applies to the simplex outputs only; raw_g has none")
        if prior is not None:
            if output != "softmax":
                raise UnknownOptionError(f"prior tempering needs output='softmax', got {output!r}")
            if len(prior.bank_slips) != n_models:
                raise ShapeError(f"prior: expected {n_models} bank slips (one per model), got {len(prior.bank_slips)}")
            if not 0 <= prior.feature_index < n_features:
                raise ShapeError(f"prior.feature_index: expected 0 <= index < {n_features}, got {prior.feature_index}")
        output_bound = check_output_bound(output_bound)
        if output_bound is not None and output != "softmax":
            raise UnknownOptionError(f"output_bound needs output='softmax', got {output!r}")
        self.output_bound = output_bound
        self.prior = prior
        self._prior_S = None if prior is None else torch.tensor(prior.bank_slips, dtype=dtype)
        self.M, self.Q, self.n, self.N = int(n_features), int(n_hidden), int(n_models), int(n_networks)
        self.hidden, self.output, self.w_min = hidden, output, float(w_min)
        self._f = _HIDDEN[hidden]
        g = torch.Generator().manual_seed(seed)

        def U(*shape, fan):
            return (torch.rand(*shape, generator=g, dtype=dtype) * 2 - 1) * init_scale / math.sqrt(fan)

        N, Q, M, n = self.N, self.Q, self.M, self.n
        parts = [U(N, Q, M, fan=M), U(N, n, Q, fan=Q)]
        if bias:
            parts += [U(N, Q, fan=M), torch.zeros(N, n, dtype=dtype)]
        self.bias = bool(bias)
        # All parameters live in ONE flat tensor (N, P): one optimiser tensor, one finiteness
        # check, one momentum buffer (per-op overhead dominates at these sizes). W_H, b_H, W_O,
        # b_O are views into it.
        self.theta = nn.Parameter(torch.cat([t.reshape(N, -1) for t in parts], 1))
        shapes = [("W_H", (Q, M)), ("W_O", (n, Q))] + ([("b_H", (Q,)), ("b_O", (n,))] if bias else [])
        self._layout, off = [], 0
        for name, shp in shapes:
            size = math.prod(shp)
            self._layout.append((name, off, size, shp))
            off += size

    def unflatten(self, flat: Tensor) -> dict[str, Any]:
        """Split a (N, P) tensor laid out like ``theta`` (e.g. its gradient) into named views."""
        out: dict[str, Any] = {name: flat[:, o:o + s].view(flat.shape[0], *shp) for name, o, s, shp in self._layout}
        if not self.bias:
            out["b_H"] = out["b_O"] = None
        return out

    def output_layer(self, o_h: Tensor, theta: Optional[Tensor] = None) -> Tensor:
        """The output layer before any bound or prior, ``W^O O^H + b^O`` (B, n), for the hidden
        outputs ``o_h`` (B, Q) (``theta`` as in :meth:`layers`)."""
        P = self.unflatten(self._parameters["theta"] if theta is None else theta)  # type: ignore[arg-type]
        if self.N == 1:
            out = o_h @ P["W_O"][0].T
        else:
            out = torch.matmul(P["W_O"], o_h.unsqueeze(2)).squeeze(2)
        return out if P["b_O"] is None else out + P["b_O"]

    @property
    def W_H(self) -> Tensor:
        """Hidden-layer weights ``w^H`` (N, Q, M) (a view of ``theta``)."""
        return self.unflatten(self.theta)["W_H"]

    @property
    def W_O(self) -> Tensor:
        """Output-layer weights ``w^O`` (N, n, Q) (a view of ``theta``)."""
        return self.unflatten(self.theta)["W_O"]

    @property
    def b_H(self) -> Optional[Tensor]:
        """Hidden biases (N, Q) or None."""
        return self.unflatten(self.theta)["b_H"]

    @property
    def b_O(self) -> Optional[Tensor]:
        """Output biases (N, n) or None."""
        return self.unflatten(self.theta)["b_O"]

    @property
    def on_simplex(self) -> bool:
        """True if the outputs are guaranteed to be on the probability simplex."""
        return self.output != "raw_g"

    def log_prior(self, x: Tensor) -> Tensor:
        """``log pi(S)`` (B, n) of the tempering prior at the slip read from ``x`` (up to a constant
        per row, which the softmax ignores); zeros without a prior."""
        if self.prior is None:
            return torch.zeros(x.shape[0], self.n, dtype=x.dtype)
        p = self.prior
        slip = x[:, p.feature_index] * p.feature_scale
        return -0.5 * ((slip.unsqueeze(1) - self._prior_S) / p.width) ** 2  # type: ignore[operator]  # set with prior

    def layers(self, x: Tensor, theta: Optional[Tensor] = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Return ``(net^H, O^H, net^O, w)`` for inputs ``x`` (B, M) (Eq. 32-33).

        ``theta`` (N, P) replaces the module's parameters if given. ``net^O`` is the argument of
        the softmax: with ``output_bound`` the bounded ``c tanh(. / c)``, with a tempering
        ``prior`` plus ``log pi(S)``.
        """
        if x.dim() != 2 or x.shape[1] != self.M or (self.N != 1 and x.shape[0] != self.N):
            raise ShapeError(f"network input: expected (B, M={self.M})"
                             + (f" with B = n_networks = {self.N}" if self.N != 1 else "")
                             + f", got {tuple(x.shape)}")
        P = self.unflatten(self._parameters["theta"] if theta is None else theta)  # type: ignore[arg-type]
        if self.N == 1:      # one network for the whole batch: plain (B, .) matrix products
            WHT, WOT = P["W_H"][0].T, P["W_O"][0].T
            if self.bias:
                net_h = torch.addmm(P["b_H"], x, WHT)
                o_h = self._f(net_h)
                net_o = torch.addmm(P["b_O"], o_h, WOT)
            else:
                net_h = x @ WHT
                o_h = self._f(net_h)
                net_o = o_h @ WOT
        elif self.bias:
            net_h = torch.baddbmm(P["b_H"].unsqueeze(2), P["W_H"], x.unsqueeze(2)).squeeze(2)
            o_h = self._f(net_h)
            net_o = torch.baddbmm(P["b_O"].unsqueeze(2), P["W_O"], o_h.unsqueeze(2)).squeeze(2)
        else:
            net_h = torch.matmul(P["W_H"], x.unsqueeze(2)).squeeze(2)
            o_h = self._f(net_h)
            net_o = torch.matmul(P["W_O"], o_h.unsqueeze(2)).squeeze(2)
        c = self.output_bound
        if c is not None:
            net_o = c * torch.tanh(net_o / c)
        if self.prior is not None:
            net_o = net_o + self.log_prior(x)
        if self.output == "softmax":
            w = torch.softmax(net_o, 1)
        else:
            w = torch.sigmoid(net_o)
            if self.output == "normalized_g":
                w = w / w.sum(1, keepdim=True)
        if self.w_min:
            w = self.w_min + (1.0 - self.n * self.w_min) * w
        return net_h, o_h, net_o, w

    def forward(self, x: Tensor) -> Tensor:
        """Model weights (B, n) for features ``x`` (B, M).

        Computed by :meth:`layers` (autograd differentiates it); the back-propagation of Eq. 32 is
        that of torch's autograd (``torchmpc.kernel`` restates it for the compiled step).
        """
        return self.layers(x)[3]

    def weigh(self, features: Optional[Tensor] = None, innovations: Optional[Tensor] = None,
              slip: Optional[Tensor] = None) -> Tensor:
        """Uniform weighting interface: uses ``features``."""
        return self.forward(features)  # type: ignore[arg-type]  # the uniform interface: this weighting's argument is given

    @torch.no_grad()
    def init_from_prior(self, x0: Tensor, prior: Tensor) -> None:
        """Set the output biases so that the weights at features ``x0`` equal ``prior`` exactly.

        ``x0`` (B, M) and ``prior`` (B, n) with B = 1 or ``n_networks`` (e.g. the features at the
        operating slip and :func:`slip_prior` at that slip). The other parameters keep their
        (small random) values, so the hidden layer still receives gradient. The prior must be
        inside the reachable set: each entry > ``w_min`` (and < 1 for ``raw_g``).
        """
        if not self.bias:
            raise UnknownOptionError("init_from_prior needs bias=True")
        prior = torch.as_tensor(prior, dtype=self.theta.dtype)
        if prior.dim() == 1:
            prior = prior.unsqueeze(0)
        p = (prior - self.w_min) / (1.0 - self.n * self.w_min)
        if (p <= 0).any():
            raise ValueError(f"prior: every weight must exceed w_min = {self.w_min}; got {prior.tolist()}")
        if self.output == "softmax":
            target = torch.log(p)
        elif self.output == "normalized_g":
            s = 0.5 / p.amax(1, keepdim=True)                  # sigmoid(net) = s p, sum = s
            target = torch.logit(s * p)
        else:
            if (p >= 1).any():
                raise ValueError("raw_g prior entries must be < 1")
            target = torch.logit(p)
        b_O: Tensor = self.b_O              # type: ignore[assignment]  # a view of theta (bias checked above): in-place edits reach theta
        b_O.zero_()
        x0 = torch.as_tensor(x0, dtype=self.theta.dtype).reshape(-1, self.M)
        _, o_h, net_o, _ = self.layers(x0)
        c = self.output_bound
        if c is None:
            b_O.copy_((target - net_o).expand_as(b_O))
            return
        # bounded outputs: the network's part of net^O, centred (the softmax ignores a shift per
        # row), must lie inside (-c, c); its pre-image under c tanh(. / c) gives the biases
        v = target - self.log_prior(x0)
        v = v - v.mean(1, keepdim=True)
        if (v.abs() >= c).any():
            raise ValueError(f"prior: the network's part of net^O would need |net^O| up to {float(v.abs().max()):.4g}, "
                             f"expected below output_bound = {c} (a prior closer to the tempering prior, or a larger "
                             f"output_bound)")
        b_O.copy_((c * torch.atanh(v / c) - self.output_layer(o_h)).expand_as(b_O))


# ---------------------------------------------------------------------- Bayesian
class BayesianWeighting(RebindCounted):
    """Bayesian model probabilities of BDM-MPC (reference-data.md section 6), in log space.

    Recursion per step, for residuals ``e_j`` (the model innovations ``y(k) - yhat_j(k|k-1)``)::

        log p_j <- log p_j - 1/2 e_j' K e_j,      then normalise (log-sum-exp),
        p <- (1 - n delta) p + delta               (exact floor: keeps sum p = 1, p_j >= delta),
        w_j = p_j / sum_{l above floor} p_l  for p_j above the floor, else 0.

    "At the floor" means ``p_j <= delta (1 + floor_tol)`` (the floor formula gives ``p_j = delta``
    exactly only when the un-floored probability underflowed to zero; ``floor_tol`` also drops the
    models whose probability is negligibly above it). The floor is the IMM mode prediction with a
    uniform switching matrix; it guarantees no model is locked out.

    Parameters
    ----------
    n_models : int
    K : float or (ny,) or (ny, ny) or (n, ny, ny)
        Convergence factor (scalar, diagonal, full symmetric positive semi-definite matrix, or one
        such matrix per model, e.g. each model's inverse innovation covariance ``S_j^-1``, which
        makes the update the Gaussian likelihood ratio without its determinant factor).
    delta : float
        Floor, ``0 < delta < 1/n``.
    batch : int
        Number of generators (probabilities are per generator).
    floor_tol : float
        Relative tolerance defining "at the floor".
    """

    # registered buffers (nn.Module attributes typed for mypy)
    K: Tensor
    log_p: Tensor

    def __init__(self, n_models: int, K=1.0, delta: float = 1e-3, batch: int = 1,
                 floor_tol: float = 1e-3, dtype: torch.dtype = DT):
        super().__init__()
        if not 0.0 < delta < 1.0 / n_models:
            raise ValueError(f"delta: expected 0 < delta < 1/n = {1.0 / n_models:.4g}, got {delta}")
        self.n, self.delta, self.floor_tol = int(n_models), float(delta), float(floor_tol)
        self.register_buffer("K", torch.as_tensor(K, dtype=dtype))
        self.register_buffer("log_p", torch.full((batch, n_models), -math.log(n_models), dtype=dtype))
        self._held: Optional[Tensor] = None

    # ------------------------------------------------------------------ frozen mode
    @property
    def frozen(self) -> bool:
        """Whether :meth:`update` returns held weights (:meth:`freeze`) instead of updating."""
        return self._held is not None

    def freeze(self, weights) -> None:
        """Hold the weights: :meth:`update` (and :meth:`weights`) return ``weights`` ((n,) or
        (B, n), each row >= 0 summing to one) and the probabilities stay as they are, until
        :meth:`unfreeze`. The held weights are not part of the module's state (checkpoints)."""
        B, n = self.log_p.shape
        w = torch.as_tensor(weights, dtype=self.log_p.dtype)
        if w.dim() == 1:
            w = w.reshape(1, -1)
        if w.dim() != 2 or w.shape[1] != n or w.shape[0] not in (1, B):
            raise ShapeError(f"frozen weights: expected (n={n},) or (B={B}, n={n}), got {tuple(w.shape)}")
        if not torch.isfinite(w).all() or (w < 0).any() or not torch.allclose(w.sum(1), torch.ones_like(w[:, 0])):
            raise ValueError(f"frozen weights: expected finite rows >= 0 summing to one, got {w.tolist()}")
        self._held = w.expand(B, n).clone()

    def unfreeze(self) -> None:
        """End :meth:`freeze`: :meth:`update` updates the probabilities again."""
        self._held = None

    def reset(self, prior: Optional[Tensor] = None) -> None:
        """Reset the probabilities to ``prior`` (B, n) or uniform."""
        if prior is None:
            self.log_p.fill_(-math.log(self.n))
        else:
            self.log_p.copy_(torch.log(torch.as_tensor(prior, dtype=self.log_p.dtype)).expand_as(self.log_p))

    @property
    def p(self) -> Tensor:
        """Probabilities (B, n)."""
        return self.log_p.exp()

    def weights(self) -> Tensor:
        """Weights (B, n): probabilities renormalised over the models above the floor (the held
        weights while :attr:`frozen`)."""
        if self._held is not None:
            return self._held.clone()
        p = self.p
        above = p > self.delta * (1.0 + self.floor_tol)
        w = torch.where(above, p, torch.zeros_like(p))
        return w / w.sum(1, keepdim=True)

    @torch.no_grad()
    def update(self, innovations: Tensor) -> Tensor:
        """One Bayesian step with innovations (B, n, ny); returns the new weights (B, n) (while
        :attr:`frozen`: the held weights, the probabilities unchanged)."""
        B, n = self.log_p.shape
        if innovations.dim() != 3 or innovations.shape[:2] != (B, n):
            raise ShapeError(f"innovations: expected (B={B}, n={n}, ny), got {tuple(innovations.shape)}")
        if not torch.isfinite(innovations).all():
            raise NonFiniteError("innovations contain NaN or infinity")
        if self._held is not None:
            return self._held.clone()
        e = innovations
        K = self.K
        if K.dim() == 0:
            quad = K * (e * e).sum(2)
        elif K.dim() == 1:
            quad = (e * e * K).sum(2)
        elif K.dim() == 2:
            quad = torch.einsum("bni,ij,bnj->bn", e, K, e)
        else:  # per model (n, ny, ny)
            quad = torch.einsum("bni,nij,bnj->bn", e, K, e)
        lp = self.log_p - 0.5 * quad
        lp = lp - torch.logsumexp(lp, 1, keepdim=True)
        # exact floor in log space: log((1 - n d) p + d) = logaddexp(log(1 - n d) + log p, log d)
        lp = torch.logaddexp(lp + math.log1p(-n * self.delta), torch.full_like(lp, math.log(self.delta)))
        self.log_p.copy_(lp)
        return self.weights()

    def forward(self, innovations: Tensor) -> Tensor:
        """Update with the innovations and return the weights (B, n)."""
        return self.update(innovations)

    def weigh(self, features: Optional[Tensor] = None, innovations: Optional[Tensor] = None,
              slip: Optional[Tensor] = None) -> Tensor:
        """Uniform weighting interface: uses ``innovations``."""
        return self.update(innovations)  # type: ignore[arg-type]  # the uniform interface: this weighting's argument is given


# ---------------------------------------------------------------------- simple baselines
class FixedWeighting(nn.Module):
    """Constant weights (n,) (normalised to sum one), e.g. a single model or the uniform average."""

    # registered buffers (nn.Module attributes typed for mypy)
    w: Tensor

    def __init__(self, weights, dtype: torch.dtype = DT):
        super().__init__()
        w = torch.as_tensor(weights, dtype=dtype).reshape(-1)
        if (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"fixed weights must be >= 0 with a positive sum; got {w.tolist()}")
        self.register_buffer("w", w / w.sum())

    def forward(self, batch: int) -> Tensor:
        """Weights (batch, n)."""
        return self.w.expand(batch, -1)

    def weigh(self, features: Optional[Tensor] = None, innovations: Optional[Tensor] = None,
              slip: Optional[Tensor] = None) -> Tensor:
        """Uniform weighting interface: constant weights for the batch of any given argument."""
        for a in (features, innovations, slip):
            if a is not None:
                return self.forward(a.shape[0])
        return self.forward(1)


class SlipScheduledWeighting(nn.Module):
    """Gain scheduling by slip: weights = :func:`slip_prior` at the measured slip.

    ``kind="linear"`` interpolates linearly between the two nearest bank slips (a convex
    combination of two models; exact at bank points); ``kind="gaussian"`` uses a Gaussian kernel
    of ``width``.
    """

    # registered buffers (nn.Module attributes typed for mypy)
    slips: Tensor

    def __init__(self, bank_slips: Sequence[float], kind: str = "linear", width: Optional[float] = None):
        super().__init__()
        if kind not in ("linear", "gaussian"):
            raise UnknownOptionError(f"kind: expected 'linear' or 'gaussian', got {kind!r}")
        self.register_buffer("slips", torch.as_tensor(bank_slips, dtype=DT))
        self.kind, self.width = kind, width

    def forward(self, slip: Tensor) -> Tensor:
        """Weights (B, n) at slips (B,)."""
        return slip_prior(slip, self.slips, self.kind, self.width)

    def weigh(self, features: Optional[Tensor] = None, innovations: Optional[Tensor] = None,
              slip: Optional[Tensor] = None) -> Tensor:
        """Uniform weighting interface: uses ``slip``."""
        return self.forward(slip)  # type: ignore[arg-type]  # the uniform interface: this weighting's argument is given
