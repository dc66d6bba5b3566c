"""Pipeline stages: plain functions, a job directory in, files in that job directory out.

The CLI runs them in-process and the Celery worker runs one per task, with the same result.
Each stage reads only what earlier stages wrote and writes its own sub-folder under a
temporary name that is renamed when complete, so a crashed or repeated stage never leaves
a half-written output (stages are idempotent).

Job directory layout::

    job/
      input/          the photo set as given: photos, optional transforms.json or COLMAP model
      calibrate/      transforms.json               (skipped when the input has cameras)
      matte/          <name>.alpha.png <name>.fg.png (skipped when the photos carry alpha)
      reconstruct/    grid.npz, manifest.json, report images
      textures/       view_<k>.npz per input view   (one task per view in the worker)
      bundle/         manifest.json, cells.npz, atlases: the packed tree asset
      preview/        preview.png
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .errors import EmptyHullError, InputError
from .jsonio import write_json
from .paths import atomic_dir, atomic_file
from .progress import Progress

log = logging.getLogger(__name__)


STAGES = ("calibrate", "matte", "reconstruct", "textures", "pack", "preview")


@dataclass
class StageResult:
    """What a stage did: ``skipped`` with a ``reason``, or its wall time and figures."""

    name: str
    skipped: bool = False
    reason: str = ""
    seconds: float = 0.0
    info: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return asdict(self)


def _noop(done: int, total: int) -> None:
    return None


# --------------------------------------------------------------------------- the contract
# The worker and the CLI use only these entry points.

def run(name: str, job_dir: Path, params, progress: Optional[Progress] = None) -> StageResult:
    """Run stage ``name`` (one of STAGES) on ``job_dir`` with ``PipelineParams``.

    A stage the job does not need returns ``StageResult(skipped=True, reason=...)``.
    Raises InputError for bad input (no retry makes sense), TreecoreError subclasses otherwise.
    """
    if name not in STAGES:
        raise InputError(f"unknown stage {name!r}; one of {', '.join(STAGES)}")
    job_dir = Path(job_dir)
    start = time.perf_counter()
    result = _STAGE_FUNCTIONS[name](job_dir, params, progress or _noop)
    result.seconds = round(time.perf_counter() - start, 4)
    log.info("stage %s of %s: %s in %.2f s", name, job_dir, "skipped" if result.skipped else "done",
             result.seconds)
    return result


_FOLDERS = {"calibrate": "calibrate", "matte": "matte", "reconstruct": "reconstruct", "pack": "bundle",
            "preview": "preview"}
"""The folder each stage publishes in the job folder (textures: one file per view)."""


def outputs(job_dir: Path, name: str) -> list[Path]:
    """What stage ``name`` (one of STAGES, or ``"finish"`` for ``finalise_bundle``) publishes
    in ``job_dir``, each by one rename (``treecore.paths``), so that a run of it killed midway
    leaves temporaries of these names only. The textures of each view, which a view's own
    task and the textures stage (for views left missing) both write, are ``texture_path``."""
    job_dir = Path(job_dir)
    if name == "finish":
        return [job_dir / "bundle" / "preview.png", job_dir / "bundle" / "manifest.json"]
    if name not in STAGES:
        raise InputError(f"unknown stage {name!r}; one of {', '.join(STAGES)}")
    folder = [job_dir / _FOLDERS[name]] if name in _FOLDERS else []
    return folder + [_record_path(job_dir, name)]


# --------------------------------------------------------------------------- inputs
def input_dir(job_dir: Path) -> Path:
    return Path(job_dir) / "input"


def has_cameras(folder: Path) -> bool:
    """True when the photo folder carries cameras (transforms file or COLMAP model)."""
    from .photoset import TRANSFORMS_NAMES, find_colmap_model

    folder = Path(folder)
    return any((folder / n).is_file() for n in TRANSFORMS_NAMES) or find_colmap_model(folder) is not None


def load_photoset(job_dir: Path, *, keep_dropped: bool = False):
    """The job's calibrated ``PhotoSet``: the input's own cameras, else the calibrate stage's,
    without the views the reconstruct stage left out (no foreground) unless ``keep_dropped``."""
    photoset = _calibrated_photoset(job_dir)
    recon = Path(job_dir) / "reconstruct" / "reconstruct.json"
    if keep_dropped or not recon.is_file():
        return photoset
    return photoset.without(json.loads(recon.read_text()).get("views_dropped") or [])


def _calibrated_photoset(job_dir: Path):
    from .photoset import load_transforms, open_photoset

    calib = Path(job_dir) / "calibrate" / "transforms.json"
    if not has_cameras(input_dir(job_dir)) and calib.is_file():
        try:
            return load_transforms(calib).require_images()  # file_path: ../input/<photo>
        except InputError as first:
            try:  # calibrated by an earlier treecore: file_path relative to input/
                return load_transforms(calib, image_root=input_dir(job_dir)).require_images()
            except InputError:
                raise first from None
    return open_photoset(input_dir(job_dir)).require_images()


def load_views(job_dir: Path, photoset, indices: Optional[list] = None) -> tuple[list, list]:
    """Alpha and pure-foreground colour per view: from RGBA photos, else the matte stage.

    Returns alphas (h, w) float32 and colours (h, w, 3) float32 straight C_f, for the views
    ``indices`` (default all).
    """
    from .imageio import is_matte, read_image
    from .photoset import read_rgba

    matte = Path(job_dir) / "matte"
    alphas, colours = [], []
    chosen = photoset.views if indices is None else [photoset.views[k] for k in indices]
    for view in chosen:
        rgb, alpha = read_rgba(view)
        if not is_matte(alpha):
            name = view.camera.name
            a_path, f_path = matte / f"{name}.alpha.png", matte / f"{name}.fg.png"
            if not a_path.is_file():
                raise InputError(f"{view.image_path}: the photo carries no matte (no alpha channel, or "
                                 f"one opaque everywhere) and has none from the matte stage "
                                 f"({a_path.name}); run the matte stage first")
            alpha = read_image(a_path)[:, :, 0]
            rgb = read_image(f_path)[:, :, :3] if f_path.is_file() else rgb
        if alpha.shape != (view.camera.height, view.camera.width):
            raise InputError(f"{view.image_path}: alpha is {alpha.shape[1]}x{alpha.shape[0]}, "
                             f"the camera {view.camera.width}x{view.camera.height}")
        alphas.append(np.ascontiguousarray(alpha, np.float32))
        colours.append(np.ascontiguousarray(rgb, np.float32))
    return alphas, colours


def needs_matte(photoset) -> list:
    """Views whose image carries no matte: no alpha channel, or one opaque everywhere
    (``treecore.imageio.is_matte``; only those photos are decoded)."""
    from .imageio import image_info, is_matte
    from .photoset import read_rgba

    return [v for v in photoset.views
            if image_info(v.image_path)[2] not in (2, 4) or not is_matte(read_rgba(v)[1])]


# --------------------------------------------------------------------------- stages
def _calibrate(job_dir: Path, params, progress: Progress) -> StageResult:
    folder = input_dir(job_dir)
    if has_cameras(folder):
        _warn_of_photos_without_cameras(folder)
        return StageResult("calibrate", skipped=True, reason="cameras given with the photos")
    from .calibration import calibrate_folder

    with atomic_dir(Path(job_dir) / "calibrate") as tmp:
        info = calibrate_folder(folder, tmp, params.calibrate, progress=progress)
    return StageResult("calibrate", info=info)


def _warn_of_photos_without_cameras(folder: Path) -> None:
    """A warning naming the photos beside those the cameras of ``folder`` name (in the folders
    those lie in, ``folder`` itself or ``images/``, say) that they do not: added after
    ``treecore calibrate F --out F``, they are not used, and were left out without a word.
    Those that calibration could not register (its transforms.json lists them) are named as
    such."""
    import os

    from .photoset import is_trimap_name, list_photos, open_photoset

    views = open_photoset(folder).views
    named = {os.path.realpath(v.image_path) for v in views}
    folders = {os.path.realpath(folder)} | {os.path.dirname(p) for p in named}
    left = [p for where in sorted(folders) for p in list_photos(Path(where))
            if not is_trimap_name(p.name) and os.path.realpath(p) not in named]
    if not left:
        return
    unregistered = _unregistered(folder)
    failed = [p.name for p in left if p.name in unregistered]
    added = [os.path.relpath(p, os.path.realpath(folder)) for p in left if p.name not in unregistered]
    if failed:
        log.warning("%s: %d photo(s) did not register when it was calibrated and are not used: "
                    "%s", folder, len(failed), _some(failed))
    if added:
        log.warning("%s: %d photo(s) that its cameras do not name are not used: %s (calibrate "
                    "the folder again to use them)", folder, len(added), _some(added))


def _unregistered(folder: Path) -> set:
    """The photo names a treecore calibration of ``folder`` could not register (its
    transforms file's ``treecore.unregistered``), else an empty set."""
    from .jsonio import read_json
    from .photoset import TRANSFORMS_NAMES

    for name in TRANSFORMS_NAMES:
        if (Path(folder) / name).is_file():
            meta = read_json(Path(folder) / name)
            info = meta.get("treecore") if isinstance(meta, dict) else None
            found = info.get("unregistered") if isinstance(info, dict) else None
            return {n for n in found if isinstance(n, str)} if isinstance(found, list) else set()
    return set()


def _some(names: list[str], limit: int = 8) -> str:
    return ", ".join(names[:limit]) + (" ..." if len(names) > limit else "")


def _matte(job_dir: Path, params, progress: Progress) -> StageResult:
    photoset = load_photoset(job_dir)
    todo = needs_matte(photoset)
    if not todo:
        return StageResult("matte", skipped=True, reason="photos carry alpha")
    from .matting import matte_folder

    with atomic_dir(Path(job_dir) / "matte") as tmp:
        info = matte_folder([(v.camera.name, v.image_path) for v in todo], tmp, params.matte,
                            progress=progress)
    return StageResult("matte", info=info if isinstance(info, dict) else {"photos": len(todo)})


def _no_cell_left(folder: Path, rp, skips: dict) -> InputError:
    """The error of a reconstruction that kept no cell, naming what took the last ones: the
    cutoff (a setting), a scene box the user gave, else the photos' alpha."""
    carved, init, over, cut = (int(skips.get(k, 0)) for k in (
        "cells_carved", "cells_removed_by_init", "cells_over_cutoff_at_init", "cells_removed_by_cutoff"))
    if over and rp.cutoff < 1.0:
        why = (f"the cutoff {rp.cutoff:g} (reconstruct.cutoff, --cutoff) took the last cells, each more "
               f"transparent than it (none less than t_floor {rp.t_floor:g}): a higher cutoff or a lower "
               "t_floor keeps them")
    elif rp.grid.box_min is not None:
        why = (f"the scene box {list(rp.grid.box_min)} to {list(rp.grid.box_max)} (reconstruct.grid) "
               "holds none of the foreground the photos see")
    elif cut:  # emptied while solving: seen through (background), or past a cutoff below 1
        why = (f"the solve emptied the last {cut}: the photos see their background through them, or "
               f"they ended more transparent than the cutoff {rp.cutoff:g} (reconstruct.cutoff)")
    else:
        why = "the alpha images hold no consistent foreground"
    return InputError(f"{folder}: reconstruction left no cell ({carved} carved by background pixels, "
                      f"{init} emptied by the first estimate, {over} of them for the cutoff, {cut} by "
                      f"the cutoff after solving): {why}")


def _automatic_mattes_hint(job_dir: Path) -> str:
    """"; 66 photo(s) were matted automatically ..." when the matte stage ran without a
    user trimap for some photos, else "": what a user can do about masks that disagree."""
    try:  # (its photos are those the stage matted: not those that brought their alpha)
        photos = json.loads((Path(job_dir) / "matte" / "manifest.json").read_text())["photos"]
    except (OSError, ValueError, KeyError, TypeError):
        return ""
    auto = [n for n, info in photos.items() if not (info or {}).get("user_trimap")]
    if not auto:
        return ""
    return (f"; {len(auto)} photo(s) were matted automatically (no trimap beside them), which "
            "can take a cluttered background (a room, the ground) for the tree or the tree for "
            "background: look at the mattes (treecore matte PHOTOS --out DIR) and give a "
            "<name>.trimap.png beside such photos")


def _reconstruct(job_dir: Path, params, progress: Progress) -> StageResult:
    from .opacity import reconstruct, views_without_foreground

    photoset = load_photoset(job_dir, keep_dropped=True)
    alphas, colours = load_views(job_dir, photoset)
    rp = params.reconstruct
    empty = views_without_foreground(alphas, rp.carve_alpha)
    dropped = []
    if empty and len(empty) <= params.drop_empty_views * len(photoset) and len(photoset) - len(empty) >= 2:
        dropped = [photoset.views[k].camera.name for k in empty]
        log.warning("%s: %d of %d views hold no foreground and are left out: %s", input_dir(job_dir),
                    len(empty), len(photoset), ", ".join(dropped[:8]))
        photoset = photoset.without(dropped)
        alphas = [a for k, a in enumerate(alphas) if k not in empty]
        colours = [c for k, c in enumerate(colours) if k not in empty]
    try:
        rec = reconstruct(photoset.cameras, alphas, colours, rp, progress=progress)
    except InputError as exc:  # about the scene as a whole (no scene box, an empty hull): say whose
        hint = _automatic_mattes_hint(job_dir) if isinstance(exc, EmptyHullError) else ""
        raise InputError(f"{input_dir(job_dir)}: {exc}{hint}") from None
    rec.skips["views_dropped_without_foreground"] = len(dropped)
    if len(rec.grid) == 0:
        raise _no_cell_left(input_dir(job_dir), rp, rec.skips)
    with atomic_dir(Path(job_dir) / "reconstruct") as tmp:
        rec.grid.save(tmp / "grid.npz")
        np.save(tmp / "colour.npy", rec.colour)
        np.save(tmp / "t_init.npy", rec.t_init)
        if rec.hull is not None:
            np.save(tmp / "hull.npy", rec.hull)
        if rec.subcell is not None:
            np.save(tmp / "subcell.npy", rec.subcell)
        final = [h for h in rec.history if h["iteration"] == "final"]
        info = {"cells": len(rec.grid), "level": rec.grid.level,
                "fit_error": final[-1]["fit_error"] if final else None,
                "history": rec.history, "skips": rec.skips, "timings": rec.timings,
                "working_sizes": rec.working_sizes, "views_dropped": dropped,
                "subcell_history": rec.subcell_history,
                "params": rp.model_dump(mode="json")}
        write_json(tmp / "reconstruct.json", info)
        if params.cutoff_strip:
            write_cutoff_strip(tmp / "cutoff_strip.png", photoset.cameras, alphas, colours, rp,
                               background=params.render.background)
    return StageResult("reconstruct", info={k: info[k] for k in ("cells", "level", "fit_error", "skips",
                                                                 "views_dropped")})


def write_cutoff_strip(path: Path, cameras, alphas, colours, rp, cutoffs=(0.9, 0.94, 1.0),
                       background=(1.0, 1.0, 1.0)) -> None:
    """Fig. 10: volume renders of the first view (over ``background``, RGB in [0, 1]) at each
    transparency cutoff."""
    from .imageio import write_image
    from .opacity import reconstruct
    from .render import over_background, render_volume

    tiles = []
    for cutoff in cutoffs:
        rec = reconstruct(cameras, alphas, colours, rp.model_copy(update={"cutoff": cutoff}))
        rgba = render_volume(rec.grid, rec.colour, cameras[0], weighted=rp.update == "weighted",
                             t_floor=rp.t_floor, hull=rec.hull, subcell=rec.subcell)
        tiles.append(over_background(rgba, background))
    write_image(path, np.concatenate(tiles, axis=1))


def _load_recorded(job_dir: Path, name: str) -> Optional[np.ndarray]:
    """reconstruct/<name>.npy written by the reconstruct stage, or None (not recorded)."""
    path = Path(job_dir) / "reconstruct" / f"{name}.npy"
    return np.load(path, allow_pickle=False) if path.is_file() else None


def load_hull(job_dir: Path) -> Optional[np.ndarray]:
    """The cells' sub-cell hull bits written by the reconstruct stage, or None (not recorded)."""
    return _load_recorded(job_dir, "hull")


def load_subcell(job_dir: Path) -> Optional[np.ndarray]:
    """The cells' sub-cell density factors written by the reconstruct stage, or None."""
    return _load_recorded(job_dir, "subcell")


def load_reconstruction(job_dir: Path):
    """(grid, colour, info) written by the reconstruct stage."""
    from .grid import Grid

    folder = Path(job_dir) / "reconstruct"
    if not (folder / "grid.npz").is_file():
        raise InputError(f"{job_dir}: no reconstruction yet (run the reconstruct stage)")
    info = json.loads((folder / "reconstruct.json").read_text())
    return Grid.load(folder / "grid.npz"), np.load(folder / "colour.npy"), info


def _pack(job_dir: Path, params, progress: Progress) -> StageResult:
    from .bundle import base_manifest, write_cells
    from .packing import pack, write_packed
    from .photoset import view_orientations
    from .report import write_report

    progress(0, 4)  # steps: the cells and the report, pack, the levels of detail, the atlases written
    photoset = load_photoset(job_dir)
    grid, colour, recon = load_reconstruction(job_dir)
    manifest = base_manifest(grid, photoset.cameras, orientations=view_orientations(photoset.views))
    manifest["reconstruct"] = {"update": recon["params"]["update"], "t_floor": recon["params"]["t_floor"],
                               "cutoff": recon["params"]["cutoff"], "fit_error": recon["fit_error"],
                               "history": recon["history"], "skips": recon["skips"],
                               "working_sizes": recon.get("working_sizes", []),
                               "subcell_history": recon.get("subcell_history", []),
                               "timings": recon["timings"]}
    t_init = np.load(Path(job_dir) / "reconstruct" / "t_init.npy")
    textures = load_textures(job_dir, len(photoset))
    invisible = textures.n_invisible
    manifest["reconstruct"]["skips"]["textures_not_made_for_invisible_cells"] = invisible

    def pack_and_write(folder: Path):
        # packing (numba, nogil) and then the atlases' PNG encoding (OpenImageIO releases the
        # GIL) run beside the cells and the report, which need neither
        packed = pack(textures)
        return packed, pool.submit(write_packed, packed, folder)

    # (leaving the block waits for the pool's threads first, then commits or discards the folder)
    with atomic_dir(Path(job_dir) / "bundle") as tmp, ThreadPoolExecutor(max_workers=2) as pool:
        packing = pool.submit(pack_and_write, tmp / "textures")
        write_cells(tmp, grid, colour, load_hull(job_dir), load_subcell(job_dir))
        manifest["textures"] = None                        # its place in the manifest, filled below
        manifest["report"] = write_report(tmp / "report", grid, t_init, recon["history"])
        progress(1, 4)
        strip = Path(job_dir) / "reconstruct" / "cutoff_strip.png"
        if strip.is_file():
            shutil.copy2(strip, tmp / "report" / "cutoff_strip.png")
            manifest["report"]["cutoff_strip"] = "report/cutoff_strip.png"  # cutoffs 0.9, 0.94, 1.0
        packed, atlases = packing.result()
        progress(2, 4)
        # levels of detail (treecore.lod, issue 7): coarser billboards for distant views, lod/
        from .lod import build_lod, write_lod
        manifest["lod"] = write_lod(tmp / "lod", build_lod(grid, textures, photoset.cameras, packed=packed))
        progress(3, 4)
        manifest["textures"] = {**atlases.result(), "folder": "textures", "pairs_without_texture": invisible}
        write_json(tmp / "manifest.json", manifest)  # finalise_bundle adds the stage records
    progress(4, 4)
    return StageResult("pack", info={"cells": len(grid), "packed_fraction": packed.packed_fraction,
                                     "atlas_bytes": packed.nbytes,
                                     "lod_levels": len(manifest["lod"]["levels"])})  # the finest included


def _stage_records(job_dir: Path) -> dict:
    """Results of the stages run so far, as recorded in job/stages/<name>.json."""
    out = {}
    for name in STAGES:
        path = _record_path(job_dir, name)
        if path.is_file():
            out[name] = json.loads(path.read_text())
    return out


def _preview(job_dir: Path, params, progress: Progress) -> StageResult:
    """An orbit preview of the bundle, and the bundle re-rendered from a few input views
    against their photos (the fit of the finished asset, as the manifest reports it)."""
    from .imageio import write_image
    from .render import render_preview

    size, mode = params.preview_size, params.render.mode
    rgba = render_preview(Path(job_dir) / "bundle", width=size, height=size, mode=mode,
                          guide=params.render.guide)
    progress(1, 1 + PREVIEW_FIT_VIEWS)
    fit = input_view_fit(job_dir, mode, lambda k: progress(1 + k, 1 + PREVIEW_FIT_VIEWS))
    with atomic_dir(Path(job_dir) / "preview") as tmp:
        write_image(tmp / "preview.png", rgba)
    return StageResult("preview", info={"size": [size, size], "mode": mode, "guide": params.render.guide,
                                        "input_view_fit": fit})


PREVIEW_FIT_VIEWS = 3
"""Input views the preview stage re-renders to measure the bundle's fit."""
PREVIEW_FIT_MAX_PX = 512
"""They are rendered, and their photos resampled, at most this many pixels across."""


def input_view_fit(job_dir: Path, mode: str, progress: Callable[[int], None]) -> dict:
    """Alpha MAE and RGB PSNR over white of the bundle rendered from up to
    ``PREVIEW_FIT_VIEWS`` evenly spaced input views, against their photos (alpha and C_f),
    both at most ``PREVIEW_FIT_MAX_PX`` across. These are training views: the figure says
    how well the asset reproduces its photos, not how it looks from elsewhere."""
    from .bundle import load_bundle
    from .metrics import alpha_mae, psnr_over_white
    from .render import render_bundle
    from .resample import resample_photo

    bundle = load_bundle(Path(job_dir) / "bundle")
    photoset = load_photoset(job_dir)
    n = len(photoset)
    picks = np.unique(np.linspace(0, n - 1, min(PREVIEW_FIT_VIEWS, n)).round().astype(int)).tolist()
    alphas, colours = load_views(job_dir, photoset, picks)
    maes, psnrs, sides = [], [], []
    for k, (view_index, alpha, colour) in enumerate(zip(picks, alphas, colours)):
        full = photoset.cameras[view_index]
        scale = min(1.0, PREVIEW_FIT_MAX_PX / max(full.width, full.height))
        cam, alpha, colour = resample_photo(full, alpha, colour, scale)
        sides.append(max(cam.width, cam.height))
        ref = np.concatenate([colour, alpha[:, :, None]], axis=2)
        img = render_bundle(bundle, cam, mode=mode)
        maes.append(alpha_mae(img, ref))
        psnrs.append(psnr_over_white(img, ref))
        progress(k + 1)
    return {"views": [photoset.cameras[i].name for i in picks], "size_px": max(sides),
            "alpha_mae": round(float(np.mean(maes)), 5), "psnr_over_white_db": round(float(np.mean(psnrs)), 3)}


def finalise_bundle(job_dir: Path) -> Path:
    """Complete ``job/bundle`` once every stage has run: copy the preview in as
    ``preview.png`` and write the results of all stages into ``manifest.stages``. Each file is
    replaced atomically; running it again gives the same bundle. Returns the bundle folder."""
    bundle = Path(job_dir) / "bundle"
    if not (bundle / "manifest.json").is_file():
        raise InputError(f"{job_dir}: no bundle yet (run the pack stage)")
    preview = Path(job_dir) / "preview" / "preview.png"
    if preview.is_file():
        with atomic_file(bundle / "preview.png") as tmp:
            shutil.copy2(preview, tmp)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["stages"] = _stage_records(job_dir)
    write_json(bundle / "manifest.json", manifest)
    return bundle


def view_count(job_dir: Path) -> int:
    """Number of input views of the job (the worker fans textures out over them)."""
    return len(load_photoset(job_dir))


def texture_path(job_dir: Path, k: int) -> Path:
    """The textures of view ``k`` (``ViewTextures.save``)."""
    return Path(job_dir) / "textures" / f"view_{k:04d}.npz"


def textures_view(job_dir: Path, params, view_index: int, progress: Optional[Progress] = None) -> StageResult:
    """§6 textures of every cell for one input view: textures/view_<k>.npz (one worker task)."""
    from .billboard import generate_view_textures, texture_options

    start = time.perf_counter()
    photoset = load_photoset(job_dir)
    if not 0 <= view_index < len(photoset):
        raise InputError(f"view index {view_index} out of range 0..{len(photoset) - 1}")
    grid, _, _ = load_reconstruction(job_dir)
    alphas, colours = load_views(job_dir, photoset, [view_index])
    vt = generate_view_textures(grid, photoset.cameras[view_index], colours[0], alphas[0], params.textures,
                                **texture_options(params.textures), hull=load_hull(job_dir),
                                subcell=load_subcell(job_dir))
    vt.save(texture_path(job_dir, view_index))
    if progress:
        progress(1, 1)
    return StageResult(f"textures[{view_index}]", seconds=round(time.perf_counter() - start, 4),
                       info={"cells_textured": int(vt.valid.sum())})


def _textures(job_dir: Path, params, progress: Progress) -> StageResult:
    """Textures of the views not done yet (all of them in-process; the rest after a fan-out)."""
    from .billboard import generate_textures, texture_options

    photoset = load_photoset(job_dir)
    missing = [k for k in range(len(photoset)) if not texture_path(job_dir, k).is_file()]
    if missing:
        grid, _, _ = load_reconstruction(job_dir)
        alphas, colours = load_views(job_dir, photoset, missing)
        tex = generate_textures(grid, [photoset.cameras[k] for k in missing], colours, alphas,
                                params.textures, progress=progress, **texture_options(params.textures),
                                hull=load_hull(job_dir),
                                subcell=load_subcell(job_dir))
        for i, k in enumerate(missing):
            tex.view(i).save(texture_path(job_dir, k))
    return StageResult("textures", info={"views": len(photoset), "views_computed_here": len(missing)})


def load_textures(job_dir: Path, n_views: int):
    """Stack the per-view textures of the textures stage into one ``Textures``."""
    from .billboard.api import Textures, ViewTextures

    views = []
    for k in range(n_views):
        path = texture_path(job_dir, k)
        if not path.is_file():
            raise InputError(f"{job_dir}: textures of view {k} are missing (run the textures stage)")
        views.append(ViewTextures.load(path))
    return Textures.stack(views)


_STAGE_FUNCTIONS: dict[str, Callable[[Path, object, Progress], StageResult]] = {
    "calibrate": _calibrate,
    "matte": _matte,
    "reconstruct": _reconstruct,
    "textures": _textures,
    "pack": _pack,
    "preview": _preview,
}


def record(job_dir: Path, result: StageResult) -> None:
    """Keep a stage's result in job/stages/<name>.json (the bundle manifest gathers them)."""
    path = _record_path(job_dir, result.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, result.to_json())


def _record_path(job_dir: Path, name: str) -> Path:
    return Path(job_dir) / "stages" / f"{name}.json"


def run_all(job_dir: Path, params, progress: Optional[Callable[[str, int, int], None]] = None,
            stages: tuple = STAGES) -> list[StageResult]:
    """Run the stages in order in-process (the CLI's ``run``); each result is recorded."""
    results = []
    for name in stages:
        cb = (lambda d, t, _n=name: progress(_n, d, t)) if progress else None
        result = run(name, job_dir, params, cb)
        record(job_dir, result)
        results.append(result)
    return results
