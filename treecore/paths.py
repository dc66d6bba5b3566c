"""Paths: queries on paths users give, and the one way files and folders are written.

A name the file system cannot hold (over 255 bytes, a NUL byte) raises OSError or
ValueError in ``Path.is_file``; here it is an InputError. Every file or folder treecore
publishes is written under a temporary sibling name and renamed into place
(``atomic_file``, ``atomic_dir``, ``replace_dir``): a reader sees the old one or the new
one, never half of one, and a failed write leaves nothing behind. A long job's files go
in a locked work folder (``work_dir``); what a killed job left there, the next job beside
it deletes (``remove_stale_work``). The temporaries a killed writer left beside a path
(``temp_siblings``) may go only by the hand of one that alone writes that path, or, once
their writer's process has gone, by anyone's (``remove_dead_temps``).
"""
from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import shutil
import socket
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Optional

from .errors import InputError

log = logging.getLogger(__name__)


def is_file(path: Path, what: str = "path") -> bool:
    """``path.is_file()``; InputError ``"<path>: not a usable <what> (...)"`` when the name
    cannot exist."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError) as exc:
        raise InputError(f"{str(path)[:120]}: not a usable {what} ({getattr(exc, 'strerror', None) or exc})") from None


def is_plain_name(name) -> bool:
    """Whether ``name`` is one file or folder name: a non-empty str without '/', backslash or
    NUL, and not '.' or '..'."""
    return isinstance(name, str) and name not in ("", ".", "..") and not any(c in name for c in "/\\\0")


def path_in(base: Path, relative, what: str, *, root: Path | None = None) -> Path:
    """``base / relative`` for a relative path a file gives (a bundle manifest's file names).

    Raises InputError ``"<what> '<relative>' ..."`` unless ``relative`` is '/'-separated
    plain names (``is_plain_name``: no absolute path, no '..') and the path, its symbolic
    links resolved, lies in ``root`` (default ``base``). A missing file passes: its reader
    finds it missing.
    """
    shown = repr(relative)[:120]
    if not isinstance(relative, str) or not all(is_plain_name(part) for part in relative.split("/")):
        raise InputError(f"{what} {shown} is not a relative path of '/'-separated names without "
                         f"'.' or '..'")
    path = Path(base) / relative
    real, top = os.path.realpath(path), os.path.realpath(base if root is None else root)
    if os.path.commonpath([real, top]) != top:
        raise InputError(f"{what} {shown} leads out of {base if root is None else root} (to {real[:160]})")
    return path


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


WORK_LOCK = ".lock"
"""The file in a work folder (``work_dir``) that its process holds an flock on."""


@contextmanager
def work_dir(target: Path, kind: str = "work", *, keep: bool = False) -> Iterator[Path]:
    """Yield a fresh hidden folder beside ``target`` (``temp_sibling(target, kind)``) for a
    long job's files, held by this process (an flock on its ``.lock``) until the body ends;
    then it is deleted, unless ``keep``. The folder gets its name only once locked, so
    ``remove_stale_work`` never takes a live one for a killed one's. On a file system
    without locks it has no ``.lock``, and no sweep touches it. The temporaries a killed
    writer of ``target`` left beside it go first (``remove_dead_temps``; its work folders
    ``remove_stale_work``)."""
    target = Path(target)
    new = temp_sibling(target, "new")
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temps([target])
    new.mkdir(mode=0o700)  # intermediate files and the input's link: the user's own
    lock = None
    try:
        lock = os.open(new / WORK_LOCK, os.O_CREAT | os.O_RDWR, 0o644)
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        (new / WORK_LOCK).unlink(missing_ok=True)
    folder = temp_sibling(target, kind)
    try:
        os.rename(new, folder)
        yield folder
    finally:  # deleted while still locked, so no sweep takes it for a killed one's
        if not keep:
            shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(new, ignore_errors=True)
        if lock is not None:
            os.close(lock)


def remove_stale_work(target: Path, kind: str = "work") -> list[Path]:
    """Delete the ``work_dir(target, kind)`` folders whose process has gone (killed before it
    could delete its own): those of this host, not of this process, whose ``.lock`` this
    process can take. (Another host's are left: on some network mounts a lock is seen only
    by the host that holds it.) A live process's, a folder without a lock and anything that
    will not delete are left too. Returns what went."""
    removed = []
    for entry in _others_work(Path(target), (kind,)):
        with _work_lock(entry) as ours:
            if ours:
                shutil.rmtree(entry, ignore_errors=True)
        if ours and not entry.exists():
            log.info("removed %s, left by a process that was stopped", entry)
            removed.append(entry)
    return removed


def live_work(target: Path, kinds: tuple[str, ...] = ("work", "kept")) -> list[Path]:
    """The ``work_dir(target, kind)`` folders of this host that another live process holds
    (its ``.lock`` cannot be taken): a job that will replace ``target`` when it ends. This
    process's own and those without a lock are not listed."""
    live = []
    for entry in _others_work(Path(target), kinds):
        with _work_lock(entry) as ours:
            if ours is False:
                live.append(entry)
    return live


def _others_work(target: Path, kinds: tuple[str, ...]) -> list[Path]:
    """The ``work_dir(target, kind)`` folders of this host but not of this process (links
    aside: a folder's lock is read through no link)."""
    return [e for e, m in _temps(target, kinds) if int(m["pid"]) != os.getpid() and not e.is_symlink()]


@contextmanager
def _work_lock(folder: Path) -> Iterator[Optional[bool]]:
    """Try the ``.lock`` of the work folder ``folder`` without waiting: yields True while this
    process holds it (its owner has gone), False when another process holds it (its owner
    lives), None when it has none or it cannot be opened or locked."""
    try:
        lock = os.open(folder / WORK_LOCK, os.O_RDWR | os.O_NOFOLLOW)
    except OSError:
        yield None
        return
    try:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held: Optional[bool] = False
        except OSError:
            held = None
        else:
            held = True
        yield held
    finally:
        os.close(lock)  # (closing it releases a lock this call took)


@contextmanager
def atomic_file(path: Path, *, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling of the file ``path`` (``temp_sibling``: same folder, same
    suffix) to write; when the body returns it replaces ``path`` with one rename, when the
    body raises it is removed and ``path`` is untouched. The body must write that very name
    (``np.savez`` adds ".npz" to a name without it: give it an open file instead). What a
    killed writer of ``path`` left beside it goes first (``remove_dead_temps``).

    ``durable``: the new content is on the disk before the rename and the rename is too
    when this returns (``fsync`` of both), so that a power cut leaves the old file or the
    new one, not an empty one (for what must not be lost: a job's record)."""
    path = Path(path)
    remove_dead_temps([path])
    tmp = temp_sibling(path)
    try:
        yield tmp
        if durable:
            fsync_path(tmp)
        os.replace(tmp, path)
        if durable:
            fsync_path(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def fsync_path(path: Path) -> None:
    """Flush a file's content, or a folder's entries (a rename, a new file), to the disk. A
    file system that cannot flush a folder (EINVAL on some network mounts) is let be, as
    PostgreSQL does: it orders its renames itself, or cannot be asked to."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP) or not os.path.isdir(path):
            raise
    finally:
        os.close(fd)


def fsync_tree(folder: Path) -> None:
    """``fsync_path`` every file and folder under ``folder`` and the folder itself: before a
    folder written in full is renamed into place, so that what the rename publishes is on
    the disk (links are not followed)."""
    for parent, dirs, files in os.walk(folder):
        for name in files:
            if not os.path.islink(os.path.join(parent, name)):
                fsync_path(Path(parent, name))
        fsync_path(Path(parent))


def replace_dir(src: Path, final: Path) -> None:
    """Move the folder ``src`` to ``final`` (same volume), replacing what is there (a folder,
    a file or a link): that is renamed aside, ``src`` renamed in, then the old one deleted.
    What a killed writer of ``final`` left beside it goes first (``remove_dead_temps``)."""
    final = Path(final)
    remove_dead_temps([final])
    old = temp_sibling(final, "old")
    if os.path.lexists(final):
        os.replace(final, old)
    os.replace(src, final)
    remove(old)


def remove(path: Path) -> bool:
    """Delete ``path``: a folder with all it holds, a file, or a link itself (never what it
    points to). True when something was there and nothing is now."""
    path = Path(path)
    if not os.path.lexists(path):
        return False
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)
    except OSError:
        pass
    return not os.path.lexists(path)


_WRITERS_KINDS = ("tmp", "old", "new")
"""The ``temp_sibling`` kinds a writer of a path leaves when killed: ``atomic_file``'s and
``atomic_dir``'s "tmp", ``replace_dir``'s "old" and ``work_dir``'s "new"."""


def temp_siblings(path: Path, kinds: tuple[str, ...] = ("tmp", "old")) -> list[Path]:
    """The temporaries of ``path`` that exist now: the names ``temp_sibling(path, kind)``
    gives for each of ``kinds`` (by default what ``atomic_file``, ``atomic_dir`` and
    ``replace_dir`` write; ``work_dir`` writes "new" before it locks), of any process of
    this host. A writer of ``path`` killed midway leaves them; a live one is writing them,
    so only a caller that alone may write ``path`` (holding its writers' lock) may delete
    them. (Another host's are not listed: on some network mounts a lock is seen only by the
    host that holds it.)"""
    return [entry for entry, _ in _temps(Path(path), kinds)]


def remove_dead_temps(paths: Iterable[Path]) -> list[Path]:
    """Delete the temporaries beside each of ``paths`` (``temp_siblings``, with
    ``work_dir``'s not yet locked "new" folder) whose writer, a process of this host, has
    gone: killed in the midst of a write or a rename. Those of a live process (this one
    included, or one that has since taken a dead writer's pid) are left, so any writer may
    call it before it writes. A path that is missing while a dead writer's "old" is there
    was set aside by a ``replace_dir`` killed before it moved the new one in: the newest such
    is renamed back, so the last whole version stands until a new one replaces it. Returns
    what went."""
    removed = []
    for path in map(Path, paths):
        dead = [(e, m["kind"]) for e, m in _temps(path, _WRITERS_KINDS) if not _alive(int(m["pid"]))]
        _restore_set_aside(path, [e for e, kind in dead if kind == "old"])
        for entry, _ in dead:  # (the one renamed back is no longer there to remove)
            if remove(entry):
                log.info("removed %s, left half-written by a process that was stopped", entry)
                removed.append(entry)
    return removed


def _restore_set_aside(path: Path, olds: list[Path]) -> None:
    """Rename the newest of ``olds`` (``replace_dir``'s set-aside versions of ``path``, their
    writers gone) back to ``path`` when nothing is there."""
    if not olds or os.path.lexists(path):
        return
    try:
        newest = max(olds, key=lambda e: e.lstat().st_ctime_ns)  # a rename sets the ctime
        os.rename(newest, path)
    except (OSError, ValueError):
        return
    log.warning("restored %s from %s: a process stopped while it replaced it", path, newest.name)


def _temps(path: Path, kinds: tuple[str, ...]) -> list[tuple[Path, re.Match]]:
    """The entries beside ``path`` that exist now named as ``temp_sibling(path, kind)`` names
    them in a process of this host, for each of ``kinds``, sorted, each with its name's match
    (groups "kind" and "pid", the writer's); none when the folder cannot be read."""
    prefix = f".{path.stem}."
    pattern = re.compile(rf"\.{re.escape(path.stem)}\.(?P<kind>{'|'.join(map(re.escape, kinds))})"
                         rf"-{re.escape(socket.gethostname())}-(?P<pid>\d+)-[0-9a-f]{{8}}{re.escape(path.suffix)}")
    try:
        with os.scandir(path.parent) as entries:
            found = [(path.parent / e.name, m) for e in entries
                     if e.name.startswith(prefix) and (m := pattern.fullmatch(e.name))]
    except OSError:
        return []
    return sorted(found, key=lambda pair: pair[0])


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this host (another user's too)."""
    if pid == os.getpid():
        return True
    if pid <= 0:  # os.kill would signal a process group: no writer has such a pid
        return False
    try:
        os.kill(pid, 0)
    except PermissionError:  # another user's
        return True
    except (ProcessLookupError, OverflowError):
        return False
    return True


@contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``final`` to fill; when the body returns it
    replaces ``final`` (``replace_dir``), when the body raises it is deleted. What a killed
    writer of ``final`` left beside it goes first (``remove_dead_temps``)."""
    final = Path(final)
    remove_dead_temps([final])
    tmp = temp_sibling(final)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    replace_dir(tmp, final)
