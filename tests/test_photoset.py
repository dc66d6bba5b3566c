"""Loading photo sets and the camera model, against hand-computed projections."""
import json
import math

import cv2
import numpy as np
import pytest

from treecore.camera import Camera, look_at
from treecore.errors import InputError
from treecore.imageio import read_image, write_image
from treecore.photoset import load_transforms, open_photoset, read_rgba, stem


def _hand_project(world_from_cam, fx, fy, cx, cy, point):
    """Blender camera: x right, y up, looking down -z; image y grows downwards."""
    r, c = np.asarray(world_from_cam)[:3, :3], np.asarray(world_from_cam)[:3, 3]
    x, y, z = r.T @ (np.asarray(point) - c)
    return np.array([fx * x / -z + cx, fy * -y / -z + cy])


def test_nerf_synthetic_layout(lego):
    ps = open_photoset(lego)
    assert ps.kind == "nerf_synthetic" and len(ps) == 25
    meta = json.loads((lego / "transforms_train.json").read_text())
    f = 0.5 * 800 / math.tan(0.5 * meta["camera_angle_x"])
    frame = meta["frames"][0]
    cam = ps.views[0].camera
    assert cam.name == stem(frame["file_path"]) == "r_0"
    assert (cam.width, cam.height) == (800, 800)
    assert cam.fx == pytest.approx(f) and cam.cx == 400 and cam.cy == 400
    for point in ([0, 0, 0], [0.5, -0.3, 0.2], [-1, 1, 0.5]):
        px, depth = cam.project(np.array([point], float))
        assert depth[0] > 0
        np.testing.assert_allclose(px[0], _hand_project(frame["transform_matrix"], f, f, 400, 400, point),
                                   atol=1e-6)
    # the lego cameras all look at the origin: it projects to the image centre
    for v in ps.views:
        px, _ = v.camera.project(np.zeros((1, 3)))
        np.testing.assert_allclose(px[0], [400, 400], atol=2.0)


def test_rgba_gives_alpha_and_colour(lego):
    rgb, alpha = read_rgba(open_photoset(lego).views[0])
    assert rgb.shape == (800, 800, 3) and alpha.shape == (800, 800)
    assert alpha.dtype == np.float32 and 0 < alpha.mean() < 1
    assert ((alpha > 0) & (alpha < 1)).any()


def test_transforms_with_distortion_matches_opencv(fox):
    ps = open_photoset(fox)
    assert ps.kind == "transforms" and len(ps) == 67
    meta = json.loads((fox / "transforms.json").read_text())
    cam = ps.views[0].camera
    assert (cam.width, cam.height) == (1080, 1920)
    np.testing.assert_allclose(cam.distortion, [meta["k1"], meta["k2"], meta["p1"], meta["p2"]])
    rng = np.random.default_rng(1)
    pts = cam.centre + 3 * cam.forward + rng.uniform(-0.8, 0.8, (50, 3))
    px, depth = cam.project(pts)
    p = cam.cv_from_world
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(p[:, :3])[0], p[:, 3], cam.K, cam.distortion)
    np.testing.assert_allclose(px, ref.reshape(-1, 2), atol=1e-6)
    # rays through the projected pixels point back at the points
    dirs = cam.pixel_rays(px)
    expect = (pts - cam.centre) / np.linalg.norm(pts - cam.centre, axis=1, keepdims=True)
    np.testing.assert_allclose(dirs, expect, atol=1e-5)


def test_per_frame_intrinsics_override_global(tmp_path):
    img = np.zeros((20, 30, 4), np.float32)
    write_image(tmp_path / "a.png", img)
    write_image(tmp_path / "b.png", img)
    pose = np.eye(4).tolist()
    meta = {"fl_x": 10, "fl_y": 11, "cx": 15, "cy": 10, "w": 30, "h": 20,
            "frames": [{"file_path": "a.png", "transform_matrix": pose},
                       {"file_path": "b", "transform_matrix": pose, "fl_x": 40, "cx": 14}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    a, b = open_photoset(tmp_path).cameras
    assert (a.fx, a.fy, a.cx) == (10, 11, 15) and (b.fx, b.fy, b.cx) == (40, 11, 14)


def _one_frame_set(tmp_path, matrix=None, w=30, h=20, image_shape=(20, 30, 4), fname="a.png"):
    if image_shape is not None:
        write_image(tmp_path / fname, np.zeros(image_shape, np.float32))
    frame = {"file_path": "a", "transform_matrix": matrix if matrix is not None else np.eye(4).tolist()}
    meta = {"fl_x": 10, "cx": 15, "cy": 10, "w": w, "h": h, "frames": [frame]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    return tmp_path / "transforms.json"


@pytest.mark.parametrize("case, match", [
    ("missing", "not found"),
    ("size", "image is 30x20 but transforms.json says 40x20"),
    ("nan", "non-finite"),
    ("singular", "singular"),
    ("truncated", "truncated|not a readable image"),
    ("not_json", "not valid JSON"),
])
def test_bad_photo_sets_name_file_and_reason(tmp_path, case, match):
    if case == "missing":
        path = _one_frame_set(tmp_path, image_shape=None)
    elif case == "size":
        path = _one_frame_set(tmp_path, w=40)
    elif case == "nan":
        m = np.eye(4)
        m[0, 3] = np.nan
        path = _one_frame_set(tmp_path, matrix=m.tolist())
    elif case == "singular":
        m = np.eye(4)
        m[:3, :3] = 0
        path = _one_frame_set(tmp_path, matrix=m.tolist())
    elif case == "truncated":
        path = _one_frame_set(tmp_path)
        data = (tmp_path / "a.png").read_bytes()
        (tmp_path / "a.png").write_bytes(data[: len(data) // 2])
        with pytest.raises(InputError, match=match):
            read_image(tmp_path / "a.png")
        return
    else:
        path = tmp_path / "transforms.json"
        path.write_text("{frames: [")
    with pytest.raises(InputError, match=match):
        load_transforms(path)


@pytest.mark.parametrize("change, match", [
    ({"camera_angle_x": 0}, r"frame 0: 'camera_angle_x' 0.0 is not an angle in \(0, pi\)"),
    ({"camera_angle_x": "wide"}, r"'camera_angle_x' is not a number \('wide'\)"),
    ({"w": float("inf")}, r"frame 0: 'w' is not finite"),
    ({"w": -30}, r"image size -30x20 is not within"),
    ({"fl_x": [1, 2]}, r"'fl_x' is not a number"),
    ({"k1": None}, r"'k1' is not a number \(None\)"),
    ({"file_path": 7}, r"frame 0: needs a 'file_path' string"),
])
def test_malformed_camera_numbers_are_input_errors(tmp_path, change, match):
    """Every number of a transforms file is checked: no ZeroDivisionError, OverflowError or
    TypeError reaches the user (the CLI would print a traceback, the service a 500)."""
    write_image(tmp_path / "a.png", np.zeros((20, 30, 4), np.float32))
    frame = {"file_path": "a", "transform_matrix": np.eye(4).tolist()}
    meta = {"fl_x": 10, "cx": 15, "cy": 10, "w": 30, "h": 20, "frames": [frame]}
    if "camera_angle_x" in change:
        del meta["fl_x"]
    target = frame if "file_path" in change else meta
    target.update(change)
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=match):
        load_transforms(tmp_path / "transforms.json")


def test_held_out_cameras_without_images_take_their_size(tmp_path):
    meta = {"camera_angle_x": 0.7, "frames": [{"file_path": "./test/r_3", "transform_matrix": np.eye(4).tolist()}]}
    (tmp_path / "t.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="no image and no 'w'/'h'") as err:
        load_transforms(tmp_path / "t.json", require_images=False)
    assert "malformed number" not in str(err.value)  # said once, not wrapped in another error
    ps = load_transforms(tmp_path / "t.json", size=(64, 48), require_images=False)
    assert ps.views[0].camera.name == "r_3" and ps.views[0].image_path is None
    assert (ps.views[0].camera.width, ps.views[0].camera.height) == (64, 48)


def test_each_field_of_view_gives_the_focal_length_of_its_own_axis(tmp_path):
    meta = {"camera_angle_x": 0.9, "camera_angle_y": 0.5, "w": 40, "h": 20,
            "frames": [{"file_path": "a", "transform_matrix": np.eye(4).tolist()}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    (cam,) = load_transforms(tmp_path / "transforms.json", require_images=False).cameras
    assert cam.fx == pytest.approx(0.5 * 40 / math.tan(0.45), rel=1e-12)
    assert cam.fy == pytest.approx(0.5 * 20 / math.tan(0.25), rel=1e-12)


def test_plain_photos_without_cameras_is_a_clear_error(tmp_path):
    write_image(tmp_path / "a.jpg", np.zeros((8, 8, 3), np.float32))
    with pytest.raises(InputError, match="no cameras"):
        open_photoset(tmp_path)


def test_colmap_text_model_round_trip(tmp_path):
    """A COLMAP text model written by hand is read by pycolmap into our cameras."""
    cams = [look_at(f"v{k}", [3 * math.cos(k), 3 * math.sin(k), 1.0], [0, 0, 0], [0, 0, 1],
                    width=64, height=48, fov_x_rad=0.9) for k in range(3)]
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(f"1 PINHOLE 64 48 {cams[0].fx} {cams[0].fy} 32 24\n")
    lines = []
    for k, c in enumerate(cams):
        p = c.cv_from_world
        qw, qx, qy, qz = _quat(p[:, :3])
        lines.append(f"{k + 1} {qw} {qx} {qy} {qz} {p[0, 3]} {p[1, 3]} {p[2, 3]} 1 v{k}.png\n\n")
        write_image(tmp_path / "images" / f"v{k}.png", np.zeros((48, 64, 3), np.float32))
    (model / "images.txt").write_text("".join(lines))
    (model / "points3D.txt").write_text("")
    ps = open_photoset(tmp_path)
    assert ps.kind == "colmap" and [v.camera.name for v in ps.views] == ["v0", "v1", "v2"]
    for got, want in zip(ps.cameras, cams):
        np.testing.assert_allclose(got.world_from_cam, want.world_from_cam, atol=1e-9)
        assert got.fx == pytest.approx(want.fx)
    # a photo whose size disagrees with its COLMAP camera is named
    write_image(tmp_path / "images" / "v1.png", np.zeros((24, 32, 3), np.float32))
    with pytest.raises(InputError, match=r"v1.png: image is 32x24 but the COLMAP camera of v1.png says 64x48"):
        open_photoset(tmp_path)


@pytest.mark.parametrize("ext", [".txt", ".bin"])
def test_colmap_model_without_points_is_read(tmp_path, ext):
    """Only the cameras and images are used: a model whose points3D file is missing reads as
    one without points, in text and binary form, and the user's folder is left as it was."""
    import pycolmap

    write_image(tmp_path / "images" / "v0.png", np.zeros((48, 64, 3), np.float32))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 PINHOLE 64 48 60 60 32 24\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 4 1 v0.png\n\n")
    (model / "points3D.txt").write_text("")
    if ext == ".bin":
        pycolmap.Reconstruction(str(model)).write_binary(str(model))
        for f in model.glob("*.txt"):
            f.unlink()
    (model / f"points3D{ext}").unlink()
    before = sorted(f.name for f in model.iterdir())
    ps = open_photoset(tmp_path)
    assert ps.kind == "colmap" and [v.camera.name for v in ps.views] == ["v0"]
    assert ps.cameras[0].fx == pytest.approx(60.0) and ps.cameras[0].width == 64
    assert sorted(f.name for f in model.iterdir()) == before
    (model / f"images{ext}").write_bytes(b"\x01" * 7)  # broken: named, with the user's folder
    with pytest.raises(InputError, match=r"sparse/0: not a readable COLMAP model") as info:
        open_photoset(tmp_path)
    assert "treecore-colmap-" not in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("line, want", [
    ("SIMPLE_PINHOLE 64 48 50 30 20", (50, 50, 30, 20, 0, 0, 0, 0)),
    ("PINHOLE 64 48 50 55 30 20", (50, 55, 30, 20, 0, 0, 0, 0)),
    ("SIMPLE_RADIAL 64 48 50 30 20 0.01", (50, 50, 30, 20, 0.01, 0, 0, 0)),
    ("RADIAL 64 48 50 30 20 0.01 -0.002", (50, 50, 30, 20, 0.01, -0.002, 0, 0)),
    ("OPENCV 64 48 50 55 30 20 0.01 -0.002 0.001 0.0005", (50, 55, 30, 20, 0.01, -0.002, 0.001, 0.0005)),
])
def test_each_colmap_camera_model_gives_its_own_intrinsics_and_distortion(tmp_path, line, want):
    write_image(tmp_path / "images" / "v0.png", np.zeros((48, 64, 3), np.float32))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text(f"1 {line}\n")
    (model / "images.txt").write_text("1 1 0 0 0 0 0 4 1 v0.png\n\n")
    (model / "points3D.txt").write_text("")
    cam = open_photoset(tmp_path).cameras[0]   # (fx, fy, cx, cy, k1, k2, p1, p2)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion], want, rtol=1e-9, atol=1e-12)


def _quat(r):
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    if w > 1e-6:
        return w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)
    x = math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    return (r[2, 1] - r[1, 2]) / (4 * x), x, (r[0, 1] + r[1, 0]) / (4 * x), (r[0, 2] + r[2, 0]) / (4 * x)


def test_camera_rejects_bad_intrinsics():
    with pytest.raises(InputError, match="focal"):
        Camera("x", 10, 10, 0.0, 1.0, 5, 5, np.eye(4))
    with pytest.raises(InputError, match="empty"):
        Camera("x", 0, 10, 1.0, 1.0, 5, 5, np.eye(4))


def test_exr_is_linear_premultiplied_and_reads_as_srgb_straight_alpha(tmp_path):
    """EXR holds linear light with premultiplied alpha; our arrays are sRGB, straight alpha."""
    import OpenImageIO as oiio

    linear = np.zeros((2, 3, 4), np.float32)
    linear[..., 3] = 0.5
    linear[..., 0] = 0.5 * 0.2140  # linear 0.2140 (sRGB 0.5), premultiplied by alpha 0.5
    linear[1, 2] = 0.0  # fully transparent: colour 0, no division by zero
    out = oiio.ImageOutput.create(str(tmp_path / "a.exr"))
    spec = oiio.ImageSpec(3, 2, 4, oiio.HALF)
    spec.alpha_channel = 3
    out.open(str(tmp_path / "a.exr"), spec)
    out.write_image(linear)
    out.close()
    img = read_image(tmp_path / "a.exr")
    np.testing.assert_allclose(img[0, 0], [0.5, 0.0, 0.0, 0.5], atol=2e-3)
    np.testing.assert_array_equal(img[1, 2], [0, 0, 0, 0])
    # and back: write_image stores linear premultiplied, read_image restores the array
    rgba = np.random.default_rng(0).uniform(0.05, 1.0, (5, 7, 4)).astype(np.float32)
    write_image(tmp_path / "b.exr", rgba)
    raw = oiio.ImageInput.open(str(tmp_path / "b.exr"))
    stored = raw.read_image(0, 0, 0, 4, oiio.FLOAT)
    raw.close()
    srgb = rgba[..., :3]
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(stored[..., :3], lin * rgba[..., 3:], atol=1e-6)
    np.testing.assert_allclose(read_image(tmp_path / "b.exr"), rgba, atol=1e-5)
    # a float TIFF stored with straight alpha is converted to sRGB without un-premultiplying
    out = oiio.ImageOutput.create(str(tmp_path / "c.tif"))
    spec = oiio.ImageSpec(2, 2, 4, oiio.FLOAT)
    spec.alpha_channel = 3
    spec.attribute("oiio:UnassociatedAlpha", 1)
    out.open(str(tmp_path / "c.tif"), spec)
    out.write_image(np.tile(np.array([0.2140, 0.0, 0.0, 0.25], np.float32), (2, 2, 1)))
    out.close()
    np.testing.assert_allclose(read_image(tmp_path / "c.tif")[0, 0], [0.5, 0.0, 0.0, 0.25], atol=2e-3)
