"""numba kernels of the opacity estimation (paper §5, App. A).

All kernels take flat C-contiguous arrays; the caller allocates outputs. Parallel kernels
split rays (or cells) into ``n_chunks`` fixed contiguous ranges and give every chunk its
own accumulator row, summed afterwards in chunk order: no races, and the same result for
the same chunk count whatever the thread scheduling.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from .._projection import _project


@nb.njit("void(f8[:, ::1], f8, f8[:, ::1], f8[::1], f8[::1], f8[:, :, ::1], f8, f4[:, ::1], u1[::1], i8, i8)",
         cache=True, nogil=True)
def _cell_box_means(lo, size, P, intr, dist, sat, min_visible, out, visible, c0, c1):
    """Mean of each channel of an image over every cell's projected bounding box.

    lo : (m, 3) lowest cell corners, world units; size: cell edge, world units
    P : (3, 4) cv_from_world; intr: (fx, fy, cx, cy) at the image's resolution; dist: k1 k2 p1 p2
    sat : (h + 1, w + 1, c) summed-area table of the image (float64)
    min_visible : a box whose in-frame part is below this fraction of its area is not seen
    out : (m, c) means; visible : (m,) 1 where the view sees the cell
    c0, c1 : the cells done by this call (``treecore._threads.over_range`` over m)
    A cell with a corner behind the camera is not seen.
    """
    h = sat.shape[0] - 1
    w = sat.shape[1] - 1
    nc = sat.shape[2]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    k1, k2, p1, p2 = dist[0], dist[1], dist[2], dist[3]
    for c in range(c0, c1):
        umin = np.inf
        umax = -np.inf
        vmin = np.inf
        vmax = -np.inf
        behind = False
        for corner in range(8):
            x = lo[c, 0] + size * (corner & 1)
            y = lo[c, 1] + size * ((corner >> 1) & 1)
            z = lo[c, 2] + size * ((corner >> 2) & 1)
            u, v, depth = _project(x, y, z, P, fx, fy, cx, cy, k1, k2, p1, p2)
            if depth <= 0.0:
                behind = True
                break
            umin = min(umin, u)
            umax = max(umax, u)
            vmin = min(vmin, v)
            vmax = max(vmax, v)
        visible[c] = 0
        for ch in range(nc):
            out[c, ch] = 0.0
        if behind:
            continue
        area = max(umax - umin, 1e-12) * max(vmax - vmin, 1e-12)
        # integer pixel range [u0, u1) x [v0, v1) of pixels whose centres fall in the box,
        # at least the one pixel under the box centre
        u0 = max(int(np.floor(umin + 0.5)), 0)
        u1 = min(int(np.floor(umax + 0.5)), w)
        v0 = max(int(np.floor(vmin + 0.5)), 0)
        v1 = min(int(np.floor(vmax + 0.5)), h)
        if u1 <= u0 or v1 <= v0:
            uc = int(np.floor(0.5 * (umin + umax)))
            vc = int(np.floor(0.5 * (vmin + vmax)))
            if uc < 0 or vc < 0 or uc >= w or vc >= h:
                continue
            u0, u1, v0, v1 = uc, uc + 1, vc, vc + 1
        else:
            cu0 = max(umin, 0.0)
            cu1 = min(umax, float(w))
            cv0 = max(vmin, 0.0)
            cv1 = min(vmax, float(h))
            if (cu1 - cu0) * (cv1 - cv0) < min_visible * area:
                continue
        npx = float((u1 - u0) * (v1 - v0))
        visible[c] = 1
        for ch in range(nc):
            s = sat[v1, u1, ch] - sat[v0, u1, ch] - sat[v1, u0, ch] + sat[v0, u0, ch]
            out[c, ch] = s / npx


@nb.njit("void(f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8, f8, u1[:, ::1], u1[::1], i4[::1])",
         cache=True)
def _hull_votes(points, P, intr, dist, sx, sy, mask, keep, seen):
    """Visual-hull test of points in one view: keep[i] = 0 where the view sees background.

    points : (n, 3) world; P, intr, dist : the camera (full resolution); sx, sy : mask scale
    mask : (h, w) 1 where foreground; seen[i] += 1 where the point is in frame and in front
    """
    h, w = mask.shape
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    for i in range(points.shape[0]):  # serial: prange cost more compile than it saved
        u, v, depth = _project(points[i, 0], points[i, 1], points[i, 2], P, fx, fy, cx, cy,
                               dist[0], dist[1], dist[2], dist[3])
        if depth <= 0.0:
            continue
        col = int(np.floor(u * sx))
        row = int(np.floor(v * sy))
        if col < 0 or row < 0 or col >= w or row >= h:
            continue
        seen[i] += 1
        if mask[row, col] == 0:
            keep[i] = 0


@nb.njit("void(f4[::1], f8, f8[::1])", cache=True, nogil=True)
def _log_t(t, t_floor, out):
    """out = log t per cell (t : (m,)), log t_floor at and below t_floor (``_iterate``'s q)."""
    log_floor = np.log(t_floor)
    for c in range(t.shape[0]):
        out[c] = np.log(t[c]) if t[c] > t_floor else log_floor


@nb.njit("void(i8[::1], i4[::1], f4[::1], f4[::1], f4[::1], f4[::1], f8[::1], b1, f8, "
         "f8[:, ::1], f8[:, ::1], f8[::1], i8, i8)", cache=True, nogil=True)
def _iterate(offsets, cells, coef, weight, alpha_p, t, q, weighted, t_floor, acc_d, acc_w, abs_err,
             ch0, ch1):
    """One iteration of §5: project every ray's Q onto its plane, accumulate Eq. 13.

    offsets/cells : CSR crossings of n rays; coef : (nnz,) path length in cell edges (used by
    the weighted variant); weight : (nnz,) App. A weights; alpha_p : (n,) pixel alpha;
    t : (m,) cell transparency (t >= 1: empty, skipped); q : (m,) its log (``_log_t``, once
    per cell, so that a crossing costs one exp)
    weighted=False: q'_i = q_i + (q_p - sum q) / n                     (paper)
    weighted=True:  q'_i = q_i + a_i (q_p - sum a q) / sum a^2        (SART, a = coef)
    acc_d, acc_w : (n_chunks, m) outputs, sum of w (t' - t) and of w per cell
    abs_err : (n_chunks,) sum over rays of |alpha_render - alpha_p| before the update
    ch0, ch1 : the chunks done by this call (``treecore._threads.over_range`` over n_chunks)
    """
    n_chunks = acc_d.shape[0]
    n = alpha_p.shape[0]
    for ch in range(ch0, ch1):
        err = 0.0
        for r in range(ch * n // n_chunks, (ch + 1) * n // n_chunks):
            a = offsets[r]
            b = offsets[r + 1]
            tp = min(max(1.0 - alpha_p[r], t_floor), 1.0)
            qp = np.log(tp)
            sum_q = 0.0
            sum_a2 = 0.0
            count = 0
            for e in range(a, b):
                tc = t[cells[e]]
                if tc >= 1.0:
                    continue
                qc = q[cells[e]]
                if weighted:
                    sum_q += coef[e] * qc
                    sum_a2 += coef[e] * coef[e]
                else:
                    sum_q += qc
                count += 1
            render_alpha = 1.0 - np.exp(sum_q)
            err += abs(render_alpha - alpha_p[r])
            if count == 0:
                continue
            if weighted:
                step = (qp - sum_q) / max(sum_a2, 1e-30)
            else:
                step = (qp - sum_q) / count
            for e in range(a, b):
                cid = cells[e]
                tc = t[cid]
                if tc >= 1.0:
                    continue
                q_new = q[cid] + (coef[e] * step if weighted else step)
                t_new = np.exp(q_new) if q_new < 0.0 else 1.0
                acc_d[ch, cid] += weight[e] * (t_new - tc)
                acc_w[ch, cid] += weight[e]
        abs_err[ch] = err


@nb.njit("void(i8[::1], i4[::1], f4[::1], f4[::1], b1, f8, f4[::1])", cache=True)
def _render_alpha(offsets, cells, coef, t, weighted, t_floor, out):
    """Pixel alpha by Eq. 8 (weighted: Beer-Lambert, t_i ** a_i) for every ray."""
    log_floor = np.log(t_floor)
    for r in range(out.shape[0]):  # serial: prange cost more compile than it saved
        s = 0.0
        for e in range(offsets[r], offsets[r + 1]):
            tc = t[cells[e]]
            if tc >= 1.0:
                continue
            qc = np.log(tc) if tc > t_floor else log_floor
            s += coef[e] * qc if weighted else qc
        out[r] = 1.0 - np.exp(s)
