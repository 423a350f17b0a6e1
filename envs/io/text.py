"""Reading an input file of the importers: its text, or a :class:`envs.errors.CaseError` that names it."""
from __future__ import annotations

from pathlib import Path

from envs.errors import CaseError

__all__ = ["read_text"]


def read_text(path: "str | Path", what: str) -> str:
    """The text of ``path`` (``what``: the kind of file, for the message); an unreadable file is a
    :class:`CaseError`."""
    path = Path(path)
    try:
        return path.read_text()
    except OSError as exc:
        raise CaseError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
