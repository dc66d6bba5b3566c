"""numba kernels of the sub-cell density refinement (``treecore.opacity.subcell``).

A ray's terms are its units met in the hull, consecutive points of one unit merged, each with
its coefficient a rounded to float32: that is what ``_refine_pass`` may record, and both
kernels compute a ray's update from the terms alone (``_ray_update``), so a pass over recorded
terms gives exactly the accumulators of a pass that walks the rays again.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .._hull_kernels import UNITS, _unit_on_ray
from ..traversal._kernels import _walk, max_crossings

PER_CELL = UNITS ** 3


@nb.njit(cache=True)
def _ray_update(units, coef, p0, p1, tau_photo, density, num_row, den_row):
    """Add one ray's SART terms to num_row, den_row; returns |alpha_model - alpha_photo|.

    units[p0:p1] : global unit ids (cell * UNITS**3 + unit); coef[p0:p1] : their a, float32
    values (any float dtype); tau = sum a g, A = sum a, w = exp(-min(tau, tau_photo)); each
    term adds w a (tau_photo - tau) / A to num_row and w a to den_row (``_refine_pass``).
    A ray whose A is 0 (crossings of no length) changes nothing: returns -1.
    """
    tau = 0.0
    total = 0.0
    for p in range(p0, p1):
        g = units[p]
        a = np.float64(coef[p])
        tau += a * np.float64(density[g // PER_CELL, g % PER_CELL])
        total += a
    if total <= 0.0:
        return -1.0
    w = math.exp(-min(tau, tau_photo))
    step = w * (tau_photo - tau) / total
    for p in range(p0, p1):
        a = np.float64(coef[p])
        num_row[units[p]] += a * step
        den_row[units[p]] += w * a
    return abs(math.exp(-tau) - math.exp(-tau_photo))


@nb.njit("void(f8[:, ::1], f8[:, ::1], f8[::1], i8, u1[::1], i4[:, ::1], i4[::1], f4[::1], i4[:, ::1],"
         " u8[:, ::1], f8[::1], b1, i8, f4[:, ::1], f8[:, ::1], f8[:, ::1], u1[::1], f8[::1],"
         " i4[:, ::1], f4[:, ::1], i4[::1], i8[::1], i8, i8)",
         cache=True, nogil=True)
def _refine_pass(origins, dirs, tau_photo, level, skip, corner, index, t, coords, bits, sigma,
                 weighted, steps, density, num, den, hit, err, rec_units, rec_coef, rec_count, rec_used,
                 ch0, ch1):
    """One SART pass of the density factors over the rays, accumulated per thread chunk.

    A ray's model optical depth is tau = sum over its in-hull points of a * g, a = sigma[c] *
    ds (ds = crossing length / steps, divided by the crossing length too unless
    ``weighted``: one transparency per cell crossed), g = density[c, unit]. Each of its
    points (summed into its terms, module docstring; ``_ray_update``) adds
    w a (tau_photo - tau) / A to num[chunk, unit] and w a to den[chunk, unit],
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
    rec_units, rec_coef : (n_chunks, cap) where chunk ch records its hit rays' terms in ray
        order (module docstring); cap 0: nothing recorded
    rec_count : (n,) set to each recorded ray's number of terms
    rec_used : (n_chunks,) set to the terms chunk ch recorded, or -1 when they overflowed cap
        (then that chunk's record is incomplete and must not be used)
    ch0, ch1 : the chunks done by this call (``treecore._threads.over_range`` over n_chunks)
    """
    n = origins.shape[0]
    n_chunks = num.shape[0]
    cap = max_crossings(level)
    rec_cap = rec_units.shape[1]
    for ch in range(ch0, ch1):
        cells = np.empty(cap, np.int32)
        entry = np.empty(cap, np.float64)
        length = np.empty(cap, np.float64)
        units = np.empty(cap * steps, np.int32)
        coef = np.empty(cap * steps, np.float32)
        e = 0.0
        used = 0 if rec_cap > 0 else -1
        for r in range(ch * n // n_chunks, (ch + 1) * n // n_chunks):
            k = _walk(origins[r], dirs[r], level, skip, corner, index, t, cells, entry, length, True)
            npt = 0
            acc = 0.0  # the current term's a, summed in float64, stored rounded to float32
            for q in range(k):
                c = cells[q]
                ds = length[q] / steps
                a = sigma[c] * (ds if weighted else 1.0 / steps)
                for p in range(steps):
                    u = _unit_on_ray(origins[r], dirs[r], entry[q] + (p + 0.5) * ds, c, coords, bits)
                    if u < 0:
                        continue
                    g = c * PER_CELL + u
                    if npt > 0 and units[npt - 1] == g:  # consecutive points of one unit: one term
                        acc += a
                    else:
                        if npt > 0:
                            coef[npt - 1] = acc
                        units[npt] = g
                        acc = a
                        npt += 1
            if npt == 0:
                continue
            coef[npt - 1] = acc
            res = _ray_update(units, coef, 0, npt, tau_photo[r], density, num[ch], den[ch])
            if res < 0.0:
                continue
            hit[r] = 1
            e += res
            if used >= 0:
                if used + npt > rec_cap:
                    used = -1
                else:
                    for p in range(npt):
                        rec_units[ch, used + p] = units[p]
                        rec_coef[ch, used + p] = coef[p]
                    rec_count[r] = npt
                    used += npt
        err[ch] += e
        rec_used[ch] = used


@nb.njit("void(i8[::1], i4[::1], f4[::1], f8[::1], f4[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], i8, i8)",
         cache=True, nogil=True)
def _refine_recorded(offsets, units, coef, tau_photo, density, num, den, err, ch0, ch1):
    """``_refine_pass`` over rays whose terms it recorded: ray r's are units[offsets[r]:
    offsets[r + 1]] and coef[...] (every ray here met the hull). The chunks are split as there,
    so the accumulators are the same to the last bit.

    offsets : (n + 1,); units, coef : (offsets[n],); tau_photo : (n,)
    density, num, den, err, ch0, ch1 : as in ``_refine_pass``
    """
    n = tau_photo.shape[0]
    n_chunks = num.shape[0]
    for ch in range(ch0, ch1):
        e = 0.0
        for r in range(ch * n // n_chunks, (ch + 1) * n // n_chunks):
            e += max(_ray_update(units, coef, offsets[r], offsets[r + 1], tau_photo[r], density,
                                 num[ch], den[ch]), 0.0)
        err[ch] += e
