"""The ``eig`` study: closed-loop dominant eigenvalues over slip for PI, BDM-MPC and ADM-MPC (Sec. 4.1).

The paper (Sec. 4.1, Fig. 4) plots the dominant eigenvalue pair of the renewable power system with
the rotor-side PI, BDM-MPC and ADM-MPC at the bank slips ``S = 0.2, 0.1, 0.01, -0.1, -0.2`` and
at ``S = -0.02`` (off the bank). This module computes the same quantities for our reconstruction
of the system (``rps``); the method, its choices and the results are written up in
``trainers/studies/eig.md``.

Method
------
**PI.** The plant with its built-in rotor-side PI (``envs/rsc_pi.py``) is continuous-time; its
whole-system state matrix is the numerical Jacobian ``linearize(case, slip=S).A_full`` and the
modes are those of ``envs.modal.modal_analysis``.

**BDM-MPC and ADM-MPC.** For *frozen model weights* ``w`` the controller is affine in the
measurements: the Kalman bank (Eq. 28) with the coupling terms of Eq. 23, the weighted
predictions (Eq. 29) and the unconstrained solution of Eq. 31 are all affine maps (the input
bounds of the trainer's controller are inactive near the operating point; this is checked, see
below). Its state is ``xi = [x_j(k|k) (n models x nxa), u(k-1) (nu), h_x,j(k) (n x nx)]`` and one
call of the real torch controller (``ADMMPC.step(..., learn=False, features=f*)`` /
``BDMMPC.step`` with its Bayesian weighting replaced by the frozen weights, float64) is::

    xi(k) = Phi xi(k-1) + Gam m(k) + c,        u(k) = S_u xi(k)

with ``m(k)`` the plant's flat measurement vector at sample ``k``. ``Phi``, ``Gam``, ``c`` are
obtained by central differences of that call (:func:`controller_affine_map`; exact up to rounding
for an affine map, and :func:`controller_affine_map` verifies the affinity at a random far point).

The plant with the DFIG external (``linearize(case, slip=S, external=[gen])``: ``dx/dt = A x +
B a``, ``m = C x + D a``) is discretised with a zero-order hold at the control sample ``Ts``
(``Ad = e^{A Ts}``, ``Bd = int_0^Ts e^{A s} ds B``, one matrix exponential of ``[[A, B], [0,
0]]``). Timing of the sampled loop (that of ``envs.env.RPSEnv`` and the trainer): the action
``a(k)`` is held over ``[k Ts, (k+1) Ts)``; the measurement at sample ``k`` is taken at the end
of the previous interval with the action then held, ``m(k) = C x(k) + D a(k-1)``; the controller
then computes ``a(k)``. With the closed-loop state ``z(k) = [x(k); xi(k-1)]`` (deviations from
the equilibrium) this gives::

    P  = Phi + Gam D S_u
    z(k+1) = [[Ad + Bd S_u Gam C,  Bd S_u P],
              [Gam C,              P       ]] z(k)

whose eigenvalues ``z`` map to ``s = ln(z)/Ts`` (``envs.modal.discrete_to_continuous``).

**The voltage-oriented frame (default, ``EigConfig.frame_feedback=True``).** The trainer does not
feed the plant's signals to the controller directly: ``trainers.controllers.MPCAdapter``
reconstructs at every sample the terminal-voltage angle from the local measurements (the inverse
of Eq. 3)::

    theta(m) = atan2(Id Ps - Iq Qs, Iq Ps + Id Qs),        phi = theta - theta_ref,

gives the controller the current ``i' = R(-phi) I_T`` and applies ``a = R(phi) u`` (``R(phi) =
[[cos, -sin], [sin, cos]]``, ``Ps, Qs`` and the references are rotation invariant). ``phi``
depends on ``m(k)`` with no memory (the held angle only matters where ``|Ps + j Qs| < 1e-3``), so
the whole map ``m(k) -> a(k)`` is, to first order at the equilibrium ``(xi*, m0)`` (``phi0 =
phi(m0)``; 0 with the default ``theta_ref``; ``J = [[0, -1], [1, 0]]``, ``dR(phi)/dphi = J
R(phi)``, ``g = dtheta/dm``, ``u* = S_sel xi*``)::

    di' = R(-phi0) dI_T - J R(-phi0) I_T0 g dm        (rotating the current)
    da  = R(phi0) du    + J R(phi0) u*    g dm        (rotating the input back)

so ``xi(k) = Phi xi(k-1) + Gam m(k) + c`` with ``Gam = Gam_c[:, y, r] + Gam_c[:, i] (R(-phi0)
E_i - J R(-phi0) I_T0 g)`` (``Gam_c``: the controller's own sensitivities) and the action has a
direct feedthrough::

    a(k) = S_u xi(k) + D_c m(k) + c_a,     S_u = R(phi0) S_sel,     D_c = J R(phi0) u* g.

:func:`adapter_linear_map` obtains ``Phi, Gam, S_u, D_c`` by central differences of
:class:`FrozenAdapter`, which calls the adapter's own ``_gather`` and ``_write_action`` around
the frozen controller step (so it is the trainer's map, not a copy of it); the closed forms above
are the test (``tests/test_eig_frame.py``). ``|D_c| = |u*| |g|`` with ``|g|`` about
``sqrt(2)/|I_T|`` (at ``Qs = 0``): on ``rps`` 0.51 at S = 0.1 (``u*`` 0.11 pu, ``|I_T|`` 0.31 pu),
1.24 at S = 0.2, 0.06 near S = 0 (trainers/studies/eig.md).

*Closed loop with the feedthrough.* Now ``a(k-1) = S_u xi(k-1) + D_c m(k-1)`` depends on the
previous measurement, so it is kept as a state: ``z(k) = [x(k); xi(k-1); a(k-1)]``. From
``m(k) = C x(k) + D a(k-1)``, ``xi(k) = Phi xi(k-1) + Gam m(k)``, ``a(k) = S_u xi(k) + D_c m(k) =
S_u Phi xi(k-1) + K m(k)`` with ``K = S_u Gam + D_c``, and ``x(k+1) = Ad x(k) + Bd a(k)``::

    z(k+1) = [[Ad + Bd K C,  Bd S_u Phi,  Bd K D],
              [Gam C,        Phi,         Gam D ],
              [K C,          S_u Phi,     K D   ]] z(k).

With ``D_c = 0`` the error ``e(k) = a(k-1) - S_u xi(k-1)`` obeys ``e(k+1) = a(k) - S_u xi(k) =
D_c m(k) = 0``: ``nu`` eigenvalues are 0 and on ``e = 0`` (substitute ``a(k-1) = S_u xi(k-1)``)
the matrix is the ``[x; xi(k-1)]`` form above, ``P = Phi + Gam D S_u``. ``frame_feedback=False``
keeps that form with the controller alone on plant-frame signals (the analysis before the frame
feedback was included; it is the adapter's map only when ``D_c`` and the ``Gam`` correction are
neglected, and in the right frame only for ``theta_ref`` = the operating angle). Every result
carries the other linearisation as ``other_linearisation``.

**References.** The MPC's set points ``r = [Psref, Qsref]`` are read from the measurements (the
trainer's adapter does so: ``Psref = Pref(omega_r) - Pr``, the paper's MPPT reference), so the
MPPT feedback through ``omega_r`` and the rotor power is part of the loop, as it is inside the PI
controller.

**Weights.** Each MPC is first run in closed loop on the nonlinear plant at the operating slip
(constant wind, ``envs.env.RPSEnv`` with the trainer's controller adapter
``trainers.controllers.make_controller``, from the adapter's bumpless start at the plant's
operating action) for ``settle_time`` seconds; the weights reached are then frozen:

* BDM-MPC: the Bayesian probabilities after the run (reference-data.md sec. 6 recursion, with its
  exact floor ``p <- (1 - n delta) p + delta``). At a noise-free steady state every member's
  innovation tends to zero (each filter has integrating torque and Qs disturbances), the
  likelihood factors tend to one and the floor mixing pulls the probabilities to the uniform
  distribution with rate ``n delta`` per step: the *limit* of the recursion at a steady operating
  point is the uniform weighting, whatever the slip. The run shows how close it got; the same
  controller is also analysed with the uniform weights (that limit) and with the linear slip
  prior (``per_slip[i]["weights_variants"]``).
* ADM-MPC: the network's weights after the run with online learning (Eq. 34-36), starting from
  the slip-prior initialisation the trainer uses (``init_weights_from_slip``). The network's
  inputs are then frozen at their last values (``features=`` of ``ADMMPC.step``), so the weights
  are constant; the network's sensitivity to its inputs (``dw/dy``) is deliberately excluded (the
  paper's "dominant eigenvalue analyses are based on the steady state", and the innovation
  magnitudes among its inputs are not differentiable at their steady value 0).

**Equilibrium.** :func:`controller_equilibrium` solves for the controller state that holds the
plant at its operating point with the operating action (residual at rounding level: offset-free);
the tests start their nonlinear ring-downs from it.

**Reference without rotor-side control.** ``per_slip[i]["rotor_voltage_held"]``: the modes of
the plant with the DFIG's rotor voltage held at its operating value (``A_full`` of the external
linearisation), also listed in the tables: what either controller has to do.

**Which mode is "dominant".** The paper does not define it. Primary rule (the project's,
``envs.modal``): the least-damped oscillatory mode with frequency in 0.1-3 Hz. Also reported: the
least-damped oscillatory mode overall, and the oscillatory mode in which the plant's DFIG states
(``<gen>.*``: rotor speed, E', converter, turbine) have the largest summed normalised
participation ("DFIG mode").

Public API
----------
``EigConfig``; ``run_eig(config, run_dir) -> metrics``; ``analyse_slip(config, slip) -> dict``;
``pi_modes(case, slip) -> ModalAnalysis``; ``discretise_plant(A, B, Ts) -> (Ad, Bd)``;
``controller_affine_map(ctrl, m0, index, weights=None, features=None) -> AffineMap``;
``adapter_linear_map(adapter, m0, a0, index, weights=None, features=None) -> (AffineMap,
residual)`` (with ``D_c``); ``closed_loop_matrix(Ad, Bd, C, D, amap) -> numpy.ndarray``;
``closed_loop_names(plant_names, amap, action_names)``; ``FrozenController(ctrl, index,
weights=, features=)`` (context manager; ``fc(xi, m) -> xi'``); ``FrozenAdapter(adapter, index,
weights=, features=)`` (context manager; ``fa(xi, m) -> (xi', a)``); ``controller_state(ctrl)``;
``controller_equilibrium(amap, m0, a0) -> (xi, residual)``; ``derived_case(case, sg_control,
folder)``; ``run_experiment(cfg, opts) -> [RunRecord]`` (registered as ``eig``); ``settle(kind, case, slip, ...) ->
SettleResult``; ``select_modes(ma, generator, band_hz) -> dict``; ``PAPER_FIG4``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import scipy.linalg

from envs.modal import ELECTROMECHANICAL_BAND_HZ, ModalAnalysis, modal_analysis

__all__ = ["EigConfig", "AffineMap", "FrozenController", "FrozenAdapter", "adapter_linear_map", "closed_loop_names",
           "frame_table", "controller_state", "SettleResult", "PAPER_FIG4", "run_eig", "analyse_slip", "pi_modes",
           "discretise_plant", "controller_affine_map", "controller_equilibrium", "closed_loop_matrix", "settle", "select_modes",
           "measurement_index", "EigStudyError"]

#: The paper's numbers for Fig. 4 (Sec. 4.1 text; the figure itself is missing from our copy).
#: ``re`` real part (1/s), ``zeta`` damping ratio; None where the text gives nothing.
PAPER_FIG4 = {
    "pi": {"all": {"re_range": (-0.6, -0.5), "zeta_range": (0.08, 0.10)}},
    "adm": {0.2: {"re": -1.04, "zeta": 0.1783}, -0.2: {"re": -1.44, "zeta": 0.2698}, -0.02: {"zeta": 0.2020}},
    "bdm": {-0.02: {"zeta": 0.2154}},
}


#: The DFIG's machine states (paper Eq. 1) used to find the "DFIG mode".
DFIG_MACHINE_STATES = ("omega_r", "Eq", "Ed")


class EigStudyError(RuntimeError):
    """The eig study cannot produce a result (e.g. the settling run ended, the map is not affine)."""


@dataclass(frozen=True)
class EigConfig:
    """Configuration of the ``eig`` study.

    Attributes
    ----------
    case : str
        Built-in case (``rps``).
    generator : str
        The DFIG whose controller is studied (``WF``, the aggregated farm of ``rps``).
    slips : tuple of float
        Operating slips of the table (bank slips and the paper's off-bank ``S = -0.02``).
    extra_slips : tuple of float
        Further slips for the plot only.
    controllers : tuple of str
        Subset of ``pi``, ``bdm``, ``adm``.
    control_dt : float
        Control sample ``Ts``, s (the bank is discretised at it). Default 10 ms, the ``mppt``
        experiment's default (``trainers.experiments.PlantConfig``); 1 ms is ``--set
        control_dt=0.001``.
    settle_time : float
        Length of the closed-loop run (nonlinear plant, constant wind) that gives the weights, s.
    band_hz : tuple of float
        Frequency band of the dominant mode, Hz.
    jacobian_step : float
        Central-difference step of the controller's affine map (pu; exact for an affine map).
    affine_tol : float
        Largest admitted relative error of the affine map at a far random point (checks that no
        bound or nonlinearity is active); beyond it :class:`EigStudyError`.
    settings : trainers.controllers.ControllerSettings
        The MPC settings (horizons, cost weights, learning rate, Bayesian parameters), those of
        the other experiments.
    sg_control : str or None
        None: the case as it is. ``"avr"``: a *sensitivity variant* with every synchronous
        machine's control set to AVR only (no PSS), written as ``case_<sg_control>.json`` into the
        run folder and used instead (not the paper's system: it shows whether the DFIG controller
        moves a weakly damped SG mode).
    frame_feedback : bool
        True (default): linearise the trainer's whole adapter map ``m(k) -> a(k)``, including the
        voltage-oriented frame's rotation and its dependence on the measurements
        (:func:`adapter_linear_map`, feedthrough ``D_c``). False: the controller alone on
        plant-frame signals (:func:`controller_affine_map`), the analysis before the frame
        feedback was included (valid only where the two frames coincide, i.e.
        ``settings.voltage_reference`` None). Each slip's result also carries the other
        linearisation under ``other_linearisation``.
    seed : int
        Seed in the run folder name (the study draws nothing at random except the fixed-seed
        affinity check).
    logdir : str
        Root of the run folders (``<logdir>/eig/<stamp>_<controllers>_s<seed>/``).
    """

    case: str = "rps"
    generator: str = "WF"
    slips: tuple[float, ...] = (0.2, 0.1, 0.01, -0.02, -0.1, -0.2)
    extra_slips: tuple[float, ...] = (0.15, 0.05, -0.05, -0.15)
    controllers: tuple[str, ...] = ("pi", "bdm", "adm")
    control_dt: float = 0.01
    settle_time: float = 2.0
    band_hz: tuple[float, float] = ELECTROMECHANICAL_BAND_HZ
    jacobian_step: float = 1e-5
    affine_tol: float = 1e-7
    settings: "ControllerSettings" = field(default_factory=lambda: _default_settings())
    sg_control: Optional[str] = None
    frame_feedback: bool = True
    seed: int = 0
    logdir: str = "runs"

    def __post_init__(self):
        bad = [c for c in self.controllers if c not in ("pi", "bdm", "adm")]
        if bad:
            raise ValueError(f"controllers: expected a subset of ('pi', 'bdm', 'adm'), got {list(self.controllers)}")
        for name in ("control_dt", "settle_time", "jacobian_step"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive number, got {v!r}")
        if not self.slips:
            raise ValueError("slips: expected at least one operating slip")


def _default_settings():
    from trainers.controllers import ControllerSettings

    return ControllerSettings()


try:  # annotation for the config machinery (trainers.config resolves type hints)
    from trainers.controllers import ControllerSettings  # noqa: E402,F401
except ImportError:  # pragma: no cover - TRAIN's module is a hard dependency at run time
    ControllerSettings = object  # type: ignore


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

    Returns ``{"y": [Ps, Qs], "i": [Iq, Id], "r": [Psref, Qsref], "omega": omega_r}``.
    """
    names = list(names)

    def ix(sig):
        key = f"{generator}.{sig}"
        if key not in names:
            from envs.errors import UnknownNameError
            raise UnknownNameError(f"measurement {key!r} not found; known: {names}")
        return names.index(key)

    return {"y": [ix("Ps"), ix("Qs")], "i": [ix("Iq"), ix("Id")], "r": [ix("Psref"), ix("Qsref")],
            "omega": ix("omega_r")}


# ----------------------------------------------------------------------------- controller side
def _frozen_weights(w):
    """A module standing in for BDM-MPC's Bayesian weighting: ``update(e)`` returns constant weights."""
    import torch

    class FrozenWeights(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("w", torch.as_tensor(np.asarray(w, dtype=float)).reshape(1, -1))

        def update(self, e):
            return self.w.expand(e.shape[0], -1)

        def weights(self):
            return self.w

    return FrozenWeights()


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
            self._saved = c.weighting
            c.weighting = _frozen_weights(self._weights)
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
            self.ctrl.weighting = self._saved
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
    adapter : trainers.controllers.MPCAdapter with one controlled generator (batch 1), float64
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
        self._theta0 = self.adapter._theta.copy()
        self._fc.__enter__()
        self.xi0, self.S_u, self.weights = self._fc.xi0, self._fc.S_u, self._fc.weights
        #: the adapter's PLL (``ControllerSettings.pll_hz``) adds its two states to xi:
        #: ``[..., theta_hat (rad), w_hat (rad/s)]``; ``S_u`` stays the controller's selector of u
        self.pll = getattr(self.adapter, "_pll", None) is not None
        self.n_ctrl = self.xi0.size
        if self.pll:
            self.xi0 = np.concatenate([self.xi0, [float(self.adapter._theta[0]), float(self.adapter._w_pll[0])]])
        return self

    def __call__(self, xi: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ad = self.adapter
        xi = np.asarray(xi, dtype=float)
        _state_put(ad.ctrl, xi[:self.n_ctrl])
        if self.pll:
            ad._theta[:] = xi[self.n_ctrl]
            ad._w_pll[:] = xi[self.n_ctrl + 1]
        else:
            ad._theta[:] = self._theta0
        ad._gather(np.asarray(m, dtype=float))
        u = self._fc.step_signals(ad._ty, ad._ti, ad._tr, ad._ts)
        ad._write_action(u.detach().numpy())
        x = controller_state(ad.ctrl)
        if self.pll:
            x = np.concatenate([x, [float(ad._theta[0]), float(ad._w_pll[0])]])
        return x, ad._action.copy()

    def action_of_state(self, xi: np.ndarray) -> np.ndarray:
        """The action the adapter applies for the controller state ``xi`` after a step: ``u =
        S_sel xi`` rotated by the state's PLL angle (with a PLL, the action depends on the state
        only, no feedthrough from the measurements)."""
        ad = self.adapter
        xi = np.asarray(xi, dtype=float)
        phi = float(xi[self.n_ctrl]) - ad.theta_ref
        ad._cos[0], ad._sin[0] = math.cos(phi), math.sin(phi)
        ad._write_action((self.S_u @ xi[:self.n_ctrl]).reshape(1, -1))
        return ad._action.copy()

    def frame_angle(self) -> float:
        """``theta - theta_ref`` (rad) of the last call (0 without the voltage-oriented frame)."""
        ad = self.adapter
        return float(ad._theta[0] - ad.theta_ref) if ad._rotate else 0.0

    def __exit__(self, *exc) -> None:
        self._fc.__exit__(*exc)
        self.adapter.restore(self._ackpt)
        self.adapter._theta[:] = self._theta0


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
        # every signal the adapter reads (its _gather also reads omega_r for the slip feature)
        used = sorted(set(index["y"]) | set(index["i"]) | set(index["r"]) | {index["omega"]})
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
        if not adapter._rotate:     # the fixed frame: a = u exactly, no feedthrough (the old closed loop)
            D_c, c_a = None, None
        names = _state_names(adapter.ctrl) + (("pll.theta", "pll.omega") if f.pll else ())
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
    ``S_sel`` the way ``_write_action`` applies it to ``u`` (by calling it on unit inputs)."""
    ad = f.adapter
    f(xb, m0)                                  # sets the adapter's cos/sin of phi(m0)
    sel = f.S_u
    out = np.zeros((ad._action.size, sel.shape[1]))
    for j in range(sel.shape[0]):
        e = np.zeros((1, sel.shape[0]))
        e[0, j] = 1.0
        ad._write_action(e)
        out += np.outer(ad._action.copy(), sel[j])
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


# ----------------------------------------------------------------------------- weights
@dataclass(frozen=True)
class SettleResult:
    """What the settling run reached.

    Attributes
    ----------
    adapter : trainers.controllers.MPCAdapter   the controller after the run
    weights : (n,)   the weights of the last step
    features : (M,) or None   ADM-MPC: the network inputs of the last step
    weights_history : (K, n)   weights at every step
    ps_error_rms : float   RMS of Ps - Psref over the last half of the run (pu)
    m_last : (nm,)   the last measurement vector
    """

    adapter: object
    weights: np.ndarray
    features: Optional[np.ndarray]
    weights_history: np.ndarray
    ps_error_rms: float
    m_last: np.ndarray


def settle(kind: str, case: str, slip: float, generator: str, control_dt: float, duration: float,
           settings) -> SettleResult:
    """Run the trainer's ``kind`` controller on the nonlinear plant at ``slip`` (constant wind).

    The env is ``RPSEnv(case, slip=slip, external=[generator], control_dt=control_dt)``; the
    controller is ``trainers.controllers.make_controller(kind, env, settings)`` (bumpless start at
    the plant's operating action; ADM-MPC from the slip prior when ``settings.init_from_slip``).
    """
    import torch

    from envs.env import RPSEnv
    from trainers.controllers import make_controller

    env = RPSEnv(case, slip=slip, external=[generator], control_dt=control_dt, duration=duration + control_dt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        adapter = make_controller(kind, env, settings, case=case)
    obs, _ = env.reset(seed=0)
    idx = measurement_index(env.observation_names, generator)
    n_steps = int(round(duration / control_dt))
    W = np.zeros((n_steps, adapter.n_models))
    err = np.zeros(n_steps)
    for k in range(n_steps):
        a = adapter.act(obs)
        W[k] = adapter.learn_info["weights"].numpy()[0]
        obs, _, term, _, info = env.step(a)
        err[k] = obs[idx["y"][0]] - obs[idx["r"][0]]
        if term:
            raise EigStudyError(f"{kind} at slip {slip}: the settling run terminated at t = {info['t']:.3f} s "
                                f"({info.get('reason')})")
    feats = None
    ctrl = adapter.ctrl
    if kind == "adm":
        feats = ctrl.p_feat.detach().numpy().reshape(-1).copy()
        with torch.no_grad():
            w = ctrl.network(ctrl.p_feat).numpy().reshape(-1)
    else:
        w = ctrl.weighting.weights().detach().numpy().reshape(-1)
    half = err[n_steps // 2:]
    return SettleResult(adapter=adapter, weights=w, features=feats, weights_history=W,
                        ps_error_rms=float(np.sqrt(np.mean(half ** 2))), m_last=np.asarray(obs, dtype=float))


# ----------------------------------------------------------------------------- mode selection
def select_modes(ma: ModalAnalysis, generator: str, band_hz=ELECTROMECHANICAL_BAND_HZ,
                 dfig_states: Sequence[str] = DFIG_MACHINE_STATES) -> dict:
    """The dominant mode (least damped in ``band_hz``), the least damped overall and the DFIG mode.

    ``dfig``: the oscillatory mode in which the DFIG's machine states (``<generator>.omega_r``,
    ``.Eq``, ``.Ed``: the paper's third-order model, Eq. 1) have the largest summed normalised
    participation. Returns JSON-ready dicts (``Mode.to_json`` plus ``dfig_participation``: the
    summed participation of every plant state of the generator, ``machine_participation``: of its
    machine states, ``controller_participation``: of the MPC's states), None where no mode
    qualifies, and ``max_real`` (the largest real part of all eigenvalues, 1/s).
    """
    names = ma.state_names
    gen_mask = np.array([n.startswith(f"{generator}.") for n in names])
    mach_mask = np.array([n in {f"{generator}.{s}" for s in dfig_states} for n in names])
    ctrl_mask = np.array([n.startswith("ctrl.") for n in names])

    def js(m):
        if m is None:
            return None
        d = m.to_json()
        col = ma.participation_abs[:, m.index]
        d["dfig_participation"] = float(col[gen_mask].sum())
        d["machine_participation"] = float(col[mach_mask].sum())
        d["controller_participation"] = float(col[ctrl_mask].sum())
        return d

    dom = ma.dominant(band_hz, top=4)
    ld = ma.least_damped(count=1, top=4)
    osc = ma.oscillatory(None)
    dfig = None
    if osc.size and mach_mask.any():
        share = ma.participation_abs[mach_mask][:, osc].sum(axis=0)
        dfig = ma.mode(int(osc[int(np.argmax(share))]), top=4)
    return {"dominant": js(dom), "least_damped": js(ld[0] if ld else None), "dfig": js(dfig),
            "max_real": float(ma.eigenvalues.real.max())}


# ----------------------------------------------------------------------------- one slip
class _one_torch_thread:
    """Run torch on one thread inside the block (restored after).

    Measured here (2 cores shared): a batched 6x6 ``cholesky_ex`` took 3.6 ms with 2 threads and
    1.8 us with one; the controller's per-step solves are tiny, so one thread is much faster.
    """

    def __enter__(self):
        import torch

        self._n = torch.get_num_threads()
        torch.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        import torch

        torch.set_num_threads(self._n)


def analyse_slip(config: EigConfig, slip: float) -> dict:
    """All requested controllers at one slip: modes and what produced them (JSON-ready)."""
    with _one_torch_thread():
        return _analyse_slip(config, slip)


def _analyse_slip(config: EigConfig, slip: float) -> dict:
    from envs.linearize import linearize

    out: dict = {"slip": float(slip)}
    Ts = float(config.control_dt)
    if "pi" in config.controllers:
        ma, model = pi_modes(config.case, slip)
        out["pi"] = select_modes(ma, config.generator, config.band_hz)
        out["pi"]["n_states"] = ma.n
    mpcs = [k for k in config.controllers if k in ("bdm", "adm")]
    if not mpcs:
        return out
    ext = linearize(config.case, slip=slip, external=[config.generator])
    # reference: the rotor voltage held at its operating value (no rotor-side control at all)
    out["rotor_voltage_held"] = select_modes(modal_analysis(ext.A_full, ext.state_names_full), config.generator,
                                             config.band_hz)
    Ad, Bd = discretise_plant(ext.A_full, ext.B_full, Ts)
    idx = measurement_index(ext.measurement_names, config.generator)
    m0 = np.asarray(ext.y_full0, dtype=float)
    a0 = np.asarray(ext.action0, dtype=float)

    def loop(st, kind, weights, features, frame):
        """(map, Acl, names, modal analysis, equilibrium residual) of one linearisation."""
        if frame == "adapter":
            amap, eq_res = adapter_linear_map(st.adapter, m0, a0, idx, weights=weights, features=features,
                                              step=config.jacobian_step)
        else:
            amap = controller_affine_map(st.adapter.ctrl, m0, idx, weights=weights, features=features,
                                         step=config.jacobian_step)
            if amap.affine_error > config.affine_tol:
                raise EigStudyError(f"{kind} at slip {slip}: the controller map is not affine (relative error "
                                    f"{amap.affine_error:.3g} > {config.affine_tol:g}); an input bound may be active")
            _, eq_res = controller_equilibrium(amap, m0, a0)
        Acl = closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, amap)
        names = closed_loop_names(ext.state_names_full, amap, ext.action_names)
        return amap, Acl, names, modal_analysis(Acl, names, sample_time=Ts), eq_res

    main = "adapter" if config.frame_feedback else "controller"
    other = "controller" if main == "adapter" else "adapter"
    for kind in mpcs:
        t0 = time.perf_counter()
        st = settle(kind, config.case, slip, config.generator, Ts, config.settle_time, config.settings)
        w = st.weights if kind == "bdm" else None
        amap, Acl, names, ma, eq_res = loop(st, kind, w, st.features, main)
        res = select_modes(ma, config.generator, config.band_hz)
        # the other linearisation, for comparison (with / without the frame's rotation feedback)
        amap_o, Acl_o, _, ma_o, _ = loop(st, kind, w, st.features, other)
        aff = (amap if main == "controller" else amap_o).affine_error
        res["other_linearisation"] = {"frame": other, **select_modes(ma_o, config.generator, config.band_hz),
                                      "n_states": int(Acl_o.shape[0])}
        if kind == "bdm":
            # the same controller with other frozen weights: the uniform limit of the Bayesian
            # recursion at a noise-free steady state, and the linear slip prior
            from torchmpc.weighting import slip_prior
            import torch

            prior = slip_prior(torch.tensor([float(slip)], dtype=torch.float64), st.adapter.ctrl.bank.slips)
            variants = {}
            for vname, wv in (("uniform", np.full(st.weights.size, 1.0 / st.weights.size)),
                              ("slip_prior", prior.numpy().reshape(-1))):
                va = loop(st, kind, wv, None, main)[3]
                variants[vname] = {"weights": [float(v) for v in wv], **select_modes(va, config.generator, config.band_hz)}
            out["weights_variants"] = variants
        dc = None if amap.D_c is None else amap.D_c
        res.update({
            "frame": main,
            "frame_feedback": main == "adapter",
            "equilibrium_residual": eq_res,
            "weights": [float(v) for v in amap.weights],
            "weights_settle_start": [float(v) for v in st.weights_history[0]],
            "ps_error_rms_settle": st.ps_error_rms,
            "affine_error": aff,
            "D_c_norm": None if dc is None else float(np.linalg.norm(dc, 2)),
            "theta_ref": None if st.adapter.theta_ref is None else float(st.adapter.theta_ref),
            "n_states": int(Acl.shape[0]),
            "spectral_radius": float(np.max(np.abs(np.linalg.eigvals(Acl)))),
            "seconds": time.perf_counter() - t0,
        })
        out[kind] = res
    return out


# ----------------------------------------------------------------------------- the study
def _paper_row(kind: str, slip: float) -> dict:
    """The paper's number for (controller, slip) with what follows from it (``im`` from re and zeta)."""
    if kind == "pi":
        return {"text": "re -0.5..-0.6, zeta 0.08..0.10 (all slips)"}
    row = PAPER_FIG4.get(kind, {}).get(round(float(slip), 4))
    if not row:
        return {"text": ""}
    out = dict(row)
    if "re" in row and "zeta" in row:
        re_, z = row["re"], row["zeta"]
        out["im"] = abs(re_) * math.sqrt(1 - z * z) / z      # from zeta = -re/|lambda|
        out["text"] = f"{re_:.2f} +/- {out['im']:.2f}j, zeta {z:.4f}"
    else:
        out["text"] = f"zeta {row['zeta']:.4f}"
    return out


LABELS = {"pi": "PI", "bdm": "BDM-MPC", "adm": "ADM-MPC", "rotor_voltage_held": "rotor voltage held (reference)"}


def eig_table(results: Sequence[dict], controllers: Sequence[str], mode: str = "dominant") -> str:
    """Markdown table of one mode kind (``dominant``, ``least_damped``, ``dfig``) over slip."""
    head = "| slip | controller | eigenvalue (1/s) | f (Hz) | damping | top states | paper (Sec. 4.1) |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in results:
        for k in controllers:
            if k not in r:
                continue
            m = r[k].get(mode)
            pap = _paper_row(k, r["slip"])["text"] if mode == "dominant" else ""
            if m is None:
                lines.append(f"| {r['slip']:+.3f} | {LABELS[k]} | none in band | | | | {pap} |")
                continue
            re_, im = m["eigenvalue"]
            tops = ", ".join(f"{n} {p:.2f}" for n, p in m["participation"][:2])
            if r[k].get("max_real", 0.0) > 1e-6:      # say so when the whole system is unstable
                tops += f" (system UNSTABLE: max Re {r[k]['max_real']:+.3f} 1/s)"
            lines.append(f"| {r['slip']:+.3f} | {LABELS[k]} | {re_:.4f} {im:+.4f}j | {m['frequency_hz']:.3f} | "
                         f"{m['damping']:.4f} | {tops} | {pap} |")
    return "\n".join(lines)


def frame_table(results: Sequence[dict], controllers: Sequence[str]) -> str:
    """Markdown table: each MPC's modes with and without the voltage-oriented frame's feedback.

    For the dominant, least-damped and DFIG modes: the study's linearisation (``frame``) next to
    ``other_linearisation``. ``adapter`` = with the rotation feedback (:func:`adapter_linear_map`),
    ``controller`` = the controller alone (:func:`controller_affine_map`).
    """
    def cell(m):
        if m is None:
            return "none"
        re_, im = m["eigenvalue"]
        return f"{re_:.3f} {im:+.3f}j ({m['damping']:.4f})"

    lines = ["| slip | controller | mode | with frame feedback | controller alone (no frame feedback) |",
             "|---|---|---|---|---|"]
    for r in results:
        for k in controllers:
            if k not in ("bdm", "adm") or k not in r or "other_linearisation" not in r[k]:
                continue
            main, oth = r[k], r[k]["other_linearisation"]
            w, wo = (main, oth) if main.get("frame") == "adapter" else (oth, main)
            for mode in ("dominant", "least_damped", "dfig"):
                lines.append(f"| {r['slip']:+.3f} | {LABELS[k]} | {mode} | {cell(w.get(mode))} | {cell(wo.get(mode))} |")
    return "\n".join(lines)


def plot_eigs(results: Sequence[dict], controllers: Sequence[str], path: Path, mode: str = "dominant",
              title: str = "", dpi: int = 80):
    """The chosen mode of every slip in the complex plane (Fig. 4 style: x PI, square BDM, dot ADM)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = {"pi": dict(marker="x", color="k", s=40), "bdm": dict(marker="s", facecolors="none", edgecolors="tab:blue", s=46),
             "adm": dict(marker="o", color="tab:red", s=14)}
    fig, ax = plt.subplots(figsize=(5.2, 3.8), dpi=dpi)
    for k in controllers:
        pts = [(r["slip"], r[k][mode]["eigenvalue"]) for r in results if k in r and r[k].get(mode)]
        if not pts:
            continue
        ax.scatter([p[1][0] for p in pts], [p[1][1] for p in pts], label=LABELS[k], **style[k])
    # paper's ADM-MPC points where the text gives re and zeta
    pp = [(s, _paper_row("adm", s)) for s in (0.2, -0.2)]
    ax.scatter([p["re"] for _, p in pp], [p["im"] for _, p in pp], marker="o", facecolors="none", edgecolors="tab:gray",
               s=40, label="paper ADM-MPC (S = +-0.2, from re and zeta)")
    # the paper's PI cluster: re -0.6..-0.5 with zeta 0.08..0.10 -> |im| = |re| sqrt(1 - z^2) / z
    ims = [abs(r) * math.sqrt(1 - z * z) / z for r in (-0.6, -0.5) for z in (0.08, 0.10)]
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((-0.6, min(ims)), 0.1, max(ims) - min(ims), color="0.8", zorder=0,
                           label="paper PI (re -0.6..-0.5, zeta 0.08..0.10)"))
    ax.set_xlabel("real part (1/s)")
    ax.set_ylabel("imaginary part (rad/s)")
    ax.grid(True, lw=0.3)
    ax.set_title(title or f"{mode} eigenvalue over slip", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path)
    return fig


def derived_case_dict(case: str, sg_control: str) -> dict:
    """``case`` as a dictionary with every synchronous machine's ``control`` set to ``sg_control``."""
    from envs.case import load_case

    data = load_case(case).to_dict()
    for g in data["generators"]:
        if g.get("kind", "sg") == "sg":
            g["control"] = sg_control
    data["name"] = f"{data.get('name', case)}-{sg_control}"
    data["description"] = f"{data.get('description', '')} [eig study variant: SG control {sg_control}]"
    return data


def derived_case(case: str, sg_control: str, folder) -> Path:
    """Write :func:`derived_case_dict` as ``case_<sg_control>.json`` into ``folder``."""
    path = Path(folder) / f"case_{sg_control}.json"
    path.write_text(json.dumps(derived_case_dict(case, sg_control), indent=1))
    return path


def run_eig(config: Optional[EigConfig] = None, run_dir="runs/eig", *, logger=None, progress=None) -> dict:
    """Run the study; write ``metrics.json``, ``eig_table.md``, ``eig.png`` into ``run_dir``
    (:func:`validate` first: a bad configuration raises before ``run_dir`` is created).

    Parameters
    ----------
    config : EigConfig, optional
    run_dir : str or Path
        Output folder (created).
    logger : trainers.logger.RunLogger, optional
        If given: the tables as TensorBoard text (``eig/table_dominant``, ...), the figures as
        images, and ``metrics.json`` through it.
    progress : callable(str), optional
        Called with a short line after each slip.

    Returns
    -------
    dict
        ``metrics.json``: ``results[controller][slip]`` -> ``{"eigenvalue": [re, im], "damping",
        "frequency_hz"}`` of the dominant mode, the full per-slip analysis in ``per_slip``, the
        paper's numbers in ``paper``, the configuration and timing.
    """
    from trainers.config import to_dict

    cfg = validate(config or EigConfig(), out_dir=run_dir)
    out = Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.sg_control is not None:
        cfg = dataclasses.replace(cfg, case=str(derived_case(cfg.case, cfg.sg_control, out)), sg_control=None)
    t0 = time.perf_counter()
    slips = list(cfg.slips) + [s for s in cfg.extra_slips if s not in cfg.slips]
    per_slip = []
    for s in slips:
        r = analyse_slip(cfg, float(s))
        r["in_table"] = float(s) in [float(v) for v in cfg.slips]
        per_slip.append(r)
        if progress is not None:
            dom = {k: r[k]["dominant"] for k in cfg.controllers if k in r}
            progress(f"slip {s:+.3f}: " + "; ".join(
                f"{LABELS[k]} " + ("none" if d is None else f"{d['eigenvalue'][0]:.3f}{d['eigenvalue'][1]:+.3f}j "
                                   f"zeta {d['damping']:.4f}") for k, d in dom.items()))
    results = {}
    for k in cfg.controllers:
        results[k] = {}
        for r in per_slip:
            m = r[k]["dominant"]
            results[k][f"{r['slip']:+.3f}"] = None if m is None else {
                "eigenvalue": m["eigenvalue"], "damping": m["damping"], "frequency_hz": m["frequency_hz"]}
    table_rows = sorted([r for r in per_slip if r["in_table"]], key=lambda r: -r["slip"])
    all_rows = sorted(per_slip, key=lambda r: -r["slip"])
    rows_kinds = list(cfg.controllers) + (["rotor_voltage_held"] if any("rotor_voltage_held" in r for r in per_slip) else [])
    tables = {mode: eig_table(table_rows, rows_kinds, mode) for mode in ("dominant", "least_damped", "dfig")}
    lin = ("MPC linearised with the voltage-oriented frame's feedback (the trainer's whole adapter map)"
           if cfg.frame_feedback else "MPC linearised without the frame feedback (the controller alone)")
    md = ["# eig study: closed-loop modes over slip (paper Sec. 4.1, Fig. 4)", "",
          f"case `{cfg.case}`, generator `{cfg.generator}`, control sample {cfg.control_dt:g} s, weights after "
          f"{cfg.settle_time:g} s of closed loop at each slip; {lin} (method: trainers/studies/eig.md).", "",
          f"## Dominant mode (least-damped oscillatory mode in {cfg.band_hz[0]:g}-{cfg.band_hz[1]:g} Hz)", "",
          tables["dominant"], "", "## Least-damped oscillatory mode overall", "", tables["least_damped"], "",
          "## DFIG mode (largest participation of the DFIG's omega_r, E'q, E'd)", "", tables["dfig"], ""]
    if any(k in ("bdm", "adm") for k in cfg.controllers):
        tables["frame"] = frame_table(table_rows, cfg.controllers)
        md += ["## MPC modes with and without the voltage-oriented frame's feedback", "",
               f"The tables above use the {'whole adapter map (with' if cfg.frame_feedback else 'controller alone (without'} "
               "the rotation feedback); eigenvalue (damping ratio):", "", tables["frame"], ""]
    (out / "eig_table.md").write_text("\n".join(md))
    figs = {"eig": plot_eigs(all_rows, cfg.controllers, out / "eig.png", "dominant",
                             "dominant eigenvalue (0.1-3 Hz) over slip"),
            "eig_dfig": plot_eigs(all_rows, cfg.controllers, out / "eig_dfig.png", "dfig",
                                  "DFIG mode (largest omega_r, E' participation) over slip")}
    metrics = {
        "study": "eig",
        "config": to_dict(cfg),
        "results": results,
        "paper": {k: {f"{s:+.3f}": _paper_row(k, s) for s in cfg.slips} for k in cfg.controllers},
        "per_slip": per_slip,
        "seconds": time.perf_counter() - t0,
    }
    import matplotlib.pyplot as plt

    if logger is not None:
        for mode, tab in tables.items():
            logger.text(f"eig/table_{mode}", tab)
        for name, fig in figs.items():
            logger.figure(f"eig/{name}", fig)
    from trainers.logger import _jsonable

    (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=1, sort_keys=True) + "\n")
    for fig in figs.values():
        plt.close(fig)
    return metrics


#: the controllers of the study (``--controller all``: every one)
CONTROLLERS = ("pi", "bdm", "adm")


def validate(cfg: EigConfig, opts=None, *, out_dir=None) -> EigConfig:
    """The checks of ``torchmpc run eig`` before any work (``trainers.validation``); writes nothing.

    Types (no NaN or infinity), the controllers (``opts.controllers``, ``--controller``: pi, bdm,
    adm, all; they replace ``cfg.controllers``), the case and ``generator`` (a DFIG of it), every
    slip on the MPPT characteristic, ``band_hz`` an increasing pair, ``affine_tol`` positive, the
    ``sg_control`` variant (a valid case), the MPC settings and ``logdir`` (writable, not a file).
    Returns the configuration the study runs.
    With ``out_dir`` (the study's own runner, :func:`run_eig`) that folder is checked
    instead of ``logdir``.
    """
    from trainers.config import ConfigError, check
    from trainers.validation import (check_case, check_name, check_number, check_study_output, check_settings,
                                     check_slip, expand_controllers)

    cfg = check(cfg)
    kinds = expand_controllers(getattr(opts, "controllers", ()) or (), default=cfg.controllers, every=CONTROLLERS)
    cfg = dataclasses.replace(cfg, controllers=kinds)
    case = check_case(cfg.case, "case")
    check_name("DFIG", cfg.generator, [case.generators[k].name for k in case.dfig_idx], "generator")
    for key in ("slips", "extra_slips"):
        for i, s in enumerate(getattr(cfg, key)):
            check_slip(s, f"{key}[{i}]")
    lo, hi = cfg.band_hz
    if not (0.0 <= lo < hi):
        raise ConfigError(f"band_hz: expected 0 <= low < high (Hz), got {list(cfg.band_hz)}")
    check_number(cfg.affine_tol, "affine_tol", minimum=0.0, low_open=True)
    if cfg.sg_control is not None:
        check_case(derived_case_dict(cfg.case, cfg.sg_control), "sg_control")
    check_settings(cfg.settings, case, "settings", [k for k in kinds if k != "pi"])
    check_study_output(cfg.logdir, out_dir)
    return cfg


def run_experiment(cfg: EigConfig, opts=None) -> list:
    """``torchmpc run eig``: one run folder ``<logdir>/eig/<stamp>_<controllers>_s<seed>/``.

    :func:`validate` first; ``opts.controllers`` (``--controller``; ``all`` = pi, bdm, adm)
    overrides ``cfg.controllers``. Writes ``config.json``, ``metrics.json``, ``eig_table.md``,
    ``eig.png``, ``eig_dfig.png`` and TensorBoard events (the tables as text, the figures as
    images). Returns ``[RunRecord]`` for the command line's summary.
    """
    from trainers.config import save_json
    from trainers.experiments import RunRecord
    from trainers.logger import RunLogger, run_dir

    cfg = validate(cfg, opts)
    label = "all" if set(cfg.controllers) == {"pi", "bdm", "adm"} else "-".join(cfg.controllers)
    folder = run_dir(cfg.logdir, "eig", label, cfg.seed)
    save_json(cfg, folder / "config.json")
    show = getattr(opts, "progress", None)
    import sys

    say = (lambda line: print(line, file=sys.stderr)) if (show or (show is None and sys.stderr.isatty())) else None
    with RunLogger(folder) as logger:
        from trainers.config import markdown_table

        logger.text("config", markdown_table(cfg))
        m = run_eig(cfg, folder, logger=logger, progress=say)
    head = {"seconds": m["seconds"]}
    for k in cfg.controllers:
        r = m["results"][k].get("-0.020") or next(iter(m["results"][k].values()))
        if r is not None:
            head[f"{k}_zeta"] = r["damping"]
    return [RunRecord(controller=label, run_dir=folder, metrics=head)]


# Registration in TRAIN's registry (trainers/experiments.py imports this module from
# ``load_studies``; importing it directly registers it too).
try:
    from trainers.experiments import register as _register
except ImportError:  # pragma: no cover - the registry is part of the package
    _register = None
if _register is not None:
    _register("eig", "closed-loop dominant eigenvalues and damping over slip for PI, BDM-MPC, ADM-MPC "
              "(paper Sec. 4.1, Fig. 4)", EigConfig, run_experiment, validate)
