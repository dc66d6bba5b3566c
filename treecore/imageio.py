"""Image reading and writing through OpenImageIO.

Arrays are float32 HxWxC, C-contiguous, values in [0, 1], straight (unassociated) alpha in
the last channel when C is 2 or 4. Colour is sRGB-encoded everywhere (the method blends
colours, it does not relight them): integer files (8- and 16-bit PNG, JPEG, TIFF) are taken
as stored; float files (EXR: linear light, premultiplied alpha by that format's convention)
are un-premultiplied and converted to sRGB on read, and back on write. Alpha is linear
coverage and is never gamma-converted.
"""
from __future__ import annotations

import errno
import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from .errors import InputError, one_line
from .paths import atomic_file, is_file

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".exr", ".bmp", ".webp")


def read_image(path: str | os.PathLike, *, uint8: bool = False) -> np.ndarray:
    """Read an image file.

    Returns
    -------
    image : np.ndarray [shape=(h, w, c), dtype=float32, range [0, 1]], c in {1, 2, 3, 4};
        with ``uint8`` the stored 8-bit values as uint8 (atlases: no float round trip)

    Raises
    ------
    InputError if the file is missing, not an image, or truncated.
    """
    path = Path(path)
    inp, spec = _open(path)
    try:
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.UINT8 if uint8 else oiio.FLOAT)
        _check_read(inp, pixels, path)
    finally:
        inp.close()
    # 'image' keeps straight (unassociated) alpha in its last channel when c in {2, 4}
    shape = (spec.height, spec.width, spec.nchannels)
    if uint8:
        return np.ascontiguousarray(np.asarray(pixels, dtype=np.uint8).reshape(shape))
    image = np.ascontiguousarray(np.asarray(pixels, dtype=np.float32).reshape(shape))
    _check_finite(image, path)
    if _is_float_file(spec):  # linear light; EXR's alpha is associated, a float TIFF's may not be
        associated = spec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 0
        image = _linear_to_srgb_straight(image, associated)
    return np.clip(image, 0.0, 1.0, out=image)


CHECK_BLOCK_BYTES = 32 << 20
"""Most bytes of decoded pixels ``check_image`` holds at once (a block of whole rows)."""


def check_image(path: str | os.PathLike) -> tuple[int, int, int]:
    """Decode every pixel of an image file, a block of rows at a time, and return its
    (width, height, channels).

    Refuses what ``read_image`` refuses (missing, not an image, truncated or corrupt,
    non-finite values), with the same messages, while holding about ``CHECK_BLOCK_BYTES``
    of pixels whatever the image's size: the service checks every upload this way before a
    job exists, and a PNG of 80 megapixels may be a 300 KB file.
    """
    path = Path(path)
    inp, spec = _open(path)
    try:
        floats = _is_float_file(spec)  # only float files can hold NaN or infinity
        fmt = oiio.FLOAT if floats else oiio.UINT8
        tiled = spec.tile_width > 0
        unit = max(1, spec.tile_height) if tiled else 1  # tiled files are read in whole tile rows
        row_bytes = max(1, spec.width * spec.nchannels * (4 if floats else 1))
        rows = max(unit, CHECK_BLOCK_BYTES // row_bytes // unit * unit)
        end = spec.y + spec.height
        for y in range(spec.y, end, rows):
            y1 = min(y + rows, end)
            if tiled:
                block = inp.read_tiles(0, 0, spec.x, spec.x + spec.width, y, y1, spec.z,
                                       spec.z + max(1, spec.depth), 0, spec.nchannels, fmt)
            else:
                block = inp.read_scanlines(0, 0, y, y1, spec.z, 0, spec.nchannels, fmt)
            _check_read(inp, block, path)
            if floats:
                _check_finite(np.asarray(block), path)
    finally:
        inp.close()
    return spec.width, spec.height, spec.nchannels


def _open(path: Path):
    """(an open ``oiio.ImageInput``, its spec) of an image file that exists, is not a cut
    or damaged PNG, and has 1-4 channels; InputError naming the file otherwise."""
    if not is_file(path):
        raise InputError(f"{path}: image file not found")
    if path.stat().st_size == 0:
        raise InputError(f"{path}: empty file, not an image")
    name = utf8_name(path)
    damage = _png_damage(path)
    if damage:
        raise InputError(f"{path}: image is truncated or corrupt ({damage})")
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # keep straight (PNG-style) alpha as stored
    inp = oiio.ImageInput.open(name, config)
    if inp is None:
        raise InputError(f"{path}: not a readable image ({_oiio_error(path)})")
    spec = inp.spec()
    if not 1 <= spec.nchannels <= 4:
        inp.close()
        raise InputError(f"{path}: {spec.nchannels} channels; grey, grey + alpha, RGB or RGBA expected")
    return inp, spec


def _check_read(inp, pixels, path: Path) -> None:
    """InputError when a read of ``inp`` returned nothing or left an error."""
    err = inp.geterror() if inp.has_error else ""
    if pixels is None or err:
        why = _one_line(err, path) or _oiio_error(path)
        raise InputError(f"{path}: image is truncated or corrupt ({why})")


def _check_finite(pixels: np.ndarray, path: Path) -> None:
    if not np.isfinite(pixels).all():
        raise InputError(f"{path}: image holds non-finite pixel values")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_damage(path: Path) -> str:
    """What keeps libpng from reading a PNG file's image ('' when nothing does, and for any
    other format).

    libpng prints a line of its own to stderr for a cut or damaged PNG before OpenImageIO
    reports it, so such a file is found here first and its error is the one line it names.
    As libpng, this refuses a cut or a bad CRC in the chunks up to the image data (IHDR,
    PLTE, IDAT; a bad CRC in an ancillary chunk is ignored) and does not look past the image
    data: a missing IEND or a damaged chunk after the last IDAT still reads.
    """
    with open(path, "rb") as f:
        if f.read(8) != _PNG_SIGNATURE:
            return ""
        f.seek(0)
        data = memoryview(f.read())  # one copy of the file: no concatenation
    pos, idat = 8, []
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if idat and kind != b"IDAT":
            return ""  # the image data ended with the chunk before
        name = kind.decode("latin-1")
        end = pos + 12 + length
        if end > len(data):
            return f"the file ends at byte {len(data)}, inside its {name!r} chunk"
        if kind in (b"IHDR", b"PLTE", b"IDAT") and \
                zlib.crc32(data[pos + 4:end - 4]) != int.from_bytes(data[end - 4:end], "big"):
            return f"its {name!r} chunk at byte {pos} fails its CRC check"
        if kind == b"IDAT":
            idat.append(data[pos + 8:end - 4])
        pos = end
    if idat:  # the file ends right after an IDAT chunk: is the compressed image whole?
        stream = zlib.decompressobj()
        try:
            for part in idat:
                stream.decompress(part, 1 << 16)
                while stream.unconsumed_tail and not stream.eof:
                    stream.decompress(stream.unconsumed_tail, 1 << 16)
        except zlib.error as exc:
            return f"its image data does not decompress ({exc})"
        if stream.eof:
            return ""
    return f"the file ends at byte {len(data)}, before its image data does"


def _is_float_file(spec) -> bool:
    return spec.format.basetype in (oiio.BASETYPE.HALF, oiio.BASETYPE.FLOAT, oiio.BASETYPE.DOUBLE)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1), float32."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] (clipped) to sRGB encoding, float32."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055).astype(np.float32)


def unpremultiply(image: np.ndarray) -> np.ndarray:
    """(h, w, c) premultiplied colour with alpha last (c in {2, 4}) to straight alpha,
    float32; colour 0 where alpha is 0."""
    alpha = np.clip(image[:, :, -1:], 0.0, 1.0)
    colour = np.where(alpha > 1e-6, image[:, :, :-1] / np.maximum(alpha, 1e-6), 0.0)
    return np.concatenate([colour, alpha], axis=2).astype(np.float32)


def _linear_to_srgb_straight(image: np.ndarray, associated: bool) -> np.ndarray:
    if image.shape[2] in (2, 4):
        straight = unpremultiply(image) if associated else image
        return np.concatenate([linear_to_srgb(straight[:, :, :-1]), straight[:, :, -1:]], axis=2)
    return linear_to_srgb(image)


def _srgb_to_linear_premultiplied(image: np.ndarray) -> np.ndarray:
    c = image.shape[2]
    if c in (2, 4):
        alpha = image[:, :, -1:]
        return np.concatenate([srgb_to_linear(image[:, :, :-1]) * alpha, alpha], axis=2).astype(np.float32)
    return srgb_to_linear(image)


def _header(path: str | os.PathLike):
    """The ``oiio.ImageSpec`` of an image file, read from its header without decoding pixels."""
    inp = oiio.ImageInput.open(utf8_name(path))
    if inp is None:
        raise InputError(f"{path}: not a readable image ({_oiio_error(path)})")
    try:
        return inp.spec()
    finally:
        inp.close()


MATTE_BACKGROUND = 0.5
"""An alpha channel is a matte when some pixel is below this: at least half background."""


def is_matte(alpha: np.ndarray | None) -> bool:
    """Whether an image's alpha [shape=(h, w), float in [0, 1]] is a matte: some pixel is at
    least half background (``MATTE_BACKGROUND``). An alpha opaque everywhere (an RGBA export of
    a plain photo; in a float file 0.99998 is as opaque) shows no background, so it says
    nothing of where the tree is: treecore mattes that photo as an RGB one."""
    return alpha is not None and alpha.size > 0 and float(alpha.min()) < MATTE_BACKGROUND


def matte_of(img: np.ndarray) -> np.ndarray | None:
    """The alpha channel [shape=(h, w)] of an image [shape=(h, w, c)] when it is a matte
    (``is_matte``; c = 2 or 4), else None."""
    alpha = img[:, :, -1] if img.shape[2] in (2, 4) else None
    return alpha if is_matte(alpha) else None


def image_info(path: str | os.PathLike) -> tuple[int, int, int]:
    """(width, height, channels) of an image file from its header, without decoding pixels."""
    spec = _header(path)
    return spec.width, spec.height, spec.nchannels


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) of an image file from its header."""
    return image_info(path)[:2]


def image_orientation(path: str | os.PathLike) -> int:
    """The EXIF orientation (1-8) of an image file from its header; 1 when it has none.

    treecore, like pycolmap, works on the stored pixels and never turns them: the tag only
    says which way is up in the picture (``camera.display_axes``). Phones store a portrait
    photo sideways with tag 6 or 8.
    """
    value = _header(path).get_int_attribute("Orientation", 1)
    return value if 1 <= value <= 8 else 1


def stored_from_shown(image: np.ndarray, orientation: int) -> np.ndarray:
    """An image drawn on a photo as it is shown (turned by its EXIF ``orientation``), turned
    back to the photo's stored pixels: (h, w[, c]) in, a view in the stored layout out."""
    if orientation in (2, 3, 4, 5, 7):  # mirrors and 180 degrees: each its own inverse
        return {2: image[:, ::-1], 3: image[::-1, ::-1], 4: image[::-1],
                5: image.swapaxes(0, 1), 7: image[::-1, ::-1].swapaxes(0, 1)}[orientation]
    if orientation == 6:  # shown turned clockwise
        return np.rot90(image, 1)
    if orientation == 8:  # shown turned anticlockwise
        return np.rot90(image, -1)
    return image


PNG_COMPRESSION = 3
"""zlib level of written PNGs (lossless at any level). Measured on the synthetic tree's
bundle: the pack stage takes 8.2 s against 9.7 s at libpng's default 6 (medians of 3),
for a bundle 2 % larger (37.0 against 36.2 MB)."""


def write_image(path: str | os.PathLike, image: np.ndarray, *, bits: int = 8) -> Path:
    """Write an image atomically (temporary name, then rename).

    Parameters
    ----------
    image : np.ndarray [shape=(h, w) or (h, w, c), float in [0, 1]] or uint8
    bits : 8 or 16 for integer formats; EXR is written as float32 linear light with
        premultiplied alpha (that format's convention; ``read_image`` converts it back).
    """
    path = Path(path)
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise InputError(f"{path}: cannot write an image of shape {arr.shape}")
    if arr.dtype == np.uint8:
        fmt = oiio.UINT8
    else:
        arr = np.clip(np.nan_to_num(arr.astype(np.float32), nan=0.0), 0.0, 1.0)
        fmt = oiio.FLOAT if path.suffix.lower() == ".exr" else (oiio.UINT16 if bits == 16 else oiio.UINT8)
        if fmt == oiio.FLOAT:
            arr = _srgb_to_linear_premultiplied(arr)
    h, w, c = arr.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    if path.suffix.lower() == ".png":
        spec.attribute("png:compressionLevel", PNG_COMPRESSION)
    if c == 4:
        spec.alpha_channel = 3
        if fmt != oiio.FLOAT:
            spec.attribute("oiio:UnassociatedAlpha", 1)  # our arrays hold straight alpha
    path.parent.mkdir(parents=True, exist_ok=True)
    utf8_name(path)  # and so its temporary's: the same folder, the same stem
    need = 2 * h * w * c + (64 << 10)  # a grey JPEG of fine detail is 1.3x its pixels
    if path.suffix.lower() in _FAILS_BADLY_WHEN_FULL and _no_room(path, need):
        raise _disk_full(path, path, "no room for the image")
    with atomic_file(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise InputError(f"{path}: no image writer for this extension ({_oiio_error(tmp)})")
        try:
            if not out.open(str(tmp), spec) or not out.write_image(np.ascontiguousarray(arr)):
                raise _write_error(path, tmp, out.geterror(), arr.nbytes)
        finally:
            out.close()
        # The PNG writer tells a write that fell short (a full disk) only here, and a good
        # TIFF leaves a warning here too: only the first is an error.
        error = out.geterror()
        if error and _no_room(tmp, arr.nbytes):
            raise _disk_full(path, tmp, error)
    return path


# Writers that do not report a write that falls short (a full disk): libjpeg's ends the
# whole process (exit(1), "out of disk space?"), the WebP writer spins at 100 % CPU for ever
# (measured: 10 minutes, on a 1 MB tmpfs). Such a file is written only when twice its 8-bit
# pixels and headers would fit, more than any encoding of them takes.
_FAILS_BADLY_WHEN_FULL = (".jpg", ".jpeg", ".webp")


def _no_room(tmp: Path, nbytes: int) -> bool:
    """Whether the folder of ``tmp`` has less room left than an image of ``nbytes`` pixel
    bytes (or 1 MiB) needs."""
    try:
        return shutil.disk_usage(tmp.parent).free < max(nbytes, 1 << 20)
    except OSError:
        return False


def _write_error(path: Path, tmp: Path, message: str, nbytes: int) -> Exception:
    """The error of an image OpenImageIO could not write: ``_disk_full`` when its folder has
    no room left (OpenImageIO says only that a write fell short), else InputError."""
    if _no_room(tmp, nbytes):
        return _disk_full(path, tmp, message)
    return InputError(f"{path}: could not write image ({_one_line(message, tmp)})")


def _disk_full(path: Path, tmp: Path, message: str) -> OSError:
    """OSError ENOSPC for an image that found, or would find, no room: taken as the server's
    (a worker retries it, the API answers 507), not the input's."""
    return OSError(errno.ENOSPC, f"no space left on device: {path}: could not write image "
                   f"({_one_line(message, tmp)})")


def utf8_name(path: str | os.PathLike, option: str | None = None) -> str:
    """``path`` as OpenImageIO takes it: a str that encodes to UTF-8. A file name of other
    bytes (a Latin-1 'é' from an old camera or archive) is an InputError naming it, after the
    command-line ``option`` that gave it when there is one."""
    name = str(path)
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        shown = repr(name.encode("utf-8", "surrogateescape"))
        if option:
            raise InputError(f"{option} {shown}: not a UTF-8 name; OpenImageIO writes only UTF-8 "
                             "file names") from None
        raise InputError(f"{shown}: the file name is not UTF-8, and OpenImageIO reads and writes "
                         "only UTF-8 names; rename it") from None
    return name


def _oiio_error(path: Path | None = None) -> str:
    return _one_line(oiio.geterror(), path) or "unknown error"


def _one_line(message: str, path: Path | None = None) -> str:
    """OpenImageIO's errors (a PNG's often three lines) on one line, mentions of ``path``
    dropped, for an error message that names the file once."""
    message = message or ""
    if path is not None:
        message = message.replace(f' ("{path}")', "").replace(f'"{path}"', "the file")
        message = message.replace(str(path), "the file")
    return one_line(message)
