"""The fair comparison of the DFIG controllers (trainers/tuning.md): one tuning procedure for the
closed-loop speed of the power loop, applied per control sample; the MPC's Ps reference formed as
the PI's; the plant-Jacobian sign matrix as a public controller option."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def _bank(Ts, slips=(0.1,), **kw):
    from trainers.plant_banks import build_bank

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_bank("rps", "WF", slips=slips, Ts=Ts, **kw)[0]


def test_matched_move_weight_gives_the_pis_rise_time_at_every_sample():
    """At 10 ms and at 1 ms the matched weight's Ps rise time is the PI's 1/alpha_o = 0.1 s within
    one sample (the bisection's 2 % in W_u and the whole-sample rise time); the weight is a
    per-sample quantity: the 10 ms weight used at 1 ms gives a loop twice as fast (tuning.md)."""
    from trainers.move_weight import matched_move_weight, pi_power_time_constant, step_time_constant

    target = pi_power_time_constant("rps", "WF")
    assert target == pytest.approx(0.1)
    w = {}
    for Ts in (0.01, 0.001):
        m = matched_move_weight("rps", "WF", 0.1, Ts, 10, 3, target)
        w[Ts] = m["W_u"]
        assert abs(m["tau_s"] - target) <= Ts + 1e-12
        assert step_time_constant(_bank(Ts), 0, (w[Ts], w[Ts])) == pytest.approx(m["tau_s"])
    assert w[0.001] > 1.5 * w[0.01]
    assert step_time_constant(_bank(0.001), 0, (w[0.01], w[0.01])) < 0.6 * target


def test_step_rise_time_equals_a_one_model_bdm_mpc_on_its_own_model():
    """Independent computation: BDM-MPC on a one-member bank (its weight is 1 whatever the
    Bayesian update does), with that member's model as the plant, has the rise time
    ``step_time_constant`` measures with fixed one-hot weights on a five-member bank."""
    from torchmpc.controller import BDMMPC, ControllerConfig
    from trainers.move_weight import step_time_constant

    Ts, wu = 0.01, 1e3
    bank5 = _bank(Ts, slips=(0.2, 0.1, 0.01, -0.1, -0.2))
    bank1 = _bank(Ts, slips=(0.1,))
    cfg = ControllerConfig(W_u=(wu, wu), u_min=(-0.5, -0.5), u_max=(0.5, 0.5), backend="torch")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = BDMMPC(bank1, 1, cfg, u0=bank1.u_op[0])
    F, G, H, g, f = (getattr(bank1, k)[0] for k in ("F", "G", "H", "g", "f"))
    x = torch.zeros(F.shape[0], dtype=bank1.dtype)
    x[:bank1.nx] = bank1.x_op[0]
    y0 = H @ x + g
    r = (y0 + torch.tensor([0.01, 0.0], dtype=bank1.dtype)).unsqueeze(0)
    tau = math.inf
    for k in range(300):
        iT = (bank1.i_op[0] + bank1.M_ii[0] @ (x[:bank1.nx] - bank1.x_op[0])).unsqueeze(0)
        u = c.step((H @ x + g).unsqueeze(0), iT, r).u[0]
        x = F @ x + G @ u + f
        if float((H @ x + g)[0] - y0[0]) >= (1 - math.exp(-1)) * 0.01:
            tau = (k + 1) * Ts
            break
    assert math.isfinite(tau)
    assert step_time_constant(bank5, 1, (wu, wu)) == pytest.approx(tau)


def test_default_settings_match_the_pi_and_a_given_weight_is_kept():
    from envs.env import RPSEnv
    from trainers.controller_factory import ControllerError, ControllerSettings, make_controller
    from trainers.move_weight import matched_move_weight

    env = RPSEnv("rps", duration=0.05, control_dt=0.01, external=["WF"], wind="constant")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = make_controller("bdm", env, ControllerSettings())
        b = make_controller("bdm", env, ControllerSettings(W_u=(0.1, 0.1)))
    m = a.move_weight
    assert m["rule"] == "matched" and m["Ts"] == 0.01
    assert m["member_slip"] == min(a.bank_info.slips, key=lambda s: abs(s - env.plant.slip0[0]))
    assert a.config.W_u == m["W_u"] == (matched_move_weight("rps", "WF", m["member_slip"], 0.01, 10, 3, 0.1)["W_u"],) * 2
    assert b.config.W_u == (0.1, 0.1) and b.move_weight["rule"] == "given"
    with pytest.raises(ControllerError, match="W_u"):
        ControllerSettings(W_u="fast")


def test_ps_reference_is_filtered_as_the_pis():
    """``ps_reference="pi"``: ``Psref = Pref - Pr_f`` with ``Pr_f`` the rotor power through the
    PI's first-order filter (T_pr = 10 ms) at the control sample; ``"raw"``: the plant's
    unfiltered ``Pref - Pr``. A step of the measured rotor power passes ``1 - exp(-Ts/T_pr)`` of
    itself in the first sample and all of it in the end."""
    from envs.env import RPSEnv
    from trainers.controller_factory import ControllerSettings, make_controller

    Ts = 0.001
    env = RPSEnv("rps", duration=0.05, control_dt=Ts, external=["WF"], wind="constant")
    obs, _ = env.reset(seed=0)
    names = list(env.observation_names)
    ips = names.index("WF.Psref")
    t_pr = env.plant.dfig_units[0].rp.t_pr
    out = {}
    for mode in ("pi", "raw"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ad = make_controller("bdm", env, ControllerSettings(ps_reference=mode, W_u=(1.0, 1.0)))
        ad._gather(obs)
        r0 = float(ad._r[0, 0])
        o = np.array(obs, dtype=float)
        o[ips] -= 0.1                                  # Pr = Pref - Psref up by 0.1 pu
        seq = []
        for _ in range(60):
            ad._gather(o)
            seq.append(float(ad._r[0, 0]) - r0)
        out[mode] = seq
    assert r0 == pytest.approx(obs[ips])
    a = math.exp(-Ts / t_pr)
    assert out["raw"][0] == pytest.approx(-0.1)
    assert out["pi"][0] == pytest.approx(-0.1 * (1 - a), rel=1e-9)
    assert out["pi"][1] == pytest.approx(-0.1 * (1 - a * a), rel=1e-9)
    assert out["pi"][-1] == pytest.approx(-0.1, rel=1e-2)


def test_frozen_adapter_carries_the_reference_filter_state():
    """The eig study's adapter map includes the Ps-reference filter as a controller state and
    equals the adapter's own ``act`` (BDM-MPC with its weighting frozen)."""
    import dataclasses

    from trainers.studies import eig as E
    from trainers.studies import eig_linear as EL

    from envs.env import RPSEnv

    with E.one_torch_thread():
        s = dataclasses.replace(E.EigConfig(control_dt=0.01).settings, pll_hz=None, W_u=(1.0, 1.0))
        st = E.settle("bdm", "rps", 0.1, "WF", 0.01, 0.1, s)
    ad, m0 = st.adapter, st.m_last
    idx = E.measurement_index(RPSEnv("rps", external=["WF"]).observation_names, "WF")
    rng = np.random.default_rng(3)
    with E.one_torch_thread(), E.FrozenAdapter(ad, idx, weights=st.weights, features=st.features) as fa:
        assert fa.pr_filter and fa.xi0.size == E.controller_state(ad.ctrl).size + 1
        assert fa.xi0[-1] == pytest.approx(float(ad._pr_f[0]))
        for _ in range(2):
            xi = fa.xi0 + 0.01 * rng.standard_normal(fa.xi0.size)
            m = m0.copy()
            m[idx["r"]] += 0.01 * rng.standard_normal(len(idx["r"]))
            xi_new, a = fa(xi, m)
            EL._state_put(ad.ctrl, xi[:-1])
            ad._pr_f[:] = xi[-1]
            np.testing.assert_array_equal(ad.act(m), a)
            np.testing.assert_array_equal(E.controller_state(ad.ctrl), xi_new[:-1])
            assert float(ad._pr_f[0]) == xi_new[-1]


def test_jacobian_sign_given_to_the_controller():
    """A bank without one common sign pattern (the fixed frame at 1 ms: dQs/dVqr changes sign at
    S = -0.2) makes ADMMPC's own derivation raise; the explicit ``jacobian_sign`` builds it with
    that matrix; a malformed matrix is a clear ValueError."""
    from torchmpc.controller import ADMMPC, ControllerConfig
    from torchmpc.errors import ModelBankError, ShapeError, UnknownOptionError

    bank = _bank(0.001, slips=(0.2, 0.1, 0.01, -0.1, -0.2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ModelBankError):
            ADMMPC(bank, 1, ControllerConfig(gain_kind="one_step"))
        S = ((1, 1), (-1, 1))
        c = ADMMPC(bank, 1, ControllerConfig(gain_kind="one_step", jacobian_sign=S))
    assert c.J_sign.tolist() == [[1.0, 1.0], [-1.0, 1.0]]
    with pytest.raises(UnknownOptionError, match="jacobian_sign"):
        ControllerConfig(jacobian_sign=((1, 2), (0, 1)))
    with pytest.raises(ShapeError, match="jacobian_sign"):
        ADMMPC(bank, 1, ControllerConfig(jacobian_sign=((1, 1, 1),)))


def _corner_ps(settings, T=1.5, dt=0.001):
    """Ps over the last third of a ``T`` s run of BDM-MPC at the MPPT speed corner (slip -0.205, on
    the characteristic's steep C-D segment; constant wind), 1 ms control sample, FRT in force."""
    from envs.env import RPSEnv
    from trainers.controller_factory import make_controller
    from trainers.experiments import case_with_frt

    env = RPSEnv(case_with_frt("rps"), slip=-0.205, control_dt=dt, external=["WF"], wind="constant", duration=T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad = make_controller("bdm", env, settings)
    obs, _ = env.reset(seed=0)
    ip = list(env.observation_names).index("WF.Ps")
    ps = []
    while True:
        obs, _, term, trunc, _ = env.step(ad.act(obs))
        ps.append(obs[ip])
        if term or trunc:
            break
    assert not term
    return np.asarray(ps[-len(ps) // 3:])


@pytest.mark.slow
def test_the_1ms_corner_oscillation_and_its_cause():
    """The 1 ms oscillation of ``mppt`` at the MPPT speed corner (trainers/tuning.md): with the
    per-sample deadbeat move weight W_u = 0.1 (a 2 ms Ps rise at 1 ms) and the plant's unfiltered
    Ps reference, BDM-MPC falls into a sustained Ps oscillation of about 0.3 pu peak to peak; with
    either the matched weight (the default) or the PI's filtered reference alone the same run is
    steady (peak to peak below 1e-3 pu)."""
    from trainers.controller_factory import ControllerSettings

    assert np.ptp(_corner_ps(ControllerSettings(W_u=(0.1, 0.1), ps_reference="raw"))) > 0.1
    assert np.ptp(_corner_ps(ControllerSettings())) < 1e-3
    assert np.ptp(_corner_ps(ControllerSettings(ps_reference="raw"))) < 1e-3
    assert np.ptp(_corner_ps(ControllerSettings(W_u=(0.1, 0.1)))) < 1e-3
