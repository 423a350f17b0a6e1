"""The package installs, imports and exposes its command line."""
import subprocess
import sys

import pytest

import torchmpc
from trainers.cli import build_parser, main


def test_version_is_a_string():
    assert isinstance(torchmpc.__version__, str) and torchmpc.__version__.count(".") == 2


def test_cli_lists_the_plant_commands():
    help_text = build_parser().format_help()
    for name in ("pflow", "simulate", "eig"):
        assert name in help_text


def test_cli_without_command_prints_help_and_returns_2(capsys):
    assert main([]) == 2
    assert "usage" in capsys.readouterr().out


def test_unknown_command_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "trainers.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "torchmpc" in out.stdout
