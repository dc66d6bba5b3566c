"""Real calibrated silhouettes (openalea/phenomenal's plant_2, third-party): a view left out
of the reconstruction is predicted as well as the data's own visual hull predicts it."""
from __future__ import annotations

import cv2
import numpy as np

from treecore.opacity import reconstruct
from treecore.params import GridParams, ReconstructParams
from treecore.photoset import open_photoset, read_rgba
from treecore.render import render_volume

from .conftest import shared_data


def silhouette_iou(alpha: np.ndarray, ref: np.ndarray) -> float:
    """IoU of the alpha > 0.5 regions of two (h, w) alpha images."""
    return np.count_nonzero((alpha > 0.5) & (ref > 0.5)) / np.count_nonzero((alpha > 0.5) | (ref > 0.5))


def test_plant_2_held_out_side_view_at_level_4():
    """Bound: the data's validation (CONVERSION.md) gives its 128^3 visual hull a
    leave-one-out IoU of 0.585 mean / 0.532 worst on plant_2; a level-4 grid (81^3, 27 mm
    cells on this 2 m box) reaches the hull's worst case (measured: 0.579 on side_090,
    0.578 mean over the 13 views in benchmarks/bench_plants.py)."""
    photoset = open_photoset(shared_data("plants") / "plant_2")
    assert len(photoset) == 13 and photoset.kind == "transforms"
    held = next(k for k, v in enumerate(photoset.views) if v.camera.name == "side_090")
    rgba = [read_rgba(v) for v in photoset.views]
    keep = [k for k in range(len(photoset)) if k != held]
    rec = reconstruct([photoset.cameras[k] for k in keep], [rgba[k][1] for k in keep],
                      [rgba[k][0] for k in keep], ReconstructParams(grid=GridParams(level=4)))
    cam = photoset.cameras[held]
    w, h = cam.width // 2, cam.height // 2
    ref = cv2.resize(rgba[held][1], (w, h), interpolation=cv2.INTER_AREA)
    alpha = render_volume(rec.grid, rec.colour, cam.scaled(w, h), weighted=True)[..., 3]
    assert np.isfinite(alpha).all()
    iou = silhouette_iou(alpha, ref)
    assert iou >= 0.532, iou
    assert np.abs(alpha - ref).mean() < 0.04
    # the sub-cell hull of the 12 other silhouettes predicts the left-out one better still
    # (measured on side_090: IoU 0.574 -> 0.652, MAE 0.026 -> 0.018; leave-one-out over the 13
    # views: 0.578 -> 0.640 mean)
    hulled = render_volume(rec.grid, rec.colour, cam.scaled(w, h), weighted=True, hull=rec.hull)[..., 3]
    iou_hull = silhouette_iou(hulled, ref)
    assert iou_hull > iou and np.abs(hulled - ref).mean() < np.abs(alpha - ref).mean(), (iou_hull, iou)
