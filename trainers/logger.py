"""Run folders and the logging facade in front of TensorBoard.

A run lives in ``<logdir>/<experiment>/<YYYYmmdd-HHMMSS>_<controller>_s<seed>/`` (claimed
atomically, :func:`run_dir`) and holds the TensorBoard event file, ``config.json``,
``metrics.json``, ``status.json`` (:func:`write_status`) and checkpoints. Tags follow one scheme:

=================  ==========================================================
prefix             what
=================  ==========================================================
``weights/``       ``weights/model_<j>``: the weight of bank model j
``tracking/``      set points, outputs and their errors (P and Q)
``model/``         the mismatch E(k) and per-model innovations
``plant/``         slip, terminal voltage, Vdc, wind speed
``train/``         gradient norm, skipped updates
=================  ==========================================================

:class:`RunLogger` buffers ``record(tag, value)`` calls and writes them with ``dump(step)``
(``step`` is the control-sample index; the simulated time is logged as wall time so TensorBoard's
"relative" axis shows seconds of simulated time). ``add_scalars`` is never used: it makes one run
directory per key.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping

TAG_PREFIXES = ("weights/", "tracking/", "model/", "plant/", "train/", "study/")


class LogDirError(OSError):
    """The run folder cannot be created (``logdir`` is a file, not writable, ...)."""


def run_dir(logdir: str | Path, experiment: str, controller: str, seed: int, stamp: str | None = None) -> Path:
    """The folder of one run, ``<logdir>/<experiment>/<stamp>_<controller>_s<seed>``, created.

    The folder is claimed with one atomic ``os.mkdir``: if the name is taken (two runs in the same
    second, or concurrent starts), the next free suffix ``-2``, ``-3``... is claimed the same way,
    so concurrent callers always get distinct folders.

    Raises
    ------
    LogDirError
        The folder cannot be created; the message names it and the reason.
    """
    stamp = stamp or time.strftime("%Y%m%d-%H%M%S")
    base = Path(logdir) / experiment / f"{stamp}_{controller}_s{seed}"
    path, k = base, 1
    try:
        base.parent.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                os.mkdir(path)
                return path
            except FileExistsError:
                k += 1
                path = base.with_name(f"{base.name}-{k}")
    except OSError as exc:
        raise LogDirError(f"cannot create the run folder {path} under logdir {str(logdir)!r}: "
                          f"{exc.strerror or exc} (expected a writable directory)") from exc


def custom_scalars_layout(n_models: int | None = None) -> dict:
    """The TensorBoard custom-scalars layout: all model weights on one chart, set point vs output."""
    return {
        "ADM-MPC": {
            "model weights": ["Multiline", [r"weights/model_\d+"]],
            "active power: set point vs output": ["Multiline", [r"tracking/p_(ref|out)$"]],
            "reactive power: set point vs output": ["Multiline", [r"tracking/q_(ref|out)$"]],
            "tracking errors": ["Multiline", [r"tracking/.*_err$"]],
            "model mismatch": ["Multiline", [r"model/.*"]],
        },
        "plant": {
            "slip and speed": ["Multiline", [r"plant/(slip|omega).*"]],
            "voltages": ["Multiline", [r"plant/v.*"]],
        },
    }


class RunLogger:
    """Logging facade: ``record`` scalars, ``dump`` them at a step, ``close`` at the end.

    Parameters
    ----------
    path:
        The run folder (see :func:`run_dir`).
    tensorboard:
        Write TensorBoard events (default True). With False only ``metrics.json`` and the
        in-memory history are kept (useful in tests).
    resume_step:
        Continue the log of a run resumed from its checkpoint at this step: the event files
        already in ``path`` are cut to the steps up to ``resume_step`` first
        (:func:`truncate_events`), so the resumed run writes every later step exactly once; the
        custom-scalars layout is already there and is not written again.
    """

    def __init__(self, path: str | Path, tensorboard: bool = True, flush_secs: int = 10,
                 resume_step: int | None = None):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._pending: dict[str, float] = {}
        self._writer = None
        self._closed = False
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            if resume_step is not None:
                truncate_events(self.path, resume_step)
            # max_queue: a full queue blocks the loop on the writer thread (measured: ~8 % of an mppt run
            # at the default 10); the events still reach the file every flush_secs
            self._writer = SummaryWriter(log_dir=str(self.path), flush_secs=flush_secs, max_queue=1000)
            if resume_step is None:
                self._writer.add_custom_scalars(custom_scalars_layout())

    # -- scalars -------------------------------------------------------------------------------
    def record(self, tag: str, value: float) -> None:
        """Buffer one scalar; the tag must start with one of :data:`TAG_PREFIXES`."""
        if not tag.startswith(TAG_PREFIXES):
            raise ValueError(f"tag {tag!r} does not follow the scheme; it must start with one of {TAG_PREFIXES}")
        self._pending[tag] = float(value)

    def record_many(self, values: Mapping[str, float]) -> None:
        for tag, value in values.items():
            self.record(tag, value)

    def dump(self, step: int, sim_time: float | None = None) -> None:
        """Write the buffered scalars at ``step``; non-finite values are written as NaN, not dropped."""
        if self._writer is not None and self._pending:
            walltime = None if sim_time is None else float(sim_time)
            vals = [(tag, value if math.isfinite(value) else float("nan")) for tag, value in self._pending.items()]
            fw = getattr(self._writer, "_get_file_writer", None)
            if fw is not None:
                # one event holding every scalar of this step (the format add_scalar writes, one
                # Summary.Value per tag; ~25x fewer events and protobuf objects than a call per tag)
                from tensorboard.compat.proto.summary_pb2 import Summary

                summ = Summary(value=[Summary.Value(tag=tag, simple_value=v) for tag, v in vals])
                fw().add_summary(summ, step, walltime)
            else:   # pragma: no cover - another SummaryWriter implementation
                for tag, v in vals:
                    self._writer.add_scalar(tag, v, step, walltime=walltime)
        self._pending.clear()

    # -- text, figures, metrics ----------------------------------------------------------------
    def text(self, tag: str, markdown: str, step: int = 0) -> None:
        if self._writer is not None:
            self._writer.add_text(tag, markdown, step)

    def figure(self, tag: str, fig: Any, step: int = 0) -> None:
        """Add a matplotlib figure as an image (and close it)."""
        if self._writer is not None:
            self._writer.add_figure(tag, fig, step, close=True)

    def write_json(self, name: str, data: Mapping[str, Any]) -> Path:
        """Write ``data`` as JSON into the run folder atomically (temp file then rename)."""
        target = self.path / name
        tmp = target.with_suffix(target.suffix + ".tmp")
        tmp.write_text(json.dumps(jsonable(data), indent=2, sort_keys=True) + "\n")
        tmp.replace(target)
        return target

    def write_status(self, status: str, **fields: Any) -> Path:
        """Write ``status.json`` (:func:`write_status`)."""
        return write_status(self.path, status, **fields)

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """Flush and close the event file; safe to call twice."""
        if not self._closed:
            self._pending.clear()
            if self._writer is not None:
                self._writer.flush()
                self._writer.close()
            self._closed = True

    def __enter__(self) -> "RunLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: the values of ``status.json``'s ``status``
RUN_STATUSES = ("running", "completed", "failed", "interrupted")


def write_status(folder: str | Path, status: str, **fields: Any) -> Path:
    """Write ``<folder>/status.json`` atomically: ``{"status": status, "updated": <UTC ISO time>,
    "pid": <this process>, **fields}``.

    ``status`` is one of :data:`RUN_STATUSES`: ``running`` (written when the run starts; a run
    killed without a chance to clean up keeps it), ``completed``, ``failed`` (an error ended the
    run; ``reason`` names it) or ``interrupted`` (Ctrl-C; resumable from its checkpoint).
    """
    if status not in RUN_STATUSES:
        raise ValueError(f"run status {status!r}: expected one of {', '.join(RUN_STATUSES)}")
    data = {"status": status, "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "pid": os.getpid(),
            **fields}
    from envs.paths import write_atomic

    target = Path(folder) / "status.json"
    text = json.dumps(jsonable(data), indent=2, sort_keys=True) + "\n"
    write_atomic(target, lambda tmp: Path(tmp).write_text(text))
    return target


def read_status(folder: str | Path) -> dict:
    """``status.json`` of a run folder (:func:`write_status`)."""
    return json.loads((Path(folder) / "status.json").read_text())


def truncate_events(folder: str | Path, last_step: int) -> int:
    """Cut the TensorBoard event files in ``folder`` to the summaries at steps ``<= last_step``.

    Each file that holds a later summary is rewritten atomically (temporary file, fsync, rename)
    with every other record as it was; a record cut short by a killed writer ends the file.
    Returns the number of summaries removed.
    """
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    from envs.paths import write_atomic

    removed = 0
    for path in sorted(Path(folder).glob("events.out.tfevents.*")):
        if not path.is_file() or path.name.endswith(".tmp"):
            continue
        keep, cut = [], 0
        for raw in RawEventFileLoader(str(path)).Load():
            ev = Event.FromString(raw)
            if ev.HasField("summary") and ev.step > last_step:
                cut += 1
            else:
                keep.append(raw)
        if not cut:
            continue
        def write(tmp, keep=keep):
            with open(tmp, "wb") as fh:
                rw = RecordWriter(fh)
                for raw in keep:
                    rw.write(raw)
        write_atomic(path, write)
        removed += cut
    return removed


def jsonable(obj: Any) -> Any:
    """Convert numpy/torch scalars and arrays, tuples and non-finite floats for JSON."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def read_scalars(path: str | Path) -> dict[str, list[tuple[int, float]]]:
    """Read every scalar of a run folder back: ``{tag: [(step, value), ...]}``, all points kept, in
    step order (a resumed run's event file can be read before the first one: files written in
    the same second are ordered by the writer's process id and counter)."""
    from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator

    acc = EventAccumulator(str(path), size_guidance={SCALARS: 0})
    acc.Reload()
    return {tag: sorted(((e.step, e.value) for e in acc.Scalars(tag)), key=lambda p: p[0])
            for tag in acc.Tags()["scalars"]}
