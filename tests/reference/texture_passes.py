"""Plain-numpy references of the passes around §6's texture selection, beyond the paper:
completion, shared alpha, occlusion culling and the texels' hull scores.

Written from the docstrings of ``treecore.billboard._kernels`` (``_complete``,
``_share_alpha``, ``_cull_occluded``, ``_hull_scores``) and of its module (billboard geometry,
texel ``(b, a)`` samples the pixel under its centre, clamped to the footprint's pixels), not
from the kernels: per pixel and per cell in Python loops and dictionaries; the hull points
from the pixel's ray cut with the billboard's plane (``Camera.pixel_rays``), not from the
footprint's parametrisation.
"""
from __future__ import annotations

import math

import numpy as np

from .billboard import pixel_range, texel_pixels

VISIBLE = 2                # STATUS_VISIBLE: the cell has a texture in this view
OCCLUDED = 2               # the valid flag of a texture dropped as hidden
SUB, UNITS = 8, 4          # hull sub-cells, density units along each axis of a cell
HULL_SAMPLES = 12          # points on a texel's ray inside its cell


def u8(x: float) -> int:
    """A value in [0, 1] as the nearest of 0..255 (halves up), clamped."""
    return min(max(math.floor(x * 255.0 + 0.5), 0), 255)


# ---------------------------------------------------------------------------- completion
def complete(order, rect, prange, status, colour, alpha, size, times, stamp, hull, rgba):
    """Every pixel with alpha > 0 that no cell selected (times 0) goes to the textured cell
    over it whose texel there scores highest in ``hull`` (all score alike without rows), the
    front-most (first in ``order``) of equals: all its texels over the pixel take the pixel's
    colour and alpha (as uint8; a pixel whose alpha rounds to 0 stays unselected). Returns
    copies (rgba, times, stamp) and the pixels taken; a pixel taken gets times 1 and stamp
    -(cell + 2)."""
    rgba, times, stamp = rgba.copy(), times.copy(), stamp.copy()
    over = {}   # pixel -> [(cell, [its texels over the pixel])], front to back
    for c in order:
        if status[c] != VISIBLE:
            continue
        mine = {}
        for x, p in texel_pixels(rect, prange, c, size).items():
            mine.setdefault(p, []).append(x)
        for p, xs in mine.items():
            over.setdefault(p, []).append((c, xs))
    n = 0
    for p, cells in over.items():
        if times[p] != 0 or not alpha[p] > 0 or u8(float(alpha[p])) == 0:
            continue
        score = [max(int(hull[c, x]) for x in xs) if len(hull) else 0 for c, xs in cells]
        c, xs = cells[score.index(max(score))]        # index: the first of equals
        for x in xs:
            rgba[c, x // size, x % size] = [*(u8(float(v)) for v in colour[p]), u8(float(alpha[p]))]
        times[p] = 1
        stamp[p] = -(c + 2)
        n += 1
    return rgba, times, stamp, n


# ---------------------------------------------------------------------------- shared alpha
def share_alpha(order, rect, prange, status, alpha, size, times, rgba):
    """A copy of ``rgba`` where each selected texel (alpha > 0) of a textured cell has alpha
    1 - t_p ** (1 / k), t_p = 1 - alpha of its pixel and k the times it was selected (at
    least 1), as uint8 and at least 1."""
    rgba = rgba.copy()
    for c in order:
        if status[c] != VISIBLE:
            continue
        for x, p in texel_pixels(rect, prange, c, size).items():
            b, a = divmod(x, size)
            if rgba[c, b, a, 3] == 0:
                continue
            k = max(int(times[p]), 1)
            rgba[c, b, a, 3] = max(u8(1.0 - (1.0 - float(alpha[p])) ** (1.0 / k)), 1)
    return rgba


# ---------------------------------------------------------------------------- culling
def texel_window(rect, prange, c, size, x):
    """The pixels whose centres lie in texel x of cell c (else the one under its middle),
    within the cell's pixels: (row interval, column interval), half-open."""
    u0, u1, v0, v1 = rect[c]
    i0, i1, j0, j1 = prange[c]
    b, a = divmod(x, size)
    dv, du = (v1 - v0) / size, (u1 - u0) / size
    r0, r1 = pixel_range(v0 + b * dv, v0 + (b + 1) * dv, 10 ** 9)
    s0, s1 = pixel_range(u0 + a * du, u0 + (a + 1) * du, 10 ** 9)
    return (max(r0, i0), min(r1, i1)), (max(s0, j0), min(s1, j1))


def cull_occluded(order, rect, prange, size, cull_below, h, w, rgba, valid):
    """Front to back over the textured cells (valid 1), T the product over the kept ones in
    front of 1 - (the most opaque texel of the cell over the pixel): a texture is dropped
    (valid OCCLUDED, texels 0, and it hides nothing) when the largest T * alpha of its
    texels, T over each texel's pixels widened by one pixel each side (within the frame), is
    below ``cull_below``; a texture without texels is kept. Returns copies (rgba, valid), the
    number dropped and each texture's largest T * alpha (nan where not weighed)."""
    rgba, valid = rgba.copy(), valid.copy()
    trans = np.ones((h, w))
    seen = np.full(len(valid), np.nan)
    n = 0
    for c in order:
        if valid[c] != 1:
            continue
        texels = [x for x in range(size * size) if rgba[c, x // size, x % size, 3] > 0]
        if not texels:
            continue
        best = 0.0
        for x in texels:
            (r0, r1), (s0, s1) = texel_window(rect, prange, c, size, x)
            win = trans[max(r0 - 1, 0):min(r1 + 1, h), max(s0 - 1, 0):min(s1 + 1, w)]
            if win.size:
                best = max(best, float((win * (rgba[c, x // size, x % size, 3] / 255.0)).max()))
        seen[c] = best
        if best < cull_below:
            valid[c] = OCCLUDED
            rgba[c] = 0
            n += 1
            continue
        occ = np.zeros((h, w))
        for x in texels:
            (r0, r1), (s0, s1) = texel_window(rect, prange, c, size, x)
            if r1 > r0 and s1 > s0:
                occ[r0:r1, s0:s1] = np.maximum(occ[r0:r1, s0:s1], rgba[c, x // size, x % size, 3] / 255.0)
        covered = occ > 0
        trans[covered] *= 1.0 - occ[covered]
    return rgba, valid, n, seen


# ---------------------------------------------------------------------------- hull scores
def _hull_unit(bits, c, f):
    """Density unit of cell c holding the unit-frame point f (clamped into the cell), -1 when
    its sub-cell is not in the hull (bit (i * SUB + j) * SUB + k, little-endian words)."""
    i, j, k = np.clip(np.floor(np.asarray(f) * SUB).astype(int), 0, SUB - 1)
    b = int((i * SUB + j) * SUB + k)
    if not (int(bits[c, b // 64]) >> (b % 64)) & 1:
        return -1
    r = SUB // UNITS
    return int(((i // r) * UNITS + j // r) * UNITS + k // r)


def hull_scores(camera, centres, cell_size, rect, prange, status, alpha, size, bits, density):
    """(m, M*M) uint8: for each texel of a textured cell, of HULL_SAMPLES points evenly spaced
    over half a cell edge either side of where its pixel's ray (through the pixel centre)
    crosses the billboard's plane (through the cell centre, parallel to the image plane),
    how many lie in the cell's hull, each weighing the density of its unit when ``density``
    has rows (the sum rounded half up, at most 255); 0 over pixels with alpha 0."""
    m = len(centres)
    out = np.zeros((m, size * size), np.uint8)
    eye, fwd = camera.centre, camera.forward
    for c in range(m):
        if status[c] != VISIBLE:
            continue
        corner = centres[c] - 0.5 * cell_size
        for x, (pi, pj) in texel_pixels(rect, prange, c, size).items():
            if not alpha[pi, pj] > 0:
                continue
            d = camera.pixel_rays(np.array([[pj + 0.5, pi + 0.5]]))[0]
            hit = eye + d * (fwd @ (centres[c] - eye)) / (fwd @ d)
            score = 0.0
            for f in np.linspace(-1.0, 1.0, HULL_SAMPLES):
                unit = _hull_unit(bits, c, (hit + f * 0.5 * cell_size * d - corner) / cell_size)
                if unit >= 0:
                    score += float(density[c, unit]) if len(density) else 1.0
            out[c, x] = min(math.floor(score + 0.5), 255)
    return out
