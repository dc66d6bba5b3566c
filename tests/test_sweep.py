"""The recovery scan's sweep of the data dir (``JobStore.sweep``), without Redis."""
import os
import time

from worker import jobs
from worker.jobs import JobStore
from worker.settings import Settings

NOBODY = "redis://127.0.0.1:1/0"


def test_a_deleted_jobs_folder_made_again_by_a_late_writer_goes(tmp_path):
    """A preview (or GLB, or a stage) that was rendering when its job was deleted wrote its
    file into a new folder of the job's name, without job.json: no request could reach it
    (404) and nothing removed it."""
    store = JobStore(Settings(data_dir=tmp_path / "jobs", redis_url=NOBODY))
    live, orphan = jobs.new_job_id(), jobs.new_job_id()
    (store.root / live / "previews").mkdir(parents=True)
    JobStore.write_initial(store.root / live, jobs.new_record(live, {}, {}))
    (store.root / live / "previews" / "az0_el0_dauto_64x64.png").write_bytes(b"png")
    (store.root / orphan / "previews").mkdir(parents=True)
    (store.root / orphan / "previews" / "az0_el0_dauto_64x64.png").write_bytes(b"png")
    assert store.sweep(upload_expiry_s=600) == 0  # it may be a folder arriving over a network mount
    hour_ago = time.time() - 3600
    for folder in (live, orphan):
        os.utime(store.root / folder, (hour_ago, hour_ago))
    assert store.sweep(upload_expiry_s=600) == 1
    assert sorted(p.name for p in store.root.iterdir()) == [live]
    assert (store.root / live / "previews" / "az0_el0_dauto_64x64.png").is_file()
    assert store.sweep(upload_expiry_s=600) == 0
