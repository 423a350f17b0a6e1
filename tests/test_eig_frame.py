"""The eig study's linearisation of the whole adapter (controller + voltage-oriented frame).

``trainers.mpc_adapter.MPCAdapter`` rotates the measured current by ``-(theta - theta_ref)``
before the controller and the controller's input by ``+(theta - theta_ref)`` into the plant
action, with ``theta`` reconstructed from the measurements at every sample. The eig study's
``adapter_linear_map`` linearises that map (feedthrough ``D_c``) and ``closed_loop_matrix`` carries
``a(k-1)`` as a state. Claims tested, each against an independent computation:

* ``FrozenAdapter`` (which calls the adapter's own ``_gather`` / ``_write_action``) equals the
  rotation written out here from the inverse of Eq. 3 around the frozen controller, and equals
  ``MPCAdapter.act`` itself (BDM-MPC with its weighting frozen), also with ``theta_ref`` away from
  the operating angle; the adapter is left unchanged;
* the numerically differenced map equals the closed-form first-order frame terms (the analytic
  gradient of ``atan2``) added to the controller-only map;
* with ``D_c = 0`` the augmented closed loop has the old closed loop's eigenvalues plus zeros;
* the one-step map of the nonlinear sampled loop (nonlinear plant integrated with DOP853, the
  adapter map) equals the linear closed loop to first order, and does NOT without ``D_c`` or
  with the controller-only map;
* a ring-down of ``RPSEnv`` with the real adapter follows the linear closed loop's response with a
  second-order remainder, and the matrix-pencil fit of the DFIG's E' mode finds the eigenvalue of
  the model with the frame feedback, not that of the model without it.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from envs.modal import matrix_pencil, modal_analysis  # noqa: E402
from trainers.studies import eig as E  # noqa: E402
from trainers.studies import eig_linear as EL  # noqa: E402

SLIP = 0.1
TS = 0.01
J = np.array([[0.0, -1.0], [1.0, 0.0]])     # dR(phi)/dphi = J R(phi)


def _R(phi):
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


@pytest.fixture(scope="module")
def setup():
    """Plant at S = 0.1 with the DFIG external; BDM-MPC and ADM-MPC settled for 0.2 s (default
    settings: theta_ref = the operating angle), and BDM-MPC with theta_ref = 0 (V_T on the q axis)."""
    from envs.linearize import linearize

    with E.one_torch_thread():
        ext = linearize("rps", slip=SLIP, external=["WF"])
        idx = E.measurement_index(ext.measurement_names, "WF")
        # the raw-angle frame; the plant's Ps reference (the frame rotation alone is under test here)
        s = dataclasses.replace(E.EigConfig(control_dt=TS).settings, pll_hz=None, ps_reference="raw")
        st = {k: E.settle(k, "rps", SLIP, "WF", TS, 0.2, s) for k in ("bdm", "adm")}
        st["bdm-ref0"] = E.settle("bdm", "rps", SLIP, "WF", TS, 0.2, dataclasses.replace(s, voltage_reference=0.0))
    return ext, idx, st


def _kw(st, kind):
    s = st[kind]
    return dict(weights=s.weights if kind.startswith("bdm") else None, features=s.features)


def _theta(m, idx):
    """Terminal-voltage angle from Ps, Qs, Iq, Id: Vq ~ Iq Ps + Id Qs, Vd ~ Id Ps - Iq Qs (Eq. 3 inverted)."""
    ps, qs = m[idx["y"]]
    iq, id_ = m[idx["i"]]
    return np.arctan2(id_ * ps - iq * qs, iq * ps + id_ * qs)


def _theta_gradient(m, idx):
    """Analytic d theta / d m (nonzero in the Ps, Qs, Iq, Id columns)."""
    ps, qs = m[idx["y"]]
    iq, id_ = m[idx["i"]]
    N, D = id_ * ps - iq * qs, iq * ps + id_ * qs
    dN = {"ps": id_, "qs": -iq, "iq": -qs, "id": ps}
    dD = {"ps": iq, "qs": id_, "iq": ps, "id": qs}
    g = np.zeros(m.size)
    for key, j in zip(("ps", "qs", "iq", "id"), idx["y"] + idx["i"]):
        g[j] = (D * dN[key] - N * dD[key]) / (N * N + D * D)
    return g


@pytest.mark.parametrize("kind", ["bdm", "adm", "bdm-ref0"])
def test_frozen_adapter_equals_the_rotation_written_out(setup, kind):
    ext, idx, st = setup
    ad = st[kind].adapter
    before = ad.checkpoint()
    th_ref = ad.theta_ref
    if kind == "bdm-ref0":
        assert th_ref == 0.0 and abs(_theta(np.asarray(ext.y_full0), idx)) > 0.2   # the frames differ here
    rng = np.random.default_rng(5)
    with E.one_torch_thread():
        with E.FrozenAdapter(ad, idx, **_kw(st, kind)) as fa:
            sel = fa.S_u
            for _ in range(3):
                xi = fa.xi0 + 0.02 * rng.standard_normal(fa.xi0.size)
                m = np.array(ext.y_full0, dtype=float)
                m[idx["y"] + idx["i"] + idx["r"]] += 0.02 * rng.standard_normal(6)
                phi = _theta(m, idx) - th_ref
                m_c = m.copy()
                m_c[idx["i"]] = _R(-phi) @ m[idx["i"]]        # the controller-frame current
                xi_new, a = fa(xi, m)
                # the frozen controller alone on the rotated current (FrozenAdapter's controller)
                ref_xi = fa._fc(xi, m_c)
                np.testing.assert_allclose(xi_new, ref_xi, rtol=0, atol=1e-12 * max(1.0, np.abs(ref_xi).max()))
                np.testing.assert_allclose(a, _R(phi) @ (sel @ ref_xi), rtol=0, atol=1e-12)
                assert fa.frame_angle() == pytest.approx(phi, abs=1e-14)
    after = ad.checkpoint()
    np.testing.assert_array_equal(after["theta"], before["theta"])
    np.testing.assert_array_equal(after["action"], before["action"])
    for k, v in before["ctrl"]["module"].items():
        assert torch.equal(v, after["ctrl"]["module"][k]), f"controller buffer {k} changed"


@pytest.mark.parametrize("kind", ["bdm", "bdm-ref0"])
def test_frozen_adapter_equals_the_adapters_own_act(setup, kind):
    """BDM-MPC: ``MPCAdapter.act`` with the Bayesian weighting frozen IS the trainer's code path."""
    ext, idx, st = setup
    ad = st[kind].adapter
    rng = np.random.default_rng(9)
    with E.one_torch_thread(), E.FrozenAdapter(ad, idx, **_kw(st, kind)) as fa:
        for _ in range(3):
            xi = fa.xi0 + 0.02 * rng.standard_normal(fa.xi0.size)
            m = np.array(ext.y_full0, dtype=float)
            m[idx["y"] + idx["i"] + idx["r"]] += 0.02 * rng.standard_normal(6)
            xi_new, a = fa(xi, m)
            EL._state_put(ad.ctrl, xi)
            a_act = ad.act(m).copy()
            np.testing.assert_array_equal(a_act, a)
            np.testing.assert_array_equal(E.controller_state(ad.ctrl), xi_new)


@pytest.mark.parametrize("kind", ["bdm", "adm", "bdm-ref0"])
def test_linear_map_equals_the_closed_form_frame_terms(setup, kind):
    """Differenced adapter map = controller-only map + the analytic first-order rotation terms:

    Gam = Gam_c[:, y, r] + Gam_c[:, i] (R(-phi0) E_i - J R(-phi0) I_T0 grad theta),
    D_c = J R(phi0) u* grad theta,  S_u = R(phi0) S_sel,  u* = S_sel xi*.
    """
    ext, idx, st = setup
    ad = st[kind].adapter
    m0 = np.asarray(ext.y_full0, dtype=float)
    a0 = np.asarray(ext.action0, dtype=float)
    with E.one_torch_thread():
        amap, eq_res = E.adapter_linear_map(ad, m0, a0, idx, **_kw(st, kind))
        cmap = E.controller_affine_map(ad.ctrl, m0, idx, **_kw(st, kind))
    phi0 = _theta(m0, idx) - ad.theta_ref
    g = _theta_gradient(m0, idx)
    Ei = np.zeros((2, m0.size))
    Ei[[0, 1], idx["i"]] = 1.0
    i0 = m0[idx["i"]]
    Gi = cmap.Gam[:, idx["i"]]
    Gam_ref = cmap.Gam.copy()
    Gam_ref[:, idx["i"]] = 0.0
    Gam_ref += Gi @ (_R(-phi0) @ Ei - np.outer(J @ _R(-phi0) @ i0, g))
    u_star = cmap.S_u @ amap.xi_lin
    Dc_ref = np.outer(J @ _R(phi0) @ u_star, g)
    assert eq_res < 1e-10
    np.testing.assert_allclose(amap.S_u @ amap.xi_lin + amap.D_c @ m0 + amap.c_a, a0, atol=1e-10)  # equilibrium action
    np.testing.assert_allclose(amap.Phi, cmap.Phi, rtol=0, atol=1e-9 * max(1.0, np.abs(cmap.Phi).max()))
    np.testing.assert_allclose(amap.S_u, _R(phi0) @ cmap.S_u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(amap.Gam, Gam_ref, rtol=0, atol=1e-7 * max(1.0, np.abs(Gam_ref).max()))
    np.testing.assert_allclose(amap.D_c, Dc_ref, rtol=0, atol=1e-8)
    assert np.linalg.norm(Dc_ref, 2) > 0.1          # the feedthrough is not small on rps (|u*| 0.11 pu)


def test_augmented_closed_loop_reduces_to_the_old_one_without_feedthrough():
    """D_c = 0: eig(Acl[x; xi; a_prev]) = eig(Acl[x; xi]) plus nu zeros (a(k) - S_u xi(k) = 0)."""
    rng = np.random.default_rng(2)
    nx, nxi, nm, nu = 5, 4, 3, 2
    Ad = 0.5 * rng.standard_normal((nx, nx))
    Bd, C, D = rng.standard_normal((nx, nu)), rng.standard_normal((nm, nx)), rng.standard_normal((nm, nu))
    amap = E.AffineMap(Phi=0.4 * rng.standard_normal((nxi, nxi)), Gam=rng.standard_normal((nxi, nm)), c=np.zeros(nxi),
                       S_u=rng.standard_normal((nu, nxi)), names=tuple(f"c{i}" for i in range(nxi)),
                       affine_error=0.0, weights=np.ones(1))
    old = np.linalg.eigvals(E.closed_loop_matrix(Ad, Bd, C, D, amap))
    aug = dataclasses.replace(amap, D_c=np.zeros((nu, nm)), c_a=np.zeros(nu))
    new = np.linalg.eigvals(E.closed_loop_matrix(Ad, Bd, C, D, aug))
    expect = np.concatenate([old, np.zeros(nu)])
    key = lambda z: (round(z.real, 8), round(z.imag, 8))  # noqa: E731
    np.testing.assert_allclose(np.array(sorted(new, key=key)), np.array(sorted(expect, key=key)), atol=1e-7)
    # and with a feedthrough the spectrum differs (the a(k-1) states are not dead-beat any more)
    fb = dataclasses.replace(amap, D_c=rng.standard_normal((nu, nm)), c_a=np.zeros(nu))
    assert np.abs(np.linalg.eigvals(E.closed_loop_matrix(Ad, Bd, C, D, fb))).min() > 1e-6


def _loop_variants(ext, idx, st, kind):
    """The full adapter model, the same without D_c, and the controller-only (pre-frame) map."""
    ad = st[kind].adapter
    m0 = np.asarray(ext.y_full0, dtype=float)
    a0 = np.asarray(ext.action0, dtype=float)
    amap, _ = E.adapter_linear_map(ad, m0, a0, idx, **_kw(st, kind))
    cmap = E.controller_affine_map(ad.ctrl, m0, idx, **_kw(st, kind))
    nu = a0.size
    var = {"full": amap, "no_Dc": dataclasses.replace(amap, D_c=np.zeros_like(amap.D_c)),
           "controller_only": dataclasses.replace(cmap, D_c=np.zeros_like(amap.D_c), c_a=np.zeros(nu))}
    Ad, Bd = E.discretise_plant(ext.A_full, ext.B_full, TS)
    return amap, {k: E.closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, v) for k, v in var.items()}


@pytest.mark.parametrize("kind", ["bdm", "adm"])
def test_one_step_of_the_nonlinear_loop_with_the_adapter(setup, kind):
    """z = [x; xi; a(k-1)]: F_nl(z* + e v) - F_nl(z*) = Acl e v + O(e^2) with the frame feedback;
    without D_c (or with the controller-only map) the remainder is O(e): the test fails there."""
    from ringdown import one_step_remainders

    ext, idx, st = setup
    with E.one_torch_thread():
        amap, Acls = _loop_variants(ext, idx, st, kind)
        with E.FrozenAdapter(st[kind].adapter, idx, **_kw(st, kind)) as fa:
            errs = one_step_remainders(fa, amap, Acls, SLIP, TS)
    full = errs["full"]
    assert full[1] < 1e-4 and 5.0 < full[0] / full[1] < 20.0, errs       # first order
    for k in ("no_Dc", "controller_only"):
        e = errs[k]
        assert e[0] / e[1] < 2.0, (k, errs)                           # an O(1) relative error ...
        assert e[1] > 30 * full[1], (k, errs)                          # ... well above the full model's


@pytest.mark.parametrize("kind", ["bdm", "adm"])
def test_ringdown_with_the_real_adapter_follows_the_frame_feedback_model(setup, kind):
    """RPSEnv (nonlinear, RK4) in closed loop with the adapter (BDM-MPC: ``adapter.act`` itself,
    its weighting frozen; ADM-MPC: :class:`FrozenAdapter`, network inputs frozen) from the
    equilibrium, after a kick of the DFIG's E'q.

    1. The plant-state response equals the linear closed loop's (full model) with a remainder that
       falls by 10 when the kick does (second order); the models without D_c / controller-only
       miss it by an amount that does not fall.
    2. The matrix-pencil fit of E'q finds the 2-10 Hz E' mode of the full model, within 3 x the
       fit's own bias on the linear response plus 10 x the relative response difference x |s|,
       and that tolerance excludes the same mode of the model without the frame feedback.
    """
    from envs.env import RPSEnv

    ext, idx, st = setup
    ad = st[kind].adapter
    with E.one_torch_thread():
        amap, Acls = _loop_variants(ext, idx, st, kind)
        nxi = amap.Phi.shape[0]
        names_full = E.closed_loop_names(ext.state_names_full, amap, ext.action_names)
        lams = {}
        for k in ("full", "controller_only"):
            ma = modal_analysis(Acls[k], names_full, sample_time=TS)
            osc = ma.oscillatory((2.0, 10.0))
            lams[k] = ma.eigenvalues[osc[int(np.argmax(ma.participation_abs[names_full.index("WF.Eq"), osc]))]]
        T, order = 1.0, 16
        runs = {}
        for kick in (1e-3, 1e-4):
            env = RPSEnv("rps", slip=SLIP, external=["WF"], control_dt=TS, duration=T + 1.0)
            x0 = env.plant.x0.copy()
            nx = x0.size
            pn = list(env.plant.layout.names)
            scale = np.ones(nx)
            scale[pn.index("WF.vdc")] = 1.0 / 1150.0
            x_init = x0.copy()
            x_init[pn.index("WF.Eq")] += kick
            obs, _ = env.reset(seed=0, options={"x0": x_init})
            with E.FrozenAdapter(ad, idx, **_kw(st, kind)) as fa:
                xi = amap.xi_lin.copy()
                EL._state_put(ad.ctrl, xi)
                zs = {k: np.concatenate([x_init - x0, np.zeros(nxi + 2)]) for k in Acls}
                X, L = [], {k: [] for k in Acls}
                for _ in range(int(round(T / TS))):
                    if kind == "bdm":
                        a = ad.act(obs).copy()
                    else:
                        xi, a = fa(xi, obs)
                    obs, _, term, _, info = env.step(a)
                    assert not term
                    X.append((info["x"] - x0) * scale)
                    for k in Acls:
                        zs[k] = Acls[k] @ zs[k]
                        L[k].append(zs[k][:nx] * scale)
            X = np.asarray(X)
            runs[kick] = (X, {k: np.asarray(v) for k, v in L.items()})
    rel = {kick: {k: float(np.linalg.norm(X - Lk) / np.linalg.norm(Lk)) for k, Lk in L.items()}
           for kick, (X, L) in runs.items()}
    big, small = rel[1e-3], rel[1e-4]
    assert small["full"] < 1e-3 and 5.0 < big["full"] / small["full"] < 20.0, rel
    for k in ("no_Dc", "controller_only"):
        assert small[k] > 30 * small["full"] and big[k] / small[k] < 2.0, (k, rel)
    # the E' mode from a fit of the nonlinear E'q response (kick 1e-3)
    X, L = runs[1e-3]
    ieq = list(ext.state_names_full).index("WF.Eq")
    t = TS * np.arange(1, X.shape[0] + 1)

    def fit_error(y, lam):
        return float(np.min(np.abs(matrix_pencil(t, np.asarray(y), order).s - lam)))

    lam = lams["full"]
    e_lin = fit_error(L["full"][:, ieq], lam)
    e_nl = fit_error(X[:, ieq], lam)
    diff = float(np.linalg.norm(X[:, ieq] - L["full"][:, ieq]) / np.linalg.norm(L["full"][:, ieq]))
    tol = 3 * e_lin + 10 * diff * abs(lam)
    assert e_nl <= tol, (e_nl, tol, e_lin, diff, lam)
    assert abs(lams["controller_only"] - lam) > 2 * tol, (lams, tol)   # the fit tells the two models apart
    assert fit_error(X[:, ieq], lams["controller_only"]) > tol


def test_frame_feedback_option_selects_the_linearisation():
    """``frame_feedback=False`` reproduces the controller-only analysis; each run carries the other."""
    cfg = E.EigConfig(slips=(0.1,), extra_slips=(), settle_time=0.05, controllers=("bdm",))
    # raw angle; the plant's Ps reference (no reference-filter state: the frame's states alone)
    cfg = dataclasses.replace(cfg, settings=dataclasses.replace(cfg.settings, pll_hz=None, ps_reference="raw"))
    on = E.analyse_slip(cfg, 0.1)["bdm"]
    off = E.analyse_slip(dataclasses.replace(cfg, frame_feedback=False), 0.1)["bdm"]
    assert on["frame"] == "adapter" and off["frame"] == "controller"
    assert on["other_linearisation"]["frame"] == "controller" and off["other_linearisation"]["frame"] == "adapter"
    assert on["D_c_norm"] > 0.1 and off["D_c_norm"] is None
    assert on["n_states"] == off["n_states"] + 2                   # a(k-1) is a state with D_c
    for mode in ("dominant", "least_damped", "dfig"):
        np.testing.assert_allclose(on[mode]["eigenvalue"], off["other_linearisation"][mode]["eigenvalue"], atol=1e-9)
        np.testing.assert_allclose(off[mode]["eigenvalue"], on["other_linearisation"][mode]["eigenvalue"], atol=1e-9)


def test_frame_feedback_destabilises_the_member_at_its_own_slip_and_the_nonlinear_loop_agrees():
    """BDM-MPC at S = 0.2 with ALL the weight on the S = 0.2 member (its own linearisation): the
    controller-only model is stable, the model with the frame feedback has an unstable 11 Hz E'
    mode. ``RPSEnv`` with the real ``adapter.act`` (weighting frozen) from the equilibrium, after a
    1e-7 kick of E'q, grows at that mode's rate: the matrix-pencil fit of E'q over 0.3-1 s finds
    the predicted eigenvalue within 0.1 % of |s| (the response is also the linear model's within
    its first-order remainder)."""
    from ringdown import single_member_loop

    r = single_member_loop(E, dataclasses.replace(E.EigConfig().settings, pll_hz=None), 0.2, 1e-7, 1.0, TS)
    ext, idx, ad, w, ev, X, L = r["ext"], r["idx"], r["ad"], r["w"], r["ev"], r["X"], r["L"]
    with E.one_torch_thread():
        m0 = np.asarray(ext.y_full0, dtype=float)
        cmap = E.controller_affine_map(ad.ctrl, m0, idx, weights=w)
        Ad, Bd = E.discretise_plant(ext.A_full, ext.B_full, TS)
        ev_c = modal_analysis(E.closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, cmap),
                              tuple(ext.state_names_full) + cmap.names, sample_time=TS).eigenvalues
    lam = ev[int(np.argmax(ev.real))]
    assert ev_c.real.max() < 1e-6                        # without the frame feedback: stable
    assert lam.real > 1.0 and 5.0 < abs(lam.imag) / (2 * np.pi) < 15.0, lam
    # it grows (by more than half the mode's predicted rate over the run: a neutral or decaying
    # response fails) ...
    assert np.abs(X[-10:]).max() > 1e-7 * np.exp(0.5 * lam.real * TS * X.size)
    assert np.linalg.norm(X - L) / np.linalg.norm(L) < 0.05        # ... as the linear model says
    t = TS * np.arange(1, X.size + 1)
    sl = t > 0.3
    fit = matrix_pencil(t[sl], X[sl], 12)
    assert float(np.min(np.abs(fit.s - lam))) < 1e-3 * abs(lam), (fit.s, lam)
