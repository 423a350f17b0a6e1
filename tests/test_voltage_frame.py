"""The voltage-oriented controller frame (trainers/plant_banks.py ``voltage_frame``, trainers/controller_factory.py
``voltage_oriented``): the DFIG equations are rotation equivariant, the member change of frame is a
similarity, the reconstructed angle is the plant's terminal-voltage angle, the adapter is
equivariant under a rotation of every measured phasor, and a closed loop whose phasors rotate by
more than 90 degrees survives with the fix and collapses without it."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from envs.dfig import dfig_derivatives, dfig_outputs, dfig_terminal_voltage
from envs.env import RPSEnv
from envs.system import Plant
from trainers.plant_banks import build_bank, local_model, rotation, voltage_angle, voltage_frame
from trainers.controller_factory import ControllerSettings, make_controller

warnings.filterwarnings("ignore", category=UserWarning)


def _wf(plant):
    return next(u for u in plant.dfig_units if u.name == "WF")


def test_rotation_is_counterclockwise_on_qd():
    """R(pi/2) turns the q axis into the d axis; R(-theta) puts V = |V| (cos, sin) on the q axis."""
    np.testing.assert_allclose(rotation(math.pi / 2) @ [1.0, 0.0], [0.0, 1.0], atol=1e-15)
    th = 0.7
    np.testing.assert_allclose(rotation(-th) @ (2.0 * np.array([math.cos(th), math.sin(th)])), [2.0, 0.0],
                               atol=1e-15)


def test_dfig_equations_are_rotation_equivariant():
    """The premise of the frame change: rotating every [q, d] pair (E', I_T, u) by one angle rotates
    dE'/dt by it, leaves domega/dt and [Ps, Qs] unchanged (envs.dfig, random point)."""
    plant = Plant.from_case("rps", slip=0.1, external=["WF"])
    p = _wf(plant).p
    rng = np.random.default_rng(3)
    x = np.array([0.9, 0.8, 0.3]) + 0.1 * rng.standard_normal(3)
    i, u = rng.standard_normal(2), 0.1 * rng.standard_normal(2)
    for phi in (0.3, -1.2, 2.5):
        r = rotation(phi)
        T = np.eye(3)
        T[1:, 1:] = r
        np.testing.assert_allclose(dfig_derivatives(T @ x, r @ i, r @ u, 0.7, p),
                                   T @ dfig_derivatives(x, i, u, 0.7, p), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(dfig_outputs(T @ x, r @ i, p), dfig_outputs(x, i, p), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("slip", [0.2, -0.2])
@pytest.mark.parametrize("ref", [0.0, 0.4])
def test_member_frame_change_is_a_similarity(slip, ref):
    """Same eigenvalues of A = A1 + A2 M_ii, same transfer function up to the input rotation
    (G'(s) r = G(s), C = C1 + C2 M_ii), operating voltage (envs.dfig.dfig_terminal_voltage of the
    rotated x0, I_T0) at angle ``ref`` with the same magnitude, y0 unchanged."""
    lm = local_model("rps", slip, "WF")
    vf = voltage_frame(lm, ref)
    b, c = lm.blocks, vf.blocks
    p = _wf(Plant.from_case("rps", slip=slip, external=["WF"])).p
    v0 = dfig_terminal_voltage(b["x0"], b["I_T0"], p)
    th0 = math.atan2(v0[1], v0[0])
    assert vf.frame_angle == pytest.approx(th0 - ref, abs=1e-12)
    r = rotation(-(th0 - ref))

    def sys_(k):
        A = k["A1"] + k["A2"] @ k["M_ii"]
        return A, k["B"], k["C1"] + k["C2"] @ k["M_ii"]

    A, B, C = sys_(b)
    A2, B2, C2 = sys_(c)
    ev = lambda M: np.sort_complex(np.linalg.eigvals(M))  # noqa: E731
    np.testing.assert_allclose(ev(A2), ev(A), rtol=1e-10, atol=1e-9)
    for s in (0.5, 10j, 3.0 + 50j):
        G = C @ np.linalg.solve(s * np.eye(3) - A, B)
        G2 = C2 @ np.linalg.solve(s * np.eye(3) - A2, B2)
        np.testing.assert_allclose(G2 @ r, G, rtol=1e-9, atol=1e-12)
    v1 = dfig_terminal_voltage(c["x0"], c["I_T0"], p)
    assert math.atan2(v1[1], v1[0]) == pytest.approx(ref, abs=1e-12)
    assert np.hypot(*v1) == pytest.approx(np.hypot(*v0), rel=1e-12)
    np.testing.assert_array_equal(c["y0"], b["y0"])
    np.testing.assert_allclose(c["u0"], r @ b["u0"], atol=1e-15)


def test_bank_records_member_angles_and_defaults_to_the_plant_frame():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b0, i0 = build_bank("rps", "WF", slips=(0.2, -0.2), Ts=0.01)
        b1, i1 = build_bank("rps", "WF", slips=(0.2, -0.2), Ts=0.01, voltage_angle=0.1)
    assert i0.voltage_angle is None and i1.voltage_angle == 0.1
    assert i0.member_angles == i1.member_angles
    assert [m.frame_angle for m in i0.models] == [0.0, 0.0]
    np.testing.assert_allclose([m.frame_angle for m in i1.models], np.array(i1.member_angles) - 0.1, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(b1.u_op.numpy(), axis=1), np.linalg.norm(b0.u_op.numpy(), axis=1))
    with pytest.raises(ValueError):
        build_bank("rps", "WF", slips=(0.1,), voltage_angle=float("nan"))


def test_reconstructed_angle_is_the_plant_terminal_voltage_angle():
    """voltage_angle(Ps, Qs, Iq, Id) of the env measurement equals atan2(Vd, Vq) of the plant's
    own network solution, at the operating point and at a perturbed (non-equilibrium) state."""
    plant = Plant.from_case("rps", slip=0.05, external=["WF"])
    u = _wf(plant)
    j = list(plant.gen_names).index("WF")
    rng = np.random.default_rng(0)
    for k in range(3):
        x = np.array(plant.x0, dtype=float)
        if k:
            x[np.arange(x.size)[u.i_m][1:]] += 0.05 * rng.standard_normal(2)   # E'q, E'd
        m = plant.measure(0.0, x)["WF"]
        _, v_t = plant.network_solution(x)
        want = math.atan2(v_t[j][1], v_t[j][0])
        assert float(voltage_angle(m["Ps"], m["Qs"], m["Iq"], m["Id"])) == pytest.approx(want, abs=1e-10)


def _rotated_obs(env, obs, a):
    g = env.observation_slices["WF"]
    mn = env.plant.measurement_names["WF"]
    ii = [g.start + mn.index("Iq"), g.start + mn.index("Id")]
    o = obs.copy()
    o[ii] = rotation(a) @ obs[ii]
    return o


@pytest.mark.parametrize("kind", ["adm", "bdm"])
def test_adapter_is_equivariant_under_a_rotation_of_the_phasors(kind):
    """Two identical adapters, one fed every measured current rotated by a (Ps, Qs unchanged: a
    rotated network angle), for several steps: the actions differ by exactly R(a); the fixed-frame
    adapter does not have the property."""
    env = RPSEnv("rps", duration=0.3, control_dt=0.01, external=["WF"], slip=0.1)
    a = 0.6
    for vo in (True, False):
        s = ControllerSettings(eta=5.0, voltage_oriented=vo, pll_hz=None)   # the raw angle: exact equivariance
        A, B = make_controller(kind, env, s), make_controller(kind, env, s)
        obs, _ = env.reset()
        diffs = []
        for _ in range(5):
            ua = A.act(obs).copy()
            ub = B.act(_rotated_obs(env, obs, a)).copy()
            diffs.append(np.abs(ub - rotation(a) @ ua).max())
            obs, *_ = env.step(ua)
        if vo:
            assert max(diffs) < 1e-10
        else:
            assert max(diffs) > 1e-2


def test_angle_is_held_without_power_and_resume_is_exact():
    env_a = RPSEnv("rps", duration=0.3, control_dt=0.01, external=["WF"], slip=0.1)
    env_b = RPSEnv("rps", duration=0.3, control_dt=0.01, external=["WF"], slip=0.1)
    a = make_controller("adm", env_a, ControllerSettings(eta=5.0, pll_hz=None))
    obs, _ = env_a.reset()
    for _ in range(6):
        obs, *_ = env_a.step(a.act(obs))
    g = env_a.observation_slices["WF"]
    mn = env_a.plant.measurement_names["WF"]
    dead = obs.copy()
    dead[[g.start + mn.index("Ps"), g.start + mn.index("Qs")]] = 0.0
    a._gather(obs)
    th = a._theta.copy()
    a._gather(dead)
    np.testing.assert_array_equal(a._theta, th)                 # held where the inverse is singular
    obs_r = _rotated_obs(env_a, obs, 0.4)
    a._gather(obs_r)
    assert a._theta[0] == pytest.approx(th[0] + 0.4, abs=1e-10)   # and follows a rotation
    ck = a.checkpoint()
    b = make_controller("adm", env_b, ControllerSettings(eta=5.0, seed=3, pll_hz=None))
    b.restore(ck)
    np.testing.assert_array_equal(b._theta, a._theta)
    o = _rotated_obs(env_a, obs, 0.1)
    np.testing.assert_array_equal(a.act(o), b.act(o))
    np.testing.assert_array_equal(a.act(obs), b.act(obs))


def _wind_step_loop(kind, voltage_oriented, T=20.0, ramp=10.0, dv=1.5):
    """rps at the first Table 1 plateau; the farm's wind rises by dv m/s over a half-cosine ramp
    from t = 1 s: the farm power rises, the governor-less SGs speed up and every phasor rotates
    in the fixed 60 Hz frame (more than 90 degrees within T)."""
    from trainers.experiments import _setpoint_slips

    torch.set_num_threads(1)
    plant = Plant.from_case("rps", slip=_setpoint_slips()[0], external=["WF"])
    v1 = float(plant.wind_speed0[0])

    def wind(t, rng):
        x = min(max(t - 1.0, 0.0), ramp) / ramp
        return np.array([v1 + dv * 0.5 * (1 - math.cos(math.pi * x))])

    env = RPSEnv("rps", duration=T, control_dt=0.01, wind=wind, plant=plant)
    # the deadbeat move weight and the plant's Ps reference, against which the error is measured
    ad = make_controller(kind, env, ControllerSettings(voltage_oriented=voltage_oriented, W_u=(0.1, 0.1),
                                                       ps_reference="raw"), case="rps")
    g = env.observation_slices["WF"]
    mn = plant.measurement_names["WF"]
    ip, ir = g.start + mn.index("Ps"), g.start + mn.index("Psref")
    ii = [g.start + mn.index(n) for n in ("Qs", "Iq", "Id")]
    obs, _ = env.reset()
    ep, th = [], []
    while True:
        obs, _, term, trunc, info = env.step(ad.act(obs))
        ep.append(abs(obs[ir] - obs[ip]))
        th.append(float(voltage_angle(obs[ip], *obs[ii])))
        if term or trunc:
            break
    return term, info["t"], np.array(ep), np.unwrap(np.array(th))


@pytest.mark.parametrize("kind", ["bdm", "adm"])
def test_rotating_phasors_voltage_frame_survives_fixed_frame_collapses(kind):
    """The regression of the mppt first-ramp collapse, made fast: with the voltage-oriented frame the
    loop tracks Psref within 1e-3 pu after the first second although V_T turns by > 90 deg; the
    fixed-frame controller (the old code) is terminated before the end (DC-link collapse)."""
    term, t_end, ep, th = _wind_step_loop(kind, True)
    assert not term and t_end == pytest.approx(20.0)
    assert abs(th[-1] - th[0]) > math.radians(90)
    assert ep[100:].max() < 1e-3
    term_old, t_old, ep_old, _ = _wind_step_loop(kind, False)
    assert term_old or ep_old.max() > 0.1


def test_gathered_current_is_the_measured_one_rotated_single_and_farm():
    """The adapter's controller-frame current equals R(-(theta - theta_ref)) [Iq, Id] with theta
    from voltage_angle, for one machine (float path) and a 3-turbine farm (array path), with the
    measured currents rotated by different angles per turbine; the action is rotated back."""
    from envs.case import load_case

    case = load_case("rps-farm", n_dfig=3)
    names = [case.generators[k].name for k in case.dfig_idx]
    for external, c in ((["WF"], "rps"), (names, case)):
        env = RPSEnv(c, duration=0.1, control_dt=0.01, external=external, slip=0.1)
        ad = make_controller("bdm", env, ControllerSettings(pll_hz=None), case=c)
        obs, _ = env.reset()
        o = obs.copy()
        for b, g in enumerate(external):
            sl, mn = env.observation_slices[g], env.plant.measurement_names[g]
            ii = [sl.start + mn.index("Iq"), sl.start + mn.index("Id")]
            o[ii] = rotation(0.3 * (b + 1)) @ obs[ii]
        ad._gather(o)
        for b, g in enumerate(external):
            sl, mn = env.observation_slices[g], env.plant.measurement_names[g]
            ps, qs, iq, id_ = (o[sl.start + mn.index(n)] for n in ("Ps", "Qs", "Iq", "Id"))
            th = float(voltage_angle(ps, qs, iq, id_))
            assert ad._theta[b] == pytest.approx(th, abs=1e-12)
            np.testing.assert_allclose(ad._i[b], rotation(-(th - ad.theta_ref)) @ [iq, id_], atol=1e-14)
        u = np.arange(1.0, 2 * len(external) + 1).reshape(-1, 2) * 0.01
        ad._write_action(u)
        for b, g in enumerate(external):
            ia = [list(env.action_names).index(f"{g}.Vqr"), list(env.action_names).index(f"{g}.Vdr")]
            np.testing.assert_allclose(ad._action[ia], rotation(ad._theta[b] - ad.theta_ref) @ u[b], atol=1e-15)


def test_voltage_reference_setting():
    """voltage_reference=0: V_T on the controller's q axis; the start is still bumpless (u0 rotated
    into that frame), the bank is built at that angle, and the ADM sign matrix is that frame's
    majority pattern (dQs/dVqr > 0 for S = 0.2, 0.1, 0.01 at 10 ms). NaN is rejected."""
    from trainers.controller_factory import ControllerError

    env = RPSEnv("rps", duration=0.1, control_dt=0.01, external=["WF"], slip=0.1)
    ad = make_controller("adm", env, ControllerSettings(voltage_reference=0.0))
    assert ad.theta_ref == 0.0 and ad.bank_info.voltage_angle == 0.0
    obs, _ = env.reset()
    np.testing.assert_allclose(ad.act(obs), env.plant.action0, atol=2e-3)
    np.testing.assert_array_equal(ad.J_sign.numpy(), [[1, 1], [1, 1]])
    d = make_controller("adm", env, ControllerSettings())
    assert d.theta_ref == pytest.approx(d.bank_info.member_angles[1], abs=1e-9)   # slip 0.1 plant = member 1
    with pytest.raises(ControllerError):
        make_controller("bdm", env, ControllerSettings(voltage_reference=float("nan")))
