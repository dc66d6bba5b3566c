"""The API's caches (previews, GLB variants) keep the newest files of a job, a bounded number."""
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from service.files import evict_oldest, made_once


def test_only_the_newest_previews_are_kept_and_half_written_ones_are_left(tmp_path):
    names = [f"az{k}_el0_dauto_64x64_guide0.5.png" for k in range(5)]
    for k, name in enumerate(names):
        (tmp_path / name).write_bytes(b"png")
        os.utime(tmp_path / name, ns=(10**18 + k * 10**9,) * 2)  # one second apart, oldest first
    (tmp_path / ".az9.tmp-host-1-abcdef12.png").write_bytes(b"half")  # a render being written
    assert sorted(p.name for p in evict_oldest(tmp_path, ".png", keep=3)) == names[:2]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:] + [".az9.tmp-host-1-abcdef12.png"])
    assert evict_oldest(tmp_path, ".png", keep=3) == []


def test_a_file_asked_for_by_many_at_once_is_made_once(tmp_path):
    """Eight identical preview requests arriving together rendered eight times (each its own
    temporary, renamed over the others'): CPU and memory times eight."""
    out = tmp_path / "az1_el0_dauto_64x64_guide0.5.png"
    made = []
    start = threading.Barrier(8)

    def make():
        made.append(1)
        time.sleep(0.2)
        out.write_bytes(b"png")

    def ask(_):
        start.wait()
        made_once(out, make)
        return out.read_bytes()

    with ThreadPoolExecutor(8) as pool:
        assert list(pool.map(ask, range(8))) == [b"png"] * 8
    assert len(made) == 1
    made_once(out, make, fresh=lambda: False)  # stale (a newer bundle): made again
    assert len(made) == 2


def test_a_range_set_with_a_range_in_the_file_is_served_and_one_without_is_416(tmp_path):
    """A range-set is satisfiable when any of its ranges is (RFC 9110 14.1.1): "bytes=0-1,500-"
    of a 100-byte file was a 416, where the range in the file is what a client asked for."""
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    from service import errors, files

    path = tmp_path / "tree.glb"
    path.write_bytes(bytes(range(100)))
    app = FastAPI()
    errors.install(app)
    app.get("/f")(lambda: files.FileResponse(path, media_type="model/gltf-binary"))
    client = TestClient(app)
    r = client.get("/f", headers={"Range": "bytes=0-1,500-"})
    assert r.status_code == 206 and r.content == bytes([0, 1]), (r.status_code, r.text)
    assert r.headers["content-range"] == "bytes 0-1/100"
    r = client.get("/f", headers={"Range": "bytes=0-1,40-41,500-"})
    assert r.status_code == 206 and r.headers["content-type"].startswith("multipart/byteranges")
    assert b"Content-Range: bytes 40-41/100" in r.content and b"/100\r\n\r\n\x00\x01" in r.content
    for none_in_it in ("bytes=100-", "bytes=500-,100-", "bytes=-0"):
        r = client.get("/f", headers={"Range": none_in_it})
        assert r.status_code == 416 and r.json()["error"]["code"] == "range_not_satisfiable", none_in_it
        assert r.headers["content-range"] == "bytes */100"


def test_those_waiting_on_a_make_that_fails_get_its_error_not_a_make_each(tmp_path):
    """A preview whose render fails (a damaged bundle, a level of detail it lacks) asked for by
    eight at once was rendered eight times, one after another, each waiter trying again once
    the one before it had failed: eight times the CPU, the last answer eight renders late."""
    from treecore.errors import InputError

    out = tmp_path / "tree.layout3.p2-l4.glb"
    tries = []
    start = threading.Barrier(8)

    def make():
        tries.append(1)
        time.sleep(0.3)
        raise InputError("no level of detail 4: the bundle has levels 0-2")

    def ask(_):
        start.wait()
        try:
            made_once(out, make)
        except InputError as exc:
            return str(exc)

    with ThreadPoolExecutor(8) as pool:
        assert list(pool.map(ask, range(8))) == ["no level of detail 4: the bundle has levels 0-2"] * 8
    assert len(tries) == 1
    with pytest.raises(InputError, match="no level of detail 4"):  # a later request tries again
        made_once(out, make)
    assert len(tries) == 2
