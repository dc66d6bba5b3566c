"""File-system queries on paths users give: a name the file system cannot hold (over 255
bytes, a NUL byte) raises OSError or ValueError in ``Path.is_file``; here it is an InputError."""
from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path

from .errors import InputError


def is_file(path: Path, what: str = "path") -> bool:
    """``path.is_file()``; InputError ``"<path>: not a usable <what> (...)"`` when the name
    cannot exist."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError) as exc:
        raise InputError(f"{str(path)[:120]}: not a usable {what} ({getattr(exc, 'strerror', None) or exc})") from None


def nearest_existing(path: Path) -> Path | None:
    """``path`` itself or its nearest ancestor that exists (None when none does)."""
    path = Path(path)
    return next((p for p in (path, *path.parents) if p.exists()), None)


def temp_sibling(path: Path, kind: str = "tmp") -> Path:
    """A hidden name beside ``path`` for writing it atomically (write there, then
    ``os.replace``): ``.<stem>.<kind>-<host>-<pid>-<random><suffix>``, unique across processes
    and hosts sharing one volume; the suffix is kept for writers that choose a format by it."""
    path = Path(path)
    unique = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    return path.with_name(f".{path.stem}.{kind}-{unique}{path.suffix}")
