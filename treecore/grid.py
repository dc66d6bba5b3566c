"""The recursive grid (paper §3, §7): a cube split 3x3x3 per level, non-empty cells only.

Cells live in flat arrays: integer coordinates at the grid's level and a transparency each.
Since every non-empty cell is subdivided down to the finest level (§7), a grid is fully
described by its finest cells; coarser levels are derived (occupancy pyramid) when a kernel
needs them for empty-space skipping. Grid units: the cube is [0, n)^3 with n = 3**level.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import InputError


@dataclass
class Grid:
    """Non-empty cells of one level of the recursive grid.

    Attributes
    ----------
    box_min : np.ndarray [shape=(3,), dtype=float64], world units: the cube's lowest corner
    side : float, world units: the cube's edge length
    level : int, 3**level cells per axis
    coords : np.ndarray [shape=(m, 3), dtype=int32], cell (i, j, k) along (x, y, z)
    t : np.ndarray [shape=(m,), dtype=float32, range (0, 1]]: transparency; 1 is empty
    """

    box_min: np.ndarray
    side: float
    level: int
    coords: np.ndarray
    t: np.ndarray

    @property
    def n(self) -> int:
        return 3 ** self.level

    @property
    def cell_size(self) -> float:
        """Edge of one cell, world units."""
        return self.side / self.n

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def root(cls, box_min, side: float) -> "Grid":
        return cls(np.asarray(box_min, dtype=np.float64), float(side), 0,
                   np.zeros((1, 3), np.int32), np.full(1, 0.5, np.float32))

    # ------------------------------------------------------------------ frames
    def to_grid_units(self, points_in_world: np.ndarray) -> np.ndarray:
        """World points -> grid units (float64, shape (n, 3))."""
        return (np.asarray(points_in_world, np.float64) - self.box_min) / self.cell_size

    def centres(self) -> np.ndarray:
        """Cell centres, world units, float64 (m, 3)."""
        return self.box_min + (self.coords + 0.5) * self.cell_size

    def corners(self) -> np.ndarray:
        """Lowest corner of every cell, world units, float64 (m, 3)."""
        return self.box_min + self.coords * self.cell_size

    # ------------------------------------------------------------------ structure
    def compact(self) -> "Grid":
        """Drop empty cells (t >= 1)."""
        keep = self.t < 1.0
        return Grid(self.box_min, self.side, self.level, np.ascontiguousarray(self.coords[keep]),
                    np.ascontiguousarray(self.t[keep]))

    def subdivide(self) -> "Grid":
        """Split every non-empty cell into 27 children that start from their parent.

        A child is crossed over a third of its parent's path, so it keeps a third of the
        parent's extinction: t_child = t_parent ** (1/3) (Eq. 10-12).
        """
        g = self.compact()
        offs = np.stack(np.meshgrid(range(3), range(3), range(3), indexing="ij"), -1).reshape(27, 3)
        coords = (g.coords[:, None, :] * 3 + offs[None]).reshape(-1, 3).astype(np.int32)
        t = np.repeat(np.power(g.t.astype(np.float64), 1.0 / 3.0), 27).astype(np.float32)
        return Grid(self.box_min, self.side, self.level + 1, coords, t)

    def flat_index(self) -> np.ndarray:
        """int32 (n**3,): the cell id of every finest cell (x fastest), -1 where empty."""
        n = self.n
        index = np.full(n ** 3, -1, np.int32)
        c = self.coords.astype(np.int64)
        index[(c[:, 2] * n + c[:, 1]) * n + c[:, 0]] = np.arange(len(c), dtype=np.int32)
        return index

    def occupancy(self) -> tuple[np.ndarray, np.ndarray]:
        """Occupancy pyramid of levels 0..level-1 for empty-space skipping.

        Returns
        -------
        occ : np.ndarray [dtype=uint8], the levels concatenated, each (3**k)^3, x fastest
        occ_off : np.ndarray [shape=(level + 1,), dtype=int64], offset of level k in occ
        """
        c = self.coords[self.t < 1.0].astype(np.int64)
        sizes = [27 ** k for k in range(self.level)]
        occ_off = np.zeros(self.level + 1, np.int64)
        occ_off[1:] = np.cumsum(sizes)
        occ = np.zeros(int(occ_off[-1]) if self.level else 0, np.uint8)
        for k in range(self.level):
            nk = 3 ** k
            ck = c // (3 ** (self.level - k))
            occ[occ_off[k] + (ck[:, 2] * nk + ck[:, 1]) * nk + ck[:, 0]] = 1
        return occ, occ_off

    # ------------------------------------------------------------------ files
    def save(self, path: Path) -> None:
        np.savez_compressed(path, box_min=self.box_min, side=self.side, level=self.level,
                            coords=self.coords, t=self.t)

    @classmethod
    def load(cls, path: Path) -> "Grid":
        with np.load(path) as f:
            return cls(f["box_min"], float(f["side"]), int(f["level"]),
                       f["coords"].astype(np.int32), f["t"].astype(np.float32))


def hull_box(cameras: list[Camera], masks: list[np.ndarray], *, resolution: int = 96,
             padding: float = 0.04) -> tuple[np.ndarray, float]:
    """Scene cube from the visual hull of the foreground masks.

    The search region is a cube around the point nearest to every optical axis, as large
    as the views' fields of view allow; a voxel is kept when every view that sees it sees
    foreground there. Returns the cube (box_min, side) around the kept voxels, padded.

    Parameters
    ----------
    masks : per camera, bool (h, w) at any resolution: True where alpha > 0 (dilated)
    """
    centres = np.array([c.centre for c in cameras])
    dirs = np.array([c.forward for c in cameras])
    target = _nearest_point_to_lines(centres, dirs)
    dist = np.linalg.norm(centres - target, axis=1)
    half_fov = np.array([np.arctan(0.5 * max(c.width / c.fx, c.height / c.fy)) for c in cameras])
    radius = float(min(np.median(dist * np.tan(half_fov)) * 1.5, 0.98 * dist.min()))
    if not np.isfinite(radius) or radius <= 0:
        raise InputError("cannot find the scene box: the cameras do not look at a common region "
                         "(give box_min/box_max)")
    lin = (np.arange(resolution) + 0.5) / resolution * 2 - 1
    pts = target + radius * np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(pts), bool)
    seen = np.zeros(len(pts), np.int32)
    for cam, mask in zip(cameras, masks):
        px, depth = cam.project(pts)
        sx, sy = mask.shape[1] / cam.width, mask.shape[0] / cam.height
        u = np.floor(px[:, 0] * sx).astype(np.int64)
        v = np.floor(px[:, 1] * sy).astype(np.int64)
        inside = (depth > 0) & (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
        fg = np.zeros(len(pts), bool)
        fg[inside] = mask[v[inside], u[inside]]
        keep &= ~inside | fg
        seen += inside
    keep &= seen >= max(2, (len(cameras) + 1) // 2)  # in frame for at least half the views
    if not keep.any():
        raise InputError("the visual hull of the alpha masks is empty: the views disagree on "
                         "where the tree is (check cameras and alpha)")
    voxel = 2 * radius / resolution
    lo = pts[keep].min(0) - voxel
    hi = pts[keep].max(0) + voxel
    side = float((hi - lo).max() * (1 + 2 * padding))
    mid = 0.5 * (lo + hi)
    return mid - side / 2, side


def _nearest_point_to_lines(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Least-squares point closest to the lines points + s dirs (dirs unit)."""
    eye = np.eye(3)
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for p, d in zip(points, dirs):
        proj = eye - np.outer(d, d)
        a += proj
        b += proj @ p
    if np.linalg.cond(a) > 1e8:  # parallel axes: fall back to the centroid in front of them
        return points.mean(0) + dirs.mean(0) * np.linalg.norm(points - points.mean(0), axis=1).mean()
    return np.linalg.solve(a, b)
