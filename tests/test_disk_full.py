"""A full job storage: what the API still does, and what it says (no Redis needed: the
job records are read from their folders and Redis is asked on a port where none listens)."""
import errno

import pytest
from fastapi.testclient import TestClient

from service import uploads
from service.app import create_app
from service.deps import get_settings
from service.routers.jobs import delete_job
from worker import jobs
from worker.jobs import JobStore
from worker.settings import Settings

NOBODY = "redis://127.0.0.1:1/0"


def _disk_full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


class _Control:
    def __init__(self):
        self.revoked = []

    def revoke(self, task_ids):
        self.revoked += task_ids


class _Celery:
    def __init__(self):
        self.control = _Control()


@pytest.fixture
def running_job(tmp_path):
    store = JobStore(Settings(data_dir=tmp_path / "jobs", redis_url=NOBODY))
    job_id = jobs.new_job_id()
    record = jobs.new_record(job_id, {}, {})
    record.update(state="running", stage="reconstruct", task_ids=["t1", "t2"])
    (store.root / job_id).mkdir(parents=True)
    JobStore.write_initial(store.root / job_id, record)
    return store, job_id


def test_a_running_job_is_deleted_when_the_disk_is_full(running_job, monkeypatch):
    """Deleting is how a user frees space: the cancel, which rewrites job.json, failed with
    ENOSPC, and the job stayed (a 500) while its tasks ran on."""
    store, job_id = running_job
    monkeypatch.setattr(jobs, "write_json", _disk_full)
    celery = _Celery()
    out = delete_job(record=store.get(job_id), store=store, celery=celery)
    assert out.state == "cancelled" and out.deleted
    assert celery.control.revoked == ["t1", "t2"]
    assert store.get(job_id) is None and list(store.root.iterdir()) == []


def test_an_upload_to_a_full_disk_says_so(tmp_path, monkeypatch):
    """507 ``insufficient_storage`` (a 500 ``internal_error`` read as a bug of the server),
    and nothing left behind."""
    settings = Settings(data_dir=tmp_path / "jobs", redis_url=NOBODY)
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    monkeypatch.setattr(uploads, "_copy", _disk_full)
    with TestClient(app) as client:
        r = client.post("/jobs", files=[("photos", (f"p{k}.png", b"png", "image/png")) for k in range(3)])
    assert r.status_code == 507 and r.json()["error"]["code"] == "insufficient_storage", r.text
    assert list(settings.data_root.iterdir()) == []


def test_a_job_that_gives_up_on_a_full_disk_says_why(running_job, monkeypatch):
    """Transient errors (ENOSPC is an OSError) are retried, then the job is enqueued again up
    to ``max_recoveries`` times; it failed with 'restarted 5 times without finishing' and
    nothing on what kept it from finishing."""
    from worker import tasks
    from worker.recovery import Recovery

    store, job_id = running_job
    monkeypatch.setattr(tasks, "_store", store)
    where = store.job_dir(job_id) / ".reconstruct.tmp-host-1-abcdef12" / "grid.npz"
    exc = OSError(errno.ENOSPC, "No space left on device", str(where))
    tasks.reconstruct.on_failure(exc, "task-id", (job_id,), {}, None)
    settings = Settings(data_dir=store.root, redis_url=NOBODY, max_recoveries=0)
    assert Recovery(store, settings)._recover(job_id, store.read_disk(job_id), "lost") is False
    error = store.get(job_id)["error"]
    assert error["code"] == "gave_up" and "No space left on device" in error["message"], error
    assert str(store.root) not in error["message"]
