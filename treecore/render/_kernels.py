"""numba kernels of the billboard compositor (paper §6, "View-dependent rendering").

Billboards are those of ``treecore.billboard._kernels``: a screen-aligned square of the cell's
edge centred on the cell centre, its footprint the bounding rectangle of its 4 projected
corners, texel row 0 on the camera's +up side. A cell is splatted over the pixels whose
centres lie in its footprint (one rectangle per cell, no per-pixel search over cells), back
to front, with the over operator on premultiplied RGBA.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..billboard._kernels import _footprint, _half_edge, _pixel_range


@nb.njit("void(f8[:, ::1], f8, f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], b1, i8, i8,"
         " f8[:, ::1], f8[::1], u1[::1])", cache=True)
def _screen_rects(centres, cell_size, P, intr, dist, right, up, eye, area, width, height, out_rect,
                  out_depth, out_ok):
    """Footprint (u0, u1, v0, v1), camera depth and on-screen flag of every cell's billboard.

    eye : (3,) camera centre; area : billboard edge rule (``billboard._kernels._half_edge``)
    """
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    k1, k2, p1, p2 = dist[0], dist[1], dist[2], dist[3]
    half = 0.5 * cell_size
    for c in range(centres.shape[0]):  # serial: prange cost more compile than it saved
        x, y, z = centres[c, 0], centres[c, 1], centres[c, 2]
        out_depth[c] = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
        hb = _half_edge(x, y, z, half, eye, area)
        u0, u1, v0, v1, ok = _footprint(x, y, z, hb, right, up, P, fx, fy, cx, cy, k1, k2, p1, p2)
        out_rect[c, 0], out_rect[c, 1], out_rect[c, 2], out_rect[c, 3] = u0, u1, v0, v1
        ok = ok and u1 > 0.0 and u0 < width and v1 > 0.0 and v0 < height
        ok = ok and (u1 - u0) < 4.0 * width + 16.0 and (v1 - v0) < 4.0 * height + 16.0
        out_ok[c] = 1 if ok else 0


@nb.njit(cache=True)
def _view_angles(ox, oy, oz, view_eyes, eye, out):
    """out[v]: the angle (radians) at the origin o between the directions to ``eye`` (3,) and
    to view_eyes[v] (n_views, 3)."""
    nx, ny, nz = eye[0] - ox, eye[1] - oy, eye[2] - oz
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nn > 0.0:
        nx, ny, nz = nx / nn, ny / nn, nz / nn
    for v in range(view_eyes.shape[0]):
        dx, dy, dz = view_eyes[v, 0] - ox, view_eyes[v, 1] - oy, view_eyes[v, 2] - oz
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dn > 0.0:
            dx, dy, dz = dx / dn, dy / dn, dz / dn
        out[v] = math.acos(min(max(nx * dx + ny * dy + nz * dz, -1.0), 1.0))


@nb.njit("void(f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], b1, u1[:, ::1], i4[:, ::1], f4[:, ::1])",
         cache=True)
def _choose_views(centres, view_eyes, tree_centre, eye, per_cell, has_texture, out_view, out_weight):
    """The two input views closest in direction to the new view, per cell, and their weights.

    Directions are unit vectors from the tree centre (per_cell False) or from the cell centre
    (per_cell True) to the camera centres; the angle between the new view's direction and an
    input view's is the penalty p (unstructured lumigraph, Buehler et al. 2001, k = 2): with
    p1 <= p2 <= p3 the three closest views that have a texture for the cell,
    r_i = (1 - p_i / p3) / p_i, w_i = r_i / (r_1 + r_2); an exact input view (p1 = 0) takes
    weight 1. With only two textured views r_i = 1 / p_i; with one, weight 1.

    view_eyes : (n_views, 3) input camera centres; has_texture : (n_views, m)
    out_view : (m, 2) view ids (-1: none); out_weight : (m, 2)
    """
    n_views = view_eyes.shape[0]
    m = centres.shape[0]
    angles = np.empty(n_views)
    if not per_cell:  # one origin for every cell: the angles once, not once a cell
        _view_angles(tree_centre[0], tree_centre[1], tree_centre[2], view_eyes, eye, angles)
    for c in range(m):  # serial: prange cost more compile than it saved
        if per_cell:
            _view_angles(centres[c, 0], centres[c, 1], centres[c, 2], view_eyes, eye, angles)
        best0, best1, best2 = -1, -1, -1
        a0, a1, a2 = np.inf, np.inf, np.inf
        for v in range(n_views):
            if has_texture[v, c] == 0:
                continue
            ang = angles[v]
            if ang < a0:
                best2, a2 = best1, a1
                best1, a1 = best0, a0
                best0, a0 = v, ang
            elif ang < a1:
                best2, a2 = best1, a1
                best1, a1 = v, ang
            elif ang < a2:
                best2, a2 = v, ang
        out_view[c, 0] = best0
        out_view[c, 1] = best1
        out_weight[c, 0] = 0.0
        out_weight[c, 1] = 0.0
        if best0 < 0:
            continue
        if best1 < 0 or a0 < 1e-7:
            out_weight[c, 0] = 1.0
            out_view[c, 1] = -1
            continue
        if best2 < 0:
            r0 = 1.0 / a0
            r1 = 1.0 / a1
        else:
            r0 = max(1.0 - a0 / a2, 0.0) / a0
            r1 = max(1.0 - a1 / a2, 0.0) / a1
        s = r0 + r1
        if s <= 0.0:  # p1 = p2 = p3: no preference
            out_weight[c, 0] = 0.5
            out_weight[c, 1] = 0.5
        else:
            out_weight[c, 0] = r0 / s
            out_weight[c, 1] = r1 / s


CLEAR_SLOT = -4
"""The slot of a texture the view has, with no texel of alpha > 0 (packing stores no slot
for it): it blends as zeros, as an unpacked one does."""
LONG_RUN = 64
"""``_taps`` sums at once a run of more than this many texels beyond a texture's edge (a
pixel's footprint far larger than the billboard: each weighs the same), so its time stays
bounded by the texture's size; shorter runs are summed one texel at a time."""


@nb.njit(cache=True)
def _taps(s, scale, size, area, spread, out_idx, out_w):
    """1-D texel taps of a pixel whose centre is at texel coordinate ``s``; returns their count.

    scale : texels per pixel. Magnified (scale <= 1) or area False: bilinear, texel centres at
    k + 0.5, clamp to edge. Minified with area True: the box filter of the pixel's footprint
    [s - scale / 2, s + scale / 2) over the texels taken as intervals of half-width ``spread``
    around their centres; spread 0: the texels whose centres lie in the footprint, equally
    weighted (exactly the texels that sampled the pixel when the textures were made from this
    camera at this size), 0.5: the texel squares. Clamp to edge: beyond the texture its edge
    texels repeat. Weights sum to 1.
    """
    if not area or scale <= 1.0:
        fs = s - 0.5
        k0 = int(math.floor(fs))
        a = fs - k0
        out_idx[0] = min(max(k0, 0), size - 1)
        out_w[0] = 1.0 - a
        out_idx[1] = min(max(k0 + 1, 0), size - 1)
        out_w[1] = a
        return 2
    s0 = s - 0.5 * scale
    s1 = s + 0.5 * scale
    n = 0
    total = 0.0
    k = int(math.ceil(s0 - 0.5 - spread))
    k_end = int(math.ceil(s1 - 0.5 + spread))
    # the last texel wholly inside the footprint (spread 0: whose centre lies in it); < k_end
    k_full = int(math.floor(s1 - spread - 0.5)) if spread > 0.0 else int(math.ceil(s1 - 0.5)) - 1
    while k < k_end:
        k0 = k
        c = k0 + 0.5                     # beyond the texture: its edge texel, repeated
        run = 0
        if (k0 < 0 or k0 >= size) and c - spread >= s0:
            run = (min(k_full, -1) if k0 < 0 else k_full) - k0 + 1
        if run > LONG_RUN:               # a pixel far larger than the billboard: such texels
            wk = run * (2.0 * spread if spread > 0.0 else 1.0)   # weigh alike, summed at once
            k += run
        else:
            if spread > 0.0:
                wk = min(c + spread, s1) - max(c - spread, s0)
            else:
                wk = 1.0 if s0 <= c < s1 else 0.0
            k += 1
        if wk <= 0.0:
            continue
        kk = min(max(k0, 0), size - 1)
        if n > 0 and out_idx[n - 1] == kk:
            out_w[n - 1] += wk
        else:
            out_idx[n] = kk
            out_w[n] = wk
            n += 1
        total += wk
    if n == 0:
        out_idx[0] = min(max(int(math.floor(s)), 0), size - 1)
        out_w[0] = 1.0
        return 1
    for k in range(n):
        out_w[k] /= total
    return n


@nb.njit(cache=True)
def _accumulate(rgb, alpha, rs, as_, wgt, ty, wy, nty, tx, wx, ntx, acc):
    """acc += wgt * the premultiplied RGBA of texture (rs, as_) filtered by the taps."""
    for p in range(nty):
        y = ty[p]
        for q in range(ntx):
            x = tx[q]
            a = alpha[as_, y, x]
            if a == 0:
                continue
            k = wgt * wy[p] * wx[q] * (1.0 / 255.0)
            ka = k * (a * (1.0 / 255.0))
            acc[0] += ka * rgb[rs, y, x, 0]
            acc[1] += ka * rgb[rs, y, x, 1]
            acc[2] += ka * rgb[rs, y, x, 2]
            acc[3] += k * a


@nb.njit(cache=True)
def _blend(acc, acc_b, wa, wb, both, blend):
    """acc += acc_b: the two views' weighted premultiplied samples (wa alpha_a in acc[3], wb
    alpha_b in acc_b[3]). With both views and blend > 0 the alpha becomes (1 - blend)
    (wa alpha_a + wb alpha_b) + blend alpha_a ** wa alpha_b ** wb and the colour is scaled
    with it: where the views disagree on coverage the geometric mean leaves less (module
    ``treecore.render.billboards``, ALPHA_BLEND); where they agree both means are equal."""
    lin_a = acc[3]
    lin_b = acc_b[3]
    for k in range(4):
        acc[k] += acc_b[k]
    if both and blend > 0.0 and acc[3] > 0.0:
        geo = (lin_a / wa) ** wa * (lin_b / wb) ** wb
        scale = ((1.0 - blend) * acc[3] + blend * geo) / acc[3]
        for k in range(4):
            acc[k] *= scale


@nb.njit(cache=True)
def _composite_band(r0, r1, order, rect, view_of, weight, rgb_slot, alpha_slot, rgb, alpha, area,
                    spread, match, blend, out):
    """``_composite`` on the rows [r0, r1) of ``out``: one band, serial (its own function, so
    that numba's parallel passes see a loop of one call: the module compiles in less time)."""
    h = out.shape[0]
    w = out.shape[1]
    size = alpha.shape[1]
    acc = np.zeros(4, np.float64)
    acc_b = np.zeros(4, np.float64)
    col_n = np.empty(w, np.int64)
    col_i = np.empty((w, size + 2), np.int64)
    col_w = np.empty((w, size + 2), np.float64)
    row_i = np.empty(size + 2, np.int64)
    row_w = np.empty(size + 2, np.float64)
    for q in range(order.shape[0]):
        c = order[q]
        u0, u1, v0, v1 = rect[c, 0], rect[c, 1], rect[c, 2], rect[c, 3]
        i0, i1 = _pixel_range(v0, v1, h)
        i0 = max(i0, r0)
        i1 = min(i1, r1)
        if i1 <= i0:
            continue
        j0, j1 = _pixel_range(u0, u1, w)
        if j1 <= j0:
            continue
        va, vb = view_of[c, 0], view_of[c, 1]
        wa, wb = float(weight[c, 0]), float(weight[c, 1])
        ra = rgb_slot[va, c] if va >= 0 else -1
        aa = alpha_slot[va, c] if va >= 0 else -1
        rb = rgb_slot[vb, c] if vb >= 0 else -1
        ab = alpha_slot[vb, c] if vb >= 0 else -1
        use_a = (aa >= 0 or aa == CLEAR_SLOT) and wa > 0.0  # a clear texture blends as zeros
        use_b = (ab >= 0 or ab == CLEAR_SLOT) and wb > 0.0
        if not (use_a or use_b):
            continue
        w_near = max(wa if use_a else 0.0, wb if use_b else 0.0)
        half = max(0.5 * (1.0 - w_near * match[c]), spread * min(1.0, 2.0 * (1.0 - w_near)))
        su = size / max(u1 - u0, 1e-12)   # texels per pixel
        sv = size / max(v1 - v0, 1e-12)
        for j in range(j0, j1):
            col_n[j] = _taps((j + 0.5 - u0) * su, su, size, area, half, col_i[j], col_w[j])
        for i in range(i0, i1):
            nr = _taps((i + 0.5 - v0) * sv, sv, size, area, half, row_i, row_w)
            for j in range(j0, j1):
                for k in range(4):
                    acc[k] = 0.0
                    acc_b[k] = 0.0
                if use_a and aa >= 0:
                    _accumulate(rgb, alpha, ra, aa, wa, row_i, row_w, nr, col_i[j], col_w[j],
                                col_n[j], acc)
                if use_b and ab >= 0:
                    _accumulate(rgb, alpha, rb, ab, wb, row_i, row_w, nr, col_i[j], col_w[j],
                                col_n[j], acc_b)
                _blend(acc, acc_b, wa, wb, use_a and use_b, blend)
                if acc[3] <= 0.0:
                    continue
                keep = 1.0 - acc[3]
                out[i, j, 0] = acc[0] + keep * out[i, j, 0]
                out[i, j, 1] = acc[1] + keep * out[i, j, 1]
                out[i, j, 2] = acc[2] + keep * out[i, j, 2]
                out[i, j, 3] = acc[3] + keep * out[i, j, 3]


@nb.njit("void(i8[::1], f8[:, ::1], i4[:, ::1], f4[:, ::1], i4[:, ::1], i4[:, ::1], u1[:, :, :, :],"
         " u1[:, :, :], b1, f8, f4[::1], f8, i8, f4[:, :, ::1], i8, i8)", cache=True, nogil=True)
def _composite(order, rect, view_of, weight, rgb_slot, alpha_slot, rgb, alpha, area, spread, match,
               blend, n_bands, out, b0, b1):
    """Splat the billboards of ``order`` (back to front) over ``out`` with the over operator.

    rect : (m, 4) footprints in the new camera; view_of, weight : (m, 2) from _choose_views
    rgb_slot, alpha_slot : (n_views, m) slot of each texture (-1: none; CLEAR_SLOT: clear)
    rgb : (n_rgb, M, M, 3) uint8; alpha : (n_alpha, M, M) uint8 (any strides)
    area : minified billboards (a pixel spans more than a texel) are box filtered over each
        pixel's footprint (``_taps``); False: one bilinear sample at the pixel centre
    spread, match : the texels' half-width in that filter is max(0.5 (1 - w e), spread
        min(1, 2 (1 - w))), w the nearer view's weight and e = match[c] in [0, 1] how closely
        the new camera's pixels match those the nearer view's textures were sampled on: 0 at
        an input view rendered at the textures' own size (w = e = 1), the texel squares (0.5)
        there at another size, ``spread`` midway between two views
    blend : how far the two views' alphas are combined by their weighted geometric mean
        instead of their weighted sum (``_blend``; 0: the weighted sum)
    out : (h, w, 4) premultiplied RGBA, composited in place (start from zeros or a background)
    Rows are split into n_bands bands, each composited in the same cell order; this call does
    bands b0:b1 (``treecore._threads.over_range`` over the bands runs them in threads).
    """
    h = out.shape[0]
    for band in range(b0, b1):
        _composite_band(band * h // n_bands, (band + 1) * h // n_bands, order, rect, view_of, weight,
                        rgb_slot, alpha_slot, rgb, alpha, area, spread, match, blend, out)


@nb.njit("void(f4[:, :, ::1], f4)", cache=True)
def _straight(rgba, floor):
    """Premultiplied (h, w, 4) RGBA -> straight, in place, clipped to [0, 1]: the colour divided
    by alpha where alpha > floor, else 0 (float32 throughout, as numpy's expression of it)."""
    for i in range(rgba.shape[0]):
        for j in range(rgba.shape[1]):
            a = rgba[i, j, 3]
            for ch in range(3):
                v = rgba[i, j, ch] / a if a > floor else np.float32(0.0)
                rgba[i, j, ch] = min(max(v, np.float32(0.0)), np.float32(1.0))
            rgba[i, j, 3] = min(max(a, np.float32(0.0)), np.float32(1.0))


@nb.njit("void(f4[:, :, ::1], f4[:, :, ::1], f4, f4, f4, f4[:, :, ::1])", cache=True)
def _blend_coverage(billboards, volume, keep, share, covered, out):
    """out = ``guide.blend_coverage`` of two straight (h, w, 4) renders: alpha keep a_b +
    share a_v (keep = 1 - share, rounded once), the colour the billboards' where a_b > covered,
    else the volume's (float32)."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            src = billboards if billboards[i, j, 3] > covered else volume
            for ch in range(3):
                out[i, j, ch] = src[i, j, ch]
            out[i, j, 3] = keep * billboards[i, j, 3] + share * volume[i, j, 3]
