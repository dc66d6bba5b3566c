"""Procedural growth of a synthetic tree: a trunk, recursive tapered branches, leaf clusters.

Plain numpy; every random number comes from one ``numpy.random.Generator`` drawn in a fixed
order, so a seed gives the same tree on every machine. Units are "tree units" before the
normalisation in ``api.make_tree`` (which centres the tree and makes it 2 units tall).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_GOLDEN_RAD = math.radians(137.508)
_UP = np.array([0.0, 0.0, 1.0])

# Linear-light leaf albedo from dark green (0) through green and yellow-green to yellow (1).
_LEAF_PALETTE = np.array([
    [0.030, 0.090, 0.018],
    [0.070, 0.200, 0.030],
    [0.170, 0.290, 0.040],
    [0.380, 0.360, 0.050],
])
_BARK_RGB = np.array([0.120, 0.080, 0.050])


@dataclass(frozen=True)
class StyleParams:
    """Growth parameters of one style (tree units, angles in degrees)."""

    levels: int                      # branch levels below the trunk
    trunk_length: float
    trunk_radius: float
    children: tuple[int, ...]        # mean number of children of a level-L branch
    child_start: tuple[float, ...]   # children sit on [start, 0.95] of the parent's length
    angle_deg: tuple[float, ...]     # child-to-parent angle
    length_ratio: tuple[float, ...]  # child length / parent length
    radius_ratio: float              # child base radius / parent radius where it sits
    taper: float                     # tip radius / base radius of one branch
    segments: int                    # cones per branch (the branch bends between them)
    bend: float                      # random direction change per segment
    tropism: float                   # pull of each segment towards +Z
    leaf_levels: tuple[int, ...]     # branch levels that carry a leaf cluster at their tip
    cluster_leaves: int              # mean leaves per cluster (at the deepest level)
    cluster_radius: float
    leaf_length: float               # full length and width of one leaf
    leaf_width: float


STYLES: dict[str, StyleParams] = {
    # See-through foliage: small, well separated clusters of small leaves (the paper's case).
    "sparse": StyleParams(
        levels=3, trunk_length=1.0, trunk_radius=0.05, children=(6, 4, 3),
        child_start=(0.35, 0.25, 0.2), angle_deg=(52.0, 42.0, 38.0),
        length_ratio=(0.62, 0.55, 0.5), radius_ratio=0.62, taper=0.6, segments=4, bend=0.18,
        tropism=0.12, leaf_levels=(2, 3), cluster_leaves=80, cluster_radius=0.12,
        leaf_length=0.024, leaf_width=0.014),
    # A full crown: more, larger clusters of larger leaves.
    "dense": StyleParams(
        levels=3, trunk_length=1.0, trunk_radius=0.055, children=(7, 5, 4),
        child_start=(0.35, 0.2, 0.15), angle_deg=(50.0, 42.0, 38.0),
        length_ratio=(0.62, 0.55, 0.5), radius_ratio=0.62, taper=0.6, segments=4, bend=0.16,
        tropism=0.12, leaf_levels=(2, 3), cluster_leaves=170, cluster_radius=0.15,
        leaf_length=0.042, leaf_width=0.026),
}


@dataclass
class _Parts:
    cone_a: list
    cone_b: list
    cone_r: list
    cone_level: list
    bark_rgb: list
    leaf_c: list
    leaf_u: list
    leaf_v: list
    leaf_rgb: list


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perp_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(d, helper))
    return e1, np.cross(d, e1)


def grow(style: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Grow one tree; returns raw float64 arrays (see ``api.Tree`` for the fields)."""
    prm = STYLES[style]
    parts = _Parts(*([] for _ in range(9)))
    trunk_dir = _unit(np.array([rng.normal(0, 0.04), rng.normal(0, 0.04), 1.0]))
    _branch(0, np.zeros(3), trunk_dir, prm.trunk_length, prm.trunk_radius, rng, prm, parts)
    return {
        "cone_a": np.array(parts.cone_a, dtype=np.float64).reshape(-1, 3),
        "cone_b": np.array(parts.cone_b, dtype=np.float64).reshape(-1, 3),
        "cone_radius": np.array(parts.cone_r, dtype=np.float64).reshape(-1, 2),
        "cone_level": np.array(parts.cone_level, dtype=np.int32),
        "bark_rgb": np.array(parts.bark_rgb, dtype=np.float32).reshape(-1, 3),
        "leaf_centre": np.concatenate(parts.leaf_c).reshape(-1, 3) if parts.leaf_c else np.zeros((0, 3)),
        "leaf_u": np.concatenate(parts.leaf_u).reshape(-1, 3) if parts.leaf_u else np.zeros((0, 3)),
        "leaf_v": np.concatenate(parts.leaf_v).reshape(-1, 3) if parts.leaf_v else np.zeros((0, 3)),
        "leaf_rgb": (np.concatenate(parts.leaf_rgb).reshape(-1, 3) if parts.leaf_rgb
                     else np.zeros((0, 3))).astype(np.float32),
    }


def _branch(level: int, start: np.ndarray, direction: np.ndarray, length: float, radius: float,
            rng: np.random.Generator, prm: StyleParams, parts: _Parts) -> None:
    nseg = prm.segments + (1 if level == 0 else 0)
    pts = [start]
    d = direction
    for s in range(nseg):
        if s > 0:
            d = _unit(d + rng.normal(0.0, prm.bend, 3) + prm.tropism * _UP)
        pts.append(pts[-1] + d * (length / nseg))
    radii = radius * np.linspace(1.0, prm.taper, nseg + 1)
    bark = _BARK_RGB * rng.uniform(0.8, 1.2) * np.array([1.0, rng.uniform(0.9, 1.1), 1.0])
    for s in range(nseg):
        parts.cone_a.append(pts[s])
        parts.cone_b.append(pts[s + 1])
        parts.cone_r.append((radii[s], radii[s + 1]))
        parts.cone_level.append(level)
        parts.bark_rgb.append(bark)
    if level < prm.levels:
        n_child = max(1, prm.children[level] + int(rng.integers(-1, 2)))
        fracs = np.sort(rng.uniform(prm.child_start[level], 0.95, n_child))
        phi0 = rng.uniform(0.0, 2.0 * math.pi)
        for c, f in enumerate(fracs):
            seg = min(int(f * nseg), nseg - 1)
            local = f * nseg - seg
            at = pts[seg] + (pts[seg + 1] - pts[seg]) * local
            pdir = _unit(pts[seg + 1] - pts[seg])
            r_at = radii[seg] + (radii[seg + 1] - radii[seg]) * local
            phi = phi0 + c * _GOLDEN_RAD + rng.normal(0.0, 0.3)
            theta = math.radians(prm.angle_deg[level]) + rng.normal(0.0, 0.12)
            e1, e2 = _perp_basis(pdir)
            cdir = math.cos(theta) * pdir + math.sin(theta) * (math.cos(phi) * e1 + math.sin(phi) * e2)
            # lower children are longer: an ovoid crown
            clen = length * prm.length_ratio[level] * (1.25 - 0.6 * f) * rng.uniform(0.85, 1.15)
            _branch(level + 1, at, _unit(cdir), clen, r_at * prm.radius_ratio, rng, prm, parts)
    if level in prm.leaf_levels or level == 0:
        depth_share = 0.6 if level < prm.levels else 1.0
        _cluster(pts[-1], d, depth_share, rng, prm, parts)


def _cluster(tip: np.ndarray, d: np.ndarray, share: float, rng: np.random.Generator,
             prm: StyleParams, parts: _Parts) -> None:
    n = max(4, int(round(prm.cluster_leaves * share * rng.uniform(0.7, 1.3))))
    radius = prm.cluster_radius * rng.uniform(0.8, 1.2) * (0.85 if share < 1 else 1.0)
    centre = tip + d * (0.35 * radius)
    # uniform in a ball, slightly flattened vertically
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rad = radius * rng.uniform(0.0, 1.0, n) ** (1.0 / 3.0)
    offs = dirs * rad[:, None] * np.array([1.0, 1.0, 0.8])
    centres = centre + offs
    normals = rng.normal(size=(n, 3)) + np.array([0.0, 0.0, 0.6])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    ref = rng.normal(size=(n, 3))
    tangent = np.cross(normals, ref)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    bitangent = np.cross(normals, tangent)
    size = rng.uniform(0.75, 1.25, n)
    u = tangent * (0.5 * prm.leaf_length * size)[:, None]
    v = bitangent * (0.5 * prm.leaf_width * size)[:, None]
    hue = np.clip(rng.uniform(0.1, 0.75) + rng.normal(0.0, 0.15, n), 0.0, 1.0)
    pos = hue * (len(_LEAF_PALETTE) - 1)
    lo = np.minimum(pos.astype(int), len(_LEAF_PALETTE) - 2)
    frac = (pos - lo)[:, None]
    rgb = _LEAF_PALETTE[lo] * (1 - frac) + _LEAF_PALETTE[lo + 1] * frac
    # leaves inside a cluster get less sky: darker
    rgb = rgb * (rng.uniform(0.8, 1.15, n) * (0.6 + 0.4 * rad / radius))[:, None]
    parts.leaf_c.append(centres)
    parts.leaf_u.append(u)
    parts.leaf_v.append(v)
    parts.leaf_rgb.append(rgb)
