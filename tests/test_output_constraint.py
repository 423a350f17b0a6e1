"""The soft output constraint of the MPC layer (``torchmpc.mpc``, "Output constraints") against
independent computations: the members' simulated rotor-current-like rows, the KKT conditions of
the soft problem in the moves, scipy's bounded minimiser, finite differences, typed errors."""
import numpy as np
import pytest
import scipy.optimize
import torch

from torchmpc.testing import synthetic_model_bank
from torchmpc.controller import ADMMPC, BDMMPC, ControllerConfig
from torchmpc.errors import ShapeError, UnknownOptionError
from torchmpc.mpc import MultipleModelMPC, OutputConstraint, QPNotConvergedError

DT = torch.float64
W_Y, W_U = (1.0, 2.5), (0.05, 0.2)


@pytest.fixture(scope="module")
def bank():
    return synthetic_model_bank(seed=3)[0]


def rows_for(bank, seed=0, nz=2):
    return np.random.default_rng(seed).standard_normal((nz, bank.nx + bank.ni))


def inputs(bank, B, seed=0, scale=3.0):
    g = torch.Generator().manual_seed(seed)
    w = torch.softmax(torch.randn(B, bank.n, generator=g, dtype=DT), 1)
    x = bank.x_op.unsqueeze(0).expand(B, -1, -1)
    x = torch.cat((x + 0.2 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=DT),
                   0.1 * torch.randn(B, bank.n, bank.nxa - bank.nx, generator=g, dtype=DT)), 2)
    up = bank.u_op.mean(0) + 0.2 * torch.randn(B, bank.nu, generator=g, dtype=DT)
    hx = 0.1 * torch.randn(B, bank.n, bank.nx, generator=g, dtype=DT)
    hy = 0.1 * torch.randn(B, bank.n, bank.ny, generator=g, dtype=DT)
    r = bank.y_op.mean(0) + scale * torch.randn(B, bank.Np, bank.ny, generator=g, dtype=DT)
    i = bank.i_op.mean(0) + 0.2 * torch.randn(B, bank.ni, generator=g, dtype=DT)
    return w, x, up, hx, hy, r, i


def simulated_rows(bank, rows, w, x, up, hx, i, dU, steps):
    """sum_j w_j (Tx x_j(k+p) + Ti (i + M_ii,j (x_j(k+p) - x_j(k)))) by stepping each member (numpy)."""
    nx, nu = bank.nx, bank.nu
    Tx, Ti = rows[:, :nx], rows[:, nx:]
    out = np.zeros((len(steps), rows.shape[0]))
    for j in range(bank.n):
        F, G, E, f = (getattr(bank, k)[j].numpy() for k in ("F", "G", "E", "f"))
        M = bank.M_ii[j].numpy()
        xs, u = x[j].copy(), up.copy()
        traj = []
        for k in range(bank.Np):
            if k < bank.Nu:
                u = u + dU[k * nu:(k + 1) * nu]
            xs = F @ xs + G @ u + E @ hx[j] + f
            traj.append(xs[:nx].copy())
        for s, p in enumerate(steps):
            xp = traj[p - 1]
            out[s] += w[j] * (Tx @ xp + Ti @ (i + M @ (xp - x[j, :nx])))
    return out


def test_constrained_rows_are_the_members_simulated_rows(bank):
    rows = rows_for(bank)
    steps = (1, 4, 10)
    oc = OutputConstraint(rows, (-0.3, -0.3), (0.3, 0.3), steps=steps)
    mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, output_constraint=oc)
    w, x, up, hx, hy, r, i = inputs(bank, 4, seed=1)
    res = mpc(w, x, up, hx, hy, r, i_meas=i)
    assert res.z_bar.shape == (4, 3, 2)
    for b in range(4):
        ref = simulated_rows(bank, rows, w[b].numpy(), x[b].numpy(), up[b].numpy(), hx[b].numpy(), i[b].numpy(),
                             res.dU[b].reshape(-1).numpy(), steps)
        np.testing.assert_allclose(res.z_bar[b].numpy(), ref, rtol=1e-11, atol=1e-11)


def soft_objective(K, b, D, v0, A, h, lo, hi, rho):
    """The soft problem in the cumulative inputs v: 1/2 v'Qv - q'v + 1/2 sum rho dist(Av + h, [lo, hi])^2."""
    Q = D.T @ K @ D
    q = D.T @ b + Q @ v0

    def f(v):
        z = A @ v + h
        s = z - np.clip(z, lo, hi)
        return 0.5 * v @ Q @ v - q @ v + 0.5 * np.sum(rho * s * s)

    def g(v):
        z = A @ v + h
        s = z - np.clip(z, lo, hi)
        return Q @ v - q + A.T @ (rho * s)
    return f, g


def problem_data(mpc, w, x, up, hx, hy, r, i):
    """K, b and the constrained rows' affine map z = zf + Gz dU of the layer, from its unconstrained
    twin (the operators the solve sees), plus the stacked bounds (numpy, per batch entry)."""
    B = w.shape[0]
    m = mpc.m
    res0 = mpc(w, x, up, hx, hy, r, i_meas=i)
    # K and b by the definition of Eq. 31 (independent least squares of the stacked prediction)
    out = []
    for bi in range(B):
        Th = torch.einsum("n,npm->pm", w[bi], mpc.Theta).numpy()
        wy = mpc._wy_full.reshape(-1).numpy()
        K = Th.T @ (wy[:, None] * Th) + np.diag(np.tile(mpc.W_u.numpy(), mpc.Nu))
        yf = res0.y_free[bi].reshape(-1).numpy()
        b = Th.T @ (wy * (r[bi].reshape(-1).numpy() - yf))
        Gz = torch.einsum("n,nq->q", w[bi], mpc.Theta_z_flat[0]).reshape(-1, m).numpy()
        zf = res0.z_bar[bi].reshape(-1).numpy() - Gz @ res0.dU[bi].reshape(-1).numpy()
        D = mpc.D.numpy()
        v0 = np.tile(up[bi].numpy(), mpc.Nu)
        A = Gz @ D
        h = zf - A @ v0
        out.append((K, b, D, v0, A, h))
    return res0, out


@pytest.mark.parametrize("bounded", [False, True])
def test_kkt_and_scipy_on_random_problems_with_active_rows(bank, bounded):
    kw = dict(u_min=(-1.5, -1.0), u_max=(1.0, 1.5)) if bounded else {}
    n_active = n_box = 0
    for seed in range(4):
        rows = rows_for(bank, seed, nz=3)
        oc = OutputConstraint(rows, (-0.8, -1.0, -np.inf), (0.6, 1.0, 0.5), steps=(1, 2, 5), weight=(50.0, 200.0, 10.0))
        mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, output_constraint=oc, **kw)
        w, x, up, hx, hy, r, i = inputs(bank, 6, seed=seed)
        res, data = problem_data(mpc, w, x, up, hx, hy, r, i)
        assert res.converged is not None and bool(res.converged.all())
        lo, hi, rho = mpc.z_lo.numpy(), mpc.z_hi.numpy(), mpc.z_rho.numpy()
        lb, ub = mpc.lb.numpy(), mpc.ub.numpy()
        for bi, (K, b, D, v0, A, h) in enumerate(data):
            dU = res.dU[bi].reshape(-1).numpy()
            v = np.linalg.solve(D, dU) + v0
            f, g = soft_objective(K, b, D, v0, A, h, lo, hi, rho)
            # KKT of the soft problem (convex, C1): projected gradient zero on the box
            gr = g(v)
            scale = 1e-8 * (1 + np.abs(gr).max() + np.abs(b).max())
            at_l, at_u = v <= lb + 1e-12, v >= ub - 1e-12
            assert np.all(np.abs(gr[~at_l & ~at_u]) <= scale)
            assert np.all(gr[at_l] >= -scale) and np.all(gr[at_u] <= scale)
            n_box += int(at_l.sum() + at_u.sum())
            # the reported active rows are the violated ones
            z = A @ v + h
            za = res.z_active[bi].reshape(-1).numpy()
            np.testing.assert_array_equal(za != 0, (z > hi + 1e-9) | (z < lo - 1e-9))
            n_active += int((za != 0).sum())
            np.testing.assert_allclose(res.z_bar[bi].reshape(-1).numpy(), z, atol=1e-10)
            # an independent bounded minimiser reaches no lower objective
            bnds = list(zip(np.where(np.isfinite(lb), lb, None), np.where(np.isfinite(ub), ub, None)))
            sp = scipy.optimize.minimize(f, v0, jac=g, method="L-BFGS-B", bounds=bnds,
                                         options=dict(ftol=1e-15, gtol=1e-12, maxiter=10000))
            assert f(v) <= sp.fun + 1e-9 * (1 + abs(sp.fun))
    assert n_active >= 10
    if bounded:
        assert n_box >= 5


def test_inactive_constraint_returns_the_unconstrained_solution_exactly(bank):
    w, x, up, hx, hy, r, i = inputs(bank, 5, seed=2, scale=0.01)
    plain = MultipleModelMPC.from_bank(bank, W_Y, W_U, u_min=(-9.0, -9.0), u_max=(9.0, 9.0))
    oc = OutputConstraint(rows_for(bank), (-1e3, -1e3), (1e3, 1e3))
    con = MultipleModelMPC.from_bank(bank, W_Y, W_U, u_min=(-9.0, -9.0), u_max=(9.0, 9.0), output_constraint=oc)
    a, c = plain(w, x, up, hx, hy, r), con(w, x, up, hx, hy, r, i_meas=i)
    assert torch.equal(a.dU, c.dU) and c.converged is None and not bool(c.z_active.any())


def test_gradient_through_the_active_set_equals_finite_differences(bank):
    rows = rows_for(bank, 1)
    oc = OutputConstraint(rows, (-0.5, -0.5), (0.4, 0.5), steps=(1, 3), weight=30.0)
    mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, u_min=(-1.2, -1.2), u_max=(1.2, 1.2), output_constraint=oc)
    w, x, up, hx, hy, r, i = inputs(bank, 3, seed=5)
    res = mpc(w, x, up, hx, hy, r, i_meas=i)
    assert bool(res.z_active.any())
    lw = torch.log(w).clone().requires_grad_(True)
    rr = r.clone().requires_grad_(True)
    ii = i.clone().requires_grad_(True)

    def f(lw_, r_, i_):
        out = mpc(torch.softmax(lw_, 1), x, up, hx, hy, r_, i_meas=i_)
        return out.u, out.z_bar

    assert torch.autograd.gradcheck(f, (lw, rr, ii), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_infeasible_hard_bounds_stay_solvable_soft(bank):
    """Bounds no input in the box can meet (a fault-like case): the QP converges for every weight,
    the input box holds, and the violation stays (it tends to the least violation, not to zero)."""
    rows = rows_for(bank, 2)
    w, x, up, hx, hy, r, i = inputs(bank, 4, seed=3)
    viol = []
    for rho in (1e2, 1e4, 1e6):
        oc = OutputConstraint(rows, (-0.01, -0.01), (0.01, 0.01), weight=rho)
        mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, u_min=(-0.3, -0.3), u_max=(0.3, 0.3), output_constraint=oc)
        res = mpc(w, x, up, hx, hy, r, i_meas=i)
        assert bool(res.converged.all()) and mpc.qp_fallbacks == 0
        ucum = up.unsqueeze(1) + res.dU.cumsum(1)
        assert bool((ucum.abs() <= 0.3 + 1e-12).all())
        viol.append(float((res.z_bar.abs() - 0.01).clamp_min(0).max()))
    assert viol[0] > 0.1 and viol[2] > 0.5 * viol[0]


def test_reachable_bounds_violation_falls_like_one_over_the_weight(bank):
    """Bounds the inputs can meet (4 rows, 6 free moves): the violation at the optimum is the
    multiplier over rho, so it falls by the factor the weight rises (tends to the hard solution)."""
    rows = rows_for(bank, 2)
    w, x, up, hx, hy, r, i = inputs(bank, 4, seed=3)
    viol = []
    for rho in (1e5, 1e6, 1e7):
        oc = OutputConstraint(rows, (-0.01, -0.01), (0.01, 0.01), steps=(1, 2), weight=rho)
        mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, output_constraint=oc)
        res = mpc(w, x, up, hx, hy, r, i_meas=i)
        assert bool(res.converged.all())
        viol.append(float((res.z_bar.abs() - 0.01).clamp_min(0).max()))
    assert viol[0] > 0
    assert 5 < viol[0] / viol[1] < 20 and 5 < viol[1] / viol[2] < 20


def test_fallback_is_counted_feasible_and_raise_raises(bank):
    rows = rows_for(bank, 3)
    oc = OutputConstraint(rows, (-0.1, -0.1), (0.1, 0.1))
    w, x, up, hx, hy, r, i = inputs(bank, 6, seed=4)
    mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, u_min=(-0.5, -0.5), u_max=(0.5, 0.5), output_constraint=oc,
                                     qp_max_iter=1)
    res = mpc(w, x, up, hx, hy, r, i_meas=i)
    nf = int((~res.converged).sum())
    assert nf > 0 and mpc.qp_fallbacks == nf
    ucum = up.unsqueeze(1) + res.dU.cumsum(1)
    assert bool(torch.isfinite(res.u).all()) and bool((ucum.abs() <= 0.5 + 1e-12).all())
    strict = MultipleModelMPC.from_bank(bank, W_Y, W_U, u_min=(-0.5, -0.5), u_max=(0.5, 0.5), output_constraint=oc,
                                        qp_max_iter=1, on_qp_failure="raise")
    with pytest.raises(QPNotConvergedError, match="output-constrained"):
        strict(w, x, up, hx, hy, r, i_meas=i)


@pytest.mark.parametrize("kwargs", [
    dict(rows=(), z_min=(), z_max=()),
    dict(rows=((1.0, float("nan")),), z_min=(0.0,), z_max=(1.0,)),
    dict(rows=((1.0, 0.0),), z_min=(0.0, 0.0), z_max=(1.0,)),
    dict(rows=((1.0, 0.0),), z_min=(2.0,), z_max=(1.0,)),
    dict(rows=((1.0, 0.0),), z_min=(float("nan"),), z_max=(1.0,)),
    dict(rows=((1.0, 0.0),), z_min=(0.0,), z_max=(1.0,), steps=(0,)),
    dict(rows=((1.0, 0.0),), z_min=(0.0,), z_max=(1.0,), steps=(1, 1)),
    dict(rows=((1.0, 0.0),), z_min=(0.0,), z_max=(1.0,), weight=-1.0),
    dict(rows=((1.0, 0.0),), z_min=(0.0,), z_max=(1.0,), weight=(1.0, 2.0)),
    dict(rows="abc", z_min=(0.0,), z_max=(1.0,)),
])
def test_bad_constraints_raise_typed_errors(kwargs):
    with pytest.raises(ShapeError):
        OutputConstraint(**kwargs)


def test_bad_layer_use_raises_typed_errors(bank):
    w, x, up, hx, hy, r, i = inputs(bank, 2)
    with pytest.raises(ShapeError, match="nx \\+ ni"):
        MultipleModelMPC.from_bank(bank, W_Y, W_U, output_constraint=OutputConstraint(((1.0, 0.0),), (0.0,), (1.0,)))
    with pytest.raises(ShapeError, match="1..Np"):
        MultipleModelMPC.from_bank(bank, W_Y, W_U, output_constraint=OutputConstraint(rows_for(bank), (0, 0), (1, 1),
                                                                                       steps=(bank.Np + 1,)))
    mpc = MultipleModelMPC.from_bank(bank, W_Y, W_U, output_constraint=OutputConstraint(rows_for(bank), (0, 0), (1, 1)))
    with pytest.raises(ShapeError, match="i_meas"):
        mpc(w, x, up, hx, hy, r)
    with pytest.raises(ShapeError, match="i_meas"):
        mpc(w, x, up, hx, hy, r, i_meas=i[:, :1])
    plain = MultipleModelMPC.from_bank(bank, W_Y, W_U)
    with pytest.raises(ShapeError, match="no output constraint"):
        plain(w, x, up, hx, hy, r, i_meas=i)
    with pytest.raises(ShapeError, match="OutputConstraint"):
        ControllerConfig(output_constraint={"rows": 1})


def test_controllers_run_the_constraint_on_torch_and_compiled_refuses(bank):
    oc = OutputConstraint(rows_for(bank), (-0.2, -0.2), (0.2, 0.2))
    cfg = ControllerConfig(output_constraint=oc)
    w, x, up, hx, hy, r, i = inputs(bank, 1, seed=6)
    for cls in (ADMMPC, BDMMPC):
        ctrl = cls(bank, 1, cfg)
        assert ctrl.backend == "torch" and "output_constraint" in ctrl.kernel_unsupported()
        with pytest.raises(UnknownOptionError, match="output_constraint"):
            ctrl.backend = "compiled"
        y = bank.y_op.mean(0).unsqueeze(0)
        for _ in range(3):
            res = ctrl.step(y, i, r[:, 0], torch.tensor([0.05], dtype=DT))
        # the step's decision is the layer's, with the measured current
        ref = ctrl.mpc(res.weights, ctrl.kalman.x_post, ctrl.u_prev - res.dU[:, 0], *ctrl.kalman.coupling(i),
                       r[:, 0], i_meas=i)
        torch.testing.assert_close(ref.u, res.u, rtol=0, atol=1e-12)
    with pytest.raises(UnknownOptionError):
        ADMMPC(bank, 1, ControllerConfig(output_constraint=oc, backend="compiled"))


# ------------------------------------------------------------------ the DFIG (trainers wiring)
def test_rotor_current_rows_are_the_plants_rotor_current_in_every_member_frame():
    """``Kr`` of every member of the voltage-oriented DFIG bank maps ``[x; I_T]`` (its frame) to
    ``envs.dfig.dfig_rotor_current`` rotated into that frame; the octagon's rows and bounds."""
    from envs.dfig import dfig_rotor_current
    from envs.system import Plant
    from trainers.plant_banks import build_bank, rotation, rotor_current_constraint

    _, info = build_bank("rps", "WF", slips=(0.2, -0.1), Ts=0.01, Np=4, Nu=2, voltage_angle=0.3)
    p = [u for u in Plant.from_case("rps").dfig_units if u.name == "WF"][0].p
    rng = np.random.default_rng(0)
    for lm in info.models:
        x, i = rng.standard_normal(3), rng.standard_normal(2)
        r = rotation(-lm.frame_angle)
        T = np.eye(3)
        T[1:, 1:] = r
        np.testing.assert_allclose(lm.blocks["Kr"] @ np.concatenate([T @ x, r @ i]), r @ dfig_rotor_current(x, i, p),
                                   rtol=1e-9, atol=1e-12)
    oc = rotor_current_constraint(info, 1.2)
    a = np.pi * np.arange(4) / 4
    np.testing.assert_allclose(np.asarray(oc.rows), np.stack([np.cos(a), np.sin(a)], 1) @ info.models[0].blocks["Kr"])
    assert oc.z_max == (1.2 * np.cos(np.pi / 8),) * 4 and oc.z_min == tuple(-v for v in oc.z_max)
    with pytest.raises(ValueError, match="sides"):
        rotor_current_constraint(info, 1.2, sides=5)
    with pytest.raises(ValueError, match="limit"):
        rotor_current_constraint(info, 0.0)


def test_settings_rotor_current_limit_auto_follows_the_frt():
    """``rotor_current_limit_pu="auto"`` takes the FRT's RSC limit when the FRT is on and is no
    constraint without it; the default (None) is no constraint, on the compiled backend."""
    from envs.case import load_case
    from envs.env import RPSEnv
    from trainers.controller_settings import ControllerError, ControllerSettings
    from trainers.controller_factory import make_controller

    with pytest.raises(ControllerError, match="rotor_current_limit_pu"):
        ControllerSettings(rotor_current_limit_pu=-1.0)
    off = make_controller("bdm", RPSEnv("rps", duration=0.1, control_dt=0.01, external=["WF"], slip=0.1),
                          ControllerSettings(warm_start_s=0.0))
    assert off.ctrl.mpc.output_constraint is None and off.ctrl.backend == "compiled"
    frt_env = RPSEnv(load_case("rps", frt=True), duration=0.1, control_dt=0.01, external=["WF"], slip=0.1)
    default = make_controller("bdm", frt_env, ControllerSettings(warm_start_s=0.0))
    assert default.ctrl.mpc.output_constraint is None and default.ctrl.backend == "compiled"
    off = make_controller("bdm", RPSEnv("rps", duration=0.1, control_dt=0.01, external=["WF"], slip=0.1),
                          ControllerSettings(warm_start_s=0.0, rotor_current_limit_pu="auto"))
    assert off.ctrl.mpc.output_constraint is None and off.ctrl.backend == "compiled"
    on = make_controller("bdm", RPSEnv(load_case("rps", frt=True), duration=0.1, control_dt=0.01, external=["WF"],
                                       slip=0.1), ControllerSettings(warm_start_s=0.0, rotor_current_limit_pu="auto"))
    oc = on.ctrl.mpc.output_constraint
    assert oc is not None and on.ctrl.backend == "torch"
    from envs.frt import FRTParams
    assert oc.z_max[0] == pytest.approx(FRTParams().i_rotor_max * np.cos(np.pi / 8), rel=1e-15)


@pytest.mark.slow
def test_dfig_fault_rotor_current_constraint_closed_loop():
    """rps with FRT, BDM-MPC at 1 ms, a 0.02-ohm fault at B3-1 (0.05-0.15 s), limit 1.0 pu.
    Measured (this test's run): without the constraint the plant's rotor current reaches 1.2 pu in
    the 10 ms after clearing; with it the plant stays within 1.0 pu from the clearing on, every
    QP converges, and the predicted rotor current is inside the octagon (to the soft violation) at
    every sample outside the fault and its clearing transient. In the fault itself the bound is
    out of reach of the 0.5 pu rotor-voltage box (predicted violations of pu size) and the plant
    exceeds it in both runs. Measured with the deadbeat move weight W_u = 0.1 and the raw Ps
    reference, pinned here; with the defaults (the move weight matched to the PI's 100 ms rise,
    the PI's filtered reference) the constrained run's rotor current after clearing reaches
    1.84 pu: the slow loop does not hold it (trainers/tuning.md)."""
    from envs.case import load_case
    from envs.dfig import dfig_rotor_current
    from envs.env import RPSEnv
    from envs.faults import BusFault
    from trainers.controller_factory import ControllerSettings, make_controller

    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)      # the reference's small ops crawl with threads on a shared machine
    try:
        out = {}
        for lim in (None, 1.0):
            env = RPSEnv(load_case("rps", frt=True), events=[BusFault("B3-1", 0.02, t_on=0.05, t_clear=0.15)],
                         duration=0.3, control_dt=0.001, external=["WF"], slip=0.1)
            ad = make_controller("bdm", env, ControllerSettings(rotor_current_limit_pu=lim, warm_start_s=0.5,
                                                                W_u=(0.1, 0.1), ps_reference="raw"))
            zs = []
            ad.ctrl.mpc.register_forward_hook(lambda mod, a, res: zs.append(res.z_bar))
            unit = [u for u in env.plant.dfig_units if u.name == "WF"][0]
            names = env.observation_names
            iq, id_ = names.index("WF.Iq"), names.index("WF.Id")
            obs, _ = env.reset()
            ts, irs = [], []
            for _ in range(300):
                obs, _, term, _, info = env.step(ad.act(obs))
                assert not term
                ts.append(info["t"])
                irs.append(np.hypot(*dfig_rotor_current(info["x"][unit.i_m], np.array([obs[iq], obs[id_]]), unit.p)))
            out[lim] = (np.array(ts), np.array(irs), zs, ad.ctrl.mpc.qp_fallbacks)
    finally:
        torch.set_num_threads(n_threads)
    ts, ir0, _, _ = out[None]
    _, ir1, zs, nfail = out[1.0]
    after = ts > 0.15 + 1e-9
    assert ir0[after].max() > 1.1
    assert ir1[after].max() <= 1.0
    assert nfail == 0 and len(zs) == 300
    bound = np.cos(np.pi / 8)
    viol = np.array([float((z.abs() - bound).clamp_min(0).max()) for z in zs])
    quiet = (ts <= 0.05 + 1e-9) | (ts > 0.17 + 1e-9)
    assert viol[quiet].max() <= 1e-3
    assert viol[~quiet].max() > 0.1
