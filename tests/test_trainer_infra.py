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
            log.dump(k)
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


def test_concurrent_run_dirs_are_distinct(tmp_path):
    """40 threads claim a run folder of the same name at once (10 rounds): all get one, all
    distinct."""
    import threading

    n = 40
    for r in range(10):
        root = tmp_path / str(r)
        barrier = threading.Barrier(n)
        got, errors = [], []

        def start():
            barrier.wait()
            try:
                got.append(run_dir(root, "mppt", "adm", 0, stamp="20260101-000000"))
            except Exception as exc:  # noqa: BLE001 - collected for the assertion
                errors.append(exc)

        threads = [threading.Thread(target=start) for _ in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert errors == []
        assert len(set(got)) == n and all(p.is_dir() for p in got)
        assert len(list((root / "mppt").iterdir())) == n


def test_run_dir_claims_the_name_with_mkdir(tmp_path):
    """A name that does not "exist" but cannot be created (a dangling symlink, as a folder another
    process claimed between a check and a create) is skipped, not an error."""
    (tmp_path / "mppt").mkdir()
    (tmp_path / "mppt" / "20260101-000000_adm_s0").symlink_to(tmp_path / "nowhere")
    path = run_dir(tmp_path, "mppt", "adm", 0, stamp="20260101-000000")
    assert path.name == "20260101-000000_adm_s0-2" and path.is_dir()


def test_check_output_dir_refuses_files_and_creates_nothing(tmp_path):
    from trainers.logger import LogDirError
    from trainers.validation import check_output_dir

    assert check_output_dir(tmp_path / "new" / "deeper", "run.logdir") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()
    (tmp_path / "f").write_text("x")
    for bad, what in ((tmp_path / "f", "is a file"), (tmp_path / "f" / "sub", "is under the file")):
        with pytest.raises(LogDirError, match=f"^run.logdir: output folder .* {what}"):
            check_output_dir(bad, "run.logdir")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_checkpoint_holds_tensors_and_plain_containers_only(tmp_path):
    """numpy arrays, numpy scalars, tuples and a generator state survive a save and a
    ``torch.load(weights_only=True)``; load_checkpoint gives the arrays back bit for bit."""
    import numpy as np

    rng = np.random.default_rng(7)
    payload = {"x": rng.standard_normal(4), "mask": np.array([True, False]), "k": np.int64(3),
               "pair": (np.arange(2.0), None), "rng": rng.bit_generator.state, "t": torch.ones(2),
               "hist": [[0.1, 0.2], [0.3, 0.4]]}
    save_checkpoint(tmp_path, 9, payload, meta={"controller": "bdm", "config": {"a": [1, 2]}})
    raw = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert raw["format"] == "torchmpc-checkpoint-v2" and raw["meta"]["controller"] == "bdm"
    step, back = load_checkpoint(tmp_path)
    assert step == 9
    for key in ("x", "mask"):
        assert back[key].dtype == payload[key].dtype
        np.testing.assert_array_equal(back[key], payload[key])
    assert back["k"] == 3 and isinstance(back["pair"], tuple) and back["pair"][1] is None
    assert back["rng"] == payload["rng"] and back["hist"] == payload["hist"]
    with pytest.raises(TypeError, match=r"payload\.obj.*object"):
        save_checkpoint(tmp_path, 10, {"obj": object()})


def test_truncated_or_foreign_checkpoint_is_a_checkpoint_error(tmp_path):
    save_checkpoint(tmp_path, 1, {"x": torch.arange(1000.0)})
    data = (tmp_path / "latest.pt").read_bytes()
    (tmp_path / "latest.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated, damaged or foreign"):
        load_checkpoint(tmp_path)
    (tmp_path / "latest.pt").write_text("not a checkpoint\n")
    with pytest.raises(CheckpointError, match="truncated, damaged or foreign"):
        load_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_run_configs_pickle():
    import pickle

    from trainers.controller_factory import ControllerSettings
    from trainers.experiments import PlantConfig
    from trainers.studies.mppt import MPPTConfig
    from trainers.studies.cct import CCTConfig
    from trainers.studies.eig import EigConfig
    from trainers.studies.fault import FaultConfig

    for cfg in (MPPTConfig(plant=PlantConfig(duration=3.0)), ControllerSettings(kind="bdm", eta=2.5),
                EigConfig(), FaultConfig(), CCTConfig()):
        back = pickle.loads(pickle.dumps(cfg))
        assert back == cfg and type(back) is type(cfg)


def test_truncate_events_keeps_the_steps_up_to_the_cut(tmp_path):
    """The event file is cut to steps <= 9; a logger resumed there writes 10.. once each."""
    from trainers.logger import truncate_events

    with RunLogger(tmp_path) as log:
        for k in range(20):
            log.record("train/grad_norm", float(k))
            log.dump(k)
    assert truncate_events(tmp_path, 9) == 10
    assert [s for s, _ in read_scalars(tmp_path)["train/grad_norm"]] == list(range(10))
    with RunLogger(tmp_path, resume_step=14) as log:
        for k in range(15, 20):
            log.record("train/grad_norm", -float(k))
            log.dump(k)
    pts = read_scalars(tmp_path)["train/grad_norm"]
    assert [s for s, _ in pts] == list(range(10)) + list(range(15, 20))
    assert [v for _, v in pts][-1] == -19.0


def test_status_file(tmp_path):
    from trainers.logger import read_status, write_status

    write_status(tmp_path, "failed", reason="boom", time=0.5)
    st = read_status(tmp_path)
    assert st["status"] == "failed" and st["reason"] == "boom" and st["pid"] == os.getpid()
    with pytest.raises(ValueError, match="expected one of running"):
        write_status(tmp_path, "done")


def test_truncate_events_cuts_the_sub_runs_too(tmp_path):
    """A resumed log cuts the paired set-point/output and weight sub-runs at the checkpoint as
    well: every step of every series once."""
    def log_steps(log, steps):
        log.describe_run("adm", 0.01, slips=(-0.2, 0.2))
        for k in steps:
            log.record_many({"tracking/p_ref": 1.0 + k, "tracking/p_out": -1.0 - k, "weights/model_0": 0.25,
                             "weights/model_1": 0.75})
            log.dump(k)

    with RunLogger(tmp_path) as log:
        log_steps(log, range(10))
    with RunLogger(tmp_path, resume_step=4) as log:
        log_steps(log, range(5, 12))
    assert read_scalars(tmp_path / "setpoint")["tracking/adm/p"] == [(k, 1.0 + k) for k in range(12)]
    assert read_scalars(tmp_path / "output")["tracking/adm/p"] == [(k, -1.0 - k) for k in range(12)]
    assert read_scalars(tmp_path / "model_1_slip_+0.20")["weights/adm"] == [(k, 0.75) for k in range(12)]
    assert "tracking/adm/q" not in read_scalars(tmp_path / "setpoint")    # only loops whose two tags came


def test_describe_run_refuses_a_bad_step(tmp_path):
    log = RunLogger(tmp_path, tensorboard=False)
    for bad in (0.0, -0.01, float("nan"), "0.01"):
        with pytest.raises(ValueError, match="positive simulated seconds per step"):
            log.describe_run("adm", bad)


def test_image_file_adds_the_png_as_it_is(tmp_path):
    """A saved figure becomes an image event holding the file's bytes and its size; a file that
    is not a PNG is a ValueError naming it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    fig, ax = plt.subplots(figsize=(3, 2))
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "f.png", dpi=50)
    plt.close(fig)
    (tmp_path / "not.png").write_text("hello")
    with RunLogger(tmp_path / "run") as log:
        log.image_file("figures/f", tmp_path / "f.png")
        with pytest.raises(ValueError, match="not.png.*expected a PNG"):
            log.image_file("figures/g", tmp_path / "not.png")
    acc = EventAccumulator(str(tmp_path / "run"))
    acc.Reload()
    (img,) = acc.Images("figures/f")
    assert img.encoded_image_string == (tmp_path / "f.png").read_bytes()
    assert (img.width, img.height) == (150, 100)


def test_progress_shows_at_once_and_an_eta_from_the_loop_rate():
    """The bar's line is there when it is made; the ETA is the simulated time left at the rate
    measured since the loop's first update (1 s of wall time for 0.5 s simulated: 3 s left of
    2 s), unknown before any progress; a phase names what the run does."""
    import io

    from trainers.progress import SimProgress, format_eta

    class Tty(io.StringIO):
        def isatty(self):
            return True

    out, now = Tty(), [100.0]
    bar = SimProgress(2.0, label="mppt/adm", stream=out, clock=lambda: now[0])
    assert "mppt/adm starting" in out.getvalue()
    now[0] = 107.0
    bar.phase("tuning the learning rate")
    assert "tuning the learning rate (7 s)" in out.getvalue()
    now[0] = 110.0
    bar.update(0.0)                       # the loop starts: nothing to measure a rate on yet
    assert out.getvalue().rstrip().endswith("ETA --:--")
    assert bar.eta(0.5, now=111.0) == pytest.approx(3.0)
    now[0] = 111.0
    bar.update(0.5)
    assert out.getvalue().rstrip().endswith("0.50/2.00 s sim     0.5x real time  ETA 0:03")
    assert format_eta(3725) == "1:02:05" and format_eta(float("nan")) == "--:--"
    now[0] = 114.0
    bar.update(2.0)
    assert out.getvalue().rstrip().endswith("ETA 0:00")
