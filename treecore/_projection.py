"""The pinhole + OpenCV-distortion projection shared by the numba kernels of several stages.

A module of its own so that a stage's kernels can import it without compiling another
stage's (numba compiles kernels with explicit signatures when their module is imported).
"""
from __future__ import annotations

import numba as nb


@nb.njit(cache=True)
def _project(x, y, z, P, fx, fy, cx, cy, k1, k2, p1, p2):
    """World point -> (u, v, depth) with OpenCV distortion; P is cv_from_world (3x4)."""
    xc = P[0, 0] * x + P[0, 1] * y + P[0, 2] * z + P[0, 3]
    yc = P[1, 0] * x + P[1, 1] * y + P[1, 2] * z + P[1, 3]
    zc = P[2, 0] * x + P[2, 1] * y + P[2, 2] * z + P[2, 3]
    if zc <= 0.0:
        return 0.0, 0.0, zc
    a = xc / zc
    b = yc / zc
    r2 = a * a + b * b
    radial = 1.0 + k1 * r2 + k2 * r2 * r2
    ad = a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a)
    bd = b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b
    return fx * ad + cx, fy * bd + cy, zc
