"""Photo sets whose records or numbers no loader should take: binary COLMAP models whose
counts exceed their files, cameras beyond the scene-box limit, degenerate quaternions, frame
names that name no file. Each is an InputError naming the file, the frame or image, and the
problem."""
from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest

from treecore.camera import look_at
from treecore.errors import InputError
from treecore.imageio import write_image
from treecore.photoset import check_binary_model, load_transforms, open_photoset, read_colmap_model


def _text_model(tmp_path, images="1 1 0 0 0 0 0 4 1 v0.png\n\n", cameras="1 PINHOLE 64 48 60 60 32 24\n"):
    """A COLMAP text model in tmp_path/sparse/0 beside images/v0.png (64 x 48)."""
    write_image(tmp_path / "images" / "v0.png", np.zeros((48, 64, 3), np.float32))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True, exist_ok=True)
    (model / "cameras.txt").write_text(cameras)
    (model / "images.txt").write_text(images)
    (model / "points3D.txt").write_text("")
    return model


def _binary_model(tmp_path):
    """The text model written as pycolmap writes binary ones (rigs, cameras, frames, images,
    points3D .bin), the text files removed."""
    import pycolmap

    model = _text_model(tmp_path)
    pycolmap.Reconstruction(str(model)).write_binary(str(model))
    for f in model.glob("*.txt"):
        f.unlink()
    return model


def _patch(path, offset, fmt, value):
    data = bytearray(path.read_bytes())
    struct.pack_into(fmt, data, offset, value)
    path.write_bytes(bytes(data))


# offsets in the one-camera, one-image model: the header's count is 8 bytes; an image record
# is id, qvec, tvec, camera id (64 bytes), then "v0.png\0", then its points2D count
@pytest.mark.parametrize("part, offset, fmt, value, match", [
    ("images", 79, "<Q", 2 ** 26, r"images\.bin: image 1 \(id 1, 'v0\.png'\) declares 67108864 points2D, "
                                   r"which take at least 1610612736 bytes, but 0 are left"),
    ("images", 0, "<Q", 2 ** 62, r"images\.bin: the header declares 4611686018427387904 images"),
    ("cameras", 0, "<Q", 2 ** 62, r"cameras\.bin: the header declares 4611686018427387904 cameras"),
    ("cameras", 12, "<i", 999, r"cameras\.bin: camera 1 \(id 1\) has the unknown camera model id 999"),
    ("frames", 72, "<I", 2 ** 31, r"frames\.bin: frame 1 declares 2147483648 data ids"),
    ("rigs", 12, "<I", 2 ** 31, r"rigs\.bin: rig 1 declares 2147483648 sensors"),
])
def test_binary_model_counts_beyond_the_file_are_refused_before_pycolmap(tmp_path, part, offset, fmt,
                                                                          value, match):
    """The reviewer's 309-byte model (an image declaring 2^26 points2D) made pycolmap take
    4 GB; every count is checked against the bytes left first, naming the file and record."""
    model = _binary_model(tmp_path)
    assert len(open_photoset(tmp_path).views) == 1
    _patch(model / f"{part}.bin", offset, fmt, value)
    start = time.perf_counter()
    with pytest.raises(InputError, match=rf"sparse/0: not a readable COLMAP model \({match}") as info:
        read_colmap_model(model)
    assert time.perf_counter() - start < 1.0 and "\n" not in str(info.value)


def test_binary_points_and_cut_files_are_refused(tmp_path):
    model = _binary_model(tmp_path)
    point = struct.pack("<Q3d3Bd", 7, 0.0, 0.0, 0.0, 1, 2, 3, 0.5)
    (model / "points3D.bin").write_bytes(struct.pack("<Q", 1) + point + struct.pack("<Q", 2 ** 40))
    with pytest.raises(InputError, match=r"points3D\.bin: point 1 declares 1099511627776 track elements"):
        read_colmap_model(model)
    (model / "points3D.bin").write_bytes(struct.pack("<Q", 1) + point + struct.pack("<QiI", 1, 1, 0))
    check_binary_model(model)  # one point seen once: well formed
    images = (model / "images.bin").read_bytes()
    for cut in (0, 5, 40, 75, len(images) - 1):
        (model / "images.bin").write_bytes(images[:cut])
        with pytest.raises(InputError, match=r"images\.bin: (the file ends inside (the header|image 1 "
                                             r"\(id 1, 'v0\.png'\))|the header declares 1 images)"):
            read_colmap_model(model)


def test_binary_model_walk_is_linear_and_takes_valid_models(tmp_path):
    """300 images of 10,000 points2D each (72 MB) are checked in well under a second; the
    models pycolmap writes (rigs of several sensors, frames, tracks) pass unchanged."""
    import pycolmap

    head = np.zeros(1, np.dtype([("id", "<i4"), ("q", "<f8", 4), ("t", "<f8", 3), ("cam", "<i4")]))
    head["q"][0, 0], head["cam"] = 1.0, 1
    points = np.zeros((10_000, 3), "<f8").tobytes()
    records = [head.tobytes() + f"v{k}.png\0".encode() + struct.pack("<Q", 10_000) + points
               for k in range(300)]
    (tmp_path / "images.bin").write_bytes(struct.pack("<Q", 300) + b"".join(records))
    (tmp_path / "cameras.bin").write_bytes(struct.pack("<QiiQQ4d", 1, 1, 1, 64, 48, 60, 60, 32, 24))
    start = time.perf_counter()
    check_binary_model(tmp_path)
    assert time.perf_counter() - start < 0.5

    options = pycolmap.SyntheticDatasetOptions(num_rigs=2, num_cameras_per_rig=2, num_frames_per_rig=3,
                                               num_points3D=50, num_points2D_without_point3D=4)
    synthetic = tmp_path / "synthetic"
    synthetic.mkdir()
    pycolmap.synthesize_dataset(options).write_binary(str(synthetic))
    check_binary_model(synthetic)
    rec = read_colmap_model(synthetic)
    assert rec.num_images() == 12 and rec.num_points3D() == 50


@pytest.mark.parametrize("quaternion", ["0 0 0 0", "1e-9 0 0 0"])
def test_a_zero_quaternion_is_refused_naming_the_model_file_and_image(tmp_path, quaternion):
    _text_model(tmp_path, images=f"1 {quaternion} 0 0 4 1 v0.png\n\n")
    with pytest.raises(InputError, match=r"sparse/0/images\.txt: image 1 \('v0\.png'\): the rotation "
                                         r"quaternion \(QW QX QY QZ\) .* has norm .*: not a rotation"):
        open_photoset(tmp_path)


def test_an_unnormalised_quaternion_is_normalised(tmp_path):
    """COLMAP normalises quaternions: (0.5, 0.5, 0, 0) is a quarter turn about x, as (1, 1, 0, 0) / sqrt 2."""
    _text_model(tmp_path, images="1 0.5 0.5 0 0 0 0 4 1 v0.png\n\n")
    got = open_photoset(tmp_path).cameras[0].world_from_cam
    _text_model(tmp_path, images=f"1 {0.5 ** 0.5} {0.5 ** 0.5} 0 0 0 0 4 1 v0.png\n\n")
    want = open_photoset(tmp_path).cameras[0].world_from_cam
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(np.abs(got[:3, :3]), [[1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-12)


def test_colmap_camera_errors_name_the_model_file(tmp_path):
    _text_model(tmp_path, cameras="1 PINHOLE 64 48 -60 60 32 24\n")
    with pytest.raises(InputError, match=r"sparse/0/cameras\.txt: camera 1 of image 'v0\.png': camera "
                                         r"'v0': focal lengths must be positive"):
        open_photoset(tmp_path)
    _text_model(tmp_path, images="1 1 0 0 0 1e39 0 4 1 v0.png\n\n")
    with pytest.raises(InputError, match=r"sparse/0/images\.txt: image 1 \('v0\.png'\): camera 'v0' lies "
                                         r"at \(-1e\+39, 0, -4\), beyond 1e\+12 scene units"):
        open_photoset(tmp_path)
    _text_model(tmp_path, images="1 1 0 0 0 0 0 4 1 sub/..png\n\n")
    with pytest.raises(InputError, match=r"images\.txt: image 1 \('sub/\.\.png'\): the image name "
                                         r"'sub/\.\.png' is not a usable path"):
        open_photoset(tmp_path)


def _transforms(tmp_path, frames):
    cam = look_at("c", [0, -4, 1], [0, 0, 0], [0, 0, 1], width=32, height=32, fov_x_rad=0.8)
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({"fl_x": cam.fx, "w": 32, "h": 32, "frames": [
        {"file_path": "a", "transform_matrix": cam.world_from_cam.tolist(), **frame} for frame in frames]}))
    return path, cam


@pytest.mark.parametrize("file_path", ["", ".", "..", "./", "train/..", "...png"])
def test_frames_whose_path_names_no_file_are_refused(tmp_path, file_path):
    """A frame named "" or ".." rendered to ``r/.png`` or ``r/...png`` (the reviewer's d10)."""
    path, _ = _transforms(tmp_path, [{"file_path": "r_0"}, {"file_path": file_path}])
    with pytest.raises(InputError, match=rf"transforms\.json: frame 1: file_path '{file_path}' is not a "
                                         r"usable path: it names no image file"):
        load_transforms(path, require_images=False)


def test_cameras_beyond_the_box_limit_are_refused_naming_the_frame(tmp_path):
    """Every translation x 1e39 (finite) once ran to a bundle with size=inf (the reviewer's d3)."""
    _, cam = _transforms(tmp_path, [{}])
    far = cam.world_from_cam.copy()
    far[:3, 3] *= 1e39
    path, _ = _transforms(tmp_path, [{"file_path": "r_0"},
                                     {"file_path": "r_1", "transform_matrix": far.tolist()}])
    with pytest.raises(InputError, match=r"transforms\.json: frame 1: camera 'r_1' lies at \(0, -4e\+39, "
                                         r"1e\+39\), beyond 1e\+12 scene units from the origin"):
        load_transforms(path, require_images=False)
    far[:3, 3] = [0, -9e11, 0]  # within the limit
    path, _ = _transforms(tmp_path, [{"file_path": "r_1", "transform_matrix": far.tolist()}])
    assert load_transforms(path, require_images=False).cameras[0].centre[1] == -9e11


@pytest.mark.parametrize("scale, refused", [((2.0, 2.0, 2.0), False), ((1.0, 1.0, 1.005), False),
                                            ((1.0, 1.0, 1.5), True), ((1.0, 0.5, 1.0), True)])
def test_a_rotation_scaled_unevenly_is_not_a_pose(tmp_path, scale, refused):
    """Evenly scaled rotations (some exporters) are poses; a sheared or squashed one was
    orthonormalised into a rotation nobody gave (the reviewer's d11)."""
    _, cam = _transforms(tmp_path, [{}])
    bent = cam.world_from_cam.copy()
    bent[:3, :3] = bent[:3, :3] @ np.diag(scale)
    path, _ = _transforms(tmp_path, [{"file_path": "r_1", "transform_matrix": bent.tolist()}])
    if refused:
        with pytest.raises(InputError, match=r"transforms\.json: frame 0: .*scaled unevenly"):
            load_transforms(path, require_images=False)
    else:
        got = load_transforms(path, require_images=False).cameras[0].world_from_cam[:3, :3]
        np.testing.assert_allclose(got, cam.world_from_cam[:3, :3], atol=5e-3)


def _png_claiming(path, width: int, height: int) -> None:
    """A PNG whose header claims width x height RGBA pixels, with one short IDAT: a few
    hundred bytes that a reader decoding first would hold as width x height x 16 bytes."""
    import zlib

    from tests.test_bad_input import _chunk

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr)
                     + _chunk(b"IDAT", zlib.compress(b"\0" * (1 + 4 * width))) + _chunk(b"IEND", b""))


@pytest.mark.parametrize("command", ["run", "matte"])
def test_a_photo_of_too_many_pixels_is_refused_from_its_header(tmp_path, command, capsys):
    """A 16384² PNG of 1.3 MB asked for 4 GiB and ended in a MemoryError traceback: a photo's
    pixels are counted from its header against MAX_PHOTO_PIXELS before it is decoded."""
    from treecore.cli import main
    from treecore.params import MAX_PHOTO_PIXELS

    photos = tmp_path / "photos"
    frames = []
    for k in range(3):
        cam = look_at(f"v{k}", [3 * np.cos(k), 3 * np.sin(k), 1.0], [0, 0, 0], [0, 0, 1], width=64, height=64,
                      fov_x_rad=0.7)
        frames.append({**cam.to_json(), "file_path": f"v{k}.png"})
        write_image(photos / f"v{k}.png", np.full((64, 64, 4), 0.5, np.float32))
    _png_claiming(photos / "v1.png", 9000, 9000)
    del frames[1]["w"], frames[1]["h"]                     # its size: the image's
    assert 9000 * 9000 > MAX_PHOTO_PIXELS
    (photos / "transforms.json").write_text(json.dumps({"frames": frames}))
    out = tmp_path / "out"
    assert main([command, str(photos), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"v1.png: 9000x9000 pixels, more than {MAX_PHOTO_PIXELS:,} a photo" in err, err
    assert not out.exists() or not any(out.iterdir())
