"""The adapter's phase-locked loop on the reconstructed terminal-voltage angle (``pll_hz``).

Type-2 PLL, per sample ``Ts``: ``pred = theta_hat + Ts w_hat``, ``e = wrap(theta_meas - pred)``,
``theta_hat = pred + kp Ts e``, ``w_hat += ki Ts e`` with ``kp = sqrt(2) wn``, ``ki = wn^2``:
checked against that recursion written out here, zero steady-state error on a frequency offset
(an angle ramp), the wrap at +-pi, single and farm paths equal, checkpoint/restore exact.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from envs.env import RPSEnv
from trainers.plant_banks import rotation
from trainers.controller_factory import ControllerError, ControllerSettings, make_controller

warnings.filterwarnings("ignore", category=UserWarning)


def _rot_obs(env, obs, a, name="WF"):
    g = env.observation_slices[name]
    mn = env.plant.measurement_names[name]
    ii = [g.start + mn.index("Iq"), g.start + mn.index("Id")]
    o = obs.copy()
    o[ii] = rotation(a) @ obs[ii]
    return o


def _adapter(hz=2.0, dt=0.01):
    env = RPSEnv("rps", duration=1.0, control_dt=dt, external=["WF"], slip=0.1)
    ad = make_controller("bdm", env, ControllerSettings(pll_hz=hz))
    obs, _ = env.reset()
    return env, ad, obs


def test_pll_is_the_type2_recursion_and_tracks_a_frequency_offset():
    hz, Ts = 2.0, 0.01
    env, ad, obs = _adapter(hz, Ts)
    th0 = float(ad._theta[0])
    wn = 2 * math.pi * hz
    kp, ki = math.sqrt(2) * wn, wn * wn
    dw = 2 * math.pi * 60 * 2e-3          # a 2e-3 pu frequency offset, rad/s
    th, w = th0, 0.0
    for k in range(400):                  # 4 s; the measured angle winds past +-pi
        true = th0 + dw * Ts * k
        ad._gather(_rot_obs(env, obs, true - th0))
        pred = th + Ts * w
        e = math.remainder(true - pred, 2 * math.pi)
        th, w = pred + kp * Ts * e, w + ki * Ts * e
        assert float(ad._theta[0]) == pytest.approx(th, abs=1e-9)
    assert float(ad._w_pll[0]) == pytest.approx(dw, rel=1e-3)     # locked on the frequency
    assert abs(math.remainder(float(ad._theta[0]) - true, 2 * math.pi)) < 1e-4   # zero ramp error
    # the rotation the MPC sees is by the estimate
    phi = float(ad._theta[0]) - ad.theta_ref
    assert ad._cos[0] == pytest.approx(math.cos(phi), abs=1e-12)


def test_without_pll_the_angle_is_the_sample_reconstruction():
    env = RPSEnv("rps", duration=1.0, control_dt=0.01, external=["WF"], slip=0.1)
    ad = make_controller("bdm", env, ControllerSettings(pll_hz=None))
    obs, _ = env.reset()
    th0 = float(ad._theta[0])
    ad._gather(_rot_obs(env, obs, 0.3))
    assert float(ad._theta[0]) == pytest.approx(th0 + 0.3, abs=1e-10)


def test_pll_farm_path_equals_single_path():
    """The numpy (farm) path and the float (single machine) path are the same recursion: the same
    rotation sequence gives the same angle increments on every turbine (the recursion is
    invariant to a constant angle offset)."""
    from envs.case import load_case

    env1, a1, obs1 = _adapter()
    case = load_case("rps-farm", n_dfig=3)
    names = [case.generators[k].name for k in case.dfig_idx]
    envf = RPSEnv(case, duration=1.0, control_dt=0.01, external=names, slip=0.1)
    af = make_controller("bdm", envf, ControllerSettings(pll_hz=2.0), case=case)
    obsf, _ = envf.reset()
    th_f0, th_s0 = af._theta.copy(), float(a1._theta[0])
    for k in range(50):
        o = obsf
        for n in names:
            o = _rot_obs(envf, o, 0.02 * k, n)
        af._gather(o)
        a1._gather(_rot_obs(env1, obs1, 0.02 * k))
    inc_single = float(a1._theta[0]) - th_s0
    assert abs(inc_single) > 0.5
    np.testing.assert_allclose(af._theta - th_f0, inc_single, rtol=0, atol=1e-10)
    np.testing.assert_allclose(af._w_pll, a1._w_pll[0], rtol=0, atol=1e-9)


def test_pll_checkpoint_restore_is_exact_and_bad_setting_is_typed():
    env, a, obs = _adapter()
    for k in range(30):
        a._gather(_rot_obs(env, obs, 0.01 * k))
    ck = a.checkpoint()
    _, b, _ = _adapter()
    b.restore(ck)
    np.testing.assert_array_equal(b._w_pll, a._w_pll)
    np.testing.assert_array_equal(b._theta, a._theta)
    o = _rot_obs(env, obs, 0.31)
    np.testing.assert_array_equal(a.act(o), b.act(o))
    for bad in (0.0, -1.0, math.nan, "fast"):
        with pytest.raises(ControllerError, match="pll_hz"):
            ControllerSettings(pll_hz=bad)
