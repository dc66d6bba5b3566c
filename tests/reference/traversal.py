"""Plain-numpy reference for the traversal: dense sampling along each ray."""
from __future__ import annotations

import numpy as np


def dense_crossings(grid, origin, direction, step=1e-3):
    """Cells (id -> length, grid units) crossed by one ray, by sampling every ``step``.

    Obviously correct and slow: midpoints of tiny steps are binned into finest cells.
    """
    o = grid.to_grid_units(np.asarray(origin, float)[None])[0]
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    n = grid.n
    s_max = np.linalg.norm(o - n / 2) + n  # beyond the cube for sure
    s = np.arange(0.0, s_max, step) + step / 2
    p = o + s[:, None] * d
    inside = np.all((p >= 0) & (p < n), axis=1)
    ijk = np.floor(p[inside]).astype(np.int64)
    index = grid.flat_index()
    ids = index[(ijk[:, 2] * n + ijk[:, 1]) * n + ijk[:, 0]]
    ids = ids[ids >= 0]
    ids = ids[grid.t[ids] < 1]
    out: dict[int, float] = {}
    for cid in ids:
        out[int(cid)] = out.get(int(cid), 0.0) + step
    return out
