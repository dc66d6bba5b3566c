"""Plain-numpy references of §6: texture generation for one view, and the compositor.

Slow and literal (Python loops over cells, texels and pixels), written from ALGORITHM.md
and the module docstrings rather than from the kernels; compared with them on tiny scenes.
Billboards are screen-aligned squares of the cell's edge (``billboard="cell"``) or of the
cell's projected area (``"area"``), footprint = bounding box of the 4 projected corners.
"""
from __future__ import annotations

import math

import numpy as np

from treecore.billboard.api import tie_order


def _half(centre, half, eye, billboard):
    if billboard == "cell":
        return half
    d = np.asarray(eye, float) - centre
    d = d / np.linalg.norm(d)
    return half * math.sqrt(np.abs(d).sum())


def footprint(camera, centre, half):
    """(u0, u1, v0, v1) of the camera-facing square, or None when a corner is behind."""
    right, up = camera.world_from_cam[:3, 0], camera.world_from_cam[:3, 1]
    corners = np.array([centre + half * (sx * right + sy * up) for sy in (-1, 1) for sx in (-1, 1)])
    px, depth = camera.project(corners)
    if (depth <= 0).any():
        return None
    return px[:, 0].min(), px[:, 0].max(), px[:, 1].min(), px[:, 1].max()


def pixel_range(lo, hi, n):
    a, b = math.floor(lo + 0.5), math.floor(hi + 0.5)
    if b <= a:
        a = math.floor(0.5 * (lo + hi))
        b = a + 1
    a, b = max(a, 0), min(b, n)
    return (a, b) if b > a else (0, 0)


def texel_pixels(rect, prange, c, size):
    """{texel x = b * size + a: (row, column) of the pixel under its centre}, clamped to the
    cell's pixel range."""
    u0, u1, v0, v1 = rect[c]
    i0, i1, j0, j1 = prange[c]
    out = {}
    for b in range(size):
        for a in range(size):
            pi = min(max(math.floor(v0 + (b + 0.5) * (v1 - v0) / size), i0), i1 - 1)
            pj = min(max(math.floor(u0 + (a + 0.5) * (u1 - u0) / size), j0), j1 - 1)
            out[b * size + a] = (pi, pj)
    return out


def view_textures(centres, cell_size, t, camera, colour, alpha, size, *, mode="paper", eps=1e-6,
                  ties="dither", billboard="cell"):
    """§6 textures of one view at the camera's own resolution (pixels_per_texel=None).

    Returns rgba (m, M, M, 4) uint8 and valid (m,) bool.
    """
    h, w = alpha.shape
    m = len(t)
    colour = colour.astype(np.float64).copy()
    alpha = alpha.astype(np.float64)
    rgba = np.zeros((m, size, size, 4), np.uint8)
    valid = np.zeros(m, bool)
    cells = []
    for c in range(m):
        if t[c] >= 1:
            continue
        fp = footprint(camera, centres[c], _half(centres[c], cell_size / 2, camera.centre, billboard))
        if fp is None:
            continue
        u0, u1, v0, v1 = fp
        i0, i1 = pixel_range(v0, v1, h)
        j0, j1 = pixel_range(u0, u1, w)
        if i1 <= i0 or j1 <= j0:
            continue
        hu, hv = (u1 - u0) / (2 * size), (v1 - v0) / (2 * size)
        seen = u0 + hu >= 0 and u1 - hu <= w and v0 + hv >= 0 and v1 - hv <= h
        depth = camera.cv_from_world[2, :3] @ centres[c] + camera.cv_from_world[2, 3]
        cells.append((depth, c, fp, (i0, i1, j0, j1), seen))
    cells.sort(key=lambda e: e[0])  # front to back; Python's sort is stable (ties: cell id)
    n_total = np.zeros((h, w), int)
    for _, _, _, (i0, i1, j0, j1), _ in cells:
        n_total[i0:i1, j0:j1] += 1
    n_curr = n_total.copy()
    t_curr = 1.0 - alpha
    age = np.zeros((h, w), int)
    ties_order = list(tie_order(size, ties))
    for _, c, (u0, u1, v0, v1), (i0, i1, j0, j1), seen in cells:
        tc = min(max(float(t[c]), 1e-6), 1 - 1e-9)
        if seen:
            valid[c] = True
            pix = texel_pixels([(u0, u1, v0, v1)], [(i0, i1, j0, j1)], 0, size)
            if mode == "naive":
                for x, (pi, pj) in pix.items():
                    a_px = 1 - (1 - alpha[pi, pj]) ** (1 / max(n_total[pi, pj], 1))
                    q = int(a_px * 255 + 0.5)
                    if q:
                        rgba[c, x // size, x % size] = [*(int(v * 255 + 0.5) for v in colour[pi, pj]), q]
            else:
                def rank(x):
                    pi, pj = pix[x]
                    hh = 1 / (abs(t_curr[pi, pj] - tc ** n_curr[pi, pj]) + eps)
                    return (-age[pi, pj], -hh, ties_order.index(x))
                ranked = sorted(range(size * size), key=rank)
                k = math.floor((1 - tc) * size * size + 1e-6)
                chosen, removed = [], set()
                for x in ranked:  # a pixel goes to every texel over it, until k texels are taken
                    if len(chosen) >= k:
                        break
                    if pix[x] not in removed:
                        removed.add(pix[x])
                        chosen += [y for y in range(size * size) if pix[y] == pix[x]]
                for x in chosen:
                    pi, pj = pix[x]
                    q = int(alpha[pi, pj] * 255 + 0.5)
                    if q:
                        rgba[c, x // size, x % size] = [*(int(v * 255 + 0.5) for v in colour[pi, pj]), q]
                fills = {}
                for (pi, pj) in removed:
                    for r in range(1, 5):
                        ii = slice(max(pi - r, 0), min(pi + r + 1, h))
                        jj = slice(max(pj - r, 0), min(pj + r + 1, w))
                        wgt = alpha[ii, jj].copy()
                        for (qi, qj) in removed:
                            if ii.start <= qi < ii.stop and jj.start <= qj < jj.stop:
                                wgt[qi - ii.start, qj - jj.start] = 0
                        if wgt.sum() > 0:
                            fills[(pi, pj)] = (wgt[:, :, None] * colour[ii, jj]).sum((0, 1)) / wgt.sum()
                            break
                for p, col in fills.items():
                    colour[p] = col
                for p in {pix[x] for x in range(size * size)} - removed:
                    age[p] += 1
        t_curr[i0:i1, j0:j1] = np.minimum(t_curr[i0:i1, j0:j1] / tc, 1e12)
        n_curr[i0:i1, j0:j1] -= 1
    return rgba, valid


# ---------------------------------------------------------------------------- compositor
def taps(s, scale, size, area, spread=0.5):
    """1-D (texel, weight) pairs of a pixel centred at texel coordinate s, ``scale`` texels wide.

    Bilinear (texel centres at k + 0.5, clamp to edge) when magnified or area is False; else
    the pixel's footprint [s - scale/2, s + scale/2) integrated over each texel taken as the
    interval of half-width ``spread`` around its centre (spread 0: the texels whose centres lie
    in the footprint, equal weights), the texture extended by repeating its edge texels,
    normalised.
    """
    if not area or scale <= 1:
        k = math.floor(s - 0.5)
        a = s - 0.5 - k
        return [(min(max(k, 0), size - 1), 1 - a), (min(max(k + 1, 0), size - 1), a)]
    s0, s1 = s - scale / 2, s + scale / 2
    w = {}
    for k in range(math.floor(s0 - spread) - 2, math.ceil(s1 + spread) + 2):   # edge texels repeat
        c = k + 0.5
        v = (min(c + spread, s1) - max(c - spread, s0)) if spread > 0 else float(s0 <= c < s1)
        if v > 0:
            kk = min(max(k, 0), size - 1)
            w[kk] = w.get(kk, 0.0) + v
    if not w:
        return [(min(max(math.floor(s), 0), size - 1), 1.0)]
    total = sum(w.values())
    return [(k, v / total) for k, v in w.items()]


def filtered(tex, s, t, su, sv, area, spread=0.5):
    """Premultiplied RGBA of a straight RGBA uint8 texture (M, M, 4), filtered at (s, t)."""
    size = tex.shape[0]
    pre = np.concatenate([tex[..., :3] / 255.0 * (tex[..., 3:] / 255.0), tex[..., 3:] / 255.0], -1)
    return sum(wy * wx * pre[y, x] for y, wy in taps(t, sv, size, area, spread)
               for x, wx in taps(s, su, size, area, spread))


def view_weights(origin, eye, eyes, has):
    """Two closest textured views by angle from ``origin`` and their ULR weights."""
    def unit(v):
        return v / np.linalg.norm(v)
    n = unit(np.asarray(eye, float) - origin)
    ang = [(math.acos(np.clip(n @ unit(e - origin), -1, 1)), v) for v, e in enumerate(eyes) if has[v]]
    ang.sort()
    if not ang:
        return []
    if len(ang) == 1 or ang[0][0] < 1e-7:
        return [(ang[0][1], 1.0)]
    (p1, v1), (p2, v2) = ang[0], ang[1]
    if len(ang) == 2:
        r1, r2 = 1 / p1, 1 / p2
    else:
        p3 = ang[2][0]
        r1, r2 = max(1 - p1 / p3, 0) / p1, max(1 - p2 / p3, 0) / p2
    if r1 + r2 <= 0:
        return [(v1, 0.5), (v2, 0.5)]
    return [(v1, r1 / (r1 + r2)), (v2, r2 / (r1 + r2))]


def composite(centres, cell_size, rgba, valid, input_cameras, camera, *, billboard="cell",
              view_selection="tree", texel_filter="area", texel_spread=1.0, working_scale=None,
              alpha_blend=0.5):
    """Back-to-front over of camera-facing billboards: (h, w, 4) float64 premultiplied RGBA.

    Two views' samples s_a, s_b (premultiplied) blend to w_a s_a + w_b s_b, scaled so that its
    alpha is (1 - alpha_blend) (w_a a_a + w_b a_b) + alpha_blend a_a ** w_a a_b ** w_b.

    The texels' half-width in the minifying filter is max(0.5 (1 - w e), texel_spread
    min(1, 2 (1 - w))), w the larger weight of the cell's two views and e the match of the
    camera's focal length to that view's at its working scale: 1 - 4 |log2 ratio|, clipped
    to [0, 1], 0 when the scale is unknown."""
    h, w = camera.height, camera.width
    out = np.zeros((h, w, 4))
    size = rgba.shape[2]
    eyes = [c.centre for c in input_cameras]
    tree = centres.mean(0)
    cells = []
    for c in range(len(centres)):
        fp = footprint(camera, centres[c], _half(centres[c], cell_size / 2, camera.centre, billboard))
        if fp is None:
            continue
        u0, u1, v0, v1 = fp
        if not (u1 > 0 and u0 < w and v1 > 0 and v0 < h):
            continue
        depth = camera.cv_from_world[2, :3] @ centres[c] + camera.cv_from_world[2, 3]
        cells.append((-depth, c, fp))
    cells.sort(key=lambda e: e[0])  # back to front
    for _, c, (u0, u1, v0, v1) in cells:
        origin = centres[c] if view_selection == "cell" else tree
        picks = view_weights(origin, camera.centre, eyes, valid[:, c])
        su, sv = size / (u1 - u0), size / (v1 - v0)
        near, w_near = max(picks, key=lambda p: p[1], default=(None, 1.0))
        scale = None if working_scale is None or near is None else working_scale[near]
        e = 0.0
        if scale is not None and np.isfinite(scale) and scale > 0:
            ratio = math.sqrt(camera.fx * camera.fy) / (math.sqrt(input_cameras[near].fx * input_cameras[near].fy) * scale)
            e = min(max(1 - 4 * abs(math.log2(ratio)), 0.0), 1.0)
        spread = max(0.5 * (1 - w_near * e), texel_spread * min(1.0, 2.0 * (1.0 - w_near)))
        i0, i1 = pixel_range(v0, v1, h)
        j0, j1 = pixel_range(u0, u1, w)
        for i in range(i0, i1):
            for j in range(j0, j1):
                s, t = (j + 0.5 - u0) * su, (i + 0.5 - v0) * sv
                samples = [(wgt, filtered(rgba[v, c], s, t, su, sv, texel_filter == "area", spread))
                           for v, wgt in picks if wgt > 0]
                src = sum((wgt * x for wgt, x in samples), np.zeros(4))
                if len(samples) == 2 and src[3] > 0:
                    geo = np.prod([x[3] ** wgt for wgt, x in samples])
                    src = src * ((1 - alpha_blend) * src[3] + alpha_blend * geo) / src[3]
                out[i, j] = src + (1 - src[3]) * out[i, j]
    return out
