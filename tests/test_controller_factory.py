"""trainers/controller_factory.py: action order, farm batching, skipped updates, typed errors."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from envs.env import RPSEnv
from trainers.controller_factory import ControllerError, ControllerSettings, make_controller

warnings.filterwarnings("ignore", category=UserWarning)


def _env(external=("WF",), T=0.3, case="rps", slip=0.1):
    return RPSEnv(case, duration=T, control_dt=0.01, external=list(external), slip=slip)


def test_adm_holds_the_operating_point_and_action_order():
    """At the plant's equilibrium the first action equals the operating rotor voltage (bumpless:
    the filters are warm-started on the steady measurement) and lands on WF.Vqr, WF.Vdr."""
    env = _env()
    ad = make_controller("adm", env, ControllerSettings())
    obs, _ = env.reset()
    a = ad.act(obs)
    assert a.shape == (2,) and list(env.action_names) == ["WF.Vqr", "WF.Vdr"]
    np.testing.assert_allclose(a, env.plant.action0, atol=2e-3)
    w = ad.learn_info["weights"].numpy()[0]
    assert abs(w.sum() - 1) < 1e-12 and int(np.argmax(w)) == 1      # slip 0.1 = bank model 1
    # voltage-oriented bank (default) at 10 ms: dQs/dVqr of the S = 0.2 member is +0.12, the others
    # negative, so no common one-step pattern; the majority is [[+, +], [-, +]]
    assert ad.gain_kind == "one_step-majority"
    np.testing.assert_array_equal(ad.J_sign.numpy(), [[1, 1], [-1, 1]])


def test_farm_is_one_batched_controller():
    """rps-farm with 3 turbines: one ADMMPC of batch 3, one network per turbine, actions in the
    env's order; identical turbines at rest get the same action to rounding."""
    from envs.case import load_case

    case = load_case("rps-farm", n_dfig=3)
    names = [case.generators[k].name for k in case.dfig_idx]
    env = RPSEnv(case, duration=0.2, control_dt=0.01, external=names, slip=0.1)
    ad = make_controller("adm", env, ControllerSettings(), case=case)
    assert ad.ctrl.B == 3 and ad.ctrl.network.N == 3
    obs, _ = env.reset()
    a = ad.act(obs).reshape(3, 2)
    np.testing.assert_allclose(a, a[:1].repeat(3, 0), atol=1e-3)
    np.testing.assert_allclose(a.reshape(-1), env.plant.action0, atol=3e-3)


def _run(ad, env, n):
    obs, _ = env.reset()
    for _ in range(n):
        obs, _, term, trunc, _ = env.step(ad.act(obs))
        assert not term
    return obs


def test_nan_gradient_is_skipped_counted_and_parameters_kept(monkeypatch):
    """A NaN cotangent makes the gradient non-finite: torchmpc raises NonFiniteError, the adapter
    skips the update (parameters and momentum unchanged), counts it and the loop goes on."""
    import torchmpc.controller as C

    env = _env(T=0.2, slip=0.1)
    # the torch backend: its gradient goes through path_cotangents, which the test poisons
    ad = make_controller("adm", env, ControllerSettings(eta=1.0, backend="torch"))
    obs = _run(ad, env, 5)
    theta0 = ad.ctrl.network.theta.detach().clone()
    assert ad.learn_info["updates"] == 4
    real = C.path_cotangents

    def poisoned(*a, **k):
        E, cu, cy, cw = real(*a, **k)
        bad = lambda t: None if t is None else t * float("nan")
        return E, bad(cu), bad(cy), bad(cw)

    monkeypatch.setattr(C, "path_cotangents", poisoned)
    for _ in range(5):
        obs, *_ = env.step(ad.act(obs))
    info = ad.learn_info
    assert info["skipped_nonfinite"] >= 5 and info["skipped"] == info["skipped_nonfinite"]
    assert torch.equal(ad.ctrl.network.theta.detach(), theta0)
    assert all(np.isfinite(obs))


def test_oversized_gradient_is_skipped():
    """grad_limit = 0: every update is oversized, skipped, counted; the weights never move."""
    env = _env(T=0.2, slip=0.1)
    ad = make_controller("adm", env, ControllerSettings(grad_limit=0.0))
    theta0 = ad.ctrl.network.theta.detach().clone()
    _run(ad, env, 10)
    info = ad.learn_info
    assert info["skipped_limit"] == 9 and info["updates"] == 0
    assert torch.equal(ad.ctrl.network.theta.detach(), theta0)
    assert math.isfinite(info["grad_norm"]) and info["grad_norm"] > 0


def test_bdm_and_builtin_kinds():
    env = _env(T=0.1, slip=0.1)
    bd = make_controller("bdm", env, ControllerSettings())
    obs, _ = env.reset()
    a = bd.act(obs)
    np.testing.assert_allclose(a, env.plant.action0, atol=2e-3)
    assert bd.learn_info["loss"] is None
    pi_env = RPSEnv("rps", duration=0.1, control_dt=0.01, external=[])
    pi = make_controller("pi", pi_env)
    assert pi.act(pi_env.reset()[0]).shape == (0,)
    with pytest.raises(ControllerError):
        make_controller("pi", env)                   # env with an external DFIG
    with pytest.raises(ControllerError):
        make_controller("lqr", env)
    with pytest.raises(ControllerError):
        make_controller("adm", pi_env)               # nothing external to drive


def test_checkpoint_restore_continues_identically():
    env_a, env_b = _env(T=0.3), _env(T=0.3)
    a = make_controller("adm", env_a, ControllerSettings(eta=5.0))
    obs = _run(a, env_a, 8)
    ck = a.checkpoint()
    outs_a = [a.act(obs).copy() for _ in range(1)]
    b = make_controller("adm", env_b, ControllerSettings(eta=5.0, seed=7))
    b.restore(ck)
    outs_b = [b.act(obs).copy() for _ in range(1)]
    np.testing.assert_array_equal(outs_a[0], outs_b[0])
    assert torch.equal(a.ctrl.network.theta, b.ctrl.network.theta)


def test_move_weight_procedure_rise_time():
    """The W_u procedure's measurement: on the S = 0.1 member at 10 ms, the Ps step rise time is
    one sample for small move weights and grows monotonically with W_u; the 100 ms of the PI's
    outer loop (alpha_o = 10 rad/s) is met nearest at W_u = 1e4 (110 ms with the subtransient SGs)."""
    from trainers.plant_banks import build_bank
    from trainers.controller_factory import step_time_constant, tune_move_weight

    bank, _ = build_bank("rps", "WF", slips=(0.1,), Ts=0.01)
    taus = [step_time_constant(bank, 0, (w, w)) for w in (1e-2, 1e2, 1e3, 1e4, 3e4)]
    assert taus[0] == pytest.approx(0.01)
    assert all(a <= b for a, b in zip(taus, taus[1:])) and taus[-1] > taus[0]
    best, table = tune_move_weight(bank, 0, 0.1, grid=(1e2, 1e3, 1e4, 1e5))
    assert best == 1e4 and table[1e4] == pytest.approx(0.11)


def test_sg_adapter_settings_speed_model_and_exciter_limits():
    """``sg_model="speed"`` gathers the measured rotor speed as the third output; ``efd_limits``
    bounds the MPC's field voltage to the machine's own exciter limits (or not)."""
    import warnings

    from envs.env import RPSEnv
    from trainers.controller_factory import ControllerError, ControllerSettings, make_controller

    env = RPSEnv("cps", duration=0.2, control_dt=0.001, external=["SG3"])
    ep = [u for u in env.plant.sg_units if u.name == "SG3"][0].ep
    obs, _ = env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad = make_controller("bdm", env, ControllerSettings(sg_model="speed"), case="cps")
        free = make_controller("bdm", env, ControllerSettings(efd_limits="none"), case="cps")
    assert ad.bank_info.y_names == ("Pe", "Qe", "omega") and ad.bank.ny == 3
    ad.act(obs)
    g, mn = env.observation_slices["SG3"], env.plant.measurement_names["SG3"]
    assert ad._y[0, 2] == obs[g.start + mn.index("omega")]
    assert ad.ctrl.mpc.bounded and not free.ctrl.mpc.bounded
    lo, hi = ad.ctrl.mpc.lb, ad.ctrl.mpc.ub        # (Nu * nu,): the bounds of every move
    assert (lo == ep.efd_min).all() and (hi == ep.efd_max).all()
    for bad in (dict(sg_model="rotor"), dict(efd_limits="avr")):
        with pytest.raises(ControllerError):
            ControllerSettings(**bad)


def test_controller_backend_setting_reaches_the_controller():
    """``controller.backend`` (ControllerSettings, config key and --set override) selects the MPC
    controllers' backend, ADM-MPC's and BDM-MPC's; an unknown name is a ControllerError naming the key."""
    from trainers.config import ConfigError, apply_overrides

    env = _env(T=0.05)
    for kind in ("adm", "bdm"):
        assert make_controller(kind, env, ControllerSettings()).ctrl.backend == "compiled", kind
        assert make_controller(kind, env, ControllerSettings(backend="torch")).ctrl.backend == "torch", kind
    assert apply_overrides(ControllerSettings(), ["backend=torch"]).backend == "torch"
    with pytest.raises(ControllerError, match="backend"):
        ControllerSettings(backend="numba")
    with pytest.raises(ConfigError, match="backend"):
        apply_overrides(ControllerSettings(), ["backend=numba"])


def test_a_non_finite_measurement_skips_the_update_and_raises_a_typed_error():
    """A NaN Ps: the online update is counted as a non-finite skip (theta untouched), then the
    validating controller step refuses the sample with NonFiniteError (a ValueError)."""
    from torchmpc.errors import NonFiniteError

    env = _env()
    ad = make_controller("adm", env, ControllerSettings(eta=20.0, warm_start_s=0.0))
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs = env.step(ad.act(obs))[0]
    theta = ad.ctrl.network.theta.detach().clone()
    bad = obs.copy()
    bad[env.observation_names.index("WF.Ps")] = np.nan
    with pytest.raises(NonFiniteError):
        ad.act(bad)
    assert issubclass(NonFiniteError, ValueError)
    assert ad.learn_info["skipped_nonfinite"] == 1 and ad.learn_info["loss"] is None
    assert "not finite" in ad.last_error or "NaN" in ad.last_error
    assert torch.equal(ad.ctrl.network.theta.detach(), theta)
