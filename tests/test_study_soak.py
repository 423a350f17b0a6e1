"""The ``soak`` study (trainers/studies/soak.py): weight statistics, checks, and a short real run."""
import dataclasses
import json
import math

import numpy as np
import pytest

from trainers.studies import soak


SLIPS = (0.2, 0.1, 0.0, -0.1, -0.2)


def test_weight_statistics_uniform_one_hot_and_nearest():
    T = 4
    slip = np.full(T, 0.09)                          # nearest member: S = 0.1 (index 1)
    uniform = soak.weight_statistics(np.full((T, 5), 0.2), slip, SLIPS)
    assert uniform["entropy_mean"] == pytest.approx(1.0) and uniform["locked_share"] == 0.0
    far = np.zeros((T, 5))
    far[:, 4] = 1.0                                  # locked onto S = -0.2, far from the slip
    s = soak.weight_statistics(far, slip, SLIPS)
    assert s["entropy_mean"] == pytest.approx(0.0, abs=1e-12)
    assert s["nearest_argmax_share"] == 0.0 and s["nearest_weight_mean"] == 0.0
    assert s["locked_share"] == 1.0 and s["locked_far_share"] == 1.0
    near = np.zeros((T, 5))
    near[:, 1] = 1.0                                 # one-hot on the nearest member: not a lock-out
    s = soak.weight_statistics(near, slip, SLIPS)
    assert s["nearest_argmax_share"] == 1.0 and s["locked_share"] == 1.0 and s["locked_far_share"] == 0.0
    # half the samples on each: the shares are per sample
    mixed = np.vstack([far[:2], near[:2]])
    s = soak.weight_statistics(mixed, slip, SLIPS)
    assert s["nearest_argmax_share"] == 0.5 and s["locked_far_share"] == 0.5
    # entropy of w = (0.5, 0.5, 0, 0, 0): log 2 / log 5
    two = np.zeros((1, 5))
    two[0, :2] = 0.5
    assert soak.weight_statistics(two, slip[:1], SLIPS)["entropy_mean"] == pytest.approx(math.log(2) / math.log(5))


def test_weight_statistics_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match=r"weights \(T, 5\)"):
        soak.weight_statistics(np.ones((3, 4)), np.zeros(3), SLIPS)
    with pytest.raises(ValueError, match="slip"):
        soak.weight_statistics(np.ones((3, 5)), np.zeros(2), SLIPS)


def test_validate_names_what_is_wrong(tmp_path):
    from envs.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="adm-paper"):
        soak.validate(soak.SoakConfig(controllers=("adm-papr",), logdir=str(tmp_path)))
    with pytest.raises(ValueError, match="distinct"):
        soak.validate(soak.SoakConfig(seeds=(1, 1), logdir=str(tmp_path)))
    with pytest.raises(ValueError, match="no DFIG"):
        soak.validate(soak.SoakConfig(case="cps", logdir=str(tmp_path)))
    with pytest.raises(ValueError, match="workers"):
        soak.validate(soak.SoakConfig(workers=0, logdir=str(tmp_path)))
    # --controller keeps only those of the configuration
    cfg = soak.validate(soak.SoakConfig(logdir=str(tmp_path)), type("O", (), {"controllers": ("pi", "adm")})())
    assert cfg.controllers == ("pi", "adm")


def test_short_soak_runs_every_controller_and_reports_them(tmp_path):
    cfg = soak.SoakConfig(duration=0.3, seeds=(100,), controllers=("pi", "adm", "adm-paper"), tensorboard=False)
    m = soak.run_soak(cfg, tmp_path / "out", work_dir=tmp_path / "work")
    on_disk = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert on_disk["summary"].keys() == {"pi", "adm", "adm-paper"}
    assert [r["controller"] for r in m["runs"]] == ["pi", "adm", "adm-paper"]
    for r in m["runs"]:
        assert r["completed"] and r["end_s"] == pytest.approx(0.3) and math.isfinite(r["p_rmse"])
    adm = {r["controller"]: r for r in m["runs"]}
    # one tuned rate per ADM variant, given to its runs; the paper rule runs without the bound
    assert adm["adm"]["eta"] == m["eta"]["adm"] and adm["adm-paper"]["eta"] == m["eta"]["adm-paper"]
    cfg_paper = json.loads((tmp_path / "work").glob("soak-adm-paper/*/config.json").__next__().read_text())
    cfg_adm = json.loads((tmp_path / "work").glob("soak-adm/*/config.json").__next__().read_text())
    assert cfg_paper["controller"]["output_bound"] is None and cfg_adm["controller"]["output_bound"] == 2.0
    # weight statistics for the MPCs only, within their ranges
    assert adm["pi"].get("entropy_mean") is None
    assert 0.0 <= adm["adm"]["entropy_mean"] <= 1.0 and 0.0 <= adm["adm"]["nearest_argmax_share"] <= 1.0
    table = (tmp_path / "out" / "soak.md").read_text()
    assert "| PI | 1 / 1 |" in table and "| ADM-MPC, paper rule (no output bound) | 1 / 1 |" in table


def test_a_second_invocation_reuses_finished_runs_and_only_those(tmp_path):
    cfg = soak.SoakConfig(duration=0.2, seeds=(100, 101), controllers=("pi",), tensorboard=False)
    said = []
    first = soak.run_soak(cfg, tmp_path / "out", work_dir=tmp_path / "work", progress=said.append)
    runs = sorted((tmp_path / "work").glob("soak-pi/*"))
    assert len(runs) == 2 and not any("reused" in s for s in said)
    # an interrupted study: one row lost; the next invocation runs only that seed
    (row,) = (tmp_path / "work" / "rows").glob("pi_s101_*.json")
    row.unlink()
    said.clear()
    again = soak.run_soak(cfg, tmp_path / "out", work_dir=tmp_path / "work", progress=said.append)
    assert said[0].startswith("soak: 1 of 2 runs reused")
    assert len(sorted((tmp_path / "work").glob("soak-pi/*"))) == 3
    assert again["runs"] == first["runs"][:1] + again["runs"][1:]
    assert again["runs"][1]["p_rmse"] == first["runs"][1]["p_rmse"]       # deterministic given the seed
    # another configuration (or other code) is another key: nothing is reused
    said.clear()
    soak.run_soak(dataclasses.replace(cfg, duration=0.1, seeds=(100,)), tmp_path / "out2",
                  work_dir=tmp_path / "work", progress=said.append)
    assert not any("reused" in s for s in said)
    keys = [json.loads(p.read_text())["key"] for p in (tmp_path / "work" / "rows").glob("pi_s100_*.json")]
    assert sorted(k["duration"] for k in keys) == [0.1, 0.2]            # both configurations kept
    assert {k["code"] for k in keys} == {soak.source_hash()}
