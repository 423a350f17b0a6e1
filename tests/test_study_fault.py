"""The fault study (trainers/studies/fault.py): metrics, figures, the protection switch."""
import json

import numpy as np
import pytest

from envs.faults import LineFault
from envs.simulate import Trajectory, simulate
from trainers.studies import fault as F
from trainers.studies import fault_run as FR


def _synthetic_traj(eq, ed, vt, vdc, v=None, i=None):
    # v, i: complex terminal voltage and current (Vq + j Vd, Iq + j Id); P, Q from them by Eq. 3
    n = eq.size
    x = np.stack([np.ones(n), eq, ed], axis=1)
    v = np.ones(n, complex) if v is None else v
    i = np.ones(n, complex) if i is None else i
    p, q = v.real * i.real + v.imag * i.imag, v.real * i.imag - v.imag * i.real
    return Trajectory(t=np.linspace(0, 1, n), x=x, state_names=("WF.omega_r", "WF.Eq", "WF.Ed"),
                      gen_names=("WF",), gen_kinds=("dfig",),
                      measurements={"WF": {"Vt": vt, "Vdc": vdc, "Ps": p, "Qs": q, "Iq": i.real, "Id": i.imag}},
                      wind_speed=np.zeros((n, 1)), switching_times=(), completed=True,
                      meta={"vdc_trip_v": 1900.0, "stop_reason": None})


def test_metrics_against_closed_form():
    # E' moves on a circle of radius 0.1 around (1, 0.2) starting at its right-most point:
    # |E'(t) - E'(0)| peaks at the diameter 0.2; |E'| ranges over |c| -/+ 0.1 exactly (circle about c)
    th = np.linspace(0, 2 * np.pi, 2001)
    c = np.array([1.0, 0.2])
    eq, ed = c[0] + 0.1 * np.cos(th), c[1] + 0.1 * np.sin(th)
    vt = 1.0 - 0.5 * np.sin(th) ** 2
    vdc = 1150 + 800 * np.sin(th / 2)  # peaks at 1950 V at th = pi
    m = F.fault_metrics(_synthetic_traj(eq, ed, vt, vdc))
    assert m["eprime_excursion_pu"] == pytest.approx(0.2, abs=1e-9)
    mag0 = np.hypot(1.1, 0.2)
    assert m["eprime_magnitude_excursion_pu"] == pytest.approx(mag0 - (np.hypot(*c) - 0.1), abs=1e-6)
    assert m["min_terminal_voltage_pu"] == pytest.approx(0.5, abs=1e-6)
    assert m["peak_vdc_v"] == pytest.approx(1950.0, abs=1e-3)
    # first crossing of 1900 V: 800 sin(th/2) = 750
    assert m["protection_trip_time_s"] == pytest.approx(2 * np.arcsin(750 / 800) / (2 * np.pi), abs=1e-3)


def test_voltage_frame_excursion_ignores_a_common_rotation():
    # the whole system drifts: E', V_T and I rotate together by up to 2 rad; the fixed-frame excursion
    # sees a chord of the circle, the V_T-frame one sees nothing. Then E' alone turns by 0.3 rad
    # relative to V_T: the V_T-frame excursion is the chord 2 |E'| sin(0.15).
    n = 501
    phi = np.linspace(0.0, 2.0, n)
    e0, v, i = 1.1 * np.exp(0.2j), 1.0 * np.exp(1j * phi), 0.8 * np.exp(1j * (phi - 0.4))
    e = e0 * np.exp(1j * phi)
    m = F.fault_metrics(_synthetic_traj(e.real, e.imag, np.abs(v), np.full(n, 1150.0), v=v, i=i))
    assert m["eprime_excursion_pu"] == pytest.approx(2 * 1.1 * np.sin(1.0), rel=1e-9)
    assert m["eprime_vt_frame_excursion_pu"] == pytest.approx(0.0, abs=1e-12)
    assert m["eprime_magnitude_excursion_pu"] == pytest.approx(0.0, abs=1e-12)
    e = e0 * np.exp(1j * (phi + np.linspace(0.0, 0.3, n)))
    m = F.fault_metrics(_synthetic_traj(e.real, e.imag, np.abs(v), np.full(n, 1150.0), v=v, i=i))
    assert m["eprime_vt_frame_excursion_pu"] == pytest.approx(2 * 1.1 * np.sin(0.15), rel=1e-9)
    # Eq. 3 inverted gives back the terminal voltage
    from trainers.studies.fault_report import terminal_voltage_from_power

    p, q = v.real * i.real + v.imag * i.imag, v.real * i.imag - v.imag * i.real
    np.testing.assert_allclose(terminal_voltage_from_power(p, q, i.real, i.imag), v, rtol=1e-12)


def test_quick_fault_run_writes_documented_metrics_and_figures(tmp_path):
    cfg = F.FaultConfig(scenarios=(("L3-1", 0.1),), resistances=(0.1, 0.02), duration=0.5, controllers=("pi",))
    m = F.run_fault(cfg, tmp_path)
    disk = json.loads((tmp_path / "metrics.json").read_text())
    keys = {"min_terminal_voltage_pu", "eprime_excursion_pu", "eprime_magnitude_excursion_pu", "peak_vdc_v",
            "protection_trip_time_s", "controller", "resistance_pu", "scenario", "completed"}
    assert len(disk["runs"]) == 2 and all(keys <= set(r) for r in disk["runs"])
    assert set(disk["table"]["L3-1_S+0.10"]["pi"]) == {"0.1", "0.02"}
    for name in disk["figures"]:
        size = (tmp_path / name).stat().st_size
        assert 0 < size < 150_000
    assert len(disk["figures"]) == 3 and "fault_L3-1_S+0.10_zoom.png" in disk["figures"]
    # physics: a lower fault resistance is a more severe fault (deeper dip, larger E' excursion)
    hi, lo = (disk["table"]["L3-1_S+0.10"]["pi"][k] for k in ("0.1", "0.02"))
    assert lo["min_terminal_voltage_pu"] < hi["min_terminal_voltage_pu"] < 1.0
    assert lo["eprime_excursion_pu"] > hi["eprime_excursion_pu"] > 0
    assert lo["eprime_vt_frame_excursion_pu"] > hi["eprime_vt_frame_excursion_pu"] > 0
    # independent: the same fault on the plant with its FRT in force (the study's default), stepped
    # by Plant.advance one plant step at a time, gives the same minimum farm voltage
    from envs.case import load_case
    from envs.system import Plant

    assert disk["config"]["frt"] is True and all(r["frt"] is True for r in disk["runs"])
    ev = LineFault("L3-1", 0.5, 0.02, t_on=cfg.t_on, t_clear=cfg.t_on + cfg.fault_duration)
    p = Plant.from_case(load_case("rps", frt=True), slip=0.1)
    p.set_events([ev])
    h = p.checked_step(None)
    x, t, vt = p.x0.copy(), 0.0, [p.measure(0.0, p.x0)["WF"]["Vt"]]
    for k in range(int(round(cfg.duration / h))):
        t, x = p.advance(x, k * h, (k + 1) * h, h)
        vt.append(p.measure(t, x)["WF"]["Vt"])
    assert lo["min_terminal_voltage_pu"] == pytest.approx(min(vt), rel=1e-12)
    tr = simulate("rps", slip=0.1, duration=0.5, events=[ev])
    # the terminal voltage recovered from the measured stator P, Q, I (Eq. 3) has the measured magnitude
    from trainers.studies.fault_report import terminal_voltage_from_power

    w = tr.measurements["WF"]
    np.testing.assert_allclose(np.abs(terminal_voltage_from_power(w["Ps"], w["Qs"], w["Iq"], w["Id"])), w["Vt"],
                               rtol=1e-9)
    assert m["not_run"] == {}


def test_negligible_fault_changes_nothing(tmp_path):
    # a 1e4 pu (5.3 Mohm) fault draws no current: E' and the voltage stay at their pre-fault values
    cfg = F.FaultConfig(scenarios=(("L1-1", -0.02),), resistances=(1e4,), duration=0.4, controllers=("pi",))
    r = F.run_fault(cfg, tmp_path)["runs"][0]
    assert r["eprime_excursion_pu"] < 1e-4
    tr = simulate("rps", slip=-0.02, duration=0.05)
    assert r["min_terminal_voltage_pu"] == pytest.approx(float(tr.measurements["WF"]["Vt"][0]), abs=1e-4)


def test_protection_switch_ignores_only_the_trip():
    from envs.system import Plant

    plant = Plant.from_case("rps")
    x = plant.x0.copy()
    x[plant.layout.index("WF.vdc")] = 2000.0 / 1150.0  # 2000 V > 1900 V
    assert "protection" in plant.termination_reason(x)
    FR._without_protection(plant, stop_on_instability=True)
    assert plant.termination_reason(x) is None
    x[plant.layout.index("WF.vdc")] = 0.05  # below 10 % of nominal: still outside the model
    assert "DC-link" in plant.termination_reason(x)
    other = Plant.from_case("rps")  # only that instance is changed
    x2 = other.x0.copy()
    x2[other.layout.index("WF.vdc")] = 2000.0 / 1150.0
    assert "protection" in other.termination_reason(x2)


@pytest.mark.parametrize("bad", [dict(resistances=(-0.1,)), dict(controllers=("lqr",)), dict(duration=0.15),
                                 dict(scenarios=(("L3-1", float("nan")),)), dict(t_on=float("nan"))])
def test_bad_config_is_rejected(bad):
    with pytest.raises(ValueError):
        F.FaultConfig(**bad)


def test_unknown_controller_and_wrong_builtin():
    with pytest.raises(ValueError, match="unknown controller"):
        F.run_controlled("rps", "lqr", [], 0.1)
    with pytest.raises(ValueError, match="built-in"):
        F.run_controlled("rps", "avr-pss", [], 0.1)


def test_registered_and_runs_from_the_command_line(tmp_path, capsys):
    from trainers import experiments
    from trainers.cli import main
    from trainers.config import load_json

    assert "fault" in experiments.names()
    rc = main(["run", "fault", "--controller", "pi", "--duration", "0.4", "--logdir", str(tmp_path),
               "--set", "resistances=[0.05]", "--set", "scenarios=[[\"L1-1\", -0.02]]"])
    assert rc == 0
    (folder,) = (tmp_path / "fault").iterdir()
    cfg = load_json(F.FaultConfig, folder / "config.json")
    assert cfg.controllers == ("pi",) and cfg.duration == 0.4 and cfg.scenarios == (("L1-1", -0.02),)
    m = json.loads((folder / "metrics.json").read_text())
    assert [r["controller"] for r in m["runs"]] == ["pi"]
    assert list(folder.glob("events.out.tfevents.*"))
    printed = capsys.readouterr().out
    assert str(folder) in printed
    # the study's own table, not the closed-loop run table
    assert F.markdown_table(m) in printed and "| p_rmse |" not in printed


def test_figure_resistance_is_the_most_severe_fault_all_controllers_survive():
    from types import SimpleNamespace as NS

    ok, bad = NS(completed=True), NS(completed=False)
    runs = {0.1: {"pi": ok, "adm": ok}, 0.05: {"pi": ok, "adm": ok}, 0.02: {"pi": ok, "adm": bad}, 0.0: {"pi": ok, "adm": bad}}
    assert F._figure_resistance(F.FaultConfig(), runs) == 0.05
    assert F._figure_resistance(F.FaultConfig(), {0.1: {"pi": bad}, 0.0: {"pi": bad}}) == 0.1
    assert F._figure_resistance(F.FaultConfig(figure_resistance=0.02), runs) == 0.02
    assert F._figure_resistance(F.FaultConfig(), {}) is None


def test_state_regulator_settings_follow_the_documented_rule():
    from trainers.controller_factory import ControllerSettings

    assert F.split_kind("adm-eq38") == ("adm", "eq38") and F.split_kind("bdm") == ("bdm", "tracking")
    st = F.state_regulator_settings("dfig", (0.5, 0.25, 2.0), ControllerSettings(W_u=(0.3, 0.4)), x_indices=(0, 1, 2))
    assert st.W_x == (4.0, 16.0, 0.25) and st.W_y == (0.0, 0.0) and st.W_u == (0.3, 0.4)
    assert st.x_ref_states == (0, 1, 2)
    sg = F.state_regulator_settings("sg", (0.1, 0.2), x_indices=(1, 0), Np=7)
    assert sg.W_y == (0.0, 0.0, 0.0) and sg.Np == 7 and sg.x_ref_states == (1, 0)
    with pytest.raises(ValueError, match="eq38_scales"):
        F.FaultConfig(eq38_scales="tuned")


def test_sg_state_regulator_measures_the_speed_and_respects_the_exciter_limits():
    """The SG Eq. 38 controller: speed-measuring bank, Efd inside the exciter's own limits during a
    bolted fault (without the bounds its first move in this fault is ~66 pu), reference = its rest point."""
    from envs.env import RPSEnv
    from envs.faults import BusFault

    ev = [BusFault("B3-1", t_on=0.0, t_clear=0.05)]
    kw = dict(duration=0.3, control_dt=F.SG_EQ38_CONTROL_DT, external=["SG3"], wind="constant")
    env = RPSEnv("cps", events=ev, **kw)
    obs, _ = env.reset(seed=0)
    clean = RPSEnv("cps", events=[], **kw)       # built and referenced before the fault (as run_controlled)
    obs_clean, _ = clean.reset(seed=0)
    st = F.state_regulator_settings("sg", (0.003, 0.07), x_indices=(1, 0), Np=F.sg_horizon_steps("cps", "SG3", 0.01))
    ad = FR._make_adapter("bdm-eq38", clean, st)
    assert ad.bank_info.y_names == ("Pe", "Qe", "omega") and ad.ctrl.mpc.ns == 2 and ad.ctrl.mpc.bounded
    x_ref = F.capture_state_reference(ad, obs_clean)
    # the filter at rest estimates the plant's pre-fault omega and E'q (one member, the operating point)
    x0 = env.plant.x0
    np.testing.assert_allclose(x_ref, [x0[env.plant.layout.index("SG3.omega")], x0[env.plant.layout.index("SG3.Eq")]],
                               atol=1e-6)
    ep = [u for u in env.plant.sg_units if u.name == "SG3"][0].ep
    efd = []
    done = False
    while not done:
        a = ad.act(obs)
        efd.append(float(a[0]))
        obs, _, term, trunc, _ = env.step(a)
        done = term or trunc
    efd = np.array(efd)
    assert efd.min() >= ep.efd_min - 1e-9 and efd.max() <= ep.efd_max + 1e-9
    assert np.isclose(efd.max(), ep.efd_max) or np.isclose(efd.min(), ep.efd_min)   # the bound is reached


def test_dfig_state_regulator_reference_is_the_controllers_rest_point():
    from envs.env import RPSEnv
    from torchmpc.weighting import slip_prior

    env = RPSEnv("rps", duration=0.05, control_dt=0.001, slip=0.1, external=["WF"], wind="constant")
    obs, _ = env.reset(seed=0)
    st = F.state_regulator_settings("dfig", (0.01, 0.2, 0.2), x_indices=(0, 1, 2))
    ad = FR._make_adapter("adm-eq38", env, st)
    x_ref = F.capture_state_reference(ad, obs)
    kb = ad.ctrl.kalman
    w = 0.95 * slip_prior(ad._ts.clone(), ad.bank.slips, "linear") + 0.05 / ad.bank.n
    np.testing.assert_allclose(x_ref, (w[0, :, None] * kb.x_post[0, :, :3]).sum(0).numpy(), rtol=0, atol=1e-14)
    # close to the plant's pre-fault state (the members' estimates differ from it by model mismatch only)
    x0 = env.plant.x0
    ref = [x0[env.plant.layout.index(f"WF.{n}")] for n in ("omega_r", "Eq", "Ed")]
    np.testing.assert_allclose(x_ref, ref, atol=0.02)


def test_the_zoomed_panels_show_the_window_at_the_scale_of_its_data():
    """``zoom_axes`` limits every panel to the time window and its y range to the data inside it
    (a 3 s run whose fault transient is a few pixels wide on the full axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trainers.studies.fault_report import zoom_axes

    t = np.linspace(0.0, 3.0, 3001)
    y = np.where((t > 0.1) & (t < 0.2), 0.5, 1.0) + 10.0 * (t > 2.0)     # a dip, then a late jump
    fig, axes = plt.subplots(1, 2, sharex=True)
    for ax in axes:
        ax.plot(t, y)
    zoom_axes(axes, (0.05, 0.5))
    for ax in axes:
        assert ax.get_xlim() == pytest.approx((0.05, 0.5))
        lo, hi = ax.get_ylim()
        assert lo == pytest.approx(0.475) and hi == pytest.approx(1.025)     # the late jump is not in view
    with pytest.raises(ValueError, match="t0 < t1"):
        zoom_axes(axes, (0.5, 0.1))
    plt.close(fig)
