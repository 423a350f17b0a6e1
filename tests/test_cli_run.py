"""``torchmpc run`` / ``torchmpc list``: smoke runs of mppt, files and tags, errors, resume."""
from __future__ import annotations

import json
import warnings

import pytest

from trainers.cli import main
from trainers.logger import read_scalars

warnings.filterwarnings("ignore", category=UserWarning)

FAST = ["--set", "tuning.seconds=0.2", "--set", "run.log_every=5", "--set", "run.figures=false", "--no-progress"]


def _only_run(root, kind):
    runs = sorted((root / "mppt").glob(f"*_{kind}_s0*"))
    assert len(runs) == 1
    return runs[0]


@pytest.mark.parametrize("kind", ["adm", "bdm", "pi"])
def test_mppt_smoke(tmp_path, kind, capsys):
    rc = main(["run", "mppt", "--controller", kind, "--duration", "0.5", "--logdir", str(tmp_path)] + FAST)
    assert rc == 0
    out = capsys.readouterr().out
    run = _only_run(tmp_path, kind)
    assert f"tensorboard --logdir {tmp_path / 'mppt'}" in out and str(run) in out
    m = json.loads((run / "metrics.json").read_text())
    for k in ("p_rmse", "q_rmse", "p_max_abs_err", "vdc_max_v", "skipped_updates", "final_weights", "duration_s",
              "wall_s", "real_time_factor", "terminated", "reason", "table1", "tuning", "controller"):
        assert k in m, k
    assert m["steps"] == 50 and not m["terminated"]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["plant"]["duration"] == 0.5 and cfg["plant"]["case"] == "rps"
    assert cfg["controller"]["kind"] == kind          # the run folder's own controller
    tags = read_scalars(run)
    assert len(tags["tracking/p_err"]) == 10 and len(tags["tracking/q_err"]) == 10
    if kind != "pi":
        for j in range(5):
            assert len(tags[f"weights/model_{j}"]) == 10
        assert m["final_weights"] is not None and abs(sum(m["final_weights"][0]) - 1) < 1e-9
    else:
        assert not any(t.startswith("weights/") for t in tags)


def test_list_and_errors(capsys):
    assert main(["list"]) == 0
    assert "mppt" in capsys.readouterr().out
    assert main(["run", "no-such-experiment"]) == 2
    assert "unknown experiment" in capsys.readouterr().err
    assert main(["run", "mppt", "--set", "controller.eta=fast"]) == 2
    assert "controller.eta" in capsys.readouterr().err
    assert main(["run", "mppt", "--set", "nokey=1"]) == 2
    assert main(["run", "mppt", "--set", "noequals"]) == 2
    assert main(["run", "mppt", "--controller", "lqr", "--duration", "0.1"]) == 2
    assert "lqr" in capsys.readouterr().err
    assert main(["run", "mppt", "--case", "no-such-case", "--duration", "0.1"]) == 2
    assert "no-such-case" in capsys.readouterr().err


def test_resume_from_run_folder(tmp_path):
    """An interrupted run (here: its last checkpoint at 0.3 s) resumed with --resume ends at the
    configured duration with the same metrics as the uninterrupted run."""
    import shutil

    args = ["run", "mppt", "--controller", "adm", "--duration", "0.6", "--set", "run.checkpoint_every_s=0.3"] + FAST
    assert main(args + ["--logdir", str(tmp_path / "a")]) == 0
    run = _only_run(tmp_path / "a", "adm")
    full = json.loads((run / "metrics.json").read_text())
    ck = run / "checkpoints"
    assert (ck / "ckpt_000000030.pt").exists()
    shutil.copy(ck / "ckpt_000000030.pt", ck / "latest.pt")       # as if stopped after 0.3 s
    (run / "metrics.json").unlink()
    assert main(["run", "mppt", "--controller", "adm", "--resume", str(run), "--no-progress"]) == 0
    resumed = json.loads((run / "metrics.json").read_text())
    for k in ("p_rmse", "q_rmse", "p_max_abs_err", "steps", "final_weights", "updates"):
        assert resumed[k] == full[k], k


def test_seed_option_seeds_the_network_too():
    """``--seed N`` sets run.seed and controller.seed; a later ``--set`` wins."""
    import argparse

    from trainers.config import apply_overrides
    from trainers.experiments import cli_overrides
    from trainers.studies.mppt import MPPTConfig

    args = argparse.Namespace(case=None, duration=None, seed=3, logdir=None)
    cfg = apply_overrides(MPPTConfig(), cli_overrides(MPPTConfig(), args))
    assert cfg.run.seed == 3 and cfg.controller.seed == 3
    cfg = apply_overrides(MPPTConfig(), cli_overrides(MPPTConfig(), args) + ["controller.seed=7"])
    assert cfg.run.seed == 3 and cfg.controller.seed == 7
    args.seed = None
    assert MPPTConfig().controller.seed == 0
    assert apply_overrides(MPPTConfig(), cli_overrides(MPPTConfig(), args)).controller.seed == 0


def test_logdir_that_is_a_file_is_a_clean_error(tmp_path, capsys):
    f = tmp_path / "not-a-dir"
    f.write_text("x")
    assert main(["run", "mppt", "--duration", "0.1", "--logdir", str(f), "--no-progress"] + FAST) == 2
    err = capsys.readouterr().err
    assert "LogDirError" in err and "not-a-dir" in err and "Traceback" not in err


def test_ctrl_c_names_the_resume_command(tmp_path):
    """SIGINT during a run: exit 130, and standard error names the command that resumes it."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    cmd = [sys.executable, "-m", "trainers.cli", "run", "mppt", "--controller", "pi", "--duration", "600",
           "--logdir", str(tmp_path), "--set", "tuning.enabled=false", "--set", "run.figures=false", "--no-progress"]
    env = dict(os.environ, PYTHONPATH=str(root))
    proc = subprocess.Popen(cmd, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    status = None
    while time.monotonic() < deadline and proc.poll() is None:
        found = list((tmp_path / "mppt").glob("*/status.json")) if (tmp_path / "mppt").exists() else []
        if found and json.loads(found[0].read_text() or "{}").get("status") == "running":
            status = found[0]
            break
        time.sleep(0.2)
    assert status is not None, "the run did not start"
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"resume with: torchmpc run mppt --resume {status.parent}" in err
