"""The reconstruction cases of envs/cases/README.md: ``rps-t1`` (the paper's T1 as printed and the
farm it can carry), ``rps-sg2w`` and ``rps-t1-sg2w`` (SG2 across the L3 corridor from SG1, so the
RPS can lose synchronism after a bolted B3-1 fault, as the paper's Table 3 implies) and ``cps-sg2w``
(the conventional system of that arrangement)."""
import math

import numpy as np
import pytest

from envs.case import TURBINE_MVA, load_case
from envs.faults import BusFault
from envs.powerflow import solve_power_flow
from envs.system import Plant

NEW = ("rps-t1", "rps-sg2w", "rps-t1-sg2w")
T1_PRINTED = ("rps-t1", "rps-t1-sg2w")
SG2_WIND = ("rps-sg2w", "rps-t1-sg2w", "cps-sg2w")
W = 2 * math.pi * 60

# the paper's Appendix A, T1: 230 kV winding R1, L1; 575 V winding R2, L2
R1, L1, R2, L2 = 3.674, 0.292, 6.89e-5, 5.482e-6


@pytest.mark.parametrize("name", NEW)
def test_new_cases_load_with_and_without_frt_and_their_power_flow_converges(name):
    for frt in (False, True):
        case = load_case(name, frt=frt)
        assert case.name == name
        assert case.generator_names == ("SG1", "SG2", "WF")
        pf = solve_power_flow(case)
        assert pf.max_mismatch < 1e-9
        assert np.all((pf.vm > 0.95) & (pf.vm < 1.05))


def test_cps_sg2w_is_cps_with_sg2_on_the_wind_side_and_its_power_flow_converges():
    case, cps = load_case("cps-sg2w"), load_case("cps")
    assert case.generator_names == ("SG1", "SG2", "SG3")
    assert case.generators == cps.generators and case.loads == cps.loads and case.shunts == cps.shunts
    for br in case.branches:
        if br.is_line and br.name != "L2":
            assert br == cps.branch(br.name)
    pf = solve_power_flow(case)
    assert pf.max_mismatch < 1e-9
    assert np.all((pf.vm > 0.95) & (pf.vm < 1.05))


@pytest.mark.parametrize("name", T1_PRINTED)
def test_t1_is_the_printed_transformer(name):
    t1 = load_case(name).branch("T1")
    # referred to 230 kV: 440.7 ohm of leakage reactance, 0.833 pu on 100 MVA
    x_ohm = W * L1 + W * L2 * (230.0 / 0.575) ** 2
    r_ohm = R1 + R2 * (230.0 / 0.575) ** 2
    zb = 230.0**2 / 100.0
    assert x_ohm == pytest.approx(440.75, abs=0.01)
    assert t1.x == pytest.approx(x_ohm / zb, rel=1e-12)
    assert t1.r == pytest.approx(r_ohm / zb, rel=1e-12)
    assert t1.x == pytest.approx(0.8332, abs=1e-4)
    # its rating is the one on which the printed values are round: x1 = 0.025, x2 = 0.075 pu,
    # r = x / 30 per winding, Rm = 500 pu (2.204e6 ohm at 230 kV)
    zb_own = 230.0**2 / t1.mva
    zb_own_lv = 0.575**2 / t1.mva
    assert t1.mva == 12.0
    assert W * L1 / zb_own == pytest.approx(0.025, rel=2e-3)
    assert W * L2 / zb_own_lv == pytest.approx(0.075, rel=2e-3)
    assert R1 / zb_own == pytest.approx(0.025 / 30, rel=2e-3)
    assert R2 / zb_own_lv == pytest.approx(0.075 / 30, rel=2e-3)
    assert 2.204e6 / zb_own == pytest.approx(500.0, rel=2e-4)


@pytest.mark.parametrize("name", T1_PRINTED)
def test_the_farm_is_the_largest_whole_number_of_turbines_t1_can_carry(name):
    case = load_case(name)
    wf, t1 = case.generator("WF"), case.branch("T1")
    assert wf.n_turbines * TURBINE_MVA <= t1.mva < (wf.n_turbines + 1) * TURBINE_MVA
    # the scaled rps would not fit: its T1 carries 700 MVA
    assert load_case("rps").generator("WF").mva > 50 * t1.mva


@pytest.mark.parametrize("name", T1_PRINTED)
def test_t1_power_flow_matches_an_independent_branch_calculation_and_its_rating(name):
    # the farm at its rated power (0.9 pu of its MVA, unity power factor): T1's current from the
    # power-flow voltages and the printed impedance gives the power flow's T1 flow, and T1 is
    # loaded within its 12 MVA
    case = load_case(name).replace_generator("WF", p_pu=0.9)
    pf = solve_power_flow(case)
    t1 = case.branch("T1")
    v_wf, v_b4 = pf.V[case.bus_index("WF")], pf.V[case.bus_index("B4")]
    i = (v_wf - v_b4) / complex(t1.r, t1.x)
    s_from, s_to = pf.flow("T1")
    assert s_from == pytest.approx(v_wf * np.conj(i), abs=1e-12)
    assert s_to == pytest.approx(-v_b4 * np.conj(i), abs=1e-12)
    assert s_from.real * 100 == pytest.approx(0.9 * case.generator("WF").mva, rel=1e-9)
    assert abs(s_from) * 100 <= t1.mva


@pytest.mark.parametrize("name", T1_PRINTED)
def test_lb_is_reduced_by_the_farm_difference_so_the_corridor_carries_what_it_carries_in_rps(name):
    def net_wind_area_load(case):
        lb = next(ld for ld in case.loads if ld.name == "LB")
        return lb.mw - case.generator("WF").p_mw

    assert net_wind_area_load(load_case(name)) == pytest.approx(net_wind_area_load(load_case("rps")), abs=1e-6)


@pytest.mark.parametrize("name", SG2_WIND)
def test_sg2_sits_across_the_l3_corridor_from_sg1(name):
    case, rps = load_case(name), load_case("rps")
    l2 = case.branch("L2")
    assert (l2.from_bus, l2.to_bus) == ("B2", "B3-1")
    # every other line as in rps; rps-t1-sg2w is rps-t1 but for L2
    for br in case.branches:
        if br.is_line and br.name != "L2":
            assert br == rps.branch(br.name)
    if name == "rps-t1-sg2w":
        ref = load_case("rps-t1")
        assert [br for br in case.branches if br.name != "L2"] == [br for br in ref.branches if br.name != "L2"]
    assert l2.r == rps.branch("L2").r and l2.x == rps.branch("L2").x and l2.b == rps.branch("L2").b


@pytest.mark.parametrize("name", NEW + ("cps-sg2w",))
def test_t2_t3_resistance_is_the_printed_ohms_on_the_20_kv_reading(name):
    # R1 = 5.878e-5 ohm on the 230 kV winding, R2 = 4.444e-7 ohm on the LV winding taken as 20 kV
    r_own = 5.878e-5 / (230.0**2 / 900.0) + 4.444e-7 / (20.0**2 / 900.0)
    case = load_case(name)
    for t in ("T2", "T3"):
        br = case.branch(t)
        assert br.mva == 900.0
        assert br.r * br.mva / 100.0 == pytest.approx(r_own, rel=1e-3)
        assert br.x * br.mva / 100.0 == pytest.approx(W * 0.024 / (230.0**2 / 900.0), rel=1e-3)


def _held_fault(name, t_clear, window=3.0):
    """A bolted B3-1 fault on at 0 and cleared at ``t_clear`` with FRT on and the PI, stepped by
    ``Plant.advance_reason`` (the stepping that decides the crowbar and chopper switches);
    returns (the stop reason or None, the largest SG angle spread in degrees)."""
    plant = Plant.from_case(load_case(name, frt=True))
    plant.set_events([BusFault("B3-1", 0.0, t_on=0.0, t_clear=t_clear)])
    h = plant.checked_step(None)
    x, t, reason, spread = plant.x0, 0.0, None, 0.0
    while t < t_clear + window - 1e-9 and reason is None:
        t, x, reason = plant.advance_reason(x, t, t + 0.01, h)
        spread = max(spread, plant.angle_spread_deg(x))
    return reason, spread


def test_a_bolted_b3_1_fault_held_long_loses_synchronism_with_frt_and_pi():
    # rps-sg2w: held 1.2 s (the measured limit of SG1 against SG2 lies below 0.95 s)
    reason, spread = _held_fault("rps-sg2w", 1.2)
    assert spread > 180.0
    assert reason is not None and reason.startswith("loss of synchronism")


def test_in_rps_the_machines_swing_together_and_cannot_lose_synchronism():
    # the same fault in rps (both SGs at the thermal hub): the run completes, the spread stays small
    reason, spread = _held_fault("rps", 1.2)
    assert reason is None
    assert spread < 30.0
