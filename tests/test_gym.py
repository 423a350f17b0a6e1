"""envs/gym_env.py: the plant as a registered ``gymnasium.Env``; the closed loop through a wrapper."""
from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from envs.gym_env import DEFAULT_KWARGS, ENV_ID, RPSGymEnv, action_bounds  # noqa: E402


def test_make_registered_env_passes_check_env():
    """``gymnasium.make("torchmpc/RPS-v0")``: the spaces of the rps case with WF external, and
    Gymnasium's own checker (spaces, reset seeding on ``np_random``, step determinism, data not
    reused) passes."""
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(ENV_ID)
    base = env.unwrapped
    assert isinstance(base, RPSGymEnv) and isinstance(base, gymnasium.Env)
    assert base.action_names == ("WF.Vqr", "WF.Vdr")
    assert env.action_space.shape == (2,) and env.observation_space.shape == (len(base.observation_names),)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # the unbounded observation box is a warning only
        check_env(base, skip_close_check=True)
    env.close()


def test_make_keyword_arguments_override_the_registered_ones():
    env = gymnasium.make(ENV_ID, external=["SG2"], duration=0.05, control_dt=0.05, wind="constant")
    base = env.unwrapped
    assert base.action_names == ("SG2.Efd",) and base.duration == 0.05
    ep = base.plant.sg_units[[u.name for u in base.plant.sg_units].index("SG2")].ep
    np.testing.assert_array_equal(env.action_space.low, [ep.efd_min])
    np.testing.assert_array_equal(env.action_space.high, [ep.efd_max])
    env.reset(seed=0)
    _, _, term, trunc, _ = env.step(base.plant.action0)
    assert trunc and not term


def test_rotor_voltage_bounds_are_the_converters_largest_voltage_before_the_trip():
    """``k_vr vdc_trip``: the rotor voltage the RSC can apply at the highest DC voltage an episode
    reaches (the protection trips above it); the operating-point action lies inside."""
    from envs.frt import rotor_voltage_max

    env = RPSGymEnv(**{**DEFAULT_KWARGS, "duration": 0.02})
    u = env.plant.dfig_units[0]
    v = float(rotor_voltage_max(u.cp.vdc_trip / u.cp.vdc_nom, u.frt))
    assert v == pytest.approx(u.frt.k_vr * 1900.0 / 1150.0, rel=1e-12)
    low, high = action_bounds(env.plant)
    np.testing.assert_array_equal(low, [-v, -v])
    np.testing.assert_array_equal(high, [v, v])
    assert env.plant.action0 in env.action_space


def test_reset_seeds_np_random_like_gymnasium_seeding():
    """``reset(seed=s)`` draws the episode (the turbulent wind) from ``np_random``, the stream of
    ``gymnasium.utils.seeding.np_random(s)``; ``reset()`` without a seed uses the generator the
    env holds."""
    from gymnasium.utils import seeding

    env = RPSGymEnv(**{**DEFAULT_KWARGS, "duration": 0.05})
    env.reset(seed=7)
    env2 = RPSGymEnv(**{**DEFAULT_KWARGS, "duration": 0.05})
    env2.np_random = seeding.np_random(7)[0]
    env2.reset()                                  # keeps the generator it was given
    a = np.array([env.step(env.plant.action0)[4]["wind_speed"] for _ in range(3)])
    b = np.array([env2.step(env2.plant.action0)[4]["wind_speed"] for _ in range(3)])
    np.testing.assert_array_equal(a, b)


def _loop_run(wrap):
    from trainers.controller_factory import ControllerSettings, make_controller
    from trainers.loop import run_episode

    env = RPSGymEnv("rps", duration=0.3, control_dt=0.01, external=["WF"], slip=0.1, wind="turbulent")
    env = wrap(env)
    adapter = make_controller("adm", env, ControllerSettings(eta=20.0, seed=0))
    return env, run_episode(env, adapter, None, seed=3, checkpoint_every_s=0.0)


def test_adm_loop_runs_through_standard_wrappers():
    """ADM-MPC's closed loop through ``RecordEpisodeStatistics(TimeLimit(...))``: the wrappers see
    every step (the recorded episode length is the loop's step count) and the run is the same,
    metric by metric, as on the bare environment."""
    from gymnasium.wrappers import RecordEpisodeStatistics, TimeLimit

    env, wrapped = _loop_run(lambda e: RecordEpisodeStatistics(TimeLimit(e, max_episode_steps=1000)))
    _, bare = _loop_run(lambda e: e)
    assert wrapped.metrics["steps"] == 30 and list(env.length_queue) == [30]
    assert np.isfinite(env.return_queue[-1]) and env.return_queue[-1] < 0.0
    for k in ("p_rmse", "q_rmse", "p_max_abs_err", "vdc_max_v", "updates", "mean_mismatch", "final_weights",
              "duration_s", "terminated", "reason"):
        assert wrapped.metrics[k] == bare.metrics[k], k


def test_time_limit_wrapper_truncation_ends_the_loop():
    """A ``TimeLimit`` shorter than the scenario truncates the episode; the loop stops there
    (it follows ``terminated``/``truncated`` from ``step``, not the env's own end)."""
    from gymnasium.wrappers import TimeLimit

    _, r = _loop_run(lambda e: TimeLimit(e, max_episode_steps=12))
    assert r.metrics["steps"] == 12 and r.metrics["duration_s"] == pytest.approx(0.12)
    assert not r.metrics["terminated"]


def test_envs_import_without_gymnasium():
    """gymnasium is optional: with it unimportable, ``envs``, ``envs.env`` and the closed loop
    import and an RPSEnv steps; ``envs.gym_env`` raises ImportError naming gymnasium."""
    code = (
        "import sys; sys.modules['gymnasium'] = None\n"
        "import envs, envs.env\n"
        "e = envs.env.RPSEnv('rps', duration=0.02, control_dt=0.01); e.reset(seed=0); e.step(None)\n"
        "try:\n"
        "    import envs.gym_env\n"
        "except ImportError as exc:\n"
        "    print('ImportError', exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "ImportError" in out.stdout and "gymnasium" in out.stdout
