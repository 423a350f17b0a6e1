"""The eig study at one slip: settle the controller on the nonlinear plant, linearise the closed
loop (:mod:`trainers.studies.eig_linear`) and pick its modes.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from envs.modal import ELECTROMECHANICAL_BAND_HZ, ModalAnalysis, modal_analysis

from .eig_linear import (EigStudyError, adapter_linear_map, closed_loop_matrix, closed_loop_names,
                         controller_affine_map, controller_equilibrium, discretise_plant, measurement_index,
                         pi_modes)

if TYPE_CHECKING:
    from .eig import EigConfig


#: The DFIG's machine states (paper Eq. 1) used to find the "DFIG mode".
DFIG_MACHINE_STATES = ("omega_r", "Eq", "Ed")


# ----------------------------------------------------------------------------- weights
@dataclass(frozen=True)
class SettleResult:
    """What the settling run reached.

    Attributes
    ----------
    adapter : trainers.mpc_adapter.MPCAdapter   the controller after the run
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
    controller is ``trainers.controller_factory.make_controller(kind, env, settings)`` (bumpless start at
    the plant's operating action; ADM-MPC from the slip prior when ``settings.init_from_slip``).
    """
    import torch

    from envs.env import RPSEnv
    from trainers.controller_factory import make_controller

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
class one_torch_thread:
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
    with one_torch_thread():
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
