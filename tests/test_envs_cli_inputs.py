"""The plant commands (``pflow``, ``simulate``, ``eig``) check their inputs before any work: exit 2
with one line and nothing written for bad input, exit 1 for a failed run, 0 otherwise."""
import json
import os
from pathlib import Path

import pytest

from envs.errors import OutputPathError, exit_code
from envs.paths import check_output_path, write_atomic
from trainers.cli import main


def _tree(root: Path) -> list:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture
def area(tmp_path):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    return tmp_path


BAD_PATHS = [
    (["pflow", "--json", "{adir}"], "'{adir}': is a folder, expected a file path"),
    (["pflow", "--json", "{root}/missing/pf.json"], "its folder '{root}/missing' does not exist"),
    (["pflow", "--json", "{afile}/pf.json"], "'{afile}' is not a folder"),
    (["eig", "--json", "{adir}"], "'{adir}': is a folder, expected a file path"),
    (["eig", "--json", "{afile}/eig.json"], "'{afile}' is not a folder"),
    (["simulate", "--duration", "0.05", "--out", "{afile}"], "'{afile}' is a file, expected a folder"),
    (["simulate", "--duration", "0.05", "--out", "{afile}/run"], "cannot be created: it is under the file '{afile}'"),
]


@pytest.mark.parametrize("argv, message", BAD_PATHS)
def test_a_bad_output_path_exits_2_before_any_work_and_writes_nothing(area, argv, message, capsys):
    names = dict(root=str(area), adir=str(area / "adir"), afile=str(area / "afile"))
    before = _tree(area)
    assert main([a.format(**names) for a in argv]) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert message.format(**names) in err and err.count("\n") == 0 and "Traceback" not in err
    assert cap.out == ""  # nothing ran: no table, no summary
    assert _tree(area) == before and (area / "afile").read_text() == "x"


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="needs /proc (a folder no one can write in)")
def test_a_folder_no_one_can_write_in_is_caught_for_root_too(capsys):
    assert main(["pflow", "--json", "/proc/torchmpc-pf.json"]) == 2
    assert "cannot write in '/proc'" in capsys.readouterr().err
    assert not os.path.exists("/proc/torchmpc-pf.json")
    with pytest.raises(OutputPathError, match="cannot write in '/proc'"):
        check_output_path("/proc/torchmpc-run/sub", "dir")


@pytest.mark.parametrize("argv, message", [
    (["pflow", "--case", "rsp"], "unknown case 'rsp'; did you mean 'rps'?"),
    (["eig", "--case", "cpss"], "unknown case 'cpss'; did you mean 'cps'?"),
    (["simulate", "--case", "rps-farms", "--duration", "0.05"], "did you mean 'rps-farm'?"),
    (["simulate", "--fault", "L3-3", "--duration", "0.05"], "unknown line 'L3-3'; did you mean 'L3-2'?"),
    (["simulate", "--duration", "-1"], "--duration must be a positive number"),
])
def test_unknown_names_and_bad_values_exit_2_with_the_nearest_name(argv, message, capsys, tmp_path):
    out = tmp_path / "out"
    extra = ["--out", str(out)] if argv[0] == "simulate" else ["--json", str(out)]
    assert main(argv + extra) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["pflow", "eig", "simulate"])
def test_a_case_file_with_a_typo_exits_2_naming_the_key_and_the_nearest_name(command, tmp_path, capsys):
    from envs.case import load_case

    d = load_case("rps").to_dict()
    d["generators"][0]["exciter"] = {"kaa": 50.0}
    path = tmp_path / "typo.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "out"
    extra = ["--out", str(out), "--duration", "0.05"] if command == "simulate" else ["--json", str(out)]
    assert main([command, "--case", str(path), *extra]) == 2
    err = capsys.readouterr().err
    assert "generators[0].exciter.kaa" in err and "did you mean 'ka'?" in err
    assert _tree(tmp_path) == ["typo.json"]


def test_a_run_time_failure_exits_1_and_writes_nothing(tmp_path, capsys):
    from envs.case import load_case

    d = load_case("rps").to_dict()
    for ld in d["loads"]:
        ld["mw"] *= 8  # no power-flow solution
    path = tmp_path / "heavy.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "pf.json"
    assert main(["pflow", "--case", str(path), "--json", str(out)]) == 1
    assert "power flow" in capsys.readouterr().err
    assert not out.exists() and _tree(tmp_path) == ["heavy.json"]


def test_simulate_creates_its_folder_only_after_the_run(tmp_path, capsys):
    out = tmp_path / "new" / "run"
    assert main(["simulate", "--duration", "0.02", "--out", str(out)]) == 0
    assert sorted(os.listdir(out)) == ["summary.json", "trajectory.npz"]  # no temporary file left
    # a step outside the stability region is bad input: exit 2, nothing created
    out2 = tmp_path / "other"
    assert main(["simulate", "--duration", "0.02", "--dt", "0.05", "--out", str(out2)]) == 2
    assert "--dt 0.05" in capsys.readouterr().err and not out2.exists()


def test_check_output_path_accepts_what_can_be_written_and_creates_nothing(tmp_path):
    assert check_output_path(tmp_path / "x.json", "file") == tmp_path / "x.json"
    assert check_output_path(tmp_path, "dir") == tmp_path
    assert check_output_path(tmp_path / "a" / "b", "dir") == tmp_path / "a" / "b"
    assert os.listdir(tmp_path) == []
    with pytest.raises(OutputPathError, match="expected a path"):
        check_output_path("", "file")
    with pytest.raises(ValueError, match="kind"):
        check_output_path(tmp_path, "folder")


def test_write_atomic_leaves_nothing_when_the_writer_fails(tmp_path):
    target = tmp_path / "doc.json"
    target.write_text("old")

    def failing(tmp):
        Path(tmp).write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomic(target, failing)
    assert target.read_text() == "old" and os.listdir(tmp_path) == ["doc.json"]
    write_atomic(target, lambda tmp: Path(tmp).write_text("new"))
    assert target.read_text() == "new" and os.listdir(tmp_path) == ["doc.json"]


def test_exit_codes_of_the_typed_errors():
    import numpy as np

    from envs.errors import CaseError, PowerFlowError, SimulationError, SingularNetworkError, UnknownNameError

    assert [exit_code(e("x")) for e in (CaseError, UnknownNameError, OutputPathError, ValueError)] == [2] * 4
    assert [exit_code(e("x")) for e in (PowerFlowError, SimulationError, SingularNetworkError,
                                         np.linalg.LinAlgError, OSError)] == [1] * 5
