"""Model bank: discretised, disturbance-augmented affine models and their prediction matrices
(paper Sec. 3.2.1-3.2.2, Eq. 24-27, Appendix B).

Continuous model of bank member ``j`` (absolute / affine coordinates, Eq. 22 around the member's
own operating point ``(x_op, u_op, y_op, I_T0)``)::

    dx/dt = A (x - x_op) + B (u - u_op) + h_x + Bd d
    y     = y_op + C (x - x_op) + h_y (+ d_y)

``h_x, h_y`` are the coupling terms of Eq. 23 (computed by the caller from local signals;
:meth:`ModelBank.coupling`). ``d`` is the wind (mechanical-torque) disturbance of Eq. 25, ``d_y``
optional output disturbances.

Disturbance model (Eq. 25-26; the paper leaves F_d, G_d, H_d open)
-------------------------------------------------------------------
Default: one *integrating* (random-walk) state per column of the plant's ``Bd`` (the torque
disturbance entering the speed row): ``d_{k+1} = d_k + n_k``, i.e. ``F_d = I``, ``G_d = I``,
``H_d = I``. Reason: the effective wind torque is slow and non-zero-mean; a random walk is the
least-assumption model that makes the steady-state Kalman filter remove any constant torque
offset, and with it the MPC tracks P without offset as long as the torque is the only
unmodelled cause. Option (``DisturbanceModel(output=(...))``): integrating output disturbances
``d_y`` on selected outputs, for offset-free tracking against model mismatch between bank
slips. The number of integrating states must not exceed the number of outputs (otherwise they
are not detectable and no Kalman filter can estimate them); e.g. for the DFIG (ny = 2)
``DisturbanceModel(torque=True, output=(1,))`` (torque + a Q output disturbance) is the
offset-free choice. Detectability of every member is checked at construction.

Discretisation: zero-order hold on ``u``, ``h_x`` and the affine constant over one step ``dt``,
exactly, by one matrix exponential of the augmented generator (Van Loan)::

    expm(dt * [[Ac, Bc, Ec, ac], [0, 0, 0, 0]]) = [[F, G, E, f], [0, I]]

with ``Ac = [[A, Bd, 0], [0, 0, 0], [0, 0, 0]]`` over the augmented state ``xa = [x; d; d_y]``,
``Bc = [B; 0]``, ``Ec = [I_nx; 0]``, ``ac = [-(A x_op + B u_op); 0]``. This gives Eq. 27::

    xa_{k+1} = F xa_k + G u_k + E h_x,k + f,        y_k = H xa_k + g + h_y,k

with ``H = [C, 0, S_y]`` (``S_y`` selects the outputs carrying ``d_y``) and ``g = y_op - C x_op``.
``E`` has zero rows for the disturbance states. Output convention: ``y_k`` is the output at the
same instant as ``xa_k`` (no feed-through of ``u``; the paper's Eq. 24 writes
``Y_{k+1} = H X_{k+1} + h_y,k+1``, the same thing).

Prediction matrices (Appendix B), precomputed once, outputs stacked ``p = 1..Np``::

    Y = Phi xa_k + Gam U + Psi (E h_x + f) + (1 kron g) + (1 kron h_y)
    U = (1 kron I) u_{k-1} + Se dU      (moves dU_0..dU_{Nu-1}, zero beyond Nu)
    Y = Phi xa_k + Lam u_{k-1} + Theta dU + Psi (E h_x) + c + (1 kron h_y)

``Phi`` block p = H F^p, ``Gam`` block (p, q) = H F^(p-1-q) G (q < p), ``Psi`` block
p = H sum_{q<p} F^q, ``Theta = Gam Se``, ``Lam = Gam (1 kron I)``, ``c = Psi f + 1 kron g``.
The coupling terms are held constant over the horizon (their future values are unknown to a
decentralised controller; the paper's ``S_hx`` sequence reduces to this). The multiple-model MPC
averages these per-model *predictions* (Eq. 29), not the matrices' underlying models.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from typing import NamedTuple, Optional, Sequence

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from .errors import ModelBankError, ShapeError
from .interaction import InteractionModel, coupling_terms
from .stability import DEFAULT_STABILITY_MARGIN, undetectable_modes

__all__ = ["DEFAULT_SLIPS", "DisturbanceModel", "ModelBank", "ModelBankWarning", "StatePrediction", "discretise"]

#: Bank slips of the paper (Sec. 4.1); here they are only labels of the members.
DEFAULT_SLIPS = (0.2, 0.1, 0.01, -0.1, -0.2)


class ModelBankWarning(UserWarning):
    """A bank member is suspicious (e.g. unstable after discretisation) but usable."""


@dataclass(frozen=True)
class DisturbanceModel:
    """Which integrating disturbance states augment each bank member (Eq. 25-26).

    Attributes
    ----------
    torque : bool
        Add one integrating (random-walk) state per column of the model's ``Bd`` (the mechanical
        torque disturbance, pu, entering the speed row). Default True.
    output : tuple of int
        Indices of outputs that get an additional integrating output disturbance (pu of the
        output). Default none.
    """

    torque: bool = True
    output: tuple = ()


def discretise(A: np.ndarray, B: np.ndarray, E: np.ndarray, a: np.ndarray, dt: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``dx/dt = A x + B u + E h + a`` over ``dt`` seconds.

    One matrix exponential of the block generator ``[[A, B, E, a], [0, 0, 0, 0]] * dt``
    (Van Loan); returns numpy ``(F, G, Eh, f)`` with ``x+ = F x + G u + Eh h + f``.
    """
    A = np.asarray(A, float)
    nx = A.shape[0]
    cols = [np.asarray(B, float), np.asarray(E, float), np.asarray(a, float).reshape(nx, 1)]
    m = sum(c.shape[1] for c in cols)
    big = np.zeros((nx + m, nx + m))
    big[:nx, :nx] = A
    big[:nx, nx:] = np.hstack(cols)
    ex = scipy.linalg.expm(big * dt)
    F = ex[:nx, :nx]
    j = nx
    out = []
    for c in cols:
        out.append(ex[:nx, j:j + c.shape[1]])
        j += c.shape[1]
    return F, out[0], out[1], out[2][:, 0]


def _cum_move_matrix(Np: int, Nu: int, nu: int) -> np.ndarray:
    """``Se`` (Np*nu, Nu*nu): block (q, r) = I if r <= min(q, Nu-1) else 0."""
    Se = np.zeros((Np * nu, Nu * nu))
    eye = np.eye(nu)
    for q in range(Np):
        for r in range(min(q, Nu - 1) + 1):
            Se[q * nu:(q + 1) * nu, r * nu:(r + 1) * nu] = eye
    return Se


def _prediction_matrices(F, G, H, f, g, Np: int):
    """Per-model Phi, Gam, Psi (numpy, float64) by powers of F."""
    nxa = F.shape[0]
    ny, nu = H.shape[0], G.shape[1]
    Phi = np.zeros((Np * ny, nxa))
    Gam = np.zeros((Np * ny, Np * nu))
    Psi = np.zeros((Np * ny, nxa))
    # HFk[k] = H F^k, k = 0..Np
    HFk = [H]
    for _ in range(Np):
        HFk.append(HFk[-1] @ F)
    HFkG = [m @ G for m in HFk]
    S = np.zeros((ny, nxa))
    for p in range(1, Np + 1):
        rows = slice((p - 1) * ny, p * ny)
        Phi[rows] = HFk[p]
        S = S + HFk[p - 1]
        Psi[rows] = S
        for q in range(p):
            Gam[rows, q * nu:(q + 1) * nu] = HFkG[p - 1 - q]
    return Phi, Gam, Psi


class StatePrediction(NamedTuple):
    """Prediction matrices of selected (augmented) states over the horizon, one block per member.

    The state analogue of the output prediction of Appendix B (``ModelBank.state_prediction``):
    with the selector ``S`` (ns, nxa) in place of ``H`` and no output offset,

        Xs_j = Phi_j x_j + Lam_j u_prev + Theta_j dU + Psi_j (E_j h_x,j) + c_j,

    ``Xs_j = [S x_j(k+1|k); ...; S x_j(k+Np|k)]`` (``Np*ns`` rows, state index inner).

    Attributes
    ----------
    Phi : Tensor (n, Np*ns, nxa)
        Block p: ``S F^p``.
    Theta : Tensor (n, Np*ns, Nu*nu)
        ``Gam_s Se`` with ``Gam_s`` block (p, q) = ``S F^(p-1-q) G`` (q < p).
    Lam : Tensor (n, Np*ns, nu)
        ``Gam_s (1 kron I)`` (holding ``u_prev``).
    Psi : Tensor (n, Np*ns, nxa)
        Block p: ``S sum_{q<p} F^q`` (response to a constant additive state term).
    c : Tensor (n, Np*ns)
        ``Psi f`` (the affine term of the discrete model; a state has no output offset).
    states : tuple of int
        The selected augmented-state indices (rows of ``S``).
    """

    Phi: Tensor
    Theta: Tensor
    Lam: Tensor
    Psi: Tensor
    c: Tensor
    states: tuple


_TENSORS = ("F", "G", "E", "f", "H", "g", "Bd", "slips", "x_op", "u_op", "y_op", "i_op",
            "A2", "C2", "M_ii", "Ac", "Cc", "Phi", "Gam", "Theta", "Lam", "Psi", "c", "Se")


@dataclass(frozen=True, eq=False)
class ModelBank:
    """A bank of ``n`` discretised, disturbance-augmented affine models (Eq. 24-27, App. B).

    Build it with :meth:`from_continuous`. All tensors share one dtype (float64 by default) and
    have the number of models ``n`` as leading dimension. ``nxa = nx + nd`` is the augmented
    state size (machine states first, then torque-disturbance states, then output-disturbance
    states).

    Attributes
    ----------
    F : Tensor (n, nxa, nxa)
    G : Tensor (n, nxa, nu)
    E : Tensor (n, nxa, nx)
        Maps the machine-sized ``h_x`` into the augmented state (zero disturbance rows).
    f : Tensor (n, nxa)
        Affine term of the discrete model.
    H : Tensor (n, ny, nxa)
    g : Tensor (n, ny)
        Output offset ``y_op - C x_op``.
    Bd : Tensor (n, nx, nw)
        Continuous torque-disturbance input matrix of each member (``nw = 0`` if none).
    dt : float
        Sampling period, seconds.
    Np, Nu : int
        Prediction and control horizons (steps).
    slips : Tensor (n,)
        Labels of the members (rotor slip of the operating point).
    x_op, u_op, y_op, i_op : Tensor (n, nx), (n, nu), (n, ny), (n, ni)
        Operating points.
    A2, C2, M_ii : Tensor (n, nx, ni), (n, ny, ni), (n, ni, nx)
        Interaction blocks, so ``h`` can be computed per model (:meth:`coupling`).
    Ac, Cc : Tensor (n, nx, nx), (n, ny, nx)
        Continuous ``A_ii``, ``C_ii`` of Eq. 22 (for reference and sign checks).
    Phi : Tensor (n, Np*ny, nxa)
    Gam : Tensor (n, Np*ny, Np*nu)
    Theta : Tensor (n, Np*ny, Nu*nu)
    Lam : Tensor (n, Np*ny, nu)
    Psi : Tensor (n, Np*ny, nxa)
    c : Tensor (n, Np*ny)
    Se : Tensor (Np*nu, Nu*nu)
        Cumulative move matrix.
    disturbance : DisturbanceModel
    """

    F: Tensor
    G: Tensor
    E: Tensor
    f: Tensor
    H: Tensor
    g: Tensor
    Bd: Tensor
    dt: float
    Np: int
    Nu: int
    slips: Tensor
    x_op: Tensor
    u_op: Tensor
    y_op: Tensor
    i_op: Tensor
    A2: Tensor
    C2: Tensor
    M_ii: Tensor
    Ac: Tensor
    Cc: Tensor
    Phi: Tensor
    Gam: Tensor
    Theta: Tensor
    Lam: Tensor
    Psi: Tensor
    c: Tensor
    Se: Tensor
    disturbance: DisturbanceModel = DisturbanceModel()

    # ------------------------------------------------------------------ sizes
    @property
    def n(self) -> int:
        """Number of models."""
        return self.F.shape[0]

    @property
    def nxa(self) -> int:
        """Augmented state size."""
        return self.F.shape[1]

    @property
    def nx(self) -> int:
        """Machine state size."""
        return self.E.shape[2]

    @property
    def nd(self) -> int:
        """Number of disturbance states (``nxa - nx``)."""
        return self.nxa - self.nx

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.G.shape[2]

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.H.shape[1]

    @property
    def ni(self) -> int:
        """Number of stator-current components."""
        return self.A2.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        """dtype of every tensor."""
        return self.F.dtype

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_continuous(cls, models: Sequence[InteractionModel], dt: float, Np: int, Nu: int, *,
                        slips: Optional[Sequence[float]] = None,
                        disturbance: DisturbanceModel = DisturbanceModel(),
                        unstable: str = "warn", max_exponent_norm: float = 1e3,
                        stability_tol: float = DEFAULT_STABILITY_MARGIN,
                        dtype: torch.dtype = torch.float64) -> "ModelBank":
        """Discretise and augment each member and precompute its prediction matrices.

        Parameters
        ----------
        models : sequence of InteractionModel
            One per operating point (all with the same nx, nu, ny, ni and Bd width).
        dt : float
            Sampling period, seconds (> 0).
        Np, Nu : int
            Prediction and control horizons, ``1 <= Nu <= Np``.
        slips : sequence of float, optional
            Member labels; defaults to :data:`DEFAULT_SLIPS` when there are five members.
        disturbance : DisturbanceModel
            Augmentation (module docstring).
        unstable : {"warn", "error", "ignore"}
            What to do when the machine part of ``F`` has spectral radius > 1 (the integrating
            disturbance states are marginal by design and are not counted).
        max_exponent_norm : float
            Largest admitted 1-norm of the exponentiated generator ``dt * [[Ac, Bc, Ec, ac]]``;
            beyond it ``dt`` is far outside the model's time scales and the exponential (and the
            powers F^p) are ill-conditioned -> :class:`ModelBankError`.
        stability_tol : float
            A member is unstable when the spectral radius of the machine part of ``F`` exceeds
            ``1 + stability_tol``; the same tolerance is the margin of the detectability test
            (every mode with ``|lambda| > 1 - stability_tol`` must be observable,
            :func:`torchmpc.stability.undetectable_modes`). Default
            :data:`torchmpc.stability.DEFAULT_STABILITY_MARGIN`: a marginal mode (an integrator)
            is computed within rounding of 1, far inside it, and is not reported as unstable.
        dtype : torch.dtype
            dtype of the stored tensors (computation is float64 numpy).

        Raises
        ------
        ShapeError
            Members of different sizes, wrong number of slips, bad output indices.
        ModelBankError
            Bad horizons or dt, nonfinite or ill-conditioned discretisation, undetectable
            augmented pair, unstable member with ``unstable="error"``.
        """
        from .errors import UnknownOptionError

        models = list(models)
        if not models:
            raise ModelBankError("a model bank needs at least one model, got none")
        for k, m in enumerate(models):
            if not isinstance(m, InteractionModel):
                raise ModelBankError(f"models[{k}]: expected an InteractionModel, got {type(m).__name__}")
        if unstable not in ("warn", "error", "ignore"):
            raise UnknownOptionError(f"unstable: expected 'warn', 'error' or 'ignore', got {unstable!r}")
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ModelBankError(f"dt: expected a positive finite number of seconds, got {dt!r}")
        if not (int(Np) == Np and int(Nu) == Nu and 1 <= Nu <= Np):
            raise ModelBankError(f"horizons: expected integers 1 <= Nu <= Np, got Np={Np!r}, Nu={Nu!r}")
        Np, Nu, dt = int(Np), int(Nu), float(dt)
        n = len(models)
        m0 = models[0]
        nx, nu, ny, ni = m0.nx, m0.nu, m0.ny, m0.ni
        nw0 = 0 if m0.Bd is None else m0.Bd.shape[1]
        for k, m in enumerate(models):
            got = (m.nx, m.nu, m.ny, m.ni)
            if got != (nx, nu, ny, ni):
                raise ShapeError(f"models[{k}]: expected sizes (nx, nu, ny, ni) = {(nx, nu, ny, ni)} "
                                 f"like models[0], got {got}")
            nw = 0 if m.Bd is None else m.Bd.shape[1]
            if disturbance.torque and nw != nw0:
                raise ShapeError(f"models[{k}].Bd: expected {nw0} columns like models[0], got {nw}")
        if slips is None:
            if n != len(DEFAULT_SLIPS):
                raise ShapeError(f"slips: no default for {n} models (the paper's default has "
                                 f"{len(DEFAULT_SLIPS)}); pass slips of length {n}")
            slips = DEFAULT_SLIPS
        slips = [float(s) for s in slips]
        if len(slips) != n:
            raise ShapeError(f"slips: expected {n} labels, got {len(slips)}")
        out_idx = tuple(int(i) for i in disturbance.output)
        if len(set(out_idx)) != len(out_idx) or any(i < 0 or i >= ny for i in out_idx):
            raise ShapeError(f"disturbance.output: expected distinct output indices in [0, {ny}), got {out_idx}")
        if disturbance.torque and nw0 == 0:
            raise ModelBankError("disturbance.torque=True but the models carry no disturbance input "
                                 "matrix Bd; pass Bd to InteractionModel.from_blocks or use "
                                 "DisturbanceModel(torque=False)")
        nwt = nw0 if disturbance.torque else 0
        ndy = len(out_idx)
        nd = nwt + ndy
        nxa = nx + nd

        Fs, Gs, Es, fs, Hs, gs = [], [], [], [], [], []
        Phis, Gams, Psis = [], [], []
        for k, m in enumerate(models):
            A = m.A.double().numpy()
            B = m.B.double().numpy()
            C = m.C.double().numpy()
            x_op = m.x_op.double().numpy()
            u_op = m.u_op.double().numpy()
            y_op = m.y_op.double().numpy()
            Aa = np.zeros((nxa, nxa))
            Aa[:nx, :nx] = A
            if nwt:
                Aa[:nx, nx:nx + nwt] = m.Bd.double().numpy()  # type: ignore[union-attr]  # nwt > 0: Bd given
            Ba = np.zeros((nxa, nu))
            Ba[:nx] = B
            Ea = np.zeros((nxa, nx))
            Ea[:nx] = np.eye(nx)
            aa = np.zeros(nxa)
            aa[:nx] = -(A @ x_op + B @ u_op)
            gen_norm = dt * np.linalg.norm(np.hstack([Aa, Ba, Ea, aa[:, None]]), 1)
            if not np.isfinite(gen_norm) or gen_norm > max_exponent_norm:
                raise ModelBankError(
                    f"model {k} (slip {slips[k]}): ||dt*[A B E a]||_1 = {gen_norm:.3g} exceeds "
                    f"max_exponent_norm={max_exponent_norm:.3g}; the sampling period is far "
                    f"outside the model's time scales (ill-conditioned discretisation)")
            F, G, Eh, f = discretise(Aa, Ba, Ea, aa, dt)
            Ha = np.zeros((ny, nxa))
            Ha[:, :nx] = C
            for r, i in enumerate(out_idx):
                Ha[i, nx + nwt + r] = 1.0
            g = y_op - C @ x_op
            for name, arr in (("F", F), ("G", G), ("E", Eh), ("f", f)):
                if not np.all(np.isfinite(arr)):
                    raise ModelBankError(f"model {k} (slip {slips[k]}): discrete {name} is not finite")
            rho = float(np.max(np.abs(np.linalg.eigvals(F[:nx, :nx]))))
            if rho > 1.0 + stability_tol and unstable != "ignore":
                msg = (f"model {k} (slip {slips[k]}): unstable after discretisation, spectral "
                       f"radius of the machine part of F = {rho:.6g} > 1")
                if unstable == "error":
                    raise ModelBankError(msg)
                warnings.warn(msg, ModelBankWarning, stacklevel=2)
            bad = undetectable_modes(F, Ha, stability_tol)
            if bad:
                raise ModelBankError(
                    f"model {k} (slip {slips[k]}): augmented pair (F, H) is not detectable "
                    f"(unobservable modes {bad}); use at most ny={ny} integrating disturbances and "
                    f"make sure each one reaches the outputs")
            Phi, Gam, Psi = _prediction_matrices(F, G, Ha, f, g, Np)
            for name, arr in (("Phi", Phi), ("Gam", Gam), ("Psi", Psi)):
                if not np.all(np.isfinite(arr)):
                    raise ModelBankError(f"model {k} (slip {slips[k]}): prediction matrix {name} "
                                         f"overflows over Np={Np} steps")
            Fs.append(F); Gs.append(G); Es.append(Eh); fs.append(f); Hs.append(Ha); gs.append(g)
            Phis.append(Phi); Gams.append(Gam); Psis.append(Psi)

        Se = _cum_move_matrix(Np, Nu, nu)
        one = np.kron(np.ones((Np, 1)), np.eye(nu))
        Gam = np.stack(Gams)
        Psi = np.stack(Psis)
        c = np.einsum("nrx,nx->nr", Psi, np.stack(fs)) + np.tile(np.stack(gs), (1, Np))

        def T(a):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

        def stack(attr):
            return torch.stack([getattr(m, attr).to(dtype) for m in models])

        Bd = (torch.stack([m.Bd.to(dtype) for m in models]) if nwt  # type: ignore[union-attr]  # nwt > 0: Bd given
              else torch.zeros(n, nx, 0, dtype=dtype))
        return cls(F=T(np.stack(Fs)), G=T(np.stack(Gs)), E=T(np.stack(Es)), f=T(np.stack(fs)),
                   H=T(np.stack(Hs)), g=T(np.stack(gs)), Bd=Bd, dt=dt, Np=Np, Nu=Nu,
                   slips=T(slips), x_op=stack("x_op"), u_op=stack("u_op"), y_op=stack("y_op"),
                   i_op=stack("i_op"), A2=stack("A2"), C2=stack("C2"), M_ii=stack("M_ii"),
                   Ac=torch.stack([m.A.to(dtype) for m in models]),
                   Cc=torch.stack([m.C.to(dtype) for m in models]),
                   Phi=T(np.stack(Phis)), Gam=T(Gam), Theta=T(Gam @ Se), Lam=T(Gam @ one),
                   Psi=T(Psi), c=T(c), Se=T(Se), disturbance=disturbance)

    def to(self, dtype: torch.dtype) -> "ModelBank":
        """A copy with every tensor cast to ``dtype`` (e.g. ``torch.float32``)."""
        return replace(self, **{k: getattr(self, k).to(dtype) for k in _TENSORS})

    # ------------------------------------------------------------------ helpers
    def _check(self, name: str, t: Tensor, tail: tuple) -> Tensor:
        if not isinstance(t, Tensor):
            raise ShapeError(f"{name}: expected a tensor of shape (batch, {', '.join(map(str, tail))}), "
                             f"got {type(t).__name__}")
        if t.dim() != len(tail) + 1 or tuple(t.shape[1:]) != tuple(tail):
            raise ShapeError(f"{name}: expected shape (batch, {', '.join(map(str, tail))}), got {tuple(t.shape)}")
        return t

    def initial_state(self, batch: int = 1) -> Tensor:
        """Augmented state at each member's operating point with zero disturbances, (batch, n, nxa)."""
        xa = torch.zeros(batch, self.n, self.nxa, dtype=self.dtype)
        xa[:, :, :self.nx] = self.x_op
        return xa

    def coupling(self, i_meas: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
        """Coupling terms of Eq. 23 for every member, from local signals.

        Parameters
        ----------
        i_meas : Tensor (batch, ni)
            Measured stator current (absolute, [q, d]); model j uses ``i_meas - i_op[j]``.
        x : Tensor (batch, n, nxa) or (batch, n, nx)
            Each member's (estimated) state, absolute; model j uses ``x[:, j, :nx] - x_op[j]``.

        Returns
        -------
        h_x : Tensor (batch, n, nx)
        h_y : Tensor (batch, n, ny)
        """
        self._check("i_meas", i_meas, (self.ni,))
        if x.dim() != 3 or x.shape[1] != self.n or x.shape[2] not in (self.nx, self.nxa):
            raise ShapeError(f"x: expected shape (batch, {self.n}, {self.nxa}) or (batch, {self.n}, {self.nx}), "
                             f"got {tuple(x.shape)}")
        dI = i_meas.unsqueeze(1) - self.i_op
        dx = x[..., :self.nx] - self.x_op
        return coupling_terms(self.A2, self.C2, self.M_ii, dI, dx)

    def _h(self, h_x, h_y, batch):
        if h_x is None:
            h_x = torch.zeros(batch, self.n, self.nx, dtype=self.dtype)
        if h_y is None:
            h_y = torch.zeros(batch, self.n, self.ny, dtype=self.dtype)
        self._check("h_x", h_x, (self.n, self.nx))
        self._check("h_y", h_y, (self.n, self.ny))
        return h_x, h_y

    def step(self, x: Tensor, u: Tensor, h_x: Optional[Tensor] = None) -> Tensor:
        """One step of Eq. 27 for every member: ``F x + G u + E h_x + f``.

        ``x`` (batch, n, nxa), ``u`` (batch, nu), ``h_x`` (batch, n, nx) -> (batch, n, nxa).
        """
        self._check("x", x, (self.n, self.nxa))
        self._check("u", u, (self.nu,))
        h_x, _ = self._h(h_x, None, x.shape[0])
        return (torch.einsum("nab,Bnb->Bna", self.F, x) + torch.einsum("nau,Bu->Bna", self.G, u)
                + torch.einsum("nax,Bnx->Bna", self.E, h_x) + self.f)

    def output(self, x: Tensor, h_y: Optional[Tensor] = None) -> Tensor:
        """Output of Eq. 27 for every member: ``H x + g + h_y``, (batch, n, ny)."""
        self._check("x", x, (self.n, self.nxa))
        _, h_y = self._h(None, h_y, x.shape[0])
        return torch.einsum("nya,Bna->Bny", self.H, x) + self.g + h_y

    def gain(self, kind: str = "one_step") -> Tensor:
        """Input-output gain of every member, ``(n, ny, nu)``, e.g. for the sign matrix of Eq. 36.

        Parameters
        ----------
        kind : {"one_step", "dc"}
            ``"one_step"``: ``dy_{k+1}/du_k = H G`` (the first block of ``Gam``). ``"dc"``: the
            steady-state gain of the machine part with the disturbance states held,
            ``H_x (I - F_x)^-1 G_x`` (equal to ``-C A^-1 B`` of the continuous member).

        Raises
        ------
        UnknownOptionError
            Unknown ``kind``.
        ModelBankError
            ``"dc"`` for a member with an eigenvalue of ``F_x`` at 1 (no finite DC gain).
        """
        from .errors import UnknownOptionError

        if kind == "one_step":
            return self.H @ self.G
        if kind == "dc":
            nx = self.nx
            Fx = self.F[:, :nx, :nx].double()
            I = torch.eye(nx, dtype=torch.float64)
            cond = torch.linalg.cond(I - Fx)
            if not torch.isfinite(cond).all() or (cond > 1e12).any():
                raise ModelBankError(f"dc gain: I - F_x is singular for some member (cond {cond.tolist()})")
            X = torch.linalg.solve(I - Fx, self.G[:, :nx].double())
            return (self.H[:, :, :nx].double() @ X).to(self.dtype)
        raise UnknownOptionError(f"kind: expected 'one_step' or 'dc', got {kind!r}")

    def predict_stack(self, x: Tensor, u_prev: Tensor, dU: Tensor, h_x: Optional[Tensor] = None,
                      h_y: Optional[Tensor] = None) -> Tensor:
        """Every member's stacked prediction ``Y_j`` over ``p = 1..Np`` (Appendix B).

        ``Y_j = Phi_j x_j + Lam_j u_prev + Theta_j dU + Psi_j (E_j h_x,j) + c_j + 1 kron h_y,j``.

        Parameters
        ----------
        x : Tensor (batch, n, nxa)
            Each member's augmented state at time k (its Kalman estimate).
        u_prev : Tensor (batch, nu)
            Input applied at k-1.
        dU : Tensor (batch, Nu*nu)
            Moves ``[dU_0, ..., dU_{Nu-1}]``.
        h_x, h_y : Tensor (batch, n, nx), (batch, n, ny), optional
            Coupling terms held over the horizon (zero if omitted).

        Returns
        -------
        Tensor (batch, n, Np*ny)
            Row block p-1 is ``y_{k+p}``.
        """
        self._check("x", x, (self.n, self.nxa))
        self._check("u_prev", u_prev, (self.nu,))
        self._check("dU", dU, (self.Nu * self.nu,))
        h_x, h_y = self._h(h_x, h_y, x.shape[0])
        Eh = torch.einsum("nax,Bnx->Bna", self.E, h_x)
        return (torch.einsum("nra,Bna->Bnr", self.Phi, x) + torch.einsum("nru,Bu->Bnr", self.Lam, u_prev)
                + torch.einsum("nrm,Bm->Bnr", self.Theta, dU) + torch.einsum("nra,Bna->Bnr", self.Psi, Eh)
                + self.c + h_y.repeat(1, 1, self.Np))

    def state_prediction(self, states: Sequence[int]) -> StatePrediction:
        """Prediction matrices of the augmented states ``states`` over ``p = 1..Np`` (Appendix B).

        The same construction as the output prediction (:func:`_prediction_matrices`) with the
        selector ``S = I[states]`` (ns, nxa) in place of ``H`` and zero output offset, so that
        ``S x_j(k+p|k) = S F^p x_j + sum_{q<p} S F^q (G u_{k+p-1-q} + E h_x,j + f)``; the input
        sequence is ``u_{k+i} = u_prev + sum_{r <= min(i, Nu-1)} dU_r`` (moves after ``Nu`` zero).
        Used by the state-regulator term of :class:`torchmpc.mpc.MultipleModelMPC` (Eq. 38).

        Parameters
        ----------
        states : sequence of int
            Distinct indices into the augmented state ``xa = [x; d; d_y]`` (``0 <= i < nxa``;
            machine states are ``0 .. nx-1``, in the order of the models' ``x_op``).

        Returns
        -------
        StatePrediction

        Raises
        ------
        ShapeError
            Empty, repeated or out-of-range indices.
        """
        try:
            idx = tuple(int(i) for i in states)
        except (TypeError, ValueError):
            raise ShapeError(f"states: expected a sequence of int state indices, got {states!r}") from None
        if not idx or len(set(idx)) != len(idx) or any(i < 0 or i >= self.nxa for i in idx):
            raise ShapeError(f"states: expected distinct indices in [0, nxa={self.nxa}), got {tuple(states)!r}")
        nxa, ns, nu, Np = self.nxa, len(idx), self.nu, int(self.Np)
        S = np.zeros((ns, nxa))
        S[np.arange(ns), idx] = 1.0
        Se = self.Se.double().numpy()
        one = np.kron(np.ones((Np, 1)), np.eye(nu))
        Phis, Gams, Psis = [], [], []
        for j in range(self.n):
            F, G = self.F[j].double().numpy(), self.G[j].double().numpy()
            Phi, Gam, Psi = _prediction_matrices(F, G, S, None, None, Np)
            Phis.append(Phi); Gams.append(Gam); Psis.append(Psi)
        Gam, Psi = np.stack(Gams), np.stack(Psis)
        c = np.einsum("nrx,nx->nr", Psi, self.f.double().numpy())

        def T(a):
            return torch.as_tensor(np.ascontiguousarray(a), dtype=self.dtype)

        return StatePrediction(Phi=T(np.stack(Phis)), Theta=T(Gam @ Se), Lam=T(Gam @ one), Psi=T(Psi), c=T(c),
                               states=idx)

    def rollout_states(self, x: Tensor, U: Tensor, h_x: Optional[Tensor] = None) -> Tensor:
        """Step-by-step simulation of Eq. 27 returning the augmented states ``x_{k+1}..x_{k+T}``,
        (batch, n, T, nxa) (reference for :meth:`state_prediction`)."""
        if U.dim() != 3 or U.shape[2] != self.nu:
            raise ShapeError(f"U: expected shape (batch, T, {self.nu}), got {tuple(U.shape)}")
        h_x, _ = self._h(h_x, None, x.shape[0])
        xs = []
        for t in range(U.shape[1]):
            x = self.step(x, U[:, t], h_x)
            xs.append(x)
        return torch.stack(xs, dim=2)

    def rollout(self, x: Tensor, U: Tensor, h_x: Optional[Tensor] = None, h_y: Optional[Tensor] = None) -> Tensor:
        """Step-by-step simulation of Eq. 27 (reference for :meth:`predict_stack`).

        ``x`` (batch, n, nxa) at time k, ``U`` (batch, T, nu) the inputs u_k..u_{k+T-1},
        ``h_x``/``h_y`` held constant. Returns the outputs y_{k+1}..y_{k+T}, (batch, n, T, ny).
        """
        if U.dim() != 3 or U.shape[2] != self.nu:
            raise ShapeError(f"U: expected shape (batch, T, {self.nu}), got {tuple(U.shape)}")
        h_x, h_y = self._h(h_x, h_y, x.shape[0])
        ys = []
        for t in range(U.shape[1]):
            x = self.step(x, U[:, t], h_x)
            ys.append(self.output(x, h_y))
        return torch.stack(ys, dim=2)
