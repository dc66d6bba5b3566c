"""``treecore bench``: run time against error over the knobs that trade one for the other.

One factor at a time around a baseline (the defaults): grid level, texture size M, rays per
pixel, solver update, coarse-to-fine, carving, iteration count, cutoff (Fig. 10), image
resolution (pixels per cell); plus the naive projective textures (Fig. 7) and, when scipy
is installed, a scipy ``lsqr`` solve of the same system. For every point: the time of every
stage, peak traced memory, cell count, bundle size, and errors on held-out views of the
synthetic tree (alpha MAE, RGB PSNR and SSIM over white) and on lego-25's training views
when that data set is found. Writes bench.csv, bench.md and bench.png (error against time,
the Pareto front marked).
"""
from __future__ import annotations

import csv
import logging
import shutil
import statistics
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .metrics import alpha_mae, psnr_over_white, ssim_over_white
from .paths import atomic_file
from .params import PipelineParams

log = logging.getLogger(__name__)


@dataclass
class Scene:
    """Training and held-out views of one photo set, loaded once."""

    name: str
    cameras: list
    alphas: list
    colours: list
    test_cameras: list
    test_rgba: list = field(default_factory=list)


def load_scene(name: str, train_json: Path, test_json: Optional[Path]) -> Scene:
    from .photoset import load_transforms, read_rgba

    train = load_transforms(train_json)
    rgba = [read_rgba(v) for v in train.views]
    scene = Scene(name, train.cameras, [a for _, a in rgba], [c for c, _ in rgba], [], [])
    views = load_transforms(test_json).views if test_json else train.views
    for v in views:
        c, a = read_rgba(v)
        scene.test_cameras.append(v.camera)
        scene.test_rgba.append(np.concatenate([c, a[:, :, None]], axis=2))
    return scene


def _points(quick: bool) -> list[tuple[str, str, dict]]:
    """(knob, value label, overrides of PipelineParams as nested dict) around the defaults."""
    pts = [("baseline", "defaults", {})]
    levels = [2, 3, 5] if not quick else [3]
    pts += [("level", str(v), {"reconstruct": {"grid": {"level": v}}}) for v in levels]
    pts += [("texture M", str(v), {"textures": {"size": v}}) for v in ([4, 16] if not quick else [4])]
    pts += [("texture mode", "naive", {"textures": {"mode": "naive"}})]
    pts += [("billboard", "cell (paper)", {"textures": {"billboard": "cell"}})]
    pts += [("textures", "paper alpha, no completion", {"textures": {"alpha": "pixel", "complete": False}})]
    pts += [("sub-cell hull", "off", {"textures": {"hull": False}})]
    pts += [("sub-cell density fit", str(v), {"reconstruct": {"subcell_iterations": v}})
            for v in ([0, 1, 3] if not quick else [0])]
    pts += [("update", "paper", {"reconstruct": {"update": "paper"}})]
    pts += [("coarse-to-fine", "on", {"reconstruct": {"coarse_to_fine": True}})]
    pts += [("carving", "off", {"reconstruct": {"carve": False}})]
    pts += [("cutoff", str(v), {"reconstruct": {"cutoff": v}}) for v in (0.9, 1.0)]
    if not quick:
        pts += [("rays per pixel", "4", {"reconstruct": {"rays_per_pixel": 4}})]
        pts += [("iterations", str(v), {"reconstruct": {"max_iterations": v, "min_improvement": 0.0}})
                for v in (0, 1, 2, 16)]
        pts += [("pixels per cell", str(v), {"reconstruct": {"pixels_per_cell": v}}) for v in (1.5, 4.0)]
    else:
        pts += [("iterations", "0", {"reconstruct": {"max_iterations": 0}})]
    return pts


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base.get(k, {}), v) if isinstance(v, dict) else v
    return out


def run_point(scene: Scene, params: PipelineParams, *, solver: str = "treecore") -> dict:
    """Reconstruct, texture, pack and render one configuration; returns its figures."""
    from .billboard import generate_textures, texture_options
    from .opacity import reconstruct
    from .packing import pack
    from .render.billboards import render_billboards
    from .render.guide import guided

    row: dict = {}
    tracemalloc.start()
    t0 = time.perf_counter()
    rp = params.reconstruct
    if solver == "lsqr":
        rec = _lsqr_reconstruct(scene, rp)
    else:
        rec = reconstruct(scene.cameras, scene.alphas, scene.colours, rp)
    row["seconds_reconstruct"] = time.perf_counter() - t0
    grid = rec.grid
    t0 = time.perf_counter()
    tex = generate_textures(grid, scene.cameras, scene.colours, scene.alphas, params.textures,
                            hull=rec.hull, subcell=rec.subcell, **texture_options(params.textures))
    row["seconds_textures"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    packed = pack(tex)
    row["seconds_pack"] = time.perf_counter() - t0
    volume = {"weighted": rp.update == "weighted", "t_floor": rp.t_floor, "hull": rec.hull,
              "subcell": rec.subcell, "guide": params.render.guide}
    renders, alone, times = [], [], []
    for cam in scene.test_cameras:  # the compositor's default: coverage guided by the volume
        t0 = time.perf_counter()
        alone.append(render_billboards(grid.centres(), grid.cell_size, packed, scene.cameras, cam))
        renders.append(guided(alone[-1], cam, scene.cameras, grid, rec.colour, **volume))
        times.append(time.perf_counter() - t0)
    row["seconds_render"] = statistics.median(times)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    row["peak_mb"] = peak / 2 ** 20
    row["seconds_total"] = row["seconds_reconstruct"] + row["seconds_textures"] + row["seconds_pack"]
    row["cells"] = len(grid)
    # atlas texels + cell arrays, uncompressed (PNG pages on disk are smaller; encoding them
    # would dominate the sweep's time)
    row["bundle_mb"] = (packed.nbytes + len(grid) * (3 * 4 + 4 + 3 * 4 + 3 * 4)) / 2 ** 20
    row["packed_fraction"] = packed.packed_fraction
    row["alpha_mae"] = float(np.mean([alpha_mae(r, ref) for r, ref in zip(renders, scene.test_rgba)]))
    row["psnr_db"] = float(np.mean([psnr_over_white(r, ref) for r, ref in zip(renders, scene.test_rgba)]))
    row["ssim"] = float(np.mean([ssim_over_white(r, ref) for r, ref in zip(renders, scene.test_rgba)]))
    row["alpha_mae_alone"] = float(np.mean([alpha_mae(r, ref) for r, ref in zip(alone, scene.test_rgba)]))
    row["psnr_db_alone"] = float(np.mean([psnr_over_white(r, ref) for r, ref in zip(alone, scene.test_rgba)]))
    skips = rec.skips
    row["cells_carved"] = skips.get("cells_carved", 0)
    row["background_rays_skipped"] = skips.get("background_rays_not_traced", 0)
    row["iterations_saved"] = skips.get("iterations_saved", 0)
    row["invisible_pairs_without_texture"] = tex.n_invisible
    row["textures_occluded"] = tex.n_occluded
    return row


def lsqr_problem(cameras, alphas, colours, rp):
    """The least-squares form of Eq. 9 on treecore's grid, carving and rays (the lsqr peer).

    Returns (start, views, a, b): the initialised state and working views
    (``opacity.api.initial_state``), the ray x cell matrix of ones (scipy CSR) and log t_p.
    """
    import scipy.sparse as sp

    from .opacity import api

    start, views = api.initial_state(cameras, alphas, colours, rp)
    system, _ = api.build_system(start.grid, views, rp)
    rc = system.crossings
    rows = np.repeat(np.arange(rc.n_rays), np.diff(rc.offsets))
    a = sp.csr_matrix((np.ones(len(rc.cells)), (rows, rc.cells)), shape=(rc.n_rays, len(start.grid)))
    b = np.log(np.clip(1 - system.alpha.astype(np.float64), rp.t_floor, 1))
    return start, views, a, b


def transparency_from_log(q: np.ndarray, rp) -> np.ndarray:
    """t = exp(q) clipped to [t_floor, 1], float32, with the cutoff applied (t = 1: empty)."""
    t = np.exp(np.clip(q, np.log(rp.t_floor), 0)).astype(np.float32)
    t[t > rp.cutoff] = 1.0
    return t


def _lsqr_reconstruct(scene: Scene, rp, iter_lim: int = 10):
    """The peer a user might write: treecore's grid, carving and rays, scipy lsqr on Eq. 9."""
    from scipy.sparse.linalg import lsqr

    from .opacity import api

    start, views, a, b = lsqr_problem(scene.cameras, scene.alphas, scene.colours, rp)
    grid = start.grid
    q = lsqr(a, b, iter_lim=iter_lim, x0=np.log(np.maximum(grid.t, rp.t_floor)))[0]
    grid.t = transparency_from_log(q, rp)
    start.t_init = start.t_init[grid.t < 1.0]  # taken on the same cells, before the solve
    start.grid = grid.compact()
    start.colour = api.cell_colours(start.grid, views)
    return start


def pareto(rows: list[dict], x: str = "seconds_total", y: str = "alpha_mae") -> set[int]:
    """Indices of rows not dominated in (x, y), both lower-is-better."""
    front = set()
    for i, r in enumerate(rows):
        if not any((o[x] <= r[x] and o[y] <= r[y]) and (o[x] < r[x] or o[y] < r[y]) for o in rows):
            front.add(i)
    return front


COLUMNS = ["scene", "knob", "value", "seconds_total", "seconds_reconstruct", "seconds_textures",
           "seconds_pack", "seconds_render", "peak_mb", "cells", "bundle_mb", "packed_fraction",
           "alpha_mae", "psnr_db", "ssim", "alpha_mae_alone", "psnr_db_alone", "cells_carved", "background_rays_skipped",
           "iterations_saved", "invisible_pairs_without_texture", "textures_occluded", "pareto"]


def run_bench(out: Path, *, quick: bool = False, lego: Optional[Path] = None,
              progress: Optional[Callable[[int, int], None]] = None) -> list[dict]:
    """Run the sweep; write bench.csv, bench.md and bench.png into ``out``."""
    from .synthetic import write_photoset

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size, n_train, n_test = (256, 16, 4) if quick else (512, 24, 6)
    photos = out / f"synthetic-{size}px"
    if not (photos / "transforms_train.json").is_file():
        shutil.rmtree(photos, ignore_errors=True)
        write_photoset(photos, style="sparse", seed=0, n_train=n_train, n_test=n_test, width=size, height=size)
    scenes = [load_scene(f"synthetic sparse {n_train} views {size}px", photos / "transforms_train.json",
                         photos / "transforms_test.json")]
    jobs = [(scenes[0], k, v, o, "treecore") for k, v, o in _points(quick)]
    jobs.append((scenes[0], "solver", "scipy lsqr", {}, "lsqr"))
    if lego is not None and (Path(lego) / "transforms_train.json").is_file():
        lego_scene = load_scene("lego-25 training views", Path(lego) / "transforms_train.json", None)
        jobs.append((lego_scene, "baseline", "defaults", {}, "treecore"))
        if not quick:
            # level 5 of the opaque lego holds ~10x the cells of level 4: minutes and GBs of textures
            jobs += [(lego_scene, "level", str(v), {"reconstruct": {"grid": {"level": v}}}, "treecore")
                     for v in (2, 3)]
    # warm the JIT caches so the first point is not charged for compilation
    run_point(scenes[0], PipelineParams.model_validate(_merge(PipelineParams().model_dump(),
                                                               {"reconstruct": {"grid": {"level": 2}}})))
    rows = []
    for i, (scene, knob, value, over, solver) in enumerate(jobs):
        params = PipelineParams.model_validate(_merge(PipelineParams().model_dump(), over))
        try:
            row = run_point(scene, params, solver=solver)
        except ImportError as exc:  # scipy is a test extra
            log.warning("skipping %s %s: %s", knob, value, exc)
            continue
        row.update(scene=scene.name, knob=knob, value=value)
        rows.append(row)
        log.info("bench %s / %s = %s: %.2f s, alpha MAE %.4f, PSNR %.2f dB", scene.name, knob, value,
                 row["seconds_total"], row["alpha_mae"], row["psnr_db"])
        if progress:
            progress(i + 1, len(jobs))
    for name in {r["scene"] for r in rows}:
        subset = [i for i, r in enumerate(rows) if r["scene"] == name]
        front = pareto([rows[i] for i in subset])
        for j, i in enumerate(subset):
            rows[i]["pareto"] = j in front
    _write_csv(out / "bench.csv", rows)
    with atomic_file(out / "bench.md") as tmp:
        tmp.write_text(markdown_table(rows))
    _plot(out / "bench.png", rows)
    return rows


def _write_csv(path: Path, rows: list[dict]) -> None:
    with atomic_file(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()})


def markdown_table(rows: list[dict]) -> str:
    head = ("| scene | knob | value | total s | recon s | textures s | pack s | render s | peak MB | "
            "cells | bundle MB (raw) | alpha MAE | PSNR dB | SSIM | billboards alone: MAE, dB | Pareto |\n|"
            + "---|" * 16 + "\n")
    body = "".join(
        f"| {r['scene']} | {r['knob']} | {r['value']} | {r['seconds_total']:.2f} | "
        f"{r['seconds_reconstruct']:.2f} | {r['seconds_textures']:.2f} | {r['seconds_pack']:.2f} | "
        f"{r['seconds_render']:.3f} | {r['peak_mb']:.0f} | {r['cells']} | {r['bundle_mb']:.1f} | "
        f"{r['alpha_mae']:.4f} | {r['psnr_db']:.2f} | {r['ssim']:.3f} | "
        f"{r['alpha_mae_alone']:.4f}, {r['psnr_db_alone']:.2f} | {'yes' if r.get('pareto') else ''} |\n"
        for r in rows)
    return head + body


def _plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = sorted({r["scene"] for r in rows})
    fig, axes = plt.subplots(1, len(scenes), figsize=(6.5 * len(scenes), 4.8), squeeze=False,
                             constrained_layout=True)
    for ax, name in zip(axes[0], scenes):
        sub = [r for r in rows if r["scene"] == name]
        for r in sub:
            colour = "tab:red" if r["knob"] in ("solver", "texture mode") else "tab:blue"
            ax.scatter(r["seconds_total"], r["alpha_mae"], c=colour, s=28, zorder=3)
            ax.annotate(f"{r['knob']}={r['value']}", (r["seconds_total"], r["alpha_mae"]), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        front = sorted((r for r in sub if r.get("pareto")), key=lambda r: r["seconds_total"])
        ax.plot([r["seconds_total"] for r in front], [r["alpha_mae"] for r in front], "k--", lw=1,
                label="Pareto front")
        ax.set_xscale("log")
        ax.set_xlabel("reconstruct + textures + pack, seconds (log)")
        ax.set_ylabel("held-out alpha MAE")
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=100)
    plt.close(fig)
