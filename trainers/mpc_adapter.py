"""``MPCAdapter``: ADM-MPC / BDM-MPC on the env's external generators, batched in one controller
call (the interface and the signals: ``trainers.controller_factory``).

Voltage-oriented frame (``voltage_oriented=True``, default; DFIG only). The plant's [q, d] frame
is fixed at 60 Hz while the ``rps`` system frequency settles off 60 Hz with the farm's power (SG
droop governors, no secondary control), so every DFIG phasor keeps rotating in it and a bank linearised in that frame fails
after tens of degrees (README "Running experiments"). The adapter therefore works in the frame
of the measured terminal voltage: every sample it reconstructs, per DFIG, the angle
``theta(k) = atan2(Vd, Vq)`` from its local measurements ``Ps, Qs, Iq, Id``
(``trainers.plant_banks.voltage_angle``, the inverse of Eq. 3; held at its last value while
``sqrt(Ps^2 + Qs^2) = |V_T||I_T| < S_MIN = 1e-3`` pu, where the inverse is singular), feeds the
controller the current ``R(-(theta - theta_ref)) I_T`` and applies ``R(+(theta - theta_ref)) u``
(``R`` as in ``trainers.plant_banks.rotation``). The bank is built with every member in its own
voltage-oriented frame with its operating voltage at ``theta_ref`` (``build_bank(...,
voltage_angle=theta_ref)``), so the members and the controller frame agree on where the
terminal voltage is. ``theta_ref`` is ``ControllerSettings.voltage_reference`` if given (0 = V_T on
the q axis), by default the measured angle of the first controlled DFIG at the
plant's operating point at construction: at that point the controller frame *is* the plant frame
(the bumpless start stays valid there; ``trainers.studies.eig`` linearises the whole adapter map,
the angle feedback included, ``FrozenAdapter``).
Up to this constant rotation it is the frame with ``V_T`` on the q axis. ``Ps, Qs`` are rotation
invariant; the box bounds below act on the rotated components. ``voltage_oriented=False``: the
fixed-frame controller (for comparison).

Angle tracking (``pll_hz``). Used directly, the sample's reconstructed angle feeds the
measurements straight through to the action (``a = R(theta(m)) u``: a feedthrough ``D_c =
J R u* dtheta/dm`` of order ``|u*|``, largest at the extreme slips); at a 10 ms sample that
destabilises the loop's 10-12 Hz E' modes for some weights (``trainers/studies/eig.md``). With
``pll_hz`` set, a type-2 phase-locked loop tracks the reconstructed angle instead, per sample
``Ts``::

    pred = theta_hat + Ts w_hat,   e = wrap(theta_meas - pred)   (e = 0 while |Ps + jQs| < S_MIN)
    theta_hat = pred + kp Ts e,    w_hat = w_hat + ki Ts e,     kp = sqrt(2) wn, ki = wn^2

(``wn = 2 pi pll_hz``, damping 1/sqrt 2; the forward-Euler form of ``dtheta/dt = w + kp e``,
``dw/dt = ki e``), and the rotation uses ``theta_hat``. Type 2: a constant frequency offset (an
angle ramp) is tracked with zero steady-state error, and ``w_hat`` estimates the offset. Its
two states are in the checkpoint and in the eig study's controller state. At a 1 ms sample the
PLL is the destabilising choice instead (a 133 Hz mode at S = -0.2) and the raw angle is stable;
``pll_hz="auto"`` (default) therefore uses the PLL at samples of ``PLL_AUTO_MIN_DT`` and longer
only (``resolve_pll_hz``; the adapter's ``pll_hz`` attribute holds the resolved value).

Ps reference (``ps_reference``). The plant gives an external DFIG ``Psref = Pref - Pr`` with the
rotor power ``Pr`` unfiltered, which depends on the MPC's own last action (it swings by about
1 pu within a few ms in a fault). With ``ps_reference="pi"`` (default) the adapter forms the
reference as the rotor-side PI does (``envs/rsc_pi.py``): ``Psref = Pref - Pr_f``, ``Pr = Pref -
Psref_plant`` through the PI's first-order filter of time constant ``T_pr`` (``RSCPIParams.t_pr``,
10 ms), discretised at the control sample ``Ts``::

    Pr_f(k) = a Pr_f(k-1) + (1 - a) Pr(k),    a = exp(-Ts / T_pr)

(pole ``a`` per sample, unit DC gain), starting at the operating point's ``Pr``; ``Pr_f`` is in
the checkpoint.

Input bounds: box bounds ``|Vqr|, |Vdr| <= v_rotor_max`` (pu, stator referred) over the control
horizon. Default 0.5 pu: an ASSUMPTION standing for the rotor-side converter's voltage limit (the
paper gives none; the plant has none). At the bank's slips the steady rotor voltage is
``|u_op| <= 0.22 pu`` (slip +-0.2), so 0.5 pu leaves a factor 2 for transients.

Robust online learning (ADM-MPC): the update with ``y(k)`` is taken by ``ADMMPC.learn_guarded``
before the step. A non-finite gradient (what ``ADMMPC.learn`` refuses with
``torchmpc.errors.NonFiniteError``) skips the update; so does a gradient whose norm exceeds
``grad_limit``: the gradient is tested before the optimiser step, so a skipped update leaves the
parameters and the momentum buffer as they were. A non-finite measurement ``y`` is a
non-finite skip as well. Each skip is counted (``skipped_nonfinite``, ``skipped_limit``) and the
run goes on.

Sign matrix of the plant Jacobian (Eq. 36): ``torchmpc.learning.jacobian_sign`` requires one sign
pattern over the bank. On ``rps`` at a 1 ms sample the one-step gains ``H_j G_j`` do NOT share
one: ``dQs/dVqr`` changes sign at S = -0.2 (-0.108 ... -0.014 for S = 0.2 ... -0.1, +0.030 at
-0.2; ``tests/test_plant_banks.py``); the 10 ms step response (``horizon``, Np = 10) shares
``[[+, +], [-, +]]``, and at a 10 ms sample the one-step gains share it too. (The DC gains of the
members with a right-half-plane mode, S = -0.1 and -0.2, have other signs.) ``gain_kind="auto"``
(default) takes the first of ``one_step``, ``horizon``, ``dc`` whose pattern is common to the
bank and records it in ``adapter.gain_kind``: ``horizon`` on ``rps`` at 1 ms, ``one_step`` at
10 ms. If none is common (a turbine of ``rps-farm`` at 10 ms: dQs/dVqr is +0.20 at S = 0.2 and
negative at the other four slips; and ``rps`` in the voltage-oriented frame at 10 ms, where
dQs/dVqr is +0.12 at S = 0.2 and negative at the other slips for ``theta_ref`` = 13.6 deg, the
slip-0.1 operating point: the gains above are those of the fixed frame) the entry-wise majority
sign of the one-step gains is used
(``"one_step-majority"``); the adapter gives the controller the sign matrix it picked
(``ControllerConfig.jacobian_sign``), so the ADMMPC constructor does not derive its own.
"""
from __future__ import annotations

import math
import warnings
from typing import Optional

import numpy as np

from .adapter import Adapter
from .controller_settings import DEFAULT_ETA, ControllerError, ControllerSettings, resolve_pll_hz

__all__ = ["MPCAdapter"]


def _pick_sign(bank, wanted: str):
    """``(gain_kind, S)``: the plant-Jacobian sign matrix for the learning rule (module docstring).

    ``auto``: the first of one_step, horizon, dc whose sign pattern is common to the bank; if none
    is, the entry-wise majority sign of the one-step gains (ties: the sign of their mean), kind
    reported as ``"one_step-majority"``. An explicit kind must have a common pattern.
    """
    import torch

    from torchmpc.errors import ModelBankError
    from torchmpc.learning import jacobian_sign, one_step_gains

    kinds = ("one_step", "horizon", "dc") if wanted == "auto" else (wanted,)
    for k in kinds:
        try:
            return k, jacobian_sign(one_step_gains(bank, k))
        except ModelBankError:
            if wanted != "auto":
                raise ControllerError(f"gain_kind {wanted!r}: the bank's gains do not share one sign pattern; "
                                      "use gain_kind='auto'") from None
    g = one_step_gains(bank, "one_step")
    votes = torch.sign(g).sum(0)
    S = torch.where(votes != 0, torch.sign(votes), torch.sign(g.mean(0)))
    return "one_step-majority", S


class MPCAdapter(Adapter):
    """``adm`` / ``bdm`` on the env's external generators, batched in one controller call.

    Parameters
    ----------
    kind : "adm" or "bdm"
    env : envs.env.RPSEnv
        Built with ``external=external_generators(case, settings)``.
    settings : ControllerSettings
    case : str or Case, optional
        The case the bank is linearised on (default: the env plant's case name).
    """

    #: |Ps + j Qs| (pu) below which the measured voltage angle is held (module docstring).
    S_MIN = 1e-3

    def __init__(self, kind: str, env, settings: ControllerSettings, case=None):
        import torch

        from torchmpc.controller import ADMMPC, BDMMPC, ControllerConfig
        from torchmpc.estimation import NoiseModel

        from .plant_banks import build_bank

        self.kind = kind
        self.settings = settings
        names = list(env.action_names)
        if not names:
            raise ControllerError(f"controller {kind!r} needs external generators, the env has none")
        gens = []
        for n in names:
            g = n.split(".")[0]
            if g not in gens:
                gens.append(g)
        self.generators = gens
        plant = env.plant
        kinds = {g: k for g, k in zip(plant.gen_names, plant.gen_kinds)}
        gkinds = {kinds[g] for g in gens}
        if len(gkinds) != 1:
            raise ControllerError(f"one controller drives one machine kind; got {gens} of kinds {sorted(gkinds)}")
        self.machine = gkinds.pop()
        case = case if case is not None else getattr(plant.case, "name", "rps")
        slips = settings.bank_slips if (self.machine == "dfig" or plant.dfig_units) else None
        if self.machine == "sg" and not plant.dfig_units:
            slips = None
        # index arrays into the flat observation / action vectors (one fancy index per signal)
        sl = env.observation_slices
        mn = plant.measurement_names

        def idx(*sig):
            return np.array([[sl[g].start + mn[g].index(s) for s in sig] for g in gens], dtype=np.intp)

        an = list(env.action_names)
        if self.machine == "dfig":
            self._iy, self._ii, self._ir = idx("Ps", "Qs"), idx("Iq", "Id"), idx("Psref", "Qsref")
            self._iw = idx("omega_r")[:, 0]
            self._ipref = idx("Pref")[:, 0]
            self._ia = np.array([[an.index(f"{g}.Vqr"), an.index(f"{g}.Vdr")] for g in gens], dtype=np.intp)
        else:
            from .plant_banks import SG_MODELS

            self._iy = idx("Pe", "Qe", *SG_MODELS[settings.sg_model][1])   # + measured omega ("speed")
            self._ii, self._ir = idx("Iq", "Id"), None
            self._iw = idx("omega")[:, 0]
            self._ia = np.array([[an.index(f"{g}.Efd")] for g in gens], dtype=np.intp)
        # the plant's operating measurement and action of these generators (a bumpless start)
        a0 = np.asarray(plant.action0, dtype=float)
        obs0 = plant.measure_flat(0.0, plant.x0, a0 if a0.size else None)
        B = len(gens)
        self.B = B
        # the Ps reference formed as the PI's (module docstring, "Ps reference"): the filter pole
        # per sample (None: the plant's unfiltered reference) and the filtered rotor power
        self._pr_keep = None
        self._pr_f = np.zeros(B)
        if self.machine == "dfig" and settings.ps_reference == "pi":
            units = {u.name: u for u in plant.dfig_units}
            t_pr = {float(units[g].rp.t_pr) for g in gens}
            if len(t_pr) != 1:
                raise ControllerError(f"one controller needs one Pr filter time constant; got {sorted(t_pr)} for {gens}")
            self._pr_keep = math.exp(-float(env.control_dt) / t_pr.pop())
            self._pr_f[:] = obs0[self._ipref] - obs0[self._ir[:, 0]]
        self._rotate = bool(settings.voltage_oriented and self.machine == "dfig")
        if self._rotate:
            from .plant_banks import voltage_angle

            ps, qs = obs0[self._iy[:, 0]], obs0[self._iy[:, 1]]
            iq, id_ = obs0[self._ii[:, 0]], obs0[self._ii[:, 1]]
            self._theta = np.where(np.hypot(ps, qs) >= self.S_MIN, voltage_angle(ps, qs, iq, id_), 0.0)
            ref = settings.voltage_reference
            if ref is not None and not math.isfinite(float(ref)):
                raise ControllerError(f"voltage_reference: expected a finite angle in rad or None, got {ref!r}")
            self.theta_ref = float(self._theta[0]) if ref is None else float(ref)
        else:
            self._theta = np.zeros(B)
            self.theta_ref = None
        self._cos, self._sin = np.ones(B), np.zeros(B)
        # the PLL (pll_hz): estimated angle in self._theta, estimated frequency offset (rad/s) here
        self._w_pll = np.zeros(B)
        self._pll = None
        self.pll_hz = resolve_pll_hz(settings.pll_hz, float(env.control_dt)) if self._rotate else None
        if self.pll_hz is not None:
            wn, Ts = 2 * math.pi * float(self.pll_hz), float(env.control_dt)
            self._pll = (math.sqrt(2.0) * wn * Ts, wn * wn * Ts, Ts)     # (kp Ts, ki Ts, Ts)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # the bank's RHP-member warnings are in bank_info.warnings
            extra = {} if self.machine == "dfig" else {"sg_model": settings.sg_model}
            bank, info = build_bank(case, gens[0], slips=slips, Ts=env.control_dt, Np=settings.Np, Nu=settings.Nu,
                                    voltage_angle=self.theta_ref, **extra)
        self.bank, self.bank_info = bank, info
        self.n_models = bank.n
        if kind == "adm":
            self.gain_kind, self.J_sign = _pick_sign(bank, settings.gain_kind)
        else:
            self.gain_kind, self.J_sign = "n/a", None
        nu = bank.nu
        lim = settings.v_rotor_max if self.machine == "dfig" else 0.0
        bounds = dict(u_min=tuple([-lim] * nu), u_max=tuple([lim] * nu)) if lim > 0 else {}
        if self.machine == "sg" and settings.efd_limits == "exciter":
            eps = [u.ep for u in plant.sg_units if u.name in gens]
            bounds = dict(u_min=(max(float(e.efd_min) for e in eps),), u_max=(min(float(e.efd_max) for e in eps),))
        W_y = tuple(settings.W_y)[:bank.ny]
        W_y = W_y + (0.0,) * (bank.ny - len(W_y))   # extra measured outputs (sg_model="speed"): filter only
        self.move_weight = self._move_weight(settings, plant, case, gens[0], info, float(obs0[self._iw[0]]),
                                             float(env.control_dt), nu)
        W_u = self.move_weight["W_u"]
        oc = None
        lim_i = settings.rotor_current_limit_pu if self.machine == "dfig" else None
        if lim_i == "auto":
            frts = [u.frt for u in plant.dfig_units if u.name in gens]
            lim_i = min(float(f.i_rotor_max) for f in frts) if all(f.enabled for f in frts) else None
        if lim_i is not None:
            from .plant_banks import rotor_current_constraint

            oc = rotor_current_constraint(info, float(lim_i))
        cfg = ControllerConfig(W_y=W_y, W_u=W_u, eta=DEFAULT_ETA if settings.eta is None else settings.eta, alpha=settings.alpha, path=settings.path,
                               W_x=tuple(settings.W_x), x_states=tuple(settings.x_ref_states),
                               n_hidden=settings.n_hidden, gain_kind="one_step",
                               bayes_K=settings.bayes_K, bayes_delta=settings.bayes_delta, seed=settings.seed,
                               prior_width=settings.prior_width if kind == "adm" else None,
                               output_bound=settings.output_bound if kind == "adm" else None,
                               output_constraint=oc, backend=settings.backend, **bounds,
                               jacobian_sign=None if self.J_sign is None else tuple(map(tuple, self.J_sign.tolist())))
        self.config = cfg
        noise = NoiseModel(q_machine=settings.q_machine, q_disturbance=settings.q_disturbance, r=settings.r_noise)
        # preallocated buffers shared with torch (torch.from_numpy: no copies per step)
        self._y = np.zeros((B, bank.ny))
        self._i = np.zeros((B, bank.ni))
        self._r = np.zeros((B, bank.ny))
        self._w = np.zeros(B)
        self._s = np.zeros(B)
        self._ty, self._ti, self._tr, self._ts = (torch.from_numpy(a) for a in (self._y, self._i, self._r, self._s))
        # per machine, the observation indices (y, I_T, r or None, omega) and the action indices
        self._obs_index = [(iy, ii, None if self._ir is None else ir, iw) for iy, ii, ir, iw in zip(
            self._iy.tolist(), self._ii.tolist(), [None] * B if self._ir is None else self._ir.tolist(),
            self._iw.tolist())]
        self._pref_index = self._ipref.tolist() if self._pr_keep is not None else None
        self._act_index = self._ia.tolist()
        if self._ir is None:   # SG: regulate around the member nearest the case dispatch
            j = int(np.argmin(np.abs(np.asarray(info.slips))))
            self._r[:] = np.asarray(info.y_op[j])
        self._action = np.zeros(len(an))
        # u0: the plant's operating action of these generators in the controller frame
        u0a = a0[self._ia].copy()
        if self._rotate:
            c, sn = np.cos(self._theta - self.theta_ref), np.sin(self._theta - self.theta_ref)
            u0a = np.stack((c * u0a[:, 0] + sn * u0a[:, 1], -sn * u0a[:, 0] + c * u0a[:, 1]), 1)
        u0 = torch.from_numpy(u0a)
        if kind == "adm":
            self.ctrl = ADMMPC(bank, batch=B, config=cfg, noise=noise, u0=u0)
        else:
            self.ctrl = BDMMPC(bank, batch=B, config=cfg, noise=noise, u0=u0)
        self._torch = torch
        # the held reference over the horizon (B, Np, ny): a view of the reference buffer (what
        # ADMMPC.step makes of a (B, ny) reference), for step_trusted
        self._tR = self._tr.unsqueeze(1).expand(B, self.ctrl.Np, bank.ny)
        if kind == "adm" and settings.init_from_slip:
            self._gather(obs0)
            self.ctrl.init_weights_from_slip(self._ts.clone(), self._ty.clone(), self._tr.clone())
        if kind == "bdm" and settings.init_from_slip:
            from torchmpc.weighting import slip_prior

            self._gather(obs0)
            prior = slip_prior(self._ts.clone(), bank.slips, "linear")
            prior = (1 - 0.05) * prior + 0.05 / bank.n          # the same mix as ADM's init
            self.ctrl.weighting.reset(prior)
        self._info = {"weights": None, "loss": None, "innovations": None, "grad_norm": math.nan,
                      "skipped": 0, "skipped_nonfinite": 0, "skipped_limit": 0, "updates": 0,
                      "qp_fallbacks": 0}
        # the bounded MPC's count of safe fallbacks (torchmpc.mpc) already seen by act()
        self._mpc = self.ctrl.mpc
        self._qp_seen = self._mpc.qp_fallbacks
        self.last_error: Optional[str] = None
        self.dt = float(env.control_dt)
        self._warm = False

    def _move_weight(self, settings, plant, case, generator, info, omega0: float, Ts: float, nu: int) -> dict:
        """The move weights (``W_u``, a tuple) and how they were chosen (``ControllerSettings.W_u``):
        a given tuple as it is; ``"matched"`` on a DFIG the weight whose Ps rise time equals the
        PI's outer power loop at this sample on the bank member nearest the operating slip
        ``1 - omega0`` (``trainers.move_weight.matched_move_weight``); on an SG
        :data:`~trainers.controller_settings.SG_MOVE_WEIGHT`."""
        from .controller_settings import SG_MOVE_WEIGHT

        if settings.W_u != "matched":
            return {"W_u": tuple(float(w) for w in settings.W_u)[:nu], "rule": "given"}
        if self.machine != "dfig":
            return {"W_u": (SG_MOVE_WEIGHT,) * nu, "rule": "sg-fixed"}
        from .move_weight import matched_move_weight, pi_power_time_constant

        s0 = 1.0 - omega0
        member = min((float(s) for s in info.slips), key=lambda s: abs(s - s0))
        m = matched_move_weight(case, generator, member, Ts, settings.Np, settings.Nu,
                                pi_power_time_constant(plant, generator))
        return {**m, "W_u": (m["W_u"],) * nu, "rule": "matched"}

    # ------------------------------------------------------------------ hot path
    def _gather(self, obs: np.ndarray) -> None:
        """This sample's controller inputs from the flat observation into the buffers shared with
        torch (``y``, ``I_T``, ``r``, ``slip``), on Python floats (a few times cheaper than numpy
        on arrays of a few elements); in the voltage-oriented frame the held angle (or the PLL)
        is updated and ``I_T`` rotated by ``-(theta - theta_ref)`` (:meth:`_rotate_current`)."""
        o = np.asarray(obs, dtype=float).tolist()
        y, i, r, w, s = self._y, self._i, self._r, self._w, self._s
        rotate = self._rotate
        for b, (iy, ii, ir, iw) in enumerate(self._obs_index):
            for j, k in enumerate(iy):
                y[b, j] = o[k]
            if ir is not None:
                for j, k in enumerate(ir):
                    r[b, j] = o[k]
                if self._pref_index is not None:     # Psref = Pref - Pr_f (module docstring)
                    pref = o[self._pref_index[b]]
                    keep, prf = self._pr_keep, float(self._pr_f[b])
                    prf = keep * prf + (1.0 - keep) * (pref - r[b, 0])
                    self._pr_f[b] = prf
                    r[b, 0] = pref - prf
            wb = o[iw]
            w[b] = wb
            s[b] = 1.0 - wb
            if rotate:
                i[b, 0], i[b, 1] = self._rotate_current(b, o[iy[0]], o[iy[1]], o[ii[0]], o[ii[1]])
            else:
                for j, k in enumerate(ii):
                    i[b, j] = o[k]

    def _rotate_current(self, b: int, ps: float, qs: float, iq: float, id_: float):
        """Machine ``b``: update the held voltage angle from ``Ps, Qs, Iq, Id`` (or run the PLL on
        it; module docstring), store ``cos, sin`` of ``theta - theta_ref`` and return the current
        rotated into the controller frame."""
        ok = ps * ps + qs * qs >= self.S_MIN * self.S_MIN
        if self._pll is not None:
            kp, ki, Ts = self._pll
            pred = float(self._theta[b]) + Ts * float(self._w_pll[b])
            e = 0.0
            if ok:
                e = math.remainder(math.atan2(id_ * ps - iq * qs, iq * ps + id_ * qs) - pred, 2 * math.pi)
            self._theta[b] = pred + kp * e
            self._w_pll[b] += ki * e
        elif ok:
            self._theta[b] = math.atan2(id_ * ps - iq * qs, iq * ps + id_ * qs)    # trainers.plant_banks.voltage_angle
        phi = float(self._theta[b]) - self.theta_ref
        c, sn = math.cos(phi), math.sin(phi)
        self._cos[b], self._sin[b] = c, sn
        return c * iq + sn * id_, c * id_ - sn * iq

    def _write_action(self, u: np.ndarray) -> None:
        """The controller's input ``u`` (B, nu) into the env action, rotated by ``+(theta - theta_ref)``."""
        a = self._action
        ul = np.asarray(u, dtype=float).tolist()
        for b, ia in enumerate(self._act_index):
            ub = ul[b]
            if self._rotate:
                c, sn = float(self._cos[b]), float(self._sin[b])
                a[ia[0]] = c * ub[0] - sn * ub[1]
                a[ia[1]] = sn * ub[0] + c * ub[1]
            else:
                for j, k in enumerate(ia):
                    a[k] = ub[j]

    # ------------------------------------------------------------------ the adapter as a map
    # (the eig study linearises the adapter through these; the fault study's Eq. 38 reference)
    def observe(self, obs: np.ndarray) -> None:
        """This sample's controller inputs from the flat observation ``obs`` (the step's first
        half: the frame's angle or PLL and the Ps-reference filter advance)."""
        self._gather(obs)

    def signals(self) -> tuple:
        """The controller inputs of the last :meth:`observe`: ``(y, I_T, r, slip)`` tensors
        (shared buffers: read, do not keep)."""
        return self._ty, self._ti, self._tr, self._ts

    def write_action(self, u: np.ndarray) -> np.ndarray:
        """The controller input ``u`` (B, nu) as the env action (rotated by the frame's last
        angle); returns a copy of the action."""
        self._write_action(u)
        return self._action.copy()

    @property
    def rotates(self) -> bool:
        """Whether the controller works in the terminal voltage's frame (``voltage_oriented``)."""
        return self._rotate

    @property
    def warmed(self) -> bool:
        """Whether the Kalman warm start has run (:meth:`warm_start`)."""
        return self._warm

    def frame_state_names(self) -> tuple:
        """Names of the adapter's own states (:meth:`frame_state`): the PLL's ``pll.theta``,
        ``pll.omega`` (with ``pll_hz``) and the Ps-reference filter's ``ps_reference.pr_f`` (with
        ``ps_reference="pi"``), for the first generator."""
        return ((("pll.theta", "pll.omega") if self._pll is not None else ())
                + (("ps_reference.pr_f",) if self._pr_keep is not None else ()))

    def frame_state(self) -> np.ndarray:
        """The adapter's own states of the first generator, in :meth:`frame_state_names` order."""
        v = ([float(self._theta[0]), float(self._w_pll[0])] if self._pll is not None else [])
        return np.array(v + ([float(self._pr_f[0])] if self._pr_keep is not None else []), dtype=float)

    def set_frame_state(self, v) -> None:
        """Set :meth:`frame_state` (all generators)."""
        v = np.asarray(v, dtype=float).ravel()
        names = self.frame_state_names()
        if v.size != len(names):
            raise ControllerError(f"set_frame_state: expected {len(names)} values {names}, got {v.size}")
        k = 0
        if self._pll is not None:
            self._theta[:], self._w_pll[:] = v[0], v[1]
            k = 2
        if self._pr_keep is not None:
            self._pr_f[:] = v[k]

    @property
    def held_angle(self) -> np.ndarray:
        """A copy of the frame's angle per generator (the held measured angle, or the PLL's)."""
        return self._theta.copy()

    @held_angle.setter
    def held_angle(self, theta) -> None:
        self._theta[:] = theta

    def set_frame_angle(self, phi: float) -> None:
        """Rotate the next :meth:`write_action` by ``phi`` = ``theta - theta_ref`` (rad)."""
        self._cos[:], self._sin[:] = math.cos(phi), math.sin(phi)

    def observed_slip(self):
        """The slip of every generator from the last :meth:`observe` (a tensor copy)."""
        return self._ts.clone()

    def warm_start(self, obs: np.ndarray, steps: int) -> None:
        """Run the Kalman bank ``steps`` times on ``obs`` with the input held (a plant at rest)."""
        if steps <= 0:
            self._warm = True
            return
        self._gather(obs)
        ctrl = self.ctrl
        with self._torch.no_grad():
            for _ in range(steps):
                ctrl.filter_step(self._ty, self._ti)
        self._warm = True

    def _learn(self, y_finite: bool) -> None:
        """The online update with ``y(k)`` (ADM-MPC), guarded (module docstring).

        ``ADMMPC.learn_guarded`` forms the gradient, tests it (finite, norm <= ``grad_limit``)
        and only then takes the optimiser step, so a skipped update leaves theta and the momentum
        buffer untouched without a snapshot. A non-finite ``y`` (``y_finite`` False; what
        ``ADMMPC.learn`` refuses) is counted as a non-finite skip without a call.
        """
        ctrl, info = self.ctrl, self._info
        if not y_finite:
            loss, gn, status = None, math.nan, "nonfinite"
            why = "y contains NaN or infinity (measurements must be finite); update skipped"
        else:
            loss, gn, status = ctrl.learn_guarded(self._ty, self.settings.grad_limit)
            why = "online learning produced a non-finite gradient; update skipped"
        info["loss"], info["grad_norm"] = loss, gn
        if status == "updated":
            info["updates"] += 1
        elif status != "none":
            ctrl.network.theta.grad = None
            info["skipped"] += 1
            if status == "nonfinite":
                info["skipped_nonfinite"] += 1
                self.last_error = why
            else:
                info["skipped_limit"] += 1
                self.last_error = f"gradient norm {gn:.3g} above grad_limit {self.settings.grad_limit:.3g}"

    def _rollback(self, theta, snap, snap_buf) -> None:
        with self._torch.no_grad():
            theta.copy_(snap)
        st = self.ctrl.optimizer.state
        if snap_buf is None:
            st.get(theta, {}).pop("momentum_buffer", None)
        else:
            st[theta]["momentum_buffer"] = snap_buf
        theta.grad = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        """One controller step on the flat observation ``obs``; returns the env action.

        The buffers were shaped at construction, so once the gathered inputs are finite
        (:meth:`_inputs_finite`) the controller is called without its per-call validation
        (``ADMMPC.learn_guarded``, ``step_trusted``: the same arithmetic); otherwise the
        validating ``step`` runs, which raises the typed error.
        """
        if not self._warm:
            self.warm_start(obs, int(round(self.settings.warm_start_s / self.dt)))
            self._warm = True
        self._gather(obs)
        ctrl = self.ctrl
        finite = self._inputs_finite()
        if self.kind == "adm":
            self._learn(finite or all(map(math.isfinite, self._y.ravel().tolist())))
        if finite:
            res = ctrl.step_trusted(self._ty, self._ti, self._tR, self._ts)
        elif self.kind == "adm":
            res = ctrl.step(self._ty, self._ti, self._tr, self._ts, learn=False)
        else:
            res = ctrl.step(self._ty, self._ti, self._tr, self._ts)
        info = self._info
        info["weights"], info["innovations"] = res.weights, res.innovations
        n = self._mpc.qp_fallbacks
        if n != self._qp_seen:      # the box QP hit its cap: the safe fallback was applied
            info["qp_fallbacks"] += n - self._qp_seen
            self._qp_seen = n
            self.last_error = (f"box-constrained MPC QP: no KKT point in {self._mpc.qp_max_iter} iterations; "
                               "safe fallback applied (torchmpc.mpc, 'Safe fallback')")
        self._write_action(res.u.numpy())
        return self._action

    def _inputs_finite(self) -> bool:
        """All gathered controller inputs (y, I_T, r, slip) finite (a sum of finite values can only
        overflow, which sends the sample to the validating path: never a wrong acceptance)."""
        v = 0.0
        for a in (self._y, self._i, self._r, self._s):
            v += sum(a.ravel().tolist())
        return math.isfinite(v)

    # ------------------------------------------------------------------ rate calibration
    def calibrate(self, env, seed: int = 0) -> list:
        """Run ``env`` to its end with the weights frozen; return the per-update sensitivities.

        ADM-MPC: for each online update, ``s_k = ||w(theta - eps g_k) - w(theta)||_1 / eps`` at the
        features of that prediction (weight change per unit learning rate of the first step of
        Eq. 35, ``dtheta = -eta g``); the update itself is rolled back. BDM-MPC: the probabilities
        are frozen (K = 0) and ``s_k`` is the ``||dw||_1`` that one Bayesian step with the
        controller's own K would make from the current weights. Used by
        ``trainers.experiments.tune_rate``; the adapter is spent afterwards.
        """
        torch = self._torch
        out = []
        obs, _ = env.reset(seed=seed)
        ctrl = self.ctrl
        if not self._warm:
            self.warm_start(obs, int(round(self.settings.warm_start_s / self.dt)))
        if self.kind == "bdm":
            bw = ctrl.weighting
            K = bw.K.clone()
            bw.K.zero_()
        done = False
        while not done:
            self._gather(obs)
            if self.kind == "adm":
                feat = ctrl.p_feat.clone()
                theta = ctrl.network.theta
                snap = theta.detach().clone()
                st = ctrl.optimizer.state.get(theta, {})
                buf = st.get("momentum_buffer")
                snap_buf = None if buf is None else buf.clone()
                valid = bool(ctrl.p_valid.item())
                try:
                    loss = ctrl.learn(self._ty)
                except Exception:   # noqa: BLE001 - a failed update is simply not counted
                    loss = None
                g = theta.grad
                if valid and loss is not None and g is not None and bool(torch.isfinite(g).all()):
                    gn = float(torch.linalg.vector_norm(g))
                    if gn > 0:
                        eps = 1e-6 / gn
                        with torch.no_grad():
                            w0 = ctrl.network.layers(feat, snap)[3]
                            w1 = ctrl.network.layers(feat, snap - eps * g)[3]
                        out.append(float((w1 - w0).abs().sum(1).mean()) / eps)
                self._rollback(theta, snap, snap_buf)
                res = ctrl.step(self._ty, self._ti, self._tr, self._ts, learn=False)
            else:
                res = ctrl.step(self._ty, self._ti, self._tr, self._ts)
                e = res.innovations
                with torch.no_grad():
                    lp = bw.log_p.clone()
                    bw.K.copy_(K)
                    w0 = bw.weights()
                    w1 = bw.update(e)
                    bw.log_p.copy_(lp)
                    bw.K.zero_()
                out.append(float((w1 - w0).abs().sum(1).mean()))
            self._write_action(res.u.numpy())
            obs, _, terminated, truncated, _ = env.step(self._action)
            done = bool(terminated or truncated)
        return out

    # ------------------------------------------------------------------ checkpoint
    def checkpoint(self) -> dict:
        """Controller state (network, momentum, filters, buffers), the skip counters and the held
        voltage angle (``theta``; the only state of the voltage-oriented frame)."""
        counters = {k: self._info[k] for k in ("skipped", "skipped_nonfinite", "skipped_limit", "updates",
                                                "qp_fallbacks")}
        return {"ctrl": self.ctrl.checkpoint(), "counters": counters, "action": self._action.copy(),
                "warm": self._warm, "theta": self._theta.copy(), "w_pll": self._w_pll.copy(),
                "pr_f": self._pr_f.copy()}

    def restore(self, state: dict) -> None:
        self.ctrl.restore(state["ctrl"])
        self._info.update(state["counters"])
        self._action[:] = state["action"]
        self._warm = bool(state.get("warm", True))
        if "theta" in state:
            self._theta[:] = state["theta"]
        if "w_pll" in state:
            self._w_pll[:] = state["w_pll"]
        if "pr_f" in state:
            self._pr_f[:] = state["pr_f"]
