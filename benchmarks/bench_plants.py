"""Reconstruction of real plants from calibrated silhouettes (openalea/phenomenal, third-party).

    cd benchmarks && OPENBLAS_NUM_THREADS=1 python bench_plants.py [--levels 4 5] [--plants plant_1 plant_2]

``../shared/data/plants`` holds two maize-like plants, each seen by 12 turntable side views
and one top view (binary silhouettes, 2048x2448 px, mm), and phenomenal's own space-carving
voxels. For each plant and grid level this prints:

* leave-one-view-out: the grid reconstructed from the other 12 views with the default
  ReconstructParams, volume-rendered into the held-out view (at most 1024 px across, the
  silhouette resampled with area averaging): IoU of alpha > 0.5 and alpha MAE, mean and
  worst over the 13 views, and the reconstruction time; for the uniform cells of the §5
  grid, and for the defaults' model (the cells' sub-cell hull and density fit, ``fit``
  columns). For context, the data's own
  validation reports the leave-one-out IoU of a 128^3 visual hull carved from the same
  transforms (CONVERSION.md): plant_1 0.566 mean / 0.528 min, plant_2 0.585 / 0.532.
* all 13 views against phenomenal's 2 mm voxels (a peer, not ground truth): the fraction
  of its voxels that fall in our non-empty cells (recall) and of our cells that hold one
  of its voxels (precision).

The data's caveats (CONVERSION.md): plant_1's top view fits its side views best when
turned +4.5 degrees about +Z, so its worst held-out view is that one; the silhouettes of
different views are not perfectly consistent (leaf tips), and phenomenal's voxels are a
conservative carving that lets a voxel miss one view.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from common import SHARED_DATA

from treecore.errors import InputError
from treecore.opacity import reconstruct
from treecore.params import GridParams, ReconstructParams
from treecore.photoset import open_photoset, read_rgba
from treecore.render import render_volume

PLANTS = SHARED_DATA / "plants"
HULL_LOO_IOU = {"plant_1": (0.566, 0.528), "plant_2": (0.585, 0.532)}
"""(mean, min) leave-one-out IoU of the data's 128^3 visual hull (CONVERSION.md, validation)."""


def load_plant(folder: Path):
    """(cameras, alphas, colours) of a plant's 13 views."""
    photoset = open_photoset(folder)
    rgba = [read_rgba(v) for v in photoset.views]
    return photoset.cameras, [a for _, a in rgba], [c for c, _ in rgba]


def heldout_scores(grid, colour, camera, alpha, max_px: int = 1024, *, hull=None,
                   subcell=None) -> tuple[float, float]:
    """(IoU of alpha > 0.5, alpha MAE) of the volume render against a silhouette (``hull``,
    ``subcell``: as render_volume's; None for uniform cells)."""
    scale = min(1.0, max_px / max(camera.width, camera.height))
    w, h = round(camera.width * scale), round(camera.height * scale)
    ref = cv2.resize(alpha, (w, h), interpolation=cv2.INTER_AREA)
    img = render_volume(grid, colour, camera.scaled(w, h), weighted=True, hull=hull, subcell=subcell)[..., 3]
    inter = np.count_nonzero((img > 0.5) & (ref > 0.5))
    union = np.count_nonzero((img > 0.5) | (ref > 0.5))
    return inter / max(union, 1), float(np.abs(img - ref).mean())


def against_reference(grid, centres: np.ndarray) -> tuple[float, float]:
    """(recall, precision) of the grid's non-empty cells against reference voxel centres."""
    n = grid.n
    idx = np.floor((centres - grid.box_min) / grid.cell_size).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < n), axis=1)
    ref_cells = np.unique((idx[inside] * [n * n, n, 1]).sum(axis=1))
    ours = (grid.coords.astype(np.int64) * [n * n, n, 1]).sum(axis=1)
    recall = np.isin((idx * [n * n, n, 1]).sum(axis=1), ours) & inside
    return float(recall.mean()), float(np.isin(ours, ref_cells).mean())


def run(plant: str, level: int) -> dict:
    cams, alphas, colours = load_plant(PLANTS / plant)
    params = ReconstructParams(grid=GridParams(level=level))
    ious, maes, times, fit_ious, fit_maes = [], [], [], [], []
    for h in range(len(cams)):
        keep = [k for k in range(len(cams)) if k != h]
        t0 = time.perf_counter()
        rec = reconstruct([cams[k] for k in keep], [alphas[k] for k in keep], [colours[k] for k in keep],
                          params)
        times.append(time.perf_counter() - t0)
        iou, mae = heldout_scores(rec.grid, rec.colour, cams[h], alphas[h])
        ious.append(iou)
        maes.append(mae)
        iou, mae = heldout_scores(rec.grid, rec.colour, cams[h], alphas[h], hull=rec.hull,
                                  subcell=rec.subcell)
        fit_ious.append(iou)
        fit_maes.append(mae)
    full = reconstruct(cams, alphas, colours, params)
    with np.load(PLANTS / plant / "reference_voxels.npz") as f:
        recall, precision = against_reference(full.grid, f["centres_2mm"])
    return {"plant": plant, "level": level, "views": len(cams),
            "cells": len(full.grid), "cell_mm": full.grid.cell_size,
            "loo_iou_mean": statistics.mean(ious), "loo_iou_min": min(ious),
            "loo_mae_mean": statistics.mean(maes), "loo_mae_max": max(maes),
            "fit_loo_iou_mean": statistics.mean(fit_ious), "fit_loo_iou_min": min(fit_ious),
            "fit_loo_mae_mean": statistics.mean(fit_maes), "fit_loo_mae_max": max(fit_maes),
            "reconstruct_s_median": statistics.median(times),
            "recall_vs_phenomenal": recall, "precision_vs_phenomenal": precision}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", type=int, nargs="+", default=[4, 5])
    ap.add_argument("--plants", nargs="+", default=["plant_1", "plant_2"])
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    if not PLANTS.is_dir():
        raise SystemExit(f"{PLANTS}: the third-party plants are absent (they live beside the checkout)")
    reconstruct(*load_plant(PLANTS / args.plants[0]), ReconstructParams(grid=GridParams(level=2)))  # JIT
    rows = []
    print(f"{'plant':<9}{'L':>2}{'views':>6}{'cells':>7}{'cell mm':>8}{'LOO IoU':>9}{'(min)':>7}"
          f"{'hull IoU':>9}{'LOO MAE':>9}{'(max)':>7}{'fit IoU':>8}{'(min)':>7}{'fit MAE':>8}{'(max)':>7}"
          f"{'rec s':>7}{'recall':>8}{'prec.':>7}")
    for plant in args.plants:
        for level in args.levels:
            try:
                r = run(plant, level)
            except InputError as exc:
                print(f"{plant}: {exc}")
                continue
            rows.append(r)
            hull = HULL_LOO_IOU.get(plant, (float("nan"),) * 2)
            print(f"{plant:<9}{level:>2}{r['views']:>6}{r['cells']:>7}{r['cell_mm']:>8.1f}"
                  f"{r['loo_iou_mean']:>9.3f}{r['loo_iou_min']:>7.3f}{hull[0]:>9.3f}"
                  f"{r['loo_mae_mean']:>9.4f}{r['loo_mae_max']:>7.3f}{r['fit_loo_iou_mean']:>8.3f}"
                  f"{r['fit_loo_iou_min']:>7.3f}{r['fit_loo_mae_mean']:>8.4f}{r['fit_loo_mae_max']:>7.3f}"
                  f"{r['reconstruct_s_median']:>7.2f}"
                  f"{r['recall_vs_phenomenal']:>8.3f}{r['precision_vs_phenomenal']:>7.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
