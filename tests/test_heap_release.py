"""A render's thread gives the C heap's free pages back when the render ends (``service.files
.release_heap``): glibc kept what a burst of previews freed, and the API's RSS stayed high."""
import ctypes
import sys
import threading
from pathlib import Path

import anyio
import pytest

from service import files


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_each_render_trims_the_heap_in_its_thread_after_it_ends_or_fails(monkeypatch):
    trims, makes = [], []
    monkeypatch.setattr(files, "release_heap", lambda: trims.append(threading.get_ident()) or True)

    def make():
        makes.append(threading.get_ident())

    def failing():
        makes.append(threading.get_ident())
        raise ValueError("bad bundle")

    async def main():
        await files.render_in_turn(make, 2)
        await files.render_in_turn(make, 2, key="a.png")
        with pytest.raises(ValueError):
            await files.render_in_turn(failing, 2, key="b.png")

    anyio.run(main)
    assert len(makes) == 3 and trims == makes  # once a render, in the render's own thread


@pytest.mark.skipif(not sys.platform.startswith("linux") or files._malloc_trim is None,
                    reason="glibc's malloc_trim")
def test_release_heap_gives_back_free_pages_that_a_live_block_pins_in_a_threads_arena():
    """200 MB of 64 KB blocks (under the mmap threshold: heap, the thread's arena), freed but
    for one block past them, which keeps the arena from shrinking at its top: free() keeps
    the pages, malloc_trim(0) gives them back."""
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    seen = {}

    def in_thread():
        blocks = [libc.malloc(64 << 10) for _ in range(3200)]
        for b in blocks:
            ctypes.memset(b, 1, 64 << 10)  # touched: resident
        seen["allocated"] = _rss_mb()
        pin = libc.malloc(64 << 10)
        for b in blocks:
            libc.free(b)
        seen["freed"] = _rss_mb()
        seen["trimmed"] = _rss_mb() if files.release_heap() else None
        libc.free(pin)

    t = threading.Thread(target=in_thread)
    t.start()
    t.join()
    # free() kept them: RSS as high as with the blocks in use (measured from there, not from
    # before they were taken: in a suite's process they may reuse pages glibc kept already)
    assert seen["allocated"] - seen["freed"] < 50, seen
    assert seen["freed"] - seen["trimmed"] > 150, seen
