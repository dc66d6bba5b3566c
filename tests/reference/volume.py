"""Plain-numpy reference of the volume render mode (Eq. 1/2 along each pixel ray).

Written from ``treecore.render.volume.render_volume``'s docstring, not from its kernel: every
ray is cut by each cell's box analytically (slab test), the crossings are composited front to
back, one Python loop per ray and per crossing.
"""
from __future__ import annotations

import numpy as np

SUB, UNITS, HULL_STEPS = 8, 4, 16   # sub-cells and density units a cell axis; points a crossing


def _crossings(grid, o, d):
    """(cell, entry, length) of every cell of ``grid`` the ray o + s d (grid units, s >= 0)
    crosses for a positive length, front to back."""
    lo = grid.coords.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (lo - o) / d
        b = (lo + 1.0 - o) / d
    # a ray parallel to a slab is inside it for every s (-inf, inf) or for none (inf, inf)
    inside_slab = (o >= lo) & (o < lo + 1.0)
    a = np.where(d == 0, np.where(inside_slab, -np.inf, np.inf), a)
    b = np.where(d == 0, np.inf, b)
    s0 = np.maximum(np.minimum(a, b).max(axis=1), 0.0)
    s1 = np.maximum(a, b).min(axis=1)
    hit = np.flatnonzero(s1 > s0 + 1e-12)
    hit = hit[np.argsort(s0[hit], kind="stable")]
    return [(int(c), float(s0[c]), float(s1[c] - s0[c])) for c in hit]


def _unit(bits, c, f):
    """Density unit of cell c holding the point of unit-frame coordinates f, -1 off its hull."""
    i, j, k = np.clip(np.floor(f * SUB).astype(int), 0, SUB - 1)
    b = (i * SUB + j) * SUB + k
    if not (int(bits[c, b // 64]) >> (b % 64)) & 1:
        return -1
    r = SUB // UNITS
    return ((i // r) * UNITS + j // r) * UNITS + k // r


def render_volume(grid, colour, camera, *, weighted=False, t_floor=1e-3, hull=None, subcell=None):
    """(h, w, 4) float64 straight RGBA: one ray through every pixel centre.

    A crossing of length l of a cell of transparency t (clamped to t_floor) lets through
    t ** l (weighted) or t (paper). With hull bits, l counts only inside the hull (HULL_STEPS
    midpoints, each weighted by its unit's density factor when ``subcell`` is given), divided
    by the hull fraction phi: t ** (l_hull / phi), or t ** (l_hull / (phi l)) unweighted; a cell
    with phi 0 keeps t ** l without factors and is empty with them.
    """
    h, w = camera.height, camera.width
    out = np.zeros((h, w, 4))
    if len(grid) == 0:
        return out
    phi = None
    if hull is not None:
        phi = np.array([sum(bin(int(x)).count("1") for x in row) for row in hull]) / SUB ** 3
    o = grid.to_grid_units(np.asarray(camera.centre, float)[None])[0]
    j, i = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dirs = camera.pixel_rays(np.stack([j.ravel(), i.ravel()], 1))
    for r, d in enumerate(dirs):
        d = d / np.linalg.norm(d)
        trans, rgb = 1.0, np.zeros(3)
        for c, s0, length in _crossings(grid, o, d):
            if grid.t[c] >= 1:
                continue
            tc = max(float(grid.t[c]), t_floor)
            if phi is not None and phi[c] > 0:
                inside = 0.0
                for q in range(HULL_STEPS):
                    u = _unit(hull, c, o + d * (s0 + (q + 0.5) / HULL_STEPS * length) - grid.coords[c])
                    if u >= 0:
                        inside += 1.0 if subcell is None else float(subcell[c, u])
                le = length * inside / HULL_STEPS / phi[c]
                tc = tc ** (le if weighted else le / length)
            elif phi is not None and subcell is not None:
                continue  # phi 0 with factors: empty
            elif weighted:
                tc = tc ** length
            rgb += (1.0 - tc) * trans * colour[c]
            trans *= tc
        a = 1.0 - trans
        out.flat[4 * r:4 * r + 4] = [*(np.clip(rgb / a, 0, 1) if a > 1e-6 else np.zeros(3)), a]
    return out
