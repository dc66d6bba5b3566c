"""Billboard texture generation (paper §6): one M x M RGBA texture per (cell, view).

For each input view the cells are visited front to back (camera depth of the centre). The
billboard of a cell is the square of the cell's edge centred on the cell centre, parallel
to the view's image plane, edges along the camera's right and up axes; texel x samples the
pixel under its centre. Per pixel the kernel keeps the stencil count N (non-empty billboards
covering it), the remaining count N_curr, t_curr (initialised to t_p = 1 - alpha_p) and an age.
Per cell: importance H = 1 / (|t_curr - t_c ** N_curr| + eps) (Eq. 14), texels ordered by age
(older first) then H, the first floor(alpha_c M M) selected and given (C[p], alpha_p), the
selected pixels removed from the working copy C and filled from their neighbours, the others
aged; then t_curr /= t_c and N_curr -= 1 over the footprint.

Resampling (ALGORITHM.md **choice**): where a billboard at the median cell depth spans more
than ``pixels_per_texel * M`` pixels, the view is first shrunk until it spans that many (area
average of premultiplied colour); by default it is never enlarged (``max_enlarge`` 1), which
only interpolates and would break the one-to-one between texels and photo pixels. A texel then
takes the single pixel under its centre (nearest). Several texels on one pixel share its state:
the pixel is selected, removed and aged once per cell, and when selected it goes to all of the
cell's texels over it (they count against the budget floor(alpha_c M M), which the last pixel
taken may overrun by its other texels), so that the compositor, whose filter at an input view
takes exactly the texels that sampled a pixel, gives the view back. ``pixels_per_texel=None``
keeps the photo's own resolution.

Filling removed pixels: the alpha-weighted mean of the neighbours not removed by the same cell
in the smallest square (3x3 up to 9x9) that holds any, inside the kernel (``fill=False``
leaves them as they were). On the synthetic tree filling or not changes held-out PSNR by
less than 0.01 dB (an opaque pixel's first, front selection hides the later copies), while
``cv2.inpaint`` (Telea) costs ~80 us per call: one per cell, ~10^4 cells a view, 24 views
would be ~25 s, beyond the whole texture budget, so the fill stays in the kernel.

Visibility: a cell with a billboard corner behind the camera is skipped; a cell whose texel
centres are not all inside the frame counts in the stencil and t_curr but gets no texture
for that view (``valid`` False). Empty cells (t >= 1) take part in nothing.

Ties of (age, H), frequent where alpha is exactly 0 or 1, are broken in ordered-dither (Bayer)
rank, so that any number of selected texels is spread over the billboard (``ties="index"``:
row-major, which draws lines). Options beyond the paper, measured in
``benchmarks/bench_billboards.py``: ``billboard="area"`` (the square has the cell's projected
area, so a pixel is covered by as many billboards as its ray crosses cells: +0.5 dB held-out,
+1.2 dB on the input views), ``alpha_mode="shared"``, ``skip_background`` (both within 0.1 dB).

Naive mode (Fig. 7 baseline): every texel of a visible billboard takes the pixel under it,
colour C_f and alpha 1 - t_p ** (1 / N): the pixel's opacity shared evenly among the N
billboards covering it, so that the input view re-renders its own alpha; the same image
content is repeated on every billboard of a pixel (the blurring of Fig. 7).
"""
from __future__ import annotations

import json
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Sequence

import numba
import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..grid import Grid
from ..hull import UNITS, check_hull, check_subcell
from ..params import BILLBOARD_RULES, BillboardRule, TextureParams
from ..paths import atomic_file
from ..progress import Progress
from ..resample import resample_photo
from . import _kernels

log = logging.getLogger(__name__)

AlphaMode = Literal["pixel", "shared"]
_ALPHA_MODES = {"pixel": _kernels.ALPHA_PIXEL, "shared": _kernels.ALPHA_SHARED}
_MODES = {"paper": _kernels.MODE_PAPER, "naive": _kernels.MODE_NAIVE}
STATS_NAMES = ("texels_selected", "pixels_removed", "pixels_unfilled", "cells_textured",
               "cells_partly_out_of_frame", "pixels_never_selected", "cells_occluded")


@dataclass
class ViewTextures:
    """The textures of every cell for one view.

    rgba : np.ndarray [shape=(m, M, M, 4), dtype=uint8], straight RGBA; row 0 is the billboard's
        top (the camera's +up side), column 0 its left; alpha 0 on texels not selected
    valid : np.ndarray [shape=(m,), dtype=bool]: the cell has a texture for this view
    stats : counts (``STATS_NAMES``, plus cells_behind_or_empty), working_size (w, h), seconds
    billboard : "cell" | "area", the billboard edge rule the textures were made for
    occluded : np.ndarray [shape=(m,), dtype=bool] or None (none): the cell's texture was
        dropped as hidden behind the billboards in front (``cull_below``); valid is False there
    """

    rgba: np.ndarray
    valid: np.ndarray
    stats: dict = field(default_factory=dict)
    billboard: str = "cell"
    occluded: Optional[np.ndarray] = None

    def __post_init__(self):
        self.occluded = occlusion_flags(self.occluded, np.shape(self.valid))

    def save(self, path: str | os.PathLike) -> Path:
        """Write one view's textures as an .npz named ``path`` (atomically: a temporary name,
        then a rename); returns ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path) as tmp, open(tmp, "wb") as f:  # a file: savez adds no suffix
            np.savez(f, rgba=self.rgba, valid=self.valid, occluded=self.occluded,
                     billboard=np.str_(self.billboard), stats=np.str_(json.dumps(self.stats)))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "ViewTextures":
        """Read what ``save`` wrote; InputError when the file is missing or not one."""
        try:
            with np.load(path) as f:
                occluded = f["occluded"].astype(bool) if "occluded" in f.files else None
                return cls(f["rgba"].astype(np.uint8), f["valid"].astype(bool),
                           json.loads(str(f["stats"])), str(f["billboard"]), occluded)
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a view-textures file ({exc})") from None


@dataclass
class Textures:
    """Billboard textures of all (view, cell) pairs.

    rgba : np.ndarray [shape=(n_views, m, M, M, 4), dtype=uint8], straight RGBA (see ViewTextures)
    valid : np.ndarray [shape=(n_views, m), dtype=bool]: False where the view cannot see the cell
        (behind the camera, out of frame) or the cell is empty; such textures are all zero
    mode : "paper" | "naive"
    stats : per view, the ViewTextures stats
    billboard : "cell" (paper: the billboard's edge is the cell's) | "area" (the edge is scaled
        by sqrt(|d_x| + |d_y| + |d_z|), d the unit direction from the cell to the camera, so the
        square has the area of the cell's projection); the compositor must use the same rule
    occluded : np.ndarray [shape=(n_views, m), dtype=bool] or None (none): textures dropped as
        hidden in their own view (valid False there; see ViewTextures)
    working_scale : np.ndarray [shape=(n_views,), dtype=float64] or None: the scale of each
        photo at which its textures were made (working width / photo width; NaN: unknown);
        the compositor's filter is exact only when it renders at that size (default: from
        stats, else NaN)
    """

    rgba: np.ndarray
    valid: np.ndarray
    mode: str = "paper"
    stats: list = field(default_factory=list)
    billboard: str = "cell"
    occluded: Optional[np.ndarray] = None
    working_scale: Optional[np.ndarray] = None

    def __post_init__(self):
        self.occluded = occlusion_flags(self.occluded, np.shape(self.valid))
        if self.working_scale is None and len(self.stats) == self.n_views:
            self.working_scale = [s.get("working_scale") for s in self.stats]
        self.working_scale = working_scales(self.working_scale, self.n_views)

    @property
    def size(self) -> int:
        return int(self.rgba.shape[2])

    @property
    def n_views(self) -> int:
        return int(self.rgba.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.rgba.shape[1])

    @property
    def nbytes(self) -> int:
        """Bytes of the valid textures, uncompressed RGBA (the paper's 'texture memory')."""
        return int(self.valid.sum()) * self.size * self.size * 4

    @property
    def n_occluded(self) -> int:
        """Textures dropped as hidden in their own view (``cull_below``; not in ``valid``)."""
        return int(self.occluded.sum())

    @property
    def n_invisible(self) -> int:
        """(view, cell) pairs without a texture because the view cannot see the cell at all
        (out of frame, behind the camera, empty), as opposed to hidden ones."""
        return int((~self.valid & ~self.occluded).sum())

    @classmethod
    def stack(cls, views: Sequence[ViewTextures], mode: str = "paper") -> "Textures":
        """Assemble per-view results (e.g. from the worker's per-view tasks), in view order."""
        if not views:
            raise InputError("no view textures to stack")
        shapes = {v.rgba.shape for v in views}
        if len(shapes) != 1:
            raise InputError(f"view textures disagree in shape: {sorted(shapes)}")
        rules = {v.billboard for v in views}
        if len(rules) != 1:
            raise InputError(f"view textures were made for different billboards: {sorted(rules)}")
        return cls(np.ascontiguousarray(np.stack([v.rgba for v in views])),
                   np.stack([np.asarray(v.valid, bool) for v in views]), mode,
                   [dict(v.stats) for v in views], rules.pop(),
                   np.stack([v.occluded for v in views]))

    def view(self, i: int) -> ViewTextures:
        """The textures of view i (the inverse of ``stack``)."""
        return ViewTextures(self.rgba[i], self.valid[i], dict(self.stats[i]) if i < len(self.stats) else {},
                            self.billboard, self.occluded[i])


# ---------------------------------------------------------------------------- helpers
def working_scales(scales, n_views: int) -> np.ndarray:
    """Per-view working scales as float64 (n_views,): NaN for unknown (None, or a None entry)
    or non-positive entries; InputError when the count differs."""
    if scales is None:
        return np.full(n_views, np.nan)
    try:
        out = np.array([np.nan if v is None else v for v in scales], np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"working scales must be numbers, got {scales!r}") from None
    if out.shape != (n_views,):
        raise InputError(f"{out.size} working scales for {n_views} views")
    out[~(np.isfinite(out) & (out > 0))] = np.nan
    return out


def occlusion_flags(flags: Optional[np.ndarray], shape: tuple) -> np.ndarray:
    """Occluded flags of ``shape`` as bool: all False for None; InputError when the shape differs."""
    if flags is None:
        return np.zeros(shape, bool)
    flags = np.asarray(flags, bool)
    if flags.shape != tuple(shape):
        raise InputError(f"occluded flags have shape {flags.shape}, expected {tuple(shape)}")
    return flags


def bayer(size: int) -> np.ndarray:
    """Ordered-dither (Bayer) matrix of side ``size`` (a power of 2): ranks 0..size**2-1, int64."""
    b = np.zeros((1, 1), np.int64)
    while b.shape[0] < size:
        b = np.block([[4 * b, 4 * b + 2], [4 * b + 3, 4 * b + 1]])
    return b


def tie_order(size: int, ties: str = "dither") -> np.ndarray:
    """Texels (row-major ids) in the order that breaks ties of (age, H): (M*M,) int64."""
    if ties == "index":
        return np.arange(size * size, dtype=np.int64)
    return np.ascontiguousarray(np.argsort(bayer(size).ravel(), kind="stable"), np.int64)


def working_scale(grid: Grid, camera: Camera, size: int, pixels_per_texel: Optional[float],
                  billboard: str = "cell", max_enlarge: float = 1.0) -> float:
    """Image scale at which the median billboard spans ``pixels_per_texel * M`` pixels, at most
    ``max_enlarge``: by default a photo is shrunk where its billboards are larger than that,
    never enlarged."""
    if pixels_per_texel is None or len(grid) == 0:
        return 1.0
    cv = camera.cv_from_world
    centres = grid.centres()
    depth = centres @ cv[2, :3] + cv[2, 3]
    keep = (depth > 0) & (grid.t < 1)
    if not keep.any():
        return 1.0
    edge = np.full(int(keep.sum()), grid.cell_size)
    if billboard == "area":
        d = camera.centre - centres[keep]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        edge = edge * np.sqrt(np.abs(d).sum(axis=1))
    billboard_px = np.sqrt(camera.fx * camera.fy) * float(np.median(edge / depth[keep]))
    return float(np.clip(pixels_per_texel * size / max(billboard_px, 1e-9), 1.0 / 64.0, max_enlarge))


def _check_view(camera: Camera, colour: np.ndarray, alpha: np.ndarray, where: str):
    if not isinstance(camera, Camera):
        raise InputError(f"{where}: camera must be a treecore Camera, got {type(camera).__name__}")
    alpha = np.asarray(alpha)
    colour = np.asarray(colour)
    if alpha.shape != (camera.height, camera.width):
        raise InputError(f"{where}: alpha has shape {alpha.shape}, the camera is "
                         f"{camera.width}x{camera.height} (expected ({camera.height}, {camera.width}))")
    if colour.shape != (camera.height, camera.width, 3):
        raise InputError(f"{where}: colour has shape {colour.shape}, expected "
                         f"({camera.height}, {camera.width}, 3)")
    alpha = np.ascontiguousarray(alpha, np.float32)
    colour = np.ascontiguousarray(colour, np.float32)
    if not (np.isfinite(alpha).all() and np.isfinite(colour).all()):
        raise InputError(f"{where}: colour or alpha holds non-finite values")
    return np.clip(colour, 0.0, 1.0), np.clip(alpha, 0.0, 1.0)


def _check_grid(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(grid, Grid):
        raise InputError(f"grid must be a treecore Grid, got {type(grid).__name__}")
    t = np.ascontiguousarray(grid.t, np.float32)
    if t.ndim != 1 or len(t) != len(grid.coords):
        raise InputError(f"grid.t has shape {t.shape}, expected ({len(grid.coords)},)")
    if not np.isfinite(t).all():
        raise InputError("grid.t holds non-finite transparencies")
    if not (np.isfinite(grid.box_min).all() and np.isfinite(grid.side) and grid.side > 0):
        raise InputError(f"grid box is not finite / positive: box_min {grid.box_min}, side {grid.side}")
    return np.ascontiguousarray(grid.centres(), np.float64), np.clip(t, 0.0, 1.0)


def texture_options(params: TextureParams) -> dict:
    """The keyword options of ``generate_view_textures`` that ``TextureParams`` chooses."""
    return {"billboard": params.billboard, "alpha_mode": params.alpha, "complete": params.complete,
            "cull_below": params.cull_occluded, "max_enlarge": params.max_enlarge}


# ---------------------------------------------------------------------------- one view
def generate_view_textures(grid: Grid, camera: Camera, colour: np.ndarray, alpha: np.ndarray,
                           params: TextureParams = TextureParams(), *,
                           pixels_per_texel: Optional[float] = 1.0, alpha_mode: AlphaMode = "pixel",
                           skip_background: bool = False, eps: float = 1e-6,
                           billboard: BillboardRule = "cell",
                           ties: Literal["dither", "index"] = "dither",
                           fill: bool = True, complete: bool = False,
                           cull_below: float = 0.0, max_enlarge: float = 1.0,
                           hull: Optional[np.ndarray] = None,
                           subcell: Optional[np.ndarray] = None) -> ViewTextures:
    """The §6 textures of every cell of ``grid`` for one view (run one per worker task).

    Parameters
    ----------
    grid : the reconstructed grid; grid.t [shape=(m,), float32] cell transparency (1: empty)
    camera : the view's camera at the photo's size
    colour : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]], straight pure
        foreground C_f (Eq. 3); for RGBA photos the straight colour
    alpha : np.ndarray [shape=(h, w), dtype=float32, range [0, 1]]
    params : TextureParams: size M in {4, 8, 16}, mode "paper" | "naive"
    pixels_per_texel : working resolution (module docstring); None keeps the photo's
    alpha_mode : "pixel" (paper): a selected texel takes alpha_p; "shared" (beyond the paper):
        1 - t_p ** (1 / k), k the number of cells that selected the pixel in this view
    skip_background : never select texels over alpha-0 pixels (beyond the paper)
    eps : guard of Eq. 14, H = 1 / (|t_curr - t_c ** N_curr| + eps)
    billboard : "cell" (paper) or "area" (see ``Textures``)
    ties : order among texels of equal (age, H): "dither" (ordered-dither rank of the texel,
        so any number selected is spread over the billboard) or "index" (row-major)
    fill : fill removed pixels from their neighbours (paper); False leaves them as they were
    complete : beyond the paper: pixels with alpha > 0 that no billboard selected are given to
        the front-most billboard over them, so the textures keep all of the view's opacity
    cull_below : beyond the paper (0: off): drop textures hidden in their own view (``_kernels``)
    max_enlarge : the working resolution's largest scale (1: the photo is never enlarged)
    hull : beyond the paper: the grid's sub-cell hull bits [shape=(m, hull.WORDS), uint64]
        (``treecore.hull``). With ``params.hull`` (and the paper's mode), texels whose pixel's
        ray crosses more of the cell's hull are taken first, those whose ray misses it never,
        and (with ``complete``) each pixel left goes to the billboard over it with the most
        hull on its ray. None, or ``params.hull`` off: the paper's choice
    subcell : with ``hull``: the cells' sub-cell density factors [shape=(m, hull.UNITS**3),
        float32] (``treecore.opacity.subcell``): a texel's hull points then count by the
        density where they lie, so units the fit emptied take nothing; None: each counts 1

    Returns
    -------
    ViewTextures: rgba [shape=(m, M, M, 4), uint8], valid [shape=(m,), bool], stats

    Raises
    ------
    InputError on shape mismatches, non-finite values, unknown modes.

    Examples
    --------
    >>> from treecore.camera import look_at
    >>> g = Grid(np.zeros(3), 1.0, 0, np.zeros((1, 3), np.int32), np.full(1, 0.5, np.float32))
    >>> cam = look_at("v", [0.5, 0.5, 4.0], [0.5, 0.5, 0.5], [0, 1, 0], width=32, height=32, fov_x_rad=0.6)
    >>> out = generate_view_textures(g, cam, np.ones((32, 32, 3), np.float32),
    ...                              np.full((32, 32), 0.5, np.float32), pixels_per_texel=None)
    >>> int((out.rgba[0, :, :, 3] > 0).sum()), bool(out.valid[0])   # floor(0.5 * 8 * 8) texels
    (32, True)
    """
    start = time.perf_counter()
    _check_options(params.mode, alpha_mode, pixels_per_texel, billboard, ties, eps, max_enlarge,
                   cull_below)
    colour, alpha = _check_view(camera, colour, alpha, f"view {getattr(camera, 'name', '?')!r}")
    centres, t = _check_grid(grid)
    density = np.zeros((0, UNITS ** 3), np.float32)
    if hull is not None:
        hull = check_hull(hull, len(t), "generate_view_textures")
        if subcell is not None:
            density = check_subcell(subcell, len(t), "generate_view_textures")
    size = int(params.size)
    m = len(t)
    rgba = np.zeros((m, size, size, 4), np.uint8)
    valid = np.zeros(m, np.uint8)
    stats_arr = np.zeros(len(STATS_NAMES), np.int64)
    scale = working_scale(grid, camera, size, pixels_per_texel, billboard, max_enlarge)
    cam, alp, col = resample_photo(camera, alpha, colour, scale)
    col = np.array(col, np.float32, order="C", copy=True)  # the kernel paints over its copy
    if m:
        rect = np.zeros((m, 4), np.float64)
        depth = np.zeros(m, np.float64)
        prange_ = np.zeros((m, 4), np.int32)
        status = np.zeros(m, np.uint8)
        intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy], np.float64)
        right = np.ascontiguousarray(cam.world_from_cam[:3, 0], np.float64)
        up = np.ascontiguousarray(cam.world_from_cam[:3, 1], np.float64)
        _kernels._footprints(centres, float(grid.cell_size), t, np.ascontiguousarray(cam.cv_from_world),
                             intr, np.array(cam.distortion, np.float64), right, up,
                             np.ascontiguousarray(cam.centre), billboard == "area", cam.width,
                             cam.height, size, rect, depth, prange_, status)
        live = np.flatnonzero(status >= _kernels.STATUS_PARTIAL)
        order = live[np.argsort(depth[live], kind="stable")].astype(np.int64)
        scores = np.zeros((0, size * size), np.uint8)
        if hull is not None and params.hull and params.mode == "paper":
            scores = np.zeros((m, size * size), np.uint8)
            _kernels._hull_scores(order, rect, prange_, status, alp, centres, float(grid.cell_size),
                                  billboard == "area", np.ascontiguousarray(cam.centre), right, up,
                                  size, hull, density, scores)
        _kernels._view_textures(order, rect, prange_, status, t, col, alp, size, _MODES[params.mode],
                                _ALPHA_MODES[alpha_mode], float(eps), bool(skip_background),
                                tie_order(size, ties), bool(fill), bool(complete), float(cull_below),
                                scores, rgba, valid, stats_arr)
    stats = _view_stats(stats_arr, m, cam, camera, time.perf_counter() - start)
    log.info("textures of view %r: %d of %d cells textured at %dx%d, %d texels selected",
             camera.name, stats["cells_textured"], m, cam.width, cam.height, stats["texels_selected"])
    return ViewTextures(rgba, valid == 1, stats, billboard, valid == _kernels.TEXTURE_OCCLUDED)


MIN_EPS = 1e-300
"""The least ``eps`` of Eq. 14: 1 / eps stays finite, and so do the texels' sort keys."""


def _check_options(mode: str, alpha_mode: str, pixels_per_texel: Optional[float], billboard: str,
                   ties: str, eps: float, max_enlarge: float, cull_below: float) -> None:
    """InputError naming the first of ``generate_view_textures``' options out of its range."""
    if mode not in _MODES:
        raise InputError(f"unknown texture mode {mode!r}; one of {', '.join(_MODES)}")
    if alpha_mode not in _ALPHA_MODES:
        raise InputError(f"unknown alpha_mode {alpha_mode!r}; one of {', '.join(_ALPHA_MODES)}")
    if pixels_per_texel is not None and not (np.isfinite(pixels_per_texel) and pixels_per_texel > 0):
        raise InputError(f"pixels_per_texel must be positive or None, got {pixels_per_texel}")
    if billboard not in BILLBOARD_RULES:
        raise InputError(f"unknown billboard rule {billboard!r}; one of {', '.join(BILLBOARD_RULES)}")
    if ties not in ("dither", "index"):
        raise InputError(f"unknown ties {ties!r}; one of dither, index")
    if not (np.isfinite(eps) and MIN_EPS <= eps):  # below, 1 / eps overflows and H / (H + 1) is NaN
        raise InputError(f"eps must be a number >= {MIN_EPS:g}, got {eps}")
    if not (np.isfinite(max_enlarge) and 1.0 <= max_enlarge <= 4.0):
        raise InputError(f"max_enlarge must be in [1, 4], got {max_enlarge}")
    if not (np.isfinite(cull_below) and 0.0 <= cull_below <= 1.0):
        raise InputError(f"cull_below must be in [0, 1], got {cull_below}")


def _view_stats(counts: np.ndarray, m: int, working: Camera, camera: Camera, seconds: float) -> dict:
    """One view's ``ViewTextures.stats``: the kernel's ``counts`` [shape=(len(STATS_NAMES),),
    int64] by name, the cells left (behind the camera or empty), the working size and scale
    of the photo (``working`` against ``camera``) and the seconds taken."""
    stats = {k: int(v) for k, v in zip(STATS_NAMES, counts)}
    stats["cells_behind_or_empty"] = int(m - stats["cells_textured"] - stats["cells_partly_out_of_frame"]
                                         - stats["cells_occluded"])
    stats["working_size"] = [working.width, working.height]
    stats["working_scale"] = working.width / camera.width
    stats["seconds"] = round(seconds, 4)
    return stats


# ---------------------------------------------------------------------------- all views
def generate_textures(grid: Grid, cameras: Sequence[Camera], colours: Sequence[np.ndarray],
                      alphas: Sequence[np.ndarray], params: TextureParams = TextureParams(),
                      view_indices: Optional[Sequence[int]] = None,
                      progress: Optional[Progress] = None, *, parallel: bool = True,
                      **options) -> Textures:
    """§6 textures of every (view, cell), views in parallel (one thread per view, GIL released).

    Parameters
    ----------
    grid : the reconstructed grid (m cells)
    cameras, colours, alphas : per input view, as in ``generate_view_textures``
    params : TextureParams
    view_indices : the views to texture (default all), in output order
    progress : progress(done, total) after each view
    parallel : threads over views (numba.get_num_threads() of them); off: one after another
    options : passed to ``generate_view_textures`` (pixels_per_texel, alpha_mode, ...)

    Returns
    -------
    Textures: rgba [shape=(n_views, m, M, M, 4), uint8], valid [shape=(n_views, m), bool]
    """
    if not (len(cameras) == len(colours) == len(alphas)):
        raise InputError(f"cameras ({len(cameras)}), colours ({len(colours)}) and alphas "
                         f"({len(alphas)}) must have one entry per view")
    indices = list(range(len(cameras))) if view_indices is None else [int(i) for i in view_indices]
    bad = [i for i in indices if not 0 <= i < len(cameras)]
    if bad:
        raise InputError(f"view_indices {bad} out of range 0..{len(cameras) - 1}")
    if not indices:
        raise InputError("no views to texture")
    total = len(indices)
    results: list = [None] * total

    def one(k: int) -> ViewTextures:
        i = indices[k]
        return generate_view_textures(grid, cameras[i], colours[i], alphas[i], params, **options)

    workers = min(total, max(1, numba.get_num_threads())) if parallel else 1
    if workers > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(one, k): k for k in range(total)}
            for done, fut in enumerate(as_completed(futures), 1):
                results[futures[fut]] = fut.result()
                if progress:
                    progress(done, total)
    else:
        for k in range(total):
            results[k] = one(k)
            if progress:
                progress(k + 1, total)
    return Textures.stack(results, params.mode)

