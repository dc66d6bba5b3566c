"""No job is lost: a worker killed mid-stage, Redis restarted empty mid-job or while jobs wait.

Each test has its own redis-server (keeping nothing on disk, like the machine's) on a free
port. ``TREECORE_IT_STAGE_DELAY`` makes every stage last a few seconds, so the kill and the
restart surely land inside a stage.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
import redis

from tests.conftest import fill_disk
from treecore.paths import temp_sibling

from .conftest import (MAIN_REDIS_URL, cameras_bytes, leftovers, make_photoset, photo_files, tail,
                       upload, wait_for, zipped_photoset)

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
    job_id = stack.submit(photoset)
    job = stack.wait_job(job_id, lambda j: j["stage"] == "reconstruct" and j["progress"] > 0.35,
                         60, "to be inside reconstruct")
    first.kill9()
    time.sleep(0.5)
    job = stack.job(job_id)
    assert job["state"] == "running" and job["stage"] == "reconstruct"
    half_written = _left_by_killed_writers(stack.data_dir / job_id)

    stack.start_worker("rescuer")
    seen = []  # (the job's progress, reconstruct's) at every poll, through the rescue

    def ended(j: dict) -> bool:
        seen.append((j["progress"], next(s["progress"] for s in j["stages"] if s["name"] == "reconstruct")))
        return j["state"] in ("succeeded", "failed", "cancelled")

    stack.wait_job(job_id, ended, 120, "to finish")
    job = stack.wait_done(job_id)
    # the second attempt counts from where the first got to: progress never falls
    assert [p for p, _ in seen] == sorted(p for p, _ in seen), seen
    assert [r for _, r in seen] == sorted(r for _, r in seen), seen
    stages = {s["name"]: s for s in job["stages"]}
    assert stages["reconstruct"]["attempts"] >= 2  # the killed attempt, and the redelivered one
    assert stages["calibrate"]["attempts"] == 1  # stages already done were not run again
    assert job["progress"] == 1.0
    r = stack.client.get(f"/jobs/{job_id}/bundle")
    assert r.status_code == 200 and r.content[:2] == b"PK"
    log = tail(stack.workers[1].log, 5000)
    assert not [p.name for p in half_written if p.exists()]  # each went when its stage ran again
    assert "left half-written by a stopped run" in log
    if how == "orphan_scan":  # well before the broker's 60 s
        assert "stage reconstruct was left running by a lost worker" in log, log
    else:
        assert "left running" not in log
        killed = [ln for ln in tail(first.log, 5000).splitlines()
                  if "treecore.reconstruct[" in ln and "received" in ln]
        task_id = killed[-1].split("treecore.reconstruct[")[1].split("]")[0]
        assert f"treecore.reconstruct[{task_id}] received" in log  # the same task, redelivered


def _textures_entry(record: Path) -> dict:
    """The textures stage's entry of a job record; {} while the record is being replaced."""
    try:
        return json.loads(record.read_text())["stages"]["textures"]
    except (OSError, ValueError):  # between its atomic rewrites
        return {}


def test_a_gather_whose_worker_died_is_recovered(own_stack, photoset):
    """A gather whose worker died without the broker knowing (a host gone: no pool parent
    to give the task back): the recovery scan finds the gather marked running with its lock
    free, and enqueues the job again from the textures stage, where the lost task would
    wait for the broker's redelivery (here 300 s; an hour by default)."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY="2", TREECORE_VISIBILITY_TIMEOUT_S="300")
    first = stack.start_worker("doomed")
    stack.start_api()
    job_id = stack.submit(photoset)
    record = stack.data_dir / job_id / "job.json"
    wait_for(lambda: _textures_entry(record).get("gathering"), 120, "the gather to run",
             stack.logs, every=0.05)
    first.kill9()
    rescuer = stack.start_worker("rescuer")
    job = stack.wait_done(job_id, timeout=150)
    assert job["state"] == "succeeded"
    assert "stage textures was left running by a lost worker" in tail(rescuer.log, 5000)


def test_worker_killed_in_a_view_of_the_fan_out(own_stack, photoset):
    """A view task of the textures fan-out whose worker died shows running with its lock free:
    the recovery scan fans the stage out again and the job finishes, where the lost task,
    never acknowledged, would wait for the broker's redelivery (here 300 s; an hour by
    default) with the job showing 'running textures' all along."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY="4", TREECORE_VISIBILITY_TIMEOUT_S="300")
    first = stack.start_worker("doomed")
    stack.start_api()
    job_id = stack.submit(photoset)
    record = stack.data_dir / job_id / "job.json"
    running = wait_for(lambda: _textures_entry(record).get("running_views"), 90,
                       "a view of the fan-out to run", stack.logs, every=0.05)
    first.kill9()
    stack.start_worker("rescuer")
    job = stack.wait_done(job_id, timeout=150)
    stages = {s["name"]: s for s in job["stages"]}
    assert stages["textures"]["views_done"] == stages["textures"]["views_total"]
    assert json.loads(record.read_text())["stages"]["textures"]["running_views"] == []
    log = tail(stack.workers[1].log, 5000)
    assert f"stage textures, view {running[0]}, was left running by a lost worker" in log, log
    r = stack.client.get(f"/jobs/{job_id}/bundle")
    assert r.status_code == 200 and r.content[:2] == b"PK"


def test_one_crash_in_the_fan_out_costs_one_recovery(tmp_path, monkeypatch):
    """A worker running several views dies: one scan takes every dead view back and fans the
    stage out once (each view once cost a recovery of its own: six views, a job 'gave_up')."""
    from worker import jobs, pipeline
    from worker.jobs import JobStore
    from worker.recovery import Recovery
    from worker.settings import Settings

    settings = Settings(data_dir=tmp_path / "jobs", redis_url=MAIN_REDIS_URL, recovery_grace_s=60)
    store = JobStore(settings)
    job_id = jobs.new_job_id()
    record = jobs.new_record(job_id, {}, {})
    record["state"] = "running"
    for name in ("calibrate", "matte", "reconstruct"):
        record["stages"][name]["state"] = "done"
    record["stages"]["textures"].update(state="running", views={str(k): 0.0 for k in range(6)},
                                        running_views=["0", "1", "2"])
    (store.root / job_id).mkdir(parents=True)
    JobStore.write_initial(store.root / job_id, record)
    store.set_marker(job_id)
    enqueued = []

    def enqueue(store_, job_id_, start="calibrate", app=None):  # the fan-out task, run at once
        enqueued.append(start)
        store_.update(job_id_, lambda r: r["stages"]["textures"].update(state="running") and None)
        return []

    monkeypatch.setattr(pipeline, "enqueue", enqueue)
    recovery = Recovery(store, settings)
    try:
        for t in range(0, 400, 30):
            recovery.scan(now=float(t))
        after = store.read_disk(job_id)
        assert enqueued == ["textures"] and after["recoveries"] == 1 and after["state"] == "running"
        assert after["stages"]["textures"]["running_views"] == []
    finally:
        store.clear_marker(job_id)


def test_concurrent_updates_of_a_record_are_never_lost(main_redis, tmp_path):
    """Workers and the API change one job.json at once (progress, views done, a cancel), each
    a read-modify-write under the job's flock: none is lost. Four stores (their own file
    descriptors, as four processes have) add 1 fifty times each."""
    from concurrent.futures import ThreadPoolExecutor

    from worker.jobs import JobStore, new_job_id, new_record
    from worker.settings import Settings

    settings = Settings(data_dir=tmp_path / "jobs", redis_url=main_redis)
    job_id = new_job_id()
    (settings.data_root / job_id).mkdir()
    JobStore.write_initial(settings.data_root / job_id, new_record(job_id, {}, {}))

    def add(_):
        store = JobStore(settings)
        for _ in range(50):
            store.update(job_id, lambda r: r.update(recoveries=r["recoveries"] + 1))

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(add, range(4)))
    store = JobStore(settings)
    assert store.read_disk(job_id)["recoveries"] == 200
    assert store.get_redis(job_id)["recoveries"] == 200  # the Redis copy is the last one written
    assert store.delete(job_id)


def _left_by_killed_writers(job_dir: Path) -> list[Path]:
    """What writers killed midway would leave beside outputs of the stages a job has still to
    run (reconstruct, the textures of view 0, pack replacing a bundle, preview's record): the
    ``temp_sibling`` names that ``atomic_dir``, ``replace_dir`` and ``atomic_file`` write."""
    folders = [temp_sibling(job_dir / "reconstruct"), temp_sibling(job_dir / "bundle", "old")]
    files = [temp_sibling(job_dir / "textures" / "view_0000.npz"), temp_sibling(job_dir / "stages" / "preview.json")]
    for folder in folders:
        folder.mkdir()
        (folder / "grid.npz").write_bytes(b"half a file")
    for file in files:
        file.parent.mkdir(exist_ok=True)
        file.write_bytes(b"half a file")
    return folders + files


def test_only_temporaries_no_live_run_writes_are_removed(tmp_path):
    """A stage's run removes the temporaries beside its outputs, but a view's textures have two
    writers (the view's task and the gather): while the other holds its lock, they stay."""
    from worker.jobs import JobStore, new_job_id
    from worker.settings import Settings
    from worker.tasks import remove_stale_temps

    store = JobStore(Settings(data_dir=tmp_path / "jobs", redis_url=MAIN_REDIS_URL))  # locks: files only
    job_id = new_job_id()
    job = store.job_dir(job_id)
    make_photoset(job / "input", n=2, size=16)
    view0, view1 = (temp_sibling(job / "textures" / f"view_{k:04d}.npz") for k in (0, 1))
    record, other = temp_sibling(job / "stages" / "textures.json"), temp_sibling(job / "stages" / "pack.json")
    manifest = temp_sibling(job / "bundle" / "manifest.json")
    for path in (view0, view1, record, other, manifest):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"half a file")

    with store.stage_lock(job_id, "textures_view_0"):  # view 0's task is live: the gather leaves its file
        assert remove_stale_temps(store, job_id, "textures") == [record, view1]
    assert view0.exists() and other.exists() and manifest.exists()
    view1.write_bytes(b"half a file")
    with store.stage_lock(job_id, "textures"):  # the gather is live: view 1's task leaves its file
        assert remove_stale_temps(store, job_id, "textures", view=1) == []
    assert remove_stale_temps(store, job_id, "textures", view=1) == [view1]
    assert remove_stale_temps(store, job_id, "textures", view=0) == [view0]
    assert remove_stale_temps(store, job_id, "finish") == [manifest]
    assert other.exists()


def test_the_sweep_removes_what_killed_processes_left_and_nothing_live(tmp_path):
    """Deleted jobs' trash at once; abandoned uploads and the API's half-written previews and
    GLBs once older than the upload expiry; a live upload, a live request's temporary and
    every finished file stay."""
    from worker.jobs import HEALTH_PROBE, JobStore, new_job_id
    from worker.settings import Settings

    store = JobStore(Settings(data_dir=tmp_path / "jobs", redis_url=MAIN_REDIS_URL))  # files only
    root, job = store.root, store.job_dir(new_job_id())
    hour_ago = time.time() - 3600

    def make(path: Path, *, folder: bool = False, old: bool = False) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        if folder:
            path.mkdir()
            (path / "photo.png").write_bytes(b"x")
        else:
            path.write_bytes(b"x")
        if old:
            os.utime(path, (hour_ago, hour_ago))
        return path

    gone = [make(root / ".trash-abc", folder=True), make(root / ".upload-old", folder=True, old=True),
            make(temp_sibling(job / "previews" / "az0_el0_dauto_64x64.png"), old=True),
            make(temp_sibling(job / "exports" / "tree.glb"), old=True),
            make(root / f"{HEALTH_PROBE}0123abcd", old=True)]  # /healthz killed between write and unlink
    kept = [make(root / ".upload-live", folder=True), make(temp_sibling(job / "previews" / "live.png")),
            make(root / f"{HEALTH_PROBE}live"),
            make(job / "previews" / "az0_el0_dauto_64x64.png", old=True), make(job / "job.json", old=True),
            make(job / "exports" / "tree.glb", old=True), make(temp_sibling(job / "bundle"), folder=True, old=True)]
    assert store.sweep(upload_expiry_s=600) == len(gone)
    assert [p.name for p in gone if p.exists()] == []
    assert [p.name for p in kept if not p.exists()] == []
    assert store.sweep(upload_expiry_s=600) == 0


def test_redis_restarted_mid_job(own_stack, own_redis, photoset):
    stack = own_stack(TREECORE_IT_STAGE_DELAY=DELAY)
    stack.start_worker()
    stack.start_api()
    job_id = stack.submit(photoset)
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


def test_a_power_cut_mid_stage_costs_one_recovery(own_stack, own_redis, photoset):
    """A power cut: the worker dies mid-stage and Redis comes back empty. The recovery scan
    enqueued the job again (a recovery counted), and the task it sent found the stage still
    marked running by the dead run and counted a second recovery for the same cut (of
    TREECORE_MAX_RECOVERIES, 5 by default). The scan releases the dead run's mark first."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY=DELAY)
    first = stack.start_worker("doomed")
    stack.start_api()
    job_id = stack.submit(photoset)
    stack.wait_job(job_id, lambda j: j["stage"] == "reconstruct", 60, "to be inside reconstruct")
    first.kill9()
    own_redis.restart()  # empty: queue, unacked task, markers
    rescuer = stack.start_worker("rescuer")
    job = stack.wait_done(job_id, timeout=150)
    assert job["state"] == "succeeded"
    record = json.loads((stack.data_dir / job_id / "job.json").read_text())
    assert record["recoveries"] == 1, record
    assert "died with its worker" not in tail(rescuer.log, 5000)


def test_queued_jobs_survive_redis_restart(own_stack, own_redis, photoset):
    """Jobs waiting in a queue that Redis forgets, and a job uploaded while Redis is down,
    all run once a worker comes up."""
    stack = own_stack(TREECORE_RECOVERY_GRACE_S="4")
    stack.start_api()
    photos, cams = photo_files(photoset), cameras_bytes(photoset)
    queued = [upload(stack.client, photos, cams).json()["id"] for _ in range(2)]
    client = redis.Redis.from_url(own_redis.url)
    assert client.llen("celery") == 2

    own_redis.stop()
    began = time.monotonic()
    r = upload(stack.client, photos, cams)  # Redis is down: the job is kept on disk
    assert r.status_code == 202, r.text
    # at once: subscribing to the first task's result (which nothing reads) held it 19 s
    assert time.monotonic() - began < 8
    queued.append(r.json()["id"])
    own_redis.start()
    assert client.llen("celery") == 0  # the broker lost them all
    for job_id in queued:
        assert stack.job(job_id)["state"] == "queued"

    stack.start_worker()
    # a job looks lost for the recovery grace before it is enqueued again (not at first sight)
    time.sleep(1.5)
    for job_id in queued:
        record = json.loads((stack.data_dir / job_id / "job.json").read_text())
        assert (record["state"], record["recoveries"]) == ("queued", 0), job_id
    for job_id in queued:
        job = stack.wait_done(job_id, timeout=120)
        assert job["progress"] == 1.0
    log = tail(stack.workers[0].log, 5000)
    assert log.count("lost by the broker") >= 3, log


def test_a_deleted_jobs_folder_made_again_by_a_late_writer_goes(tmp_path):
    """A preview (or GLB, or a stage) that was rendering when its job was deleted wrote its
    file into a new folder of the job's name, without job.json: no request could reach it
    (404) and nothing removed it. It goes once older than the upload expiry (it may be a
    folder still arriving over a network mount)."""
    from worker.jobs import JobStore, new_job_id, new_record
    from worker.settings import Settings

    store = JobStore(Settings(data_dir=tmp_path / "jobs", redis_url=MAIN_REDIS_URL))
    live, orphan = new_job_id(), new_job_id()
    preview = Path("previews") / "az0_el0_dauto_64x64.png"
    for job_id in (live, orphan):
        (store.root / job_id / preview).parent.mkdir(parents=True)
        (store.root / job_id / preview).write_bytes(b"png")
    JobStore.write_initial(store.root / live, new_record(live, {}, {}))
    assert store.sweep(upload_expiry_s=600) == 0
    hour_ago = time.time() - 3600
    for job_id in (live, orphan):
        os.utime(store.root / job_id, (hour_ago, hour_ago))
    assert store.sweep(upload_expiry_s=600) == 1
    assert sorted(p.name for p in store.root.iterdir()) == [live]
    assert (store.root / live / preview).is_file()


@pytest.mark.parametrize("stage", ["reconstruct", "textures"])
def test_a_stage_that_kills_its_worker_gives_up(own_stack, photoset, stage):
    """A stage that kills the process running it (a segfault, the OOM killer): the worker
    replaces its pool process and the broker gives the task back at once
    (``task_reject_on_worker_lost``). Each such run counts a recovery, so the job fails
    ``gave_up`` after ``TREECORE_MAX_RECOVERIES`` (it ran for ever: eight kills, still
    running, 0 recoveries). So for the textures stage's gather (the chord's callback, after
    every view's task), whose record showed only a fanned-out stage running, which its rerun
    did not take for a dead run (55 kills in 120 s): it marks itself ``gathering``."""
    stack = own_stack(TREECORE_IT_CRASH_STAGE=stage, TREECORE_MAX_RECOVERIES="2",
                      TREECORE_RECOVER_ORPHANS="false")
    worker = stack.start_worker("crashing", pool="prefork")
    stack.start_api()
    job_id = stack.submit(photoset)
    job = stack.wait_job(job_id, lambda j: j["state"] != "running" and j["state"] != "queued", 120,
                         "to give up")
    assert job["state"] == "failed" and job["error"]["code"] == "gave_up", job
    assert f"stopped (killed, or crashed) in stage {stage}" in job["error"]["message"]
    assert json.loads((stack.data_dir / job_id / "job.json").read_text())["recoveries"] == 2
    if stage == "textures":
        textures = next(s for s in job["stages"] if s["name"] == "textures")
        assert textures["views_done"] == textures["views_total"]  # the views themselves ran
    log = tail(worker.log, 20000)
    assert log.count(f"the last run of stage {stage} died with its worker; running it again") == 2, log
    assert worker.alive()  # the worker itself lives on and takes the next job


def test_a_redis_that_hangs_holds_no_request(own_stack, own_redis, photoset):
    """A Redis that stops answering (paused, or cut off) rather than refusing: an upload took
    61 s before its 202 (longer than many clients wait: they upload again), and every status
    poll 3 s. The job, kept on disk, runs once Redis is back."""
    import signal

    stack = own_stack()
    stack.start_worker()
    stack.start_api()
    redis_pid = own_redis.proc.p.pid
    os.kill(redis_pid, signal.SIGSTOP)
    try:
        began = time.monotonic()
        r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset))
        took = time.monotonic() - began
        assert r.status_code == 202 and took < 15, (r.status_code, took)
        job_id = r.json()["id"]
        stack.job(job_id)  # the first request after a failure may wait out the client's timeout
        polls = []
        for _ in range(3):
            began = time.monotonic()
            assert stack.job(job_id)["state"] == "queued"
            polls.append(time.monotonic() - began)
        assert max(polls) < 1.0, polls
    finally:
        os.kill(redis_pid, signal.SIGCONT)
    job = stack.wait_done(job_id, timeout=150)
    assert job["progress"] == 1.0


def test_the_redis_backoff_is_the_server_s(own_redis, tmp_path):
    """A Redis that failed is passed over for a few seconds by every store of the process that
    talks to that server, whatever its client or database (it was keyed by the client's
    ``id``, which a freed client's successor may take), and by no store of another server."""
    from worker.jobs import JobStore, new_record, redis_client
    from worker.settings import Settings

    def store(url: str) -> JobStore:
        return JobStore(Settings(redis_url=url, data_dir=tmp_path), redis.Redis.from_url(
            url, socket_timeout=2, socket_connect_timeout=2))

    own_redis.stop()
    try:
        down = store(own_redis.url.rsplit("/", 1)[0] + "/3")
        assert down.put_redis(new_record("0" * 32, {}, {})) is False and not down.redis_ok()
        assert not store(own_redis.url.rsplit("/", 1)[0] + "/5").redis_ok()  # its other dbs
        assert not JobStore(Settings(redis_url=own_redis.url, data_dir=tmp_path)).redis_ok()
        live = JobStore(Settings(redis_url=MAIN_REDIS_URL, data_dir=tmp_path), redis_client(MAIN_REDIS_URL))
        assert live.redis_ok()
    finally:
        own_redis.start()


def test_a_full_job_storage(own_stack, photoset, small_disk):
    """An upload to a full disk answers 507 insufficient_storage (it was a 500 internal_error,
    read as a bug) and leaves nothing; DELETE, how a user frees space, deletes a running job
    even though its record cannot be rewritten (it answered 500 and the job stayed)."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY="30", TREECORE_RECOVER_ORPHANS="false")
    stack.data_dir = small_disk / "jobs"
    stack.env["TREECORE_DATA_DIR"] = str(stack.data_dir)
    stack.start_worker()
    stack.start_api()
    job_id = stack.submit(photoset)
    stack.wait_job(job_id, lambda j: j["stage"] == "calibrate", 60, "to be running")
    before = leftovers(stack.data_dir)
    filler = fill_disk(small_disk)
    try:
        r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset))
        assert r.status_code == 507 and r.json()["error"]["code"] == "insufficient_storage", r.text
        # a zip too: its entries could not be unpacked for want of space (422 bad_zip, "cannot
        # be unpacked ([Errno 28] No space left on device)", blamed the user's zip)
        r = upload(stack.client, [("tree.zip", zipped_photoset(photoset))])
        assert r.status_code == 507 and r.json()["error"]["code"] == "insufficient_storage", r.text
        assert [p for p in leftovers(stack.data_dir) if p not in before
                and not p.startswith(job_id)] == []
        r = stack.client.delete(f"/jobs/{job_id}")
        assert r.status_code == 200 and r.json()["deleted"] and r.json()["state"] == "cancelled", r.text
        assert not (stack.data_dir / job_id).exists()
    finally:
        filler.unlink()
    assert stack.client.get(f"/jobs/{job_id}").status_code == 404


def test_a_job_that_gives_up_says_on_what(tmp_path, monkeypatch):
    """A stage's transient errors (a full disk: OSError) are retried, then the job is enqueued
    again up to ``max_recoveries`` times; it failed 'restarted 5 times without finishing',
    with nothing on what kept it from finishing. The last such error now ends the message,
    without server paths."""
    import errno

    from treecore import stages
    from worker import jobs, tasks
    from worker.jobs import JobStore
    from worker.recovery import Recovery
    from worker.settings import Settings

    settings = Settings(data_dir=tmp_path / "jobs", redis_url=MAIN_REDIS_URL, max_recoveries=0)
    store = JobStore(settings)
    job_id = jobs.new_job_id()
    record = jobs.new_record(job_id, {}, {})
    record.update(state="running", stage="reconstruct")
    (store.root / job_id).mkdir(parents=True)
    JobStore.write_initial(store.root / job_id, record)
    monkeypatch.setattr(tasks, "_store", store)  # the worker's store, on this data dir
    where = store.job_dir(job_id) / ".reconstruct.tmp-host-1-abcdef12" / "grid.npz"
    exc = OSError(errno.ENOSPC, "No space left on device", str(where))
    tasks.reconstruct.on_failure(exc, "task-id", (job_id,), {}, None)  # retries spent
    assert "No space left on device" in store.read_disk(job_id)["last_error"]
    # a stage done since: the job got past that error, and a later give-up does not cite it
    store.update(job_id, lambda r: tasks._mark_done(r, "matte", None, stages.StageResult("matte")))
    assert "last_error" not in store.read_disk(job_id)
    tasks.reconstruct.on_failure(exc, "task-id", (job_id,), {}, None)  # and met it again
    assert Recovery(store, settings)._recover(job_id, store.read_disk(job_id), "lost") is False
    error = store.get(job_id)["error"]
    assert error["code"] == "gave_up" and "No space left on device" in error["message"], error
    assert str(store.root) not in error["message"]


def test_a_job_lost_again_after_max_recoveries_fails(own_stack, own_redis, photoset):
    """TREECORE_MAX_RECOVERIES=1: a job the broker lost is enqueued again once; lost a second
    time, it fails with gave_up rather than run again."""
    stack = own_stack(TREECORE_MAX_RECOVERIES="1", TREECORE_IT_STAGE_DELAY="30")
    stack.start_api()
    job_id = stack.submit(photoset)
    record = stack.data_dir / job_id / "job.json"
    own_redis.restart()  # lost once
    stack.start_worker()

    def recovered_and_running():
        try:
            r = json.loads(record.read_text())
        except (OSError, ValueError):  # between its atomic rewrites
            return None
        return r["recoveries"] == 1 and r["state"] == "running"

    wait_for(recovered_and_running, 30, "the job to be recovered once and run", stack.logs)
    own_redis.restart()  # lost again, inside its first (30 s) stage
    job = stack.wait_job(job_id, lambda j: j["state"] != "running", 20, "to end")
    assert job["state"] == "failed" and job["error"]["code"] == "gave_up", job
    assert json.loads(record.read_text())["recoveries"] == 1


def test_a_transient_error_after_a_stage_ran_is_no_lost_worker(own_stack, photoset):
    """A stage that ran, then could not keep its result (job/stages/<name>.json: an OSError,
    transient): its retries run it again. The record showed it still running, so each retry
    took it for a run that died with its worker: a recovery counted, and with
    TREECORE_MAX_RECOVERIES=0 the job failed at the first retry, 'killed, or crashed'. It
    gives up only once its retries and recoveries are spent, on the error itself."""
    stack = own_stack(TREECORE_TASK_MAX_RETRIES="1", TREECORE_MAX_RECOVERIES="0",
                      TREECORE_RECOVER_ORPHANS="false")
    stack.start_api()
    job_id = stack.submit(photoset)
    (stack.data_dir / job_id / "stages" / "calibrate.json").mkdir(parents=True)  # cannot be written
    worker = stack.start_worker()
    job = stack.wait_job(job_id, lambda j: j["state"] == "failed", 60, "to give up")
    assert job["error"]["code"] == "gave_up", job
    assert "killed, or crashed" not in job["error"]["message"], job["error"]
    assert "IsADirectoryError" in job["error"]["message"], job["error"]
    calibrate = next(s for s in job["stages"] if s["name"] == "calibrate")
    assert calibrate["attempts"] == 2, calibrate  # the run and its retry
    assert "died with its worker" not in tail(worker.log, 5000)
    assert stack.client.delete(f"/jobs/{job_id}").status_code == 200


def test_a_retry_whose_mark_could_not_be_written_is_no_lost_worker(own_stack, photoset):
    """A transient error while the job record itself cannot be written (a full disk; here the
    job folder made immutable, so that no file can be created in it): the record keeps the
    stage "running", since marking it pending failed too. The retry took that for a run that
    died with its worker: a recovery counted, and with TREECORE_MAX_RECOVERIES=0 the job
    failed 'killed, or crashed'. The record names the run (task id, retries), so the retry
    knows the run as its own, and the job finishes once the folder is writable again."""
    import subprocess

    stack = own_stack(TREECORE_IT_STAGE_DELAY=DELAY, TREECORE_MAX_RECOVERIES="0",
                      TREECORE_RECOVER_ORPHANS="false", TREECORE_TASK_MAX_RETRIES="10")
    stack.start_api()
    worker = stack.start_worker()
    job_id = stack.submit(photoset)
    stack.wait_job(job_id, lambda j: j["stage"] == "calibrate" and j["progress"] > 0, 60,
                   "calibrate to be running")
    job_dir = stack.data_dir / job_id
    done = subprocess.run(["chattr", "+i", str(job_dir)], capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot make a folder immutable here: {done.stderr.strip()}")
    try:
        wait_for(lambda: "PermissionError" in tail(worker.log, 2000), 30,
                 "the stage to fail on its record", [worker.log])
        time.sleep(1.5)  # a retry or two find the record still unwritable
    finally:
        subprocess.run(["chattr", "-i", str(job_dir)], check=True)
    job = stack.wait_done(job_id, timeout=180)
    assert job["state"] == "succeeded", job
    assert "died with its worker" not in tail(worker.log, 5000)
    calibrate = next(s for s in job["stages"] if s["name"] == "calibrate")
    assert calibrate["attempts"] >= 2, calibrate
    assert stack.client.delete(f"/jobs/{job_id}").status_code == 200
