"""Every bad upload gets a 4xx JSON error and leaves nothing in the data dir.

These run the FastAPI app in-process (TestClient) against the real Redis (database 14, no
worker: an accepted job just waits in the queue) with small limits.
"""
from __future__ import annotations

import io
import json
import os
import stat
import subprocess
import time
import zipfile

import httpx
import numpy as np
import OpenImageIO as oiio
import pytest
import redis
from celery import Celery
from fastapi.testclient import TestClient

from service.app import create_app
from service.deps import get_celery, get_settings
from treecore.photoset import open_photoset
from worker.settings import Settings

from .conftest import (SECOND_REDIS_URL, cameras_bytes, leftovers, photo_files, upload, wait_for,
                       zip_of, zipped_photoset)

pytestmark = pytest.mark.integration

REDIS_URL = SECOND_REDIS_URL
LIMITS = dict(max_files=8, max_file_bytes=200_000, max_job_bytes=1_000_000, max_pixels=200 * 200)


@pytest.fixture(scope="module")
def redis_db(main_redis):
    client = redis.Redis.from_url(REDIS_URL)
    client.flushdb()
    yield client
    client.flushdb()


@pytest.fixture
def api(redis_db, tmp_path):
    settings = Settings(redis_url=REDIS_URL, data_dir=tmp_path / "jobs", **LIMITS)
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    # the jobs it accepts are enqueued on the test's database: the app's own Celery, made
    # from the environment, sent them to the machine's database 0 (a dozen each suite run)
    broker = Celery("treecore", broker=REDIS_URL)
    app.dependency_overrides[get_celery] = lambda: broker
    with TestClient(app) as client:
        client.data_dir = settings.data_root
        yield client
    broker.close()


def png(width: int, height: int, channels: int = 4, ext: str = ".png", noise: bool = True) -> bytes:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"x{ext}"
        out = oiio.ImageOutput.create(str(path))
        out.open(str(path), oiio.ImageSpec(width, height, channels, oiio.UINT8))
        rng = np.random.default_rng(width * height)
        pixels = rng.integers(0, 255, (height, width, channels), dtype=np.uint8) if noise else \
            np.full((height, width, channels), 128, np.uint8)
        out.write_image(pixels)
        out.close()
        return path.read_bytes()


GIF_1PX = (b"GIF89a\x01\x00\x01\x00\x80\x00\x00\xff\xff\xff\x00\x00\x00!\xf9\x04\x01\x00\x00\x00"
           b"\x00,\x00\x00\x00\x00\x01\x00\x01\x00\x00\x02\x02D\x01\x00;")
"""A valid one-pixel GIF: an image OpenImageIO reads, under an extension no job lists."""


def _symlink_zip(target: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        info = zipfile.ZipInfo("train/r_0.png")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, target)
    return buf.getvalue()


def _bad_deflate_zip(name: str, data: bytes) -> bytes:
    """A zip whose directory and headers are sound but whose deflate stream is damaged
    (zlib.error on reading, not zipfile.BadZipFile)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(name, data)
    raw = bytearray(buf.getvalue())
    start = 30 + len(name.encode())                  # the local header, then the stream
    raw[start:start + 16] = b"\xff" * 16
    return bytes(raw)


def _deflated_zip(entries: dict[str, bytes]) -> bytes:
    """A zip of ``entries``, compressed: small on the wire, large once unpacked."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _frames(photoset) -> dict:
    return json.loads(cameras_bytes(photoset))


def _jpeg(size: int) -> bytes:
    """A JPEG of noise, size x size."""
    import cv2

    ok, data = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (size, size, 3), np.uint8))
    assert ok
    return data.tobytes()


def _cases(photoset) -> dict:
    """name -> (request kwargs for `upload`, status, error code)."""
    photos = photo_files(photoset)
    cams = cameras_bytes(photoset)
    meta = _frames(photoset)
    first5 = dict(meta, frames=meta["frames"][:5])
    wrong_size = dict(meta, w=81, h=81)
    r0 = photos[0][1]
    return {
        "text_as_png": (dict(photos=[("a.png", b"hello, not an image")] + photos[1:]), 422, "not_an_image"),
        "text_file": (dict(photos=photos + [("notes.txt", b"some notes")]), 422, "not_an_image"),
        "gif_photo": (dict(photos=photos + [("leaf.gif", GIF_1PX)]), 422, "not_an_image"),
        "no_extension": (dict(photos=photos + [("r_9", r0)]), 422, "not_an_image"),
        "empty_file": (dict(photos=[("r_0.png", b"")] + photos[1:], cameras=cams), 422, "not_an_image"),
        "truncated_png": (dict(photos=[("r_0.png", r0[: len(r0) // 2])] + photos[1:], cameras=cams),
                          422, "corrupt_image"),
        "truncated_jpeg": (dict(photos=[("r_0.jpg", _jpeg(80)[:4000])] + photos[1:], cameras=cams),
                           422, "corrupt_image"),
        "too_many_files": (dict(photos=[(f"p{k}.png", r0) for k in range(9)]), 413, "too_many_files"),
        "file_too_large": (dict(photos=photos[:2] + [("big.png", b"\0" * 250_000)]), 413, "file_too_large"),
        "job_too_large": (dict(photos=[(f"p{k}.png", b"\1" * 190_000) for k in range(6)]), 413,
                          "job_too_large"),
        "too_many_pixels": (dict(photos=photos[:2] + [("huge.png", png(300, 300, noise=False))]), 413,
                            "too_many_pixels"),
        "zip_slip": (dict(photos=[("a.zip", zip_of({"../evil.png": r0, "r_1.png": r0}))]), 422,
                     "unsafe_zip"),
        "zip_slip_backslash": (dict(photos=[("a.zip", zip_of({"train\\..\\..\\evil.png": r0}))]), 422,
                               "unsafe_zip"),
        "zip_absolute_path": (dict(photos=[("a.zip", zip_of({"/tmp/evil.png": r0}))]), 422, "unsafe_zip"),
        "zip_symlink": (dict(photos=[("a.zip", _symlink_zip("/etc/passwd"))]), 422, "unsafe_zip"),
        "zip_corrupt": (dict(photos=[("a.zip", b"PK\x03\x04 this is not really a zip")]), 422, "bad_zip"),
        "zip_bad_deflate": (dict(photos=[("a.zip", _bad_deflate_zip("r_0.png", r0))]), 422, "bad_zip"),
        # deflated, so that the request is small: only the zip's directory tells (a stored
        # bomb was refused by its Content-Length, and an unchecked directory went unnoticed)
        "zip_bomb": (dict(photos=[("a.zip", _deflated_zip(dict(photos, **{
            "transforms_train.json": cams, "bomb.bin": b"\0" * 3_000_000})))]), 413, "job_too_large"),
        # ignored entries count too: a zip's directory of millions of entries is refused unread
        "zip_many_entries": (dict(photos=[("a.zip", zip_of(dict(
            photos, **{f"notes/{k}.txt": b"" for k in range(181)})))]), 413, "too_many_files"),
        "zip_and_files": (dict(photos=[("a.zip", zipped_photoset(photoset))] + photos[:1]), 400,
                          "bad_request"),
        "duplicate_name": (dict(photos=photos + photos[:1], cameras=cams), 422, "duplicate_name"),
        "duplicate_stem": (dict(photos=photos + [("r_0.jpg", png(80, 80, 3, ".jpg"))]), 422,
                           "duplicate_name"),
        "duplicate_in_zip": (dict(photos=[("a.zip", zip_of({"a/r_0.png": r0, "b/r_0.png": r0}))]),
                             422, "duplicate_name"),
        "missing_photo": (dict(photos=photos[:4], cameras=cams), 422, "missing_photo"),
        "unmatched_photo": (dict(photos=photos, cameras=json.dumps(first5).encode()), 422,
                            "unmatched_photo"),
        "cameras_not_json": (dict(photos=photos, cameras=b"{frames: oops"), 422, "bad_cameras"),
        "cameras_no_frames": (dict(photos=photos, cameras=b'{"camera_angle_x": 0.7}'), 422, "bad_cameras"),
        "cameras_bad_frame": (dict(photos=photos, cameras=json.dumps(
            dict(meta, frames=[{"file_path": "./train/r_0"}])).encode()), 422, "bad_cameras"),
        "cameras_wrong_size": (dict(photos=photos, cameras=json.dumps(wrong_size).encode()), 422,
                               "bad_cameras"),
        "cameras_too_deep": (dict(photos=photos, cameras=b"[" * 100_000), 422, "bad_cameras"),
        "cameras_zero_angle": (dict(photos=photos, cameras=json.dumps(dict(meta, camera_angle_x=0)).encode()),
                               422, "bad_cameras"),
        "cameras_infinite_size": (dict(photos=photos, cameras=json.dumps(dict(meta, w=float("inf"))).encode()),
                                  422, "bad_cameras"),
        "colmap_garbage": (dict(photos=photos, cameras=zip_of({"sparse/0/cameras.bin": b"junk",
                                                               "sparse/0/images.bin": b"junk"}),
                                cameras_name="model.zip"), 422, "bad_cameras"),
        "params_not_json": (dict(photos=photos, cameras=cams, params="{level: 3"), 422, "bad_params"),
        "params_not_object": (dict(photos=photos, cameras=cams, params="[1, 2]"), 422, "bad_params"),
        "params_unknown_field": (dict(photos=photos, cameras=cams, params='{"colour": "green"}'), 422,
                                 "bad_params"),
        "params_out_of_range": (dict(photos=photos, cameras=cams,
                                     params='{"reconstruct": {"grid": {"level": 99}}}'), 422, "bad_params"),
        "params_infinite": (dict(photos=photos, cameras=cams,
                                 params='{"reconstruct": {"tolerance": Infinity}}'), 422, "bad_params"),
        "params_too_deep": (dict(photos=photos, cameras=cams, params="[" * 100_000), 422, "bad_params"),
        "params_huge_integer": (dict(photos=photos, cameras=cams, params='{"preview_size": ' + "9" * 5000 + "}"),
                                422, "bad_params"),
        "params_nan": (dict(photos=photos, cameras=cams, params='{"matte": {"bg_threshold": NaN}}'), 422,
                       "bad_params"),
        "one_photo": (dict(photos=photos[:1]), 422, "too_few_photos"),
        # calibration registers at least 3 or fails: refused at once, not as a failed job
        "two_photos_no_cameras": (dict(photos=photos[:2]), 422, "too_few_photos"),
        "two_photos_and_a_trimap": (dict(photos=photos[:2] + [("r_0.trimap.png", r0)]), 422,
                                    "too_few_photos"),  # calibration passes over trimaps
        "no_photos": (dict(photos=[], cameras=cams), 400, "no_photos"),
        "hidden_name": (dict(photos=photos[:2] + [(".hidden.png", r0)]), 422, "bad_name"),
        # 124 bytes in UTF-8 (40 characters): the stages' temporaries beside it would pass 255
        "long_name": (dict(photos=photos[:2] + [("木" * 40 + ".png", r0)]), 422, "bad_name"),
        "long_name_in_zip": (dict(photos=[("a.zip", zip_of({"r_0.png": r0, "木" * 40 + ".png": r0}))]),
                             422, "bad_name"),
        "colmap_long_folder": (dict(photos=photos[:3], cameras=_colmap_model(
            ["木" * 40 + "/r_0.png", "r_1.png", "r_2.png"]), cameras_name="sparse.zip"), 422, "bad_name"),
        "colmap_deep_path": (dict(photos=photos[:3], cameras=_colmap_model(
            ["a/" * 12 + "r_0.png", "r_1.png", "r_2.png"]), cameras_name="sparse.zip"), 422, "bad_name"),
    }


CASES = ["text_as_png", "text_file", "gif_photo", "no_extension", "empty_file", "truncated_png", "truncated_jpeg", "too_many_files", "file_too_large",
         "job_too_large", "too_many_pixels", "zip_slip", "zip_slip_backslash", "zip_absolute_path",
         "zip_symlink", "zip_corrupt", "zip_bad_deflate", "zip_bomb", "zip_many_entries", "zip_and_files", "duplicate_name", "duplicate_stem",
         "duplicate_in_zip", "missing_photo", "unmatched_photo", "cameras_not_json",
         "cameras_no_frames", "cameras_bad_frame", "cameras_wrong_size", "cameras_too_deep", "cameras_zero_angle",
         "cameras_infinite_size", "colmap_garbage", "params_not_json", "params_not_object",
         "params_unknown_field", "params_out_of_range", "params_infinite", "params_nan", "params_too_deep", "params_huge_integer",
         "one_photo", "two_photos_no_cameras", "two_photos_and_a_trimap", "no_photos", "hidden_name", "long_name", "long_name_in_zip", "colmap_long_folder",
         "colmap_deep_path"]


@pytest.mark.parametrize("case", CASES)
def test_bad_upload(api, photoset, case):
    kwargs, status, code = _cases(photoset)[case]
    r = upload(api, **kwargs)
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"]["code"] == code, body
    assert body["error"]["message"]
    assert str(api.data_dir) not in body["error"]["message"]  # no server folder in what users see
    assert leftovers(api.data_dir) == []


def _at_limits(photoset) -> dict:
    """name -> request kwargs for `upload` of an upload at exactly one of LIMITS."""
    photos = photo_files(photoset)
    extra = [(f"x_{k}.png", png(80 + k, 80)) for k in range(LIMITS["max_files"] - len(photos))]
    return {
        "max_files": dict(photos=photos + extra),
        "max_files_in_zip": dict(photos=[("a.zip", zip_of(dict(photos + extra)))]),
        "max_file_bytes": dict(photos=photos, cameras=cameras_bytes(photoset).ljust(LIMITS["max_file_bytes"])),
        "max_pixels": dict(photos=photos[:2] + [("edge.png", png(200, 200, noise=False))]),
    }


@pytest.mark.parametrize("limit", ["max_files", "max_files_in_zip", "max_file_bytes", "max_pixels"])
def test_an_upload_at_a_limit_is_taken(api, photoset, limit):
    """Each limit is the most allowed (8 photos, 200000 bytes, 200x200 pixels), not the
    least refused."""
    r = upload(api, **_at_limits(photoset)[limit])
    assert r.status_code == 202, r.text
    assert api.delete(f"/jobs/{r.json()['id']}").status_code == 200
    assert leftovers(api.data_dir) == []


def test_a_repeated_field_is_refused(api, photoset):
    photos = [("photos", (name, data)) for name, data in photo_files(photoset)]
    cams = cameras_bytes(photoset)
    for files, data in (([("cameras", ("a.json", cams)), ("cameras", ("b.json", cams))], None),
                        ([("cameras", ("a.json", cams))], {"params": ["{}", '{"preview_size": 32}']})):
        r = api.post("/jobs", files=photos + files, data=data)
        assert r.status_code == 400 and r.json()["error"]["code"] == "bad_request", r.text
        assert "more than one" in r.json()["error"]["message"]
    assert leftovers(api.data_dir) == []


def test_an_upload_without_content_length_is_refused(api, photoset):
    """A chunked upload has no Content-Length to check against TREECORE_MAX_JOB_BYTES before
    the body is read: 411."""
    request = httpx.Request("POST", "http://test/jobs", files=[
        ("photos", (name, data)) for name, data in photo_files(photoset)])
    body = request.read()
    r = api.post("/jobs", content=iter([body]), headers={"content-type": request.headers["content-type"]})
    assert r.status_code == 411 and r.json()["error"]["code"] == "length_required", r.text
    assert leftovers(api.data_dir) == []


def test_every_bad_photo_of_an_upload_is_named_in_one_answer(api, photoset):
    """A truncated photo and a text file among good ones: one 422 names both (it named the
    first only, so each bad photo cost an upload)."""
    photos = photo_files(photoset)
    r0 = photos[0][1]
    bad = [(photos[0][0], r0[: len(r0) // 2]), (photos[1][0], b"hello, not an image")] + photos[2:]
    r = upload(api, photos=bad, cameras=cameras_bytes(photoset))
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error["code"] == "corrupt_image"
    assert error["message"].startswith(f"2 of {len(photos)} photos cannot be used: ")
    assert f"photos[0] ({photos[0][0]!r}): image is truncated" in error["message"]
    assert f"photos[1] ({photos[1][0]!r}): not an image" in error["message"]
    assert leftovers(api.data_dir) == []


def test_a_long_frame_list_is_refused_in_linear_time(redis_db, tmp_path, photoset):
    # matching frames to photos counted each name in the whole list: 40,000 frames (1.6 MB)
    # took 14 s, and a cameras file may take 128 MB
    settings = Settings(redis_url=REDIS_URL, data_dir=tmp_path / "jobs",
                        **dict(LIMITS, max_file_bytes=4_000_000, max_job_bytes=8_000_000))
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    meta = dict(_frames(photoset), frames=[{"file_path": f"f{k}", "transform_matrix": 0}
                                           for k in range(40_000)])
    with TestClient(app) as client:
        start = time.perf_counter()
        r = upload(client, photo_files(photoset), json.dumps(meta).encode())
        seconds = time.perf_counter() - start
    assert r.status_code == 422 and r.json()["error"]["code"] == "missing_photo", r.text
    assert seconds < 5, f"{seconds:.1f} s"


def test_not_multipart(api):
    r = api.post("/jobs", json={"photos": []})
    assert r.status_code == 400 and r.json()["error"]["code"] == "bad_request"
    assert leftovers(api.data_dir) == []


def test_unknown_field(api, photoset):
    r = api.post("/jobs", files=[("photos", ("r_0.png", photo_files(photoset)[0][1]))],
                 data={"colour": "green", "": "x"})
    # each unknown name quoted, the empty one too (it read "unknown field(s) , colour")
    assert r.status_code == 400 and r.json()["error"]["message"].startswith(
        "unknown field(s) '', 'colour'; expected ")
    assert leftovers(api.data_dir) == []


def test_unknown_and_malformed_job_ids(api):
    for path in ("/jobs/0123456789abcdef0123456789abcdef", "/jobs/../../etc", "/jobs/nope/bundle",
                 "/jobs/nope/preview"):
        r = api.get(path)
        assert r.status_code == 404, (path, r.text)
        assert r.json()["error"]["code"] == "not_found"
    assert api.delete("/jobs/0123456789abcdef0123456789abcdef").status_code == 404


def test_accepted_job_layout_and_409_until_finished(api, photoset, redis_db):
    """A valid zip upload (cameras inside) is laid out for the stages; nothing to download
    until it has run; delete removes it everywhere."""
    extra = {"tree/notes.txt": b"taken at noon", "__MACOSX/tree/train/._r_0.png": b"\0"}
    zipped = zipfile.ZipFile(io.BytesIO(zipped_photoset(photoset)))
    entries = dict({i.filename: zipped.read(i) for i in zipped.infolist()}, **extra)
    r = upload(api, [("tree.zip", zip_of(entries))], params='{"preview_size": 32}')
    assert r.status_code == 202, r.text
    job = r.json()
    job_id = job["id"]
    assert job["state"] == "queued" and job["input"]["photos"] == 6
    assert sorted(job["input"]["ignored"]) == sorted(extra)
    folder = api.data_dir / job_id
    # the upload's staging copies went (only the record, its lock and the stages' input stay)
    assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == ["input", "job.json"]
    names = sorted(p.name for p in (folder / "input").iterdir())
    assert names == sorted([n for n, _ in photo_files(photoset)] + ["transforms.json"])
    meta = json.loads((folder / "input" / "transforms.json").read_text())
    assert {f["file_path"] for f in meta["frames"]} == {n for n, _ in photo_files(photoset)}
    record = json.loads((folder / "job.json").read_text())
    assert record["params"]["preview_size"] == 32 and record["state"] == "queued"
    assert json.loads(redis_db.get(f"treecore:job:{job_id}"))["id"] == job_id
    assert redis_db.exists(f"treecore:job:{job_id}:enqueued")
    for path in (f"/jobs/{job_id}/bundle", f"/jobs/{job_id}/preview"):
        r = api.get(path)
        assert r.status_code == 409 and r.json()["error"]["code"] == "not_finished", r.text
    # the service answers from disk when Redis lost the record
    redis_db.delete(f"treecore:job:{job_id}")
    assert api.get(f"/jobs/{job_id}").json()["state"] == "queued"
    r = api.delete(f"/jobs/{job_id}")
    assert r.status_code == 200 and r.json()["state"] == "cancelled" and r.json()["deleted"]
    assert api.get(f"/jobs/{job_id}").status_code == 404
    assert leftovers(api.data_dir) == []
    assert not redis_db.exists(f"treecore:job:{job_id}", f"treecore:job:{job_id}:enqueued")


def test_the_service_answers_from_disk_when_redis_holds_an_older_copy(api, photoset, redis_db):
    """A Redis that missed an update (a write that timed out, then came back) holds an older
    record: the newer job.json is answered, and the Redis copy repaired from it."""
    r = upload(api, photo_files(photoset), cameras_bytes(photoset))
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    key = f"treecore:job:{job_id}"
    older = dict(json.loads(redis_db.get(key)), state="running", updated_at="2020-01-01T00:00:00.000Z")
    redis_db.set(key, json.dumps(older))
    assert api.get(f"/jobs/{job_id}").json()["state"] == "queued"
    assert json.loads(redis_db.get(key)) == json.loads((api.data_dir / job_id / "job.json").read_text())
    assert api.delete(f"/jobs/{job_id}").status_code == 200


def _colmap_model(names: list[str], size: int = 80, points: bool = True) -> bytes:
    """A zipped COLMAP text model: one pinhole camera, the images on a small arc (and an
    empty points3D.txt unless not ``points``)."""
    images = "".join(f"{k + 1} 1 0 0 0 {0.1 * k} 0 4 1 {name}\n\n" for k, name in enumerate(names))
    files = {"sparse/0/cameras.txt": f"1 PINHOLE {size} {size} 70 70 {size / 2} {size / 2}\n".encode(),
             "sparse/0/images.txt": images.encode()}
    return zip_of(dict(files, **{"sparse/0/points3D.txt": b""}) if points else files)


def test_colmap_cameras(api, photoset):
    """A zipped COLMAP model is laid out as input/sparse/0 + input/images at the model's names;
    a model naming a photo that was not uploaded is refused."""
    photos = photo_files(photoset)
    names = [f"cam/{n.replace('.png', '.jpg')}" for n, _ in photos]  # other folder, other extension
    r = upload(api, photos, _colmap_model(names), cameras_name="sparse.zip")
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["input"]["cameras"] == "colmap"
    folder = api.data_dir / job["id"] / "input"
    assert sorted(p.name for p in (folder / "sparse" / "0").iterdir()) == [
        "cameras.txt", "images.txt", "points3D.txt"]
    assert sorted(p.relative_to(folder / "images").as_posix() for p in (folder / "images").rglob("*.jpg")) \
        == sorted(names)
    assert api.delete(f"/jobs/{job['id']}").status_code == 200
    # the points are not needed: a model without its points3D file is taken, and reads
    r = upload(api, photos, _colmap_model(names, points=False), cameras_name="sparse.zip")
    assert r.status_code == 202, r.text
    folder = api.data_dir / r.json()["id"] / "input"
    assert len(open_photoset(folder).views) == len(names)
    assert api.delete(f"/jobs/{r.json()['id']}").status_code == 200

    r = upload(api, photos[:3], _colmap_model(names[:4]), cameras_name="sparse.zip")
    assert r.status_code == 422 and r.json()["error"]["code"] == "missing_photo", r.text
    r = upload(api, photos[:3], _colmap_model(names[:3], size=64), cameras_name="sparse.zip")
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_cameras", r.text
    assert "image is 80x80 but the COLMAP camera" in r.json()["error"]["message"]
    escaped = api.data_dir.parent / "escaped" / "r_0.png"  # an absolute path, written Windows-style
    r = upload(api, photos[:3], _colmap_model(["\\" + str(escaped).lstrip("/").replace("/", "\\"),
                                               "r_1.png", "r_2.png"]), cameras_name="sparse.zip")
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_cameras", r.text
    assert not escaped.exists()
    r = upload(api, photos[:3], _colmap_model(["../../etc/r_0.png", "r_1.png", "r_2.png"]),
               cameras_name="sparse.zip")
    assert r.status_code == 422 and r.json()["error"]["code"] == "bad_cameras", r.text
    assert leftovers(api.data_dir) == []


def test_bearer_token(redis_db, tmp_path, photoset):
    settings = Settings(redis_url=REDIS_URL, data_dir=tmp_path / "jobs", api_token="s3cret-token")
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    with TestClient(app) as client:
        assert client.get("/healthz").status_code == 200  # no token needed
        job = "/jobs/0123456789abcdef0123456789abcdef"
        for headers in ({}, {"Authorization": "Bearer wrong-token"}, {"Authorization": "s3cret-token"},
                        {"Authorization": "Basic czNjcmV0LXRva2Vu"}):
            r = client.get(job, headers=headers)
            assert r.status_code == 401, (headers, r.text)
            assert r.json()["error"]["code"] == "unauthorized"
            assert r.headers["www-authenticate"] == "Bearer"
        r = upload(client, photo_files(photoset), cameras_bytes(photoset))
        assert r.status_code == 401
        assert leftovers(settings.data_root) == []
        ok = {"Authorization": "Bearer s3cret-token"}
        assert client.get(job, headers=ok).status_code == 404
        assert client.delete(job, headers=ok).status_code == 404
        # the browser's routes take the token as ?token= too, but only the right one
        for path in (f"{job}/viewer", f"{job}/viewer/data/header.json", f"{job}/glb"):
            for params in ({}, {"token": "wrong-token"}, {"token": ""}):
                r = client.get(path, params=params)
                assert r.status_code == 401, (path, params, r.text)
                assert r.json()["error"]["code"] == "unauthorized"
            assert client.get(path, params={"token": "s3cret-token"}).status_code == 404
            assert client.get(path, headers=ok).status_code == 404


def test_healthz_reports_redis_down(tmp_path):
    settings = Settings(redis_url="redis://127.0.0.1:1/0", data_dir=tmp_path / "jobs")
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    with TestClient(app) as client:
        r = client.get("/healthz")
        assert r.status_code == 503
        assert r.json() == {"status": "degraded", "redis": False, "storage": True}


def test_healthz_reports_storage_not_writable(redis_db, tmp_path):
    settings = Settings(redis_url=REDIS_URL, data_dir=tmp_path / "jobs")
    root = settings.data_root
    root.chmod(0o555)
    locked = ["chattr", "+i", str(root)] if os.access(root, os.W_OK) else None  # root: mode bits do not stop it
    if locked and subprocess.run(locked, capture_output=True).returncode != 0:
        root.chmod(0o755)
        pytest.skip("cannot make a folder read-only here (root, and no chattr +i)")
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    try:
        with TestClient(app) as client:
            r = client.get("/healthz")
    finally:
        if locked:
            subprocess.run(["chattr", "-i", str(root)], check=True)
        root.chmod(0o755)
    assert r.status_code == 503
    assert r.json() == {"status": "degraded", "redis": True, "storage": False}


def test_docs(api):
    assert api.get("/docs").status_code == 200
    paths = api.get("/openapi.json").json()["paths"]
    assert {"/jobs", "/jobs/{job_id}", "/jobs/{job_id}/bundle", "/jobs/{job_id}/preview",
            "/healthz"} <= set(paths)
    assert "multipart/form-data" in paths["/jobs"]["post"]["requestBody"]["content"]


def test_no_500_for_garbage_bodies(api):
    cases = [
        dict(content=b"--x\r\nnot a real multipart body", headers={"content-type": "multipart/form-data; boundary=x"}),
        dict(content=b"", headers={"content-type": "multipart/form-data"}),
    ]
    for kwargs in cases:
        r = api.post("/jobs", **kwargs)
        assert 400 <= r.status_code < 500, r.text
        assert "error" in r.json()
    assert wait_for(lambda: leftovers(api.data_dir) == [], 2, "no leftovers")


def test_the_spec_documents_every_error_in_the_shape_sent(api, photoset):
    """/openapi.json: every 4xx and 5xx of every operation is the JSON ErrorResponse the
    handlers send (FastAPI would document 422 as its own HTTPValidationError, and the
    viewer's errors as HTML), and an upload needs at least one photo."""
    spec = api.get("/openapi.json").json()
    errors = {(path, method, status): response["content"]
              for path, operations in spec["paths"].items() for method, operation in operations.items()
              for status, response in operation["responses"].items() if status[0] in "45"}
    assert ("/jobs/{job_id}/preview", "get", "422") in errors and ("/jobs/{job_id}/viewer", "get", "409") in errors
    ref = {"$ref": "#/components/schemas/ErrorResponse"}
    assert {key: list(content) for key, content in errors.items() if content["application/json"]["schema"] != ref
            or list(content) != ["application/json"]} == {}
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    upload_form = spec["paths"]["/jobs"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert upload_form["properties"]["photos"]["minItems"] == 1
    r = upload(api, **_cases(photoset)["params_not_json"][0])
    assert r.status_code == 422 and set(r.json()) == set(spec["components"]["schemas"]["ErrorResponse"]["required"])


def _abandon_an_upload(url: str) -> None:
    """Send the start of an upload, then close the connection while the API reads it."""
    import socket

    host, port = url.removeprefix("http://").split(":")
    head = (b'--b\r\nContent-Disposition: form-data; name="photos"; filename="r_0.png"\r\n'
            b"Content-Type: image/png\r\n\r\n\x89PNG" + b"x" * 200_000)
    with socket.create_connection((host, int(port))) as conn:
        conn.sendall(b"POST /jobs HTTP/1.1\r\nHost: x\r\n"
                     b"Content-Type: multipart/form-data; boundary=b\r\n"
                     b"Content-Length: %d\r\n\r\n" % (len(head) + 1_000_000) + head)
        time.sleep(0.5)  # the API is reading the body when the client goes


def test_an_upload_the_client_abandons_leaves_nothing_and_no_traceback(redis_db, tmp_path):
    """A client that closes its connection midway through an upload (a dropped phone
    connection, a cancelled curl) is not an error of the server: Starlette raises
    ClientDisconnect from request.form(), which the API logged twice, with two tracebacks
    (its own handler and uvicorn's). One INFO line now, and nothing of the upload on disk;
    under ``--log-level warning`` not even that (the API's loggers follow uvicorn's level)."""
    from .conftest import service_env, start_api, tail

    data_dir = tmp_path / "jobs"
    for level in ("info", "warning"):
        proc, url = start_api(service_env(REDIS_URL, data_dir), tmp_path, log_level=level)
        try:
            _abandon_an_upload(url)
            assert httpx.get(url + "/healthz", timeout=5).status_code == 200
            if level == "info":
                wait_for(lambda: "disconnected" in tail(proc.log), 10,
                         "the API to log the disconnect", [proc.log])
            else:
                time.sleep(1.0)
            log = tail(proc.log, 400)
            assert "Traceback" not in log and "ERROR" not in log, log
            assert ("disconnected" in log) == (level == "info"), log
            assert leftovers(data_dir) == []
        finally:
            proc.stop()


_STALLING_PART = (b'--b\r\nContent-Disposition: form-data; name="photos"; filename="r_0.png"\r\n'
                  b"Content-Type: image/png\r\n\r\n\x89PNG" + b"x" * 200_000)
_STALLING_UPLOAD = (b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                    b"Content-Length: %d\r\n\r\n" % (len(_STALLING_PART) + 1_000_000) + _STALLING_PART)
"""The start of an upload whose body is a megabyte short: a client that stalls after it."""


def test_an_upload_that_stalls_is_answered_408_and_leaves_nothing(redis_db, tmp_path):
    """A client that sends part of an upload and then nothing (a stalled link, a client that
    hung) held its connection and its spooled parts for as long as it liked: uvicorn
    sets no limit on reading a body. After ``TREECORE_UPLOAD_IDLE_S`` of silence it is now
    answered 408 ``upload_stalled``, nothing of it stays, and the API goes on answering."""
    import socket

    from .conftest import service_env, start_api

    data_dir = tmp_path / "jobs"
    proc, url = start_api(service_env(REDIS_URL, data_dir, TREECORE_UPLOAD_IDLE_S="1.5"), tmp_path)
    try:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=20) as conn:
            conn.sendall(_STALLING_UPLOAD)
            start = time.monotonic()
            answer = b""
            while chunk := conn.recv(65536):   # until the API closes the connection
                answer += chunk
            waited = time.monotonic() - start
        _answered_408(answer, "upload_stalled", url, data_dir, proc)
        assert 1.4 < waited < 10, waited
    finally:
        proc.stop()


def _answered_408(answer: bytes, code: str, url: str, data_dir, proc) -> None:
    """``answer`` (the raw HTTP response) is a 408 ``code``, and the API kept nothing of the
    upload and goes on answering, with no traceback in its log."""
    from .conftest import tail

    status, _, body = answer.partition(b"\r\n\r\n")
    assert status.startswith(b"HTTP/1.1 408"), answer[:500]
    assert json.loads(body)["error"]["code"] == code, body
    assert httpx.get(url + "/healthz", timeout=5).status_code == 200
    assert leftovers(data_dir) == []
    assert "Traceback" not in tail(proc.log, 400)


def test_an_upload_that_trickles_is_answered_408_and_leaves_nothing(redis_db, tmp_path):
    """A client that sent a byte a little more often than ``TREECORE_UPLOAD_IDLE_S`` was never
    stopped: it held its connection and spooled parts for as long as it liked. Past the idle
    time an upload must average ``TREECORE_UPLOAD_MIN_BPS``: here 200 kB at once, then a
    byte every 0.3 s, against 100 kB/s after 1 s, is answered at about 2 s."""
    import socket

    from .conftest import service_env, start_api

    data_dir = tmp_path / "jobs"
    proc, url = start_api(service_env(REDIS_URL, data_dir, TREECORE_UPLOAD_IDLE_S="1",
                                      TREECORE_UPLOAD_MIN_BPS="100000"), tmp_path)
    try:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=20) as conn:
            conn.sendall(_STALLING_UPLOAD)
            start, answer = time.monotonic(), b""
            conn.settimeout(0.3)
            while time.monotonic() - start < 15:
                try:
                    chunk = conn.recv(65536)
                except socket.timeout:
                    conn.sendall(b"x")          # the trickle: never silent for the idle time
                    continue
                if not chunk:                   # the API closed the connection
                    break
                answer += chunk
            waited = time.monotonic() - start
        _answered_408(answer, "upload_too_slow", url, data_dir, proc)
        assert 1.5 < waited < 10, waited
    finally:
        proc.stop()


def test_a_408_closes_the_connection_though_the_client_sends_again(redis_db, tmp_path):
    """After its 408 an upload's connection stayed open: uvicorn read and dropped the rest of
    the body for as long as the client sent it (each byte put off its 5 s keep-alive close),
    so a client that stalled, then sent a few bytes now and then, held the connection for
    ever. The 408 says ``Connection: close`` and the API closes the connection with it."""
    import socket

    from .conftest import service_env, start_api

    proc, url = start_api(service_env(REDIS_URL, tmp_path / "jobs", TREECORE_UPLOAD_IDLE_S="1"), tmp_path)
    try:
        host, port = url.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port)), timeout=10) as conn:
            conn.sendall(_STALLING_UPLOAD)
            answer = conn.recv(65536)
            assert answer.startswith(b"HTTP/1.1 408"), answer[:500]
            assert b"\r\nconnection: close\r\n" in answer.lower(), answer[:500]
            conn.settimeout(0.5)
            closed, start = False, time.monotonic()
            while not closed and time.monotonic() - start < 8:
                try:
                    conn.sendall(b"x" * 10)     # the client goes on with its body
                    closed = conn.recv(65536) == b""
                except socket.timeout:
                    continue
                except OSError:                 # reset: closed while bytes were in flight
                    closed = True
            assert closed, "the connection was open 8 s after its 408"
    finally:
        proc.stop()


def test_an_upload_framed_by_chunks_beside_a_content_length_is_refused(redis_db, tmp_path):
    """h11 takes a request with both a Content-Length and ``Transfer-Encoding: chunked`` and
    frames its body by the chunks, so the 413 check of the declared length let through a
    body of any size: it was spooled to disk whole, and only then refused by its size (here
    300 kB past a limit of 2 kB; a client could fill the disk). Such an upload is now refused
    before its body is read (RFC 9112 6.3)."""
    import socket

    from .conftest import service_env, start_api

    data_dir = tmp_path / "jobs"
    proc, url = start_api(service_env(REDIS_URL, data_dir, TREECORE_MAX_JOB_BYTES="2000"), tmp_path)
    try:
        host, port = url.removeprefix("http://").split(":")
        part = _STALLING_PART + b"\r\n--b--\r\n"
        chunks = b"".join(b"%x\r\n%s\r\n" % (len(part[k:k + 65536]), part[k:k + 65536])
                          for k in range(0, len(part), 65536)) + b"0\r\n\r\n"
        with socket.create_connection((host, int(port)), timeout=20) as conn:
            conn.sendall(b"POST /jobs HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
                         b"Content-Length: 100\r\nTransfer-Encoding: chunked\r\n\r\n" + chunks)
            answer = conn.recv(65536)
            while answer.count(b"}") < 2 and (more := conn.recv(65536)):  # the whole JSON
                answer += more
        status, _, body = answer.partition(b"\r\n\r\n")
        assert status.startswith(b"HTTP/1.1 400"), answer[:500]
        assert "Transfer-Encoding" in json.loads(body)["error"]["message"], body
        assert leftovers(data_dir) == []
    finally:
        proc.stop()


def _without_utf8_flags(data: bytes) -> bytes:
    """``data``, a zip, with the UTF-8 flag (bit 11) cleared in every header, as Info-ZIP's
    ``zip`` and macOS's Archive Utility write UTF-8 names."""
    raw = bytearray(data)
    for signature, flag_at in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        start = raw.find(signature)
        while start >= 0:
            raw[start + flag_at + 1] &= ~0x08 & 0xFF       # bit 11: the high byte's 0x08
            start = raw.find(signature, start + 4)
    return bytes(raw)


def test_a_zip_of_utf8_names_without_the_utf8_flag_keeps_its_names(api, photoset):
    """``zip`` and macOS store UTF-8 names without the flag, which zipfile reads as cp437:
    "Bäume 0.png" arrived as "B├ñume 0.png", and the cameras file naming it was refused
    (missing_photo) though the photo was there."""
    frames = _frames(photoset)
    entries, names = {}, []
    for k, (frame, (name, data)) in enumerate(zip(frames["frames"], photo_files(photoset))):
        names.append(f"Bäume {k}.png")
        frame["file_path"] = f"train/Bäume {k}"
        entries[f"tree/train/{names[-1]}"] = data
    entries["tree/transforms_train.json"] = json.dumps(frames).encode()
    zipped = _without_utf8_flags(zip_of(entries))
    assert "B├ñume 0.png" in zipfile.ZipFile(io.BytesIO(zipped)).namelist()[0]  # as zipfile reads it
    r = upload(api, [("tree.zip", zipped)])
    assert r.status_code == 202, r.text
    folder = api.data_dir / r.json()["id"] / "input"
    assert sorted(p.name for p in folder.iterdir()) == sorted(names + ["transforms.json"])


def test_a_zips_hidden_folders_are_ignored(api, photoset):
    """Files under a hidden folder of a zip (macOS's .AppleDouble/, a .thumbs/) were taken as
    photos: a duplicate_name refusal, or a thumbnail sent to calibration as one more photo."""
    zipped = zipfile.ZipFile(io.BytesIO(zipped_photoset(photoset)))
    entries = {i.filename: zipped.read(i) for i in zipped.infolist()}
    extra = {"tree/train/.AppleDouble/r_0.png": b"\0\5\26\7Mac OS X", "tree/.thumbs/t.png": png(8, 8)}
    r = upload(api, [("tree.zip", zip_of(dict(entries, **extra)))])
    assert r.status_code == 202, r.text
    assert r.json()["input"]["photos"] == 6 and sorted(r.json()["input"]["ignored"]) == sorted(extra)


def test_a_trimap_sent_with_cameras_is_put_beside_its_photo(api, photoset):
    """A user trimap with cameras was refused as a photo no frame names (unmatched_photo); one
    of no uploaded photo was kept without a word; and trimaps counted as photos."""
    photos = photo_files(photoset)
    trimap = png(80, 80, channels=1, noise=False)
    r = upload(api, photos + [("r_0.trimap.png", trimap), ("zz.trimap.png", trimap)],
               cameras=cameras_bytes(photoset))
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["input"]["photos"] == 6
    assert job["input"]["ignored"] == ["zz.trimap.png (a trimap of no uploaded photo)"]
    folder = api.data_dir / job["id"] / "input"
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [n for n, _ in photos] + ["r_0.trimap.png", "transforms.json"])
    # the job's own matte.trimap_suffix, and a trimap's notice before a zip's junk
    junk = {f"__MACOSX/._r_{k}.png": b"\0" for k in range(60)}
    r = upload(api, [("p.zip", zip_of(dict({n: d for n, d in photos}, **junk, **{
        "r_1_mask.png": trimap, "zz_mask.png": trimap, "transforms_train.json": cameras_bytes(photoset)})))],
        params='{"matte": {"trimap_suffix": "_mask"}}')
    assert r.status_code == 202, r.text
    assert r.json()["input"]["photos"] == 6
    assert r.json()["input"]["ignored"][0] == "zz_mask.png (a trimap of no uploaded photo)"
    assert (api.data_dir / r.json()["id"] / "input" / "r_1_mask.png").is_file()
    # a "trimap" without an image extension is no trimap: refused, as any file no frame names
    r = upload(api, photos + [("r_0.trimap", trimap)], cameras=cameras_bytes(photoset))
    assert r.status_code == 422 and r.json()["error"]["code"] == "unmatched_photo", r.text


def test_a_zip_without_a_photo_names_what_it_passed_over(api):
    """A zip of HEIC photos and a note was refused as "0 photo(s); a job needs at least 2",
    which did not say why its files were not photos."""
    r = upload(api, [("phone.zip", zip_of({"__MACOSX/IMG/._IMG_0001.HEIC": b"x", "IMG/.DS_Store": b"x",
                                           "IMG/IMG_0001.HEIC": b"x", "IMG/IMG_0002.HEIC": b"x",
                                           "notes.txt": b"noon"}))])
    assert r.status_code == 422 and r.json()["error"]["code"] == "too_few_photos", r.text
    message = r.json()["error"]["message"]
    assert "passed over: 'IMG/IMG_0001.HEIC', 'IMG/IMG_0002.HEIC', 'notes.txt'" in message, message
    assert "photos end in one of .png" in message, message
    assert leftovers(api.data_dir) == []
