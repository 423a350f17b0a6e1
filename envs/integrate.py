"""Fixed-step integration of the plant: classical RK4, a checked step, exact switching times.

The plant is a set of ordinary differential equations ``dx/dt = f(t, x)`` whose right-hand side
changes discontinuously at known times (a fault is applied or cleared: the Kron-reduced network
switches). A fixed-step explicit scheme is the right tool for a real-time-like plant: its cost per
simulated second is known in advance, and its error is controlled by the step alone.

Scheme
------
Classical fourth-order Runge-Kutta (RK4):

    k1 = f(t, x),              k2 = f(t + h/2, x + h/2 k1),
    k3 = f(t + h/2, x + h/2 k2), k4 = f(t + h, x + h k3),
    x(t + h) = x + h/6 (k1 + 2 k2 + 2 k3 + k4).

Applied to the test equation ``x' = lambda x`` one step multiplies ``x`` by the stability
polynomial ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24`` with ``z = h lambda``. The scheme is stable
for a mode when ``|R(z)| <= 1``; the region reaches ``z = -2.785`` on the negative real axis and
``|Im z| = 2 sqrt(2) = 2.828`` on the imaginary axis.

Step check
----------
:func:`check_step` takes the eigenvalues of the Jacobian of ``f`` at the initial point (a
numerical Jacobian, :func:`numerical_jacobian`) and requires, for every eigenvalue, that the
numerical amplification does not exceed the true one: ``|R(h lambda)| <= max(1, |exp(h lambda)|)``
(plus a rounding allowance of 1e-9). For a decaying mode this is the stability-region test; for a
growing mode (a physically unstable operating point) the scheme is allowed to grow no faster than
the mode itself. A step that fails raises :class:`envs.errors.SimulationError` (or warns with
``on_fail="warn"``) naming the fastest mode, ``h |lambda_max|`` and the largest step that passes.

Switching times
---------------
:func:`integrate` splits ``[t0, t_end]`` at the breakpoints (switching times) and takes, inside
each segment ``[a, b]``, ``n = ceil((b - a) / dt)`` equal steps of size ``(b - a) / n <= dt``, so
every switching time is a step boundary and no step straddles a discontinuity. The right-hand
side of a segment is obtained once from ``rhs_for_segment(a, b)``; this lets the plant fix the
network topology for the whole segment (RK4 evaluates ``f`` at the segment's end point, where the
topology as a function of time is ambiguous).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from envs.errors import SimulationError
from envs.scalar import njit

__all__ = [
    "rk4_step",
    "rk4_amplification",
    "numerical_jacobian",
    "StepCheck",
    "check_step",
    "max_stable_step",
    "segment_grid",
    "integrate",
    "rk4_stage",
    "rk4_combine",
    "reference_solve",
]

Rhs = Callable[[float, np.ndarray], np.ndarray]

RK4_REAL_AXIS_LIMIT = 2.785293563405282
"""Where the RK4 stability region meets the negative real axis (``R(-2.7853) = 1``)."""


@njit
def rk4_stage(x, c, k, out):
    """An RK4 stage point ``out = x + c k`` (``c`` = h/2 or h), elementwise into ``out``."""
    for i in range(x.shape[0]):
        out[i] = x[i] + c * k[i]


@njit
def rk4_combine(x, h, k1, k2, k3, k4, out):
    """The RK4 update ``out = x + (h/6) (k1 + 2 (k2 + k3) + k4)``, elementwise into ``out``."""
    h6 = h / 6.0
    for i in range(x.shape[0]):
        out[i] = x[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])


def rk4_step(f: Rhs, t: float, x: np.ndarray, h: float) -> np.ndarray:
    """One classical RK4 step of size ``h`` from ``(t, x)`` (1-D ``x``): :func:`rk4_stage` and
    :func:`rk4_combine` around four evaluations of ``f``; returns the new state (a new array).
    ``envs.plant_kernel.plant_advance`` takes the same steps inside the compiled plant."""
    x = np.ascontiguousarray(x, dtype=float)
    hh = 0.5 * h

    def stage(c, k):
        out = np.empty_like(x)
        rk4_stage(x, c, k, out)
        return out

    k1 = np.ascontiguousarray(f(t, x), dtype=float)
    k2 = np.ascontiguousarray(f(t + hh, stage(hh, k1)), dtype=float)
    k3 = np.ascontiguousarray(f(t + hh, stage(hh, k2)), dtype=float)
    k4 = np.ascontiguousarray(f(t + h, stage(h, k3)), dtype=float)
    out = np.empty_like(x)
    rk4_combine(x, h, k1, k2, k3, k4, out)
    return out


def rk4_amplification(z: np.ndarray | complex) -> np.ndarray:
    """The RK4 stability polynomial ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24`` (elementwise)."""
    z = np.asarray(z, dtype=complex)
    return 1.0 + z * (1.0 + z * (0.5 + z * (1.0 / 6.0 + z / 24.0)))


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray, rel_step: float = 1e-6) -> np.ndarray:
    """Central-difference Jacobian ``J[i, j] = d f_i / d x_j`` of ``f: R^n -> R^m`` at ``x``.

    The step of component ``j`` is ``rel_step * max(1, |x_j|)``; the truncation error is
    ``O(step^2)`` and the rounding error ``O(eps / step)``, about 1e-10 relative at the default.
    """
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x), dtype=float)
    jac = np.empty((f0.size, x.size))
    for j in range(x.size):
        h = rel_step * max(1.0, abs(x[j]))
        xp = x.copy()
        xm = x.copy()
        xp[j] += h
        xm[j] -= h
        jac[:, j] = (np.asarray(f(xp), dtype=float) - np.asarray(f(xm), dtype=float)) / (2.0 * h)
    return jac


@dataclass(frozen=True)
class StepCheck:
    """Result of checking a step against the eigenvalues of the linearisation.

    Attributes
    ----------
    dt : float
        The step checked, s.
    lambda_max : complex
        The eigenvalue of largest modulus (the fastest mode), 1/s.
    z_max : float
        ``dt * |lambda_max|`` (dimensionless).
    worst_ratio : float
        ``max |R(dt lambda)| / max(1, |exp(dt lambda)|)`` over all eigenvalues; <= 1 passes.
    dt_max : float
        The largest step (s) that passes the same test, found by bisection.
    ok : bool
        Whether ``dt`` passes.
    """

    dt: float
    lambda_max: complex
    z_max: float
    worst_ratio: float
    dt_max: float
    ok: bool


def _ratio(eigenvalues: np.ndarray, dt: float) -> float:
    z = dt * eigenvalues
    bound = np.maximum(1.0, np.exp(np.clip(z.real, None, 50.0)))
    return float(np.max(np.abs(rk4_amplification(z)) / bound)) if z.size else 0.0


_TOL = 1e-9


def max_stable_step(eigenvalues: Sequence[complex], upper: float = 10.0) -> float:
    """The largest step (s) for which every eigenvalue passes the RK4 check (bisection, 1e-4 relative).

    The admissible set need not be an interval in general; the bisection is started from a step
    that passes (the check is monotone for the decaying real and complex modes of the plant).
    """
    lam = np.asarray(eigenvalues, dtype=complex).ravel()
    if lam.size == 0 or not np.any(np.abs(lam) > 0):
        return float("inf")
    lo = 0.0
    hi = min(upper, 2.0 * RK4_REAL_AXIS_LIMIT / float(np.max(np.abs(lam))))
    if _ratio(lam, hi) <= 1.0 + _TOL:
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _ratio(lam, mid) <= 1.0 + _TOL:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-4 * hi:
            break
    return lo


def check_step(eigenvalues: Sequence[complex], dt: float, on_fail: str = "raise") -> StepCheck:
    """Check a fixed RK4 step against the eigenvalues of the plant's linearisation.

    Parameters
    ----------
    eigenvalues : array of complex, 1/s
        Eigenvalues of ``df/dx`` at the initial point.
    dt : float
        Step, s (positive, finite).
    on_fail : {"raise", "warn", "ignore"}
        What to do when the step fails: raise :class:`SimulationError`, emit a ``RuntimeWarning``,
        or only return the result.

    Returns
    -------
    StepCheck
    """
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise SimulationError(f"the step must be a positive finite number of seconds, got {dt!r}")
    if on_fail not in ("raise", "warn", "ignore"):
        raise ValueError(f"on_fail must be 'raise', 'warn' or 'ignore', got {on_fail!r}")
    lam = np.asarray(eigenvalues, dtype=complex).ravel()
    if not np.all(np.isfinite(lam)):
        raise SimulationError("the linearisation has non-finite eigenvalues; the initial point is not a valid state")
    if lam.size:
        i = int(np.argmax(np.abs(lam)))
        lam_max = complex(lam[i])
    else:
        lam_max = 0j
    ratio = _ratio(lam, float(dt))
    dt_max = max_stable_step(lam)
    res = StepCheck(dt=float(dt), lambda_max=lam_max, z_max=float(dt) * abs(lam_max), worst_ratio=ratio,
                    dt_max=dt_max, ok=ratio <= 1.0 + _TOL)
    if not res.ok:
        msg = (f"step dt = {dt:g} s is outside the RK4 stability region: the fastest mode is "
               f"lambda = {lam_max.real:.4g}{lam_max.imag:+.4g}j 1/s (dt*|lambda| = {res.z_max:.3g}; "
               f"RK4 needs about <= 2.79 on the real axis, 2.83 on the imaginary axis); "
               f"the largest step that passes is {dt_max:.4g} s")
        if on_fail == "raise":
            raise SimulationError(msg)
        if on_fail == "warn":
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return res


def segment_grid(t0: float, t_end: float, dt: float, breakpoints: Sequence[float] = ()) -> list[tuple[float, float, int]]:
    """Split ``[t0, t_end]`` at the breakpoints into segments ``(a, b, n_steps)``.

    Each segment takes ``n = ceil((b - a) / dt)`` equal steps (a relative slack of 1e-9 keeps a
    segment that is an exact multiple of ``dt`` from getting an extra step). Breakpoints outside
    ``(t0, t_end)`` are ignored; duplicates are merged.
    """
    if not (math.isfinite(t0) and math.isfinite(t_end) and t_end > t0):
        raise SimulationError(f"need finite t0 < t_end, got t0 = {t0!r}, t_end = {t_end!r}")
    if not (math.isfinite(dt) and dt > 0):
        raise SimulationError(f"the step must be a positive finite number of seconds, got {dt!r}")
    slack = 1e-12 * (t_end - t0)
    lo, hi = t0 + slack, t_end - slack
    edges = [float(t0)]
    if breakpoints:
        edges += sorted({float(b) for b in breakpoints if lo < b < hi})
    edges.append(float(t_end))
    return [(a, b, max(1, math.ceil((b - a) / dt - 1e-9))) for a, b in zip(edges, edges[1:])]


def integrate(rhs_for_segment: Callable[[float, float], Rhs], x0: np.ndarray, t0: float, t_end: float,
              dt: float, breakpoints: Sequence[float] = (), save_every: int = 1,
              callback: Callable[[float, np.ndarray], bool | None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Integrate with RK4 from ``t0`` to ``t_end``, stepping exactly onto every breakpoint.

    Parameters
    ----------
    rhs_for_segment : callable ``(a, b) -> f``
        Returns the right-hand side ``f(t, x)`` valid on the open segment ``(a, b)``.
    x0 : (n,) float array
        Initial state.
    t0, t_end : float
        Start and end time, s.
    dt : float
        Largest step, s. The actual step in each segment is ``(b - a) / ceil((b - a) / dt)``.
    breakpoints : sequence of float
        Switching times, s.
    save_every : int
        Record every ``save_every``-th step (segment ends and the final point are always recorded).
    callback : callable ``(t, x) -> bool or None``, optional
        Called after each step; returning True stops the integration (the stopping point is
        recorded).

    Returns
    -------
    t : (m,) array, s
    x : (m, n) array

    Raises
    ------
    SimulationError
        When the state becomes non-finite (the message gives the time).
    """
    if not (isinstance(save_every, int) and save_every >= 1):
        raise ValueError(f"save_every must be a positive integer, got {save_every!r}")
    x = np.array(x0, dtype=float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise SimulationError("the initial state must be a finite 1-D array")
    ts = [float(t0)]
    xs = [x.copy()]
    stop = False
    for a, b, n in segment_grid(t0, t_end, dt, breakpoints):
        f = rhs_for_segment(a, b)
        h = (b - a) / n
        for k in range(n):
            t = a + k * h
            x = rk4_step(f, t, x, h)
            t_new = b if k == n - 1 else a + (k + 1) * h
            if not np.all(np.isfinite(x)):
                raise SimulationError(f"the state became non-finite at t = {t_new:.6g} s")
            if callback is not None and callback(t_new, x):
                stop = True
            if stop or k == n - 1 or (k + 1) % save_every == 0:
                ts.append(t_new)
                xs.append(x.copy())
            if stop:
                break
        if stop:
            break
    return np.asarray(ts), np.asarray(xs)


def reference_solve(rhs_for_segment: Callable[[float, float], Rhs], x0: np.ndarray, t0: float, t_end: float,
                    t_eval: np.ndarray, breakpoints: Sequence[float] = (), method: str = "Radau",
                    rtol: float = 1e-10, atol: float = 1e-12) -> np.ndarray:
    """An adaptive ``scipy.integrate.solve_ivp`` solution of the same piecewise system.

    The run is restarted at every breakpoint (each segment with its own right-hand side from
    ``rhs_for_segment``), so the adaptive solver never steps across a discontinuity. Returns the
    states at ``t_eval`` (sorted, within ``[t0, t_end]``), shape ``(len(t_eval), n)``; a time equal
    to a breakpoint gets the value at the end of the segment before it (the state is continuous).
    """
    from scipy.integrate import solve_ivp

    t_eval = np.asarray(t_eval, dtype=float)
    if np.any(np.diff(t_eval) < 0) or t_eval.min() < t0 - 1e-12 or t_eval.max() > t_end + 1e-12:
        raise ValueError("t_eval must be sorted and inside [t0, t_end]")
    out = np.empty((t_eval.size, np.size(x0)))
    x = np.array(x0, dtype=float)
    for a, b, _ in segment_grid(t0, t_end, max(t_end - t0, 1e-300), breakpoints):
        f = rhs_for_segment(a, b)
        sel = np.flatnonzero((t_eval >= a - 1e-12) & (t_eval <= b + 1e-12))
        sol = solve_ivp(f, (a, b), x, method=method, rtol=rtol, atol=atol, dense_output=True)
        if not sol.success:
            raise SimulationError(f"the reference solver failed on [{a:g}, {b:g}] s: {sol.message}")
        if sel.size:
            out[sel] = sol.sol(np.clip(t_eval[sel], a, b)).T
        x = sol.y[:, -1]
    return out
