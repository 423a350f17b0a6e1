"""Run infrastructure: configuration round trip and overrides, TensorBoard logging read back,
atomic checkpoints, the SIGINT guard."""
import json
import os
import signal
from dataclasses import dataclass, field

import pytest
import torch

from trainers.checkpoint import CheckpointError, InterruptGuard, load_checkpoint, save_checkpoint
from trainers.config import ConfigError, apply_overrides, from_dict, load_json, markdown_table, save_json
from trainers.logger import RunLogger, read_scalars, run_dir


@dataclass(frozen=True)
class Inner:
    eta: float = 0.1
    """learning rate"""
    slips: tuple[float, ...] = (0.2, 0.1)
    path: str = "paper"


@dataclass(frozen=True)
class Outer:
    seed: int = 0
    duration: float = 1.0
    verbose: bool = False
    inner: Inner = field(default_factory=Inner)
    note: str | None = None


def test_config_round_trip_through_json(tmp_path):
    cfg = Outer(seed=3, inner=Inner(eta=0.5, slips=(0.2, -0.2)))
    save_json(cfg, tmp_path / "c.json")
    back = load_json(Outer, tmp_path / "c.json")
    assert back == cfg
    assert isinstance(back.inner.slips, tuple)


def test_config_overrides_parse_values_and_nesting():
    cfg = apply_overrides(Outer(), ["inner.eta=0.02", "seed=7", "inner.path=full", "verbose=true", "duration=2"])
    assert cfg.inner.eta == 0.02 and cfg.seed == 7 and cfg.inner.path == "full" and cfg.verbose is True
    assert isinstance(cfg.duration, float) and cfg.duration == 2.0


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"sead": 1}, "sead"),
        ({"seed": "one"}, "seed"),
        ({"inner": {"eta": "fast"}}, "inner.eta"),
        ({"inner": {"what": 1}}, "inner.what"),
        ({"verbose": 1}, "verbose"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_config_errors_name_the_key(data, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        from_dict(Outer, data)


def test_bad_override_is_a_config_error():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(Outer(), ["seed"])
    with pytest.raises(ConfigError, match="nope"):
        apply_overrides(Outer(), ["inner.nope=1"])


def test_markdown_table_lists_dotted_keys():
    table = markdown_table(Outer())
    assert "| `inner.eta` | `0.1` |" in table and "| `seed` | `0` |" in table


def test_run_dir_naming_and_uniqueness(tmp_path):
    a = run_dir(tmp_path, "mppt", "adm", 3, stamp="20260101-000000")
    b = run_dir(tmp_path, "mppt", "adm", 3, stamp="20260101-000000")
    assert a.name == "20260101-000000_adm_s3" and a.parent.name == "mppt"
    assert b != a and b.exists()


def test_logged_scalars_read_back_with_every_point(tmp_path):
    n = 12000  # above EventAccumulator's default reservoir of 10 000
    with RunLogger(tmp_path) as log:
        for k in range(n):
            log.record("weights/model_0", 0.5)
            log.record("weights/model_1", 0.5 + k)
            if k % 2 == 0:
                log.record("tracking/p_err", -k)
            log.dump(k, sim_time=k * 1e-3)
    scalars = read_scalars(tmp_path)
    assert len(scalars["weights/model_0"]) == n
    assert len(scalars["tracking/p_err"]) == n // 2
    steps, values = zip(*scalars["weights/model_1"])
    assert steps[-1] == n - 1 and values[-1] == pytest.approx(0.5 + n - 1)


def test_non_finite_scalars_are_written_as_nan(tmp_path):
    import math

    with RunLogger(tmp_path) as log:
        for k, v in enumerate((1.0, float("inf"), float("nan"), -2.0)):
            log.record("train/grad_norm", v)
            log.dump(k)
    vals = [v for _, v in read_scalars(tmp_path)["train/grad_norm"]]
    assert vals[0] == 1.0 and math.isnan(vals[1]) and math.isnan(vals[2]) and vals[3] == -2.0


def test_tags_outside_the_scheme_are_refused(tmp_path):
    log = RunLogger(tmp_path, tensorboard=False)
    with pytest.raises(ValueError, match="scheme"):
        log.record("loss", 1.0)


def test_metrics_json_is_atomic_and_jsonable(tmp_path):
    log = RunLogger(tmp_path, tensorboard=False)
    path = log.write_json("metrics.json", {"a": torch.tensor(1.5), "b": (1, 2), "c": float("nan")})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [1, 2], "c": None}
    assert not list(tmp_path.glob("*.tmp"))


def test_checkpoint_round_trip_keeps_newest(tmp_path):
    for step in range(5):
        save_checkpoint(tmp_path, step, {"x": torch.arange(3) + step, "rng": step}, keep=2)
    assert sorted(p.name for p in tmp_path.glob("ckpt_*.pt")) == ["ckpt_000000003.pt", "ckpt_000000004.pt"]
    step, payload = load_checkpoint(tmp_path)
    assert step == 4 and torch.equal(payload["x"], torch.arange(3) + 4)


def test_missing_or_foreign_checkpoint_is_an_error(tmp_path):
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path)
    torch.save({"hello": 1}, tmp_path / "latest.pt")
    with pytest.raises(CheckpointError, match="not a torchmpc checkpoint"):
        load_checkpoint(tmp_path)


def test_interrupt_guard_turns_sigint_into_a_flag():
    before = signal.getsignal(signal.SIGINT)
    with InterruptGuard() as guard:
        assert not guard.stop
        os.kill(os.getpid(), signal.SIGINT)
        assert guard.stop
    assert signal.getsignal(signal.SIGINT) is before
