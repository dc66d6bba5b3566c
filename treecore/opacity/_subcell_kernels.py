"""numba kernel of the sub-cell density refinement (``treecore.opacity.subcell``)."""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .._hull_kernels import UNITS, _unit_on_ray
from ..traversal._kernels import _walk, max_crossings


@nb.njit("void(f8[:, ::1], f8[:, ::1], f8[::1], i8, u1[::1], i4[:, ::1], i4[::1], f4[::1], i4[:, ::1],"
         " u8[:, ::1], f8[::1], b1, i8, f4[:, ::1], f8[:, ::1], f8[:, ::1], u1[::1], f8[::1])",
         cache=True, parallel=True)
def _refine_pass(origins, dirs, tau_photo, level, skip, corner, index, t, coords, bits, sigma,
                 weighted, steps, density, num, den, hit, err):
    """One SART pass of the density factors over the rays, accumulated per thread chunk.

    A ray's model optical depth is tau = sum over its in-hull points of a * g, a = sigma[c] *
    ds (ds = crossing length / steps, divided by the crossing length too unless
    ``weighted``: one transparency per cell crossed), g = density[c, unit]. Each of its
    points adds w a (tau_photo - tau) / A to num[chunk, unit] and w a to den[chunk, unit],
    A = sum of its a and w = exp(-min(tau, tau_photo)), the transmittance, so that the fit
    weighs the rays by how much their alpha, not their log transmittance, moves.

    origins, dirs : (n, 3) grid units, unit dirs; tau_photo : (n,) -log(max(1 - alpha, t_floor))
    t : (m,) cell transparency (the walk skips t >= 1); coords : (m, 3); bits : (m, WORDS)
    sigma : (m,) -log(t) / phi, the cell's optical depth per grid unit of hull
    steps : points per crossing (midpoint rule)
    density : (m, UNITS**3) factors g, read only
    num, den : (n_chunks, m * UNITS**3) accumulators, added to; one chunk of rays per row
    hit : (n,) set to 1 for rays with a point in the hull (the others never change)
    err : (n_chunks,) added to: sum of |alpha_model - alpha_photo| over the chunk's hit rays
    """
    n = origins.shape[0]
    n_chunks = num.shape[0]
    cap = max_crossings(level)
    per_cell = UNITS ** 3
    for ch in nb.prange(n_chunks):
        cells = np.empty(cap, np.int32)
        entry = np.empty(cap, np.float64)
        length = np.empty(cap, np.float64)
        units = np.empty(cap * steps, np.int64)
        coef = np.empty(cap * steps, np.float64)
        e = 0.0
        for r in range(ch * n // n_chunks, (ch + 1) * n // n_chunks):
            k = _walk(origins[r], dirs[r], level, skip, corner, index, t, cells, entry, length, True)
            npt = 0
            tau = 0.0
            total = 0.0
            for q in range(k):
                c = cells[q]
                ds = length[q] / steps
                a = sigma[c] * (ds if weighted else 1.0 / steps)
                for p in range(steps):
                    u = _unit_on_ray(origins[r], dirs[r], entry[q] + (p + 0.5) * ds, c, coords, bits)
                    if u < 0:
                        continue
                    g = c * per_cell + u
                    tau += a * density[c, u]
                    total += a
                    if npt > 0 and units[npt - 1] == g:  # consecutive points of one unit: one term
                        coef[npt - 1] += a
                    else:
                        units[npt] = g
                        coef[npt] = a
                        npt += 1
            if total <= 0.0:
                continue
            hit[r] = 1
            e += abs(math.exp(-tau) - math.exp(-tau_photo[r]))
            w = math.exp(-min(tau, tau_photo[r]))
            step = w * (tau_photo[r] - tau) / total
            for p in range(npt):
                num[ch, units[p]] += coef[p] * step
                den[ch, units[p]] += w * coef[p]
        err[ch] += e
