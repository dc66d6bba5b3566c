"""Occlusion culling of billboard textures: what it saves and what it costs (issue 3).

    python benchmarks/bench_culling.py [--repeats 3] [--skip-lego] [--json OUT]

Side by side in one run, ``textures.cull_occluded`` 0 (the paper: every framed cell gets a
texture in every view) against the default (textures hidden behind the billboards in front
are dropped, and the compositor takes the next closest view's):

* the synthetic sparse tree, 24 + 6 views at 512 px, level 4, default parameters: texture
  time (median of ``--repeats``), textures dropped, packed fraction, held-out and training
  RGB PSNR over white / alpha MAE of the billboard renders;
* lego-25 (``../shared/data/lego-25``, an opaque object): ``treecore run`` on all 25 views,
  then its training views re-rendered at 800 px and at 160 px (with and without levels of
  detail, against the area-downsampled photos), and a held-out check: every fifth view
  (from the third) left out of the run and rendered.
"""
from __future__ import annotations

import argparse
import json
import logging
import tempfile
from pathlib import Path

import numpy as np

from common import SHARED_DATA, load_set, synthetic_set, timed

from treecore.billboard import generate_textures, texture_options
from treecore.bundle import load_bundle
from treecore.cli import run_pipeline
from treecore.metrics import alpha_mae, psnr_over_white
from treecore.opacity import reconstruct
from treecore.packing import pack
from treecore.params import PipelineParams, ReconstructParams, TextureParams
from treecore.photoset import load_transforms, read_rgba
from treecore.render import render_billboards, render_bundle
from treecore.resample import resize_premultiplied

SETTINGS = {"off (paper)": 0.0, "on (default)": TextureParams().cull_occluded}


def score(renders, refs):
    """Mean (PSNR over white, alpha MAE) of RGBA renders against RGBA references."""
    return (float(np.mean([psnr_over_white(r, g) for r, g in zip(renders, refs)])),
            float(np.mean([alpha_mae(r, g) for r, g in zip(renders, refs)])))


def synthetic(repeats: int) -> dict:
    data = synthetic_set("sparse", size=512, n_train=24, n_test=6)
    cams, alphas, colours, _ = load_set(data, "train")
    test_cams, test_alphas, test_colours, _ = load_set(data, "test")
    grid = reconstruct(cams, alphas, colours, ReconstructParams()).grid
    generate_textures(grid, cams[:2], colours[:2], alphas[:2], TextureParams())  # JIT warm-up
    refs = {"test": [np.concatenate([c, a[:, :, None]], 2) for c, a in zip(test_colours, test_alphas)],
            "train": [np.concatenate([c, a[:, :, None]], 2) for c, a in zip(colours, alphas)]}
    out = {}
    for name, cull in SETTINGS.items():
        p = TextureParams(cull_occluded=cull)
        seconds, tex = timed(lambda: generate_textures(grid, cams, colours, alphas, p, **texture_options(p)),
                             repeats)
        packed = pack(tex)
        row = {"texture_s": seconds, "occluded": tex.n_occluded,
               "textures": int(tex.valid.sum()) + tex.n_occluded,
               "packed_fraction": packed.packed_fraction, "sharing_fraction": packed.sharing_fraction}
        for split, split_cams in (("test", test_cams), ("train", cams)):
            renders = [render_billboards(grid.centres(), grid.cell_size, packed, cams, c) for c in split_cams]
            row[f"{split}_psnr"], row[f"{split}_mae"] = score(renders, refs[split])
        out[name] = row
    return out


def lego_subsets(tmp: Path) -> Path:
    """lego-25 with every fifth frame (from the third) moved to transforms_test.json."""
    src = SHARED_DATA / "lego-25"
    meta = json.loads((src / "transforms_train.json").read_text())
    frames = meta["frames"]
    test = frames[2::5]
    folder = tmp / "lego-20"
    folder.mkdir()
    (folder / "train").symlink_to(src / "train", target_is_directory=True)
    for split, fr in (("train", [f for f in frames if f not in test]), ("test", test)):
        (folder / f"transforms_{split}.json").write_text(json.dumps({**meta, "frames": fr}))
    return folder


def render_scores(bundle_dir: Path, transforms: Path, size=None, lod=False):
    bundle = load_bundle(bundle_dir)
    views = load_transforms(transforms).views
    renders, refs = [], []
    for view in views:
        rgb, alpha = read_rgba(view)
        cam = view.camera if size is None else view.camera.scaled(*size)
        renders.append(render_bundle(bundle, cam, lod=lod))
        a, col = resize_premultiplied(alpha, rgb, cam.width, cam.height)
        refs.append(np.concatenate([col, a[:, :, None]], axis=2))
    return score(renders, refs)


def lego() -> dict:
    src = SHARED_DATA / "lego-25"
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        held = lego_subsets(tmp)
        for name, cull in SETTINGS.items():
            params = PipelineParams.model_validate({"textures": {"cull_occluded": cull}})
            bundle = tmp / f"lego-{cull:g}"
            run_pipeline(src, bundle, params, quiet=True)
            manifest = json.loads((bundle / "manifest.json").read_text())
            row = {"run_s": sum(s.get("seconds", 0.0) for s in manifest["stages"].values()),
                   "textures_s": manifest["stages"]["textures"]["seconds"],
                   "pack_s": manifest["stages"]["pack"]["seconds"],
                   "occluded": manifest["textures"]["textures_occluded"],
                   "packed_fraction": manifest["textures"]["packed_fraction"],
                   "sharing_fraction": manifest["textures"]["sharing_fraction"]}
            transforms = src / "transforms_train.json"
            row["train_psnr"], row["train_mae"] = render_scores(bundle, transforms)
            row["train160_psnr"], row["train160_mae"] = render_scores(bundle, transforms, (160, 160))
            row["train160_lod_psnr"], row["train160_lod_mae"] = render_scores(bundle, transforms, (160, 160),
                                                                            lod=True)
            held_bundle = tmp / f"lego20-{cull:g}"
            run_pipeline(held, held_bundle, params, quiet=True)
            row["test_psnr"], row["test_mae"] = render_scores(held_bundle, held / "transforms_test.json")
            out[name] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-lego", action="store_true")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    figures = {"synthetic": synthetic(args.repeats)}
    print("synthetic sparse tree, 24 views 512 px, level 4 (renders: PSNR over white dB / alpha MAE)")
    print(f"{'culling':<14}{'tex s':>7}{'dropped':>16}{'packed':>8}{'sharing':>8}{'held-out':>16}{'training':>16}")
    for name, r in figures["synthetic"].items():
        print(f"{name:<14}{r['texture_s']:>7.2f}{r['occluded']:>8,} /{r['textures']:>8,}"
              f"{100 * r['packed_fraction']:>7.1f}%{100 * r['sharing_fraction']:>7.1f}%"
              f"{r['test_psnr']:>9.2f} {r['test_mae']:.4f}{r['train_psnr']:>9.2f} {r['train_mae']:.4f}")
    if not args.skip_lego and (SHARED_DATA / "lego-25").is_dir():
        figures["lego"] = lego()
        print("\nlego-25 (25 views 800 px; held-out: 20 in the run, 5 rendered)")
        print(f"{'culling':<14}{'run s':>7}{'tex s':>7}{'pack s':>7}{'dropped':>10}{'packed':>8}"
              f"{'training':>16}{'160 px':>16}{'160 px LOD':>16}{'held-out':>16}")
        for name, r in figures["lego"].items():
            print(f"{name:<14}{r['run_s']:>7.1f}{r['textures_s']:>7.1f}{r['pack_s']:>7.1f}{r['occluded']:>10,}"
                  f"{100 * r['packed_fraction']:>7.1f}%"
                  + "".join(f"{r[k + '_psnr']:>9.2f} {r[k + '_mae']:.4f}"
                            for k in ("train", "train160", "train160_lod", "test")))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
