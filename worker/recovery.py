"""Recovery loop: enqueue again the jobs the broker lost.

Redis here may keep nothing on disk, so a Redis restart empties the queues, the
unacknowledged tasks, the chord counters and the job records' Redis copies at once. The job
folders keep everything. Every worker runs this loop in a thread beside its consumer: a job
whose ``job.json`` says queued or running but whose *enqueued marker* (``worker.jobs``) has
been missing from Redis for ``recovery_grace_s`` is claimed (``SET NX``, so one worker wins)
and enqueued from its first stage that is neither done nor skipped. Duplicates that may
still be in flight are harmless: stages are idempotent, serialised by a per-stage lock,
and skipped once the record says done.

A worker killed mid-task is found here too (``recover_orphans``): its stage, or one view of
the textures fan-out, shows running while its lock is free. Without this scan its task,
never acknowledged, would wait for the broker's ``visibility_timeout_s`` (an hour).
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Optional

from celery import signals

from . import jobs, pipeline
from .jobs import TERMINAL, JobStore
from .settings import Settings, get_settings

log = logging.getLogger(__name__)


class Recovery:
    """One scan at a time over the job folders (see the module docstring)."""

    def __init__(self, store: JobStore, settings: Settings):
        self.store = store
        self.settings = settings
        self.missing_since: dict[str, float] = {}

    def scan(self, now: Optional[float] = None) -> list[str]:
        """Enqueue lost jobs; returns the ids enqueued."""
        now = time.monotonic() if now is None else now
        enqueued = []
        seen = set()
        self.store.sweep(self.settings.upload_expiry_s)
        for job_id in self.store.job_ids():
            record = self.store.read_disk(job_id)
            if record is None or record["state"] in TERMINAL:
                continue
            seen.add(job_id)
            if self.store.get_redis(job_id) is None:
                self.store.put_redis(record)  # the Redis copy is back for the service
            marker = self.store.has_marker(job_id)
            if marker is None:  # Redis is away: nothing to decide now
                return enqueued
            if marker:
                self.missing_since.pop(job_id, None)
                if self.settings.recover_orphans and self._orphan(job_id, record, now, seen):
                    enqueued.append(job_id)
                continue
            first = self.missing_since.setdefault(job_id, now)
            if now - first < self.settings.recovery_grace_s:
                continue
            if not self.store.set_marker(job_id, only_if_missing=True):
                continue  # another worker claimed it
            self.missing_since.pop(job_id, None)
            self._release_dead_runs(job_id)
            if self._recover(job_id, record, "lost by the broker"):
                enqueued.append(job_id)
        for job_id in set(self.missing_since) - seen:
            del self.missing_since[job_id]
        return enqueued

    def _orphan(self, job_id: str, record: dict, now: float, seen: set) -> bool:
        """Enqueue again a job whose running stage, or running view of the textures fan-out,
        no process runs (its worker died).

        A task takes its lock (the stage's, or the view's) before it marks itself running and
        marks itself done before it lets go, so "running" with a free lock, seen twice
        ``recovery_grace_s`` apart, is a dead worker. A fanned-out stage is running while its
        view tasks wait in the queue, holding no lock: only the views in its
        ``running_views`` count, and its gather once that marks itself ``gathering``. The job
        is enqueued again from that stage; what is done is skipped, and a duplicate of the
        lost task, redelivered later, finds it done.
        """
        if record["state"] != "running":
            return False
        for name, entry in record["stages"].items():
            if entry["state"] != "running":
                continue
            views = jobs.marked_running(entry)
            # every lock is looked at, so that no clock restarts; one crash, one recovery
            dead = [v for v in views if self._dead(job_id, jobs.lock_name(name, v), now, seen)]
            if not dead:
                continue

            def claim(r: dict, name=name, dead=dead):
                e = r["stages"][name]
                if r["state"] != "running" or e["state"] != "running":
                    return False  # finished meanwhile, or another worker claimed it
                return None if self._release(job_id, name, e, dead) else False

            claimed = self.store.update(job_id, claim)
            if claimed is None or claimed["stages"][name]["state"] != "pending":
                continue
            views = [v for v in dead if v is not None]
            what = (f"stage {name}" if not views else
                    f"stage {name}, view{'s' if len(views) > 1 else ''} {', '.join(views)},")
            return self._recover(job_id, claimed, f"{what} was left running by a lost worker")
        return False

    def _release(self, job_id: str, name: str, entry: dict, runs: list) -> list:
        """Mark stage ``name`` pending in its record ``entry`` (under the record's lock) when
        any of ``runs`` (views, None for the stage's own run) is marked running with its
        lock free: that run died, and the task enqueued again must not count it a second
        time (``worker.tasks._left_running``). Returns the runs released."""
        gone = [v for v in runs if v in jobs.marked_running(entry)
                and self.store.stage_lock_free(job_id, jobs.lock_name(name, v))]
        if gone:
            entry["state"] = "pending"
            entry.pop("gathering", None)
            if "running_views" in entry:
                entry["running_views"] = [v for v in entry["running_views"] if v not in gone]
        return gone

    def _release_dead_runs(self, job_id: str) -> None:
        """Before a job the broker lost is enqueued again: release every run its record marks
        running whose lock is free (its worker died with the broker's state: a power cut).
        A run whose lock is held goes on, and the task enqueued again waits for it."""
        def release(r: dict) -> Optional[bool]:
            if r["state"] != "running":
                return False
            released = [self._release(job_id, name, e, jobs.marked_running(e))
                        for name, e in r["stages"].items() if e["state"] == "running"]
            return None if any(released) else False

        self.store.update(job_id, release)

    def _dead(self, job_id: str, lock: str, now: float, seen: set) -> bool:
        """Whether ``lock`` has been free since a scan ``recovery_grace_s`` ago (the first
        scan that finds it free starts the clock; one that finds it held stops it)."""
        key = f"{job_id}:{lock}"
        seen.add(key)
        if not self.store.stage_lock_free(job_id, lock):
            self.missing_since.pop(key, None)
            return False
        first = self.missing_since.setdefault(key, now)
        if now - first < self.settings.recovery_grace_s:
            return False
        self.missing_since.pop(key, None)
        return True

    def _recover(self, job_id: str, record: dict, why: str) -> bool:
        counted = jobs.count_recovery(self.store, job_id, self.settings.max_recoveries)
        if counted is False:
            jobs.give_up(self.store, job_id)
        if not counted:
            return False
        start = jobs.first_pending_stage(record)
        try:
            pipeline.enqueue(self.store, job_id, start)
        except Exception as exc:  # broker away again: the marker is gone, next scan retries
            log.warning("job %s: could not enqueue again (%s)", job_id, exc)
            return False
        log.warning("job %s: %s; enqueued again from %s", job_id, why, start or "finish")
        return True


class RecoveryThread(threading.Thread):
    def __init__(self, recovery: Recovery, interval_s: float):
        super().__init__(name="treecore-recovery", daemon=True)
        self.recovery = recovery
        self.interval_s = interval_s
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.is_set():
            try:
                self.recovery.scan()
            except Exception:  # never let the loop die
                log.exception("recovery scan failed")
            self.stopped.wait(self.interval_s)

    def stop(self) -> None:
        self.stopped.set()


_thread: Optional[RecoveryThread] = None


@signals.worker_ready.connect
def _start(**_kwargs) -> None:
    global _thread
    settings = get_settings()
    if _thread is None:
        from .tasks import get_store

        _thread = RecoveryThread(Recovery(get_store(), settings), settings.recovery_interval_s)
        _thread.start()
        log.info("recovery loop every %.1f s over %s", settings.recovery_interval_s,
                 settings.data_root)


@signals.worker_shutdown.connect
def _stop(**_kwargs) -> None:
    if _thread is not None:
        _thread.stop()
