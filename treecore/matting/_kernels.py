"""numba kernels of the matting: one pass per step over the full-resolution photo.

Plain C-contiguous float32 / uint8 arrays of the photo's size in, caller-allocated outputs,
no validation (see api.py).
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

CLASS_BACKGROUND, CLASS_UNKNOWN, CLASS_FOREGROUND = 0, 1, 2


@njit("void(f4[:, :, ::1], f4[:, :, ::1], f4[:, ::1], f4, f4, u1[:, ::1], f4[:, ::1])",
      cache=True, parallel=True)
def _classify(rgb, bg, inv_cov, t_bg2, t_fg, out_class, out_dist):
    """Class per pixel from its residual r = C - C_b to the background model.

    background (0): r^T inv_cov r < t_bg2 (within the noise); foreground candidate (2):
    |r| > t_fg; unknown (1) otherwise. out_dist receives |r| (RGB units).
    """
    h, w = rgb.shape[0], rgb.shape[1]
    for i in prange(h):
        for j in range(w):
            r0 = rgb[i, j, 0] - bg[i, j, 0]
            r1 = rgb[i, j, 1] - bg[i, j, 1]
            r2 = rgb[i, j, 2] - bg[i, j, 2]
            m0 = inv_cov[0, 0] * r0 + inv_cov[0, 1] * r1 + inv_cov[0, 2] * r2
            m1 = inv_cov[1, 0] * r0 + inv_cov[1, 1] * r1 + inv_cov[1, 2] * r2
            m2 = inv_cov[2, 0] * r0 + inv_cov[2, 1] * r1 + inv_cov[2, 2] * r2
            d2 = r0 * m0 + r1 * m1 + r2 * m2
            dist = np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            out_dist[i, j] = dist
            if d2 < t_bg2:
                out_class[i, j] = 0
            elif dist > t_fg:
                out_class[i, j] = 2
            else:
                out_class[i, j] = 1


@njit("void(f4[:, :, ::1], u1[:, ::1], i8, f4[:, :, ::1], f4[:, ::1])", cache=True,
      parallel=True)
def _block_masked(rgb, cls, block, out_sum, out_weight):
    """Means over block x block tiles of the colours of class-2 pixels (zero elsewhere) and
    the fraction of such pixels: a premultiplied, reduced image of the foreground seeds."""
    h, w = rgb.shape[0], rgb.shape[1]
    bh, bw = out_weight.shape[0], out_weight.shape[1]
    inv = np.float32(1.0 / (block * block))
    for a in prange(bh):
        for b in range(bw):
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            n = np.float32(0.0)
            for i in range(block * a, min(block * a + block, h)):
                for j in range(block * b, min(block * b + block, w)):
                    if cls[i, j] == 2:
                        s0 += rgb[i, j, 0]
                        s1 += rgb[i, j, 1]
                        s2 += rgb[i, j, 2]
                        n += 1
            out_sum[a, b, 0] = s0 * inv
            out_sum[a, b, 1] = s1 * inv
            out_sum[a, b, 2] = s2 * inv
            out_weight[a, b] = n * inv


@njit(cache=True, inline="always")
def _unmix_pixel(c0, c1, c2, b0, b1, b2, f0, f1, f2, clusters, cluster_penalty):
    """Best candidate foreground colour for a pixel; returns (alpha, g0, g1, g2).

    For a candidate F, alpha = <C - B, F - B> / |F - B|^2 clipped to [0, 1] and the residual
    is |C - B - alpha (F - B)|^2 (+ cluster_penalty for the image-wide clusters, so that
    the local estimate f wins ties).
    """
    d0, d1, d2 = c0 - b0, c1 - b1, c2 - b2
    best = np.float32(3.4e38)
    best_a = np.float32(0.0)
    g0, g1, g2 = f0, f1, f2
    for k in range(-1, clusters.shape[0]):
        if k >= 0:
            e0, e1, e2 = clusters[k, 0], clusters[k, 1], clusters[k, 2]
            pen = cluster_penalty
        else:
            e0, e1, e2 = f0, f1, f2
            pen = np.float32(0.0)
        e0, e1, e2 = e0 - b0, e1 - b1, e2 - b2
        ee = e0 * e0 + e1 * e1 + e2 * e2
        if ee < np.float32(1e-6):
            a = np.float32(0.0)
        else:
            a = (d0 * e0 + d1 * e1 + d2 * e2) / ee
            a = min(max(a, np.float32(0.0)), np.float32(1.0))
        r0, r1, r2 = d0 - a * e0, d1 - a * e1, d2 - a * e2
        res = r0 * r0 + r1 * r1 + r2 * r2 + pen
        if res < best:
            best = res
            best_a = a
            g0, g1, g2 = e0 + b0, e1 + b1, e2 + b2
    return best_a, g0, g1, g2


@njit("void(f4[:, :, ::1], f4[:, :, ::1], f4[:, :, ::1], u1[:, ::1], f4[:, ::1], f4, f4, "
      "f4[:, ::1], f4[:, :, ::1])", cache=True, parallel=True)
def _matte(rgb, bg, fill, cls, clusters, cluster_penalty, lam, out_alpha, out_fg):
    """Alpha and pure foreground colour C_f of every pixel (Eq. 3).

    background class: alpha 0, C_f = the foreground fill; foreground: alpha 1, C_f = C;
    unknown: the best candidate among the fill and the clusters, and the regularised
    C_f = (alpha (C - (1 - alpha) C_b) + lam F) / (alpha^2 + lam).
    """
    h, w = rgb.shape[0], rgb.shape[1]
    for i in prange(h):
        for j in range(w):
            k = cls[i, j]
            if k == 2:
                out_alpha[i, j] = 1.0
                out_fg[i, j, 0] = rgb[i, j, 0]
                out_fg[i, j, 1] = rgb[i, j, 1]
                out_fg[i, j, 2] = rgb[i, j, 2]
                continue
            f0, f1, f2 = fill[i, j, 0], fill[i, j, 1], fill[i, j, 2]
            if k == 0:
                out_alpha[i, j] = 0.0
                out_fg[i, j, 0] = f0
                out_fg[i, j, 1] = f1
                out_fg[i, j, 2] = f2
                continue
            b0, b1, b2 = bg[i, j, 0], bg[i, j, 1], bg[i, j, 2]
            c0, c1, c2 = rgb[i, j, 0], rgb[i, j, 1], rgb[i, j, 2]
            a, g0, g1, g2 = _unmix_pixel(c0, c1, c2, b0, b1, b2, f0, f1, f2, clusters,
                                         cluster_penalty)
            out_alpha[i, j] = a
            den = a * a + lam
            out_fg[i, j, 0] = min(max((a * (c0 - (1 - a) * b0) + lam * g0) / den, 0.0), 1.0)
            out_fg[i, j, 1] = min(max((a * (c1 - (1 - a) * b1) + lam * g1) / den, 0.0), 1.0)
            out_fg[i, j, 2] = min(max((a * (c2 - (1 - a) * b2) + lam * g2) / den, 0.0), 1.0)
