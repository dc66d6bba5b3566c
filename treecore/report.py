"""Pictures a user would rather look at than read: written into every bundle's report/.

* ``opacity_slices.png``: two cross slices of the opacity through the tree centre at
  initialisation and after the solve (the paper's Fig. 6);
* ``fit_error.png``: the fit error of every iteration (per level).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .grid import Grid


def dense_opacity(grid: Grid, t: np.ndarray) -> np.ndarray:
    """Opacity 1 - t of every finest cell: float32 (n, n, n) indexed [x, y, z]."""
    n = grid.n
    vol = np.zeros((n, n, n), np.float32)
    c = grid.coords
    vol[c[:, 0], c[:, 1], c[:, 2]] = 1.0 - np.asarray(t, np.float32)
    return vol


def write_report(folder: Path, grid: Grid, t_init: np.ndarray, history: list) -> dict:
    """Write the report images into ``folder``; returns {name: relative path}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    if len(grid):
        before, after = dense_opacity(grid, t_init), dense_opacity(grid, grid.t)
        centre = np.round(np.average(grid.coords, axis=0, weights=1 - grid.t + 1e-9)).astype(int)
        fig, axes = plt.subplots(2, 2, figsize=(7, 7), constrained_layout=True)
        for row, (name, vol) in enumerate([("initialisation", before), ("after the solve", after)]):
            for col, (axis, label) in enumerate([(0, "x"), (1, "y")]):
                sl = np.take(vol, centre[axis], axis=axis).T  # rows: z
                ax = axes[row, col]
                im = ax.imshow(sl, origin="lower", cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
                ax.set_title(f"{name}: slice {label} = {centre[axis]}", fontsize=9)
                ax.set_xticks([])
                ax.set_yticks([])
        fig.colorbar(im, ax=axes, shrink=0.6, label="opacity (black: opaque)")
        fig.savefig(folder / "opacity_slices.png", dpi=90)
        plt.close(fig)
        out["opacity_slices"] = "report/opacity_slices.png"
    rows = [h for h in history if h.get("iteration") != "final"]
    if rows:
        fig, ax = plt.subplots(figsize=(5, 3.2), constrained_layout=True)
        for level in sorted({h["level"] for h in rows}):
            errs = [h["fit_error_before"] for h in rows if h["level"] == level]
            ax.plot(range(len(errs)), errs, marker="o", label=f"level {level}")
        ax.set_xlabel("iteration (error before its update)")
        ax.set_ylabel("mean |alpha render - alpha photo|")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.savefig(folder / "fit_error.png", dpi=90)
        plt.close(fig)
        out["fit_error"] = "report/fit_error.png"
    return out
