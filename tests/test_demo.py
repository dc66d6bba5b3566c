"""``treecore demo`` end to end at a small size, and the kernel warm-up it runs beside it."""
from __future__ import annotations

import re
import subprocess
import sys

from treecore.demo import run_demo
from treecore.imageio import read_image
from treecore import warmup
from treecore.warmup import start_background_warmup, stop_background_warmup


def test_demo_writes_its_pictures_and_a_summary_with_finite_errors(tmp_path):
    summary = run_demo(tmp_path, size=64, level=3, n_train=8, n_test=2)
    assert (tmp_path / "summary.txt").read_text().strip() == summary.strip()
    side = read_image(tmp_path / "side_by_side.png")
    assert side.shape[0] == 2 * 64 and side.shape[1] == 4 * 64     # photo | 3 renders, 2 views
    for mode in ("billboards", "naive", "volume", "billboards-alone"):
        assert len(list((tmp_path / "renders" / mode).glob("*.png"))) == 2
    errors = re.findall(r"PSNR over white ([\d.]+) dB, alpha MAE ([\d.]+)", summary)
    assert len(errors) == 4
    for psnr, mae in errors:
        assert 5.0 < float(psnr) < 60.0 and 0.0 <= float(mae) < 0.5
    assert (tmp_path / "bundle" / "manifest.json").is_file()


def test_background_warmup_finishes_and_is_reaped():
    proc = start_background_warmup()
    assert proc is not None
    stop_background_warmup(proc, timeout=300.0)
    assert proc.returncode == 0
    assert warmup.late_kernels_cached()  # its stamp: the next run starts no warm-up


def test_the_stamp_follows_the_sources(tmp_path, monkeypatch):
    """A stamp matches only the code it was written for: a changed module, or none written,
    means the kernels must be compiled again (a warm-up starts)."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    first = warmup.source_stamp(pkg)
    assert warmup.source_stamp(pkg) == first
    (pkg / "sub" / "b.py").write_text("y = 22\n")
    assert warmup.source_stamp(pkg) != first

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    assert warmup.stamp_path().parent == tmp_path / "cache"
    assert not warmup.late_kernels_cached()
    warmup.write_stamp()
    assert warmup.late_kernels_cached()
    warmup.stamp_path().write_text("an older version's stamp\n")
    assert not warmup.late_kernels_cached()


def test_the_stamp_goes_where_it_can_be_written(tmp_path, monkeypatch):
    """An install that cannot be written to keeps its stamp in the user's cache folder; with
    nowhere to write one, no warm-up starts (it could never record that it finished)."""
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setattr(warmup, "PACKAGE", blocked / "treecore")  # under a file: not writable
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert warmup.stamp_path() == tmp_path / "home" / ".cache" / "treecore" / warmup.STAMP_NAME
    monkeypatch.setenv("HOME", str(blocked / "home"))
    assert warmup.stamp_path() is None and warmup.late_kernels_cached()



def test_warmup_of_every_kernel_runs_as_a_script():
    out = subprocess.run([sys.executable, "-m", "treecore.warmup", "--all"], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert "all kernels compiled and cached" in out.stdout
