"""Beyond the paper: the billboards' coverage guided by the volume at views between the photos.

At a new view each of the two input views blended places a leaf's edge where that view saw
it, and parallax inside the cell moves the two apart. The volume render of the same cells
(Eq. 1/2 with the sub-cell hull and density) is one model for every view: cell-sized, but
consistent in 3D. The two err in different places, so their mean errs less than either:

    alpha = (1 - s) alpha_billboards + s alpha_volume,   s = guide * midway(camera)

with midway = 2 (1 - w), w the larger of the two closest input views' weights for the tree
(the compositor's unstructured-lumigraph weights, directions from the tree centre): 0 at an
input view, where the photo comes back and nothing is traced, 1 midway between two views.
The colour stays the billboards' (straight) where they have any coverage, else the volume's.

The volume is traced only through the pixels the billboards cover and their 8 neighbours:
on the synthetic tree the rest adds 5e-7 of alpha per pixel, and the volume's part of a
512 px render takes 0.09 s against 0.22 s for every pixel. Measured on the held-out views of five synthetic trees
(README, "Billboards against issue 3's bars"), guide 0.3 / 0.5 / 0.7 against the billboards
alone: +0.29..+0.66 / +0.31..+0.85 / +0.17..+0.80 dB, and the alpha MAE lower on every tree
at each. 0.5 (an even share midway) is best or within 0.1 dB of it on all five. The guide
needs the sub-cell density fit: without it (``reconstruct.subcell_iterations`` 0, or a model
with no sub-cell hull) the volume render is the worse model, and guiding the billboards
with it cost 0.07 dB and 0.0022 of alpha MAE on the synthetic tree, so such grids keep the
billboards alone. The WebGL viewer traces the same volume in a fragment shader
(``treecore/viewer/static/viewer.js``, its ``GUIDE_FS``; held-out views within 0.01 dB of these
renders); the glTF export has no volume and draws the billboards alone (guide 0).
"""
from __future__ import annotations

from typing import Optional, Sequence

import cv2
import numpy as np

from ..camera import Camera
from ..errors import InputError
from ..params import RenderParams
from . import _kernels
from .volume import bundle_volume_model, render_volume

GUIDE = RenderParams().guide
"""Share of the volume render's coverage midway between two input views (module docstring;
the default of ``RenderParams.guide``)."""

COVERED = 1e-4
"""A billboard render's alpha above this counts as coverage that has a colour of its own."""


def check_guide(guide) -> float:
    """``guide`` as a float in [0, 1], else InputError."""
    try:
        value = float(guide)
    except (TypeError, ValueError):
        raise InputError(f"guide must be a number in [0, 1], got {guide!r}") from None
    if not 0.0 <= value <= 1.0:  # also refuses NaN
        raise InputError(f"guide must be a number in [0, 1], got {guide!r}")
    return value


def midway(input_cameras: Sequence[Camera], tree_centre: np.ndarray, camera: Camera) -> float:
    """How far ``camera`` is from the input views, in [0, 1]: 2 (1 - w), w the larger weight
    of the two input views closest in direction from ``tree_centre`` (3,) world units.
    0 at an input view's direction (or with one input view), 1 midway between two."""
    if len(input_cameras) < 2:
        return 0.0
    centre = np.ascontiguousarray(np.reshape(tree_centre, (1, 3)), np.float64)
    eyes = np.ascontiguousarray([c.centre for c in input_cameras], np.float64)
    view_of = np.empty((1, 2), np.int32)
    weight = np.empty((1, 2), np.float32)
    _kernels._choose_views(centre, eyes, centre[0], np.ascontiguousarray(camera.centre, np.float64),
                           False, np.ones((len(eyes), 1), np.uint8), view_of, weight)
    return float(np.clip(2.0 * (1.0 - weight[0].max()), 0.0, 1.0))


def traced_pixels(billboards: np.ndarray) -> np.ndarray:
    """(h, w) bool: the pixels a billboard render (h, w, 4) covers, and their 8 neighbours."""
    covered = (billboards[:, :, 3] > 0).astype(np.uint8)
    return cv2.dilate(covered, np.ones((3, 3), np.uint8)) > 0


def blend_coverage(billboards: np.ndarray, volume: np.ndarray, share: float) -> np.ndarray:
    """(h, w, 4) float32 straight RGBA: alpha (1 - share) a_billboards + share a_volume, the
    colour the billboards' where their alpha > COVERED, else the volume's (both inputs
    straight RGBA (h, w, 4) in [0, 1], share in [0, 1])."""
    billboards = np.ascontiguousarray(billboards, np.float32)
    volume = np.ascontiguousarray(volume, np.float32)
    if volume.shape != billboards.shape or billboards.ndim != 3 or billboards.shape[2] != 4:
        raise InputError(f"blend_coverage: renders of shapes {billboards.shape} and {volume.shape}, "
                         "expected two (h, w, 4)")
    out = np.empty_like(billboards)
    _kernels._blend_coverage(billboards, volume, np.float32(1.0 - share), np.float32(share),
                             np.float32(COVERED), out)
    return out


def guided(billboards: np.ndarray, camera: Camera, input_cameras: Sequence[Camera], grid,
           colour: np.ndarray, *, weighted: bool, t_floor: float = 1e-3,
           hull: Optional[np.ndarray] = None, subcell: Optional[np.ndarray] = None,
           guide: float = GUIDE) -> np.ndarray:
    """A billboard render (h, w, 4) straight RGBA from ``camera`` with its coverage guided by
    the volume render of ``grid`` (module docstring): ``colour``, ``weighted``, ``t_floor``,
    ``hull`` and ``subcell`` as in ``render_volume``; ``input_cameras`` the views the textures
    came from. Returns the same array where guide * midway is 0 (at an input view) and
    without ``subcell``: a volume without the density fit errs more than the billboards and
    would take them back (module docstring)."""
    guide = check_guide(guide)
    if guide == 0.0 or len(grid) == 0 or subcell is None:
        return billboards
    share = guide * midway(input_cameras, grid.centres().mean(axis=0), camera)
    if share == 0.0:
        return billboards
    volume = render_volume(grid, colour, camera, weighted=weighted, t_floor=t_floor, hull=hull,
                           subcell=subcell, pixels=traced_pixels(billboards))
    return blend_coverage(billboards, volume, share)


def guide_bundle_render(bundle, camera: Camera, billboards: np.ndarray, guide: float = GUIDE) -> np.ndarray:
    """``guided`` for a billboard render of a loaded ``treecore.bundle.Bundle``, with the
    volume model its manifest records."""
    return guided(billboards, camera, bundle.cameras, bundle.grid, bundle.colour, guide=guide,
                  **bundle_volume_model(bundle))
