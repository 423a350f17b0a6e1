"""``torchmpc reproduce`` (trainers/reproduce.py): the report's sections, labels and figures."""
import json
import re
from pathlib import Path

import pytest

from trainers import reproduce as R


def _stub(name):
    # eig and mppt belong to other parts of the project and take minutes; here they are stubs so this
    # test checks the report machinery; the fault and cct studies run for real (quick versions)
    def run(out, quick):
        assert quick
        (out / f"{name}.png").write_bytes(b"\x89PNG\r\n\x1a\n")
        metrics = {"study": name, "figures": [f"{name}.png"]}
        (out / "metrics.json").write_text(json.dumps(metrics))     # as every real runner does
        return metrics

    return run


def test_reproduce_quick_writes_every_section(tmp_path):
    def boom(out, quick):
        raise RuntimeError("mppt runner exploded")

    res = R.run_reproduce(tmp_path, quick=True, runners={"eig": _stub("eig"), "mppt": boom})
    text = (tmp_path / "REPORT.md").read_text()
    assert "QUICK RUN" in text.splitlines()[0]
    for title in ("## 1. eig", "## 2. mppt", "## 3. fault", "## 4. cct", "## 5. soak"):
        assert title in text
    # every section carries the quick label
    assert text.count("**QUICK RUN: reduced study, not the reference numbers.**") == 5
    # a failing study is reported, not hidden, and the others still ran
    assert "Not available: RuntimeError: mppt runner exploded" in text
    assert res["mppt"]["error"] and (tmp_path / "mppt" / "error.txt").exists()
    assert res["fault"]["error"] is None and res["cct"]["error"] is None and res["soak"]["error"] is None
    # the soak table is the study's own, from its metrics
    soak = json.loads((tmp_path / "soak" / "metrics.json").read_text())
    assert f"| ADM-MPC | {soak['summary']['adm']['completed']} / 1 |" in text
    # the paper's numbers sit beside ours
    assert "| CPS | AVR+PSS | 0.6103 |" in text and "0.8981" in text
    # every figure link resolves to a file written by this run
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert any(l.startswith("fault/") for l in links) and any(l.startswith("cct/") for l in links)
    for link in links:
        assert (tmp_path / link).is_file()
    # the numbers in the report are the ones in the study's metrics.json
    cct = json.loads((tmp_path / "cct" / "metrics.json").read_text())
    cps = [r for r in cct["results"] if (r["case"], r["controller"]) == ("cps", "avr-pss")][0]
    assert cps["n_evaluations"] <= 3


def test_cli_reproduce_only_and_exit_code(tmp_path, capsys):
    from trainers.cli import main

    rc = main(["reproduce", "--quick", "--out", str(tmp_path), "--only", "cct"])
    out = capsys.readouterr()
    text = (tmp_path / "REPORT.md").read_text()
    assert "not run in this invocation" in text
    # eig, mppt, fault were not requested: they are not failures of this invocation
    assert rc == 0
    assert "QUICK" in out.out
    with pytest.raises(ValueError):
        R.run_reproduce(tmp_path, studies=("eig", "bogus"))


@pytest.mark.slow
def test_reproduce_quick_end_to_end_with_every_real_runner(tmp_path):
    # no stubs: the eig and mppt runners of the other parts of the project run their quick versions
    from trainers.cli import main

    rc = main(["reproduce", "--quick", "--out", str(tmp_path / "ref")])
    text = (tmp_path / "ref" / "REPORT.md").read_text()
    assert rc == 0 and "QUICK RUN" in text.splitlines()[0]
    for study in ("eig", "mppt", "fault", "cct", "soak"):
        assert (tmp_path / "ref" / study / "metrics.json").is_file()
    assert "Not available" not in text
    # the bulky run folders (events, checkpoints) are written beside the report folder, not inside it
    assert not list((tmp_path / "ref").rglob("events.out.tfevents.*"))
    for png in (tmp_path / "ref").rglob("*.png"):
        assert png.stat().st_size < 150_000


def test_report_commit_line_does_not_count_its_own_outputs(monkeypatch, tmp_path):
    # the run rewrites the committed files under its output folder; only other changes count
    import subprocess
    from types import SimpleNamespace

    from trainers import reproduce

    top = tmp_path / "repo"
    out = top / "runs" / "reference"
    out.mkdir(parents=True)
    answers = {"--short": "abc1234\n", "--show-toplevel": f"{top}\n",
               "--porcelain": " M runs/reference/REPORT.md\n M runs/reference/cct/cct.png\n M envs/system.py\n"}

    def fake_run(cmd, **kw):
        key = next(k for k in answers if k in cmd)
        return SimpleNamespace(stdout=answers[key])

    monkeypatch.setattr(subprocess, "run", fake_run)
    assert reproduce._git_commit(out) == "`abc1234` + uncommitted changes in 1 tracked files"
    assert reproduce._git_commit() == "`abc1234` + uncommitted changes in 3 tracked files"


def test_only_keeps_earlier_results_with_their_provenance(tmp_path):
    # a first invocation runs eig (and a failing mppt); a second one runs only cct: eig's section is
    # carried over with the first invocation's commit and time, the failed mppt is not
    def boom(out, quick):
        raise RuntimeError("mppt runner exploded")

    def cct(out, quick):
        (out / "metrics.json").write_text("{}")
        return {}

    R.run_reproduce(tmp_path, quick=True, studies=("eig", "mppt"), runners={"eig": _stub("eig"), "mppt": boom})
    prov = json.loads((tmp_path / "eig" / R.PROVENANCE).read_text())
    assert prov["quick"] is True and prov["error"] is None and prov["commit"]
    prov["commit"] = "`c0ffee1`"          # mark the first invocation's commit, to find it in the report
    (tmp_path / "eig" / R.PROVENANCE).write_text(json.dumps(prov))
    assert json.loads((tmp_path / "mppt" / R.PROVENANCE).read_text())["error"].startswith("RuntimeError")
    res = R.run_reproduce(tmp_path, quick=True, studies=("cct",), runners={"cct": cct})
    assert res["eig"]["carried"]["commit"] == "`c0ffee1`" and res["eig"]["metrics"]["study"] == "eig"
    assert res["mppt"]["error"] == "not run in this invocation" and "carried" not in res["mppt"]
    text = (tmp_path / "REPORT.md").read_text()
    assert f"carried over from the invocation at {prov['generated']} (commit `c0ffee1`)" in text
    assert "| eig | ok (carried over" in text and "Carried over from earlier invocations" in text
    assert "![eig](eig/eig.png)" in text
    # a quick result is never carried into a full report
    res = R.run_reproduce(tmp_path, quick=False, studies=("cct",), runners={"cct": cct})
    assert res["eig"]["metrics"] is None and "carried" not in res["eig"]


def test_default_output_is_a_new_folder_not_the_reference(tmp_path, monkeypatch, capsys):
    from trainers.cli import main

    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr(R, "run_reproduce", lambda out, **kw: calls.append(Path(out)) or
                        {s: {"error": None} for s in R.STUDIES})
    assert main(["reproduce", "--quick"]) == 0
    assert calls[0].parent == Path("runs") / "reproduce" and calls[0].name[:2] == "20"
    assert "writing into runs/reproduce/" in capsys.readouterr().out
    assert main(["reproduce", "--quick", "--out", "runs/reference"]) == 0
    assert calls[1] == Path("runs/reference")


def test_workers_option_is_checked(tmp_path, capsys):
    from trainers.cli import main

    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--only", "soak", "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err and not (tmp_path / "REPORT.md").exists()


def test_eig_reading_says_whether_the_dfig_controller_moves_the_dominant_mode():
    """The report's eig reading is generated from the metrics: the PI's dominant-mode damping
    range, the farm's largest participation in it, the MPCs' largest shift of it, and an MPC whose
    dominant mode is one of its own."""
    from trainers.reproduce import _eig_mode_reading

    def mode(re, im, zeta, dfig=1e-4, ctrl=0.0, f=1.5):
        return {"dominant": {"eigenvalue": [re, im], "damping": zeta, "dfig_participation": dfig,
                             "controller_participation": ctrl, "frequency_hz": f}}

    m = {"per_slip": [{"slip": 0.1, "pi": mode(-1.8, 9.5, 0.19), "bdm": mode(-1.81, 9.5, 0.19),
                       "adm": mode(-1.8, 9.53, 0.19)},
                      {"slip": -0.1, "pi": mode(-2.0, 9.4, 0.21, dfig=3e-4), "bdm": mode(-1.7, 10.2, 0.17, ctrl=0.4, f=1.62),
                       "adm": mode(-2.0, 9.4, 0.21)}]}
    (text, _) = _eig_mode_reading(m)
    assert "damping 0.190-0.210" in text and "at most 3.0e-04" in text
    assert "at most 0.03 1/s" in text
    assert "BDM-MPC at S = -0.10 (1.62 Hz, damping 0.170)" in text
    assert _eig_mode_reading(None) == [] and _eig_mode_reading({"per_slip": []}) == []
