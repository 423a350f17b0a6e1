"""Acceptance of discrete-time closed loops: stable with a stated margin, and detectable pairs.

Every Riccati solution of the library (the filtering DARE of :mod:`torchmpc.estimation`) and
every detectability decision (:meth:`torchmpc.bank.ModelBank.from_continuous`) goes through the
two functions of this module, so that whether a model is accepted does not depend on the
floating-point rounding of one CPU:

- :func:`require_schur_stable`: a closed loop ``x+ = A x`` is accepted only if every eigenvalue
  has ``|lambda| <= 1 - margin``. A Riccati solver asked for a stabilising solution where none
  exists (an unobservable mode on the unit circle) may return a finite, symmetric, positive
  semi-definite "solution" with a small residual whose closed loop has a mode at
  ``1 - 1e-14``: such a filter never forgets an error in that mode, and the margin rejects it
  whatever the rounding.
- :func:`undetectable_modes`: the PBH test ``rank [lambda I - F; H] = n`` for every eigenvalue of
  ``F`` with ``|lambda| > 1 - margin`` (the modes no gain can move inside the margin unless they
  are observable).

The margin (``DEFAULT_STABILITY_MARGIN = 1e-5`` per sample) must be (a) far above the rounding
error of the computed spectral radius of a marginal mode and (b) far below the distance from 1 of
the slowest error mode of a legitimate filter. (a): a simple eigenvalue of condition number
``kappa`` is computed to about ``eps * kappa * ||A||`` (1e-13 for the bank's matrices); an
eigenvalue of a ``k x k`` Jordan block to ``(eps ||A||)^(1/k)``: about 1e-8 for ``k = 2`` (the
SG's rotor angle and torque disturbance with the measured current), 6e-6 for ``k = 3`` at unit
scale. Exactly defective modes are the limit of any finite-precision test: a larger block needs a
larger margin. (b): the slowest error mode of the project's filters is at
``1 - 7.7e-4`` per sample at a 1 ms sample (the SG speed model; ``1 - 1.0e-3`` for a DFIG) and
``1 - 7.7e-3`` at 10 ms, 77 times and more inside the default. A filter with slower error
dynamics (very small disturbance noise, or sample times well below 1 ms) needs a smaller margin,
passed explicitly.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import ModelBankError

__all__ = ["DEFAULT_STABILITY_MARGIN", "check_margin", "require_schur_stable", "undetectable_modes"]

#: Default stability margin of an accepted discrete closed loop: spectral radius <= 1 - margin.
DEFAULT_STABILITY_MARGIN = 1e-5

#: Relative singular-value threshold of the PBH rank test (:func:`undetectable_modes`).
PBH_RANK_RTOL = 1e-9


def check_margin(margin: object) -> float:
    """``margin`` as a float in ``(0, 1)``; :class:`ModelBankError` otherwise."""
    try:
        m = float(margin)  # type: ignore[arg-type]  # anything float() takes; the rest is refused below
    except (TypeError, ValueError):
        raise ModelBankError(f"stability margin: expected a number in (0, 1), got {margin!r}") from None
    if not (math.isfinite(m) and 0.0 < m < 1.0):
        raise ModelBankError(f"stability margin: expected a number in (0, 1), got {margin!r}")
    return m


def require_schur_stable(A: np.ndarray, margin: float = DEFAULT_STABILITY_MARGIN,
                         what: str = "closed loop") -> float:
    """The spectral radius of ``A``; :class:`ModelBankError` unless it is at most ``1 - margin``.

    Parameters
    ----------
    A : (n, n) array
        Discrete-time closed-loop matrix (``x+ = A x``), finite.
    margin : float in (0, 1)
        Required distance of every eigenvalue modulus below 1 (module docstring).
    what : str
        Name of the closed loop in the error message (e.g. ``"filter error dynamics (I - L H) F"``).

    Raises
    ------
    ModelBankError
        ``A`` not finite, or some eigenvalue with ``|lambda| > 1 - margin``: the message lists
        each such eigenvalue, its modulus and by how much it exceeds ``1 - margin``.
    """
    m = check_margin(margin)
    A = np.asarray(A, dtype=float)
    if not np.all(np.isfinite(A)):
        raise ModelBankError(f"{what}: the matrix is not finite")
    lam = np.linalg.eigvals(A)
    mag = np.abs(lam)
    rho = float(mag.max()) if mag.size else 0.0
    bound = 1.0 - m
    if rho > bound:
        bad = np.flatnonzero(mag > bound)
        bad = bad[np.argsort(-mag[bad], kind="stable")]
        modes = "; ".join(f"lambda = {complex(lam[i]):.10g} (|lambda| = {mag[i]:.16g}, "
                          f"{mag[i] - bound:.3g} above)" for i in bad[:4])
        more = f" and {bad.size - 4} more" if bad.size > 4 else ""
        raise ModelBankError(
            f"{what} is not stable with margin {m:g} (spectral radius {rho:.16g} > 1 - margin = "
            f"{bound:.16g}): {modes}{more}")
    return rho


def undetectable_modes(F: np.ndarray, H: np.ndarray, margin: float = DEFAULT_STABILITY_MARGIN) -> list:
    """Eigenvalues of ``F`` with ``|lambda| > 1 - margin`` that are unobservable from ``H`` (PBH test).

    A mode is unobservable when the smallest singular value of ``[lambda I - F; H]`` is at most
    ``PBH_RANK_RTOL`` times the largest. The pair ``(F, H)`` has a filter gain that puts the error
    dynamics inside the margin only if this list is empty.
    """
    m = check_margin(margin)
    F = np.asarray(F, dtype=float)
    H = np.asarray(H, dtype=float)
    n = F.shape[0]
    bad = []
    for lam in np.linalg.eigvals(F):
        if abs(lam) > 1.0 - m:
            sv = np.linalg.svd(np.vstack([lam * np.eye(n) - F, H.astype(complex)]), compute_uv=False)
            if sv[-1] <= PBH_RANK_RTOL * max(1.0, sv[0]):
                bad.append(complex(lam))
    return bad
