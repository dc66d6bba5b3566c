"""A preview of a job deleted in the moment between its render and its answer."""
import json

from fastapi.testclient import TestClient


def test_a_preview_whose_job_is_deleted_as_it_is_answered_is_404_not_a_500(tmp_path, monkeypatch):
    """The render's checks of the record passed, then a DELETE renamed the folder away before
    the file was sent: Starlette's FileResponse raised "File at path ... does not exist" and
    the client got 500 internal_error, where a deleted job's requests answer 404."""
    from service import files
    from service.app import app
    from service.deps import get_settings, job_record
    from worker.jobs import JobStore, new_job_id
    from worker.settings import Settings

    settings = Settings(data_dir=tmp_path / "jobs", redis_url="redis://127.0.0.1:1/0")
    job_id = new_job_id()
    job = tmp_path / "jobs" / job_id
    (job / "bundle").mkdir(parents=True)
    (job / "job.json").write_text(json.dumps({"id": job_id}))
    record = {"id": job_id, "state": "succeeded"}

    def render(bundle_dir, out, **_):
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(b"png")

    def evict_then_deleted(*args):  # the last step of the render's thread; the DELETE lands
        (job / "job.json").unlink()
        job.rename(tmp_path / "jobs" / f".trash-{job_id}")

    monkeypatch.setattr(files, "render_preview_png", render)
    monkeypatch.setattr(files, "evict_oldest", evict_then_deleted)
    monkeypatch.setattr(JobStore, "get", lambda self, i: record)
    app.dependency_overrides[get_settings] = lambda: settings
    app.dependency_overrides[job_record] = lambda: record
    try:
        r = TestClient(app, raise_server_exceptions=False).get(f"/jobs/{job_id}/preview")
    finally:
        app.dependency_overrides.clear()
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", (r.status_code, r.text)
