"""A task whose stage kills its worker process (a crash, the OOM killer) is given back by the
broker at once (``reject_on_worker_lost``) and run again: each such run counts as a recovery
of the job, so that one that kills every worker it meets fails ``gave_up`` instead of
running forever. No Redis needed: records are read from their folders."""
from types import SimpleNamespace

import pytest
from celery.exceptions import Ignore

from treecore import stages
from worker import jobs, tasks
from worker.jobs import JobStore
from worker.settings import Settings, get_settings

NOBODY = "redis://127.0.0.1:1/0"
TASK = SimpleNamespace(request=SimpleNamespace(id="task-id", called_directly=True))


@pytest.fixture
def store(tmp_path, monkeypatch):
    store = JobStore(Settings(data_dir=tmp_path / "jobs", redis_url=NOBODY))
    monkeypatch.setattr(tasks, "_store", store)
    return store


def _job(store: JobStore, **textures) -> str:
    """A job in its reconstruct stage, left running by a worker that died."""
    job_id = jobs.new_job_id()
    record = jobs.new_record(job_id, {}, {})
    record.update(state="running", stage="reconstruct")
    record["stages"]["reconstruct"].update(state="running", attempts=1)
    record["stages"]["textures"].update(textures)
    (store.root / job_id).mkdir(parents=True)
    JobStore.write_initial(store.root / job_id, record)
    return job_id


@pytest.fixture
def runs(monkeypatch):
    done = []

    def run(name, job_dir, params, progress=None):
        done.append(name)
        return stages.StageResult(name)

    def textures_view(job_dir, params, view, progress=None):
        done.append(view)
        return stages.StageResult(f"textures[{view}]")

    monkeypatch.setattr(stages, "run", run)
    monkeypatch.setattr(stages, "textures_view", textures_view)
    return done


def test_a_run_after_one_that_died_counts_a_recovery(store, runs):
    job_id = _job(store)
    tasks.run_stage(TASK, "reconstruct", job_id)
    record = store.read_disk(job_id)
    assert runs == ["reconstruct"] and record["recoveries"] == 1
    assert record["stages"]["reconstruct"]["state"] == "done"


def test_a_job_that_killed_its_worker_too_often_gives_up(store, runs):
    """Each run of the reconstruct stage was killed: eight kills, eight runs, and the job
    still running, ``recoveries`` at 0."""
    job_id = _job(store)
    store.update(job_id, lambda r: r.update(recoveries=get_settings().max_recoveries))
    with pytest.raises(Ignore):
        tasks.run_stage(TASK, "reconstruct", job_id)
    record = store.read_disk(job_id)
    assert runs == [] and record["state"] == "failed"
    assert record["error"]["code"] == "gave_up" and "reconstruct" in record["error"]["message"]


def test_a_view_after_one_that_died_counts_a_recovery_and_others_do_not(store, runs):
    job_id = _job(store, state="running", views={"0": 0.0, "1": 0.0}, running_views=["1"])
    store.update(job_id, lambda r: r["stages"]["reconstruct"].update(state="done"))
    tasks.run_stage(TASK, "textures", job_id, view=0)
    assert store.read_disk(job_id)["recoveries"] == 0
    tasks.run_stage(TASK, "textures", job_id, view=1)
    record = store.read_disk(job_id)
    assert runs == [0, 1] and record["recoveries"] == 1
    assert record["stages"]["textures"]["running_views"] == []
