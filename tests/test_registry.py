"""trainers/registry.py: controllers and studies registered in one place, read by the command line."""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import numpy as np
import pytest

from trainers import registry
from trainers.adapter import Adapter
from trainers.cli import main
from trainers.controller_factory import ControllerError, ControllerSettings


class HoldAdapter(Adapter):
    """The worked example of trainers/README.md: every external input held at the operating point."""

    def __init__(self, kind, env):
        self.kind = kind
        self.generators = list(env.plant.external)
        self._action = env.plant.action0.copy()
        self._info = {"weights": None, "loss": None, "innovations": None, "grad_norm": math.nan,
                      "skipped": 0, "skipped_nonfinite": 0, "skipped_limit": 0, "updates": 0}

    def act(self, obs):
        return self._action


@pytest.fixture
def hold():
    registry.register_controller("hold", label="hold", description="the operating-point rotor voltage, held")(
        lambda kind, env, settings, case=None: HoldAdapter(kind, env))
    yield "hold"
    registry.unregister_controller("hold")


def _help(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    return capsys.readouterr().out


def test_the_built_in_controllers_are_registered():
    assert registry.controller_names() == ("adm", "bdm", "fixed", "pi", "avr-pss")
    assert registry.controller_names("dfig") == ("adm", "bdm", "fixed", "pi")
    assert registry.controller_names("sg") == ("adm", "bdm", "fixed", "avr-pss")
    assert registry.controller("pi").builtin and not registry.controller("adm").builtin
    with pytest.raises(ControllerError, match="unknown controller 'admm'; nearest: 'adm'"):
        registry.controller("admm")


def test_a_registered_controller_is_in_the_help_the_list_all_and_the_settings(hold, capsys):
    assert "adm, bdm, fixed, pi, avr-pss, hold" in " ".join(_help("run", capsys).split())
    assert main(["list"]) == 0
    assert re.search(r"^hold +hold: the operating-point rotor voltage, held$", capsys.readouterr().out, re.M)
    assert ControllerSettings(kind="hold").kind == "hold"
    from trainers.validation import expand_controllers

    assert "hold" in expand_controllers(("all",), default=("adm",), every=registry.controller_names("dfig"))


def test_a_registered_controller_runs_in_mppt(hold, tmp_path, capsys):
    """``torchmpc run mppt --controller hold``: the run folder, its metrics and the summary row."""
    rc = main(["run", "mppt", "--controller", "hold", "--duration", "0.2", "--logdir", str(tmp_path),
               "--set", "plant.wind=constant", "--set", "run.figures=false", "--set", "run.tensorboard=false",
               "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| hold |" in out
    (run,) = (tmp_path / "mppt").iterdir()
    m = json.loads((run / "metrics.json").read_text())
    assert m["controller"] == "hold" and m["steps"] == 20 and not m["terminated"]
    assert json.loads((run / "config.json").read_text())["controller"]["kind"] == "hold"


def test_unknown_controller_after_unregistering():
    registry.register_controller("gone", label="gone", description="registered, then removed")(lambda *a, **k: None)
    assert ControllerSettings(kind="gone").kind == "gone"
    registry.unregister_controller("gone")
    with pytest.raises(ControllerError, match="controller kind"):
        ControllerSettings(kind="gone")


def test_registration_rejects_bad_names_and_machines():
    with pytest.raises(ValueError, match="other than 'all'"):
        registry.register_controller("all", label="x", description="x")
    with pytest.raises(ValueError, match="machines"):
        registry.register_controller("x", label="x", description="x", machines=("hvdc",))
    with pytest.raises(TypeError, match="dataclass"):
        registry.register("x", "x", dict, lambda c, o: [], lambda c, o: c)


@dataclass(frozen=True)
class EchoConfig:
    value: float = 1.0


def test_a_registered_study_is_listed_and_runs(capsys):
    """A study registered by the decorator appears in ``torchmpc list``, its config takes
    ``--set`` and ``torchmpc run`` validates, then runs it."""
    seen = []

    def validate(cfg, opts):
        if cfg.value < 0:
            raise ValueError(f"value: expected >= 0, got {cfg.value}")
        return cfg

    @registry.register_study("echo-test", "prints its value", EchoConfig, validate)
    def run_echo(cfg, opts):
        seen.append(cfg.value)
        return []

    try:
        assert main(["list"]) == 0
        assert re.search(r"^echo-test +prints its value$", capsys.readouterr().out, re.M)
        assert main(["run", "echo-test", "--set", "value=2.5"]) == 0 and seen == [2.5]
        assert main(["run", "echo-test", "--set", "value=-1"]) == 2 and seen == [2.5]
        assert "value: expected >= 0" in capsys.readouterr().err
    finally:
        registry.unregister("echo-test")
    assert "echo-test" not in registry.names()


def test_studies_are_found_in_the_studies_package():
    assert set(registry.names()) >= {"eig", "mppt", "fault", "cct", "soak"}


def test_make_controller_builds_the_registered_kind(hold):
    from envs.env import RPSEnv
    from trainers.controller_factory import make_controller

    env = RPSEnv("rps", duration=0.02, control_dt=0.01, external=["WF"])
    ad = make_controller("hold", env)
    assert isinstance(ad, HoldAdapter)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(ad.act(obs), env.plant.action0)


def test_the_docs_controller_table_is_the_registry():
    """trainers/README.md shows the registered controllers as ``controller_table()`` prints them."""
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "trainers" / "README.md").read_text()
    assert registry.controller_table() in text


def test_fixed_controller_is_bdm_mpc_with_uniform_weights_held():
    """``fixed``: BDM-MPC's multiple-model MPC whose weights stay at the bank's uniform average
    through a closed-loop run (the Bayesian update would move them); BDM-MPC itself moves."""
    import warnings

    from envs.env import RPSEnv
    from trainers.controller_factory import make_controller
    from trainers.loop import run_episode

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        runs = {}
        for kind in ("fixed", "bdm"):
            env = RPSEnv("rps", duration=0.2, control_dt=0.01, external=["WF"], slip=0.1, wind="turbulent")
            runs[kind] = run_episode(env, make_controller(kind, env), None, seed=1, checkpoint_every_s=0.0)
    assert runs["fixed"].metrics["final_weights"] == [[0.2] * 5]
    assert runs["bdm"].metrics["final_weights"] != [[0.2] * 5]
    assert runs["fixed"].metrics["steps"] == 20 and not runs["fixed"].metrics["terminated"]
