"""Newton-Raphson power flow in polar coordinates (slack / PV / PQ buses, dense).

Public API
----------
``solve_power_flow(case, tol=1e-10, max_iter=30) -> PowerFlowResult``
``cli_pflow(args) -> int``  (``torchmpc pflow --case rps [--json FILE]``)

Equations
---------
Bus injections ``S = V * conj(Y V)`` with ``Y`` from :func:`envs.network.build_ybus` (lines,
transformers, fixed shunts; loads are constant power here). Specified injections: at every
non-slack bus ``P_spec = sum P_gen + P_sgen - P_load``; at PQ buses ``Q_spec = sum Q_gen + Q_sgen -
Q_load`` (a DFIG in ``q_mode = "pf"`` gives ``Q_gen = P tan(acos pf)``; ``sgen``: the static
generators' constant injections). Unknowns: the angles of all non-slack
buses and the magnitudes of the PQ buses; the slack bus holds ``|V| = v_pu``, angle 0; PV buses
hold ``|V| = v_pu``. Newton step ``J dx = [dP; dQ]`` with the analytic Jacobian
``dS/dtheta = j diag(V) conj(diag(I) - Y diag(V))``,
``dS/d|V| = diag(V) conj(Y diag(V/|V|)) + conj(diag(I)) diag(V/|V|)``, ``I = Y V``.
Converged when ``max(|dP|, |dQ|) <= tol`` (pu on 100 MVA). Reactive limits of PV generators
(``q_min_mvar`` / ``q_max_mvar``) are enforced only with ``enforce_q_limits=True`` (PV -> PQ
switching, no switching back).

Results are in system pu on 100 MVA, with MW/Mvar copies; generator convention (P, Q leave the
generator). Branch flows ``S_from`` / ``S_to`` are the complex powers *entering* the branch at its
from / to end, so ``S_from + S_to`` is the branch loss (charging counted as negative reactive
loss).
"""
from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field

import numpy as np

from envs.case import Case, S_BASE, load_case
from envs.errors import PowerFlowError
from envs.network import build_ybus


@dataclass(frozen=True, eq=False)
class PowerFlowResult:
    """A converged power flow.

    Attributes
    ----------
    case : Case
    V : np.ndarray
        ``(n_bus,)`` complex bus voltages in pu, case bus order, slack angle 0.
    S_bus : np.ndarray
        ``(n_bus,)`` complex net injections ``V conj(Y V)`` in pu on 100 MVA.
    S_load : np.ndarray
        ``(n_bus,)`` complex load consumption per bus in pu (constant power).
    S_gen : np.ndarray
        ``(n_gen,)`` complex generator output in pu on 100 MVA, case generator order.
    branch_names : tuple[str, ...]
    S_from, S_to : np.ndarray
        ``(n_branch,)`` complex power entering each branch at its from / to end, pu.
    iterations : int
        Newton iterations taken.
    max_mismatch : float
        Final ``max(|dP|, |dQ|)`` in pu.
    q_limited : tuple[str, ...]
        Generators held at a reactive limit (``enforce_q_limits=True`` only).
    """

    case: Case = field(repr=False)
    V: np.ndarray
    S_bus: np.ndarray
    S_load: np.ndarray
    S_gen: np.ndarray
    branch_names: tuple[str, ...]
    S_from: np.ndarray
    S_to: np.ndarray
    iterations: int
    max_mismatch: float
    q_limited: tuple[str, ...] = ()

    # ---- convenient views -------------------------------------------------------------------
    @property
    def vm(self) -> np.ndarray:
        """Bus voltage magnitudes in pu."""
        return np.abs(self.V)

    @property
    def va_deg(self) -> np.ndarray:
        """Bus voltage angles in degrees."""
        return np.degrees(np.angle(self.V))

    @property
    def p_gen(self) -> np.ndarray:
        """Generator active power in pu on 100 MVA."""
        return self.S_gen.real

    @property
    def q_gen(self) -> np.ndarray:
        """Generator reactive power in pu on 100 MVA."""
        return self.S_gen.imag

    @property
    def p_gen_mw(self) -> np.ndarray:
        return self.S_gen.real * S_BASE

    @property
    def q_gen_mvar(self) -> np.ndarray:
        return self.S_gen.imag * S_BASE

    @property
    def V_gen(self) -> np.ndarray:
        """Terminal voltage of each generator (complex pu, generator order)."""
        return self.V[list(self.case.gen_bus_idx)]

    @property
    def I_gen(self) -> np.ndarray:
        """Current injected into the network by each generator, ``conj(S_gen / V_gen)``, in
        system pu (complex, the common X-Y frame)."""
        return np.conj(self.S_gen / self.V_gen)

    @property
    def losses(self) -> complex:
        """Total branch losses in pu (``sum(S_from + S_to)``)."""
        return complex(np.sum(self.S_from + self.S_to))

    @property
    def losses_mw(self) -> float:
        return self.losses.real * S_BASE

    def flow(self, branch: str) -> tuple[complex, complex]:
        """``(S_from, S_to)`` of a named branch in pu."""
        k = self.branch_names.index(self.case.branch(branch).name)
        return complex(self.S_from[k]), complex(self.S_to[k])

    # ---- output ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-serialisable summary (MW, Mvar, pu, degrees)."""
        c = self.case
        gen_at = {g.bus: (i, g) for i, g in enumerate(c.generators)}
        buses = []
        for k, b in enumerate(c.buses):
            sg = self.S_gen[gen_at[b.name][0]] if b.name in gen_at else 0j
            buses.append({"name": b.name, "kv": b.kv, "type": b.type, "vm_pu": float(self.vm[k]),
                          "va_deg": float(self.va_deg[k]),
                          "p_gen_mw": float(sg.real * S_BASE), "q_gen_mvar": float(sg.imag * S_BASE),
                          "p_load_mw": float(self.S_load[k].real * S_BASE),
                          "q_load_mvar": float(self.S_load[k].imag * S_BASE)})
        gens = [{"name": g.name, "kind": g.kind, "bus": g.bus, "mva": g.mva,
                 "p_mw": float(self.p_gen_mw[i]), "q_mvar": float(self.q_gen_mvar[i]),
                 "p_pu_sys": float(self.p_gen[i]), "q_pu_sys": float(self.q_gen[i]),
                 "p_pu_own": float(self.p_gen_mw[i] / g.mva), "q_pu_own": float(self.q_gen_mvar[i] / g.mva),
                 "vm_pu": float(abs(self.V_gen[i])), "va_deg": float(np.degrees(np.angle(self.V_gen[i])))}
                for i, g in enumerate(c.generators)]
        branches = [{"name": br.name, "kind": br.kind, "from": br.from_bus, "to": br.to_bus,
                     "p_from_mw": float(self.S_from[k].real * S_BASE),
                     "q_from_mvar": float(self.S_from[k].imag * S_BASE),
                     "p_to_mw": float(self.S_to[k].real * S_BASE),
                     "q_to_mvar": float(self.S_to[k].imag * S_BASE),
                     "loss_mw": float((self.S_from[k] + self.S_to[k]).real * S_BASE)}
                    for k, br in enumerate(c.branches)]
        return {"case": c.name, "s_base_mva": S_BASE, "iterations": self.iterations,
                "max_mismatch_pu": self.max_mismatch, "losses_mw": self.losses_mw,
                "losses_mvar": self.losses.imag * S_BASE,
                "buses": buses, "generators": gens, "branches": branches}

    def report(self) -> str:
        """Readable bus, generator and branch tables."""
        d = self.to_dict()
        out = [f"Power flow of case {self.case.name!r}: converged in {self.iterations} iterations, "
               f"max mismatch {self.max_mismatch:.2e} pu, losses {self.losses_mw:.2f} MW",
               "", f"{'bus':<8}{'kV':>8}{'type':>7}{'|V| pu':>9}{'angle deg':>11}"
               f"{'Pg MW':>10}{'Qg Mvar':>10}{'Pl MW':>10}{'Ql Mvar':>10}"]
        for b in d["buses"]:
            out.append(f"{b['name']:<8}{b['kv']:>8.3f}{b['type']:>7}{b['vm_pu']:>9.4f}{b['va_deg']:>11.3f}"
                       f"{b['p_gen_mw']:>10.2f}{b['q_gen_mvar']:>10.2f}{b['p_load_mw']:>10.2f}{b['q_load_mvar']:>10.2f}")
        out += ["", f"{'generator':<10}{'kind':>6}{'bus':>8}{'MVA':>9}{'P MW':>10}{'Q Mvar':>10}"
                f"{'P pu own':>10}{'Q pu own':>10}{'|V| pu':>9}"]
        for g in d["generators"]:
            out.append(f"{g['name']:<10}{g['kind']:>6}{g['bus']:>8}{g['mva']:>9.1f}{g['p_mw']:>10.2f}"
                       f"{g['q_mvar']:>10.2f}{g['p_pu_own']:>10.4f}{g['q_pu_own']:>10.4f}{g['vm_pu']:>9.4f}")
        out += ["", f"{'branch':<10}{'from':>8}{'to':>8}{'P from MW':>11}{'Q from Mvar':>13}"
                f"{'P to MW':>10}{'loss MW':>9}"]
        for b in d["branches"]:
            out.append(f"{b['name']:<10}{b['from']:>8}{b['to']:>8}{b['p_from_mw']:>11.2f}"
                       f"{b['q_from_mvar']:>13.2f}{b['p_to_mw']:>10.2f}{b['loss_mw']:>9.3f}")
        return "\n".join(out)


def _specified(case: Case) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Specified net injections P, Q (pu), voltage set points, load and static generation per
    bus."""
    n = case.n_bus
    P = np.zeros(n)
    Q = np.zeros(n)
    vset = np.ones(n)
    S_load = np.zeros(n, dtype=complex)
    S_sgen = np.zeros(n, dtype=complex)
    for ld in case.loads:
        S_load[case.bus_index(ld.bus)] += ld.s_pu
    for sg in case.static_generators:
        S_sgen[case.bus_index(sg.bus)] += sg.s_pu
    for g in case.generators:
        k = case.bus_index(g.bus)
        P[k] += g.p_pu
        if g.q_mode == "pf":
            Q[k] += g.q_pf_pu
        else:
            vset[k] = g.v_pu
    return P + S_sgen.real - S_load.real, Q + S_sgen.imag - S_load.imag, vset, S_load, S_sgen


def _newton(case: Case, Y, types, P_spec, Q_spec, vm, va, tol, max_iter, it0=0):
    """Newton-Raphson iterations from (vm, va); returns (V, iterations, mismatch)."""
    pv = [k for k, t in enumerate(types) if t == "PV"]
    pq = [k for k, t in enumerate(types) if t == "PQ"]
    pvpq = pv + pq
    npvpq, npq = len(pvpq), len(pq)
    vm, va = vm.copy(), va.copy()
    V = vm * np.exp(1j * va)

    def mismatch(V):
        S = V * np.conj(Y @ V)
        return np.concatenate([S.real[pvpq] - P_spec[pvpq], S.imag[pq] - Q_spec[pq]])

    F = mismatch(V)
    err = float(np.max(np.abs(F))) if F.size else 0.0
    it = it0
    while err > tol:
        if it - it0 >= max_iter:
            raise PowerFlowError(f"power flow of case {case.name!r} did not converge in {it} "
                                 f"iterations: max mismatch {err:.3e} pu (tolerance {tol:.1e}); "
                                 "the case may be overloaded or infeasible")
        it += 1
        I = Y @ V
        Vn = V / np.abs(V)
        # diag(a) @ M == a[:, None] * M and M @ diag(a) == M * a[None, :] (no dense products)
        dS_dVa = 1j * V[:, None] * np.conj(np.diag(I) - Y * V[None, :])
        dS_dVm = V[:, None] * np.conj(Y * Vn[None, :]) + np.diag(np.conj(I) * Vn)
        J = np.block([[dS_dVa.real[np.ix_(pvpq, pvpq)], dS_dVm.real[np.ix_(pvpq, pq)]],
                      [dS_dVa.imag[np.ix_(pq, pvpq)], dS_dVm.imag[np.ix_(pq, pq)]]])
        try:
            dx = np.linalg.solve(J, -F)
        except np.linalg.LinAlgError:
            raise PowerFlowError(f"power flow of case {case.name!r}: singular Jacobian at iteration "
                                 f"{it} (max mismatch {err:.3e} pu): voltage collapse?") from None
        va[pvpq] += dx[:npvpq]
        vm[pq] += dx[npvpq:npvpq + npq]
        V = vm * np.exp(1j * va)
        F = mismatch(V)
        err = float(np.max(np.abs(F)))
        if not np.isfinite(err) or np.any(vm <= 0):
            raise PowerFlowError(f"power flow of case {case.name!r} diverged at iteration {it} "
                                 f"(max mismatch {err:.3e} pu)")
    return V, it, err


def solve_power_flow(case: Case, tol: float = 1e-10, max_iter: int = 30, *,
                     enforce_q_limits: bool = False) -> PowerFlowResult:
    """Solve the power flow of ``case`` by Newton-Raphson in polar coordinates.

    Parameters
    ----------
    case : Case
    tol : float
        Convergence tolerance on the largest active/reactive mismatch, pu on 100 MVA.
    max_iter : int
        Maximum number of Newton iterations (per solve when limits switch buses).
    enforce_q_limits : bool
        If True, a PV generator whose reactive output leaves ``[q_min_mvar, q_max_mvar]`` is
        fixed at the violated limit (its bus becomes PQ) and the flow is solved again, until no
        PV generator violates its limits (buses are not switched back). The slack generator's
        limits are not enforced. Generators at a limit are listed in ``result.q_limited``.

    Returns
    -------
    PowerFlowResult

    Raises
    ------
    PowerFlowError
        No convergence within ``max_iter`` (message gives the iterations and the mismatch), a
        non-finite iterate or a singular Jacobian (voltage collapse).
    """
    if not (isinstance(tol, (int, float)) and tol > 0):
        raise ValueError(f"tol: expected a positive number, got {tol!r}")
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter: expected a positive integer, got {max_iter!r}")
    Y = build_ybus(case)
    P_spec, Q_spec, vset, S_load, S_sgen = _specified(case)
    types = [b.type for b in case.buses]
    vm = np.where([t != "PQ" for t in types], vset, 1.0)
    va = np.zeros(case.n_bus)
    V, it, err = _newton(case, Y, types, P_spec, Q_spec, vm, va, tol, max_iter)
    limited: list[str] = []
    while enforce_q_limits:
        S = V * np.conj(Y @ V)
        switched = False
        for g in case.generators:
            k = case.bus_index(g.bus)
            if types[k] != "PV":
                continue
            q_mvar = (S[k].imag + S_load[k].imag - S_sgen[k].imag) * S_BASE
            for lim, bad in ((g.q_max_mvar, lambda q, l: q > l + tol * S_BASE),
                             (g.q_min_mvar, lambda q, l: q < l - tol * S_BASE)):
                if lim is not None and bad(q_mvar, lim):
                    types[k] = "PQ"
                    Q_spec[k] = lim / S_BASE + S_sgen[k].imag - S_load[k].imag
                    limited.append(g.name)
                    switched = True
                    break
        if not switched:
            break
        V, it, err = _newton(case, Y, types, P_spec, Q_spec, np.abs(V), np.angle(V), tol, max_iter, it)

    S_bus = V * np.conj(Y @ V)
    S_gen = np.empty(case.n_gen, dtype=complex)
    for i, g in enumerate(case.generators):
        k = case.bus_index(g.bus)
        S_gen[i] = S_bus[k] + S_load[k] - S_sgen[k]
    fb = np.array([case.bus_index(br.from_bus) for br in case.branches], dtype=int)
    tb = np.array([case.bus_index(br.to_bus) for br in case.branches], dtype=int)
    y = np.array([1.0 / br.z for br in case.branches])
    bc = np.array([br.b for br in case.branches])
    t = np.array([br.ratio for br in case.branches])
    Vf, Vt = V[fb], V[tb]
    I_f = (y / t**2 + 0.5j * bc) * Vf - y / t * Vt
    I_t = (y + 0.5j * bc) * Vt - y / t * Vf
    return PowerFlowResult(case, V, S_bus, S_load, S_gen, tuple(br.name for br in case.branches),
                           Vf * np.conj(I_f), Vt * np.conj(I_t), it, err, tuple(limited))


def cli_pflow(args) -> int:
    """``torchmpc pflow --case NAME|FILE [--json FILE]``: print the solution, optionally write
    it as JSON. The output path and the case are checked first. Returns 0; 2 with a message on
    stderr for bad input (a bad case, an unknown name, an unwritable ``--json`` path); 1 for a
    power flow that does not converge (nothing is written then)."""
    from envs.errors import exit_code
    from envs.paths import check_output_path, write_atomic

    out = getattr(args, "json", None)
    try:
        if out is not None:
            check_output_path(out, "file")
        case = load_case(args.case)
        pf = solve_power_flow(case)
    except (ValueError, LookupError, PowerFlowError) as exc:
        print(f"torchmpc pflow: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return exit_code(exc)
    if out is not None:
        def write(tmp):
            with open(tmp, "w") as fh:
                json.dump(pf.to_dict(), fh, indent=2)
        try:
            write_atomic(out, write)
        except OSError as exc:
            print(f"torchmpc pflow: error: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
            return 1
    try:
        print(pf.report())
        sys.stdout.flush()
    except BrokenPipeError:  # e.g. piped into `head`: the reader left, nothing to report
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    return 0
