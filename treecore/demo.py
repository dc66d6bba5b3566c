"""``treecore demo``: the synthetic tree through the whole pipeline, with pictures and errors."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .errors import InputError
from .imageio import write_image
from .metrics import alpha_mae, over_white, psnr_over_white
from .paths import atomic_file


DEMO_SIZES = (64, 2048)
"""Smallest and largest photo side of the demo (24 + 6 photos of 2048 px take 0.5 GB as float)."""


def run_demo(out: Path, *, size: int = 512, level: int = 4, n_train: int = 24, n_test: int = 6) -> str:
    """Write photos, bundle, held-out renders, a side-by-side image and summary.txt into ``out``.

    Returns the summary text. InputError, before anything is written, for a ``size`` outside
    ``DEMO_SIZES`` or a ``level`` the grid does not allow.
    """
    from .bundle import load_bundle
    from .cli import run_pipeline
    from .params import PipelineParams, parse_params
    from .photoset import load_transforms
    from .synthetic import write_photoset
    from .warmup import late_kernels_warming

    if not DEMO_SIZES[0] <= size <= DEMO_SIZES[1]:
        raise InputError(f"--size {size}: the demo's photos are {DEMO_SIZES[0]} to {DEMO_SIZES[1]} "
                         "pixels a side")
    params = parse_params({"reconstruct": {"grid": {"level": level}}}, PipelineParams)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # on a first run, a second process compiles the kernels of the textures, pack and render
    # stages while this one renders the photos and reconstructs (measured in the README)
    with late_kernels_warming():
        start = time.perf_counter()
        photos = write_photoset(out / "photos", style="sparse", seed=0, n_train=n_train,
                                n_test=n_test, width=size, height=size)
        t_photos = time.perf_counter() - start
        t0 = time.perf_counter()
        results = run_pipeline(photos, out / "bundle", params)
        t_run = time.perf_counter() - t0
    bundle = load_bundle(out / "bundle")
    test = load_transforms(photos / "transforms_test.json")
    errors, rows = _render_held_out(out, bundle, _naive_textures(bundle, photos, params), test,
                                    params.render.guide)
    write_image(out / "side_by_side.png", np.concatenate(rows, axis=0).astype(np.float32))
    rec = next(r for r in results if r.name == "reconstruct")
    lines = [
        f"treecore demo: synthetic sparse tree, {n_train} training + {n_test} held-out views at {size}x{size}",
        f"photos rendered in {t_photos:.1f} s; pipeline (treecore run) in {t_run:.1f} s",
        "stages: " + ", ".join(f"{r.name} {'skipped' if r.skipped else f'{r.seconds:.2f} s'}" for r in results),
        f"grid level {level}: {rec.info['cells']} cells, training fit error {rec.info['fit_error']:.4f}",
    ]
    for mode in MODES:
        psnr, mae = np.array(errors[mode]).mean(axis=0)
        lines.append(f"held-out views, {MODE_LABELS[mode]}: RGB PSNR over white {psnr:.2f} dB, "
                     f"alpha MAE {mae:.4f}")
    lines.append(f"side by side (photo | {' | '.join(SHOWN)}): {out / 'side_by_side.png'}")
    lines.append(f"bundle: {out / 'bundle'}   renders: {out / 'renders'}")
    summary = "\n".join(lines)
    with atomic_file(out / "summary.txt") as tmp:
        tmp.write_text(summary + "\n")
    return summary


MODES = ("billboards", "naive", "volume", "billboards-alone")
"""The held-out renders the demo writes (``renders/<mode>/``) and scores."""
SHOWN = MODES[:3]
"""The side-by-side's columns after the photo."""
MODE_LABELS = {"billboards": "§6 billboards, coverage guided by the volume (the compositor's default)",
               "billboards-alone": "§6 billboards alone (as the glTF export draws them)",
               "naive": "naive projective textures (Fig. 7)", "volume": "volume render"}


def _render_held_out(out: Path, bundle, naive, test, guide: float) -> tuple[dict, list]:
    """Render every held-out view of ``test`` in each of MODES into ``out/renders/<mode>/``.

    Returns ({mode: [(RGB PSNR over white dB, alpha MAE) per view]}, the side-by-side's
    rows for the first two views: [shape=(h, w * (1 + len(SHOWN)), 3), float] each)."""
    from .photoset import read_rgba
    from .render import render_bundle
    from .render.billboards import render_billboards
    from .render.guide import guide_bundle_render

    rows, errors = [], {m: [] for m in MODES}
    for k, view in enumerate(test.views):
        rgb, alpha = read_rgba(view)
        photo = np.concatenate([rgb, alpha[:, :, None]], axis=2)
        alone = render_bundle(bundle, view.camera, guide=0.0)
        renders = {}
        for mode in MODES:
            if mode == "naive":
                img = render_billboards(bundle.grid.centres(), bundle.grid.cell_size, naive,
                                        bundle.cameras, view.camera)
            elif mode == "billboards-alone":
                img = alone
            elif mode == "billboards":  # the compositor's default: the same render, guided
                img = guide_bundle_render(bundle, view.camera, alone, guide)
            else:
                img = render_bundle(bundle, view.camera, mode=mode)
            write_image(out / "renders" / mode / f"{view.camera.name}.png", img)
            errors[mode].append((psnr_over_white(img, photo), alpha_mae(img, photo)))
            renders[mode] = img
        if k < 2:
            rows.append(np.concatenate([over_white(photo)] + [over_white(renders[m]) for m in SHOWN], axis=1))
    return errors, rows


def _naive_textures(bundle, photos: Path, params):
    """The baseline of Fig. 7 on the bundle's cells: projective textures of every view."""
    from .billboard import generate_textures, texture_options
    from .photoset import load_transforms, read_rgba

    train = load_transforms(photos / "transforms_train.json")
    rgba = [read_rgba(v) for v in train.views]
    naive = params.textures.model_copy(update={"mode": "naive"})
    return generate_textures(bundle.grid, train.cameras, [c for c, _ in rgba], [a for _, a in rgba],
                             naive, **texture_options(naive))
