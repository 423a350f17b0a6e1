"""trainers/plant_banks.py on the real plant: the bank's one-step prediction against the nonlinear plant,
the disturbance column against the swing equation, the plant-Jacobian sign pattern over slip."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from envs.env import RPSEnv
from envs.system import Plant
from trainers.plant_banks import build_bank, local_model


def _bank(*args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_bank(*args, **kw)


@pytest.mark.parametrize("slip", [0.1, -0.2])
def test_one_step_prediction_is_first_order_exact(slip):
    """From the operating point, one control interval with a rotor-voltage step ``d``: the bank's
    prediction ``y = H (F x_op + G u + f) + g + h_y`` (h_y from the measured current at k+1, as the
    controller computes it) differs from the nonlinear plant by O(d^2): halving d quarters it."""
    Ts = 0.01
    bank, info = _bank("rps", "WF", slips=(slip,), Ts=Ts, Np=2, Nu=1)
    plant = Plant.from_case("rps", slip=slip, external=["WF"])
    a0 = np.asarray(plant.action0)
    np.testing.assert_allclose(a0, info.u_op[0], atol=1e-12)        # bank op point = plant op point
    env = RPSEnv("rps", duration=1.0, control_dt=Ts, plant=plant)
    sl, names = env.observation_slices["WF"], plant.measurement_names["WF"]
    iy = [sl.start + names.index(n) for n in ("Ps", "Qs")]
    ii = [sl.start + names.index(n) for n in ("Iq", "Id")]
    F, G, H, g, f = (getattr(bank, k)[0].numpy() for k in ("F", "G", "H", "g", "f"))
    C2, M, i_op = bank.C2[0].numpy(), bank.M_ii[0].numpy(), bank.i_op[0].numpy()
    xop = np.zeros(F.shape[0])
    xop[:3] = bank.x_op[0].numpy()
    obs0, _ = env.reset()
    np.testing.assert_allclose(H @ xop + g, obs0[iy], atol=1e-9)
    for direction in (np.array([1.0, 0.0]), np.array([0.0, 1.0])):
        errs, resp = [], []
        for d in (0.02, 0.01, 0.005):
            env.reset()
            obs, *_ = env.step(a0 + d * direction)
            x1 = F @ xop + G @ (a0 + d * direction) + f
            h_y = C2 @ (obs[ii] - i_op - M @ (x1[:3] - xop[:3]))
            errs.append(np.abs(H @ x1 + g + h_y - obs[iy]))
            resp.append(np.abs(obs[iy] - obs0[iy]))
        errs, resp = np.array(errs), np.array(resp)
        assert np.all(errs < 0.2 * resp.max(1, keepdims=True) + 1e-12)   # a prediction, not noise
        ratio = errs[:-1] / errs[1:]
        np.testing.assert_allclose(ratio, 4.0, rtol=0.1)                 # quadratic remainder


def test_disturbance_column_is_the_swing_equation():
    """DFIG: Bd = [1/(2H), 0, 0] (envs.dfig: d omega_r/dt = (Tm - Te - F omega)/(2H)); SG:
    Bd = [0, 0, 1/(2H), 0, ...] (the swing equation: Pm in the speed row)."""
    plant = Plant.from_case("rps", slip=0.1, external=["WF"])
    lm = local_model("rps", 0.1, "WF")
    h = plant.dfig_units[0].p.h
    np.testing.assert_allclose(lm.blocks["Bd"][:, 0], [0.5 / h, 0.0, 0.0], rtol=1e-9, atol=1e-12)
    sg = local_model("rps", 0.1, "SG1")
    p_sg = [u for u in plant.sg_units if u.name == "SG1"][0].p
    bd = np.zeros(p_sg.n_states)
    bd[2] = 0.5 / p_sg.h
    np.testing.assert_allclose(sg.blocks["Bd"][:, 0], bd, rtol=1e-9, atol=1e-12)
    assert abs(lm.slip_reached - 0.1) < 1e-9


def test_sg_bank_shapes_and_outputs():
    """An SG bank: u = [Efd], y = [Pe, Qe]; the operating outputs equal the plant's measurement."""
    bank, info = _bank("rps", "SG1", slips=(0.1, -0.1), Ts=0.01, Np=5, Nu=2)
    assert (bank.n, bank.nu, bank.ny, bank.ni) == (2, 1, 2, 2)
    assert info.kind == "sg" and info.u_names == ("Efd",) and info.y_names == ("Pe", "Qe")
    plant = Plant.from_case("rps", slip=0.1, external=["SG1"])
    m = plant.measure(0.0, plant.x0, plant.action0)["SG1"]
    np.testing.assert_allclose(info.y_op[0], [m["Pe"], m["Qe"]], atol=1e-9)


def test_jacobian_sign_pattern_over_slip():
    """Reported, not hidden. With the subtransient SGs, no kind of gain of the paper's five bank
    slips shares one sign pattern: at a 1 ms sample dQs/dVqr of the one-step gains H_j G_j changes
    sign between S = -0.1 and -0.2, that of the 10 ms step response ('horizon', Np = 10) and of
    the one-step gains at a 10 ms sample between S = 0.2 and 0.1 (S = 0.2 is slightly positive);
    the entry-wise majority of the one-step gains is [[+, +], [-, +]] (what the MPC adapter uses,
    ``gain_kind="auto"``). The DC gains of the members with a right-half-plane mode (S = -0.1,
    -0.2) have other signs (a DC gain of an unstable model is not a steady state); those of the
    others share the majority pattern."""
    from torchmpc.errors import ModelBankError
    from torchmpc.learning import jacobian_sign, one_step_gains

    from trainers.mpc_adapter import _pick_sign

    common = [[1.0, 1.0], [-1.0, 1.0]]
    bank1, info1 = _bank("rps", "WF", Ts=1e-3)
    g = one_step_gains(bank1, "one_step")
    with pytest.raises(ModelBankError):
        jacobian_sign(g)
    s = np.sign(g.numpy())
    assert np.argwhere((s != s[:1]).any(0)).tolist() == [[1, 0]]
    assert list(s[:, 1, 0]) == [-1, -1, -1, -1, 1]
    bank10, _ = _bank("rps", "WF", Ts=1e-2)
    for gk in (one_step_gains(bank1, "horizon"), one_step_gains(bank10, "one_step")):
        sk = np.sign(gk.numpy())
        assert np.argwhere((sk != sk[:1]).any(0)).tolist() == [[1, 0]]
        assert list(sk[:, 1, 0]) == [1, -1, -1, -1, -1]
    kind, S = _pick_sign(bank1, "auto")
    assert kind == "one_step-majority" and S.tolist() == common
    dc = np.sign(one_step_gains(bank10, "dc").numpy())
    unstable = [j for j, r in enumerate(info1.max_real_eig) if r > 0]
    assert unstable == [3, 4]
    assert all(dc[j].tolist() == common for j in range(5) if j not in unstable)
    assert all(dc[j].tolist() != common for j in unstable)


def test_unknown_generator_and_bad_slip():
    from envs.errors import UnknownNameError

    with pytest.raises(UnknownNameError):
        build_bank("rps", "NOPE", slips=(0.1,), Ts=0.01)
    with pytest.raises(ValueError):
        build_bank("rps", "WF", slips=(0.9,), Ts=0.01)
    with pytest.raises(ValueError):
        build_bank("rps", "WF", slips=(), Ts=0.01)


def _pbh_unobservable(F, H, tol=1e-9):
    """Eigenvalues of F with |lambda| >= 1 - 1e-9 that fail the PBH rank test on (F, H)."""
    bad = []
    n = F.shape[0]
    for lam in np.linalg.eigvals(F):
        if abs(lam) >= 1 - 1e-9:
            sv = np.linalg.svd(np.vstack([lam * np.eye(n) - F, H]), compute_uv=False)
            if sv[-1] <= tol * sv[0]:
                bad.append(lam)
    return bad


@pytest.mark.parametrize("Ts", [1e-3, 1e-2])
def test_sg_models_and_their_filter_dare(Ts):
    """Why the ``full`` SG member's filter fails, and that the reduced ones are well posed.

    ``full`` ([delta, E'q, omega], y = [Pe, Qe]): on the measured-current pair the filter is
    designed on, delta (and the torque state) are unobservable unit-circle modes (PBH test,
    independent of the library's solver), so no stabilising DARE solution exists: KalmanBank
    rejects the member at 1 ms and at 10 ms (whatever scipy's DARE returns on this CPU), naming
    the member and the eigenvalue 1. ``electrical`` and ``speed``: no such mode, the DARE solves
    at 1 ms and 10 ms, and the error dynamics of the filter as it is run ((I - L H_est) F_est)
    are stable with the default margin."""
    from torchmpc.errors import ModelBankError
    from torchmpc.estimation import KalmanBank, estimator_pair
    from torchmpc.stability import DEFAULT_STABILITY_MARGIN

    bank, info = _bank("cps", "SG3", slips=None, Ts=Ts, sg_model="full")
    Fe, He = (a[0] for a in estimator_pair(bank))
    assert len(_pbh_unobservable(Fe, He)) >= 1
    with pytest.raises(ModelBankError, match=r"^model 0 \(slip 0.0.*DARE.*unobservable.*lambda = 1\+0j"):
        KalmanBank(bank)
    for sgm, names, ny in (("electrical", ("SG3.Eq",), 2), ("speed", ("SG3.Eq", "SG3.omega"), 3)):
        bank, info = _bank("cps", "SG3", slips=None, Ts=Ts, sg_model=sgm)
        assert bank.nx == len(names) and bank.ny == ny and info.models[0].state_names == names
        Fe, He = (a[0] for a in estimator_pair(bank))
        assert _pbh_unobservable(Fe, He) == []
        L = KalmanBank(bank).L[0].numpy()
        rho = np.max(np.abs(np.linalg.eigvals((np.eye(Fe.shape[0]) - L @ He) @ Fe)))
        assert rho <= 1.0 - DEFAULT_STABILITY_MARGIN


def test_sg_speed_model_is_the_full_model_restricted():
    """The reduced members keep the full model's rows/columns of their states, and the added speed
    output is the speed state with the plant's operating value."""
    full = local_model("cps", None, "SG3")
    bank, info = _bank("cps", "SG3", slips=None, Ts=0.01, sg_model="speed")
    b, k = full.blocks, [1, 2]
    # A = A1 + A2 M_ii (Eq. 21) on the kept states: A1's block, A2's rows, M_ii's columns
    np.testing.assert_allclose(bank.Ac[0].numpy(), b["A1"][np.ix_(k, k)] + b["A2"][k] @ b["M_ii"][:, k],
                               rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bank.Cc[0].numpy()[:2], b["C1"][:, k] + b["C2"] @ b["M_ii"][:, k], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bank.Cc[0].numpy()[2], [0.0, 1.0], atol=0)
    plant = Plant.from_case("cps", external=["SG3"])
    m = plant.measure(0.0, plant.x0, plant.action0)["SG3"]
    np.testing.assert_allclose(info.y_op[0], [m["Pe"], m["Qe"], m["omega"]], atol=1e-9)
    np.testing.assert_allclose(bank.x_op[0].numpy(), b["x0"][k], atol=0)
    assert info.y_names == ("Pe", "Qe", "omega") and bank.disturbance.torque
    with pytest.raises(ValueError, match="sg_model"):
        build_bank("cps", "SG3", slips=None, Ts=0.01, sg_model="bogus")
