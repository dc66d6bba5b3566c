"""No job is lost: a worker killed mid-stage, Redis restarted empty mid-job or while jobs wait.

Each test has its own redis-server (keeping nothing on disk, like the machine's) on a free
port. ``TREECORE_IT_STAGE_DELAY`` makes every stage last a few seconds, so the kill and the
restart surely land inside a stage.
"""
from __future__ import annotations

import json
import time

import pytest
import redis

from .conftest import cameras_bytes, photo_files, tail, upload

pytestmark = pytest.mark.integration

DELAY = "3"


@pytest.mark.parametrize("how", ["orphan_scan", "broker_redelivery"])
def test_worker_killed_mid_stage(own_stack, photoset, how):
    """The job resumes in the stage it was in: found by the recovery scan (the stage lock is
    free), or with the scan off, when the broker redelivers the unacknowledged task."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY=DELAY,
                      TREECORE_RECOVER_ORPHANS="true" if how == "orphan_scan" else "false",
                      TREECORE_VISIBILITY_TIMEOUT_S="60" if how == "orphan_scan" else "8")
    first = stack.start_worker("doomed")
    stack.start_api()
    r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset))
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    job = stack.wait_job(job_id, lambda j: j["stage"] == "reconstruct" and j["progress"] > 0.35,
                         60, "to be inside reconstruct")
    first.kill9()
    time.sleep(0.5)
    job = stack.job(job_id)
    assert job["state"] == "running" and job["stage"] == "reconstruct"

    stack.start_worker("rescuer")
    job = stack.wait_done(job_id, timeout=120)
    stages = {s["name"]: s for s in job["stages"]}
    assert stages["reconstruct"]["attempts"] >= 2  # the killed attempt, and the redelivered one
    assert stages["calibrate"]["attempts"] == 1  # stages already done were not run again
    assert job["progress"] == 1.0
    r = stack.client.get(f"/jobs/{job_id}/bundle")
    assert r.status_code == 200 and r.content[:2] == b"PK"
    log = tail(stack.workers[1].log, 5000)
    if how == "orphan_scan":  # well before the broker's 60 s
        assert "stage reconstruct was left running by a lost worker" in log, log
    else:
        assert "left running" not in log
        killed = [ln for ln in tail(first.log, 5000).splitlines()
                  if "treecore.reconstruct[" in ln and "received" in ln]
        task_id = killed[-1].split("treecore.reconstruct[")[1].split("]")[0]
        assert f"treecore.reconstruct[{task_id}] received" in log  # the same task, redelivered


def test_redis_restarted_mid_job(own_stack, own_redis, photoset):
    stack = own_stack(TREECORE_IT_STAGE_DELAY=DELAY)
    stack.start_worker()
    stack.start_api()
    r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset))
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    stack.wait_job(job_id, lambda j: j["stage"] == "reconstruct", 60, "to be inside reconstruct")

    own_redis.stop()  # everything in Redis is gone: queue, unacked task, records, markers
    job = stack.job(job_id)  # the API answers from the job folder meanwhile
    assert job["state"] == "running"
    health = stack.client.get("/healthz")
    assert health.status_code == 503 and health.json()["redis"] is False
    time.sleep(1.0)
    own_redis.start()
    assert not redis.Redis.from_url(own_redis.url).exists(f"treecore:job:{job_id}")

    job = stack.wait_done(job_id, timeout=150)
    assert job["progress"] == 1.0
    assert stack.client.get(f"/jobs/{job_id}/bundle").status_code == 200
    # the Redis copy of the record is back
    client = redis.Redis.from_url(own_redis.url)
    assert json.loads(client.get(f"treecore:job:{job_id}"))["state"] == "succeeded"


def test_queued_jobs_survive_redis_restart(own_stack, own_redis, photoset):
    """Jobs waiting in a queue that Redis forgets, and a job uploaded while Redis is down,
    all run once a worker comes up."""
    stack = own_stack()
    stack.start_api()
    photos, cams = photo_files(photoset), cameras_bytes(photoset)
    queued = [upload(stack.client, photos, cams).json()["id"] for _ in range(2)]
    client = redis.Redis.from_url(own_redis.url)
    assert client.llen("celery") == 2

    own_redis.stop()
    r = upload(stack.client, photos, cams)  # Redis is down: the job is kept on disk
    assert r.status_code == 202, r.text
    queued.append(r.json()["id"])
    own_redis.start()
    assert client.llen("celery") == 0  # the broker lost them all
    for job_id in queued:
        assert stack.job(job_id)["state"] == "queued"

    stack.start_worker()
    for job_id in queued:
        job = stack.wait_done(job_id, timeout=120)
        assert job["progress"] == 1.0
    log = tail(stack.workers[0].log, 5000)
    assert log.count("lost by the broker") >= 3, log
