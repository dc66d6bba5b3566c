"""Plain-numpy reference of a parent's texture in one view (``treecore.lod``, "Parent textures").

Written from the module docstring and ``_lod_kernels._parent_textures``'s array contract: the
children's billboards splatted back to front with the over operator onto a 3M x 3M canvas
spanning the parent's billboard, each canvas texel centre taking the bilinear (clamp to edge)
premultiplied sample of every child whose footprint [u0, u1) x [v0, v1) holds it; then a 3 x 3
box filter, premultiplied, down to M x M, stored straight as uint8. Loops in Python.
"""
from __future__ import annotations

import numpy as np

from .billboard import filtered


def parent_textures(child_rect, child_depth, child_ok, child_valid, child_rgba, parent_rect, parent_ok,
                    children):
    """(rgba (m_p, M, M, 4) uint8, n_valid (m_p,), n_kids (m_p,)); ``children[p]`` lists the
    children of parent p."""
    m_p, size = len(parent_rect), child_rgba.shape[1]
    res = 3 * size
    rgba = np.zeros((m_p, size, size, 4), np.uint8)
    n_valid = np.zeros(m_p, int)
    n_kids = np.array([len(k) for k in children])
    for p, kids in enumerate(children):
        drawn = [c for c in kids if child_valid[c] and child_ok[c]]
        pu0, pu1, pv0, pv1 = parent_rect[p]
        if not parent_ok[p] or not drawn or not (pu1 > pu0 and pv1 > pv0):
            continue
        n_valid[p] = len(drawn)
        drawn.sort(key=lambda c: -child_depth[c])       # back to front (sort is stable)
        canvas = np.zeros((res, res, 4))
        for c in drawn:
            cu0, cu1, cv0, cv1 = child_rect[c]
            if not (cu1 > cu0 and cv1 > cv0):
                continue
            su, sv = size / (cu1 - cu0), size / (cv1 - cv0)
            for b in range(res):
                v = pv0 + (b + 0.5) * (pv1 - pv0) / res
                for a in range(res):
                    u = pu0 + (a + 0.5) * (pu1 - pu0) / res
                    if cu0 <= u < cu1 and cv0 <= v < cv1:
                        src = filtered(child_rgba[c], (u - cu0) * su, (v - cv0) * sv, su, sv, False)
                        canvas[b, a] = src + (1 - src[3]) * canvas[b, a]
        box = canvas.reshape(size, 3, size, 3, 4).sum((1, 3))
        for y in range(size):
            for x in range(size):
                if box[y, x, 3] > 0:
                    rgba[p, y, x] = [*(min(max(round(v / box[y, x, 3] * 255), 0), 255) for v in box[y, x, :3]),
                                     min(max(round(box[y, x, 3] / 9 * 255), 0), 255)]
    return rgba, n_valid, n_kids
