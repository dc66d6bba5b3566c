"""check_image: read_image's refusals, a block of rows at a time, in bounded memory."""
import os
import struct
import subprocess
import sys
import zlib

import numpy as np
import OpenImageIO as oiio
import pytest

import treecore.imageio as imageio
from treecore.errors import InputError
from treecore.imageio import check_image, read_image, write_image

_IMAGE = np.random.default_rng(0).random((300, 257, 4)).astype(np.float32)


def _tiled(path, fmt, image):
    spec = oiio.ImageSpec(image.shape[1], image.shape[0], image.shape[2], fmt)
    spec.tile_width = spec.tile_height = 64
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec) and out.write_image(image)
    out.close()
    return path


def _files(tmp_path):
    """Good files of every format and layout, one with NaN, and each cut at 50 and 90 %."""
    nan = _IMAGE.copy()
    nan[150, 100, 0] = np.nan
    files = {ext: write_image(tmp_path / f"good.{ext}", _IMAGE[:, :, :3] if ext in ("jpg", "bmp") else _IMAGE)
             for ext in ("png", "jpg", "exr", "tif", "webp", "bmp")}
    files["png16"] = write_image(tmp_path / "good16.png", _IMAGE, bits=16)
    files["tiled tif"] = _tiled(tmp_path / "tiled.tif", oiio.UINT8, _IMAGE)
    files["tiled exr"] = _tiled(tmp_path / "tiled.exr", oiio.HALF, _IMAGE)
    files["tiled exr, NaN"] = _tiled(tmp_path / "nan_tiled.exr", oiio.HALF, nan)
    files["exr, NaN"] = tmp_path / "nan.exr"
    out = oiio.ImageOutput.create(str(files["exr, NaN"]))
    assert out.open(str(files["exr, NaN"]), oiio.ImageSpec(257, 300, 4, oiio.FLOAT)) and out.write_image(nan)
    out.close()
    for name, path in list(files.items()):
        data = path.read_bytes()
        for cut in (50, 90):
            files[f"{name}, cut at {cut} %"] = tmp_path / f"cut{cut}_{path.name}"
            files[f"{name}, cut at {cut} %"].write_bytes(data[:len(data) * cut // 100])
    return files


def _outcome(read, path):
    try:
        read(path)
        return "read"
    except InputError as exc:
        return str(exc)


def test_it_refuses_what_read_image_refuses_with_the_same_message(tmp_path):
    files = _files(tmp_path)
    outcomes = {name: (_outcome(read_image, p), _outcome(check_image, p)) for name, p in files.items()}
    assert {name: b for name, (_, b) in outcomes.items()} == {name: a for name, (a, _) in outcomes.items()}
    refused = {name for name, (a, _) in outcomes.items() if a != "read"}
    assert refused == {name for name in files if "cut" in name or "NaN" in name}
    assert check_image(files["tiled tif"]) == (257, 300, 4)


def test_read_in_many_blocks_it_refuses_the_same_files_naming_them(tmp_path, monkeypatch):
    # a file both cut and holding NaN may be refused for either, whichever block shows first
    monkeypatch.setattr(imageio, "CHECK_BLOCK_BYTES", 3000)  # a few rows a block
    for name, path in _files(tmp_path).items():
        want, got = _outcome(read_image, path), _outcome(check_image, path)
        assert (got == "read") == (want == "read"), name
        assert got == "read" or got.startswith(f"{path}: "), name


def _zero_png(path, side):
    """An RGBA PNG of side x side zeros, written row by row: a small file, a large image."""
    raw = zlib.compressobj(9)
    body = b"".join(raw.compress(b"\0" * (1 + 4 * side)) for _ in range(side)) + raw.flush()
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 6, 0, 0, 0))
                     + chunk(b"IDAT", body) + chunk(b"IEND", b""))
    return path


def test_a_small_file_of_a_large_image_is_checked_in_bounded_memory(tmp_path):
    # 6000 x 6000 RGBA: 576 MB as read_image's float32, a 100 KB file
    path = _zero_png(tmp_path / "large.png", 6000)
    assert path.stat().st_size < 200_000
    probe = ("import resource, sys; from treecore.imageio import check_image; "
             "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss; "
             "assert check_image(sys.argv[1]) == (6000, 6000, 4); "
             "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) // 1024)")
    grew_mb = int(subprocess.run([sys.executable, "-c", probe, str(path)], check=True,
                                 capture_output=True, text=True).stdout)
    assert grew_mb < 200, f"checking grew the process by {grew_mb} MB"


def test_a_file_name_that_is_not_utf8_is_an_input_error_naming_it(tmp_path):
    # an old camera's or archive's Latin-1 "été": bytes OpenImageIO's bindings cannot take
    path = tmp_path / os.fsdecode(b"\xe9t\xe9.png")
    path.write_bytes(write_image(tmp_path / "ok.png", _IMAGE).read_bytes())
    for read in (read_image, check_image):
        with pytest.raises(InputError, match=r"xe9t\\xe9\.png'?: the file name is not UTF-8"):
            read(path)
    with pytest.raises(InputError, match="the file name is not UTF-8"):
        write_image(tmp_path / os.fsdecode(b"out\xff.png"), _IMAGE)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([path.name, "ok.png"])


def test_an_image_written_to_a_full_disk_is_an_oserror_not_an_empty_file(small_disk):
    """OpenImageIO's PNG writer reports a write that found no space only in geterror(): every
    call returned True and write_image left a 0-byte PNG, which a stage published as done
    (and the API served, a cached empty preview). It is OSError ENOSPC, so that a worker
    retries it and the API answers 507."""
    import errno

    from tests.conftest import fill_disk
    from treecore.imageio import write_image

    fill_disk(small_disk)
    image = np.random.default_rng(0).random((256, 256, 4), dtype=np.float32)
    for name in ("a.png", "a.exr"):
        with pytest.raises(OSError) as caught:
            write_image(small_disk / name, image)
        assert caught.value.errno == errno.ENOSPC and name in str(caught.value)
        assert not (small_disk / name).exists()


def test_a_jpeg_or_webp_written_to_a_full_disk_is_an_oserror_and_the_process_lives(small_disk):
    """libjpeg ends the process (exit status 1, "out of disk space?") when its write falls
    short, before OpenImageIO can report it, and the WebP writer spins for ever: a worker
    would die, or hang, mid-stage. write_image must refuse them first, as OSError ENOSPC, and
    leave nothing on the disk. In a child process with a time limit, so that a regression
    fails this test rather than ending or stalling the suite."""
    import subprocess
    import sys

    from tests.conftest import fill_disk

    filler = fill_disk(small_disk)
    with open(filler, "r+b") as f:  # room for part of the image only: the write starts, then fails
        f.truncate(filler.stat().st_size - 150_000)
    code = (
        "import errno, sys, numpy as np\n"
        "from treecore.imageio import write_image\n"
        "image = np.random.default_rng(0).random((512, 512, 3), dtype=np.float32)\n"
        "try:\n"
        "    write_image(sys.argv[1], image)\n"
        "except OSError as exc:\n"
        "    print('ENOSPC' if exc.errno == errno.ENOSPC else exc, sys.argv[1] in str(exc))\n")
    for name in ("a.jpg", "b.JPEG", "c.webp"):
        done = subprocess.run([sys.executable, "-c", code, str(small_disk / name)],
                              capture_output=True, text=True, timeout=60)
        assert (done.returncode, done.stdout.strip()) == (0, "ENOSPC True"), done.stderr
        assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


def test_a_grey_jpeg_larger_than_its_pixels_is_refused_too(small_disk):
    """A JPEG is not always smaller than its raw pixels: one 8-bit grey channel of fine
    detail (noise, foliage) comes out 1.3 times its pixel bytes at OpenImageIO's default
    quality, so a disk with room for the pixels but not for the JPEG passed the check and
    libjpeg ended the process. The room asked for is the JPEG's bound, not the pixels'."""
    import subprocess
    import sys

    from tests.conftest import fill_disk

    filler = fill_disk(small_disk)
    pixels = 2048 * 2048  # bytes of the grey image below; its JPEG is about 5.4 MB
    with open(filler, "r+b") as f:
        f.truncate(filler.stat().st_size - (pixels + 400_000))
    code = (
        "import errno, sys, numpy as np\n"
        "from treecore.imageio import write_image\n"
        "image = np.random.default_rng(0).integers(0, 256, (2048, 2048), dtype=np.uint8)\n"
        "try:\n"
        "    write_image(sys.argv[1], image)\n"
        "except OSError as exc:\n"
        "    print('ENOSPC' if exc.errno == errno.ENOSPC else exc, sys.argv[1] in str(exc))\n")
    done = subprocess.run([sys.executable, "-c", code, str(small_disk / "grey.jpg")],
                          capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout.strip()) == (0, "ENOSPC True"), done.stderr
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
