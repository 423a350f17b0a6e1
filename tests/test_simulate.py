"""simulate() and the ``torchmpc simulate`` command."""
import json

import numpy as np
import pytest

from envs.faults import LineFault
from envs.simulate import simulate
from trainers.cli import main


def test_simulate_returns_states_measurements_and_a_consistent_summary():
    traj = simulate("rps", events=[LineFault("L3-1", t_on=0.1, t_clear=0.2)], duration=1.0)
    assert traj.x.shape == (traj.t.size, len(traj.state_names))
    assert traj.t[0] == 0.0 and traj.t[-1] == pytest.approx(1.0)
    assert 0.1 in traj.t and 0.2 in traj.t  # steps land on the switching times
    s = traj.summary()
    # the summary is what the arrays say (recomputed here independently)
    vt = np.concatenate([traj.measurements[g]["Vt"] for g in traj.gen_names])
    assert s["min_terminal_voltage_pu"] == pytest.approx(vt.min())
    assert s["max_vdc_v"] == pytest.approx(traj.measurements["WF"]["Vdc"].max())
    d1, d2 = np.degrees(traj.state("SG1.delta")), np.degrees(traj.state("SG2.delta"))
    assert s["max_angle_spread_deg"] == pytest.approx(np.max(np.abs(d1 - d2)))
    assert s["stable"] is True
    # the fault is visible: the terminal voltages dip during it and recover after
    during = (traj.t > 0.1) & (traj.t < 0.2)
    assert traj.measurements["WF"]["Vt"][during].min() < 0.5 * traj.measurements["WF"]["Vt"][0]
    assert abs(traj.measurements["WF"]["Vt"][-1] - traj.measurements["WF"]["Vt"][0]) < 0.05


def test_without_events_the_trajectory_stays_at_the_operating_point():
    traj = simulate("rps", duration=0.5)
    assert np.max(np.abs(traj.x - traj.x[0])) < 1e-9
    # Ps follows its reference at rest
    m = traj.measurements["WF"]
    assert np.max(np.abs(m["Ps"] - m["Psref"])) < 1e-9


def test_cli_writes_summary_and_trajectory(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["simulate", "--case", "rps", "--fault", "L3-1", "--duration", "0.5", "--out", str(out)])
    assert rc == 0
    summ = json.loads((out / "summary.json").read_text())
    for key in ("stable", "max_angle_spread_deg", "min_terminal_voltage_pu", "max_vdc_v"):
        assert key in summ
    data = np.load(out / "trajectory.npz")
    assert data["states"].shape == (data["time"].size, data["state_names"].size)
    assert "WF/Vdc" in data.files and "SG1/omega" in data.files
    assert "stable" in capsys.readouterr().out


@pytest.mark.parametrize("argv,msg", [
    (["--fault", "NOPE"], "unknown line"),
    (["--case", "nope"], "unknown case"),
    (["--dt", "0.05"], "stability region"),
    (["--fault", "L3-1", "--fault-bus", "B3-1"], "not both"),
    (["--slip", "0.5"], "MPPT range"),
])
def test_cli_bad_input_prints_a_message_and_exits_2(argv, msg, capsys):
    assert main(["simulate", "--duration", "0.1", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err


def test_a_wind_profile_is_sampled_and_drives_the_turbine():
    from envs.system import Plant

    plant = Plant.from_case("rps", slip=0.1)
    v0 = float(plant.wind_speed0[0])
    step = lambda t: v0 if t < 1.0 else v0 + 1.0  # noqa: E731
    traj = simulate(plant=plant, duration=3.0, wind=step, wind_dt=0.1, save_every=5)
    assert traj.wind_speed.shape == (traj.t.size, 1)
    assert np.all(traj.wind_speed[traj.t <= 1.0 + 1e-12, 0] == v0)
    assert np.all(traj.wind_speed[traj.t > 1.0 + 1e-9, 0] == v0 + 1.0)
    w = traj.measurements["WF"]["omega_r"]
    assert np.max(np.abs(w[traj.t <= 1.0] - w[0])) < 1e-9  # at rest before the gust
    assert w[-1] > w[0] + 1e-3  # the rotor accelerates after it
    assert np.all(np.diff(traj.t) > 0)


def test_simulate_switches_the_fault_ride_through():
    """``simulate`` steps the plant's one stepper, so the crowbar of a case with FRT fires in a
    bolted fault at the farm's grid terminal (B4) and the PI rides through it; the measurement
    ``crowbar`` records it. The same fault without FRT collapses the DC link."""
    from envs.case import load_case
    from envs.faults import BusFault

    fault = [BusFault("B4", t_on=0.05, t_clear=0.15)]
    traj = simulate(load_case("rps", frt=True), events=fault, duration=0.4, dt=0.002)
    assert traj.completed, traj.meta["stop_reason"]
    on = traj.t[traj.measurements["WF"]["crowbar"] == 1.0]
    assert on.size and on[0] == pytest.approx(0.052, abs=1e-12)
    assert traj.x[-1, traj.state_names.index("WF.cb_on")] == 0.0
    off = simulate("rps", events=fault, duration=0.4, dt=0.002)
    assert not off.completed and "DC-link collapse" in off.meta["stop_reason"]


def test_simulate_restores_the_plants_termination_choice():
    """``simulate`` reports the protection trip instead of acting on it, and leaves a given plant's
    own termination choice as it found it."""
    from envs.system import Plant

    plant = Plant.from_case("rps")
    plant.set_termination(protection=True, synchronism=False)
    simulate(plant=plant, duration=0.02)
    assert plant.termination == (True, False)
