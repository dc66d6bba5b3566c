"""Compile (and cache) the numba kernels ahead of the work that needs them.

numba compiles a kernel on its first call (or at import, for kernels with explicit
signatures) and caches the machine code on disk (``cache=True``), so only the first run on
a machine pays: about 40 s here for the whole pipeline. ``warm_late_kernels`` runs the
kernels of the later stages (textures, packing, compositor, volume render, levels of
detail) once on a tiny made-up scene, so that a second process can compile them while the
first stages of a job run (``treecore demo`` and ``treecore run`` do this, through
``late_kernels_warming``); ``warm_all_kernels`` adds the early stages' (matting,
reconstruction, the synthetic tree), for an image build that compiles everything ahead of
the first job (``python -m treecore.warmup --all``).

A warm-up that finishes leaves a stamp beside numba's cache: a digest of every module's
path, mtime and size, the Python, numba and machine (``source_stamp``). While it matches,
no second process starts, for it would only load the cache again (1.2 s of CPU a run).
"""
from __future__ import annotations

import hashlib
import logging
import os
import platform
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .paths import atomic_file, nearest_existing

log = logging.getLogger(__name__)

PACKAGE = Path(__file__).resolve().parent
STAMP_NAME = "treecore-warmup.stamp"


def _tiny_scene(size: int = 48, n_views: int = 4):
    """A level-2 grid of random opacity and ``n_views`` random RGBA views around it."""
    from .camera import look_at
    from .grid import Grid

    rng = np.random.default_rng(0)
    grid = Grid.root(np.zeros(3), 1.0).subdivide().subdivide()
    grid.t = rng.uniform(0.2, 1.0, len(grid)).astype(np.float32)
    grid.t[::4] = 1.0
    grid = grid.compact()
    cams = []
    for k in range(n_views):
        a = 2 * np.pi * k / n_views
        eye = [0.5 + 2.5 * np.cos(a), 0.5 + 2.5 * np.sin(a), 0.8]
        cams.append(look_at(f"v{k}", eye, [0.5, 0.5, 0.5], [0, 0, 1], width=size, height=size,
                            fov_x_rad=0.7))
    colours = [rng.uniform(0, 1, (size, size, 3)).astype(np.float32) for _ in cams]
    alphas = [rng.uniform(0, 1, (size, size)).astype(np.float32) for _ in cams]
    return grid, cams, colours, alphas


def warm_late_kernels(scene=None) -> float:
    """Run every kernel of the textures, pack and render stages once; returns seconds taken.

    Modules are imported (eager kernels compile at import) and run in the order a job needs
    them: textures, packing, compositor, levels of detail, volume render. ``scene``: a
    ``_tiny_scene()`` already made (None makes one).
    """
    start = time.perf_counter()
    grid, cams, colours, alphas = _tiny_scene() if scene is None else scene
    from .billboard import generate_textures, texture_options
    from .params import TextureParams

    from .hull import UNITS, hull_bits

    bits = hull_bits(grid, cams, alphas)
    for params in (TextureParams(), TextureParams(mode="naive")):
        tex = generate_textures(grid, cams, colours, alphas, params, parallel=False, hull=bits,
                                **texture_options(params))
    from .packing import pack, unpack

    packed = pack(tex)
    unpack(packed)
    from .render.billboards import render_billboards

    for source in (packed, tex):
        render_billboards(grid.centres(), grid.cell_size, source, cams, cams[0])
    from .lod import build_lod

    build_lod(grid, packed, cams)
    from .render.volume import render_volume

    colour = np.full((len(grid), 3), 0.5, np.float32)
    for weighted in (False, True):
        for hull in (None, bits):
            render_volume(grid, colour, cams[1], weighted=weighted, hull=hull)
        render_volume(grid, colour, cams[1], weighted=weighted, hull=bits,
                      subcell=np.ones((len(grid), UNITS ** 3), np.float32))
    seconds = time.perf_counter() - start
    log.info("late-stage kernels compiled / loaded in %.1f s", seconds)
    return seconds


def warm_all_kernels() -> float:
    """The early stages' kernels (synthetic tree, matting, reconstruction), then the late
    ones; returns seconds taken."""
    start = time.perf_counter()
    from .matting import matte_image
    from .opacity import reconstruct
    from .params import GridParams, ReconstructParams
    from .synthetic.api import make_tree, render_views, ring_cameras

    tree = make_tree("sparse", seed=0)
    train, _ = ring_cameras(tree, n_train=6, n_test=0, width=64, height=64)
    rgba = np.asarray(render_views(tree, train[:1], samples=1)[0], np.float32)
    sky = np.array([0.55, 0.7, 0.9], np.float32)
    matte_image(rgba[:, :, :3] * rgba[:, :, 3:] + sky * (1.0 - rgba[:, :, 3:]))  # a photo over sky
    scene = _tiny_scene()
    _, cams, colours, alphas = scene
    reconstruct(cams, alphas, colours, ReconstructParams(grid=GridParams(level=2)))
    warm_late_kernels(scene)
    seconds = time.perf_counter() - start
    log.info("all kernels compiled / loaded in %.1f s", seconds)
    return seconds


def source_stamp(root: Path = PACKAGE) -> str:
    """What numba's cache depends on: every module's path, mtime and size under ``root``
    (numba invalidates a module's kernels when its source changes), the Python, numba and
    machine. A hex digest."""
    import numba

    h = hashlib.blake2b(digest_size=16)
    h.update(f"{sys.version}|{numba.__version__}|{platform.machine()}".encode())
    for path in sorted(root.rglob("*.py")):
        if path.name.startswith("."):  # an editor's lock or backup, not a module (may dangle)
            continue
        try:
            st = path.stat()
        except OSError:  # gone meanwhile, or a dangling link: not code numba compiles
            continue
        h.update(f"|{path.relative_to(root)}:{st.st_mtime_ns}:{st.st_size}".encode())
    return h.hexdigest()


def _writable(folder: Path) -> bool:
    """Whether ``folder`` can be written to, or made where it does not exist yet."""
    existing = nearest_existing(folder)
    return existing is not None and existing.is_dir() and os.access(existing, os.W_OK)


def stamp_path() -> Path | None:
    """Where a finished warm-up leaves its stamp: NUMBA_CACHE_DIR when set, else the package's
    __pycache__ (where numba caches in-tree), else ~/.cache/treecore (an install that cannot
    be written to, where numba caches in the user's folder); None when none is writable."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    folders = [Path(base)] if base else [PACKAGE / "__pycache__", Path.home() / ".cache" / "treecore"]
    return next((f / STAMP_NAME for f in folders if _writable(f)), None)


def late_kernels_cached() -> bool:
    """True when a warm-up of this very code finished here (its stamp matches), or when no
    stamp can be written (then a warm-up could never say so, and none is started)."""
    path = stamp_path()
    if path is None:
        return True
    try:
        return path.read_text().strip() == source_stamp()
    except OSError:
        return False


def write_stamp() -> None:
    """Record that the kernels of this code are compiled and cached (best effort)."""
    path = stamp_path()
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp:
            tmp.write_text(source_stamp() + "\n")
    except OSError as exc:
        log.info("no warm-up stamp written: %s", exc)


@contextmanager
def late_kernels_warming(wait_s: float = 30.0):
    """Run the body while a second process compiles the late-stage kernels, unless they are
    cached already (``late_kernels_cached``). After the body, the warm-up may finish within
    ``wait_s`` s (at once when the body failed), then it is stopped."""
    proc = None if late_kernels_cached() else start_background_warmup()
    done = False
    try:
        yield proc
        done = True
    finally:  # a failed run stops the warm-up at once rather than wait for it
        stop_background_warmup(proc, timeout=wait_s if done else 0.0)


def start_background_warmup(all_kernels: bool = False) -> subprocess.Popen | None:
    """Compile the late-stage kernels (or all) in a second process; None when it cannot start."""
    args = [sys.executable, "-m", "treecore.warmup"] + (["--all"] if all_kernels else [])
    try:
        return subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    except OSError as exc:
        log.info("no background kernel warm-up: %s", exc)
        return None


def stop_background_warmup(proc: subprocess.Popen | None, timeout: float = 1.0) -> None:
    """Let the warm-up process finish within ``timeout`` s, else stop it (numba writes its
    cache files atomically, so a stopped warm-up leaves nothing half-written)."""
    if proc is None:
        return
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main(argv: list[str] | None = None) -> None:
    """``python -m treecore.warmup [--all]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m treecore.warmup",
                                     description="Compile and cache treecore's numba kernels.")
    parser.add_argument("--all", action="store_true",
                        help="every kernel (default: the later stages' only)")
    if parser.parse_args(argv).all:
        print(f"treecore: all kernels compiled and cached in {warm_all_kernels():.1f} s")
    else:
        print(f"treecore: late-stage kernels compiled and cached in {warm_late_kernels():.1f} s")
    write_stamp()


if __name__ == "__main__":
    main()
