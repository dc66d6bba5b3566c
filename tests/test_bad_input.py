"""Malformed inputs found by fuzzing the loaders: each is an InputError naming the problem,
never an OverflowError, RecursionError, zipfile or zlib error, KeyError or AttributeError."""
from __future__ import annotations

import io
import json
import re
import shutil
import zipfile
import zlib

import numpy as np
import pytest

from treecore.bundle import base_manifest, load_bundle, write_cells
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.imageio import read_image, write_image
from treecore.params import parse_params
from treecore.photoset import load_colmap, load_transforms, open_photoset

LONG = "x" * 300  # longer than a file name may be (ENAMETOOLONG)


def _transforms(tmp_path, frame=None, top=None, raw=None):
    write_image(tmp_path / "a.png", np.zeros((20, 30, 4), np.float32))
    meta = {"fl_x": 30, "w": 30, "h": 20,
            "frames": [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist(), **(frame or {})}]}
    meta.update(top or {})
    path = tmp_path / "transforms.json"
    path.write_bytes(raw if raw is not None else json.dumps(meta).encode())
    return path


@pytest.mark.parametrize("kw, match", [
    (dict(top={"fl_x": 10 ** 400}), "'fl_x' is not a number"),
    (dict(top={"fl_x": 1e-308}), "field of view of nearly 180 degrees"),
    (dict(frame={"transform_matrix": [[10 ** 400, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}),
     "malformed number"),
    (dict(frame={"file_path": "/"}), "is not a usable path"),
    (dict(frame={"file_path": LONG}), "is not a usable path"),
    (dict(raw=b"[" * 100_000), "JSON nested too deeply"),
    (dict(raw=b'{"frames": [' + b"1" * 5000 + b"]}"), "unreadable JSON"),
    (dict(raw=b'{"frames": "\xff"}'), "not UTF-8 text"),
    (dict(raw=b'{"frames": []}'), r"transforms\.json: its 'frames' list is empty"),
    (dict(frame={"transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, float("nan")], [0, 0, 0, 1]]}),
     r"transforms\.json: frame 0: camera 'a': non-finite value"),
    (dict(frame={"transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [1, 1e-9, 0, 0], [0, 0, 0, 1]]}),
     r"transforms\.json: frame 0: camera 'a': its pose \(camera-to-world matrix\) is singular"),
    (dict(frame={"transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]]}),
     r"transforms\.json: frame 0: camera 'a': its pose \(camera-to-world matrix\) has a reflection"),
    # the file's own word, not the internal world_from_cam
    (dict(frame={"transform_matrix": [[1, 0, 0], [0, 1, 0]]}),
     r"transforms\.json: frame 0: transform_matrix has shape \(2, 3\), expected 4 rows of 4"),
])
def test_malformed_transforms(tmp_path, kw, match):
    with pytest.raises(InputError, match=match):
        load_transforms(_transforms(tmp_path, **kw))


def test_a_scaled_rotation_is_a_pose_at_any_scale(tmp_path):
    """Some exporters scale the rotation: any uniform scale is re-orthonormalised away."""
    for scale in (1e-3, 1.0, 1e3):
        pose = np.diag([scale, scale, scale, 1.0])
        pose[:3, 3] = [0, 0, 4]
        cam = load_transforms(_transforms(tmp_path, frame={"transform_matrix": pose.tolist()})).cameras[0]
        np.testing.assert_allclose(cam.world_from_cam[:3, :3], np.eye(3), atol=1e-12)


def test_over_long_paths_and_sizes(tmp_path):
    with pytest.raises(InputError, match="not a usable path"):
        open_photoset(tmp_path / LONG)
    with pytest.raises(InputError, match="not a usable path"):
        read_image(tmp_path / (LONG + ".png"))
    with pytest.raises(InputError, match="not a usable bundle path"):
        load_bundle(tmp_path / LONG)
    (tmp_path / "t.json").write_text(json.dumps(
        {"fl_x": 30, "frames": [{"file_path": "zz.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(InputError, match="exceeds 1000000 px"):
        load_transforms(tmp_path / "t.json", size=(10 ** 12, 20), require_images=False)


def test_images_with_more_than_four_channels(tmp_path):
    import OpenImageIO as oiio

    path = tmp_path / "five.tif"
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(4, 3, 5, oiio.UINT8))
    out.write_image(np.zeros((3, 4, 5), np.uint8))
    out.close()
    with pytest.raises(InputError, match="5 channels"):
        read_image(path)


def _png_chunks(data: bytes) -> list[bytes]:
    """The chunks of a PNG file's bytes, each whole (length, type, data, CRC)."""
    chunks, pos = [], 8
    while pos < len(data):
        end = pos + 12 + int.from_bytes(data[pos:pos + 4], "big")
        chunks.append(data[pos:end])
        pos = end
    return chunks


def _chunk(kind: bytes, body: bytes, crc_off: int = 0) -> bytes:
    crc = (zlib.crc32(kind + body) ^ crc_off).to_bytes(4, "big")
    return len(body).to_bytes(4, "big") + kind + body + crc


def _noise_png(path, split_idat: bool = False) -> bytes:
    """A 64 x 64 RGBA PNG of noise at ``path`` (its image data in two IDAT chunks if asked)."""
    write_image(path, np.random.default_rng(0).random((64, 64, 4)).astype(np.float32))
    data = path.read_bytes()
    if split_idat:
        chunks = _png_chunks(data)
        idat = b"".join(c[8:-4] for c in chunks if c[4:8] == b"IDAT")
        rest = [c for c in chunks if c[4:8] not in (b"IDAT", b"IEND")]
        data = data[:8] + b"".join(rest) + _chunk(b"IDAT", idat[:4000]) + _chunk(b"IDAT", idat[4000:]) \
            + _chunk(b"IEND", b"")
    return data


def _cut_between_idats(data: bytes) -> bytes:
    chunks = _png_chunks(data)
    second = max(k for k, c in enumerate(chunks) if c[4:8] == b"IDAT")
    return data[:8] + b"".join(chunks[:second])


@pytest.mark.parametrize("damage, why", [
    (lambda b: b[:3000], "ends at byte 3000, inside its 'IDAT' chunk"),
    (_cut_between_idats, "ends at byte .*, before its image data does"),
    (lambda b: b[:2000] + bytes([b[2000] ^ 4]) + b[2001:], "'IDAT' chunk at byte .* fails its CRC"),
    (lambda b: b[:8], "ends at byte 8, before its image data does"),
])
def test_a_damaged_png_is_one_line_naming_it(tmp_path, capfd, damage, why):
    """A cut or damaged PNG is one error line that names the file once and says what is
    wrong (the CLI prints it after 'treecore run: error:'), and nothing else reaches stderr:
    libpng would print a line of its own, and OpenImageIO report it in three."""
    path = tmp_path / "cut.png"
    path.write_bytes(damage(_noise_png(path, split_idat=True)))
    capfd.readouterr()
    with pytest.raises(InputError, match=f"cut.png: image is truncated or corrupt \\(.*{why}") as info:
        read_image(path)
    assert "\n" not in str(info.value) and str(info.value).count("cut.png") == 1
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("change", [
    lambda c: [x for x in c if x[4:8] != b"IEND"],                                  # no IEND
    lambda c: c[:1] + [_chunk(b"tEXt", b"Comment\x00hi", crc_off=1)] + c[1:],       # bad CRC, ancillary
    lambda c: c[:-1] + [_chunk(b"tEXt", b"Comment\x00hi")[:10]],                    # cut after the image
    lambda c: c + [b"trailing bytes"],
])
def test_png_damage_that_libpng_reads_past_still_reads(tmp_path, change):
    """As libpng: a missing IEND, a bad CRC in an ancillary chunk and anything after the
    image data do not stop a PNG from reading, with the same pixels."""
    path = tmp_path / "a.png"
    data = _noise_png(path, split_idat=True)
    want = read_image(path)
    path.write_bytes(data[:8] + b"".join(change(_png_chunks(data))))
    np.testing.assert_array_equal(read_image(path), want)


def test_a_corrupt_jpeg_is_one_line_naming_it(tmp_path, capfd):
    path = tmp_path / "cut.jpg"
    write_image(path, np.random.default_rng(0).random((64, 64, 3)).astype(np.float32))
    path.write_bytes(path.read_bytes()[:1500])
    capfd.readouterr()
    with pytest.raises(InputError, match="cut.jpg: image is truncated or corrupt") as info:
        read_image(path)
    assert "\n" not in str(info.value) and str(info.value).count("cut.jpg") == 1
    assert capfd.readouterr().err == ""


@pytest.mark.parametrize("images, match", [
    (b"1 1 0 0 0 0 0 3 1 v\xff.png\n\n", "not UTF-8"),
    (("1 1 0 0 0 0 0 3 1 " + "a" * 300 + ".png\n\n").encode(), "not a usable path"),
    (b"1 1 0 0 0 0 0 3 1 ../../a.png\n\n", "leaves the image folder"),
    (b"1 1 0 0 0 0 0 3 1 /etc/a.png\n\n", "leaves the image folder"),
    (b"1 1 0 0 0 0 0 3 1 \\etc\\a.png\n\n", "leaves the image folder"),
    (b"1 1 0 0 0 0 0 3 1 C:\\a.png\n\n", "leaves the image folder"),
    (b"1 1 0 0 0 0 0 3 1 a.png\n\n2 1 0 0 0 0 0 4 1 a.png\n\n", "two images are named"),
])
def test_malformed_colmap_image_names(tmp_path, images, match):
    write_image(tmp_path / "a.png", np.zeros((20, 30, 3), np.float32))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 PINHOLE 30 20 30 30 15 10\n")
    (model / "points3D.txt").write_text("")
    (model / "images.txt").write_bytes(images)
    with pytest.raises(InputError, match=match):
        load_colmap(model, tmp_path)


@pytest.fixture
def bundle_parts(tmp_path):
    """A valid two-cell bundle's manifest (dict), cells.npz bytes and arrays, and a writer."""
    grid = Grid(np.zeros(3), 2.0, 2, np.array([[0, 0, 0], [1, 1, 1]], np.int32), np.array([0.5, 0.5], np.float32))
    cams = [look_at("v", [3, 0, 1], [0, 0, 0], [0, 0, 1], width=30, height=20, fov_x_rad=0.9)]
    manifest = json.loads(json.dumps(base_manifest(grid, cams)))
    folder = tmp_path / "bundle"
    folder.mkdir()
    cells = write_cells(folder, grid, np.zeros((2, 3), np.float32)).read_bytes()
    with np.load(io.BytesIO(cells)) as f:
        arrays = {k: f[k] for k in f.files}

    def write(man=None, raw=None, cells_bytes=None, **array_changes):
        (folder / "manifest.json").write_bytes(raw if raw is not None else json.dumps(man or manifest).encode())
        if array_changes:
            np.savez(folder / "cells.npz", **{**arrays, **array_changes})
        else:
            (folder / "cells.npz").write_bytes(cells if cells_bytes is None else cells_bytes)
        return folder

    assert len(load_bundle(write()).grid) == 2
    return manifest, cells, write


def _changed(manifest, path, value):
    out = json.loads(json.dumps(manifest))
    node = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


@pytest.mark.parametrize("case, match", [
    ("manifest_list", "a manifest is a JSON object"),
    ("manifest_not_utf8", "not UTF-8"),
    ("manifest_deep", "nested too deeply"),
    ("side_huge", "malformed manifest"),
    ("side_zero", r"scene_box \(min \[0, 0, 0\], side 0\) is not within 1e\+12 scene units of "
                  r"the origin with a side of 1e-06 to 1e\+12"),
    ("min_nan", "scene_box needs a finite 3-vector corner and a finite side"),
    ("min_text", "scene_box needs a finite 3-vector corner and a finite side"),  # not 3 digits
    ("level_99", "not an integer in 1..5"),
    ("level_inf", "not an integer in 1..5"),
    ("view_w_inf", "malformed manifest"),
    ("view_focal_huge", "malformed manifest"),
    ("up_text", "manifest 'up' must be a non-zero 3-vector"),
    ("cells_truncated", "unreadable cell arrays"),
    ("cells_empty", "unreadable cell arrays"),
    ("cells_flipped_byte", "unreadable cell arrays"),
    ("cells_not_npy", "unreadable cell arrays|numeric arrays"),
    ("colour_text", "numeric arrays"),
    ("opacity_nan", "opacity must lie in"),
    ("coords_shape", "shapes coords"),
    ("coords_outside", "outside the level-2 grid"),
    ("coords_scalar", "numeric arrays"),
    ("up_overflowing", "manifest 'up' must be a non-zero 3-vector"),
])
def test_malformed_bundles(bundle_parts, case, match):
    manifest, cells, write = bundle_parts
    flipped = bytearray(cells)
    flipped[60] ^= 0xFF
    not_npy = io.BytesIO()
    with zipfile.ZipFile(not_npy, "w") as zf:
        for k in ("coords", "opacity", "colour"):
            zf.writestr(k + ".npy", b"x")
    folder = {
        "manifest_list": lambda: write(raw=b"[]"),
        "manifest_not_utf8": lambda: write(raw=b'{"format": "\xff"}'),
        "manifest_deep": lambda: write(raw=b"[" * 100_000),
        "side_huge": lambda: write(_changed(manifest, ["scene_box", "side"], 10 ** 400)),
        "side_zero": lambda: write(_changed(manifest, ["scene_box", "side"], 0)),
        "min_nan": lambda: write(_changed(manifest, ["scene_box", "min"], [float("nan")] * 3)),
        "min_text": lambda: write(_changed(manifest, ["scene_box", "min"], "000")),
        "level_99": lambda: write(_changed(manifest, ["grid", "level"], 99)),
        "level_inf": lambda: write(_changed(manifest, ["grid", "level"], float("inf"))),
        "view_w_inf": lambda: write(_changed(manifest, ["views", 0, "w"], float("inf"))),
        "view_focal_huge": lambda: write(_changed(manifest, ["views", 0, "fl_x"], 10 ** 400)),
        "up_text": lambda: write(_changed(manifest, ["up"], "abc")),
        "cells_truncated": lambda: write(cells_bytes=cells[: len(cells) // 2]),
        "cells_empty": lambda: write(cells_bytes=b""),
        "cells_flipped_byte": lambda: write(cells_bytes=bytes(flipped)),
        "cells_not_npy": lambda: write(cells_bytes=not_npy.getvalue()),
        "colour_text": lambda: write(colour=np.array(["x", "y"])),
        "opacity_nan": lambda: write(opacity=np.full(2, np.nan, np.float32)),
        "coords_shape": lambda: write(coords=np.zeros((2, 2), np.int32)),
        "coords_outside": lambda: write(coords=np.array([[0, 0, 0], [9, 0, 0]], np.int32)),
        "coords_scalar": lambda: write(coords=np.int32(0)),
        "up_overflowing": lambda: write(_changed(manifest, ["up"], [1e308, 1e308, 0.0])),
    }[case]()
    with pytest.raises(InputError, match=match) as info:
        load_bundle(folder)
    assert "InputError:" not in str(info.value)  # our own message, not re-wrapped


@pytest.mark.parametrize("data, match", [
    ({"reconstruct": {"grid": {"box_min": [0, 0, 0]}}}, "give both box_min and box_max"),
    ({"reconstruct": {"grid": {"box_min": [-1e308] * 3, "box_max": [1e308] * 3}}}, "finite extent"),
    ({"reconstruct": {"grid": {"box_min": [0, 0, 0], "box_max": [1, 0, 1]}}}, "must exceed box_min"),
    ({"calibrate": {"max_image_size": 10 ** 400}}, "calibrate.max_image_size"),
    ({"calibrate": {"seed": -1}}, "calibrate.seed"),
    ({"reconstruct": {"grid": {"box_min": [0, 0, 0], "box_max": [1e-30] * 3}}}, r"must lie in \[1e-06"),
    # a far box: refused before any work, not by write_cells at the end of a run
    ({"reconstruct": {"grid": {"box_min": [2e12, 0, 0], "box_max": [2e12 + 1e6, 1, 1]}}},
     r"box_min, box_max: their cube \(min \[2e\+12, -499999\.5, -499999\.5\], side 1000000\) is not "
     r"within 1e\+12 scene units of the origin"),
    ({"matte": {"bg_threshold": 1e308}}, "matte.bg_threshold"),
    ({"calibrate": {"target_size": 1e308}}, "calibrate.target_size"),
    ({"reconstruct": {"tolerance": 1e308}}, "reconstruct.tolerance"),
    # a suffix that no file name can take: a ValueError in the matte stage (the service's
    # internal_error), or an OSError 'File name too long' retried as transient, then gave_up
    ({"matte": {"trimap_suffix": "/../x"}}, "matte.trimap_suffix"),
    ({"matte": {"trimap_suffix": "a" * 300}}, "matte.trimap_suffix"),
    ({"matte": {"trimap_suffix": ""}}, "matte.trimap_suffix"),  # every photo would be a trimap
])
def test_parameters_out_of_any_sensible_range(data, match):
    with pytest.raises(InputError, match=match):
        parse_params(data)


def test_colmap_names_with_backslashes_are_subfolders(tmp_path):
    write_image(tmp_path / "sub" / "a.png", np.zeros((20, 30, 3), np.float32))
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (model / "cameras.txt").write_text("1 PINHOLE 30 20 30 30 15 10\n")
    (model / "points3D.txt").write_text("")
    (model / "images.txt").write_bytes(b"1 1 0 0 0 0 0 3 1 sub\\a.png\n\n")
    ps = load_colmap(model, tmp_path)
    assert ps.views[0].image_path == tmp_path / "sub" / "a.png" and ps.views[0].camera.name == "a"


def _damaged_copy(bundle_dir, tmp_path, case):
    """A copy of a textured bundle with one kind of damage a hand edit or a cut copy makes."""
    folder = tmp_path / "bundle"
    shutil.copytree(bundle_dir, folder)
    mpath = folder / "manifest.json"
    m = json.loads(mpath.read_text())
    tex, lod = m["textures"], m["lod"]
    if case == "texture_size_0":
        tex["texture_size"] = 0
    elif case == "columns_missing":
        del tex["rgb"]["columns"]
    elif case == "columns_wrong":
        tex["rgb"]["columns"] += 2
    elif case == "files_null":
        tex["rgb"]["files"] = None
    elif case == "folder_number":
        tex["folder"] = 5
    elif case == "views_doubled":
        m["views"] = m["views"] * 2
    elif case == "lod_truncated":
        level = folder / lod["levels"][1]["cells_file"]
        level.write_bytes(level.read_bytes()[: level.stat().st_size // 2])
    elif case == "lod_texel_px_text":
        lod["texel_px"] = "abc"
    elif case == "lod_parent_outside":
        path = folder / lod["levels"][0]["parents"]
        with np.load(path) as f:
            parent = f["parent"].copy()
        parent[0] = 10 ** 6
        np.savez(path, parent=parent)
    mpath.write_text(json.dumps(m))
    return folder


TEXTURE_DAMAGE = ["texture_size_0", "columns_missing", "columns_wrong", "files_null", "folder_number",
                  "views_doubled"]
LOD_DAMAGE = ["lod_truncated", "lod_texel_px_text", "lod_parent_outside"]


@pytest.mark.parametrize("case", TEXTURE_DAMAGE + LOD_DAMAGE)
def test_damaged_textured_bundles_are_input_errors_naming_them(tiny_bundle_dir, tmp_path, case):
    """render, export and view refuse a bundle whose textures or levels of detail disagree
    with its manifest: an InputError that names the bundle, never a raw exception."""
    from treecore.export_gltf import export_glb
    from treecore.lod import render_lod
    from treecore.render import render_bundle
    from treecore.render.billboards import _PACKED_CACHE
    from treecore.viewer.data import viewer_data

    folder = _damaged_copy(tiny_bundle_dir, tmp_path, case)
    _PACKED_CACHE.clear()
    bundle = load_bundle(folder)
    calls = [lambda: render_lod(bundle, bundle.cameras[0]), lambda: viewer_data(folder)]
    if case in TEXTURE_DAMAGE:
        calls += [lambda: render_bundle(bundle, bundle.cameras[0], guide=0.0),
                  lambda: export_glb(folder, tmp_path / "tree.glb")]
    for call in calls:
        with pytest.raises(InputError) as info:
            call()
        assert str(folder) in str(info.value)
    assert not (tmp_path / "tree.glb").exists()


def test_a_bundle_with_an_opaque_cell_still_renders_by_its_levels(tiny_bundle_dir, tmp_path):
    """The level checks take t in [0, 1], as a bundle's opacity may be 1 (t = 0)."""
    from treecore.lod import render_lod

    folder = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_dir, folder)
    with np.load(folder / "cells.npz") as f:
        arrays = {k: f[k].copy() for k in f.files}
    arrays["opacity"][0] = 1.0
    np.savez(folder / "cells.npz", **arrays)
    bundle = load_bundle(folder)
    assert bundle.grid.t.min() == 0.0
    assert np.isfinite(render_lod(bundle, bundle.cameras[0])).all()


def test_a_runs_warnings_name_the_photo_folder_not_the_jobs_link_to_it(tmp_path, monkeypatch, caplog):
    """fox: "WARNING treecore.stages: /tmp/.foxb.work-vm-1-ab/input: 1 of 67 views hold no
    foreground" named a hidden folder the run deleted, not the folder the user gave."""
    import logging
    from types import SimpleNamespace

    from treecore import cli, stages

    def run(name, job, params, progress):
        logging.getLogger("treecore.stages").warning("%s: a view is left out", job / "input")
        return SimpleNamespace(name=name)

    monkeypatch.setattr(stages, "run", run)
    monkeypatch.setattr(stages, "record", lambda job, result: None)
    (tmp_path / "photos").mkdir()
    (tmp_path / "job").mkdir()
    with caplog.at_level(logging.WARNING):
        cli._run_stages(tmp_path / "job", tmp_path / "photos", None, quiet=True)
    messages = [r.getMessage() for r in caplog.records]
    assert messages and all(m == f"{tmp_path / 'photos'}: a view is left out" for m in messages)
    logging.getLogger("treecore.stages").warning("%s: after the run", "x")  # the filter is gone
    assert caplog.records[-1].args == ("x",)


def test_a_runs_errors_after_calibration_name_the_photo_as_the_user_gave_it(tmp_path, monkeypatch, caplog):
    """A calibrated frame's file_path leads from the job's calibrate/ folder to the photo
    (``calibrate/../../../photos/a.jpg``): an error of the matte stage named
    "/tmp/.b.work-vm-1-ab/calibrate/../../../photos/a.trimap.png", a folder the run deleted,
    not "photos/a.trimap.png"."""
    import logging
    import os

    from treecore import cli, stages
    from treecore.errors import InputError

    def run(name, job, params, progress):
        photo = job / "calibrate" / os.path.relpath(os.path.realpath(job / "input"),
                                                    os.path.realpath(job / "calibrate")) / "a.jpg"
        logging.getLogger("treecore.stages").warning("%s: a view is left out", photo)
        raise InputError(f"{photo.with_name('a.trimap.png')}: trimap is 320x240 but its photo is 640x480")

    monkeypatch.setattr(stages, "run", run)
    (tmp_path / "photos").mkdir()
    (tmp_path / "work" / "job").mkdir(parents=True)
    with caplog.at_level(logging.WARNING), pytest.raises(InputError) as raised:
        cli._run_stages(tmp_path / "work" / "job", tmp_path / "photos", None, quiet=True)
    assert str(raised.value) == f"{tmp_path / 'photos' / 'a.trimap.png'}: trimap is 320x240 but its photo is 640x480"
    assert [r.getMessage() for r in caplog.records] == [f"{tmp_path / 'photos' / 'a.jpg'}: a view is left out"]


def test_the_renaming_filter_lets_a_malformed_log_call_through_to_its_handler():
    """A library's "%d files" % "many" raised out of the filter (filters run outside the
    handler's own error handling) and stopped the run; the handler reports it instead."""
    import logging

    from treecore.cli import _Renamed

    bad = logging.LogRecord("somelib", logging.WARNING, __file__, 1, "%d files", ("many",), None)
    assert _Renamed({"/job/input": "/photos"}).filter(bad) is True
    assert (bad.msg, bad.args) == ("%d files", ("many",))   # left for the handler to report
    good = logging.LogRecord("x", logging.WARNING, __file__, 1, "%s: 50%% left out", ("/job/input/a",), None)
    assert _Renamed({"/job/input": "/photos"}).filter(good) and good.getMessage() == "/photos/a: 50% left out"


def _escaping_copy(bundle_dir, tmp_path, case):
    """A copy of a textured bundle (tmp_path / "bundle") whose manifest, or a link in it, leads
    an atlas name out of the bundle to a valid copy of the same file (tmp_path / "outside"),
    so that only the confinement can refuse it; returns (folder, entry key, bad name)."""
    folder, outside = tmp_path / "bundle", tmp_path / "outside"
    shutil.copytree(bundle_dir, folder)
    shutil.copytree(folder / "textures", outside)
    mpath = folder / "manifest.json"
    m = json.loads(mpath.read_text())
    tex, level = m["textures"], m["lod"]["levels"][1]["textures"]
    if case == "file_absolute":
        key, name = "textures.rgb.files[0]", str(outside / tex["rgb"]["files"][0])
        tex["rgb"]["files"][0] = name
    elif case == "file_dotdot":
        key, name = "textures.alpha.files[0]", "../../outside/" + tex["alpha"]["files"][0]
        tex["alpha"]["files"][0] = name
    elif case == "folder_absolute":
        key, name = "textures.folder", str(outside)
        tex["folder"] = name
    elif case == "folder_dotdot":
        key, name = "textures.folder", "../outside"
        tex["folder"] = name
    elif case == "lod_file_dotdot":
        shutil.copy(folder / level["folder"] / level["rgb"]["files"][0], outside / "lod_rgb.png")
        key, name = "lod.levels[1].textures.rgb.files[0]", "../../../../outside/lod_rgb.png"
        level["rgb"]["files"][0] = name
    elif case == "lod_folder_dotdot":
        shutil.copytree(folder / level["folder"], outside / "lod")
        key, name = "lod.levels[1].textures.folder", "../outside/lod"
        level["folder"] = name
    elif case == "file_link_out":  # a plain name, but a link that leads out
        key, name = "textures.rgb.files[0]", tex["rgb"]["files"][0]
        (folder / "textures" / name).unlink()
        (folder / "textures" / name).symlink_to(outside / name)
    mpath.write_text(json.dumps(m))
    return folder, key, name


ESCAPES = ["file_absolute", "file_dotdot", "folder_absolute", "folder_dotdot", "lod_file_dotdot",
           "lod_folder_dotdot", "file_link_out"]


@pytest.mark.parametrize("case", ESCAPES)
def test_atlas_names_that_leave_the_bundle_are_refused(tiny_bundle_dir, tmp_path, case):
    """The reviewer's D6: an absolute atlas name, a '../' one, a folder outside or a link out
    was followed: render and export read the file (a GLB embedded it), view served it. Each
    reader now refuses it with an InputError naming the manifest, the entry and the name."""
    from treecore.export_gltf import export_glb
    from treecore.lod import read_lod
    from treecore.render import render_bundle
    from treecore.render.billboards import _PACKED_CACHE
    from treecore.viewer.data import viewer_data

    folder, key, name = _escaping_copy(tiny_bundle_dir, tmp_path, case)
    _PACKED_CACHE.clear()
    bundle = load_bundle(folder)
    calls = {"read_lod": lambda: read_lod(bundle), "view": lambda: viewer_data(folder),
             "export --lod 1": lambda: export_glb(folder, tmp_path / "tree.glb", lod=1, view_dependent=True)}
    if not case.startswith("lod_"):
        calls.update({"render": lambda: render_bundle(bundle, bundle.cameras[0], guide=0.0),
                      "export": lambda: export_glb(folder, tmp_path / "tree.glb", view_dependent=True)})
    for what, call in calls.items():
        with pytest.raises(InputError) as info:
            call()
        message = str(info.value)
        assert message.startswith(f"{folder / 'manifest.json'}: {key} {name!r}"), (what, message)
    assert not (tmp_path / "tree.glb").exists()


@pytest.mark.parametrize("change, match", [
    (lambda t: t["table"].update(rgb_slot=t["table"]["rgb_slot"][:-1]), "unreadable packing table"),
    (lambda t: t.update(n_views=99), "unreadable packing table"),
    (lambda t: t.update(texture_size=0), r"unreadable packing table \(texture_size"),
    (lambda t: t["table"]["rgb_slot"][0].__setitem__(0, 10 ** 6), "points outside the atlases"),
])
def test_a_bad_packing_table_names_its_manifest_entry(tiny_bundle_dir, tmp_path, change, match):
    """The reviewer's D5: "<bundle>/textures: unreadable packing table (...)", but since
    bundle version 2 the table is in manifest.json, not in the textures folder."""
    from treecore.lod import read_lod
    from treecore.render import render_bundle
    from treecore.render.billboards import _PACKED_CACHE

    folder = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_dir, folder)
    mpath = folder / "manifest.json"
    for key in ("textures", "lod.levels[1].textures"):
        m = json.loads((tiny_bundle_dir / "manifest.json").read_text())
        change(m["textures"] if key == "textures" else m["lod"]["levels"][1]["textures"])
        mpath.write_text(json.dumps(m))
        _PACKED_CACHE.clear()
        bundle = load_bundle(folder)
        call = (lambda: render_bundle(bundle, bundle.cameras[0], guide=0.0)) if key == "textures" \
            else (lambda: read_lod(bundle))
        with pytest.raises(InputError, match=rf"^{re.escape(str(mpath))}: {re.escape(key)}: .*{match}"):
            call()


@pytest.mark.parametrize("entry", ["parents", "cells_file"])
def test_an_unreadable_lod_file_is_named(tiny_bundle_dir, tmp_path, entry):
    """The reviewer's D5: a cut lod/level_3.npz gave "<bundle>: unreadable LOD levels (File
    is not a zip file)", which file left to guess. A name that leaves the bundle is refused
    as the atlas names are."""
    from treecore.lod import read_lod

    folder = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_dir, folder)
    mpath = folder / "manifest.json"
    m = json.loads(mpath.read_text())
    k = 0 if entry == "parents" else 1
    path = folder / m["lod"]["levels"][k][entry]
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match=rf"^{re.escape(str(path))}: unreadable LOD level file, "
                                         rf"lod\.levels\[{k}\]\.{entry} \(BadZipFile"):
        read_lod(load_bundle(folder))
    shutil.copy(tiny_bundle_dir / path.relative_to(folder), tmp_path / "outside.npz")
    m["lod"]["levels"][k][entry] = "../outside.npz"
    mpath.write_text(json.dumps(m))
    with pytest.raises(InputError, match=rf"^{re.escape(str(mpath))}: lod\.levels\[{k}\]\.{entry} "
                                         rf"'\.\./outside\.npz' is not a relative path"):
        read_lod(load_bundle(folder))


def test_photos_beside_cameras_that_do_not_name_them_are_named_in_a_warning(tmp_path, caplog):
    """A folder calibrated in place (``treecore calibrate F --out F``) and given more photos
    afterwards: the run used the photos its transforms.json names and left the others out
    without a word."""
    import logging

    from treecore import stages

    _transforms(tmp_path)
    write_image(tmp_path / "b.png", np.zeros((20, 30, 4), np.float32))
    write_image(tmp_path / "b.trimap.png", np.zeros((20, 30), np.float32))   # not a photo
    with caplog.at_level(logging.WARNING, logger="treecore.stages"):
        stages._warn_of_photos_without_cameras(tmp_path)
    assert [r.getMessage() for r in caplog.records] == [
        f"{tmp_path}: 1 photo(s) that its cameras do not name are not used: b.png (calibrate "
        "the folder again to use them)"]
    caplog.clear()
    (tmp_path / "b.png").unlink()
    with caplog.at_level(logging.WARNING, logger="treecore.stages"):
        stages._warn_of_photos_without_cameras(tmp_path)
    assert caplog.records == []


def test_photos_beside_those_in_images_or_left_unregistered_are_named_as_such(tmp_path, caplog):
    """A set whose photos live in images/ (instant-ngp, COLMAP) got no word of a photo added
    there; a photo that the calibration could not register (its transforms.json lists it)
    was called one to calibrate again, which cannot help."""
    import logging

    from treecore import stages

    (tmp_path / "images").mkdir()
    for name in ("a", "b", "c"):
        write_image(tmp_path / "images" / f"{name}.png", np.zeros((20, 30, 4), np.float32))
    meta = {"fl_x": 30, "w": 30, "h": 20, "treecore": {"unregistered": ["b.png"]},
            "frames": [{"file_path": "images/a.png", "transform_matrix": np.eye(4).tolist()}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    (tmp_path / "job").mkdir()
    (tmp_path / "job" / "input").symlink_to(tmp_path)       # as a run sees it
    with caplog.at_level(logging.WARNING, logger="treecore.stages"):
        stages._warn_of_photos_without_cameras(tmp_path / "job" / "input")
    assert [r.getMessage() for r in caplog.records] == [
        f"{tmp_path / 'job' / 'input'}: 1 photo(s) did not register when it was calibrated and are "
        "not used: b.png",
        f"{tmp_path / 'job' / 'input'}: 1 photo(s) that its cameras do not name are not used: "
        "images/c.png (calibrate the folder again to use them)"]
