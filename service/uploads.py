"""Accepting an upload: validate everything, then move it into place as a new job folder.

The upload is written into ``<data_dir>/.upload-<random>/``, checked, laid out as the
``input/`` folder the stages read (``treecore.stages``), given its ``job.json``, and only
then renamed to ``<data_dir>/<job id>/``. Any error removes the temporary folder: a
rejected upload leaves nothing behind.

Layout of ``input/``:

- cameras from a transforms file: the photos side by side and ``transforms.json`` whose
  frames' ``file_path`` are rewritten to the matched photo names;
- cameras from a COLMAP model: ``sparse/0/{cameras,images,points3D}.{bin,txt}`` and the
  photos under ``images/`` at the names the model gives them;
- no cameras: the photos side by side (the calibrate stage computes cameras).

Photos are matched to frames by file name without folder and extension
(``treecore.photoset.stem``: ``./train/r_0`` names ``r_0.png``).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import stat
import uuid
import zipfile
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Optional

from treecore.errors import InputError
from treecore.imageio import IMAGE_EXTENSIONS, check_image, image_size
from treecore.jsonio import parse_json
from treecore.params import parse_params
from treecore.paths import fsync_path, fsync_tree
from treecore.photoset import (find_colmap_model, is_photo_name, load_colmap,
                               load_transforms, model_image_path, read_colmap_model, stem)

from worker.jobs import JobStore, new_job_id, new_record
from worker.settings import Settings

from .errors import ApiError, storage_full

log = logging.getLogger(__name__)

TRANSFORMS_NAMES = ("transforms.json", "transforms_train.json")
"""Camera files recognised inside a zip, in order of preference."""
COLMAP_STEMS = ("cameras", "images", "points3D", "rigs", "frames")
COLMAP_NAMES = tuple(f"{s}{e}" for s in COLMAP_STEMS for e in (".bin", ".txt"))
_IGNORED_PREFIXES = ("__MACOSX/",)
_CHUNK = 1 << 20


def _bad(code: str, message: str, status: int = 422) -> ApiError:
    return ApiError(status, code, message)


# --------------------------------------------------------------------------- inputs
@dataclass
class Incoming:
    """One uploaded file: its client name and a readable binary file object."""

    name: str
    file: BinaryIO


@dataclass
class _Photo:
    name: str  # final file name (no folder)
    source: str  # where it came from, for messages: "photos[3]" or "photos.zip:train/r_0.png"
    path: Path  # staged copy


@dataclass
class _Staged:
    photos: list[_Photo] = field(default_factory=list)
    cameras: dict[str, Path] = field(default_factory=dict)  # zip-relative posix path -> staged file
    ignored: list[str] = field(default_factory=list)


class _Budget:
    """Bytes written for one job, against ``max_job_bytes``."""

    def __init__(self, settings: Settings):
        self.settings = settings
        self.used = 0

    def add(self, n: int) -> None:
        self.used += n
        if self.used > self.settings.max_job_bytes:
            raise _bad("job_too_large", f"the upload exceeds {self.settings.max_job_bytes} bytes "
                       "(TREECORE_MAX_JOB_BYTES)", 413)


def _copy(src: BinaryIO, dst: Path, what: str, settings: Settings, budget: _Budget) -> int:
    """Copy with the per-file and per-job limits enforced while reading."""
    n = 0
    with open(dst, "wb") as out:
        while True:
            chunk = src.read(_CHUNK)
            if not chunk:
                break
            n += len(chunk)
            if n > settings.max_file_bytes:
                raise _bad("file_too_large", f"{what}: larger than {settings.max_file_bytes} bytes "
                           "(TREECORE_MAX_FILE_BYTES)", 413)
            budget.add(len(chunk))
            out.write(chunk)
    return n


MAX_NAME_BYTES = 100
"""Longest photo file name (or folder name in a COLMAP model's image path), in UTF-8 bytes.
File systems allow 255, and the stages write beside each photo hidden temporaries named
``.<name>.<output>.tmp-<host>-<pid>-<random>.<ext>``, up to about 100 bytes more (a host
name may take 64): a longer name would fail a stage on every retry."""


def client_basename(filename: Optional[str], what: str) -> str:
    """The last component of a client's file name; folders are dropped, odd names refused."""
    name = (filename or "").replace("\\", "/").rsplit("/", 1)[-1].strip()
    if not name:
        raise _bad("bad_name", f"{what}: the file has no name")
    if name in (".", "..") or name.startswith(".") or \
            any(ord(c) < 32 or c in '<>:"|?*' for c in name):
        raise _bad("bad_name", f"{what}: file name {name[:80]!r} is not allowed (hidden, or "
                   "with control or reserved characters)")
    _check_name_bytes(name, what)
    return name


def _check_name_bytes(name: str, what: str) -> None:
    """``bad_name`` for a name that is not UTF-8 or longer than ``MAX_NAME_BYTES`` in it."""
    try:
        size = len(name.encode("utf-8"))
    except UnicodeEncodeError:
        raise _bad("bad_name", f"{what}: file name {name[:80]!r} is not valid UTF-8") from None
    if size > MAX_NAME_BYTES:
        raise _bad("bad_name", f"{what}: file name {name[:40]!r}... is {size} bytes long in "
                   f"UTF-8; at most {MAX_NAME_BYTES} are allowed")


def _is_zip(item: Incoming) -> bool:
    head = item.file.read(4)
    item.file.seek(0)
    return head in (b"PK\x03\x04", b"PK\x05\x06") or item.name.lower().endswith(".zip")


# --------------------------------------------------------------------------- zip
def _safe_member(info: zipfile.ZipInfo, archive: str) -> Optional[PurePosixPath]:
    """The member's relative path, or an ``unsafe_zip`` error (zip slip, absolute path,
    symbolic link, encryption)."""
    raw = _member_name(info)
    where = f"{archive}: entry {raw!r}"
    if "\x00" in raw:
        raise _bad("unsafe_zip", f"{where}: NUL character in the name")
    name = raw.replace("\\", "/")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise _bad("unsafe_zip", f"{where}: absolute path")
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        raise _bad("unsafe_zip", f"{where}: path leaves the archive root ('..')")
    mode = info.external_attr >> 16
    if stat.S_ISLNK(mode):
        raise _bad("unsafe_zip", f"{where}: symbolic link")
    if info.flag_bits & 0x1:
        raise _bad("bad_zip", f"{where}: encrypted entries are not supported")
    if info.is_dir() or not parts:
        return None
    if stat.S_IFMT(mode) not in (0, stat.S_IFREG):
        raise _bad("unsafe_zip", f"{where}: not a regular file")
    return PurePosixPath(*parts)


def _member_name(info: zipfile.ZipInfo) -> str:
    """The entry's name as its maker wrote it. Info-ZIP's ``zip`` and macOS's Archive Utility
    store UTF-8 names without the UTF-8 flag (bit 11), which ``zipfile`` then reads as cp437:
    "Bäume 0.jpg" came out "B├ñume 0.jpg", and a cameras file naming it found no photo. Such
    a name is read as UTF-8 when its bytes are UTF-8, else left as cp437."""
    if info.flag_bits & 0x800:
        return info.filename
    try:
        return info.filename.encode("cp437").decode("utf-8")
    except UnicodeError:
        return info.filename


def _extract_zip(item: Incoming, staging: Path, settings: Settings, budget: _Budget,
                 staged: _Staged, *, want_photos: bool, prefix: str = "z") -> None:
    """Stage a zip's images (when ``want_photos``) and camera files; other files are listed
    as ignored."""
    archive = item.name or "zip"
    try:
        zf = zipfile.ZipFile(item.file)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError) as exc:
        raise _bad("bad_zip", f"{archive}: not a readable zip file ({exc})") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > 10 * settings.max_files + 100:
            raise _bad("too_many_files", f"{archive}: {len(infos)} entries", 413)
        declared = sum(i.file_size for i in infos)
        if budget.used + declared > settings.max_job_bytes:
            raise _bad("job_too_large", f"{archive}: unpacks to {declared} bytes, more than "
                       f"{settings.max_job_bytes} (TREECORE_MAX_JOB_BYTES)", 413)
        members = []
        for info in infos:
            rel = _safe_member(info, archive)  # every entry is checked, also those ignored
            if rel is not None:
                members.append((info, rel))
        n_images = 0
        for k, (info, rel) in enumerate(members):
            what = f"{archive}:{rel}"
            if str(rel).startswith(_IGNORED_PREFIXES) or any(p.startswith(".") for p in rel.parts):
                staged.ignored.append(str(rel))
                continue
            is_image = is_photo_name(rel)
            is_camera = rel.name in TRANSFORMS_NAMES or rel.name in COLMAP_NAMES
            if not ((is_image and want_photos) or is_camera):
                staged.ignored.append(str(rel))
                continue
            if info.file_size > settings.max_file_bytes:
                raise _bad("file_too_large", f"{what}: {info.file_size} bytes, more than "
                           f"{settings.max_file_bytes} (TREECORE_MAX_FILE_BYTES)", 413)
            if is_image:
                n_images += 1
                if n_images > settings.max_files:
                    raise _bad("too_many_files", f"{archive}: more than {settings.max_files} "
                               "images (TREECORE_MAX_FILES)", 413)
            dst = staging / f"{prefix}{k:06d}"
            try:
                with zf.open(info) as src:
                    _copy(src, dst, what, settings, budget)
            except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, ValueError,
                    NotImplementedError, RuntimeError, zlib.error, OSError) as exc:
                # zlib.error: a damaged deflate stream; OSError: truncation on read
                if storage_full(exc):  # writing the entry out, not the zip's fault: 507
                    raise
                raise _bad("bad_zip", f"{what}: cannot be unpacked ({exc})") from None
            if is_image:
                name = client_basename(rel.name, what)
                staged.photos.append(_Photo(name=name, source=what, path=dst))
            else:
                staged.cameras[str(rel)] = dst


# --------------------------------------------------------------------------- photos
def _stage_photos(photos: list[Incoming], staging: Path, settings: Settings, budget: _Budget,
                  staged: _Staged) -> None:
    if not photos:
        raise _bad("no_photos", "no photos: send image files (or one zip) in the 'photos' field", 400)
    zips = [p for p in photos if _is_zip(p)]
    if zips and len(photos) > 1:
        raise _bad("bad_request", "send either one zip or image files in 'photos', not "
                   f"{len(zips)} zip(s) among {len(photos)} files", 400)
    if zips:
        _extract_zip(zips[0], staging, settings, budget, staged, want_photos=True)
        return
    if len(photos) > settings.max_files:
        raise _bad("too_many_files", f"{len(photos)} photos, more than {settings.max_files} "
                   "(TREECORE_MAX_FILES)", 413)
    for k, item in enumerate(photos):
        what = f"photos[{k}] ({item.name!r})"
        name = client_basename(item.name, what)
        if name in TRANSFORMS_NAMES or name.lower().endswith(".json"):
            raise _bad("not_an_image", f"{what}: a JSON file among the photos; send cameras in "
                       "the 'cameras' field")
        dst = staging / f"p{k:06d}"
        _copy(item.file, dst, what, settings, budget)
        staged.photos.append(_Photo(name=name, source=what, path=dst))


def _check_names(photos: list[_Photo]) -> dict[str, _Photo]:
    by_stem: dict[str, _Photo] = {}
    for photo in photos:
        key = stem(photo.name)
        if key in by_stem:
            raise _bad("duplicate_name", f"{photo.source} and {by_stem[key].source} have the same "
                       f"name {key!r} (photos are matched to cameras by name without folder and "
                       "extension)")
        by_stem[key] = photo
    return by_stem


def _check_listed(photos: list[_Photo]) -> None:
    """A job without cameras finds its photos by extension (``list_photos``): refuse any
    photo it would pass over. (With cameras, each frame names its photo exactly.)"""
    for photo in photos:
        if not is_photo_name(photo.name):
            raise _bad("not_an_image", f"{photo.source}: not a photo's name; without cameras a "
                       f"job reads only photos ending in one of {', '.join(IMAGE_EXTENSIONS)}")


def _check_images(photos: list[_Photo], settings: Settings) -> None:
    """Decode every photo: header first (size limit), then all pixels (truncation), a block
    of rows at a time: a small file may declare 80 megapixels (1.3 GB as float32). Every
    photo that cannot be read is named in one error (the first one's code), so a user with
    several interrupted copies re-sends once."""
    bad = [error for error in (_image_error(photo, settings) for photo in photos) if error]
    if len(bad) == 1:
        raise bad[0]
    if bad:
        raise _bad(bad[0].code, f"{len(bad)} of {len(photos)} photos cannot be used: "
                   + "; ".join(e.message for e in bad[:10]) + (" ..." if len(bad) > 10 else ""))


def _image_error(photo: _Photo, settings: Settings) -> Optional[ApiError]:
    """What is wrong with one photo (None: nothing); 413 over TREECORE_MAX_PIXELS is raised."""
    if photo.path.stat().st_size == 0:
        return _bad("not_an_image", f"{photo.source}: empty file")
    try:
        width, height = image_size(photo.path)
    except InputError:
        return _bad("not_an_image", f"{photo.source}: not an image OpenImageIO can read")
    if width * height > settings.max_pixels:
        raise _bad("too_many_pixels", f"{photo.source}: {width}x{height} pixels, more than "
                   f"{settings.max_pixels} (TREECORE_MAX_PIXELS)", 413)
    try:
        check_image(photo.path)  # every pixel decoded, in blocks of bounded memory
    except InputError as exc:
        detail = str(exc).replace(str(photo.path), "").lstrip(": ")
        return _bad("corrupt_image", f"{photo.source}: {detail}")
    return None


# --------------------------------------------------------------------------- cameras
def _stage_cameras_field(item: Incoming, staging: Path, settings: Settings, budget: _Budget,
                         staged: _Staged) -> None:
    """The 'cameras' field replaces any camera files of a photos zip."""
    staged.cameras.clear()
    if _is_zip(item):
        _extract_zip(item, staging, settings, budget, staged, want_photos=False, prefix="c")
        if not staged.cameras:
            raise _bad("bad_cameras", f"cameras {item.name!r}: the zip holds no COLMAP model "
                       f"({', '.join(COLMAP_NAMES[:4])}, ...) nor {' / '.join(TRANSFORMS_NAMES)}")
        return
    dst = staging / "cameras.json"
    _copy(item.file, dst, f"cameras ({item.name!r})", settings, budget)
    staged.cameras["transforms.json"] = dst


def _pick_cameras(staged: _Staged) -> tuple[str, object]:
    """("transforms", path) | ("colmap", {name: path} of one model folder) | ("none", None)."""
    transforms = [(rel, p) for rel, p in staged.cameras.items()
                  if PurePosixPath(rel).name in TRANSFORMS_NAMES]
    if transforms:
        best = min(TRANSFORMS_NAMES.index(PurePosixPath(rel).name) for rel, _ in transforms)
        chosen = [(rel, p) for rel, p in transforms
                  if PurePosixPath(rel).name == TRANSFORMS_NAMES[best]]
        if len(chosen) > 1:
            raise _bad("bad_cameras", "several camera files: " + ", ".join(r for r, _ in chosen))
        return "transforms", chosen[0][1]
    folders: dict[str, dict[str, Path]] = {}
    for rel, p in staged.cameras.items():
        pp = PurePosixPath(rel)
        folders.setdefault(str(pp.parent), {})[pp.name] = p
    models = {f: files for f, files in folders.items()
              if any(f"cameras{e}" in files and f"images{e}" in files for e in (".bin", ".txt"))}
    if len(models) > 1:
        raise _bad("bad_cameras", "several COLMAP models: " + ", ".join(sorted(models)))
    if models:
        return "colmap", next(iter(models.values()))
    if staged.cameras:
        raise _bad("bad_cameras", "incomplete COLMAP model (needs cameras and images files): "
                   + ", ".join(sorted(staged.cameras)))
    return "none", None


def _match(frames: list[str], by_stem: dict[str, _Photo], what: str) -> list[_Photo]:
    """Photos for the frames' names; every frame needs one and every photo a frame."""
    keys = [stem(f) for f in frames]
    dup = sorted(k for k, n in Counter(keys).items() if n > 1)  # linear: a frame list may be long
    if dup:
        raise _bad("bad_cameras", f"{what}: several frames name the photo(s) {', '.join(dup[:5])}")
    missing = [f for f, k in zip(frames, keys) if k not in by_stem]
    if missing:
        raise _bad("missing_photo", f"{what} names {len(missing)} photo(s) that were not uploaded: "
                   + ", ".join(repr(m) for m in missing[:5]) + (" ..." if len(missing) > 5 else ""))
    extra = sorted(set(by_stem) - set(keys))
    if extra:
        raise _bad("unmatched_photo", f"{len(extra)} photo(s) named by no frame of {what}: "
                   + ", ".join(by_stem[e].source for e in extra[:5])
                   + (" ..." if len(extra) > 5 else ""))
    return [by_stem[k] for k in keys]


def _layout_transforms(path: Path, by_stem: dict[str, _Photo], input_dir: Path) -> dict[str, Path]:
    """The photos ``by_stem`` in ``input_dir`` with its transforms file; {photo stem: folder}."""
    what = "the cameras file"
    try:
        meta = parse_json(path.read_bytes(), what)
    except InputError as exc:
        raise _bad("bad_cameras", str(exc)) from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise _bad("bad_cameras", f"{what} has no 'frames' list (transforms.json / "
                   "transforms_train.json format)")
    for k, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str) \
                or "transform_matrix" not in frame:
            raise _bad("bad_cameras", f"{what}: frame {k} needs a 'file_path' string and a "
                       "'transform_matrix'")
    photos = _match([f["file_path"] for f in meta["frames"]], by_stem, what)
    for frame, photo in zip(meta["frames"], photos):
        frame["file_path"] = photo.name
        os.replace(photo.path, input_dir / photo.name)
    target = input_dir / "transforms.json"
    target.write_text(json.dumps(meta, indent=2))
    try:
        load_transforms(target)
    except InputError as exc:
        raise _bad("bad_cameras", str(exc).replace(str(input_dir) + os.sep, "")) from None
    return {stem(photo.name): input_dir for photo in photos}


MAX_IMAGE_DEPTH = 9
"""Most parts (folders and the file) of a COLMAP model's image path: with each at most
``MAX_NAME_BYTES``, the job folder's paths stay far below the system's 4096-byte limit."""


def _layout_colmap(files: dict[str, Path], by_stem: dict[str, _Photo], input_dir: Path) -> dict[str, Path]:
    """The photos ``by_stem`` and the COLMAP model in ``input_dir``, each photo where the
    model's image path puts it under ``images/``; {photo stem: folder}."""
    model_dir = input_dir / "sparse" / "0"
    model_dir.mkdir(parents=True)
    for name, p in files.items():
        if name in COLMAP_NAMES:
            os.replace(p, model_dir / name)
    try:
        reconstruction = read_colmap_model(model_dir)
    except InputError as exc:  # say what is wrong without the server's folders
        raise _bad("bad_cameras", str(exc).replace(f"{model_dir}: ", "", 1)
                   .replace(str(model_dir), "the model's folder")) from None
    names = [reconstruction.images[i].name for i in sorted(reconstruction.images)]
    if not names:
        raise _bad("bad_cameras", "the COLMAP model has no images")
    images_dir = input_dir / "images"
    try:
        relative = [model_image_path(name) for name in names]
    except InputError as exc:
        raise _bad("bad_cameras", f"the COLMAP model names an unsafe image path: {exc}") from None
    for name, rel in zip(names, relative):
        for part in rel.parts:
            _check_name_bytes(part, f"the COLMAP model's image {name[:80]!r}")
        if len(rel.parts) > MAX_IMAGE_DEPTH:
            raise _bad("bad_name", f"the COLMAP model's image {name[:80]!r} lies {len(rel.parts) - 1} "
                       f"folders deep; at most {MAX_IMAGE_DEPTH - 1} are allowed")
    photos = _match(names, by_stem, "the COLMAP model")
    folders = {}
    for rel, photo in zip(relative, photos):
        dst = images_dir / rel
        if not dst.resolve().is_relative_to(images_dir.resolve()):  # belt and braces
            raise _bad("bad_cameras", f"the COLMAP model names an unsafe image path {str(rel)!r}")
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(photo.path, dst)
        folders[stem(photo.name)] = dst.parent
    if find_colmap_model(input_dir) is None:
        raise _bad("bad_cameras", "the COLMAP model needs cameras and images files")
    try:
        load_colmap(model_dir, images_dir)
    except InputError as exc:
        raise _bad("bad_cameras", str(exc).replace(str(input_dir) + os.sep, "")) from None
    return folders


def _is_trimap(name: str, suffix: str) -> bool:
    """Whether an uploaded file is a user trimap, ``<photo stem><suffix>.<image extension>``
    (``matte.trimap_suffix``, default ".trimap"), as the matte stage looks for it."""
    return is_photo_name(name) and stem(name).endswith(suffix)


def _place_trimaps(trimaps: list[_Photo], suffix: str, folders: dict[str, Path],
                   staged: _Staged) -> None:
    """Each user trimap ``<photo stem><suffix>.<ext>`` beside its photo (``folders``: photo
    stem -> the folder it was put in), where the matte stage looks for it; one whose photo
    was not uploaded is listed first among the ignored. (With cameras, trimaps were refused
    as photos no frame names; without, an orphan one was kept, unused and unsaid.)"""
    for trimap in trimaps:
        folder = folders.get(stem(trimap.name)[:-len(suffix)])
        if folder is None:
            staged.ignored.insert(0, f"{trimap.name} (a trimap of no uploaded photo)")
            continue
        os.replace(trimap.path, folder / trimap.name)


def _passed_over(ignored: list[str]) -> str:
    """"; passed over: a.heic, notes.txt (photos end in ...)" for the files a zip held that
    are not photos by their extension (not its hidden files and __MACOSX/), else ""."""
    others = [n for n in ignored if not is_photo_name(n) and not n.startswith(_IGNORED_PREFIXES)
              and not any(part.startswith(".") for part in PurePosixPath(n).parts)]
    if not others:
        return ""
    return (f"; passed over: {', '.join(repr(n) for n in others[:6])}{' ...' if len(others) > 6 else ''} "
            f"(photos end in one of {', '.join(IMAGE_EXTENSIONS)})")


# --------------------------------------------------------------------------- params
def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def resolve_params(text: Optional[str], settings: Settings) -> dict:
    """The job's parameters: the server defaults (``TREECORE_PARAMS__...``) overridden by the
    upload's ``params`` JSON object, validated."""
    user: object = {}
    if text is not None and text.strip():
        try:
            user = parse_json(text, "params")
        except InputError as exc:
            raise _bad("bad_params", str(exc)) from None
    if not isinstance(user, dict):
        raise _bad("bad_params", f"params must be a JSON object, got {type(user).__name__}")
    merged = _deep_merge(settings.params.model_dump(mode="json"), user)
    try:
        return parse_params(merged).model_dump(mode="json")
    except InputError as exc:
        raise _bad("bad_params", str(exc)) from None


def _check_calibratable(n_photos: int, min_registered: int) -> None:
    """Photos without cameras are calibrated, which registers at least ``min_registered``
    of them or fails: fewer are refused now, not after a job's queue and feature extraction."""
    if n_photos < min_registered:
        raise _bad("too_few_photos", f"{n_photos} photo(s) and no cameras: calibration needs at least "
                   f"{min_registered} (20-30 around the tree), or send their cameras too")


# --------------------------------------------------------------------------- entry point
def accept(photos: list[Incoming], cameras: Optional[Incoming], params_text: Optional[str],
           settings: Settings, store: JobStore) -> str:
    """Validate an upload and create its job folder; returns the job id.

    Raises ApiError (4xx) for anything wrong with the upload; nothing is left on disk then.
    """
    params = resolve_params(params_text, settings)
    root = store.root
    tmp = root / f".upload-{uuid.uuid4().hex}"
    staging = tmp / "staging"
    input_dir = tmp / "input"
    try:
        staging.mkdir(parents=True)
        input_dir.mkdir()
        budget = _Budget(settings)
        staged = _Staged()
        _stage_photos(photos, staging, settings, budget, staged)
        if cameras is not None:
            _stage_cameras_field(cameras, staging, settings, budget, staged)
        suffix = params["matte"]["trimap_suffix"]
        trimaps = [p for p in staged.photos if _is_trimap(p.name, suffix)]
        pictures = [p for p in staged.photos if not _is_trimap(p.name, suffix)]  # the photos proper
        if len(pictures) < settings.min_files:
            raise _bad("too_few_photos", f"{len(pictures)} photo(s); a job needs at least "
                       f"{settings.min_files}" + _passed_over(staged.ignored))
        _check_names(staged.photos)  # trimaps too: one name, one file
        kind, source = _pick_cameras(staged)  # cheap checks before decoding every image
        if kind == "none":
            _check_listed(staged.photos)
            _check_calibratable(len(pictures), params["calibrate"]["min_registered"])
        _check_images(staged.photos, settings)
        photo_stems = {stem(p.name): p for p in pictures}
        if kind == "transforms":
            folders = _layout_transforms(source, photo_stems, input_dir)
        elif kind == "colmap":
            folders = _layout_colmap(source, photo_stems, input_dir)
        else:
            for photo in pictures:
                os.replace(photo.path, input_dir / photo.name)
            folders = {key: input_dir for key in photo_stems}
        _place_trimaps(trimaps, suffix, folders, staged)
        shutil.rmtree(staging)
        job_id = new_job_id()
        record = new_record(job_id, params, {
            "photos": len(pictures), "cameras": kind, "bytes": budget.used,
            "ignored": staged.ignored[:50]})
        store.write_initial(tmp, record)
        fsync_tree(tmp)  # the photos on the disk before the 202 says the job is safe
        os.rename(tmp, root / job_id)
        fsync_path(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("job %s: %d photos (%s cameras, %d bytes) accepted", job_id, len(pictures), kind,
             budget.used)
    return job_id
