"""Beyond the paper: density inside each cell, fitted to the photos on the sub-cell hull.

The §5 solve gives a cell one transparency t; the sub-cell hull (``treecore.hull``) says where
in the cell the leaves may be, and the volume render spreads the cell's optical depth evenly
over those sub-cells. Here the spread is fitted too: each cell is cut into ``UNITS``^3 units
(2^3 hull sub-cells each) with a density factor g >= 0, starting at 1 (the even spread), and
a few SART passes over every photo pixel's ray move the factors so that the render's alpha
meets the photo's:

    tau_model = sum over the ray's in-hull points of sigma_c * ds * g_unit,
    sigma_c = -log t_c / phi_c (the cell's optical depth per unit length of hull),

each ray's residual tau_photo - tau_model spread over its units in proportion to their
coefficients and weighted by the ray's transmittance exp(-min(tau_model, tau_photo)), so the
fit weighs alpha errors, not log-transmittance errors (synthetic tree, held-out alpha MAE:
0.0305 after 4 passes unweighted; weighted 0.0304 / 0.0296 / 0.0288 after 1 / 2 / 3; README,
Benchmarks). All units move together at the end of a pass (threads over fixed chunks of
rays, ``treecore._threads``, one accumulator row per chunk, so the result is the same for a
fixed thread count).

Rays are those of the photos at ``subcell_pixels_per_cell`` pixels per cell, near the
silhouettes (``MARGIN_PX``): the factors are finer than a cell, and at the reconstruction's
2.5 pixels a cell the fit overfits the coarse pixels (0.0316 at half size). Rays that meet
no hull point are dropped after the first pass, as nothing they see can change. The first
pass also records each kept ray's terms (the units it meets and their coefficients, 8 bytes
a unit, up to ``subcell_record_mb``: by default a quarter of the memory available, at most
2 GB), and the later passes read those instead of walking the rays again, to the same bits: on
the synthetic tree 20 terms a ray, 164 MB for the 1.03 M rays, the second pass 0.15 s
instead of 2.4 s (README, Benchmarks). Measured ways to spend less, not kept: every other
pixel (a checkerboard) needs 3 passes for the 2 passes' 0.0296 and saves 1 s of 4.3; the
walk, not the sampling, is most of a pass (1.55 s of 2.1 s with one point per crossing);
tracing the rays' crossings once (``traversal.trace_rays``) and reusing them made the later
passes 1.0 s instead of 1.9 s but the first 3.2 s instead of 2.4 s.
"""
from __future__ import annotations

import logging
import time
from typing import Callable, NamedTuple, Optional, Sequence

import cv2
import numba
import numpy as np

from .._hull_kernels import UNITS
from .._threads import over_range
from ..camera import Camera
from ..grid import Grid
from ..hull import check_hull, hull_fraction
from ..params import ReconstructParams
from ..resample import resample_photo
from ..traversal.api import _ray_arrays, walk_tables
from . import _subcell_kernels

log = logging.getLogger(__name__)

STEPS = 8
"""Points per ray-cell crossing in the fit (the render takes 16: same held-out error, measured)."""
MAX_FACTOR = 64.0
"""Largest density factor: a unit may hold at most this many times its cell's even share."""
RECORD_AUTO_MAX_MB = 2048.0
"""The most the recorded terms take when ``subcell_record_mb`` is left to choose (None)."""
RECORD_FALLBACK_MB = 256.0
"""The budget chosen where the memory available cannot be read."""
MARGIN_PX = 2
"""Pixels farther than this from a view's silhouette are not traced: the hull's sub-cells
project inside every silhouette, so their rays meet no hull point (synthetic tree: none of
the 1.03 M rays that meet one lies outside a 1 px margin)."""


def record_budget_mb(setting: Optional[float], meminfo: str = "/proc/meminfo") -> float:
    """MB the first pass may record: ``setting`` when given; for None a quarter of the memory
    available now (``MemAvailable`` in ``meminfo``, Linux), at most RECORD_AUTO_MAX_MB, and
    RECORD_FALLBACK_MB where that cannot be read. The factors are the same for any budget."""
    if setting is not None:
        return float(setting)
    try:
        with open(meminfo) as f:
            kib = next(int(line.split()[1]) for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return RECORD_FALLBACK_MB
    return min(RECORD_AUTO_MAX_MB, kib / 1024.0 / 4.0)


class _Rays(NamedTuple):
    """A view's rays, walked through the grid in every pass."""
    o: np.ndarray    # (n, 3) float64, grid-unit origins
    d: np.ndarray    # (n, 3) float64, unit directions
    tau: np.ndarray  # (n,) float64, the photo's optical depth


def _view_rays(grid: Grid, camera: Camera, alpha: np.ndarray, scale: float,
               params: ReconstructParams) -> _Rays:
    """Grid-unit origins and dirs (n, 3) of one view's pixels at ``scale`` within MARGIN_PX
    of its silhouette (alpha > carve_alpha), and the photo's optical depth tau (n,) =
    -log(max(1 - alpha, t_floor)) there."""
    cam, a, _ = resample_photo(camera, np.asarray(alpha, np.float32), None, min(scale, 1.0))
    near = cv2.dilate((a > params.carve_alpha).astype(np.uint8), np.ones((2 * MARGIN_PX + 1,) * 2, np.uint8))
    ii, jj = np.nonzero(near)
    o, d = _ray_arrays(grid, cam.centre, cam.pixel_rays(np.stack([jj + 0.5, ii + 0.5], 1)))
    tau = -np.log(np.maximum(1.0 - a[ii, jj].astype(np.float64), params.t_floor))
    return _Rays(o, d, tau)


class _Recorded(NamedTuple):
    """A view's rays that met the hull, as the first pass recorded their terms
    (``_subcell_kernels``): ray r's are units[offsets[r]:offsets[r + 1]] and coef[...]."""
    offsets: np.ndarray  # (n + 1,) int64
    units: np.ndarray    # (offsets[n],) int32, cell * UNITS**3 + unit
    coef: np.ndarray     # (offsets[n],) float32
    tau: np.ndarray      # (n,) float64, the photo's optical depth


def _recorded(rec_units, rec_coef, rec_used, counts, tau) -> _Recorded:
    """The chunks' records (``_refine_pass``: (n_chunks, cap) arrays, rec_used terms each, in
    ray order) joined, with ``counts`` (n,) the terms of each hit ray."""
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    units = np.concatenate([rec_units[ch, :n] for ch, n in enumerate(rec_used)])
    coef = np.concatenate([rec_coef[ch, :n] for ch, n in enumerate(rec_used)])
    return _Recorded(offsets, units, coef, np.ascontiguousarray(tau))


def _view_pass(view_rays, share: int, walk: tuple, density, num, den, err):
    """One pass of the fit over one view's rays, added to the accumulators num, den, err
    (``_subcell_kernels``). ``view_rays``: ``_Rays``, walked through the grid with
    the kernel's ``walk`` arguments (level ... steps), each chunk recording up to ``share``
    terms; or a ``_Recorded``, read. Returns what the next pass needs of the rays that met the
    hull (a ``_Recorded`` when every chunk's terms fitted, else their ``_Rays``) and the
    number of terms recorded."""
    if isinstance(view_rays, _Recorded):
        over_range(_subcell_kernels._refine_recorded, num.shape[0], view_rays.offsets, view_rays.units,
                   view_rays.coef, view_rays.tau, density, num, den, err)
        return view_rays, 0
    o, d, tau = view_rays
    chunks = num.shape[0]
    rec_units = np.empty((chunks, share), np.int32)  # np.empty: pages never written take no memory
    rec_coef = np.empty((chunks, share), np.float32)
    rec_count = np.zeros(len(tau), np.int32)
    rec_used = np.zeros(chunks, np.int64)
    hit = np.zeros(len(tau), np.uint8)
    over_range(_subcell_kernels._refine_pass, chunks, o, d, tau, *walk, density, num, den, hit, err,
               rec_units, rec_coef, rec_count, rec_used)
    keep = hit == 1
    if share > 0 and (rec_used >= 0).all():
        return _recorded(rec_units, rec_coef, rec_used, rec_count[keep], tau[keep]), int(rec_used.sum())
    return _Rays(np.ascontiguousarray(o[keep]), np.ascontiguousarray(d[keep]), np.ascontiguousarray(tau[keep])), 0


def cell_sigma(t: np.ndarray, bits: np.ndarray, t_floor: float) -> np.ndarray:
    """sigma [shape=(m,), float64]: each cell's optical depth per grid unit of its hull,
    -log(max(t, t_floor)) / phi (phi the hull fraction; 0 for a cell with no hull)."""
    phi = hull_fraction(bits)
    return np.where(phi > 0, -np.log(np.maximum(np.asarray(t, np.float64), t_floor))
                    / np.maximum(phi, 1e-12), 0.0)


def refine_subcells(grid: Grid, hull: np.ndarray, cameras: Sequence[Camera],
                    alphas: Sequence[np.ndarray], params: ReconstructParams,
                    history: Optional[list] = None,
                    progress: Optional[Callable[[int, int], None]] = None) -> np.ndarray:
    """Density factors of every cell's units fitted to the photos (module docstring).

    Parameters
    ----------
    grid : the solved grid, m cells (grid.t < 1 for the cells kept)
    hull : np.ndarray [shape=(m, hull.WORDS), dtype=uint64]: the cells' sub-cell hull bits
    cameras, alphas : the input views; alpha [shape=(h, w), float32, range [0, 1]] at the
        camera's size
    params : ReconstructParams: subcell_iterations (passes), subcell_pixels_per_cell, update
        ('weighted': Beer-Lambert along the crossing; 'paper': one transparency per cell),
        t_floor
    history : a list to append one dict per pass to: iteration, fit_error
        (mean |alpha_model - alpha_photo| over the rays that meet the hull, before the pass),
        rays (that meet the hull), rays_walked (traced through the grid in the pass, the others
        read from the terms the first pass recorded), seconds; the first pass also
        record_budget_mb (``record_budget_mb``)
    progress : progress(done, total) after each view of the first pass and after each later
        pass (total = views + passes - 1)

    Returns
    -------
    np.ndarray [shape=(m, UNITS**3), dtype=float32, range [0, MAX_FACTOR]]: the factors g
    (all 1 when subcell_iterations is 0)
    """
    from .api import working_scale  # the pyramid rule of the reconstruction

    m = len(grid)
    bits = check_hull(hull, m, "refine_subcells")
    density = np.ones((m, UNITS ** 3), np.float32)
    if m == 0 or params.subcell_iterations == 0:
        return density
    t = np.ascontiguousarray(grid.t, np.float32)
    skip, corner = walk_tables(grid)
    index = grid.flat_index()
    coords = np.ascontiguousarray(grid.coords, np.int32)
    walk = (grid.level, skip, corner, index, t, coords, bits, cell_sigma(t, bits, params.t_floor),
            params.update == "weighted", STEPS)
    chunks = numba.get_num_threads()
    scales = [working_scale(cam, grid.box_min, grid.side, grid.level, params.subcell_pixels_per_cell)
              for cam in cameras]
    rays: list = [None] * len(cameras)  # made view by view in the first pass, then only those kept
    # entries (int32 unit + float32 coefficient) the first pass may record for the later ones
    budget_mb = record_budget_mb(params.subcell_record_mb)
    budget = int(budget_mb * 2 ** 20) // 8 if m * UNITS ** 3 < 2 ** 31 else 0
    steps_total = len(cameras) + params.subcell_iterations - 1
    for it in range(params.subcell_iterations):
        start = time.perf_counter()
        num = np.zeros((chunks, m * UNITS ** 3))
        den = np.zeros((chunks, m * UNITS ** 3))
        err = np.zeros(chunks)
        kept = []
        walked = 0
        for v, view_rays in enumerate(rays):
            if view_rays is None:
                view_rays = _view_rays(grid, cameras[v], alphas[v], scales[v], params)
            if isinstance(view_rays, _Rays):
                walked += len(view_rays.tau)
            # each chunk may take its part of what is left, so the views are recorded in order
            # until the budget runs out (only in a first pass that has passes after it)
            share = budget // chunks if it == 0 and it + 1 < params.subcell_iterations else 0
            view_rays, used = _view_pass(view_rays, share, walk, density, num, den, err)
            budget -= used
            kept.append(view_rays)
            if progress and it == 0:
                progress(v + 1, steps_total)
        rays = kept  # rays that meet no hull point never change anything
        n_rays = sum(len(r.tau) for r in rays)
        total_den = den.sum(0)
        step = np.where(total_den > 0, num.sum(0) / np.maximum(total_den, 1e-300), 0.0)
        density = np.clip(density.ravel() + step, 0.0, MAX_FACTOR).astype(np.float32).reshape(m, -1)
        record = {"iteration": it, "fit_error": float(err.sum() / max(n_rays, 1)),
                  "rays": n_rays, "rays_walked": walked, "seconds": time.perf_counter() - start}
        if it == 0:
            record["record_budget_mb"] = round(budget_mb, 1)
        log.info("sub-cell pass %d: fit error %.4f over %d rays, %.2f s", it, record["fit_error"],
                 n_rays, record["seconds"])
        if history is not None:
            history.append(record)
        if progress and it > 0:
            progress(len(cameras) + it, steps_total)
    return density
