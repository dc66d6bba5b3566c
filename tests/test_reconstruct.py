"""End to end on the synthetic tree: held-out alpha within a bound we can justify."""
import json
import re
from pathlib import Path
import subprocess
import sys

import cv2
import numpy as np
import pytest

from treecore.metrics import alpha_mae
from treecore.opacity import reconstruct
from treecore.params import GridParams, ReconstructParams
from treecore.photoset import load_transforms, read_rgba
from treecore.render import render_volume


def _load(path, split):
    ps = load_transforms(path / f"transforms_{split}.json")
    rgba = [read_rgba(v) for v in ps.views]
    return ps.cameras, [a for _, a in rgba], [c for c, _ in rgba]


def _cell_resolution_floor(alpha, cell_px):
    """MAE of the best image a grid of cell_px-pixel cells could show: alpha box-filtered
    to the cell footprint and interpolated back. No per-cell model can beat it by much."""
    h, w = alpha.shape
    small = cv2.resize(alpha, (max(1, round(w / cell_px)), max(1, round(h / cell_px))),
                       interpolation=cv2.INTER_AREA)
    return float(np.abs(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR) - alpha).mean())


def test_held_out_alpha_close_to_the_cell_resolution_floor(tree128):
    cams, alphas, colours = _load(tree128, "train")
    level = 3
    rec = reconstruct(cams, alphas, colours, ReconstructParams(grid=GridParams(level=level)))
    assert len(rec.grid) > 50
    test_cams, test_alphas, _ = _load(tree128, "test")
    cell_px = test_cams[0].fx * rec.grid.cell_size / np.linalg.norm(test_cams[0].centre)
    for cam, alpha in zip(test_cams, test_alphas):
        img = render_volume(rec.grid, rec.colour, cam)
        assert np.isfinite(img).all()
        mae = alpha_mae(img, alpha)
        floor = _cell_resolution_floor(alpha, cell_px)
        # within 15% of the floor (measured: 0.97x, 0.88x, 0.90x of it), and far better than nothing
        print(f"held-out alpha MAE {mae:.4f}, cell-resolution floor {floor:.4f}")
        assert mae <= 1.15 * floor + 0.003, (mae, floor)
        assert mae < 0.5 * alpha.mean()


def test_iterations_improve_the_fit_over_initialisation(tree128):
    cams, alphas, colours = _load(tree128, "train")
    rec = reconstruct(cams, alphas, colours,
                      ReconstructParams(grid=GridParams(level=3), min_improvement=0, max_iterations=4))
    errors = [h["fit_error_before"] for h in rec.history if h["iteration"] != "final"]
    final = [h for h in rec.history if h["iteration"] == "final"][-1]["fit_error"]
    assert final < errors[0]  # the solve improves on the §5 initialisation


def test_an_rgba_photo_opaque_everywhere_is_matted_not_taken_for_a_matte(tmp_path):
    """An RGBA export of a plain photo (alpha 1 everywhere) shows no background: taken for a
    matte, it filled most of the grid (18,032 of 19,683 cells at level 3) with a fit error of
    0. Its view is matted from its colour instead, the others keep their alpha."""
    from treecore.cli import run_pipeline
    from treecore.imageio import read_image, write_image
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    photos = write_photoset(tmp_path / "photos", n_train=8, n_test=0, width=96, height=96, samples=1)
    params = parse_params({"reconstruct": {"grid": {"level": 3}}}, PipelineParams)
    run_pipeline(photos, tmp_path / "exact", params, quiet=True)
    first = sorted((photos / "train").glob("*.png"))[0]
    img = read_image(first)
    over_sky = img[..., :3] * img[..., 3:] + (1 - img[..., 3:]) * np.array([0.55, 0.7, 0.95])
    write_image(first, np.dstack([over_sky, np.ones(img.shape[:2])]))
    run_pipeline(photos, tmp_path / "bundle", params, quiet=True)
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    matte = manifest["stages"]["matte"]
    assert not matte["skipped"] and matte["info"]["matted"] == [first.stem]
    exact = json.loads((tmp_path / "exact" / "manifest.json").read_text())
    assert manifest["cell_count"] < 1.5 * exact["cell_count"]
    assert manifest["reconstruct"]["fit_error"] > 0


def test_a_render_that_fails_leaves_its_out_folder_as_it_was(tiny_bundle_dir, tmp_path, capsys):
    """render wrote each frame before it read the frame's own image to score it: a corrupt
    image of the fourth frame left the first four renders in --out. Every frame is rendered
    and scored in a hidden folder of --out first, then moved in."""
    from treecore.bundle import load_bundle
    from treecore.cli import main
    from treecore.imageio import write_image

    bundle = load_bundle(tiny_bundle_dir)
    frames = []
    for k, cam in enumerate(bundle.cameras[:4]):
        photo = np.full((cam.height, cam.width, 4), 0.5, np.float32)
        photo[: cam.height // 2, :, 3] = 0.0                              # a matte: half background
        write_image(tmp_path / "photos" / f"f{k}.png", photo)
        frames.append({**cam.to_json(), "file_path": f"photos/f{k}.png"})
    opaque = np.full((bundle.cameras[4].height, bundle.cameras[4].width, 4), 0.5, np.float32)
    opaque[..., 3] = 1.0                                     # an RGBA export of a plain photo: not scored
    write_image(tmp_path / "photos" / "f4.png", opaque)
    frames.append({**bundle.cameras[4].to_json(), "file_path": "photos/f4.png"})
    (tmp_path / "t.json").write_text(json.dumps({"frames": frames}))
    last = tmp_path / "photos" / "f3.png"
    whole = last.read_bytes()
    last.write_bytes(whole[: len(whole) // 2])
    fresh, kept = tmp_path / "new" / "nested", tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    for out in (fresh, kept):
        assert main(["render", str(tiny_bundle_dir), "--transforms", str(tmp_path / "t.json"), "--out", str(out)]) == 2
        assert "f3.png: image is truncated or corrupt" in capsys.readouterr().err
    assert not fresh.parent.exists() and sorted(p.name for p in kept.iterdir()) == ["notes.txt"]
    last.write_bytes(whole)
    (kept / "f1.png").mkdir()                     # a folder where a frame goes: refused before any work
    assert main(["render", str(tiny_bundle_dir), "--transforms", str(tmp_path / "t.json"), "--out", str(kept)]) == 2
    assert "f1.png is a folder, where the render of frame 'f1' goes" in capsys.readouterr().err
    assert sorted(p.name for p in kept.iterdir()) == ["f1.png", "notes.txt"]
    (kept / "f1.png").rmdir()
    assert main(["render", str(tiny_bundle_dir), "--transforms", str(tmp_path / "t.json"), "--out", str(kept)]) == 0
    assert sorted(p.name for p in kept.iterdir()) == ["f0.png", "f1.png", "f2.png", "f3.png", "f4.png",
                                                      "notes.txt"]
    assert "against the 4 frames' own images" in capsys.readouterr().out


@pytest.mark.parametrize("settings, cause", [
    ({"cutoff": 0.0005}, "the cutoff 0.0005 (reconstruct.cutoff, --cutoff) took the last cells"),
    ({"t_floor": 0.999999}, "none less than t_floor 0.999999): a higher cutoff or a lower t_floor"),
    ({"grid": {"level": 3, "box_min": [100, 100, 100], "box_max": [101, 101, 101]}},
     "the scene box [100.0, 100.0, 100.0] to [101.0, 101.0, 101.0] (reconstruct.grid) holds none"),
])
def test_a_reconstruction_that_keeps_no_cell_names_the_setting_that_took_them(tmp_path, settings, cause):
    """A cutoff, a t_floor or a scene box that leaves no cell was blamed on the photos' alpha
    ("hold no consistent foreground"): the error names the setting."""
    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    photos = write_photoset(tmp_path / "photos", n_train=6, n_test=0, width=64, height=64, samples=1)
    params = parse_params({"reconstruct": {"grid": {"level": 3}, **settings}}, PipelineParams)
    with pytest.raises(InputError, match="reconstruction left no cell") as caught:
        run_pipeline(photos, tmp_path / "bundle", params, quiet=True)
    assert cause in str(caught.value) and "consistent foreground" not in str(caught.value)
    assert not (tmp_path / "bundle").exists()


def test_the_cutoff_is_blamed_only_when_it_took_cells():
    """The solve counts as removed by the cutoff every cell that ended empty, its rays seeing
    background too: with the cutoff at 1 the message told the user to raise it."""
    from pathlib import Path as P

    from treecore.params import ReconstructParams
    from treecore.stages import _no_cell_left

    seen_through = {"cells_carved": 3, "cells_removed_by_init": 40, "cells_over_cutoff_at_init": 0,
                    "cells_removed_by_cutoff": 95}
    message = str(_no_cell_left(P("/photos"), ReconstructParams(cutoff=1.0), seen_through))
    assert "the solve emptied the last 95" in message and "a higher cutoff" not in message
    by_cutoff = dict(seen_through, cells_over_cutoff_at_init=12)
    assert "a higher cutoff or a lower t_floor" in str(_no_cell_left(P("/photos"), ReconstructParams(cutoff=0.5), by_cutoff))
    assert "a higher cutoff" not in str(_no_cell_left(P("/photos"), ReconstructParams(cutoff=1.0), by_cutoff))


def test_cli_run_and_render(tree128, tmp_path):
    out = tmp_path / "bundle"
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "run", str(tree128), "--out", str(out),
                        "--level", "3", "--cutoff-strip", "--glb", str(tmp_path / "tree.glb")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    fit = manifest["stages"]["preview"]["info"]["input_view_fit"]
    assert f"alpha MAE {fit['alpha_mae']:.4f}" in r.stdout and 0 <= fit["alpha_mae"] < 0.2
    assert fit["size_px"] == 128  # the size it rendered at: 128 px photos are not enlarged to 512
    assert (tmp_path / "tree.glb").read_bytes()[:4] == b"glTF" and "tree.glb: glTF 2.0" in r.stdout
    assert "the tree stands on the origin, " in r.stdout and "scene units tall" in r.stdout  # as export says
    from treecore.imageio import read_image
    for name in ("opacity_slices", "fit_error", "cutoff_strip"):
        assert (out / "report" / f"{name}.png").is_file() and name in manifest["report"]
    for name, path in manifest["report"].items():  # each the path of an image in the bundle
        assert (out / path).is_file(), (name, path)
    strip = read_image(out / "report" / "cutoff_strip.png")
    assert strip.shape[1] == 3 * 128 and strip.shape[0] == 128  # three cutoffs side by side
    assert manifest["format"] == "treecore-bundle" and manifest["cell_count"] > 0
    assert manifest["stages"]["calibrate"]["skipped"] and manifest["stages"]["matte"]["skipped"]
    assert manifest["reconstruct"]["history"] and "timings" in manifest["reconstruct"]
    # held-out cameras: their images need not exist; --size sets the size of frames without w/h
    frames = json.loads((tree128 / "transforms_test.json").read_text())
    for f in frames["frames"]:
        f["file_path"] = "./missing/" + f["file_path"].split("/")[-1]
    del frames["w"], frames["h"]
    frames["frames"][1].update(w=40, h=30)
    (tmp_path / "t.json").write_text(json.dumps(frames))
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "render", str(out), "--transforms",
                        str(tmp_path / "t.json"), "--out", str(tmp_path / "r"), "--size", "64x48",
                        "--mode", "volume"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    from treecore.imageio import read_image
    img = read_image(tmp_path / "r" / "r_0.png")
    assert img.shape == (48, 64, 4) and img[..., 3].max() > 0.2
    name = frames["frames"][1]["file_path"].split("/")[-1]
    assert read_image(tmp_path / "r" / f"{name}.png").shape == (30, 40, 4)  # its own w/h wins


def test_a_run_with_no_solver_iteration_still_summarises_and_exports(tree128, tmp_path):
    # max_iterations 0 is allowed (the §5 initialisation alone): it has no fit error to print
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "run", str(tree128), "--out",
                        str(tmp_path / "b"), "--level", "2", "--glb", str(tmp_path / "t.glb"),
                        "--params", '{"reconstruct": {"max_iterations": 0}}', "--height", "4"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "training fit error n/a;" in r.stdout and "Traceback" not in r.stderr
    assert (tmp_path / "t.glb").read_bytes()[:4] == b"glTF"
    from tests.test_export_gltf import read_glb
    extras = read_glb(tmp_path / "t.glb")[0]["extras"]["treecore"]
    assert extras["metres_per_unit"] * extras["height"] == pytest.approx(4.0)


def test_render_refuses_an_out_where_it_would_replace_the_frames_own_images(tiny_bundle_dir, tree128,
                                                                            tmp_path):
    """--out the held-out photos' folder replaced them with the renders, then scored the renders
    against themselves (64.93 dB)."""
    import shutil

    photos = Path(shutil.copytree(tree128, tmp_path / "photos"))
    before = {p: p.read_bytes() for p in (photos / "test").iterdir()}
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "render", str(tiny_bundle_dir),
                        "--transforms", str(photos / "transforms_test.json"), "--out",
                        str(photos / "test")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "the render of frame" in r.stderr and "would replace the image" in r.stderr, r.stderr
    assert {p: p.read_bytes() for p in (photos / "test").iterdir()} == before
    # linked photos: the render would replace the link, so the link's folder entry counts
    linked = tmp_path / "linked"
    shutil.copytree(photos, linked, ignore=shutil.ignore_patterns("*.png"))
    for p in (photos / "test").glob("*.png"):
        (linked / "test" / p.name).symlink_to(p)
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "render", str(tiny_bundle_dir),
                        "--transforms", str(linked / "transforms_test.json"), "--out",
                        str(linked / "test")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "the render of frame" in r.stderr and "would replace the image" in r.stderr, r.stderr
    assert all(p.is_symlink() for p in (linked / "test").glob("*.png"))


def test_render_refuses_an_out_inside_the_bundle_it_reads(tiny_bundle_dir, tree128, tmp_path):
    import shutil

    bundle = Path(shutil.copytree(tiny_bundle_dir, tmp_path / "bundle"))
    before = {p: p.stat().st_mtime_ns for p in bundle.rglob("*")}
    for out in (bundle, bundle / "textures", bundle / "new"):
        r = subprocess.run([sys.executable, "-m", "treecore.cli", "render", str(bundle), "--transforms",
                            str(tree128 / "transforms_test.json"), "--out", str(out)],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 2 and "inside the bundle" in r.stderr, r.stderr
    assert {p: p.stat().st_mtime_ns for p in bundle.rglob("*")} == before


@pytest.mark.parametrize("args, message", [
    (["run", "/nonexistent/photos", "--out", "OUT"], "/nonexistent/photos: no such folder"),
    (["run", "PHOTOFILE", "--out", "OUT"], "transforms_train.json: a file, not a photo folder"),
    (["render", "/nonexistent/bundle", "--transforms", "t.json", "--out", "OUT"], "not a bundle"),
    (["run", "PHOTOS", "--out", "OUT", "--cutoff", "7"], "cutoff"),
    (["run", "PHOTOS", "--out", "PHOTOS"], "it holds the input"),
    (["run", "PHOTOS", "--out", "MINE"], "exists and is not a treecore bundle"),
    (["run", "PHOTOS", "--out", "OUT", "--params", "typo.json"], "no such file, and not JSON text"),
    (["run", "PHOTOS", "--out", "OUT", "--params", "MINE"], "mine: a folder, not a JSON file"),
    (["run", "BUNDLE", "--out", "OUT"], "a treecore bundle, not a photo set"),
    (["run", "PHOTOS", "--out", "OUT", "--params", '{"reconstruct": {"tolerance": Infinity}}'],
     "reconstruct.tolerance"),
    (["render", "BROKEN", "--transforms", "t.json", "--out", "OUT"], "malformed manifest"),
    (["render", "BUNDLE", "--transforms", "PHOTOFILE", "--out", "PHOTOFILE"],
     "transforms_train.json: exists and is not a folder"),
    (["demo", "--out", "PHOTOFILE"], "transforms_train.json: exists and is not a folder"),
    (["matte", "PHOTOS", "--out", "PHOTOFILE"], "transforms_train.json: exists and is not a folder"),
    (["run", "PHOTOS", "--out", "PHOTOFILE/sub"], "transforms_train.json is a file, not a folder"),
    (["run", "PHOTOS", "--out", "OUT", "--height", "7"], "--height scales the --glb export"),
    (["run", "PHOTOS", "--out", "OUT", "--glb", "OUT.glb", "--height", "-7"],
     "height must be a number of metres from 0.01 to 1000"),
    (["run", "PHOTOS", "--out", "OUT", "--glb", "PHOTOFILE/tree.glb"],
     "transforms_train.json is a file, not a folder"),
    (["calibrate", "PHOTOS", "--out", "PHOTOFILE"], "transforms_train.json: exists and is not a folder"),
    (["render", "BUNDLE", "--transforms", "PHOTOFILE", "--out", "OUT", "--guide", "2"],
     "guide must be a number in [0, 1]"),
    (["render", "BUNDLE", "--transforms", "NOSIZE", "--out", "OUT", "--size", "200000x200000"],
     "frame 'far' is 200000x200000 pixels, more than 67108864"),
    (["export", "BUNDLE", "--glb", "GLBDIR"], "is a folder; give a file name ending in .glb"),
    (["export", "BUNDLE", "--glb", "MINE"], "is a folder; give a file name ending in .glb"),
    (["demo", "--out", "OUT", "--level", "0"], "reconstruct.grid.level"),
    (["demo", "--out", "OUT", "--size", "100000"], "the demo's photos are 64 to 2048 pixels a side"),
    (["matte", "PHOTOS", "--out", "PHOTOS"], "the photo folder itself"),
    (["matte", "OUT", "--out", "MINE"], "no such folder"),
    (["matte", "BADPHOTOS", "--out", "OUT"], "bad.jpg: empty file"),  # no empty --out left
    # a name of bytes that are not UTF-8 (here 0xff), refused before any work
    (["run", "PHOTOS", "--out", "OUT/\udcff"], "not a UTF-8 name"),
    (["render", "BUNDLE", "--transforms", "PHOTOFILE", "--out", "OUT/\udcff"], "not a UTF-8 name"),
])
def test_cli_errors_are_one_clear_line(tree128, tiny_bundle_dir, tmp_path, args, message):
    mine = tmp_path / "mine"  # a folder of the user's: never replaced by a bundle
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    broken = tmp_path / "broken"  # a bundle manifest without its scene box
    broken.mkdir()
    (broken / "manifest.json").write_text(json.dumps({"format": "treecore-bundle", "version": 1}))
    np.savez(broken / "cells.npz", coords=np.zeros((0, 3), np.int32), opacity=np.zeros(0, np.float32),
             colour=np.zeros((0, 3), np.float32))
    nosize = tmp_path / "nosize.json"  # a frame without w/h or an image: --size sets it
    nosize.write_text(json.dumps({"camera_angle_x": 0.7, "frames": [
        {"file_path": "far", "transform_matrix": np.eye(4).tolist()}]}))
    (tmp_path / "d.glb").mkdir()
    (tmp_path / "badphotos").mkdir()
    (tmp_path / "badphotos" / "bad.jpg").write_bytes(b"")
    names = {"BADPHOTOS": tmp_path / "badphotos", "PHOTOS": tree128, "PHOTOFILE": tree128 / "transforms_train.json", "OUT": tmp_path / "o",
             "MINE": mine, "BROKEN": broken, "BUNDLE": tiny_bundle_dir, "NOSIZE": nosize,
             "GLBDIR": tmp_path / "d.glb"}

    def path(arg):  # NAME or NAME/rest
        name, _, rest = arg.partition("/")
        return str(names[name]) + (f"/{rest}" if rest else "") if name in names else arg

    args = [path(a) for a in args]
    before = sorted(p.name for p in tree128.iterdir())
    r = subprocess.run([sys.executable, "-m", "treecore.cli", *args], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 2
    lines = [l for l in r.stderr.strip().splitlines() if l]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr
    assert sorted(p.name for p in tree128.iterdir()) == before
    assert (mine / "notes.txt").read_text() == "keep me"
    assert not names["OUT"].exists()  # checked before any work: nothing written


def test_photos_without_alpha_say_so(tmp_path, tree128):
    """Until a matte exists, RGB photos are refused with the file named."""
    from treecore import stages
    from treecore.imageio import write_image
    photos = tmp_path / "job" / "input"
    photos.mkdir(parents=True)
    meta = json.loads((tree128 / "transforms_train.json").read_text())
    for f in meta["frames"][:3]:
        name = f["file_path"].split("/")[-1]
        rgb, _ = read_rgba(load_transforms(tree128 / "transforms_train.json").views[0])
        write_image(photos / f"{name}.png", rgb)
        f["file_path"] = name
    meta["frames"] = meta["frames"][:3]
    (photos / "transforms.json").write_text(json.dumps(meta))
    ps = stages.load_photoset(tmp_path / "job")
    with pytest.raises(Exception, match="no alpha channel"):
        stages.load_views(tmp_path / "job", ps)


@pytest.fixture(scope="module")
def tree128_billboards(tree128):
    """(reconstruction, packed default textures, training cameras) of the 128 px tree, level 3."""
    from treecore.billboard import generate_textures, texture_options
    from treecore.packing import pack
    from treecore.params import PipelineParams

    cams, alphas, colours = _load(tree128, "train")
    params = PipelineParams(reconstruct=ReconstructParams(grid=GridParams(level=3)))
    rec = reconstruct(cams, alphas, colours, params.reconstruct)
    tex = generate_textures(rec.grid, cams, colours, alphas, params.textures, hull=rec.hull,
                            subcell=rec.subcell, **texture_options(params.textures))
    return rec, pack(tex), cams


def test_billboards_improve_on_the_volume_render_of_the_same_grid(tree128, tree128_billboards):
    """End to end with the default textures (sub-cell hull, density fit): on every held-out
    view the §6 billboards show more than the paper's volume render of the same grid, uniform
    cells (measured +1.05 to +1.62 dB, lower alpha MAE), and stay above 19.5 dB over white
    (measured 21.9-22.6 dB at 128 px, level 3). The volume render on the fitted sub-cell
    density, beyond the paper, is ahead of them at this size (22.45 against 22.15 dB; at
    512 px behind, README)."""
    from treecore.metrics import psnr_over_white
    from treecore.render.billboards import render_billboards

    rec, packed, cams = tree128_billboards
    for cam, alpha, colour in zip(*_load(tree128, "test")):
        ref = np.concatenate([colour, alpha[:, :, None]], axis=2)
        bb = render_billboards(rec.grid.centres(), rec.grid.cell_size, packed, cams, cam)
        vol = render_volume(rec.grid, rec.colour, cam, weighted=True)
        assert np.isfinite(bb).all()
        assert psnr_over_white(bb, ref) >= psnr_over_white(vol, ref) + 0.5
        assert alpha_mae(bb, ref) <= alpha_mae(vol, ref)
        assert psnr_over_white(bb, ref) >= 19.5


def test_the_volume_guide_beats_the_billboards_and_the_volume_alone(tree128, tree128_billboards):
    """The compositor's default, the billboards' coverage guided by the volume midway between
    the photos (``treecore.render.guide``), errs less on every held-out view than either of
    the two renders it blends: measured +0.67..+0.80 dB over the billboards alone and
    +0.32..+0.63 dB over the sub-cell volume render, with a lower alpha MAE than both."""
    from treecore.metrics import psnr_over_white
    from treecore.render import guided
    from treecore.render.billboards import render_billboards

    rec, packed, cams = tree128_billboards
    model = {"weighted": True, "hull": rec.hull, "subcell": rec.subcell}
    for cam, alpha, colour in zip(*_load(tree128, "test")):
        ref = np.concatenate([colour, alpha[:, :, None]], axis=2)
        bb = render_billboards(rec.grid.centres(), rec.grid.cell_size, packed, cams, cam)
        vol = render_volume(rec.grid, rec.colour, cam, **model)
        both = guided(bb, cam, cams, rec.grid, rec.colour, **model)
        assert np.isfinite(both).all()
        assert psnr_over_white(both, ref) >= max(psnr_over_white(bb, ref), psnr_over_white(vol, ref)) + 0.2
        assert alpha_mae(both, ref) < min(alpha_mae(bb, ref), alpha_mae(vol, ref))


def test_a_view_without_foreground_is_left_out_and_named(tmp_path):
    """A failed matte (alpha 0 everywhere) would carve the whole tree away: the job leaves
    that view out of every stage and names it in the manifest, up to drop_empty_views of them;
    with drop_empty_views 0 it stops with the view's name."""
    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.imageio import write_image
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    photos = write_photoset(tmp_path / "photos", n_train=8, n_test=0, width=48, height=48, samples=1)
    write_image(photos / "train" / "r_3.png", np.zeros((48, 48, 4), np.float32))
    params = {"reconstruct": {"grid": {"level": 2}}, "preview_size": 32}
    run_pipeline(photos, tmp_path / "bundle", parse_params(params, PipelineParams), quiet=True)
    manifest = json.loads((tmp_path / "bundle" / "manifest.json").read_text())
    assert [v["name"] for v in manifest["views"]] == [f"r_{k}" for k in range(8) if k != 3]
    assert manifest["stages"]["reconstruct"]["info"]["views_dropped"] == ["r_3"]
    assert manifest["reconstruct"]["skips"]["views_dropped_without_foreground"] == 1
    assert manifest["textures"]["n_views"] == 7 and manifest["cell_count"] > 0
    with pytest.raises(InputError, match="1 of 8 views hold no foreground.*r_3"):
        run_pipeline(photos, tmp_path / "strict", parse_params({**params, "drop_empty_views": 0},
                                                               PipelineParams), quiet=True)


def test_a_scene_level_error_names_the_photo_folder(tree128, tmp_path):
    """Every camera at one pose: no scene box can be found, and the error says whose photos."""
    import shutil

    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.params import PipelineParams

    photos = Path(shutil.copytree(tree128, tmp_path / "photos"))
    meta = json.loads((photos / "transforms_train.json").read_text())
    for frame in meta["frames"]:
        frame["transform_matrix"] = meta["frames"][0]["transform_matrix"]
    (photos / "transforms_train.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=rf"^{photos}: .*scene box"):
        run_pipeline(photos, tmp_path / "out", PipelineParams(), quiet=True)
    assert not (tmp_path / "out").exists()


def test_a_run_stopped_by_sigterm_cleans_up_as_ctrl_c_does(tree128, tiny_bundle_dir, tmp_path):
    """kill (a container stop) once left the whole work folder (182 MB for lego-25) beside
    --out until the next run there; the last bundle stays in --out either way."""
    import shutil
    import signal
    import time

    out = Path(shutil.copytree(tiny_bundle_dir, tmp_path / "out"))
    before = (out / "manifest.json").read_bytes()
    proc = subprocess.Popen([sys.executable, "-m", "treecore.cli", "run", str(tree128), "--out", str(out),
                             "--level", "3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".out.work-*/reconstruct")) and time.monotonic() < deadline:
        time.sleep(0.05)  # until the reconstruction has written its output, mid-run
    assert list(tmp_path.glob(".out.work-*")), "the run never got going"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "treecore run: terminated" in stderr, stderr
    assert "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert (out / "manifest.json").read_bytes() == before


def _unwritable_folder(tmp_path) -> Path:
    """A folder nothing can be made in: a read-only one of ours, or as root (who writes
    anywhere a mode allows) /sys; skips where there is none."""
    import os

    if os.geteuid() != 0:
        ro = tmp_path / "readonly"
        ro.mkdir()
        ro.chmod(0o555)
        return ro
    try:
        (Path("/sys") / f"treecore-probe-{os.getpid()}").mkdir()
    except OSError:
        return Path("/sys")
    pytest.skip("no folder here refuses root's writes")


@pytest.mark.parametrize("args", [
    ["run", "PHOTOS", "--out", "RO/bundle"],
    ["run", "PHOTOS", "--out", "OUT", "--glb", "RO/tree.glb"],  # once failed after the whole run
    ["export", "BUNDLE", "--glb", "RO/tree.glb"],
    ["matte", "PHOTOS", "--out", "RO/mattes"],
])
def test_an_out_where_nothing_can_be_written_is_refused_before_any_work(tree128, tiny_bundle_dir,
                                                                        tmp_path, args):
    """An unwritable --out or --glb was a bare "[Errno 13] Permission denied:
    '/x/.tree.tmp-host-123-ab12cd34.glb'", naming a temporary, and --glb was found only after
    the bundle had been made."""
    names = {"RO": _unwritable_folder(tmp_path), "PHOTOS": tree128, "BUNDLE": tiny_bundle_dir,
             "OUT": tmp_path / "o"}

    def path(arg):  # NAME or NAME/rest
        name, _, rest = arg.partition("/")
        return str(names[name]) + (f"/{rest}" if rest else "") if name in names else arg

    r = subprocess.run([sys.executable, "-m", "treecore.cli", *map(path, args)], capture_output=True,
                       text=True, timeout=600)
    lines = [l for l in r.stderr.strip().splitlines() if l]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert re.search(r"--(out|glb) \S+: cannot write in \S+ \(", lines[0]), lines[0]
    assert ".tmp-" not in lines[0] and ".new-" not in lines[0]
    assert not (tmp_path / "o").exists()


def test_an_out_is_probed_where_its_files_go(tmp_path, monkeypatch):
    """The probe for a writable --out was made beside it, never in it: `calibrate --out .`
    raised "ValueError: PosixPath('.') has an empty name", a folder of one's own in a folder
    one cannot write in was refused though render, matte, calibrate, demo and bench write only
    in it, and one that cannot be written in passed when its parent could. run, which
    replaces --out, needs its parent."""
    import errno
    import os

    from treecore.cli import check_bundle_target, check_out_folder
    from treecore.errors import InputError

    shared, mine, locked = tmp_path / "shared", tmp_path / "shared" / "mine", tmp_path / "locked"
    mine.mkdir(parents=True)
    locked.mkdir()
    real_mkdir = os.mkdir

    def mkdir(path, *args, **kwargs):  # shared and locked read-only, for root too
        if Path(path).parent in (shared, locked):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", mkdir)
    assert check_out_folder(mine) == mine
    with pytest.raises(InputError, match=r"--out \S+/locked: cannot write in \S+/locked \("):
        check_out_folder(locked)
    with pytest.raises(InputError, match=r"--out \S+/new: cannot write in \S+/shared \("):
        check_out_folder(shared / "new")
    with pytest.raises(InputError, match=r"--out \S+/mine: cannot write in \S+/shared \("):
        check_bundle_target(tmp_path / "photos", mine)
    monkeypatch.chdir(mine)
    assert check_out_folder(".") == Path(".")
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == [
        "locked", "shared", "shared/mine"]


def test_a_second_run_into_the_same_out_is_refused_while_the_first_runs(tree128, tmp_path):
    """Two runs into one --out both said "bundle written to" it, and the one to finish last
    replaced the other's bundle unseen."""
    import time

    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "treecore.cli", "run", str(tree128), "--out", str(out),
                              "--level", "3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".out.work-*/input")) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.glob(".out.work-*")), "the first run never got going"
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "run", str(tree128), "--out", str(out),
                        "--level", "3"], capture_output=True, text=True, timeout=600)
    _, stderr = first.communicate(timeout=600)
    assert r.returncode == 2 and "another treecore run is writing it" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert first.returncode == 0, stderr
    assert (out / "manifest.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_masks_that_disagree_after_automatic_matting_say_what_to_do(tmp_path):
    """fox (a toy in a room, matted automatically) stopped with "the visual hull of the alpha
    masks is empty ... (check cameras and alpha)" and no word of the mattes being automatic,
    nor of the trimaps that fix them."""
    from treecore.cli import run_pipeline
    from treecore.errors import InputError
    from treecore.imageio import write_image
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    photos = write_photoset(tmp_path / "photos", n_train=6, n_test=0, width=48, height=48, samples=1)
    meta = json.loads((photos / "transforms_train.json").read_text())
    yy, xx = np.mgrid[:48, :48]
    for k, frame in enumerate(meta["frames"]):  # plain RGB photos of a sky, a bush in a corner
        rgb = np.empty((48, 48, 3), np.float32)
        rgb[:] = [0.55, 0.7, 0.9]
        cy, cx = (8, 8) if k % 2 else (8, 40) if k % 4 else (40, 40)
        rgb[(yy - cy) ** 2 + (xx - cx) ** 2 < 36] = [0.1, 0.35, 0.1]
        write_image(photos / f"{frame['file_path']}.png", rgb)
    params = parse_params({"reconstruct": {"grid": {"level": 2}}, "preview_size": 32}, PipelineParams)
    with pytest.raises(InputError, match=r"6 photo\(s\) were matted automatically "
                                         r"\(no trimap beside them\).*trimap\.png"):
        run_pipeline(photos, tmp_path / "out", params, quiet=True)
