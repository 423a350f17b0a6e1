"""Faults: mid-line faults against an independently built split line, bus-fault limits, the
schedule and the errors."""
import numpy as np
import pytest

from envs.case import load_case
from envs.errors import SingularNetworkError, UnknownNameError
from envs.faults import BusFault, LineFault, network_schedule
from envs.faults import reduce_network
from envs.network import build_ybus, kron_reduce
from envs.powerflow import solve_power_flow


@pytest.fixture(scope="module")
def rps():
    case = load_case("rps")
    return case, solve_power_flow(case)


def loads_from(case, pf, bus_names):
    """Constant-admittance loads by hand for a (possibly modified) case with the voltages of the
    original power flow ``pf``."""
    y = np.zeros(len(bus_names), dtype=complex)
    for ld in case.loads:
        k = bus_names.index(ld.bus)
        y[k] += complex(ld.mw, -ld.mvar) / 100 / abs(pf.V[pf.case.bus_index(ld.bus)]) ** 2
    return y


def split_line_case(case, line, a):
    """The case with ``line`` replaced by two lines joined at a new bus ``M`` (built through the
    case loader: per-unit data of each part, independent of envs.faults)."""
    d = case.to_dict()
    br = case.line(line)
    d["buses"].append({"name": "M", "kv": case.bus(br.from_bus).kv, "type": "PQ"})
    d["branches"] = [b for b in d["branches"] if b["name"] != line] + [
        {"name": "part1", "kind": "line", "from": br.from_bus, "to": "M", "r": br.r * a, "x": br.x * a, "b": br.b * a},
        {"name": "part2", "kind": "line", "from": "M", "to": br.to_bus,
         "r": br.r * (1 - a), "x": br.x * (1 - a), "b": br.b * (1 - a)}]
    return load_case(d)


@pytest.mark.parametrize("line, a", [("L3-1", 0.5), ("L1-1", 0.5), ("L4", 0.3)])
def test_bolted_mid_line_fault_equals_grounded_inserted_bus(rps, line, a):
    case, pf = rps
    sched = network_schedule(case, pf, [LineFault(line, a, 0.0, t_on=0.0, t_clear=0.1)])
    during = sched.at(0.05)
    split = split_line_case(case, line, a)
    Y = build_ybus(split) + np.diag(loads_from(split, pf, list(split.bus_names)))
    m = split.bus_index("M")
    keep = [k for k in range(split.n_bus) if k != m]  # M held at zero voltage: drop it
    Yg = Y[np.ix_(keep, keep)]
    gen = [keep.index(k) for k in split.gen_bus_idx]
    assert np.max(np.abs(during.Y_red - kron_reduce(Yg, gen))) < 1e-9
    # the fault node is at zero voltage and the others are reconstructed consistently
    V = during.reconstruct_voltages(pf.V_gen)
    assert V[during.node_names.index(f"@{line}:{a:g}")] == 0
    assert np.all(np.abs(V[: case.n_bus]) < 1.2)


def test_resistive_mid_line_fault_equals_inserted_bus_with_shunt(rps):
    case, pf = rps
    R = 0.05
    during = network_schedule(case, pf, [LineFault("L3-1", 0.5, R, t_on=0, t_clear=1)]).at(0.5)
    split = split_line_case(case, "L3-1", 0.5)
    Y = build_ybus(split) + np.diag(loads_from(split, pf, list(split.bus_names)))
    m = split.bus_index("M")
    Y[m, m] += 1 / R
    assert np.max(np.abs(during.Y_red - kron_reduce(Y, split.gen_bus_idx))) < 1e-9


def test_fault_changes_the_network_as_physics_says(rps):
    """Bolted fault at B3-1: the farm's only path to the machines runs through B3-1 (T1 - B4 -
    L4 - B3-1), so the reduced network decouples the farm, and its self-admittance is T1 in series
    with L4's near-end charging in parallel with L4 to ground."""
    case, pf = rps
    during = network_schedule(case, pf, [BusFault("B3-1", t_on=0, t_clear=1)]).at(0.5)
    w = case.generator_index("WF")
    others = [i for i in range(case.n_gen) if i != w]
    assert np.max(np.abs(during.Y_red[w, others])) < 1e-12
    assert np.max(np.abs(during.Y_red[others, w])) < 1e-12
    t1, l4 = case.branch("T1"), case.line("L4")
    y_b4 = 0.5j * l4.b + 1 / l4.z
    assert during.Y_red[w, w] == pytest.approx(1 / (t1.z + 1 / y_b4), rel=1e-12)
    # a fault injects current to ground: the faulted network draws more current for the same V
    pre = reduce_network(case, pf)
    assert np.linalg.norm(during.Y_red @ pf.V_gen) > 2 * np.linalg.norm(pre.Y_red @ pf.V_gen)


def test_fault_at_line_ends_equals_bus_fault(rps):
    case, pf = rps
    br = case.line("L3-1")
    for loc, bus in ((0.0, br.from_bus), (1.0, br.to_bus)):
        a = network_schedule(case, pf, [LineFault("L3-1", loc, 0.01, t_on=0, t_clear=1)]).at(0.5)
        b = network_schedule(case, pf, [BusFault(bus, 0.01, t_on=0, t_clear=1)]).at(0.5)
        assert np.max(np.abs(a.Y_red - b.Y_red)) < 1e-12
    # and the split-line construction is continuous at the end: a fault very near the from-bus
    near = network_schedule(case, pf, [LineFault("L3-1", 1e-7, 0.0, t_on=0, t_clear=1)]).at(0.5)
    bus = network_schedule(case, pf, [BusFault(br.from_bus, 0.0, t_on=0, t_clear=1)]).at(0.5)
    assert np.max(np.abs(near.Y_red - bus.Y_red)) < 1e-5 * np.max(np.abs(bus.Y_red))


def test_small_resistance_tends_to_the_bolted_fault(rps):
    case, pf = rps
    bolted = network_schedule(case, pf, [LineFault("L1-1", 0.5, 0.0, t_on=0, t_clear=1)]).at(0.5)
    tiny = network_schedule(case, pf, [LineFault("L1-1", 0.5, 1e-9, t_on=0, t_clear=1)]).at(0.5)
    assert np.max(np.abs(tiny.Y_red - bolted.Y_red)) < 1e-6 * np.max(np.abs(bolted.Y_red))


def test_schedule_intervals_and_clearing(rps):
    case, pf = rps
    ev = LineFault("L3-1", t_on=0.1, t_clear=0.2)
    s = network_schedule(case, pf, [ev])
    assert s.times == (0.1, 0.2)
    assert s.at(0.0) is s.at(0.0999) is s.pre
    assert s.at(0.1) is s.at(0.15) and s.at(0.1) is not s.pre       # right-continuous at t_on
    assert s.at(0.2) is s.pre and s.post is s.pre                     # line back in service
    assert s.next_switch(0.0) == 0.1 and s.next_switch(0.1) == 0.2 and s.next_switch(0.3) == np.inf
    assert np.max(np.abs(s.pre.Y_red - reduce_network(case, pf).Y_red)) < 1e-12
    assert len(s.intervals) == 3


def test_trip_line_opens_it_after_clearing(rps):
    case, pf = rps
    s = network_schedule(case, pf, [LineFault("L3-1", t_on=0.1, t_clear=0.2, trip_line=True)])
    d = case.to_dict()
    d["branches"] = [b for b in d["branches"] if b["name"] != "L3-1"]
    opened = load_case(d)
    Y = build_ybus(opened, load_admittance_from=pf)
    assert np.max(np.abs(s.post.Y_red - kron_reduce(Y, opened.gen_bus_idx))) < 1e-10
    assert np.max(np.abs(s.post.Y_red - s.pre.Y_red)) > 1e-3


def test_overlapping_events(rps):
    case, pf = rps
    e1 = LineFault("L3-1", t_on=0.1, t_clear=0.3)
    e2 = BusFault("B1", 0.02, t_on=0.2, t_clear=0.4)
    s = network_schedule(case, pf, [e1, e2])
    assert s.times == (0.1, 0.2, 0.3, 0.4)
    both = reduce_network(case, pf, faults=[e1, e2])
    assert np.max(np.abs(s.at(0.25).Y_red - both.Y_red)) < 1e-12
    assert np.max(np.abs(s.at(0.35).Y_red - reduce_network(case, pf, faults=[e2]).Y_red)) < 1e-12
    assert s.at(0.5) is s.pre


def test_rps_farm_faults_solve():
    case = load_case("rps-farm", n_dfig=20)
    pf = solve_power_flow(case)
    s = network_schedule(case, pf, [LineFault("L3-1", t_on=0, t_clear=0.1), LineFault("K3", 0.5, 0.0, t_on=0.2, t_clear=0.3)])
    assert s.at(0.05).Y_red.shape == (case.n_gen, case.n_gen)
    assert np.all(np.isfinite(s.at(0.25).Y_red))


def test_fault_errors(rps):
    case, pf = rps
    with pytest.raises(UnknownNameError) as exc:
        network_schedule(case, pf, [LineFault("L9", t_on=0, t_clear=0.1)])
    assert "L3-1" in str(exc.value) and "L4" in str(exc.value)
    with pytest.raises(UnknownNameError, match="B3-1"):
        network_schedule(case, pf, [BusFault("B33", t_on=0, t_clear=0.1)])
    with pytest.raises(UnknownNameError, match="T1"):   # a transformer is not a line
        network_schedule(case, pf, [LineFault("T1", t_on=0, t_clear=0.1)])
    with pytest.raises(ValueError, match="location"):
        LineFault("L3-1", 1.5, t_on=0, t_clear=0.1)
    with pytest.raises(ValueError, match="resistance"):
        LineFault("L3-1", 0.5, -0.1, t_on=0, t_clear=0.1)
    with pytest.raises(ValueError, match="t_clear"):
        BusFault("B1", t_on=0.2, t_clear=0.1)
    with pytest.raises(ValueError, match="location"):
        LineFault("L3-1", float("nan"), t_on=0, t_clear=0.1)
    with pytest.raises(SingularNetworkError, match="G1"):
        network_schedule(case, pf, [BusFault("G1", 0.0, t_on=0, t_clear=0.1)])
    with pytest.raises(TypeError):
        network_schedule(case, pf, ["L3-1"])


def test_reconstructed_voltages_under_fault_equal_full_solve(rps):
    """During a resistive mid-line fault: impose the generator voltages on the split-line network
    (independent construction), solve it whole, compare every node voltage and the currents."""
    from test_network import full_solve_currents

    case, pf = rps
    R = 0.02
    during = network_schedule(case, pf, [LineFault("L3-1", 0.5, R, t_on=0, t_clear=1)]).at(0.5)
    split = split_line_case(case, "L3-1", 0.5)
    Y = build_ybus(split) + np.diag(loads_from(split, pf, list(split.bus_names)))
    m = split.bus_index("M")
    Y[m, m] += 1 / R
    I_full, V_full = full_solve_currents(Y, split.gen_bus_idx, pf.V_gen)
    V = during.reconstruct_voltages(pf.V_gen)
    assert np.max(np.abs(V[: case.n_bus] - V_full[: case.n_bus])) < 1e-10
    assert abs(V[during.node_names.index("@L3-1:0.5")] - V_full[m]) < 1e-10
    assert np.max(np.abs(during.currents(pf.V_gen) - I_full)) < 1e-9
