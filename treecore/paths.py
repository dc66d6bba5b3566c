"""Paths: queries on paths users give, and the one way files and folders are written.

A name the file system cannot hold (over 255 bytes, a NUL byte) raises OSError or
ValueError in ``Path.is_file``; here it is an InputError. Every file or folder treecore
publishes is written under a temporary sibling name and renamed into place
(``atomic_file``, ``atomic_dir``, ``replace_dir``): a reader sees the old one or the new
one, never half of one, and a failed write leaves nothing behind. What a killed process
left under such a name, the next ``treecore run`` or calibration beside it deletes
(``remove_stale_siblings``).
"""
from __future__ import annotations

import logging
import os
import re
import shutil
import socket
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from .errors import InputError

log = logging.getLogger(__name__)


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


def remove_stale_siblings(path: Path, kinds: tuple[str, ...] = ("tmp", "old", "job")) -> list[Path]:
    """Delete the temporary siblings of ``path`` (``temp_sibling`` names of these ``kinds``)
    that a process of this host left when it was killed: those whose process id no longer
    runs. Another host's, and a running process's, are left alone. Returns what was deleted."""
    path = Path(path)
    name = re.compile(rf"\.{re.escape(path.stem)}\.(?:{'|'.join(map(re.escape, kinds))})-"
                      rf"{re.escape(socket.gethostname())}-(\d+)-[0-9a-f]{{8}}{re.escape(path.suffix)}")
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return []
    removed = []
    for entry in entries:
        match = name.fullmatch(entry.name)
        if match is None or _running(int(match.group(1))):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        log.info("removed %s, left by a stopped process", entry)
        removed.append(entry)
    return removed


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """Yield a temporary sibling of the file ``path`` (``temp_sibling``: same folder, same
    suffix) to write; when the body returns it replaces ``path`` with one rename, when the
    body raises it is removed and ``path`` is untouched. The body must write that very name
    (``np.savez`` adds ".npz" to a name without it: give it an open file instead)."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def replace_dir(src: Path, final: Path) -> None:
    """Move the folder ``src`` to ``final`` (same volume), replacing what is there (a folder,
    a file or a link): that is renamed aside, ``src`` renamed in, then the old one deleted."""
    final = Path(final)
    old = temp_sibling(final, "old")
    if final.exists() or final.is_symlink():
        os.replace(final, old)
    os.replace(src, final)
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink(missing_ok=True)


@contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``final`` to fill; when the body returns it
    replaces ``final`` (``replace_dir``), when the body raises it is deleted."""
    final = Path(final)
    tmp = temp_sibling(final)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_dir(tmp, final)
