"""Test fixtures of the controller library: small synthetic banks, a plant made of bank members and
one controller step's inputs, shared by the tests, the benchmarks (``torchmpc.benchmarks``) and
the peer comparison (``torchmpc.benchmarks_peers``).

* :func:`synthetic_bank`, a small, self-contained random bank of disturbance-augmented affine
  models with its prediction matrices built by explicit loops (:func:`prediction_matrices`; also
  an independent construction in the tests); problem size by default as reference-data.md
  section 8: 5 augmented states, 2 inputs, 2 outputs, Np = 10, Nu = 3, n = 5 models;
* :func:`synthetic_model_bank`, :class:`AffinePlant`, :func:`synthetic_controller_inputs`: a
  DFIG-sized bank, a plant made of its members, and one controller step's inputs.
"""
from __future__ import annotations

from types import SimpleNamespace
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from .bank import ModelBank
    from .controller import ADMMPC
    from .controller_base import ControllerConfig

__all__ = ["synthetic_bank", "prediction_matrices", "synthetic_model_bank", "AffinePlant",
           "synthetic_controller_inputs"]


def prediction_matrices(F: np.ndarray, G: np.ndarray, E: np.ndarray, f: np.ndarray, H: np.ndarray, g: np.ndarray,
                        Np: int, Nu: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Prediction matrices of one affine model by explicit summation (independent of ``bank.py``).

    Model: ``x+ = F x + G u + E h_x + f``, ``y = H x + g + h_y``; outputs stacked p = 1..Np;
    ``u(k+i) = u_prev + sum_{l <= min(i, Nu-1)} du_l``.

    Returns
    -------
    Phi (Np*ny, nxa), Theta (Np*ny, Nu*nu), Lam (Np*ny, nu), Psi (Np*ny, nxa), c (Np*ny,)
    """
    nxa, nu = G.shape
    ny = H.shape[0]
    Fp = [np.linalg.matrix_power(F, i) for i in range(Np + 1)]
    Phi = np.zeros((Np * ny, nxa))
    Theta = np.zeros((Np * ny, Nu * nu))
    Lam = np.zeros((Np * ny, nu))
    Psi = np.zeros((Np * ny, nxa))
    c = np.zeros(Np * ny)
    for p in range(1, Np + 1):
        rows = slice((p - 1) * ny, p * ny)
        Phi[rows] = H @ Fp[p]
        S = sum(Fp[i] for i in range(p))          # sum_{i<p} F^i
        Lam[rows] = H @ S @ G
        Psi[rows] = H @ S
        c[rows] = H @ S @ f + g
        for l in range(Nu):
            # du_l acts on u(k+i) for i >= l; x(k+p) gets F^(p-1-i) G u(k+i)
            acc = sum((Fp[p - 1 - i] for i in range(l, p)), np.zeros((nxa, nxa)))
            Theta[rows, l * nu:(l + 1) * nu] = H @ acc @ G
    return Phi, Theta, Lam, Psi, c


def synthetic_bank(n: int = 5, nx: int = 3, nd: int = 2, nu: int = 2, ny: int = 2, Np: int = 10,
                   Nu: int = 3, dt: float = 0.02, seed: int = 0, spread: float = 0.3) -> SimpleNamespace:
    """A random, stable, disturbance-augmented bank of ``n`` affine models with a common sign pattern.

    The models are ``A_j = A0 + spread * s_j * dA`` (``s_j`` evenly spaced in [-1, 1]) discretised
    by Euler with ``dt``; ``nd`` output-disturbance integrator states augment each model
    (``nxa = nx + nd``; ``H = [C, I_nd-ish]``). Returns a namespace following the bank contract:
    ``F, G, E, f, H, g, Phi, Theta, Lam, Psi, c, Np, Nu, dt, slips`` (``slips`` = the ``s_j``).
    """
    rng = np.random.default_rng(seed)
    nxa = nx + nd
    A0 = -np.eye(nx) * 2.0 + 0.5 * rng.standard_normal((nx, nx))
    A0 -= np.eye(nx) * max(0.0, np.linalg.eigvals(A0).real.max() + 1.0)
    dA = rng.standard_normal((nx, nx))
    dA /= np.abs(np.linalg.eigvals(dA)).max()
    B0 = rng.standard_normal((nx, nu)) + 2.0 * np.eye(nx, nu)
    C0 = rng.standard_normal((ny, nx)) + 2.0 * np.eye(ny, nx)
    s = np.linspace(-1.0, 1.0, n)
    out: dict[str, list] = {k: [] for k in ("F", "G", "E", "f", "H", "g", "Phi", "Theta", "Lam", "Psi", "c")}
    for j in range(n):
        A = A0 + spread * s[j] * dA
        F = np.zeros((nxa, nxa))
        F[:nx, :nx] = np.eye(nx) + dt * A
        F[nx:, nx:] = np.eye(nd)
        G = np.zeros((nxa, nu))
        G[:nx] = dt * B0 * (1.0 + 0.2 * spread * s[j])
        E = np.zeros((nxa, nx))
        E[:nx] = dt * np.eye(nx)
        f = np.zeros(nxa)
        f[:nx] = dt * 0.1 * s[j] * np.ones(nx)
        H = np.zeros((ny, nxa))
        H[:, :nx] = C0
        H[:, nx:] = np.eye(ny, nd)
        g = 0.05 * s[j] * np.ones(ny)
        mats = prediction_matrices(F, G, E, f, H, g, Np, Nu)
        for k, v in zip(("F", "G", "E", "f", "H", "g"), (F, G, E, f, H, g)):
            out[k].append(v)
        for k, v in zip(("Phi", "Theta", "Lam", "Psi", "c"), mats):
            out[k].append(v)
    ns = {k: torch.tensor(np.stack(v), dtype=torch.float64) for k, v in out.items()}
    return SimpleNamespace(**ns, Np=Np, Nu=Nu, dt=dt, slips=torch.tensor(s), n=n, nx=nx, nxa=nxa,
                           nu=nu, ny=ny)


def synthetic_model_bank(n: int = 5, dt: float = 0.01, Np: int = 10, Nu: int = 3, seed: int = 0,
                         slips: Sequence[float] = (0.2, 0.1, 0.01, -0.1, -0.2)) -> tuple[ModelBank, list]:
    """A :class:`torchmpc.bank.ModelBank` of ``n`` random DFIG-sized interaction models.

    nx = 3, nu = 2, ny = 2, ni = 2, one torque disturbance and one output disturbance on output 2
    (nxa = 5). Member j has ``A1 = A0 + 3 s_j dA`` (s_j its slip label), slip-dependent operating
    points and random (small) coupling blocks ``A2, C2, M_ii``. Returns ``(bank, models)``.
    """
    from .bank import DisturbanceModel, ModelBank
    from .interaction import InteractionModel

    rng = np.random.default_rng(seed)
    nx, nu, ny, ni = 3, 2, 2, 2
    A0 = np.array([[-2.0, 0.5, 0.3], [0.4, -5.0, 1.0], [-0.3, -1.0, -4.0]])
    dA = rng.standard_normal((nx, nx))
    B0 = np.array([[0.2, 0.1], [2.0, 0.3], [-0.4, 1.5]])
    C0 = np.array([[0.5, 1.2, 0.2], [0.1, -0.3, 1.1]])
    A2 = 0.2 * rng.standard_normal((nx, ni))
    C2 = 0.1 * rng.standard_normal((ny, ni))
    Mii = 0.2 * rng.standard_normal((ni, nx))
    models = []
    for s in slips[:n]:
        models.append(InteractionModel.from_blocks(
            A0 + 3.0 * s * dA - A2 @ Mii, A2, B0 * (1 + s), C0 - C2 @ Mii, C2, Mii,
            x_op=np.array([1 - s, 0.8 + 0.5 * s, 0.3 - s]), u_op=np.array([0.1 * s, 0.05 - 0.1 * s]),
            y_op=np.array([0.5 - s, 0.1 + 0.2 * s]), i_op=np.array([0.6 - s, -0.2 + 0.3 * s]),
            Bd=np.array([[1.0], [0.0], [0.0]])))
    bank = ModelBank.from_continuous(models, dt, Np, Nu, slips=list(slips[:n]),
                                     disturbance=DisturbanceModel(torque=True, output=(1,)))
    return bank, models


class AffinePlant:
    """A synthetic plant made of the bank members' discrete models blended with weights ``v``.

    ``x+ = F_v x + G_v u + E_v A2_v delta + f_v``, ``y = H_v x + g_v + C2_v delta`` with
    ``(.)_v = sum_j v_j (.)_j`` (``v`` one-hot: the plant *is* bank member j), a constant torque
    disturbance ``d0`` in the disturbance state, and a stator-current measurement
    ``i_T = i_op_v + M_ii,v (x - x_op_v) + delta(t)`` with ``delta`` a small sinusoid (the other
    machines' contribution, so the coupling terms are non-zero). Batched over ``B`` copies.
    """

    def __init__(self, bank, v, batch: int = 1, d0: float = 0.02, delta_amp: float = 0.01, x0=None):
        v = torch.as_tensor(v, dtype=bank.dtype)
        mix = lambda a: torch.einsum("j,j...->...", v, a)  # noqa: E731
        self.F, self.G, self.E, self.f, self.H, self.g = (mix(getattr(bank, k)) for k in ("F", "G", "E", "f", "H", "g"))
        self.A2, self.C2, self.M, self.i_op, self.x_op = (mix(getattr(bank, k)) for k in ("A2", "C2", "M_ii", "i_op", "x_op"))
        self.slip = float(v @ bank.slips)
        self.nx, self.dt, self.B, self.amp = bank.nx, bank.dt, batch, delta_amp
        x = torch.zeros(batch, bank.nxa, dtype=bank.dtype)
        x[:, :bank.nx] = self.x_op
        x[:, bank.nx] = d0
        self.x = x if x0 is None else x0.clone()
        self.t = 0

    def _delta(self):
        t = self.t * self.dt
        return self.amp * torch.tensor([[torch.sin(torch.tensor(3.0 * t)), torch.cos(torch.tensor(2.0 * t))]],
                                       dtype=self.x.dtype).expand(self.B, 2)

    def measure(self) -> tuple[Tensor, Tensor, Tensor]:
        """``(y, i_T, slip)`` at the current step."""
        d = self._delta()
        y = self.x @ self.H.T + self.g + d @ self.C2.T
        i_T = self.i_op + (self.x[:, :self.nx] - self.x_op) @ self.M.T + d
        return y, i_T, torch.full((self.B,), self.slip, dtype=self.x.dtype)

    def step(self, u: Tensor) -> None:
        """Advance one sampling period with input ``u`` (B, nu)."""
        d = self._delta()
        self.x = self.x @ self.F.T + u @ self.G.T + (d @ self.A2.T) @ self.E.T + self.f
        self.t += 1


def synthetic_controller_inputs(N: int, config: Optional[ControllerConfig] = None, bank: Optional[ModelBank] = None
                                ) -> tuple[ADMMPC, AffinePlant, dict[str, Tensor]]:
    """An :class:`~torchmpc.controller.ADMMPC` for ``N`` turbines on :func:`synthetic_model_bank`
    (or on ``bank``), a member plant, and one step's inputs (for benchmarks)."""
    from .controller import ADMMPC, ControllerConfig

    if bank is None:
        bank, _ = synthetic_model_bank()
    ctrl = ADMMPC(bank, batch=N, config=config or ControllerConfig())
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=N)
    y, i_T, slip = plant.measure()
    r = y + 0.05
    return ctrl, plant, dict(y=y, i_T=i_T, r=r, slip=slip)
