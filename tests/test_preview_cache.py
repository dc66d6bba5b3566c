"""The API's caches (previews, GLB variants) keep the newest files of a job, a bounded number."""
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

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
