"""Levels of detail of the billboard cloud: the paper's "multi-level rendering" (§8).

Coarser billboards are built from the recursive grid's hierarchy: the 27 children of a cell
(3 x 3 x 3, the non-empty ones) merge into their parent, for views from far away, where a
finest cell covers a pixel or two and its M x M texels are heavily minified.

Parent opacity (choice)
    t_parent = (prod over its children of t_child) ** (1/9), empty children counting t = 1.
    A ray crossing the parent along an axis crosses 3 of the 27 children, one column of 9;
    this is the geometric mean of the 9 columns' transmittances (the mean of q = log t per
    unit length, times the parent's path length). It is the exact inverse of
    ``Grid.subdivide`` (a parent splits into 27 children of t ** (1/3)). The often quoted
    1 - prod(t) ** (1/3) would triple the optical depth. The opacity is carried in the LOD
    files for engines and reports; the rendered appearance comes from the textures.

Parent textures
    For every input view, the parent's M x M texture is its children's textures composited
    as that view saw them: the children's billboards (footprints in the view's image, the same
    geometry as texture generation and the compositor) are splatted back to front with the
    over operator onto a 3M x 3M canvas spanning the parent's billboard, then box filtered
    3 x 3 (premultiplied) to M x M. A parent has a texture for a view when every drawable
    child has one or is hidden in that view (its texture culled as occluded), and at least one
    has one (else, for a parent that no view sees whole, when any child has one); it is hidden
    itself when all its children are.
    Level k - 2 is built from level k - 1 the same way.

Switching rule (shared by the CPU compositor ``render_lod`` and the WebGL viewer)
    Going from the coarsest level down, a cell of a coarse level is drawn, in place of all
    its descendants, when its projected edge ``fx * edge / depth`` (pixels, depth the camera
    depth of its centre) is at most ``texel_px * M``: its texels are then no larger than
    ``texel_px`` pixels (default 1), so the finer levels' texels would be minified by 3x and
    more, below the pixel. Otherwise its children are considered; finest cells are drawn
    when no ancestor is. A cell behind the camera never stands for its descendants.
"""
from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Sequence, Union

import numba
import numpy as np

from .billboard.api import Textures
from .camera import Camera
from .errors import DAMAGED_NPZ, InputError
from .grid import Grid
from .jsonio import write_json
from .paths import atomic_dir, path_in
from .packing.api import Packed, entry_name, pack, read_bundle_packed, textures_key, unpack, write_packed
from .render.billboards import ALPHA_BLEND, TEXEL_SPREAD

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
DEFAULT_TEXEL_PX = 1.0
"""Largest size of a coarse level's texel on screen, pixels, before a finer level is used."""
DEFAULT_COARSE_LEVELS = 2


@dataclass
class LodLevel:
    """The cells of one level of the hierarchy and their billboard textures.

    level : grid level (3**level cells per axis)
    coords : np.ndarray [shape=(m, 3), dtype=int32], cell indices at that level
    t : np.ndarray [shape=(m,), dtype=float32, range (0, 1]], transparency
    packed : Packed, textures of the m cells for every input view
    parent : np.ndarray [shape=(m,), dtype=int32], index of each cell's parent in the next
        coarser level, -1 at the coarsest level
    """

    level: int
    coords: np.ndarray
    t: np.ndarray
    packed: Packed
    parent: np.ndarray
    box_min: np.ndarray
    side: float

    @property
    def cell_size(self) -> float:
        return self.side / 3 ** self.level

    def __len__(self) -> int:
        return len(self.t)

    def centres(self) -> np.ndarray:
        """Cell centres, world units, float64 (m, 3) (as ``Grid.centres``)."""
        return self.box_min + (self.coords + 0.5) * self.cell_size


@dataclass
class Lod:
    """Levels finest first: ``levels[0]`` is the bundle's own cells and textures.

    tree_centre : np.ndarray [shape=(3,), dtype=float64]: mean of the finest cells' centres,
        the origin of view directions for every level (as the compositor's "tree" selection)
    """

    levels: list[LodLevel]
    tree_centre: np.ndarray
    texel_px: float = DEFAULT_TEXEL_PX
    stats: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- building
def merge_transparency(t_children: np.ndarray, parent_of: np.ndarray, n_parents: int) -> np.ndarray:
    """t_parent = prod(t_children) ** (1/9) per parent (see the module docstring).

    t_children : (m,) float32 in (0, 1]; parent_of : (m,) int parent index; returns (n_parents,)
    float32 in (0, 1].
    """
    q = np.zeros(n_parents, np.float64)
    np.add.at(q, parent_of, np.log(np.clip(t_children.astype(np.float64), 1e-30, 1.0)))
    return np.exp(q / 9.0).astype(np.float32)


def _hierarchy(coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Parents of cells: (parent_coords (p, 3), parent_of (m,), start (p + 1,), kids (m,))."""
    pc = coords.astype(np.int64) // 3
    parents, parent_of = np.unique(pc, axis=0, return_inverse=True)
    parent_of = parent_of.reshape(-1).astype(np.int64)
    kids = np.argsort(parent_of, kind="stable").astype(np.int64)
    start = np.zeros(len(parents) + 1, np.int64)
    np.cumsum(np.bincount(parent_of, minlength=len(parents)), out=start[1:])
    return parents.astype(np.int32), parent_of, start, kids


def _coarser(child: LodLevel, child_tex: Textures, cameras: Sequence[Camera]) -> tuple[LodLevel, Textures]:
    from ._lod_kernels import _parent_textures
    from .render.billboards import screen_rects

    parents, parent_of, start, kids = _hierarchy(child.coords)
    n_views = len(cameras)
    size = child_tex.size
    area = child_tex.billboard == "area"
    m_p = len(parents)
    box_min, side, level = child.box_min, child.side, child.level - 1
    p_size = side / 3 ** level
    p_centres = box_min + (parents + 0.5) * p_size
    c_centres = child.centres()
    rgba = np.zeros((n_views, m_p, size, size, 4), np.uint8)
    n_valid = np.zeros((n_views, m_p), np.int32)
    n_kids = np.zeros((n_views, m_p), np.int32)

    def view(v: int) -> None:  # writes only view v's rows of rgba, n_valid and n_kids
        c_rect, c_depth, c_ok = screen_rects(c_centres, child.cell_size, cameras[v], area)
        p_rect, _, p_ok = screen_rects(p_centres, p_size, cameras[v], area)
        _parent_textures(c_rect, c_depth, c_ok, np.ascontiguousarray(child_tex.valid[v], np.uint8),
                         np.ascontiguousarray(child_tex.rgba[v]), p_rect, p_ok, start, kids,
                         rgba[v], n_valid[v], n_kids[v])

    # views in threads (the kernel releases the GIL), as the textures are made
    with ThreadPoolExecutor(max_workers=max(1, min(n_views, numba.get_num_threads()))) as pool:
        list(pool.map(view, range(n_views)))
    # children hidden in a view (their textures culled as occluded) are accounted for there
    n_hidden = np.stack([np.bincount(parent_of[child_tex.occluded[v]], minlength=m_p)
                         for v in range(n_views)]).astype(np.int32)
    whole = (n_valid + n_hidden == n_kids) & (n_valid > 0)
    valid = np.where(whole.any(axis=0)[None, :], whole, n_valid > 0)
    occluded = (n_hidden == n_kids) & (n_kids > 0)
    rgba[~valid] = 0
    tex = Textures(rgba, valid, getattr(child_tex, "mode", "paper"), billboard=child_tex.billboard,
                   occluded=occluded)
    t = merge_transparency(child.t, parent_of, m_p)
    child.parent = parent_of.astype(np.int32)
    lvl = LodLevel(level, parents, t, pack(tex), np.full(m_p, -1, np.int32), box_min, side)
    return lvl, tex


def build_lod(grid: Grid, textures: Union[Textures, Packed], cameras: Sequence[Camera], *,
              coarse_levels: int = DEFAULT_COARSE_LEVELS, min_level: int = 1,
              packed: Optional[Packed] = None) -> Lod:
    """Coarser levels of the billboard cloud from the finest cells and their textures.

    Parameters
    ----------
    grid : the bundle's grid (finest cells, ``grid.coords``, ``grid.t``)
    textures : Textures [shape=(n_views, m, M, M, 4)] or Packed of the same m cells
    cameras : the n_views input cameras the textures were made from
    coarse_levels : how many levels above the finest to build (fewer when the grid is shallow)
    min_level : the coarsest level built (level 0 is one cell: no use for a billboard cloud)
    packed : ``pack(textures)`` when the caller has it already (Textures given): not packed again

    Returns
    -------
    Lod, finest level first; ``levels[0].packed`` is the given textures (packed).

    Raises
    ------
    InputError when the textures do not match the grid or the cameras.
    """
    if not isinstance(textures, (Textures, Packed)):
        raise InputError(f"textures must be Textures or Packed, got {type(textures).__name__}")
    tex = textures
    if tex.n_cells != len(grid):
        raise InputError(f"textures are for {tex.n_cells} cells, the grid holds {len(grid)}")
    if tex.n_views != len(cameras):
        raise InputError(f"textures are for {tex.n_views} views, {len(cameras)} cameras given")
    if coarse_levels < 0:
        raise InputError(f"coarse_levels must be >= 0, got {coarse_levels}")
    if isinstance(textures, Packed):
        packed0 = textures
    elif packed is not None:
        if packed.valid.shape != textures.valid.shape or packed.size != textures.size:
            raise InputError(f"packed textures are {packed.valid.shape} of size {packed.size}, "
                             f"the textures {textures.valid.shape} of size {textures.size}")
        packed0 = packed
    else:
        packed0 = pack(textures)
    finest = LodLevel(grid.level, np.ascontiguousarray(grid.coords, np.int32),
                      np.ascontiguousarray(grid.t, np.float32), packed0,
                      np.full(len(grid), -1, np.int32), np.asarray(grid.box_min, np.float64),
                      float(grid.side))
    levels = [finest]
    cur = finest
    cur_tex = unpack(textures) if isinstance(textures, Packed) and coarse_levels else textures
    while len(levels) <= coarse_levels and cur.level - 1 >= min_level and len(cur):
        cur, cur_tex = _coarser(cur, cur_tex, cameras)
        levels.append(cur)
        log.info("LOD level %d: %d cells, %d RGB + %d alpha slots", cur.level, len(cur),
                 len(cur.packed.rgb), len(cur.packed.alpha))
    centre = grid.centres().mean(axis=0) if len(grid) else grid.box_min + grid.side / 2
    return Lod(levels, np.asarray(centre, np.float64),
               stats={"cells": [len(lv) for lv in levels], "levels": [lv.level for lv in levels]})


# ----------------------------------------------------------------------------- files
def write_lod(folder: Union[str, Path], lod: Lod, *, name: Optional[str] = None) -> dict:
    """Write the coarse levels into ``folder`` (``level_<k>/cells.npz`` + ``level_<k>/textures/``)
    and the finest level's parent indices (``level_<L>.npz``); returns the manifest entry
    (paths relative to the bundle folder, i.e. ``folder``'s parent, where the folder is
    called ``name``: ``folder.name`` unless it is written under a temporary name)."""
    folder = Path(folder)
    name = name or folder.name
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for k, lv in enumerate(lod.levels):
        rel = f"{name}/level_{lv.level}"
        if k == 0:
            np.savez_compressed(folder / f"level_{lv.level}.npz", parent=lv.parent.astype(np.int32))
            entries.append({"level": lv.level, "cells": len(lv), "cell_size": lv.cell_size,
                            "parents": f"{rel}.npz", "textures": None})
            continue
        sub = folder / f"level_{lv.level}"
        sub.mkdir(exist_ok=True)
        np.savez_compressed(sub / "cells.npz", coords=lv.coords.astype(np.int32),
                            t=lv.t.astype(np.float32), parent=lv.parent.astype(np.int32))
        tex_entry = write_packed(lv.packed, sub / "textures")
        entries.append({"level": lv.level, "cells": len(lv), "cell_size": lv.cell_size,
                        "cells_file": f"{rel}/cells.npz",
                        "textures": {**tex_entry, "folder": f"{rel}/textures"}})
    return {"format_version": FORMAT_VERSION, "texel_px": lod.texel_px,
            "opacity_rule": "t_parent = prod(t_children) ** (1/9)",
            "tree_centre": [float(v) for v in lod.tree_centre], "levels": entries}


def read_lod(bundle) -> Optional[Lod]:
    """The LOD levels of a loaded bundle (``manifest["lod"]``), or None when it has none.

    Raises InputError naming the file when a level's file is unreadable, the manifest
    entry when it is malformed or names a file outside the bundle (``packing.api.read_packed``).
    """
    from .render.billboards import bundle_packed

    entry = bundle.manifest.get("lod")
    if not isinstance(entry, dict):
        return None
    root = Path(bundle.path)
    grid = bundle.grid
    try:
        first = entry["levels"][0]
        (parent0,) = _level_arrays(root, first["parents"], "lod.levels[0].parents", ("parent",))
        levels = [LodLevel(grid.level, grid.coords.astype(np.int32), grid.t.astype(np.float32),
                           bundle_packed(bundle), parent0.astype(np.int32),
                           np.asarray(grid.box_min, np.float64), float(grid.side))]
        for k, e in enumerate(entry["levels"][1:], start=1):
            coords, t, parent = _level_arrays(root, e["cells_file"], f"lod.levels[{k}].cells_file",
                                              ("coords", "t", "parent"))
            key = textures_key(k)
            tex = e["textures"]
            packed = read_bundle_packed(root, tex, key)
            levels.append(LodLevel(int(e["level"]), coords.astype(np.int32), t.astype(np.float32),
                                   packed, parent.astype(np.int32), levels[0].box_min, levels[0].side))
        tree_centre = np.asarray(entry.get("tree_centre", grid.centres().mean(axis=0)), np.float64)
        texel_px = float(entry.get("texel_px", DEFAULT_TEXEL_PX))
        if tree_centre.shape != (3,) or not np.isfinite(tree_centre).all():
            raise ValueError("tree_centre must be 3 finite numbers")
        if not (np.isfinite(texel_px) and texel_px > 0):
            raise ValueError(f"texel_px must be a positive number, got {texel_px}")
        _check_levels(levels)
    except InputError:
        raise  # a level's file, or its textures entry: named where it was found
    except (*DAMAGED_NPZ, IndexError, TypeError) as exc:
        raise InputError(f"{root}: unreadable LOD levels ({exc})") from None
    return Lod(levels, tree_centre, texel_px)


def _level_arrays(root: Path, name, key: str, fields: tuple[str, ...]) -> list[np.ndarray]:
    """The arrays ``fields`` of the .npz file ``name`` (the manifest entry ``key``) in the
    bundle ``root``; InputError naming the file when it cannot be read or lacks one, the
    entry when it names a file outside the bundle (``paths.path_in``)."""
    path = path_in(root, name, entry_name(root, key))
    try:
        with np.load(path, allow_pickle=False) as f:
            return [f[field] for field in fields]
    except DAMAGED_NPZ as exc:
        raise InputError(f"{path}: unreadable LOD level file, {key} ({type(exc).__name__}: {exc})") from None


def _check_levels(levels: list[LodLevel]) -> None:
    """ValueError unless each level's arrays agree (coords (m, 3), t (m,) in [0, 1] as a
    bundle's opacity allows, textures of m cells for the same views) and each cell's parent
    is a cell of the next level (-1 at the coarsest)."""
    for k, lv in enumerate(levels):
        m = len(lv.t)
        if lv.coords.shape != (m, 3) or lv.parent.shape != (m,):
            raise ValueError(f"level {lv.level}: coords {lv.coords.shape} and parent {lv.parent.shape} "
                             f"for {m} cells")
        if not (np.isfinite(lv.t).all() and (lv.t >= 0).all() and (lv.t <= 1).all()):
            raise ValueError(f"level {lv.level}: t outside [0, 1]")
        if (lv.packed.n_cells, lv.packed.n_views) != (m, levels[0].packed.n_views):
            raise ValueError(f"level {lv.level}: textures for {lv.packed.n_cells} cells of "
                             f"{lv.packed.n_views} views, the level has {m} cells")
        n_up = len(levels[k + 1].t) if k + 1 < len(levels) else 0
        if m and n_up and not ((lv.parent >= 0).all() and (lv.parent < n_up).all()):
            raise ValueError(f"level {lv.level}: a parent index outside 0 .. {n_up - 1}")


_LOD_CACHE: dict = {}


def bundle_lod(bundle, *, coarse_levels: int = DEFAULT_COARSE_LEVELS) -> Lod:
    """The bundle's LOD levels: read from ``manifest["lod"]``, else built in memory (cached)."""
    from .render.billboards import bundle_packed

    lod = read_lod(bundle)
    if lod is not None:
        return lod
    mpath = Path(bundle.path) / "manifest.json"
    key = (str(Path(bundle.path).resolve()), mpath.stat().st_mtime_ns if mpath.exists() else 0,
           coarse_levels)
    if key not in _LOD_CACHE:
        _LOD_CACHE.clear()
        _LOD_CACHE[key] = build_lod(bundle.grid, bundle_packed(bundle), bundle.cameras,
                                    coarse_levels=coarse_levels)
    return _LOD_CACHE[key]


def add_lod(bundle_dir: Union[str, Path], *, coarse_levels: int = DEFAULT_COARSE_LEVELS) -> dict:
    """Build the LOD levels of an existing bundle and write them into it (``lod/`` and the
    manifest's ``lod`` entry, replacing any). Returns the entry.

    Whenever the process stops, the bundle is whole: the manifest first drops its old
    entry (a bundle without one builds its levels in memory), ``lod/`` is replaced in one
    rename, and the manifest then gets the new entry."""
    from .bundle import load_bundle
    from .render.billboards import bundle_packed

    bundle_dir = Path(bundle_dir)
    bundle = load_bundle(bundle_dir)
    lod = build_lod(bundle.grid, bundle_packed(bundle), bundle.cameras, coarse_levels=coarse_levels)
    manifest = {k: v for k, v in bundle.manifest.items() if k != "lod"}
    if "lod" in bundle.manifest:
        write_json(bundle_dir / "manifest.json", manifest)
    with atomic_dir(bundle_dir / "lod") as tmp:
        entry = write_lod(tmp, lod, name="lod")
    write_json(bundle_dir / "manifest.json", {**manifest, "lod": entry})
    return entry


# ----------------------------------------------------------------------------- switching
def select_cells(lod: Lod, camera: Camera, *, texel_px: Optional[float] = None) -> list[np.ndarray]:
    """Which cells of which level stand for the tree seen from ``camera`` (the switching rule).

    Returns
    -------
    list of np.ndarray [dtype=int64], one per level of ``lod.levels`` (finest first): the
    indices of the cells drawn at that level. Every finest cell is drawn exactly once, by
    itself or by one ancestor.
    """
    texel_px = lod.texel_px if texel_px is None else float(texel_px)
    if not (np.isfinite(texel_px) and texel_px >= 0):
        raise InputError(f"texel_px must be a number >= 0, got {texel_px}")
    levels = lod.levels
    size = levels[0].packed.size or 1
    limit = texel_px * size
    row = camera.cv_from_world[2]
    covered_above = None          # per cell of the level above: it or an ancestor is drawn
    out: list[Optional[np.ndarray]] = [None] * len(levels)
    for k in range(len(levels) - 1, -1, -1):
        lv = levels[k]
        covered = np.zeros(len(lv), bool) if covered_above is None else covered_above[lv.parent]
        if k == 0:
            drawn = ~covered
        else:
            c = lv.centres()
            depth = row[0] * c[:, 0] + row[1] * c[:, 1] + row[2] * c[:, 2] + row[3]
            with np.errstate(divide="ignore", invalid="ignore"):
                px = camera.fx * lv.cell_size / depth
            drawn = ~covered & (depth > 0) & (px <= limit)
        out[k] = np.flatnonzero(drawn)
        covered_above = covered | drawn
    return out


def render_lod(bundle, camera: Camera, *, lod: Optional[Lod] = None, texel_px: Optional[float] = None,
               background: Optional[Sequence[float]] = None,
               texel_filter: Literal["area", "bilinear"] = "area", texel_spread: float = TEXEL_SPREAD,
               alpha_blend: float = ALPHA_BLEND, parallel: bool = True) -> np.ndarray:
    """The billboard compositor (``treecore.render.billboards``) over mixed levels of detail.

    The cells of ``select_cells`` are composited as one cloud (back to front over all levels,
    finest level's cells first among equal depths), each with its level's edge and textures,
    views chosen from ``lod.tree_centre`` for every level.

    Returns
    -------
    np.ndarray [shape=(h, w, 4), dtype=float32, range [0, 1]]: as ``render_billboards``
    """
    from .render import _kernels as rk
    from .render.billboards import (check_background, check_blend, check_spread, composite, finish,
                                    kernel_slots, nearer_match, pixel_match, screen_rects)

    lod = bundle_lod(bundle) if lod is None else lod
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a treecore Camera, got {type(camera).__name__}")
    if texel_filter not in ("area", "bilinear"):
        raise InputError(f"unknown texel_filter {texel_filter!r}; one of area, bilinear")
    check_spread(texel_spread)
    check_blend(alpha_blend)
    bg = check_background(background)
    picks = select_cells(lod, camera, texel_px=texel_px)
    cams = bundle.cameras
    eyes = np.ascontiguousarray([c.centre for c in cams], np.float64)
    n_views = len(cams)
    h, w = camera.height, camera.width
    out = np.zeros((h, w, 4), np.float32)
    rects, depths, oks, views, weights, rslots, aslots, matches = [], [], [], [], [], [], [], []
    rgb_parts, alpha_parts = [], []
    r_off = a_off = 0
    area = lod.levels[0].packed.billboard == "area"
    for lv, idx in zip(lod.levels, picks):
        pk = lv.packed
        if len(idx) and n_views:
            centres = np.ascontiguousarray(lv.centres()[idx])
            rect, depth, ok = screen_rects(centres, lv.cell_size, camera, area)
            has = np.ascontiguousarray(pk.valid[:, idx], np.uint8)
            view_of = np.empty((len(idx), 2), np.int32)
            weight = np.empty((len(idx), 2), np.float32)
            rk._choose_views(centres, eyes, lod.tree_centre, np.ascontiguousarray(camera.centre),
                             False, has, view_of, weight)
            rs, as_ = kernel_slots(pk.valid[:, idx], pk.rgb_slot[:, idx], pk.alpha_slot[:, idx], r_off, a_off)
            matches.append(nearer_match(view_of, weight, pixel_match(camera, cams, pk.working_scale)))
            rects.append(rect), depths.append(depth), oks.append(ok), views.append(view_of)
            weights.append(weight)
            rslots.append(rs)
            aslots.append(as_)
        rgb_parts.append(pk.rgb)
        alpha_parts.append(pk.alpha)
        r_off += len(pk.rgb)
        a_off += len(pk.alpha)
    if rects:
        size = lod.levels[0].packed.size
        rgb = np.concatenate(rgb_parts) if r_off else np.zeros((1, size, size, 3), np.uint8)
        alpha = np.concatenate(alpha_parts) if a_off else np.zeros((1, size, size), np.uint8)
        rect, depth, ok = np.concatenate(rects), np.concatenate(depths), np.concatenate(oks)
        view_of, weight = np.concatenate(views), np.concatenate(weights)
        rgb_slot = np.ascontiguousarray(np.concatenate(rslots, axis=1), np.int32)
        alpha_slot = np.ascontiguousarray(np.concatenate(aslots, axis=1), np.int32)
        composite(out, np.ascontiguousarray(rect), depth, ok, view_of, weight, rgb_slot, alpha_slot,
                  np.ascontiguousarray(rgb), np.ascontiguousarray(alpha), texel_filter == "area",
                  texel_spread, np.concatenate(matches), alpha_blend, parallel)
    return finish(out, bg)


def describe(lod: Lod) -> str:
    """One line: the levels and their cell counts."""
    return ", ".join(f"level {lv.level}: {len(lv)} cells" for lv in lod.levels)


__all__ = ["Lod", "LodLevel", "build_lod", "write_lod", "read_lod", "bundle_lod", "add_lod",
           "select_cells", "render_lod", "merge_transparency", "DEFAULT_TEXEL_PX"]
