"""The API's caches (previews, GLB variants) keep the newest files of a job, a bounded number."""
import asyncio
import os
import threading
import time

import anyio
import pytest

from service.errors import ApiError
from service.files import evict_oldest, make_job_file


def test_only_the_newest_previews_are_kept_and_half_written_ones_are_left(tmp_path):
    names = [f"az{k}_el0_dauto_64x64_guide0.5.png" for k in range(5)]
    for k, name in enumerate(names):
        (tmp_path / name).write_bytes(b"png")
        os.utime(tmp_path / name, ns=(10**18 + k * 10**9,) * 2)  # one second apart, oldest first
    (tmp_path / ".az9.tmp-host-1-abcdef12.png").write_bytes(b"half")  # a render being written
    assert sorted(p.name for p in evict_oldest(tmp_path, ".png", keep=3)) == names[:2]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[2:] + [".az9.tmp-host-1-abcdef12.png"])
    assert evict_oldest(tmp_path, ".png", keep=3) == []


def _at_once(ask, n: int = 8) -> list:
    """``await ask()`` by ``n`` requests started together in one event loop (as uvicorn's);
    their answers in order."""
    answers = [None] * n

    async def main():
        async def one(k):
            answers[k] = await ask()

        async with anyio.create_task_group() as tg:
            for k in range(n):
                tg.start_soon(one, k)

    anyio.run(main)
    return answers


def _job(tmp_path):
    """A job's folder with its record, and the store and settings that serve it (files only)."""
    from worker.jobs import JobStore, new_job_id
    from worker.settings import Settings

    settings = Settings(data_dir=tmp_path / "jobs", redis_url="redis://127.0.0.1:1/0")
    store, job_id = JobStore(settings), new_job_id()
    store.job_dir(job_id).mkdir(parents=True)
    (store.job_dir(job_id) / "job.json").write_text("{}")
    return dict(job_id=job_id, store=store, settings=settings)


def test_a_file_asked_for_by_many_at_once_is_made_once(tmp_path):
    """Eight identical preview requests arriving together rendered eight times (each its own
    temporary, renamed over the others'): CPU and memory times eight."""
    job = _job(tmp_path)
    out = job["store"].job_dir(job["job_id"]) / "previews" / "az1_el0_dauto_64x64_guide0.5.png"
    out.parent.mkdir()
    made = []

    def make():
        made.append(1)
        time.sleep(0.2)
        out.write_bytes(b"png")

    async def ask():
        await make_job_file(out, make, **job)
        return out.read_bytes()

    assert _at_once(ask) == [b"png"] * 8
    assert len(made) == 1
    anyio.run(lambda: make_job_file(out, make, **job))  # there and fresh: not made again
    assert len(made) == 1
    anyio.run(lambda: make_job_file(out, make, **job, fresh=lambda: False))  # stale (a newer bundle)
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

    job = _job(tmp_path)
    out = job["store"].job_dir(job["job_id"]) / "exports" / "tree.layout3.p2-l4.glb"
    tries = []

    def make():
        tries.append(1)
        time.sleep(0.3)
        raise InputError("no level of detail 4: the bundle has levels 0-2")

    async def ask():
        try:
            await make_job_file(out, make, **job)
        except ApiError as exc:
            return exc.status, exc.message

    assert _at_once(ask) == [(422, "no level of detail 4: the bundle has levels 0-2")] * 8
    assert len(tries) == 1
    with pytest.raises(ApiError, match="no level of detail 4"):  # a later request tries again
        anyio.run(lambda: make_job_file(out, make, **job))
    assert len(tries) == 2


def _render_turns(tmp_path, names, key_of):
    """Renders of ``names`` asked for 0.05 s apart through ``render_in_turn`` (2 at a time),
    each a render of its file that holds until released: the names whose render
    had started 0.3 s after the last was asked for, and how many renders ran in all."""
    import anyio

    from service.files import render_in_turn

    release, started = threading.Event(), []

    def job(name):
        out = tmp_path / name

        def make():
            started.append(name)
            release.wait(10)
            out.write_bytes(b"png")
        return make

    async def main():
        async with anyio.create_task_group() as tg:
            for name in names:
                tg.start_soon(lambda n=name: render_in_turn(job(n), 2, **key_of(tmp_path / n)))
                await anyio.sleep(0.05)
            await anyio.sleep(0.3)
            seen = list(started)
            release.set()
        return seen

    return anyio.run(main), len(started)


def test_a_request_waiting_for_an_identical_render_takes_no_render_turn(tmp_path):
    """Of TREECORE_MAX_RENDERS (2) turns, a request for the same file as a render in flight
    took one and slept on it: a new camera asked for next waited for the
    first render to end, one render at a time where two were allowed (with a crowd asking
    for one default preview, every turn held by a sleeper)."""
    seen, renders = _render_turns(tmp_path, ["a.png", "a.png", "c.png"], lambda out: {"key": str(out)})
    assert seen == ["a.png", "c.png"] and renders == 2


def test_a_request_cancelled_in_its_turn_lets_its_render_end_and_frees_the_turn(tmp_path):
    """A request cancelled while it waits for a turn takes none; one cancelled in its turn
    (a shutdown) waits for its render's thread, which cannot be stopped, and then frees the
    turn: the limiter counts what runs."""
    import anyio

    from service.files import _limiters, render_in_turn

    release, ran = threading.Event(), []

    def make():
        release.wait(10)
        ran.append(1)

    async def main():
        with anyio.move_on_after(0.2):
            async with anyio.create_task_group() as tg:
                for _ in range(3):
                    tg.start_soon(render_in_turn, make, 2)
                await anyio.sleep(0.05)
                limiter = _limiters[asyncio.get_running_loop()]  # not an earlier test's loop's
                assert limiter.borrowed_tokens == 2 and limiter.statistics().tasks_waiting == 1
                threading.Timer(0.4, release.set).start()  # after the cancel, at 0.2 s
        assert len(ran) == 2 and limiter.borrowed_tokens == 0  # the third never ran

    anyio.run(main)
