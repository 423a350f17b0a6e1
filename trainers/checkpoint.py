"""Checkpoints that survive interruption, and a SIGINT guard for long runs.

A checkpoint is one ``torch.save`` file written atomically (temporary file, fsync, rename), so a
crash or Ctrl-C in the middle of a write never leaves a truncated "latest" checkpoint. The
folder keeps the newest ``keep`` files and a ``latest.pt`` copy.
"""
from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import torch


class CheckpointError(RuntimeError):
    """No checkpoint to resume from, or the file is not a torchmpc checkpoint."""


FORMAT = "torchmpc-checkpoint-v1"


def save_checkpoint(folder: str | Path, step: int, payload: dict[str, Any], keep: int = 2) -> Path:
    """Write ``payload`` as ``ckpt_<step>.pt`` and ``latest.pt`` atomically; keep the newest ``keep``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    data = {"format": FORMAT, "step": int(step), "payload": payload}
    target = folder / f"ckpt_{int(step):09d}.pt"
    for path in (target, folder / "latest.pt"):
        tmp = path.with_suffix(".pt.tmp")
        with open(tmp, "wb") as fh:
            torch.save(data, fh)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(path)
    old = sorted(folder.glob("ckpt_*.pt"))[:-keep] if keep > 0 else []
    for path in old:
        path.unlink(missing_ok=True)
    return target


def load_checkpoint(path: str | Path) -> tuple[int, dict[str, Any]]:
    """Load a checkpoint file, or ``latest.pt`` of a folder; return ``(step, payload)``."""
    path = Path(path)
    if path.is_dir():
        path = path / "latest.pt"
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    data = torch.load(path, weights_only=False)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a torchmpc checkpoint (format {FORMAT})")
    return data["step"], data["payload"]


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
