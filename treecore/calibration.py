"""Camera calibration of a plain folder of photos by structure from motion (paper §4).

The paper calibrated its 20-30 photos by hand with markers (REALVIZ ImageModeler) and says
"any standard algorithm can be applied for this step". We use COLMAP through pycolmap:

1. SIFT features on images downscaled to ``max_image_size`` (keypoints are returned in
   full-resolution pixels, so the intrinsics stay those of the photos);
2. matching of an explicit pair list: every pair up to ``exhaustive_up_to`` photos, beyond
   that a sequential window in name order (capture order) with quadratic jumps and, as a
   photo ring around a tree closes on itself, wrap-around pairs;
3. incremental mapping; the model with the most registered photos is kept.

The scene is then normalised (:func:`normalise_scene`): world +Z is "up", the tree sits
near the origin and spans about ``target_size`` units. The output is a nerfstudio
``transforms.json`` (camera-to-world, OpenGL axes, ``file_path`` relative to the output
folder) that :func:`treecore.photoset.load_transforms` reads back as it is.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from .camera import Camera, shown_axes
from .errors import CalibrationError, InputError
from .imageio import IMAGE_EXTENSIONS, image_orientation, image_size, read_image, write_image
from .jsonio import write_json
from .params import CalibrateParams
from .paths import remove_stale_work, replace_dir, work_dir
from .photoset import (check_photo_pixels, is_photo_name, is_trimap_name, list_photos, load_colmap,
                       stem)
from .progress import Progress

log = logging.getLogger(__name__)

__all__ = ["calibrate_folder", "match_pairs", "normalise_scene"]

_MIN_KEYPOINTS = 64
"""A photo with fewer SIFT keypoints than this is reported as featureless."""

_COLMAP_CANNOT_READ = (".webp",)
"""Photo extensions pycolmap 4.2 does not decode (``Bitmap.read`` gives None): staged as PNG."""


# --------------------------------------------------------------------------- public API
def calibrate_folder(photos_dir: str | os.PathLike, out_dir: str | os.PathLike,
                     params: CalibrateParams | None = None,
                     progress: Progress | None = None) -> dict:
    """Compute the cameras of a folder of photos and write ``out_dir/transforms.json``.

    Parameters
    ----------
    photos_dir : folder holding the photos (its direct children with an image extension,
        user trimaps ``<name>.trimap.png`` excepted)
    out_dir : output folder (created); may be ``photos_dir`` itself. It receives
        ``transforms.json`` (nerfstudio: per-frame ``file_path`` relative to ``out_dir``,
        so ``load_transforms(out_dir / "transforms.json")`` finds the photos,
        ``transform_matrix`` camera-to-world in OpenGL axes, shared intrinsics at the top
        level and per-frame ones where cameras differ), ``sparse/0`` (the COLMAP model,
        before normalisation) and ``manifest.json`` (params, figures, timings).
        Each is replaced atomically and ``transforms.json`` last, after the old one and the
        old manifest are removed: wherever one calibration into ``out_dir`` stops, the files
        there come from one run (``_publish``). The work goes in a hidden locked folder there
        (``treecore.paths.work_dir``), and one that a killed calibration left is deleted;
        nothing else in ``out_dir`` is touched.
    params : :class:`treecore.params.CalibrateParams` (defaults when None)
    progress : optional ``progress(done, total)``; ``total`` is 3 x the number of photos
        (feature extraction, matching and registration each advance it by one per photo).

    Returns
    -------
    report : dict with ``registered`` (int), ``total`` (int), ``unregistered`` (names),
        ``mean_reprojection_px`` (float), ``num_points`` (int), ``pairs`` (int),
        ``matching`` ("exhaustive" | "sequential"), ``seconds`` (dict: extract, match,
        map, normalise, total) and ``transforms`` (the file written, relative to ``out_dir``).

    Raises
    ------
    InputError
        fewer photos than ``min_registered`` (3), an unreadable photo, or all photos identical copies.
    CalibrationError
        photos without features, or fewer than ``max(min_registered,
        min_registered_fraction * total)`` photos registered; the message names the
        photos that did not register.

    Examples
    --------
    >>> report = calibrate_folder("photos", "calib")            # doctest: +SKIP
    >>> ps = load_transforms("calib/transforms.json")  # file_path: ../photos/<name>  # doctest: +SKIP
    """
    import pycolmap

    params = params or CalibrateParams()
    progress = progress or (lambda done, total: None)
    photos_dir, out_dir = Path(photos_dir), Path(out_dir)
    names = [p.name for p in _check_photos(photos_dir, params.min_registered)]
    start = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_work(out_dir / "calibrate")  # what a killed calibration left
    with work_dir(out_dir / "calibrate") as work:
        rec, pairs, kind, seconds = _reconstruct(pycolmap, photos_dir, names, work, params, progress)
        t = time.perf_counter()
        registered, unregistered = _registered(rec, names, photos_dir, params)
        model_dir = work / "model"
        model_dir.mkdir()
        rec.write(str(model_dir))
        meta = _normalised_transforms(rec, model_dir, photos_dir, out_dir, params, unregistered)
        seconds["normalise"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - start
        mean_err = float(rec.compute_mean_reprojection_error())
        report = {"registered": len(registered), "total": len(names), "unregistered": unregistered,
                  "mean_reprojection_px": round(mean_err, 4),
                  "num_points": int(rec.num_points3D()), "pairs": len(pairs), "matching": kind,
                  "seconds": {k: round(v, 3) for k, v in seconds.items()},
                  "transforms": "transforms.json"}
        _publish(out_dir, model_dir, {"stage": "calibrate", "params": params.model_dump(),
                                      "pycolmap": pycolmap.__version__, **report}, meta)
        progress(3 * len(names), 3 * len(names))
        log.info("calibrated %s: %d/%d photos registered, mean reprojection error %.3f px, "
                 "%d points, %.1f s -> %s", photos_dir, len(registered), len(names), mean_err,
                 report["num_points"], seconds["total"],
                 out_dir / "transforms.json")
        return report


def _publish(out_dir: Path, model_dir: Path, manifest: dict, transforms: dict) -> None:
    """Put a calibration's three outputs in ``out_dir`` so that, whenever the process stops,
    the files there all come from one run (with one calibration at a time into ``out_dir``):
    the old ``transforms.json`` and ``manifest.json`` are removed first, then ``sparse/0``
    is replaced, the manifest written, and ``transforms.json`` (its presence means "done")
    written last."""
    for name in ("transforms.json", "manifest.json"):
        (out_dir / name).unlink(missing_ok=True)
    (out_dir / "sparse").mkdir(exist_ok=True)
    replace_dir(model_dir, out_dir / "sparse" / "0")
    write_json(out_dir / "manifest.json", manifest)
    write_json(out_dir / "transforms.json", transforms)


def _reconstruct(pycolmap, photos_dir: Path, names: list[str], work: Path,
                 params: CalibrateParams, progress: Progress):
    """COLMAP's feature extraction, matching and incremental mapping in ``work``.

    ``progress(done, 3 * len(names))`` advances by one per photo in each of the three.
    Returns (the best pycolmap.Reconstruction, the pairs matched, "exhaustive" |
    "sequential", seconds of extract, match and map)."""
    n = len(names)
    seconds: dict[str, float] = {}
    with _quiet_colmap(params.colmap_log_level):
        if params.seed is not None:
            pycolmap.set_random_seed(params.seed)
        database = work / "database.db"
        t = time.perf_counter()
        staged = _stage(photos_dir, names, work / "images")
        _extract(pycolmap, database, photos_dir, staged, names, params,
                 lambda k: progress(k, 3 * n))
        seconds["extract"] = time.perf_counter() - t

        t = time.perf_counter()
        pairs, kind = match_pairs(names, params)
        _match(pycolmap, database, work, [(staged.of[a], staged.of[b]) for a, b in pairs],
               params, lambda k: progress(n + k, 3 * n), n)
        seconds["match"] = time.perf_counter() - t

        t = time.perf_counter()
        rec = _map(pycolmap, database, photos_dir, staged.folder, work / "sparse", params, n,
                   lambda k: progress(2 * n + k, 3 * n))
        for image in rec.images.values():  # the model names the photos, not their stand-ins
            image.name = staged.photo[image.name]
        seconds["map"] = time.perf_counter() - t
    return rec, pairs, kind, seconds


@dataclass(frozen=True)
class _Staged:
    """The photos of ``photos_dir`` as COLMAP is given them: ``folder`` holds a stand-in for
    each, named ``0000.jpg``, ``0001.png``, ... (``of``: photo name -> stand-in name;
    ``photo``: back), made a batch at a time (``write``). COLMAP's pair list splits a line
    at spaces and skips one starting with '#', so photos named "Photo 1.jpg" or "#3.jpg"
    were never matched; and pycolmap decodes no WebP."""
    photos_dir: Path
    folder: Path
    of: dict[str, str]
    photo: dict[str, str]

    def write(self, names: list[str]) -> list[str]:
        """The stand-ins of the photos ``names``, made now, by name: a link to each photo
        COLMAP reads, a PNG of the stored pixels of each it cannot (``_COLMAP_CANNOT_READ``;
        2 s for 12 MP, so in threads: decoding and encoding release the GIL)."""
        def make(name: str) -> None:
            source, target = self.photos_dir / name, self.folder / self.of[name]
            if Path(name).suffix.lower() in _COLMAP_CANNOT_READ:
                write_image(target, read_image(source, uint8=True))
            else:
                _stand_in(source, target)

        with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
            list(pool.map(make, names))
        return [self.of[name] for name in names]


def _stage(photos_dir: Path, names: list[str], folder: Path) -> _Staged:
    """The stand-ins' folder (made, empty) and names for the photos ``names``."""
    folder.mkdir()
    suffixes = [Path(name).suffix.lower() for name in names]
    of = {name: f"{k:04d}{'.png' if suffix in _COLMAP_CANNOT_READ else suffix}"
          for k, (name, suffix) in enumerate(zip(names, suffixes))}
    return _Staged(photos_dir, folder, of, {v: k for k, v in of.items()})


def _stand_in(source: Path, target: Path) -> None:
    """``target`` as ``source``: a symbolic link, else a hard link, else a copy (a file
    system without links: exFAT, some network shares)."""
    try:
        os.symlink(os.path.realpath(source), target)
    except OSError:
        try:
            os.link(source, target)
        except OSError:
            shutil.copyfile(source, target)


def _registered(rec, names: list[str], photos_dir: Path,
                params: CalibrateParams) -> tuple[list[str], list[str]]:
    """(registered, unregistered) photo names of ``rec``; CalibrationError naming the photos
    left out when fewer than ``max(min_registered, min_registered_fraction * n)`` registered."""
    n = len(names)
    registered = sorted(rec.images[i].name for i in rec.reg_image_ids())
    registered_set = set(registered)
    unregistered = [name for name in names if name not in registered_set]
    needed = max(params.min_registered, int(np.ceil(params.min_registered_fraction * n)))
    if len(registered) < needed:
        raise CalibrationError(
            f"{photos_dir}: only {len(registered)} of {n} photos registered (at least "
            f"{needed} needed); not registered: {_names(unregistered)}. The photos need more "
            "overlap and texture (a tree against the sky is matched on its trunk and branches).")
    if unregistered:
        log.warning("%s: %d of %d photos did not register: %s", photos_dir,
                    len(unregistered), n, _names(unregistered))
    return registered, unregistered


def _normalised_transforms(rec, model_dir: Path, photos_dir: Path, out_dir: Path,
                           params: CalibrateParams, unregistered: list[str]) -> dict:
    """The content of ``out_dir/transforms.json``: the cameras of the model written in
    ``model_dir``, moved by ``normalise_scene`` (up, centre, size from the cameras, the
    points seen in 3 or more photos, or all points when fewer than 8 are, and the photos'
    orientation tags), with file paths relative to ``out_dir``."""
    photoset = load_colmap(model_dir, photos_dir)
    views = sorted(photoset.views, key=lambda v: v.image_path.name)
    points = np.array([p.xyz for p in rec.points3D.values()
                       if p.track.length() >= 3], dtype=np.float64).reshape(-1, 3)
    if len(points) < 8:
        points = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    cameras = [v.camera for v in views]
    world_from_colmap = normalise_scene(cameras, points, target_size=params.target_size,
                                        orientations=[image_orientation(v.image_path) for v in views])
    cameras = [_transformed(c, world_from_colmap) for c in cameras]
    file_paths = [_path_from(out_dir, v.image_path) for v in views]
    return _transforms_json(cameras, file_paths, world_from_colmap, unregistered)


def _path_from(folder: Path, image: Path) -> str:
    """``image`` as a frame's file_path in ``folder/transforms.json``: relative to ``folder``
    (both with symlinks resolved, as the OS follows '..'), absolute when no relative path
    exists (another drive)."""
    target = os.path.realpath(image)
    try:
        return Path(os.path.relpath(target, os.path.realpath(folder))).as_posix()
    except ValueError:
        return Path(target).as_posix()


def match_pairs(names: list[str], params: CalibrateParams) -> tuple[list[tuple[str, str]], str]:
    """The image pairs to match.

    All pairs up to ``params.exhaustive_up_to`` photos. Beyond, photos are taken in name
    (capture) order: each is paired with the next ``sequential_overlap`` photos and with the
    photos 2**k further on beyond that window (COLMAP's quadratic overlap, which bridges gaps
    in the capture); when ``sequential_loop`` is set the window wraps around, so that a ring
    of photos around the tree closes on itself.

    Returns
    -------
    pairs : list of (name_a, name_b), each unordered pair once, sorted by the first photo
    kind : "exhaustive" or "sequential"
    """
    n = len(names)
    if n <= params.exhaustive_up_to:
        return list(combinations(names, 2)), "exhaustive"
    window = min(params.sequential_overlap, n - 1)
    jumps = []
    jump = 1
    while jump < n:
        if jump > window:
            jumps.append(jump)
        jump *= 2
    seen: set[tuple[int, int]] = set()
    for i in range(n):
        for step in range(1, window + 1):
            j = i + step
            if j >= n and not params.sequential_loop:
                continue
            seen.add((min(i, j % n), max(i, j % n)))
        for step in jumps:
            if i + step < n:
                seen.add((i, i + step))
    return [(names[a], names[b]) for a, b in sorted(seen) if a != b], "sequential"


def normalise_scene(cameras: list[Camera], points_in_world: np.ndarray, *,
                    target_size: float = 2.0, orientations: Optional[list[int]] = None) -> np.ndarray:
    """The similarity that puts the scene upright, centred and about ``target_size`` across.

    Up: the normal of the best-fit plane of the camera centres (a ring of photos around a
    tree), signed to agree with the photos' mean up vector as they are shown (photos are
    mostly taken upright; ``orientations``: their EXIF orientations, so that a portrait
    photo stored sideways counts by its shown up, ``camera.display_axes``). When the centres
    do not span a plane (too few cameras, a line of cameras) or the normal disagrees with
    the up vectors by more than 45 degrees, the mean up vector is used instead. Up becomes
    world +Z; the first camera is turned to the -Y side of the points' median (looking
    along +Y, as Blender's front view).

    Centre and size: from the sparse points, robustly: points farther from the cameras'
    common focus than 0.9 x the median camera distance are background and dropped (when
    enough remain); the centre is the middle of the 5-95 % percentile box of the rest and
    its largest side becomes ``target_size``.

    Parameters
    ----------
    cameras : registered cameras (``world_from_cam`` camera-to-world, OpenGL axes)
    points_in_world : np.ndarray [shape=(n, 3), dtype=float64] sparse points, SfM world units
    target_size : size of the normalised scene, world units

    Returns
    -------
    new_from_world : np.ndarray [shape=(4, 4), dtype=float64] similarity ``s R (x - c)``
    """
    centres = np.array([c.centre for c in cameras])
    ups = shown_axes(cameras, orientations)[1]
    fwds = np.array([c.forward for c in cameras])
    mean_up = ups.sum(axis=0)
    mean_up = mean_up / max(np.linalg.norm(mean_up), 1e-12)
    up = mean_up
    if len(centres) >= 4:
        dev = centres - centres.mean(axis=0)
        _, sv, vt = np.linalg.svd(dev, full_matrices=False)
        normal = vt[2]
        planar = sv[1] > 1e-9 and sv[2] < 0.5 * sv[1]
        if planar:
            normal = normal if normal @ mean_up >= 0 else -normal
            if normal @ mean_up > np.cos(np.radians(45)):
                up = normal
    # rotation taking 'up' to +Z, then the first camera to the -Y side
    rot = _rotation_between(up, np.array([0.0, 0.0, 1.0]))
    focus = _focus_point(centres, fwds)
    pts = np.asarray(points_in_world, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        raise CalibrationError("the model has no finite 3D points to centre the scene on")
    if focus is None:
        focus = np.median(pts, axis=0)
    cam_dist = np.median(np.linalg.norm(centres - focus, axis=1))
    near = pts[np.linalg.norm(pts - focus, axis=1) < 0.9 * cam_dist]
    if len(near) >= max(20, 0.05 * len(pts)):
        pts = near
    # heading from a first centre estimate, then the box in the final axes
    first = rot @ (centres[0] - np.median(pts, axis=0))
    turn = -np.pi / 2 - np.arctan2(first[1], first[0])  # camera 0 to azimuth -90 deg
    cz, sz = np.cos(turn), np.sin(turn)
    rot = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]]) @ rot
    pts_rot = pts @ rot.T
    lo, hi = np.percentile(pts_rot, 5, axis=0), np.percentile(pts_rot, 95, axis=0)
    centre_rot = 0.5 * (lo + hi)
    size = float(np.max(hi - lo))
    if not np.isfinite(size) or size <= 1e-12:
        size = float(cam_dist) if cam_dist > 0 else 1.0
    scale = target_size / size
    out = np.eye(4)
    out[:3, :3] = scale * rot
    out[:3, 3] = -scale * centre_rot
    return out


# --------------------------------------------------------------------------- steps
def _not_photos_by_name(photos_dir: Path) -> str:
    """"; passed over, by their extension: a.heic, b.gif (photos end in ...)" for the files
    in ``photos_dir`` that are not photos by name (JSON and text files aside), and "; passed
    over, links to nothing: c.jpg" for its photo names that are broken links; else ""."""
    others = sorted(p.name for p in photos_dir.iterdir()
                    if p.is_file() and not p.name.startswith(".")
                    and not is_photo_name(p) and p.suffix.lower() not in (".json", ".txt", ".md", ".tsv"))
    broken = sorted(p.name for p in photos_dir.iterdir()
                    if is_photo_name(p) and p.is_symlink() and not p.exists())
    text = ""
    if others:
        text += (f"; passed over, by their extension: {', '.join(others[:6])}"
                 f"{' ...' if len(others) > 6 else ''} (photos end in one of {', '.join(IMAGE_EXTENSIONS)})")
    if broken:
        text += (f"; passed over, links to nothing: {', '.join(broken[:6])}"
                 f"{' ...' if len(broken) > 6 else ''}")
    return text


def _subfolder_with_photos(photos_dir: Path) -> Optional[tuple[str, int]]:
    """(name, photo count) of the first subfolder of ``photos_dir`` (by name) that holds
    photos, else None: a photo set is one flat folder. A folder treecore wrote (a bundle,
    mattes, a calibration: a ``manifest.json`` in it) is not counted."""
    try:
        for sub in sorted(p for p in photos_dir.iterdir() if p.is_dir() and not p.name.startswith(".")
                          and not (p / "manifest.json").is_file()):
            count = len(list_photos(sub))
            if count:
                return sub.name, count
    except OSError:  # only a hint
        pass
    return None


def _check_photos(photos_dir: Path, min_photos: int = 2) -> list[Path]:
    """The photos of ``photos_dir``, checked: at least ``min_photos`` of them (the fewest
    that may register, ``min_registered``: fewer could only fail after the feature
    extraction, under another name), each decoding whole, not all one photo."""
    if not photos_dir.is_dir():
        raise InputError(f"{photos_dir}: no such photo folder")
    photos = [p for p in list_photos(photos_dir) if not is_trimap_name(p.name)]
    passed_over = _not_photos_by_name(photos_dir)
    min_photos = max(2, min_photos)
    if len(photos) < min_photos:
        found = f"only {_names([p.name for p in photos])}" if photos else "no photos"
        below = _subfolder_with_photos(photos_dir) if not photos else None
        raise InputError(f"{photos_dir}: {found}; calibration needs at least {min_photos} photos of the "
                         f"tree from different viewpoints (20-30 around it){passed_over}"
                         + (f"; its subfolder {below[0]} holds {below[1]} photo(s): give that folder"
                            if below else ""))
    same = _same_stems(photos)
    if same:
        raise InputError(f"{photos_dir}: photos share a name but for their extension: {same}; "
                         "a photo's frame and outputs are named without it: rename or remove "
                         "one of each")
    if passed_over:
        # the folder an argument, not in the text: the CLI names the user's for a job's link
        log.warning("%s: calibrating %d photos%s", photos_dir, len(photos), passed_over)
    below = _subfolder_with_photos(photos_dir)
    if below:
        log.warning("%s: calibrating the %d photos in it; its subfolder %s holds %d more, not "
                    "used (a photo set is one flat folder)", photos_dir, len(photos), *below)
    for p in photos:  # from the headers, before _unreadable decodes every photo
        check_photo_pixels(p)
    unreadable = _unreadable(photos)
    if unreadable:
        raise InputError(f"{photos_dir}: {len(unreadable)} of {len(photos)} photos cannot be read: "
                         + "; ".join(unreadable[:8]) + (" ..." if len(unreadable) > 8 else "")
                         + "; replace or remove them")
    digests: dict[str, list[str]] = {}
    for p in photos:
        digests.setdefault(_digest(p), []).append(p.name)
    copies = [group for group in digests.values() if len(group) > 1]
    if len(digests) == 1:
        raise InputError(f"{photos_dir}: all {len(photos)} photos are identical copies of "
                         f"{photos[0].name}; calibration needs views from different positions")
    for group in copies:
        log.warning("%s: photos %s are identical copies; at most one of them can register",
                    photos_dir, ", ".join(group))
    return photos


def _same_stems(photos: list[Path]) -> str:
    """"a.jpg and a.png; b.JPG and b.tif" for the photos whose names differ only in their
    extension (``photoset.stem``), the first five groups; "" when there are none."""
    by_stem: dict[str, list[str]] = {}
    for p in photos:
        by_stem.setdefault(stem(p.name), []).append(p.name)
    groups = [" and ".join(group) for group in by_stem.values() if len(group) > 1]
    return "; ".join(groups[:5]) + (" ..." if len(groups) > 5 else "")


def _unreadable(photos: list[Path]) -> list[str]:
    """The error of every photo that does not decode whole (missing, not an image, truncated),
    in order. Each is decoded, not only its header read: pycolmap reads the files itself and
    would report a truncated photo only as one with few features."""
    def error(path: Path) -> str | None:
        try:
            read_image(path, uint8=True)
        except InputError as exc:
            return str(exc)
        return None

    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:  # decoding releases the GIL
        return [e for e in pool.map(error, photos) if e]


def _digest(path: Path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _extract(pycolmap, database: Path, photos_dir: Path, staged: _Staged, names: list[str],
             params: CalibrateParams, progress) -> None:
    """SIFT features of the photos ``names`` of ``photos_dir`` (their stand-ins ``staged``)
    into ``database``, a few photos per call to report progress."""
    sizes = {image_size(photos_dir / name) for name in names}
    single = params.single_camera and len(sizes) == 1
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = params.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = params.max_image_size
    extraction.num_threads = params.num_threads
    extraction.sift.max_num_features = params.max_num_features
    working = min(params.max_image_size, max(max(wh) for wh in sizes))
    extraction.sift.first_octave = (params.first_octave if params.first_octave is not None
                                    else (-1 if working < 1000 else 0))
    threads = params.num_threads if params.num_threads > 0 else (os.cpu_count() or 1)
    chunk = max(2 * threads, -(-len(names) // 10))
    mode = pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.AUTO
    done = 0
    for start in range(0, len(names), chunk):
        batch = names[start:start + chunk]
        stand_ins = staged.write(batch)
        try:
            pycolmap.extract_features(database, staged.folder, image_names=stand_ins,
                                      camera_mode=mode, reader_options=reader,
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
        except Exception as exc:  # pycolmap raises RuntimeError/ValueError
            raise CalibrationError(f"{photos_dir}: feature extraction failed on "
                                   f"{_names(batch)} ({exc})") from None
        if single and start == 0:  # later batches join the first batch's camera
            db = pycolmap.Database.open(database)
            try:
                cameras = db.read_all_cameras()
            finally:
                db.close()
            if not cameras:
                raise CalibrationError(f"{photos_dir}: COLMAP read none of the photos "
                                       f"{_names(batch)}")
            reader.existing_camera_id = cameras[0].camera_id
        done += len(batch)
        progress(done)
    db = pycolmap.Database.open(database)
    try:
        counts = {staged.photo[im.name]: db.num_keypoints_for_image(im.image_id)
                  for im in db.read_all_images()}
    finally:
        db.close()
    poor = [name for name in names if counts.get(name, 0) < _MIN_KEYPOINTS]
    log.info("features: %d photos, median %d keypoints (max_image_size %d)", len(names),
             int(np.median([counts.get(name, 0) for name in names])), params.max_image_size)
    if len(names) - len(poor) < max(2, params.min_registered):
        raise CalibrationError(
            f"{photos_dir}: {len(poor)} of {len(names)} photos have almost no image features "
            f"(< {_MIN_KEYPOINTS} SIFT keypoints): {_names(poor)}. Flat, blank, blurred or "
            "overexposed photos cannot be calibrated.")
    if poor:
        log.warning("%s: photos with almost no features (will not register): %s", photos_dir,
                    _names(poor))


def _match(pycolmap, database: Path, work: Path, pairs, params: CalibrateParams, progress,
           n_images: int) -> None:
    """Match and geometrically verify ``pairs``, in blocks to report progress."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = params.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    block = max(256, -(-len(pairs) // 5))  # each call reloads descriptors: few blocks
    for start in range(0, len(pairs), block):
        batch = pairs[start:start + block]
        pair_file = work / "pairs.txt"
        pair_file.write_text("".join(f"{a} {b}\n" for a, b in batch))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_file)
        pairing.block_size = len(batch)
        try:
            pycolmap.match_image_pairs(database, matching_options=matching,
                                       pairing_options=pairing,
                                       verification_options=verification,
                                       device=pycolmap.Device.cpu)
        except Exception as exc:
            raise CalibrationError(f"feature matching failed ({exc})") from None
        progress(round(n_images * min(len(pairs), start + block) / len(pairs)))
    db = pycolmap.Database.open(database)
    try:
        verified = db.num_verified_image_pairs()
    finally:
        db.close()
    log.info("matching: %d pairs, %d geometrically verified", len(pairs), verified)
    if verified == 0:
        raise CalibrationError(f"no pair of photos shares enough matching features ({len(pairs)} "
                               "pairs tried): the photos do not overlap, or show nothing "
                               "recognisable from one to the next")


def _map(pycolmap, database: Path, photos_dir: Path, images: Path, sparse: Path,
         params: CalibrateParams, n_images: int, progress):
    """Incremental mapping of the photos of ``photos_dir`` (the folder ``images`` of their
    stand-ins); the largest model."""
    sparse.mkdir(exist_ok=True)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = params.num_threads
    opts.min_model_size = min(opts.min_model_size, params.min_registered)
    opts.max_num_models = params.max_num_models
    opts.extract_colors = False
    opts.ba_global_frames_ratio = params.ba_global_ratio
    opts.ba_global_points_ratio = params.ba_global_ratio
    opts.ba_global_max_num_iterations = params.ba_global_max_iterations
    opts.mapper.ba_global_ignore_redundant_points3D = params.ba_ignore_redundant_points
    refine_pp = params.refine_principal_point
    opts.ba_refine_principal_point = n_images >= 20 if refine_pp is None else refine_pp
    if params.seed is not None:
        opts.random_seed = params.seed
    count = [0]

    def next_image():
        count[0] += 1
        progress(min(count[0], n_images))

    try:
        models = pycolmap.incremental_mapping(database, images, sparse, opts,
                                              initial_image_pair_callback=next_image,
                                              next_image_callback=next_image)
    except Exception as exc:
        raise CalibrationError(f"{photos_dir}: incremental mapping failed ({exc})") from None
    if not models:
        raise CalibrationError(
            f"{photos_dir}: no initial pair of photos could be reconstructed (all "
            f"{n_images} photos unregistered): the photos need a wider baseline between "
            "viewpoints, more overlap, or more texture")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    log.info("mapping: %d model(s), largest has %d of %d photos", len(models),
             best.num_reg_images(), n_images)
    return best


# --------------------------------------------------------------------------- helpers
def _transformed(camera: Camera, new_from_world: np.ndarray) -> Camera:
    from dataclasses import replace

    m = new_from_world @ camera.world_from_cam
    scale = np.cbrt(np.linalg.det(new_from_world[:3, :3]))
    m[:3, :3] /= scale
    return replace(camera, world_from_cam=m)


def _transforms_json(cameras: list[Camera], file_paths: list[str], new_from_colmap: np.ndarray,
                     unregistered: list[str]) -> dict:
    keys = ("w", "h", "fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")
    per_frame = [c.to_json() for c in cameras]
    shared = {k: per_frame[0][k] for k in keys if all(f[k] == per_frame[0][k] for f in per_frame)}
    model = "OPENCV"
    meta: dict = {"camera_model": model, **shared, "frames": []}
    for cam_json, file_path in zip(per_frame, file_paths):
        frame = {"file_path": file_path.replace(os.sep, "/")}
        frame.update({k: cam_json[k] for k in keys if k not in shared})
        frame["transform_matrix"] = cam_json["transform_matrix"]
        meta["frames"].append(frame)
    meta["treecore"] = {"generator": "treecore.calibration", "up": "+Z",
                        "new_from_colmap_world": new_from_colmap.tolist(),
                        "unregistered": unregistered}
    return meta


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:  # opposite: turn half a circle about any axis normal to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _focus_point(centres: np.ndarray, dirs: np.ndarray) -> np.ndarray | None:
    """Least-squares closest point to all optical axes; None when ill-conditioned or behind."""
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c, d in zip(centres, dirs):
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c
    w = np.linalg.eigvalsh(a)
    if w[0] < 1e-3 * w[-1]:
        return None
    focus = np.linalg.solve(a, b)
    in_front = np.einsum("ij,ij->i", focus - centres, dirs) > 0
    return focus if in_front.mean() > 0.5 else None


def _names(names: list[str], limit: int = 8) -> str:
    if not names:
        return "(none)"
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


@contextmanager
def _quiet_colmap(level: int) -> Iterator[None]:
    """COLMAP's glog lines below ``level`` (0 info, 1 warning, 2 error, 3 fatal) are hidden."""
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old
