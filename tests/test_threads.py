"""treecore._threads.over_range: every index done once, in contiguous parts, errors raised."""
from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from treecore._threads import over_range


@nb.njit("void(i8[::1], i8[::1], i8, i8)", cache=True, nogil=True)
def _mark(done, part_start, lo, hi):
    for k in range(lo, hi):
        done[k] += 1
        part_start[k] = lo


@nb.njit("void(i8[::1], i8, i8)", cache=True, nogil=True)
def _fails_past_half(a, lo, hi):
    if hi > a.shape[0] // 2 + 1:
        raise ValueError("index past half")
    for k in range(lo, hi):
        a[k] = 1


@pytest.mark.parametrize("n", [0, 1, 2, 7, 1000])
@pytest.mark.parametrize("threads", [None, 1, 2, 3, 16])
def test_every_index_once_in_contiguous_parts(n, threads):
    done = np.zeros(n, np.int64)
    start = np.full(n, -1, np.int64)
    over_range(_mark, n, done, start, threads=threads)
    assert (done == 1).all()
    parts = np.unique(start)
    k = max(1, min(n, threads or nb.get_num_threads()))
    assert len(parts) == (k if n else 0)
    # each part is a run of consecutive indices: its start changes only where a part begins
    assert np.array_equal(np.flatnonzero(np.diff(start)) + 1, parts[1:])


@pytest.mark.parametrize("threads", [1, 2])
def test_an_error_in_any_part_is_raised_after_every_part_ended(threads):
    a = np.zeros(10, np.int64)
    with pytest.raises(ValueError, match="past half"):
        over_range(_fails_past_half, 10, a, threads=threads)
    if threads == 2:  # the first part (the calling thread's) ran to its end
        assert a[:5].all() and not a[5:].any()
