"""File-system queries on paths users give: a name the file system cannot hold (over 255
bytes, a NUL byte) raises OSError or ValueError in ``Path.is_file``; here it is an InputError."""
from __future__ import annotations

from pathlib import Path

from .errors import InputError


def is_file(path: Path, what: str = "path") -> bool:
    """``path.is_file()``; InputError ``"<path>: not a usable <what> (...)"`` when the name
    cannot exist."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError) as exc:
        raise InputError(f"{str(path)[:120]}: not a usable {what} ({getattr(exc, 'strerror', None) or exc})") from None
