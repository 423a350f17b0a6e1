"""Output paths: checked before any work, written all at once.

``check_output_path(path, kind)`` is the one check every command runs on an output path before it
starts working (``torchmpc pflow --json``, ``simulate --out``, ``eig --json``, and the run folders
of ``trainers``): it raises :class:`envs.errors.OutputPathError` (a ``ValueError``) naming the path
and what was expected, and creates nothing. Writability is probed by creating and removing a
temporary file in the folder that would receive the output (so it holds for root and for
read-only file systems alike, where permission bits do not tell).

``write_atomic(path, write)`` writes a file through a temporary file in the same folder, renamed
into place only when the writer has finished: a failed write leaves no file behind. The run
folders of ``trainers`` (checkpoints, ``status.json``, cut event files) are written with it too.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

from envs.errors import OutputPathError

__all__ = ["check_output_path", "write_atomic"]

_KINDS = ("file", "dir")


def _probe_writable(folder: Path, path: Path, what: str) -> None:
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".torchmpc-probe-")
    except OSError as exc:
        raise OutputPathError(f"{what} {str(path)!r}: cannot write in {str(folder)!r} "
                              f"({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(tmp)


def check_output_path(path: "str | os.PathLike", kind: str) -> Path:
    """Check that ``path`` can receive the output of a command, without creating anything.

    Parameters
    ----------
    path : str or path-like
        The output path.
    kind : ``"file"`` or ``"dir"``
        ``"file"``: a file to be written (not an existing folder; its parent folder exists and is
        writable; an existing file is replaced). ``"dir"``: a folder to write into (an existing
        writable folder, or one that can be created: its nearest existing ancestor is a
        writable folder and no part of the path is a file).

    Returns
    -------
    Path
        ``path`` as a :class:`pathlib.Path`.

    Raises
    ------
    OutputPathError
        The path cannot be written; the message names it and says what was expected.
    ValueError
        ``kind`` is not ``"file"`` or ``"dir"``.
    """
    if kind not in _KINDS:
        raise ValueError(f"kind: expected 'file' or 'dir', got {kind!r}")
    if path is None or str(path) == "":
        raise OutputPathError(f"output {'file' if kind == 'file' else 'folder'}: expected a path, got {path!r}")
    p = Path(path)
    if kind == "file":
        what = "output file"
        if p.is_dir():
            raise OutputPathError(f"{what} {str(p)!r}: is a folder, expected a file path")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.exists():
            raise OutputPathError(f"{what} {str(p)!r}: its folder {str(parent)!r} does not exist")
        if not parent.is_dir():
            raise OutputPathError(f"{what} {str(p)!r}: {str(parent)!r} is not a folder")
        _probe_writable(parent, p, what)
        return p
    what = "output folder"
    if p.exists():
        if not p.is_dir():
            raise OutputPathError(f"{what} {str(p)!r} is a file, expected a folder (or a path to create one)")
        _probe_writable(p, p, what)
        return p
    anc = p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise OutputPathError(f"{what} {str(p)!r} cannot be created: it is under the file {str(anc)!r}")
    _probe_writable(anc, p, what)
    return p


def write_atomic(path: "str | os.PathLike", write: Callable[[str], None]) -> None:
    """Write ``path`` through ``write(tmp_path)`` on a temporary file in the same folder, flushed
    to disk (fsync) and then renamed into place; on any failure the temporary file is removed
    and ``path`` is left as it was. The temporary name (``.torchmpc-*.tmp``) does not contain
    the target's name, so a reader that globs for it (TensorBoard's ``*tfevents*``) never
    picks up a leftover."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(dir=p.parent if str(p.parent) else ".", prefix=".torchmpc-", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
