"""Job records while Redis does not answer: every store of a process skips it for a while."""
import redis

from worker import jobs
from worker.jobs import JobStore
from worker.settings import Settings

NOBODY = "redis://127.0.0.1:1/0"


def test_a_redis_that_failed_is_skipped_by_every_store_of_the_process(tmp_path):
    """The API makes a store a request: each one waited out the client's 3 s timeout again on a
    Redis that hangs, so every status poll took 3 s."""
    settings = Settings(data_dir=tmp_path / "jobs", redis_url=NOBODY)
    client = redis.Redis.from_url(NOBODY)
    asked = []
    real_get = client.get
    client.get = lambda key: asked.append(key) or real_get(key)
    job_id = jobs.new_job_id()
    (settings.data_root / job_id).mkdir()
    JobStore.write_initial(settings.data_root / job_id, jobs.new_record(job_id, {}, {}))
    assert JobStore(settings, client).get(job_id)["id"] == job_id
    assert JobStore(settings, client).get(job_id)["id"] == job_id
    assert len(asked) == 1
    assert JobStore(settings, redis.Redis.from_url(NOBODY)).redis_ok()  # another client: its own
