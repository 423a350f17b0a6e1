"""Fault ride-through of the DFIG (``envs.frt``): the case switches, the energy balances of the
chopper and the crowbar, the converter limits with their anti-windup, the switching on the step
grid, the protection seen in the measurements, and bolted faults ridden through with the PI.

The compiled kernel against its plain-Python form with the fault ride-through in force is in
``tests/test_plant_kernel.py``.
"""
import math

import numpy as np
import pytest

from envs.case import load_case
from envs.errors import CaseError
from envs.faults import BusFault
from envs.frt import FRTParams, chopper_power, crowbar_power, rotor_voltage_max
from envs.system import Plant

ON = {"enabled": True}


def _plant(frt=None, external=None, case="rps"):
    c = load_case(case)
    if frt is not None:
        c = c.replace_generator("WF", frt=frt)
    return Plant.from_case(c, external=external)


# ------------------------------------------------------------------ case switches
def test_the_frt_block_is_read_from_the_case_and_off_by_default():
    """No ``frt`` block: every part off, no FRT states, the measurement list of the plant without
    FRT; ``enabled`` switches all five parts on, each flag one part off."""
    p = _plant()
    u = p.dfig_units[0]
    assert not u.frt.enabled and not u.frt.has_states and u.i_f is None
    assert "crowbar" not in p.measurement_names["WF"]
    q = _plant({"enabled": True, "chopper": False, "r_crowbar": 0.3})
    f = q.dfig_units[0].frt
    assert f.on("crowbar") and not f.on("chopper") and f.on("rotor_voltage_limit") and f.r_crowbar == 0.3
    assert q.layout.size == p.layout.size + 3
    assert q.measurement_names["WF"][-2:] == ("crowbar", "chopper")
    limits_only = _plant({"enabled": True, "crowbar": False, "chopper": False}).dfig_units[0]
    assert not limits_only.frt.has_states and limits_only.i_f is None and limits_only.frt.on("gsc_current_limit")


@pytest.mark.parametrize("block, msg", [
    ({"crowbarr": True}, "unknown FRTParams field 'crowbarr'"),
    ({"enabled": 1}, "frt.enabled: expected true or false, got 1"),
    ({"r_crowbar": -0.1}, "FRTParams.r_crowbar must be a finite number > 0"),
    ({"vdc_chopper_off": 1.2}, "vdc_chopper_off (1.2) must be below vdc_chopper_on (1.1)"),
    ({"vdc_nom": 1000.0}, "not a case parameter (set by the converter block's vdc_nom)"),
])
def test_bad_frt_blocks_are_rejected_with_a_case_error(block, msg):
    with pytest.raises(CaseError) as exc:
        _plant(block)
    assert msg in str(exc.value)


def test_load_case_switches_the_frt_of_every_dfig():
    """``load_case(name, frt=...)``: True puts every part in force, a block is merged over the
    case's own; anything else is a CaseError saying what was expected."""
    assert Plant.from_case(load_case("rps", frt=True)).dfig_units[0].frt.has_states
    f = Plant.from_case(load_case("rps", frt={"enabled": True, "chopper": False})).dfig_units[0].frt
    assert f.on("crowbar") and not f.on("chopper")
    assert not Plant.from_case(load_case("rps", frt=False)).dfig_units[0].frt.enabled
    with pytest.raises(CaseError, match="frt: expected true, false or an object"):
        load_case("rps", frt="yes")
    with pytest.raises(CaseError, match="unknown FRTParams field 'crowbarr'"):
        load_case("rps", frt={"crowbarr": True})


def test_a_switched_off_frt_is_the_plant_without_it():
    """``enabled: false`` with every other field changed gives the same state, rhs and advance,
    to the bit, as the case without the block, through a fault."""
    off = {"enabled": False, "r_crowbar": 0.5, "i_rotor_max": 0.1, "i_gsc_max": 0.01, "p_chopper": 2.0,
           "vdc_chopper_on": 0.9, "vdc_chopper_off": 0.8, "turns_ratio": 10.0}
    runs = []
    for frt in (None, off):
        p = _plant(frt)
        p.set_events([BusFault("B4", t_on=0.01, t_clear=0.03)])
        t, x = p.advance(p.x0, 0.0, 0.04, 0.002)
        runs.append((p.layout.names, p.x0, x, p.rhs(0.02, x), p.measure_flat(0.02, x)))
    for a, b in zip(*runs):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    assert np.abs(runs[0][2] - runs[0][1]).max() > 1e-2    # the fault moved the state


# ------------------------------------------------------------------ energy balances
def test_chopper_energy_balance():
    """The chopper's energy equals what the DC link's state loses beyond its net input:
    ``int P_ch dt = int (Pr - Pc_dc) dt - H_dc (vdc(T)^2 - vdc(0)^2)``, integrated with the link's
    own equations (``converter_derivatives`` with ``p_ch = chopper_power``). Tolerance: the
    integrator's (DOP853, rtol 1e-11, atol 1e-13) global error on energies of ~1e-3 pu s over
    ~200 steps is ~1e-11; 1e-9 leaves a factor 100."""
    from scipy.integrate import solve_ivp

    from envs.converter import ConverterParams, converter_derivatives, gsc_dc_power

    cp, fp = ConverterParams(), FRTParams(enabled=True)
    v_t = np.array([1.0, 0.0])
    pr = 0.8                                   # rotor surplus above the GSC's limit: Vdc rises

    def f(t, s):
        p_ch = float(chopper_power(s[0], fp))
        dz = converter_derivatives(s[:4], v_t, pr, cp, fp, p_ch)
        return np.concatenate([dz, [p_ch, pr - float(gsc_dc_power(s[:4], v_t, cp))]])

    z0 = np.array([1.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    sol = solve_ivp(f, (0.0, 0.05), z0, method="DOP853", rtol=1e-11, atol=1e-13)
    vdc1, e_ch, e_in = sol.y[0, -1], sol.y[4, -1], sol.y[5, -1]
    d_stored = cp.h_dc * (vdc1 ** 2 - z0[0] ** 2)
    assert e_ch > 1e-3                          # the resistor took energy
    assert abs(e_ch - (e_in - d_stored)) < 1e-9
    assert abs(float(chopper_power(1.0, fp)) - fp.p_chopper) == 0.0


def test_crowbar_power_balance_at_steady_slip():
    """With the crowbar conducting (``v_r = -R_cb i_r``) at a held slip against a stiff terminal,
    the machine settles as a cage machine; then the crowbar's power ``R_cb |i_r|^2`` is the slip
    power the rotor's resistances take: ``R_cb |i_r|^2 + Rr |i_r|^2 = -S Te`` (the rotor-circuit
    energy balance with ``dE'/dt = 0``, ``envs/components.md`` 9.3). Settled by exact linear
    algebra (the E' equations are linear at fixed speed), so the balance holds to rounding."""
    from envs.dfig import DFIGParams, dfig_derivatives, dfig_electrical_torque, dfig_rotor_current
    from envs.frt import crowbar_voltage_s

    dp, fp = DFIGParams(), FRTParams(enabled=True)
    v = np.array([1.0, 0.0])
    zinv = np.linalg.inv(np.array([[dp.rs, dp.xp], [-dp.xp, dp.rs]]))
    for w in (1.1, 0.9):
        def g(e):                                   # dE'/dt at the stiff terminal with the crowbar on
            x = np.array([w, *e])
            i_t = zinv @ (e - v)
            ir = dfig_rotor_current(x, i_t, dp)
            u = np.array(crowbar_voltage_s(ir[0], ir[1], fp.packed))
            return dfig_derivatives(x, i_t, u, 0.0, dp)[1:]
        b = g(np.zeros(2))
        jac = np.column_stack([g(np.eye(2)[k]) - b for k in range(2)])
        e = np.linalg.solve(jac, -b)
        assert np.abs(g(e)).max() < 1e-10
        x, i_t = np.array([w, *e]), zinv @ (e - v)
        ir = dfig_rotor_current(x, i_t, dp)
        p_cb = float(crowbar_power(ir, fp))
        slip_power = -(1.0 - w) * float(dfig_electrical_torque(x, i_t))
        assert p_cb > 1e-3
        assert abs(p_cb + dp.rr * float(ir @ ir) - slip_power) < 1e-10


# ------------------------------------------------------------------ limits and anti-windup
def _pi_point():
    from envs.dfig import DFIGParams, dfig_initialise
    from envs.rsc_pi import RSCPIParams, rsc_pi_initialise

    dp, rp = DFIGParams(), RSCPIParams()
    op = dfig_initialise([1.0, 0.0], 0.8, 0.0, 1.1, dp)
    return dp, rp, op, rsc_pi_initialise(op, dp, rp)


def test_rotor_current_reference_limit_and_conditional_integration():
    """A wound-up outer integrator (reference far above ``i_rotor_max``) with a positive error:
    with the limit, the output no longer depends on the windup and the integrator holds; without
    it, both move."""
    from envs.rsc_pi import rsc_pi_evaluate

    dp, rp, op, ini = _pi_point()
    fp = FRTParams(enabled=True, rotor_voltage_limit=False)
    out = {}
    for name, frt in (("lim", fp), ("free", None)):
        res = []
        for wind in (50.0, 100.0):
            w = ini.w.copy()
            w[0] = wind                              # xi_p: Ki_o xi_p >> i_rotor_max
            res.append(rsc_pi_evaluate(w, op.x, op.i_t, op.v_t, ini.p_ref + 0.1, None, dp, rp, 1.0, frt))
        out[name] = res
    (u1, dw1), (u2, dw2) = out["lim"]
    assert np.array_equal(u1, u2) and dw1[0] == 0.0 and dw2[0] == 0.0
    (f1, fw1), (f2, fw2) = out["free"]
    assert not np.allclose(f1, f2) and fw1[0] > 0.0


def test_rotor_voltage_limit_of_the_pi_follows_vdc():
    """The PI's rotor voltage stays within ``k_vr vdc`` (binding at a wound-up inner integrator),
    the inner integrator pushing outwards holds; without the limit the voltage exceeds it."""
    from envs.rsc_pi import rsc_pi_evaluate

    dp, rp, op, ini = _pi_point()
    fp = FRTParams(enabled=True)
    w = ini.w.copy()
    w[3] += 30.0                                     # xi_ip wound up
    for vdc in (1.0, 0.5):
        u, dw = rsc_pi_evaluate(w, op.x, op.i_t, op.v_t, ini.p_ref, None, dp, rp, vdc, fp)
        assert math.hypot(*u) == pytest.approx(float(rotor_voltage_max(vdc, fp)), rel=1e-14)
        u_free, _ = rsc_pi_evaluate(w, op.x, op.i_t, op.v_t, ini.p_ref, None, dp, rp, vdc, None)
        assert math.hypot(*u_free) > 1.5 * float(rotor_voltage_max(vdc, fp))
    assert fp.k_vr == pytest.approx(0.48, abs=0.005)


def test_gsc_current_limit_and_dc_pi_anti_windup():
    """A wound-up DC-voltage integrator with Vdc above its reference: the GSC current reference
    ``i_g + T_g di_g/dt`` has magnitude ``i_gsc_max`` and the integrator holds; without the limit
    it exceeds it and integrates."""
    from envs.converter import ConverterParams, converter_derivatives

    cp, fp = ConverterParams(), FRTParams(enabled=True)
    z = np.array([1.05, 5.0 / cp.ki, 0.1, 0.0])
    v_t = np.array([0.9, 0.1])
    for frt, bound in ((fp, True), (None, False)):
        dz = converter_derivatives(z, v_t, 0.2, cp, frt)
        i_ref = z[2:] + cp.t_current * dz[2:]
        if bound:
            assert np.hypot(*i_ref) == pytest.approx(fp.i_gsc_max, rel=1e-12) and dz[1] == 0.0
        else:
            assert np.hypot(*i_ref) > 2 * fp.i_gsc_max and dz[1] > 0.0


def test_an_external_rotor_voltage_is_limited_by_vdc_in_the_plant():
    """An MPC action at its box corner (0.5, 0.5 pu) is scaled onto ``|u| = k_vr vdc``: the plant's
    rhs equals that of the scaled action; without the limit it does not."""
    p = _plant(ON, external=["WF"])
    u = p.dfig_units[0]
    x = p.x0.copy()
    x[u.i_c.start] = 0.8                             # a sagging DC link: a tighter limit
    a = np.array([0.5, 0.5])
    a_lim = a * (u.frt.k_vr * 0.8) / np.hypot(*a)
    np.testing.assert_allclose(p.rhs(0.0, x, a), p.rhs(0.0, x, a_lim), rtol=0, atol=1e-13)
    free = _plant({"enabled": True, "rotor_voltage_limit": False}, external=["WF"])
    assert np.abs(free.rhs(0.0, x, a) - free.rhs(0.0, x, a_lim)).max() > 1e-3


# ------------------------------------------------------------------ switching and faults
def _fault_run(frt, bus, t_end, dt=0.002, external=None, action=None, t_on=0.05, t_clear=0.15):
    """Step by step through a bolted fault: per step ``(t, x, meas, reason)``."""
    p = _plant(frt, external=external)
    p.set_events([BusFault(bus, t_on=t_on, t_clear=t_clear)])
    x, t, rows = p.x0.copy(), 0.0, []
    while t < t_end - 1e-9:
        t, x = p.advance(x, t, t + dt, dt, action)
        r = p.termination_reason(x)
        rows.append((t, x, p.measure(t, x, action)["WF"], r))
        if r:
            break
    return p, rows


def test_the_crowbar_fires_in_a_fault_on_the_step_grid_and_is_measured():
    """A bolted fault at the farm's grid terminal (B4): the crowbar fires at the first step of the
    fault (rotor over-current), conducts at least its hold time, counted in whole steps, and
    the measurement ``crowbar`` says so; the PI survives the fault, which without FRT collapses
    the DC link."""
    dt = 0.002
    p, rows = _fault_run(ON, "B4", 0.3, dt)
    u = p.dfig_units[0]
    assert rows[-1][3] is None
    on = [(t, x[u.i_f.start + 1]) for t, x, m, r in rows if m["crowbar"] == 1.0]
    assert on and on[0][0] == pytest.approx(0.05 + dt, abs=1e-12)   # decided at the first faulted step
    times = [x[u.i_f.start + 1] for _, x, _, _ in rows]
    assert max(times) >= u.frt.t_crowbar_hold
    for tc in times:                                  # conduction counted in whole steps
        assert abs(tc / dt - round(tc / dt)) < 1e-9
    assert all(m["crowbar"] == x[u.i_f.start] for _, x, m, _ in rows)
    _, off = _fault_run(None, "B4", 0.3, dt)
    assert off[-1][3] is not None and "DC-link collapse" in off[-1][3]


@pytest.mark.parametrize("bus", ["B4", "B3-1"])
def test_a_bolted_fault_cleared_at_0_1_s_is_ridden_through_with_the_pi(bus):
    """A bolted three-phase fault at the farm's grid terminal (B4: T1's HV side; the LV terminal
    itself cannot be bolted in the reduced network) or at B3-1, cleared after 0.1 s: the PI with
    FRT rides through 1.5 s; Vdc stays inside the protection band, below the crowbar's DC
    trigger (1.2 pu) and above 0.8 pu, and the turbine returns to its pre-fault power."""
    p, rows = _fault_run(ON, bus, 1.5)
    assert rows[-1][3] is None and rows[-1][0] == pytest.approx(1.5)
    vdc = np.array([m["Vdc"] for _, _, m, _ in rows]) / p.dfig_units[0].cp.vdc_nom
    assert 0.8 < vdc.min() and vdc.max() < p.dfig_units[0].frt.vdc_crowbar_on
    ps0 = p.measure(0.0, p.x0)["WF"]["Ps"]
    assert rows[-1][2]["Ps"] == pytest.approx(ps0, rel=0.02)


def test_reactive_current_support_during_a_dip():
    """A 0.05-ohm fault at B3-1 (farm terminal about 0.65 pu): with ``reactive_support`` the PI
    delivers a reactive stator current of the size ``K (v_dip - |V|)`` asks (within a factor 2:
    the design assumes a stiff terminal) and holds its reactive-power integrator, and the terminal
    voltage is higher; without it the reactive current stays near zero (unity power factor)."""
    out = {}
    for q in (False, True):
        p = _plant({"enabled": True, "reactive_support": q})
        u = p.dfig_units[0]
        p.set_events([BusFault("B3-1", resistance=0.05, t_on=0.05, t_clear=0.25)])
        x, t, rows = p.x0.copy(), 0.0, []
        while t < 0.2 - 1e-9:
            t, x = p.advance(x, t, t + 0.002, 0.002)
            m = p.measure(t, x)["WF"]
            rows.append((t, m["Vt"], m["Qs"] / m["Vt"], x[u.i_r.start + 1], m["crowbar"]))
        r = np.array(rows)
        out[q] = r[(r[:, 0] > 0.15)]                  # the last 50 ms of the dip
        assert r[:, 4].max() == 0.0                   # the limits and the PI, not the crowbar
    k, v_dip = FRTParams().k_reactive, FRTParams().v_dip
    on, off = out[True], out[False]
    asked = k * (v_dip - on[:, 1])
    assert np.all(asked > 0.1)
    assert np.all((0.5 * asked < on[:, 2]) & (on[:, 2] < 2.0 * asked))
    assert np.all(np.abs(off[:, 2]) < 0.1 * k * (v_dip - off[:, 1]))
    assert np.ptp(on[:, 3]) == 0.0 and np.ptp(off[:, 3]) > 0.0   # xi_q held in the dip only with support
    assert on[:, 1].min() > off[:, 1].max()
