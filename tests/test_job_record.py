"""The job record (``worker.jobs``) as a client reads it, without Redis."""
from datetime import datetime, timedelta, timezone

from worker.jobs import JobStore, fail, new_record
from worker.settings import Settings


class _NoRedis:
    """A Redis client that holds nothing: the store keeps the records on disk."""

    def set(self, *args, **kwargs):
        return True

    def get(self, key):
        return None

    def delete(self, *keys):
        return 0

    def exists(self, key):
        return 0


def _iso(moment: datetime) -> str:
    return moment.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def test_a_failed_stage_says_when_it_stopped_and_how_long_it_ran(tmp_path):
    # GET /jobs/{id} gave the failed stage a start but no finished_at and no seconds, so a
    # client could not tell a calibration that failed at once from one that ran ten minutes
    store = JobStore(Settings(data_dir=tmp_path), client=_NoRedis())
    job_id = "0" * 32
    record = new_record(job_id, {}, {})
    began = datetime.now(timezone.utc) - timedelta(seconds=2.5)
    record.update(state="running", stage="calibrate", started_at=_iso(began))
    record["stages"]["calibrate"].update(state="running", started_at=_iso(began), progress=0.5)
    (tmp_path / job_id).mkdir()
    store.write_initial(tmp_path / job_id, record)

    failed = fail(store, job_id, "calibration_failed", "the uploaded photos: ...")

    entry = failed["stages"]["calibrate"]
    assert entry["state"] == "failed"
    assert entry["finished_at"] == failed["finished_at"]
    assert 2.5 <= entry["seconds"] < 60
    assert entry["progress"] == 0.5  # how far it got
    assert failed["stages"]["matte"]["finished_at"] is None and failed["stages"]["matte"]["seconds"] is None
