"""The eig study's linear models: the plant discretised at the control sample, the frozen controller
and adapter as affine maps of the measurements, and the closed-loop matrix.

The method is in :mod:`trainers.studies.eig` (module docstring) and ``trainers/studies/eig.md``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import scipy.linalg

from envs.modal import ModalAnalysis, modal_analysis


class EigStudyError(RuntimeError):
    """The eig study cannot produce a result (e.g. the settling run ended, the map is not affine)."""


# ----------------------------------------------------------------------------- plant side
def discretise_plant(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation ``(Ad, Bd)`` of ``dx/dt = A x + B a`` at ``Ts`` seconds.

    One matrix exponential ``expm(Ts [[A, B], [0, 0]]) = [[Ad, Bd], [0, I]]`` (Van Loan).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n, m = A.shape[0], B.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = A
    big[:n, n:] = B
    ex = scipy.linalg.expm(big * Ts)
    return ex[:n, :n], ex[:n, n:]


def pi_modes(case: str, slip: float) -> tuple[ModalAnalysis, object]:
    """Modal analysis of the plant with the built-in rotor-side PI at ``slip`` (``A_full``)."""
    from envs.linearize import linearize

    model = linearize(case, slip=slip)
    return modal_analysis(model.A_full, model.state_names_full), model


def measurement_index(names: Sequence[str], generator: str) -> dict:
    """Indices into the flat measurement vector of the controller's signals of ``generator``.

    Returns ``{"y": [Ps, Qs], "i": [Iq, Id], "r": [Psref, Qsref], "omega": omega_r, "pref": Pref}``
    (``Pref`` is read by the adapter's Ps-reference filter, ``ControllerSettings.ps_reference``).
    """
    names = list(names)

    def ix(sig):
        key = f"{generator}.{sig}"
        if key not in names:
            from envs.errors import UnknownNameError
            raise UnknownNameError(f"measurement {key!r} not found; known: {names}")
        return names.index(key)

    return {"y": [ix("Ps"), ix("Qs")], "i": [ix("Iq"), ix("Id")], "r": [ix("Psref"), ix("Qsref")],
            "omega": ix("omega_r"), "pref": ix("Pref")}


# ----------------------------------------------------------------------------- controller side
@dataclass(frozen=True)
class AffineMap:
    """The controller's one-step map for frozen weights: ``xi+ = Phi xi + Gam m + c``, ``u = S_u xi``.

    Attributes
    ----------
    Phi : (nxi, nxi)
    Gam : (nxi, nm)   columns for every entry of the flat measurement vector
    c : (nxi,)
    S_u : (nu, nxi)   selects ``u(k)`` from ``xi(k)``
    names : tuple of str   names of the ``nxi`` controller states
    affine_error : float   relative error of the map at a far random point (rounding level)
    weights : (n,)   the frozen weights
    D_c : (na, nm) or None
        Direct feedthrough of the measurements into the plant action, ``a(k) = S_u xi(k) + D_c
        m(k) + c_a`` (the voltage-oriented frame's rotation, :func:`adapter_linear_map`). None: the
        controller alone (``a = u = S_u xi``; the closed loop of the pre-frame analysis).
    c_a : (na,) or None   constant of the action map (with ``D_c``)
    xi_lin : (nxi,) or None   the controller state at which the map was linearised (with ``D_c``:
        the equilibrium of :func:`adapter_linear_map`)
    frame : str   ``"controller"`` (:func:`controller_affine_map`) or ``"adapter"``
    """

    Phi: np.ndarray
    Gam: np.ndarray
    c: np.ndarray
    S_u: np.ndarray
    names: tuple
    affine_error: float
    weights: np.ndarray
    D_c: Optional[np.ndarray] = None
    c_a: Optional[np.ndarray] = None
    xi_lin: Optional[np.ndarray] = None
    frame: str = "controller"


def controller_state(ctrl) -> np.ndarray:
    """The controller's state ``xi = [x_j(k|k) (n x nxa), u(k-1) (nu), h_x,j(k) (n x nx)]`` (batch 1), flat."""
    return np.concatenate([ctrl.kalman.x_post.detach().numpy().reshape(-1), ctrl.u_prev.detach().numpy().reshape(-1),
                           ctrl.h_x_prev.detach().numpy().reshape(-1)])


def _state_put(ctrl, xi: np.ndarray) -> None:
    import torch

    B, n, nxa, nx, nu = ctrl.B, ctrl.n, ctrl.bank.nxa, ctrl.bank.nx, ctrl.nu
    t = torch.as_tensor(np.asarray(xi, dtype=float))
    a = B * n * nxa
    ctrl.kalman.x_post = t[:a].reshape(B, n, nxa).clone()
    ctrl.u_prev = t[a:a + B * nu].reshape(B, nu).clone()
    ctrl.h_x_prev = t[a + B * nu:].reshape(B, n, nx).clone()
    ctrl.k.fill_(max(1, int(ctrl.k)))


def _state_names(ctrl, u_names=("Vqr", "Vdr")) -> tuple:
    bank = ctrl.bank
    slips = [float(s) for s in bank.slips]
    xn = ["omega_r", "Eq", "Ed"][:bank.nx] if bank.nx == 3 else [f"x{i}" for i in range(bank.nx)]
    dn = [f"d{i}" for i in range(bank.nxa - bank.nx)]
    names = [f"ctrl.x[S={s:+.2f}].{v}" for s in slips for v in xn + dn]
    names += [f"ctrl.u_prev.{u}" for u in u_names[:ctrl.nu]]
    names += [f"ctrl.h_x[S={s:+.2f}].{v}" for s in slips for v in xn]
    return tuple(names)


class FrozenController:
    """The real torch controller with frozen weights, as a function of its state (context manager).

    Inside the ``with`` block, ``fc(xi, m)`` sets the controller's state to ``xi`` (see
    :func:`controller_state`), makes ONE call of the real controller step with the flat
    measurement vector ``m`` and returns the new state: ``ADMMPC.step(y, i_T, r, learn=False,
    features=f)`` with the network inputs frozen at ``features`` (constant weights), or
    ``BDMMPC.step(y, i_T, r)`` with its Bayesian weighting replaced by the constant ``weights``.
    On exit the controller is restored exactly (``checkpoint`` / ``restore``; BDM-MPC's weighting
    module swapped back).

    Parameters
    ----------
    ctrl : torchmpc.controller.ADMMPC or BDMMPC, batch 1, float64
    index : dict from :func:`measurement_index`
    weights : (n,), BDM-MPC: the frozen model weights
    features : (M,), ADM-MPC: the frozen network inputs
    """

    def __init__(self, ctrl, index: dict, *, weights=None, features=None):
        from torchmpc.controller import ADMMPC

        if ctrl.B != 1:
            raise EigStudyError(f"FrozenController needs a batch-1 controller, got batch {ctrl.B}")
        self.ctrl, self.index = ctrl, index
        self.adm = isinstance(ctrl, ADMMPC)
        if self.adm and features is None:
            raise EigStudyError("ADM-MPC: give the frozen network features")
        if not self.adm and weights is None:
            raise EigStudyError("BDM-MPC: give the frozen model weights")
        self._features, self._weights = features, weights
        self._ckpt = None
        self._saved = None

    def __enter__(self) -> "FrozenController":
        import torch

        c = self.ctrl
        self._ckpt = c.checkpoint()
        self.xi0 = controller_state(c)
        if self.adm:
            self._feat = torch.as_tensor(np.asarray(self._features, dtype=float)).reshape(1, -1)
            with torch.no_grad():
                self.weights = c.network(self._feat).numpy().reshape(-1)
        else:
            # BDMMPC.freeze_weights: the weights held, the step on the torch backend until __exit__
            self._saved = c.backend
            c.freeze_weights(np.asarray(self._weights, dtype=float).reshape(1, -1))
            self.weights = np.asarray(self._weights, dtype=float).reshape(-1)
        a = c.n * c.bank.nxa
        self.S_u = np.zeros((c.nu, self.xi0.size))
        self.S_u[:, a:a + c.nu] = np.eye(c.nu)
        return self

    def __call__(self, xi: np.ndarray, m: np.ndarray) -> np.ndarray:
        import torch

        ix = self.index
        _state_put(self.ctrl, xi)
        m = torch.as_tensor(np.asarray(m, dtype=float))
        y, i_T, r = m[ix["y"]].reshape(1, -1), m[ix["i"]].reshape(1, -1), m[ix["r"]].reshape(1, -1)
        self.step_signals(y, i_T, r)
        return controller_state(self.ctrl)

    def step_signals(self, y, i_T, r, slip=None):
        """ONE step of the frozen controller on the (1, ny), (1, ni), (1, ny) tensors; returns ``u (1, nu)``."""
        c = self.ctrl
        if self.adm:
            res = c.step(y, i_T, r, slip, learn=False, features=self._feat)
        else:
            res = c.step(y, i_T, r, slip)
        return res.u

    def __exit__(self, *exc) -> None:
        if self._saved is not None:
            self.ctrl.unfreeze_weights()
            self.ctrl.backend = self._saved
            self._saved = None
        self.ctrl.restore(self._ckpt)


def controller_affine_map(ctrl, m0: np.ndarray, index: dict, *, weights=None, features=None,
                          step: float = 1e-5, seed: int = 0) -> AffineMap:
    """The affine one-step map of a torch controller with frozen weights (module docstring).

    Central differences of :class:`FrozenController` around the controller's current state and
    ``m0`` (exact up to rounding when the map is affine), then an affinity check at a random
    point 1e-2 away (``AffineMap.affine_error``, relative).

    Parameters
    ----------
    ctrl : torchmpc.controller.ADMMPC or BDMMPC, batch 1, float64
        Left exactly as it was.
    m0 : (nm,) the flat measurement vector around which to difference (any point: the map is affine)
    index : dict from :func:`measurement_index`
    weights : (n,), BDM-MPC: the frozen model weights (replace its Bayesian weighting)
    features : (M,), ADM-MPC: the frozen network inputs (``ADMMPC.step(features=...)``)
    step : central-difference step (pu)
    seed : seed of the random far point of the affinity check

    Returns
    -------
    AffineMap
    """
    with FrozenController(ctrl, index, weights=weights, features=features) as f:
        xi0 = f.xi0
        m0 = np.asarray(m0, dtype=float)
        nxi, nm = xi0.size, m0.size
        Phi = np.zeros((nxi, nxi))
        Gam = np.zeros((nxi, nm))
        for j in range(nxi):
            d = np.zeros(nxi)
            d[j] = step
            Phi[:, j] = (f(xi0 + d, m0) - f(xi0 - d, m0)) / (2 * step)
        used = sorted(set(index["y"]) | set(index["i"]) | set(index["r"]))
        for j in used:   # the controller reads only these measurements; the other columns are 0
            d = np.zeros(nm)
            d[j] = step
            Gam[:, j] = (f(xi0, m0 + d) - f(xi0, m0 - d)) / (2 * step)
        c0 = f(xi0, m0) - Phi @ xi0 - Gam @ m0
        rng = np.random.default_rng(seed)
        xr = xi0 + 1e-2 * rng.standard_normal(nxi)
        mr = m0.copy()
        mr[used] += 1e-2 * rng.standard_normal(len(used))
        ref = f(xr, mr)
        err = float(np.max(np.abs(ref - (Phi @ xr + Gam @ mr + c0))) / max(1.0, float(np.max(np.abs(ref)))))
        return AffineMap(Phi=Phi, Gam=Gam, c=c0, S_u=f.S_u.copy(), names=_state_names(ctrl), affine_error=err,
                         weights=f.weights.copy())


class FrozenAdapter:
    """The trainer's whole controller map ``m(k) -> (xi(k), a(k))`` with frozen weights (context manager).

    ``fa(xi, m) -> (xi_new, a)`` does what ``MPCAdapter.act`` does with the controller's learning
    or Bayesian update frozen (:class:`FrozenController`): the adapter's own ``_gather(m)`` (the
    flat observation ``m`` -> ``y, I_T, r, slip``; in the voltage-oriented frame it reconstructs
    ``theta = atan2(Id Ps - Iq Qs, Iq Ps + Id Qs)`` and rotates ``I_T`` by ``-(theta -
    theta_ref)``), ONE frozen controller step from the state ``xi``, and the adapter's own
    ``_write_action(u)`` (``u`` rotated by ``+(theta - theta_ref)`` into the env action). Calling
    the adapter's methods, not a copy of them, keeps this map and the trainer's from drifting apart.

    The adapter's held angle is reset before every call to its value on entry (it is only used
    where ``|Ps + j Qs| < MPCAdapter.S_MIN``, far from any operating point); the adapter and its
    controller are restored exactly on exit (``adapter.checkpoint()`` / ``restore``).

    Parameters
    ----------
    adapter : trainers.mpc_adapter.MPCAdapter with one controlled generator (batch 1), float64
    index : dict from :func:`measurement_index` (of the env's observation names)
    weights, features : as :class:`FrozenController`
    """

    def __init__(self, adapter, index: dict, *, weights=None, features=None):
        if getattr(adapter, "B", None) != 1:
            raise EigStudyError(f"FrozenAdapter needs an adapter of one generator, got {getattr(adapter, 'B', None)}")
        self.adapter = adapter
        self._fc = FrozenController(adapter.ctrl, index, weights=weights, features=features)

    def __enter__(self) -> "FrozenAdapter":
        self._ackpt = self.adapter.checkpoint()
        self._theta0 = self.adapter.held_angle
        self._fc.__enter__()
        self.xi0, self.S_u, self.weights = self._fc.xi0, self._fc.S_u, self._fc.weights
        #: the adapter's own states (``MPCAdapter.frame_state``) follow the controller's in xi: the
        #: PLL's ``[theta_hat (rad), w_hat (rad/s)]`` (``ControllerSettings.pll_hz``), then the
        #: Ps-reference filter's ``Pr_f (pu)`` (``ps_reference="pi"``); ``S_u`` stays the
        #: controller's selector of u
        names = self.adapter.frame_state_names()
        self.frame_names = names
        self.pll = "pll.theta" in names
        self.pr_filter = "ps_reference.pr_f" in names
        self.n_ctrl = self.xi0.size
        self.xi0 = np.concatenate([self.xi0, self.adapter.frame_state()])
        return self

    def __call__(self, xi: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ad = self.adapter
        xi = np.asarray(xi, dtype=float)
        _state_put(ad.ctrl, xi[:self.n_ctrl])
        if not self.pll:
            ad.held_angle = self._theta0
        ad.set_frame_state(xi[self.n_ctrl:])
        ad.observe(np.asarray(m, dtype=float))
        u = self._fc.step_signals(*ad.signals())
        action = ad.write_action(u.detach().numpy())
        return np.concatenate([controller_state(ad.ctrl), ad.frame_state()]), action

    def action_of_state(self, xi: np.ndarray) -> np.ndarray:
        """The action the adapter applies for the controller state ``xi`` after a step: ``u =
        S_sel xi`` rotated by the state's PLL angle (with a PLL, the action depends on the state
        only, no feedthrough from the measurements)."""
        ad = self.adapter
        xi = np.asarray(xi, dtype=float)
        ad.set_frame_angle(float(xi[self.n_ctrl]) - ad.theta_ref)
        return ad.write_action((self.S_u @ xi[:self.n_ctrl]).reshape(1, -1))

    def frame_angle(self) -> float:
        """``theta - theta_ref`` (rad) of the last call (0 without the voltage-oriented frame)."""
        ad = self.adapter
        return float(ad.held_angle[0] - ad.theta_ref) if ad.rotates else 0.0

    def __exit__(self, *exc) -> None:
        self._fc.__exit__(*exc)
        self.adapter.restore(self._ackpt)
        self.adapter.held_angle = self._theta0


def adapter_linear_map(adapter, m0: np.ndarray, a0: np.ndarray, index: dict, *, weights=None, features=None,
                       step: float = 1e-5) -> tuple[AffineMap, float]:
    """First-order map of the trainer's adapter (controller + voltage-oriented frame) at its equilibrium.

    With the rotation the map ``(xi(k-1), m(k)) -> (xi(k), a(k))`` is affine in ``xi`` (the
    rotation depends on the measurements only) but not in ``m``. It is linearised at the
    equilibrium ``(xi*, m0)`` of the loop holding the plant at its operating point (``m0``, the
    action ``a0`` held)::

        xi(k) = Phi xi(k-1) + Gam m(k) + c,        a(k) = S_u xi(k) + D_c m(k) + c_a

    (here ``S_u = R(theta0 - theta_ref) S_sel``, the identity rotation when ``theta_ref`` is the
    operating angle). Steps (all by calling :class:`FrozenAdapter`): ``Phi`` and ``S_u`` by
    central differences in ``xi`` at ``m0`` (exact: affine in ``xi``), the constant at ``m0``,
    the equilibrium ``xi*`` (``xi* = Phi xi* + b(m0)``, ``S_u xi* = a0``, least squares as
    :func:`controller_equilibrium`), then ``Gam`` and ``D_c`` by central differences in the
    measurements the adapter reads at ``(xi*, m0)`` (truncation error O(step^2)).

    To first order (derivation in the module docstring), with ``phi = theta - theta_ref`` and
    ``J = [[0, -1], [1, 0]]`` (``dR(phi)/dphi = J R(phi)``)::

        Gam = Gam_ctrl[:, y, r] + Gam_ctrl[:, i] (R(-phi0) E_i - J R(-phi0) I_T0 dtheta/dm)
        D_c = J R(phi0) u* dtheta/dm,           u* = S_sel xi*

    Returns
    -------
    (AffineMap, equilibrium_residual)
        ``frame="adapter"``, ``xi_lin = xi*``, ``affine_error`` NaN (not affine; see the tests).
        Without the voltage-oriented frame (``settings.voltage_oriented=False``) ``D_c`` is None:
        the adapter then passes ``u`` through unchanged.
    """
    m0 = np.asarray(m0, dtype=float)
    a0 = np.asarray(a0, dtype=float)
    with FrozenAdapter(adapter, index, weights=weights, features=features) as f:
        xb = f.xi0
        nxi, nm = xb.size, m0.size
        na = f(xb, m0)[1].size
        Phi = np.zeros((nxi, nxi))
        for j in range(nxi):
            d = np.zeros(nxi)
            d[j] = step
            Phi[:, j] = (f(xb + d, m0)[0] - f(xb - d, m0)[0]) / (2 * step)
        b0 = f(xb, m0)[0] - Phi @ xb
        if f.pll:
            # a(k) = R(theta_hat(k) - theta_ref) S_sel xi(k): nonlinear in the state; linearise at
            # the equilibrium (two passes: S_u at the start point, then at the equilibrium found)
            xs = xb
            for _ in range(2):
                S_u = _state_jacobian(f.action_of_state, xs, step)
                a_c = f.action_of_state(xs) - S_u @ xs
                M = np.vstack([np.eye(nxi) - Phi, S_u])
                rhs = np.concatenate([b0, a0 - a_c])
                xs, *_ = np.linalg.lstsq(M, rhs, rcond=None)
            eq_res = float(np.max(np.abs(M @ xs - rhs)))
            S_u = _state_jacobian(f.action_of_state, xs, step)
        else:
            S_u = _action_selector(f, xb, m0)
            M = np.vstack([np.eye(nxi) - Phi, S_u])
            rhs = np.concatenate([b0, a0])
            xs, *_ = np.linalg.lstsq(M, rhs, rcond=None)
            eq_res = float(np.max(np.abs(M @ xs - rhs)))
        # every signal the adapter reads (its _gather also reads omega_r for the slip feature, and
        # Pref for the Ps-reference filter)
        used = sorted(set(index["y"]) | set(index["i"]) | set(index["r"]) | {index["omega"], index["pref"]})
        Gam = np.zeros((nxi, nm))
        D_c = np.zeros((na, nm))
        for j in used:
            d = np.zeros(nm)
            d[j] = step
            xp, ap = f(xs, m0 + d)
            xm, am = f(xs, m0 - d)
            Gam[:, j] = (xp - xm) / (2 * step)
            # a(k) = S_u xi(k) + D_c m(k): the m-derivative of a minus the part through xi(k)
            D_c[:, j] = (ap - am) / (2 * step) - S_u @ Gam[:, j]
        x1, a1 = f(xs, m0)
        c = x1 - Phi @ xs - Gam @ m0
        c_a = a1 - S_u @ x1 - D_c @ m0
        if not adapter.rotates:     # the fixed frame: a = u exactly, no feedthrough
            D_c, c_a = None, None
        names = _state_names(adapter.ctrl) + tuple(f.frame_names)
        return AffineMap(Phi=Phi, Gam=Gam, c=c, S_u=S_u, names=names, affine_error=math.nan,
                         weights=f.weights.copy(), D_c=D_c, c_a=c_a, xi_lin=xs, frame="adapter"), eq_res


def _state_jacobian(fn, x: np.ndarray, step: float) -> np.ndarray:
    """Central-difference Jacobian of ``fn`` (vector -> vector) at ``x``."""
    f0 = fn(x)
    J = np.zeros((f0.size, x.size))
    for j in range(x.size):
        d = np.zeros(x.size)
        d[j] = step
        J[:, j] = (fn(x + d) - fn(x - d)) / (2 * step)
    return J


def _action_selector(f: "FrozenAdapter", xb: np.ndarray, m0: np.ndarray) -> np.ndarray:
    """``S_u = da(k)/dxi(k)`` at ``m0``: the action is ``R(phi(m0)) S_sel xi(k)`` (the rotation of
    the controller's ``u(k) = S_sel xi(k)``; ``S_sel`` from :class:`FrozenController`). The angle
    ``phi(m0)`` is read from the adapter after a call at ``m0``, and ``R`` is applied to
    ``S_sel`` the way ``MPCAdapter.write_action`` applies it to ``u`` (by calling it on unit inputs)."""
    ad = f.adapter
    _, a = f(xb, m0)                           # sets the adapter's rotation to phi(m0)
    sel = f.S_u
    out = np.zeros((a.size, xb.size))          # the adapter's own states after the controller's: no action
    for j in range(sel.shape[0]):
        e = np.zeros((1, sel.shape[0]))
        e[0, j] = 1.0
        out[:, :sel.shape[1]] += np.outer(ad.write_action(e), sel[j])
    return out


def controller_equilibrium(amap: AffineMap, m0: np.ndarray, a0: np.ndarray) -> tuple[np.ndarray, float]:
    """The controller state that holds the plant at rest: ``xi = Phi xi + Gam m0 + c``, ``S_u xi = a0``.

    With the plant at its operating point (measurements ``m0``, action ``a0`` held) the loop is at
    equilibrium iff the controller state is a fixed point of its map whose input is ``a0``. The
    stacked system ``[I - Phi; S_u] xi = [Gam m0 + c; a0]`` is solved by least squares (``I - Phi``
    is singular along the input integrator ``u(k) = u(k-1) + du(k)``, which ``S_u`` pins).

    Returns
    -------
    xi : (nxi,)
    residual : float
        ``max |[I - Phi; S_u] xi - rhs|``: zero (rounding) when an equilibrium with output ``a0``
        exists, i.e. the controller is offset-free at this operating point.
    """
    n = amap.Phi.shape[0]
    m0 = np.asarray(m0, dtype=float)
    a_free = np.asarray(a0, dtype=float)
    if amap.D_c is not None:      # a = S_u xi + D_c m + c_a
        a_free = a_free - amap.D_c @ m0 - amap.c_a
    M = np.vstack([np.eye(n) - amap.Phi, amap.S_u])
    rhs = np.concatenate([amap.Gam @ m0 + amap.c, a_free])
    xi, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    return xi, float(np.max(np.abs(M @ xi - rhs)))


def closed_loop_matrix(Ad: np.ndarray, Bd: np.ndarray, C: np.ndarray, D: np.ndarray, amap: AffineMap) -> np.ndarray:
    """The discrete closed loop ``z(k+1) = Acl z(k)`` (module docstring).

    Without feedthrough (``amap.D_c`` None: the controller alone) ``z = [x(k); xi(k-1)]`` and::

        P = Phi + Gam D S_u,   Acl = [[Ad + Bd S_u Gam C, Bd S_u P], [Gam C, P]].

    With the feedthrough ``a(k) = S_u xi(k) + D_c m(k)`` (the adapter in the voltage-oriented
    frame) the held action ``a(k-1)`` depends on ``m(k-1)`` and becomes a state:
    ``z = [x(k); xi(k-1); a(k-1)]``, ``K = S_u Gam + D_c``::

        Acl = [[Ad + Bd K C, Bd S_u Phi, Bd K D],
               [Gam C,       Phi,        Gam D ],
               [K C,         S_u Phi,    K D   ]].

    With ``D_c = 0`` this has the eigenvalues of the first form plus ``nu`` zeros (module docstring).
    """
    G, S = amap.Gam, amap.S_u
    if amap.D_c is None:
        P = amap.Phi + G @ D @ S
        top = np.hstack([Ad + Bd @ S @ G @ C, Bd @ S @ P])
        bot = np.hstack([G @ C, P])
        return np.vstack([top, bot])
    K = S @ G + amap.D_c
    Ph = amap.Phi
    return np.block([[Ad + Bd @ K @ C, Bd @ S @ Ph, Bd @ K @ D],
                     [G @ C, Ph, G @ D],
                     [K @ C, S @ Ph, K @ D]])


def closed_loop_names(plant_names: Sequence[str], amap: AffineMap, action_names: Sequence[str]) -> tuple:
    """State names of :func:`closed_loop_matrix`'s ``z`` (``hold.<action>`` for ``a(k-1)`` with ``D_c``)."""
    names = tuple(plant_names) + tuple(amap.names)
    if amap.D_c is not None:
        names += tuple(f"hold.{a}" for a in action_names)
    return names
