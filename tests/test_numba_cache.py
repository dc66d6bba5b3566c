"""numba's cache of treecore's kernels goes stale with any treecore module, not only the kernel's."""
import numba
import numpy as np

from treecore import _numba_cache
from treecore.render import _volume_kernels
from treecore.warmup import source_stamp


def _locator(dispatcher):
    return dispatcher._cache._impl.locator


def test_a_kernels_cache_stamp_holds_the_digest_of_every_treecore_module():
    # _volume_kernels compiles traversal's _walk into its kernels: a change to traversal must
    # make them stale too (it once left render_volume on the old walk)
    kernels = [getattr(_volume_kernels, n) for n in dir(_volume_kernels)
               if isinstance(getattr(_volume_kernels, n), numba.core.registry.CPUDispatcher)
               and getattr(_volume_kernels, n)._cache is not None
               and hasattr(getattr(_volume_kernels, n)._cache, "_impl")]
    assert kernels
    for kernel in kernels:
        stamp = _locator(kernel).get_source_stamp()
        assert isinstance(stamp, tuple) and stamp[1] == _numba_cache.package_digest()
    assert _numba_cache.install()  # idempotent: the locators stay the package-stamped ones
    assert _locator(kernels[-1]).get_source_stamp() == stamp


def test_kernels_outside_treecore_keep_numbas_own_stamp(tmp_path):
    source = tmp_path / "elsewhere.py"
    source.write_text("import numba\n@numba.njit(cache=True)\ndef f(x):\n    return x + 1\n")
    import importlib.util

    spec = importlib.util.spec_from_file_location("elsewhere", source)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.f(np.int64(1)) == 2
    assert not isinstance(_locator(module.f).get_source_stamp(), tuple)


def test_the_digest_changes_with_any_module(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    before = source_stamp(tmp_path)
    assert source_stamp(tmp_path) == before
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")  # another module than the kernel's
    assert source_stamp(tmp_path) != before


def test_an_editors_dangling_lock_file_does_not_break_the_digest(tmp_path):
    # Emacs leaves .#cli.py, a symbolic link to nowhere, beside a file being edited: the
    # digest stat()ed it, and every kernel module failed to import
    (tmp_path / "cli.py").write_text("x = 1\n")
    before = source_stamp(tmp_path)
    (tmp_path / ".#cli.py").symlink_to("user@host.1234:1700000000")
    (tmp_path / "gone.py").symlink_to(tmp_path / "nowhere.py")
    assert source_stamp(tmp_path) == before
