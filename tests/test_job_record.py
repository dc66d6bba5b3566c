"""The job record's figures as the API shows them (``worker.jobs``, ``service.schemas``):
pure functions of a record, checked without Redis or HTTP."""
import pytest

from service.schemas import job_out
from worker.jobs import new_record, overall_progress


def _record(**stages) -> dict:
    record = new_record("0123456789abcdef0123456789abcdef", {}, {})
    for name, changes in stages.items():
        record["stages"][name].update(changes)
    return record


def test_progress_is_the_mean_over_the_six_stages():
    assert overall_progress(_record()) == 0.0
    # done and skipped count 1 whatever progress they last reported; a running stage its own
    record = _record(calibrate={"state": "skipped"}, matte={"state": "done", "progress": 0.2},
                     reconstruct={"state": "running", "progress": 0.5})
    assert overall_progress(record) == pytest.approx(2.5 / 6, abs=1e-4)
    every = _record(**{name: {"state": "done"} for name in new_record("x", {}, {})["stages"]})
    assert overall_progress(every) == 1.0


def test_views_done_counts_only_finished_views():
    record = _record(textures={"state": "running", "views": {"0": 1.0, "1": 0.5, "2": 0.0, "3": 1.0}})
    textures = next(s for s in job_out(record).stages if s.name == "textures")
    assert (textures.views_done, textures.views_total) == (2, 4)
    other = next(s for s in job_out(record).stages if s.name == "pack")
    assert (other.views_done, other.views_total) == (None, None)


def test_a_failed_jobs_message_names_a_calibrated_photo_by_its_upload_name(tmp_path):
    """After calibration a photo's path leads from the job's calibrate/ folder (its frame's
    file_path is ../input/a.jpg): a matte stage's error reached the API's users as
    "calibrate/../input/kermit000.trimap.png: ...", a path on the server's disk."""
    from worker.tasks import public_message

    job = tmp_path / "0123456789abcdef0123456789abcdef"
    raw = f"{job}/calibrate/../input/kermit000.trimap.png: trimap is 320x240 but its photo is 640x480"
    assert public_message(raw, job) == "kermit000.trimap.png: trimap is 320x240 but its photo is 640x480"
    assert public_message(f"{job}/input: no photos", job) == "the uploaded photos: no photos"
    assert public_message(f"{job}/reconstruct/cells.npz: bad", job) == "reconstruct/cells.npz: bad"
