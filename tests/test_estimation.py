"""Kalman bank (Eq. 28) against filterpy's KalmanFilter run model by model on the same data."""
import warnings

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter
from scipy.stats import multivariate_normal

from torchmpc.bank import DEFAULT_SLIPS, DisturbanceModel, ModelBank, ModelBankWarning
from torchmpc.errors import ModelBankError, NonFiniteError, ShapeError, UnknownOptionError
from torchmpc.estimation import KalmanBank, NoiseModel, steady_state_gains
from torchmpc.interaction import InteractionModel



def random_model(rng, nx=3, nu=2, ny=2, ni=2):
    """A random interaction model with Hurwitz A = A1 + A2 M_ii and a random operating point."""
    A1 = rng.normal(size=(nx, nx))
    A2 = rng.normal(size=(nx, ni))
    M_ii = 0.3 * rng.normal(size=(ni, nx))
    A1 = A1 - (np.max(np.linalg.eigvals(A1 + A2 @ M_ii).real) + 1.0) * np.eye(nx)
    return InteractionModel.from_blocks(
        A1, A2, rng.normal(size=(nx, nu)), rng.normal(size=(ny, nx)), rng.normal(size=(ny, ni)), M_ii,
        x_op=rng.normal(size=nx), u_op=rng.normal(size=nu), y_op=rng.normal(size=ny),
        i_op=rng.normal(size=ni), Bd=rng.normal(size=(nx, 1)))


@pytest.fixture(scope="module")
def bank():
    rng = np.random.default_rng(11)
    models = [random_model(rng) for _ in range(5)]
    return ModelBank.from_continuous(models, dt=0.05, Np=6, Nu=2,
                                     disturbance=DisturbanceModel(torque=True, output=(1,)))


def simulate_data(bank, steps, batch, seed, true_model=2):
    """Noisy data from member ``true_model`` with random inputs and coupling terms."""
    rng = np.random.default_rng(seed)
    j = true_model
    F, G, E, f, H, g = (getattr(bank, k)[j].numpy() for k in ("F", "G", "E", "f", "H", "g"))
    x = np.tile(bank.initial_state(1)[0, j].numpy(), (batch, 1)) + 0.1 * rng.normal(size=(batch, bank.nxa))
    U = bank.u_op[j].numpy() + 0.2 * rng.normal(size=(steps, batch, bank.nu))
    HX = 0.1 * rng.normal(size=(steps, batch, bank.n, bank.nx))
    HY = 0.1 * rng.normal(size=(steps, batch, bank.n, bank.ny))
    Y = np.zeros((steps, batch, bank.ny))
    for k in range(steps):  # u[k], h_x[k] drive k -> k+1; y[k] is measured at k+1
        x = x @ F.T + U[k] @ G.T + HX[k, :, j] @ E.T + f + 1e-3 * rng.normal(size=x.shape)
        Y[k] = x @ H.T + g + HY[k, :, j] + 1e-3 * rng.normal(size=(batch, bank.ny))
    return U, HX, HY, Y


def run_filterpy(bank, kb, j, b, U, HX, HY, Y, P0):
    """filterpy KalmanFilter for member j, controller b; affine and h terms as control input."""
    kf = KalmanFilter(dim_x=bank.nxa, dim_z=bank.ny, dim_u=bank.nu + bank.nx + 1)
    kf.F = bank.F[j].numpy().copy()
    kf.B = np.hstack([bank.G[j].numpy(), bank.E[j].numpy(), bank.f[j].numpy()[:, None]])
    kf.H = bank.H[j].numpy().copy()
    kf.Q = kb.Q[j].numpy().copy()
    kf.R = kb.R[j].numpy().copy()
    kf.x = kb.x_post[b, j].numpy().copy()[:, None]
    kf.P = P0.copy()
    xs, es, lls = [], [], []
    for k in range(len(Y)):
        kf.predict(u=np.concatenate([U[k, b], HX[k, b, j], [1.0]])[:, None])
        kf.update((Y[k, b] - bank.g[j].numpy() - HY[k, b, j])[:, None])
        xs.append(kf.x[:, 0].copy())
        es.append(kf.y[:, 0].copy())
        lls.append(kf.log_likelihood)
    return np.array(xs), np.array(es), np.array(lls), kf


def run_bank(kb, U, HX, HY, Y):
    xs, es, lls = [], [], []
    for k in range(len(Y)):
        kb.step(torch.tensor(Y[k]), torch.tensor(U[k]), torch.tensor(HX[k]), torch.tensor(HY[k]))
        xs.append(kb.x_post.numpy().copy())
        es.append(kb.e.numpy().copy())
        lls.append(kb.loglik.numpy().copy())
    return np.array(xs), np.array(es), np.array(lls)


def test_gain_solves_the_filtering_riccati_equation(bank):
    """Independent check: iterate the Riccati recursion to its fixed point and compare."""
    kb = KalmanBank(bank, gain_model="interaction")
    for j in range(bank.n):
        F, H, Q, R = (t[j].numpy() for t in (kb.F, kb.H, kb.Q, kb.R))
        P = np.eye(bank.nxa)
        for _ in range(20000):
            S = H @ P @ H.T + R
            P_new = F @ P @ F.T - F @ P @ H.T @ np.linalg.solve(S, H @ P @ F.T) + Q
            if np.max(np.abs(P_new - P)) < 1e-15:
                break
            P = P_new
        np.testing.assert_allclose(kb.P[j].numpy(), P, rtol=1e-7, atol=1e-12)
        S = H @ P @ H.T + R
        np.testing.assert_allclose(kb.S[j].numpy(), S, rtol=1e-7)
        np.testing.assert_allclose(kb.L[j].numpy(), P @ H.T @ np.linalg.inv(S), rtol=1e-6, atol=1e-10)
        # the steady-state estimator error dynamics are stable
        assert np.max(np.abs(np.linalg.eigvals((np.eye(bank.nxa) - kb.L[j].numpy() @ H) @ F))) < 1.0


def test_bank_equals_filterpy_from_the_steady_state_covariance(bank):
    steps, batch = 60, 2
    U, HX, HY, Y = simulate_data(bank, steps, batch, seed=0)
    kb = KalmanBank(bank, batch=batch, gain_model="interaction")
    x0 = kb.x_post.clone()
    X, Ebank, LL = run_bank(kb, U, HX, HY, Y)
    kb.reset(x0)
    for j in range(bank.n):
        for b in range(batch):
            xs, es, lls, kf = run_filterpy(bank, kb, j, b, U, HX, HY, Y, P0=kb.P_post[j].numpy())
            np.testing.assert_allclose(X[:, b, j], xs, rtol=0, atol=1e-9)
            np.testing.assert_allclose(Ebank[:, b, j], es, rtol=0, atol=1e-9)
            np.testing.assert_allclose(LL[:, b, j], lls, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(kf.P, kb.P_post[j].numpy(), rtol=1e-7, atol=1e-12)


def test_bank_and_filterpy_from_a_different_p0_converge(bank):
    steps = 1500
    U, HX, HY, Y = simulate_data(bank, steps, 1, seed=1)
    kb = KalmanBank(bank, batch=1, gain_model="interaction")
    X, _, _ = run_bank(kb, U, HX, HY, Y)
    kb.reset()
    for j in range(bank.n):
        xs, _, _, kf = run_filterpy(bank, kb, j, 0, U, HX, HY, Y, P0=0.1 * np.eye(bank.nxa))
        diff = np.max(np.abs(X[:, 0, j] - xs), axis=1)
        assert diff[0] > 1e-4  # a transient: the time-varying filter differs at first
        assert diff[-1] < 1e-9  # and converges to the steady-state filter
        np.testing.assert_allclose(kf.P, kb.P_post[j].numpy(), rtol=1e-6, atol=1e-12)


def test_log_likelihood_is_the_gaussian_density(bank):
    kb = KalmanBank(bank, batch=3)
    e = torch.randn(3, bank.n, bank.ny, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 1e-3
    ll = kb.log_likelihood(e)
    for j in range(bank.n):
        ref = multivariate_normal(mean=np.zeros(bank.ny), cov=kb.S[j].numpy()).logpdf(e[:, j].numpy())
        np.testing.assert_allclose(ll[:, j].numpy(), ref, rtol=1e-12)


def test_true_member_has_the_smallest_innovations(bank):
    U, HX, HY, Y = simulate_data(bank, 400, 1, seed=3, true_model=2)
    kb = KalmanBank(bank, gain_model="interaction")
    _, _, LL = run_bank(kb, U, HX, HY, Y)
    assert int(np.argmax(LL[100:, 0].sum(0))) == 2


def test_state_dict_checkpoint_resumes_exactly(bank):
    U, HX, HY, Y = simulate_data(bank, 40, 2, seed=4)
    kb = KalmanBank(bank, batch=2, gain_model="interaction")
    run_bank(kb, U[:20], HX[:20], HY[:20], Y[:20])
    sd = {k: v.clone() for k, v in kb.state_dict().items()}
    X_cont, _, _ = run_bank(kb, U[20:], HX[20:], HY[20:], Y[20:])
    kb2 = KalmanBank(bank, batch=2, gain_model="interaction")
    kb2.load_state_dict(sd)
    assert int(kb2.steps) == 20
    X_res, _, _ = run_bank(kb2, U[20:], HX[20:], HY[20:], Y[20:])
    np.testing.assert_array_equal(X_cont, X_res)


def test_float32_bank_runs_close_to_float64(bank):
    U, HX, HY, Y = simulate_data(bank, 30, 1, seed=5)
    X64, _, _ = run_bank(KalmanBank(bank, gain_model="interaction"), U, HX, HY, Y)
    kb32 = KalmanBank(bank.to(torch.float32), gain_model="interaction")
    xs = []
    for k in range(30):
        kb32.step(torch.tensor(Y[k]).float(), torch.tensor(U[k]).float(), torch.tensor(HX[k]).float(),
                  torch.tensor(HY[k]).float())
        xs.append(kb32.x_post.double().numpy())
    np.testing.assert_allclose(np.array(xs), X64, rtol=0, atol=1e-4)


def test_bad_input_raises_typed_errors(bank):
    kb = KalmanBank(bank, batch=2, gain_model="interaction")
    y = torch.zeros(2, bank.ny, dtype=torch.float64)
    u = torch.zeros(2, bank.nu, dtype=torch.float64)
    with pytest.raises(NonFiniteError, match="y"):
        kb.step(torch.tensor([[np.nan, 0.0], [0.0, 0.0]], dtype=torch.float64), u)
    with pytest.raises(ShapeError, match=r"y: expected shape \(2, 2\), got \(3, 2\)"):
        kb.correct(torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="u_prev"):
        kb.predict(torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="h_x"):
        kb.predict(u, torch.zeros(2, bank.n, 2, dtype=torch.float64))
    with pytest.raises(ShapeError, match="h_y"):
        kb.correct(y, torch.zeros(2, 1, bank.ny, dtype=torch.float64))
    with pytest.raises(ShapeError, match="Q"):
        KalmanBank(bank, Q=np.eye(3))
    with pytest.raises(NonFiniteError, match="R"):
        KalmanBank(bank, R=np.full((2, 2), np.nan))
    with pytest.raises(ModelBankError, match="NoiseModel.r"):
        KalmanBank(bank, noise=NoiseModel(r=0.0))
    with pytest.raises(ModelBankError, match="DARE"):
        # an unobservable unstable mode: x2 grows and never reaches y
        steady_state_gains(np.diag([0.5, 1.1]), np.array([[1.0, 0.0]]), np.eye(2), np.eye(1))


# ---------------------------------------------------------------------------------------------
# End to end on a real machine: a DFIG (envs/dfig.py, GE 1.5 MW data) on an infinite bus behind
# a line, linearised at the paper's five bank slips. Single machine: dI_T = M_ii X exactly, so
# h = 0 and the interaction model is the whole system.

def _smib_dfig_models():
    from envs.dfig import DFIGParams, dfig_initialise, dfig_small_signal, dfig_torque_column

    p = DFIGParams()
    Zl = np.array([[0.01, 0.3], [-0.3, 0.01]])  # line R + jX in the DFIG [q, d] frame
    out = []
    for S in DEFAULT_SLIPS:
        op = dfig_initialise(np.array([1.0, 0.0]), 0.6 - 2.0 * S, 0.0, 1.0 - S, p)
        blk = dfig_small_signal(op.x, op.i_t, op.u, p)
        # dE' = dV_T + Z_dq dI = (Zl + Z_dq) dI with dE' = x[1:3]  ->  dI = M_ii dx
        M_ii = np.linalg.solve(Zl + blk.Z_dq, np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
        m = InteractionModel.from_blocks(blk.A1, blk.A2, blk.B, blk.C1, blk.C2, M_ii, x_op=op.x, u_op=op.u,
                                         y_op=[op.ps, op.qs], i_op=op.i_t, Bd=dfig_torque_column(p))
        out.append(dict(model=m, op=op, p=p, Zl=Zl, v_inf=op.v_t - Zl @ op.i_t))
    return out


def test_dfig_smib_bank_matches_the_nonlinear_machine_to_first_order():
    from scipy.integrate import solve_ivp

    from envs.dfig import dfig_derivatives, dfig_outputs, dfig_z_dq

    cases = _smib_dfig_models()
    models = [c["model"] for c in cases]
    dt = 0.01
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        bank = ModelBank.from_continuous(models, dt, 10, 3)
    warned = sorted(int(str(w.message).split()[1]) for w in rec if issubclass(w.category, ModelBankWarning))
    # warned exactly for the members whose continuous A_ii has an eigenvalue in the right half plane
    assert warned == [j for j, m in enumerate(models) if np.linalg.eigvals(m.A.numpy()).real.max() > 0]
    rng = np.random.default_rng(0)
    for j, c in enumerate(cases):
        p, op, Zl, v_inf = c["p"], c["op"], c["Zl"], c["v_inf"]
        Zs = Zl + dfig_z_dq(p)
        current = lambda x: np.linalg.solve(Zs, x[1:3] - v_inf)  # E' = V_inf + (Zl + Z_dq) I
        dx, du, dtm = rng.normal(size=3), rng.normal(size=2), rng.normal()
        errs = []
        for eps in (1e-3, 1e-4):
            x0, u0, tm = op.x + eps * dx, op.u + eps * du, op.tm + eps * dtm
            sol = solve_ivp(lambda t, x: dfig_derivatives(x, current(x), u0, tm, p), (0, dt), x0,
                            method="DOP853", rtol=1e-13, atol=1e-14)
            x_nl = sol.y[:, -1]
            xa = torch.zeros(1, bank.n, bank.nxa, dtype=torch.float64)
            xa[0, j, :3] = torch.tensor(x0)
            xa[0, j, 3] = eps * dtm  # the torque-disturbance state, pu
            u = torch.tensor(u0)[None]
            x_lin = bank.step(xa, u)[0, j].numpy()
            y_lin = bank.output(xa)[0, j].numpy()
            assert x_lin[3] == pytest.approx(eps * dtm, abs=1e-18)
            errs.append((np.max(np.abs(x_lin[:3] - x_nl)), np.max(np.abs(y_lin - dfig_outputs(x0, current(x0), p))),
                         np.max(np.abs(x_nl - op.x))))
        (ex1, ey1, mv1), (ex2, ey2, mv2) = errs
        assert ex1 < 1e-2 * mv1  # linear part dominates
        assert 50 < ex1 / ex2 < 200 and 50 < ey1 / ey2 < 200  # remainder is second order in eps


def _smib_bank(dist):
    models = [c["model"] for c in _smib_dfig_models()]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ModelBankWarning)
        return models, ModelBank.from_continuous(models, 0.01, 10, 3, disturbance=dist)


def _error_dynamics_radius(bank, kb, j, effective):
    """Spectral radius of the estimation-error map (I - L H_e) F_e for the pair the loop really has."""
    F, H = bank.F[j].numpy(), bank.H[j].numpy()
    if effective:  # h from the filter's own estimate: error sees F - E A2 M_ii S_x, H - C2 M_ii S_x
        nx = bank.nx
        A2M = bank.A2[j].numpy() @ bank.M_ii[j].numpy()
        C2M = bank.C2[j].numpy() @ bank.M_ii[j].numpy()
        F, H = F.copy(), H.copy()
        F[:, :nx] -= bank.E[j].numpy() @ A2M
        H[:, :nx] -= C2M
    return np.max(np.abs(np.linalg.eigvals((np.eye(bank.nxa) - kb.L[j].numpy() @ H) @ F)))


@pytest.mark.parametrize("dist", [DisturbanceModel(), DisturbanceModel(torque=True, output=(1,))])
def test_dfig_smib_gain_must_match_how_h_is_computed(dist):
    """Each gain is stabilising for the loop it is designed for; the literal Eq. 28 gain is not
    when h is computed from the filter's own estimate (the decentralised use)."""
    _, bank = _smib_bank(dist)
    kb_int = KalmanBank(bank, gain_model="interaction")
    kb_mc = KalmanBank(bank)  # default "measured_current"
    radii_wrong = []
    for j in range(bank.n):
        assert _error_dynamics_radius(bank, kb_int, j, effective=False) < 1.0  # h exogenous
        assert _error_dynamics_radius(bank, kb_mc, j, effective=True) < 1.0  # h from own estimate
        radii_wrong.append(_error_dynamics_radius(bank, kb_int, j, effective=True))
    assert max(radii_wrong) > 1.0


def test_dfig_smib_decentralised_filter_converges_on_the_linear_plant():
    """Noise-free linear SMIB plant (member 3, S = -0.1); the filter starts 1e-2 off and computes h
    from the measured current and its own estimate (step_measured). With the measured-current
    gain the error vanishes; with the literal Eq. 28 gain it grows."""
    _, bank = _smib_bank(DisturbanceModel())
    j = 3
    F, G, f, H, g = (getattr(bank, k)[j].numpy() for k in ("F", "G", "f", "H", "g"))
    M_ii, x_op, i_op = bank.M_ii[j].numpy(), bank.x_op[j].numpy(), bank.i_op[j].numpy()
    rng = np.random.default_rng(0)
    final = {}
    for gm, steps in (("measured_current", 1500), ("interaction", 100)):
        kb = KalmanBank(bank, gain_model=gm)
        x = bank.initial_state(1)[0, j].numpy().copy()
        x[:3] += 1e-2 * rng.normal(size=3)
        x[3] = 1e-3  # a torque offset to be found
        i_prev = i_op + M_ii @ (x[:3] - x_op)  # single machine: dI = M_ii dx exactly
        err0 = np.abs(kb.x_post[0, j].numpy() - x).max()
        for k in range(steps):  # the slowest error mode of the right gain is 0.99 per step
            u = bank.u_op[j].numpy() + 1e-3 * np.sin(0.1 * k) * np.ones(2)
            x = F @ x + G @ u + f  # the true linear plant (no other machine: h = 0)
            i_now = i_op + M_ii @ (x[:3] - x_op)
            y = H @ x + g
            kb.step_measured(torch.tensor(y)[None], torch.tensor(u)[None], torch.tensor(i_prev)[None],
                             torch.tensor(i_now)[None])
            i_prev = i_now
        final[gm] = np.abs(kb.x_post[0, j].numpy() - x).max() / err0
    assert final["measured_current"] < 1e-4
    assert final["interaction"] > 1.0


def test_step_measured_equals_filterpy_on_the_local_eq9_form(bank):
    """step_measured = a filterpy KalmanFilter on Eq. 9 with the current as a measured input:
    x+ = F_e x + G u + (E A2) dI + (f + E A2 M_ii x_op), y - g - C2 M_ii x_op - C2 dI = H_e x,
    with F_e, H_e written out here by hand."""
    steps, batch = 40, 2
    rng = np.random.default_rng(7)
    U = bank.u_op[0].numpy() + 0.1 * rng.normal(size=(steps, batch, bank.nu))
    I = bank.i_op[0].numpy() + 0.1 * rng.normal(size=(steps + 1, batch, bank.ni))
    Y = bank.y_op[0].numpy() + 0.1 * rng.normal(size=(steps, batch, bank.ny))
    kb = KalmanBank(bank, batch=batch)
    x0 = kb.x_post.clone()
    X = []
    for k in range(steps):
        kb.step_measured(torch.tensor(Y[k]), torch.tensor(U[k]), torch.tensor(I[k]), torch.tensor(I[k + 1]))
        X.append(kb.x_post.numpy().copy())
    X = np.array(X)
    nx = bank.nx
    for j in range(bank.n):
        F, G, E, f, H, g = (getattr(bank, k)[j].numpy() for k in ("F", "G", "E", "f", "H", "g"))
        A2, C2, M, x_op, i_op = (getattr(bank, k)[j].numpy() for k in ("A2", "C2", "M_ii", "x_op", "i_op"))
        Sx = np.hstack([np.eye(nx), np.zeros((nx, bank.nxa - nx))])
        Fe, He = F - E @ A2 @ M @ Sx, H - C2 @ M @ Sx
        for b in range(batch):
            kf = KalmanFilter(dim_x=bank.nxa, dim_z=bank.ny, dim_u=bank.ni + bank.nu + 1)
            kf.F, kf.H = Fe, He
            kf.B = np.hstack([G, E @ A2, (f + E @ A2 @ M @ x_op)[:, None]])
            kf.Q, kf.R = kb.Q[j].numpy(), kb.R[j].numpy()
            kf.x = x0[b, j].numpy().copy()[:, None]
            kf.P = kb.P_post[j].numpy().copy()
            for k in range(steps):
                kf.predict(u=np.concatenate([U[k, b], I[k, b] - i_op, [1.0]])[:, None])
                kf.update((Y[k, b] - g - C2 @ M @ x_op - C2 @ (I[k + 1, b] - i_op))[:, None])
                np.testing.assert_allclose(X[k, b, j], kf.x[:, 0], rtol=0, atol=1e-9)


def test_step_measured_equals_predict_correct_with_coupling(bank):
    rng = np.random.default_rng(8)
    kb1 = KalmanBank(bank, batch=2)
    kb2 = KalmanBank(bank, batch=2)
    for k in range(5):
        y, u = torch.tensor(rng.normal(size=(2, bank.ny))), torch.tensor(rng.normal(size=(2, bank.nu)))
        i0, i1 = torch.tensor(rng.normal(size=(2, bank.ni))), torch.tensor(rng.normal(size=(2, bank.ni)))
        kb1.step_measured(y, u, i0, i1)
        h_x, _ = bank.coupling(i0, kb2.x_post)
        kb2.predict(u, h_x)
        _, h_y = bank.coupling(i1, kb2.x_prior)
        kb2.correct(y, h_y)
        torch.testing.assert_close(kb1.x_post, kb2.x_post, rtol=0, atol=1e-14)
    with pytest.raises(UnknownOptionError):
        KalmanBank(bank, gain_model="paper")


def test_filter_is_detached_and_batch_can_change(bank):
    kb = KalmanBank(bank, batch=2, gain_model="interaction")
    u = torch.zeros(2, bank.nu, dtype=torch.float64, requires_grad=True)
    kb.step(torch.zeros(2, bank.ny, dtype=torch.float64), u * 2.0)
    assert not kb.x_hat.requires_grad and kb.x_hat is kb.x_post
    kb.reset(batch=3)
    assert kb.x_post.shape == (3, bank.n, bank.nxa) and kb.e.shape == (3, bank.n, bank.ny)
    torch.testing.assert_close(kb.x_post, bank.initial_state(3), rtol=0, atol=0)
    with pytest.raises(ShapeError, match="batch"):
        kb.reset(batch=0)
