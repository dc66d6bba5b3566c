"""numba kernels of the billboard texture generation (paper §6, Eq. 14).

Plain C-contiguous arrays of fixed dtype in, caller-allocated buffers out; no validation,
no logging. ``fastmath`` stays off. The kernels release the GIL (``nogil``) so that the API
runs one view per thread: the cells of one view depend on each other (front to back), the
views do not.

Billboard geometry (shared with ``treecore.render._kernels``)
-------------------------------------------------------------
The billboard of a cell for a camera is the square of the cell's edge, centred on the cell
centre, in the plane parallel to the camera's image plane (screen-aligned), with its edges
along the camera's right and up axes. Its 4 corners are projected (with distortion) and
their bounding rectangle ``[u0, u1) x [v0, v1)`` (pixels, x right, y down) is its footprint:
exact for a pinhole camera, since the plane is at one depth. Texel ``(row b, column a)`` of
the M x M texture covers ``[u0 + a du, u0 + (a + 1) du) x [v0 + b dv, ...)``, du = (u1 - u0) / M;
row 0 is the top (+up) edge. A pixel belongs to the footprint when its centre does
(``_pixel_range``).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .._hull_kernels import _hull_unit
from .._projection import _project

MODE_PAPER = 0
MODE_NAIVE = 1

ALPHA_PIXEL = 0   # paper: a selected texel takes the alpha image's value
ALPHA_SHARED = 1  # beyond the paper: 1 - t_p ** (1 / k), k = times the pixel was selected

STATUS_SKIP = 0      # empty cell or (a corner) behind the camera: no part in anything
STATUS_PARTIAL = 1   # covers pixels of the frame (stencil, t_curr) but not wholly seen: no texture
STATUS_VISIBLE = 2   # every texel centre inside the frame: gets a texture

TEXTURE_OCCLUDED = 2  # out_valid of a texture dropped as hidden in its own view (cull_below)

T_CURR_MAX = 1e12    # t_curr = t_p / prod(t_c) grows past 1 where the cells over-explain a pixel
FILL_RADIUS = 4      # largest neighbourhood (2r+1)^2 searched when filling a removed pixel
HULL_SAMPLES = 12    # points on a texel's ray inside its cell looked up in the hull bits
HULL_FIRST = 1e6     # key bonus per hull point: texels with more hull on their ray go first


@nb.njit(cache=True)
def _pixel_range(lo, hi, n):
    """Pixels [a, b) whose centres lie in [lo, hi); at least the pixel under the middle.

    Clipped to [0, n); returns (0, 0) when nothing of it is in [0, n).
    """
    a = int(math.floor(lo + 0.5))
    b = int(math.floor(hi + 0.5))
    if b <= a:
        a = int(math.floor(0.5 * (lo + hi)))
        b = a + 1
    a = max(a, 0)
    b = min(b, n)
    if b <= a:
        return 0, 0
    return a, b


@nb.njit(cache=True)
def _half_edge(x, y, z, half, eye, area):
    """Half the billboard edge of a cell centred at (x, y, z) seen from ``eye``.

    area False (paper): the cell's half edge. area True: scaled by sqrt(|d_x| + |d_y| + |d_z|),
    d the unit direction to the eye, so that the square has the area of the cell's (parallel)
    projection, and a pixel is covered by as many billboards as its ray crosses cells (Eq. 8).
    """
    if not area:
        return half
    dx = eye[0] - x
    dy = eye[1] - y
    dz = eye[2] - z
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n <= 0.0:
        return half
    return half * math.sqrt((abs(dx) + abs(dy) + abs(dz)) / n)


@nb.njit(cache=True)
def _footprint(x, y, z, half, right, up, P, fx, fy, cx, cy, k1, k2, p1, p2):
    """Projected bounding rectangle of a screen-aligned square of half-edge ``half``.

    Returns (u0, u1, v0, v1, ok); ok is False when a corner is behind the camera.
    """
    u0 = np.inf
    u1 = -np.inf
    v0 = np.inf
    v1 = -np.inf
    for corner in range(4):
        sx = -1.0 if (corner & 1) == 0 else 1.0
        sy = -1.0 if (corner & 2) == 0 else 1.0
        px = x + half * (sx * right[0] + sy * up[0])
        py = y + half * (sx * right[1] + sy * up[1])
        pz = z + half * (sx * right[2] + sy * up[2])
        u, v, depth = _project(px, py, pz, P, fx, fy, cx, cy, k1, k2, p1, p2)
        if depth <= 0.0:
            return 0.0, 0.0, 0.0, 0.0, False
        u0 = min(u0, u)
        u1 = max(u1, u)
        v0 = min(v0, v)
        v1 = max(v1, v)
    return u0, u1, v0, v1, True


@nb.njit("void(f8[:, ::1], f8, f4[::1], f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], b1,"
         " i8, i8, i8, f8[:, ::1], f8[::1], i4[:, ::1], u1[::1])", cache=True, nogil=True)
def _footprints(centres, cell_size, t_cell, P, intr, dist, right, up, eye, area, width, height, size,
                out_rect, out_depth, out_range, out_status):
    """Footprint, depth, pixel range and status (STATUS_*) of every cell in one view.

    centres : (m, 3) world; t_cell : (m,) transparency (>= 1: empty, skipped)
    P : (3, 4) cv_from_world; intr : fx fy cx cy; dist : k1 k2 p1 p2; right, up : (3,) world
    eye : (3,) camera centre; area : billboard edge rule (``_half_edge``)
    out_rect : (m, 4) u0 u1 v0 v1; out_depth : (m,) camera z of the centre
    out_range : (m, 4) pixel rows [i0, i1) and columns [j0, j1), clipped to the frame
    size : M; a cell is STATUS_VISIBLE when the centres of all its M x M texels are in the frame
    """
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    k1, k2, p1, p2 = dist[0], dist[1], dist[2], dist[3]
    half = 0.5 * cell_size
    for c in range(centres.shape[0]):
        x, y, z = centres[c, 0], centres[c, 1], centres[c, 2]
        out_depth[c] = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
        for k in range(4):
            out_rect[c, k] = 0.0
            out_range[c, k] = 0
        out_status[c] = STATUS_SKIP
        if not (t_cell[c] < 1.0):
            continue
        hb = _half_edge(x, y, z, half, eye, area)
        u0, u1, v0, v1, ok = _footprint(x, y, z, hb, right, up, P, fx, fy, cx, cy, k1, k2, p1, p2)
        if not ok or not (u1 - u0 < 1e9 and v1 - v0 < 1e9):
            continue
        out_rect[c, 0], out_rect[c, 1], out_rect[c, 2], out_rect[c, 3] = u0, u1, v0, v1
        i0, i1 = _pixel_range(v0, v1, height)
        j0, j1 = _pixel_range(u0, u1, width)
        if i1 <= i0 or j1 <= j0:
            continue
        out_range[c, 0], out_range[c, 1], out_range[c, 2], out_range[c, 3] = i0, i1, j0, j1
        hu = 0.5 * (u1 - u0) / size  # half a texel: every texel centre must be in the frame
        hv = 0.5 * (v1 - v0) / size
        if u0 + hu >= 0.0 and u1 - hu <= width and v0 + hv >= 0.0 and v1 - hv <= height:
            out_status[c] = STATUS_VISIBLE
        else:
            out_status[c] = STATUS_PARTIAL


@nb.njit(cache=True)
def _texel_pixel(lo, hi, k, size, a, b):
    """Pixel (clamped to [a, b)) under the centre of texel k of ``size`` along [lo, hi)."""
    p = int(math.floor(lo + (k + 0.5) * (hi - lo) / size))
    return min(max(p, a), b - 1)


@nb.njit(cache=True)
def _fill(colour, alpha, stamp, c, i, j, out):
    """Alpha-weighted mean colour of the neighbours of (i, j) not removed by cell c (stamp).

    Searches growing squares up to FILL_RADIUS; leaves ``out`` untouched and returns False
    when no neighbour with alpha > 0 is found.
    """
    h = alpha.shape[0]
    w = alpha.shape[1]
    for r in range(1, FILL_RADIUS + 1):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        sw = 0.0
        for ii in range(max(i - r, 0), min(i + r + 1, h)):
            for jj in range(max(j - r, 0), min(j + r + 1, w)):
                if stamp[ii, jj] == c:
                    continue
                wgt = alpha[ii, jj]
                if wgt <= 0.0:
                    continue
                s0 += wgt * colour[ii, jj, 0]
                s1 += wgt * colour[ii, jj, 1]
                s2 += wgt * colour[ii, jj, 2]
                sw += wgt
        if sw > 0.0:
            out[0] = s0 / sw
            out[1] = s1 / sw
            out[2] = s2 / sw
            return True
    return False


@nb.njit(cache=True)
def _u8(x):
    v = int(x * 255.0 + 0.5)
    return np.uint8(min(max(v, 0), 255))


@nb.njit(cache=True)
def _cell_texel_pixels(c, rect, prange_, size, tex_i, tex_j):
    """Pixel (row tex_i[x], column tex_j[x]) under texel x = b * size + a of cell c."""
    i0, i1, j0, j1 = prange_[c, 0], prange_[c, 1], prange_[c, 2], prange_[c, 3]
    u0, u1, v0, v1 = rect[c, 0], rect[c, 1], rect[c, 2], rect[c, 3]
    for b in range(size):
        pi = _texel_pixel(v0, v1, b, size, i0, i1)
        for a in range(size):
            tex_i[b * size + a] = pi
            tex_j[b * size + a] = _texel_pixel(u0, u1, a, size, j0, j1)


@nb.njit(cache=True)
def _texel_runs(tex_i, tex_j, size, runs):
    """The texels on the same pixel as texel (b, a) of a cell are rows runs[0, b]:runs[1, b]
    by columns runs[2, a]:runs[3, a] (the texel-to-pixel map is monotone along each axis)."""
    for k in range(size):
        for axis in range(2):
            step = size if axis == 0 else 1
            src = tex_i if axis == 0 else tex_j
            p = src[k * step]
            lo = k
            while lo > 0 and src[(lo - 1) * step] == p:
                lo -= 1
            hi = k + 1
            while hi < size and src[hi * step] == p:
                hi += 1
            runs[2 * axis, k] = lo
            runs[2 * axis + 1, k] = hi


@nb.njit(cache=True)
def _stable_sort_by_key(items, key, tmp):
    """Sort ``items`` (int64 ids into ``key``) in place by key[item], stably: bottom-up merge
    sort, ``tmp`` a scratch array of the same length (no allocation per call, and much less
    to compile than np.argsort(kind="mergesort"))."""
    n = items.shape[0]
    src = items
    dst = tmp
    width = 1
    swapped = False
    while width < n:
        for lo in range(0, n, 2 * width):
            mid = min(lo + width, n)
            hi = min(lo + 2 * width, n)
            i = lo
            j = mid
            k = lo
            while i < mid and j < hi:
                if key[src[j]] < key[src[i]]:
                    dst[k] = src[j]
                    j += 1
                else:
                    dst[k] = src[i]
                    i += 1
                k += 1
            while i < mid:
                dst[k] = src[i]
                i += 1
                k += 1
            while j < hi:
                dst[k] = src[j]
                j += 1
                k += 1
        src, dst = dst, src
        swapped = not swapped
        width *= 2
    if swapped:
        for x in range(n):
            items[x] = tmp[x]


@nb.njit(cache=True)
def _complete(order, rect, prange_, status, colour, alpha, size, times, stamp, hull, out_rgba):
    """Beyond the paper: the pixels nobody selected go to the front-most billboard over them.

    A pixel with alpha > 0 and ``times`` 0 is taken by every texel over it of the textured
    cell whose texel over it scores highest in ``hull`` (m, M*M), the first (front-most) in
    ``order`` of equals; with no scores (``hull`` (0, M*M)) all are equal, so the front-most
    takes it. ``times`` becomes 1 and ``stamp`` -(c + 2) (claimed by c). MODIFIES out_rgba,
    times, stamp. Returns the number of pixels taken.
    """
    mm = size * size
    tex_i = np.empty(mm, np.int32)
    tex_j = np.empty(mm, np.int32)
    n_taken = 0
    use_hull = hull.shape[0] > 0
    best = np.full((alpha.shape[0], alpha.shape[1]), -1, np.int64)  # the cell to take each pixel
    best_score = np.full(best.shape, -1, np.int32)
    for r in range(order.shape[0]):
        c = order[r]
        if status[c] != STATUS_VISIBLE:
            continue
        _cell_texel_pixels(c, rect, prange_, size, tex_i, tex_j)
        for x in range(mm):
            pi, pj = tex_i[x], tex_j[x]
            score = np.int32(hull[c, x]) if use_hull else np.int32(0)
            if times[pi, pj] == 0 and alpha[pi, pj] > 0.0 and score > best_score[pi, pj]:
                best_score[pi, pj] = score
                best[pi, pj] = c
    for r in range(order.shape[0]):
        c = order[r]
        if status[c] != STATUS_VISIBLE:
            continue
        _cell_texel_pixels(c, rect, prange_, size, tex_i, tex_j)
        for x in range(mm):
            b, a = x // size, x % size
            pi, pj = tex_i[x], tex_j[x]
            if out_rgba[c, b, a, 3] > 0 or alpha[pi, pj] <= 0.0:
                continue
            if times[pi, pj] > 0 and stamp[pi, pj] != -(c + 2):
                continue
            if times[pi, pj] == 0 and best[pi, pj] != c:
                continue
            q = _u8(alpha[pi, pj])
            if q == 0:
                continue
            out_rgba[c, b, a, 0] = _u8(colour[pi, pj, 0])
            out_rgba[c, b, a, 1] = _u8(colour[pi, pj, 1])
            out_rgba[c, b, a, 2] = _u8(colour[pi, pj, 2])
            out_rgba[c, b, a, 3] = q
            if times[pi, pj] == 0:
                times[pi, pj] = 1
                stamp[pi, pj] = -(c + 2)  # claimed by c: its other texels there may take it
                n_taken += 1
    return n_taken


@nb.njit(cache=True)
def _share_alpha(order, rect, prange_, status, alpha, size, times, out_rgba):
    """Beyond the paper: a texel's alpha becomes 1 - t_p ** (1 / k), k = ``times`` its pixel
    was selected, so the k billboards over it composite to the pixel's alpha (at least 1/255
    where selected). MODIFIES out_rgba."""
    mm = size * size
    tex_i = np.empty(mm, np.int32)
    tex_j = np.empty(mm, np.int32)
    for r in range(order.shape[0]):
        c = order[r]
        if status[c] != STATUS_VISIBLE:
            continue
        _cell_texel_pixels(c, rect, prange_, size, tex_i, tex_j)
        for x in range(mm):
            b, a = x // size, x % size
            if out_rgba[c, b, a, 3] == 0:
                continue
            pi, pj = tex_i[x], tex_j[x]
            k = max(times[pi, pj], 1)
            q = _u8(1.0 - (1.0 - alpha[pi, pj]) ** (1.0 / k))
            if q == 0:
                q = np.uint8(1)
            out_rgba[c, b, a, 3] = q


_NO_END = 1 << 62
"""An end past every pixel: ``_pixel_range`` clipped only at 0."""


@nb.njit(cache=True)
def _texel_rect(c, rect, prange_, size, x):
    """Pixels [i0, i1) x [j0, j1) whose centres lie in texel x of cell c (else the one under
    its middle), within the cell's pixels: empty, but in place, for a texel narrower than a
    pixel at the footprint's edge whose middle pixel is past the cell's (or the frame's)."""
    u0, u1, v0, v1 = rect[c, 0], rect[c, 1], rect[c, 2], rect[c, 3]
    b, a = x // size, x % size
    dv = (v1 - v0) / size
    du = (u1 - u0) / size
    # clipped to the cell's pixels only, not first to an end (the cell's, or the frame's:
    # a textured cell's last texels may be centred on the frame's end): _pixel_range gives
    # (0, 0) for a range wholly past its end, which put the texel at the frame's first row
    # or column (a cell from there) or nowhere
    i0, i1 = _pixel_range(v0 + b * dv, v0 + (b + 1) * dv, _NO_END)
    j0, j1 = _pixel_range(u0 + a * du, u0 + (a + 1) * du, _NO_END)
    return (max(i0, prange_[c, 0]), min(i1, prange_[c, 1]), max(j0, prange_[c, 2]),
            min(j1, prange_[c, 3]))


@nb.njit(cache=True)
def _cull_occluded(order, rect, prange_, size, cull_below, h, w, rgba, valid):
    """Drop the textures their own view cannot see through the billboards in front.

    Front to back over ``order``, per pixel the transmittance T of the kept billboards so far:
    each texel darkens the pixels whose centres it covers, a pixel once per billboard (by its
    most opaque texel there). A texture with texels whose largest T * alpha over them, T taken
    over the texel's pixels and one pixel around (the compositor filters texels over about a
    pixel), is below ``cull_below`` changes no pixel of the view by more than that: its valid
    flag and texels are zeroed (it then occludes nothing either). A texture without texels
    (the view sees the cell as clear) is kept. ``valid`` is 1 for a texture; a dropped one gets
    ``TEXTURE_OCCLUDED``. Returns the number of textures dropped.
    """
    mm = size * size
    trans = np.ones((h, w), np.float64)
    mark = np.full((h, w), -1, np.int64)
    occ = np.zeros((h, w), np.float64)
    tr = np.empty((mm, 4), np.int64)  # pixel rectangle of each texel of the current cell
    n_culled = 0
    for r in range(order.shape[0]):
        c = order[r]
        if valid[c] != 1:
            continue
        seen = 0.0
        n_texels = 0
        for x in range(mm):
            q = rgba[c, x // size, x % size, 3]
            if q == 0:
                continue
            n_texels += 1
            i0, i1, j0, j1 = _texel_rect(c, rect, prange_, size, x)
            tr[x, 0], tr[x, 1], tr[x, 2], tr[x, 3] = i0, i1, j0, j1
            for ii in range(max(i0 - 1, 0), min(i1 + 1, h)):
                for jj in range(max(j0 - 1, 0), min(j1 + 1, w)):
                    seen = max(seen, trans[ii, jj] * (q / 255.0))
        if n_texels == 0:
            continue
        if seen < cull_below:
            valid[c] = TEXTURE_OCCLUDED
            for b in range(size):
                for a in range(size):
                    for ch in range(4):
                        rgba[c, b, a, ch] = 0
            n_culled += 1
            continue
        for x in range(mm):
            q = rgba[c, x // size, x % size, 3]
            if q == 0:
                continue
            for ii in range(tr[x, 0], tr[x, 1]):
                for jj in range(tr[x, 2], tr[x, 3]):
                    if mark[ii, jj] != c:
                        mark[ii, jj] = c
                        occ[ii, jj] = 0.0
                    occ[ii, jj] = max(occ[ii, jj], q / 255.0)
        for x in range(mm):  # the marked pixels are those of texels with alpha > 0
            if rgba[c, x // size, x % size, 3] == 0:
                continue
            for ii in range(tr[x, 0], tr[x, 1]):
                for jj in range(tr[x, 2], tr[x, 3]):
                    if mark[ii, jj] == c:
                        trans[ii, jj] *= 1.0 - occ[ii, jj]
                        mark[ii, jj] = -2 - c  # applied once
    return n_culled


@nb.njit("void(i8[::1], f8[:, ::1], i4[:, ::1], u1[::1], f4[:, ::1], f8[:, ::1], f8, b1,"
         " f8[::1], f8[::1], f8[::1], i8, u8[:, ::1], f4[:, ::1], u1[:, ::1])", cache=True, nogil=True)
def _hull_scores(order, rect, prange_, status, alpha, centres, cell_size, area, eye, right, up,
                 size, bits, density, out):
    """out[c, x]: of HULL_SAMPLES points on the ray of the pixel under texel x inside cell c,
    how many lie in the cell's hull sub-cells (``treecore.hull``), each counting the density
    factor of its unit when ``density`` has rows ((m, UNITS**3), ``treecore.opacity.subcell``;
    the sum rounded, at most 255; else 1); 0 where the pixel has alpha 0.

    The points are the pixel centre's point on the billboard +- half a cell edge along the
    ray, evenly spaced, each clamped into the cell. Only STATUS_VISIBLE cells are scored.
    centres : (m, 3) world, the cells' centres; bits : (m, WORDS) their hull bits
    """
    half = 0.5 * cell_size
    mm = size * size
    use_density = density.shape[0] > 0
    tex_i = np.empty(mm, np.int32)
    tex_j = np.empty(mm, np.int32)
    runs = np.empty((4, size), np.int32)
    along = np.empty(HULL_SAMPLES)  # the samples' offsets along the ray, in half edges
    for s in range(HULL_SAMPLES):
        along[s] = -1.0 + 2.0 * s / (HULL_SAMPLES - 1)
    for r in range(order.shape[0]):
        c = order[r]
        if status[c] != STATUS_VISIBLE:
            continue
        x, y, z = centres[c, 0], centres[c, 1], centres[c, 2]  # (0.5, 0.5, 0.5) in the cell's frame
        hb = _half_edge(x, y, z, half, eye, area) / cell_size
        u0, u1, v0, v1 = rect[c, 0], rect[c, 1], rect[c, 2], rect[c, 3]
        _cell_texel_pixels(c, rect, prange_, size, tex_i, tex_j)
        _texel_runs(tex_i, tex_j, size, runs)
        for b in range(size):
            for a in range(size):
                t = b * size + a
                pi, pj = tex_i[t], tex_j[t]
                b0, a0 = runs[0, b], runs[2, a]
                if b0 != b or a0 != a:  # the first texel over this pixel already has it
                    out[c, t] = out[c, b0 * size + a0]
                    continue
                out[c, t] = 0
                if alpha[pi, pj] <= 0.0:
                    continue
                su = 2.0 * (pj + 0.5 - u0) / (u1 - u0) - 1.0
                sv = 1.0 - 2.0 * (pi + 0.5 - v0) / (v1 - v0)
                px = 0.5 + hb * (su * right[0] + sv * up[0])  # the billboard point, cell frame
                py = 0.5 + hb * (su * right[1] + sv * up[1])
                pz = 0.5 + hb * (su * right[2] + sv * up[2])
                dx = x + (px - 0.5) * cell_size - eye[0]
                dy = y + (py - 0.5) * cell_size - eye[1]
                dz = z + (pz - 0.5) * cell_size - eye[2]
                n = math.sqrt(dx * dx + dy * dy + dz * dz)
                if not n > 0.0:
                    continue
                dx, dy, dz = 0.5 * dx / n, 0.5 * dy / n, 0.5 * dz / n  # half an edge along the ray
                score = 0.0
                for s in range(HULL_SAMPLES):
                    f = along[s]
                    u = _hull_unit(bits, c, px + f * dx, py + f * dy, pz + f * dz)
                    if u >= 0:
                        score += density[c, u] if use_density else 1.0
                out[c, t] = np.uint8(min(int(score + 0.5), 255))


@nb.njit(cache=True)
def _stencil_counts(order, prange_, h, w):
    """(h, w) int32: the paper's stencil count, the non-empty billboards over each pixel."""
    n_total = np.zeros((h, w), np.int32)
    for r in range(order.shape[0]):
        c = order[r]
        for i in range(prange_[c, 0], prange_[c, 1]):
            for j in range(prange_[c, 2], prange_[c, 3]):
                n_total[i, j] += 1
    return n_total


@nb.njit(cache=True)
def _naive_texture(c, size, tex_i, tex_j, n_total, colour, alpha, out_rgba):
    """Fig. 7's projective texturing of cell ``c``: every texel takes its pixel's colour and
    an equal share of its opacity among the ``n_total`` billboards over it."""
    for x in range(size * size):
        pi, pj = tex_i[x], tex_j[x]
        nt = max(n_total[pi, pj], 1)
        q = _u8(1.0 - (1.0 - alpha[pi, pj]) ** (1.0 / nt))
        if q == 0:
            continue
        ti, tj = x // size, x % size
        out_rgba[c, ti, tj, 0] = _u8(colour[pi, pj, 0])
        out_rgba[c, ti, tj, 1] = _u8(colour[pi, pj, 1])
        out_rgba[c, ti, tj, 2] = _u8(colour[pi, pj, 2])
        out_rgba[c, ti, tj, 3] = q


@nb.njit(cache=True)
def _texel_keys(c, tc, tex_i, tex_j, n_curr, t_curr, age, alpha, eps, skip_background, hull, key):
    """Sort keys of cell ``c``'s texels (ascending = taken first): older pixels first, then
    larger importance H = 1 / (|t_curr - tc ** N_curr| + eps) (Eq. 14), with the hull score
    ahead of both when ``hull`` has rows. Texels that may never be taken (over alpha 0 with
    ``skip_background``, or off the hull) get +inf. Writes ``key`` (M*M,); returns how
    many texels may be taken."""
    use_hull = hull.shape[0] > 0
    n_avail = 0
    for x in range(key.shape[0]):
        pi, pj = tex_i[x], tex_j[x]
        if (skip_background and alpha[pi, pj] <= 0.0) or (use_hull and hull[c, x] == 0):
            key[x] = np.inf  # sorted last, never picked
            continue
        n_avail += 1
        hh = 1.0 / (abs(t_curr[pi, pj] - tc ** n_curr[pi, pj]) + eps)
        # (more hull,) older first, then larger H: age + H / (H + 1) orders lexicographically
        key[x] = -(age[pi, pj] + hh / (hh + 1.0))
        if use_hull:
            key[x] -= HULL_FIRST * hull[c, x]
    return n_avail


@nb.njit(cache=True)
def _take_texels(c, n_pick, idx, tex_i, tex_j, runs, size, colour, alpha, stamp, times, chosen,
                 out_rgba):
    """Take cell ``c``'s texels in the order ``idx`` until ``n_pick`` are taken: a pixel goes
    to all of the cell's texels over it (``runs``), which take its colour and alpha. Marks
    them in ``chosen`` (cleared first) and the pixels in ``stamp`` (= c) and ``times``;
    returns the texels taken."""
    mm = size * size
    for x in range(mm):
        chosen[x] = False
    n_taken = 0
    for k in range(mm):
        if n_taken >= n_pick:
            break
        x = idx[k]
        pi, pj = tex_i[x], tex_j[x]
        if stamp[pi, pj] == c:
            continue
        stamp[pi, pj] = c
        times[pi, pj] += 1
        q = _u8(alpha[pi, pj])
        b, a = x // size, x % size
        for tb in range(runs[0, b], runs[1, b]):
            for ta in range(runs[2, a], runs[3, a]):
                chosen[tb * size + ta] = True
                n_taken += 1
                if q > 0:
                    out_rgba[c, tb, ta, 0] = _u8(colour[pi, pj, 0])
                    out_rgba[c, tb, ta, 1] = _u8(colour[pi, pj, 1])
                    out_rgba[c, tb, ta, 2] = _u8(colour[pi, pj, 2])
                    out_rgba[c, tb, ta, 3] = q
    return n_taken


@nb.njit(cache=True)
def _remove_taken(c, chosen, tex_i, tex_j, do_fill, colour, alpha, stamp, touched, fill):
    """Remove the pixels cell ``c`` took from the working ``colour``: each once (``touched``
    = c), filled from its neighbours not taken (``_fill``) when ``do_fill``. Returns (pixels
    removed, pixels with no neighbour to fill from)."""
    n_removed = 0
    n_unfilled = 0
    for x in range(chosen.shape[0]):
        if not chosen[x]:
            continue
        pi, pj = tex_i[x], tex_j[x]
        if touched[pi, pj] == c:
            continue
        touched[pi, pj] = c
        n_removed += 1
        if not do_fill:
            continue
        if _fill(colour, alpha, stamp, c, pi, pj, fill):
            colour[pi, pj, 0] = fill[0]
            colour[pi, pj, 1] = fill[1]
            colour[pi, pj, 2] = fill[2]
        else:
            n_unfilled += 1
    return n_removed, n_unfilled


@nb.njit(cache=True)
def _age_left_out(c, chosen, tex_i, tex_j, stamp, touched, age):
    """The pixels under cell ``c``'s texels it did not take grow one older (each once)."""
    for x in range(chosen.shape[0]):
        pi, pj = tex_i[x], tex_j[x]
        if chosen[x] or stamp[pi, pj] == c or touched[pi, pj] == c:
            continue
        touched[pi, pj] = c
        age[pi, pj] += 1


@nb.njit("void(i8[::1], f8[:, ::1], i4[:, ::1], u1[::1], f4[::1], f4[:, :, ::1], f4[:, ::1], i8, i8,"
         " i8, f8, b1, i8[::1], b1, b1, f8, u1[:, ::1], u1[:, :, :, ::1], u1[::1], i8[::1])",
         cache=True, nogil=True)
def _view_textures(order, rect, prange_, status, t_cell, colour, alpha, size, mode, alpha_mode, eps,
                   skip_background, tie_order, do_fill, complete, cull_below, hull, out_rgba, out_valid,
                   out_stats):
    """§6 texture generation for one view (Eq. 14), or naive projective texturing.

    order : (k,) cells with status >= STATUS_PARTIAL, front to back (camera depth)
    rect, prange_, status : from ``_footprints``
    t_cell : (m,) cell transparency, in (0, 1)
    colour : (h, w, 3) straight C_f, the working copy: MODIFIED (removed pixels are filled)
    alpha : (h, w) the view's alpha image
    size : M; mode : MODE_PAPER | MODE_NAIVE; alpha_mode : ALPHA_PIXEL | ALPHA_SHARED
    eps : guard of H = 1 / (|t_curr - t_c ** N_curr| + eps)
    skip_background : texels over pixels with alpha 0 are never selected (beyond the paper)
    tie_order : (M*M,) permutation of the texels: equal (age, H) are taken in this order
    do_fill : fill removed pixels from their neighbours (False: they keep their colour)
    complete : beyond the paper: a pixel with alpha > 0 that no billboard selected goes to the
        front-most billboard over it (its texels there take the pixel), so no opacity is lost
    cull_below : beyond the paper (0: off): a texture none of whose texels reaches the view
        with more than this opacity (its alpha times the transmittance of the billboards in
        front, ``_cull_occluded``) is dropped (out_valid TEXTURE_OCCLUDED, texels zeroed)
    hull : beyond the paper: (m, M*M) ``_hull_scores``, or (0, M*M) for none. Texels with more
        hull on their ray are taken first, texels with none never; ``complete`` gives each
        pixel left to the billboard over it that scores highest
    out_rgba : (m, M, M, 4) straight RGBA, written for cells with a texture, zero elsewhere
    out_valid : (m,) 1 where the cell got a texture, TEXTURE_OCCLUDED where it was dropped
    out_stats : (7,) selected texels, pixels removed, pixels left unfilled, cells textured (and
        kept), cells partly out of frame, pixels never selected with alpha > 0, cells culled
    """
    h = alpha.shape[0]
    w = alpha.shape[1]
    mm = size * size
    n_total = _stencil_counts(order, prange_, h, w)
    n_curr = n_total.copy()
    t_curr = np.empty((h, w), np.float64)
    for i in range(h):
        for j in range(w):
            t_curr[i, j] = 1.0 - alpha[i, j]
    age = np.zeros((h, w), np.int32)
    stamp = np.full((h, w), -1, np.int64)      # pixel selected by cell `stamp`
    touched = np.full((h, w), -1, np.int64)    # pixel already aged / filled for cell `touched`
    times = np.zeros((h, w), np.int32)         # how often each pixel was selected
    tex_i = np.empty(mm, np.int32)
    tex_j = np.empty(mm, np.int32)
    key = np.empty(mm, np.float64)
    idx = np.empty(mm, np.int64)
    sort_tmp = np.empty(mm, np.int64)
    chosen = np.zeros(mm, np.bool_)
    runs = np.empty((4, size), np.int32)
    fill = np.empty(3, np.float64)
    n_sel = 0
    n_removed = 0
    n_unfilled = 0
    n_textured = 0
    n_partial = 0
    for r in range(order.shape[0]):
        c = order[r]
        tc = min(max(float(t_cell[c]), 1e-6), 1.0 - 1e-9)
        i0, i1, j0, j1 = prange_[c, 0], prange_[c, 1], prange_[c, 2], prange_[c, 3]
        if status[c] == STATUS_VISIBLE:
            n_textured += 1
            out_valid[c] = 1
            _cell_texel_pixels(c, rect, prange_, size, tex_i, tex_j)
            if mode == MODE_NAIVE:
                _naive_texture(c, size, tex_i, tex_j, n_total, colour, alpha, out_rgba)
            else:
                n_avail = _texel_keys(c, tc, tex_i, tex_j, n_curr, t_curr, age, alpha, eps,
                                      skip_background, hull, key)
                n_pick = min(int(math.floor((1.0 - tc) * mm + 1e-6)), n_avail)
                for x in range(mm):  # stable sort in tie order: ties keep that order
                    idx[x] = tie_order[x]
                _stable_sort_by_key(idx, key, sort_tmp)
                _texel_runs(tex_i, tex_j, size, runs)
                n_sel += _take_texels(c, n_pick, idx, tex_i, tex_j, runs, size, colour, alpha,
                                      stamp, times, chosen, out_rgba)
                removed, unfilled = _remove_taken(c, chosen, tex_i, tex_j, do_fill, colour, alpha,
                                                  stamp, touched, fill)
                n_removed += removed
                n_unfilled += unfilled
                _age_left_out(c, chosen, tex_i, tex_j, stamp, touched, age)
        elif status[c] == STATUS_PARTIAL:
            n_partial += 1
        # the cell is done: remove its influence over its footprint
        for i in range(i0, i1):
            for j in range(j0, j1):
                t_curr[i, j] = min(t_curr[i, j] / tc, T_CURR_MAX)
                n_curr[i, j] -= 1
    if mode == MODE_PAPER and complete:
        n_sel += _complete(order, rect, prange_, status, colour, alpha, size, times, stamp, hull, out_rgba)
    if mode == MODE_PAPER and alpha_mode == ALPHA_SHARED:
        _share_alpha(order, rect, prange_, status, alpha, size, times, out_rgba)
    never = 0
    for i in range(h):
        for j in range(w):
            if times[i, j] == 0 and alpha[i, j] > 0.0 and n_total[i, j] > 0:
                never += 1
    n_culled = 0
    if cull_below > 0.0:
        n_culled = _cull_occluded(order, rect, prange_, size, cull_below, h, w, out_rgba, out_valid)
    out_stats[0] = n_sel
    out_stats[1] = n_removed
    out_stats[2] = n_unfilled
    out_stats[3] = n_textured - n_culled
    out_stats[4] = n_partial
    out_stats[5] = never
    out_stats[6] = n_culled
