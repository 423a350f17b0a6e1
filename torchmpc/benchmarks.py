"""The controller library's benchmark parts: synthetic problems, one timer, the layer and step timings.

The command that prints them is ``torchmpc bench`` (``trainers.benchmarks``); this module holds
the parts that need only torchmpc, so that the peer comparison (:mod:`torchmpc.benchmarks_peers`,
run in a separate environment) uses the same problem and the same timer:

* :func:`synthetic_bank`, a small, self-contained random bank of disturbance-augmented affine
  models with its prediction matrices built by explicit loops (also an independent construction
  in the tests); problem size by default as reference-data.md section 8: 5 augmented states,
  2 inputs, 2 outputs, Np = 10, Nu = 3, n = 5 models; :func:`layer_problem`, a batch of random
  data for it;
* :func:`synthetic_model_bank`, :class:`AffinePlant`, :func:`synthetic_controller_inputs`: a
  DFIG-sized bank, a plant made of its members, and one controller step's inputs;
* :func:`time_call`, the one timer (median and minimum of repeats);
* :func:`bench_mpc`, :func:`cholesky_floor`, :func:`bench_controller`: the timings;
* :func:`learning_experiment`: frozen against learned weights on the synthetic plant.

Timings assume one torch thread (the caller sets ``torch.set_num_threads(1)``), float64.
"""
from __future__ import annotations

import os
import statistics
import time
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

if TYPE_CHECKING:
    from .bank import ModelBank
    from .controller import ADMMPC
    from .controller_base import ControllerConfig
    from .mpc import MultipleModelMPC

__all__ = ["synthetic_bank", "prediction_matrices", "synthetic_model_bank", "AffinePlant",
           "synthetic_controller_inputs", "learning_experiment", "layer_problem", "Timing", "time_call",
           "bench_mpc", "cholesky_floor", "bench_controller", "loadavg", "W_Y", "W_U"]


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


def learning_experiment(path: str, eta: float, steps: int = 600, true: int = 0, alpha: float = 0.5,
                        seed: int = 0) -> tuple[Any, Any, Any, Any]:
    """Online learning on :func:`synthetic_model_bank` with the plant = member ``true``.

    Square-wave references (period 50 steps, amplitude 0.1 pu on both outputs). Runs the same
    closed loop with frozen and with learned weights and returns
    ``(E_frozen, E_learned, w_start, w_end)``: mean ``E(k) = 1/2||y(k) - ybar(k|k-1)||^2`` over the
    second half, and the learned run's first and last weights.
    """
    from .controller import ADMMPC, ControllerConfig

    bank, _ = synthetic_model_bank()
    out = []
    for learn in (False, True):
        ctrl = ADMMPC(bank, batch=1, config=ControllerConfig(path=path, eta=eta, alpha=alpha, seed=seed))
        plant = AffinePlant(bank, np.eye(bank.n)[true], batch=1)
        E, W, prev = [], [], None
        for k in range(steps):
            y, i_T, slip = plant.measure()
            ph = (k // 25) % 2
            r = torch.tensor([[0.5 + 0.1 * ph, 0.1 + 0.1 * (1 - ph)]], dtype=torch.float64)
            res = ctrl.step(y, i_T, r, slip=slip, learn=learn)
            if prev is not None:
                E.append(0.5 * float(((y - prev) ** 2).sum()))
            prev = res.y_pred
            W.append(res.weights[0])
            plant.step(res.u)
        out.append((float(np.mean(E[len(E) // 2:])), W[0], W[-1]))
    return out[0][0], out[1][0], out[1][1], out[1][2]


# --------------------------------------------------------------------------- timing
class Timing(NamedTuple):
    """Wall time of one call, microseconds: the median and the minimum of ``reps`` repeats."""

    median_us: float
    min_us: float
    reps: int


def time_call(fn: Callable[[], object], reps: int = 200, *, warmup: int = 20,
              budget_s: float | None = None) -> Timing:
    """Time ``fn()``: ``warmup`` untimed calls, then ``reps`` timed ones (with ``budget_s``: at
    least ``reps``, and more while the budget lasts, at most 100 times ``reps``)."""
    if reps < 1:
        raise ValueError(f"reps must be a positive number of repeats, got {reps!r}")
    for _ in range(warmup):
        fn()
    clock = time.perf_counter
    ts: list[float] = []
    start = clock()
    while len(ts) < reps or (budget_s is not None and clock() - start < budget_s and len(ts) < 100 * reps):
        t0 = clock()
        fn()
        ts.append(clock() - t0)
    return Timing(statistics.median(ts) * 1e6, min(ts) * 1e6, len(ts))


def loadavg() -> str:
    """The 1, 5 and 15 minute load averages as text ("n/a" where the platform has none)."""
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except (OSError, AttributeError):   # not available on this platform
        return "n/a"


# --------------------------------------------------------------------------- the MPC layer
W_Y = (1.0, 1.0)
W_U = (0.1, 0.1)
BOUND = 1.5


def layer_problem(B: int, seed: int = 0) -> tuple[SimpleNamespace, dict[str, Tensor]]:
    """``(bank, data)``: :func:`synthetic_bank` and a batch of ``B`` random problems on it.

    ``data``: weights ``w`` (B, n) (softmax of normal draws), state estimates ``x`` (B, n, nxa),
    previous input ``u_prev`` (B, nu), coupling terms ``h_x`` (B, n, nx), ``h_y`` (B, n, ny),
    references ``r`` (B, Np, ny), and ``probe`` (B, Nu, nu), a fixed linear function of dU for
    gradients.
    """
    bank = synthetic_bank()
    g = torch.Generator().manual_seed(seed + B)
    f64 = torch.float64
    data = dict(
        w=torch.softmax(torch.randn(B, bank.n, generator=g, dtype=f64), 1),
        x=torch.randn(B, bank.n, bank.nxa, generator=g, dtype=f64),
        u_prev=torch.randn(B, bank.nu, generator=g, dtype=f64),
        h_x=0.1 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=f64),
        h_y=0.1 * torch.randn(B, bank.n, bank.ny, generator=g, dtype=f64),
        r=torch.randn(B, bank.Np, bank.ny, generator=g, dtype=f64),
        probe=torch.randn(B, bank.Nu, bank.nu, generator=g, dtype=f64),
    )
    return bank, data


def layer_mpc(bank: SimpleNamespace, bounded: bool = False) -> MultipleModelMPC:
    """The :class:`~torchmpc.mpc.MultipleModelMPC` of the benchmarks on ``bank`` (weights
    :data:`W_Y`, :data:`W_U`; ``bounded``: every cumulative input within +-:data:`BOUND`)."""
    from .mpc import MultipleModelMPC

    if bounded:
        return MultipleModelMPC.from_bank(bank, W_y=list(W_Y), W_u=list(W_U), u_min=[-BOUND] * bank.nu,
                                          u_max=[BOUND] * bank.nu)
    return MultipleModelMPC.from_bank(bank, W_y=list(W_Y), W_u=list(W_U))


def bench_mpc(batches: Sequence[int] = (1, 64, 1024), reps: int = 200, bounded: bool = False) -> list[tuple]:
    """Forward and forward+backward of the MPC layer per batch size.

    Returns rows ``(B, forward Timing, fwd+bwd Timing, fraction of problems with an active bound
    or None)``; the backward is the gradient of ``sum(u) + sum(y_bar)`` with respect to the weights.
    """
    rows = []
    for B in batches:
        bank, d = layer_problem(B)
        mpc = layer_mpc(bank, bounded)
        args = (d["x"], d["u_prev"], d["h_x"], d["h_y"], d["r"])
        n_rep = max(20, reps // max(1, B // 64))

        def fwd():
            with torch.no_grad():
                mpc(d["w"], *args)

        wg = d["w"].clone().requires_grad_(True)

        def fwdbwd():
            res = mpc(wg, *args)
            (res.u.sum() + res.y_bar.sum()).backward()

        tf = time_call(fwd, n_rep)
        tb = time_call(fwdbwd, n_rep)
        frac = None
        if bounded:
            with torch.no_grad():
                frac = float((mpc(d["w"], *args).active != 0).flatten(1).any(1).double().mean())
        rows.append((B, tf, tb, frac))
    return rows


def cholesky_floor(reps: int = 2000) -> tuple[Timing, float]:
    """The bare kernel floor of one unconstrained layer solve at batch 1, in numpy.

    The problem of :func:`layer_problem` (B = 1) condensed to its normal equations,
    ``K dU = b`` with ``K = Theta_bar' Wy Theta_bar + Wu`` (m x m, m = Nu*nu = 6) and
    ``b = Theta_bar' Wy (R - Yfree_bar)``, ``Theta_bar = sum_j w_j Theta_j``, on numpy arrays:
    the time of LAPACK's Cholesky factorisation and solve alone (``dpotrf`` + ``dpotrs`` through
    ``scipy.linalg.lapack``, the least Python around the kernel; ``np.linalg.cholesky`` and
    ``np.linalg.solve`` cost several times more in wrapper checks); forming ``K`` and ``b`` is not
    timed.

    Returns ``(Timing, max |dU_floor - dU_layer|)``: the second number shows it is the layer's
    problem (the layer's unconstrained dU from :func:`layer_mpc`).
    """
    bank, d = layer_problem(1)
    mpc = layer_mpc(bank)
    with torch.no_grad():
        res = mpc(d["w"], d["x"], d["u_prev"], d["h_x"], d["h_y"], d["r"])
        yf = torch.einsum("bn,bnp->bp", d["w"], mpc.free_response(d["x"], d["u_prev"], d["h_x"], d["h_y"]))
    w = d["w"][0].numpy()
    Th = np.einsum("n,npm->pm", w, bank.Theta.numpy())
    wy = np.tile(W_Y, bank.Np)
    K = Th.T @ (wy[:, None] * Th) + np.diag(np.tile(W_U, bank.Nu))
    b = Th.T @ (wy * (d["r"][0].reshape(-1).numpy() - yf[0].numpy()))

    from scipy.linalg import lapack

    def solve():
        c, _ = lapack.dpotrf(K, lower=1)
        return lapack.dpotrs(c, b, lower=1)[0]

    err = float(np.abs(solve() - res.dU[0].reshape(-1).numpy()).max())
    return time_call(solve, reps), err


# --------------------------------------------------------------------------- the controller step
def bench_controller(turbines: Sequence[int] = (1, 10, 100), reps: int = 200,
                     config: Optional[ControllerConfig] = None) -> list[tuple]:
    """The controller step on :func:`synthetic_model_bank` per number of turbines ``N`` (one
    batched controller), called two ways: ``ADMMPC.step`` (input checks, online update, Kalman
    bank, network, MPC) and the trainer adapter's calls ``learn_guarded`` + ``step_trusted`` (the
    same update and step without the input checks).

    ``config``: the :class:`~torchmpc.controller.ControllerConfig` (default: its defaults).
    Returns rows ``(N, Timing of step, Timing of the trusted calls)``.
    """
    import math

    bank, _ = synthetic_model_bank()
    rows = []
    for N in turbines:
        ctrl, _, inp = synthetic_controller_inputs(N, config, bank=bank)
        y, i_T, slip = inp["y"], inp["i_T"], inp["slip"]
        R = inp["r"].unsqueeze(1).expand(N, ctrl.Np, ctrl.ny)

        def step():
            ctrl.step(y, i_T, inp["r"], slip=slip)

        def trusted():
            ctrl.learn_guarded(y, math.inf)
            ctrl.step_trusted(y, i_T, R, slip)

        n = max(20, reps // max(1, N // 20))
        rows.append((N, time_call(step, n), time_call(trusted, n)))
    return rows
