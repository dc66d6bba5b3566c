"""Photo sets: calibrated views and their images (DESIGN "Inputs").

A photo set is one of
1. a folder with ``transforms.json`` (nerfstudio / instant-ngp) or ``transforms_train.json``
   (nerf_synthetic: ``camera_angle_x``, ``file_path`` without extension);
2. a COLMAP model (``cameras.bin/images.bin`` or ``.txt``) beside an image folder;
3. a plain folder of photos (cameras come from calibration, see ``treecore.calibration``).

Frames are matched to image files by name without folder and extension.
"""
from __future__ import annotations

import logging
import math
import mmap
import os
import struct
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath

import numpy as np

from .camera import MAX_IMAGE_SIDE, Camera
from .errors import InputError, one_line
from .imageio import IMAGE_EXTENSIONS, image_orientation, image_size, read_image
from .jsonio import read_json
from .params import MAX_BOX_EXTENT, MAX_PHOTO_PIXELS, MatteParams
from .paths import is_file

log = logging.getLogger(__name__)

TRANSFORMS_NAMES = ("transforms.json", "transforms_train.json")
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "p1", "p2", "camera_angle_x",
                   "camera_angle_y")


@dataclass(frozen=True)
class View:
    """One camera and the image it took (``image_path`` None for a held-out camera)."""

    camera: Camera
    image_path: Path | None


@dataclass(frozen=True)
class PhotoSet:
    """Calibrated views. ``kind`` says where the cameras came from."""

    root: Path
    views: tuple[View, ...]
    kind: str  # "transforms" | "nerf_synthetic" | "colmap" | "photos"

    @property
    def cameras(self) -> list[Camera]:
        return [v.camera for v in self.views]

    def __len__(self) -> int:
        return len(self.views)

    def without(self, names) -> "PhotoSet":
        """The same set without the views whose camera name is in ``names``."""
        names = set(names)
        return replace(self, views=tuple(v for v in self.views if v.camera.name not in names))

    def require_images(self, minimum: int = 2) -> "PhotoSet":
        """Check every view has an image and there are at least ``minimum`` views."""
        missing = [v.camera.name for v in self.views if v.image_path is None]
        if missing:
            raise InputError(f"{self.root}: no image file for frame(s) {', '.join(missing[:5])}")
        if len(self.views) < minimum:
            raise InputError(f"{self.root}: {len(self.views)} view(s); at least {minimum} are needed")
        return self


def is_photo_name(name: str | os.PathLike) -> bool:
    """Whether a file called ``name`` is a photo by its extension (``IMAGE_EXTENSIONS``, any
    case): what a folder without cameras is read for (``list_photos``)."""
    return Path(name).suffix.lower() in IMAGE_EXTENSIONS


def is_trimap_name(name: str | os.PathLike) -> bool:
    """Whether a file called ``name`` is a user's trimap beside a photo (``<photo>.trimap.png``,
    ``MatteParams``' default suffix), which calibration passes over: not a photo of the set."""
    return stem(str(name)).endswith(MatteParams().trimap_suffix)


def stem(file_path: str) -> str:
    """Frame name: ``./train/r_0`` -> ``r_0``, ``images/a.jpg`` -> ``a``."""
    name = Path(str(file_path).replace("\\", "/")).name
    suffix = Path(name).suffix
    return name[: -len(suffix)] if is_photo_name(name) else name


def _frame_name(file_path: str, where: str, what: str = "file_path") -> str:
    """``stem(file_path)``; InputError naming ``where`` and ``what`` the path is when that is
    "", "." or "..": no file's name (the frame's outputs would be hidden or land beside their
    folder)."""
    name = stem(file_path)
    if name in ("", ".", ".."):
        raise InputError(f"{where}: {what} {file_path[:80]!r} is not a usable path: it names no "
                         "image file")
    return name


def _check_position(camera: Camera, where: str) -> Camera:
    """``camera``; InputError naming ``where`` when its centre lies more than
    ``params.MAX_BOX_EXTENT`` scene units from the origin on an axis (finite, but its scene
    box and cells would overflow: a unit or parsing mistake)."""
    if np.abs(camera.centre).max() > MAX_BOX_EXTENT:
        raise InputError(f"{where}: camera {camera.name!r} lies at "
                         f"({', '.join(f'{v:.3g}' for v in camera.centre)}), beyond "
                         f"{MAX_BOX_EXTENT:g} scene units from the origin")
    return camera


def model_image_path(name: str) -> PurePosixPath:
    """A COLMAP model's image name as a safe path relative to its image folder.

    Backslashes count as separators; InputError for names that are empty, absolute (``/x``,
    ``\\x``, ``C:x``) or that climb out with ``..``."""
    path = PurePosixPath(name.replace("\\", "/"))
    if not path.parts or path.is_absolute() or ".." in path.parts or ":" in path.parts[0]:
        raise InputError(f"image name {name[:80]!r} leaves the image folder")
    return path


def find_image(folder: Path, file_path: str) -> Path | None:
    """The image file a frame names: the exact path, or the same name with any image extension."""
    exact = folder / file_path
    if exact.is_file():
        return exact
    base = exact.with_suffix("") if is_photo_name(exact) else exact
    for ext in IMAGE_EXTENSIONS + tuple(e.upper() for e in IMAGE_EXTENSIONS):
        cand = base.with_name(base.name + ext)
        if cand.is_file():
            return cand
    return None


def list_photos(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, sorted by name."""
    return sorted(p for p in Path(folder).iterdir()
                  if p.is_file() and is_photo_name(p) and not p.name.startswith("."))


# --------------------------------------------------------------------------- transforms.json
def load_transforms(path: str | Path, *, image_root: Path | None = None,
                    size: tuple[int, int] | None = None, require_images: bool = True) -> PhotoSet:
    """Read a nerfstudio / instant-ngp / nerf_synthetic transforms file.

    Parameters
    ----------
    path : the JSON file
    image_root : folder the frames' ``file_path`` is relative to (default: the file's folder)
    size : (width, height) for frames whose size is neither given nor readable from an image
    require_images : raise when a frame's image is missing (False for held-out cameras)
    """
    path = Path(path)
    meta = read_json(path)
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise InputError(f"{path}: no 'frames' list")
    if not meta["frames"]:
        raise InputError(f"{path}: its 'frames' list is empty: no camera to read")
    root = image_root or path.parent
    views = []
    for k, frame in enumerate(meta["frames"]):
        views.append(_frame_view(path, root, k, frame, meta, size, require_images))
    names = [v.camera.name for v in views]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"{path}: frames share the image name(s) {', '.join(dup[:5])}")
    kind = "nerf_synthetic" if "fl_x" not in meta and "camera_angle_x" in meta else "transforms"
    return PhotoSet(root=root, views=tuple(views), kind=kind)


def _frame_view(path, root, k, frame, meta, size, require_images) -> View:
    where = f"{path}: frame {k}"
    if not isinstance(frame, dict) or "transform_matrix" not in frame \
            or not isinstance(frame.get("file_path"), str):
        raise InputError(f"{where}: needs a 'file_path' string and a 'transform_matrix'")
    merged = {key: meta[key] for key in _INTRINSIC_KEYS if key in meta}
    merged.update({key: frame[key] for key in _INTRINSIC_KEYS if key in frame})
    name = _frame_name(frame["file_path"], where)
    try:
        image = find_image(root, frame["file_path"])
    except (OSError, ValueError) as exc:  # a name too long
        raise InputError(f"{where}: file_path {frame['file_path'][:80]!r} is not a usable path ({exc})") from None
    if image is None and require_images:
        raise InputError(f"{where}: image {frame['file_path']!r} not found under {root}")
    file_size = image_size(image) if image is not None else None
    try:
        matrix = np.asarray(frame["transform_matrix"], dtype=np.float64)
        if matrix.shape != (4, 4):
            raise InputError(f"{where}: transform_matrix has shape {matrix.shape}, expected 4 rows of 4")
        w, h = _frame_size(merged, file_size, size, where)
        fx, fy, cx, cy = _frame_intrinsics(merged, w, h, where)
        dist = np.array([_number(merged, key, where, 0.0) for key in ("k1", "k2", "p1", "p2")])
    except InputError:
        raise  # already says what is wrong with the frame (InputError is a ValueError too)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{where}: malformed number ({exc})") from None
    if file_size is not None and file_size != (w, h):
        raise InputError(f"{image}: image is {file_size[0]}x{file_size[1]} but {path.name} "
                         f"says {w}x{h}")
    try:
        camera = Camera(name=name, width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy,
                        world_from_cam=matrix, distortion=dist)
    except InputError as exc:  # the camera's own checks (pose, finite values): say where
        raise InputError(f"{where}: {exc}") from None
    return View(camera=_check_position(camera, where), image_path=image)


def _number(merged: dict, key: str, where: str, default: float | None = None) -> float:
    """``merged[key]`` (or ``default``) as a finite float; InputError names the key otherwise."""
    value = merged.get(key, default)
    try:
        number = float(value)
    except (TypeError, ValueError, OverflowError):
        text = repr(value)
        raise InputError(f"{where}: '{key}' is not a number ({text if len(text) <= 40 else text[:37] + '...'})") from None
    if not math.isfinite(number):
        raise InputError(f"{where}: '{key}' is not finite ({value!r})")
    return number


def _frame_size(merged, file_size, size, where) -> tuple[int, int]:
    if "w" in merged and "h" in merged:
        w, h = (_number(merged, key, where) for key in ("w", "h"))
        if not (1 <= w <= MAX_IMAGE_SIDE and 1 <= h <= MAX_IMAGE_SIDE):
            raise InputError(f"{where}: image size {merged['w']!r}x{merged['h']!r} is not within "
                             f"1..{MAX_IMAGE_SIDE}")
        return int(round(w)), int(round(h))
    if file_size is not None:
        return file_size
    if size is not None:
        return int(size[0]), int(size[1])
    raise InputError(f"{where}: no image and no 'w'/'h' to tell its size (give --size)")


def _frame_intrinsics(merged, w, h, where) -> tuple[float, float, float, float]:
    if "fl_x" in merged:
        fx = _number(merged, "fl_x", where)
        fy = _number(merged, "fl_y", where, fx)
    elif "camera_angle_x" in merged:
        fx = 0.5 * w / math.tan(0.5 * _field_of_view(merged, "camera_angle_x", where))
        fy = (0.5 * h / math.tan(0.5 * _field_of_view(merged, "camera_angle_y", where))
              if "camera_angle_y" in merged else fx)
    else:
        raise InputError(f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
    cx = _number(merged, "cx", where, w / 2)
    cy = _number(merged, "cy", where, h / 2)
    return fx, fy, cx, cy


def _field_of_view(merged: dict, key: str, where: str) -> float:
    """A field-of-view angle in radians, strictly between 0 and pi."""
    angle = _number(merged, key, where)
    if not 0.0 < angle < math.pi:
        raise InputError(f"{where}: '{key}' {angle!r} is not an angle in (0, pi) radians")
    return angle


# --------------------------------------------------------------------------- COLMAP
_COLMAP_MODELS = {
    # model name -> function(params) -> (fx, fy, cx, cy, k1, k2, p1, p2)
    "SIMPLE_PINHOLE": lambda p: (p[0], p[0], p[1], p[2], 0, 0, 0, 0),
    "PINHOLE": lambda p: (p[0], p[1], p[2], p[3], 0, 0, 0, 0),
    "SIMPLE_RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], 0, 0, 0),
    "RADIAL": lambda p: (p[0], p[0], p[1], p[2], p[3], p[4], 0, 0),
    "OPENCV": lambda p: tuple(p[:8]),
}


def find_colmap_model(folder: Path) -> Path | None:
    """A folder holding cameras.bin/images.bin (or .txt): ``folder``, ``sparse/0`` or ``sparse``."""
    for cand in (folder, folder / "sparse" / "0", folder / "sparse", folder / "colmap" / "sparse" / "0"):
        if any((cand / f"cameras{ext}").is_file() and (cand / f"images{ext}").is_file()
               for ext in (".bin", ".txt")):
            return cand
    return None


def _model_ext(model_dir: Path) -> str:
    """".bin" when the model folder holds cameras.bin and images.bin, else ".txt"."""
    return ".bin" if (model_dir / "cameras.bin").is_file() and (model_dir / "images.bin").is_file() else ".txt"


def read_colmap_model(model_dir: str | Path):
    """``pycolmap.Reconstruction`` of a COLMAP model folder (cameras and images, .bin or .txt).

    Only the cameras and images are used, so a model without its points3D file is read as if
    it had none (pycolmap insists on the file: it reads one in a temporary folder beside links
    to the others). A binary model's record counts are checked first (``check_binary_model``).
    Raises InputError naming ``model_dir`` when pycolmap cannot read it.
    """
    import pycolmap

    model_dir = Path(model_dir)
    ext = _model_ext(model_dir)
    if ext == ".bin":
        check_binary_model(model_dir)
    read_from = str(model_dir)
    try:
        if (model_dir / f"points3D{ext}").is_file():
            return pycolmap.Reconstruction(read_from)
        with tempfile.TemporaryDirectory(prefix="treecore-colmap-") as read_from:
            for part in ("cameras", "images", "rigs", "frames"):
                if (model_dir / f"{part}{ext}").is_file():
                    os.symlink((model_dir / f"{part}{ext}").resolve(), Path(read_from) / f"{part}{ext}")
            (Path(read_from) / f"points3D{ext}").write_bytes(bytes(8) if ext == ".bin" else b"")  # none
            return pycolmap.Reconstruction(read_from)
    except Exception as exc:  # pycolmap raises plain RuntimeError / ValueError
        why = one_line(str(exc)).replace(read_from, str(model_dir))
        raise InputError(f"{model_dir}: not a readable COLMAP model ({why})") from None


# COLMAP's camera models (src/colmap/sensor/models.h): model id -> number of parameters
_COLMAP_NUM_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16,
                      12: 4, 13: 5, 14: 3, 15: 4, 16: 6, 17: 2}


class _Records:
    """A binary COLMAP file walked record by record, stepping over the entries its counts
    declare without reading them. ``data``: its bytes (memory-mapped), ``pos``: the offset.
    Its InputErrors say what is wrong in the file; ``check_binary_model`` names it."""

    def __init__(self, data):
        self.data, self.pos = data, 0

    def skip(self, size: int, what: str) -> int:
        """The offset of the next ``size`` bytes (of ``what``), stepped over; InputError when
        fewer are left."""
        if size > len(self.data) - self.pos:
            raise InputError(f"the file ends inside {what}: it is cut or damaged")
        self.pos += size
        return self.pos - size

    def number(self, fmt: str, what: str) -> int:
        return struct.unpack_from(fmt, self.data, self.skip(struct.calcsize(fmt), what))[0]

    def count(self, fmt: str, record: str, what: str, each: int, step: bool = True) -> int:
        """A count of ``what`` (read as ``fmt``) in ``record``, each entry at least ``each``
        bytes; InputError naming the record unless they fit in the bytes left.
        Fixed-size entries are stepped over (``step``)."""
        n = self.number(fmt, record)
        left = len(self.data) - self.pos
        if n * each > left:
            raise InputError(f"{record} declares {n} {what}, which take at least "
                             f"{n * each} bytes, but {left} are left")
        self.pos += n * each if step else 0
        return n


def _walk_rigs(r: _Records) -> None:
    for k in range(r.count("<Q", "the header", "rigs", 8, step=False)):
        rig = f"rig {k + 1}"
        r.skip(4, rig)
        for j in range(r.count("<I", rig, "sensors", 8, step=False)):
            r.skip(8, rig)  # sensor type and id; after the reference sensor, has_pose [pose]
            if j and r.number("<B", rig):
                r.skip(56, rig)


def _walk_cameras(r: _Records) -> None:
    for k in range(r.count("<Q", "the header", "cameras", 24, step=False)):
        camera_id, model = struct.unpack_from("<ii", r.data, r.skip(24, f"camera {k + 1}"))
        if model not in _COLMAP_NUM_PARAMS:
            raise InputError(f"camera {k + 1} (id {camera_id}) has the unknown camera model id {model}")
        r.skip(8 * _COLMAP_NUM_PARAMS[model], f"camera {k + 1} (id {camera_id})")


def _walk_frames(r: _Records) -> None:
    for k in range(r.count("<Q", "the header", "frames", 68, step=False)):
        r.skip(64, f"frame {k + 1}")  # frame and rig ids, rig_from_world
        r.count("<I", f"frame {k + 1}", "data ids", 16)


def _walk_images(r: _Records) -> None:
    for k in range(r.count("<Q", "the header", "images", 73, step=False)):
        image_id = struct.unpack_from("<i", r.data, r.skip(64, f"image {k + 1}"))[0]
        end = r.data.find(b"\0", r.pos)
        if end < 0:
            raise InputError(f"the name of image {k + 1} (id {image_id}) has no closing NUL byte")
        name = bytes(r.data[r.pos:min(end, r.pos + 80)]).decode("utf-8", "replace")
        r.pos = end + 1
        r.count("<Q", f"image {k + 1} (id {image_id}, {name!r})", "points2D", 24)


def _walk_points3d(r: _Records) -> None:
    data, size, track_length = r.data, len(r.data), struct.Struct("<Q").unpack_from
    for k in range(r.count("<Q", "the header", "points", 51, step=False)):
        at = r.pos  # the fast path for millions of points: id, xyz, rgb, error, track length
        if at + 51 <= size:
            r.pos = at + 51 + 8 * track_length(data, at + 43)[0]
            if r.pos <= size:
                continue
            r.pos = at
        r.skip(43, f"point {k + 1}")  # the slow path says what does not fit
        r.count("<Q", f"point {k + 1}", "track elements", 8)


def check_binary_model(model_dir: str | Path) -> None:
    """Walk the records of a binary COLMAP model's files (rigs, cameras, frames, images,
    points3D .bin) and check each count they declare against the bytes left, before pycolmap
    reads them: it reserves memory for a count before reading the entries (a 309-byte
    images.bin declaring 2^26 points2D took 4 GB). Linear in the number of records; the
    per-point arrays are stepped over, not read.

    Raises
    ------
    InputError naming ``model_dir`` and the file, and the record whose count cannot fit in it,
    or that it ends inside, or whose camera model is unknown.
    """
    for part, walk in (("rigs", _walk_rigs), ("cameras", _walk_cameras), ("frames", _walk_frames),
                       ("images", _walk_images), ("points3D", _walk_points3d)):
        path = Path(model_dir) / f"{part}.bin"
        if not path.is_file():
            continue
        try:
            with open(path, "rb") as f:
                if os.fstat(f.fileno()).st_size == 0:
                    walk(_Records(b""))
                    continue
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    walk(_Records(data))
        except (OSError, InputError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            raise InputError(f"{model_dir}: not a readable COLMAP model ({path.name}: {why})") from None


def load_colmap(model_dir: str | Path, image_dir: str | Path, *, require_images: bool = True) -> PhotoSet:
    """Read a COLMAP model with pycolmap; registered images become views.

    A rotation quaternion is normalised, as COLMAP does. InputError naming the model file and
    the image for a quaternion of norm below 1e-6, a non-finite pose, a camera centre beyond
    ``params.MAX_BOX_EXTENT`` on an axis, and intrinsics ``Camera`` refuses."""
    import pycolmap

    model_dir, image_dir = Path(model_dir), Path(image_dir)
    rec = read_colmap_model(model_dir)
    ext = _model_ext(model_dir)
    poses = model_dir / (f"frames{ext}" if (model_dir / f"frames{ext}").is_file() else f"images{ext}")
    views, seen = [], set()
    for image_id in sorted(rec.images):
        img = rec.images[image_id]
        if not img.has_pose:
            continue
        try:
            name = img.name
        except UnicodeDecodeError:
            raise InputError(f"{model_dir}: image {image_id} has a name that is not UTF-8") from None
        try:
            relative = model_image_path(name)
        except InputError as exc:
            raise InputError(f"{model_dir}: {exc}") from None
        if name in seen:
            raise InputError(f"{model_dir}: two images are named {name[:80]!r}")
        seen.add(name)
        where = f"{poses}: image {image_id} ({name[:80]!r})"
        _frame_name(name, where, "the image name")
        cam = rec.cameras[img.camera_id]
        model = cam.model.name if hasattr(cam.model, "name") else str(cam.model)
        if model not in _COLMAP_MODELS:
            raise InputError(f"{model_dir}: camera model {model} of {name} is not supported; "
                             f"use one of {', '.join(_COLMAP_MODELS)}")
        fx, fy, cx, cy, *dist = _COLMAP_MODELS[model](list(cam.params))
        pose = img.cam_from_world()
        quat, shift = np.asarray(pose.rotation.quat, np.float64), np.asarray(pose.translation, np.float64)
        norm = float(np.linalg.norm(quat))
        if not np.isfinite([norm, *shift]).all():
            raise InputError(f"{where}: the pose (QW QX QY QZ TX TY TZ) "
                             f"{' '.join(f'{v:g}' for v in (quat[3], *quat[:3], *shift))} is not finite")
        if norm < 1e-6:
            raise InputError(f"{where}: the rotation quaternion (QW QX QY QZ) "
                             f"{' '.join(f'{v:g}' for v in (quat[3], *quat[:3]))} has norm {norm:g}: "
                             "not a rotation (one of norm 1e-6 or more is normalised)")
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = pycolmap.Rotation3d(quat / norm).matrix()
        cam_from_world[:3, 3] = shift
        world_from_cv = np.linalg.inv(cam_from_world)
        world_from_cam = world_from_cv @ np.diag([1.0, -1.0, -1.0, 1.0])
        path = image_dir / relative
        if not is_file(path):
            if require_images:
                raise InputError(f"{path}: image of the COLMAP model not found")
            path = None
        elif image_size(path) != (cam.width, cam.height):
            w, h = image_size(path)
            raise InputError(f"{path}: image is {w}x{h} but the COLMAP camera of {name} "
                             f"says {cam.width}x{cam.height}")
        try:
            camera = Camera(name=stem(name), width=cam.width, height=cam.height, fx=fx, fy=fy,
                            cx=cx, cy=cy, world_from_cam=world_from_cam,
                            distortion=np.array(dist, dtype=np.float64))
        except InputError as exc:  # the pose is a rotation by now: the camera's intrinsics
            raise InputError(f"{model_dir / f'cameras{ext}'}: camera {img.camera_id} of image "
                             f"{name[:80]!r}: {exc}") from None
        views.append(View(_check_position(camera, where), path))
    if not views:
        raise InputError(f"{model_dir}: the COLMAP model has no registered images")
    return PhotoSet(root=image_dir, views=tuple(views), kind="colmap")


# --------------------------------------------------------------------------- dispatch
def open_photoset(path: str | Path, *, size: tuple[int, int] | None = None,
                  require_images: bool = True) -> PhotoSet:
    """Open any supported photo set (see the module docstring) or a transforms file.

    Raises InputError when the set has no cameras (a plain folder of photos needs
    calibration first: ``treecore calibrate``, or ``treecore run`` which calibrates).
    """
    path = Path(path)
    if is_file(path) and path.suffix == ".json":
        return load_transforms(path, size=size, require_images=require_images)
    if not path.is_dir():
        raise InputError(f"{path}: no such photo folder or transforms file")
    for name in TRANSFORMS_NAMES:
        if (path / name).is_file():
            return load_transforms(path / name, size=size, require_images=require_images)
    model = find_colmap_model(path)
    if model is not None:
        image_dir = path / "images" if (path / "images").is_dir() else path
        return load_colmap(model, image_dir, require_images=require_images)
    photos = list_photos(path)
    if not photos:
        raise InputError(f"{path}: no images, transforms.json or COLMAP model found")
    raise InputError(f"{path}: {len(photos)} photos but no cameras (transforms.json or COLMAP "
                     "model); calibrate them first")


def read_rgba(view: View) -> tuple[np.ndarray, np.ndarray | None]:
    """Colour and alpha of a view's image.

    Returns
    -------
    rgb : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]], straight (not premultiplied)
    alpha : np.ndarray [shape=(h, w), dtype=float32, range [0, 1]] or None when the image has none
    """
    if view.image_path is None:
        raise InputError(f"frame {view.camera.name!r}: no image file")
    check_photo_pixels(view.image_path)
    img = read_image(view.image_path)
    c = img.shape[2]
    rgb = np.repeat(img[:, :, :1], 3, axis=2) if c <= 2 else img[:, :, :3]
    alpha = img[:, :, c - 1] if c in (2, 4) else None
    return np.ascontiguousarray(rgb), (None if alpha is None else np.ascontiguousarray(alpha))


def check_photo_pixels(path: str | os.PathLike) -> None:
    """InputError naming the photo when its header gives more than ``MAX_PHOTO_PIXELS``
    (nothing for a file whose header does not read: the decoder after names its problem)."""
    try:
        width, height = image_size(path)
    except InputError:
        return
    if width * height > MAX_PHOTO_PIXELS:
        raise InputError(f"{path}: {width}x{height} pixels, more than {MAX_PHOTO_PIXELS:,} a photo "
                         "(treecore.params.MAX_PHOTO_PIXELS); downscale the photos")


def view_orientations(views) -> list[int]:
    """The EXIF orientation (1-8) of each view's photo, 1 for a view without one."""
    return [image_orientation(v.image_path) if v.image_path is not None else 1 for v in views]
