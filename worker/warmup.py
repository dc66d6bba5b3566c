"""Compile the numba kernels beside a starting worker (``treecore.warmup``).

On a fresh machine (or container without a warmed cache) numba compiles each kernel when a
job first needs it, ~40 s in all, which the job would show as a long first stage. When the
worker is ready, a second process compiles them all and caches them on disk; jobs that
arrive meanwhile compile what they need themselves (numba writes its cache atomically).
Off with ``TREECORE_WARM_KERNELS_ON_START=0``.
"""
from __future__ import annotations

import logging
import threading
import time

from celery import signals

from treecore.warmup import start_background_warmup

from .settings import get_settings

log = logging.getLogger(__name__)


def _reap(proc, started: float) -> None:
    code = proc.wait()
    log.info("kernel warm-up finished in %.1f s (exit %d)", time.monotonic() - started, code)


@signals.worker_ready.connect
def _warm_up(**_kwargs) -> None:
    if not get_settings().warm_kernels_on_start:
        return
    proc = start_background_warmup(all_kernels=True)
    if proc is None:
        return
    log.info("kernel warm-up started (pid %d)", proc.pid)
    threading.Thread(target=_reap, args=(proc, time.monotonic()), name="treecore-warmup",
                     daemon=True).start()
