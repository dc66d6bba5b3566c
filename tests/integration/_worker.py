"""A Celery worker for the integration tests: ``python tests/integration/_worker.py worker ...``.

It is ``celery -A worker.app worker`` with two test-only switches, read from the environment:

- ``TREECORE_IT_STAGE_DELAY=<seconds>``: sleep that long (reporting progress) before each
  stage, so that a test can kill the worker or restart Redis while a stage is surely running;
- ``TREECORE_IT_FAKE_STAGES=1``: stand-in stages that write placeholder outputs, for running
  the suite's plumbing while treecore's own stages are not all there.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from treecore import stages  # noqa: E402

DELAY = float(os.environ.get("TREECORE_IT_STAGE_DELAY", "0") or 0)
FAKE = os.environ.get("TREECORE_IT_FAKE_STAGES") == "1"


def _sleep(progress, seconds: float, steps: int = 10) -> None:
    for k in range(steps):
        time.sleep(seconds / steps)
        if progress is not None:
            progress(k + 1, steps)


# --------------------------------------------------------------------------- fake stages
def _frames(job_dir: Path) -> list[str]:
    meta = json.loads((job_dir / "input" / "transforms.json").read_text())
    return [f["file_path"] for f in meta["frames"]]


def _fake(name: str):
    def stage(job_dir: Path, params, progress) -> stages.StageResult:
        job_dir = Path(job_dir)
        if name == "calibrate" and (job_dir / "input" / "transforms.json").is_file():
            return stages.StageResult(name, skipped=True, reason="cameras given (fake)")
        if name == "matte":
            return stages.StageResult(name, skipped=True, reason="photos carry alpha (fake)")
        out = {"reconstruct": "reconstruct", "textures": "textures", "pack": "bundle",
               "preview": "preview", "calibrate": "calibrate"}[name]
        _sleep(progress, 0.3)
        with stages.atomic_dir(job_dir / out) as tmp:
            if name == "pack":
                stages.write_json(tmp / "manifest.json", {
                    "format_version": 1, "fake": True,
                    "views": [{"name": Path(f).stem} for f in _frames(job_dir)]})
                (tmp / "cells.npz").write_bytes(b"fake")
            else:
                (tmp / "done.txt").write_text(name)
        return stages.StageResult(name, info={"fake": True})

    return stage


def _fake_view_count(job_dir) -> int:
    return len(_frames(Path(job_dir)))


def _fake_textures_view(job_dir, params, view_index, progress=None) -> stages.StageResult:
    _sleep(progress, 0.2, steps=2)
    folder = Path(job_dir) / ".fake_views"
    folder.mkdir(exist_ok=True)
    (folder / f"view_{view_index}.txt").write_text("ok")
    return stages.StageResult("textures", info={"view": view_index})


if FAKE:
    for _name in stages.STAGES:
        stages._STAGE_FUNCTIONS[_name] = _fake(_name)
    stages.view_count = _fake_view_count
    stages.textures_view = _fake_textures_view

if DELAY > 0:
    _real_run = stages.run

    def _slow_run(name, job_dir, params, progress=None):
        _sleep(progress, DELAY)
        return _real_run(name, job_dir, params, progress)

    stages.run = _slow_run
    if hasattr(stages, "textures_view"):
        _real_view = stages.textures_view

        def _slow_view(job_dir, params, view_index, progress=None):
            _sleep(progress, DELAY / 4)
            return _real_view(job_dir, params, view_index, progress)

        stages.textures_view = _slow_view


if __name__ == "__main__":
    from worker.app import celery_app

    celery_app.worker_main(sys.argv[1:] or ["worker", "--pool=solo", "--loglevel=INFO"])
