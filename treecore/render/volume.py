"""Volume render mode: cells composited by Eq. 1/2 along every pixel ray."""
from __future__ import annotations

from typing import Optional

import numba
import numpy as np

from .._threads import over_range
from ..camera import Camera
from ..errors import InputError
from ..grid import Grid
from ..hull import UNITS, WORDS, check_hull, check_subcell, hull_fraction
from ..traversal.api import _ray_arrays, walk_tables
from ._volume_kernels import _render_volume
from .billboards import straight_rgba


def render_volume(grid: Grid, colour: np.ndarray, camera: Camera, *, weighted: bool = False,
                  t_floor: float = 1e-3, hull: Optional[np.ndarray] = None,
                  subcell: Optional[np.ndarray] = None, pixels: Optional[np.ndarray] = None,
                  rows_per_batch: int = 256) -> np.ndarray:
    """Render the grid from ``camera`` at its size, one ray through every pixel centre.

    Parameters
    ----------
    colour : np.ndarray [shape=(len(grid), 3), dtype=float32]: colour of each cell
    weighted : Beer-Lambert per cell edge crossed (the 'weighted' solver's model) instead of
        one transparency per cell crossed (the paper's Eq. 8)
    hull : beyond the paper: the cells' sub-cell hull bits [shape=(len(grid), hull.WORDS),
        uint64] (``treecore.hull``): each cell's opacity is concentrated on its hull sub-cells
        (a crossing sees t ** (l_hull / phi)); None: uniform cells
    subcell : beyond the paper, with ``hull``: the density factor of each of a cell's
        hull.UNITS**3 units [shape=(len(grid), UNITS**3), float32, >= 0]
        (``treecore.opacity.subcell``), which weighs l_hull point by point; None: factor 1
    pixels : np.ndarray [shape=(h, w), dtype=bool] or None: trace only these pixels' rays (the
        others stay 0, each traced one exactly as in a full render); None: every pixel

    Returns
    -------
    rgba : np.ndarray [shape=(h, w, 4), dtype=float32]: straight (un-premultiplied) colour, alpha
    """
    h, w = camera.height, camera.width
    out = np.zeros((h * w, 4), np.float32)
    if len(grid) == 0:
        return out.reshape(h, w, 4)
    _check_grid_and_colour(grid, colour)
    skip, corner = walk_tables(grid)
    index = grid.flat_index()
    t = np.ascontiguousarray(grid.t, np.float32)
    col = np.ascontiguousarray(colour, np.float32)
    coords = np.ascontiguousarray(grid.coords, np.int32)
    density = np.zeros((0, UNITS ** 3), np.float32)
    if hull is None:
        bits, phi = np.zeros((0, WORDS), np.uint64), np.zeros(0)
    else:
        bits = check_hull(hull, len(grid), "render_volume")
        phi = hull_fraction(bits)
        if subcell is not None:
            density = check_subcell(subcell, len(grid), "render_volume")
    if pixels is None:
        flat = np.arange(h * w)
    else:
        pixels = np.asarray(pixels)
        if pixels.shape != (h, w):
            raise InputError(f"pixels has shape {pixels.shape}, expected the camera's {(h, w)}")
        flat = np.flatnonzero(pixels)
    px = np.stack([flat % w + 0.5, flat // w + 0.5], 1)
    batch = rows_per_batch * w  # bounded memory for large frames
    for start in range(0, len(flat), batch):
        o, d = _ray_arrays(grid, camera.centre, camera.pixel_rays(px[start:start + batch]))
        traced = np.zeros((len(o), 4), np.float32)
        n_chunks = 4 * numba.get_num_threads()
        over_range(_render_volume, n_chunks, o, d, grid.level, skip, corner, index, t, col, weighted,
                   t_floor, coords, bits, phi, density, n_chunks, traced)
        out[flat[start:start + batch]] = traced
    return straight_rgba(out.reshape(h, w, 4), 1e-6)


def _check_grid_and_colour(grid: Grid, colour) -> None:
    """InputError unless the grid's coords lie in its level's grid, its t are finite in
    [0, 1], and ``colour`` is (len(grid), 3) finite: the kernel indexes by them unchecked."""
    m, n = len(grid), 3 ** grid.level
    coords, t, colour = np.asarray(grid.coords), np.asarray(grid.t), np.asarray(colour)
    if coords.shape != (m, 3) or coords.min() < 0 or coords.max() >= n:
        raise InputError(f"render_volume: grid coords must be (m, 3) in [0, {n}) at level {grid.level}")
    if t.shape != (m,) or not np.isfinite(t).all() or not (t.min() >= 0 and t.max() <= 1):
        raise InputError("render_volume: grid.t must be m finite transparencies in [0, 1]")
    if colour.shape != (m, 3):
        raise InputError(f"render_volume: colour must be ({m}, 3), one RGB a cell, got {colour.shape}")
    if not np.isfinite(colour).all():
        raise InputError("render_volume: colour holds non-finite values")


def bundle_volume_model(bundle) -> dict:
    """``render_volume``'s keywords (weighted, t_floor, hull, subcell) for a loaded
    ``treecore.bundle.Bundle``: the model its manifest records the reconstruction solved."""
    recon = bundle.manifest.get("reconstruct", {})
    return {"weighted": recon.get("update") == "weighted", "t_floor": float(recon.get("t_floor", 1e-3)),
            "hull": bundle.hull, "subcell": bundle.subcell}
