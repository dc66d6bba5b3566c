"""A Celery worker for the integration tests: ``python tests/integration/_worker.py worker ...``.

It is ``celery -A worker.app worker`` with two test-only switches, read from the environment:
``TREECORE_IT_STAGE_DELAY=<seconds>`` sleeps that long (reporting progress) before each
stage, so that a test can kill the worker or restart Redis while a stage is surely running;
``TREECORE_IT_CRASH_STAGE=<name>`` makes the process that runs stage ``name`` kill itself
(SIGKILL) as the stage starts, as a segfault or the OOM killer would. The stages themselves
are treecore's own.
"""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from treecore import stages  # noqa: E402

DELAY = float(os.environ.get("TREECORE_IT_STAGE_DELAY", "0") or 0)
CRASH = os.environ.get("TREECORE_IT_CRASH_STAGE", "")


def _sleep(progress, seconds: float, steps: int = 10) -> None:
    for k in range(steps):
        time.sleep(seconds / steps)
        if progress is not None:
            progress(k + 1, steps)


if DELAY > 0:
    _real_run = stages.run

    def _slow_run(name, job_dir, params, progress=None):
        _sleep(progress, DELAY)
        return _real_run(name, job_dir, params, progress)

    stages.run = _slow_run
    _real_view = stages.textures_view

    def _slow_view(job_dir, params, view_index, progress=None):
        _sleep(progress, DELAY / 4)
        return _real_view(job_dir, params, view_index, progress)

    stages.textures_view = _slow_view


if CRASH:
    _run_before_crash = stages.run

    def _crashing_run(name, job_dir, params, progress=None):
        if name == CRASH:
            os.kill(os.getpid(), signal.SIGKILL)
        return _run_before_crash(name, job_dir, params, progress)

    stages.run = _crashing_run


if __name__ == "__main__":
    from worker.app import celery_app

    celery_app.worker_main(sys.argv[1:] or ["worker", "--pool=solo", "--loglevel=INFO"])
