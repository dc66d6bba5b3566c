"""One thin task per stage: resolve the job folder, call ``treecore.stages``, record the result.

Tasks take a job id (and a view index), never data. They acknowledge late and are
redelivered when their worker dies; they are idempotent because every stage writes under a
temporary name and renames, and because a stage the job record marks done is not run again.
Only transient errors (OSError, lost Redis connection) are retried; a ``TreecoreError``
(``InputError``, ...) fails the job with its code and message at once. What a killed run
left half-written, the next run of its stage deletes (``remove_stale_temps``).
"""
from __future__ import annotations

import dataclasses
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional

import kombu.exceptions
import redis
from celery import Task, chord
from celery.exceptions import Ignore
from celery.utils.log import get_task_logger

from treecore import stages
from treecore.errors import CalibrationError, InputError, TreecoreError
from treecore.params import parse_params
from treecore.paths import fsync_path, fsync_tree, remove, temp_siblings
from treecore.progress import Progress

from . import jobs, pipeline
from .app import celery_app, task_name
from .jobs import TERMINAL, JobGone, JobStore, now_iso, overall_progress, parse_iso
from .settings import get_settings

logger = get_task_logger(__name__)

TRANSIENT = (OSError, redis.ConnectionError, redis.TimeoutError, kombu.exceptions.OperationalError)
"""Errors worth a retry: the disk or Redis hiccuped, the input is not at fault."""


class JobCancelled(Exception):
    """Raised from the progress callback to stop a stage whose job was cancelled or deleted."""


_store: Optional[JobStore] = None


def get_store() -> JobStore:
    global _store
    if _store is None:
        _store = JobStore(get_settings())
    return _store


class StageTask(Task):
    """Base of every task here: late acks, retry on transient errors, failures recorded."""

    acks_late = True
    reject_on_worker_lost = True
    throws = (InputError, CalibrationError)  # the user's photos or settings: one INFO line, no traceback
    autoretry_for = TRANSIENT
    max_retries = get_settings().task_max_retries
    retry_backoff = 2
    retry_backoff_max = 30
    retry_jitter = True

    def on_failure(self, exc, task_id, args, kwargs, einfo):
        job_id = args[0] if args else None
        if not job_id:
            return
        store = get_store()
        if isinstance(exc, TRANSIENT):
            # Retries are spent, or the broker was away when the next task was sent: hand the
            # job to the recovery loop (it enqueues jobs that have no enqueued marker).
            logger.warning("job %s: %s gave up on a transient error (%r); left for recovery",
                           job_id, self.name, exc)
            if jobs.is_job_id(job_id):  # what a job that gives up at last says it gave up on
                message = public_message(f"{type(exc).__name__}: {exc}", store.job_dir(job_id))
                try:
                    store.update(job_id, lambda r: r.update(last_error=message))
                except OSError:  # the disk that is full, say: the log has it
                    pass
            store.clear_marker(job_id)
            return
        code = getattr(exc, "code", None) if isinstance(exc, TreecoreError) else None
        full = str(exc) if code else f"{type(exc).__name__}: {exc}"
        message = public_message(full, store.job_dir(job_id)) if jobs.is_job_id(job_id) else full
        jobs.fail(store, job_id, code or "internal_error", message)
        logger.error("job %s failed in %s: %s", job_id, self.name, full)  # the server's paths too


def public_message(message: str, job_dir: Path) -> str:
    """``message`` without the server's paths of the job folder: the uploaded photos by their
    names, the folder itself as "the uploaded photos" (the API's users never see the disk).
    A calibrated photo's path leads from ``calibrate/`` (its frame's file_path is
    ``../input/a.jpg``) and is named as the photo too."""
    for root in dict.fromkeys([str(job_dir), str(job_dir.resolve())]):
        message = message.replace(f"{root}/calibrate/../input/", f"{root}/input/")
        message = message.replace(f"{root}/input/", "").replace(f"{root}/input", "the uploaded photos")
        message = message.replace(f"{root}/", "").replace(root, "the job folder")
    return message


def _is_active(record: Optional[dict]) -> bool:
    return record is not None and record["state"] not in TERMINAL


def _reporter(task: Task, store: JobStore, job_id: str, name: str,
              view: Optional[int]) -> Progress:
    """A progress callback writing (stage, fraction) into the job record (what the service
    reads) and the task state, at most every ``progress_interval_s``; it raises JobCancelled
    once the job is cancelled or deleted."""
    interval = get_settings().progress_interval_s
    last = [0.0]

    def mutate(record: dict, fraction: float) -> Optional[bool]:
        if record["state"] in TERMINAL:
            return False
        entry = record["stages"][name]
        if view is None:
            entry["progress"] = round(max(float(entry.get("progress") or 0.0), fraction), 4)
        else:  # a view at 1.0 is done (``_stage_done``): only ``_mark_done`` says so, once
            # its file is on the disk (``flush_to_disk``), not the stage's last progress call
            views = entry.setdefault("views", {})
            if float(views.get(str(view), 0.0)) < 1.0:
                views[str(view)] = min(round(fraction, 4), _VIEW_RUNNING_MAX)
            entry["progress"] = round(_mean(entry["views"]), 4)
        record["progress"] = overall_progress(record)
        return None

    def progress(done: int, total: int) -> None:
        now = time.monotonic()
        if now - last[0] < interval and done < total:
            return
        last[0] = now
        fraction = min(max(done / total, 0.0), 1.0) if total else 1.0
        record = store.update(job_id, lambda r: mutate(r, fraction))
        if not _is_active(record):
            raise JobCancelled(job_id)
        if not task.request.called_directly and store.redis_ok():
            try:
                task.update_state(state="PROGRESS", meta={"job": job_id, "stage": name,
                                                          "view": view, "done": done, "total": total})
            except Exception:  # the result backend is a convenience; the record is the truth
                pass

    return progress


_VIEW_RUNNING_MAX = 0.9999
"""The most a view's progress says before the view is done (1.0)."""


def _mean(views: dict) -> float:
    return sum(views.values()) / len(views) if views else 0.0


def _stage_done(record: dict, name: str, view: Optional[int]) -> bool:
    entry = record["stages"][name]
    if entry["state"] in ("done", "skipped"):
        return True
    return view is not None and float((entry.get("views") or {}).get(str(view), 0.0)) >= 1.0


def run_stage(task: Task, name: str, job_id: str, view: Optional[int] = None) -> str:
    """Run stage ``name`` (or one view of the textures stage) of a job, once."""
    store = get_store()
    record = store.read_disk(job_id)
    if not _is_active(record):
        raise Ignore()  # deleted, cancelled, or already finished by a duplicate of this task
    if _stage_done(record, name, view):
        return job_id
    try:
        with store.stage_lock(job_id, jobs.lock_name(name, view),
                              still_wanted=lambda: _is_active(store.read_disk(job_id))):
            record = store.read_disk(job_id)  # a duplicate may have finished it while we waited
            if not _is_active(record):
                raise Ignore()
            if _stage_done(record, name, view):
                return job_id
            if _left_running(record, name, view, task) and not _count_lost_run(store, job_id, name, view):
                raise Ignore()
            remove_stale_temps(store, job_id, name, view)
            _mark_running(store, job_id, name, view, task)
            params = parse_params(record["params"])
            job_dir = store.job_dir(job_id)
            progress = _reporter(task, store, job_id, name, view)
            try:  # up to the record saying done: a retry must not find this run "running"
                if view is None:
                    result = stages.run(name, job_dir, params, progress)
                    result = _with_fan_out(store.read_disk(job_id) or record, name, result)
                    stages.record(job_dir, result)  # job/stages/<name>.json, gathered into the manifest
                else:
                    result = stages.textures_view(job_dir, params, view, progress)
                flush_to_disk(_published(job_dir, name, view))
                if store.update(job_id, lambda r: _mark_done(r, name, view, result)) is None:
                    raise JobGone(job_id)
            except Exception as exc:
                if not _is_active(store.read_disk(job_id)):
                    raise JobCancelled(job_id) from None
                if isinstance(exc, TRANSIENT):  # a retry follows: not running meanwhile
                    _mark_pending(store, job_id, name, view)
                raise
    except (JobGone, JobCancelled):
        store.remove_leftovers(job_id)
        logger.info("job %s: cancelled or deleted during %s", job_id, name)
        raise Ignore() from None
    logger.info("job %s: %s%s %s in %.2f s", job_id, name, "" if view is None else f"[{view}]",
                "skipped" if result.skipped else "done", result.seconds)
    return job_id


def _left_running(record: dict, name: str, view: Optional[int], task: Task) -> bool:
    """Whether the record says a run of stage ``name`` (of its view ``view``; of the gather
    of a fanned-out stage, ``gathering``) is going on while this task holds its lock: that
    run died midway (its process was killed). Every other way out of a run marks it done,
    pending or failed, but for a transient error whose mark could not be written (a full
    disk): that run was this very task's, before its retry (``_run_of``)."""
    entry = record["stages"][name]
    running = (None if view is None else str(view)) in jobs.marked_running(entry)
    last = (entry.get("run_by") or {}).get(_run_key(view))
    retried = last is not None and last[0] == task.request.id and last[1] < _run_of(task)[1]
    return running and not retried


def _run_key(view: Optional[int]) -> str:
    return "stage" if view is None else str(view)


def _run_of(task: Task) -> list:
    """[task id, retries] of this run: a retry keeps the task's id and counts one more, the
    broker's redelivery of a run that died keeps both."""
    return [task.request.id, int(task.request.retries or 0)]


def _count_lost_run(store: JobStore, job_id: str, name: str, view: Optional[int]) -> bool:
    """Count a run that died as a recovery of the job (the broker gives a task back at once
    when its worker process dies: a crash or the OOM killer would have it run forever); False
    when the job has had ``max_recoveries`` and fails ``gave_up`` instead."""
    what = f"stage {name}" + ("" if view is None else f" (view {view})")
    counted = jobs.count_recovery(store, job_id, get_settings().max_recoveries)
    if counted is None:
        raise JobGone(job_id)
    if counted:
        logger.warning("job %s: the last run of %s died with its worker; running it again", job_id, what)
        return True
    jobs.give_up(store, job_id, f", the last after its worker process stopped (killed, or crashed) "
                 f"in {what}")
    logger.error("job %s: gave up after the last run of %s died with its worker", job_id, what)
    return False


def remove_stale_temps(store: JobStore, job_id: str, name: str, view: Optional[int] = None) -> list[Path]:
    """Delete the temporaries a killed run of stage ``name`` (of its view ``view``) left
    beside what it publishes (``stages.outputs``): a half-written bundle, say. Called holding
    the stage's lock, so no live run of the stage is writing them. A view's textures have a
    second writer, the textures stage (the gather, for views left missing), so theirs go only
    when that other's lock is free too: they are listed first, and the other writes only
    while holding its lock. Returns what went. Only a help: whatever goes wrong here is
    logged, and the stage runs (and reports a real problem itself)."""
    try:
        job_dir = store.job_dir(job_id)
        if view is not None:  # (path, the lock its other writer holds, or None)
            targets = [(stages.texture_path(job_dir, view), jobs.lock_name(name, None))]
        else:
            targets = [(path, None) for path in stages.outputs(job_dir, name)]
        if name == "textures" and view is None:
            targets += [(stages.texture_path(job_dir, k), jobs.lock_name(name, k))
                        for k in range(stages.view_count(job_dir))]
        removed = []
        for path, other_writer in targets:
            found = temp_siblings(path)
            if found and (other_writer is None or store.stage_lock_free(job_id, other_writer)):
                removed += [p for p in found if remove(p)]
    except Exception as exc:  # noqa: BLE001 (see the docstring)
        logger.warning("job %s: could not look for what a stopped %s left: %s", job_id, name, exc)
        return []
    for path in removed:
        logger.info("job %s: removed %s, left half-written by a stopped run", job_id, path.name)
    return removed


def _with_fan_out(record: dict, name: str, result: stages.StageResult) -> stages.StageResult:
    """The gather task of a fanned-out stage: its time is the stage's wall time since the
    fan-out (not the gather's own, which a retry would restart), and the view tasks' times
    go in info."""
    entry = record["stages"][name]
    view_seconds = list((entry.get("view_seconds") or {}).values())
    if not view_seconds or not entry.get("fanout_started_at"):
        return result
    began = parse_iso(entry["fanout_started_at"])
    wall = (datetime.now(timezone.utc) - began).total_seconds()
    info = {**result.info, "views_fanned_out": len(view_seconds),
            "view_seconds_total": round(sum(view_seconds), 3), "view_seconds_max": round(max(view_seconds), 3)}
    return dataclasses.replace(result, seconds=round(max(wall, result.seconds), 3), info=info)


def _published(job_dir: Path, name: str, view: Optional[int]) -> list[Path]:
    """What a run of stage ``name`` (of its view ``view``) may have published: its
    ``stages.outputs``, a view's textures, and for the textures stage (the gather) every
    view's textures too, for it computes those whose file is missing (the fan-out's own are
    flushed already: flushing them again costs a system call each)."""
    if view is not None:
        return [stages.texture_path(job_dir, view)]
    paths = stages.outputs(job_dir, name)
    if name == "textures":
        paths += [stages.texture_path(job_dir, k) for k in range(stages.view_count(job_dir))]
    return paths


def flush_to_disk(paths: list[Path]) -> None:
    """Put what a stage published (``stages.outputs``: folders and files, each renamed into
    place) on the disk before the durable record says the stage is done, so that a power cut
    cannot leave a job "done" with empty outputs. What is not there (a stage that publishes
    no folder) is passed over."""
    parents = {}
    for path in paths:
        if path.is_dir():
            fsync_tree(path)
        elif path.is_file():
            fsync_path(path)
        else:
            continue
        parents[path.parent] = None
    for parent in parents:  # the renames, each folder once
        fsync_path(parent)


def _mark_running(store: JobStore, job_id: str, name: str, view: Optional[int], task: Task) -> None:
    task_id = task.request.id

    def mutate(record: dict) -> None:
        stamp = now_iso()
        record["state"] = "running"
        record["stage"] = name
        record["started_at"] = record["started_at"] or stamp
        entry = record["stages"][name]
        if entry["state"] != "running" or (view is None and not entry.get("views")):
            entry["started_at"] = stamp  # a gather after a fan-out keeps the first view's start
        entry["state"] = "running"
        entry["attempts"] = int(entry.get("attempts") or 0) + (1 if view is None else 0)
        if view is not None:  # what the recovery scan looks at: a view running, its lock free
            entry["running_views"] = sorted({*entry.get("running_views", []), str(view)})
        elif entry.get("views"):  # the gather of a fan-out: likewise
            entry["gathering"] = True
        entry.setdefault("run_by", {})[_run_key(view)] = _run_of(task)
        if task_id:
            record["task_ids"] = (record.get("task_ids") or [])[-40:] + [task_id]

    if store.update(job_id, mutate) is None:
        raise JobGone(job_id)


def _mark_pending(store: JobStore, job_id: str, name: str, view: Optional[int]) -> None:
    def mutate(record: dict) -> Optional[bool]:
        entry = record["stages"][name]
        if view is not None:  # a view waiting for its retry is not running
            if str(view) not in entry.get("running_views", []):
                return False
            entry["running_views"].remove(str(view))
            return None
        if entry["state"] != "running":
            return False
        entry["state"] = "pending"
        entry.pop("gathering", None)
        return None

    try:
        store.update(job_id, mutate)
    except OSError:
        pass


def _mark_done(record: dict, name: str, view: Optional[int], result: stages.StageResult) -> None:
    record.pop("last_error", None)  # the job got past it: a later give-up is not its doing
    entry = record["stages"][name]
    if view is not None:
        entry.setdefault("views", {})[str(view)] = 1.0
        entry["running_views"] = [v for v in entry.get("running_views", []) if v != str(view)]
        entry["progress"] = round(_mean(entry["views"]), 4)
        entry.setdefault("view_seconds", {})[str(view)] = result.seconds
    else:
        entry.pop("gathering", None)
        entry.update(state="skipped" if result.skipped else "done", skipped=result.skipped,
                     reason=result.reason, seconds=result.seconds, info=result.info,
                     progress=1.0, finished_at=now_iso())
    record["progress"] = overall_progress(record)


def _stage_task(name: str):
    def stage_task(self: Task, job_id: str) -> str:
        return run_stage(self, name, job_id)

    stage_task.__name__ = stage_task.__qualname__ = name
    stage_task.__doc__ = f"Run the {name} stage of a job (``treecore.stages.run({name!r}, ...)``)."
    return celery_app.task(name=task_name(name), base=StageTask, bind=True)(stage_task)


calibrate = _stage_task("calibrate")
matte = _stage_task("matte")
reconstruct = _stage_task("reconstruct")
textures = _stage_task("textures")  # gathers what the per-view tasks left missing
pack = _stage_task("pack")
preview = _stage_task("preview")


@celery_app.task(name=task_name(pipeline.VIEW), base=StageTask, bind=True)
def textures_view(self: Task, job_id: str, view: int) -> str:
    """Textures of one view (``treecore.stages.textures_view``): the fan-out of one job."""
    return run_stage(self, "textures", job_id, view=int(view))


@celery_app.task(name=task_name(pipeline.FAN_OUT), base=StageTask, bind=True)
def textures_fanout(self: Task, job_id: str) -> str:
    """Split the textures stage into one task per view (a chord), so that several workers
    share one job; the chord's callback gathers them and runs the rest of the pipeline."""
    store = get_store()
    record = store.read_disk(job_id)
    if not _is_active(record):
        raise Ignore()
    rest = pipeline.after_fan_out(job_id)
    if _stage_done(record, "textures", None):
        rest.apply_async()
        return job_id
    n_views = int(stages.view_count(store.job_dir(job_id)))

    def mutate(r: dict) -> None:
        entry = r["stages"]["textures"]
        views = entry.get("views") or {}
        entry["views"] = {str(k): float(views.get(str(k), 0.0)) for k in range(n_views)}
        entry["progress"] = round(_mean(entry["views"]), 4)
        if entry["state"] == "pending":
            entry.update(state="running", started_at=now_iso())
        entry["fanout_started_at"] = entry.get("fanout_started_at") or now_iso()
        r.update(state="running", stage="textures")
        r["started_at"] = r["started_at"] or now_iso()

    if store.update(job_id, mutate) is None:
        raise Ignore()
    header = [pipeline.signature(pipeline.VIEW, job_id, k) for k in range(n_views)]
    if header:
        chord(header, rest).apply_async()
    else:
        rest.apply_async()
    logger.info("job %s: textures fanned out over %d views", job_id, n_views)
    return job_id


@celery_app.task(name=task_name(pipeline.FINISH), base=StageTask, bind=True)
def finish(self: Task, job_id: str) -> str:
    """Mark the job succeeded once every stage is done or skipped."""
    store = get_store()
    record = store.read_disk(job_id)
    if not _is_active(record):
        raise Ignore()
    missing = jobs.first_pending_stage(record)
    if missing is not None:
        raise RuntimeError(f"stage {missing!r} did not complete")
    try:
        with store.stage_lock(job_id, "finish", still_wanted=lambda: _is_active(store.read_disk(job_id))):
            if not _is_active(store.read_disk(job_id)):  # a duplicate finished it while we waited
                raise Ignore()
            remove_stale_temps(store, job_id, "finish")
            stages.finalise_bundle(store.job_dir(job_id))  # preview.png and every stage's record
            flush_to_disk(stages.outputs(store.job_dir(job_id), pipeline.FINISH))
    except JobGone:
        raise Ignore() from None

    def mutate(r: dict) -> Optional[bool]:
        if r["state"] in TERMINAL:
            return False
        r.update(state="succeeded", stage=None, progress=1.0, finished_at=now_iso(), error=None)
        return None

    store.update(job_id, mutate)
    store.clear_marker(job_id)
    logger.info("job %s succeeded", job_id)
    return job_id


from . import recovery  # noqa: E402  (starts the recovery loop with the worker)
from . import warmup  # noqa: E402,F401  (compiles the kernels beside a starting worker)

__all__ = ["calibrate", "matte", "reconstruct", "textures_fanout", "textures_view", "textures",
           "pack", "preview", "finish", "recovery"]
