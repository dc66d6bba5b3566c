"""numba kernels of the matting: three passes over the full-resolution photo.

Plain C-contiguous arrays of the photo's size in, caller-allocated outputs, no validation
(see api.py). The smooth fields (background model, foreground fill) arrive resampled to the
photo's size by cv2.resize, which is faster than sampling them bilinearly here.
"""
from __future__ import annotations

import numpy as np
from numba import njit

CLASS_BACKGROUND, CLASS_UNKNOWN, CLASS_FOREGROUND = 0, 1, 2
NO_CONSTRAINT = 255
"""Value of the user-class map where the user left the decision to us."""


@njit("void(f4[:, :, ::1], f4[:, :, ::1], f4[:, ::1], f4, f4, u1[:, ::1], i8, i8)", cache=True,
      nogil=True)
def _classify(rgb, bg, inv_cov, t_bg2, t_fg, out_class, i0, i1):
    """Class per pixel of rows i0:i1 from its residual r = C - C_b to the background model ``bg``.

    background (0): r^T inv_cov r < t_bg2 (within the noise); foreground candidate (2):
    |r| > t_fg; unknown (1) otherwise.
    """
    w = rgb.shape[1]
    t_fg2 = t_fg * t_fg
    for i in range(i0, i1):
        for j in range(w):
            r0 = rgb[i, j, 0] - bg[i, j, 0]
            r1 = rgb[i, j, 1] - bg[i, j, 1]
            r2 = rgb[i, j, 2] - bg[i, j, 2]
            m0 = inv_cov[0, 0] * r0 + inv_cov[0, 1] * r1 + inv_cov[0, 2] * r2
            m1 = inv_cov[1, 0] * r0 + inv_cov[1, 1] * r1 + inv_cov[1, 2] * r2
            m2 = inv_cov[2, 0] * r0 + inv_cov[2, 1] * r1 + inv_cov[2, 2] * r2
            if r0 * m0 + r1 * m1 + r2 * m2 < t_bg2:
                out_class[i, j] = 0
            elif r0 * r0 + r1 * r1 + r2 * r2 > t_fg2:
                out_class[i, j] = 2
            else:
                out_class[i, j] = 1


@njit("void(f4[:, :, ::1], u1[:, ::1], u1[:, ::1], b1, b1, i8, u1[:, ::1], f4[:, :, ::1], "
      "f4[:, ::1], i8, i8)", cache=True, nogil=True)
def _final_classes(rgb, raw, user, has_user, erode, block, out_class, out_sum, out_weight, a0, a1):
    """Final classes and the premultiplied foreground colours on block x block tiles.

    A foreground candidate stays foreground when its 3x3 neighbourhood is all candidates
    (``erode``; edges replicate), else it is unknown. A user class (``has_user``) wins:
    background and foreground are kept, and user-unknown demotes our foreground to unknown.
    ``out_sum[a, b]`` is the sum of the foreground colours of tile (a, b) over block**2,
    ``out_weight[a, b]`` the foreground fraction of the tile. This call does the tile rows a0:a1.
    """
    h, w = raw.shape[0], raw.shape[1]
    bw = out_weight.shape[1]
    inv = np.float32(1.0 / (block * block))
    for a in range(a0, a1):
        for b in range(bw):
            out_sum[a, b, 0] = 0.0
            out_sum[a, b, 1] = 0.0
            out_sum[a, b, 2] = 0.0
            out_weight[a, b] = 0.0
        for i in range(block * a, min(block * a + block, h)):
            for j in range(w):
                k = raw[i, j]
                if k == 2 and erode:
                    if 0 < i < h - 1 and 0 < j < w - 1:
                        if not (raw[i - 1, j - 1] == 2 and raw[i - 1, j] == 2
                                and raw[i - 1, j + 1] == 2 and raw[i, j - 1] == 2
                                and raw[i, j + 1] == 2 and raw[i + 1, j - 1] == 2
                                and raw[i + 1, j] == 2 and raw[i + 1, j + 1] == 2):
                            k = 1
                    else:  # the photo's edge: replicate it
                        for di in range(-1, 2):
                            ii = min(max(i + di, 0), h - 1)
                            for dj in range(-1, 2):
                                jj = min(max(j + dj, 0), w - 1)
                                if raw[ii, jj] != 2:
                                    k = 1
                if has_user:
                    u = user[i, j]
                    if u == 0:
                        k = 0
                    elif u == 2:
                        k = 2
                    elif u == 1 and k == 2:
                        k = 1
                out_class[i, j] = k
                if k == 2:
                    b = j // block
                    out_sum[a, b, 0] += rgb[i, j, 0] * inv
                    out_sum[a, b, 1] += rgb[i, j, 1] * inv
                    out_sum[a, b, 2] += rgb[i, j, 2] * inv
                    out_weight[a, b] += inv


@njit(cache=True)
def _unmix_pixel(c0, c1, c2, b0, b1, b2, f0, f1, f2, clusters, cluster_penalty, good_fit):
    """Best candidate foreground colour for a pixel; returns (alpha, g0, g1, g2).

    For a candidate F, alpha = <C - B, F - B> / |F - B|^2 clipped to [0, 1] and the residual
    is |C - B - alpha (F - B)|^2 (+ cluster_penalty for the image-wide clusters, so that
    the local estimate f wins ties). The local estimate comes first; when its residual is
    below ``good_fit`` (within the noise) the clusters are not tried.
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
        if best < good_fit:
            break
    return best_a, g0, g1, g2


@njit("void(f4[:, :, ::1], f4[:, :, ::1], u1[:, ::1], f4[:, ::1], f4, f4, f4, f4[:, ::1], "
      "f4[:, :, ::1], i8, i8)", cache=True, nogil=True)
def _matte(rgb, bg, cls, clusters, cluster_penalty, good_fit, lam, out_alpha, out_fg, i0, i1):
    """Alpha and pure foreground colour C_f (Eq. 3) of the pixels of rows i0:i1 that are not
    background.

    ``out_alpha`` arrives zero and ``out_fg`` holding the foreground fill F (what background
    pixels keep). Foreground: alpha 1, C_f = C. Unknown: the best candidate among F and the
    clusters, and the regularised C_f = (alpha (C - (1 - alpha) C_b) + lam F') / (alpha^2 + lam).
    """
    w = rgb.shape[1]
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for i in range(i0, i1):
        for j in range(w):
            k = cls[i, j]
            if k == 2:
                out_alpha[i, j] = one
                out_fg[i, j, 0] = rgb[i, j, 0]
                out_fg[i, j, 1] = rgb[i, j, 1]
                out_fg[i, j, 2] = rgb[i, j, 2]
            elif k == 1:
                b0, b1, b2 = bg[i, j, 0], bg[i, j, 1], bg[i, j, 2]
                c0, c1, c2 = rgb[i, j, 0], rgb[i, j, 1], rgb[i, j, 2]
                a, g0, g1, g2 = _unmix_pixel(c0, c1, c2, b0, b1, b2, out_fg[i, j, 0],
                                             out_fg[i, j, 1], out_fg[i, j, 2], clusters,
                                             cluster_penalty, good_fit)
                out_alpha[i, j] = a
                den = a * a + lam
                out_fg[i, j, 0] = min(max((a * (c0 - (one - a) * b0) + lam * g0) / den, zero), one)
                out_fg[i, j, 1] = min(max((a * (c1 - (one - a) * b1) + lam * g1) / den, zero), one)
                out_fg[i, j, 2] = min(max((a * (c2 - (one - a) * b2) + lam * g2) / den, zero), one)
