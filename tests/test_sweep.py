"""Sweeps on Ray Tune (trainers.sweep, ``torchmpc sweep``): a 4-trial ASHA sweep of ``mppt`` that
stops trials early and leaves one table and an HParams entry per trial; bad specs are typed
errors before any work; the loop's StopEpisode ends a run cleanly."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from trainers.sweep import ParamSpec, SweepSpecError, parse_param, parse_space


# ---------------------------------------------------------------------------- parameter specs
def test_param_specs_parse_into_their_tune_kinds():
    assert parse_param("controller.eta=loguniform(1e3,1e6)") == ParamSpec("controller.eta", "loguniform", (1e3, 1e6))
    assert parse_param("controller.alpha=uniform(0.1, 0.9)") == ParamSpec("controller.alpha", "uniform", (0.1, 0.9))
    assert parse_param('plant.wind=choice("paper",turbulent)') == ParamSpec("plant.wind", "choice",
                                                                             ("paper", "turbulent"))
    assert parse_param("plant.slip0=grid(0.1,-0.2)") == ParamSpec("plant.slip0", "grid", (0.1, -0.2))
    assert parse_param("run.log_every=5") == ParamSpec("run.log_every", "value", (5,))


@pytest.mark.parametrize("spec", ["controller.eta", "=loguniform(1,2)", "controller.eta=loguniform(1e6,1e3)",
                                  "controller.eta=loguniform(0,1)", "controller.eta=loguniform(1)",
                                  "controller.eta=uniform(a,b)", "controller.eta=normal(0,1)",
                                  "controller.eta=choice()", "controller.eta=", "1x.eta=3"])
def test_bad_param_specs_are_typed_errors(spec):
    with pytest.raises(SweepSpecError) as exc:
        parse_param(spec)
    assert isinstance(exc.value, ValueError)


def test_a_field_given_twice_is_refused():
    with pytest.raises(SweepSpecError, match="more than once"):
        parse_space(["plant.slip0=grid(0.1,0.2)", "plant.slip0=choice(0.1)"])


def test_unknown_field_and_bad_options_fail_before_any_work(tmp_path):
    from trainers.config import ConfigError
    from trainers.sweep import run_sweep

    with pytest.raises(ConfigError):
        run_sweep("mppt", ["controller.no_such_field=grid(1,2)"], logdir=str(tmp_path))
    with pytest.raises(SweepSpecError, match="scheduler"):
        run_sweep("mppt", ["plant.slip0=grid(0.1)"], scheduler="hyperband", logdir=str(tmp_path))
    with pytest.raises(SweepSpecError, match="metric"):
        run_sweep("mppt", ["plant.slip0=grid(0.1)"], metric="accuracy", logdir=str(tmp_path))
    assert list(tmp_path.iterdir()) == []


def test_cli_bad_spec_exits_2(tmp_path, capsys):
    from trainers.cli import main

    assert main(["sweep", "mppt", "--param", "controller.eta=loguniform(5,1)", "--logdir", str(tmp_path)]) == 2
    assert "SweepSpecError" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- StopEpisode in the loop
def test_stop_episode_from_on_report_ends_the_run_cleanly(tmp_path):
    """A callback's StopEpisode ends the run at that sample: status 'stopped' with the message,
    metrics and a checkpoint at the stop; the reports carry the running errors of the same
    accumulation as the final metrics."""
    from trainers.experiments import RunOptions
    from trainers.studies.mppt import MPPTConfig, run_mppt
    from trainers.config import apply_overrides
    from trainers.logger import read_status
    from trainers.loop import StopEpisode

    cfg = apply_overrides(MPPTConfig(), ["plant.duration=2.0", "run.figures=false", f"run.logdir={json.dumps(str(tmp_path))}"])
    seen = []

    def report(t, m):
        seen.append((t, m))
        if t >= 1.0 - 1e-9:
            raise StopEpisode("stopped by the test")

    rec, = run_mppt(cfg, RunOptions(controllers=("pi",), progress=False, on_report=report, report_every_s=0.5))
    assert [round(t, 6) for t, _ in seen] == [0.5, 1.0]
    st = read_status(rec.run_dir)
    assert st["status"] == "stopped" and st["reason"] == "stopped by the test"
    assert st["time"] == pytest.approx(1.0) and st["checkpoint"]["step"] == 100
    assert rec.metrics["p_rmse"] == seen[-1][1]["p_rmse"]


# ---------------------------------------------------------------------------- the sweep on Ray Tune
@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    pytest.importorskip("ray.tune")
    from trainers.sweep import run_sweep

    logdir = tmp_path_factory.mktemp("sweep")
    # PI on mppt: the start slip moves the first seconds' tracking error a lot. The grid is run in
    # order, best first: ASHA (grace 1 s, reduction factor 2) keeps the first and stops the worse
    # trials at their first rung.
    return run_sweep("mppt", ["plant.slip0=grid(0.1,0.0,-0.1,-0.2)"], num_samples=1, scheduler="asha",
                     max_concurrent=1, logdir=str(logdir), controller="pi", report_every_s=0.5,
                     grace_period_s=1.0, overrides=["plant.duration=3.0", "run.figures=false"])


def test_sweep_table_has_every_trial_and_asha_stopped_some(sweep):
    rows = list(csv.DictReader(open(sweep.folder / "sweep.csv")))
    assert len(rows) == 4
    assert sorted(float(r["plant.slip0"]) for r in rows) == [-0.2, -0.1, 0.0, 0.1]
    status = {float(r["plant.slip0"]): r["status"] for r in rows}
    assert status[0.1] == "completed"
    assert "stopped early" in status.values()
    md = (sweep.folder / "sweep.md").read_text()
    assert sum(line.startswith("| ") for line in md.splitlines()) == 1 + 4 and "stopped early" in md


def test_each_trial_has_its_run_folder_with_an_hparams_entry(sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import metadata

    from trainers.logger import read_status

    folders = {r["run_folder"] for r in sweep.rows}
    assert len(folders) == 4
    for r in sweep.rows:
        run = sweep.folder / r["run_folder"]
        assert run.parent == sweep.folder / "mppt"          # the normal layout under the sweep folder
        st = read_status(run)
        assert st["status"] == ("stopped" if r["status"] == "stopped early" else "completed")
        if st["status"] == "stopped":
            assert st["reason"] == "stopped by the scheduler" and st["time"] < 3.0 - 1e-9
            assert (run / st["checkpoint"]["path"]).exists()
        m = json.loads((run / "metrics.json").read_text())
        assert m["p_rmse"] == pytest.approx(float(r["p_rmse"]))
        acc = EventAccumulator(str(run))
        acc.Reload()
        start = metadata.parse_session_start_info_plugin_data(
            acc.PluginTagToContent("hparams")[metadata.SESSION_START_INFO_TAG])
        assert start.hparams["plant.slip0"].number_value == pytest.approx(r["plant.slip0"])
    # tensorboard --logdir <sweep folder> finds every trial's events and no event file of Tune's
    events = {p.parent for p in Path(sweep.folder).rglob("events.out.tfevents.*") if p.parent.parent.name == "mppt"}
    assert events == {sweep.folder / f for f in folders}
    assert not list((sweep.folder / "tune").rglob("events.out.tfevents.*"))
