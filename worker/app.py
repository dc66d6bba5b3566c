"""The Celery app: ``celery -A worker.app worker``.

Broker and result backend are both ``TREECORE_REDIS_URL``. Tasks acknowledge late and are
rejected (so redelivered) when their worker process dies; a worker holds one task at a time
so that jobs spread over workers. Task names (``treecore.<stage>``) are the contract with the
service, which enqueues by name and never imports ``worker.tasks``.
"""
from __future__ import annotations

from celery import Celery

from .settings import get_settings

TASK_PREFIX = "treecore."


def task_name(short: str) -> str:
    """``reconstruct`` -> ``treecore.reconstruct``."""
    return TASK_PREFIX + short


def create_celery() -> Celery:
    settings = get_settings()
    app = Celery("treecore", broker=settings.redis_url, backend=settings.redis_url,
                 include=["worker.tasks"])
    transport = {
        "visibility_timeout": settings.visibility_timeout_s,
        "unacked_restore_interval": settings.unacked_restore_interval_s,
        "unacked_restore_throttle": 1,  # the interval alone decides how soon a lost task returns
        "socket_timeout": 10,
        "socket_connect_timeout": 5,
    }
    app.conf.update(
        task_serializer="json",
        result_serializer="json",
        accept_content=["json"],
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        worker_cancel_long_running_tasks_on_connection_loss=False,
        broker_transport_options=transport,
        result_backend_transport_options=transport,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=5,
        result_expires=24 * 3600,
        task_track_started=True,
        task_publish_retry_policy={"max_retries": 3, "interval_start": 0.2,
                                   "interval_step": 0.5, "interval_max": 1.0},
        worker_hijack_root_logger=True,
        worker_send_task_events=False,
    )
    return app


celery_app = create_celery()
app = celery_app  # `celery -A worker.app` looks for `app` or `celery`
