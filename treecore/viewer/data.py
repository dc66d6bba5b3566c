"""What the WebGL viewer loads: one JSON header, one binary table per level, the atlas pages.

    header.json        format "treecore-viewer" 1: scene box, cameras (centres), tree centre,
                       orbit defaults, texture size, billboard rule, LOD rule, per level the
                       byte layout of its table and its atlas pages
    level_<k>.bin      little-endian: coords int32 (m, 3) | parent int32 (m,) |
                       rgb_slot int32 (n_views, m) | alpha_slot int32 (n_views, m) | valid uint8 (n_views, m)
    tex/<k>/<file>     the bundle's atlas PNG pages of level k (``treecore.packing`` layout)
    volume.bin         the volume guide's model of the finest cells, when the bundle has the
                       sub-cell hull and density fit (``volume_blob``; header ``volume``)

The viewer recomputes cell centres as ``box_min + (coords + 0.5) * side / 3**level`` in float64,
as ``Grid.centres`` does, so that its back-to-front order and view choice are the CPU
compositor's.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..bundle import bundle_up, load_bundle, orbit_axes, orbit_defaults
from ..errors import InputError
from ..hull import hull_fraction
from ..lod import DEFAULT_TEXEL_PX, Lod, build_lod, bundle_lod
from ..packing.api import atlas_pages, bundle_atlas_pages, textures_key, write_packed
from ..render.guide import GUIDE
from ..render.volume import bundle_volume_model

log = logging.getLogger(__name__)

FORMAT = "treecore-viewer"
VERSION = 1
CONTENT_TYPES = {".json": "application/json", ".bin": "application/octet-stream",
                 ".png": "image/png", ".html": "text/html; charset=utf-8",
                 ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}
STATIC_DIR = Path(__file__).with_name("static")
STATIC_FILES = ("index.html", "viewer.js")


def _pages(info: dict, size: int) -> list[dict]:
    """Width and height of every atlas page of one ``write_packed`` layout entry."""
    out = []
    left = int(info.get("slots", 0))
    cols, per_page = int(info["columns"]), int(info["per_page"])
    for fname in info.get("files", []):
        chunk = min(left, per_page)
        rows = max(1, math.ceil(chunk / cols))
        out.append({"file": fname, "width": cols * size, "height": rows * size})
        left -= chunk
    return out


@dataclass
class ViewerData:
    """The viewer's files for one bundle: ``header`` and ``file(name)``."""

    bundle_dir: Path
    header: dict
    blobs: dict = field(default_factory=dict)     # name -> bytes
    files: dict = field(default_factory=dict)     # name -> Path
    tmp_dir: Optional[Path] = None

    def file(self, name: str) -> tuple[Union[bytes, Path], str]:
        """(bytes or path, content type) of ``name``; InputError for a name it does not serve."""
        ctype = CONTENT_TYPES.get(Path(name).suffix, "application/octet-stream")
        if name == "header.json":
            return json.dumps(self.header).encode(), ctype
        if name in self.blobs:
            return self.blobs[name], ctype
        if name in self.files:
            return self.files[name], ctype
        raise InputError(f"no viewer file {name!r}")

    def close(self) -> None:
        if self.tmp_dir is not None:
            shutil.rmtree(self.tmp_dir, ignore_errors=True)
            self.tmp_dir = None


def viewer_data(bundle_dir: Union[str, Path], *, lod: Union[bool, Lod] = True) -> ViewerData:
    """Build the viewer's files for a bundle folder.

    Parameters
    ----------
    bundle_dir : a bundle with billboard textures (``manifest["textures"]``)
    lod : True: the bundle's LOD levels (``manifest["lod"]``, else built in memory and their
        atlases written to a temporary folder, removed by ``ViewerData.close``); False: the
        finest level only; or a ``treecore.lod.Lod`` to use

    Raises
    ------
    InputError when the folder is not a bundle or has no textures.
    """
    bundle = load_bundle(bundle_dir)
    entry = bundle.manifest.get("textures")
    if not isinstance(entry, dict):
        raise InputError(f"{bundle.path}: the bundle has no billboard textures; the viewer needs them")
    if lod is True:
        lod_obj = bundle_lod(bundle)
    elif lod is False:
        lod_obj = build_lod(bundle.grid, _packed(bundle), bundle.cameras, coarse_levels=0)
    else:
        lod_obj = lod
    lod_entry = bundle.manifest.get("lod") if isinstance(bundle.manifest.get("lod"), dict) else None
    data = ViewerData(Path(bundle.path), {})
    size = int(entry["texture_size"])
    levels = []
    for k, lv in enumerate(lod_obj.levels):
        if k == 0 or (lod_entry is not None and lod is True):  # the bundle's own atlas pages
            tex_entry = entry if k == 0 else lod_entry["levels"][k]["textures"]
            pages = bundle_atlas_pages(bundle.path, tex_entry, textures_key(k))
        else:             # else written to a temporary folder
            if data.tmp_dir is None:
                data.tmp_dir = Path(tempfile.mkdtemp(prefix="treecore-viewer-"))
            folder = data.tmp_dir / f"level_{lv.level}"
            tex_entry = write_packed(lv.packed, folder)
            pages = atlas_pages(folder, tex_entry)
        levels.append(_level_entry(lv, pages, tex_entry, size, data))
    orbit = orbit_defaults(bundle)
    grid = bundle.grid
    data.header = {
        "format": FORMAT, "version": VERSION,
        "box_min": [float(v) for v in grid.box_min], "side": float(grid.side),
        "centre": [float(v) for v in bundle.centre], "up": bundle_up(bundle).tolist(),
        "orbit_axes": orbit_axes(bundle_up(bundle)).tolist(),
        "tree_centre": [float(v) for v in lod_obj.tree_centre],
        "default_azimuth_deg": orbit.azimuth_deg, "default_elevation_deg": orbit.elevation_deg,
        "default_distance": orbit.distance, "default_fov_deg": orbit.fov_x_deg,
        "default_fov_y_deg": orbit.fov_y_deg,
        "texture_size": size, "billboard": str(entry.get("billboard", "cell")),
        "texel_px": float(getattr(lod_obj, "texel_px", DEFAULT_TEXEL_PX)),
        "n_views": len(bundle.cameras),
        "views": [{"name": c.name, "eye": [float(v) for v in c.centre], "width": c.width,
                   "height": c.height, "fx": c.fx, "fy": c.fy} for c in bundle.cameras],
        "levels": levels,
        "volume": _volume(bundle, data),
    }
    log.info("viewer data for %s: %s", bundle.path, ", ".join(f"level {lv['level']}: {lv['cells']} cells"
                                                               for lv in levels))
    return data


def _level_entry(lv, files: dict[str, list[Path]], tex_entry: dict, size: int, data: ViewerData) -> dict:
    """The header's entry of one LOD level ``lv``: its table blob (coords, parent, rgb_slot,
    alpha_slot, valid; added to ``data.blobs``) and its atlas pages ``files`` (``atlas_pages``)
    as ``tex_entry`` lists them (their URLs added to ``data.files``)."""
    pk = lv.packed
    parts = [np.ascontiguousarray(lv.coords, "<i4"), np.ascontiguousarray(lv.parent, "<i4"),
             np.ascontiguousarray(pk.rgb_slot, "<i4"), np.ascontiguousarray(pk.alpha_slot, "<i4"),
             np.ascontiguousarray(pk.valid, np.uint8)]
    name = f"level_{lv.level}.bin"
    data.blobs[name], offsets = _concat(parts)
    atlases = {}
    for kind in ("rgb", "alpha"):
        pages = _pages(tex_entry[kind], size)
        for pg, path in zip(pages, files[kind]):
            url = f"tex/{lv.level}/{pg['file']}"
            data.files[url] = path
            pg["url"] = url
        atlases[kind] = {"columns": int(tex_entry[kind]["columns"]),
                         "per_page": int(tex_entry[kind]["per_page"]), "pages": pages}
    return {"level": lv.level, "cells": len(lv), "cell_size": lv.cell_size, "table": name,
            "offsets": {"coords": offsets[0], "parent": offsets[1], "rgb_slot": offsets[2],
                        "alpha_slot": offsets[3], "valid": offsets[4]},
            "bytes": len(data.blobs[name]), "atlas": atlases,
            "working_scale": [None if np.isnan(v) else float(v) for v in pk.working_scale]}


def volume_blob(coords: np.ndarray, t: np.ndarray, colour: np.ndarray, hull: np.ndarray,
                subcell: np.ndarray) -> tuple[bytes, dict]:
    """The volume guide's model of m cells as the viewer reads it, and each part's byte offset.

    Little-endian, one row per cell: coords int32 (m, 4) (x, y, z, 0; finest-cell indices) |
    cell float32 (m, 8) (t, phi the hull fraction, r, g, b, 0, 0, 0) | hull uint32 (m, 16) (the
    uint64 words of ``treecore.hull`` as low, high halves: sub-cell bit b is bit b & 31 of word
    b >> 5) | density float32 (m, 64) (``treecore.opacity.subcell``'s factors).
    """
    m = len(t)
    cell = np.zeros((m, 8), "<f4")
    cell[:, 0] = t
    cell[:, 1] = hull_fraction(hull)
    cell[:, 2:5] = colour
    parts = [np.concatenate([np.asarray(coords, "<i4"), np.zeros((m, 1), "<i4")], axis=1), cell,
             np.ascontiguousarray(hull, "<u8").view("<u4"), np.ascontiguousarray(subcell, "<f4")]
    blob, offsets = _concat(parts)
    return blob, dict(zip(("coords", "cell", "hull", "density"), offsets))


def _concat(parts: list[np.ndarray]) -> tuple[bytes, list[int]]:
    """The arrays' bytes one after another (C order), and the byte offset of each."""
    offsets = np.cumsum([0] + [p.nbytes for p in parts[:-1]]).tolist()
    return b"".join(np.ascontiguousarray(p).tobytes() for p in parts), offsets


def _volume(bundle, data: ViewerData) -> Optional[dict]:
    """The header's ``volume`` entry (its blob added to ``data``), or None where the CPU
    renders keep the billboards alone too (no sub-cell hull and density fit, no cells)."""
    model = bundle_volume_model(bundle)
    grid = bundle.grid
    if model["hull"] is None or model["subcell"] is None or len(grid) == 0:
        return None
    blob, offsets = volume_blob(grid.coords, grid.t, bundle.colour, model["hull"], model["subcell"])
    data.blobs["volume.bin"] = blob
    return {"file": "volume.bin", "bytes": len(blob), "offsets": offsets, "cells": len(grid),
            "level": int(grid.level), "cells_per_axis": int(3 ** grid.level),
            "weighted": bool(model["weighted"]), "t_floor": float(model["t_floor"]),
            "guide": float(GUIDE)}


def _packed(bundle):
    from ..render.billboards import bundle_packed
    return bundle_packed(bundle)


def static_file(name: str) -> Path:
    """One of the viewer's static files (``STATIC_FILES``); InputError for any other name."""
    if name not in STATIC_FILES:
        raise InputError(f"no viewer static file {name!r}")
    return STATIC_DIR / name


def index_html(static_base: str, data_base: str, *, title: str = "treecore viewer") -> bytes:
    """The viewer page with its static and data URL prefixes filled in (each ends with '/')."""
    text = (STATIC_DIR / "index.html").read_text()
    for key, value in (("__STATIC__", static_base), ("__DATA__", data_base), ("__TITLE__", title)):
        text = text.replace(key, _attr(value))
    return text.encode()


def _attr(value: str) -> str:
    return (value.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")
            .replace(">", "&gt;"))
