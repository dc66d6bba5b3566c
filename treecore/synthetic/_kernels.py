"""numba kernels of the synthetic-tree ray tracer.

Plain C-contiguous arrays of fixed dtype in, caller-allocated buffers out; no validation,
no logging, no Python objects (``api.py`` does all of that). ``fastmath`` stays off: the
culling tests rely on +-inf bounds.

Primitives
----------
``kind[p]`` is ``KIND_CONE`` or ``KIND_LEAF``; ``geo[p]`` (``GEO_WIDTH`` float64) holds

* cone (a capped, truncated cone from base centre ``a`` to tip centre ``b``):
  ``a(3), w(3) unit axis, length, r_base, r_tip, (r_tip - r_base) / length``
* leaf (a flat ellipse ``c + s u + t v, s^2 + t^2 <= 1``):
  ``c(3), n(3) unit normal, u*(3), v*(3)`` where ``u*, v*`` is the dual basis of the
  half-axes ``u, v`` in the leaf plane (``u*.u = v*.v = 1``, ``u*.v = v*.u = 0``).

Acceleration structure
----------------------
A uniform grid of primitive lists laid over a projection plane ("bins"): for the camera
(perspective) or the sun (orthographic), each primitive's 8 bounding corners are projected,
the primitive goes into every bin its projected box touches, and each bin's list is ordered
by the primitive's nearest depth. A ray through a bin tests only that list and stops as soon
as the next primitive starts behind the nearest hit found so far. ``proj`` (``PROJ_WIDTH``
float64) is ``rot(9, row-major), trans(3), fx, fy, cx, cy``: ``X = rot @ x + trans``, then
pixel ``(fx X0 / X2 + cx, fy X1 / X2 + cy)`` (perspective, depth ``X2``) or
``(fx X0 + cx, fy X1 + cy)`` (orthographic, depth ``X2``).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

KIND_CONE = 0
KIND_LEAF = 1
GEO_WIDTH = 12
PROJ_WIDTH = 16
CAM_WIDTH = 16  # world_from_cam rotation (9, row-major, OpenGL axes), centre (3), fx, fy, cx, cy
LIGHT_WIDTH = 10  # sun direction (3, unit, towards the sun), sun rgb (3), sky rgb (3), backlit factor

_INF = np.inf


# --------------------------------------------------------------------------- intersections
@njit(cache=True)
def _hit_cone(g, ox, oy, oz, dx, dy, dz, tmin):
    """Nearest ``t > tmin`` where the ray meets the capped cone ``g``; (inf, -1) if none.

    The second value is the part hit: 0 side, 1 base cap, 2 tip cap.
    """
    px = ox - g[0]
    py = oy - g[1]
    pz = oz - g[2]
    wx, wy, wz = g[3], g[4], g[5]
    length, ra, rb, k = g[6], g[7], g[8], g[9]
    ho = px * wx + py * wy + pz * wz
    hd = dx * wx + dy * wy + dz * wz
    opx, opy, opz = px - ho * wx, py - ho * wy, pz - ho * wz
    dpx, dpy, dpz = dx - hd * wx, dy - hd * wy, dz - hd * wz
    r0 = ra + k * ho
    r1 = k * hd
    qa = dpx * dpx + dpy * dpy + dpz * dpz - r1 * r1
    qb = opx * dpx + opy * dpy + opz * dpz - r0 * r1
    qc = opx * opx + opy * opy + opz * opz - r0 * r0
    best = _INF
    part = -1
    if abs(qa) > 1e-12:
        disc = qb * qb - qa * qc
        if disc >= 0.0:
            sq = math.sqrt(disc)
            for sgn in (-1.0, 1.0):
                t = (-qb + sgn * sq) / qa
                if t > tmin and t < best:
                    h = ho + t * hd
                    if h >= 0.0 and h <= length:
                        best = t
                        part = 0
    elif qb != 0.0:
        t = -qc / (2.0 * qb)
        if t > tmin:
            h = ho + t * hd
            if h >= 0.0 and h <= length:
                best = t
                part = 0
    if hd != 0.0:
        t = -ho / hd
        if t > tmin and t < best:
            qx, qy, qz = opx + t * dpx, opy + t * dpy, opz + t * dpz
            if qx * qx + qy * qy + qz * qz <= ra * ra:
                best = t
                part = 1
        t = (length - ho) / hd
        if t > tmin and t < best:
            qx, qy, qz = opx + t * dpx, opy + t * dpy, opz + t * dpz
            if qx * qx + qy * qy + qz * qz <= rb * rb:
                best = t
                part = 2
    return best, part


@njit(cache=True)
def _hit_leaf(g, ox, oy, oz, dx, dy, dz, tmin):
    """``t > tmin`` where the ray meets the leaf ellipse ``g``; inf if none."""
    nx, ny, nz = g[3], g[4], g[5]
    denom = dx * nx + dy * ny + dz * nz
    if denom == 0.0:
        return _INF
    cx, cy, cz = g[0] - ox, g[1] - oy, g[2] - oz
    t = (cx * nx + cy * ny + cz * nz) / denom
    if not t > tmin:
        return _INF
    qx, qy, qz = t * dx - cx, t * dy - cy, t * dz - cz
    s = qx * g[6] + qy * g[7] + qz * g[8]
    r = qx * g[9] + qy * g[10] + qz * g[11]
    if s * s + r * r <= 1.0:
        return t
    return _INF


@njit(cache=True)
def _cone_normal(g, part, hx, hy, hz):
    """Outward unit normal of cone ``g`` at the hit point ``h`` on ``part``."""
    wx, wy, wz = g[3], g[4], g[5]
    if part == 1:
        return -wx, -wy, -wz
    if part == 2:
        return wx, wy, wz
    px, py, pz = hx - g[0], hy - g[1], hz - g[2]
    h = px * wx + py * wy + pz * wz
    qx, qy, qz = px - h * wx, py - h * wy, pz - h * wz
    qn = math.sqrt(qx * qx + qy * qy + qz * qz)
    if qn == 0.0:
        return wx, wy, wz
    k = g[9]
    nx, ny, nz = qx / qn - k * wx, qy / qn - k * wy, qz / qn - k * wz
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    return nx / nn, ny / nn, nz / nn


# --------------------------------------------------------------------------- binning
@njit("void(f8[:, :, ::1], f8[::1], i8, f8, f8, f8[::1], f8[:, ::1], u1[::1])", cache=True)
def _project_prims(corners, proj, perspective, width, height, out_zmin, out_box, out_keep):
    """Project each primitive's 8 bounding corners (n, 8, 3) onto the plane of ``proj``.

    ``out_zmin[p]`` is the nearest depth (0 if the primitive straddles a perspective
    camera's plane), ``out_box[p]`` its pixel box ``(xmin, xmax, ymin, ymax)`` (+-inf when
    straddling), ``out_keep[p]`` 1 when the box meets the ``width x height`` plane.
    """
    n = corners.shape[0]
    for p in range(n):  # serial: ~1 ms for 30k primitives, less than a parallel launch
        zmin = _INF
        zmax = -_INF
        xmin = _INF
        xmax = -_INF
        ymin = _INF
        ymax = -_INF
        for c in range(8):
            x = corners[p, c, 0]
            y = corners[p, c, 1]
            z = corners[p, c, 2]
            X0 = proj[0] * x + proj[1] * y + proj[2] * z + proj[9]
            X1 = proj[3] * x + proj[4] * y + proj[5] * z + proj[10]
            X2 = proj[6] * x + proj[7] * y + proj[8] * z + proj[11]
            zmin = min(zmin, X2)
            zmax = max(zmax, X2)
            if perspective != 0:
                if X2 > 0.0:
                    u = proj[12] * X0 / X2 + proj[14]
                    v = proj[13] * X1 / X2 + proj[15]
                else:
                    u = 0.0
                    v = 0.0
            else:
                u = proj[12] * X0 + proj[14]
                v = proj[13] * X1 + proj[15]
            xmin = min(xmin, u)
            xmax = max(xmax, u)
            ymin = min(ymin, v)
            ymax = max(ymax, v)
        if perspective != 0 and zmax <= 0.0:
            out_keep[p] = 0
            out_zmin[p] = zmin
            out_box[p, 0] = xmin
            out_box[p, 1] = xmax
            out_box[p, 2] = ymin
            out_box[p, 3] = ymax
            continue
        if perspective != 0 and zmin <= 0.0:
            zmin = 0.0
            xmin = -_INF
            xmax = _INF
            ymin = -_INF
            ymax = _INF
        out_zmin[p] = zmin
        out_box[p, 0] = xmin
        out_box[p, 1] = xmax
        out_box[p, 2] = ymin
        out_box[p, 3] = ymax
        keep = xmax >= 0.0 and xmin <= width and ymax >= 0.0 and ymin <= height
        out_keep[p] = 1 if keep else 0


@njit(cache=True)
def _bin_range(lo, hi, bin_size, n_bins, extent):
    """First and last bin that the interval [lo, hi] (clipped to [0, extent]) touches."""
    lo = max(lo, 0.0)
    hi = min(hi, extent)
    b0 = int(math.floor(lo / bin_size))
    b1 = min(int(math.floor(hi / bin_size)), n_bins - 1)
    return b0, b1


@njit("void(i4[::1], f8[:, ::1], f8, i8, i8, f8, f8, i4[::1])", cache=True)
def _count_bins(order, box, bin_size, nbx, nby, width, height, counts):
    """``counts[b]`` += 1 for every bin ``b`` that the box of each primitive in ``order`` touches."""
    for k in range(order.shape[0]):
        p = order[k]
        bx0, bx1 = _bin_range(box[p, 0], box[p, 1], bin_size, nbx, width)
        by0, by1 = _bin_range(box[p, 2], box[p, 3], bin_size, nby, height)
        for by in range(by0, by1 + 1):
            for bx in range(bx0, bx1 + 1):
                counts[by * nbx + bx] += 1


@njit("void(i4[::1], f8[:, ::1], f8, i8, i8, f8, f8, i4[::1], i4[::1], i4[::1])", cache=True)
def _fill_bins(order, box, bin_size, nbx, nby, width, height, bin_start, cursor, items):
    """Write the primitives of ``order`` into the CSR lists ``bin_start``/``items`` (order kept).

    ``cursor`` (n_bins,) is scratch, overwritten.
    """
    for b in range(cursor.shape[0]):
        cursor[b] = bin_start[b]
    for k in range(order.shape[0]):
        p = order[k]
        bx0, bx1 = _bin_range(box[p, 0], box[p, 1], bin_size, nbx, width)
        by0, by1 = _bin_range(box[p, 2], box[p, 3], bin_size, nby, height)
        for by in range(by0, by1 + 1):
            for bx in range(bx0, bx1 + 1):
                b = by * nbx + bx
                items[cursor[b]] = p
                cursor[b] += 1


# --------------------------------------------------------------------------- shadows
@njit(cache=True)
def _occluded(hx, hy, hz, self_id, lx, ly, lz, kind, geo, sproj, s_start, s_items, s_zmin,
              s_box, s_nbx, s_nby):
    """True when the ray from ``h`` towards the sun ``l`` meets a primitive other than ``self_id``."""
    X0 = sproj[0] * hx + sproj[1] * hy + sproj[2] * hz + sproj[9]
    X1 = sproj[3] * hx + sproj[4] * hy + sproj[5] * hz + sproj[10]
    X2 = sproj[6] * hx + sproj[7] * hy + sproj[8] * hz + sproj[11]
    u = sproj[12] * X0 + sproj[14]
    v = sproj[13] * X1 + sproj[15]
    if not (u >= 0.0 and v >= 0.0):
        return False
    bx = int(u)
    by = int(v)
    if bx >= s_nbx or by >= s_nby:
        return False
    b = by * s_nbx + bx
    for k in range(s_start[b], s_start[b + 1]):
        p = s_items[k]
        if s_zmin[p] >= X2:
            break  # lists are ordered by depth from the sun: the rest lie behind h
        if p == self_id:
            continue
        if u < s_box[p, 0] or u > s_box[p, 1] or v < s_box[p, 2] or v > s_box[p, 3]:
            continue
        if kind[p] == KIND_LEAF:
            t = _hit_leaf(geo[p], hx, hy, hz, lx, ly, lz, 0.0)
        else:
            t, part = _hit_cone(geo[p], hx, hy, hz, lx, ly, lz, 0.0)
        if t < _INF:
            return True
    return False


@njit("void(f8[:, ::1], i4[::1], f8[::1], i4[::1], f8[:, ::1], f8[::1], i4[::1], i4[::1], "
      "f8[::1], f8[:, ::1], i8, i8, u1[::1])", cache=True)
def _sun_occlusion(points, self_ids, sun_dir, kind, geo, sproj, s_start, s_items, s_zmin, s_box,
                   s_nbx, s_nby, out):
    """``out[m]`` = 1 when ``points[m]`` (m, 3) is in the shadow of a primitive but ``self_ids[m]``."""
    lx, ly, lz = sun_dir[0], sun_dir[1], sun_dir[2]
    for m in range(points.shape[0]):  # serial: prange cost more compile than it saved
        occ = _occluded(points[m, 0], points[m, 1], points[m, 2], self_ids[m], lx, ly, lz, kind,
                        geo, sproj, s_start, s_items, s_zmin, s_box, s_nbx, s_nby)
        out[m] = 1 if occ else 0


# --------------------------------------------------------------------------- primary rays
@njit(cache=True)
def _srgb(c):
    c = min(max(c, 0.0), 1.0)
    if c <= 0.0031308:
        return 12.92 * c
    return 1.055 * c ** (1.0 / 2.4) - 0.055


@njit(cache=True)
def _render_row(i, width, n_side, cam, kind, geo, rgb, vis, bin_size, nbx, b_start, b_items,
                b_zmin, b_box, light, shadows, sproj, s_start, s_items, s_zmin, s_box, s_nbx,
                s_nby, dirs, best_t, best_p, best_part, out):
    ns = n_side * n_side
    ox, oy, oz = cam[9], cam[10], cam[11]
    fx, fy, cx, cy = cam[12], cam[13], cam[14], cam[15]
    lx, ly, lz = light[0], light[1], light[2]
    row_bin = (i // bin_size) * nbx
    for j in range(width):
        b = row_bin + j // bin_size
        s0 = b_start[b]
        s1 = b_start[b + 1]
        out[i, j, 0] = 0.0
        out[i, j, 1] = 0.0
        out[i, j, 2] = 0.0
        out[i, j, 3] = 0.0
        if s0 == s1:
            continue
        # sample rays: stratified n_side x n_side grid of sub-pixel centres
        for sb in range(n_side):
            yy = ((i + (sb + 0.5) / n_side) - cy) / fy
            for sa in range(n_side):
                xx = ((j + (sa + 0.5) / n_side) - cx) / fx
                # OpenCV (x, y, 1) -> OpenGL (x, -y, -1) -> world
                gx, gy, gz = xx, -yy, -1.0
                wx = cam[0] * gx + cam[1] * gy + cam[2] * gz
                wy = cam[3] * gx + cam[4] * gy + cam[5] * gz
                wz = cam[6] * gx + cam[7] * gy + cam[8] * gz
                nrm = math.sqrt(wx * wx + wy * wy + wz * wz)
                s = sb * n_side + sa
                dirs[s, 0] = wx / nrm
                dirs[s, 1] = wy / nrm
                dirs[s, 2] = wz / nrm
                best_t[s] = _INF
                best_p[s] = -1
                best_part[s] = -1
        far = _INF
        x0 = float(j)
        x1 = float(j + 1)
        y0 = float(i)
        y1 = float(i + 1)
        for k in range(s0, s1):
            p = b_items[k]
            if b_zmin[p] >= far:
                break  # every sample already hit something nearer than p can be
            if b_box[p, 0] > x1 or b_box[p, 1] < x0 or b_box[p, 2] > y1 or b_box[p, 3] < y0:
                continue
            g = geo[p]
            zp = b_zmin[p]
            changed = False
            if kind[p] == KIND_LEAF:
                for s in range(ns):
                    if best_t[s] <= zp:
                        continue  # this sample already hit something nearer than p can be
                    t = _hit_leaf(g, ox, oy, oz, dirs[s, 0], dirs[s, 1], dirs[s, 2], 0.0)
                    if t < best_t[s]:
                        best_t[s] = t
                        best_p[s] = p
                        changed = True
            else:
                for s in range(ns):
                    if best_t[s] <= zp:
                        continue
                    t, part = _hit_cone(g, ox, oy, oz, dirs[s, 0], dirs[s, 1], dirs[s, 2], 0.0)
                    if t < best_t[s]:
                        best_t[s] = t
                        best_p[s] = p
                        best_part[s] = part
                        changed = True
            if changed:
                far = best_t[0]
                for s in range(1, ns):
                    far = max(far, best_t[s])
        # shade (linear), average the samples that hit
        hits = 0
        sr = 0.0
        sg = 0.0
        sbl = 0.0
        for s in range(ns):
            p = best_p[s]
            if p < 0:
                continue
            hits += 1
            dx, dy, dz = dirs[s, 0], dirs[s, 1], dirs[s, 2]
            t = best_t[s]
            hx, hy, hz = ox + t * dx, oy + t * dy, oz + t * dz
            g = geo[p]
            if kind[p] == KIND_LEAF:
                nx, ny, nz = g[3], g[4], g[5]
                ndl = nx * lx + ny * ly + nz * lz
                ndv = -(nx * dx + ny * dy + nz * dz)
                direct = abs(ndl) * vis[p]
                if ndl * ndv < 0.0:
                    direct *= light[9]  # seen from the unlit side: light through the leaf
                amb = 0.75 + 0.25 * abs(nz)
            else:
                nx, ny, nz = _cone_normal(g, best_part[s], hx, hy, hz)
                ndl = nx * lx + ny * ly + nz * lz
                direct = 0.0
                if ndl > 0.0:
                    direct = ndl
                    if shadows != 0 and _occluded(hx, hy, hz, p, lx, ly, lz, kind, geo, sproj,
                                                  s_start, s_items, s_zmin, s_box, s_nbx, s_nby):
                        direct = 0.0
                amb = 0.6 + 0.4 * nz
            sr += rgb[p, 0] * (light[3] * direct + light[6] * amb)
            sg += rgb[p, 1] * (light[4] * direct + light[7] * amb)
            sbl += rgb[p, 2] * (light[5] * direct + light[8] * amb)
        if hits > 0:
            out[i, j, 0] = _srgb(sr / hits)
            out[i, j, 1] = _srgb(sg / hits)
            out[i, j, 2] = _srgb(sbl / hits)
            out[i, j, 3] = hits / ns


@njit("void(f8[::1], i8, i4[::1], f8[:, ::1], f4[:, ::1], f4[::1], i8, i8, i4[::1], i4[::1], "
      "f8[::1], f8[:, ::1], f8[::1], i8, f8[::1], i4[::1], i4[::1], f8[::1], f8[:, ::1], i8, i8, "
      "i8, f4[:, :, ::1], i8, i8)", cache=True, nogil=True)
def _render_view(cam, n_side, kind, geo, rgb, vis, bin_size, nbx, b_start, b_items, b_zmin, b_box,
                 light, shadows, sproj, s_start, s_items, s_zmin, s_box, s_nbx, s_nby, row_stride,
                 out, k0, k1):
    """Ray trace one view into ``out`` (h, w, 4): sRGB straight colour and coverage alpha.

    ``cam`` (``CAM_WIDTH``) is the camera, ``n_side`` the samples per pixel side, the ``b_*``
    arrays the view's bins (``bin_size`` pixels square, ``nbx`` per row), the ``s_*`` arrays
    the sun's bins for shadow rays (used when ``shadows`` != 0), ``vis[p]`` the sun
    visibility of leaf ``p`` in [0, 1], ``rgb[p]`` its linear albedo. Rows are visited in
    the order ``(k * row_stride) % h`` (``row_stride`` coprime with h), which spreads the
    tree's rows evenly over the threads' shares; every pixel is independent, so the result
    does not depend on the order or the thread count. This call does k0 <= k < k1
    (``treecore._threads.over_range`` over the h rows).
    """
    h = out.shape[0]
    w = out.shape[1]
    ns = n_side * n_side
    for k in range(k0, k1):
        i = (k * row_stride) % h
        dirs = np.empty((ns, 3), np.float64)
        best_t = np.empty(ns, np.float64)
        best_p = np.empty(ns, np.int64)
        best_part = np.empty(ns, np.int64)
        _render_row(i, w, n_side, cam, kind, geo, rgb, vis, bin_size, nbx, b_start, b_items,
                    b_zmin, b_box, light, shadows, sproj, s_start, s_items, s_zmin, s_box, s_nbx,
                    s_nby, dirs, best_t, best_p, best_part, out)
