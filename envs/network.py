"""Network matrices: the bus admittance matrix, its Kron reduction to the generator terminals and
the real (X-Y interleaved) forms used by the paper's Eq. 7-8.

Public API
----------
``build_ybus(case, *, load_admittance_from=None) -> np.ndarray``
    Complex ``(n_bus, n_bus)`` Y-bus in pu on 100 MVA, rows in ``case.buses`` order: lines as pi
    sections (series ``1/(r+jx)``, ``jb/2`` at each end), transformers as a series impedance
    behind an ideal ``t:1`` ratio at the from side, fixed shunts; with
    ``load_admittance_from=pf`` every load is added as the constant admittance
    ``y = (P - jQ) / |V|^2`` at its power-flow voltage (the dynamic network).
``kron_reduce(Y, keep_idx) -> np.ndarray``
    ``Y_kk - Y_ke Y_ee^{-1} Y_ek`` (the network seen from the kept nodes when the others carry no
    injected current).
``ReducedNetwork``
    ``Y_red`` (complex, ``I_inj = Y_red @ V_T``, currents injected *into* the network by the
    generators), ``Y_xy`` (its real form), ``Z_F`` (``inv(Y_xy)`` or None),
    ``reconstruct_voltages(V_gen)``.
``complex_to_real(Y) -> np.ndarray`` and ``real_to_complex(v) / complex_vec_to_real(v)``
    The interleaved real form ``[X1, Y1, X2, Y2, ...]`` with 2x2 blocks ``[[G, -B], [B, G]]``
    (``envs/README.md``, the paper's Eq. 7 layout).

The fault machinery (splitting a line at a fault point) and :func:`envs.faults.reduce_network`
(the dynamic network, optionally faulted, reduced to the generator terminals) live in
:mod:`envs.faults`, which calls :func:`assemble_ybus` with the modified element list and
:func:`reduce_nodal`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from envs.case import Case
from envs.errors import SingularNetworkError


# --------------------------------------------------------------------------------------------
# Elements and assembly
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SeriesElement:
    """A two-node element for :func:`assemble_ybus`: series impedance ``z`` from node ``i``
    (behind an ideal ``ratio:1`` transformer) to node ``j``, and total charging ``b`` split
    ``b/2`` at each end. ``name`` is the branch (or branch-section) name."""

    i: int
    j: int
    z: complex
    b: float = 0.0
    ratio: float = 1.0
    name: str = ""


def case_elements(case: Case, *, exclude: Iterable[str] = ()) -> list[SeriesElement]:
    """The case's branches as :class:`SeriesElement` (in branch order), leaving out the branch
    names in ``exclude`` (open lines)."""
    ex = set(exclude)
    idx = {b.name: k for k, b in enumerate(case.buses)}
    return [SeriesElement(idx[br.from_bus], idx[br.to_bus], br.z, br.b, br.ratio, br.name)
            for br in case.branches if br.name not in ex]


def assemble_ybus(n_nodes: int, elements: Sequence[SeriesElement],
                  shunts: np.ndarray | None = None) -> np.ndarray:
    """Assemble a complex nodal admittance matrix.

    For each element with series admittance ``y = 1/z``, ratio ``t`` and charging ``b``:
    ``Y_ii += y/t^2 + jb/2``, ``Y_jj += y + jb/2``, ``Y_ij = Y_ji -= y/t`` (real ``t``).
    ``shunts`` (length ``n_nodes``, complex pu) is added to the diagonal.
    """
    Y = np.zeros((n_nodes, n_nodes), dtype=complex)
    for e in elements:
        if e.z == 0:
            raise SingularNetworkError(f"branch {e.name!r} has zero series impedance")
        y = 1.0 / e.z
        t = e.ratio
        Y[e.i, e.i] += y / (t * t) + 0.5j * e.b
        Y[e.j, e.j] += y + 0.5j * e.b
        Y[e.i, e.j] -= y / t
        Y[e.j, e.i] -= y / t
    if shunts is not None:
        Y[np.diag_indices(n_nodes)] += shunts
    return Y


def shunt_vector(case: Case, load_admittance_from=None, n_nodes: int | None = None) -> np.ndarray:
    """Diagonal shunt admittances per bus (fixed shunts, plus the loads as constant admittances
    ``(P - jQ)/|V|^2`` and the static generators as ``-(P - jQ)/|V|^2`` at the power-flow
    voltages when ``load_admittance_from`` is a :class:`envs.powerflow.PowerFlowResult`)."""
    n = case.n_bus if n_nodes is None else n_nodes
    ysh = np.zeros(n, dtype=complex)
    for s in case.shunts:
        ysh[case.bus_index(s.bus)] += s.y_pu
    if load_admittance_from is not None:
        V = np.asarray(load_admittance_from.V)
        if V.shape != (case.n_bus,):
            raise ValueError(f"load_admittance_from: expected a power flow of this case with "
                             f"{case.n_bus} bus voltages, got shape {V.shape}")
        for ld in case.loads:
            k = case.bus_index(ld.bus)
            ysh[k] += np.conj(ld.s_pu) / abs(V[k]) ** 2
        for sg in case.static_generators:  # a negative constant-admittance load
            k = case.bus_index(sg.bus)
            ysh[k] -= np.conj(sg.s_pu) / abs(V[k]) ** 2
    return ysh


def build_ybus(case: Case, *, load_admittance_from=None) -> np.ndarray:
    """The complex bus admittance matrix of ``case`` in pu on 100 MVA (bus order of the case).

    Parameters
    ----------
    case : Case
    load_admittance_from : PowerFlowResult, optional
        When given, each load ``P + jQ`` is added as the admittance ``(P - jQ)/|V|^2`` with
        ``|V|`` from this power flow (the constant-admittance loads of the dynamic network).
        Without it, loads are absent (the power flow treats them as constant power).

    Returns
    -------
    np.ndarray
        ``(n_bus, n_bus)`` complex.
    """
    return assemble_ybus(case.n_bus, case_elements(case),
                         shunt_vector(case, load_admittance_from))


# --------------------------------------------------------------------------------------------
# Real forms
# --------------------------------------------------------------------------------------------
def complex_to_real(Y: np.ndarray) -> np.ndarray:
    """Real interleaved form of a complex matrix: block (i, j) = ``[[G, -B], [B, G]]`` with
    ``Y_ij = G + jB``, acting on ``[X1, Y1, X2, Y2, ...]`` (``envs/README.md``)."""
    Y = np.asarray(Y)
    n, m = Y.shape
    R = np.empty((2 * n, 2 * m))
    R[0::2, 0::2] = Y.real
    R[0::2, 1::2] = -Y.imag
    R[1::2, 0::2] = Y.imag
    R[1::2, 1::2] = Y.real
    return R


def complex_vec_to_real(v: np.ndarray) -> np.ndarray:
    """``[v1, v2, ...]`` complex -> ``[Re v1, Im v1, Re v2, Im v2, ...]``."""
    v = np.asarray(v, dtype=complex)
    out = np.empty(v.shape[:-1] + (2 * v.shape[-1],))
    out[..., 0::2] = v.real
    out[..., 1::2] = v.imag
    return out


def real_to_complex_vec(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`complex_vec_to_real`."""
    x = np.asarray(x, dtype=float)
    if x.shape[-1] % 2:
        raise ValueError(f"expected an even last dimension [X1, Y1, ...], got shape {x.shape}")
    return x[..., 0::2] + 1j * x[..., 1::2]


# --------------------------------------------------------------------------------------------
# Kron reduction
# --------------------------------------------------------------------------------------------
def _solve(A: np.ndarray, B: np.ndarray, what: str) -> np.ndarray:
    if A.shape[0] == 0:
        return np.zeros((0, B.shape[1]), dtype=complex)
    try:
        X = np.linalg.solve(A, B)
    except np.linalg.LinAlgError:
        raise SingularNetworkError(f"{what} is singular (an island without a path to ground or "
                                   "a generator?)") from None
    # near-singular: the solve returns garbage; a residual check is cheaper than cond() (an SVD)
    res = np.max(np.abs(A @ X - B)) if X.size else 0.0
    scale = np.max(np.abs(A)) * (np.max(np.abs(X)) if X.size else 0.0) + np.max(np.abs(B), initial=0.0)
    if not np.all(np.isfinite(X)) or res > 1e-8 * max(scale, 1e-300):
        raise SingularNetworkError(f"{what} is singular to working precision (residual {res:.3g})")
    return X


def kron_reduce(Y: np.ndarray, keep_idx: Sequence[int]) -> np.ndarray:
    """Kron reduction ``Y_kk - Y_ke Y_ee^{-1} Y_ek`` onto the nodes ``keep_idx`` (in that order).

    Exact for the currents at the kept nodes when every eliminated node has zero injected
    current. Raises :class:`SingularNetworkError` when ``Y_ee`` is singular.
    """
    Y = np.asarray(Y, dtype=complex)
    n = Y.shape[0]
    keep = np.asarray(keep_idx, dtype=int)
    if len(set(keep.tolist())) != len(keep):
        raise ValueError(f"keep_idx: expected distinct node indices, got {keep.tolist()}")
    if keep.size and (keep.min() < 0 or keep.max() >= n):
        raise ValueError(f"keep_idx: expected indices in [0, {n}), got {keep.tolist()}")
    elim = np.setdiff1d(np.arange(n), keep)
    X = _solve(Y[np.ix_(elim, elim)], Y[np.ix_(elim, keep)], "the eliminated block of the Y-bus")
    return Y[np.ix_(keep, keep)] - Y[np.ix_(keep, elim)] @ X


@dataclass(frozen=True, eq=False)
class ReducedNetwork:
    """The network reduced to the generator terminal buses.

    Attributes
    ----------
    Y_red : np.ndarray
        ``(n_gen, n_gen)`` complex, case generator order: ``I_inj = Y_red @ V_T`` with ``I_inj``
        the currents injected into the network by the generators (system pu on 100 MVA) and
        ``V_T`` the terminal voltages (pu, common X-Y frame, ``V = V_X + j V_Y``).
    Y_xy : np.ndarray
        ``(2 n_gen, 2 n_gen)`` real form of ``Y_red`` on ``[X1, Y1, X2, Y2, ...]``, blocks
        ``[[G, -B], [B, G]]``.
    Z_F : np.ndarray or None
        ``inv(Y_xy)``: the paper's Eq. 7-8 impedance form ``V_F = Z_F I_F`` with 2x2 blocks
        ``[[R_ij, -X_ij], [X_ij, R_ij]]`` of ``Z = inv(Y_red) = R + jX`` (the real form of the
        complex inverse). None when ``Y_xy`` is singular to working precision. Note: the paper
        lists the DFIG nodes first (1..N1) and the SGs after; here the order is always the case
        generator order (``rps``: SG1, SG2, WF).
    Y_full : np.ndarray
        The unreduced nodal matrix (all nodes, including fault nodes; grounded nodes removed
        from the solve but kept in the numbering).
    gen_nodes : tuple[int, ...]
        Node index of each generator terminal in ``Y_full``.
    node_names : tuple[str, ...]
        Names of all nodes: the case buses in case order, then inserted fault nodes.
    grounded : tuple[int, ...]
        Nodes held at zero voltage (bolted faults).
    description : str
        What this network is (``"pre-fault"``, ``"fault on L3-1 at 0.5, R=0"``, ...).
    """

    Y_red: np.ndarray
    Y_xy: np.ndarray
    Z_F: np.ndarray | None
    Y_full: np.ndarray = field(repr=False)
    gen_nodes: tuple[int, ...]
    node_names: tuple[str, ...]
    grounded: tuple[int, ...] = ()
    description: str = ""
    _W: np.ndarray = field(default=None, repr=False)  # V_elim = _W @ V_gen
    _elim: np.ndarray = field(default=None, repr=False)

    @property
    def n_gen(self) -> int:
        return self.Y_red.shape[0]

    @property
    def n_bus(self) -> int:
        """Number of case buses (the first nodes of ``node_names``)."""
        return len(self.node_names) - self.n_extra

    @property
    def n_extra(self) -> int:
        return sum(1 for nm in self.node_names if nm.startswith("@"))

    def currents(self, V_gen: np.ndarray) -> np.ndarray:
        """Generator currents injected into the network, ``Y_red @ V_gen`` (complex)."""
        return self.Y_red @ np.asarray(V_gen, dtype=complex)

    def reconstruct_voltages(self, V_gen: np.ndarray) -> np.ndarray:
        """All node voltages from the generator terminal voltages.

        ``V_e = -Y_ee^{-1} Y_ek V_gen`` for the eliminated nodes, 0 at grounded nodes.

        Parameters
        ----------
        V_gen : array_like
            ``(n_gen,)`` complex terminal voltages (or ``(..., n_gen)`` batched).

        Returns
        -------
        np.ndarray
            ``(..., n_nodes)`` complex, order ``node_names`` (case buses first).
        """
        V_gen = np.asarray(V_gen, dtype=complex)
        if V_gen.shape[-1] != self.n_gen:
            raise ValueError(f"V_gen: expected last dimension {self.n_gen} (one per generator), "
                             f"got shape {V_gen.shape}")
        out = np.zeros(V_gen.shape[:-1] + (len(self.node_names),), dtype=complex)
        out[..., list(self.gen_nodes)] = V_gen
        if self._elim is not None and len(self._elim):
            out[..., self._elim] = V_gen @ self._W.T
        return out


def reduce_nodal(Y_full: np.ndarray, gen_nodes: Sequence[int], node_names: Sequence[str], *,
                 grounded: Sequence[int] = (), description: str = "") -> ReducedNetwork:
    """Reduce a nodal matrix (nodes in ``grounded`` at zero voltage) onto ``gen_nodes``."""
    n = Y_full.shape[0]
    gen_nodes = tuple(int(k) for k in gen_nodes)
    grounded = tuple(sorted(set(int(k) for k in grounded)))
    bad = [node_names[k] for k in grounded if k in gen_nodes]
    if bad:
        raise SingularNetworkError(
            f"a zero-resistance fault at generator terminal {', '.join(bad)} makes the terminal "
            "voltage zero and the reduced admittance infinite; use a positive fault resistance")
    active = np.array([k for k in range(n) if k not in grounded], dtype=int)
    keep = np.array(gen_nodes, dtype=int)
    elim = np.array([k for k in active if k not in gen_nodes], dtype=int)
    Yee = Y_full[np.ix_(elim, elim)]
    W = -_solve(Yee, Y_full[np.ix_(elim, keep)], "the eliminated block of the Y-bus")
    Y_red = Y_full[np.ix_(keep, keep)] + Y_full[np.ix_(keep, elim)] @ W
    Y_xy = complex_to_real(Y_red)
    try:
        Z_F = np.linalg.inv(Y_xy)
        err = np.max(np.abs(Z_F @ Y_xy - np.eye(Y_xy.shape[0])))
        if not np.isfinite(err) or err > 1e-6:
            Z_F = None  # singular to working precision
    except np.linalg.LinAlgError:
        Z_F = None
    return ReducedNetwork(Y_red, Y_xy, Z_F, Y_full, gen_nodes, tuple(node_names), grounded,
                          description, W, elim)


