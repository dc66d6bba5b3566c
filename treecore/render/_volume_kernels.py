"""numba kernel of the volume render mode: Eq. 1/2 along each pixel ray."""
from __future__ import annotations

import numba as nb
import numpy as np

from ..traversal._kernels import _walk, max_crossings


@nb.njit("void(f8[:, ::1], f8[:, ::1], i8, u1[::1], i4[:, ::1], i4[::1], f4[::1], f4[:, ::1], b1, "
         "f8, i8, f4[:, ::1])", cache=True, parallel=True)
def _render_volume(origins, dirs, level, skip, corner, index, t, colour, weighted, t_floor, n_chunks,
                   out):
    """Front-to-back compositing of the cells each ray crosses (absorption + cell colour).

    origins, dirs : (n, 3) grid units, unit dirs; t : (m,) transparency; colour : (m, 3)
    weighted : cell transparency applies per cell edge crossed (t ** length), else per cell
    n_chunks : fixed ray ranges, one per parallel task
    out : (n, 4) premultiplied RGB and alpha
    """
    n = origins.shape[0]
    cap = max_crossings(level)
    for ch in nb.prange(n_chunks):
        cells = np.empty(cap, np.int32)
        entry = np.empty(cap, np.float64)
        length = np.empty(cap, np.float64)
        for r in range(ch * n // n_chunks, (ch + 1) * n // n_chunks):
            k = _walk(origins[r], dirs[r], level, skip, corner, index, t, cells, entry, length, True)
            trans = 1.0
            cr = 0.0
            cg = 0.0
            cb = 0.0
            for i in range(k):
                c = cells[i]
                tc = max(t[c], t_floor)
                if weighted:
                    tc = tc ** length[i]
                a = (1.0 - tc) * trans
                cr += a * colour[c, 0]
                cg += a * colour[c, 1]
                cb += a * colour[c, 2]
                trans *= tc
                if trans < 1e-6:
                    break
            out[r, 0] = cr
            out[r, 1] = cg
            out[r, 2] = cb
            out[r, 3] = 1.0 - trans
