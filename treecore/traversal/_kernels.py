"""numba kernels: rays through the recursive grid with empty-space skipping.

Coordinates are grid units: the scene cube is [0, n)^3 with n = 3**level finest cells per
axis, so a finest cell has side 1. Ray parameters ``s`` are distances in grid units from the
ray origin along unit directions. At every step the walk jumps over the largest empty cell
of the hierarchy containing the current point, so empty space costs one step per empty
macro-cell, never one per finest cell. That cell is found by one lookup, not a descent from
the root: ``_skip_tables`` stores, per finest cell, the level of its coarsest empty ancestor
(measured: the count and fill passes over the 24-view synthetic tree went from 0.99 s to
0.55 s). ``trace_rays`` walks each ray once (``_walk_into_regions``); the count and fill
passes remain for sizing its regions (a sample) and as its fallback.

Occupancy pyramid: ``occ`` is the concatenation of uint8 arrays for levels 0..L-1 (level k has
(3**k)^3 entries, x fastest... see ``_flat``), ``occ_off[k]`` their offsets; the walk reads
the tables ``_skip_tables`` derives from it. ``index`` holds,
for every finest cell, the id of its cell in the cell arrays, or -1 when empty; a cell whose
transparency ``t`` is >= 1 counts as empty too (the solver empties cells without rebuilding).

fastmath stays off: the slab test relies on exact IEEE behaviour at boundaries.
"""
from __future__ import annotations

import numba as nb
import numpy as np

EPS = 1e-7  # grid units; coordinates are <= 3**5, so double precision resolves ~1e-13
FAR = 1e4
"""A ray that meets the grid farther than this many grid sides from its origin is walked from
its entry point: from a camera 1e8 sides away, s + EPS == s in double precision and the walk
stalled, silently tracing a few cells of every ray."""


@nb.njit(cache=True)
def _flat(i, j, k, n):
    return (k * n + j) * n + i


@nb.njit(cache=True)
def _clip_to_box(ox, oy, oz, dx, dy, dz, n):
    """Entry and exit ray parameters of the cube [0, n]^3 (s_in >= 0); s_in > s_out if missed."""
    s_in = 0.0
    s_out = np.inf
    o = (ox, oy, oz)
    d = (dx, dy, dz)
    for a in range(3):
        if d[a] == 0.0:
            if o[a] < 0.0 or o[a] > n:
                return 1.0, 0.0
        else:
            s0 = (0.0 - o[a]) / d[a]
            s1 = (n - o[a]) / d[a]
            if s0 > s1:
                s0, s1 = s1, s0
            if s0 > s_in:
                s_in = s0
            if s1 < s_out:
                s_out = s1
    return s_in, s_out


@nb.njit(cache=True)
def _cell_exit(ox, oy, oz, dx, dy, dz, lx, ly, lz, side):
    """Ray parameter where the ray leaves the axis-aligned cube [l, l + side]^3."""
    s = np.inf
    if dx > 0.0:
        s = min(s, (lx + side - ox) / dx)
    elif dx < 0.0:
        s = min(s, (lx - ox) / dx)
    if dy > 0.0:
        s = min(s, (ly + side - oy) / dy)
    elif dy < 0.0:
        s = min(s, (ly - oy) / dy)
    if dz > 0.0:
        s = min(s, (lz + side - oz) / dz)
    elif dz < 0.0:
        s = min(s, (lz - oz) / dz)
    return s


@nb.njit("void(i8, u1[::1], i8[::1], u1[::1], i4[:, ::1])", cache=True)
def _skip_tables(level, occ, occ_off, skip, corner):
    """Per finest cell the level of its coarsest empty ancestor; per axis the macro-cell corners.

    skip : (n**3,) out: for finest cell (i, j, k) (``_flat``), the smallest pyramid level k'
        < level whose cell containing it is empty in ``occ``, else ``level`` (no empty
        ancestor: the finest cell itself decides, by ``index`` and ``t``)
    corner : (level + 1, n) out: corner[k', x] = the first finest index of the level-k' cell
        holding finest index x along an axis (x // 3**(level - k') * 3**(level - k'))
    """
    n = 3 ** level
    up = np.empty((level + 1, n), np.int64)  # up[k', x]: the level-k' index holding x (no division a cell)
    for kk in range(level + 1):
        size = 3 ** (level - kk)
        for x in range(n):
            up[kk, x] = x // size
            corner[kk, x] = up[kk, x] * size
    for m in range(n):
        for j in range(n):
            for i in range(n):
                lvl = level
                nk = 1
                for kk in range(level):
                    if occ[occ_off[kk] + _flat(up[kk, i], up[kk, j], up[kk, m], nk)] == 0:
                        lvl = kk
                        break
                    nk *= 3
                skip[_flat(i, j, m, n)] = lvl


@nb.njit(cache=True)
def max_crossings(level):
    """Room for one ray's crossings: a ray crosses at most 3 n - 2 cells of the n^3 grid
    (n = 3**level); 4 n + 8 leaves a margin."""
    return 4 * 3 ** level + 8


@nb.njit(cache=True)
def _walk(o, d, level, skip, corner, index, t, cells_out, entry_out, length_out, write):
    """Walk one ray; return how many non-empty finest cells it crosses.

    ``skip`` and ``corner`` come from ``_skip_tables``: at each step the finest cell under
    the point gives the largest empty macro-cell holding it (one lookup, no descent), and
    the ray jumps to that cell's exit. When ``write`` is true, the i-th crossed cell's id,
    entry parameter and length (grid units) are written to ``cells_out[i]``,
    ``entry_out[i]``, ``length_out[i]``.
    """
    n = 3 ** level
    ox, oy, oz = o[0], o[1], o[2]
    dx, dy, dz = d[0], d[1], d[2]
    s, s_end = _clip_to_box(ox, oy, oz, dx, dy, dz, float(n))
    count = 0
    if not s < s_end:
        return 0
    base = 0.0  # the entry parameters written are from the ray's own origin
    if s > FAR * n:
        base = s
        ox, oy, oz = ox + dx * s, oy + dy * s, oz + dz * s
        s, s_end = 0.0, s_end - base
    steps = 0
    max_steps = 8 * n * (level + 1) + 16
    while s < s_end and steps < max_steps:
        steps += 1
        probe = s + EPS
        fi = min(max(int(ox + dx * probe), 0), n - 1)
        fj = min(max(int(oy + dy * probe), 0), n - 1)
        fm = min(max(int(oz + dz * probe), 0), n - 1)
        flat = _flat(fi, fj, fm, n)
        k = skip[flat]
        side = float(3 ** (level - k))
        s_exit = min(_cell_exit(ox, oy, oz, dx, dy, dz, float(corner[k, fi]), float(corner[k, fj]),
                                float(corner[k, fm]), side), s_end)
        if k == level:
            cell = index[flat]
            if cell >= 0 and t[cell] < 1.0 and s_exit > s:
                if write:
                    cells_out[count] = cell
                    entry_out[count] = base + s
                    length_out[count] = s_exit - s
                count += 1
        if s_exit <= s:  # numerical stall at a boundary: step past it
            s_exit = s + EPS
        s = s_exit
    return count


@nb.njit("void(f8[:, ::1], f8[:, ::1], i8, u1[::1], i4[:, ::1], i4[::1], f4[::1], i8[::1])",
         cache=True)
def _count_crossings(origins, dirs, level, skip, corner, index, t, counts):
    """counts[r] = number of non-empty cells ray r crosses. origins/dirs: (n_rays, 3)."""
    dummy_i = np.empty(0, np.int32)
    dummy_f = np.empty(0, np.float64)
    for r in range(origins.shape[0]):  # serial: prange cost more compile than it saved
        counts[r] = _walk(origins[r], dirs[r], level, skip, corner, index, t,
                          dummy_i, dummy_f, dummy_f, False)


@nb.njit(cache=True, nogil=True)  # compiled on first use only: the fallback of the one pass
def _fill_crossings(origins, dirs, level, skip, corner, index, t, offsets, cells, entry, length, r0, r1):
    """Write rays r0:r1's crossings at offsets[r]:offsets[r + 1] (CSR layout, from counts;
    ``treecore._threads.over_range`` over the rays)."""
    for r in range(r0, r1):
        a = offsets[r]
        b = offsets[r + 1]
        _walk(origins[r], dirs[r], level, skip, corner, index, t,
              cells[a:b], entry[a:b], length[a:b], True)


@nb.njit("void(f8[:, ::1], f8[:, ::1], i8, u1[::1], i4[:, ::1], i4[::1], f4[::1], i8[::1], "
         "i8[::1], i8[::1], i4[::1], f8[::1], f8[::1], u1[::1], i8, i8)", cache=True, nogil=True)
def _walk_into_regions(origins, dirs, level, skip, corner, index, t, bounds, region, counts,
                       cells, entry, length, overflow, c0, c1):
    """One pass over the rays: chunk c walks rays bounds[c]:bounds[c + 1] and appends their
    crossings, ray after ray, to its own region region[c]:region[c + 1] of cells, entry and
    length; counts[r] = crossings of ray r. A chunk whose region is too small sets
    overflow[c] and writes no more (its counts stay exact), so nothing is written out of
    bounds. Each ray is first walked into a scratch of ``max_crossings(level)``. This call
    does chunks c0:c1 (``treecore._threads.over_range`` over the chunks).
    """
    cap = max_crossings(level)
    for c in range(c0, c1):
        sc = np.empty(cap, np.int32)
        se = np.empty(cap, np.float64)
        sl = np.empty(cap, np.float64)
        pos = region[c]
        end = region[c + 1]
        overflow[c] = 0
        for r in range(bounds[c], bounds[c + 1]):
            k = _walk(origins[r], dirs[r], level, skip, corner, index, t, sc, se, sl, True)
            counts[r] = k
            if overflow[c] != 0:
                continue
            if pos + k > end:
                overflow[c] = 1
                continue
            for i in range(k):
                cells[pos + i] = sc[i]
                entry[pos + i] = se[i]
                length[pos + i] = sl[i]
            pos += k
