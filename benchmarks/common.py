"""Shared pieces of the benchmarks: synthetic photo sets (cached), held-out evaluation."""
from __future__ import annotations

import os
import statistics
import time
from pathlib import Path

import numpy as np

CACHE = Path(os.environ.get("TREECORE_BENCH_CACHE", Path(__file__).resolve().parents[1] / "out" / "bench-cache"))
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def synthetic_set(style="sparse", seed=0, size=512, n_train=24, n_test=6) -> Path:
    """The synthetic tree photo set, rendered once and cached under out/bench-cache."""
    from treecore.synthetic import write_photoset

    path = CACHE / f"{style}-s{seed}-{size}px-{n_train}x{n_test}"
    if not (path / "transforms_train.json").is_file():
        write_photoset(path, style=style, seed=seed, n_train=n_train, n_test=n_test, width=size,
                       height=size)
    return path


def load_set(path: Path, split="train"):
    """(cameras, alphas, colours, views) of a nerf_synthetic split."""
    from treecore.photoset import load_transforms, read_rgba

    ps = load_transforms(path / f"transforms_{split}.json")
    rgba = [read_rgba(v) for v in ps.views]
    return ps.cameras, [a for _, a in rgba], [c for c, _ in rgba], ps.views


def heldout_volume_error(grid, colour, cameras, alphas, colours, *, weighted=False, t_floor=1e-3,
                         hull=None, subcell=None, renders=None):
    """Mean alpha MAE and RGB PSNR over white of volume renders against held-out photos
    (``hull``: the cells' sub-cell hull bits, or None for uniform cells; ``subcell``: their
    density factors, or None for an even spread; ``renders``: a list to append each view's
    render to, for a caller that looks at them further)."""
    from treecore.render import render_volume

    imgs = [render_volume(grid, colour, cam, weighted=weighted, t_floor=t_floor, hull=hull,
                          subcell=subcell) for cam in cameras]
    if renders is not None:
        renders.extend(imgs)
    psnr, mae = mean_errors(imgs, alphas, colours)
    return mae, psnr


def mean_errors(imgs, alphas, colours) -> tuple[float, float]:
    """(mean RGB PSNR over white, mean alpha MAE) of renders (h, w, 4) against their photos
    (alpha (h, w), straight colour (h, w, 3))."""
    from treecore.metrics import alpha_mae, psnr_over_white

    psnrs, maes = [], []
    for img, a, c in zip(imgs, alphas, colours):
        ref = np.concatenate([c, a[:, :, None]], axis=2)
        psnrs.append(psnr_over_white(img, ref))
        maes.append(alpha_mae(img, ref))
    return float(np.mean(psnrs)), float(np.mean(maes))


def timed(fn, repeats=3):
    """(median seconds, last result) of ``repeats`` calls."""
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result
