"""Job records: ``<data_dir>/<id>/job.json`` on disk (the truth) and a copy in Redis.

The record says where a job is (state, stage, progress, per-stage results, error,
timestamps, the resolved parameters). Every change goes through :meth:`JobStore.update`,
which holds an ``flock`` on the job folder, rewrites ``job.json`` atomically and then the
Redis copy, so that workers on several hosts of one shared volume never lose an update.
Redis is best effort: when it is down or was restarted empty, readers fall back to disk.

A second Redis key, the *enqueued marker*, is set when a job's tasks are handed to the
broker and removed when the job ends. A queued or running job without it (Redis restarted,
keeping nothing) is one whose tasks the broker lost: ``worker.recovery`` enqueues it again.

No pipeline code here: the service imports this module.
"""
from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import re
import shutil
import time
import uuid
from contextlib import contextmanager
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterator, Optional

import redis

from treecore.jsonio import write_json
from treecore.paths import remove
from treecore.stages import STAGES

from .settings import Settings

log = logging.getLogger(__name__)

STATES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})
STAGE_STATES = ("pending", "running", "done", "skipped", "failed")
RECORD_NAME = "job.json"
HEALTH_PROBE = ".healthz-"  # the prefix of /healthz's probe files in the storage root
RECORD_VERSION = 1
_JOB_ID = re.compile(r"^[0-9a-f]{32}$")
_REDIS_BACKOFF_S = 5.0
_redis_down_until: dict[tuple, float] = {}
"""Until when (``time.monotonic``) each Redis server (``_server``) is taken for down: shared
by every store and client of the process, as the API makes a store a request."""


class JobGone(Exception):
    """The job folder was deleted (the job was cancelled and deleted)."""


def new_job_id() -> str:
    return uuid.uuid4().hex


def is_job_id(value: str) -> bool:
    return bool(_JOB_ID.match(value or ""))


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def parse_iso(stamp: str) -> datetime:
    """A ``now_iso`` stamp back to an aware datetime."""
    return datetime.fromisoformat(stamp.replace("Z", "+00:00"))


def new_record(job_id: str, params: dict, inputs: dict) -> dict:
    """The record of a job that was just accepted."""
    stamp = now_iso()
    return {
        "version": RECORD_VERSION,
        "id": job_id,
        "state": "queued",
        "stage": None,
        "progress": 0.0,
        "created_at": stamp,
        "updated_at": stamp,
        "started_at": None,
        "finished_at": None,
        "stages": {name: new_stage_entry() for name in STAGES},
        "error": None,
        "params": params,
        "input": inputs,
        "task_ids": [],
        "recoveries": 0,
    }


def new_stage_entry() -> dict:
    return {"state": "pending", "skipped": False, "reason": "", "seconds": None, "progress": 0.0,
            "info": {}, "started_at": None, "finished_at": None, "attempts": 0}


def overall_progress(record: dict) -> float:
    """Mean over all stages; a finished or skipped stage counts 1."""
    total = 0.0
    for name in STAGES:
        entry = record["stages"][name]
        total += 1.0 if entry["state"] in ("done", "skipped") else float(entry.get("progress") or 0.0)
    return round(min(max(total / len(STAGES), 0.0), 1.0), 4)


def lock_name(stage: str, view=None) -> str:
    """The lock of stage ``stage``, or of its view ``view`` (of the textures fan-out)."""
    return stage if view is None else f"{stage}_view_{view}"


def marked_running(entry: dict) -> list[Optional[str]]:
    """The runs a stage's record entry marks as going on, each of which holds its lock
    (``lock_name``) while it runs: its views in ``running_views`` (a fanned-out stage), and
    None for the stage's own run (a fanned-out stage's only once its gather has begun,
    ``gathering``: before that it is running while its views wait, and no one holds its
    lock)."""
    running = entry["state"] == "running"
    own = [None] if running and ("views" not in entry or entry.get("gathering")) else []
    return list(entry.get("running_views", [])) + own


def first_pending_stage(record: dict) -> Optional[str]:
    """The first stage neither done nor skipped (None: every stage is)."""
    for name in STAGES:
        if record["stages"][name]["state"] not in ("done", "skipped"):
            return name
    return None


@lru_cache(maxsize=8)
def redis_client(url: str) -> redis.Redis:
    """A client with short timeouts: a missing Redis must never hang a request or a stage."""
    return redis.Redis.from_url(url, socket_timeout=3, socket_connect_timeout=2,
                                health_check_interval=10)


def _server(client: redis.Redis) -> tuple:
    """The server a client talks to: (host, port), or the socket's path (a server that does
    not answer does not answer any client, whatever its database)."""
    kwargs = client.connection_pool.connection_kwargs
    return (kwargs.get("path"),) if kwargs.get("path") else (kwargs.get("host"), kwargs.get("port"))


class JobStore:
    """Job folders under ``settings.data_dir`` and their records (see the module docstring)."""

    key_prefix = "treecore:job:"

    def __init__(self, settings: Settings, client: Optional[redis.Redis] = None):
        self.root = settings.data_root
        self.redis = client if client is not None else redis_client(settings.redis_url)

    # ------------------------------------------------------------------ paths
    def job_dir(self, job_id: str) -> Path:
        if not is_job_id(job_id):
            raise JobGone(job_id)
        return self.root / job_id

    def job_ids(self) -> list[str]:
        """Ids of every job folder (temporary upload and trash folders start with a dot)."""
        try:
            return sorted(p.name for p in self.root.iterdir() if is_job_id(p.name) and p.is_dir())
        except FileNotFoundError:
            return []

    # ------------------------------------------------------------------ disk
    def read_disk(self, job_id: str) -> Optional[dict]:
        if not is_job_id(job_id):
            return None
        try:
            return json.loads((self.root / job_id / RECORD_NAME).read_text())
        except (FileNotFoundError, NotADirectoryError):
            return None
        except (OSError, ValueError) as exc:  # a torn file cannot happen (atomic writes) but be safe
            log.warning("job %s: unreadable record (%s)", job_id, exc)
            return None

    @staticmethod
    def write_initial(folder: Path, record: dict) -> None:
        """Write the first record into a job folder that is not yet in place (see the service)."""
        write_json(Path(folder) / RECORD_NAME, record, durable=True)

    @contextmanager
    def _locked(self, job_id: str, name: str = ".job.lock") -> Iterator[None]:
        try:
            fd = os.open(self.job_dir(job_id) / name, os.O_RDWR | os.O_CREAT, 0o644)
        except (FileNotFoundError, NotADirectoryError):
            raise JobGone(job_id) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the lock

    def update(self, job_id: str, mutate: Callable[[dict], Optional[bool]]) -> Optional[dict]:
        """Apply ``mutate(record)`` under the job lock and store the result.

        ``mutate`` returns False to leave the record unchanged. Returns the record as stored,
        or None when the job no longer exists.
        """
        try:
            with self._locked(job_id):
                record = self.read_disk(job_id)
                if record is None:
                    return None
                if mutate(record) is False:
                    return record
                record["updated_at"] = now_iso()
                write_json(self.root / job_id / RECORD_NAME, record, durable=True)
                self.put_redis(record)
                return record
        except JobGone:
            return None

    # ------------------------------------------------------------------ redis
    def redis_ok(self) -> bool:
        return time.monotonic() >= _redis_down_until.get(_server(self.redis), 0.0)

    def _redis_failed(self, what: str, exc: Exception) -> None:
        _redis_down_until[_server(self.redis)] = time.monotonic() + _REDIS_BACKOFF_S
        log.warning("redis unavailable (%s: %s); using the job folders only for %.0f s",
                    what, exc, _REDIS_BACKOFF_S)

    def put_redis(self, record: dict) -> bool:
        if not self.redis_ok():
            return False
        try:
            self.redis.set(self.key_prefix + record["id"], json.dumps(record))
            return True
        except redis.RedisError as exc:
            self._redis_failed("write", exc)
            return False

    def get_redis(self, job_id: str) -> Optional[dict]:
        if not self.redis_ok():
            return None
        try:
            raw = self.redis.get(self.key_prefix + job_id)
        except redis.RedisError as exc:
            self._redis_failed("read", exc)
            return None
        return json.loads(raw) if raw else None

    def get(self, job_id: str) -> Optional[dict]:
        """The newest of the Redis copy and ``job.json``; a Redis that lost or missed an
        update is repaired from disk. None for an unknown or deleted job."""
        disk = self.read_disk(job_id)
        if disk is None:
            return None
        cached = self.get_redis(job_id)
        if cached is not None and cached.get("updated_at", "") >= disk.get("updated_at", ""):
            return cached
        if self.redis_ok():
            self.put_redis(disk)
        return disk

    def marker_key(self, job_id: str) -> str:
        return f"{self.key_prefix}{job_id}:enqueued"

    def set_marker(self, job_id: str, *, only_if_missing: bool = False) -> bool:
        """Mark the job's tasks as held by the broker. With ``only_if_missing``, True only
        for the one caller that set it (workers racing to recover the same job)."""
        try:
            return bool(self.redis.set(self.marker_key(job_id), now_iso(), nx=only_if_missing))
        except redis.RedisError as exc:
            self._redis_failed("marker", exc)
            return False

    def has_marker(self, job_id: str) -> Optional[bool]:
        """True/False, or None when Redis cannot be asked."""
        try:
            return bool(self.redis.exists(self.marker_key(job_id)))
        except redis.RedisError:
            return None

    def clear_marker(self, job_id: str) -> None:
        try:
            self.redis.delete(self.marker_key(job_id))
        except redis.RedisError as exc:
            self._redis_failed("marker", exc)

    def ping(self) -> bool:
        try:
            return bool(self.redis.ping())
        except redis.RedisError:
            return False

    # ------------------------------------------------------------------ lifecycle
    def delete(self, job_id: str) -> bool:
        """Remove the job folder (renamed away first, so it vanishes at once) and its keys."""
        folder = self.job_dir(job_id)
        trash = self.root / f".trash-{job_id}-{uuid.uuid4().hex[:8]}"
        try:
            os.rename(folder, trash)
        except FileNotFoundError:
            return False
        for _ in range(5):  # a worker may still be writing into it: try again briefly
            shutil.rmtree(trash, ignore_errors=True)
            if not trash.exists():
                break
            time.sleep(0.1)
        try:
            self.redis.delete(self.key_prefix + job_id, self.marker_key(job_id))
        except redis.RedisError as exc:
            self._redis_failed("delete", exc)
        return True

    def sweep(self, upload_expiry_s: float) -> int:
        """Remove what processes killed midway left: deleted jobs' trash, and for longer than
        ``upload_expiry_s`` (no request runs that long) uploads abandoned (API killed
        mid-upload), ``/healthz``'s probe files, the API's half-written previews and GLBs
        (``API_CACHES``) and job folders that a writer running on after a delete made again
        (without a record). Returns the count of entries removed."""
        removed = 0
        now = time.time()
        try:
            entries = list(self.root.iterdir())
        except FileNotFoundError:
            return 0
        for p in entries:
            if is_job_id(p.name) and (p / RECORD_NAME).exists():
                removed += _remove_hidden(p, API_CACHES, before=now - upload_expiry_s)
                continue
            try:  # a job folder always holds its record (it is renamed into place with it): one
                # without was made again by a preview or a stage that ran on after a delete
                stale = p.name.startswith(".trash-") or (
                    (p.name.startswith((".upload-", HEALTH_PROBE)) or is_job_id(p.name))
                    and now - p.stat().st_mtime > upload_expiry_s)
            except FileNotFoundError:
                continue
            if stale and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
                removed += 1
            elif stale and p.name.startswith(HEALTH_PROBE):  # /healthz killed before its unlink
                p.unlink(missing_ok=True)
                removed += 1
        return removed

    def remove_leftovers(self, job_id: str) -> None:
        """A worker that ran on after its job was deleted removes what it wrote since."""
        folder = self.root / job_id
        if is_job_id(job_id) and folder.is_dir() and not (folder / RECORD_NAME).exists():
            shutil.rmtree(folder, ignore_errors=True)

    def stage_lock_free(self, job_id: str, name: str) -> bool:
        """True when no process holds the lock of stage ``name`` (probed without waiting)."""
        try:
            fd = os.open(self.job_dir(job_id) / ".locks" / f"{name}.lock", os.O_RDWR)
        except (FileNotFoundError, NotADirectoryError, JobGone):
            return True
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except OSError:
            return False
        finally:
            os.close(fd)

    @contextmanager
    def stage_lock(self, job_id: str, name: str, *, poll_s: float = 0.5,
                   still_wanted: Callable[[], bool] = lambda: True) -> Iterator[None]:
        """Hold an exclusive lock while running one stage of one job, waiting for any other
        process that runs it (a redelivered or recovered duplicate). The kernel releases it
        when a holder dies, even by kill -9. Raises JobGone when ``still_wanted`` turns False."""
        locks = self.job_dir(job_id) / ".locks"
        try:
            locks.mkdir(exist_ok=True)
            fd = os.open(locks / f"{name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        except (FileNotFoundError, NotADirectoryError):
            raise JobGone(job_id) from None
        try:
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as exc:
                    if exc.errno not in (errno.EAGAIN, errno.EACCES):
                        raise
                if not still_wanted():
                    raise JobGone(job_id)
                time.sleep(poll_s)
            yield
        finally:
            os.close(fd)


API_CACHES = ("previews", "exports")
"""A job's folders that the API fills on request (previews, GLBs). Every file in them is
written under a hidden temporary name and renamed (``treecore.paths.atomic_file``), so a
hidden name there is one a request is writing or a killed one left."""


def _remove_hidden(job_dir: Path, folders: tuple, before: float) -> int:
    """Delete the hidden entries of ``job_dir/<folder>`` last changed before ``before``
    (seconds since the epoch); returns how many went."""
    removed = 0
    for name in folders:
        try:
            old = [e for e in (job_dir / name).iterdir()
                   if e.name.startswith(".") and e.lstat().st_mtime < before]
        except OSError:  # no such folder (yet), or the job went meanwhile
            continue
        removed += sum(remove(e) for e in old)
    return removed


def fail(store: JobStore, job_id: str, code: str, message: str,
         stage: Optional[str] = None) -> Optional[dict]:
    """Mark a job failed with ``{code, message}`` (a job already ended is left as it is)."""

    def mutate(record: dict) -> Optional[bool]:
        if record["state"] in TERMINAL:
            return False
        record["state"] = "failed"
        record["error"] = {"code": code, "message": message}
        record["finished_at"] = now_iso()
        name = stage or record.get("stage")
        if name in record["stages"] and record["stages"][name]["state"] == "running":
            entry = record["stages"][name]
            entry.update(state="failed", finished_at=record["finished_at"])
            if entry.get("started_at"):  # how long it ran before it failed
                entry["seconds"] = round((parse_iso(entry["finished_at"])
                                          - parse_iso(entry["started_at"])).total_seconds(), 4)
        return None

    record = store.update(job_id, mutate)
    store.clear_marker(job_id)
    return record


def count_recovery(store: JobStore, job_id: str, limit: int) -> Optional[bool]:
    """Count one more restart of a job (its ``recoveries``) unless it has had ``limit``: True
    when counted, False when not (the caller gives up: ``give_up``), None when the job is gone."""
    counted = []

    def count(record: dict) -> Optional[bool]:
        if int(record.get("recoveries") or 0) >= limit:
            return False
        record["recoveries"] = int(record.get("recoveries") or 0) + 1
        counted.append(True)
        return None

    return None if store.update(job_id, count) is None else bool(counted)


def give_up(store: JobStore, job_id: str, how: str = "") -> Optional[dict]:
    """Fail a job restarted ``recoveries`` times without finishing (code ``gave_up``): the
    message says ``how`` the last one ended, and the last transient error a task gave up on
    since the job last finished a stage (``last_error``), when there is one."""
    record = store.read_disk(job_id) or {}
    last = record.get("last_error")
    return fail(store, job_id, "gave_up", f"the job was restarted {int(record.get('recoveries') or 0)} "
                f"times without finishing{how}" + (f"; the last error that stopped it: {last}" if last else ""))
