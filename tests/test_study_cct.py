"""The CCT study (trainers/studies/cct.py): the bisection and a reduced plant case."""
import math

import numpy as np
import pytest

from envs.faults import BusFault
from envs.simulate import simulate
from trainers.studies import cct as C


@pytest.mark.parametrize("threshold", [0.6103, 0.05 + 1e-6, 1.4999])
def test_bisection_finds_a_known_threshold_to_1ms(threshold):
    calls = []

    def stable(t):
        calls.append(t)
        return t <= threshold

    r = C.bisect_clearing_time(stable, 0.05, 1.5, tol=1e-3)
    assert r.status == "ok" and r.converged
    assert r.cct_s <= threshold < r.first_unstable_s
    assert r.first_unstable_s - r.cct_s <= 1e-3
    # bisection halves the bracket each call: 2 ends + ceil(log2(1.45 / 1e-3)) midpoints
    assert len(calls) == 2 + math.ceil(math.log2(1.45 / 1e-3))
    assert [e[0] for e in r.evaluations] == calls


def test_bisection_reports_out_of_bracket_and_budget():
    r = C.bisect_clearing_time(lambda t: True, 0.05, 1.5)
    assert r.status == "> bracket" and r.cct_s == 1.5 and r.first_unstable_s is None
    assert r.describe().startswith("> 1.5")
    r = C.bisect_clearing_time(lambda t: (False, "why"), 0.05, 1.5)
    assert r.status == "< bracket" and r.cct_s is None and r.evaluations[-1][2] == "why"
    r = C.bisect_clearing_time(lambda t: t < 0.7, 0.05, 1.5, tol=1e-3, max_evaluations=5)
    assert len(r.evaluations) == 5 and not r.converged and r.cct_s < 0.7 <= r.first_unstable_s
    for bad in [dict(lower=1.0, upper=0.5), dict(tol=0.0), dict(lower=float("nan")), dict(max_evaluations=1)]:
        kw = dict(lower=0.05, upper=1.5, tol=1e-3) | bad
        with pytest.raises(ValueError):
            C.bisect_clearing_time(lambda t: True, **kw)


def test_cct_of_cps_with_avr_pss_on_a_reduced_bracket():
    # a narrow bracket and 10 ms tolerance keep this to ~7 simulations; the claim is checked by
    # simulating both ends of the final bracket independently with a longer window
    cfg = C.CCTConfig(runs=(("cps", "avr-pss"),), lower=0.6, upper=1.0, tol=0.01, post_fault_window=10.0)
    r = C.critical_clearing_time("cps", "avr-pss", cfg)
    assert r["status"] == "ok" and 0.6 <= r["cct_s"] < r["first_unstable_s"] <= 1.0
    assert r["width_s"] <= 0.01 and r["limiting_mechanism"] == "loss of synchronism"
    for tc, expect in ((r["cct_s"], True), (r["first_unstable_s"], False)):
        tr = simulate("cps", events=[BusFault("B3-1", t_on=0.0, t_clear=tc)], duration=tc + 10.0, save_every=5)
        spread = tr.angle_spread_deg
        assert (spread.max() <= 180.0) == expect


def test_rps_long_fault_is_limited_by_the_dc_link_not_synchronism():
    # the two SGs of rps swing together: a 0.5 s bolted fault at B3-1 does not separate them,
    # but without its fault ride-through the isolated farm's DC link collapses (outside the
    # converter model); with it (the studies' default) the PI rides through
    ev = [BusFault("B3-1", t_on=0.0, t_clear=0.5)]
    from trainers.studies.fault import run_controlled

    tr = run_controlled("rps", "pi", ev, 1.0, stop_on_instability=True, frt=False)
    ok, reason = C.classify_run(tr)
    assert not ok and reason.startswith("DC-link collapse")
    assert tr.summary()["max_angle_spread_deg"] < 30.0
    assert C.classify_run(run_controlled("rps", "pi", ev, 1.0, stop_on_instability=True))[0]


def test_bad_config_is_rejected():
    for bad in [dict(runs=(("cps", "pi"),)), dict(lower=1.0, upper=0.5), dict(tol=0.0), dict(post_fault_window=-1.0)]:
        with pytest.raises(ValueError):
            C.CCTConfig(**bad)


def test_run_cct_writes_metrics(tmp_path):
    import json

    # the bracket holds the CCT of cps with its subtransient SGs (0.900-0.969 s)
    cfg = C.CCTConfig(runs=(("cps", "avr-pss"),), lower=0.9, upper=1.1, max_evaluations=3, post_fault_window=1.0)
    m = C.run_cct(cfg, tmp_path)
    disk = json.loads((tmp_path / "metrics.json").read_text())
    r = disk["results"][0]
    assert {"cct_s", "first_unstable_s", "status", "limiting_mechanism", "paper_cct_s", "evaluations"} <= set(r)
    assert r["paper_cct_s"] == 0.6103 and r["n_evaluations"] == 3
    # the SG3-dispatch sensitivity is a separate, labelled row, never the base of the increases
    (sens,) = [x for x in disk["results"] if x.get("variant")]
    assert "700 MW" in sens["variant"] and sens["increase_vs_cps_avr_pss"] is None
    assert (tmp_path / "cct.png").stat().st_size < 150_000
    assert "| CPS | AVR+PSS | 0.6103 |" in C.markdown_table(m)


def test_registered_and_runs_from_the_command_line(tmp_path, capsys):
    import json

    from trainers import experiments
    from trainers.cli import main

    assert "cct" in experiments.names()
    rc = main(["run", "cct", "--controller", "avr-pss", "--logdir", str(tmp_path),
               "--set", "max_evaluations=2", "--set", "post_fault_window=0.5", "--set", "sensitivity_sg3_mw=null"])
    assert rc == 0
    (folder,) = (tmp_path / "cct").iterdir()
    m = json.loads((folder / "metrics.json").read_text())
    assert [(r["case"], r["controller"]) for r in m["results"]] == [("cps", "avr-pss"), ("cps-sg2w", "avr-pss")]
    printed = capsys.readouterr().out
    assert C.markdown_table(m) in printed and "| p_rmse |" not in printed


def test_eq38_rows_are_compared_with_the_papers_mpc_numbers():
    from types import SimpleNamespace as NS

    cfg = C.CCTConfig(runs=(("cps", "adm-eq38"), ("rps", "bdm-trk38")), lower=0.1, upper=1.0, tol=0.05)
    with pytest.raises(ValueError):
        C.CCTConfig(runs=(("cps", "lqr-eq38"),))
    with pytest.raises(ValueError):
        C.CCTConfig(eq38_scales="tuned")

    def fake(tc):   # stable below 0.7 s
        ok = tc <= 0.7
        return NS(summary=lambda: {"stable": ok, "max_angle_spread_deg": 10.0 if ok else 200.0, "stop_reason": None,
                                   "protection_trip_time_s": None, "t_end_s": tc})

    r = C.critical_clearing_time("cps", "adm-eq38", cfg, simulator=fake)
    assert r["paper_cct_s"] == 0.6525 and r["cct_s"] <= 0.7 < r["first_unstable_s"]
    assert C.critical_clearing_time("rps", "bdm-trk38", cfg, simulator=fake)["paper_cct_s"] == 0.6651


@pytest.mark.slow
def test_cps_eq38_regulator_is_stable_for_a_short_fault_and_records_its_weights():
    from trainers.studies.fault import run_controlled

    tr = run_controlled("cps", "bdm-eq38", [BusFault("B3-1", t_on=0.0, t_clear=0.1)], 1.5, stop_on_instability=True)
    ok, _ = C.classify_run(tr)
    e = tr.meta["eq38"]
    assert ok and e["regulated_states"] == ["omega", "Eq"] and e["W_y"] == [0.0, 0.0, 0.0]
    # Bryson's rule on the AVR+PSS run of the same fault: W_x = 1 / scale^2
    ref = simulate("cps", events=[BusFault("B3-1", t_on=0.0, t_clear=0.1)], duration=1.5)
    for n, w in zip(("omega", "Eq"), e["W_x"]):
        x = ref.state(f"SG3.{n}")
        assert w == pytest.approx(1.0 / np.max(np.abs(x - x[0])) ** 2, rel=1e-12)


def test_runs_take_any_builtin_case_with_its_builtin_control():
    """A run is a built-in case with its built-in control (PI with a DFIG, AVR+PSS without) or an
    MPC on its controlled generator; the rows of every RPS/CPS reading are compared with the
    paper's RPS/CPS numbers."""
    from trainers.studies.fault_run import builtin_control, controlled_generator

    C.CCTConfig(runs=(("rps-sg2w", "pi"), ("cps-sg2w", "avr-pss"), ("rps-t1", "adm")))
    for bad in (("rps-sg2w", "avr-pss"), ("cps", "pi"), ("no-such-case", "pi")):
        with pytest.raises(ValueError, match="unsupported"):
            C.CCTConfig(runs=(bad,))
    assert (controlled_generator("cps"), controlled_generator("rps-sg2w")) == ("SG3", "WF")
    assert (builtin_control("cps-sg2w"), builtin_control("rps-t1")) == ("avr-pss", "pi")
    assert (C.paper_system("rps-t1-sg2w"), C.paper_system("cps-sg2w"), C.paper_system("kundur-2area")) == \
        ("rps", "cps", "kundur-2area")
