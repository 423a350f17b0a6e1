"""Checkpoints that survive interruption, and a SIGINT guard for long runs.

A checkpoint is one ``torch.save`` file written atomically (temporary file, fsync, rename), so a
crash or Ctrl-C in the middle of a write never leaves a truncated "latest" checkpoint. The
folder keeps the newest ``keep`` files and a ``latest.pt`` copy.

The file holds tensors and plain containers only, so it loads with
``torch.load(weights_only=True)`` (no code runs when a checkpoint is read)::

    {"format": FORMAT, "step": int, "meta": dict, "payload": dict}

In the payload, numpy arrays are stored as ``{"__ndarray__": tensor}`` (same dtype, shape and
bits) and numpy scalars as Python numbers; :func:`load_checkpoint` gives the arrays back.
``meta`` describes the run that wrote it (for a run of ``trainers.experiments.run_controller``:
experiment, controller kind, full configuration as a dictionary, the tuning report and the
learning rate the run used, and the simulated time); :func:`read_run_manifest` reads it.
"""
from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.paths import write_atomic


class CheckpointError(RuntimeError):
    """No checkpoint to resume from, or the file is not a readable torchmpc checkpoint."""


class ResumeError(ValueError):
    """A resume request that contradicts its checkpoint (controller, configuration, duration)."""


FORMAT = "torchmpc-checkpoint-v2"
#: the checkpoint folder inside a run folder
CHECKPOINT_SUBDIR = "checkpoints"
_ARRAY = "__ndarray__"
_PLAIN = (float, int, bool, str, type(None))


def _encode(obj: Any, where: str) -> Any:
    """``obj`` with numpy arrays as tensors, numpy scalars as numbers; other types refused."""
    if isinstance(obj, torch.Tensor) or obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError(f"checkpoint payload {where}: an object array cannot be stored "
                            f"(expected a numeric or boolean array)")
        return {_ARRAY: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return type(obj)((k, _encode(v, f"{where}.{k}")) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        if all(type(v) in _PLAIN for v in obj):   # the long float lists of a history: stored as they are
            return obj
        return type(obj)(_encode(v, f"{where}[{i}]") for i, v in enumerate(obj))
    raise TypeError(f"checkpoint payload {where}: cannot store a {type(obj).__name__} (expected tensors, "
                    f"numpy arrays, numbers, strings, None and lists, tuples or dicts of those)")


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        if len(obj) == 1 and _ARRAY in obj:
            return obj[_ARRAY].numpy()
        return type(obj)((k, _decode(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_decode(v) for v in obj)
    return obj


def save_checkpoint(folder: str | Path, step: int, payload: dict[str, Any], keep: int = 2,
                    meta: dict[str, Any] | None = None) -> Path:
    """Write ``payload`` (and ``meta``) as ``ckpt_<step>.pt`` and ``latest.pt`` atomically; keep the
    newest ``keep``.

    Raises
    ------
    TypeError
        The payload holds an object that is not a tensor, numpy array, number, string, None or a
        list, tuple or dict of those (the message names where).
    """
    folder = Path(folder)
    data = {"format": FORMAT, "step": int(step), "meta": _encode(dict(meta or {}), "meta"),
            "payload": _encode(payload, "payload")}
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"ckpt_{int(step):09d}.pt"
    for path in (target, folder / "latest.pt"):
        write_atomic(path, lambda tmp: torch.save(data, tmp))
    old = sorted(folder.glob("ckpt_*.pt"))[:-keep] if keep > 0 else []
    for path in old:
        path.unlink(missing_ok=True)
    return target


def checkpoint_file(path: str | Path) -> Path:
    """The checkpoint file ``path`` names: a file itself, ``<folder>/latest.pt`` of a checkpoint
    folder, or ``<run>/checkpoints/latest.pt`` of a run folder.

    Raises
    ------
    CheckpointError
        None of these exists.
    """
    path = Path(path)
    if path.is_dir():
        for cand in (path / "latest.pt", path / CHECKPOINT_SUBDIR / "latest.pt"):
            if cand.is_file():
                return cand
        raise CheckpointError(f"no checkpoint in {path} (expected latest.pt or {CHECKPOINT_SUBDIR}/latest.pt: "
                              f"a run folder that wrote a checkpoint, or its checkpoint folder)")
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path} (expected a checkpoint file or a run folder)")
    return path


def _read(path: str | Path) -> tuple[Path, dict]:
    path = checkpoint_file(path)
    try:
        data = torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises several types for a damaged or foreign file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path} is not a readable torchmpc checkpoint (format {FORMAT}; truncated, "
                              f"damaged or foreign file): {type(exc).__name__}: {first}") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"{path} is not a torchmpc checkpoint: expected format {FORMAT}, got {got!r}")
    return path, data


def load_checkpoint(path: str | Path) -> tuple[int, dict[str, Any]]:
    """Load a checkpoint (a file, a checkpoint folder or a run folder, :func:`checkpoint_file`);
    return ``(step, payload)`` with numpy arrays restored.

    Raises
    ------
    CheckpointError
        No checkpoint there, or a truncated, damaged or foreign file.
    """
    _, data = _read(path)
    return data["step"], _decode(data["payload"])


def read_run_manifest(path: str | Path) -> dict[str, Any]:
    """What a checkpoint says about its run: its ``meta`` plus ``step`` and ``path`` (the file).

    For a run of ``trainers.experiments.run_controller`` the keys are ``experiment``,
    ``controller`` (kind), ``config`` (the full configuration, ``trainers.config.to_dict``),
    ``tuning`` (the tuning report), ``eta`` (the learning rate the run used), ``time`` (simulated
    s at the checkpoint), ``step`` and ``path``.

    Raises
    ------
    CheckpointError
        As :func:`load_checkpoint`.
    """
    path, data = _read(path)
    return {**_decode(data["meta"]), "step": int(data["step"]), "path": str(path)}


class InterruptGuard:
    """Turn the first SIGINT into a flag so the loop can checkpoint and close its logs cleanly.

    Use as a context manager around a training loop and poll ``guard.stop``; a second SIGINT
    raises ``KeyboardInterrupt`` as usual. The previous handler is restored on exit.
    """

    def __init__(self) -> None:
        self.stop = False
        self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True

    def __enter__(self) -> "InterruptGuard":
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not in the main thread: leave SIGINT alone
            self._previous = None
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
