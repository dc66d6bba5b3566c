"""Held-out error against the number of photos: how many a capture needs (synthetic tree).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_views.py [--views 12 18 24 36 48] [--json OUT]

For each photo count, the sparse synthetic tree's photo set at 512 px (``ring_cameras``: a
sixth of the photos at 45 degrees of elevation, the rest on a ring at 15 degrees; the 6
held-out views on the ring, midway between two ring photos, so they are the hardest views of
that capture) goes through the default pipeline at level 4: reconstruction, §6 textures,
packing. Printed per count: the ring's spacing, the held-out views' mean angle to their
nearest photo (seen from the tree centre), the times, and the held-out RGB PSNR over white
and alpha MAE of the billboards alone, of the volume render and of the compositor's default,
the billboards' coverage guided by the volume (``treecore.render.guide``). One run per count: the figures
are errors, and the times are only a guide.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from common import heldout_volume_error, load_set, mean_errors, synthetic_set

from treecore.billboard import generate_textures, texture_options
from treecore.opacity import reconstruct
from treecore.packing import pack
from treecore.params import GridParams, ReconstructParams, TextureParams
from treecore.render import guided, render_billboards


def nearest_angles(train, test, centre: np.ndarray) -> np.ndarray:
    """(len(test),) degrees from each held-out camera to its nearest training camera, as
    directions from ``centre`` (3,)."""
    def units(cams):
        d = np.array([c.centre for c in cams], np.float64) - centre
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    cos = np.clip(units(test) @ units(train).T, -1.0, 1.0)
    return np.degrees(np.arccos(cos.max(axis=1)))


def point(n_train: int, level: int) -> dict:
    """The figures of one photo count (module docstring)."""
    data = synthetic_set("sparse", size=512, n_train=n_train, n_test=6)
    cams, alphas, colours, _ = load_set(data, "train")
    test_cams, test_alphas, test_colours, _ = load_set(data, "test")
    t0 = time.perf_counter()
    rec = reconstruct(cams, alphas, colours, ReconstructParams(grid=GridParams(level=level)))
    t_rec = time.perf_counter() - t0
    params = TextureParams()
    t0 = time.perf_counter()
    tex = generate_textures(rec.grid, cams, colours, alphas, params, hull=rec.hull,
                            subcell=rec.subcell, **texture_options(params))
    t_tex = time.perf_counter() - t0
    packed = pack(tex)
    centres = rec.grid.centres()
    imgs = [render_billboards(centres, rec.grid.cell_size, packed, cams, cam) for cam in test_cams]
    psnr, mae = mean_errors(imgs, test_alphas, test_colours)
    volume = {"weighted": ReconstructParams().update == "weighted", "hull": rec.hull, "subcell": rec.subcell}
    both = [guided(img, cam, cams, rec.grid, rec.colour, **volume) for img, cam in zip(imgs, test_cams)]
    guided_psnr, guided_mae = mean_errors(both, test_alphas, test_colours)
    vol_mae, vol_psnr = heldout_volume_error(rec.grid, rec.colour, test_cams, test_alphas, test_colours,
                                             **volume)
    n_ring = n_train - n_train // 6
    return {"views": n_train, "ring_step_deg": 360.0 / n_ring,
            "nearest_deg": float(nearest_angles(cams, test_cams, centres.mean(axis=0)).mean()),
            "cells": len(rec.grid), "reconstruct_s": t_rec, "textures_s": t_tex,
            "test_psnr": psnr, "test_alpha_mae": mae,
            "guided_psnr": guided_psnr, "guided_alpha_mae": guided_mae,
            "volume_psnr": vol_psnr, "volume_alpha_mae": vol_mae}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[12, 18, 24, 36, 48])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    point(6, 2)  # JIT warm-up
    print("views  ring step  nearest  cells  reconstruct s  textures s  billboards dB / MAE"
          "  volume dB / MAE  guided dB / MAE (the compositor's default)")
    rows = []
    for n in args.views:
        r = point(n, args.level)
        rows.append(r)
        print(f"{r['views']:5d}  {r['ring_step_deg']:8.1f}°  {r['nearest_deg']:6.1f}°  {r['cells']:5d}"
              f"  {r['reconstruct_s']:13.1f}  {r['textures_s']:10.1f}"
              f"  {r['test_psnr']:10.2f} / {r['test_alpha_mae']:.4f}"
              f"  {r['volume_psnr']:6.2f} / {r['volume_alpha_mae']:.4f}"
              f"  {r['guided_psnr']:6.2f} / {r['guided_alpha_mae']:.4f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
