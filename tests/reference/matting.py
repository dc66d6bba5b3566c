"""Plain numpy versions of the matting kernels (treecore/matting/_kernels.py)."""
from __future__ import annotations

import numpy as np


def classify_reference(rgb, bg, inv_cov, t_bg2, t_fg):
    """0 background (Mahalanobis d2 < t_bg2), 2 foreground (|r| > t_fg), 1 otherwise; |r|."""
    r = rgb.astype(np.float64) - bg
    d2 = np.einsum("...i,ij,...j->...", r, inv_cov.astype(np.float64), r)
    dist = np.linalg.norm(r, axis=-1)
    cls = np.where(d2 < t_bg2, 0, np.where(dist > t_fg, 2, 1)).astype(np.uint8)
    return cls, dist


def matte_reference(rgb, bg, fill, cls, clusters, penalty, lam, good_fit=0.0):
    """Alpha and C_f per pixel: the best of the candidates {fill, clusters} by residual;
    the fill alone when its residual is below ``good_fit``."""
    h, w = cls.shape
    alpha = np.zeros((h, w))
    fg = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            c, b, f = (x[i, j].astype(np.float64) for x in (rgb, bg, fill))
            if cls[i, j] == 2:
                alpha[i, j], fg[i, j] = 1.0, c
                continue
            if cls[i, j] == 0:
                alpha[i, j], fg[i, j] = 0.0, f
                continue
            best = None
            for k, cand in enumerate([f] + list(clusters.astype(np.float64))):
                e = cand - b
                ee = e @ e
                a = 0.0 if ee < 1e-6 else float(np.clip((c - b) @ e / ee, 0, 1))
                res = np.sum((c - b - a * e) ** 2) + (penalty if k > 0 else 0.0)
                if best is None or res < best[0]:
                    best = (res, a, cand)
                if best[0] < good_fit:
                    break
            _, a, cand = best
            alpha[i, j] = a
            fg[i, j] = np.clip((a * (c - (1 - a) * b) + lam * cand) / (a * a + lam), 0, 1)
    return alpha, fg
