"""Shared driver of the eig tests: a single-member frozen loop at a bank slip, linearised and run.

``single_member_loop(E, settings, slip, kick, T, TS)``: BDM-MPC settled at ``slip`` with ALL the
weight on the member nearest ``slip``; its adapter linear map, the closed-loop matrix and its
eigenvalues; then ``RPSEnv`` with the real ``adapter.act`` (weighting frozen) from the loop's
equilibrium after a ``kick`` of E'q, beside the linear model's prediction of E'q.
"""
from __future__ import annotations

import numpy as np


def single_member_loop(E, settings, slip: float, kick: float, T: float, TS: float):
    """Returns ``dict(ext, idx, ad, w, amap, A, ev, X, L)`` (``X`` nonlinear, ``L`` linear E'q)."""
    from envs.env import RPSEnv
    from envs.linearize import linearize
    from envs.modal import modal_analysis

    from trainers.studies.eig_linear import _state_put

    with E.one_torch_thread():
        ext = linearize("rps", slip=slip, external=["WF"])
        idx = E.measurement_index(ext.measurement_names, "WF")
        st = E.settle("bdm", "rps", slip, "WF", TS, 0.05, settings)
        ad = st.adapter
        w = np.zeros(ad.n_models)
        w[int(np.argmin(np.abs(np.asarray(ad.ctrl.bank.slips, dtype=float) - slip)))] = 1.0
        m0, a0 = np.asarray(ext.y_full0, dtype=float), np.asarray(ext.action0, dtype=float)
        amap, _ = E.adapter_linear_map(ad, m0, a0, idx, weights=w)
        Ad, Bd = E.discretise_plant(ext.A_full, ext.B_full, TS)
        A = E.closed_loop_matrix(Ad, Bd, ext.C_full, ext.D_full, amap)
        ev = modal_analysis(A, E.closed_loop_names(ext.state_names_full, amap, ext.action_names),
                            sample_time=TS).eigenvalues
        env = RPSEnv("rps", slip=slip, external=["WF"], control_dt=TS, duration=T + 1.0)
        x0 = env.plant.x0.copy()
        ieq = list(env.plant.layout.names).index("WF.Eq")
        x_init = x0.copy()
        x_init[ieq] += kick
        obs, _ = env.reset(seed=0, options={"x0": x_init})
        z = np.concatenate([x_init - x0, np.zeros(amap.Phi.shape[0] + a0.size)])
        X, L = [], []
        with E.FrozenAdapter(ad, idx, weights=w) as fa:
            _state_put(ad.ctrl, amap.xi_lin[:fa.n_ctrl])
            if fa.pll:
                ad._theta[:] = amap.xi_lin[fa.n_ctrl]
                ad._w_pll[:] = amap.xi_lin[fa.n_ctrl + 1]
            if fa.pr_filter:
                ad._pr_f[:] = amap.xi_lin[-1]
            for _ in range(int(round(T / TS))):
                obs, _, term, _, info = env.step(ad.act(obs).copy())
                assert not term
                z = A @ z
                X.append(info["x"][ieq] - x0[ieq])
                L.append(z[ieq])
    return dict(ext=ext, idx=idx, ad=ad, w=w, amap=amap, A=A, ev=ev, X=np.asarray(X), L=np.asarray(L))


def one_step_remainders(fa, amap, Acls: dict, slip: float, TS: float, eps=(1e-2, 1e-3), seed: int = 3):
    """Relative remainders ``|F(z* + e v) - F(z*) - A e v| / |A e v|`` of the nonlinear sampled
    loop's one-step map ``F`` against each closed-loop matrix in ``Acls``, for each ``e``.

    ``z = [x; xi; a(k-1)]``; ``F``: the measurement ``m(k) = C x(k) + D a(k-1)`` of the nonlinear
    plant, the adapter map ``fa(xi, m)`` (a :class:`FrozenAdapter`), and the plant integrated over
    one sample by DOP853 (rtol 1e-12). Asserts that ``z*`` (``amap.xi_lin``) is an equilibrium.
    Returns ``{key: [remainder at each e]}``.
    """
    from scipy.integrate import solve_ivp

    from envs.system import Plant

    plant = Plant.from_case("rps", slip=slip, external=["WF"])
    t_pre = plant.switching_times[0] - 1.0 if plant.switching_times else 0.0
    x0, a0 = plant.x0.copy(), np.asarray(plant.action0, dtype=float)
    nx, nxi = x0.size, amap.Phi.shape[0]

    def F(z):
        x, xi, a_prev = z[:nx], z[nx:nx + nxi], z[nx + nxi:]
        m = plant.measure_flat(t_pre, x, a_prev)
        xi1, a = fa(xi, m)
        sol = solve_ivp(lambda t, y: plant.rhs(t_pre, y, a), (0.0, TS), x, method="DOP853",
                        rtol=1e-12, atol=1e-13)
        return np.concatenate([sol.y[:, -1], xi1, a])

    zb = np.concatenate([x0, amap.xi_lin, a0])
    Fb = F(zb)
    assert np.abs(Fb - zb).max() < 1e-8                 # z* is an equilibrium of the nonlinear loop
    rng = np.random.default_rng(seed)
    v = rng.standard_normal(zb.size) * np.maximum(1.0, np.abs(zb)) * 1e-2
    v[:nx][np.asarray(plant.layout.names) == "WF.vdc"] *= 1e-3 * 1150.0   # volts: scale like pu
    errs = {k: [] for k in Acls}
    for e in eps:
        d = F(zb + e * v) - Fb
        for k, A in Acls.items():
            lin = A @ (e * v)
            errs[k].append(float(np.linalg.norm(d - lin) / np.linalg.norm(lin)))
    return errs
