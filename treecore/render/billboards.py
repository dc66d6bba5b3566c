"""Billboard compositor (paper §6, "View-dependent rendering"): offline CPU, numba.

Cells are sorted back to front for the new camera (camera depth of the centre). Each gets
a camera-facing billboard: the square of the cell's edge centred on the cell centre,
parallel to the new camera's image plane (edges along its right and up axes, as in texture
generation), splatted over the pixels whose centres fall in its projected rectangle. Its
colour blends the textures of the two input views closest in direction to the new view.

View choice (ALGORITHM.md **choice**): by default the directions are taken from the tree
centre (the mean of the cell centres) to the camera centres, as one would pick the two
closest cameras for the whole tree (Debevec et al. 1996); ``view_selection="cell"`` takes
them from each cell's centre instead. The weights are the unstructured lumigraph's
(Buehler et al. 2001) with k = 2 and angles as penalties: r_i = (1 - p_i / p_3) / p_i over
the three closest views, normalised, so an input view is reproduced exactly and a view
leaves the blend with weight 0 when a third one overtakes it. A cell without a texture for
a view (out of that view's frame) uses the next closest view that has one.

Texels are sampled bilinearly (clamp to edge) in premultiplied RGBA where a billboard is
magnified; where it is minified (a pixel spans more than one texel) the pixel takes the box
filter of its footprint, which bilinear sampling alone would alias, over the texels taken as
intervals of half-width delta = max(0.5 (1 - w e), texel_spread * min(1, 2 (1 - w))) around
their centres, w the larger of the cell's two view weights and e = ``pixel_match`` of that
view: how closely the camera's pixels match the ones its textures were sampled on
(ALGORITHM.md **choice**). At an input view rendered at its textures' size (w = e = 1) delta
is 0: the pixel takes exactly the texels whose centres it holds, the ones that sampled it, so
the photo comes back (beside 8-bit rounding); at another size the texels are squares
(delta 0.5). Away from the input views a texture is registered less well (the parallax
inside its cell), and the filter widens to texel squares twice the texel's side midway
between two views (texel_spread 1). Measured (README): synthetic tree input views 24.8 ->
32.1 dB, held-out views 18.56 -> 18.44 dB, against the texel squares at every view (with
textures made at 1.5x the photo's size, as they then were); lego-25's input views at 512 px
(textures at ~0.75 of 800 px) 34.0 dB, 32.8 dB without the match.
The two samples are blended premultiplied; cells are composited with the over operator.
Beyond the paper, where the two views disagree on a pixel's coverage (one texture has alpha
there, the other little or none: parallax inside the cell moves a leaf's edge between the
views) the weighted sum of their alphas leaves a ghost of both edges. The blended alpha is
(1 - ALPHA_BLEND) (w_a alpha_a + w_b alpha_b) + ALPHA_BLEND alpha_a ** w_a alpha_b ** w_b,
the colour scaled with it: the geometric mean keeps coverage both views agree on and drops
what only one view has, and at an input view (one view, weight 1) nothing changes.
The output is straight RGBA float32.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal, Optional, Sequence, Union

import numba
import numpy as np

from .._threads import over_range
from ..billboard.api import Textures, working_scales
from ..camera import Camera
from ..errors import InputError
from ..packing.api import Packed
from ..params import BILLBOARD_RULES
from . import _kernels

log = logging.getLogger(__name__)

ViewSelection = Literal["tree", "cell"]
TEXEL_SPREAD = 1.0
"""Texels' half-width in the minifying filter midway between two input views (module docstring)."""
ALPHA_BLEND = 0.5
"""How far the two views' alphas are combined by their weighted geometric mean alpha_a ** w_a
alpha_b ** w_b instead of their weighted sum (beyond the paper; module docstring). Measured
(held-out views, RGB PSNR over white dB / alpha MAE, blend 0 / 0.25 / 0.5 / 0.75): the
synthetic sparse tree at 512 px, level 4, 24 views 20.15 / 20.26 / 20.32 / 20.33 dB, 0.0309 /
0.0305 / 0.0302 / 0.0300; another seed 20.61 / - / 20.80 / 20.82 dB; the 128 px, 18-view test
tree (tests/conftest.py, level 3) 22.13 / 22.18 / 22.15 / 22.03 dB. 0.5 gains nearly all
of it at 512 px and costs nothing at 128 px, where 0.75 costs 0.1 dB. The input views are
unchanged (an input view takes one view)."""
MATCH_OCTAVES = 0.25
"""A new camera whose pixels are this many octaves off those of a view's textures no longer
counts as that view's pixel grid (``pixel_match``)."""


def kernel_slots(valid: np.ndarray, rgb_slot: np.ndarray, alpha_slot: np.ndarray, rgb_offset: int = 0,
                 alpha_offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A packing table as the compositor's kernel reads it: (rgb_slot, alpha_slot) int32
    [shape=(n_views, m)], slots moved by the offsets (atlases concatenated), -1 where the view
    has no texture, ``_kernels.CLEAR_SLOT`` where it has one with no texel above 0 (no slot:
    it blends as zeros). valid [shape=(n_views, m), bool]; the slots as ``Packed`` holds them."""
    valid, rgb_slot, alpha_slot = np.asarray(valid, bool), np.asarray(rgb_slot), np.asarray(alpha_slot)
    clear = valid & (alpha_slot < 0)
    rgb = np.where(clear, _kernels.CLEAR_SLOT, np.where(rgb_slot >= 0, rgb_slot + rgb_offset, -1))
    alpha = np.where(clear, _kernels.CLEAR_SLOT, np.where(alpha_slot >= 0, alpha_slot + alpha_offset, -1))
    return np.ascontiguousarray(rgb, np.int32), np.ascontiguousarray(alpha, np.int32)


def _tables(tex: Union[Textures, Packed]):
    """(rgb, alpha, rgb_slot, alpha_slot, has_texture) for the kernels, without copying texels."""
    if isinstance(tex, Packed):
        rgb, alpha = tex.rgb, tex.alpha
        if rgb.dtype != np.uint8 or alpha.dtype != np.uint8:
            raise InputError("packed atlases must be uint8")
        valid = np.asarray(tex.valid, bool)
        rgb_slot, alpha_slot = kernel_slots(valid, tex.rgb_slot, tex.alpha_slot)
        size = tex.size
        if len(alpha) == 0:  # nothing to draw: a dummy slot keeps the kernel's shapes valid
            rgb = np.zeros((1, max(size, 1), max(size, 1), 3), np.uint8)
            alpha = np.zeros((1, max(size, 1), max(size, 1)), np.uint8)
    elif isinstance(tex, Textures):
        rgba = np.asarray(tex.rgba)
        if rgba.dtype != np.uint8 or rgba.ndim != 5 or rgba.shape[4] != 4:
            raise InputError(f"textures.rgba must be uint8 (n_views, m, M, M, 4), got {rgba.dtype} {rgba.shape}")
        n_views, m, size = rgba.shape[0], rgba.shape[1], rgba.shape[2]
        flat = rgba.reshape(n_views * m, size, size, 4)
        rgb, alpha = flat[..., :3], flat[..., 3]
        valid = np.asarray(tex.valid, bool)
        ids = np.arange(n_views * m, dtype=np.int32).reshape(n_views, m)
        rgb_slot = np.where(valid, ids, -1).astype(np.int32)
        alpha_slot = rgb_slot
        if n_views * m == 0:
            rgb = np.zeros((1, size, size, 3), np.uint8)
            alpha = np.zeros((1, size, size), np.uint8)
    else:
        raise InputError(f"textures must be Textures or Packed, got {type(tex).__name__}")
    return rgb, alpha, rgb_slot, alpha_slot, np.ascontiguousarray(valid, np.uint8)


def screen_rects(centres: np.ndarray, cell_size: float, camera: Camera, area: bool):
    """Footprints, depths and on-screen flags of the cells' billboards for ``camera``.

    centres : (m, 3) world; returns rect (m, 4) float64 u0 u1 v0 v1 pixels, depth (m,)
    float64 camera z, ok (m,) uint8 (see ``_kernels._screen_rects``)
    """
    m = len(centres)
    rect = np.empty((m, 4), np.float64)
    depth = np.empty(m, np.float64)
    ok = np.empty(m, np.uint8)
    if m:
        intr = np.array([camera.fx, camera.fy, camera.cx, camera.cy], np.float64)
        _kernels._screen_rects(np.ascontiguousarray(centres, np.float64), float(cell_size),
                               np.ascontiguousarray(camera.cv_from_world), intr,
                               np.array(camera.distortion, np.float64),
                               np.ascontiguousarray(camera.world_from_cam[:3, 0], np.float64),
                               np.ascontiguousarray(camera.world_from_cam[:3, 1], np.float64),
                               np.ascontiguousarray(camera.centre), area, camera.width,
                               camera.height, rect, depth, ok)
    return rect, depth, ok


def pixel_match(camera: Camera, input_cameras: Sequence[Camera], working_scale) -> np.ndarray:
    """How closely ``camera``'s pixels match those each view's textures were sampled on.

    (n_views,) float64 in [0, 1]: 1 - |log2 r| / MATCH_OCTAVES clipped, r the ratio of the
    camera's focal length in pixels to the input camera's at its working scale; 0 where the
    working scale is unknown (None or NaN). Only where it is 1 and the camera is the input
    view's can the compositor's filter give that view's photo back.
    """
    scales = working_scales(working_scale, len(input_cameras))
    focal = np.array([np.sqrt(c.fx * c.fy) for c in input_cameras], np.float64) * scales
    with np.errstate(invalid="ignore", divide="ignore"):
        octaves = np.abs(np.log2(np.sqrt(camera.fx * camera.fy) / focal))
    return np.where(np.isfinite(octaves), np.clip(1.0 - octaves / MATCH_OCTAVES, 0.0, 1.0), 0.0)


def nearer_match(view_of: np.ndarray, weight: np.ndarray, match: np.ndarray) -> np.ndarray:
    """(m,) float32: ``match`` of each cell's nearer view (the larger weight; 0 for none)."""
    near = np.where(weight[:, 0] >= weight[:, 1], view_of[:, 0], view_of[:, 1])
    return np.ascontiguousarray(np.where(near >= 0, match[np.maximum(near, 0)], 0.0), np.float32)


def _check_number(name: str, value, lo: float, hi: float) -> None:
    """InputError unless ``value`` is a finite number in [lo, hi]."""
    try:
        ok = lo <= float(value) <= hi
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name} must be a number in [{lo:g}, {hi:g}], got {value!r}")


def check_blend(blend) -> None:
    """InputError unless ``blend`` (alpha_blend) is a finite number in [0, 1]."""
    _check_number("alpha_blend", blend, 0.0, 1.0)


def check_spread(spread) -> None:
    """InputError unless ``spread`` (texel_spread) is a finite number in [0, 4]."""
    _check_number("texel_spread", spread, 0.0, 4.0)


def check_background(background) -> Optional[np.ndarray]:
    """None, or the RGB triple as float32 (3,); InputError for anything else."""
    if background is None:
        return None
    bg = np.asarray(background, np.float32).reshape(-1)
    if bg.shape != (3,) or not np.isfinite(bg).all():
        raise InputError(f"background must be an RGB triple, got {background!r}")
    return bg


def finish(out: np.ndarray, bg: Optional[np.ndarray]) -> np.ndarray:
    """Premultiplied (h, w, 4) composite -> straight RGBA float32, or RGB over ``bg`` with
    the tree's alpha kept."""
    a = out[:, :, 3:4]
    if bg is not None:
        rgb = out[:, :, :3] + (1.0 - a) * bg
        return np.ascontiguousarray(np.concatenate([np.clip(rgb, 0, 1), np.clip(a, 0, 1)], axis=2),
                                    np.float32)
    return straight_rgba(out, 1e-8)


def straight_rgba(rgba: np.ndarray, floor: float) -> np.ndarray:
    """Premultiplied (h, w, 4) C-contiguous float32 -> straight RGBA clipped to [0, 1], in place:
    the colour divided by alpha where alpha > ``floor``, else 0 (one pass of a kernel: the
    numpy expression took 8-19 ms a 512 px frame in its temporaries)."""
    _kernels._straight(rgba, np.float32(floor))
    return rgba


def render_billboards(cells_centres: np.ndarray, cell_size: float,
                      textures_or_packed: Union[Textures, Packed], input_cameras: Sequence[Camera],
                      camera: Camera, background: Optional[Sequence[float]] = None, *,
                      view_selection: ViewSelection = "tree", billboard: Optional[str] = None,
                      texel_filter: Literal["area", "bilinear"] = "area",
                      texel_spread: float = TEXEL_SPREAD, alpha_blend: float = ALPHA_BLEND,
                      parallel: bool = True) -> np.ndarray:
    """Render the billboards of the cells from ``camera``.

    Parameters
    ----------
    cells_centres : np.ndarray [shape=(m, 3)], world units: the cells' centres (grid.centres())
    cell_size : float, world units: the cells' edge (grid.cell_size)
    textures_or_packed : Textures [shape=(n_views, m, M, M, 4)] or Packed, the same m cells
    input_cameras : the n_views cameras the textures were generated from (their centres are used)
    camera : the new camera; the output is camera.height x camera.width
    background : None for transparent; an RGB triple in [0, 1] composites the tree over it
    view_selection : "tree" (directions from the tree centre) or "cell" (from each cell)
    billboard : "cell" | "area" billboard edge rule; default: the one the textures were made for
    texel_filter : "area": bilinear where the billboard is magnified, the box filter of the
        pixel's footprint over the texels where it is minified (a pixel spans more than one
        texel, as at the input views' distance with M = 8); "bilinear": one bilinear sample
        at the pixel centre everywhere (aliases when minified)
    texel_spread : in the "area" filter, the texels' half-width (texels) midway between two
        input views, shrinking to 0 at an input view rendered at its textures' size (module
        docstring)
    alpha_blend : in [0, 1], how far the two views' alphas blend by their weighted geometric
        mean instead of their weighted sum (ALPHA_BLEND; 0: the weighted sum, the paper's)
    parallel : numba threads over bands of rows (same result either way)

    Returns
    -------
    np.ndarray [shape=(h, w, 4), dtype=float32, range [0, 1]]: straight-alpha RGBA; with a
        background, RGB is composited over it and alpha keeps the tree's coverage

    Raises
    ------
    InputError on mismatched shapes, non-finite centres, a bad view_selection.
    """
    centres = np.ascontiguousarray(cells_centres, np.float64)
    if centres.ndim != 2 or centres.shape[1] != 3:
        raise InputError(f"cells_centres has shape {centres.shape}, expected (m, 3)")
    if not np.isfinite(centres).all():
        raise InputError("cells_centres holds non-finite values")
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise InputError(f"cell_size must be a positive number, got {cell_size}")
    if texel_filter not in ("area", "bilinear"):
        raise InputError(f"unknown texel_filter {texel_filter!r}; one of area, bilinear")
    check_spread(texel_spread)
    check_blend(alpha_blend)
    if view_selection not in ("tree", "cell"):
        raise InputError(f"unknown view_selection {view_selection!r}; one of tree, cell")
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a treecore Camera, got {type(camera).__name__}")
    rgb, alpha, rgb_slot, alpha_slot, has_tex = _tables(textures_or_packed)
    if billboard is None:
        billboard = getattr(textures_or_packed, "billboard", "cell")
    if billboard not in BILLBOARD_RULES:
        raise InputError(f"unknown billboard rule {billboard!r}; one of {', '.join(BILLBOARD_RULES)}")
    n_views, m = has_tex.shape
    if m != len(centres):
        raise InputError(f"textures are for {m} cells, cells_centres holds {len(centres)}")
    if len(input_cameras) != n_views:
        raise InputError(f"textures are for {n_views} views, {len(input_cameras)} input cameras given")
    bg = check_background(background)
    h, w = camera.height, camera.width
    out = np.zeros((h, w, 4), np.float32)
    if m and n_views:
        rect, depth, ok = screen_rects(centres, cell_size, camera, billboard == "area")
        eyes = np.ascontiguousarray([c.centre for c in input_cameras], np.float64)
        view_of = np.empty((m, 2), np.int32)
        weight = np.empty((m, 2), np.float32)
        _kernels._choose_views(centres, eyes, centres.mean(axis=0), np.ascontiguousarray(camera.centre),
                               view_selection == "cell", has_tex, view_of, weight)
        match = pixel_match(camera, input_cameras, getattr(textures_or_packed, "working_scale", None))
        composite(out, rect, depth, ok, view_of, weight, rgb_slot, alpha_slot, rgb, alpha,
                  texel_filter == "area", texel_spread, nearer_match(view_of, weight, match),
                  alpha_blend, parallel)
    return finish(out, bg)


def composite(out: np.ndarray, rect: np.ndarray, depth: np.ndarray, ok: np.ndarray,
              view_of: np.ndarray, weight: np.ndarray, rgb_slot: np.ndarray, alpha_slot: np.ndarray,
              rgb: np.ndarray, alpha: np.ndarray, area: bool, spread: float, match: np.ndarray,
              blend: float, parallel: bool) -> None:
    """Splat the billboards on screen (``ok`` 1, a view chosen) over ``out`` [shape=(h, w, 4),
    float32, premultiplied] back to front (``depth`` descending, ties in index order), in row
    bands run in threads when ``parallel``. The arrays are as ``_kernels._composite`` takes
    them: rect, depth, ok from ``screen_rects``; view_of, weight from ``_choose_views``."""
    live = np.flatnonzero((ok == 1) & (view_of[:, 0] >= 0))
    order = live[np.argsort(-depth[live], kind="stable")].astype(np.int64)
    n_bands = max(1, min(out.shape[0], 4 * numba.get_num_threads())) if parallel else 1
    over_range(_kernels._composite, n_bands, order, rect, view_of, weight, rgb_slot, alpha_slot, rgb,
               alpha, area, float(spread), match, float(blend), n_bands, out)


_PACKED_CACHE: dict = {}


def bundle_packed(bundle) -> Packed:
    """The packed textures of a loaded bundle (the atlases are read once per bundle folder).

    ``bundle.manifest["textures"]`` is the entry ``treecore.packing.write_packed`` returned,
    for the folder ``bundle.path / entry.get("folder", "textures")``; InputError naming the
    entry when it names a folder or file outside the bundle (``packing.api.atlas_folder``).
    """
    from ..packing.api import atlas_folder, read_bundle_packed

    entry = bundle.manifest.get("textures")
    if not isinstance(entry, dict):
        raise InputError(f"{bundle.path}: the bundle has no billboard textures")
    folder = atlas_folder(bundle.path, entry, "textures")
    try:  # the manifest holds the table and names the atlases: its stamp stands for both
        stat = (Path(bundle.path) / "manifest.json").stat()
        stamp = (stat.st_mtime_ns, stat.st_size)
    except OSError:
        stamp = None  # a bundle made in memory: its entry object stands for it
    key = (str(folder.resolve()), stamp)
    hit = _PACKED_CACHE.get(key)
    if hit is not None and (stamp is not None or hit[0] is entry):
        return hit[1]
    packed = read_bundle_packed(bundle.path, entry, "textures")
    if (packed.n_views, packed.n_cells) != (len(bundle.cameras), len(bundle.grid)):
        raise InputError(f"{bundle.path}: the textures are for {packed.n_views} views of "
                         f"{packed.n_cells} cells, the bundle has {len(bundle.cameras)} views of "
                         f"{len(bundle.grid)} cells")
    _PACKED_CACHE.clear()  # one bundle at a time: the atlases can be large
    _PACKED_CACHE[key] = (entry, packed)
    return packed


def render_bundle_billboards(bundle, camera: Camera, *, view_selection: ViewSelection = "tree") -> np.ndarray:
    """Render a loaded ``treecore.bundle.Bundle`` with its packed textures (see ``bundle_packed``)."""
    packed = bundle_packed(bundle)
    return render_billboards(bundle.grid.centres(), bundle.grid.cell_size, packed, bundle.cameras,
                             camera, view_selection=view_selection)
