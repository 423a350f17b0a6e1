"""``torchmpc bench``: the one benchmark command (smoke test of its output's structure)."""
from __future__ import annotations

import dataclasses
import re

import pytest

from trainers.benchmarks import BenchError, TARGETS, backend_kwargs, parse_sections
from trainers.cli import main


def _tables(text: str) -> dict[str, list[list[str]]]:
    """``{section title: rows of cells}`` of the command's output."""
    out, title = {}, None
    for line in text.splitlines():
        if line.startswith("### "):
            title = line[4:]
            out[title] = []
        elif title is not None and line.startswith("| ") and not line.startswith("| figure "):
            out[title].append([c.strip() for c in line.strip().strip("|").split("|")])
    return out


def test_quick_layer_and_controller_print_each_figure_beside_its_target(capsys):
    assert main(["bench", "--quick", "--only", "layer,controller"]) == 0
    text = capsys.readouterr().out
    assert re.search(r"^load average at start \(1/5/15 min\): ", text, re.M)
    assert re.search(r"^load average at end: ", text, re.M)
    assert "| figure | measured | target | verdict |" in text
    tables = _tables(text)
    layer = next(rows for title, rows in tables.items() if title.startswith("MPC layer"))
    ctrl = next(rows for title, rows in tables.items() if title.startswith("controller step"))
    assert all(len(r) == 4 for r in layer + ctrl)
    floor = next(r for r in layer if r[0].startswith("bare kernel floor"))
    # the floor solves the layer's own problem
    assert float(re.search(r"max abs dU diff vs the layer (\S+)", floor[3]).group(1)) < 1e-10
    fwd = next(r for r in layer if r[0] == "layer forward, unconstrained, batch 1")
    assert re.fullmatch(r"\d+x the floor", fwd[3])
    peer = next(r for r in layer if r[0] == "mpc.pytorch")
    assert peer[1] == "skipped" and "--peer-python" in peer[3]
    names = [f"{n}, per turbine" for n in ("1 turbine", "10 turbines", "100 turbines")]
    assert [r[0] for r in ctrl] == [f"{n}, {how}" for n in names for how in
                                    ("ADMMPC.step (with input checks)", "learn_guarded + step_trusted (the adapter's calls)")]
    for k, r in enumerate(ctrl):
        assert re.fullmatch(r"\d+\.\d us; a step \d+\.\d us \(min \d+\.\d\)", r[1])
        if k % 2:   # the target applies to the adapter's calls
            assert r[2] == f"<= {TARGETS['controller_us_per_turbine']:g} us per turbine (compiled step)"
            assert r[3] in ("met", "not met")
        else:
            assert r[2:] == ["-", "-"]


@pytest.mark.parametrize("argv", [["--only", "layer,nope"], ["--seconds", "nan"], ["--repeat", "0"],
                                  ["--peer-python", "/no/such/python"]])
def test_bad_options_exit_2_with_the_expected_value(argv, capsys):
    assert main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchmpc bench: --") and "expected" in err


def test_sections_and_backend_pass_through():
    assert parse_sections(None) == ("layer", "controller", "plant", "loop", "faults", "batch", "startup")
    assert parse_sections("learning, plant") == ("learning", "plant")
    with pytest.raises(BenchError, match="expected a comma-separated list"):
        parse_sections(",")

    @dataclasses.dataclass
    class WithBackend:
        backend: str = "torch"

    @dataclasses.dataclass
    class Without:
        eta: float = 1.0

    assert backend_kwargs(WithBackend, "compiled") == {"backend": "compiled"}
    assert backend_kwargs(Without, None) == {}
    with pytest.raises(BenchError, match="has no 'backend' option"):
        backend_kwargs(Without, "compiled")
