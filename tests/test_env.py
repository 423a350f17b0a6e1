"""RPSEnv: the Gymnasium-shaped interface, seeding, actions, termination."""
import numpy as np
import pytest

from envs.env import RPSEnv
from envs.errors import ActionError


@pytest.fixture(scope="module")
def env_ext():
    # the farm driven by the action (rotor voltages), the SGs keep AVR + PSS + governor
    return RPSEnv("rps", duration=0.2, control_dt=0.02, external=["WF"], wind="turbulent")


def test_reset_returns_obs_and_info_with_the_documented_layout(env_ext):
    obs, info = env_ext.reset(seed=0)
    assert obs.shape == (len(env_ext.observation_names),)
    parts = env_ext.split(obs)
    assert set(parts) == {"SG1", "SG2", "WF"}
    assert list(env_ext.plant.measurement_names["WF"]) == ["Ps", "Qs", "Vt", "Iq", "Id", "omega_r", "Vdc",
                                                           "Pref", "Psref", "Qsref"]
    assert list(env_ext.plant.measurement_names["SG1"]) == ["Pe", "Qe", "Vt", "Iq", "Id", "omega"]
    assert env_ext.action_names == ("WF.Vqr", "WF.Vdr")
    for key in ("x", "state_names", "wind_speed", "fault_active", "t"):
        assert key in info
    assert info["x"].shape == (len(info["state_names"]),)


def test_measurements_are_consistent_with_the_state(env_ext):
    obs, info = env_ext.reset(seed=0)
    wf = env_ext.split(obs)["WF"]
    names = env_ext.plant.measurement_names["WF"]
    x = info["x"]
    assert wf[names.index("omega_r")] == pytest.approx(x[env_ext.plant.layout.index("WF.omega_r")])
    # Ps from V and I in the machine frame (generator convention, Eq. 3 rederived): P = Vq Iq + Vd Id
    sg = env_ext.split(obs)["SG1"]
    sgn = env_ext.plant.measurement_names["SG1"]
    assert sg[sgn.index("omega")] == pytest.approx(x[env_ext.plant.layout.index("SG1.omega")])


def test_same_seed_same_trajectory_different_seed_different(env_ext):
    def run(seed):
        obs, _ = env_ext.reset(seed=seed)
        u = env_ext.plant.action0.copy()
        out = [obs]
        for _ in range(5):
            obs, r, term, trunc, info = env_ext.step(u)
            out.append(obs)
        return np.array(out), info["wind_speed"]

    a, wa = run(1)
    b, wb = run(1)
    c, wc = run(2)
    np.testing.assert_array_equal(a, b)
    assert np.array_equal(wa, wb)
    assert not np.array_equal(wa, wc)
    assert np.max(np.abs(a - c)) > 0


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((1, 2)), np.array([np.nan, 0.0]),
                                 np.array([np.inf, 0.0]), None, "abc"])
def test_bad_actions_raise_action_error_naming_the_shape(env_ext, bad):
    env_ext.reset(seed=0)
    with pytest.raises(ActionError, match=r"\(2,\)"):
        env_ext.step(bad)


def test_episode_truncates_at_the_end_of_the_scenario():
    env = RPSEnv("rps", duration=0.1, control_dt=0.05)
    env.reset(seed=0)
    _, _, term, trunc, _ = env.step(None)
    assert not term and not trunc
    _, _, term, trunc, info = env.step(None)
    assert trunc and not term and info["t"] == pytest.approx(0.1)
    with pytest.raises(RuntimeError):
        env.step(None)


def test_loss_of_synchronism_terminates_with_the_reason():
    # conventional system: a 1 s bolted fault at B3-1 throws the machines out of step
    from envs.faults import BusFault

    env = RPSEnv("cps", events=[BusFault(bus="B3-1", t_on=0.0, t_clear=1.0)], duration=3.0, control_dt=0.05)
    env.reset(seed=0)
    for _ in range(60):
        _, _, term, trunc, info = env.step(None)
        if term or trunc:
            break
    assert term and not trunc, "expected loss of synchronism"
    assert "synchronism" in info["reason"]
    assert info["angle_spread_deg"] > 180.0
    # it stopped at the first plant step past 180 degrees, not at the end of the interval
    assert info["angle_spread_deg"] < 181.0
    assert abs(info["t"] / 0.05 - round(info["t"] / 0.05)) > 1e-6


def test_dc_overvoltage_trips_the_protection():
    env = RPSEnv("rps", duration=0.1, control_dt=0.05)
    _, info = env.reset(seed=0)
    x = info["x"].copy()
    i = env.plant.layout.index("WF.vdc")
    x[i] = 2000.0 / 1150.0  # above the 1900 V trip level
    env.reset(options={"x0": x})
    _, _, term, _, info = env.step(None)
    assert term and "protection trip" in info["reason"] and "WF" in info["reason"]


def test_external_sg_field_voltage_action():
    env = RPSEnv("rps", duration=0.1, control_dt=0.05, external=["SG2"])
    env.reset(seed=0)
    assert env.action_names == ("SG2.Efd",)
    u = env.plant.action0.copy()
    obs0, *_ = env.step(u)
    env.reset(seed=0)
    obs1, *_ = env.step(u + 0.2)
    # a higher field voltage raises SG2's reactive output
    q = env.plant.measurement_names["SG2"].index("Qe")
    assert env.split(obs1)["SG2"][q] > env.split(obs0)["SG2"][q]


def test_a_wind_callable_is_sampled_each_interval_with_the_episode_generator():
    from envs.system import Plant

    plant = Plant.from_case("rps")
    seen = []

    def wind(t, rng):
        seen.append(t)
        return plant.wind_speed0 + rng.uniform(0.0, 0.5)

    env = RPSEnv(duration=0.06, control_dt=0.02, wind=wind, plant=plant)
    env.reset(seed=5)
    w = [env.step(None)[4]["wind_speed"][0] for _ in range(3)]
    assert seen == pytest.approx([0.0, 0.0, 0.02, 0.04])
    ref = np.random.default_rng(5)
    expected = [plant.wind_speed0[0] + ref.uniform(0.0, 0.5) for _ in range(4)][1:]
    np.testing.assert_allclose(w, expected)


def test_reward_is_minus_the_squared_tracking_errors_and_speed_deviations():
    """The default reward, from the observation by name: ``-(Ps - Psref)^2 - (Qs - Qsref)^2`` per
    DFIG and ``-(100 (omega - 1))^2`` per SG, on a 3-turbine farm with the action moved off rest."""
    from envs.case import load_case

    case = load_case("rps-farm", n_dfig=3)
    names = [case.generators[k].name for k in case.dfig_idx]
    env = RPSEnv(case, duration=0.05, control_dt=0.01, external=names, slip=0.1)
    env.reset(seed=0)
    a = env.plant.action0 * 1.05
    for _ in range(3):
        obs, r, _, _, _ = env.step(a)
        d, want = env.split(obs), 0.0
        for g, kind in zip(env.plant.gen_names, env.plant.gen_kinds):
            m = dict(zip(env.plant.measurement_names[g], d[g]))
            want -= ((m["Ps"] - m["Psref"]) ** 2 + (m["Qs"] - m["Qsref"]) ** 2 if kind == "dfig"
                     else (100.0 * (m["omega"] - 1.0)) ** 2)
        assert r == pytest.approx(want, rel=1e-14) and r < 0.0


def test_set_termination_without_protection_runs_past_the_trip():
    """``plant.set_termination(protection=False)``: an over-voltage no longer ends the episode;
    the DC-link collapse (model validity) still does; a non-bool is a TypeError."""
    env = RPSEnv("rps", duration=0.1, control_dt=0.05)
    _, info = env.reset(seed=0)
    x = info["x"].copy()
    i = env.plant.layout.index("WF.vdc")
    x[i] = 2000.0 / 1150.0
    env.plant.set_termination(protection=False)
    assert env.plant.termination_reason(x) is None and not env.plant.terminates(x)
    env.reset(options={"x0": x})
    _, _, term, _, _ = env.step(None)
    assert not term
    x[i] = 0.05
    assert "collapse" in env.plant.termination_reason(x) and env.plant.terminates(x)
    with pytest.raises(TypeError, match="bool"):
        env.plant.set_termination(protection="no")


def test_get_state_set_state_continues_the_episode_exactly(env_ext):
    """``get_state`` after 3 steps, 2 more steps; then ``reset(seed)`` + ``set_state`` and the same
    2 steps: bit-identical observations, wind and rewards."""
    env_ext.reset(seed=4)
    u = env_ext.plant.action0.copy()
    for _ in range(3):
        env_ext.step(u)
    st = env_ext.get_state()
    want = [env_ext.step(u) for _ in range(2)]
    env_ext.reset(seed=4)
    env_ext.set_state(st)
    assert env_ext.t == st["time"]
    got = [env_ext.step(u) for _ in range(2)]
    for (oa, ra, *_, ia), (ob, rb, *_, ib) in zip(want, got):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ia["wind_speed"], ib["wind_speed"])
        assert ra == rb


def test_set_state_rejects_a_state_of_another_layout(env_ext):
    env_ext.reset(seed=0)
    st = env_ext.get_state()
    with pytest.raises(ValueError, match="shape"):
        env_ext.set_state({**st, "x": st["x"][:-1]})
    with pytest.raises(ValueError, match="missing"):
        env_ext.set_state({"x": st["x"]})


def test_unwrapped_is_the_env_itself(env_ext):
    assert env_ext.unwrapped is env_ext
