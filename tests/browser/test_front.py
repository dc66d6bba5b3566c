"""The front page end to end in headless Chromium against real services: Redis, a Celery worker
process and the API under uvicorn (the integration suite's fixtures), then the job's viewer."""
from __future__ import annotations

import httpx
import pytest

from tests.integration.conftest import (Stack, cameras_bytes, main_redis, photo_files,  # noqa: F401
                                       start_api, upload)

pytestmark = [pytest.mark.browser, pytest.mark.integration]

TOKEN = "browser-test-token"


@pytest.fixture(scope="module")
def front_stack(main_redis, tmp_path_factory):  # noqa: F811
    base = tmp_path_factory.mktemp("front")
    s = Stack(main_redis, base / "jobs", base)
    try:
        s.start_worker("front")
        s.start_api()
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def front_photos(tmp_path_factory):
    """A nerf_synthetic folder as users have it: train/r_k.png, test/r_k.png (the same names:
    the page must send only the frames of transforms_train.json), transforms_*.json, tree.json."""
    from treecore.synthetic import write_photoset

    return write_photoset(tmp_path_factory.mktemp("front-photos") / "tree", n_train=6, n_test=2,
                          width=96, height=96, samples=1)


def test_front_page_upload_to_viewer(browser, front_stack, front_photos, tmp_path):
    r = front_stack.client.get("/")
    assert r.status_code == 200 and "webkitdirectory" in r.text
    result = browser({"url": front_stack.url + "/", "task": "front", "photos": [str(front_photos)],
                      "out": str(tmp_path / "front.png"), "viewer_out": str(tmp_path / "viewer.png"),
                      "width": 900, "height": 900, "timeout_ms": 240000}, timeout=400)
    print(f"front page: states seen {result['seen']}; stages {result['stages']}; "
          f"viewer {result['stats']}")
    assert result["seen"][-1] == "succeeded:" and any(s.startswith("running:") for s in result["seen"])
    assert [s.split(":")[0] for s in result["stages"]] == ["calibrate", "matte", "reconstruct", "textures",
                                                            "pack", "preview"]
    job_id = result["viewer_url"].split("/jobs/")[1].split("/")[0]
    links = result["links"]
    assert links["viewer-link"] == f"/jobs/{job_id}/viewer"
    assert links["bundle-link"] == f"/jobs/{job_id}/bundle" and links["glb-link"] == f"/jobs/{job_id}/glb"
    assert result["stats"]["cells"] > 0
    c = front_stack.client
    assert front_stack.job(job_id)["input"]["photos"] == 6   # train/ only, not test/
    glb = c.get(links["glb-link"])
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    assert glb.content[:4] == b"glTF"
    # a link per coarser level of detail the bundle has, each that level's GLB
    levels = next(s for s in front_stack.job(job_id)["stages"] if s["name"] == "pack")["info"]["lod_levels"]
    assert levels >= 2 and [k for k in links if k.startswith("glb-lod")] == [
        f"glb-lod{k}-link" for k in range(1, levels)]
    for k in range(1, levels):
        assert links[f"glb-lod{k}-link"] == f"/jobs/{job_id}/glb?lod={k}"
        coarse = c.get(links[f"glb-lod{k}-link"])
        assert coarse.status_code == 200 and coarse.content[:4] == b"glTF"
    assert c.get(links["bundle-link"]).status_code == 200
    header = c.get(f"/jobs/{job_id}/viewer/data/header.json")
    assert header.status_code == 200 and header.json()["format"] == "treecore-viewer"
    missing = c.get(f"/jobs/{job_id}/viewer/data/nope.bin")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    assert c.get("/jobs/0123456789abcdef0123456789abcdef/viewer").status_code == 404
    assert c.get("/viewer/static/viewer.js").status_code == 200
    assert c.get("/viewer/static/../app.py").status_code == 404

    # with TREECORE_API_TOKEN: 401 without it, the viewer and GLB take it as ?token=
    env = dict(front_stack.env, TREECORE_API_TOKEN=TOKEN)
    api, url = start_api(env, front_stack.logdir)
    try:
        with httpx.Client(base_url=url, timeout=60) as guarded:
            assert guarded.get(f"/jobs/{job_id}/viewer").status_code == 401
            assert guarded.get(f"/jobs/{job_id}/viewer", params={"token": "wrong-token"}).status_code == 401
            assert guarded.get(f"/jobs/{job_id}/viewer", params={"token": TOKEN}).status_code == 200
            assert guarded.get(f"/jobs/{job_id}/glb", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
            assert guarded.get("/").status_code == 200   # the page itself holds no job data
        shot = browser({"url": f"{url}/jobs/{job_id}/viewer?token={TOKEN}&hud=0&w=128&h=128",
                        "task": "viewer", "width": 200, "height": 200})
        assert shot["stats"]["cells"] > 0
    finally:
        api.stop()


def test_viewer_route_409_until_succeeded(front_stack, front_photos):
    c = front_stack.client
    r = upload(c, photo_files(front_photos), cameras_bytes(front_photos))
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    early = c.get(f"/jobs/{job_id}/viewer")
    state = front_stack.job(job_id)["state"]
    if state != "succeeded":
        assert early.status_code == 409 and early.json()["error"]["code"] == "not_finished"
        assert c.get(f"/jobs/{job_id}/glb").status_code == 409
    front_stack.wait_done(job_id)
    assert c.get(f"/jobs/{job_id}/viewer").status_code == 200
