"""Synthetic trees: the ground truth of every test, benchmark and ``treecore demo``.

A tree is real geometry, never a voxel grid (a reconstruction tested on images of its own
model would hide its errors): capped, tapered cones for the trunk and the branches, and
small flat elliptic leaves gathered in clusters at the branch tips. It is ray traced with
stratified supersampling, so alpha is the exact-ish fractional coverage of each pixel.

World frame: Blender axes, +Z up. The tree's bounding box is centred on the origin and is
``2 * scale`` tall; every length (geometry and cameras) is multiplied by ``scale``.

Examples
--------
>>> tree = make_tree("sparse", seed=1)
>>> train, test = ring_cameras(tree, n_train=6, n_test=2, width=32, height=32)
>>> render_views(tree, train[:2], samples=2).shape
(2, 32, 32, 4)
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .._threads import over_range
from ..camera import Camera, look_at
from ..errors import InputError
from ..imageio import write_image
from ..jsonio import write_json
from ..paths import atomic_dir
from ..progress import Progress
from . import _kernels as K
from ._growth import STYLES, grow

log = logging.getLogger(__name__)


FOV_X_RAD = math.radians(40.0)
"""Horizontal field of view of the generated cameras (``camera_angle_x``), radians."""
RING_ELEVATION_DEG = 15.0
ELEVATED_ELEVATION_DEG = 45.0
FILL = 0.7
"""Fraction of the frame height the tree's height fills in the ring views."""

SUN_DIR = np.array([math.cos(math.radians(55)) * math.cos(math.radians(-50)),
                    math.cos(math.radians(55)) * math.sin(math.radians(-50)),
                    math.sin(math.radians(55))])
"""Unit direction towards the sun (world, +Z up): elevation 55 degrees, azimuth -50 degrees."""
SUN_RGB = np.array([1.00, 0.95, 0.85])
SKY_RGB = np.array([0.20, 0.25, 0.33])
BACKLIT = 0.45
"""Fraction of the sun a leaf passes on to its unlit side (two-sided leaves)."""

_BIN_PX = 4            # bins of the view's acceleration grid, pixels square
_SUN_MAP_CELLS = 128   # sun-map cells across the tree's largest projected extent
_MAX_SAMPLES = 16


# --------------------------------------------------------------------------- the tree
@dataclass(frozen=True)
class Tree:
    """A synthetic tree as flat arrays (world units, +Z up).

    Attributes
    ----------
    cone_a : np.ndarray [shape=(n_cones, 3), dtype=float64]
        Base centre of each capped, truncated cone (trunk and branch segments).
    cone_b : np.ndarray [shape=(n_cones, 3), dtype=float64]
        Tip centre of each cone; ``|cone_b - cone_a| > 0``.
    cone_radius : np.ndarray [shape=(n_cones, 2), dtype=float64]
        Radius at the base and at the tip, >= 0, not both 0.
    cone_level : np.ndarray [shape=(n_cones,), dtype=int32]
        0 for the trunk, L for a branch of level L.
    bark_rgb : np.ndarray [shape=(n_cones, 3), dtype=float32, range [0, 1]]
        Linear-light albedo of each cone.
    leaf_centre : np.ndarray [shape=(n_leaves, 3), dtype=float64]
        Centre of each flat elliptic leaf ``c + s u + t v, s^2 + t^2 <= 1``.
    leaf_u, leaf_v : np.ndarray [shape=(n_leaves, 3), dtype=float64]
        The leaf's half-axes (length and width / 2), not parallel.
    leaf_rgb : np.ndarray [shape=(n_leaves, 3), dtype=float32, range [0, 1]]
        Linear-light albedo of each leaf (leaves are two-sided).
    style : "sparse", "dense" or "custom"
    seed : the seed it was grown from (None for a hand-built tree)
    scale : world units per tree unit (the tree is ``2 * scale`` tall)
    """

    cone_a: np.ndarray
    cone_b: np.ndarray
    cone_radius: np.ndarray
    cone_level: np.ndarray
    bark_rgb: np.ndarray
    leaf_centre: np.ndarray
    leaf_u: np.ndarray
    leaf_v: np.ndarray
    leaf_rgb: np.ndarray
    style: str = "custom"
    seed: Optional[int] = None
    scale: float = 1.0

    def __post_init__(self):
        nc = len(np.asarray(self.cone_a).reshape(-1, 3))
        nl = len(np.asarray(self.leaf_centre).reshape(-1, 3))
        fields = {
            "cone_a": ((nc, 3), np.float64), "cone_b": ((nc, 3), np.float64),
            "cone_radius": ((nc, 2), np.float64), "cone_level": ((nc,), np.int32),
            "bark_rgb": ((nc, 3), np.float32), "leaf_centre": ((nl, 3), np.float64),
            "leaf_u": ((nl, 3), np.float64), "leaf_v": ((nl, 3), np.float64),
            "leaf_rgb": ((nl, 3), np.float32),
        }
        for name, (shape, dtype) in fields.items():
            arr = np.asarray(getattr(self, name))
            if arr.size == 0 and 0 in shape:
                arr = arr.reshape(shape)
            if arr.shape != shape:
                raise InputError(f"Tree.{name} has shape {arr.shape}, expected {shape}")
            if arr.dtype.kind not in "fiu" or not np.isfinite(arr).all():
                raise InputError(f"Tree.{name} must hold finite numbers")
            arr = np.ascontiguousarray(arr, dtype=dtype)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if nc + nl == 0:
            raise InputError("Tree has no cones and no leaves")
        if nc:
            length = np.linalg.norm(self.cone_b - self.cone_a, axis=1)
            if not (length > 0).all():
                raise InputError("Tree.cone_a and cone_b coincide for some cone (zero length)")
            if (self.cone_radius < 0).any() or not (self.cone_radius.max(axis=1) > 0).all():
                raise InputError("Tree.cone_radius must be >= 0 and not both 0")
        if nl:
            normal = np.cross(self.leaf_u, self.leaf_v)
            area = np.linalg.norm(normal, axis=1)
            size = np.linalg.norm(self.leaf_u, axis=1) * np.linalg.norm(self.leaf_v, axis=1)
            if not (area > 1e-9 * size).all() or not (size > 0).all():
                raise InputError("Tree.leaf_u and leaf_v must be non-zero and not parallel")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise InputError(f"Tree.scale must be a positive number, got {self.scale}")

    @property
    def n_cones(self) -> int:
        return len(self.cone_a)

    @property
    def n_leaves(self) -> int:
        return len(self.leaf_centre)

    @property
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact axis-aligned bounds (min, max) of the geometry, each (3,) float64, world units."""
        lo, hi = _prim_bounds(self)
        return lo.min(axis=0), hi.max(axis=0)

    @property
    def centre(self) -> np.ndarray:
        """Centre of ``bbox``, (3,) float64."""
        lo, hi = self.bbox
        return 0.5 * (lo + hi)

    def info(self) -> dict:
        """JSON-ready summary: style, seed, scale, primitive counts, bounding box."""
        lo, hi = self.bbox
        return {"style": self.style, "seed": self.seed, "scale": self.scale,
                "n_cones": self.n_cones, "n_leaves": self.n_leaves,
                "n_primitives": self.n_cones + self.n_leaves,
                "bbox_min": lo.tolist(), "bbox_max": hi.tolist(),
                "centre": (0.5 * (lo + hi)).tolist()}


def _prim_bounds(tree: Tree) -> tuple[np.ndarray, np.ndarray]:
    """Per-primitive exact AABBs (cones first, then leaves): two (n, 3) float64 arrays."""
    axis = tree.cone_b - tree.cone_a
    axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
    disc = np.sqrt(np.clip(1.0 - axis * axis, 0.0, 1.0))
    ea = disc * tree.cone_radius[:, :1]
    eb = disc * tree.cone_radius[:, 1:]
    cone_lo = np.minimum(tree.cone_a - ea, tree.cone_b - eb)
    cone_hi = np.maximum(tree.cone_a + ea, tree.cone_b + eb)
    ext = np.sqrt(tree.leaf_u ** 2 + tree.leaf_v ** 2)
    return (np.concatenate([cone_lo, tree.leaf_centre - ext]),
            np.concatenate([cone_hi, tree.leaf_centre + ext]))


def make_tree(style: str = "sparse", seed: int = 0, scale: float = 1.0) -> Tree:
    """Grow a synthetic tree, deterministic per ``(style, seed)``.

    Parameters
    ----------
    style : "sparse" (see-through foliage, much fractional coverage: the paper's case)
        or "dense" (a full crown)
    seed : int >= 0, seeds ``numpy.random.default_rng``
    scale : float > 0, world units per tree unit; the tree is ``2 * scale`` tall

    Returns
    -------
    Tree, its bounding box centred on the origin, +Z up.

    Raises
    ------
    InputError for an unknown style, a negative seed or a non-positive scale.

    Examples
    --------
    >>> t = make_tree("dense", seed=3, scale=2.0)
    >>> float(np.round(t.bbox[1][2] - t.bbox[0][2], 6))
    4.0
    """
    if style not in STYLES:
        raise InputError(f"unknown style {style!r}; must be one of {', '.join(STYLES)}")
    seed = _check_int(seed, "seed", 0)
    scale = _check_positive(scale, "scale")
    raw = grow(style, np.random.default_rng(seed))
    unit = Tree(**raw, style=style, seed=seed, scale=1.0)
    lo, hi = unit.bbox
    centre = 0.5 * (lo + hi)
    factor = 2.0 / (hi[2] - lo[2])
    s = factor * scale
    tree = Tree(cone_a=(unit.cone_a - centre) * s, cone_b=(unit.cone_b - centre) * s,
                cone_radius=unit.cone_radius * s, cone_level=unit.cone_level,
                bark_rgb=unit.bark_rgb, leaf_centre=(unit.leaf_centre - centre) * s,
                leaf_u=unit.leaf_u * s, leaf_v=unit.leaf_v * s, leaf_rgb=unit.leaf_rgb,
                style=style, seed=seed, scale=scale)
    log.info("synthetic %s tree, seed %d: %d cones, %d leaves", style, seed, tree.n_cones,
             tree.n_leaves)
    return tree


# --------------------------------------------------------------------------- cameras
def ring_cameras(tree: Tree, *, n_train: int = 24, n_test: int = 6, width: int = 512,
                 height: int = 512, fov_x_rad: float = FOV_X_RAD) -> tuple[list[Camera], list[Camera]]:
    """Training and held-out cameras around ``tree``, all looking at its centre.

    ``n_train // 6`` training cameras (none when ``n_train < 6``) sit at 45 degrees of
    elevation, the rest on a ring at 15 degrees; the held-out cameras sit on the ring's
    elevation at azimuths between the ring cameras. The distance makes the tree fill
    about 70 % of the frame height in the ring views, and every view sees the whole
    tree (its primitives' bounding corners). Deterministic; names are ``r_<k>`` in each list.

    Returns
    -------
    train, test : lists of ``Camera`` (``width x height`` pixels, no distortion)
    """
    n_train = _check_int(n_train, "n_train", 1)
    n_test = _check_int(n_test, "n_test", 0)
    width = _check_int(width, "width", 1)
    height = _check_int(height, "height", 1)
    fov_x_rad = _check_positive(fov_x_rad, "fov_x_rad")
    if fov_x_rad >= math.pi:
        raise InputError(f"fov_x_rad must be below pi, got {fov_x_rad}")
    n_elev = n_train // 6
    n_ring = n_train - n_elev
    ring_step = 2.0 * math.pi / n_ring
    poses = [(k * ring_step, RING_ELEVATION_DEG) for k in range(n_ring)]
    poses += [(2.0 * math.pi * (k + 0.25) / n_elev, ELEVATED_ELEVATION_DEG) for k in range(n_elev)]
    gaps = [(m * n_ring) // n_test for m in range(n_test)] if n_test else []
    test_poses = []
    for m, gap in enumerate(gaps):
        same = [g for g in gaps if g == gap]
        rank = gaps[:m].count(gap)
        test_poses.append(((gap + (rank + 1) / (len(same) + 1)) * ring_step, RING_ELEVATION_DEG))

    lo, hi = tree.bbox
    centre = 0.5 * (lo + hi)
    tan_half = min(math.tan(0.5 * fov_x_rad), math.tan(0.5 * fov_x_rad) * height / width)
    distance = 0.5 * (hi[2] - lo[2]) / (FILL * tan_half)
    # every primitive's box corners: the whole tree must be in view, not just its bounding box
    plo, phi = _prim_bounds(tree)
    corners = np.concatenate([plo, phi, centre[None, :]])

    def build(d: float) -> tuple[list[Camera], list[Camera]]:
        def one(name, az, el_deg):
            el = math.radians(el_deg)
            eye = centre + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                         math.sin(el)])
            return look_at(name, eye, centre, (0.0, 0.0, 1.0), width=width, height=height,
                           fov_x_rad=fov_x_rad)
        return ([one(f"r_{k}", az, el) for k, (az, el) in enumerate(poses)],
                [one(f"r_{k}", az, el) for k, (az, el) in enumerate(test_poses)])

    for _ in range(40):
        train, test = build(distance)
        if all(_sees(cam, corners) for cam in train + test):
            return train, test
        distance *= 1.05
    return train, test


def _sees(cam: Camera, points: np.ndarray) -> bool:
    px, depth = cam.project(points)
    return bool((depth > 0).all() and (px[:, 0] >= 0).all() and (px[:, 0] <= cam.width).all()
                and (px[:, 1] >= 0).all() and (px[:, 1] <= cam.height).all())


# --------------------------------------------------------------------------- rendering
@dataclass(frozen=True)
class _Bins:
    start: np.ndarray   # (n_bins + 1,) int32
    items: np.ndarray   # (n_entries,) int32
    zmin: np.ndarray    # (n_prims,) float64
    box: np.ndarray     # (n_prims, 4) float64
    nbx: int
    nby: int


def _build_bins(corners: np.ndarray, proj: np.ndarray, perspective: bool, width: float,
                height: float, bin_size: float) -> _Bins:
    n = len(corners)
    zmin = np.empty(n, np.float64)
    box = np.empty((n, 4), np.float64)
    keep = np.empty(n, np.uint8)
    K._project_prims(corners, proj, np.int64(perspective), float(width), float(height), zmin, box,
                     keep)
    idx = np.flatnonzero(keep)
    order = np.ascontiguousarray(idx[np.argsort(zmin[idx], kind="stable")], dtype=np.int32)
    nbx = max(1, int(math.ceil(width / bin_size)))
    nby = max(1, int(math.ceil(height / bin_size)))
    counts = np.zeros(nbx * nby, np.int32)
    K._count_bins(order, box, float(bin_size), nbx, nby, float(width), float(height), counts)
    total = int(counts.sum(dtype=np.int64))
    if total >= 2 ** 31:
        raise InputError(f"too many primitive-bin pairs ({total}) for this view")
    start = np.zeros(nbx * nby + 1, np.int32)
    np.cumsum(counts, out=start[1:])
    items = np.empty(total, np.int32)
    cursor = np.empty(nbx * nby, np.int32)
    K._fill_bins(order, box, float(bin_size), nbx, nby, float(width), float(height), start, cursor,
                 items)
    return _Bins(start, items, zmin, box, nbx, nby)


def _cone_geometry(tree: Tree, geo: np.ndarray, corners: np.ndarray) -> None:
    """The kernels' rows of the tree's cones (branches), written into ``geo`` [shape=(n_cones,
    GEO_WIDTH), float64]: base, unit axis, length, the two radii and their slope; and
    ``corners`` [shape=(n_cones, 8, 3)]: a box around each cone (4 at the base, 4 at the tip)."""
    axis = tree.cone_b - tree.cone_a
    length = np.linalg.norm(axis, axis=1)
    w = axis / length[:, None]
    ra, rb = tree.cone_radius[:, 0], tree.cone_radius[:, 1]
    geo[:, 0:3] = tree.cone_a
    geo[:, 3:6] = w
    geo[:, 6] = length
    geo[:, 7] = ra
    geo[:, 8] = rb
    geo[:, 9] = (rb - ra) / length
    helper = np.where(np.abs(w[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(w, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(w, e1)
    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], np.float64)
    for c, (s1, s2) in enumerate(signs):
        off = s1 * e1 + s2 * e2
        corners[:, c] = tree.cone_a + off * ra[:, None]
        corners[:, 4 + c] = tree.cone_b + off * rb[:, None]


def _leaf_geometry(tree: Tree, geo: np.ndarray, corners: np.ndarray) -> None:
    """The kernels' rows of the tree's leaves (parallelograms), written into ``geo``
    [shape=(n_leaves, GEO_WIDTH), float64]: centre, unit normal and the dual basis of the
    leaf's plane; and ``corners`` [shape=(n_leaves, 8, 3)]: its 4 corners, twice."""
    u, v = tree.leaf_u, tree.leaf_v
    n = np.cross(u, v)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # dual basis in the leaf plane: u* = (|v|^2 u - (u.v) v) / det, v* likewise
    uu = np.einsum("ij,ij->i", u, u)
    vv = np.einsum("ij,ij->i", v, v)
    uv = np.einsum("ij,ij->i", u, v)
    det = uu * vv - uv * uv
    geo[:, 0:3] = tree.leaf_centre
    geo[:, 3:6] = n
    geo[:, 6:9] = (vv[:, None] * u - uv[:, None] * v) / det[:, None]
    geo[:, 9:12] = (uu[:, None] * v - uv[:, None] * u) / det[:, None]
    for c, (s1, s2) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        p = tree.leaf_centre + s1 * u + s2 * v
        corners[:, c] = p
        corners[:, 4 + c] = p


class _Scene:
    """A tree packed for the kernels, with its sun map and the sun visibility of its leaves."""

    def __init__(self, tree: Tree, shadows: bool):
        nc, nl = tree.n_cones, tree.n_leaves
        self.kind = np.concatenate([np.full(nc, K.KIND_CONE, np.int32),
                                    np.full(nl, K.KIND_LEAF, np.int32)])
        geo = np.zeros((nc + nl, K.GEO_WIDTH), np.float64)
        corners = np.empty((nc + nl, 8, 3), np.float64)
        if nc:
            _cone_geometry(tree, geo[:nc], corners[:nc])
        if nl:
            _leaf_geometry(tree, geo[nc:], corners[nc:])
        self.geo = geo
        self.corners = corners
        self.rgb = np.ascontiguousarray(np.concatenate([tree.bark_rgb, tree.leaf_rgb]), np.float32)
        self.light = np.concatenate([SUN_DIR, SUN_RGB, SKY_RGB, [BACKLIT]]).astype(np.float64)
        self.shadows = bool(shadows)
        self.n_cones = nc
        self.bbox = tree.bbox
        self.vis = np.ones(nc + nl, np.float32)
        if shadows:
            self._sun_map()
            if nl:
                self._leaf_visibility(tree)
        else:  # an empty sun map: the kernels never look at it
            self.sun_proj = np.zeros(K.PROJ_WIDTH, np.float64)
            self.sun = _Bins(np.zeros(2, np.int32), np.zeros(0, np.int32), np.zeros(nc + nl),
                             np.zeros((nc + nl, 4)), 1, 1)

    def _sun_map(self) -> None:
        e3 = -SUN_DIR
        helper = np.array([0.0, 0.0, 1.0]) if abs(e3[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        e1 = np.cross(helper, e3)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(e3, e1)
        rot = np.stack([e1, e2, e3])
        blo, bhi = self.bbox
        pts = np.array([[x, y, z] for x in (blo[0], bhi[0]) for y in (blo[1], bhi[1])
                        for z in (blo[2], bhi[2])]) @ rot.T
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        cell = float(max(hi[0] - lo[0], hi[1] - lo[1])) / _SUN_MAP_CELLS
        if not cell > 0:
            cell = 1.0
        proj = np.concatenate([rot.ravel(), np.zeros(3),
                               [1.0 / cell, 1.0 / cell, 1.0 - lo[0] / cell, 1.0 - lo[1] / cell]])
        width = math.ceil((hi[0] - lo[0]) / cell) + 2
        height = math.ceil((hi[1] - lo[1]) / cell) + 2
        self.sun_proj = np.ascontiguousarray(proj, np.float64)
        self.sun = _build_bins(self.corners, self.sun_proj, False, width, height, 1.0)

    def _leaf_visibility(self, tree: Tree) -> None:
        nl = tree.n_leaves
        c, u, v = tree.leaf_centre, tree.leaf_u, tree.leaf_v
        pts = np.concatenate([c, c + 0.5 * u, c - 0.5 * u, c + 0.5 * v, c - 0.5 * v])
        ids = np.tile(np.arange(self.n_cones, self.n_cones + nl, dtype=np.int32), 5)
        occ = np.empty(len(pts), np.uint8)
        s = self.sun
        K._sun_occlusion(np.ascontiguousarray(pts), ids, SUN_DIR.astype(np.float64), self.kind,
                         self.geo, self.sun_proj, s.start, s.items, s.zmin, s.box, s.nbx, s.nby, occ)
        self.vis[self.n_cones:] = 1.0 - occ.reshape(5, nl).mean(axis=0)

    def render(self, cam: Camera, n_side: int) -> np.ndarray:
        if cam.has_distortion:
            raise InputError(f"camera {cam.name!r}: the synthetic renderer takes no lens distortion")
        cv = cam.cv_from_world
        proj = np.concatenate([cv[:, :3].ravel(), cv[:, 3], [cam.fx, cam.fy, cam.cx, cam.cy]])
        bins = _build_bins(self.corners, np.ascontiguousarray(proj), True, cam.width, cam.height,
                           _BIN_PX)
        cam_arr = np.concatenate([cam.world_from_cam[:3, :3].ravel(), cam.centre,
                                  [cam.fx, cam.fy, cam.cx, cam.cy]]).astype(np.float64)
        out = np.empty((cam.height, cam.width, 4), np.float32)
        s = self.sun
        over_range(K._render_view, cam.height, cam_arr, n_side, self.kind, self.geo, self.rgb, self.vis,
                   _BIN_PX, bins.nbx, bins.start, bins.items, bins.zmin, bins.box, self.light,
                   int(self.shadows), self.sun_proj, s.start, s.items, s.zmin, s.box, s.nbx, s.nby,
                   _row_stride(cam.height), out)
        return out


def _row_stride(h: int) -> int:
    """A stride coprime with ``h`` near ``0.618 h``: visits rows in a well-mixed order."""
    stride = max(1, int(round(0.6180339887 * h)))
    while math.gcd(stride, h) != 1:
        stride += 1
    return stride


def render_views(tree: Tree, cameras: Sequence[Camera], *, samples: int = 4,
                 shadows: bool = True) -> np.ndarray:
    """Ray trace ``tree`` from each camera.

    Each pixel (row i, column j) is sampled on a stratified ``samples x samples`` grid of
    sub-pixel centres ``(j + (a + 0.5) / samples, i + (b + 0.5) / samples)``. Lighting is
    a directional sun (``SUN_DIR``; Lambert, leaves two-sided, hard shadows: per sample on
    bark, per leaf at 5 points on leaves) plus sky ambient. Pixels are independent, so the
    result does not depend on the number of threads.

    Parameters
    ----------
    tree : Tree
    cameras : sequence of ``Camera`` of one image size, without lens distortion
    samples : int in [1, 16], samples per pixel side (4 gives 16 samples per pixel)
    shadows : trace shadow rays towards the sun

    Returns
    -------
    images : np.ndarray [shape=(n_views, h, w, 4), dtype=float32, range [0, 1]]
        Straight (not premultiplied) sRGB colour, the average over the samples that hit
        (0 where none did), and alpha, the fraction of samples that hit (multiples of
        ``1 / samples**2``). Background alpha is 0.

    Raises
    ------
    InputError if the cameras differ in size, carry distortion, or ``samples`` is out of range.
    """
    if not isinstance(tree, Tree):
        raise InputError(f"tree must be a Tree, got {type(tree).__name__}")
    cameras = list(cameras)
    if not cameras:
        raise InputError("cameras is empty")
    if not all(isinstance(c, Camera) for c in cameras):
        raise InputError("cameras must be treecore.camera.Camera objects")
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise InputError(f"cameras have different image sizes {sorted(sizes)}; render them apart")
    n_side = _check_int(samples, "samples", 1)
    if n_side > _MAX_SAMPLES:
        raise InputError(f"samples must be at most {_MAX_SAMPLES} per side, got {n_side}")
    start = time.perf_counter()
    scene = _Scene(tree, shadows)
    w, h = sizes.pop()
    out = np.empty((len(cameras), h, w, 4), np.float32)
    for k, cam in enumerate(cameras):
        out[k] = scene.render(cam, n_side)
    log.info("rendered %d views of %dx%d at %d spp in %.2f s", len(cameras), w, h, n_side ** 2,
             time.perf_counter() - start)
    return out


# --------------------------------------------------------------------------- photo sets
def write_photoset(out_dir, *, style: str = "sparse", seed: int = 0, n_train: int = 24,
                   n_test: int = 6, width: int = 512, height: int = 512, samples: int = 4,
                   scale: float = 1.0, progress: Optional[Progress] = None) -> Path:
    """Render a synthetic tree into a nerf_synthetic photo set.

    Layout (written under a temporary name, renamed when complete)::

        out_dir/transforms_train.json   camera_angle_x, w, h, frames ./train/r_<k>
        out_dir/train/r_<k>.png         RGBA 8-bit, sRGB colour, straight alpha
        out_dir/transforms_test.json    held-out cameras (absent when n_test == 0)
        out_dir/test/r_<k>.png
        out_dir/tree.json               generator parameters, primitive counts, bounding box

    Parameters
    ----------
    out_dir : folder to create; an existing empty folder or earlier synthetic set
        (holding ``tree.json``) is replaced
    style, seed, scale : see ``make_tree``
    n_train : int >= 1, training views; n_test : int >= 0, held-out views
    width, height : image size, pixels
    samples : samples per pixel side (see ``render_views``)
    progress : optional ``progress(done, total)`` called after each view

    Returns
    -------
    Path of ``out_dir``.

    Raises
    ------
    InputError for bad parameters, or when ``out_dir`` exists and is something else.
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        if not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / "tree.json").is_file()):
            raise InputError(f"{out_dir}: exists and is not a synthetic photo set; not replacing it")
    n_side = _check_int(samples, "samples", 1)
    if n_side > _MAX_SAMPLES:
        raise InputError(f"samples must be at most {_MAX_SAMPLES} per side, got {n_side}")
    tree = make_tree(style, seed, scale)
    train, test = ring_cameras(tree, n_train=n_train, n_test=n_test, width=width, height=height)
    start = time.perf_counter()
    scene = _Scene(tree, shadows=True)
    total = len(train) + len(test)
    done = 0
    with atomic_dir(out_dir) as tmp:
        for split, cams in (("train", train), ("test", test)):
            if not cams:
                continue
            frames = []
            for cam in cams:
                write_image(tmp / split / f"{cam.name}.png", scene.render(cam, n_side))
                frames.append({"file_path": f"./{split}/{cam.name}",
                               "transform_matrix": cam.world_from_cam.tolist()})
                done += 1
                if progress is not None:
                    progress(done, total)
            write_json(tmp / f"transforms_{split}.json",
                       {"camera_angle_x": FOV_X_RAD, "w": width, "h": height, "frames": frames})
        info = {"generator": "treecore.synthetic", "version": 1, **tree.info(),
                "style_params": dataclasses.asdict(STYLES[style]),
                "n_train": len(train), "n_test": len(test), "width": width, "height": height,
                "samples_per_pixel": n_side ** 2, "camera_angle_x": FOV_X_RAD,
                "camera_distance": float(np.linalg.norm(train[0].centre - tree.centre)),
                "sun_direction": SUN_DIR.tolist(),
                "units": "world units; the tree is 2 * scale tall, +Z up, centred on the origin"}
        write_json(tmp / "tree.json", info)
    log.info("wrote synthetic photo set %s: %d train + %d test views of %dx%d in %.2f s", out_dir,
             len(train), len(test), width, height, time.perf_counter() - start)
    return out_dir


# --------------------------------------------------------------------------- checks
def _check_int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise InputError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _check_positive(value, name: str) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise InputError(f"{name} must be a positive finite number, got {value}")
    return value
