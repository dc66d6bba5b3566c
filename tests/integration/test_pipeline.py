"""Upload to download through the real parts: Redis, a Celery worker process, the HTTP API."""
from __future__ import annotations

import io
import json
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import OpenImageIO as oiio
import pytest
import redis

from worker.jobs import parse_iso

from .conftest import (Stack, cameras_bytes, leftovers, photo_files, start_api, tail, upload,
                       wait_for, zipped_photoset)

pytestmark = pytest.mark.integration


def _open_bundle(content: bytes) -> tuple[zipfile.ZipFile, dict]:
    zf = zipfile.ZipFile(io.BytesIO(content))
    assert zf.testzip() is None
    return zf, json.loads(zf.read("manifest.json"))


def test_upload_poll_download(stack: Stack, photoset):
    r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset),
               params=json.dumps({"reconstruct": {"max_iterations": 4}}))
    assert r.status_code == 202, r.text
    body = r.json()
    job_id = body["id"]
    assert body["state"] in ("queued", "running")
    assert r.headers["location"] == f"/jobs/{job_id}"
    assert [s["name"] for s in body["stages"]] == ["calibrate", "matte", "reconstruct", "textures",
                                                   "pack", "preview"]

    # while it is not finished, nothing to download
    early = stack.client.get(f"/jobs/{job_id}/bundle")
    if early.status_code != 200:
        assert early.status_code == 409 and early.json()["error"]["code"] == "not_finished"

    job = stack.wait_done(job_id)
    assert job["progress"] == 1.0 and job["error"] is None and job["finished_at"]
    stages = {s["name"]: s for s in job["stages"]}
    assert stages["calibrate"]["skipped"] and stages["calibrate"]["reason"]  # cameras were given
    assert stages["matte"]["skipped"]  # RGBA photos carry alpha
    for name in ("reconstruct", "pack", "preview"):
        assert stages[name]["state"] == "done" and stages[name]["seconds"] > 0, stages[name]
    assert all(s["state"] in ("done", "skipped") for s in job["stages"])
    assert job["started_at"] == stages["calibrate"]["started_at"]  # the job started with its first stage
    for s in job["stages"]:  # when each ran, in order
        assert s["started_at"] <= s["finished_at"] <= job["finished_at"], s
    # the enqueued marker goes when the job ends (it stayed, a key per job, for ever)
    assert not redis.Redis.from_url(stack.redis_url).exists(f"treecore:job:{job_id}:enqueued")

    r = stack.client.get(f"/jobs/{job_id}/bundle")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert job_id in r.headers["content-disposition"]
    zf, manifest = _open_bundle(r.content)
    assert len(manifest["views"]) == 6 and manifest["cell_count"] > 0
    names = set(zf.namelist())
    assert {"manifest.json", "cells.npz", "preview.png"} <= names, names
    tex = manifest["textures"]
    assert {f"textures/{f}" for f in tex["rgb"]["files"] + tex["alpha"]["files"]} <= names, names
    assert np.array(tex["table"]["rgb_slot"]).shape == (6, manifest["cell_count"])  # the packing table
    # the manifest records every stage as the job record does, the preview's fit included
    assert list(manifest["stages"]) == [s["name"] for s in job["stages"]]
    for name, entry in manifest["stages"].items():
        assert entry["skipped"] == stages[name]["skipped"]
        assert entry["seconds"] == pytest.approx(stages[name]["seconds"], abs=1e-3), name
    fit = manifest["stages"]["preview"]["info"]["input_view_fit"]
    assert 0 <= fit["alpha_mae"] < 0.25 and np.isfinite(fit["psnr_over_white_db"]), fit
    assert manifest["reconstruct"]["skips"]["pixels_skipped_by_working_resolution"] >= 0

    r = stack.client.get(f"/jobs/{job_id}/preview", params={"azimuth": 60, "elevation": 10,
                                                            "width": 48, "height": 32})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    # shown inline, saved under a name of its camera (without one every preview was "preview")
    from service.files import preview_name
    assert r.headers["content-disposition"] == \
        f'inline; filename="tree-{job_id}-{preview_name(60.0, 10.0, None, 48, 32)}"'
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    path = stack.data_dir / "preview.png"
    path.write_bytes(r.content)
    spec = oiio.ImageInput.open(str(path)).spec()
    assert (spec.width, spec.height, spec.nchannels) == (48, 32, 4)
    cached = list((stack.data_dir / job_id / "previews").glob("*.png"))
    assert len(cached) == 1
    again = stack.client.get(f"/jobs/{job_id}/preview", params={"azimuth": 60, "elevation": 10,
                                                                "width": 48, "height": 32})
    assert again.content == r.content
    path.unlink()

    # without a camera, the preview is the one the bundle was shipped with (the same default)
    w, h = manifest["stages"]["preview"]["info"]["size"]
    r = stack.client.get(f"/jobs/{job_id}/preview", params={"width": w, "height": h})
    assert r.status_code == 200
    path.write_bytes(r.content)
    shipped = stack.data_dir / "shipped.png"
    shipped.write_bytes(zf.read("preview.png"))
    served, bundled = (oiio.ImageBuf(str(f)).get_pixels(oiio.FLOAT) for f in (path, shipped))
    assert served.shape == bundled.shape == (h, w, 4) and bundled[..., 3].max() > 0
    np.testing.assert_allclose(served, bundled, atol=1.5 / 255)
    path.unlink()
    shipped.unlink()

    bad = stack.client.get(f"/jobs/{job_id}/preview", params={"width": 5})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "bad_request"

    # the GLB: four faces by default, the variant asked for, each kept once made
    from tests.test_export_gltf import read_glb
    extras = {}
    saved_as = {(): f"tree-{job_id}.glb", ("planes", "view_dependent"): f"tree-{job_id}-p1-vd.glb",
                ("height",): f"tree-{job_id}-p2-h9.500.glb",  # a name a variant: none overwrites another
                ("lod",): f"tree-{job_id}-p2-l1.glb"}
    for query in ({}, {"planes": 1, "view_dependent": "true"}, {"height": 9.5}, {"lod": 1}):
        r = stack.client.get(f"/jobs/{job_id}/glb", params=query)
        assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
        assert r.headers["content-disposition"] == f'attachment; filename="{saved_as[tuple(query)]}"'
        extras[tuple(query)] = read_glb(r.content)[0]["extras"]["treecore"]
    assert len(extras[()]["faces"]) == 4 and extras[()]["view_dependent"] is None
    assert extras[()]["metres_per_unit"] is None
    vd = extras[("planes", "view_dependent")]
    assert len(vd["faces"]) == 2 and vd["view_dependent"]["table_shape"][1] == manifest["cell_count"]
    assert extras[("height",)]["metres_per_unit"] == pytest.approx(9.5 / extras[()]["height"])
    coarser = extras[("lod",)]                            # the first coarser level, placed as level 0
    assert coarser["lod"]["index"] == 1 and coarser["cell_count"] == manifest["lod"]["levels"][1]["cells"]
    assert coarser["foot_gltf"] == extras[()]["foot_gltf"] and coarser["cell_count"] < extras[()]["cell_count"]
    assert len(list((stack.data_dir / job_id / "exports").glob("*.glb"))) == 4
    bad = stack.client.get(f"/jobs/{job_id}/glb", params={"planes": 9})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "bad_request"
    levels = len(manifest["lod"]["levels"])
    bad = stack.client.get(f"/jobs/{job_id}/glb", params={"lod": levels})
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "bad_input"
    assert f"no level of detail {levels}: the bundle has levels 0 to {levels - 1}" in bad.json()["error"]["message"]

    r = stack.client.delete(f"/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["deleted"] and r.json()["state"] == "succeeded"
    assert stack.client.get(f"/jobs/{job_id}").status_code == 404
    assert not (stack.data_dir / job_id).exists()


def test_the_preview_limit_and_cache_of_an_api(stack: Stack, photoset):
    """An API with TREECORE_MAX_PREVIEW_PIXELS=4096 and TREECORE_MAX_CACHED_FILES=2 (the
    shared stack's defaults cannot be passed: 4096 x 4096 is the query's own limit) refuses a
    larger preview and keeps the newest two of the previews it renders."""
    from service.files import preview_name

    job_id = stack.submit(photoset)
    stack.wait_done(job_id)
    env = dict(stack.env, TREECORE_MAX_PREVIEW_PIXELS="4096", TREECORE_MAX_CACHED_FILES="2")
    api, url = start_api(env, stack.logdir)
    try:
        with httpx.Client(base_url=url, timeout=60) as client:
            r = client.get(f"/jobs/{job_id}/preview", params={"width": 65, "height": 64})
            assert r.status_code == 413 and r.json()["error"]["code"] == "too_many_pixels", \
                (r.status_code, r.headers["content-type"])
            for azimuth in (0, 90, 180):
                r = client.get(f"/jobs/{job_id}/preview", params={"azimuth": azimuth, "width": 64, "height": 64})
                assert r.status_code == 200, r.text
    finally:
        api.stop()
    kept = sorted(p.name for p in (stack.data_dir / job_id / "previews").glob("*.png"))
    assert kept == sorted(preview_name(a, None, None, 64, 64) for a in (90.0, 180.0))
    assert stack.client.delete(f"/jobs/{job_id}").status_code == 200


def test_previews_rendering_together_do_not_hold_up_status_polls(stack: Stack, photoset):
    """48 clients each asking for a new camera at once (a load test's): previews are rendered
    at most TREECORE_MAX_RENDERS at a time, and those waiting hold none of the threads that
    answer the other requests. Each held one of anyio's 40 (every sync endpoint's): a status
    poll queued behind the renders and waited 19 s here (a load test's: p50 0.83 s, p99 4.4
    s, against 4.4 ms idle), and the API's RSS rose from 262 MB to 1.9 GB at its peak, forty
    512 px renders at once."""
    job_id = stack.submit(photoset)
    stack.wait_done(job_id)
    clients = 48

    def preview(k: int) -> int:
        with httpx.Client(base_url=stack.url, timeout=300) as client:
            return client.get(f"/jobs/{job_id}/preview", params={
                "azimuth": 7.5 * k, "elevation": 10, "width": 512, "height": 512}).status_code

    with ThreadPoolExecutor(clients) as pool:
        previews = [pool.submit(preview, k) for k in range(clients)]
        time.sleep(1.0)  # all sent and rendering (or waiting to)
        polls = []
        for _ in range(8):
            t = time.perf_counter()
            assert stack.client.get(f"/jobs/{job_id}").status_code == 200
            polls.append(time.perf_counter() - t)
            assert stack.client.get("/healthz").status_code == 200
        still_rendering = sum(not f.done() for f in previews)
        assert [f.result() for f in previews] == [200] * clients
    assert still_rendering > 0  # the polls were answered while previews were being made
    # the first waited 19 s for a thread at 1024 px, 2.9 s at 512 px (20 ms with the limit)
    assert max(polls) < 1.0, polls
    assert stack.client.delete(f"/jobs/{job_id}").status_code == 200


def test_previews_of_a_job_deleted_while_they_wait_or_render_answer_404(stack: Stack, photoset):
    """A job deleted while previews of it wait their turn or render: each answers 200 (done
    before) or 404 not_found, as any request of a deleted job does; they answered 422
    bad_input, "not a bundle (no manifest.json)" or "lod/level_2/cells.npz: unreadable LOD
    level file", as if the job's bundle were broken; and one that finished after the delete made
    the job's folder again (for the recovery sweep, 6 hours later)."""
    job_id = stack.submit(photoset)
    stack.wait_done(job_id)

    def preview(k: int) -> tuple[int, str]:
        with httpx.Client(base_url=stack.url, timeout=300) as client:
            r = client.get(f"/jobs/{job_id}/preview", params={"azimuth": 3 * k + 1, "width": 1024,
                                                              "height": 1024})
            return r.status_code, "" if r.status_code == 200 else r.json()["error"]["code"]

    with ThreadPoolExecutor(10) as pool:
        previews = [pool.submit(preview, k) for k in range(10)]
        time.sleep(0.5)
        assert stack.client.delete(f"/jobs/{job_id}").status_code == 200
        answers = [f.result() for f in previews]
    assert set(answers) <= {(200, ""), (404, "not_found")}, answers
    assert (404, "not_found") in answers  # some were still waiting or rendering
    assert stack.client.get(f"/jobs/{job_id}/preview").status_code == 404
    # a render that finished after the delete does not leave the job's folder made again
    assert not (stack.data_dir / job_id).exists(), leftovers(stack.data_dir / job_id)


def test_a_finished_jobs_downloads_answer_odd_requests_in_the_api_shape(stack: Stack, photoset):
    """What a review's adversarial requests found: errors that were plain text or named the
    server's folders, a 405 that left DELETE out of ``Allow``, and identical previews asked
    for together each rendered."""
    job_id = stack.submit(photoset)
    stack.wait_done(job_id)
    client = stack.client
    for path in (f"/jobs/{job_id}/preview", f"/jobs/{job_id}/glb"):
        whole = client.get(path)
        assert whole.status_code == 200
        part = client.get(path, headers={"Range": "bytes=0-9"})
        assert part.status_code == 206 and part.content == whole.content[:10]
        # a Range that cannot be parsed is ignored (RFC 9110 14.2): it was a text/plain 400
        for bad in ("bytes=5-2", "bytes=abc", "items=0-9"):
            r = client.get(path, headers={"Range": bad})
            assert r.status_code == 200 and r.content == whole.content, (bad, r.status_code, r.text)
        r = client.get(path, headers={"Range": f"bytes={len(whole.content) + 10}-"})
        assert r.status_code == 416 and r.json()["error"]["code"] == "range_not_satisfiable", r.text
        assert r.headers["content-range"] == f"bytes */{len(whole.content)}"
    # a level of detail the bundle lacks is named without the job's folder on the server
    r = client.get(f"/jobs/{job_id}/glb", params={"lod": 4})
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_input"
    assert r.json()["error"]["message"].startswith("no level of detail 4: the bundle has")
    assert str(stack.data_dir) not in r.text and job_id not in r.text
    # a distance too small to part the eye from the target is the query's error, named
    r = client.get(f"/jobs/{job_id}/preview", params={"distance": 5e-324})
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_request", r.text
    assert r.json()["error"]["message"].startswith("query.distance: "), r.text
    # nan is not a number in range: it was "Input should be less than or equal to 360"
    for path, name in (("preview", "azimuth"), ("preview", "elevation"), ("preview", "distance"),
                       ("glb", "height")):
        r = client.get(f"/jobs/{job_id}/{path}", params={name: "nan"})
        assert r.status_code == 422 and r.json()["error"]["message"] == (
            f"query.{name}: Input should be a finite number"), r.text
    # 405 names every method of the path: GET, HEAD and DELETE for a job (it said GET)
    for method in ("OPTIONS", "PUT"):
        r = client.request(method, f"/jobs/{job_id}")
        assert r.status_code == 405 and r.headers["allow"] == "DELETE, GET, HEAD", (method, r.headers)
    for method in ("PATCH", "HEAD"):
        r = client.request(method, "/jobs")
        assert r.status_code == 405 and r.headers["allow"] == "POST", (method, r.headers)
    # HEAD answers as GET without the body (it was a 405 on every job route: curl -I)
    for path in (f"/jobs/{job_id}", f"/jobs/{job_id}/bundle", f"/jobs/{job_id}/preview",
                 f"/jobs/{job_id}/glb", f"/jobs/{job_id}/viewer", "/jobs/nosuchjob", "/"):
        got, head = client.get(path), client.head(path)
        assert head.status_code == got.status_code and head.content == b"", (path, head.status_code)
        same = ("content-type", "content-length", "content-disposition", "etag", "accept-ranges")
        assert {k: head.headers.get(k) for k in same} == {k: got.headers.get(k) for k in same}, path
    r = client.head(f"/jobs/{job_id}/glb", headers={"Range": "bytes=0-9"})
    assert r.status_code == 206 and r.headers["content-length"] == "10" and r.content == b""
    # identical previews asked for together: all served the same whole file (that they are
    # rendered once is test_preview_cache's, which counts the renders)
    query = {"azimuth": 123.0, "width": 200, "height": 200}
    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(lambda _: client.get(f"/jobs/{job_id}/preview", params=query), range(6)))
    assert {r.status_code for r in answers} == {200} and len({r.content for r in answers}) == 1
    log = stack.api.log.read_text()
    assert "Traceback" not in log
    assert client.delete(f"/jobs/{job_id}").status_code == 200


def test_five_jobs_at_once_on_two_workers(stack: Stack, photoset):
    """Five jobs, three upload forms, two workers sharing the queue."""
    extra = stack.start_worker("second")
    photos = photo_files(photoset)
    forms = [
        lambda: upload(stack.client, photos, cameras_bytes(photoset)),
        lambda: upload(stack.client, [("tree.zip", zipped_photoset(photoset))]),
        lambda: upload(stack.client, [("photos.zip", zipped_photoset(photoset))],
                       cameras_bytes(photoset), cameras_name="transforms.json"),
        lambda: upload(stack.client, photos, cameras_bytes(photoset), params='{"preview_size": 32}'),
        lambda: upload(stack.client, [("tree.zip", zipped_photoset(photoset))]),
    ]
    with ThreadPoolExecutor(5) as pool:
        responses = list(pool.map(lambda f: f(), forms))
    assert [r.status_code for r in responses] == [202] * 5, [r.text for r in responses]
    ids = [r.json()["id"] for r in responses]
    assert len(set(ids)) == 5
    jobs = [stack.wait_done(job_id, timeout=180) for job_id in ids]
    for job in jobs:
        assert job["input"]["photos"] == 6 and job["input"]["cameras"] == "transforms"
    bundles = [_open_bundle(stack.client.get(f"/jobs/{i}/bundle").content)[1] for i in ids]
    assert all(len(m["views"]) == 6 for m in bundles)
    # both workers took part
    logs = [tail(w.log, 2000) for w in (stack.workers[0], extra)]
    assert all("succeeded" in log for log in logs), "a worker ran no task"
    for job_id in ids:
        assert stack.client.delete(f"/jobs/{job_id}").status_code == 200


def test_cancel_running_job(stack: Stack, photoset):
    r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset),
               params=json.dumps({"reconstruct": {"grid": {"level": 4}}}))
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    stack.wait_job(job_id, lambda j: j["state"] == "running", 60, "to run")
    r = stack.client.delete(f"/jobs/{job_id}")
    assert r.status_code == 200, r.text
    assert r.json()["state"] in ("cancelled", "succeeded") and r.json()["deleted"]
    assert stack.client.get(f"/jobs/{job_id}").status_code == 404
    assert stack.client.get(f"/jobs/{job_id}/bundle").status_code == 404
    # the worker stops at its next progress report and removes what it wrote since
    wait_for(lambda: not (stack.data_dir / job_id).exists(), 60, "the job folder to go",
             stack.logs)
    # and takes the next job as usual
    r = upload(stack.client, photo_files(photoset), cameras_bytes(photoset))
    next_id = r.json()["id"]
    stack.wait_done(next_id)
    stack.client.delete(f"/jobs/{next_id}")
    assert [p for p in leftovers(stack.data_dir) if not p.endswith("preview.png")] == []


def test_a_cancelled_stage_stops_at_its_next_progress_report(own_stack, photoset):
    """DELETE while a stage runs (20 s here, reporting every 2 s): the stage stops at its
    next report and its worker takes the next job, rather than running the stage out."""
    stack = own_stack(TREECORE_IT_STAGE_DELAY="20")
    worker = stack.start_worker("only")
    stack.start_api()
    photos, cams = photo_files(photoset), cameras_bytes(photoset)
    first = upload(stack.client, photos, cams).json()["id"]
    stack.wait_job(first, lambda j: j["state"] == "running", 30, "to run")
    second = upload(stack.client, photos, cams).json()["id"]
    assert stack.client.delete(f"/jobs/{first}").status_code == 200
    stack.wait_job(second, lambda j: j["state"] == "running", 8, "the next job to run")
    assert f"job {first}: cancelled or deleted during calibrate" in tail(worker.log, 400)
    assert not (stack.data_dir / first).exists()
    assert stack.client.delete(f"/jobs/{second}").status_code == 200


def test_a_failed_job_names_photos_not_server_paths(stack: Stack):
    """Flat photos without cameras fail in calibration; the error names the photos as they
    were uploaded and shows nothing of the server's disk. (Three: fewer than
    calibrate.min_registered are refused at upload.)"""
    flat = []
    for name, grey in (("front.png", 100), ("side.png", 160), ("back.png", 220)):
        path = stack.data_dir.parent / name
        out = oiio.ImageOutput.create(str(path))
        out.open(str(path), oiio.ImageSpec(80, 80, 3, oiio.UINT8))
        out.write_image(np.full((80, 80, 3), grey, np.uint8))
        out.close()
        flat.append((name, path.read_bytes()))
    logged = {log: log.stat().st_size for log in stack.logs}
    r = upload(stack.client, flat)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    job = stack.wait_job(job_id, lambda j: j["state"] in ("succeeded", "failed"), 120, "to end")
    message = job["error"]["message"]
    assert job["state"] == "failed" and job["error"]["code"] == "calibration_failed", job
    assert all(name in message for name in ("front.png", "side.png", "back.png")), message
    assert str(stack.data_dir) not in message and job_id not in message, message
    # the user's photos failed, not the worker: one line, no "ERROR ... raised unexpected" and traceback
    time.sleep(0.5)
    new = "".join(log.read_bytes()[start:].decode(errors="replace") for log, start in logged.items())
    assert "raised expected: CalibrationError" in new and "Traceback" not in new, new[-3000:]
    # while the worker's log keeps the full text, the server's paths too (docs/service.md)
    assert f"job {job_id} failed in treecore.calibrate: {stack.data_dir}" in new, new[-3000:]
    stack.client.delete(f"/jobs/{job_id}")


def test_failing_job_reports_its_error(stack: Stack, photoset):
    """A job whose photos hold no foreground fails with the stage's error code, no retry."""
    blank = []
    for name, _ in photo_files(photoset):
        path = stack.data_dir.parent / name
        out = oiio.ImageOutput.create(str(path))
        out.open(str(path), oiio.ImageSpec(80, 80, 4, oiio.UINT8))
        out.write_image(np.zeros((80, 80, 4), np.uint8))
        out.close()
        blank.append((name, path.read_bytes()))
    r = upload(stack.client, blank, cameras_bytes(photoset))
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    job = stack.wait_job(job_id, lambda j: j["state"] in ("succeeded", "failed"), 120, "to end")
    assert job["state"] == "failed", job
    assert job["error"]["code"] == "bad_input" and job["error"]["message"]
    failed = [s for s in job["stages"] if s["state"] == "failed"]
    assert len(failed) == 1 and failed[0]["attempts"] == 1
    # when it stopped and how long it ran (both were null: an instant failure looked like a long one)
    assert failed[0]["finished_at"] == job["finished_at"]
    ran = (parse_iso(failed[0]["finished_at"]) - parse_iso(failed[0]["started_at"])).total_seconds()
    assert 0 <= failed[0]["seconds"] == pytest.approx(ran, abs=2e-3)
    r = stack.client.get(f"/jobs/{job_id}/bundle")
    assert r.status_code == 409 and "failed" in r.json()["error"]["message"]
    # an ended job is no one's to recover: past the recovery grace (2 s, scans every 1 s) it
    # has no enqueued marker and was not enqueued again
    time.sleep(4.5)
    assert not redis.Redis.from_url(stack.redis_url).exists(f"treecore:job:{job_id}:enqueued")
    assert json.loads((stack.data_dir / job_id / "job.json").read_text())["recoveries"] == 0
    stack.client.delete(f"/jobs/{job_id}")


def test_textures_fan_out_over_workers(own_stack, photoset):
    """The textures stage runs as one task per view (a chord) that several workers share;
    its time is the stage's wall time (first view task to gather), not the gather's own."""
    stack = own_stack()
    workers = [stack.start_worker("a"), stack.start_worker("b")]
    stack.start_api()
    job = stack.wait_done(stack.submit(photoset))
    textures = next(s for s in job["stages"] if s["name"] == "textures")
    assert textures["state"] == "done" and textures["views_done"] == textures["views_total"] == 6
    assert [s["attempts"] for s in job["stages"]] == [1] * 6  # the six view tasks are not attempts
    info = textures["info"]
    assert info["views_fanned_out"] == 6, info
    assert textures["seconds"] >= info["view_seconds_max"] > 0, textures
    assert info["view_seconds_total"] >= info["view_seconds_max"]
    per_worker = [tail(w.log, 5000).count("treecore.textures_view[") for w in workers]
    assert sum(per_worker) >= 12 and all(n > 0 for n in per_worker), per_worker  # received+succeeded


def test_a_starting_worker_compiles_the_kernels_beside_it(own_stack):
    stack = own_stack(TREECORE_WARM_KERNELS_ON_START="1")
    worker = stack.start_worker("warm")
    wait_for(lambda: "kernel warm-up finished" in tail(worker.log, 400), 300, "the kernel warm-up",
             [worker.log])
    log = tail(worker.log, 400)
    assert "kernel warm-up started (pid" in log and "(exit 0)" in log, log
    assert worker.alive()
