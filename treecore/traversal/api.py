"""Validated entry points of the ray traversal."""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .._threads import over_range
from ..errors import InputError
from ..grid import Grid
from . import _kernels


@dataclass
class RayCrossings:
    """The non-empty cells each ray crosses, front to back (CSR layout).

    Attributes
    ----------
    offsets : np.ndarray [shape=(n_rays + 1,), dtype=int64]: ray r owns entries offsets[r]:offsets[r+1]
    cells : np.ndarray [shape=(nnz,), dtype=int32]: cell ids
    entry : np.ndarray [shape=(nnz,), dtype=float64]: distance from the ray origin where the
        ray enters the cell, grid units (cell edges)
    length : np.ndarray [shape=(nnz,), dtype=float64]: length of the ray inside the cell, grid units
    """

    offsets: np.ndarray
    cells: np.ndarray
    entry: np.ndarray
    length: np.ndarray

    @property
    def n_rays(self) -> int:
        return len(self.offsets) - 1

    def ray(self, r: int) -> slice:
        return slice(int(self.offsets[r]), int(self.offsets[r + 1]))


def _ray_arrays(grid: Grid, origins, dirs) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    if o.ndim == 1:
        o = np.broadcast_to(o, d.shape)
    if d.ndim != 2 or d.shape[1] != 3 or o.shape != d.shape:
        raise InputError(f"origins {o.shape} and dirs {d.shape} must both be (n, 3)")
    if not (np.isfinite(o).all() and np.isfinite(d).all()):
        raise InputError("origins and dirs must be finite")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if (norm == 0).any():
        raise InputError("dirs holds a zero-length direction")
    o_grid = np.ascontiguousarray(grid.to_grid_units(o))
    d_grid = np.ascontiguousarray(d / norm)  # unit in world = unit in grid units (cubic cells)
    return o_grid, d_grid


def walk_tables(grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """The empty-space tables the walk reads: (skip [(n**3,), uint8], corner [(level+1, n), int32]).

    skip[flat finest cell] is the level of its coarsest empty ancestor in the occupancy
    pyramid (``grid.level`` when it has none); corner[k, x] the first finest index of the
    level-k cell holding index x along an axis (see ``_kernels._skip_tables``).
    """
    occ, occ_off = grid.occupancy()
    n = 3 ** grid.level
    skip = np.empty(n ** 3, np.uint8)
    corner = np.empty((grid.level + 1, n), np.int32)
    _kernels._skip_tables(int(grid.level), occ, occ_off, skip, corner)
    return skip, corner


def trace_rays(grid: Grid, origins: np.ndarray, dirs: np.ndarray) -> RayCrossings:
    """Cells with t < 1 crossed by each ray, with entry distances and lengths.

    Parameters
    ----------
    grid : the grid; cells with t >= 1 are empty and skipped
    origins : np.ndarray [shape=(n, 3) or (3,)], world units
    dirs : np.ndarray [shape=(n, 3)], world units, any non-zero length

    Returns
    -------
    RayCrossings with distances in grid units (multiply by grid.cell_size for world units).
    """
    o_grid, d_grid = _ray_arrays(grid, origins, dirs)
    if not (len(o_grid) and len(grid)):
        return RayCrossings(np.zeros(len(o_grid) + 1, np.int64), np.empty(0, np.int32),
                            np.empty(0, np.float64), np.empty(0, np.float64))
    args = _walk_args(grid, o_grid, d_grid)
    crossings = _trace_one_pass(args)
    return crossings if crossings is not None else _trace_two_passes(args)


def _walk_args(grid: Grid, o_grid: np.ndarray, d_grid: np.ndarray) -> tuple:
    """The walk kernels' leading arguments for rays in grid units (``_ray_arrays``): origins,
    directions, level, the skip tables, the flat cell index and t as float32."""
    skip, corner = walk_tables(grid)
    return (o_grid, d_grid, grid.level, skip, corner, grid.flat_index(),
            np.ascontiguousarray(grid.t, dtype=np.float32))


SAMPLE_EVERY = 16
"""The one-pass trace sizes each chunk's region from every SAMPLE_EVERY-th ray's count."""
REGION_MARGIN = 1.25


def _trace_one_pass(args) -> RayCrossings | None:
    """Count a sample of the rays, give each chunk of rays a region REGION_MARGIN times its
    estimate, walk every ray once into its chunk's region, then close the gaps between the
    regions. None when some region was too small (the caller then counts and fills)."""
    o_grid, d_grid, level = args[0], args[1], args[2]
    n = len(o_grid)
    n_chunks = max(1, min(n, 4 * numba.get_num_threads()))
    bounds = (np.arange(n_chunks + 1, dtype=np.int64) * n) // n_chunks
    sample = np.arange(0, n, SAMPLE_EVERY)
    sampled = np.zeros(len(sample), np.int64)
    _kernels._count_crossings(np.ascontiguousarray(o_grid[sample]), np.ascontiguousarray(d_grid[sample]),
                              *args[2:], sampled)
    chunk_of = np.searchsorted(bounds, sample, side="right") - 1
    per_chunk = np.bincount(chunk_of, weights=sampled, minlength=n_chunks)
    room = np.ceil(REGION_MARGIN * SAMPLE_EVERY * per_chunk).astype(np.int64) \
        + np.diff(bounds) // 4 + _kernels.max_crossings(level)
    region = np.zeros(n_chunks + 1, np.int64)
    np.cumsum(room, out=region[1:])
    cells = np.empty(int(region[-1]), np.int32)
    entry = np.empty(int(region[-1]), np.float64)
    length = np.empty(int(region[-1]), np.float64)
    counts = np.empty(n, np.int64)
    overflow = np.zeros(n_chunks, np.uint8)
    over_range(_kernels._walk_into_regions, n_chunks, *args, bounds, region, counts, cells, entry, length,
               overflow)
    if overflow.any():
        return None
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    for c in range(n_chunks):  # regions start at or after their rays' offsets: move left, in order
        dst, stop = offsets[bounds[c]], offsets[bounds[c + 1]]
        src = region[c]
        if src != dst:
            for a in (cells, entry, length):
                a[dst:stop] = a[src:src + stop - dst]
    nnz = int(offsets[-1])
    return RayCrossings(offsets, cells[:nnz], entry[:nnz], length[:nnz])


def _trace_two_passes(args) -> RayCrossings:
    """Count every ray's crossings, then walk again writing them at their offsets."""
    n = len(args[0])
    counts = np.zeros(n, np.int64)
    _kernels._count_crossings(*args, counts)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    nnz = int(offsets[-1])
    cells = np.empty(nnz, np.int32)
    entry = np.empty(nnz, np.float64)
    length = np.empty(nnz, np.float64)
    if nnz:
        over_range(_kernels._fill_crossings, n, *args, offsets, cells, entry, length)
    return RayCrossings(offsets, cells, entry, length)


def pixel_weights(crossings: RayCrossings, ray_factor: np.ndarray) -> np.ndarray:
    """Appendix A weights w = l * A'_s / V_c for every crossing.

    With A'_s = A_s d_e^2 / d_n^2 and a pinhole pixel's footprint, in grid units
    w = l * d_e^2 * ray_factor, where ``ray_factor = cos(theta)**3 / (f_x f_y N)`` per ray:
    theta the ray's angle to the optical axis (the pixel's solid angle shrinks off-axis),
    f_x, f_y the focal lengths in pixels of the working resolution, N rays per pixel.

    Returns
    -------
    w : np.ndarray [shape=(nnz,), dtype=float32]
    """
    per_ray = np.repeat(np.asarray(ray_factor, np.float64), np.diff(crossings.offsets))
    return (crossings.length * crossings.entry ** 2 * per_ray).astype(np.float32)
