"""A serial numba kernel run over an index range in threads: prange's parallelism, without
its compile cost.

numba's parallel passes made a kernel's cold compile up to twice as long (README, Benchmarks,
Performance). A kernel whose loop was ``for k in prange(n)`` instead takes ``lo, hi`` as its
last two arguments, loops ``for k in range(lo, hi)``, releases the GIL (``nogil=True``), and
is called through ``over_range``, which gives each thread one contiguous part of the range,
as prange's static schedule did. Each index must write its own outputs, so the result does
not depend on the number of threads.

The calling thread runs the first part; the others go to a pool kept for the process (a
fresh pool cost 0.2 ms a call, this one 0.02 ms; a forked child makes its own).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor, wait
from typing import Callable, Optional

import numba

_lock = threading.Lock()
_pool: Optional[tuple[int, int, ThreadPoolExecutor]] = None  # (pid, workers, executor)


def _executor(workers: int) -> ThreadPoolExecutor:
    """This process's pool, with at least ``workers`` threads."""
    global _pool
    with _lock:
        if _pool is None or _pool[0] != os.getpid() or _pool[1] < workers:
            if _pool is not None and _pool[0] == os.getpid():
                _pool[2].shutdown(wait=False)
            _pool = (os.getpid(), workers, ThreadPoolExecutor(workers, thread_name_prefix="treecore-kernel"))
        return _pool[2]


def over_range(kernel: Callable, n: int, *args, threads: Optional[int] = None) -> None:
    """Call ``kernel(*args, lo, hi)`` over contiguous parts [lo, hi) of range(n), one per thread.

    threads : how many (default ``numba.get_num_threads()``, as prange); at most n; with one
    (or n <= 1) the kernel runs in the calling thread alone.
    """
    k = max(1, min(n, numba.get_num_threads() if threads is None else threads))
    bounds = [i * n // k for i in range(k + 1)]
    others = [_executor(k - 1).submit(kernel, *args, bounds[i], bounds[i + 1]) for i in range(1, k)]
    try:
        kernel(*args, bounds[0], bounds[1])
    finally:  # the other parts finish before the caller goes on (or raises)
        wait(others)
    for part in others:
        part.result()  # raises a part's error
