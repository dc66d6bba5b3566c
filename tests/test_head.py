"""HEAD is answered wherever GET is, as the GET's status and headers without its body
(``service.head.HeadAsGet``); the integration tests ask it of a real job's every route."""
import json
import shutil

import pytest
from fastapi.testclient import TestClient


@pytest.fixture
def finished_job(tmp_path, tiny_bundle_dir, monkeypatch):
    """A TestClient of the app with one succeeded job, ``tiny_bundle_dir`` its bundle; the
    job's id."""
    from service.app import app
    from service.deps import get_settings, job_record
    from worker.jobs import new_job_id
    from worker.settings import Settings

    settings = Settings(data_dir=tmp_path / "jobs", redis_url="redis://127.0.0.1:1/0")
    job_id = new_job_id()
    shutil.copytree(tiny_bundle_dir, tmp_path / "jobs" / job_id / "bundle")
    record = {"id": job_id, "state": "succeeded"}
    (tmp_path / "jobs" / job_id / "job.json").write_text(json.dumps(record))
    app.dependency_overrides[get_settings] = lambda: settings
    app.dependency_overrides[job_record] = lambda: record
    try:
        yield TestClient(app, raise_server_exceptions=False), job_id
    finally:
        app.dependency_overrides.clear()


def test_a_head_of_the_bundle_has_the_gets_headers_and_makes_no_zip(finished_job, monkeypatch):
    from service import files

    client, job_id = finished_job
    got = client.get(f"/jobs/{job_id}/bundle")
    assert got.status_code == 200 and got.content[:2] == b"PK"

    def no_zip(folder):
        raise AssertionError("a HEAD zipped the bundle")

    monkeypatch.setattr(files, "iter_zip", no_zip)
    head = client.head(f"/jobs/{job_id}/bundle")
    assert head.status_code == 200 and head.content == b"", head.text
    for name in ("content-type", "content-disposition", "content-length"):
        assert head.headers.get(name) == got.headers.get(name), name


def test_a_head_of_a_file_sends_its_length_and_none_of_it(finished_job):
    client, job_id = finished_job
    for path in (f"/jobs/{job_id}/preview?width=32&height=32", f"/jobs/{job_id}/viewer", "/docs"):
        head = client.head(path)       # first: the preview is made by the HEAD, as a GET would
        got = client.get(path)
        assert (head.status_code, got.status_code) == (200, 200), (path, head.text)
        assert head.content == b"" and int(head.headers["content-length"]) == len(got.content) > 0, path
        assert head.headers["content-type"] == got.headers["content-type"], path


def test_a_head_of_a_post_only_path_is_405_naming_post_and_a_put_names_head(finished_job):
    client, job_id = finished_job
    r = client.head("/jobs")
    assert r.status_code == 405 and r.headers["allow"] == "POST"
    r = client.put(f"/jobs/{job_id}/glb")
    assert r.status_code == 405 and r.headers["allow"] == "GET, HEAD"


def test_a_file_a_server_would_send_by_its_path_is_not_sent_for_a_head():
    """A server offering ASGI's ``http.response.pathsend`` gets a file's path from Starlette's
    FileResponse, not its bytes: HeadAsGet passed that message on, so the server sent the
    file for a HEAD."""
    import anyio

    from service.head import HeadAsGet
    from starlette.responses import FileResponse

    sent = []

    async def server_send(message):
        sent.append(message)

    async def receive():
        return {"type": "http.disconnect"}

    scope = {"type": "http", "method": "HEAD", "path": "/f", "headers": [], "query_string": b"",
             "extensions": {"http.response.pathsend": {}}, "asgi": {"spec_version": "2.4"}}
    app = HeadAsGet(FileResponse(__file__))
    anyio.run(app, scope, receive, server_send)
    assert [m["type"] for m in sent] == ["http.response.start", "http.response.body"]
    assert sent[1]["body"] == b"" and not sent[1]["more_body"]
