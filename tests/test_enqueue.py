"""Handing a job to the broker (``worker.pipeline.enqueue``) when Redis is away: the upload is
kept on disk for the recovery loop, so the call must give up as quickly as the publish does."""
import time
from types import SimpleNamespace

import kombu.exceptions
import pytest
from celery import Celery

from worker import pipeline
from worker.app import celery_app

NOBODY = "redis://127.0.0.1:1/0"
"""No server listens on port 1: every connection is refused at once."""


class _Store:
    """The three calls ``enqueue`` makes on a ``JobStore``, with nothing behind them."""

    def __init__(self, redis_answers: bool = True):
        self.redis_answers = redis_answers

    def set_marker(self, job_id):
        return self.redis_answers

    def clear_marker(self, job_id):
        return None

    def update(self, job_id, mutate):
        return None


def test_enqueue_gives_up_within_the_publish_retries_when_redis_is_away():
    """The API never reads a task's result; subscribing to the first one's made the result
    backend retry its reconnection for 19 s, holding the upload (or whichever request the
    garbage collector ran in), then fail with a RuntimeError instead of the broker's error."""
    app = Celery("treecore-test", broker=NOBODY, backend=NOBODY)
    app.conf.update({key: celery_app.conf[key] for key in (
        "broker_transport_options", "result_backend_transport_options",
        "task_publish_retry_policy", "broker_connection_timeout")})
    start = time.monotonic()
    with pytest.raises(kombu.exceptions.OperationalError):
        pipeline.enqueue(_Store(), "0" * 32, app=app)
    assert time.monotonic() - start < 8.0


def test_nothing_is_sent_when_the_enqueued_marker_cannot_be_set(monkeypatch):
    """Redis did not answer the marker (``JobStore.set_marker`` waits 3 s at most): the publish
    would wait on it too, up to a minute with a Redis that hangs (stopped, or cut off), and
    the job, with no marker, is the recovery loop's anyway."""
    sent = []
    monkeypatch.setattr(pipeline, "graph", lambda *args, **kwargs: SimpleNamespace(
        apply_async=lambda **options: sent.append(options)))
    with pytest.raises(kombu.exceptions.OperationalError, match="marker"):
        pipeline.enqueue(_Store(redis_answers=False), "0" * 32)
    assert sent == []
