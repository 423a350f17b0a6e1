"""Modal analysis of a linear(ised) system: eigenvalues, damping, participation, dominant mode.

Definitions (Kundur, *Power System Stability and Control*, Sec. 12.2; the same as ANDES/PSAT):

- For ``dx/dt = A x`` with eigenvalues ``lambda_i = sigma_i + j omega_i``, right eigenvectors
  ``A v_i = lambda_i v_i`` (columns of ``V``) and left eigenvectors ``w_i A = lambda_i w_i``
  (rows of ``W``), normalised so that ``W V = I`` (``W = V^{-1}``).
- Damping ratio ``zeta_i = -sigma_i / |lambda_i|`` (1 for a real negative eigenvalue, negative
  for an unstable one, undefined -- NaN here -- for an eigenvalue that is exactly zero).
- Frequency ``f_i = |omega_i| / (2 pi)`` in Hz.
- Participation factor of state ``k`` in mode ``i``: ``p_ki = V[k, i] * W[i, k]`` (complex), with
  the left eigenvector of each mode from ``scipy.linalg.eig(left=True)`` normalised per mode,
  ``W[i] V[:, i] = 1`` (no inverse of ``V`` is formed). Every mode's participations sum to 1,
  and ``p_ki = d lambda_i / d A[k, k]`` (the eigenvalue sensitivity to the k-th diagonal entry),
  which is what the tests check. For ranking states we use the normalised magnitudes
  ``|p_ki| / sum_k |p_ki|`` (also summing to 1).
- **Defective and repeated eigenvalues.** The normalisation divides by ``w_i^H v_i``, which is
  zero for a defective eigenvalue (a Jordan block: e.g. the angle-reference and frequency modes of
  a system of undamped machines without governors, ``delta' = omega_b (omega - 1)``,
  ``omega' = 0`` for a common speed change) and arbitrary for a repeated one (identical
  decoupled machines, several classical machines' constant ``E'``). Such a mode has eigenvalue
  condition number ``kappa_i = ||w_i|| ||v_i|| / |w_i^H v_i|`` above ``max_condition``
  (default :data:`MAX_MODE_CONDITION` = 1e6: rounding leaves a 2 x 2 Jordan block's ``kappa``
  near ``1/sqrt(eps)`` or above, 7e7 in ``tests/test_modal.py`` and 4e9 for the zero pair of the
  ``cps`` machine-only model; the simple modes of the ``rps``, ``rps-farm`` and ``cps`` whole-
  system and machine-only models have ``kappa`` below 2e3). It is
  grouped with its nearest eigenvalues, one at a time, until the spectral projector ``Pi`` of
  the group (ordered Schur form and a Sylvester equation: well defined for a Jordan block) has
  ``||Pi||_2 <= max_condition``; each of the group's ``m`` modes gets the participations
  ``diag(Pi) / m`` (they sum to 1; for a single simple mode ``diag(Pi)`` is exactly its
  ``p_ki``). ``ModalAnalysis.groups`` lists the groups.
- **Dominant mode** (the rule of this project, used by ``torchmpc eig`` and the experiments):
  the least-damped *oscillatory* mode (``Im lambda > 0``, one of each conjugate pair) whose
  frequency lies in the electromechanical band ``band_hz = (0.1, 3.0)`` Hz by default; ties on the
  damping ratio are broken by the larger real part. ``band_hz=None`` considers every oscillatory
  mode. If no oscillatory mode lies in the band the dominant mode is ``None`` (never a silent
  fallback to a mode outside the band).
- **Discrete-time closed loops**: an eigenvalue ``z`` of ``x+ = F x`` with sample time ``Ts`` maps
  to ``s = ln(z) / Ts`` (principal branch, so ``|Im s| <= pi / Ts``); ``z = 0`` (a dead-beat mode)
  has no finite image and raises.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.linalg

#: Largest eigenvalue condition number of a mode whose participation factors are its own
#: (module docstring, "Defective and repeated eigenvalues").
MAX_MODE_CONDITION = 1e6

#: The default electromechanical band for the dominant mode, in Hz.
ELECTROMECHANICAL_BAND_HZ: tuple[float, float] = (0.1, 3.0)


def _check_square(A: np.ndarray, name: str = "A") -> np.ndarray:
    A = np.asarray(A)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty square matrix, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        bad = np.argwhere(~np.isfinite(A))[0]
        raise ValueError(f"{name} has a non-finite entry at {tuple(int(b) for b in bad)}: {A[tuple(bad)]}")
    return A


def damping_ratio(eigenvalues: np.ndarray) -> np.ndarray:
    """Damping ratios ``-Re(lambda)/|lambda|``; NaN where ``lambda == 0`` exactly.

    Parameters
    ----------
    eigenvalues : array_like of complex, any shape

    Returns
    -------
    numpy.ndarray of float, same shape
    """
    lam = np.asarray(eigenvalues, dtype=complex)
    mag = np.abs(lam)
    with np.errstate(invalid="ignore", divide="ignore"):
        zeta = np.where(mag > 0.0, -lam.real / np.where(mag > 0.0, mag, 1.0), np.nan)
    return zeta


def frequency_hz(eigenvalues: np.ndarray) -> np.ndarray:
    """Oscillation frequencies ``|Im(lambda)| / (2 pi)`` in Hz."""
    return np.abs(np.asarray(eigenvalues, dtype=complex).imag) / (2.0 * math.pi)


def discrete_to_continuous(z: np.ndarray, Ts: float) -> np.ndarray:
    """Map discrete-time eigenvalues to the s-plane: ``s = ln(z) / Ts`` (principal branch).

    Parameters
    ----------
    z : array_like of complex
        Eigenvalues of the discrete-time closed loop ``x(k+1) = F x(k)``.
    Ts : float
        Sample time in s, > 0.

    Raises
    ------
    ValueError
        If ``Ts`` is not a positive finite number, or some ``z`` is zero or non-finite.
    """
    if not (isinstance(Ts, (int, float, np.floating)) and math.isfinite(Ts) and Ts > 0):
        raise ValueError(f"Ts must be a positive finite sample time in s, got {Ts!r}")
    z = np.asarray(z, dtype=complex)
    if not np.all(np.isfinite(z)):
        raise ValueError("discrete eigenvalues must be finite")
    if np.any(z == 0):
        raise ValueError("a discrete eigenvalue z = 0 (dead-beat mode) has no image s = ln(z)/Ts")
    return np.log(z) / Ts


@dataclass(frozen=True)
class Mode:
    """One mode of a :class:`ModalAnalysis`.

    Attributes
    ----------
    index : int
        Position in ``ModalAnalysis.eigenvalues``.
    eigenvalue : complex
        In 1/s.
    damping : float
        Damping ratio (dimensionless; NaN for an exact zero eigenvalue).
    frequency_hz : float
        ``|Im lambda| / 2 pi`` in Hz.
    participation : tuple of (str, float)
        The states with the largest normalised participation magnitudes, largest first.
    """

    index: int
    eigenvalue: complex
    damping: float
    frequency_hz: float
    participation: tuple[tuple[str, float], ...]

    def to_json(self) -> dict:
        """A JSON-serialisable dict (eigenvalue as an ``[re, im]`` pair)."""
        return {
            "index": self.index,
            "eigenvalue": [float(self.eigenvalue.real), float(self.eigenvalue.imag)],
            "damping": None if not math.isfinite(self.damping) else float(self.damping),
            "frequency_hz": float(self.frequency_hz),
            "participation": [[name, float(p)] for name, p in self.participation],
        }


@dataclass(frozen=True)
class ModalAnalysis:
    """Eigen-decomposition of a continuous-time state matrix with modal quantities.

    Attributes
    ----------
    A : numpy.ndarray, shape (n, n)
        The analysed state matrix (1/s).
    eigenvalues : numpy.ndarray of complex, shape (n,)
        Sorted by real part, largest (least stable) first; conjugate pairs adjacent.
    right : numpy.ndarray of complex, shape (n, n)
        Right eigenvectors, column ``i`` for eigenvalue ``i``, unit 2-norm.
    left : numpy.ndarray of complex, shape (n, n)
        Left eigenvectors, row ``i`` for eigenvalue ``i``, normalised so that
        ``left[i] @ right[:, i] = 1`` (so ``left @ right = I`` when no mode is in a group). For a
        mode of a group (``groups``) the row is the unit-norm left eigenvector (its product with
        the right eigenvector is about zero: what makes the mode defective).
    damping : numpy.ndarray, shape (n,)
        Damping ratios.
    frequency_hz : numpy.ndarray, shape (n,)
        Frequencies in Hz.
    participation : numpy.ndarray of complex, shape (n_states, n_modes)
        ``P[k, i] = right[k, i] * left[i, k]``; for a mode of a group of ``m`` modes,
        ``diag(Pi)[k] / m`` with ``Pi`` the group's spectral projector. Each column sums to 1.
    participation_abs : numpy.ndarray, shape (n_states, n_modes)
        ``|P| `` normalised so each column sums to 1 (for ranking states).
    state_names : tuple of str, length n
    groups : tuple of tuple of int
        Modes (indices into ``eigenvalues``) analysed together because their eigenvalues are
        defective or repeated (module docstring); empty for a matrix with well-conditioned modes.
    """

    A: np.ndarray
    eigenvalues: np.ndarray
    right: np.ndarray
    left: np.ndarray
    damping: np.ndarray
    frequency_hz: np.ndarray
    participation: np.ndarray
    participation_abs: np.ndarray
    state_names: tuple[str, ...]
    groups: tuple[tuple[int, ...], ...] = ()

    @property
    def n(self) -> int:
        """Number of states (= modes)."""
        return int(self.eigenvalues.shape[0])

    def mode(self, index: int, top: int = 4) -> Mode:
        """Mode ``index`` with its ``top`` most participating states."""
        if not (0 <= int(index) < self.n):
            raise IndexError(f"mode index {index} out of range 0..{self.n - 1}")
        i = int(index)
        p = self.participation_abs[:, i]
        order = np.argsort(-p, kind="stable")[: max(1, int(top))]
        return Mode(
            index=i,
            eigenvalue=complex(self.eigenvalues[i]),
            damping=float(self.damping[i]),
            frequency_hz=float(self.frequency_hz[i]),
            participation=tuple((self.state_names[k], float(p[k])) for k in order),
        )

    def representative(self) -> np.ndarray:
        """Each mode's eigenvalue, with a mode of a group (``groups``) replaced by its group's mean.

        Rounding splits a defective eigenvalue into a cluster of radius about
        ``(eps ||A||)^(1/m)`` (1e-7 for a 2 x 2 Jordan block at zero: a spurious "oscillation" of
        negative damping), while the cluster's mean (the trace of ``A`` on the group's invariant
        subspace divided by ``m``) is as accurate as a simple eigenvalue. :meth:`unstable` and
        :meth:`oscillatory` decide on these values.
        """
        lam = self.eigenvalues.copy()
        for g in self.groups:
            lam[list(g)] = np.mean(self.eigenvalues[list(g)])
        return lam

    def unstable(self, threshold: float = 1e-9) -> np.ndarray:
        """Indices of the modes with ``Re lambda > threshold`` (1/s) (grouped modes: :meth:`representative`)."""
        return np.flatnonzero(self.representative().real > float(threshold))

    def oscillatory(self, band_hz: tuple[float, float] | None = None, min_imag: float = 1e-9) -> np.ndarray:
        """Indices of oscillatory modes (``Im lambda > min_imag``), optionally within ``band_hz``.

        A mode of a group is oscillatory only if its group's mean eigenvalue is
        (:meth:`representative`).
        """
        lam = self.eigenvalues
        sel = (lam.imag > min_imag) & (self.representative().imag > min_imag)
        if band_hz is not None:
            lo, hi = _check_band(band_hz)
            sel &= (self.frequency_hz >= lo) & (self.frequency_hz <= hi)
        return np.flatnonzero(sel)

    def dominant(self, band_hz: tuple[float, float] | None = ELECTROMECHANICAL_BAND_HZ, top: int = 4) -> Mode | None:
        """The dominant mode: least damped oscillatory mode in ``band_hz`` (see module docstring).

        Returns None if no oscillatory mode lies in the band.
        """
        idx = self.oscillatory(band_hz)
        if idx.size == 0:
            return None
        # least damping; ties -> larger real part
        keys = sorted(idx, key=lambda i: (float(self.damping[i]), -float(self.eigenvalues[i].real)))
        return self.mode(int(keys[0]), top=top)

    def least_damped(self, count: int = 10, top: int = 4, min_imag: float = 1e-9) -> list[Mode]:
        """The ``count`` oscillatory modes (one per conjugate pair) of smallest damping ratio."""
        idx = self.oscillatory(None, min_imag=min_imag)
        keys = sorted(idx, key=lambda i: (float(self.damping[i]), -float(self.eigenvalues[i].real)))
        return [self.mode(int(i), top=top) for i in keys[: int(count)]]

    def to_json(self, band_hz: tuple[float, float] | None = ELECTROMECHANICAL_BAND_HZ, top: int = 4) -> dict:
        """JSON-serialisable summary: eigenvalues as [re, im], damping, frequencies, dominant mode."""
        dom = self.dominant(band_hz, top=top)
        return {
            "n_states": self.n,
            "state_names": list(self.state_names),
            "eigenvalues": [[float(l.real), float(l.imag)] for l in self.eigenvalues],
            "damping": [None if not math.isfinite(z) else float(z) for z in self.damping],
            "frequency_hz": [float(f) for f in self.frequency_hz],
            "band_hz": None if band_hz is None else [float(band_hz[0]), float(band_hz[1])],
            "dominant": None if dom is None else dom.to_json(),
        }


def _check_band(band_hz) -> tuple[float, float]:
    try:
        lo, hi = (float(b) for b in band_hz)
    except (TypeError, ValueError):
        raise ValueError(f"band_hz must be a pair (f_min, f_max) in Hz, got {band_hz!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
        raise ValueError(f"band_hz must satisfy 0 <= f_min <= f_max (finite), got {band_hz!r}")
    return lo, hi


def modal_analysis(A: np.ndarray, state_names: Sequence[str] | None = None, *,
                   sample_time: float | None = None,
                   max_condition: float = MAX_MODE_CONDITION) -> ModalAnalysis:
    """Eigenvalues, eigenvectors, damping, frequencies and participation factors of ``A``.

    Parameters
    ----------
    A : array_like, shape (n, n)
        Continuous-time state matrix, finite real (or complex) entries, in 1/s; or, with
        ``sample_time``, the discrete-time closed-loop matrix ``F`` of ``x(k+1) = F x(k)``.
    state_names : sequence of str, optional
        Names of the n states (default ``x0, x1, ...``).
    sample_time : float, optional
        If given, ``A`` is discrete-time with this sample time (s): its eigenvalues ``z`` are
        mapped to ``s = ln(z) / Ts`` (:func:`discrete_to_continuous`) and every modal quantity is
        computed from ``s`` (the eigenvectors and participation factors of ``F`` are those of the
        continuous modes). ``ModalAnalysis.A`` keeps the matrix given.
    max_condition : float, >= 1
        A mode whose eigenvalue condition number ``||w|| ||v|| / |w^H v|`` exceeds it is
        (numerically) defective or repeated and is analysed with its group (module docstring,
        "Defective and repeated eigenvalues"; default :data:`MAX_MODE_CONDITION`).

    Returns
    -------
    ModalAnalysis

    Raises
    ------
    ValueError
        Non-square, empty or non-finite ``A``; wrong number of names; ``max_condition`` < 1.
    """
    A = _check_square(A)
    n = A.shape[0]
    if state_names is None:
        names = tuple(f"x{k}" for k in range(n))
    else:
        names = tuple(str(s) for s in state_names)
        if len(names) != n:
            raise ValueError(f"state_names has {len(names)} names for a {n}-state matrix")
    lam, Wl, V = scipy.linalg.eig(A, left=True, right=True)
    V = V / np.linalg.norm(V, axis=0, keepdims=True)
    P, W, groups = _participation(A, lam, V, Wl, float(max_condition))
    if sample_time is not None:
        lam = discrete_to_continuous(lam, sample_time)
    # Sort: largest real part first, then positive imaginary part first within a pair.
    order = np.lexsort((-lam.imag, -np.round(lam.real, 12)))
    lam = lam[order]
    V = V[:, order]
    W = W[order]
    P = P[:, order]
    position = np.empty(n, dtype=int)
    position[order] = np.arange(n)
    groups = tuple(sorted(tuple(sorted(int(position[i]) for i in g)) for g in groups))
    Pabs = np.abs(P)
    Pabs = Pabs / Pabs.sum(axis=0, keepdims=True)
    return ModalAnalysis(
        A=np.array(A, copy=True),
        eigenvalues=lam,
        right=V,
        left=W,
        damping=damping_ratio(lam),
        frequency_hz=frequency_hz(lam),
        participation=P,
        participation_abs=Pabs,
        state_names=names,
        groups=groups,
    )


def _spectral_projector(A: np.ndarray, lam: np.ndarray, members: Sequence[int]):
    """Spectral projector of ``A`` onto the invariant subspace of the eigenvalues ``lam[members]``.

    Ordered complex Schur form ``A = Z T Z^H`` with the group's eigenvalues first (a Schur
    eigenvalue belongs to the group when its nearest entry of ``lam`` does), ``T11 X - X T22 =
    -T12`` (Sylvester) and ``Pi = Z [[I, -X], [0, 0]] Z^H``. None if the ordering does not select
    exactly ``len(members)`` eigenvalues or the Sylvester equation has no finite solution (the
    group's eigenvalues are not separated from the others).
    """
    n, m = A.shape[0], len(members)
    if m == n:
        return np.eye(n, dtype=complex)
    sel = set(int(i) for i in members)
    T, Z, sdim = scipy.linalg.schur(np.asarray(A, dtype=complex), output="complex",
                                    sort=lambda z: int(np.argmin(np.abs(lam - z))) in sel)
    if sdim != m:
        return None
    try:
        X = scipy.linalg.solve_sylvester(T[:m, :m], -T[m:, m:], -T[:m, m:])
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(X)):
        return None
    Pt = np.zeros((n, n), dtype=complex)
    Pt[:m, :m] = np.eye(m)
    Pt[:m, m:] = -X
    return Z @ Pt @ Z.conj().T


def _participation(A: np.ndarray, lam: np.ndarray, V: np.ndarray, Wl: np.ndarray, max_condition: float):
    """Participation factors ``P`` (n, n), left-eigenvector rows ``W`` and the defective groups.

    ``V``: unit right eigenvectors (columns); ``Wl``: left eigenvectors as returned by
    ``scipy.linalg.eig(left=True)`` (``Wl[:, i]^H A = lam_i Wl[:, i]^H``). Module docstring,
    "Defective and repeated eigenvalues".
    """
    if not (math.isfinite(max_condition) and max_condition >= 1.0):
        raise ValueError(f"max_condition must be a finite number >= 1, got {max_condition!r}")
    n = A.shape[0]
    wv = np.einsum("ki,ki->i", Wl.conj(), V)  # w_i^H v_i
    wn = np.linalg.norm(Wl, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(np.abs(wv) > 0.0, wn / np.abs(wv), np.inf)  # ||w|| ||v|| / |w^H v|, ||v|| = 1
    ok = np.isfinite(kappa) & (kappa <= max_condition)
    W = np.empty((n, n), dtype=complex)
    W[ok] = (Wl[:, ok].conj() / wv[ok]).T
    W[~ok] = (Wl[:, ~ok].conj() / wn[~ok]).T
    P = V * W.T  # P[k, i] = V[k, i] * W[i, k]
    groups: list[list[int]] = []
    in_group = {}
    for i in np.argsort(-np.where(np.isfinite(kappa), kappa, np.inf), kind="stable"):
        i = int(i)
        if ok[i] or i in in_group:
            continue
        members = [i]
        by_distance = [int(j) for j in np.argsort(np.abs(lam - lam[i]), kind="stable") if j != i]
        while True:
            Pi = _spectral_projector(A, lam, members)
            if Pi is not None and np.linalg.norm(Pi, 2) <= max_condition:
                break
            nxt = next(j for j in by_distance if j not in members)
            new = [nxt]
            if nxt in in_group:  # an existing group joins as a whole
                g = groups.pop(in_group[nxt])
                new = [j for j in g if j not in members]
                in_group = {j: k for k, grp in enumerate(groups) for j in grp}
            members.extend(new)
        diag = np.diagonal(Pi) / len(members)
        for j in members:
            P[:, j] = diag
        groups.append(sorted(members))
        in_group = {j: k for k, grp in enumerate(groups) for j in grp}
    return P, W, groups


@dataclass(frozen=True)
class PencilFit:
    """Exponential modes fitted to a uniformly sampled signal by the matrix pencil method.

    ``y(t) ~ sum_m Re-part-free sum of a_m exp(s_m (t - t0))`` (complex amplitudes, conjugate
    pairs for a real signal).

    Attributes
    ----------
    s : numpy.ndarray of complex, shape (order,)
        Fitted continuous-time exponents in 1/s.
    amplitude : numpy.ndarray of complex, shape (order,)
        Complex amplitudes at ``t0``.
    residual_rms : float
        RMS of ``y - fit`` over the window.
    signal_rms : float
        RMS of ``y`` over the window.
    """

    s: np.ndarray
    amplitude: np.ndarray
    residual_rms: float
    signal_rms: float

    def strongest(self, band_hz: tuple[float, float] | None = None) -> int:
        """Index of the oscillatory exponent (Im s > 0) with the largest amplitude, in ``band_hz``."""
        f = frequency_hz(self.s)
        sel = self.s.imag > 0
        if band_hz is not None:
            lo, hi = _check_band(band_hz)
            sel &= (f >= lo) & (f <= hi)
        idx = np.flatnonzero(sel)
        if idx.size == 0:
            raise ValueError(f"no oscillatory exponent was fitted in the band {band_hz} Hz")
        return int(idx[np.argmax(np.abs(self.amplitude[idx]))])


def matrix_pencil(t: np.ndarray, y: np.ndarray, order: int, pencil: int | None = None) -> PencilFit:
    """Fit ``order`` complex exponentials to a uniformly sampled signal (matrix pencil method).

    Hua & Sarkar (1990): with samples ``y_k`` (``k = 0..N-1``) and pencil parameter ``L``
    (default ``N // 3``), form the Hankel matrix ``H[r, c] = y_{r + c}`` (``N - L`` x ``L + 1``),
    take its rank-``order`` SVD ``U S V^H``, and the eigenvalues ``z`` of
    ``pinv(V1^H) V2^H`` (``V1``/``V2``: ``V`` without its last/first row) are the discrete poles;
    ``s = ln(z) / dt``. The amplitudes follow by linear least squares on the Vandermonde matrix.

    Parameters
    ----------
    t : (N,) uniformly spaced times in s
    y : (N,) real samples (subtract the final value first if the signal has an offset, or add
        one to ``order`` for a constant)
    order : number of exponentials (2 per oscillatory mode, 1 per real one)
    pencil : pencil parameter L, ``order <= L <= N - order``

    Returns
    -------
    PencilFit
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if t.shape != y.shape or t.size < 4:
        raise ValueError(f"t and y must be 1-d arrays of equal length >= 4, got {t.shape} and {y.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("t and y must be finite")
    dt = np.diff(t)
    if np.any(dt <= 0) or np.ptp(dt) > 1e-6 * dt.mean():
        raise ValueError("t must be uniformly spaced and increasing")
    n = y.size
    L = n // 3 if pencil is None else int(pencil)
    if not (1 <= int(order) <= L <= n - int(order)):
        raise ValueError(f"need 1 <= order ({order}) <= pencil ({L}) <= N - order ({n - int(order)})")
    H = np.lib.stride_tricks.sliding_window_view(y, L + 1)  # (n - L, L + 1), H[r, c] = y[r + c]
    _, _, Vh = np.linalg.svd(H, full_matrices=False)
    V = Vh[: int(order)].conj().T  # (L + 1, order)
    V1 = V[:-1]
    V2 = V[1:]
    z = np.linalg.eigvals(np.linalg.pinv(V1) @ V2)
    s = np.log(z.astype(complex)) / dt.mean()
    Z = np.exp(np.outer(t - t[0], s))
    amp, *_ = np.linalg.lstsq(Z, y.astype(complex), rcond=None)
    fit = (Z @ amp).real
    return PencilFit(s=s, amplitude=amp, residual_rms=float(np.sqrt(np.mean((y - fit) ** 2))),
                     signal_rms=float(np.sqrt(np.mean(y ** 2))))


def format_table(ma: ModalAnalysis, count: int = 10, top: int = 3,
                 band_hz: tuple[float, float] | None = ELECTROMECHANICAL_BAND_HZ) -> str:
    """A plain-text table of the least-damped oscillatory modes and the dominant mode."""
    lines = [f"{'#':>4} {'real (1/s)':>12} {'imag (rad/s)':>13} {'f (Hz)':>8} {'damping':>8}  top participating states"]
    for m in ma.least_damped(count=count, top=top):
        parts = ", ".join(f"{name} {p:.2f}" for name, p in m.participation)
        lines.append(f"{m.index:>4} {m.eigenvalue.real:>12.4f} {m.eigenvalue.imag:>13.4f} "
                     f"{m.frequency_hz:>8.3f} {m.damping:>8.4f}  {parts}")
    dom = ma.dominant(band_hz, top=top)
    n_unstable = int(ma.unstable(1e-9).size)
    lines.append(f"states: {ma.n}; eigenvalues with Re > 1e-9: {n_unstable}; "
                 f"max real part {float(ma.representative().real.max()):.4g}")
    if dom is None:
        lines.append(f"dominant mode: none (no oscillatory mode in {band_hz} Hz)")
    else:
        lines.append(f"dominant mode (least-damped in {band_hz} Hz): #{dom.index} "
                     f"{dom.eigenvalue.real:.4f} {dom.eigenvalue.imag:+.4f}j, f {dom.frequency_hz:.3f} Hz, "
                     f"damping {dom.damping:.4f}")
    return "\n".join(lines)


def cli_eig(args) -> int:
    """``torchmpc eig --case NAME --slip S --json FILE``: table on stdout, JSON to FILE.

    The whole-system state matrix (plant with its built-in controls, numerical Jacobian) from
    :func:`envs.linearize.linearize`. The ``--json`` path and the slip are checked first. Errors
    print one line on stderr and return 2 for bad input (case, names, slip, path), 1 for a failed
    computation (``envs.errors.exit_code``); a failed run writes nothing.
    """
    from envs.errors import exit_code
    from envs.paths import check_output_path, write_atomic

    out = getattr(args, "json", None)
    try:
        from envs.linearize import linearize

        if out is not None:
            check_output_path(out, "file")
        slip = getattr(args, "slip", None)
        if slip is not None and not math.isfinite(float(slip)):
            raise ValueError(f"--slip must be a finite number, got {slip!r}")
        model = linearize(getattr(args, "case", "rps"), slip=slip)
        ma = modal_analysis(model.A_full, model.state_names_full)
        slips = ", ".join(f"{g} {1.0 - x[0]:.4f}" for g, k, x in zip(model.gen_names, model.kinds, model.x0) if k == "dfig")
        print(f"case {getattr(args, 'case', 'rps')}; DFIG slip: {slips or 'no DFIG'}")
        print("whole system (numerical Jacobian of the plant with its controls):")
        print(format_table(ma))
        ma_m = modal_analysis(model.A_sys, model.state_names_machine)
        dom_m = ma_m.dominant()
        n_unst = int(ma_m.unstable(1e-9).size)
        i_max = int(np.argmax(ma_m.eigenvalues.real))
        text = "no oscillatory mode in the band" if dom_m is None else (
            f"dominant {dom_m.eigenvalue.real:.4f} {dom_m.eigenvalue.imag:+.4f}j, damping {dom_m.damping:.4f}")
        print(f"machine-only model A1 + A2 M (Eq. 12 + 18; inputs held): {text}; "
              f"{n_unst} eigenvalue(s) with Re > 0, largest {ma_m.eigenvalues[i_max].real:.4f} "
              f"{ma_m.eigenvalues[i_max].imag:+.4f}j")
        if out is not None:
            doc = {
                "case": str(getattr(args, "case", "rps")),
                "slip": model.slip if model.slip is None or isinstance(model.slip, float) else list(model.slip),
                "dfig_slip": {g: float(1.0 - x[0]) for g, k, x in zip(model.gen_names, model.kinds, model.x0)
                              if k == "dfig"},
                "whole_system": ma.to_json(),
                "machine_only": ma_m.to_json(),
            }
            def write(tmp):
                with open(tmp, "w", encoding="utf-8") as fh:
                    json.dump(doc, fh, indent=1)
            write_atomic(out, write)
            print(f"wrote {out}")
        return 0
    except Exception as exc:  # the CLI boundary: one clear line
        print(f"torchmpc eig: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exit_code(exc)


__all__ = [
    "ELECTROMECHANICAL_BAND_HZ",
    "MAX_MODE_CONDITION",
    "Mode",
    "ModalAnalysis",
    "cli_eig",
    "damping_ratio",
    "discrete_to_continuous",
    "format_table",
    "frequency_hz",
    "matrix_pencil",
    "modal_analysis",
    "PencilFit",
]
