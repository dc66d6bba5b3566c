"""numba kernel of the volume render mode: Eq. 1/2 along each pixel ray."""
from __future__ import annotations

import numba as nb
import numpy as np

from .._hull_kernels import _unit_on_ray
from ..traversal._kernels import _walk, max_crossings

HULL_STEPS = 16  # points per crossing looked up in the hull bits


@nb.njit(cache=True)
def _hull_length(o, d, s0, length, cell, coords, bits, density):
    """The part of the crossing [s0, s0 + length) of ``cell`` inside its hull sub-cells, each
    point weighted by its unit's density factor when ``density`` has rows (midpoint rule over
    HULL_STEPS points), grid units."""
    inside = 0.0
    use_density = density.shape[0] > 0
    for q in range(HULL_STEPS):
        u = _unit_on_ray(o, d, s0 + (q + 0.5) / HULL_STEPS * length, cell, coords, bits)
        if u >= 0:
            inside += density[cell, u] if use_density else 1.0
    return length * inside / HULL_STEPS


@nb.njit(cache=True)
def _render_rays(r0, r1, origins, dirs, level, skip, corner, index, t, colour, weighted, t_floor,
                 coords, bits, phi, density, out):
    """``_render_volume`` of the rays [r0, r1), serial (its own function, so that numba's
    parallel passes see a loop of one call: the kernel compiles in less time)."""
    use_hull = bits.shape[0] > 0
    use_density = density.shape[0] > 0
    cap = max_crossings(level)
    cells = np.empty(cap, np.int32)
    entry = np.empty(cap, np.float64)
    length = np.empty(cap, np.float64)
    for r in range(r0, r1):
        k = _walk(origins[r], dirs[r], level, skip, corner, index, t, cells, entry, length, True)
        trans = 1.0
        cr = 0.0
        cg = 0.0
        cb = 0.0
        for i in range(k):
            c = cells[i]
            if use_density and phi[c] <= 0.0:
                continue  # the factors were fitted with cells outside every silhouette empty
            tc = max(t[c], t_floor)
            le = length[i]
            if use_hull and phi[c] > 0.0:
                le = _hull_length(origins[r], dirs[r], entry[i], le, c, coords, bits, density) / phi[c]
                if not weighted:  # one transparency per cell crossed, spread the same way
                    le = le / max(length[i], 1e-12)
                tc = tc ** le
            elif weighted:
                tc = tc ** le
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


@nb.njit("void(f8[:, ::1], f8[:, ::1], i8, u1[::1], i4[:, ::1], i4[::1], f4[::1], f4[:, ::1], b1, "
         "f8, i4[:, ::1], u8[:, ::1], f8[::1], f4[:, ::1], i8, f4[:, ::1], i8, i8)", cache=True, nogil=True)
def _render_volume(origins, dirs, level, skip, corner, index, t, colour, weighted, t_floor, coords,
                   bits, phi, density, n_chunks, out, ch0, ch1):
    """Front-to-back compositing of the cells each ray crosses (absorption + cell colour).

    origins, dirs : (n, 3) grid units, unit dirs; t : (m,) transparency; colour : (m, 3)
    weighted : cell transparency applies per cell edge crossed (t ** length), else per cell
    coords, bits, phi : the cells' coordinates (m, 3), sub-cell hull bits (m, WORDS) and hull
        fraction (m,) (``treecore.hull``), or bits of shape (0, WORDS) for none. With them a
        crossing's length counts only inside the hull, divided by phi: t ** (l_hull / phi)
        (a cell with phi 0 keeps t ** l)
    density : (m, UNITS**3) the sub-cell density factors (``treecore.opacity.subcell``) that
        weigh l_hull point by point, or shape (0, UNITS**3) for none (factor 1); with them a
        cell with phi 0 is empty, as in the fit
    n_chunks : fixed ray ranges; this call does chunks ch0:ch1 (``treecore._threads.over_range``
        over the chunks runs them in threads)
    out : (n, 4) premultiplied RGB and alpha
    """
    n = origins.shape[0]
    for ch in range(ch0, ch1):
        _render_rays(ch * n // n_chunks, (ch + 1) * n // n_chunks, origins, dirs, level, skip, corner,
                     index, t, colour, weighted, t_floor, coords, bits, phi, density, out)
