"""Bad inputs fail in the validation step, before any work, with a typed error and nothing written.

Each case runs through the command line (``trainers.cli.main``: exit code 2, one line on standard
error naming the key and what came) and through the Python API (the registered ``run_fn`` of the
experiment, which validates first: the typed error). After each, the temporary folder (the
working directory and the log folder inside it) holds exactly what it held before. Every case
fails in validation, so the file runs in a few seconds.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings

import pytest

from envs.errors import CaseError, UnknownNameError
from trainers.checkpoint import CheckpointError
from trainers.cli import main
from trainers.config import ConfigError, from_dict, save_json
from trainers.controller_factory import DEFAULT_ETA, ControllerError, ControllerSettings
from trainers.experiments import (PlantConfig, RunConfig, RunOptions, TuningConfig, UnknownExperimentError, get,
                                  tune_rate)
from trainers.logger import LogDirError
from trainers.studies.mppt import MPPTConfig

warnings.filterwarnings("ignore", category=UserWarning)


def _tree(root) -> dict:
    """Every file and folder under ``root`` with its size (folders: None)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = None
        for f in filenames:
            p = os.path.join(dirpath, f)
            out[os.path.relpath(p, root)] = os.path.getsize(p)
    return out


@pytest.fixture
def work(tmp_path, monkeypatch):
    """A temporary working directory with a regular file ``afile`` and a bad case file ``bad.json``."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("not a folder\n")
    (tmp_path / "bad.json").write_text(json.dumps({"name": "bad", "buses": "none"}))
    return tmp_path


# ------------------------------------------------------------------------- the command line
# (argv after "run", the error type named on stderr, a fragment of the message)
CLI_CASES = {
    "unknown experiment": (["mpt"], "", "unknown experiment 'mpt'"),
    "unknown controller": (["mppt", "--controller", "lqr"], "ControllerError", "unknown controller 'lqr'"),
    "unknown controller of a study": (["eig", "--controller", "admm"], "ControllerError",
                                      "unknown controller 'admm'; nearest: 'adm'"),
    "unknown case": (["mppt", "--case", "rsp"], "UnknownNameError", "unknown case 'rsp'; nearest: 'rps'"),
    "bad case file": (["mppt", "--case", "bad.json"], "CaseError", "plant.case: "),
    "unknown line": (["fault", "--set", 'scenarios=[["L3-9", 0.1]]'], "UnknownNameError",
                     "scenarios[0][0]: unknown line 'L3-9'; nearest: 'L3-2'; known: L1-1, L1-2, L2, L3-1"),
    "unknown bus": (["cct", "--set", "bus=B9-1"], "UnknownNameError", "bus: unknown bus 'B9-1'"),
    "unknown generator": (["eig", "--set", "generator=WG"], "UnknownNameError", "unknown DFIG 'WG'; nearest: 'WF'"),
    "unknown bank generator": (["mppt", "--set", 'controller.generators=["SG9"]'], "UnknownNameError",
                               "controller.generators[0]: unknown generator 'SG9'"),
    "unknown config key": (["mppt", "--set", "plant.durration=1"], "ConfigError",
                           "unknown key 'plant.durration'; nearest: plant.duration"),
    "not a section": (["mppt", "--set", "plant.case.name=x"], "ConfigError", "'case' is not a configuration section"),
    "no equals": (["mppt", "--set", "controller.eta"], "ConfigError", "expected KEY=VALUE"),
    "text for a number": (["mppt", "--set", "controller.eta=fast"], "ConfigError",
                          "controller.eta: expected a number, got 'fast'"),
    "NaN": (["mppt", "--set", "plant.control_dt=NaN"], "ConfigError", "plant.control_dt: expected a finite number"),
    "infinity": (["mppt", "--set", "controller.eta=Infinity"], "ConfigError", "controller.eta: expected a finite number"),
    "NaN in a tuple": (["eig", "--set", "slips=[0.1, NaN]"], "ConfigError", "slips[1]: expected a finite number"),
    "negative duration": (["mppt", "--duration", "-1"], "ConfigError", "expected positive seconds, got -1.0"),
    "zero duration": (["mppt", "--duration", "0"], "ConfigError", "expected positive seconds, got 0.0"),
    "zero tuning episode": (["mppt", "--set", "tuning.seconds=0"], "ConfigError", "tuning.seconds: expected a value in (0"),
    "zero fault control sample": (["fault", "--set", "control_dt=0"], "ConfigError", "control_dt: expected a value in (0"),
    "negative learning rate": (["mppt", "--set", "controller.eta=-1"], "ConfigError", "controller.eta: expected a value in (0"),
    "unknown gradient path": (["mppt", "--set", "controller.path=ful"], "ConfigError",
                              "controller.path: unknown value 'ful'; nearest: 'full'"),
    "zero horizon": (["mppt", "--set", "controller.Np=0"], "ConfigError", "controller.Np: expected a value in [1"),
    "slips not a list": (["eig", "--set", "slips=abc"], "ConfigError", "slips: expected a list, got 'abc'"),
    "slip off the characteristic": (["eig", "--set", "slips=[0.7]"], "ConfigError",
                                    "slips[0]: slip 0.7 gives omega_r"),
    "start slip out of range": (["mppt", "--set", "plant.slip0=1.5"], "ConfigError",
                                "plant.slip0: expected a value in (-1, 1), got 1.5"),
    "bank slip out of range": (["mppt", "--set", "controller.bank_slips=[0.2, -0.5]"], "ConfigError",
                               "controller.bank_slips[1]: slip -0.5 gives omega_r"),
    "fault slip out of range": (["fault", "--set", 'scenarios=[["L3-1", 2]]'], "ConfigError",
                                "scenarios[0][1]: expected a value in (-1, 1)"),
    "wrong shape: band": (["eig", "--set", "band_hz=[0.1]"], "ConfigError", "band_hz: expected 2 items"),
    "wrong shape: scenario": (["fault", "--set", 'scenarios=[["L3-1"]]'], "ConfigError",
                              "scenarios[0]: expected 2 items"),
    "wrong shape: weights": (["mppt", "--set", "controller.W_y=1.0"], "ConfigError",
                             "controller.W_y: expected a list, got 1.0"),
    "band not increasing": (["eig", "--set", "band_hz=[3, 0.1]"], "ConfigError", "band_hz: expected 0 <= low < high"),
    "figure resistance not stepped": (["fault", "--set", "figure_resistance=0.3"], "ConfigError",
                                      "figure_resistance: expected null or one of resistances"),
    "one bisection step": (["cct", "--set", "max_evaluations=1"], "ConfigError", "max_evaluations: expected a value in [2"),
    "logdir is a file": (["mppt", "--logdir", "afile"], "LogDirError", "'afile' is a file"),
    "logdir under a file": (["eig", "--logdir", "afile/sub"], "LogDirError", "is under the file 'afile'"),
    "fault logdir under a file": (["fault", "--logdir", "afile/sub"], "LogDirError", "is under the file 'afile'"),
    "zero threads": (["mppt", "--threads", "0"], "ConfigError", "--threads: expected a positive number of threads"),
    "resume of a missing folder": (["mppt", "--resume", "no-such-run"], "CheckpointError",
                                   "--resume 'no-such-run': no such run folder"),
    "resume of a folder without a run": (["mppt", "--resume", "."], "CheckpointError", "no config.json"),
}


@pytest.mark.parametrize("name", list(CLI_CASES))
def test_cli_bad_input_exits_2_and_writes_nothing(name, work, capsys):
    argv, err_type, fragment = CLI_CASES[name]
    if "--logdir" not in argv:
        argv = argv + ["--logdir", "logs"]
    before = _tree(work)
    assert main(["run"] + argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err
    assert fragment in err, err
    assert f": {err_type}: " in err if err_type else True
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert _tree(work) == before


def test_cli_resume_with_two_controllers_is_bad_input(work, capsys):
    """``--resume`` continues one run: ``--controller all`` with it is a conflict (exit 2), and the
    run folder is left as it was."""
    run = work / "logs" / "mppt" / "r1"
    run.mkdir(parents=True)
    save_json(MPPTConfig(), run / "config.json")
    before = _tree(work)
    assert main(["run", "mppt", "--resume", str(run), "--controller", "all", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "ControllerError: --resume continues one run" in err and "adm, bdm, fixed, pi" in err
    assert _tree(work) == before


def test_reproduce_bad_input_exits_2_and_writes_nothing(work, capsys):
    before = _tree(work)
    assert main(["reproduce", "--quick", "--out", "afile/ref"]) == 2
    assert "LogDirError: --out: output folder 'afile/ref' cannot be created: it is under the file 'afile'" in capsys.readouterr().err
    assert main(["reproduce", "--quick", "--out", "ref", "--only", "eigs"]) == 2
    assert "unknown study 'eigs'; nearest: 'eig'" in capsys.readouterr().err
    assert main(["reproduce", "--quick", "--out", "ref", "--threads", "0"]) == 2
    assert "--threads: expected a positive number" in capsys.readouterr().err
    assert _tree(work) == before


# ------------------------------------------------------------------------- the Python API
def _eig(**kw):
    from trainers.studies.eig import EigConfig

    return EigConfig(logdir="logs", **kw)


def _fault(**kw):
    from trainers.studies.fault import FaultConfig

    return FaultConfig(logdir="logs", **kw)


def _cct(**kw):
    from trainers.studies.cct import CCTConfig

    return CCTConfig(logdir="logs", **kw)


def _mppt(plant=None, controller=None, run=None, tuning=None):
    return MPPTConfig(plant=plant or PlantConfig(), controller=controller or ControllerSettings(),
                      run=run or RunConfig(logdir="logs"), tuning=tuning or TuningConfig())


# (experiment, configuration factory, RunOptions keywords, error type, message fragment)
API_CASES = {
    "unknown controller": ("mppt", _mppt, {"controllers": ("lqr",)}, ControllerError, "unknown controller 'lqr'"),
    "unknown study controller": ("fault", _fault, {"controllers": ("adm-eq39",)}, ControllerError,
                                 "nearest: 'adm-eq38'"),
    "unknown case": ("mppt", lambda: _mppt(plant=PlantConfig(case="cpss")), {}, UnknownNameError,
                     "unknown case 'cpss'; nearest: 'cps'"),
    "bad case file": ("eig", lambda: _eig(case="bad.json"), {}, CaseError, "case: "),
    "unknown line": ("fault", lambda: _fault(scenarios=(("L9", 0.1),)), {}, UnknownNameError,
                     "unknown line 'L9'"),
    "unknown bus": ("cct", lambda: _cct(bus="B33"), {}, UnknownNameError, "bus: unknown bus 'B33'"),
    "unknown generator": ("eig", lambda: _eig(generator="SG1"), {}, UnknownNameError, "unknown DFIG 'SG1'"),
    "NaN learning rate": ("mppt", lambda: _mppt(controller=ControllerSettings(eta=math.nan)), {}, ConfigError,
                          "controller.eta: expected a finite number"),
    "infinite slip": ("eig", lambda: _eig(slips=(math.inf,)), {}, ConfigError, "slips[0]: expected a finite number"),
    "text for slips": ("eig", lambda: _eig(slips="abc"), {}, ConfigError, "slips: expected a list, got 'abc'"),
    "slip off the characteristic": ("fault", lambda: _fault(scenarios=(("L3-1", 0.5),)), {}, ConfigError,
                                    "scenarios[0][1]: slip 0.5 gives omega_r"),
    "zero tuning episode": ("mppt", lambda: _mppt(tuning=TuningConfig(seconds=0.0)), {}, ConfigError,
                            "tuning.seconds"),
    "negative checkpoint period": ("mppt", lambda: _mppt(run=RunConfig(logdir="logs", checkpoint_every_s=-1.0)), {},
                                   ConfigError, "run.checkpoint_every_s"),
    "zero control sample": ("fault", lambda: _fault(control_dt=0.0), {}, ConfigError, "control_dt"),
    "wrong shape": ("eig", lambda: _eig(band_hz=(0.1, 1.0, 3.0)), {}, ConfigError, "band_hz: expected 2 items"),
    "logdir is a file": ("mppt", lambda: _mppt(run=RunConfig(logdir="afile")), {}, LogDirError, "is a file"),
    "logdir under a file": ("cct", lambda: dataclasses.replace(_cct(), logdir="afile/sub"), {}, LogDirError,
                            "is under the file 'afile'"),
    "resume of a missing folder": ("mppt", _mppt, {"resume": "no-such-run"}, CheckpointError, "no such run folder"),
}


@pytest.mark.parametrize("name", list(API_CASES))
def test_api_bad_input_raises_typed_error_and_writes_nothing(name, work):
    experiment, make_cfg, opts, err_type, fragment = API_CASES[name]
    before = _tree(work)
    with pytest.raises(err_type) as info:
        get(experiment).run_fn(make_cfg(), RunOptions(progress=False, **opts))
    assert fragment in str(info.value)
    assert _tree(work) == before


def test_study_runners_validate_before_their_folder(work):
    """The studies' own runners (``run_eig``, ``run_fault``, ``run_cct``, used by ``reproduce``)
    validate before creating their output folder."""
    from trainers.studies import cct, eig, fault

    with pytest.raises(ConfigError, match="slips: expected a list"):
        eig.run_eig(_eig(slips="abc"), work / "out")
    with pytest.raises(UnknownNameError, match="unknown line 'L9'"):
        fault.run_fault(_fault(scenarios=(("L9", 0.1),)), work / "out")
    with pytest.raises(UnknownNameError, match="unknown bus 'B33'"):
        cct.run_cct(_cct(bus="B33"), work / "out")
    with pytest.raises(LogDirError, match="out_dir: output folder 'afile/x' cannot be created: it is under the file 'afile'"):
        fault.run_fault(_fault(), "afile/x")
    assert not (work / "out").exists()


def test_api_unknown_experiment_and_config_key():
    with pytest.raises(UnknownExperimentError, match="unknown experiment 'mpt'"):
        get("mpt")
    with pytest.raises(ConfigError, match="unknown configuration key plant.durration; nearest: plant.duration"):
        from_dict(MPPTConfig, {"plant": {"durration": 1.0}})


def test_validate_is_registered_and_returns_the_config_the_run_uses(work):
    """``--controller`` replaces a study's controllers in what ``validate`` returns (the run uses it)."""
    cfg = get("eig").validate(_eig(), RunOptions(controllers=("adm", "pi")))
    assert cfg.controllers == ("adm", "pi")
    assert get("fault").validate(_fault(), RunOptions(controllers=("all",))).controllers == _fault().controllers
    assert get("mppt").validate(_mppt(), RunOptions()) == _mppt()
    assert _tree(work) == {"afile": 13, "bad.json": os.path.getsize(work / "bad.json")}


# ------------------------------------------------------------------------- tuning vs a given eta
def test_a_given_eta_is_not_overridden_by_the_tuning():
    """A given ``controller.eta`` is used as it is: ``tune_rate`` keeps it and runs no calibration
    (``tuning.json`` says so); without one the tuning runs (here: disabled, the default eta)."""
    cfg = _mppt(controller=ControllerSettings(eta=0.37), tuning=TuningConfig(seconds=0.2))
    settings, report = tune_rate("adm", cfg)
    assert settings.eta == 0.37 and report["eta"] == 0.37 and report["enabled"] is False
    assert "n_updates" not in report and "given" in report["note"]
    settings, report = tune_rate("adm", _mppt(tuning=TuningConfig(enabled=False)))
    assert settings.eta == DEFAULT_ETA == report["eta"]
    assert ControllerSettings().eta is None


FAST_RUN = ["--duration", "0.05", "--set", "tuning.seconds=0.2", "--set", "run.figures=false", "--no-progress",
            "--set", "run.tensorboard=false", "--set", "controller.warm_start_s=0.0"]


def _used_eta(root):
    (run,) = (root / "mppt").iterdir()
    return (json.loads((run / "config.json").read_text())["controller"]["eta"],
            json.loads((run / "tuning.json").read_text()))


def test_config_json_says_the_given_eta(work, capsys):
    """``--set controller.eta=0.37``: the run, config.json and tuning.json all use 0.37 (no tuning)."""
    assert main(["run", "mppt", "--logdir", "a", "--set", "controller.eta=0.37"] + FAST_RUN) == 0
    used, tuning = _used_eta(work / "a")
    assert used == tuning["eta"] == 0.37 and tuning["enabled"] is False


@pytest.mark.slow
def test_config_json_says_the_tuned_eta(work, capsys):
    """Without a given eta, config.json records the tuned one (a replay of it runs the same eta)."""
    assert main(["run", "mppt", "--logdir", "b"] + FAST_RUN) == 0
    used, tuning = _used_eta(work / "b")
    assert tuning["n_updates"] > 0 and used == tuning["eta"] != DEFAULT_ETA
