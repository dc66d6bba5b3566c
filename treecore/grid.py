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
