"""The controller library's benchmark parts: synthetic problems, one timer, the layer and step timings.

The command that prints them is ``torchmpc bench`` (``trainers.benchmarks``); this module holds
the parts that need only torchmpc, so that the peer comparison (:mod:`torchmpc.benchmarks_peers`,
run in a separate environment) uses the same problem and the same timer:

* the problems of :mod:`torchmpc.testing` (the synthetic banks, the member plant, one step's
  inputs) and :func:`layer_problem`, a batch of random data for :func:`~torchmpc.testing.synthetic_bank`;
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

from .testing import AffinePlant, synthetic_bank, synthetic_controller_inputs, synthetic_model_bank

if TYPE_CHECKING:
    from .controller_base import ControllerConfig
    from .mpc import MultipleModelMPC

__all__ = ["learning_experiment", "layer_problem", "Timing", "time_call", "bench_mpc", "cholesky_floor",
           "bench_controller", "loadavg", "W_Y", "W_U"]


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
