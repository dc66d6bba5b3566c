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
