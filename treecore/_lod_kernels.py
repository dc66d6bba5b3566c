"""numba kernel of ``treecore.lod``: a parent cell's billboard texture composited from its children.

Plain C-contiguous arrays of fixed dtype in, caller-allocated buffers out; no validation.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _sample(tex, s, t, size, out):
    """Bilinear (clamp to edge) premultiplied sample of one straight RGBA uint8 texture.

    tex : (M, M, 4) uint8; (s, t) texel coordinates (column, row), texel centres at k + 0.5.
    out : (4,) premultiplied RGBA in [0, 1].
    """
    fs = s - 0.5
    ft = t - 0.5
    x0 = int(math.floor(fs))
    y0 = int(math.floor(ft))
    ax = fs - x0
    ay = ft - y0
    for k in range(4):
        out[k] = 0.0
    for dy in range(2):
        y = min(max(y0 + dy, 0), size - 1)
        wy = ay if dy == 1 else 1.0 - ay
        for dx in range(2):
            x = min(max(x0 + dx, 0), size - 1)
            wx = ax if dx == 1 else 1.0 - ax
            a = tex[y, x, 3] * (1.0 / 255.0)
            w = wx * wy
            if w == 0.0 or a == 0.0:
                continue
            wa = w * a * (1.0 / 255.0)
            out[0] += wa * tex[y, x, 0]
            out[1] += wa * tex[y, x, 1]
            out[2] += wa * tex[y, x, 2]
            out[3] += w * a


@nb.njit("void(f8[:, ::1], f8[::1], u1[::1], u1[::1], u1[:, :, :, ::1], f8[:, ::1], u1[::1], i8[::1],"
         " i8[::1], u1[:, :, :, ::1], i4[::1], i4[::1])", cache=True, nogil=True)
def _parent_textures(child_rect, child_depth, child_ok, child_valid, child_rgba, parent_rect, parent_ok,
                     start, kids, out_rgba, out_n_valid, out_n_kids):
    """One view's M x M texture of every parent: its children's billboards composited back to front.

    The parent's billboard (edge 3x its children's, screen-aligned in the view) is sampled on a
    3M x 3M canvas; each canvas texel centre takes, over the children whose footprint holds it
    (back to front, premultiplied over), the bilinear sample of the child's texture; the canvas
    is then box filtered 3 x 3 down to M x M and stored as straight RGBA. Serial (the caller
    runs views in threads: as a ``prange`` over parents it took twice as long to compile).

    child_rect : (m_c, 4) footprints u0 u1 v0 v1 in the view (pixels); child_depth : (m_c,)
    child_ok : (m_c,) on-screen; child_valid : (m_c,) the view has a texture for the child
    child_rgba : (m_c, M, M, 4) uint8 the children's textures for the view
    parent_rect : (m_p, 4); parent_ok : (m_p,)
    start : (m_p + 1,) and kids : (m_c,): the children of parent p are kids[start[p]:start[p + 1]]
    out_rgba : (m_p, M, M, 4) uint8; out_n_valid : (m_p,) children drawn; out_n_kids : (m_p,)
    """
    m_p = parent_rect.shape[0]
    size = child_rgba.shape[1]
    res = 3 * size
    for p in range(m_p):
        n_kids = start[p + 1] - start[p]
        out_n_kids[p] = n_kids
        out_n_valid[p] = 0
        for y in range(size):
            for x in range(size):
                for k in range(4):
                    out_rgba[p, y, x, k] = 0
        if parent_ok[p] == 0:
            continue
        # the drawable children, back to front (larger depth first; insertion sort, <= 27)
        order = np.empty(n_kids, np.int64)
        n = 0
        for q in range(start[p], start[p + 1]):
            c = kids[q]
            if child_valid[c] == 0 or child_ok[c] == 0:
                continue
            r = n
            while r > 0 and child_depth[order[r - 1]] < child_depth[c]:
                order[r] = order[r - 1]
                r -= 1
            order[r] = c
            n += 1
        out_n_valid[p] = n
        if n == 0:
            continue
        pu0, pu1, pv0, pv1 = parent_rect[p, 0], parent_rect[p, 1], parent_rect[p, 2], parent_rect[p, 3]
        du = (pu1 - pu0) / res
        dv = (pv1 - pv0) / res
        if not (du > 0.0 and dv > 0.0):
            out_n_valid[p] = 0
            continue
        acc = np.zeros((res, res, 4), np.float64)
        smp = np.zeros(4, np.float64)
        for r in range(n):
            c = order[r]
            cu0, cu1, cv0, cv1 = child_rect[c, 0], child_rect[c, 1], child_rect[c, 2], child_rect[c, 3]
            if not (cu1 > cu0 and cv1 > cv0):
                continue
            # canvas texels whose centre lies in the child's footprint [cu0, cu1) x [cv0, cv1)
            a0 = max(int(math.floor((cu0 - pu0) / du - 0.5)), 0)
            a1 = min(int(math.ceil((cu1 - pu0) / du - 0.5)) + 1, res)
            b0 = max(int(math.floor((cv0 - pv0) / dv - 0.5)), 0)
            b1 = min(int(math.ceil((cv1 - pv0) / dv - 0.5)) + 1, res)
            su = size / (cu1 - cu0)
            sv = size / (cv1 - cv0)
            for b in range(b0, b1):
                v = pv0 + (b + 0.5) * dv
                if v < cv0 or v >= cv1:
                    continue
                t = (v - cv0) * sv
                for a in range(a0, a1):
                    u = pu0 + (a + 0.5) * du
                    if u < cu0 or u >= cu1:
                        continue
                    _sample(child_rgba[c], (u - cu0) * su, t, size, smp)
                    if smp[3] <= 0.0:
                        continue
                    keep = 1.0 - smp[3]
                    for k in range(4):
                        acc[b, a, k] = smp[k] + keep * acc[b, a, k]
        for y in range(size):
            for x in range(size):
                pr, pg, pb, pa = 0.0, 0.0, 0.0, 0.0
                for yy in range(3):
                    for xx in range(3):
                        pr += acc[3 * y + yy, 3 * x + xx, 0]
                        pg += acc[3 * y + yy, 3 * x + xx, 1]
                        pb += acc[3 * y + yy, 3 * x + xx, 2]
                        pa += acc[3 * y + yy, 3 * x + xx, 3]
                pa /= 9.0
                if pa <= 0.0:
                    continue
                inv = 1.0 / (9.0 * pa)
                out_rgba[p, y, x, 0] = np.uint8(min(max(round(pr * inv * 255.0), 0.0), 255.0))
                out_rgba[p, y, x, 1] = np.uint8(min(max(round(pg * inv * 255.0), 0.0), 255.0))
                out_rgba[p, y, x, 2] = np.uint8(min(max(round(pb * inv * 255.0), 0.0), 255.0))
                out_rgba[p, y, x, 3] = np.uint8(min(max(round(pa * 255.0), 0.0), 255.0))
