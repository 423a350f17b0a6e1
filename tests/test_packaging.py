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


def test_python_dash_m_torchmpc_is_the_command_line():
    out = subprocess.run([sys.executable, "-m", "torchmpc", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "torchmpc" in out.stdout, out.stderr


def test_package_ships_its_license_and_type_marker():
    import configparser
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    assert "MIT License" in (root / "LICENSE").read_text()
    assert (Path(torchmpc.__file__).parent / "py.typed").is_file()
    cfg = configparser.ConfigParser()
    cfg.read(root / "setup.cfg")
    assert "py.typed" in cfg["options.package_data"]["torchmpc"]
    # filterpy is a test oracle only: not a runtime dependency
    assert "filterpy" not in cfg["options"]["install_requires"] and "filterpy" in cfg["options.extras_require"]["test"]
