"""The eig study (trainers/studies/eig.py): the discrete closed loop of plant + real torch controller.

Claims tested, each against an independent computation:

* the ZOH discretisation equals ``scipy.signal.cont2discrete(method="zoh")``;
* the controller's affine map reproduces ONE real controller step (ADM-MPC and BDM-MPC, frozen
  weights) at random far points, and the controller is left unchanged;
* the linear closed-loop matrix's one-step map equals the nonlinear one-step map (nonlinear plant
  integrated with DOP853 over Ts + the real controller step) to first order: the remainder falls
  by ~100 when the perturbation falls by 10;
* a ring-down of the nonlinear plant in closed loop with the real controller (RPSEnv, RK4) decays
  with the exponents predicted by the closed-loop eigenvalues (matrix pencil fit);
* the mode selection picks what its definition says on a hand-built matrix;
* ``run_eig`` writes the documented files and keys.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from envs.modal import matrix_pencil, modal_analysis  # noqa: E402
from trainers.studies import eig as E  # noqa: E402

SLIP = 0.1
TS = 0.01


@pytest.fixture(scope="module")
def setup():
    """Plant at S = 0.1 with the DFIG external; BDM-MPC and ADM-MPC settled for 0.2 s."""
    from envs.linearize import linearize

    with E.one_torch_thread():
        ext = linearize("rps", slip=SLIP, external=["WF"])
        idx = E.measurement_index(ext.measurement_names, "WF")
        cfg = E.EigConfig(control_dt=TS)
        st = {k: E.settle(k, "rps", SLIP, "WF", TS, 0.2, cfg.settings) for k in ("bdm", "adm")}
    return ext, idx, st


def _frozen(st, kind, idx):
    s = st[kind]
    return E.FrozenController(s.adapter.ctrl, idx, weights=s.weights if kind == "bdm" else None,
                              features=s.features)


def test_zoh_discretisation_equals_scipy():
    from scipy.signal import cont2discrete

    rng = np.random.default_rng(1)
    A = rng.standard_normal((6, 6)) - 2 * np.eye(6)
    B = rng.standard_normal((6, 2))
    Ad, Bd = E.discretise_plant(A, B, 0.013)
    ref = cont2discrete((A, B, np.eye(6), np.zeros((6, 2))), 0.013, method="zoh")
    np.testing.assert_allclose(Ad, ref[0], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(Bd, ref[1], rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("kind", ["bdm", "adm"])
def test_affine_map_reproduces_the_real_controller_step(setup, kind):
    ext, idx, st = setup
    ctrl = st[kind].adapter.ctrl
    before = {k: v.clone() for k, v in ctrl.state_dict().items()}
    with E.one_torch_thread():
        amap = E.controller_affine_map(ctrl, ext.y_full0, idx, weights=st[kind].weights if kind == "bdm" else None,
                                       features=st[kind].features)
        rng = np.random.default_rng(7)
        with _frozen(st, kind, idx) as f:
            for _ in range(3):
                xi = f.xi0 + 0.05 * rng.standard_normal(f.xi0.size)
                m = np.array(ext.y_full0, dtype=float)
                m[idx["y"] + idx["i"] + idx["r"]] += 0.05 * rng.standard_normal(6)
                got = amap.Phi @ xi + amap.Gam @ m + amap.c
                np.testing.assert_allclose(got, f(xi, m), rtol=0, atol=1e-9)
    after = ctrl.state_dict()
    for k, v in before.items():
        assert torch.equal(v, after[k]), f"controller buffer {k} changed"
    # u(k) is selected from the state, and the weights are those frozen
    assert amap.S_u.shape == (2, amap.Phi.shape[0]) and amap.S_u.sum() == 2
    np.testing.assert_allclose(amap.weights.sum(), 1.0, atol=1e-12)


def _paper_step(ctrl, w, xi, m, idx):
    """One controller step written out from the paper's equations in numpy (independent of the
    controller's fused operators): Kalman predict/correct (Eq. 28) with the Eq. 23 coupling from
    the measured current and the member's own estimate, the weighted predictions (Eq. 29) and the
    analytic solution (Eq. 31) with Wy = diag(1_Np kron W_y), Wu = diag(1_Nu kron W_u)."""
    b, kb = ctrl.bank, ctrl.kalman
    A = lambda t: t.detach().numpy()  # noqa: E731
    n, nxa, nx, nu, ny, Np, Nu = b.n, b.nxa, b.nx, b.nu, b.ny, int(b.Np), int(b.Nu)
    F, G, Eh, f, H, g = A(b.F), A(b.G), A(b.E), A(b.f), A(b.H), A(b.g)
    A2, C2, M, x_op, i_op = A(b.A2), A(b.C2), A(b.M_ii), A(b.x_op), A(b.i_op)
    Phi, Lam, Psi, Th, c = A(b.Phi), A(b.Lam), A(b.Psi), A(b.Theta), A(b.c)
    L = A(kb.L)
    X = xi[:n * nxa].reshape(n, nxa)
    u_prev = xi[n * nxa:n * nxa + nu]
    hx_prev = xi[n * nxa + nu:].reshape(n, nx)
    y, iT, r = m[idx["y"]], m[idx["i"]], m[idx["r"]]
    Xn, hx, hy = np.zeros((n, nxa)), np.zeros((n, nx)), np.zeros((n, ny))
    for j in range(n):
        xp = F[j] @ X[j] + G[j] @ u_prev + Eh[j] @ hx_prev[j] + f[j]
        dI = iT - i_op[j]
        hy_p = C2[j] @ (dI - M[j] @ (xp[:nx] - x_op[j]))
        e = y - (H[j] @ xp + g[j] + hy_p)
        Xn[j] = xp + L[j] @ e
        d = dI - M[j] @ (Xn[j, :nx] - x_op[j])
        hx[j], hy[j] = A2[j] @ d, C2[j] @ d
    Yfree = sum(w[j] * (Phi[j] @ Xn[j] + Lam[j] @ u_prev + Psi[j] @ (Eh[j] @ hx[j]) + np.tile(hy[j], Np) + c[j])
                for j in range(n))
    Thb = sum(w[j] * Th[j] for j in range(n))
    Wy = np.diag(np.tile(np.asarray(ctrl.config.W_y, float), Np))
    Wu = np.diag(np.tile(np.asarray(ctrl.config.W_u, float), Nu))
    dU = np.linalg.solve(Thb.T @ Wy @ Thb + Wu, Thb.T @ Wy @ (np.tile(r, Np) - Yfree))
    u = u_prev + dU[:nu]
    return np.concatenate([Xn.reshape(-1), u, hx.reshape(-1)])


@pytest.mark.parametrize("kind", ["bdm", "adm"])
def test_affine_map_equals_the_paper_equations_written_out(setup, kind):
    """The numerically differentiated map equals an independent numpy composition of Eq. 23, 28,
    29, 31 with the same frozen weights (at random controller states and measurements)."""
    ext, idx, st = setup
    ctrl = st[kind].adapter.ctrl
    with E.one_torch_thread():
        amap = E.controller_affine_map(ctrl, ext.y_full0, idx, weights=st[kind].weights if kind == "bdm" else None,
                                       features=st[kind].features)
        xi0 = E.controller_state(ctrl)
    rng = np.random.default_rng(11)
    for _ in range(3):
        xi = xi0 + 0.02 * rng.standard_normal(xi0.size)
        m = np.array(ext.y_full0, dtype=float)
        m[idx["y"] + idx["i"] + idx["r"]] += 0.02 * rng.standard_normal(6)
        ref = _paper_step(ctrl, amap.weights, xi, m, idx)
        got = amap.Phi @ xi + amap.Gam @ m + amap.c
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("kind", ["bdm", "adm"])
def test_closed_loop_one_step_equals_nonlinear_step_to_first_order(setup, kind):
    """z = [x; xi]: F_nl(z_b + e v) - F_nl(z_b) = Acl e v + O(e^2) at the base (x0, a0)."""
    from scipy.integrate import solve_ivp

    from envs.system import Plant

    ext, idx, st = setup
    plant = Plant.from_case("rps", slip=SLIP, external=["WF"])
    t_pre = plant.switching_times[0] - 1.0 if plant.switching_times else 0.0
    x0, a0 = plant.x0.copy(), np.asarray(plant.action0, dtype=float)
    np.testing.assert_allclose(x0, ext.x_full0, atol=1e-12)
    with E.one_torch_thread():
        amap = E.controller_affine_map(st[kind].adapter.ctrl, ext.y_full0, idx,
                                       weights=st[kind].weights if kind == "bdm" else None, features=st[kind].features)
        Ad, Bd = E.discretise_plant(ext.A_full, ext.B_full, TS)
        Acl = E.closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, amap)
        nx = x0.size
        with _frozen(st, kind, idx) as f:
            xi_b = f.xi0.copy()
            xi_b[amap.S_u.argmax(axis=1)] = a0          # base input = the linearisation's action

            def F(z):
                x, xi = z[:nx], z[nx:]
                m = plant.measure_flat(t_pre, x, amap.S_u @ xi)
                xi1 = f(xi, m)
                a = amap.S_u @ xi1
                sol = solve_ivp(lambda t, y: plant.rhs(t_pre, y, a), (0.0, TS), x, method="DOP853",
                                rtol=1e-12, atol=1e-13)
                return np.concatenate([sol.y[:, -1], xi1])

            zb = np.concatenate([x0, xi_b])
            Fb = F(zb)
            rng = np.random.default_rng(3)
            v = rng.standard_normal(zb.size) * np.maximum(1.0, np.abs(zb)) * 1e-2
            v[: nx][np.asarray(plant.layout.names) == "WF.vdc"] *= 1e-3 * 1150.0   # volts: scale like pu
            errs = []
            for eps in (1e-2, 1e-3):
                d = F(zb + eps * v) - Fb
                lin = Acl @ (eps * v)
                errs.append(np.linalg.norm(d - lin) / np.linalg.norm(lin))
    # first order: the relative remainder is O(eps) -> falls by ~10 (absolute by ~100)
    ratio = errs[0] / errs[1]
    assert errs[1] < 1e-4, errs
    assert 5.0 < ratio < 20.0, (errs, ratio)


@pytest.mark.parametrize("kind", ["bdm", "adm"])
@pytest.mark.parametrize("which", ["dominant", "dfig_eq"])
def test_ringdown_of_nonlinear_loop_matches_closed_loop_eigenvalues(setup, kind, which):
    """RPSEnv (nonlinear plant, RK4) + the real controller with frozen weights, after a small kick.

    ``dominant``: kick SG1's speed, fit the SG1-SG2 speed difference; target the dominant mode.
    ``dfig_eq``: kick the DFIG's E'q, fit E'q; target the 2-10 Hz mode with the largest E'q
    participation (the DFIG's E' mode, which the controller moves: with the PI it is near
    -20 +- 28j, with the rotor voltage held near -7 +- 41j).
    The loop starts from the exact equilibrium of the controller (:func:`controller_equilibrium`).
    The same matrix-pencil fit (window, order) on the LINEAR closed loop's response from the same
    initial state, which is exactly a sum of Acl's modes, measures the fit's own bias ``e_lin``;
    the nonlinear fit must agree with the eigenvalue within ``3 e_lin`` plus 10 times the relative
    nonlinear-vs-linear response difference times ``|s|`` (an eigenvalue of a fitted signal moves
    at most in proportion to the signal's relative perturbation; 10 is the allowance for the
    conditioning of the pencil).
    """
    from envs.env import RPSEnv

    ext, idx, st = setup
    with E.one_torch_thread():
        amap = E.controller_affine_map(st[kind].adapter.ctrl, ext.y_full0, idx,
                                       weights=st[kind].weights if kind == "bdm" else None, features=st[kind].features)
        Ad, Bd = E.discretise_plant(ext.A_full, ext.B_full, TS)
        Acl = E.closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, amap)
        names = tuple(ext.state_names_full) + amap.names
        ma = modal_analysis(Acl, names, sample_time=TS)
        if which == "dominant":
            lam = ma.dominant().eigenvalue
            kick_state, sig, T, order = "SG1.omega", ("SG1.omega", "SG2.omega"), 3.0, 12
            kick = 2e-5
        else:
            osc = ma.oscillatory((2.0, 10.0))
            k_eq = names.index("WF.Eq")
            lam = ma.eigenvalues[osc[int(np.argmax(ma.participation_abs[k_eq, osc]))]]
            kick_state, sig, T, order = "WF.Eq", ("WF.Eq", None), 1.0, 16
            kick = 1e-3
        env = RPSEnv("rps", slip=SLIP, external=["WF"], control_dt=TS, duration=T + 1.0)
        x0 = env.plant.x0.copy()
        pn = list(env.plant.layout.names)
        x_init = x0.copy()
        x_init[pn.index(kick_state)] += kick
        obs, _ = env.reset(seed=0, options={"x0": x_init})
        a0 = np.asarray(env.plant.action0, dtype=float)
        i1 = pn.index(sig[0])
        i2 = None if sig[1] is None else pn.index(sig[1])

        def pick(x):
            return x[i1] - (0.0 if i2 is None else x[i2])

        with _frozen(st, kind, idx) as f:
            xi, res = E.controller_equilibrium(amap, ext.y_full0, a0)
            assert res < 1e-9                       # offset-free: the controller holds the plant at x0
            z = np.concatenate([x_init - x0, np.zeros_like(xi)])
            sig_nl, sig_lin = [], []
            n = int(round(T / TS))
            for _ in range(n):
                xi = f(xi, obs)
                obs, _, term, _, info = env.step(amap.S_u @ xi)
                assert not term
                sig_nl.append(pick(info["x"] - x0))
                z = Acl @ z
                sig_lin.append(pick(z))
    t = TS * np.arange(1, n + 1)

    def fit_error(y):
        fit = matrix_pencil(t, np.asarray(y), order)
        return float(np.min(np.abs(fit.s - lam)))

    e_lin = fit_error(sig_lin)
    e_nl = fit_error(sig_nl)
    diff = float(np.linalg.norm(np.asarray(sig_nl) - np.asarray(sig_lin)) / np.linalg.norm(sig_lin))
    assert diff < 2e-3, diff                     # the linear closed loop predicts the response
    assert e_lin < 5e-3 * abs(lam), (e_lin, lam)  # the pencil resolves the mode in this window
    tol = 3 * e_lin + 10 * diff * abs(lam)
    assert e_nl <= tol, (e_nl, tol, e_lin, diff, lam)


def test_select_modes_on_a_hand_built_matrix():
    def pair(s):
        return np.array([[s.real, s.imag], [-s.imag, s.real]])

    blocks = [pair(-1.0 + 6.0j), pair(-0.2 + 30.0j), pair(-3.0 + 3.0j), np.array([[-0.5]])]
    A = np.zeros((7, 7))
    r = 0
    for b in blocks:
        A[r:r + b.shape[0], r:r + b.shape[0]] = b
        r += b.shape[0]
    names = ["SG1.delta", "SG1.omega", "ctrl.a", "ctrl.b", "WF.omega_r", "WF.Eq", "WF.Ed"]
    ma = modal_analysis(A, names)
    sel = E.select_modes(ma, "WF")
    # in 0.1-3 Hz: -1+6j (zeta 0.164, 0.95 Hz) and -3+3j (zeta 0.707, 0.48 Hz); 30 rad/s is 4.8 Hz
    np.testing.assert_allclose(sel["dominant"]["eigenvalue"], [-1.0, 6.0], atol=1e-12)
    np.testing.assert_allclose(sel["least_damped"]["eigenvalue"], [-0.2, 30.0], atol=1e-12)
    np.testing.assert_allclose(sel["dfig"]["eigenvalue"], [-3.0, 3.0], atol=1e-12)
    assert sel["dfig"]["machine_participation"] == pytest.approx(1.0)
    assert sel["least_damped"]["controller_participation"] == pytest.approx(1.0)
    assert sel["max_real"] == pytest.approx(-0.2)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="controllers"):
        E.EigConfig(controllers=("pi", "lqr"))
    with pytest.raises(ValueError, match="control_dt"):
        E.EigConfig(control_dt=0.0)
    with pytest.raises(ValueError, match="slips"):
        E.EigConfig(slips=())


def test_paper_rows_follow_from_re_and_zeta():
    row = E.paper_row("adm", 0.2)
    lam = complex(row["re"], row["im"])
    assert -lam.real / abs(lam) == pytest.approx(0.1783, rel=1e-12)
    assert E.paper_row("bdm", -0.02)["zeta"] == 0.2154


def test_run_eig_writes_metrics_table_and_plot(tmp_path):
    cfg = E.EigConfig(slips=(0.1,), extra_slips=(), settle_time=0.05)
    m = E.run_eig(cfg, tmp_path)
    doc = json.loads((tmp_path / "metrics.json").read_text())
    for k in ("pi", "bdm", "adm"):
        d = doc["results"][k]["+0.100"]
        assert set(d) == {"eigenvalue", "damping", "frequency_hz"}
        re_, im = d["eigenvalue"]
        assert d["damping"] == pytest.approx(-re_ / abs(complex(re_, im)), rel=1e-12)
    assert doc["per_slip"][0]["bdm"]["affine_error"] < 1e-9
    assert (tmp_path / "eig.png").stat().st_size > 1000
    assert "| +0.100 | ADM-MPC |" in (tmp_path / "eig_table.md").read_text()
    assert m["study"] == "eig"


def test_cli_run_eig_writes_a_run_folder_with_tensorboard_text(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from trainers.cli import main

    rc = main(["run", "eig", "--logdir", str(tmp_path), "--controller", "pi", "--controller", "bdm",
               "--set", "slips=[0.1]", "--set", "extra_slips=[]", "--set", "settle_time=0.05"])
    assert rc == 0
    (folder,) = (tmp_path / "eig").iterdir()
    # the study prints its own table (eig_table.md), not the closed-loop run table
    printed = capsys.readouterr().out
    assert (folder / "eig_table.md").read_text() in printed and "| p_rmse |" not in printed
    assert folder.name.endswith("_pi-bdm_s0")
    for name in ("config.json", "metrics.json", "eig_table.md", "eig.png"):
        assert (folder / name).is_file(), name
    doc = json.loads((folder / "metrics.json").read_text())
    assert set(doc["results"]) == {"pi", "bdm"}
    acc = EventAccumulator(str(folder))
    acc.Reload()
    tags = acc.Tags()
    assert "eig/table_dominant/text_summary" in tags.get("tensors", []), tags
    assert any(t.startswith("eig/eig") for t in tags.get("images", [])), tags


def test_derived_case_without_pss(tmp_path):
    from envs.case import load_case

    path = E.derived_case("rps", "avr", tmp_path)
    c = load_case(str(path))
    assert {g.control for g in c.generators if g.kind == "sg"} == {"avr"}
    assert [g.control for g in c.generators if g.kind == "dfig"] == ["pi"]
