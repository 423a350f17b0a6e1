"""Batched scenarios (``envs.plant_batch``): B scenarios of one case in one compiled call give
each scenario's sequential result; a scenario that stops drops out without stopping the others;
the fault study's and the CCT's batched built-in runs equal their sequential ones."""
from __future__ import annotations

import numpy as np
import pytest

from envs.faults import BusFault, LineFault
from envs.plant_batch import PlantBatch, simulate_batch
from envs.plant_kernel import OK, TERMINATED
from envs.simulate import simulate
from envs.system import Plant

# rps at slip 0.1: two line faults that ride through, a bolted bus fault held 0.25 s whose DC link
# collapses (the run stops early, t ~ 0.23 s), and one at another operating point (slip -0.02)
EVENTS = ([LineFault("L3-1", 0.5, 0.02, t_on=0.05, t_clear=0.15)],
          [LineFault("L1-1", 0.5, 0.0, t_on=0.1, t_clear=0.17)],
          [BusFault("B3-1", 0.0, t_on=0.0, t_clear=0.25)])
SLIPS = (0.1, 0.1, 0.1, -0.02)
DURATION = 0.4


@pytest.fixture(scope="module")
def bases():
    return {s: Plant.from_case("rps", slip=s) for s in (0.1, -0.02)}


def _scenarios(bases):
    evs = list(EVENTS) + [EVENTS[0]]
    return [bases[s].with_events(e) for e, s in zip(evs, SLIPS)], evs


def _assert_same(seq, bat):
    assert bat.t.shape == seq.t.shape
    np.testing.assert_allclose(bat.t, seq.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(bat.x, seq.x, rtol=1e-12, atol=1e-12)
    for g, d in seq.measurements.items():
        for n, v in d.items():
            np.testing.assert_allclose(bat.measurements[g][n], v, rtol=1e-12, atol=1e-12, err_msg=f"{g}.{n}")
    assert bat.completed == seq.completed
    assert bat.meta == seq.meta
    assert bat.summary() == seq.summary()


def test_simulate_batch_equals_sequential_runs(bases):
    """Each scenario of the batch (other events, another slip, one that stops early) gives the
    trajectory, measurements and summary that ``simulate`` gives it alone."""
    plants, evs = _scenarios(bases)
    out = simulate_batch(plants, DURATION, save_every=2, stop_on_instability=True)
    stopped = 0
    for e, s, bat in zip(evs, SLIPS, out):
        seq = simulate("rps", events=e, duration=DURATION, slip=s, save_every=2, stop_on_instability=True)
        _assert_same(seq, bat)
        stopped += not seq.completed
    assert stopped == 1     # the collapsing scenario stopped; the ones after it in the batch went on


def test_plant_batch_advance_equals_plant_advance(bases):
    """``PlantBatch.advance`` over a control interval with a switching time inside equals
    ``Plant.advance_reason`` of each plant; an inactive scenario is not stepped; a scenario that
    terminates is masked and reports TERMINATED with its time."""
    plants, _ = _scenarios(bases)
    for p in plants:
        p.set_termination(protection=False, synchronism=True)
    batch = PlantBatch(plants, protection=False, synchronism=True)
    x = np.array([p.x0 for p in plants])
    x[1] += 1e-4                       # another start: the rows are not interchangeable
    start = x.copy()
    batch.active[3] = False
    batch.advance(x, 0.0, 0.12, 0.002)
    for b in range(3):
        t, ref, _ = plants[b].advance_reason(start[b], 0.0, 0.12, 0.002)
        np.testing.assert_allclose(x[b], ref, rtol=1e-12, atol=1e-12)
        assert batch.t[b] == t and batch.status[b] == OK
    np.testing.assert_array_equal(x[3], start[3])
    # the bolted bus fault collapses the DC link before 0.4 s: masked, the others go on
    batch.active[3] = True
    mid = x.copy()
    batch.advance(x, 0.12, 0.4, 0.002)
    assert batch.status[2] == TERMINATED and not batch.active[2] and batch.t[2] < 0.4
    t2, ref2, reason = plants[2].advance_reason(mid[2], 0.12, 0.4, 0.002)
    assert reason is not None and t2 == batch.t[2]
    np.testing.assert_allclose(x[2], ref2, rtol=1e-12, atol=1e-12)
    for b in (0, 1):
        np.testing.assert_allclose(x[b], plants[b].advance_reason(mid[b], 0.12, 0.4, 0.002)[1], rtol=1e-12, atol=1e-12)
    frozen = x[2].copy()
    batch.advance(x, 0.4, 0.45, 0.002)
    np.testing.assert_array_equal(x[2], frozen)


def test_plant_batch_rejects_bad_input(bases):
    cps = Plant.from_case("cps")
    with pytest.raises(ValueError, match="one case"):
        PlantBatch([bases[0.1], cps])
    with pytest.raises(ValueError, match="at least one plant"):
        PlantBatch([])
    batch = PlantBatch([bases[0.1]])
    with pytest.raises(ValueError, match="shape"):
        batch.advance(np.zeros((2, bases[0.1].layout.size)), 0.0, 0.01, 0.002)
    with pytest.raises(TypeError, match="protection"):
        PlantBatch([bases[0.1]], protection=1)


def test_run_builtin_batch_equals_run_controlled(bases):
    """The fault study's batched PI runs equal ``run_controlled``'s, one after another; a
    controller that is not the case's built-in control is refused."""
    from trainers.studies.fault_run import run_builtin_batch, run_controlled

    runs = [(EVENTS[0], 0.1), (EVENTS[1], -0.02)]
    out = run_builtin_batch("rps", "pi", runs, 0.25, plants=dict(bases), frt=False)   # the bases have no FRT
    for (ev, s), bat in zip(runs, out):
        _assert_same(run_controlled("rps", "pi", ev, 0.25, slip=s, frt=False), bat)
    out = run_builtin_batch("rps", "pi", runs[:1], 0.25)
    _assert_same(run_controlled("rps", "pi", runs[0][0], 0.25, slip=runs[0][1]), out[0])
    assert out[0].meta["frt"] is True
    with pytest.raises(ValueError, match="built-in control"):
        run_builtin_batch("rps", "avr-pss", runs, 0.25)


@pytest.mark.slow
def test_fault_study_batch_equals_sequential(tmp_path):
    """``FaultConfig(batch=True)`` (the PI runs in one batch) gives the metrics of ``batch=False``."""
    from trainers.studies.fault import FaultConfig, run_fault

    kw = dict(scenarios=(("L3-1", 0.1), ("L1-1", -0.02)), resistances=(0.05, 0.0), duration=0.3, t_on=0.05,
              fault_duration=0.1, controllers=("pi",))
    ms = [run_fault(FaultConfig(batch=b, **kw), tmp_path / str(b)) for b in (False, True)]
    for a, b in zip(*(m["runs"] for m in ms)):
        for k, v in a.items():
            if k == "wall_s":
                continue
            if isinstance(v, float):
                assert b[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
            else:
                assert b[k] == v, k
    assert len(ms[1]["runs"]) == 4 and not ms[1]["failed"]


def test_cct_batch_equals_sequential():
    """The CCT bisection of the built-in control through the batched plant (``batch=True``)
    visits the same clearing times with the same verdicts and finds the same CCT."""
    from trainers.studies.cct import CCTConfig, critical_clearing_time

    cfg = dict(runs=(("rps", "pi"),), lower=0.05, upper=0.6, tol=0.05, post_fault_window=0.3,
               sensitivity_sg3_mw=None)
    seq = critical_clearing_time("rps", "pi", CCTConfig(batch=False, **cfg))
    bat = critical_clearing_time("rps", "pi", CCTConfig(batch=True, **cfg))
    for k in ("cct_s", "first_unstable_s", "status", "limiting_mechanism", "n_evaluations"):
        assert bat[k] == seq[k], k
    for a, b in zip(seq["evaluations"], bat["evaluations"]):
        assert (a["t_clear_s"], a["stable"], a["reason"]) == (b["t_clear_s"], b["stable"], b["reason"])
        assert b["max_angle_spread_deg"] == pytest.approx(a["max_angle_spread_deg"], rel=1e-9, abs=1e-12)


def test_bench_batch_section_prints_the_ratio_beside_the_target(capsys):
    import re

    from trainers.benchmarks import TARGETS
    from trainers.cli import main

    assert main(["bench", "--quick", "--only", "batch"]) == 0
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and not line.startswith("| figure ")]
    seq, bat, split = rows
    assert seq[0] == "4 scenarios one after another (run_controlled)"
    ratio = float(re.search(r": (\d+\.\d)x$", bat[1]).group(1))
    assert ratio > 0 and bat[2] == f">= {TARGETS['batch32_speedup']:g}x the sequential throughput"
    assert bat[3].startswith("met" if ratio >= TARGETS["batch32_speedup"] else "not met")
    assert re.search(r"compiled stepping \d+%", split[1])


def test_plant_batch_per_scenario_actions_and_wind():
    """Each scenario is stepped with its own row of ``actions`` and ``wind`` (an external DFIG
    driven differently in each): equal to ``Plant.advance_reason`` with that action and wind."""
    base = Plant.from_case("rps", external=["WF"])
    plants = [base.with_events(EVENTS[0]) for _ in range(3)]
    batch = PlantBatch(plants)
    acts = base.action0 * np.array([[1.0], [1.02], [0.97]])
    batch.actions[:] = acts
    batch.wind[2] *= 1.05
    plants[2].set_wind_speed(batch.wind[2])
    x = np.array([p.x0 for p in plants])
    batch.advance(x, 0.0, 0.1, 0.002)
    for b, p in enumerate(plants):
        np.testing.assert_allclose(x[b], p.advance_reason(p.x0, 0.0, 0.1, 0.002, acts[b])[1], rtol=1e-12, atol=1e-12)
    assert not np.allclose(x[0], x[1]) and not np.allclose(x[0], x[2])
