"""Renders of a bundle for a camera: the entry point of the CLI and the service."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..bundle import Bundle, load_bundle, orbit_camera
from ..camera import Camera
from ..errors import InputError
from .guide import GUIDE, check_guide, guide_bundle_render
from .volume import bundle_volume_model, render_volume

MODES = ("billboards", "volume")


def render_bundle(bundle: Bundle, camera: Camera, *, mode: str = "billboards",
                  lod: bool = False, guide: float = GUIDE) -> np.ndarray:
    """Render ``bundle`` from ``camera``: float32 (h, w, 4) straight-alpha RGBA.

    mode 'billboards' needs the bundle's textures; 'volume' composites the cells (Eq. 1/2).
    ``lod``: billboards switch to coarser levels where their texels fall below a pixel
    (``treecore.lod``; the bundle must carry ``lod/``). ``guide``: in [0, 1], the share of
    the volume's coverage in the billboards' midway between two input views
    (``treecore.render.guide``; 0: the billboards alone, as the glTF export draws them).
    """
    if mode not in MODES:
        raise InputError(f"unknown render mode {mode!r}; one of {', '.join(MODES)}")
    guide = check_guide(guide)
    if mode == "volume":
        return render_volume(bundle.grid, bundle.colour, camera, **bundle_volume_model(bundle))
    if "textures" not in bundle.manifest:
        raise InputError(f"{bundle.path}: the bundle has no billboard textures; use --mode volume")
    if lod and "lod" not in bundle.manifest:
        raise InputError(f"{bundle.path}: the bundle has no levels of detail (lod/); render without --lod")
    if lod:
        from ..lod import render_lod

        return guide_bundle_render(bundle, camera, render_lod(bundle, camera), guide)
    from .billboards import render_bundle_billboards  # the billboard compositor

    return guide_bundle_render(bundle, camera, render_bundle_billboards(bundle, camera), guide)


def render_preview(bundle_dir: str | Path, *, azimuth_deg: Optional[float] = None,
                   elevation_deg: Optional[float] = None,
                   distance: Optional[float] = None, width: int = 512, height: int = 512,
                   mode: Optional[str] = None, guide: float = GUIDE) -> np.ndarray:
    """Render a bundle from an orbit camera (see ``bundle.orbit_camera``): (h, w, 4) float32.

    Azimuth, elevation and distance left None take ``bundle.orbit_defaults``: the side the
    photos were taken from.

    Billboards use the levels of detail when the bundle has them (distant previews draw
    coarse cells where fine ones would be below a pixel); ``guide`` as in ``render_bundle``."""
    bundle = load_bundle(bundle_dir)
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise InputError(f"preview size {width}x{height} must be within 16..4096")
    camera = orbit_camera(bundle, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg,
                          distance=distance, width=width, height=height)
    if mode is None:
        mode = "billboards" if "textures" in bundle.manifest else "volume"
    return render_bundle(bundle, camera, mode=mode, lod="lod" in bundle.manifest, guide=guide)


def over_background(rgba: np.ndarray, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Straight-alpha RGBA (h, w, 4) composited over a flat colour: (h, w, 3) float32."""
    a = rgba[:, :, 3:4]
    return (rgba[:, :, :3] * a + np.asarray(background, np.float32) * (1 - a)).astype(np.float32)
