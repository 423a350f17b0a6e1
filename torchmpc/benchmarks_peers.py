"""torchmpc's MPC layer against mpc.pytorch (and cvxpylayers where installed) on the identical problem.

The peer part of ``torchmpc bench`` (section ``layer``): mpc.pytorch needs numpy < 2, so it stays
out of the package's own dependencies and runs in a separate environment, given to the command
by ``--peer-python``::

    python3 -m venv .venv-peers
    .venv-peers/bin/pip install torch==2.13.0 'numpy<2' mpc==0.0.6     # or: -e ".[peers]"
    torchmpc bench --only layer --peer-python .venv-peers/bin/python

The command runs this module there (``python -m torchmpc.benchmarks_peers``, which prints JSON, with the
source folder on ``PYTHONPATH``) and prints its rows; :func:`run` returns them.

The problem is :func:`torchmpc.benchmarks.layer_problem` on
:func:`torchmpc.testing.synthetic_bank` (n = 5 models, 5 augmented states, 2 inputs,
2 outputs, Np = 10, Nu = 3), with random weights, state estimates, previous input, coupling
terms and references. It is given to each tool in that tool's own form, so that all solve the
*same* optimisation problem:

* **torchmpc**: :class:`torchmpc.mpc.MultipleModelMPC` (weighted average of the models'
  predictions, Eq. 29-31, one Cholesky solve).
* **mpc.pytorch** (``mpc.MPC``, LQR on linear dynamics): the weighted average of n models'
  predictions is exactly the output of one linear system whose state stacks every model's state
  and the previous input, ``z = [x_1, ..., x_n, u_prev]`` (n*nxa + nu = 27 states), with the
  move ``du`` as control; ``z(t+1) = Fz z(t) + Gz(t) du(t) + fz``, ``ybar = Hbar z + gbar``,
  ``Hbar = [w_1 H_1, ..., w_n H_n, 0]``. The control horizon Nu < Np is imposed by a
  time-varying input matrix that is zero for t >= Nu (those moves then cost W_u and are zero).
  The horizon is T = Np + 1 (state z(0) is fixed and not costed).
* **cvxpylayers** (Clarabel through diffcp), only where it is installed: the condensed
  least-squares problem ``min ||sqrt(Wy)(Theta_bar dU - (R - Yfree_bar))||^2 + ||sqrt(Wu) dU||^2``
  with ``Theta_bar`` and the residual as parameters (DPP); Theta_bar and Yfree_bar are formed in
  torch from the weights so gradients reach the weights.

Each row has the median wall times (one thread, float64, :func:`torchmpc.benchmarks.time_call`)
of forward and forward+backward (gradient of a fixed linear function of dU with respect to the
weights) and the largest differences of the peer's dU and weight gradient from torchmpc's.
"""
from __future__ import annotations

import argparse
import json
from types import SimpleNamespace
from typing import Any, Callable, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .benchmarks import W_U, W_Y, layer_mpc, layer_problem, time_call

#: ``solve(data, w) -> dU``: one tool's MPC layer on a batch of problems
Solver = Callable[[dict, Tensor], Tensor]

__all__ = ["torchmpc_solver", "mpcpytorch_solver", "cvxpylayers_solver", "run", "main"]


# --------------------------------------------------------------------------- torchmpc
def torchmpc_solver(bank: SimpleNamespace) -> Solver:
    """``solve(data, w) -> dU`` by :class:`torchmpc.mpc.MultipleModelMPC`."""
    mpc = layer_mpc(bank)

    def solve(d, w):
        return mpc(w, d["x"], d["u_prev"], d["h_x"], d["h_y"], d["r"]).dU

    return solve


# --------------------------------------------------------------------------- mpc.pytorch
def mpcpytorch_solver(bank: SimpleNamespace) -> Solver:
    """``solve(data, w) -> dU`` by mpc.pytorch's ``mpc.MPC`` on the stacked system (module docstring)."""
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
def cvxpylayers_solver(bank: SimpleNamespace) -> Solver:
    """``solve(data, w) -> dU`` by a cvxpylayers ``CvxpyLayer`` of the condensed problem (module docstring)."""
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    P, m = bank.Np * bank.ny, bank.Nu * bank.nu
    dU = cp.Variable(m)
    A = cp.Parameter((P, m))
    b = cp.Parameter(P)
    sWu = np.sqrt(np.tile(W_U, bank.Nu))
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ dU - b) + cp.sum_squares(cp.multiply(sWu, dU))))
    layer = CvxpyLayer(prob, parameters=[A, b], variables=[dU])
    mpc = layer_mpc(bank)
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


def _available(module: str) -> str | None:
    """None if ``module`` imports, else the reason it does not."""
    try:
        __import__(module)
    except ImportError as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def run(batches: Sequence[int] = (1, 64, 1024), reps: int = 20, budget_s: float = 2.0) -> dict[str, Any]:
    """The rows of the comparison: dicts with ``tool, batch, fwd_us, fwd_min_us, fwdbwd_us,
    fwdbwd_min_us, du_diff, grad_diff`` (microseconds per call of the whole batch; differences
    against torchmpc's, 0 for torchmpc), and ``skipped``: ``{tool: reason}`` for peers that are
    not installed."""
    torch.set_num_threads(1)
    makers = {"torchmpc": torchmpc_solver, "mpc.pytorch": mpcpytorch_solver, "cvxpylayers": cvxpylayers_solver}
    skipped = {name: why for name, why in (("mpc.pytorch", _available("mpc")),
                                           ("cvxpylayers", _available("cvxpylayers"))) if why}
    rows = []
    for B in batches:
        bank, d = layer_problem(B)
        ref_dU = ref_grad = None
        for name, make in makers.items():
            if name in skipped:
                continue
            solve = make(bank)

            def fwd():
                with torch.no_grad():
                    return solve(d, d["w"])

            wg = d["w"].clone().requires_grad_(True)

            def fwdbwd():
                wg.grad = None
                dU = solve(d, wg)
                (dU * d["probe"]).sum().backward()
                return dU

            dU = fwdbwd().detach()
            grad = wg.grad.clone()  # type: ignore[union-attr]  # set by backward()
            if name == "torchmpc":
                ref_dU, ref_grad = dU, grad
            tf = time_call(fwd, reps, warmup=2, budget_s=budget_s)
            tb = time_call(fwdbwd, reps, warmup=2, budget_s=budget_s)
            rows.append(dict(tool=name, batch=B, fwd_us=tf.median_us, fwd_min_us=tf.min_us,
                             fwdbwd_us=tb.median_us, fwdbwd_min_us=tb.min_us,
                             du_diff=float((dU - ref_dU).abs().max()),  # torchmpc's row comes first
                             grad_diff=float((grad - ref_grad).abs().max())))  # type: ignore[operator]
    return {"rows": rows, "skipped": skipped, "torch": torch.__version__, "numpy": np.__version__}


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Worker entry of ``torchmpc bench``: print :func:`run`'s result as one JSON document."""
    ap = argparse.ArgumentParser(prog="python -m torchmpc.benchmarks_peers", description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--reps", type=int, default=20, help="least number of repeats per timing (default 20)")
    ap.add_argument("--budget", type=float, default=2.0, help="seconds of repeats per timing (default 2)")
    a = ap.parse_args(argv)
    print(json.dumps(run(tuple(a.batches), a.reps, a.budget)))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
