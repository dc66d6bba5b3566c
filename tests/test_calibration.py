"""Calibration by structure from motion (paper §4): pycolmap on a plain folder of photos."""
from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import work_left_by_a_stopped_process
from treecore.calibration import calibrate_folder, match_pairs, normalise_scene
from treecore.camera import Camera, look_at
from treecore.errors import CalibrationError, InputError
from treecore.imageio import write_image
from treecore.params import CalibrateParams
from treecore.photoset import load_transforms

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _kermit() -> Path:
    path = DATA / "kermit"
    if not path.is_dir():
        pytest.skip(f"third-party data {path} is absent (it lives beside the checkout, not in it)")
    return path


def test_kermit_registers_and_its_transforms_load_back(tmp_path):
    photos = _kermit()
    calls = []
    start = time.perf_counter()
    report = calibrate_folder(photos, tmp_path / "calib", CalibrateParams(),
                              progress=lambda done, total: calls.append((done, total)))
    seconds = time.perf_counter() - start
    assert seconds < 60
    assert report["total"] == 11 and report["registered"] >= 8  # Bundler registered 9
    assert report["matching"] == "exhaustive" and report["pairs"] == 55
    assert 0 < report["mean_reprojection_px"] < 2.0
    assert set(report["seconds"]) >= {"extract", "match", "map", "total"}
    done = [d for d, _ in calls]
    assert done == sorted(done) and calls[-1] == (33, 33)
    # nerfstudio transforms.json, file_path relative to its own folder: it loads as it is
    meta = json.loads((tmp_path / "calib" / "transforms.json").read_text())
    assert {"fl_x", "fl_y", "cx", "cy", "w", "h", "k1"} <= set(meta)  # one shared camera
    assert all(not Path(f["file_path"]).is_absolute() for f in meta["frames"])
    photoset = load_transforms(tmp_path / "calib" / "transforms.json")
    assert len(photoset) == report["registered"]
    assert all(v.image_path.resolve().parent == photos.resolve() for v in photoset.views)
    assert (tmp_path / "calib" / "sparse" / "0").is_dir()
    assert not list((tmp_path / "calib").glob(".calibrate.tmp*"))
    # normalised: +Z up in the images, cameras a few units from the scene at the origin
    cams = photoset.cameras
    ups = np.array([c.world_from_cam[:3, 1] for c in cams])
    assert (ups @ [0, 0, 1]).mean() > 0.5
    dist = np.array([np.linalg.norm(c.centre) for c in cams])
    assert 0.5 < np.median(dist) < 20
    # the cameras see the origin
    pixels, depth = zip(*(c.project(np.zeros((1, 3))) for c in cams))
    assert all(d[0] > 0 for d in depth)
    inside = [0 <= p[0, 0] <= c.width and 0 <= p[0, 1] <= c.height for p, c in zip(pixels, cams)]
    assert np.mean(inside) > 0.8


def test_kermit_stored_sideways_with_its_exif_tag_calibrates_upright(tmp_path):
    """Each photo stored turned left with EXIF orientation 6, as a phone stores a portrait
    shot: pycolmap works on the stored pixels, and the scene still comes out +Z up as the
    photos are shown."""
    import OpenImageIO as oiio

    from treecore.bundle import estimate_up
    from treecore.camera import display_axes
    from treecore.imageio import image_orientation, read_image
    from treecore.photoset import view_orientations

    sideways = tmp_path / "sideways"
    sideways.mkdir()
    for path in sorted(_kermit().glob("*.jpg")):
        stored = np.ascontiguousarray(np.rot90(read_image(path, uint8=True), k=1))
        spec = oiio.ImageSpec(stored.shape[1], stored.shape[0], stored.shape[2], oiio.UINT8)
        spec.attribute("Orientation", 6)
        out = oiio.ImageOutput.create(str(sideways / path.name))
        out.open(str(sideways / path.name), spec)
        out.write_image(stored)
        out.close()
    assert image_orientation(sideways / "kermit000.jpg") == 6
    report = calibrate_folder(sideways, tmp_path / "calib", CalibrateParams())
    assert report["registered"] >= 8
    photoset = load_transforms(tmp_path / "calib" / "transforms.json")
    cams = photoset.cameras
    assert (cams[0].width, cams[0].height) == (480, 640)  # the stored pixels, not turned
    shown_up = np.array([display_axes(c, 6)[1] for c in cams])
    assert (shown_up @ [0, 0, 1]).mean() > 0.5  # as the upright photos give (test above)
    # and the bundle's up (previews, viewer, GLB) reads the tags from the photos too
    assert estimate_up(cams, view_orientations(photoset.views)) @ [0, 0, 1] > 0.9


def test_photos_named_with_spaces_or_hashes_and_webp_photos_register(tmp_path):
    """COLMAP's pair list splits a line at spaces and skips one starting with '#': photos
    named "Photo 1.jpg" or "#3.jpg" were never matched, and the run failed or left them out
    with a warning about overlap. pycolmap decodes no WebP: a set of them ended in a
    traceback (IndexError), or a WebP photo was dropped as featureless. COLMAP now sees
    stand-ins (links, a WebP as PNG) and the model and transforms.json name the photos."""
    import cv2
    import pycolmap

    odd = tmp_path / "odd"
    odd.mkdir()
    names = []
    for k, path in enumerate(sorted(_kermit().glob("*.jpg"))):
        name = (f"Photo {k}.webp" if k < 4 else f"#{k}.jpg" if k % 2 else f"IMG {k} (copy).jpg")
        if name.endswith(".webp"):
            assert cv2.imwrite(str(odd / name), cv2.imread(str(path)))
        else:
            shutil.copy(path, odd / name)
        names.append(name)
    report = calibrate_folder(odd, tmp_path / "calib", CalibrateParams())
    assert report["total"] == 11 and report["registered"] >= 10, report
    meta = json.loads((tmp_path / "calib" / "transforms.json").read_text())
    assert {Path(f["file_path"]).name for f in meta["frames"]} <= set(names)
    model = pycolmap.Reconstruction(str(tmp_path / "calib" / "sparse" / "0"))
    assert {image.name for image in model.images.values()} <= set(names)
    photoset = load_transforms(tmp_path / "calib" / "transforms.json")
    assert {v.image_path.name for v in photoset.views} <= set(names)
    assert any(v.image_path.suffix == ".webp" for v in photoset.views)


def test_photos_named_alike_but_for_their_extension_are_refused_before_any_work(tmp_path):
    """``kermit000.jpg`` beside ``kermit000.png`` (an edited copy; renders written into the
    photo folder) calibrated, and the run failed only after the structure from motion,
    naming a transforms.json in a deleted work folder; ``treecore calibrate`` wrote a
    transforms.json that treecore itself refused. Both are now refused at once, naming the
    photos, and nothing is written."""
    photos = tmp_path / "photos"
    shutil.copytree(_kermit(), photos)
    shutil.copy(photos / "kermit005.jpg", photos / "kermit000.png")
    shutil.copy(photos / "kermit006.jpg", photos / "kermit001.TIF")
    with pytest.raises(InputError, match=r"photos share a name but for their extension: "
                                         r"kermit000.jpg and kermit000.png; kermit001.TIF and "
                                         r"kermit001.jpg"):
        calibrate_folder(photos, tmp_path / "calib", CalibrateParams())
    assert not (tmp_path / "calib").exists()


def test_photos_a_calibration_passes_over_are_named_in_a_warning(tmp_path, caplog):
    """Photos in a subfolder beside those at the top, and a photo name that links to
    nothing, were left out without a word."""
    photos = tmp_path / "photos"
    (photos / "more").mkdir(parents=True)
    for k, path in enumerate(sorted(_kermit().glob("*.jpg"))):
        shutil.copy(path, photos / ("more" if k >= 8 else "") / path.name)
    (photos / "gone.jpg").symlink_to(tmp_path / "nothing.jpg")
    (photos / "bundle").mkdir()                       # treecore's own output: not counted
    shutil.copy(photos / "kermit000.jpg", photos / "bundle" / "preview.jpg")
    (photos / "bundle" / "manifest.json").write_text("{}")
    with caplog.at_level("WARNING", logger="treecore.calibration"):
        calibrate_folder(photos, tmp_path / "calib", CalibrateParams())
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert f"{photos}: calibrating 8 photos; passed over, links to nothing: gone.jpg" in warnings
    assert (f"{photos}: calibrating the 8 photos in it; its subfolder more holds 3 more, not used "
            "(a photo set is one flat folder)") in warnings


def test_a_stand_in_is_a_hard_link_or_a_copy_where_symbolic_links_fail(tmp_path, monkeypatch):
    """COLMAP's stand-ins were symbolic links only: on a file system without them (exFAT,
    some network shares) calibration failed with EPERM naming a deleted work folder."""
    import os

    from treecore import calibration

    (tmp_path / "a.jpg").write_bytes(b"photo")

    def refuse(*args, **kwargs):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "symlink", refuse)
    calibration._stand_in(tmp_path / "a.jpg", tmp_path / "linked.jpg")
    assert (tmp_path / "linked.jpg").stat().st_ino == (tmp_path / "a.jpg").stat().st_ino
    monkeypatch.setattr(os, "link", refuse)
    calibration._stand_in(tmp_path / "a.jpg", tmp_path / "copied.jpg")
    assert (tmp_path / "copied.jpg").read_bytes() == b"photo"
    assert not (tmp_path / "copied.jpg").is_symlink()


def test_one_photo_is_an_input_error(tmp_path):
    photos = _kermit()
    (tmp_path / "one").mkdir()
    shutil.copy(photos / "kermit000.jpg", tmp_path / "one")
    with pytest.raises(InputError, match="only kermit000.jpg.*at least 3 photos"):
        calibrate_folder(tmp_path / "one", tmp_path / "out")
    (tmp_path / "none").mkdir()
    with pytest.raises(InputError, match="no photos"):
        calibrate_folder(tmp_path / "none", tmp_path / "out")
    with pytest.raises(InputError, match="no such photo folder"):
        calibrate_folder(tmp_path / "missing", tmp_path / "out")


def test_a_folder_whose_photos_are_in_a_subfolder_says_which(tmp_path):
    """`treecore run DIR` with the photos in DIR/images (and no cameras): the error points
    at the subfolder instead of saying only "no photos"."""
    for k in range(3):
        write_image(tmp_path / "set" / "images" / f"p{k}.png", np.full((8, 8, 3), 0.5, np.float32))
    (tmp_path / "set" / "notes").mkdir()
    with pytest.raises(InputError, match=r"set: no photos; calibration needs at least 3 photos .*; its "
                                         r"subfolder images holds 3 photo\(s\): give that folder$"):
        calibrate_folder(tmp_path / "set", tmp_path / "out")
    (tmp_path / "flat").mkdir()
    with pytest.raises(InputError, match=r"\(20-30 around it\)$"):  # no subfolder: no hint
        calibrate_folder(tmp_path / "flat", tmp_path / "out")


def test_fewer_photos_than_can_register_is_an_input_error_saying_so(tmp_path):
    """Two good photos can never reach min_registered (3): said before any feature is
    extracted, not blamed on features ("0 of 2 photos have almost no image features")."""
    photos = _kermit()
    (tmp_path / "two").mkdir()
    for name in ("kermit000.jpg", "kermit001.jpg"):
        shutil.copy(photos / name, tmp_path / "two")
    with pytest.raises(InputError, match=r"only kermit000.jpg, kermit001.jpg; calibration needs "
                                         r"at least 3 photos"):
        calibrate_folder(tmp_path / "two", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # a lower min_registered lets two photos through to structure from motion
    try:
        calibrate_folder(tmp_path / "two", tmp_path / "out", CalibrateParams(min_registered=2))
    except CalibrationError as exc:
        assert "almost no image features" not in str(exc)


def test_identical_photos_are_an_input_error(tmp_path):
    photos = _kermit()
    (tmp_path / "same").mkdir()
    for k in range(4):
        shutil.copy(photos / "kermit003.jpg", tmp_path / "same" / f"copy{k}.jpg")
    with pytest.raises(InputError, match="all 4 photos are identical copies of copy0.jpg"):
        calibrate_folder(tmp_path / "same", tmp_path / "out")


def test_photos_of_nothing_are_a_calibration_error(tmp_path):
    (tmp_path / "grey").mkdir()
    for k in range(5):
        write_image(tmp_path / "grey" / f"grey{k}.png", np.full((120, 160, 3), 0.3 + 0.1 * k,
                                                                np.float32))
    left = work_left_by_a_stopped_process(tmp_path / "out" / "calibrate")  # as a killed calibration leaves it
    (left / "model").mkdir()
    with pytest.raises(CalibrationError, match=r"5 of 5 photos have almost no image features.*"
                                               r"grey0.png, grey1.png"):
        calibrate_folder(tmp_path / "grey", tmp_path / "out")
    assert list((tmp_path / "out").iterdir()) == []  # that one deleted, this one's own too
    # textured but unrelated photos: features, no matches
    (tmp_path / "noise").mkdir()
    rng = np.random.default_rng(0)
    for k in range(4):
        write_image(tmp_path / "noise" / f"n{k}.png", rng.random((120, 160, 3)).astype(np.float32))
    with pytest.raises(CalibrationError, match="n0.png|no pair|registered"):
        calibrate_folder(tmp_path / "noise", tmp_path / "out")
    assert not (tmp_path / "out" / "transforms.json").exists()


def test_an_unreadable_photo_is_named(tmp_path):
    (tmp_path / "bad").mkdir()
    write_image(tmp_path / "bad" / "a.png", np.zeros((8, 8, 3), np.float32))
    (tmp_path / "bad" / "b.jpg").write_bytes(b"definitely not a jpeg")
    with pytest.raises(InputError, match="b.jpg"):
        calibrate_folder(tmp_path / "bad", tmp_path / "out")


def test_truncated_photos_are_named_before_any_feature_is_extracted(tmp_path):
    """A photo cut short (an interrupted copy) has a valid header: it is decoded whole up
    front, so the error says which files are truncated instead of 'almost no image features'
    after pycolmap read what was left of them; every bad file is named at once."""
    photos = _kermit()
    (tmp_path / "cut").mkdir()
    for k in range(3):
        shutil.copy(photos / f"kermit00{k}.jpg", tmp_path / "cut")
    for name in ("kermit001.jpg", "kermit002.jpg"):
        data = (photos / name).read_bytes()
        (tmp_path / "cut" / name).write_bytes(data[:len(data) // 3])
    with pytest.raises(InputError, match=r"2 of 3 photos cannot be read: .*kermit001.jpg: image is "
                                         r"truncated or corrupt.*kermit002.jpg: image is truncated"):
        calibrate_folder(tmp_path / "cut", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_match_pairs_exhaustive_then_sequential_ring():
    names = [f"{k:03d}.jpg" for k in range(20)]
    pairs, kind = match_pairs(names, CalibrateParams(exhaustive_up_to=20))
    assert kind == "exhaustive" and len(pairs) == 190
    params = CalibrateParams(exhaustive_up_to=10, sequential_overlap=3)
    pairs, kind = match_pairs(names, params)
    assert kind == "sequential"
    assert len(set(pairs)) == len(pairs) and all(a < b for a, b in pairs)
    assert ("000.jpg", "001.jpg") in pairs and ("000.jpg", "003.jpg") in pairs
    assert ("000.jpg", "004.jpg") in pairs and ("000.jpg", "016.jpg") in pairs  # 2**k jumps
    assert ("000.jpg", "019.jpg") in pairs and ("002.jpg", "019.jpg") in pairs  # ring closes
    assert ("000.jpg", "005.jpg") not in pairs
    open_ring = match_pairs(names, params.model_copy(update={"sequential_loop": False}))[0]
    assert ("000.jpg", "019.jpg") not in open_ring


def test_normalise_scene_recovers_up_centre_and_size():
    rng = np.random.default_rng(0)
    cams = [look_at(f"c{k}", [4 * math.cos(a), 4 * math.sin(a), 1.2], [0, 0, 0.2], [0, 0, 1],
                    width=64, height=48, fov_x_rad=0.8)
            for k, a in enumerate(np.linspace(0, 2 * math.pi, 16, endpoint=False))]
    points = rng.normal([0, 0, 0.2], [0.4, 0.4, 0.6], (500, 3))
    sfm_cams, sfm_points, sfm_from_true = _in_an_sfm_frame(cams, points)
    new_from_sfm = normalise_scene(sfm_cams, sfm_points, target_size=2.0)
    new_from_true = new_from_sfm @ sfm_from_true
    scale = np.cbrt(np.linalg.det(new_from_true[:3, :3]))
    rot_new = new_from_true[:3, :3] / scale
    np.testing.assert_allclose(rot_new @ [0, 0, 1], [0, 0, 1], atol=1e-6)  # up is +Z
    pts = points @ new_from_true[:3, :3].T + new_from_true[:3, 3]
    lo, hi = np.percentile(pts, 5, axis=0), np.percentile(pts, 95, axis=0)
    np.testing.assert_allclose(0.5 * (lo + hi), 0, atol=1e-6)
    assert abs(np.max(hi - lo) - 2.0) < 1e-6
    first = new_from_true @ np.append(cams[0].centre, 1)
    assert abs(math.atan2(first[1], first[0]) + math.pi / 2) < 0.05  # camera 0 on the -Y side


def test_transforms_json_keeps_each_cameras_own_intrinsics(tmp_path):
    """Cameras of two sizes and focal lengths: what they share goes to the top level, the
    rest to each frame, and the file loads back to the same cameras."""
    from treecore.calibration import _transforms_json

    cams = [look_at("a", [4, 0, 0], [0, 0, 0], [0, 0, 1], width=64, height=48, fov_x_rad=0.8),
            look_at("b", [0, 4, 1], [0, 0, 0], [0, 0, 1], width=64, height=48, fov_x_rad=0.6),
            look_at("c", [-4, 0, 1], [0, 0, 0], [0, 0, 1], width=48, height=64, fov_x_rad=0.6)]
    meta = _transforms_json(cams, ["a.png", "b.png", "c.png"], np.eye(4), [])
    assert meta["camera_model"] == "OPENCV" and "fl_x" not in meta and meta["k1"] == 0
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    back = load_transforms(tmp_path / "transforms.json", require_images=False).cameras
    assert [c.name for c in back] == ["a", "b", "c"]
    for cam, got in zip(cams, back):
        assert (got.width, got.height) == (cam.width, cam.height)
        np.testing.assert_allclose([got.fx, got.fy, got.cx, got.cy], [cam.fx, cam.fy, cam.cx, cam.cy], rtol=1e-12)
        np.testing.assert_allclose(got.world_from_cam, cam.world_from_cam, atol=1e-12)


def _in_an_sfm_frame(cams, points):
    """(cameras, points, sfm_from_true): the scene moved by an arbitrary similarity (a
    rotation, scale 3.7 and a shift), as SfM would return it."""
    angle = 0.7
    rot = np.array([[1, 0, 0], [0, math.cos(angle), -math.sin(angle)],
                    [0, math.sin(angle), math.cos(angle)]]) @ \
        np.array([[math.cos(1.1), -math.sin(1.1), 0], [math.sin(1.1), math.cos(1.1), 0], [0, 0, 1]])
    sfm_from_true = np.eye(4)
    sfm_from_true[:3, :3] = 3.7 * rot
    sfm_from_true[:3, 3] = [5.0, -2.0, 9.0]
    sfm_cams = []
    for c in cams:
        m = sfm_from_true @ c.world_from_cam
        m[:3, :3] /= 3.7
        sfm_cams.append(Camera(c.name, c.width, c.height, c.fx, c.fy, c.cx, c.cy, m))
    return sfm_cams, points @ sfm_from_true[:3, :3].T + sfm_from_true[:3, 3], sfm_from_true


def test_cameras_on_a_vertical_arc_take_up_from_the_photos_not_from_their_plane():
    """Six upright photos on an arc from 30 degrees below to 50 above the tree: their centres
    span a vertical plane, whose normal is 90 degrees from the photos' up; up is then the
    photos' mean up vector."""
    rng = np.random.default_rng(0)
    cams = [look_at(f"c{k}", [4 * math.cos(e), 0.0, 4 * math.sin(e) + 0.2], [0, 0, 0.2], [0, 0, 1],
                    width=64, height=48, fov_x_rad=0.8)
            for k, e in enumerate(np.radians(np.linspace(-30, 50, 6)))]
    sfm_cams, sfm_points, sfm_from_true = _in_an_sfm_frame(cams, rng.normal([0, 0, 0.2], [0.4, 0.4, 0.6], (500, 3)))
    new_from_true = normalise_scene(sfm_cams, sfm_points) @ sfm_from_true
    rot = new_from_true[:3, :3] / np.cbrt(np.linalg.det(new_from_true[:3, :3]))
    mean_up = np.sum([c.world_from_cam[:3, 1] for c in cams], axis=0)
    np.testing.assert_allclose(rot @ (mean_up / np.linalg.norm(mean_up)), [0, 0, 1], atol=1e-6)


def test_background_points_far_from_the_cameras_focus_do_not_move_the_centre_or_size():
    """The tree's 500 points and 300 of a background wall beyond the ring (farther from the
    cameras' common focus than 0.9 x the camera distance): centre and size are the tree's."""
    rng = np.random.default_rng(0)
    cams = [look_at(f"c{k}", [4 * math.cos(a), 4 * math.sin(a), 1.2], [0, 0, 0.2], [0, 0, 1],
                    width=64, height=48, fov_x_rad=0.8)
            for k, a in enumerate(np.linspace(0, 2 * math.pi, 16, endpoint=False))]
    points = rng.normal([0, 0, 0.2], [0.4, 0.4, 0.6], (500, 3))
    wall = rng.uniform(-1, 1, (300, 3)) + [12.0, 3.0, 0.0]
    sfm_cams, sfm_points, sfm_from_true = _in_an_sfm_frame(cams, np.concatenate([points, wall]))
    new_from_true = normalise_scene(sfm_cams, sfm_points, target_size=2.0) @ sfm_from_true
    pts = points @ new_from_true[:3, :3].T + new_from_true[:3, 3]
    lo, hi = np.percentile(pts, 5, axis=0), np.percentile(pts, 95, axis=0)
    np.testing.assert_allclose(0.5 * (lo + hi), 0, atol=1e-6)
    assert abs(np.max(hi - lo) - 2.0) < 1e-6


def test_cli_calibrate_into_the_photo_folder_keeps_every_photo(tmp_path):
    from treecore.cli import main

    folder = tmp_path / "kermit"
    shutil.copytree(_kermit(), folder)
    before = sorted(p.name for p in folder.iterdir())
    assert main(["calibrate", str(folder), "--out", str(folder)]) == 0
    after = sorted(p.name for p in folder.iterdir())
    assert set(before) <= set(after)  # nothing of the user's was removed
    assert set(after) - set(before) == {"transforms.json", "sparse", "manifest.json"}
    photoset = load_transforms(folder / "transforms.json")
    assert all(v.image_path.parent == folder for v in photoset.views)


def test_a_job_reads_its_calibration_with_new_and_old_relative_paths(tmp_path):
    """The calibrate stage's transforms.json names photos relative to itself (../input/a.png);
    one written by an earlier treecore (relative to input/) still loads, so no queued job is lost."""
    from treecore import stages

    job = tmp_path / "job"
    (job / "input").mkdir(parents=True)
    (job / "calibrate").mkdir()
    for name in ("a", "b"):
        write_image(job / "input" / f"{name}.png", np.zeros((20, 30, 4), np.float32))
    for prefix in ("../input/", ""):
        frames = [{"file_path": f"{prefix}{n}.png", "transform_matrix": np.eye(4).tolist()} for n in "ab"]
        (job / "calibrate" / "transforms.json").write_text(
            json.dumps({"fl_x": 30, "w": 30, "h": 20, "frames": frames}))
        photoset = stages.load_photoset(job)
        assert [v.image_path.resolve() for v in photoset.views] == \
            [(job / "input" / f"{n}.png").resolve() for n in "ab"]


def test_calibration_file_paths_survive_a_symlinked_output_folder(tmp_path):
    """The OS follows '..' after resolving symlinks, so the relative path is taken between
    resolved folders: calib -> deep/a/calib still finds ../../../photos/a.png."""
    from treecore.calibration import _path_from

    (tmp_path / "photos").mkdir()
    write_image(tmp_path / "photos" / "a.png", np.zeros((20, 30, 4), np.float32))
    (tmp_path / "deep" / "a" / "calib").mkdir(parents=True)
    (tmp_path / "calib").symlink_to(tmp_path / "deep" / "a" / "calib", target_is_directory=True)
    rel = _path_from(tmp_path / "calib", tmp_path / "photos" / "a.png")
    (tmp_path / "calib" / "transforms.json").write_text(json.dumps(
        {"fl_x": 30, "w": 30, "h": 20, "frames": [{"file_path": rel, "transform_matrix": np.eye(4).tolist()}]}))
    view = load_transforms(tmp_path / "calib" / "transforms.json").views[0]
    assert view.image_path.resolve() == (tmp_path / "photos" / "a.png").resolve()
    assert _path_from(tmp_path / "photos", tmp_path / "photos" / "a.png") == "a.png"


@pytest.mark.parametrize("fail_at", ["sparse", "manifest", "transforms"])
def test_a_calibration_stopped_while_publishing_leaves_files_of_one_run(tmp_path, monkeypatch, fail_at):
    """Whenever publishing stops, every file in the output folder comes from one run:
    transforms.json (which says "done") is never beside a model it was not made from."""
    import treecore.calibration as calibration
    from treecore.jsonio import write_json

    out = tmp_path / "calib"
    (out / "sparse" / "0").mkdir(parents=True)
    (out / "sparse" / "0" / "cameras.txt").write_text("old")
    write_json(out / "manifest.json", {"run": "old"})
    write_json(out / "transforms.json", {"run": "old"})
    model = tmp_path / "work" / "model"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("new")

    def replace_dir(src, final):
        if fail_at == "sparse":
            raise OSError("disk full")
        calibration_replace_dir(src, final)

    def write(path, data):
        if Path(path).name == f"{fail_at}.json":
            raise OSError("disk full")
        write_json(path, data)

    calibration_replace_dir = calibration.replace_dir
    monkeypatch.setattr(calibration, "replace_dir", replace_dir)
    monkeypatch.setattr(calibration, "write_json", write)
    with pytest.raises(OSError, match="disk full"):
        calibration._publish(out, model, {"run": "new"}, {"run": "new"})
    runs = {p.name: json.loads(p.read_text())["run"] for p in out.glob("*.json")}
    runs["sparse"] = (out / "sparse" / "0" / "cameras.txt").read_text()
    assert "transforms.json" not in runs
    assert set(runs.values()) == {"old" if fail_at == "sparse" else "new"}, runs
    assert sorted(p.name for p in out.rglob(".*")) == []

    monkeypatch.undo()
    model.mkdir(exist_ok=True)
    (model / "cameras.txt").write_text("newer")
    calibration._publish(out, model, {"run": "newer"}, {"run": "newer"})
    assert [json.loads((out / n).read_text())["run"] for n in ("manifest.json", "transforms.json")] == ["newer"] * 2
    assert (out / "sparse" / "0" / "cameras.txt").read_text() == "newer"


def test_photos_under_other_extensions_are_named_when_too_few_remain(tmp_path):
    """An iPhone's .heic photos are not read: the error says so, naming them."""
    write_image(tmp_path / "k0.png", np.random.default_rng(0).random((64, 64, 3)).astype(np.float32))
    for k in (1, 2):
        shutil.copy(tmp_path / "k0.png", tmp_path / f"k{k}.heic")
    (tmp_path / "notes.txt").write_text("taken at noon")
    with pytest.raises(InputError, match=r"only k0.png; .*passed over, by their extension: "
                                         r"k1.heic, k2.heic \(photos end in one of .png, .jpg"):
        calibrate_folder(tmp_path, tmp_path / "out")


def test_the_warning_of_photos_passed_over_names_their_folder(tmp_path, caplog):
    """"calibrating 11 photos; passed over, by their extension: IMG_1.HEIC" named no folder."""
    import logging

    from treecore.calibration import _check_photos

    rng = np.random.default_rng(0)
    for k in (0, 1):
        write_image(tmp_path / f"k{k}.png", rng.random((64, 64, 3)).astype(np.float32))
    shutil.copy(tmp_path / "k0.png", tmp_path / "IMG_1.HEIC")
    with caplog.at_level(logging.WARNING, logger="treecore.calibration"):
        assert [p.name for p in _check_photos(tmp_path)] == ["k0.png", "k1.png"]
    (message,) = [r.getMessage() for r in caplog.records]
    assert message.startswith(f"{tmp_path}: calibrating 2 photos; passed over, by their extension: IMG_1.HEIC")
