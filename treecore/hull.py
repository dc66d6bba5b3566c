"""The sub-cell visual hull: which parts of each cell every photo's silhouette allows.

A grid cell spans several photo pixels (5 at level 4 and 512 px), so the cell's opacity alone
cannot say where inside the cell the leaves are. The photos' silhouettes can: a point that
some view sees as certain background holds nothing. Each cell is cut into ``SUB``^3 sub-cells
and a sub-cell is kept when its centre projects onto foreground (alpha > threshold) in every
view whose frame holds it: the visual hull at sub-cell resolution, ``SUB``^3 bits a cell.

Two stages read the bits (README, "Sub-cell hull"):

* textures (§6): among the texels a cell may take, those whose pixel's ray crosses the cell
  inside the hull go first, texels whose ray misses the hull inside the cell are never
  taken, and the pixels no billboard took go to the billboard with the most hull on their
  ray (``treecore.billboard``), each point on the ray counted by its unit's fitted density
  when the sub-cell density fit ran (below);
* the volume render: a cell's optical depth is concentrated on its hull sub-cells (a ray
  crossing length l of the cell, l_h of it inside the hull, sees t ** (l_h / phi), phi the
  cell's hull fraction, so the cell's mean optical depth over all rays is unchanged), and
  beyond that weighted unit by unit by the density factors the sub-cell refinement fits to
  the photos (``treecore.opacity.subcell``: ``UNITS``^3 units a cell, each 2^3 sub-cells).

Bits layout: sub-cell (i, j, k) along (x, y, z) of the cell's corner frame is bit
``b = (i * SUB + j) * SUB + k`` of word ``b >> 6`` (bit ``b & 63``) of the cell's row.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from ._hull_kernels import SUB, UNITS, WORDS, _hull_bits
from ._threads import over_range
from .camera import Camera
from .errors import InputError
from .grid import Grid
from .resample import resample_photo

__all__ = ["SUB", "UNITS", "WORDS", "hull_bits", "hull_fraction", "check_hull", "check_subcell"]


def hull_bits(grid: Grid, cameras: Sequence[Camera], alphas: Sequence[np.ndarray], *,
              threshold: float = 1.0 / 255.0, max_side: int = 1024, dilate_px: int = 0) -> np.ndarray:
    """The sub-cell visual hull of every cell of ``grid``.

    Parameters
    ----------
    grid : m cells
    cameras, alphas : the input views; alpha [shape=(h, w), float32, range [0, 1]] at the
        camera's size
    threshold : alpha <= threshold is certain background (ReconstructParams.carve_alpha)
    max_side : silhouettes larger than this many pixels across are shrunk to it first (area
        average, so a shrunk pixel is foreground when any photo pixel under it is)
    dilate_px : grow each silhouette by this many pixels (at its working size) against
        calibration error; 0 keeps the photos' own outline

    Returns
    -------
    np.ndarray [shape=(m, WORDS), dtype=uint64]: the module docstring's bits
    """
    if len(cameras) != len(alphas) or not cameras:
        raise InputError(f"hull_bits: {len(cameras)} cameras and {len(alphas)} alpha images")
    scaled, masks = [], []
    for cam, alpha in zip(cameras, alphas):
        scale = min(1.0, max_side / max(cam.width, cam.height))
        small_cam, small, _ = resample_photo(cam, np.asarray(alpha, np.float32), None, scale)
        mask = (small > (threshold if scale >= 1.0 else threshold * scale * scale)).astype(np.uint8)
        if dilate_px > 0:
            mask = cv2.dilate(mask, np.ones((2 * dilate_px + 1,) * 2, np.uint8))
        scaled.append(small_cam)
        masks.append(mask)
    stack = np.zeros((len(masks), max(m.shape[0] for m in masks), max(m.shape[1] for m in masks)),
                     np.uint8)
    for k, mask in enumerate(masks):
        stack[k, :mask.shape[0], :mask.shape[1]] = mask
    out = np.zeros((len(grid), WORDS), np.uint64)
    if len(grid):
        over_range(_hull_bits, len(grid), np.ascontiguousarray(grid.corners(), np.float64),
                   float(grid.cell_size), np.ascontiguousarray([c.cv_from_world for c in scaled], np.float64),
                   np.array([[c.fx, c.fy, c.cx, c.cy] for c in scaled], np.float64),
                   np.array([c.distortion for c in scaled], np.float64), stack,
                   np.array([[c.width, c.height] for c in scaled], np.int64), out)
    return out


def hull_fraction(bits: np.ndarray) -> np.ndarray:
    """phi: the fraction of each cell's sub-cells in the hull, [shape=(m,), float64, [0, 1]]."""
    return np.bitwise_count(np.asarray(bits, np.uint64)).sum(axis=1, dtype=np.int64) / float(SUB ** 3)


def check_hull(bits, n_cells: int, where: str) -> np.ndarray:
    """``bits`` as a C-contiguous (n_cells, WORDS) uint64 array, or InputError naming ``where``."""
    arr = np.asarray(bits)
    if arr.shape != (n_cells, WORDS) or arr.dtype.kind not in "ui":
        raise InputError(f"{where}: hull bits have shape {arr.shape} and dtype {arr.dtype}; "
                         f"expected ({n_cells}, {WORDS}) uint64")
    return np.ascontiguousarray(arr, np.uint64)


def check_subcell(density, n_cells: int, where: str) -> np.ndarray:
    """Sub-cell density factors as a C-contiguous (n_cells, UNITS**3) float32 array of finite
    values >= 0, or InputError naming ``where``."""
    arr = np.asarray(density)
    if arr.shape != (n_cells, UNITS ** 3) or arr.dtype.kind != "f":
        raise InputError(f"{where}: sub-cell densities have shape {arr.shape} and dtype {arr.dtype}; "
                         f"expected ({n_cells}, {UNITS ** 3}) float32")
    arr = np.ascontiguousarray(arr, np.float32)
    if not (np.isfinite(arr).all() and (arr >= 0).all()):
        raise InputError(f"{where}: sub-cell densities must be finite and >= 0")
    return arr
