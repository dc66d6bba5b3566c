"""numba kernels of the sub-cell visual hull (``treecore.hull``), shared by the stages that read it.

A module of its own, like ``_projection``, so a stage's kernels can import the bit lookups
without compiling another stage's kernels.
"""
from __future__ import annotations

import numba as nb
import numpy as np

SUB = 8                    # sub-cells along each axis of a cell
WORDS = SUB ** 3 // 64     # uint64 words of hull bits a cell
UNITS = 4                  # density units along each axis of a cell (``treecore.opacity.subcell``)


@nb.njit(cache=True)
def _sub_cell(fx, fy, fz):
    """(i, j, k): the sub-cell holding the point (fx, fy, fz) of a cell's unit frame (corner 0,
    edge 1; clamped to the cell). int() truncates where floor would round down, which the
    clamp makes the same: both give 0 for every coordinate below 1 / SUB."""
    return (min(max(int(fx * SUB), 0), SUB - 1),
            min(max(int(fy * SUB), 0), SUB - 1),
            min(max(int(fz * SUB), 0), SUB - 1))


@nb.njit(cache=True)
def _bit(bits, c, i, j, k):
    """Whether sub-cell (i, j, k) of cell c is in the hull."""
    b = (i * SUB + j) * SUB + k
    return (bits[c, b >> 6] >> np.uint64(b & 63)) & np.uint64(1) != 0


@nb.njit(cache=True)
def _hull_unit(bits, c, fx, fy, fz):
    """The density unit (0 .. UNITS**3 - 1) of cell c holding the point at (fx, fy, fz) of the
    cell's unit frame, or -1 when the point's sub-cell is not in the hull.

    Unit (a, b, e) along (x, y, z) is ``(a * UNITS + b) * UNITS + e``; it holds (SUB / UNITS)^3
    sub-cells."""
    i, j, k = _sub_cell(fx, fy, fz)
    if not _bit(bits, c, i, j, k):
        return -1
    r = SUB // UNITS
    return ((i // r) * UNITS + j // r) * UNITS + k // r


@nb.njit(cache=True)
def _unit_on_ray(o, d, s, c, coords, bits):
    """``_hull_unit`` of the point o + s d (grid units) of cell c, whose lowest corner is
    coords[c]."""
    return _hull_unit(bits, c, o[0] + d[0] * s - coords[c, 0], o[1] + d[1] * s - coords[c, 1],
                      o[2] + d[2] * s - coords[c, 2])


@nb.njit(cache=True)
def _on_every_mask(x, y, z, P_all, intr_all, dist_all, masks, mask_size):
    """Whether the world point projects onto foreground in every mask whose frame holds it
    (a point behind a camera or outside its frame is not tested there).

    The projection of ``_projection._project`` written out: calling it here measured 0.76 s
    against 0.47 s for the synthetic tree's hull (medians of 5, side by side)."""
    for k in range(P_all.shape[0]):
        P = P_all[k]
        xc = P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + P[0, 3]
        yc = P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + P[1, 3]
        zc = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
        if zc <= 0.0:
            continue
        a = xc / zc
        b = yc / zc
        k1, k2, p1, p2 = dist_all[k, 0], dist_all[k, 1], dist_all[k, 2], dist_all[k, 3]
        if k1 != 0.0 or k2 != 0.0 or p1 != 0.0 or p2 != 0.0:
            r2 = a * a + b * b
            radial = 1.0 + k1 * r2 + k2 * r2 * r2
            ad = a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a)
            b = b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b
            a = ad
        u = intr_all[k, 0] * a + intr_all[k, 2]
        v = intr_all[k, 1] * b + intr_all[k, 3]
        if not (u >= 0.0 and v >= 0.0 and u < mask_size[k, 0] and v < mask_size[k, 1]):
            continue
        if masks[k, int(v), int(u)] == 0:
            return False
    return True


@nb.njit("void(f8[:, ::1], f8, f8[:, :, ::1], f8[:, ::1], f8[:, ::1], u1[:, :, ::1], i8[:, ::1],"
         " u8[:, ::1], i8, i8)", cache=True, nogil=True)
def _hull_bits(corners, cell_size, P_all, intr_all, dist_all, masks, mask_size, out, c0, c1):
    """out[c]: the hull bits of cells c0 <= c < c1 (``treecore.hull``; the cells in threads by
    ``treecore._threads.over_range``).

    corners : (m, 3) world, each cell's lowest corner; cell_size : edge, world units
    P_all : (n, 3, 4) cv_from_world; intr_all : (n, 4) fx fy cx cy; dist_all : (n, 4) k1 k2 p1 p2
    masks : (n, H, W) 1 on foreground, view k's in [:mask_size[k, 1], :mask_size[k, 0]]
    out : (m, WORDS) uint64, overwritten
    """
    step = cell_size / SUB
    for c in range(c0, c1):
        for w in range(out.shape[1]):
            out[c, w] = 0
        for i in range(SUB):
            for j in range(SUB):
                for k in range(SUB):
                    if _on_every_mask(corners[c, 0] + (i + 0.5) * step, corners[c, 1] + (j + 0.5) * step,
                                      corners[c, 2] + (k + 0.5) * step, P_all, intr_all, dist_all,
                                      masks, mask_size):
                        b = (i * SUB + j) * SUB + k
                        out[c, b >> 6] |= np.uint64(1) << np.uint64(b & 63)
