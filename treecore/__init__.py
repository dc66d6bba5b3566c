"""treecore: trees from photographs to billboard bundles (Reche, Martin & Drettakis 2004)."""
from . import _numba_cache

_numba_cache.install()  # before any kernel is defined: numba picks a kernel's cache locator then
