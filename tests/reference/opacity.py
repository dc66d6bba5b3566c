"""Plain-numpy reference of one §5 iteration (ALGORITHM.md, "One iteration")."""
from __future__ import annotations

import numpy as np


def iterate_reference(system, t, *, weighted, t_floor, cutoff):
    """Returns (new t, fit error before) for a RaySystem, one Python loop per ray."""
    rc = system.crossings
    d = np.zeros(len(t))
    w = np.zeros(len(t))
    err = 0.0
    for r in range(rc.n_rays):
        sl = rc.ray(r)
        cells, a, wt = rc.cells[sl], system.coef[sl].astype(float), system.weight[sl].astype(float)
        live = t[cells] < 1
        cells, a, wt = cells[live], a[live], wt[live]
        q = np.log(np.maximum(t[cells].astype(float), t_floor))
        qp = np.log(np.clip(1 - system.alpha[r], t_floor, 1))
        if weighted:
            err += abs(1 - np.exp((a * q).sum()) - system.alpha[r])
            qn = q + a * (qp - (a * q).sum()) / max((a * a).sum(), 1e-30)
        else:
            err += abs(1 - np.exp(q.sum()) - system.alpha[r])
            if len(q) == 0:
                continue
            qn = q + (qp - q.sum()) / len(q)
        tn = np.minimum(np.exp(qn), 1)
        np.add.at(d, cells, wt * (tn - t[cells]))
        np.add.at(w, cells, wt)
    out = t.astype(float).copy()
    live = (w > 0) & (t < 1)
    out[live] = out[live] + d[live] / w[live]
    out = np.clip(out, t_floor, 1)
    out[out > cutoff] = 1
    return out, (err + system.alpha_untraced) / system.n_pixels


def box_means_reference(lo, size, camera, image, min_visible=0.5):
    """Mean of each channel of ``image`` (h, w[, c]) over each cube's projected bounding box
    (lowest corners lo (m, 3), edge ``size``): the pixels whose centres fall in the box (at
    least the one under its centre), on their in-frame part; a cube with a corner behind the
    camera, a box with less than ``min_visible`` of its area in frame, or one whose centre
    pixel is off the frame is not seen. Returns (means (m, c), visible (m,) bool), numpy slices."""
    img = image[:, :, None] if image.ndim == 2 else image
    h, w = img.shape[:2]
    means = np.zeros((len(lo), img.shape[2]))
    visible = np.zeros(len(lo), bool)
    offsets = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float) * size
    for c, corner in enumerate(np.asarray(lo, float)):
        px, depth = camera.project(corner + offsets)
        if (depth <= 0).any():
            continue
        (u_lo, v_lo), (u_hi, v_hi) = px.min(0), px.max(0)
        cols = [j for j in range(w) if u_lo <= j + 0.5 < u_hi]
        rows = [i for i in range(h) if v_lo <= i + 0.5 < v_hi]
        if not cols or not rows:
            uc, vc = int(np.floor((u_lo + u_hi) / 2)), int(np.floor((v_lo + v_hi) / 2))
            if not (0 <= uc < w and 0 <= vc < h):
                continue
            cols, rows = [uc], [vc]
        else:
            in_frame = (min(u_hi, w) - max(u_lo, 0)) * (min(v_hi, h) - max(v_lo, 0))
            if in_frame < min_visible * (u_hi - u_lo) * (v_hi - v_lo):
                continue
        visible[c] = True
        means[c] = img[rows][:, cols].astype(np.float64).mean((0, 1))
    return means, visible
