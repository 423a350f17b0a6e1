"""Run folders and the logging facade in front of TensorBoard.

A run lives in ``<logdir>/<experiment>/<YYYYmmdd-HHMMSS>_<controller>_s<seed>/`` (claimed
atomically, :func:`run_dir`) and holds the TensorBoard event file, ``config.json``,
``metrics.json``, ``status.json`` (:func:`write_status`) and checkpoints. Tags follow one scheme:

=================  ==========================================================
prefix             what
=================  ==========================================================
``weights/``       ``weights/model_<j>``: the weight of bank model j
``tracking/``      set points, outputs and their errors (P and Q), the RMS errors
``model/``         the mismatch E(k) and per-model innovations
``plant/``         slip, terminal voltage, Vdc, wind speed
``train/``         gradient norm, skipped updates
``study/``         summary scalars of a study
=================  ==========================================================

:class:`RunLogger` buffers ``record(tag, value)`` calls and writes them with ``dump(step)``
(``step`` is the control-sample index; every event carries the real wall time). ``add_scalars``
is never used: the run's tags stay in the run folder's own event file, where
:func:`read_scalars` reads them back.

What TensorBoard shows (:meth:`RunLogger.describe_run`, :func:`custom_scalars_layout`): a
section titled by the controller (``ADM-MPC``, ``BDM-MPC``, ``PI``, ...) holds, for each loop, the
set point and the output in one chart as two series of their own colour, and one chart of every
bank weight, one series per model named by its slip. TensorBoard colours a chart's series by run,
so these series live in sub-runs of the run folder: ``setpoint/`` and ``output/`` hold the tag
``tracking/<controller>/<loop>`` (:data:`PAIRS`), ``model_<j>_slip_<s>/`` holds
``weights/<controller>``. The other sections are shared by every run of a log folder, one
quantity and unit per chart: tracking errors (pu), terminal voltage (pu), Vdc (V), slip, wind
(m/s), model mismatch, learning. Each chart title states the step's length in simulated seconds.
:meth:`RunLogger.hparams` adds the run's configuration as an HParams entry whose metrics are
:data:`HPARAM_METRICS`, the RMS tracking errors; :meth:`RunLogger.image_file` adds a saved figure
as an image.
"""
from __future__ import annotations

import json
import math
import os
import re
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

TAG_PREFIXES = ("weights/", "tracking/", "model/", "plant/", "train/", "study/")

#: the loops whose set point and output one chart shows: ``loop: (set-point tag, output tag)``
PAIRS = {"p": ("tracking/p_ref", "tracking/p_out"), "q": ("tracking/q_ref", "tracking/q_out"),
         "p_mppt": ("plant/pref", "plant/p_total")}
#: the sub-runs (folders in the run folder) of the paired series
SETPOINT_RUN, OUTPUT_RUN = "setpoint", "output"
#: the HParams metrics: the RMS tracking errors of the run (pu), logged at its last step
HPARAM_METRICS = ("tracking/p_rmse", "tracking/q_rmse")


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


def controller_label(kind: str) -> str:
    """The controller's name as tables, figures and TensorBoard sections print it (``adm`` ->
    ``ADM-MPC``; a kind without a label: the kind itself)."""
    from trainers.studies.fault_report import LABELS

    return LABELS.get(kind, kind)


def weight_run(j: int, slip: float) -> str:
    """The sub-run of bank model ``j`` at ``slip`` in the weights chart: ``model_<j>_slip_<slip>``
    (``model_0_slip_-0.20``; a slip with more digits keeps them all)."""
    text = f"{slip:+.2f}" if abs(slip - round(slip, 2)) < 1e-12 else f"{slip:+g}"
    return f"model_{j}_slip_{text}"


def custom_scalars_layout(controller: str, step_s: float, slips: Sequence[float] = (), dfig: bool = True) -> dict:
    """The TensorBoard custom-scalars layout of a run of ``controller`` (module docstring).

    ``step_s``: simulated seconds per step (the control interval), stated in every chart title;
    ``slips``: the bank's model slips (none: no weights chart); ``dfig``: a DFIG run (the MPPT
    chart, Vdc and wind). The section titled by the controller has one chart per loop of
    :data:`PAIRS` (set point and output as the sub-runs ``setpoint`` and ``output``) and the
    weights chart (one sub-run per model, :func:`weight_run`); the other sections are shared by
    every run of a log folder.
    """
    x = f" [step = {step_s:g} s simulated]"
    esc = re.escape(controller)
    own = {f"P (pu): set point and output{x}": ["Multiline", [rf"^tracking/{esc}/p$"]],
           f"Q (pu): set point and output{x}": ["Multiline", [rf"^tracking/{esc}/q$"]]}
    if dfig:
        own[f"MPPT (pu): set point Pref and output P = Ps + Pr{x}"] = ["Multiline", [rf"^tracking/{esc}/p_mppt$"]]
    if len(slips):
        own[f"weights of the bank models, one series per model slip{x}"] = ["Multiline", [rf"^weights/{esc}$"]]
    plant = {f"terminal voltage vt (pu){x}": ["Multiline", [r"^plant/vt$"]],
             f"slip 1 - omega_r (pu){x}": ["Multiline", [r"^plant/slip$"]]}
    if dfig:
        plant[f"DC-link voltage Vdc (V){x}"] = ["Multiline", [r"^plant/vdc$"]]
        plant[f"wind speed (m/s){x}"] = ["Multiline", [r"^plant/wind$"]]
    return {
        controller_label(controller): own,
        "tracking errors, every run": {
            f"P error Psref - Ps (pu){x}": ["Multiline", [r"^tracking/p_err(_farm)?$"]],
            f"Q error Qsref - Qs (pu){x}": ["Multiline", [r"^tracking/q_err(_farm)?$"]],
            f"RMS tracking errors of the run (pu){x}": ["Multiline", [r"^tracking/(p|q)_rmse$"]],
        },
        "plant, every run": plant,
        "model and learning, every run": {
            f"model mismatch E(k){x}": ["Multiline", [r"^model/mismatch(_farm)?$"]],
            f"innovations ||y - yhat_j|| (pu){x}": ["Multiline", [r"^model/innovation_\d+$"]],
            f"gradient norm{x}": ["Multiline", [r"^train/grad_norm$"]],
            f"skipped updates and QP fallbacks (counts){x}": ["Multiline", [r"^train/(skipped|qp_fallback)$"]],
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
        already in ``path`` and its sub-runs are cut to the steps up to ``resume_step`` first
        (:func:`truncate_events`), so the resumed run writes every later step exactly once; the
        custom-scalars layout and the HParams entry are already there and are not written again.
    """

    def __init__(self, path: str | Path, tensorboard: bool = True, flush_secs: int = 10,
                 resume_step: int | None = None):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._pending: dict[str, float] = {}
        self._writer: Any = None
        self._subs: dict[str, _EventFile] = {}
        self._flush_secs = flush_secs
        self._resuming = resume_step is not None
        self._controller: Optional[str] = None
        self._weight_runs: tuple[str, ...] = ()
        self._closed = False
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            if resume_step is not None:
                truncate_events(self.path, resume_step)
            # max_queue: a full queue blocks the loop on the writer thread (measured: ~8 % of an mppt run
            # at the default 10); the events still reach the file every flush_secs
            self._writer = SummaryWriter(log_dir=str(self.path), flush_secs=flush_secs, max_queue=1000)

    # -- what the run is -----------------------------------------------------------------------
    def describe_run(self, controller: str, step_s: float, slips: Sequence[float] = (), dfig: bool = True) -> None:
        """Name the run's controller, its step length (simulated s) and its bank's model slips.

        From now on :meth:`dump` also writes the paired series of :data:`PAIRS` and the weights
        into their sub-runs (module docstring); a new log gets the custom-scalars layout
        (:func:`custom_scalars_layout`).
        """
        if not (isinstance(step_s, (int, float)) and math.isfinite(step_s) and step_s > 0):
            raise ValueError(f"step_s: expected the positive simulated seconds per step, got {step_s!r}")
        self._controller = str(controller)
        self._weight_runs = tuple(weight_run(j, float(s)) for j, s in enumerate(slips))
        if self._writer is not None and not self._resuming:
            self._writer.add_custom_scalars(custom_scalars_layout(self._controller, float(step_s), slips, dfig))

    def hparams(self, values: Mapping[str, Any], metrics: Sequence[str] = HPARAM_METRICS) -> None:
        """Add the run's HParams entry: ``values`` (flat ``{name: value}``, e.g. the dotted keys of
        the configuration) and the scalar tags ``metrics`` whose last values TensorBoard shows
        beside them. Numbers, strings and booleans are kept; anything else (None, lists,
        infinities) is written as its JSON text. A resumed log has it already."""
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        if self._writer is None or self._resuming:
            return
        hp = {str(k): _hparam_value(v) for k, v in values.items()}
        experiment, start, _end = hparams_summaries(hp, {m: math.nan for m in metrics})
        fw = self._writer.file_writer
        fw.add_summary(experiment)
        fw.add_summary(start)

    # -- scalars -------------------------------------------------------------------------------
    def record(self, tag: str, value: float) -> None:
        """Buffer one scalar; the tag must start with one of :data:`TAG_PREFIXES`."""
        if not tag.startswith(TAG_PREFIXES):
            raise ValueError(f"tag {tag!r} does not follow the scheme; it must start with one of {TAG_PREFIXES}")
        self._pending[tag] = float(value)

    def record_many(self, values: Mapping[str, float]) -> None:
        for tag, value in values.items():
            self.record(tag, value)

    def dump(self, step: int) -> None:
        """Write the buffered scalars at ``step`` with the wall time of now; non-finite values are
        written as NaN, not dropped. After :meth:`describe_run` the paired set points and outputs
        and the weights go to their sub-runs as well."""
        if self._writer is not None and self._pending:
            now = time.time()
            vals = {tag: value if math.isfinite(value) else math.nan for tag, value in self._pending.items()}
            _add_scalars(self._writer.file_writer, vals, step, now)
            kind = self._controller
            if kind is not None:
                sp, out = {}, {}
                for loop, (ref_tag, out_tag) in PAIRS.items():
                    if ref_tag in vals and out_tag in vals:
                        sp[f"tracking/{kind}/{loop}"] = vals[ref_tag]
                        out[f"tracking/{kind}/{loop}"] = vals[out_tag]
                if sp:
                    _add_scalars(self._sub(SETPOINT_RUN), sp, step, now)
                    _add_scalars(self._sub(OUTPUT_RUN), out, step, now)
                for j, run in enumerate(self._weight_runs):
                    w = vals.get(f"weights/model_{j}")
                    if w is not None:
                        _add_scalars(self._sub(run), {f"weights/{kind}": w}, step, now)
        self._pending.clear()

    def _sub(self, name: str) -> "_EventFile":
        """The event file of the sub-run ``name`` (created on first use)."""
        fw = self._subs.get(name)
        if fw is None:
            fw = self._subs[name] = _EventFile(self.path / name, self._flush_secs)
        return fw

    # -- text, figures, metrics ----------------------------------------------------------------
    def text(self, tag: str, markdown: str, step: int = 0) -> None:
        if self._writer is not None:
            self._writer.add_text(tag, markdown, step)

    def figure(self, tag: str, fig: Any, step: int = 0) -> None:
        """Add a matplotlib figure as an image (and close it)."""
        if self._writer is not None:
            self._writer.add_figure(tag, fig, step, close=True)

    def image_file(self, tag: str, path: str | Path, step: int = 0) -> None:
        """Add a saved PNG figure as an image, its bytes as they are (no second rendering).

        Raises
        ------
        ValueError
            ``path`` is not a PNG file.
        """
        data = Path(path).read_bytes()
        if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
            raise ValueError(f"{path}: expected a PNG file (signature and IHDR header), got {data[:16]!r}")
        if self._writer is None:
            return
        from tensorboard.compat.proto.summary_pb2 import Summary

        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(data[25], 4)
        img = Summary.Image(height=height, width=width, colorspace=channels, encoded_image_string=data)
        self._writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=img)]), step)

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
        for fw in self._subs.values():
            fw.flush()

    def close(self) -> None:
        """Flush and close the event files; safe to call twice."""
        if not self._closed:
            self._pending.clear()
            if self._writer is not None:
                self._writer.flush()
                self._writer.close()
            for fw in self._subs.values():
                fw.close()
            self._closed = True

    def __enter__(self) -> "RunLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _EventFile:
    """A TensorBoard event file written in the caller's thread, for the sub-runs of
    :class:`RunLogger`: their events are small and many (seven a dump for ADM-MPC), and handed to
    a writer thread one costs the loop ~100 us, written here ~25 us (measured on 10 s of ADM-MPC
    logging every 10 samples: the sub-runs written here add 5-15 % to the loop's time, with a
    writer thread each ~30 %). Records go through TensorBoard's ``RecordWriter``; the file is named as
    TensorBoard's writer names its files and flushed every ``flush_secs`` and at :meth:`flush`."""

    _count = 0

    def __init__(self, folder: Path, flush_secs: float):
        import socket

        from tensorboard.compat.proto.event_pb2 import Event
        from tensorboard.summary.writer.record_writer import RecordWriter

        folder.mkdir(parents=True, exist_ok=True)
        _EventFile._count += 1
        now = time.time()
        name = f"events.out.tfevents.{int(now):010d}.{socket.gethostname()}.{os.getpid()}.{_EventFile._count}"
        self._fh = open(folder / name, "wb")
        self._rw = RecordWriter(self._fh)
        self._event = Event
        self._flush_secs, self._flushed = flush_secs, now
        self._rw.write(Event(wall_time=now, file_version="brain.Event:2").SerializeToString())

    def add_summary(self, summary: Any, step: int, walltime: float) -> None:
        self._rw.write(self._event(wall_time=walltime, step=int(step), summary=summary).SerializeToString())
        if walltime - self._flushed >= self._flush_secs:
            self.flush()

    def flush(self) -> None:
        self._fh.flush()
        self._flushed = time.time()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def _add_scalars(fw: Any, vals: Mapping[str, float], step: int, walltime: float) -> None:
    """One event holding every scalar of ``vals`` (the format ``add_scalar`` writes, one
    ``Summary.Value`` per tag; ~25x fewer events and protobuf objects than a call per tag)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    fw.add_summary(Summary(value=[Summary.Value(tag=tag, simple_value=v) for tag, v in vals.items()]), step, walltime)


def _hparam_value(v: Any) -> Any:
    """An HParams value: a bool, finite number or string as it is, anything else as JSON text."""
    if isinstance(v, (bool, str)) or (isinstance(v, (int, float)) and math.isfinite(v)):
        return v
    return json.dumps(jsonable(v)) if not isinstance(v, float) else str(v)


#: the values of ``status.json``'s ``status``
RUN_STATUSES = ("running", "completed", "failed", "interrupted", "stopped")


def write_status(folder: str | Path, status: str, **fields: Any) -> Path:
    """Write ``<folder>/status.json`` atomically: ``{"status": status, "updated": <UTC ISO time>,
    "pid": <this process>, **fields}``.

    ``status`` is one of :data:`RUN_STATUSES`: ``running`` (written when the run starts; a run
    killed without a chance to clean up keeps it), ``completed``, ``failed`` (an error ended the
    run; ``reason`` names it), ``interrupted`` (Ctrl-C; resumable from its checkpoint) or
    ``stopped`` (a callback of the loop ended it early, e.g. a sweep's scheduler; ``reason`` says
    who; logs and checkpoint kept).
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
    """Cut the TensorBoard event files in ``folder`` and its sub-runs (the folders below it) to
    the summaries at steps ``<= last_step``.

    Each file that holds a later summary is rewritten atomically (temporary file, fsync, rename)
    with every other record as it was; a record cut short by a killed writer ends the file.
    Returns the number of summaries removed.
    """
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    from envs.paths import write_atomic

    removed = 0
    for path in sorted(Path(folder).rglob("events.out.tfevents.*")):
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
