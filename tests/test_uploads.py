"""The upload's checks of its photos (``service.uploads``), without Redis or HTTP."""
import numpy as np
import pytest

from service.errors import ApiError
from service.uploads import _check_images, _Photo
from treecore.imageio import write_image
from worker.settings import Settings


def _photos(tmp_path, contents: dict) -> list[_Photo]:
    good = tmp_path / "good.png"
    write_image(good, np.random.default_rng(0).random((40, 40, 4), dtype=np.float32))
    photos = []
    for k, (name, data) in enumerate(contents.items()):
        path = tmp_path / f"p{k:06d}"
        path.write_bytes(good.read_bytes() if data == "good" else data(good.read_bytes()))
        photos.append(_Photo(name=name, source=f"photos[{k}] ({name!r})", path=path))
    return photos


def test_every_unreadable_photo_is_named_in_one_answer(tmp_path):
    # 3 bad photos among 24 cost 3 uploads when only the first was named
    photos = _photos(tmp_path, {"r_0.png": "good", "r_1.png": lambda b: b[:300], "r_2.png": "good",
                                "r_3.png": lambda b: b"hello", "r_4.png": lambda b: b""})
    with pytest.raises(ApiError) as caught:
        _check_images(photos, Settings())
    error = caught.value
    assert error.status == 422 and error.code == "corrupt_image"
    assert error.message.startswith("3 of 5 photos cannot be used:")
    for part in ("photos[1] ('r_1.png'): image is truncated or corrupt",
                 "photos[3] ('r_3.png'): not an image OpenImageIO can read",
                 "photos[4] ('r_4.png'): empty file"):
        assert part in error.message
    assert "r_0.png" not in error.message and "r_2.png" not in error.message
    assert str(tmp_path) not in error.message


def test_one_bad_photo_keeps_its_own_code_and_message(tmp_path):
    photos = _photos(tmp_path, {"r_0.png": "good", "r_1.png": lambda b: b"hello"})
    with pytest.raises(ApiError) as caught:
        _check_images(photos, Settings())
    assert caught.value.code == "not_an_image"
    assert caught.value.message == "photos[1] ('r_1.png'): not an image OpenImageIO can read"


def test_many_bad_photos_are_counted_and_the_first_ten_named(tmp_path):
    photos = _photos(tmp_path, {f"r_{k}.png": lambda b: b"hello" for k in range(14)})
    with pytest.raises(ApiError) as caught:
        _check_images(photos, Settings())
    message = caught.value.message
    assert message.startswith("14 of 14 photos cannot be used:") and message.endswith(" ...")
    assert "('r_9.png')" in message and "('r_10.png')" not in message


def test_a_pixel_limit_above_the_pipelines_is_taken_as_the_pipelines(monkeypatch, caplog):
    """TREECORE_MAX_PIXELS above what the jobs can run (MAX_PHOTO_PIXELS) stopped the API and
    the workers with a ValidationError traceback; it is taken as the limit, with a warning."""
    from treecore.params import MAX_PHOTO_PIXELS

    monkeypatch.setenv("TREECORE_MAX_PIXELS", str(MAX_PHOTO_PIXELS + 1))
    with caplog.at_level("WARNING", logger="service"):
        assert Settings().max_pixels == MAX_PHOTO_PIXELS
    assert f"TREECORE_MAX_PIXELS={MAX_PHOTO_PIXELS + 1} is above the pipeline's limit" in caplog.text
    monkeypatch.setenv("TREECORE_MAX_PIXELS", "1000")
    assert Settings().max_pixels == 1000


def test_a_body_past_its_content_length_is_refused_as_it_arrives():
    """Whatever frames a body (a server that reads past its Content-Length), the upload's
    reader stops at the length the size checks passed, so no more is spooled."""
    import anyio

    from service.errors import ApiError
    from service.routers.jobs import _guarded_body

    messages = iter([{"type": "http.request", "body": b"x" * 60, "more_body": True}] * 3)

    async def receive():
        return next(messages)

    body = _guarded_body(receive, Settings(upload_idle_s=5.0), 100)
    assert anyio.run(body)["body"] == b"x" * 60          # 60 of 100
    with pytest.raises(ApiError) as raised:                # 120 of 100
        anyio.run(body)
    assert raised.value.status == 400 and "past its Content-Length of 100" in raised.value.message
    assert raised.value.headers == {"Connection": "close"}


def _paced_body(settings: Settings, chunk: int, every_s: float, chunks: int, server_s: float = 0.0):
    """What ``_guarded_body`` does with a client that sends ``chunk`` bytes every ``every_s``
    seconds, ``chunks`` times, read by a server that takes ``server_s`` seconds between two
    reads: ``(bytes it took, seconds, the ApiError or None)``."""
    import time

    import anyio

    from service.routers.jobs import _guarded_body

    async def receive():
        await anyio.sleep(every_s)
        return {"type": "http.request", "body": b"x" * chunk, "more_body": True}

    async def read():
        body, taken = _guarded_body(receive, settings, chunk * chunks), 0
        for _ in range(chunks):
            taken += len((await body())["body"])
            await anyio.sleep(server_s)
        return taken

    start = time.monotonic()
    try:
        return anyio.run(read), time.monotonic() - start, None
    except ApiError as exc:
        return None, time.monotonic() - start, exc


def test_an_upload_that_trickles_is_answered_408_once_under_its_rate():
    """A client that sent a byte a little more often than ``TREECORE_UPLOAD_IDLE_S`` held its
    connection for ever. Past the idle time, an upload's average since its start must stay
    at ``TREECORE_UPLOAD_MIN_BPS``: here 10 bytes every 0.1 s (100 B/s) against 400 B/s
    after 0.3 s, so the body is behind once 0.3 s have passed; and a client at 90 % of the
    rate is answered as soon (a head start of idle x rate bytes held it ten times longer)."""
    _, seconds, error = _paced_body(Settings(upload_idle_s=0.3, upload_min_bps=400), 10, 0.1, 100)
    assert error is not None and error.status == 408 and error.code == "upload_too_slow", error
    assert "TREECORE_UPLOAD_MIN_BPS" in error.message and error.headers == {"Connection": "close"}
    assert 0.25 < seconds < 0.6, seconds
    _, seconds, error = _paced_body(Settings(upload_idle_s=0.3, upload_min_bps=400), 36, 0.1, 100)
    assert error is not None and error.code == "upload_too_slow", error
    assert 0.25 < seconds < 0.7, seconds


def test_an_upload_at_its_rate_is_read_whole():
    """The same client at 1000 B/s, over the limit, is read to its end though it takes far
    longer than the idle time; with no rate limit (0) so is the trickle."""
    taken, seconds, error = _paced_body(Settings(upload_idle_s=0.3, upload_min_bps=400), 50, 0.05, 20)
    assert error is None and taken == 1000 and seconds > 0.9, (error, seconds)
    taken, _, error = _paced_body(Settings(upload_idle_s=0.3, upload_min_bps=0), 1, 0.05, 20)
    assert error is None and taken == 20, error


def test_a_server_slow_to_read_does_not_count_against_the_upload():
    """Only the time spent waiting for the client counts: a server busy between its reads
    (its disk, its threads) leaves a prompt client on time, here 10 bytes at once per read,
    0.1 s apart, against 400 B/s after 0.3 s."""
    taken, seconds, error = _paced_body(Settings(upload_idle_s=0.3, upload_min_bps=400), 10, 0.0, 10, 0.1)
    assert error is None and taken == 100 and seconds > 0.9, (error, seconds)


def test_an_upload_that_goes_silent_is_answered_stalled_not_slow():
    """Silence is named as such: ``upload_stalled`` after the idle time, while the body is
    still ahead of its rate."""
    _, seconds, error = _paced_body(Settings(upload_idle_s=0.3, upload_min_bps=1), 10, 0.5, 3)
    assert error is not None and error.code == "upload_stalled", error
    assert 0.25 < seconds < 0.45, seconds
