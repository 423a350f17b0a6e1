"""The speed paths give the results of the paths they replace (issue 4, "Speed").

* ``MPCAdapter.act`` (guarded update ``ADMMPC.learn_guarded`` + ``ADMMPC.step_trusted``) against a
  plain reference loop written here: snapshot theta and the momentum buffer, ``ctrl.learn``
  (validating), the gradient norm against ``grad_limit``, rollback on a skip, then the validating
  ``ctrl.step(learn=False)``. Inputs, weights, theta and momentum must be bit-identical at every
  sample, skips included.
* A skipped update (oversized or non-finite gradient) leaves theta and the momentum buffer
  untouched.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from envs.env import RPSEnv
from torchmpc.testing import AffinePlant, synthetic_model_bank
from torchmpc.controller import ADMMPC, ControllerConfig
from torchmpc.errors import NonFiniteError
from trainers.controller_factory import ControllerSettings, make_controller

warnings.filterwarnings("ignore", category=UserWarning)


# ---------------------------------------------------------------------- reference loop (old rule)
def _reference_act(ad, obs, info):
    """One sample with the pre-speed-up semantics, on adapter ``ad``'s controller (autograd path)."""
    ctrl = ad.ctrl
    ad._gather(obs)
    theta = ctrl.network.theta
    st = ctrl.optimizer.state.get(theta, {})
    buf = st.get("momentum_buffer")
    snap, snap_buf = theta.detach().clone(), None if buf is None else buf.clone()

    def rollback():
        with torch.no_grad():
            theta.copy_(snap)
        if snap_buf is None:
            ctrl.optimizer.state.get(theta, {}).pop("momentum_buffer", None)
        else:
            ctrl.optimizer.state[theta]["momentum_buffer"] = snap_buf
        theta.grad = None

    try:
        loss = ctrl.learn(ad._ty)
    except NonFiniteError:
        rollback()
        info["skipped_nonfinite"] += 1
        loss, gn = None, math.nan
    else:
        gn = math.nan if loss is None else float(torch.linalg.vector_norm(theta.grad))
        if loss is not None:
            if gn <= ad.settings.grad_limit:
                info["updates"] += 1
            else:
                rollback()
                info["skipped_limit"] += 1
    res = ctrl.step(ad._ty, ad._ti, ad._tr, ad._ts, learn=False)
    ad._write_action(res.u.numpy())
    return ad._action, res.weights, loss, gn


def _momentum(ctrl):
    return ctrl.optimizer.state.get(ctrl.network.theta, {}).get("momentum_buffer")


def _pair(case, names, settings, control_dt, T):
    envs = [RPSEnv(case, duration=T, control_dt=control_dt, external=names, slip=0.1, wind="turbulent")
            for _ in range(2)]
    ads = [make_controller("adm", e, settings, case=case) for e in envs]
    return envs, ads


def _grad_norms(case, names, settings, control_dt, T):
    env = RPSEnv(case, duration=T, control_dt=control_dt, external=names, slip=0.1, wind="turbulent")
    ad = make_controller("adm", env, replace(settings, grad_limit=math.inf), case=case)
    obs, _ = env.reset(seed=3)
    out = []
    while not env._done:
        obs = env.step(ad.act(obs))[0]
        if math.isfinite(ad.learn_info["grad_norm"]):
            out.append(ad.learn_info["grad_norm"])
    return np.array(out)


@pytest.mark.parametrize("farm", [False, True])
def test_adapter_hot_path_equals_the_reference_loop_bit_for_bit(farm):
    """``adapter.act`` vs the old rule on twin plants: the same actions, weights, losses, gradient
    norms, theta and momentum at every sample, with ``grad_limit`` at the median gradient norm of
    a pilot run so that both updates and skips occur (single machine and a 3-turbine farm)."""
    from envs.case import load_case

    case = load_case("rps-farm", n_dfig=3) if farm else load_case("rps")
    names = [case.generators[k].name for k in case.dfig_idx]
    base = ControllerSettings(eta=20.0, warm_start_s=0.05)
    T, dt = 0.3, 0.01
    limit = float(np.median(_grad_norms(case, names, base, dt, T)))
    settings = replace(base, grad_limit=limit)
    (ea, eb), (a, b) = _pair(case, names, settings, dt, T)
    oa, _ = ea.reset(seed=3)
    ob, _ = eb.reset(seed=3)
    b.warm_start(ob, int(round(settings.warm_start_s / b.dt)))
    ref_info = {"updates": 0, "skipped_limit": 0, "skipped_nonfinite": 0}
    saw_skip_unchanged = 0
    while not ea._done:
        th0 = a.ctrl.network.theta.detach().clone()
        m0 = _momentum(a.ctrl)
        m0 = None if m0 is None else m0.clone()
        skipped0 = a.learn_info["skipped"]
        ua = a.act(oa).copy()
        ub, wb, lb, gb = _reference_act(b, ob, ref_info)
        np.testing.assert_array_equal(ua, ub)
        assert torch.equal(a.learn_info["weights"], wb)
        la = a.learn_info["loss"]
        assert (la is None) == (lb is None) and (la is None or torch.equal(la, lb))
        ga = a.learn_info["grad_norm"]
        assert (math.isnan(ga) and math.isnan(gb)) or ga == pytest.approx(gb, rel=1e-15)   # (summation order)
        assert torch.equal(a.ctrl.network.theta, b.ctrl.network.theta)
        ma, mb = _momentum(a.ctrl), _momentum(b.ctrl)
        assert (ma is None) == (mb is None) and (ma is None or torch.equal(ma, mb))
        if a.learn_info["skipped"] > skipped0:          # this sample's update was skipped
            assert torch.equal(a.ctrl.network.theta.detach(), th0)
            assert (m0 is None and ma is None) or torch.equal(ma, m0)
            saw_skip_unchanged += 1
        oa = ea.step(ua)[0]
        ob = eb.step(ub)[0]
        np.testing.assert_array_equal(oa, ob)
    for k in ("updates", "skipped_limit", "skipped_nonfinite"):
        assert a.learn_info[k] == ref_info[k], k
    assert a.learn_info["updates"] > 0 and a.learn_info["skipped_limit"] > 0 and saw_skip_unchanged > 0


def test_nonfinite_gradient_leaves_theta_and_momentum_untouched(monkeypatch):
    """A NaN gradient after momentum exists: status 'nonfinite', theta and momentum bit-identical,
    counted; the next finite update goes on."""
    import torchmpc.controller as C

    env = RPSEnv("rps", duration=0.2, control_dt=0.01, external=["WF"], slip=0.1)
    # the torch backend: its gradient goes through path_cotangents, which the test poisons
    ad = make_controller("adm", env, ControllerSettings(eta=20.0, warm_start_s=0.05, backend="torch"))
    obs, _ = env.reset()
    for _ in range(4):
        obs = env.step(ad.act(obs))[0]
    m0 = _momentum(ad.ctrl).clone()
    th0 = ad.ctrl.network.theta.detach().clone()
    real = C.path_cotangents
    monkeypatch.setattr(C, "path_cotangents",
                        lambda *a, **k: tuple(None if t is None else t * float("nan") for t in real(*a, **k)))
    obs = env.step(ad.act(obs))[0]
    assert ad.learn_info["skipped_nonfinite"] == 1 and math.isnan(ad.learn_info["grad_norm"])
    assert torch.equal(ad.ctrl.network.theta.detach(), th0) and torch.equal(_momentum(ad.ctrl), m0)
    assert ad.ctrl.network.theta.grad is None
    monkeypatch.setattr(C, "path_cotangents", real)
    n = ad.learn_info["updates"]
    ad.act(obs)
    assert ad.learn_info["updates"] == n + 1


def test_learn_guarded_statuses_and_step_trusted_equals_step():
    """``learn_guarded`` at the torchmpc level: 'none' before a prediction, 'limit' leaves theta and
    momentum untouched, 'updated' equals ``learn``; ``step_trusted`` equals ``step`` bit for bit."""
    bank = synthetic_model_bank()[0]
    cfg = ControllerConfig(eta=300.0, seed=2)
    a, b = ADMMPC(bank, batch=2, config=cfg), ADMMPC(bank, batch=2, config=cfg)
    pa, pb = (AffinePlant(bank, [0, 0.3, 0.7, 0, 0], batch=2) for _ in range(2))
    r = torch.tensor([[0.5, 0.1]], dtype=torch.float64).expand(2, 2)
    R = r.unsqueeze(1).expand(2, a.Np, 2)
    y, i_T, slip = pa.measure()
    assert a.learn_guarded(y, 1e9)[2] == "none"
    for k in range(8):
        y, i_T, slip = pa.measure()
        y2, i2, s2 = pb.measure()
        if k == 4:   # an oversized step: nothing may move
            th0, m0 = a.network.theta.detach().clone(), _momentum(a).clone()
            E, gn, status = a.learn_guarded(y, 0.0)
            assert status == "limit" and gn > 0 and E is not None
            assert torch.equal(a.network.theta.detach(), th0) and torch.equal(_momentum(a), m0)
            # the reference controller skips the same update by not learning at all
            ra, rb = a.step_trusted(y, i_T, R, slip), b.step(y2, i2, r, slip=s2, learn=False)
        else:
            E, gn, status = a.learn_guarded(y, 1e9)
            ra = a.step_trusted(y, i_T, R, slip)
            rb = b.step(y2, i2, r, slip=s2)
            if k > 0:
                assert status == "updated" and torch.equal(E, rb.loss)
                # the 2-norm of the applied gradient (the kernel sums the squares in its own order)
                assert gn == pytest.approx(float(torch.linalg.vector_norm(b.network.theta.grad)), rel=1e-15)
        for u, v in zip(ra[:6], rb[:6]):
            assert torch.equal(u, v)
        assert torch.equal(a.network.theta, b.network.theta)
        pa.step(ra.u)
        pb.step(rb.u)


# ---------------------------------------------------------------------- plant
# (the compiled plant kernel against its Python form: tests/test_plant_kernel.py)


def test_fast_input_checks_still_raise_typed_errors():
    """The hot-path checks of the action and the wind keep the typed errors for bad input."""
    from envs.errors import ActionError

    env = RPSEnv("rps", duration=0.01, control_dt=0.001, external=["WF"], slip=0.1)
    env.reset()
    a = env.plant.action0.copy()
    for bad in (np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.zeros(3), [0.1, "x"]):
        with pytest.raises(ActionError):
            env.step(bad)
    assert env.step(a)[0].shape == (len(env.observation_names),)
    for bad in (np.array([np.nan]), np.array([-1.0]), np.array([0.0]), np.array([np.inf])):
        with pytest.raises(ValueError):
            env.plant.set_wind_speed(bad)
    env.plant.set_wind_speed(np.array([9.5]))
    assert env.plant.wind_speed[0] == 9.5


# ---------------------------------------------------------------------- loop metrics
def test_loop_metrics_equal_an_independent_computation_from_every_sample():
    """``run_episode``'s per-sample accumulation (Python floats for one machine) against the
    metrics recomputed here from every observation and every E(k) (recorded by ``on_step``)."""
    from trainers.loop import run_episode

    env = RPSEnv("rps", duration=0.4, control_dt=0.01, external=["WF"], slip=0.1, wind="turbulent")
    ad = make_controller("adm", env, ControllerSettings(eta=20.0))
    names = list(env.observation_names)
    obs_all, losses = [], []

    def on_step(k, t, obs, action, info):
        obs_all.append(obs.copy())
        if ad.learn_info["loss"] is not None:
            losses.append(float(ad.learn_info["loss"][0]))

    r = run_episode(env, ad, None, seed=4, checkpoint_every_s=0.0, on_step=on_step).metrics
    O = np.array(obs_all)
    col = {n.split(".")[1]: O[:, names.index(n)] for n in names if n.startswith("WF.")}
    ep, eq = col["Psref"] - col["Ps"], col["Qsref"] - col["Qs"]
    assert r["steps"] == len(O) == 40
    np.testing.assert_allclose(r["p_rmse"], np.sqrt(np.mean(ep ** 2)), rtol=1e-13)
    np.testing.assert_allclose(r["q_rmse"], np.sqrt(np.mean(eq ** 2)), rtol=1e-13)
    assert r["p_max_abs_err"] == np.abs(ep).max() and r["q_max_abs_err"] == np.abs(eq).max()
    assert r["vt_min"] == col["Vt"].min()
    assert r["vdc_max_v"] == col["Vdc"].max() and r["vdc_min_v"] == col["Vdc"].min()
    assert r["updates"] == len(losses) > 0
    np.testing.assert_allclose(r["mean_mismatch"], np.mean(losses), rtol=1e-13)
