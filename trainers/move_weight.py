"""The move-weight procedure (``trainers/tuning.md``): the MPC's Ps step rise time on one bank
member, the move weight that gives a target rise time, and the target itself, the PI's outer
power-loop time constant.

Every DFIG controller of the studies is tuned to the same closed-loop speed of the power loop:
the rotor-side PI by its internal-model design (``envs/rsc_pi.py``: ``P/P* = alpha_o/(s +
alpha_o)``, a 63 % rise time ``1/alpha_o``), ADM-MPC and BDM-MPC by the move weight ``W_u``
whose Ps step reaches 63 % in the same time on the bank member nearest the operating slip, at
the control sample the controller runs at (:func:`matched_move_weight`;
``ControllerSettings(W_u="matched")``). The weight is defined per sample: the same ``W_u`` gives
a faster loop at a shorter sample (``tuning.md`` has the numbers), so it is tuned per sample time.
"""
from __future__ import annotations

import functools
import math

__all__ = ["step_time_constant", "tune_move_weight", "pi_power_time_constant", "matched_move_weight"]


def step_time_constant(bank, member: int, W_u, *, W_y=(1.0, 1.0), step: float = 0.01, n_steps: int | None = None,
                       v_rotor_max: float = 0.5, horizon_s: float = 3.0) -> float:
    """63 % rise time (s) of Ps for a ``step`` pu Psref step, the MPC on bank member ``member`` alone.

    The plant is the member's own discrete model (``F, G, f, H, g``; its measured current the
    consistent ``I_T = i_op + M_ii (x - x_op)``, so the coupling terms are zero) with its state
    known; the controller is the bank's multiple-model MPC (``torchmpc.mpc.MultipleModelMPC``,
    the box ``|u| <= v_rotor_max`` of the adapter) with the constant weights
    ``torchmpc.weighting.FixedWeighting`` all on that member: the MPC that ADM-MPC and BDM-MPC
    share, on the model it weighs fully. Returns ``inf`` if 63 % is not reached within
    ``n_steps`` samples (default: ``horizon_s`` of samples).
    """
    import torch

    from torchmpc.mpc import MultipleModelMPC
    from torchmpc.weighting import FixedWeighting

    nu, ny, n, dt = bank.nu, bank.ny, bank.n, float(bank.dt)
    if not 0 <= member < n:
        raise ValueError(f"member: expected an index into the bank's {n} members, got {member!r}")
    W_u = tuple(float(w) for w in W_u)[:nu]
    mpc = MultipleModelMPC.from_bank(bank, W_y=tuple(W_y)[:ny], W_u=W_u,
                                     u_min=(-v_rotor_max,) * nu, u_max=(v_rotor_max,) * nu)
    onehot = [0.0] * n
    onehot[member] = 1.0
    w = FixedWeighting(onehot, dtype=bank.dtype).forward(1)
    F, G, H, g, f = (getattr(bank, k)[member] for k in ("F", "G", "H", "g", "f"))
    X = bank.initial_state(1)                               # (1, n, nxa): every member at its x_op
    hx = torch.zeros(1, n, bank.nx, dtype=bank.dtype)
    hy = torch.zeros(1, n, ny, dtype=bank.dtype)
    x = X[0, member].clone()
    y0 = H @ x + g
    r = (y0 + torch.tensor([step] + [0.0] * (ny - 1), dtype=bank.dtype)).unsqueeze(0)
    u = bank.u_op[member].unsqueeze(0).clone()
    steps = int(round(horizon_s / dt)) if n_steps is None else int(n_steps)
    with torch.no_grad():
        for k in range(steps):
            X[0, member] = x
            u = mpc(w, X, u, hx, hy, r).u
            x = F @ x + G @ u[0] + f
            if float((H @ x + g)[0] - y0[0]) >= (1 - math.exp(-1)) * step:
                return (k + 1) * dt
    return math.inf


def tune_move_weight(bank, member: int, target_tau: float = 0.1, grid=None, *, rel_tol: float = 0.02,
                     start: float = 1.0, max_weight: float = 1e9) -> tuple:
    """The move weight (same on both inputs) whose Ps step rise time is nearest ``target_tau``.

    ``grid`` given: the grid value nearest in ``log(tau/target)``. ``grid=None`` (default): the
    rise time grows monotonically with ``W_u`` (one sample for a deadbeat loop), so the weight is
    bracketed by decades from ``start`` (down to a deadbeat loop, up to ``max_weight``) and
    bisected in ``log W_u`` to ``rel_tol``: the smallest weight whose rise time is at least
    ``target_tau``; of it and the largest weight below it, the one nearer the target (the rise
    time is a whole number of samples). Each rise time is followed for at most three targets.
    Returns ``(W_u, {W_u: tau})`` with every weight tried.
    """
    if not (isinstance(target_tau, (int, float)) and math.isfinite(target_tau) and target_tau > 0):
        raise ValueError(f"target_tau: expected a positive rise time in s, got {target_tau!r}")
    taus: dict = {}
    n_steps = max(1, int(math.ceil(3.0 * target_tau / float(bank.dt))))

    def slow(wu):
        wu = float(wu)
        if wu not in taus:
            taus[wu] = step_time_constant(bank, member, (wu, wu), n_steps=n_steps)
        return taus[wu] >= target_tau

    def dist(wu):
        t = taus[wu]
        return abs(math.log(t / target_tau)) if math.isfinite(t) else math.inf

    if grid is not None:
        for wu in grid:
            slow(wu)
        return min(taus, key=dist), taus
    a = b = float(start)
    if slow(b):
        while slow(a):
            if a * 10 ** 6 < start:        # deadbeat at every weight: the target is below one sample
                return a, taus
            b, a = a, a / 10
    else:
        while not slow(b):
            if b >= max_weight:
                return b, taus
            a, b = b, b * 10
    while b / a > 1 + rel_tol:         # slow(b), not slow(a)
        m = math.sqrt(a * b)
        if slow(m):
            b = m
        else:
            a = m
    return min((a, b), key=dist), taus


def pi_power_time_constant(plant, generator: str | None = None) -> float:
    """``1/alpha_o`` (s): the 63 % rise time of the rotor-side PI's outer power loop of the DFIG
    ``generator`` (default: the first) of ``plant`` (an ``envs.system.Plant``, or a case it is built
    from), ``P/P* = alpha_o/(s + alpha_o)`` (``envs/rsc_pi.py``)."""
    from envs.system import Plant

    p = plant if isinstance(plant, Plant) else Plant.from_case(plant)
    units = [u for u in p.dfig_units if generator is None or u.name == generator]
    if not units:
        raise ValueError(f"no DFIG named {generator!r} in the plant; its DFIGs: {[u.name for u in p.dfig_units]}")
    return 1.0 / float(units[0].rp.alpha_o)


@functools.lru_cache(maxsize=64)
def _matched(case, generator: str, slip: float, Ts: float, Np: int, Nu: int, target: float) -> tuple:
    import warnings

    from .plant_banks import build_bank

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bank, _ = build_bank(case, generator, slips=(slip,), Ts=Ts, Np=Np, Nu=Nu)
    wu, taus = tune_move_weight(bank, 0, target)
    return wu, taus[wu]


def matched_move_weight(case: str, generator: str, slip: float, Ts: float, Np: int, Nu: int,
                        target_tau: float) -> dict:
    """The move weight of ``ControllerSettings(W_u="matched")``: :func:`tune_move_weight` to
    ``target_tau`` (the PI's :func:`pi_power_time_constant`) on the one-member bank of ``case``'s
    ``generator`` at DFIG slip ``slip`` (the bank member nearest the operating slip), sample
    ``Ts``, horizons ``Np, Nu``. In the plant's fixed frame: with equal weights on both inputs and
    the box inactive for the 0.01 pu step, the rise time is the same in every rotated frame.
    Cached per process. Returns ``{"W_u", "tau_s", "target_s", "member_slip", "Ts"}``."""
    fn = _matched if isinstance(case, str) else _matched.__wrapped__      # a loaded Case: not cached
    wu, tau = fn(case, str(generator), float(slip), float(Ts), int(Np), int(Nu), float(target_tau))
    return {"W_u": wu, "tau_s": tau, "target_s": float(target_tau), "member_slip": float(slip), "Ts": float(Ts)}
