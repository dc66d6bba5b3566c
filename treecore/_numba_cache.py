"""numba's on-disk cache, made stale by a change to any treecore module, not only the kernel's own.

numba keys a cached kernel on its own source file alone, yet compiles into it the functions
it calls from other modules (``_walk`` of ``traversal/_kernels.py`` into the volume render's
and the sub-cell fit's kernels). After an edit or an upgrade that changed only the callee,
the callers' cache still held the old code: silently wrong results (measured: a fix to
``_walk`` left ``render_volume`` on the old walk until its cache was cleared). Here the
stamp of every kernel defined in treecore also holds a digest of every treecore module
(``warmup.source_stamp``), so any change compiles treecore's kernels again, once.

This replaces numba's cache locators with subclasses (numba.core.caching.CacheImpl's
``_locator_classes``, a private list, checked at import: if numba changes it, nothing is
replaced and a warning says so).
"""
from __future__ import annotations

import functools
import logging
from pathlib import Path

log = logging.getLogger(__name__)

PACKAGE = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=1)
def package_digest() -> str:
    """The digest of every treecore module, Python, numba and machine (once a process)."""
    from .warmup import source_stamp

    return source_stamp(PACKAGE)


def _in_package(py_file: str) -> bool:
    try:
        return Path(py_file).resolve().is_relative_to(PACKAGE)
    except (OSError, ValueError):
        return False


def _package_stamped(locator: type) -> type:
    """``locator`` whose source stamp also holds ``package_digest`` for treecore's files."""

    class PackageStamped(locator):
        def get_source_stamp(self):
            stamp = super().get_source_stamp()
            if not _in_package(self._py_file):
                return stamp
            try:
                return stamp, package_digest()
            except Exception as exc:  # noqa: BLE001 (a cache key must never stop an import)
                log.warning("treecore's cache digest failed (%s): numba's own stamp is used", exc)
                return stamp

    PackageStamped.__name__ = PackageStamped.__qualname__ = f"PackageStamped{locator.__name__}"
    return PackageStamped


def install() -> bool:
    """Put the package-stamped locators in numba's list (idempotent); False when numba's
    caching module is not as expected (then its own per-file stamps stay)."""
    try:
        from numba.core import caching

        classes = caching.CacheImpl._locator_classes
        wanted = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator,
                  caching.UserWideCacheLocator)
    except (ImportError, AttributeError) as exc:
        log.warning("numba's cache locators not found (%s): a change to one treecore module "
                    "may leave other modules' cached kernels stale; clear the cache after "
                    "upgrading", exc)
        return False
    for k, cls in enumerate(classes):
        if cls in wanted:
            classes[k] = _package_stamped(cls)
    return True
