"""Effective wind speed: seeded Kaimal turbulence through a rotor filter, and the paper's profile.

Turbulence (all randomness from a ``numpy.random.Generator`` passed in). The point longitudinal
turbulence has the Kaimal one-sided spectrum (IEC 61400-1 ed. 3)::

    S(f) = 4 sigma^2 (L/V) / (1 + 6 f L/V)^(5/3),      integral over f in (0, inf) = sigma^2
    sigma = I V,   L = 8.1 * 42 m = 340.2 m (hub above 60 m)

The rotor-effective wind (the paper's "effective wind speed") is modelled as this turbulence
through a first-order low-pass ``1/(1 + s tau_r)`` (spatial averaging over the rotor;
``tau_r = 3 s`` is about R/V for the GE 1.5 MW rotor, R ~ 38.5 m, at 12-13 m/s: *chosen*).
Synthesis on a grid ``t_n = n dt``, ``n < N``, frequencies ``f_k = k/(N dt)``,
``1 <= k < N/2``::

    u(t) = sum_k A_k (a_k cos 2 pi f_k t + b_k sin 2 pi f_k t),   a_k, b_k ~ N(0, 1) iid
    A_k^2 = S(f_k) df / (1 + (2 pi f_k tau_r)^2)

a stationary Gaussian process with the discretised filtered spectrum; its variance is
``var_design = sum_k A_k^2`` at every t and the variance of one series' sample variance is
``sum_k A_k^4`` (Parseval; used by the statistical test). The series is periodic over N dt.

The paper's profile (Table 1). Six plateaus whose MPPT set points are the Table-1 values
0.2484, 0.4134, 0.5304, 0.5501, 0.8981, 0.2769 pu at t = 100, 200, ..., 600 s. The plateau wind
speeds are computed by inverting the MPPT characteristic (``envs.turbine.wind_for_power``), not
hard-coded, with the DFIG's steady losses at each set point if given (``p_loss``: without them
the closed loop settles 0.013-0.038 pu below Table 1, because the turbine must also supply
F omega^2 + Rs |I|^2 + Rr |i_r|^2); plateau k holds from the end of ramp k-1 to t = 100 k + 5 s, then a 20 s half-cosine
ramp (C1-continuous) leads to plateau k+1, leaving 75 s of settling before each sample time.

Public API
----------
``TurbulenceParams``, ``kaimal_psd(f, sigma, v_mean, length_scale)``,
``turbulence_amplitudes(n, dt, v_mean, p)``, ``effective_turbulence(duration, v_mean, p, rng)``,
``WindSeries`` (callable ``v(t)``), ``turbulent_wind(duration, v_mean, p, rng, mean=None)``,
``PaperWindProfile`` (callable ``v(t)``), ``paper_wind_profile(tp, p_loss, ramp, lead)``,
``TABLE1_TIMES``, ``TABLE1_SETPOINTS``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from envs.errors import CaseError
from envs.turbine import TurbineParams, wind_for_power

__all__ = ["TurbulenceParams", "kaimal_psd", "turbulence_amplitudes", "effective_turbulence",
           "WindSeries", "turbulent_wind", "PaperWindProfile", "paper_wind_profile",
           "TABLE1_TIMES", "TABLE1_SETPOINTS"]

#: Sample times (s) and MPPT set points (pu) of the paper's Table 1.
TABLE1_TIMES = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0)
TABLE1_SETPOINTS = (0.2484, 0.4134, 0.5304, 0.5501, 0.8981, 0.2769)


@dataclass(frozen=True)
class TurbulenceParams:
    """Kaimal turbulence and rotor filter."""

    intensity: float = 0.1
    """Turbulence intensity I = sigma/V (-), *chosen* (IEC class C at high wind ~0.12)."""
    length_scale: float = 340.2
    """Kaimal integral length L (m): 8.1 * 42 m (IEC 61400-1 ed. 3, hub height > 60 m)."""
    rotor_tau: float = 3.0
    """Rotor-averaging filter time constant (s), *chosen* (~R/V)."""
    dt: float = 0.05
    """Sampling step of the generated series (s); the series is interpolated linearly between."""

    def __post_init__(self):
        for name in ["intensity", "length_scale", "rotor_tau", "dt"]:
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise CaseError(f"TurbulenceParams.{name} must be a finite number > 0, got {v!r}")


def kaimal_psd(f, sigma: float, v_mean: float, length_scale: float):
    """One-sided Kaimal spectrum ``4 sigma^2 (L/V)/(1 + 6 f L/V)^(5/3)`` (m^2/s^2 per Hz)."""
    f = np.asarray(f, dtype=float)
    tl = length_scale / v_mean
    return 4.0 * sigma ** 2 * tl / (1.0 + 6.0 * f * tl) ** (5.0 / 3.0)


def turbulence_amplitudes(n: int, dt: float, v_mean: float, p: TurbulenceParams):
    """``(f_k, A_k)`` of the synthesis, ``1 <= k < n/2``; ``sum A_k^2`` is the design variance."""
    if v_mean <= 0 or not math.isfinite(v_mean):
        raise ValueError(f"mean wind speed must be finite and > 0, got {v_mean}")
    k = np.arange(1, (n + 1) // 2)
    df = 1.0 / (n * dt)
    f = k * df
    s = kaimal_psd(f, p.intensity * v_mean, v_mean, p.length_scale)
    h2 = 1.0 / (1.0 + (2.0 * math.pi * f * p.rotor_tau) ** 2)
    return f, np.sqrt(s * df * h2)


def effective_turbulence(duration: float, v_mean: float, p: TurbulenceParams,
                         rng: np.random.Generator):
    """``(t, u)``: a zero-mean effective-turbulence series (m/s) on ``t = 0, dt, ..., >= duration``."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be finite and > 0, got {duration}")
    n = int(math.ceil(duration / p.dt)) + 2
    n += n % 2
    f, a = turbulence_amplitudes(n, p.dt, v_mean, p)
    ak = rng.standard_normal(a.size)
    bk = rng.standard_normal(a.size)
    c = np.zeros(n // 2 + 1, dtype=complex)
    c[1:1 + a.size] = a * (ak - 1j * bk)
    u = np.fft.irfft(c, n=n) * (n / 2.0)
    return np.arange(n) * p.dt, u


class WindSeries:
    """A wind-speed signal ``v(t)`` (m/s): ``mean(t) + turbulence`` interpolated on a grid.

    Calling it with a float or an array of times returns the speed(s); times beyond the grid hold
    the last value.
    """

    def __init__(self, t: np.ndarray, u: np.ndarray, mean: float | Callable = 0.0):
        self.t = np.asarray(t, dtype=float)
        self.u = np.asarray(u, dtype=float)
        self.mean = mean

    def __call__(self, t):
        m = self.mean(t) if callable(self.mean) else self.mean
        return m + np.interp(t, self.t, self.u)


def turbulent_wind(duration: float, v_mean: float, p: TurbulenceParams, rng: np.random.Generator,
                   mean: float | Callable | None = None) -> WindSeries:
    """Effective wind ``mean(t) + u(t)`` with the turbulence sized at ``v_mean`` (m/s).

    ``mean`` defaults to the constant ``v_mean``; pass e.g. a :class:`PaperWindProfile`.
    """
    t, u = effective_turbulence(duration, v_mean, p, rng)
    return WindSeries(t, u, v_mean if mean is None else mean)


class PaperWindProfile:
    """Deterministic 600 s profile of plateaus and half-cosine ramps (see the module docstring).

    Attributes
    ----------
    plateaus : (6,) plateau wind speeds (m/s).
    ramp_starts : (5,) start times of the ramps (s); each ramp lasts ``ramp`` seconds.
    """

    def __init__(self, plateaus, ramp_starts, ramp: float):
        self.plateaus = np.asarray(plateaus, dtype=float)
        self.ramp_starts = np.asarray(ramp_starts, dtype=float)
        self.ramp = float(ramp)

    def __call__(self, t):
        if isinstance(t, (float, int)) or (isinstance(t, np.generic) and np.ndim(t) == 0):
            return self._scalar(float(t))
        t = np.asarray(t, dtype=float)
        v = np.full(t.shape, self.plateaus[0])
        for k, t0 in enumerate(self.ramp_starts):
            tau = np.clip((t - t0) / self.ramp, 0.0, 1.0)
            v = v + (self.plateaus[k + 1] - self.plateaus[k]) * 0.5 * (1.0 - np.cos(math.pi * tau))
        return float(v) if v.ndim == 0 else v

    def _scalar(self, t: float) -> float:
        """The same arithmetic on Python floats (one call per control sample in the trainer; the
        array path costs ~30 numpy calls). ``tests/test_wind.py`` checks it equals the array path."""
        pl = self._pl = getattr(self, "_pl", None) or (self.plateaus.tolist(), self.ramp_starts.tolist())
        plateaus, starts = pl
        v = plateaus[0]
        for k, t0 in enumerate(starts):
            tau = min(max((t - t0) / self.ramp, 0.0), 1.0)
            v = v + (plateaus[k + 1] - plateaus[k]) * 0.5 * (1.0 - math.cos(math.pi * tau))
        return v


def paper_wind_profile(tp: TurbineParams = TurbineParams(), p_loss: float | Callable = 0.0,
                       ramp: float = 20.0, lead: float = 5.0) -> PaperWindProfile:
    """The profile whose MPPT set points at ``TABLE1_TIMES`` are ``TABLE1_SETPOINTS``.

    Plateau k's wind is ``wind_for_power(P_k, tp, loss_k)`` with ``loss_k = p_loss`` (a float) or
    ``p_loss(P_k)`` (a callable, e.g. the DFIG's steady losses at that set point via
    ``envs.dfig.dfig_losses``; the speed on the characteristic depends on P_k only, so no iteration
    is needed); ramp k runs from ``TABLE1_TIMES[k] + lead`` for ``ramp`` seconds.
    """
    plateaus = [wind_for_power(pk, tp, float(p_loss(pk)) if callable(p_loss) else p_loss)
                for pk in TABLE1_SETPOINTS]
    starts = [tk + lead for tk in TABLE1_TIMES[:-1]]
    return PaperWindProfile(plateaus, starts, ramp)
