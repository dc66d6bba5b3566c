"""The file names the API gives its downloads (Content-Disposition), without Redis or a worker:
the job's bundle, GLB variants and previews are laid out as a finished job leaves them."""
import os

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.deps import get_settings, get_store
from service.files import preview_name
from treecore.export_gltf import EXTRAS_VERSION
from worker.jobs import JobStore, new_record
from worker.settings import Settings

from .test_job_record import _NoRedis

JOB = "ab" * 16


@pytest.fixture
def client(tmp_path):
    settings = Settings(data_dir=tmp_path)
    store = JobStore(settings, client=_NoRedis())
    job = tmp_path / JOB
    (job / "bundle").mkdir(parents=True)
    (job / "bundle" / "manifest.json").write_text("{}")
    record = new_record(JOB, {}, {})
    record.update(state="succeeded", progress=1.0)
    store.write_initial(job, record)
    (job / "exports").mkdir()
    for variant in ("p2", "p1-h12.000", "p2-vd"):  # cached, newer than the manifest: served as they are
        path = job / "exports" / f"tree.layout{EXTRAS_VERSION}.{variant}.glb"
        path.write_bytes(b"glTF")
        os.utime(path, ns=(os.stat(job / "bundle" / "manifest.json").st_mtime_ns + 10**9,) * 2)
    (job / "previews").mkdir()
    (job / "previews" / preview_name(45.0, 15.0, None, 256, 128)).write_bytes(b"png")
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    app.dependency_overrides[get_store] = lambda: store
    return TestClient(app)


def _filename(response) -> str:
    assert response.status_code == 200, response.text
    return response.headers["content-disposition"]


def test_each_glb_variant_downloads_under_a_name_of_its_own(client):
    # every variant was sent as tree-<id>.glb: a browser saved the second as "tree-<id> (1).glb"
    assert _filename(client.get(f"/jobs/{JOB}/glb")) == f'attachment; filename="tree-{JOB}.glb"'
    assert _filename(client.get(f"/jobs/{JOB}/glb?planes=1&height=12")) == \
        f'attachment; filename="tree-{JOB}-p1-h12.000.glb"'
    assert _filename(client.get(f"/jobs/{JOB}/glb?view_dependent=true")) == \
        f'attachment; filename="tree-{JOB}-p2-vd.glb"'


def test_a_preview_is_shown_inline_under_a_name_that_says_its_camera(client):
    # no Content-Disposition: curl -OJ and "save as" called every preview "preview"
    r = client.get(f"/jobs/{JOB}/preview?azimuth=45&elevation=15&width=256&height=128")
    assert r.headers["content-type"] == "image/png"
    assert _filename(r) == f'inline; filename="tree-{JOB}-{preview_name(45.0, 15.0, None, 256, 128)}"'


def test_the_bundle_downloads_as_a_zip_named_after_the_job(client):
    r = client.get(f"/jobs/{JOB}/bundle")
    assert _filename(r) == f'attachment; filename="tree-{JOB}.zip"'
    assert r.headers["content-type"] == "application/zip"
