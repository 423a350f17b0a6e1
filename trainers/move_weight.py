"""The move-weight procedure: the MPC's Ps step time constant on one bank member, and the move
weight whose time constant is nearest a target (README "Running experiments")."""
from __future__ import annotations

import math
import warnings

__all__ = ["step_time_constant", "tune_move_weight"]


def step_time_constant(bank, member: int, W_u, *, W_y=(1.0, 1.0), step: float = 0.01, n_steps: int = 300,
                       v_rotor_max: float = 0.5) -> float:
    """63 % rise time (s) of Ps for a 0.01 pu Psref step, MPC on bank member ``member`` alone.

    The plant is the member's own discrete model (``F, G, f, H, g``; its measured current the
    consistent ``I_T = i_op + M_ii (x - x_op)``, so the coupling terms are zero); the controller
    is the same MPC with all its weight on that member (BDM-MPC with the Bayesian update
    replaced by a one-hot weight). Returns ``inf`` if 63 % is not reached in ``n_steps``. Used by
    :func:`tune_move_weight` (README "Running experiments").
    """
    import torch

    from torchmpc.controller import BDMMPC, ControllerConfig

    nu = bank.nu
    cfg = ControllerConfig(W_y=tuple(W_y)[:bank.ny], W_u=tuple(float(w) for w in W_u)[:nu],
                           u_min=tuple([-v_rotor_max] * nu), u_max=tuple([v_rotor_max] * nu))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = BDMMPC(bank, 1, cfg, u0=bank.u_op[member])
    w = torch.zeros(1, bank.n, dtype=bank.dtype)
    w[0, member] = 1.0
    c.weighting.update = lambda e: w
    F, G, H, g, f = (getattr(bank, k)[member] for k in ("F", "G", "H", "g", "f"))
    x = torch.zeros(F.shape[0], dtype=bank.dtype)
    nx = bank.nx
    x[:nx] = bank.x_op[member]
    y0 = H @ x + g
    r = (y0 + torch.tensor([step] + [0.0] * (bank.ny - 1), dtype=bank.dtype)).unsqueeze(0)
    dt = float(bank.dt)
    for k in range(n_steps):
        y = H @ x + g
        iT = (bank.i_op[member] + bank.M_ii[member] @ (x[:nx] - bank.x_op[member])).unsqueeze(0)
        u = c.step(y.unsqueeze(0), iT, r).u[0]
        x = F @ x + G @ u + f
        if float((H @ x + g)[0] - y0[0]) >= (1 - math.exp(-1)) * step:
            return (k + 1) * dt
    return math.inf


def tune_move_weight(bank, member: int, target_tau: float = 0.1,
                     grid=(1e-1, 1.0, 1e1, 1e2, 1e3, 3e3, 1e4, 3e4, 1e5)) -> tuple:
    """The move weight (same on both inputs) whose Ps step time constant is nearest ``target_tau``.

    ``target_tau = 0.1 s`` is the PI's outer power loop, ``P/P* = alpha_o/(s + alpha_o)`` with
    ``alpha_o = 10 rad/s`` (``envs/rsc_pi.py``). Returns ``(W_u, {W_u: tau})``.
    """
    taus = {float(wu): step_time_constant(bank, member, (wu, wu)) for wu in grid}
    best = min(taus, key=lambda wu: abs(math.log(taus[wu] / target_tau)) if math.isfinite(taus[wu]) else math.inf)
    return best, taus
