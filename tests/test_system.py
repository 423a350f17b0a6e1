"""The assembled plant: the stator-network solve, the operating point, rest, faults, speed paths."""
import numpy as np
import pytest

from envs.system import StatorNetworkSolver, rotation_t


def _random_network(rng, n_bus, gen_buses):
    """A random connected meshed network (complex Y-bus with line charging and shunt loads)."""
    y = np.zeros((n_bus, n_bus), dtype=complex)
    edges = [(i, i + 1) for i in range(n_bus - 1)] + [(0, n_bus - 1), (1, n_bus - 2)]
    for i, j in edges:
        ys = 1.0 / complex(rng.uniform(0.001, 0.02), rng.uniform(0.02, 0.3))
        b = rng.uniform(0.0, 0.1)
        y[i, i] += ys + 0.5j * b
        y[j, j] += ys + 0.5j * b
        y[i, j] -= ys
        y[j, i] -= ys
    for i in range(n_bus):
        if i not in gen_buses:
            y[i, i] += complex(rng.uniform(0.5, 5.0), -rng.uniform(0.0, 1.0))
    return y


def _real(yc):
    n = yc.shape[0]
    out = np.zeros((2 * n, 2 * n))
    out[0::2, 0::2] = yc.real
    out[0::2, 1::2] = -yc.imag
    out[1::2, 0::2] = yc.imag
    out[1::2, 1::2] = yc.real
    return out


def _full_network_currents(y_bus, gen_buses, z_xy_blocks, e_xy, i_src):
    """Independent solve on ALL buses: unknowns V (every bus, XY) and I (generators, XY).

    Y_real V = P^T (I + I_src) (current injected into the network at each bus; zero at load and
    junction buses) and P V + Z_XY I = E'_XY (each stator), with P selecting the generator buses.
    """
    nb = y_bus.shape[0]
    ng = len(gen_buses)
    p = np.zeros((2 * ng, 2 * nb))
    for k, b in enumerate(gen_buses):
        p[2 * k, 2 * b] = 1.0
        p[2 * k + 1, 2 * b + 1] = 1.0
    z = np.zeros((2 * ng, 2 * ng))
    for k in range(ng):
        z[2 * k:2 * k + 2, 2 * k:2 * k + 2] = z_xy_blocks[k]
    a = np.block([[_real(y_bus), -p.T], [p, z]])
    rhs = np.concatenate([p.T @ i_src, e_xy])
    sol = np.linalg.solve(a, rhs)
    return sol[2 * nb:], sol[:2 * nb]


def _kron(y_bus, keep):
    drop = [i for i in range(y_bus.shape[0]) if i not in keep]
    yaa = y_bus[np.ix_(keep, keep)]
    yab = y_bus[np.ix_(keep, drop)]
    ybb = y_bus[np.ix_(drop, drop)]
    return yaa - yab @ np.linalg.solve(ybb, yab.T)


def test_rotation_matrix_is_its_own_inverse_and_maps_q_to_angle_theta():
    t = rotation_t(0.7)
    np.testing.assert_allclose(t @ t, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(t @ [1.0, 0.0], [np.cos(0.7), np.sin(0.7)], atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stator_network_solve_equals_an_all_bus_solve(seed):
    rng = np.random.default_rng(seed)
    gen_buses = [0, 3, 5]
    y_bus = _random_network(rng, 8, gen_buses)
    y_red = _kron(y_bus, gen_buses)
    # one DFIG-like generator (fixed frame, resistive-inductive Z) and two salient SG-like ones
    z_dq = np.array([[[0.02, 0.3], [-0.3, 0.02]], [[0.0, 0.05], [-0.2, 0.0]], [[0.0, 0.03], [-0.15, 0.0]]])
    rotating = np.array([False, True, True])
    theta = np.array([0.0, rng.uniform(-2, 2), rng.uniform(-2, 2)])
    e_dq = rng.uniform(0.5, 1.2, size=(3, 2))
    e_dq[1:, 1] = 0.0
    i_src = np.zeros(6)
    i_src[0:2] = rng.normal(size=2) * 0.1  # a converter current at the DFIG terminal
    solver = StatorNetworkSolver(_real(y_red), z_dq, rotating)
    i_xy = solver.solve(e_dq, theta, i_src)
    # independent: rotate every Z and E' explicitly, solve on all buses without Kron reduction
    t = rotation_t(theta)
    z_xy = [t[k] @ z_dq[k] @ t[k] for k in range(3)]
    e_xy = np.concatenate([t[k] @ e_dq[k] for k in range(3)])
    i_ref, v_all = _full_network_currents(y_bus, gen_buses, z_xy, e_xy, i_src)
    np.testing.assert_allclose(i_xy, i_ref, rtol=1e-10, atol=1e-12)
    # and the direct (1 + Y Z) matrix is what the precomputed trigonometric form builds
    z_full = np.zeros((6, 6))
    for k in range(3):
        z_full[2 * k:2 * k + 2, 2 * k:2 * k + 2] = z_xy[k]
    np.testing.assert_allclose(solver.matrix(theta), np.eye(6) + _real(y_red) @ z_full, atol=1e-12)
    # both algorithms of network_currents: M0 factorised (M = M0 (1 + G), a 2 n_rot solve) and the
    # full elimination of the summed matrix (the path for a singular M0) give the independent currents
    from envs.stator_network import network_currents

    e_src = np.concatenate([e_xy, i_src])
    for has_inv in (True, False):
        out = np.empty(6)
        assert network_currents(e_src, np.cos(theta), np.sin(theta), solver.rot_idx, solver.y_src, solver.m0_inv,
                                solver.g_rot, solver.stack_ext, has_inv, out)
        np.testing.assert_allclose(out, i_ref, rtol=1e-10, atol=1e-12)


def test_fixed_frame_solver_uses_the_precomputed_inverse():
    rng = np.random.default_rng(5)
    y_bus = _random_network(rng, 5, [0, 2])
    y_red = _real(_kron(y_bus, [0, 2]))
    z = np.array([[[0.02, 0.3], [-0.3, 0.02]]] * 2)
    solver = StatorNetworkSolver(y_red, z, np.array([False, False]))
    e = rng.normal(size=(2, 2))
    i = solver.solve(e, np.zeros(2))
    zf = np.zeros((4, 4))
    d = np.diag([1.0, -1.0])
    for k in range(2):
        zf[2 * k:2 * k + 2, 2 * k:2 * k + 2] = d @ z[k] @ d
    e_xy = np.concatenate([d @ e[k] for k in range(2)])
    np.testing.assert_allclose(i, np.linalg.solve(np.eye(4) + y_red @ zf, y_red @ e_xy), rtol=1e-12)


# ------------------------------------------------------------------ the assembled plant
from envs.errors import SimulationError, UnknownNameError  # noqa: E402
from envs.faults import LineFault  # noqa: E402
from envs.integrate import integrate, reference_solve  # noqa: E402
from envs.system import Plant  # noqa: E402
from envs.sg import sg_emf  # noqa: E402


@pytest.fixture(scope="module")
def rps():
    return Plant.from_case("rps")


@pytest.fixture(scope="module")
def cps():
    return Plant.from_case("cps")


def _run(plant, t_end, dt=None, events=(), save_every=1):
    plant.set_events(events)
    h = plant.checked_step(dt)
    return integrate(lambda a, b: plant.segment_rhs(a, b), plant.x0, 0.0, t_end, h,
                     breakpoints=plant.switching_times, save_every=save_every)


@pytest.mark.parametrize("name", ["rps", "cps"])
def test_initialised_system_stays_at_rest_for_5_s(name, request):
    plant = request.getfixturevalue(name)
    ts, xs = _run(plant, 5.0)
    dev = np.max(np.abs(xs - plant.x0))
    assert dev < 1e-8, f"{name}: drift {dev:.3g} from the operating point"


def test_operating_point_reproduces_the_power_flow(rps):
    # independent of the machine models: terminal voltages and powers from the exact solve at x0
    # must equal the Newton power flow at the generator buses
    i_t, v_t = rps.network_solution(rps.x0)
    v_pf = rps.pf.V[list(rps.case.gen_bus_idx)]
    s_pf = rps.pf.S_gen * 100.0 / rps.s_mach
    for k, u in enumerate(rps.units):
        vq, vd = v_t[k]
        if u.kind == "dfig":
            v_xy = complex(vq, -vd)  # T(0)
        else:
            c, s = np.cos(rps.x0[u.i_m.start]), np.sin(rps.x0[u.i_m.start])
            v_xy = complex(c * vq + s * vd, s * vq - c * vd)
        assert abs(v_xy - v_pf[k]) < 1e-9
        iq, id_ = i_t[k]
        s_stator = complex(vq * iq + vd * id_, vq * id_ - vd * iq)
        if u.kind == "sg":
            assert abs(s_stator - s_pf[k]) < 1e-9
        else:  # the GSC delivers the rest of the power-flow P at unity power factor
            zc = rps.x0[u.i_c]
            pc = vq * zc[2] + vd * zc[3]
            qc = vq * zc[3] - vd * zc[2]
            assert abs(s_stator + complex(pc, qc) - s_pf[k]) < 1e-9


def test_plant_solve_equals_an_all_bus_solve_at_a_random_state(rps):
    # the full nodal matrix (all buses and the fault node), no Kron reduction: unknowns are every
    # node voltage and every stator current
    rps.set_events([LineFault("L3-1", t_on=0.0, t_clear=1.0, resistance=0.01)])
    rng = np.random.default_rng(3)
    x = rps.x0 + rng.normal(size=rps.x0.size) * 0.05
    for t in (0.5, 2.0):  # fault on, fault cleared
        net = rps.schedule.at(t)
        y_full = net.Y_full.copy()
        keep = [k for k in range(y_full.shape[0]) if k not in net.grounded]
        y_full = y_full[np.ix_(keep, keep)]
        gen_nodes = [keep.index(k) for k in net.gen_nodes]
        i_t, _ = rps.network_solution(x, t=t)
        theta = np.zeros(rps.n_gen)
        e = np.zeros((rps.n_gen, 2))
        i_src = np.zeros(2 * rps.n_gen)
        for u in rps.units:
            xm = x[u.i_m]
            if u.kind == "sg":
                theta[u.pos] = xm[0]
                e[u.pos] = sg_emf(xm, u.p)
            else:
                e[u.pos] = xm[1:3]
                zc = x[u.i_c]
                i_src[2 * u.pos:2 * u.pos + 2] = np.array([zc[2], -zc[3]]) * rps.s_mach[u.pos] / 100.0
        t_rot = rotation_t(theta)
        z_xy = [t_rot[k] @ (rps._z_sys[k]) @ t_rot[k] for k in range(rps.n_gen)]
        e_xy = np.concatenate([t_rot[k] @ e[k] for k in range(rps.n_gen)])
        i_ref, _ = _full_network_currents(y_full, gen_nodes, z_xy, e_xy, i_src)
        i_ref_dq = np.stack([t_rot[k] @ i_ref[2 * k:2 * k + 2] * 100.0 / rps.s_mach[k] for k in range(rps.n_gen)])
        np.testing.assert_allclose(i_t, i_ref_dq, rtol=1e-9, atol=1e-11)
    rps.set_events(())


@pytest.mark.parametrize("model, dt", [("one-axis", None), ("subtransient", 0.001)])
def test_rk4_matches_radau_on_a_2_s_fault_case(model, dt):
    # 0.1 s fault on L3-1 (mid-line, 0.02 pu resistance) at the paper's slip S = 0.1, the same
    # right-hand side integrated by Radau at rtol 1e-10 (restarted at the switching times).
    # The one-axis SGs at the default step (2 ms); the subtransient SGs (the default model) at
    # 1 ms: at 2 ms their damper dynamics give max |RK4 - Radau| = 1.003e-4 (SG1.delta), just
    # above this test's 1e-4.
    from envs.case import load_case

    case = load_case("rps")
    for g in ("SG1", "SG2"):
        case = case.replace_generator(g, params={"model": model})
    plant = Plant.from_case(case, slip=0.1)
    ts, xs = _run(plant, 2.0, dt=dt, events=[LineFault("L3-1", resistance=0.02, t_on=0.1, t_clear=0.2)])
    ref = reference_solve(lambda a, b: plant.segment_rhs(a, b), plant.x0, 0.0, 2.0, ts,
                          breakpoints=plant.switching_times, method="Radau", rtol=1e-10, atol=1e-12)
    err = np.max(np.abs(xs - ref))
    assert err < 1e-4, f"max |RK4 - Radau| = {err:.3g}"
    assert np.max(np.abs(ref - plant.x0)) > 1e-2  # the fault really moved the system


def test_rk4_converges_at_fourth_order_on_a_smooth_case(rps):
    # a rotor-angle and EMF kick, no network switching: a smooth trajectory
    x0 = rps.x0.copy()
    x0[rps.layout.index("SG1.delta")] += 0.05
    x0[rps.layout.index("WF.Eq")] += 0.01
    rps.set_events(())
    f = lambda a, b: rps.segment_rhs(a, b)  # noqa: E731
    finals = [integrate(f, x0, 0.0, 0.4, h, save_every=10**9)[1][-1] for h in (0.008, 0.004, 0.002, 0.001)]
    e = [np.max(np.abs(finals[k] - finals[k + 1])) for k in range(3)]
    orders = np.log2(np.array(e[:-1]) / np.array(e[1:]))
    assert np.all(np.abs(orders - 4.0) < 0.5), (e, orders)


@pytest.mark.parametrize("line,slip", [("L3-1", 0.1), ("L1-1", -0.02)])
def test_cleared_mid_line_faults_keep_synchronism(line, slip):
    plant = Plant.from_case("rps", slip=slip)
    ts, xs = _run(plant, 3.0, events=[LineFault(line, t_on=0.1, t_clear=0.2)], save_every=5)
    spread = np.array([plant.angle_spread_deg(x) for x in xs])
    assert spread.max() < 180.0
    assert all(plant.termination_reason(x) is None for x in xs)
    # the fault did disturb the system, and the SG speeds return towards synchronism
    omega = xs[:, [plant.layout.index(f"{g}.omega") for g in plant.sg_names]]
    assert np.max(np.abs(omega - 1.0)) > 1e-3
    assert np.max(np.abs(omega[-1] - omega[-1].mean())) < 1e-3


def test_operating_point_at_a_requested_slip():
    from envs.turbine import aero_power, mppt_power

    plant = Plant.from_case("rps", slip=0.1)
    assert plant.slip0[0] == pytest.approx(0.1, abs=1e-12)
    assert np.max(np.abs(plant.rhs(0.0, plant.x0))) < 1e-8
    u = plant.dfig_units[0]
    w = 1.0 - 0.1
    # the solved wind gives the aerodynamic power that balances Te + friction at this speed,
    # and the electrical output follows the MPPT characteristic
    assert float(aero_power(w, plant.wind_speed0[0], 0.0, u.tp)) == pytest.approx(u.op.tm * w, rel=1e-10)
    assert u.op.ps + u.op.pr == pytest.approx(mppt_power(w, u.tp), rel=1e-10)


def test_step_check_refuses_a_step_outside_the_stability_region(rps):
    lam = rps.eigenvalues()
    fastest = np.max(np.abs(lam))
    with pytest.raises(SimulationError, match="stability region"):
        rps.checked_step(3.5 / fastest)
    assert rps.checked_step() == Plant.DEFAULT_DT


def test_unknown_external_generator_is_named():
    with pytest.raises(UnknownNameError, match="NOPE"):
        Plant.from_case("rps", external=["NOPE"])


def test_wind_drives_the_rotor_through_the_aerodynamic_torque(rps):
    # a wind gust changes only Tm: d omega_r/dt = (Tm(v1) - Tm(v0)) / (2H) at the operating point
    from envs.turbine import aero_torque

    u = rps.dfig_units[0]
    i = rps.layout.index("WF.omega_r")
    v0 = rps.wind_speed0.copy()
    try:
        rps.set_wind_speed(v0 * 1.1)
        d = rps.rhs(0.0, rps.x0)
    finally:
        rps.set_wind_speed(v0)
    w0 = rps.x0[i]
    dtm = float(aero_torque(w0, v0[0] * 1.1, 0.0, u.tp) - aero_torque(w0, v0[0], 0.0, u.tp))
    assert dtm > 0
    assert d[i] == pytest.approx(dtm / (2.0 * u.p.h), rel=1e-9)


def test_mppt_and_pitch_in_the_loop():
    # below rated, a higher wind settles on a faster rotor and more power (MPPT); far above
    # rated the pitch opens and holds the speed near its reference
    plant = Plant.from_case("rps", slip=0.1)
    plant.set_events(())
    i_w, i_b = plant.layout.index("WF.omega_r"), plant.layout.index("WF.beta")
    plant.set_wind_speed(plant.wind_speed0 * 1.05)
    _, xs = integrate(lambda a, b: plant.segment_rhs(a, b), plant.x0, 0.0, 20.0, 0.004, save_every=10**9)
    assert xs[-1, i_w] > plant.x0[i_w] + 0.01
    m = plant.measure(20.0, xs[-1])["WF"]
    assert m["Pref"] > plant.pref0[0]
    assert abs(m["Ps"] - m["Psref"]) < 5e-3  # the RSC tracks Psref = Pref - Pr
    assert abs(m["Vdc"] - 1150.0) < 5.0  # the GSC regulates the DC link
    plant.set_wind_speed(20.0)
    _, xs = integrate(lambda a, b: plant.segment_rhs(a, b), plant.x0, 0.0, 20.0, 0.004, save_every=10**9)
    u = plant.dfig_units[0]
    assert xs[-1, i_b] > 1.0
    assert abs(xs[-1, i_w] - u.pp.omega_ref) < 0.02


def test_measured_powers_equal_the_network_frame_product(rps):
    # P + jQ = V I* with the phasors of the network frame, computed from the solve's XY currents
    rng = np.random.default_rng(11)
    x = rps.x0 + rng.normal(size=rps.x0.size) * 0.02
    m = rps.measure(0.0, x)
    i_t, v_t = rps.network_solution(x)
    for u in rps.units:
        th = x[u.i_m.start] if u.kind == "sg" else 0.0
        t = rotation_t(th)
        vx, vy = t @ v_t[u.pos]
        ix, iy = t @ i_t[u.pos]
        s = complex(vx, vy) * complex(ix, iy).conjugate()
        p, q = ("Pe", "Qe") if u.kind == "sg" else ("Ps", "Qs")
        assert m[u.name][p] == pytest.approx(s.real, abs=1e-12)
        assert m[u.name][q] == pytest.approx(s.imag, abs=1e-12)
        assert m[u.name]["Vt"] == pytest.approx(abs(complex(vx, vy)), abs=1e-12)


def test_unknown_control_name_is_a_case_error():
    from envs.case import load_case
    from envs.errors import CaseError

    case = load_case("rps").replace_generator("WF", control="fuzzy")
    with pytest.raises(CaseError, match="fuzzy"):
        Plant.from_case(case)
    # the same generator is fine when it is driven externally
    assert Plant.from_case(case, external=["WF"]).action_names == ("WF.Vqr", "WF.Vdr")


def test_avr_without_pss_has_no_pss_states_and_stays_at_rest():
    from envs.case import load_case

    case = load_case("rps").replace_generator("SG2", control="avr")
    plant = Plant.from_case(case)
    assert "SG2/pss" not in plant.layout.blocks and "SG1/pss" in plant.layout.blocks
    assert np.max(np.abs(plant.rhs(0.0, plant.x0))) < 1e-8


@pytest.mark.parametrize("bad", [np.nan, 0.0, -3.0, np.inf, [9.0, 9.0]])
def test_set_wind_speed_refuses_a_bad_speed_and_keeps_the_old_one(rps, bad):
    """Non-finite, non-positive or mis-shaped wind speeds raise ValueError; the speed stays."""
    v0 = rps.wind_speed.copy()
    with pytest.raises(ValueError):
        rps.set_wind_speed(bad)
    np.testing.assert_array_equal(rps.wind_speed, v0)


def test_check_action_names_the_non_finite_entry():
    from envs.errors import ActionError
    from envs.system import Plant

    plant = Plant.from_case("rps", external=["WF"])
    a = plant.action0.copy()
    assert plant.check_action(a) is a
    a[1] = np.nan
    with pytest.raises(ActionError, match=r"\['WF.Vdr'\]"):
        plant.check_action(a)


def test_advance_reason_gives_the_termination_reason_of_the_state_reached():
    """advance_reason stops at the first step that terminates and returns termination_reason of
    that state; on a plant at rest the reason is None (and advance returns the same t, x)."""
    from envs.system import Plant

    plant = Plant.from_case("rps")
    t, x, why = plant.advance_reason(plant.x0, 0.0, 0.01, 0.002)
    assert why is None and t == pytest.approx(0.01)
    t2, x2 = plant.advance(plant.x0, 0.0, 0.01, 0.002)
    assert t2 == t and np.array_equal(x2, x)
    x0 = plant.x0.copy()
    x0[plant.layout.index("WF.vdc")] = 2000.0 / 1150.0       # above the 1900 V trip level
    t, x, why = plant.advance_reason(x0, 0.0, 0.01, 0.002)
    assert t == pytest.approx(0.002) and why == plant.termination_reason(x) and "protection trip" in why


def test_a_generator_with_external_control_in_the_case_stays_external_when_others_are_named():
    """A generator whose case control is ``external`` has no built-in control: naming other
    external generators (the DFIG an MPC drives) keeps it external instead of failing."""
    from envs.case import load_case

    case = load_case("rps").replace_generator("SG2", control="external")
    plant = Plant.from_case(case, external=["WF"])
    assert set(plant.external) == {"SG2", "WF"}
    assert Plant.from_case(case).external == ("SG2",)
