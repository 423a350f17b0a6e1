"""Speed benchmarks of the MPC layer and the online controller (``python -m torchmpc.benchmarks``).

Also provides :func:`synthetic_bank`, a small, self-contained random bank of disturbance-augmented
affine models with its prediction matrices built by explicit loops (used by the benchmarks and as
an independent construction in the tests). Problem size by default as reference-data.md section 8:
5 augmented states, 2 inputs, 2 outputs, Np = 10, Nu = 3, n = 5 models.

All timings are medians of repeated calls on one thread (``torch.set_num_threads(1)``), float64.
"""
from __future__ import annotations

import argparse
import statistics
import time
from types import SimpleNamespace

import numpy as np
import torch

__all__ = ["synthetic_bank", "prediction_matrices", "synthetic_model_bank", "AffinePlant",
           "synthetic_controller_inputs", "learning_experiment", "main"]


def prediction_matrices(F, G, E, f, H, g, Np: int, Nu: int):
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
                   Nu: int = 3, dt: float = 0.02, seed: int = 0, spread: float = 0.3):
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
    out = {k: [] for k in ("F", "G", "E", "f", "H", "g", "Phi", "Theta", "Lam", "Psi", "c")}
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
                         slips=(0.2, 0.1, 0.01, -0.1, -0.2)):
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

    def measure(self):
        """``(y, i_T, slip)`` at the current step."""
        d = self._delta()
        y = self.x @ self.H.T + self.g + d @ self.C2.T
        i_T = self.i_op + (self.x[:, :self.nx] - self.x_op) @ self.M.T + d
        return y, i_T, torch.full((self.B,), self.slip, dtype=self.x.dtype)

    def step(self, u):
        """Advance one sampling period with input ``u`` (B, nu)."""
        d = self._delta()
        self.x = self.x @ self.F.T + u @ self.G.T + (d @ self.A2.T) @ self.E.T + self.f
        self.t += 1


def synthetic_controller_inputs(N: int, config=None):
    """An :class:`~torchmpc.controller.ADMMPC` for ``N`` turbines on :func:`synthetic_model_bank`,
    a member plant, and one step's inputs (for benchmarks)."""
    from .controller import ADMMPC, ControllerConfig

    bank, _ = synthetic_model_bank()
    ctrl = ADMMPC(bank, batch=N, config=config or ControllerConfig())
    plant = AffinePlant(bank, [0, 0, 1.0, 0, 0], batch=N)
    y, i_T, slip = plant.measure()
    r = y + 0.05
    return ctrl, plant, dict(y=y, i_T=i_T, r=r, slip=slip)


def learning_experiment(path: str, eta: float, steps: int = 600, true: int = 0, alpha: float = 0.5,
                        seed: int = 0):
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


def _median_us(fn, reps: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e6


def bench_mpc(batches=(1, 64, 1024), reps: int = 200, bounded: bool = False):
    """Median microseconds of the MPC layer forward and forward+backward per batch size.

    ``bounded=True``: input bounds +-1.5 on every cumulative input (active in a large part of
    these random problems).
    """
    from .mpc import MultipleModelMPC

    bank = synthetic_bank()
    kw = dict(u_min=[-1.5, -1.5], u_max=[1.5, 1.5]) if bounded else {}
    mpc = MultipleModelMPC.from_bank(bank, W_y=[1.0, 1.0], W_u=[0.1, 0.1], **kw)
    rows = []
    for B in batches:
        g = torch.Generator().manual_seed(B)
        w = torch.softmax(torch.randn(B, bank.n, generator=g, dtype=torch.float64), 1)
        x = torch.randn(B, bank.n, bank.nxa, generator=g, dtype=torch.float64)
        up = torch.randn(B, bank.nu, generator=g, dtype=torch.float64)
        hx = 0.1 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=torch.float64)
        hy = 0.1 * torch.randn(B, bank.n, bank.ny, generator=g, dtype=torch.float64)
        r = torch.randn(B, bank.Np, bank.ny, generator=g, dtype=torch.float64)
        r_ = max(20, reps // max(1, B // 64))

        def fwd():
            with torch.no_grad():
                mpc(w, x, up, hx, hy, r)

        wg = w.clone().requires_grad_(True)

        def fwdbwd():
            res = mpc(wg, x, up, hx, hy, r)
            (res.u.sum() + res.y_bar.sum()).backward()

        tf = _median_us(fwd, r_)
        tb = _median_us(fwdbwd, r_)
        frac = None
        if bounded:
            with torch.no_grad():
                frac = float((mpc(w, x, up, hx, hy, r).active != 0).flatten(1).any(1).double().mean())
        rows.append((B, tf, tb, frac))
    return rows


def bench_controller(turbines=(1, 100), reps: int = 200):
    """Median microseconds of one full controller step: ADM-MPC (Kalman bank, network, MPC, online
    update) and BDM-MPC (Kalman bank, Bayesian weights, MPC)."""
    from .controller import BDMMPC

    rows = []
    for N in turbines:
        ctrl, plant_step, inputs = synthetic_controller_inputs(N)
        bdm = BDMMPC(ctrl.bank, batch=N)
        y = inputs["y"]

        def step():
            ctrl.step(y, inputs["i_T"], inputs["r"], slip=inputs["slip"])

        def step_bdm():
            bdm.step(y, inputs["i_T"], inputs["r"])

        n_rep = max(50, reps // max(1, N // 20))
        rows.append((N, _median_us(step, n_rep), _median_us(step_bdm, n_rep)))
    return rows


def bench_controller_bounded(N: int = 1, reps: int = 200, bound: float = 10.0):
    """Median microseconds of ``ADMMPC.step`` with box bounds that do not bind (+-``bound``, the
    common case of the trainer's runs): the fast learning path where the unconstrained solution is
    feasible (``fast_bounded = True``, default) and the autograd path (``False``, the behaviour
    before), and the trainer's hot path (``learn_guarded`` + ``step_trusted``, no input checks)."""
    from .controller import ControllerConfig

    cfg = ControllerConfig(u_min=(-bound, -bound), u_max=(bound, bound))
    out = {}
    for name, fb in (("fast", True), ("autograd", False)):
        ctrl, _, inp = synthetic_controller_inputs(N, cfg)
        ctrl.fast_bounded = fb
        out[name] = _median_us(lambda: ctrl.step(inp["y"], inp["i_T"], inp["r"], slip=inp["slip"]), reps)
    ctrl, _, inp = synthetic_controller_inputs(N, cfg)
    R = inp["r"].unsqueeze(1).expand(N, ctrl.Np, ctrl.ny)

    def trusted():
        ctrl.learn_guarded(inp["y"], 1e3)
        ctrl.step_trusted(inp["y"], inp["i_T"], R, inp["slip"])

    out["trusted"] = _median_us(trusted, reps)
    return out


def main(argv=None) -> None:
    """Print the benchmark table (one thread, float64)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--learning", action="store_true",
                    help="instead of timings, print the online-learning experiment for every gradient path")
    a = ap.parse_args(argv)
    if a.learning:
        print("| path | eta | mean E frozen | mean E learned | weight of the true member start -> end |")
        print("|---|---|---|---|---|")
        for path in ("paper", "paper-literal", "model", "full"):
            for eta in (10.0, 100.0, 1000.0):
                e0, e1, w0, w1 = learning_experiment(path, eta)
                print(f"| {path} | {eta:g} | {e0:.3g} | {e1:.3g} | {float(w0[0]):.2f} -> {float(w1[0]):.2f} |")
        return
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, float64; "
          "5 augmented states, 2 inputs, 2 outputs, Np=10, Nu=3, n=5 models; median of repeats")
    print(f"load average at start (1/5/15 min): {_loadavg()}; batch-1 timings are per-op overhead and "
          "move by tens of percent with the machine's load")
    print("| MPC layer | batch | forward total (us) | per problem (us) | fwd+bwd total (us) | per problem (us) |")
    print("|---|---|---|---|---|---|")
    for B, tf, tb, _ in bench_mpc(reps=a.reps):
        print(f"| unconstrained | {B} | {tf:.1f} | {tf / B:.2f} | {tb:.1f} | {tb / B:.2f} |")
    for B, tf, tb, frac in bench_mpc(batches=(1, 1024), reps=a.reps, bounded=True):
        print(f"| bounded (active in {100 * frac:.0f} % of problems) | {B} | {tf:.1f} | {tf / B:.2f} | {tb:.1f} | {tb / B:.2f} |")
    try:
        rows = bench_controller(reps=a.reps)
    except ImportError as exc:  # controller pieces not available
        print(f"controller benchmark skipped: {exc}")
        return
    print()
    print("| controller step | turbines | total (us) | per turbine (us) |")
    print("|---|---|---|---|")
    for N, t, tb in rows:
        print(f"| ADMMPC.step (Kalman bank, network, MPC, online update) | {N} | {t:.1f} | {t / N:.2f} |")
    for N, t, tb in rows:
        print(f"| BDMMPC.step (Kalman bank, Bayesian weights, MPC) | {N} | {tb:.1f} | {tb / N:.2f} |")
    bb = bench_controller_bounded(reps=a.reps)
    print(f"| ADMMPC.step, box bounds not binding, autograd learning (fast_bounded=False) | 1 | {bb['autograd']:.1f} | |")
    print(f"| ADMMPC.step, box bounds not binding, fast learning (fast_bounded=True) | 1 | {bb['fast']:.1f} | |")
    print(f"| learn_guarded + step_trusted (the trainer adapter's path), bounds not binding | 1 | {bb['trusted']:.1f} | |")
    print(f"load average at end: {_loadavg()}")


def _loadavg() -> str:
    try:
        import os
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except (OSError, AttributeError):   # not available on this platform
        return "n/a"


if __name__ == "__main__":
    main()
