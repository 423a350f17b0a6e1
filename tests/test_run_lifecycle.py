"""Run folders from start to end: nothing written before the inputs are checked, status.json,
resume that restores the checkpoint's controller and configuration, TensorBoard steps once."""
from __future__ import annotations

import dataclasses
import json
import shutil
import warnings

import numpy as np
import pytest
import torch

from trainers.checkpoint import ResumeError, read_run_manifest
from trainers.cli import main
from trainers.experiments import PlantConfig, RunConfig, TuningConfig, run_controller
from trainers.studies.mppt import MPPTConfig
from trainers.logger import LogDirError, read_scalars, read_status

warnings.filterwarnings("ignore", category=UserWarning)

FAST = ["--set", "tuning.seconds=0.2", "--set", "run.log_every=5", "--set", "run.figures=false", "--no-progress"]


def _cfg(logdir, **plant) -> MPPTConfig:
    return MPPTConfig(plant=PlantConfig(duration=plant.pop("duration", 0.5), **plant),
                      run=RunConfig(logdir=str(logdir), log_every=5, checkpoint_every_s=0.2, figures=False),
                      tuning=TuningConfig(enabled=False))


def _files(root):
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*")) if root.exists() else []


def test_failed_run_keeps_its_logs_checkpoint_and_says_so(tmp_path):
    """An exception in the loop at step 40 (0.4 s; checkpoint at 0.2 s): status.json says failed
    with the reason, the time and the checkpoint; the events up to step 40 are on disk."""
    def boom(k, t, obs, action, info):
        if k == 40:
            raise RuntimeError("injected failure at step 40")

    with pytest.raises(RuntimeError, match="injected"):
        run_controller("pi", _cfg(tmp_path), on_step=boom)
    (run,) = (tmp_path / "mppt").iterdir()
    st = read_status(run)
    assert st["status"] == "failed" and "RuntimeError: injected failure at step 40" in st["reason"]
    assert st["time"] == pytest.approx(0.4) and st["controller"] == "pi"
    assert st["checkpoint"] == {"path": "checkpoints/latest.pt", "step": 20, "time": pytest.approx(0.2)}
    assert read_run_manifest(run)["step"] == 20
    assert [s for s, _ in read_scalars(run)["tracking/p_err"]] == list(range(5, 40, 5))   # on_step runs before the log of its step
    assert not (run / "metrics.json").exists()


def test_completed_run_status(tmp_path):
    rec = run_controller("pi", _cfg(tmp_path, duration=0.3))
    st = read_status(rec.run_dir)
    assert st["status"] == "completed" and st["reason"] is None and st["steps"] == 30
    assert st["time"] == pytest.approx(0.3) and st["checkpoint"]["step"] == 20


def test_bad_controller_setting_leaves_no_folder(tmp_path, capsys):
    """make_controller refuses the setting: no logdir, no run folder (the folder is claimed only
    once plant and controller are built)."""
    logdir = tmp_path / "logs"
    rc = main(["run", "mppt", "--duration", "0.1", "--logdir", str(logdir), "--set", "tuning.enabled=false",
               "--set", "controller.path=bogus", "--no-progress"])
    assert rc != 0 and "bogus" in capsys.readouterr().err
    assert _files(tmp_path) == []


def test_unwritable_logdir_is_refused_before_the_tuning(tmp_path):
    """The logdir is checked before any work: with an unknown case as well, the logdir error comes
    first (the tuning would build the plant and fail on the case)."""
    (tmp_path / "file").write_text("x")
    cfg = dataclasses.replace(_cfg(tmp_path / "file" / "logs", case="no-such-case"), tuning=TuningConfig())
    with pytest.raises(LogDirError, match="is under the file") as err:
        run_controller("adm", cfg)
    assert "\n" not in str(err.value)
    assert _files(tmp_path) == ["file"]


def test_resume_restores_the_checkpoint_controller_and_refuses_conflicts(tmp_path, capsys):
    """A BDM-MPC run stopped after its checkpoint at 0.3 s with events up to 0.6 s (a SIGKILL after
    the events were flushed): conflicting resumes are refused naming both values and change
    nothing; ``--resume`` alone continues it as BDM-MPC with every TensorBoard step once and the
    values and metrics of the uninterrupted run; a longer duration extends it."""
    args = ["run", "mppt", "--controller", "bdm", "--duration", "0.6", "--set", "run.checkpoint_every_s=0.3"]
    assert main(args + FAST + ["--logdir", str(tmp_path)]) == 0
    (run,) = (tmp_path / "mppt").iterdir()
    full = json.loads((run / "metrics.json").read_text())
    full_tags = read_scalars(run)
    ck = run / "checkpoints"
    shutil.copy(ck / "ckpt_000000030.pt", ck / "latest.pt")
    (run / "metrics.json").unlink()
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    capsys.readouterr()

    for extra, needles in ((["--controller", "adm"], ("'adm'", "'bdm'")),
                           (["--duration", "0.2"], ("0.2 s", "0.3 s")),
                           (["--set", "controller.Np=7"], ("controller.Np", "checkpoint 10", "given 7")),
                           (["--case", "cps"], ("plant.case", "'rps'", "'cps'"))):
        assert main(["run", "mppt", "--resume", str(run), "--no-progress"] + extra) != 0, extra
        err = capsys.readouterr().err
        assert "ResumeError" in err and all(n in err for n in needles), (extra, err)
        assert {p: p.stat().st_mtime_ns for p in run.rglob("*")} == before, extra

    assert main(["run", "mppt", "--resume", str(run), "--no-progress"]) == 0
    resumed = json.loads((run / "metrics.json").read_text())
    assert resumed["controller"] == "bdm"
    for k in ("p_rmse", "q_rmse", "p_max_abs_err", "steps", "final_weights", "updates"):
        assert resumed[k] == full[k], k
    tags = read_scalars(run)
    assert set(tags) == set(full_tags)
    for tag, points in tags.items():
        steps = [s for s, _ in points]
        assert len(steps) == len(set(steps)), tag                    # every step once
        np.testing.assert_array_equal(points, full_tags[tag], err_msg=tag)   # the uninterrupted run's values
    assert read_status(run)["status"] == "completed"

    assert main(["run", "mppt", "--resume", str(run), "--duration", "0.9", "--no-progress"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["steps"] == 90 and m["duration_s"] == pytest.approx(0.9)
    steps = [s for s, _ in read_scalars(run)["tracking/p_err"]]
    assert steps == list(range(5, 95, 5))


def test_checkpoint_names_its_run(tmp_path):
    """The checkpoint carries the controller, the full configuration and the learning rate used,
    and loads with weights_only=True."""
    cfg = _cfg(tmp_path, duration=0.3)
    rec = run_controller("bdm", cfg)
    man = read_run_manifest(rec.run_dir)
    assert man["controller"] == "bdm" and man["experiment"] == "mppt" and man["step"] == 20
    assert man["config"]["controller"]["kind"] == "bdm" and man["config"]["plant"]["duration"] == 0.3
    assert man["eta"] == cfg.controller.eta and man["time"] == pytest.approx(0.2)
    torch.load(rec.run_dir / "checkpoints" / "latest.pt", weights_only=True)
    with pytest.raises(ResumeError, match="'adm'"):
        run_controller("adm", cfg, resume=str(rec.run_dir))
