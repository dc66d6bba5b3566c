"""The task graph of one job, built from task names only (the service imports this).

    calibrate | matte | reconstruct | textures_fanout
                                       └─ chord(textures_view x n_views) ─> textures | pack | preview | finish

Every signature is immutable and carries only the job id (and the view index): tasks read
what they need from the job folder. Each task skips a stage its job record says is done, so
the graph can be started again from any stage (``start``) after a loss.
"""
from __future__ import annotations

import logging
from typing import Optional

import kombu.exceptions
from celery import Celery, chain
from celery.canvas import Signature

from treecore.stages import STAGES

from .app import celery_app, task_name
from .jobs import JobStore

log = logging.getLogger(__name__)

FAN_OUT = "textures_fanout"
VIEW = "textures_view"
FINISH = "finish"


def signature(short: str, *args, app: Celery = celery_app) -> Signature:
    return app.signature(task_name(short), args=args, immutable=True)


def after_fan_out(job_id: str, app: Celery = celery_app) -> Signature:
    """What runs once every view has its textures: gather, pack, preview, finish."""
    names = list(STAGES[STAGES.index("textures"):]) + [FINISH]
    return chain(*(signature(n, job_id, app=app) for n in names))


def graph(job_id: str, start: Optional[str] = "calibrate", app: Celery = celery_app) -> Signature:
    """The tasks that take a job from stage ``start`` (None: all done, only finish) to the end."""
    if start is None:
        return chain(signature(FINISH, job_id, app=app))
    names: list[str] = []
    for name in STAGES[STAGES.index(start):]:
        if name == "textures":
            names.append(FAN_OUT)  # the fan-out task enqueues the rest (see after_fan_out)
            break
        names.append(name)
    else:
        names.append(FINISH)
    return chain(*(signature(n, job_id, app=app) for n in names))


def enqueue(store: JobStore, job_id: str, start: Optional[str] = "calibrate",
            app: Celery = celery_app) -> list[str]:
    """Hand the job to the broker from stage ``start``; returns the task ids (for revoke).

    The enqueued marker is set first, so a recovery scan never takes a job in flight for lost;
    when Redis does not answer that, nothing is sent. Raises kombu's OperationalError when the
    broker is unreachable (the marker is then removed, if Redis allows, and the recovery loop
    enqueues the job later).
    """
    if not store.set_marker(job_id):  # Redis did not answer: the publish would wait on it too
        raise kombu.exceptions.OperationalError("Redis did not answer: the job's enqueued marker "
                                                "is not set, so the recovery loop enqueues it")
    sig = graph(job_id, start, app=app)
    try:
        # No one reads a task's result (the job record is the truth): without ignore_result the
        # sender subscribes to the first task's, and with Redis away that subscription retries
        # for about 20 s before it fails, holding the upload or whichever request the garbage
        # collector runs in.
        result = sig.apply_async(ignore_result=True)
    except Exception:
        store.clear_marker(job_id)
        raise
    ids = []
    node = result
    while node is not None:
        ids.append(node.id)
        node = node.parent
    ids.reverse()

    def remember(record: dict) -> None:
        record["task_ids"] = (record.get("task_ids") or [])[-20:] + ids

    store.update(job_id, remember)
    log.info("job %s enqueued from %s (%d tasks)", job_id, start or FINISH, len(ids))
    return ids
