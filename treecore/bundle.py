"""The bundle: the packed tree asset (README "Bundle format").

    bundle/
      manifest.json   format name and version, units, scene box, grid, cells, views, textures
                      with their packing table, per-stage timings, fit errors and skip counts
      cells.npz       coords (m,3) int32, centres (m,3) float32, opacity (m,) float32,
                      colour (m,3) float32, size () float32 (cell edge, scene units),
                      optional hull (m,8) uint64 (sub-cell visual hull, ``treecore.hull``),
                      optional subcell (m,64) float32 (its density factors,
                      ``treecore.opacity.subcell``)
      textures/       packed atlases (when billboard textures were generated)
      preview.png     a preview render

Readers check ``format`` and ``version`` and refuse what they do not know.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .camera import Camera, shown_axes
from .errors import DAMAGED_NPZ, InputError
from .grid import Grid
from .hull import check_hull, check_subcell
from .jsonio import read_json
from .params import BILLBOARD_RULES, MAX_LEVEL, box_problem
from .paths import is_file

FORMAT = "treecore-bundle"
VERSION = 2
READS = (1, 2)
"""Versions this treecore reads: 1 kept the packing table in ``textures/packing.npz``, 2 in
the manifest."""


@dataclass
class Bundle:
    """A loaded bundle. ``grid.t = 1 - opacity``; ``colour`` (m, 3) float32 mean cell colour."""

    path: Path
    manifest: dict
    grid: Grid
    colour: np.ndarray
    cameras: list[Camera] = field(default_factory=list)
    hull: Optional[np.ndarray] = None
    """(m, hull.WORDS) uint64 sub-cell hull bits, or None for bundles without them."""
    subcell: Optional[np.ndarray] = None
    """(m, hull.UNITS**3) float32 sub-cell density factors (``treecore.opacity.subcell``), or None."""

    @property
    def centre(self) -> np.ndarray:
        return self.grid.box_min + self.grid.side / 2


def write_cells(folder: Path, grid: Grid, colour: np.ndarray, hull: Optional[np.ndarray] = None,
                subcell: Optional[np.ndarray] = None) -> Path:
    """Write cells.npz for ``grid`` (non-empty cells) into ``folder``; ``hull`` the cells'
    sub-cell hull bits (m, hull.WORDS) uint64, ``subcell`` their density factors
    (m, hull.UNITS**3) float32, each or None. InputError naming the file, which is not
    written, for a scene box ``params.box_problem`` refuses or a non-finite value."""
    path = Path(folder) / "cells.npz"
    problem = box_problem(grid.box_min, grid.side)
    if problem:
        raise InputError(f"{path}: not written: scene_box {problem}")
    extra = {} if hull is None else {"hull": check_hull(hull, len(grid), str(path))}
    if subcell is not None:
        extra["subcell"] = check_subcell(subcell, len(grid), str(path))
    arrays = dict(centres=grid.centres().astype(np.float32), opacity=(1.0 - grid.t).astype(np.float32),
                  colour=np.asarray(colour, np.float32), size=np.float32(grid.cell_size))
    bad = [name for name, a in arrays.items() if not np.isfinite(a).all()]
    if bad:
        raise InputError(f"{path}: not written: the cells' {' and '.join(bad)} hold non-finite values")
    np.savez_compressed(path, coords=grid.coords.astype(np.int32), **arrays, **extra)
    return path


UP_SNAP_DEG = 15.0
"""An estimated up within this angle of a world axis is taken as that axis."""


def estimate_up(cameras: list[Camera], orientations: Optional[list[int]] = None) -> np.ndarray:
    """The scene's up direction, shape (3,) float64 unit vector.

    Photographers hold cameras level, so every photo's right is horizontal as it is shown,
    whatever the pitch: up is the direction normal to all those right axes (the smallest
    singular vector of their stack), signed by the photos' mean up and snapped to a world
    axis within ``UP_SNAP_DEG``. A photo's right and up are its camera's, turned by its EXIF
    ``orientations`` entry (1-8, default 1: a portrait photo stored sideways is turned back;
    ``camera.display_axes``). When the right axes do not span a plane (cameras all facing
    one way), the mean up, made normal to them, is used instead. +Z when there are no
    cameras or their up axes disagree (half of them upside down). nerf_synthetic sets give
    +Z; our calibration puts the normal of the cameras' ring (or else their mean up) on +Z,
    so its up is near +Z but not always on it (kermit: 18.5 degrees off, past the snap); a
    COLMAP model is usually -Y (its first camera's OpenCV frame)."""
    z = np.array([0.0, 0.0, 1.0])
    if not cameras:
        return z
    rights, ups = shown_axes(cameras, orientations)
    mean_up = ups.mean(axis=0)
    if np.linalg.norm(mean_up) < 0.5:
        return z
    _, sv, vt = np.linalg.svd(rights, full_matrices=True)
    if len(sv) >= 2 and sv[1] > 0.1 * sv[0]:
        up = vt[2]
    else:  # one heading: up is only known to be normal to it
        r = rights[0] / np.linalg.norm(rights[0])
        up = mean_up - (mean_up @ r) * r
    up = up / np.linalg.norm(up)
    if up @ mean_up < 0:
        up = -up
    k = int(np.argmax(np.abs(up)))
    axis = np.zeros(3)
    axis[k] = np.sign(up[k])
    return axis if up @ axis >= np.cos(np.radians(UP_SNAP_DEG)) else up


def orbit_axes(up) -> np.ndarray:
    """(3, 3) float64 rows (e1, e2, up): a right-handed frame with ``up`` last; e1 is the world
    axis least aligned with up, made orthogonal to it. For +Z up it is the identity. Azimuth
    turns from e1 towards e2; glTF's frame is (e1, up, -e2)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    seed = np.eye(3)[int(np.argmin(np.abs(up)))]
    if abs(up[2]) > 0.9:  # keep x as the first axis for (near) +-Z up
        seed = np.array([1.0, 0.0, 0.0])
    e1 = seed - (seed @ up) * up
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def base_manifest(grid: Grid, cameras: list[Camera], *, units: str = "scene units of the input cameras",
                  orientations: Optional[list[int]] = None) -> dict:
    """The manifest's fields that the grid and cameras fix; ``orientations``: the photos'
    EXIF orientations (``estimate_up``)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "units": units,
        "up": [float(v) for v in estimate_up(cameras, orientations)],
        "scene_box": {"min": grid.box_min.tolist(), "side": grid.side},
        "grid": {"subdivision": 3, "level": grid.level, "cells_per_axis": grid.n,
                 "cell_size": grid.cell_size},
        "cell_count": len(grid),
        "views": [c.to_json() for c in cameras],
    }


def is_bundle(path: str | Path) -> bool:
    """True when ``path`` is a folder with a treecore bundle manifest (of any version)."""
    try:
        manifest = read_json(Path(path) / "manifest.json")
    except InputError:
        return False
    return isinstance(manifest, dict) and manifest.get("format") == FORMAT


def load_bundle(path: str | Path) -> Bundle:
    """Read a bundle folder; InputError names the file and what is missing, unknown or
    malformed (every array is checked for shape, range and finite values)."""
    path = Path(path)
    mpath = path / "manifest.json"
    if not is_file(mpath, "bundle path"):
        raise InputError(f"{path}: not a bundle (no manifest.json)")
    manifest = read_json(mpath)
    if not isinstance(manifest, dict):
        raise InputError(f"{mpath}: a manifest is a JSON object, got {type(manifest).__name__}")
    if manifest.get("format") != FORMAT or manifest.get("version") not in READS:
        raise InputError(f"{mpath}: format {manifest.get('format')!r} version "
                         f"{manifest.get('version')!r}; this treecore reads {FORMAT} "
                         f"{' and '.join(map(str, READS))}")
    coords, opacity, colour, size, hull, subcell = _read_cells(path / "cells.npz")
    try:
        grid = _grid(manifest, coords, opacity, size, mpath)
        cameras = []
        for k, view in enumerate(manifest.get("views", [])):
            try:
                cameras.append(Camera.from_json(view))
            except InputError as exc:  # the camera's own checks: say where
                raise InputError(f"{mpath}: view {k}: {exc}") from None
        _check_billboard_rules(manifest, mpath)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{mpath}: malformed manifest ({type(exc).__name__}: {exc})") from None
    bundle = Bundle(path, manifest, grid, colour, cameras, hull, subcell)
    bundle_up(bundle)
    return bundle


def _read_cells(cpath: Path):
    """coords (m, 3) int32, opacity (m,) float32 in [0, 1], colour (m, 3) float32, and the
    optional cell edge (a float), hull bits (m, hull.WORDS) uint64 and density factors
    (m, hull.UNITS**3) float32 (None when absent) of cells.npz."""
    try:
        with np.load(cpath, allow_pickle=False) as f:
            arrays = [f[k] for k in ("coords", "opacity", "colour")]
            size = f["size"] if "size" in f.files else None
            hull = f["hull"] if "hull" in f.files else None
            subcell = f["subcell"] if "subcell" in f.files else None
    except DAMAGED_NPZ as exc:
        raise InputError(f"{cpath}: unreadable cell arrays ({type(exc).__name__}: {exc})") from None
    if not all(isinstance(a, np.ndarray) and a.dtype.kind in "iuf" and a.ndim >= 1 for a in arrays):
        raise InputError(f"{cpath}: coords, opacity and colour must be numeric arrays")
    coords, opacity, colour = arrays
    m = len(coords)
    if coords.shape != (m, 3) or opacity.shape != (m,) or colour.shape != (m, 3):
        raise InputError(f"{cpath}: shapes coords {coords.shape}, opacity {opacity.shape}, colour "
                         f"{colour.shape}; expected (m, 3), (m,), (m, 3)")
    if not (np.isfinite(opacity).all() and np.isfinite(colour).all()) \
            or (m and not (opacity.min() >= 0 and opacity.max() <= 1)):
        raise InputError(f"{cpath}: opacity must lie in [0, 1] and colours be finite")
    if size is not None:
        if size.shape != () or size.dtype.kind not in "iuf" or not np.isfinite(size):
            raise InputError(f"{cpath}: size must be one finite number (the cell edge), got "
                             f"{size.dtype} {size.shape}")
        size = float(size)
    if hull is not None:
        hull = check_hull(hull, m, str(cpath))
    if subcell is not None:
        subcell = check_subcell(subcell, m, str(cpath))
    return (coords.astype(np.int32), opacity.astype(np.float32), colour.astype(np.float32), size,
            hull, subcell)


def _grid(manifest: dict, coords: np.ndarray, opacity: np.ndarray, size: Optional[float],
          mpath: Path) -> Grid:
    """The bundle's grid; InputError naming the manifest when its scene box fails
    ``params.box_problem``, or disagrees with its grid entry or with cells.npz's
    cell edge ``size`` (None: not given)."""
    box = manifest["scene_box"]
    problem = box_problem(box["min"], box["side"])
    if problem:
        raise InputError(f"{mpath}: scene_box {problem}")
    box_min, side = np.asarray(box["min"], np.float64), float(box["side"])
    level = manifest["grid"]["level"]
    if not isinstance(level, int) or not 1 <= level <= MAX_LEVEL:
        raise InputError(f"{mpath}: grid level {level!r} is not an integer in 1..{MAX_LEVEL}")
    if len(coords) and (coords.min() < 0 or coords.max() >= 3 ** level):
        raise InputError(f"{mpath}: cell coords lie outside the level-{level} grid")
    _check_unique_cells(coords, 3 ** level, mpath.with_name("cells.npz"))
    cell = side / 3 ** level
    given = {"grid.cell_size": manifest["grid"].get("cell_size"), "the cell size of cells.npz": size}
    for what, value in given.items():
        if value is not None and not abs(float(value) - cell) <= 1e-5 * cell:
            raise InputError(f"{mpath}: scene_box side {side:g} at grid level {level} makes cells "
                             f"of {cell:g}, but {what} is {value!r}")
    if manifest["grid"].get("cells_per_axis", 3 ** level) != 3 ** level:
        raise InputError(f"{mpath}: grid.cells_per_axis {manifest['grid']['cells_per_axis']!r} is "
                         f"not 3 ** level ({3 ** level})")
    return Grid(box_min, side, level, coords, (1.0 - opacity).astype(np.float32))


def _check_unique_cells(coords: np.ndarray, n: int, cpath: Path) -> None:
    """InputError naming ``cpath`` when two rows of ``coords`` [shape=(m, 3), int, each in
    [0, n)] are one cell: every reader takes a cell for one row (m log m, a sort)."""
    keys = (coords[:, 0].astype(np.int64) * n + coords[:, 1]) * n + coords[:, 2]
    order = np.argsort(keys, kind="stable")
    same = np.flatnonzero(keys[order[1:]] == keys[order[:-1]])
    if len(same):
        i, j = sorted(int(k) for k in order[same[0]:same[0] + 2])
        raise InputError(f"{cpath}: cells {i} and {j} both have coords {coords[i].tolist()}; "
                         f"{len(same)} row(s) repeat a cell, and a cell is listed once")


def _check_billboard_rules(manifest: dict, mpath: Path) -> None:
    """InputError naming the manifest when its textures, or a level of detail's, name a
    billboard rule that is not one of ``BILLBOARD_RULES``."""
    lod = manifest.get("lod")
    levels = lod.get("levels") if isinstance(lod, dict) else None
    entries = {"textures": manifest.get("textures")}
    for k, level in enumerate(levels if isinstance(levels, list) else []):
        entries[f"lod.levels[{k}].textures"] = level.get("textures") if isinstance(level, dict) else None
    for where, entry in entries.items():
        rule = entry.get("billboard", "cell") if isinstance(entry, dict) else "cell"
        if rule not in BILLBOARD_RULES:
            raise InputError(f"{mpath}: {where}.billboard {rule!r} is not a billboard rule; one of "
                             f"{', '.join(BILLBOARD_RULES)}")


DEFAULT_AZIMUTH_DEG = 30.0
DEFAULT_ELEVATION_DEG = 15.0
COVERED_DEG = 30.0
"""The default orbit direction counts as photographed when an input view looks from within
this many degrees of it (seen from the tree centre)."""


@dataclass(frozen=True)
class OrbitDefaults:
    """Where ``orbit_camera`` puts its camera when not told: degrees and scene units."""

    azimuth_deg: float
    elevation_deg: float
    distance: float
    fov_x_deg: float
    """The photos' median horizontal field of view."""
    fov_y_deg: float
    """Their median vertical one."""

    def focal(self, width: int, height: int) -> float:
        """Focal length (pixels) of a ``width x height`` view that sees at least the photos'
        horizontal and vertical fields of view, so that a square preview of portrait photos
        keeps the tree's top and foot."""
        return min(0.5 * width / np.tan(np.radians(self.fov_x_deg) / 2),
                   0.5 * height / np.tan(np.radians(self.fov_y_deg) / 2))


def orbit_defaults(bundle: Bundle) -> OrbitDefaults:
    """The default orbit of a bundle, facing the side its photos were taken from.

    Azimuth 30 and elevation 15 degrees when some input view looks from within
    ``COVERED_DEG`` of that direction (a capture all around the tree); else the input views'
    mean azimuth and median elevation, so that a capture from one side (a tree against a
    wall) is not previewed from the side no photo saw. Distance: the input views' median
    distance from the centre; fields of view: their median horizontal and vertical ones.
    """
    cams = bundle.cameras
    if not cams:
        return OrbitDefaults(DEFAULT_AZIMUTH_DEG, DEFAULT_ELEVATION_DEG, 2.5 * bundle.grid.side, 40.0, 40.0)
    offsets = np.array([c.centre for c in cams], np.float64) - bundle.centre
    distances = np.linalg.norm(offsets, axis=1)
    fov_x = float(np.median([2 * np.arctan(0.5 * c.width / c.fx) for c in cams]))
    fov_y = float(np.median([2 * np.arctan(0.5 * c.height / c.fy) for c in cams]))
    az, el = DEFAULT_AZIMUTH_DEG, DEFAULT_ELEVATION_DEG
    axes = orbit_axes(bundle_up(bundle))
    seen = offsets[distances > 0] / distances[distances > 0, None] @ axes.T  # in orbit axes
    if len(seen) and float(np.max(seen @ _orbit_direction(az, el))) < np.cos(np.radians(COVERED_DEG)):
        across = seen[:, :2].mean(axis=0)
        if np.linalg.norm(across) > 1e-6:
            az = float(np.degrees(np.arctan2(across[1], across[0])))
        el = float(np.median(np.degrees(np.arcsin(np.clip(seen[:, 2], -1.0, 1.0)))))
    return OrbitDefaults(az, el, float(np.median(distances)), float(np.degrees(fov_x)),
                         float(np.degrees(fov_y)))


def _orbit_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3,) unit vector in orbit axes (e1, e2, up) of an azimuth and elevation in degrees."""
    az, el = np.radians(azimuth_deg), np.radians(np.clip(elevation_deg, -89.0, 89.0))
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def orbit_camera(bundle: Bundle, *, azimuth_deg: Optional[float] = None,
                 elevation_deg: Optional[float] = None, distance: Optional[float] = None,
                 width: int, height: int, fov_deg: Optional[float] = None) -> Camera:
    """A camera on a sphere around the tree centre, looking at it, upright for the
    manifest's ``up`` (azimuth about it from ``orbit_axes(up)[0]``, elevation above the
    horizontal plane). What is None comes from ``orbit_defaults``; ``fov_deg`` is the
    horizontal field of view, by default the widest that shows both of the photos' own.
    """
    from .camera import look_at

    defaults = orbit_defaults(bundle)
    azimuth_deg = defaults.azimuth_deg if azimuth_deg is None else azimuth_deg
    elevation_deg = defaults.elevation_deg if elevation_deg is None else elevation_deg
    distance = defaults.distance if distance is None else distance
    if not (np.isfinite(distance) and distance > 0):
        raise InputError(f"distance must be a positive number, got {distance}")
    fov_x = 2 * np.arctan(0.5 * width / defaults.focal(width, height)) if fov_deg is None \
        else np.radians(fov_deg)
    axes = orbit_axes(bundle_up(bundle))
    eye = bundle.centre + distance * (_orbit_direction(azimuth_deg, elevation_deg) @ axes)
    return look_at("preview", eye, bundle.centre, axes[2], width=width, height=height, fov_x_rad=fov_x)


def bundle_up(bundle: Bundle) -> np.ndarray:
    """The manifest's unit ``up`` (bundles written before it was estimated: +Z)."""
    value = bundle.manifest.get("up", [0.0, 0.0, 1.0])
    try:
        up = np.asarray(value, np.float64)
    except (TypeError, ValueError, OverflowError):
        up = np.zeros(0)
    with np.errstate(over="ignore"):
        norm = float(np.linalg.norm(up)) if up.shape == (3,) and np.isfinite(up).all() else 0.0
    if not (1e-9 < norm < float("inf")):
        raise InputError(f"{bundle.path}: manifest 'up' must be a non-zero 3-vector, got {value!r}")
    return up / norm
