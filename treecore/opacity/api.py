"""Opacity estimation on the recursive grid (paper §5): validated API over the kernels.

Steps: scene box -> recursive initialisation (min over views of the mean alpha in each
cell's projection, levels 1..L, empty cells never subdivided) -> optional carving by
certain-background rays -> iterations of the per-ray projection (Eq. 9-13) with the
transparency cutoff (§7) until the largest change of t is below the tolerance.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Optional

import cv2
import numba
import numpy as np

from .._threads import over_range
from ..camera import Camera
from ..errors import EmptyHullError, InputError
from ..grid import Grid
from ..hull import hull_bits
from ..params import ReconstructParams, box_problem
from ..progress import Phases, Progress
from ..resample import resample_photo
from ..traversal import RayCrossings, pixel_weights, trace_rays
from . import _kernels
from .subcell import refine_subcells

log = logging.getLogger(__name__)

_SUBPIXEL_4 = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])


@dataclass
class ViewImages:
    """One input view at its working (pyramid) resolution.

    camera : the camera scaled to the working resolution
    alpha : np.ndarray [shape=(h, w), dtype=float32, range [0, 1]]
    colour : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]] straight foreground C_f, or None
    """

    camera: Camera
    alpha: np.ndarray
    colour: Optional[np.ndarray] = None


@dataclass
class Reconstruction:
    """The result of ``reconstruct``.

    grid : finest-level grid, empty cells dropped; grid.t the estimated transparencies
    colour : np.ndarray [shape=(len(grid), 3), dtype=float32]: mean foreground colour per cell
    t_init : np.ndarray [shape=(len(grid),), dtype=float32]: t of the same cells after initialisation
    history : one dict per iteration: fit_error (mean |alpha_render - alpha_photo| over all
        working-resolution training pixels), max_dt, cells, seconds
    skips : what was not done because the scene did not need it (counts)
    timings : seconds per step
    hull : np.ndarray [shape=(len(grid), hull.WORDS), dtype=uint64] or None: the cells'
        sub-cell visual hull (``treecore.hull``), when ReconstructParams.hull
    subcell : np.ndarray [shape=(len(grid), hull.UNITS**3), dtype=float32] or None: the
        density factors of the cells' units (``treecore.opacity.subcell``), when
        ReconstructParams.hull and subcell_iterations > 0
    subcell_history : one dict per pass of that refinement (``refine_subcells``)
    """

    grid: Grid
    colour: np.ndarray
    t_init: np.ndarray
    history: list = field(default_factory=list)
    skips: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    working_sizes: list = field(default_factory=list)
    hull: Optional[np.ndarray] = None
    subcell: Optional[np.ndarray] = None
    subcell_history: list = field(default_factory=list)


# ---------------------------------------------------------------------------- scene box
def hull_box(cameras: list[Camera], masks: list[np.ndarray], *, resolution: int = 96,
             padding: float = 0.04) -> tuple[np.ndarray, float]:
    """Scene cube from the visual hull of the foreground masks.

    The search region is a cube around the point nearest to every optical axis, as large
    as the views' fields of view allow; a voxel is kept when every view that sees it sees
    foreground there. Returns the cube (box_min, side) around the kept voxels, padded.

    Parameters
    ----------
    masks : per camera, bool (h, w) at any resolution: True where alpha > 0 (dilated)

    Raises
    ------
    InputError when the cameras look at no common region, the hull is empty, or the cube
    fails ``params.box_problem`` (its cells' float32 centres and sizes would overflow or
    underflow).
    """
    centres = np.array([c.centre for c in cameras])
    dirs = np.array([c.forward for c in cameras])
    target = _nearest_point_to_lines(centres, dirs)
    dist = np.linalg.norm(centres - target, axis=1)
    half_fov = np.array([np.arctan(0.5 * max(c.width / c.fx, c.height / c.fy)) for c in cameras])
    radius = float(min(np.median(dist * np.tan(half_fov)) * 1.5, 0.98 * dist.min()))
    if not np.isfinite(radius) or radius <= 0:
        raise InputError("cannot find the scene box: the cameras do not look at a common region "
                         "(give box_min/box_max)")
    lin = (np.arange(resolution) + 0.5) / resolution * 2 - 1
    pts = target + radius * np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3)
    pts = np.ascontiguousarray(pts)
    keep = np.ones(len(pts), np.uint8)
    seen = np.zeros(len(pts), np.int32)
    for cam, mask in zip(cameras, masks):
        intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy])
        _kernels._hull_votes(pts, np.ascontiguousarray(cam.cv_from_world), intr,
                             np.array(cam.distortion, dtype=np.float64), mask.shape[1] / cam.width,
                             mask.shape[0] / cam.height, np.ascontiguousarray(mask, np.uint8), keep, seen)
    keep = keep.astype(bool) & (seen >= max(2, (len(cameras) + 1) // 2))  # in frame for at least half the views
    if not keep.any():
        raise EmptyHullError("the visual hull of the alpha masks is empty: the views disagree on "
                             "where the tree is (check cameras and alpha)")
    voxel = 2 * radius / resolution
    lo = pts[keep].min(0) - voxel
    hi = pts[keep].max(0) + voxel
    side = float((hi - lo).max() * (1 + 2 * padding))
    box_min = 0.5 * (lo + hi) - side / 2
    problem = box_problem(box_min, side)
    if problem:
        raise InputError(f"the scene box the cameras' visual hull gives {problem}: check the cameras' "
                         "positions and units (or give box_min/box_max)")
    return box_min, side


def _nearest_point_to_lines(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Least-squares point closest to the lines points + s dirs (dirs unit)."""
    eye = np.eye(3)
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for p, d in zip(points, dirs):
        proj = eye - np.outer(d, d)
        a += proj
        b += proj @ p
    if np.linalg.cond(a) > 1e8:  # parallel axes: fall back to the centroid in front of them
        return points.mean(0) + dirs.mean(0) * np.linalg.norm(points - points.mean(0), axis=1).mean()
    return np.linalg.solve(a, b)


# ---------------------------------------------------------------------------- pyramid
def working_scale(camera: Camera, box_min: np.ndarray, side: float, level: int,
                  pixels_per_cell: float) -> float:
    """Image scale (<= 1) at which a finest cell at the box centre spans ``pixels_per_cell``."""
    centre = box_min + side / 2
    depth = max(float(np.linalg.norm(camera.centre - centre)), 1e-12)
    cell_px = min(camera.fx, camera.fy) * (side / 3 ** level) / depth
    return float(min(1.0, pixels_per_cell / max(cell_px, 1e-12)))


def resample_view(camera: Camera, alpha: np.ndarray, colour: Optional[np.ndarray],
                  scale: float) -> ViewImages:
    """Alpha (and colour) area-averaged down to ``scale`` of full resolution; never enlarged."""
    return ViewImages(*resample_photo(camera, alpha, colour, min(scale, 1.0)))


# ---------------------------------------------------------------------------- rays
def view_rays(view: ViewImages, rays_per_pixel: int = 1):
    """Rays of a view's pixels at its working resolution.

    Returns origin (3,), dirs (h*w*N, 3) float64, alpha (h*w*N,) float32, ray_factor
    (h*w*N,) float64 = cos^3(theta) / (fx fy N) (App. A), pixel index (h*w*N,) int64.
    """
    cam = view.camera
    h, w = view.alpha.shape
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    centres = np.stack([jj.ravel(), ii.ravel()], 1)
    offsets = np.zeros((1, 2)) if rays_per_pixel == 1 else _SUBPIXEL_4
    px = (centres[:, None, :] + offsets[None]).reshape(-1, 2)
    dirs = cam.pixel_rays(px)
    cos = np.clip(dirs @ cam.forward, 1e-6, 1.0)
    factor = cos ** 3 / (cam.fx * cam.fy * len(offsets))
    pixel = np.repeat(np.arange(h * w), len(offsets))
    return cam.centre, dirs, view.alpha.ravel()[pixel], factor, pixel


# ---------------------------------------------------------------------------- init
def _sat(image: np.ndarray) -> np.ndarray:
    """Summed-area table (h+1, w+1, c) float64 of an (h, w) or (h, w, c) image."""
    img = image[:, :, None] if image.ndim == 2 else image
    sat = np.zeros((img.shape[0] + 1, img.shape[1] + 1, img.shape[2]), np.float64)
    np.cumsum(np.cumsum(img, axis=0, dtype=np.float64), axis=1, out=sat[1:, 1:])
    return sat


def box_means(grid: Grid, camera: Camera, image: np.ndarray, min_visible: float = 0.5,
              lo: Optional[np.ndarray] = None, size: Optional[float] = None):
    """Mean of ``image`` over each cell's projected bounding box in one view.

    ``lo``/``size`` replace the cells' cubes (lowest corners (m, 3), edge) when given.
    Returns means (m, c) float32 and visible (m,) bool. InputError when ``lo`` is not (m, 3)
    (the kernel, which numba does not bounds-check, would read past it).
    """
    if lo is not None and np.shape(lo) != (len(grid), 3):
        raise InputError(f"box_means: lo has shape {np.shape(lo)}, expected ({len(grid)}, 3)")
    sat = _sat(image)
    out = np.zeros((len(grid), sat.shape[2]), np.float32)
    vis = np.zeros(len(grid), np.uint8)
    if len(grid):
        intr = np.array([camera.fx, camera.fy, camera.cx, camera.cy])
        lo = grid.corners() if lo is None else lo
        size = grid.cell_size if size is None else size
        over_range(_kernels._cell_box_means, len(grid), np.ascontiguousarray(lo, dtype=np.float64),
                   float(size), np.ascontiguousarray(camera.cv_from_world), intr,
                   np.array(camera.distortion, dtype=np.float64), sat, min_visible, out, vis)
    return out, vis.astype(bool)


def initialise(grid: Grid, views: list[ViewImages], t_floor: float = 1e-3) -> np.ndarray:
    """§5 initialisation: alpha_c = min over views that see c of the mean alpha in its projection.

    A cell no view sees gets alpha 0 (nothing supports it). Returns t (m,) float32 in
    [t_floor, 1].
    """
    alpha = np.full(len(grid), np.inf, np.float32)
    for v in views:
        mean, vis = box_means(grid, v.camera, v.alpha)
        alpha = np.where(vis, np.minimum(alpha, mean[:, 0]), alpha)
    alpha[~np.isfinite(alpha)] = 0.0
    return np.clip(1.0 - alpha, t_floor, 1.0).astype(np.float32)


def cell_colours(grid: Grid, views: list[ViewImages]) -> np.ndarray:
    """Mean foreground colour of every cell over its projections, weighted by alpha. (m, 3)."""
    acc = np.zeros((len(grid), 3), np.float64)
    wsum = np.zeros(len(grid), np.float64)
    for v in views:
        if v.colour is None:
            continue
        rgba = np.concatenate([v.colour * v.alpha[:, :, None], v.alpha[:, :, None]], axis=2)
        mean, vis = box_means(grid, v.camera, rgba)
        wgt = np.where(vis, mean[:, 3], 0.0)
        acc += np.where(vis[:, None], mean[:, :3], 0.0)
        wsum += wgt
    out = np.where(wsum[:, None] > 1e-9, acc / np.maximum(wsum[:, None], 1e-9), 0.5)
    return np.clip(out, 0, 1).astype(np.float32)


# ---------------------------------------------------------------------------- carving
def carve(grid: Grid, views: list[ViewImages], *, carve_alpha: float, core: float) -> int:
    """Empty every cell that some view sees as certain background.

    A view sees a cell as certain background when every pixel under the projection of the
    cell's central core (a cube of ``core`` times the cell edge) has alpha <= carve_alpha.
    This is the ray-carving rule of space carving evaluated in image space with summed-area
    tables (O(cells x views), no ray is traced). Returns the number of cells carved.
    """
    inset = 0.5 * (1.0 - core) * grid.cell_size
    carved = np.zeros(len(grid), bool)
    for v in views:
        foreground = (v.alpha > carve_alpha).astype(np.float32)
        count, vis = box_means(grid, v.camera, foreground, min_visible=1.0,
                               lo=grid.corners() + inset, size=core * grid.cell_size)
        carved |= vis & (count[:, 0] == 0.0)
    carved &= grid.t < 1.0
    grid.t[carved] = 1.0
    return int(carved.sum())


# ---------------------------------------------------------------------------- the solve
@dataclass
class RaySystem:
    """All traced rays of one level: crossings, Appendix A weights, coefficients, alpha."""

    crossings: RayCrossings
    weight: np.ndarray      # (nnz,) float32
    coef: np.ndarray        # (nnz,) float32, path length in cell edges
    alpha: np.ndarray       # (n_rays,) float32
    n_pixels: int           # all working-resolution rays of all views (N per pixel)
    alpha_untraced: float   # sum of alpha_p over the rays left out of the system


def build_system(grid: Grid, views: list[ViewImages], params: ReconstructParams) -> tuple[RaySystem, dict]:
    """Trace the rays the solve needs once, every view's in one call; carve first when asked."""
    skips = {"background_rays_not_traced": 0, "rays_missing_cells": 0, "cells_carved": 0}
    if params.carve:
        skips["cells_carved"] = carve(grid, views, carve_alpha=params.carve_alpha, core=params.carve_core)
    origins, dirs, alphas, factors = [], [], [], []
    n_pixels = 0
    for v in views:
        o, d, a, f, _ = view_rays(v, params.rays_per_pixel)
        n_pixels += len(a)
        if params.carve:  # certain background was carved: its rays cross nothing to fit
            keep = a > params.carve_alpha
            skips["background_rays_not_traced"] += int((~keep).sum())
            d, a, f = d[keep], a[keep], f[keep]
        origins.append(np.broadcast_to(o, d.shape))
        dirs.append(d)
        alphas.append(a)
        factors.append(f)
    rc = trace_rays(grid, np.concatenate(origins), np.concatenate(dirs))
    system = _system(rc, np.concatenate(alphas), np.concatenate(factors), n_pixels)
    skips["rays_missing_cells"] = rc.n_rays - system.crossings.n_rays
    return system, skips


def ray_system(grid: Grid, origins: np.ndarray, dirs: np.ndarray, alpha: np.ndarray,
               ray_factor: np.ndarray | None = None) -> RaySystem:
    """A RaySystem from explicit rays (tests, analytic cases). ray_factor defaults to 1."""
    alpha = np.asarray(alpha, np.float32)
    factor = np.ones(len(alpha)) if ray_factor is None else np.asarray(ray_factor, np.float64)
    return _system(trace_rays(grid, origins, dirs), alpha, factor, len(alpha))


def _system(rc: RayCrossings, alpha: np.ndarray, factor: np.ndarray, n_pixels: int) -> RaySystem:
    """The RaySystem of traced rays: rays that cross no cell are left out (their alpha is
    counted as untraced error); the crossings themselves are not copied."""
    hits = np.diff(rc.offsets) > 0
    offsets = np.concatenate([[0], rc.offsets[1:][hits]]).astype(np.int64)  # empty rays own no entries
    kept = RayCrossings(offsets, rc.cells, rc.entry, rc.length)
    return RaySystem(kept, pixel_weights(rc, factor), rc.length.astype(np.float32),
                     np.asarray(alpha[hits], np.float32), n_pixels, float(alpha[~hits].sum()))


def fit_error(grid: Grid, system: RaySystem, params: ReconstructParams) -> float:
    """Mean |alpha_render - alpha_photo| over all working-resolution training rays."""
    out = np.empty(system.crossings.n_rays, np.float32)
    rc = system.crossings
    _kernels._render_alpha(rc.offsets, rc.cells, system.coef, grid.t,
                           params.update == "weighted", params.t_floor, out)
    total = float(np.abs(out - system.alpha).sum()) + system.alpha_untraced
    return total / max(system.n_pixels, 1)


def iterate(grid: Grid, system: RaySystem, params: ReconstructParams) -> tuple[float, float]:
    """One §5 iteration; updates grid.t in place. Returns (fit error before, max |dt|)."""
    n_chunks = numba.get_num_threads() if params.parallel else 1
    m = len(grid)
    acc_d = np.zeros((n_chunks, m), np.float64)
    acc_w = np.zeros((n_chunks, m), np.float64)
    err = np.zeros(n_chunks, np.float64)
    rc = system.crossings
    weighted = params.update == "weighted"
    q = np.empty(m, np.float64)
    _kernels._log_t(grid.t, params.t_floor, q)
    over_range(_kernels._iterate, n_chunks, rc.offsets, rc.cells, system.coef, system.weight,
               system.alpha, grid.t, q, weighted, params.t_floor, acc_d, acc_w, err)
    d = acc_d.sum(axis=0)
    w = acc_w.sum(axis=0)
    live = (w > 0) & (grid.t < 1.0)
    t_old = grid.t.astype(np.float64)
    t_new = t_old.copy()
    t_new[live] = t_old[live] + d[live] / w[live]
    np.clip(t_new, params.t_floor, 1.0, out=t_new)  # every cell, updated or not, stays in range
    t_new[t_new > params.cutoff] = 1.0
    max_dt = float(np.abs(t_new - t_old).max()) if m else 0.0
    grid.t[:] = t_new.astype(np.float32)
    error = (float(err.sum()) + system.alpha_untraced) / max(system.n_pixels, 1)
    return error, max_dt


def solve(grid: Grid, system: RaySystem, params: ReconstructParams,
          progress: Optional[Progress] = None, history: Optional[list] = None) -> list:
    """Iterate until max |dt| < tolerance, the fit stops improving, or max_iterations.

    The paper's update is a heuristic and can overshoot (opaque objects): the state with
    the lowest fit error seen is kept, so the solve never ends worse than it started.
    """
    history = [] if history is None else history
    best_error, best_t = np.inf, None
    prev = np.inf
    for it in range(params.max_iterations):
        start = time.perf_counter()
        t_before = grid.t.copy()
        error, max_dt = iterate(grid, system, params)
        if error < best_error:
            best_error, best_t = error, t_before
        history.append({"level": grid.level, "iteration": it, "fit_error_before": error,
                        "max_dt": max_dt, "cells": int((grid.t < 1).sum()),
                        "seconds": time.perf_counter() - start})
        log.info("level %d iteration %d: fit error %.5f, max dt %.4f, %d cells", grid.level, it,
                 error, max_dt, history[-1]["cells"])
        if progress:
            progress(it + 1, params.max_iterations)
        if max_dt < params.tolerance or prev - error < params.min_improvement:
            break
        prev = error
    final_error = fit_error(grid, system, params)
    restored = best_t is not None and best_error < final_error
    if restored:
        grid.t[:] = best_t
    history.append({"level": grid.level, "iteration": "final",
                    "fit_error": min(final_error, best_error), "restored_best": bool(restored),
                    "cells": int((grid.t < 1).sum())})
    return history


# ---------------------------------------------------------------------------- whole
def reconstruct(cameras: list[Camera], alphas: list[np.ndarray], colours: list[Optional[np.ndarray]],
                params: ReconstructParams, progress: Optional[Progress] = None) -> Reconstruction:
    """Estimate per-cell transparency from calibrated alpha images (paper §5).

    Parameters
    ----------
    cameras : n calibrated views (n >= 2)
    alphas : per view, np.ndarray [shape=(h, w), dtype=float32, range [0, 1]] at the camera's size
    colours : per view, np.ndarray [shape=(h, w, 3), dtype=float32] straight C_f, or None

    Raises
    ------
    InputError for fewer than 2 views, size mismatches, non-finite values, an empty hull.
    """
    _check_inputs(cameras, alphas, colours)
    phases = _phases(progress, params)
    timings: dict = {}
    start = time.perf_counter()
    gp = params.grid
    box_min, side = _scene_box(cameras, alphas, params)
    timings["box"] = time.perf_counter() - start

    history: list = []
    skips: dict = {"cells_removed_by_init": 0, "cells_removed_by_cutoff": 0}
    grid = Grid.root(box_min, side)
    t_init = None
    views: list[ViewImages] = []
    for level in range(1, gp.level + 1):
        step = time.perf_counter()
        grid = grid.subdivide()
        final = level == gp.level
        # colour is needed at the finest level only (cell colours); coarser levels resample alpha
        views = [resample_view(c, a, col if final else None,
                               working_scale(c, box_min, side, level, params.pixels_per_cell))
                 for c, a, col in zip(cameras, alphas, colours)]
        fresh = initialise(grid, views, params.t_floor)
        solve_here = final or params.coarse_to_fine
        if params.coarse_to_fine and level > 1:
            # children start from their solved parent, never more opaque than their own views allow
            grid.t = np.maximum(grid.t, fresh).astype(np.float32)
        else:
            grid.t = fresh
        if final:
            over = grid.t > params.cutoff
            skips["cells_over_cutoff_at_init"] = int((over & (grid.t < 1.0)).sum())   # of those removed
            grid.t[over] = 1.0
        before = len(grid)
        grid = grid.compact()
        skips["cells_removed_by_init"] += before - len(grid)
        timings[f"init_level{level}"] = time.perf_counter() - step
        if final:
            t_init = grid.t.copy()
        if solve_here and len(grid) > 0 and params.max_iterations > 0:
            _trace_and_solve(grid, views, params, level, final, phases, history, skips, timings)
    keep = grid.t < 1.0
    t_init = (grid.t if t_init is None else t_init)[keep]  # taken on the same cells, before the solve
    grid = grid.compact()
    step = time.perf_counter()
    colour = cell_colours(grid, views)
    timings["colour"] = time.perf_counter() - step
    hull, subcell, subcell_history = _sub_cell_detail(grid, cameras, alphas, params, phases,
                                                      timings)
    phases.finish()
    timings["total"] = time.perf_counter() - start
    iterations = sum(1 for h in history if h["iteration"] != "final")
    skips["iterations_saved"] = max(0, params.max_iterations * (gp.level if params.coarse_to_fine else 1) - iterations)
    # photo pixels the finest level did not trace: it worked on a coarser pyramid level
    skips["pixels_skipped_by_working_resolution"] = int(sum(a.size for a in alphas)
                                                        - sum(v.alpha.size for v in views))
    return Reconstruction(grid=grid, colour=colour, t_init=t_init.astype(np.float32), history=history,
                          skips=skips, timings=timings,
                          working_sizes=[list(v.alpha.shape[::-1]) for v in views], hull=hull,
                          subcell=subcell, subcell_history=subcell_history)


def _scene_box(cameras: list[Camera], alphas: list[np.ndarray],
               params: ReconstructParams) -> tuple[np.ndarray, float]:
    """The root cell (box_min [shape=(3,)], side) in world units: ``params.grid``'s box made
    a cube, or the visual hull's bounds (``hull_box``). InputError naming the views without
    foreground, which would empty the hull."""
    gp = params.grid
    if gp.box_min is not None:  # GridParams checks it with params.box_problem
        corner, side = gp.root_cell()
        return np.array(corner, np.float64), side
    masks = [_foreground_mask(a, params.carve_alpha) for a in alphas]
    empty = [cameras[k].name for k in views_without_foreground(alphas, params.carve_alpha, masks)]
    if empty:
        raise InputError(f"{len(empty)} of {len(cameras)} views hold no foreground (alpha > "
                         f"{params.carve_alpha:.4f}): {', '.join(empty[:8])}"
                         + (" ..." if len(empty) > 8 else "")
                         + "; check their mattes, or leave those photos out")
    return hull_box(cameras, masks, resolution=gp.hull_resolution, padding=gp.hull_padding)


def _phases(progress: Optional[Progress], params: ReconstructParams) -> Phases:
    """The reconstruction's progress on one scale: each solved level's trace and solve, the
    hull bits, the sub-cell fit, weighted by their shares of the stage's time (measured at
    level 4: the trace and solve 15-25 %, the hull 7-10 %, the fit 64-78 %, on the synthetic
    tree and lego-25; a coarser level costs about a quarter of the next finer one, its working
    images having a quarter of the pixels)."""
    last = params.grid.level
    weights = {}
    for level in (range(1, last + 1) if params.coarse_to_fine else [last]):
        share = 0.25 ** (last - level)
        weights[f"trace{level}"], weights[f"solve{level}"] = 0.15 * share, 0.05 * share
    if params.hull:
        weights["hull"] = 0.1
        if params.subcell_iterations > 0:
            weights["subcell"] = 0.7
    return Phases(progress, weights)


def _trace_and_solve(grid: Grid, views: list[ViewImages], params: ReconstructParams, level: int,
                     final: bool, phases: Phases, history: list, skips: dict,
                     timings: dict) -> None:
    """One level's §5 system (rays through the grid) and its solve, updating ``grid.t`` in
    place; adds to ``history``, the ``skips`` counts and ``timings`` (trace_level<k>,
    solve_level<k>)."""
    step = time.perf_counter()
    system, sys_skips = build_system(grid, views, params)
    for k, v in sys_skips.items():
        skips[k] = skips.get(k, 0) + v
    skips["crossings"] = skips.get("crossings", 0) + int(system.crossings.offsets[-1])
    timings[f"trace_level{level}"] = time.perf_counter() - step
    phases.finish(f"trace{level}")
    step = time.perf_counter()
    n_before = int((grid.t < 1).sum())
    # a coarse cell's opacity is diluted over its volume: the cutoff applies at the finest level only
    level_params = params if final else params.model_copy(update={"cutoff": 1.0})
    solve(grid, system, level_params, phases.part(f"solve{level}"), history)
    phases.finish(f"solve{level}")
    skips["cells_removed_by_cutoff"] += n_before - int((grid.t < 1).sum())
    timings[f"solve_level{level}"] = time.perf_counter() - step


def _sub_cell_detail(grid: Grid, cameras: list[Camera], alphas: list[np.ndarray],
                     params: ReconstructParams, phases: Phases, timings: dict):
    """Beyond the paper: (hull bits [shape=(m, hull.WORDS), uint64] or None, sub-cell density
    factors [shape=(m, hull.UNITS**3), float32] or None, the fit's history) of the final
    grid, as ``params.hull`` and ``params.subcell_iterations`` ask; adds their timings."""
    if not params.hull:
        return None, None, []
    step = time.perf_counter()
    hull = hull_bits(grid, cameras, alphas, threshold=params.carve_alpha,
                     dilate_px=params.hull_dilate_px)
    timings["hull"] = time.perf_counter() - step
    phases.finish("hull")
    subcell, subcell_history = None, []
    if params.subcell_iterations > 0:
        step = time.perf_counter()
        subcell = refine_subcells(grid, hull, cameras, alphas, params, subcell_history,
                                  phases.part("subcell"))
        timings["subcell"] = time.perf_counter() - step
    return hull, subcell, subcell_history


def initial_state(cameras, alphas, colours, params: ReconstructParams) -> tuple[Reconstruction, list]:
    """The finest grid after the §5 initialisation, before any iteration, and the views at
    its working resolution: the starting point of solver studies and of the lsqr peers."""
    # the state before the solve: no iteration, and none of what follows it (hull, sub-cell fit)
    start = reconstruct(cameras, alphas, colours,
                        params.model_copy(update={"max_iterations": 0, "hull": False}))
    g = start.grid
    views = [resample_view(c, a, col, working_scale(c, g.box_min, g.side, g.level, params.pixels_per_cell))
             for c, a, col in zip(cameras, alphas, colours)]
    return start, views


def views_without_foreground(alphas: list[np.ndarray], carve_alpha: float, masks=None) -> list[int]:
    """Indices of the views whose alpha (h, w) float32 exceeds ``carve_alpha`` nowhere: one
    such view would carve the whole scene away (its matte failed, or it missed the tree)."""
    masks = masks if masks is not None else [_foreground_mask(a, carve_alpha) for a in alphas]
    return [k for k, m in enumerate(masks) if not m.any()]


def _foreground_mask(alpha: np.ndarray, carve_alpha: float) -> np.ndarray:
    """alpha > carve_alpha at <= 256 px, dilated by a pixel so the hull is conservative."""
    scale = min(1.0, 256.0 / max(alpha.shape))
    small = alpha if scale >= 1 else cv2.resize(alpha, (max(1, round(alpha.shape[1] * scale)),
                                                        max(1, round(alpha.shape[0] * scale))),
                                                interpolation=cv2.INTER_AREA)
    mask = (small > carve_alpha * 0.5).astype(np.uint8)
    return cv2.dilate(mask, np.ones((3, 3), np.uint8)).astype(bool)


def _check_inputs(cameras, alphas, colours) -> None:
    if len(cameras) < 2:
        raise InputError(f"{len(cameras)} view(s) given; reconstruction needs at least 2")
    if not (len(cameras) == len(alphas) == len(colours)):
        raise InputError("cameras, alphas and colours must have one entry per view")
    for cam, a, c in zip(cameras, alphas, colours):
        if a.shape != (cam.height, cam.width):
            raise InputError(f"view {cam.name!r}: alpha is {a.shape[1]}x{a.shape[0]} but the camera "
                             f"is {cam.width}x{cam.height}")
        if not np.isfinite(a).all():
            raise InputError(f"view {cam.name!r}: alpha holds non-finite values")
        if a.size and not (a.min() >= 0.0 and a.max() <= 1.0):
            raise InputError(f"view {cam.name!r}: alpha holds values outside [0, 1] ({a.min():g} "
                             f"to {a.max():g}); coverage is a fraction")
        if c is not None and c.shape != (cam.height, cam.width, 3):
            raise InputError(f"view {cam.name!r}: colour has shape {c.shape}")
        if c is not None and not np.isfinite(c).all():
            raise InputError(f"view {cam.name!r}: colour holds non-finite values")
