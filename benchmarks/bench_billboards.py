"""Billboard textures (§6), packing and the compositor on the synthetic sparse tree (issue 3).

    python benchmarks/bench_billboards.py [--level 4] [--size 8] [--repeats 3] [--json OUT]

Reconstructs the 24-view 512x512 sparse synthetic tree with the default ReconstructParams,
then prints, JIT warm, times as medians of ``--repeats`` runs:

* for the defaults (TextureParams(), as ``treecore run`` makes them) and for the paper's
  rules (no completion, pixel alpha, no culling):
  texture generation time for all 24 views (target <= 10 s), pack time (<= 3 s), packed
  fraction (packed atlas bytes / unpacked RGBA bytes; the paper: 45 %), one 512x512 render
  (<= 0.3 s);
* held-out test-view RGB PSNR over white (>= 25 dB) and alpha MAE (<= 0.03), and the same
  on re-rendered training views (>= 30 dB), for the §6 billboards and the naive projective
  baseline (Fig. 7), each with the paper's billboards (edge = cell edge) and with
  ``billboard="area"`` (the square has the cell's projected area);
* context: the volume render of the same grid (what the reconstruction alone explains), the
  ground truth blurred by a Gaussian of 1 and 2 pixels (what a few pixels of blur cost) and
  the exact tree ray traced at one sample per pixel centre (the photos take 16): what exact
  geometry scores when the render does not antialias its outlines;
* where the defaults' held-out error lies (``error_anatomy``): the share of the alpha MAE
  within 1.5 px of the photo's outline, too much against too little alpha, and the PSNR of
  the coverage error alone against the colour error alone.
"""
from __future__ import annotations

import argparse
import json
import logging
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from common import heldout_volume_error, load_set, mean_errors, synthetic_set, timed

from treecore.billboard import generate_textures, texture_options
from treecore.metrics import psnr_over_white
from treecore.opacity import reconstruct
from treecore.packing import pack
from treecore.params import GridParams, ReconstructParams, TextureParams
from treecore.render import guided, render_billboards
from treecore.synthetic import make_tree, render_views


def error_anatomy(img: np.ndarray, ref: np.ndarray) -> dict:
    """Where a render's error lies against its photo (both (h, w, 4) straight RGBA in [0, 1]).

    edge_share: the part of the alpha MAE within 1.5 px of the photo's outline (alpha 0.5);
    over, under: mean excess and mean shortfall of alpha (over + under = alpha MAE);
    halo: the excess on background pixels within 3 px of the outline; holes: the shortfall
    on foreground pixels within 3 px of it (both per pixel of the whole image);
    coverage_psnr: PSNR over white of the photo's colour under the render's alpha;
    colour_psnr: of the render's colour (where its alpha > 0.02) under the photo's alpha.
    """
    a, r = ref[..., 3].astype(np.float64), img[..., 3].astype(np.float64)
    fg = (a > 0.5).astype(np.uint8)
    dist = np.where(fg > 0, cv2.distanceTransform(fg, cv2.DIST_L2, 3),
                    cv2.distanceTransform(1 - fg, cv2.DIST_L2, 3))
    outline = dist < 1.5
    err = np.abs(r - a)
    near = dist <= 3.0
    colour = np.where(img[..., 3:4] > 0.02, img[..., :3], ref[..., :3])
    return {"edge_share": float(err[outline].sum() / max(err.sum(), 1e-12)),
            "edge_pixels": float(outline.mean()),
            "over": float(np.clip(r - a, 0, None).mean()), "under": float(np.clip(a - r, 0, None).mean()),
            "halo": float(np.where(near & (fg == 0), np.clip(r - a, 0, None), 0).mean()),
            "holes": float(np.where(near & (fg == 1), np.clip(a - r, 0, None), 0).mean()),
            "coverage_psnr": psnr_over_white(np.concatenate([ref[..., :3], img[..., 3:4]], 2), ref),
            "colour_psnr": psnr_over_white(np.concatenate([colour, ref[..., 3:4]], 2), ref)}


def scores(grid, source, train_cams, cams, alphas, colours, volume=None, **kw):
    """Mean PSNR over white and alpha MAE of billboard renders against photos, and the
    renders' ``error_anatomy`` averaged over the views. ``volume``: the keywords of
    ``treecore.render.guided`` (the volume model) to guide the renders' coverage with, or None
    for the billboards alone."""
    imgs = [guided_render(grid, source, train_cams, cam, volume, **kw) for cam in cams]
    return (*mean_errors(imgs, alphas, colours), mean_anatomy(imgs, alphas, colours))


def guided_render(grid, source, train_cams, cam, volume=None, **kw):
    """The compositor's render from ``cam``, guided by ``volume`` (see ``scores``) unless None."""
    img = render_billboards(grid.centres(), grid.cell_size, source, train_cams, cam, **kw)
    return img if volume is None else guided(img, cam, train_cams, **volume)


def mean_anatomy(imgs, alphas, colours) -> dict:
    """``error_anatomy`` of renders against their photos, averaged over the views."""
    parts = [error_anatomy(img, np.concatenate([c, a[:, :, None]], axis=2))
             for img, a, c in zip(imgs, alphas, colours)]
    return {k: statistics.mean(p[k] for p in parts) for k in parts[0]}


def blurred_reference(alphas, colours, sigma):
    """PSNR / MAE of the ground truth blurred (premultiplied) against itself."""
    imgs = []
    for a, c in zip(alphas, colours):
        pre = cv2.GaussianBlur(c * a[:, :, None], (0, 0), sigma)
        ab = cv2.GaussianBlur(a, (0, 0), sigma)
        imgs.append(np.concatenate([np.where(ab[:, :, None] > 1e-6, pre / np.maximum(ab[:, :, None], 1e-6), 0),
                                    ab[:, :, None]], axis=2))
    return mean_errors(imgs, alphas, colours)


def exact_point_sampled(photoset: Path, cameras, alphas, colours):
    """PSNR / MAE of the exact tree of a synthetic ``photoset`` (its tree.json names the
    generator's style, seed and scale) ray traced at one sample per pixel against its photos
    (16 samples per pixel)."""
    info = json.loads((photoset / "tree.json").read_text())
    tree = make_tree(info["style"], info["seed"], info["scale"])
    return mean_errors(render_views(tree, cameras, samples=1), alphas, colours)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--size", type=int, default=8, choices=[4, 8, 16])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)

    data = synthetic_set("sparse", size=512, n_train=24, n_test=6)
    cams, alphas, colours, _ = load_set(data, "train")
    test_cams, test_alphas, test_colours, _ = load_set(data, "test")
    t0 = time.perf_counter()
    rec = reconstruct(cams, alphas, colours, ReconstructParams(grid=GridParams(level=args.level)))
    grid = rec.grid
    print(f"data {data}: {len(cams)} train + {len(test_cams)} test views, "
          f"{cams[0].width}x{cams[0].height}")
    print(f"reconstruction (default params, level {args.level}): {len(grid)} cells in "
          f"{time.perf_counter() - t0:.1f} s")

    model = {"grid": grid, "colour": rec.colour, "hull": rec.hull, "subcell": rec.subcell,
             "weighted": ReconstructParams().update == "weighted"}  # the volume the guide traces
    rows, figures = [], {"cells": len(grid), "level": args.level, "texture_size": args.size}
    defaults = TextureParams(size=args.size)
    variants = [("defaults", defaults, {**texture_options(defaults), "hull": rec.hull, "subcell": rec.subcell},
                 args.repeats),
                ("no hull", defaults, texture_options(defaults), args.repeats)]
    for mode in ("paper", "naive"):
        for billboard in ("cell", "area"):
            variants.append((f"{mode}/{billboard}", TextureParams(size=args.size, mode=mode),
                             {"billboard": billboard}, args.repeats if billboard == "cell" else 1))
    generate_textures(grid, cams[:2], colours[:2], alphas[:2], defaults, hull=rec.hull,
                      subcell=rec.subcell, **texture_options(defaults))  # JIT warm-up
    for name, params, options, repeats in variants:
        t_tex, tex = timed(lambda: generate_textures(grid, cams, colours, alphas, params, **options),
                           repeats)
        t_pack, packed = timed(lambda: pack(tex), repeats)
        pairs = pack(tex, max_per_slot=2)
        render_billboards(grid.centres(), grid.cell_size, packed, cams, test_cams[0])
        t_render, _ = timed(lambda: render_billboards(grid.centres(), grid.cell_size, packed, cams,
                                                      test_cams[0]), 5)
        t_guided, _ = timed(lambda: guided_render(grid, packed, cams, test_cams[0], model), 5)
        test = scores(grid, packed, cams, test_cams, test_alphas, test_colours)
        test_g = scores(grid, packed, cams, test_cams, test_alphas, test_colours, model)
        train = scores(grid, packed, cams, cams, alphas, colours)
        figures[name] = {"texture_s": t_tex, "pack_s": t_pack, "render_s": t_render,
                         "render_guided_s": t_guided, "test_psnr_guided": test_g[0],
                         "test_alpha_mae_guided": test_g[1],
                         "packed_fraction": packed.packed_fraction,
                         "packed_fraction_pairs": pairs.packed_fraction,
                         "textures_per_rgb_slot": packed.stats["textures_per_rgb_slot"],
                         "test_psnr": test[0], "test_alpha_mae": test[1],
                         "train_psnr": train[0], "train_alpha_mae": train[1]}
        rows.append((name, figures[name]))
        if name == "defaults":
            figures["anatomy"] = test[2]
            figures["anatomy_guided"] = test_g[2]

    vol = {k: model[k] for k in ("weighted", "hull", "subcell")}
    test_renders: list = []
    test_mae, test_psnr = heldout_volume_error(grid, rec.colour, test_cams, test_alphas, test_colours,
                                               renders=test_renders, **vol)
    train_mae, train_psnr = heldout_volume_error(grid, rec.colour, cams, alphas, colours, **vol)
    figures["volume"] = {"test_psnr": test_psnr, "test_alpha_mae": test_mae,
                         "train_psnr": train_psnr, "train_alpha_mae": train_mae}
    figures["volume_anatomy"] = mean_anatomy(test_renders, test_alphas, test_colours)
    for sigma in (1.0, 2.0):
        p, m = blurred_reference(test_alphas, test_colours, sigma)
        figures[f"gt_blur_{sigma:g}px"] = {"test_psnr": p, "test_alpha_mae": m}
    p, m = exact_point_sampled(data, test_cams, test_alphas, test_colours)
    figures["exact_1spp"] = {"test_psnr": p, "test_alpha_mae": m}

    print("\n(guided: the compositor's default, the coverage guided by the volume render; "
          "alone: the billboards alone, as the glTF export draws them; at the training views both are "
          "the same render)")
    print(f"{'variant':<14}{'tex s':>7}{'pack s':>8}{'render s':>9}{'+guide s':>9}{'packed':>8}{'pairs':>7}"
          f"{'guided dB':>10}{'MAE':>8}{'alone dB':>9}{'MAE':>8}{'train dB':>9}{'train MAE':>10}")
    for name, f in rows:
        print(f"{name:<14}{f['texture_s']:>7.2f}{f['pack_s']:>8.2f}{f['render_s']:>9.3f}"
              f"{f['render_guided_s']:>9.3f}"
              f"{100 * f['packed_fraction']:>7.1f}%{100 * f['packed_fraction_pairs']:>6.1f}%"
              f"{f['test_psnr_guided']:>10.2f}{f['test_alpha_mae_guided']:>8.4f}"
              f"{f['test_psnr']:>9.2f}{f['test_alpha_mae']:>8.4f}{f['train_psnr']:>9.2f}"
              f"{f['train_alpha_mae']:>10.4f}")
    v = figures["volume"]
    print(f"{'volume':<14}{'':>48}{v['test_psnr']:>10.2f}{v['test_alpha_mae']:>8.4f}{'':>17}"
          f"{v['train_psnr']:>9.2f}{v['train_alpha_mae']:>10.4f}")
    for sigma in (1.0, 2.0):
        g = figures[f"gt_blur_{sigma:g}px"]
        print(f"{f'GT blur {sigma:g}px':<14}{'':>48}{g['test_psnr']:>10.2f}{g['test_alpha_mae']:>8.4f}")
    g = figures["exact_1spp"]
    print(f"{'exact, 1 spp':<14}{'':>48}{g['test_psnr']:>10.2f}{g['test_alpha_mae']:>8.4f}")

    an = figures["anatomy"]
    print(f"\nwhere the defaults' held-out error lies: {100 * an['edge_share']:.0f} % of the alpha MAE "
          f"within 1.5 px of the photos' outlines ({100 * an['edge_pixels']:.0f} % of the pixels); "
          f"too much alpha {an['over']:.4f}, too little {an['under']:.4f}; PSNR of the coverage "
          f"error alone {an['coverage_psnr']:.2f} dB, of the colour error alone {an['colour_psnr']:.2f} dB")
    va = figures["volume_anatomy"]
    print(f"within 3 px of the outlines: too much alpha outside them (halo) {an['halo']:.4f}, too "
          f"little inside them (holes) {an['holes']:.4f}; the volume render's {va['halo']:.4f} and "
          f"{va['holes']:.4f} (its alpha MAE {va['over'] + va['under']:.4f})")
    ga = figures["anatomy_guided"]
    print(f"guided by the volume: too much alpha {ga['over']:.4f}, too little {ga['under']:.4f}; halo "
          f"{ga['halo']:.4f}, holes {ga['holes']:.4f}; PSNR of the coverage error alone "
          f"{ga['coverage_psnr']:.2f} dB, of the colour error alone {ga['colour_psnr']:.2f} dB")

    main_row = figures["defaults"]
    checks = [("texture time <= 10 s", main_row["texture_s"] <= 10),
              ("pack time <= 3 s", main_row["pack_s"] <= 3),
              ("render <= 0.3 s (guided)", main_row["render_guided_s"] <= 0.3),
              ("packed fraction (paper 45%)", main_row["packed_fraction"] <= 0.45),
              ("test PSNR >= 25 dB (guided)", main_row["test_psnr_guided"] >= 25),
              ("test alpha MAE <= 0.03 (guided)", main_row["test_alpha_mae_guided"] <= 0.03),
              ("train PSNR >= 30 dB", main_row["train_psnr"] >= 30)]
    for how in ("", "_guided"):
        checks += [(f"billboards beat naive (test PSNR, {how[1:] or 'alone'})",
                    main_row[f"test_psnr{how}"] > max(figures[f"naive/{b}"][f"test_psnr{how}"] for b in ("cell", "area"))),
                   (f"billboards beat the volume render (test PSNR, {how[1:] or 'alone'})",
                    main_row[f"test_psnr{how}"] > figures["volume"]["test_psnr"])]
    print("\ndefaults against the targets:")
    for text, ok in checks:
        print(f"  {'PASS' if ok else 'MISS'}  {text}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=2)


if __name__ == "__main__":
    main()
