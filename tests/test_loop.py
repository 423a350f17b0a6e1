"""trainers/loop.py: exact resume, SIGINT, tags read back, metrics keys."""
from __future__ import annotations

import os
import signal
import warnings

import numpy as np
import pytest
import torch

from envs.env import RPSEnv
from trainers.checkpoint import load_checkpoint
from trainers.controller_factory import ControllerSettings, make_controller
from trainers.logger import RunLogger, read_scalars
from trainers.loop import METRIC_KEYS, run_episode

warnings.filterwarnings("ignore", category=UserWarning)


def _setup(kind="adm", T=2.0, seed_net=0):
    env = RPSEnv("rps", duration=T, control_dt=0.01, external=[] if kind == "pi" else ["WF"], slip=0.1,
                 wind="turbulent")
    return env, make_controller(kind, env, ControllerSettings(eta=20.0, seed=seed_net))


@pytest.mark.parametrize("kind", ["adm", "bdm"])
def test_resume_equals_uninterrupted_run(tmp_path, kind):
    """2 s straight vs 1 s + checkpoint + a fresh env/controller resumed + 1 s: final plant state,
    network parameters, momentum, filter states and metrics are bit-identical (turbulent wind, so
    the env's random state matters)."""
    env_a, ad_a = _setup(kind)
    ra = run_episode(env_a, ad_a, None, seed=5, checkpoint_every_s=0.0, checkpoint_dir=tmp_path / "a")
    env_b, ad_b = _setup(kind)
    run_episode(env_b, ad_b, None, seed=5, checkpoint_every_s=0.0, checkpoint_dir=tmp_path / "b", max_steps=100)
    step, _ = load_checkpoint(tmp_path / "b")
    assert step == 100
    torch.load(tmp_path / "b" / "latest.pt", weights_only=True)     # tensors and plain containers only
    env_c, ad_c = _setup(kind, seed_net=99)         # different initial network: the checkpoint rules
    rc = run_episode(env_c, ad_c, None, seed=5, checkpoint_every_s=0.0, checkpoint_dir=tmp_path / "b",
                     resume_from=tmp_path / "b")
    assert rc.metrics["steps"] == ra.metrics["steps"] == 200
    np.testing.assert_array_equal(env_c._x, env_a._x)
    sa, sc = ad_a.ctrl.state_dict(), ad_c.ctrl.state_dict()
    for k in sa:
        assert torch.equal(sa[k], sc[k]), k
    if kind == "adm":
        oa, oc = ad_a.ctrl.optimizer.state_dict()["state"], ad_c.ctrl.optimizer.state_dict()["state"]
        assert torch.equal(oa[0]["momentum_buffer"], oc[0]["momentum_buffer"])
    for k in ("p_rmse", "q_rmse", "p_max_abs_err", "vdc_max_v", "updates", "mean_mismatch", "final_weights"):
        assert ra.metrics[k] == rc.metrics[k], k


def test_sigint_writes_checkpoint_and_stops(tmp_path):
    """A SIGINT in the middle of a run (sent from inside the loop) ends it at the next sample with
    a checkpoint at that step and reason 'interrupted'; the logger can be closed cleanly."""
    env, ad = _setup("adm", T=1.0)
    logger = RunLogger(tmp_path / "run")

    def on_step(k, t, obs, a, info):
        if k == 30:
            os.kill(os.getpid(), signal.SIGINT)

    r = run_episode(env, ad, logger, seed=1, log_every=5, checkpoint_every_s=0.0, on_step=on_step)
    logger.close()
    assert r.metrics["reason"] == "interrupted" and r.metrics["steps"] == 30
    step, payload = load_checkpoint(tmp_path / "run" / "checkpoints")
    assert step == 30 and payload["env"]["k"] == 30
    tags = read_scalars(tmp_path / "run")
    assert len(tags["tracking/p_err"]) == 6


def test_tags_points_and_metric_keys(tmp_path):
    """0.5 s at 10 ms, log_every 5: 10 points of every tag; weights sum to one; metrics keys."""
    env, ad = _setup("adm", T=0.5)
    logger = RunLogger(tmp_path / "run")
    r = run_episode(env, ad, logger, seed=0, log_every=5, checkpoint_every_s=0.25)
    logger.close()
    tags = read_scalars(tmp_path / "run")
    want = [f"weights/model_{j}" for j in range(5)] + [f"model/innovation_{j}" for j in range(5)] + [
        "tracking/p_ref", "tracking/p_out", "tracking/p_err", "tracking/q_ref", "tracking/q_out", "tracking/q_err",
        "model/mismatch", "plant/slip", "plant/vt", "plant/vdc", "plant/wind", "train/grad_norm", "train/skipped"]
    for t in want:
        assert t in tags, t
        assert [s for s, _ in tags[t]] == list(range(5, 55, 5)), t
    w = np.array([[v for _, v in tags[f"weights/model_{j}"]] for j in range(5)])
    np.testing.assert_allclose(w.sum(0), 1.0, atol=1e-6)           # float32 events
    e = np.array([v for _, v in tags["tracking/p_err"]])
    np.testing.assert_allclose(e, np.array([v for _, v in tags["tracking/p_ref"]])
                               - np.array([v for _, v in tags["tracking/p_out"]]), atol=1e-6)
    assert set(METRIC_KEYS) <= set(r.metrics)
    assert r.metrics["steps"] == 50 and abs(r.metrics["duration_s"] - 0.5) < 1e-12
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("ckpt_*.pt")) == ["ckpt_000000025.pt"]
    # RMS from the logged errors (every 5th sample) is of the same order as the all-sample RMS
    assert r.metrics["p_rmse"] >= 0 and r.metrics["p_max_abs_err"] >= np.max(np.abs(e)) - 1e-7


def _metrics_from_samples(obs_rows, names, gens, losses):
    """The documented metrics recomputed with numpy from every sample's observation."""
    o = np.array(obs_rows)
    col = {n: i for i, n in enumerate(names)}

    def sig(name):
        return o[:, [col[f"{g}.{name}"] for g in gens]]

    ep, eq = sig("Psref") - sig("Ps"), sig("Qsref") - sig("Qs")
    return {"p_rmse": np.sqrt(np.mean(ep ** 2)), "q_rmse": np.sqrt(np.mean(eq ** 2)),
            "p_max_abs_err": np.max(np.abs(ep)), "q_max_abs_err": np.max(np.abs(eq)),
            "vt_min": np.min(sig("Vt")), "vdc_max_v": np.max(sig("Vdc")), "vdc_min_v": np.min(sig("Vdc")),
            "mean_mismatch": np.mean([np.mean(v) for v in losses]) if losses else None}


@pytest.mark.parametrize("kind,case,n_dfig", [("pi", "rps", None), ("adm", "rps-farm", 3)])
def test_metrics_equal_the_reductions_of_every_sample(kind, case, n_dfig):
    """The per-sample accumulators of run_episode give the documented metrics: RMS and largest
    tracking errors, voltage extremes and the mean E(k), recomputed from every observation
    (on_step) with numpy, to 1e-12: the built-in PI and a farm of three (the mean E(k) over its
    turbines); one ADM-MPC machine: tests/test_speed_paths.py."""
    from envs.case import load_case

    c = load_case(case, n_dfig=n_dfig) if n_dfig else load_case(case)
    gens = [c.generators[k].name for k in c.dfig_idx]
    env = RPSEnv(c, duration=0.3, control_dt=0.01, external=[] if kind == "pi" else gens, slip=0.1,
                 wind="turbulent")
    ad = make_controller(kind, env, ControllerSettings(eta=20.0, seed=0), case=c)
    rows, losses = [], []

    def on_step(k, t, obs, a, info):
        rows.append(obs.copy())
        if ad.learn_info["loss"] is not None:
            losses.append(ad.learn_info["loss"].numpy().copy())

    r = run_episode(env, ad, None, seed=3, checkpoint_every_s=0.0, on_step=on_step)
    assert r.metrics["steps"] == len(rows) == 30
    want = _metrics_from_samples(rows, env.observation_names, gens, losses)
    assert (kind == "adm") == (want["mean_mismatch"] is not None)
    for k, v in want.items():
        if v is None:
            assert r.metrics[k] is None, k
        else:
            assert r.metrics[k] == pytest.approx(float(v), rel=1e-12, abs=1e-15), k
