"""torchmpc's MPC layer against mpc.pytorch and cvxpylayers on the identical problem.

Run in a separate environment (mpc.pytorch needs numpy < 2, so it stays out of the package's own
dependencies)::

    python3 -m venv .venv-peers && . .venv-peers/bin/activate
    pip install torch==2.13.0 && pip install -e ".[peers]"
    python -m torchmpc.benchmarks_peers

The problem is :func:`torchmpc.benchmarks.synthetic_bank` (n = 5 models, 5 augmented states,
2 inputs, 2 outputs, Np = 10, Nu = 3), with random weights, state estimates, previous input,
coupling terms and references. It is given to each tool in that tool's own form, so that all
three solve the *same* optimisation problem:

* **torchmpc**: :class:`torchmpc.mpc.MultipleModelMPC` (weighted average of the models'
  predictions, Eq. 29-31, one Cholesky solve).
* **mpc.pytorch** (``mpc.MPC``, LQR on linear dynamics): the weighted average of n models'
  predictions is exactly the output of one linear system whose state stacks every model's state
  and the previous input, ``z = [x_1, ..., x_n, u_prev]`` (n*nxa + nu = 27 states), with the
  move ``du`` as control; ``z(t+1) = Fz z(t) + Gz(t) du(t) + fz``, ``ybar = Hbar z + gbar``,
  ``Hbar = [w_1 H_1, ..., w_n H_n, 0]``. The control horizon Nu < Np is imposed by a
  time-varying input matrix that is zero for t >= Nu (those moves then cost W_u and are zero).
  The horizon is T = Np + 1 (state z(0) is fixed and not costed).
* **cvxpylayers** (Clarabel through diffcp): the condensed least-squares problem
  ``min ||sqrt(Wy)(Theta_bar dU - (R - Yfree_bar))||^2 + ||sqrt(Wu) dU||^2`` with
  ``Theta_bar`` and the residual as parameters (DPP); Theta_bar and Yfree_bar are formed in torch
  from the weights so gradients reach the weights.

It prints median wall times (one thread, float64) for forward and forward+backward (gradient
of a fixed linear function of dU with respect to the weights), at batch 1, 64 and 1024, and the
largest differences of each peer's dU and weight gradient from torchmpc's.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from .benchmarks import synthetic_bank
from .mpc import MultipleModelMPC


def _median_s(fn, min_reps: int = 5, budget_s: float = 2.0, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    ts: list[float] = []
    start = time.perf_counter()
    while len(ts) < min_reps or (time.perf_counter() - start < budget_s and len(ts) < 500):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def problem(B: int, seed: int = 0):
    """Random data of a batch of B problems on the synthetic bank (h terms included)."""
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


W_Y = (1.0, 1.0)
W_U = (0.1, 0.1)


# --------------------------------------------------------------------------- torchmpc
def torchmpc_solver(bank):
    mpc = MultipleModelMPC.from_bank(bank, W_y=list(W_Y), W_u=list(W_U))

    def solve(d, w):
        return mpc(w, d["x"], d["u_prev"], d["h_x"], d["h_y"], d["r"]).dU

    return solve


# --------------------------------------------------------------------------- mpc.pytorch
def mpcpytorch_solver(bank):
    from mpc import mpc as mpc_mod
    from mpc.mpc import LinDx, QuadCost

    n, nxa, nu, ny, Np, Nu = bank.n, bank.nxa, bank.nu, bank.ny, bank.Np, bank.Nu
    nz = n * nxa + nu
    T = Np + 1
    Fblk = torch.block_diag(*bank.F)                          # (n nxa, n nxa)
    Gst = torch.cat(list(bank.G), 0)                          # (n nxa, nu)
    Wy = torch.diag(torch.tensor(W_Y, dtype=torch.float64))
    Wu = torch.diag(torch.tensor(W_U, dtype=torch.float64))

    def solve(d, w):
        B = w.shape[0]
        # dynamics z+ = Fz z + Gz(t) du + fz
        Fz = torch.zeros(nz, nz, dtype=torch.float64)
        Fz[: n * nxa, : n * nxa] = Fblk
        Fz[: n * nxa, n * nxa:] = Gst
        Fz[n * nxa:, n * nxa:] = torch.eye(nu, dtype=torch.float64)
        Gz = torch.cat((Gst, torch.eye(nu, dtype=torch.float64)), 0)
        F = torch.zeros(T - 1, B, nz, nz + nu, dtype=torch.float64)
        F[:, :, :, :nz] = Fz
        F[:Nu, :, :, nz:] = Gz
        Ehx = torch.einsum("nak,bnk->bna", bank.E, d["h_x"]) + bank.f      # (B, n, nxa)
        fz = torch.cat((Ehx.reshape(B, n * nxa), torch.zeros(B, nu, dtype=torch.float64)), 1)
        f = fz.unsqueeze(0).expand(T - 1, B, nz)
        # cost on ybar = Hbar z + gbar, Hbar = [w_j H_j ..., 0]
        Hbar = torch.cat(((w[:, :, None, None] * bank.H).permute(0, 2, 1, 3).reshape(B, ny, n * nxa),
                          torch.zeros(B, ny, nu, dtype=torch.float64)), 2)
        gbar = torch.einsum("bn,bny->by", w, bank.g + d["h_y"])
        C = torch.zeros(T, B, nz + nu, nz + nu, dtype=torch.float64)
        c = torch.zeros(T, B, nz + nu, dtype=torch.float64)
        HWH = 2 * Hbar.transpose(1, 2) @ Wy @ Hbar
        C[1:, :, :nz, :nz] = HWH
        C[:, :, nz:, nz:] = 2 * Wu
        res = (gbar.unsqueeze(0) - d["r"].transpose(0, 1))                 # (Np, B, ny)
        c[1:, :, :nz] = 2 * torch.einsum("byz,tby->tbz", Wy @ Hbar, res)
        z0 = torch.cat((d["x"].reshape(B, n * nxa), d["u_prev"]), 1)
        ctrl = mpc_mod.MPC(nz, nu, T, lqr_iter=1, exit_unconverged=False, detach_unconverged=False,
                           verbose=-1, n_batch=B,
                           backprop=True)
        _, u_opt, _ = ctrl(z0, QuadCost(C, c), LinDx(F, f))
        return u_opt[:Nu].transpose(0, 1)                                   # (B, Nu, nu)

    return solve


# --------------------------------------------------------------------------- cvxpylayers
def cvxpylayers_solver(bank):
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    P, m = bank.Np * bank.ny, bank.Nu * bank.nu
    dU = cp.Variable(m)
    A = cp.Parameter((P, m))
    b = cp.Parameter(P)
    sWu = np.sqrt(np.tile(W_U, bank.Nu))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ dU - b) + cp.sum_squares(cp.multiply(sWu, dU))))
    layer = CvxpyLayer(prob, parameters=[A, b], variables=[dU])
    mpc = MultipleModelMPC.from_bank(bank, W_y=list(W_Y), W_u=list(W_U))
    sWy = torch.tensor(np.sqrt(np.tile(W_Y, bank.Np)), dtype=torch.float64)

    def solve(d, w):
        B = w.shape[0]
        Yf = mpc.free_response(d["x"], d["u_prev"], d["h_x"], d["h_y"])      # (B, n, P)
        yf = torch.einsum("bn,bnp->bp", w, Yf)
        Th = torch.einsum("bn,npm->bpm", w, bank.Theta)
        R = d["r"].reshape(B, P)
        (sol,) = layer(sWy[None, :, None] * Th, sWy * (R - yf))
        return sol.view(B, bank.Nu, bank.nu)

    return solve


def run(batches=(1, 64, 1024), budget_s: float = 2.0, skip_cvx_above: int = 1024):
    torch.set_num_threads(1)
    rows = []
    for B in batches:
        bank, d = problem(B)
        solvers = {"torchmpc": torchmpc_solver(bank), "mpc.pytorch": mpcpytorch_solver(bank)}
        if B <= skip_cvx_above:
            solvers["cvxpylayers"] = cvxpylayers_solver(bank)
        ref_dU = ref_grad = None
        for name, solve in solvers.items():
            def fwd():
                with torch.no_grad():
                    return solve(d, d["w"])

            wg = d["w"].clone().requires_grad_(True)

            def fwdbwd():
                dU = solve(d, wg)
                (dU * d["probe"]).sum().backward()
                return dU

            wg.grad = None
            dU = fwdbwd().detach()
            grad = wg.grad.clone()
            if name == "torchmpc":
                ref_dU, ref_grad = dU, grad
                err_u = err_g = 0.0
            else:
                err_u = (dU - ref_dU).abs().max().item()
                err_g = (grad - ref_grad).abs().max().item()
            tf = _median_s(fwd, budget_s=budget_s)
            tb = _median_s(lambda: (setattr(wg, "grad", None), fwdbwd()), budget_s=budget_s)
            rows.append((name, B, tf, tb, err_u, err_g))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=2.0, help="seconds of repeats per timing (default 2)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    a = ap.parse_args(argv)
    import mpc as mpc_pkg  # noqa: F401  (fail early with a clear message if missing)

    print(f"torch {torch.__version__}, numpy {np.__version__}, one thread, float64; "
          "n=5 models, 5 augmented states, 2 inputs, 2 outputs, Np=10, Nu=3; median wall time")
    print("| tool | batch | fwd total | fwd per problem | fwd+bwd total | fwd+bwd per problem | "
          "max abs dU diff vs torchmpc | max abs grad diff |")
    print("|---|---|---|---|---|---|---|---|")
    base = {}
    for name, B, tf, tb, eu, eg in run(tuple(a.batches), a.budget):
        if name == "torchmpc":
            base[B] = (tf, tb)
        ratio = "" if name == "torchmpc" else f" ({tf / base[B][0]:.0f}x / {tb / base[B][1]:.0f}x)"
        print(f"| {name}{ratio} | {B} | {tf * 1e3:.3f} ms | {tf / B * 1e6:.2f} us | {tb * 1e3:.3f} ms | "
              f"{tb / B * 1e6:.2f} us | {eu:.1e} | {eg:.1e} |")


if __name__ == "__main__":
    main()
