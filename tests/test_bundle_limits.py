"""Scene boxes and bundles beyond what float32 cells hold, and manifest errors that must name
the manifest: each is an InputError naming the file and the problem, never a bundle with inf
in it."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from treecore.bundle import base_manifest, load_bundle, write_cells
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.opacity import reconstruct
from treecore.params import GridParams, ReconstructParams


def _grid(box_min=(0.0, 0.0, 0.0), side=2.0):
    return Grid(np.asarray(box_min, np.float64), side, 2, np.array([[0, 0, 0], [1, 1, 1]], np.int32),
                np.array([0.5, 0.5], np.float32))


@pytest.fixture
def bundle(tmp_path):
    """A valid two-cell bundle folder and its manifest (dict), with a writer of changed manifests."""
    grid = _grid()
    cams = [look_at("v", [3, 0, 1], [0, 0, 0], [0, 0, 1], width=30, height=20, fov_x_rad=0.9)]
    manifest = json.loads(json.dumps(base_manifest(grid, cams)))
    folder = tmp_path / "bundle"
    folder.mkdir()
    write_cells(folder, grid, np.zeros((2, 3), np.float32))

    def write(change):
        changed = json.loads(json.dumps(manifest))
        change(changed)
        (folder / "manifest.json").write_text(json.dumps(changed))
        return folder

    assert len(load_bundle(write(lambda m: None)).grid) == 2
    return write


@pytest.mark.parametrize("change, match", [
    # the reviewer's d3: side 1e39 exported a GLB with Infinity in it
    (lambda m: m["scene_box"].update(side=1e39), r"scene_box \(min \[0, 0, 0\], side 1e\+39\) is "
                                                  r"not within 1e\+12 scene units"),
    (lambda m: m["scene_box"].update(min=[1e39, 0, 0]), r"scene_box \(min \[1e\+39, 0, 0\], side 2\) "
                                                         r"is not within 1e\+12"),
    (lambda m: m["scene_box"].update(side=3.0), r"scene_box side 3 at grid level 2 makes cells of 0\.333333, "
                                                r"but grid\.cell_size is 0\.2222"),
    (lambda m: (m["scene_box"].update(side=3.0), m["grid"].update(cell_size=3.0 / 9)),
     r"scene_box side 3 at grid level 2 makes cells of 0\.333333, but the cell size of cells\.npz is "
     r"0\.2222"),
    (lambda m: m["grid"].update(cells_per_axis=27), r"grid\.cells_per_axis 27 is not 3 \*\* level \(9\)"),
    # the reviewer's d8: "camera 'r_0': focal lengths must be positive", without the file
    (lambda m: m["views"][0].update(fl_x=-5), r"view 0: camera 'v': focal lengths must be positive"),
    (lambda m: m.update(textures={"billboard": "weird"}), r"textures\.billboard 'weird' is not a billboard "
                                                          r"rule; one of cell, area"),
    (lambda m: m.update(lod={"levels": [{}, {"textures": {"billboard": 3}}]}),
     r"lod\.levels\[1\]\.textures\.billboard 3 is not a billboard rule"),
])
def test_manifest_boxes_and_views_are_checked_naming_the_manifest(bundle, change, match):
    folder = bundle(change)
    with pytest.raises(InputError, match=rf"^{folder / 'manifest.json'}: {match}"):
        load_bundle(folder)


def test_an_unknown_billboard_rule_names_the_manifest_when_rendering(tiny_bundle_dir, tmp_path):
    """The reviewer's d8: a manifest's textures.billboard 'weird' gave "unknown billboard rule
    'weird'" from the compositor, naming no file."""
    from treecore.bundle import orbit_camera
    from treecore.render.billboards import render_bundle_billboards

    folder = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_dir, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["textures"]["billboard"] = "weird"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match=r"manifest\.json: textures\.billboard 'weird' is not a billboard "
                                         r"rule"):
        loaded = load_bundle(folder)
        render_bundle_billboards(loaded, orbit_camera(loaded, width=16, height=16))


def test_cells_are_never_written_with_non_finite_values(tmp_path):
    with pytest.raises(InputError, match=r"cells\.npz: not written: scene_box \(min .*, side 1e\+39\) is "
                                         r"not within 1e\+12 scene units"):
        write_cells(tmp_path, _grid(side=1e39), np.zeros((2, 3), np.float32))
    with pytest.raises(InputError, match=r"cells\.npz: not written: the cells' opacity and colour hold "
                                         r"non-finite values"):
        grid = _grid()
        grid.t[0] = np.nan
        write_cells(tmp_path, grid, np.array([[0, 0, 0], [np.inf, 0, 0]], np.float32))
    assert not (tmp_path / "cells.npz").exists()
    write_cells(tmp_path, _grid(box_min=(-1e12, 0, 0), side=1e12), np.zeros((2, 3), np.float32))
    with np.load(tmp_path / "cells.npz") as f:
        assert np.isfinite(f["centres"]).all() and f["size"] == np.float32(1e12 / 9)


def _ring(radius, fov_x_rad, n=6):
    """n 8 x 8 px cameras on a horizontal circle of ``radius``, looking at the origin."""
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return [look_at(f"v{k}", [radius * np.cos(a), radius * np.sin(a), 0.0], [0, 0, 0], [0, 0, 1],
                    width=8, height=8, fov_x_rad=fov_x_rad) for k, a in enumerate(angles)]


@pytest.mark.parametrize("radius, fov, match", [
    (9e11, 2.0, r"side 1\.\d+e\+12\) is not within 1e\+12 scene units of the origin with a side of 1e-06 "
                r"to 1e\+12"),
    (1e-8, 0.5, r"side \d\.\d+e-\d+\) is not within"),
])
def test_the_hull_box_must_lie_within_the_box_limits(radius, fov, match):
    """Cameras within the loaders' limit can still see a box too large (or small) for float32
    cells: the scene box found from the hull is checked as a user's box is."""
    cams = _ring(radius, fov)
    alphas = [np.ones((8, 8), np.float32) for _ in cams]
    params = ReconstructParams(grid=GridParams(level=1), max_iterations=1)
    with pytest.raises(InputError, match=r"the scene box the cameras' visual hull gives \(min .*" + match):
        reconstruct(cams, alphas, [None] * len(cams), params)
    cams = _ring(4.0, fov)  # the same views at a sensible scale
    assert len(reconstruct(cams, alphas, [None] * len(cams), params).grid) > 0


def test_two_cells_at_the_same_coords_are_refused(bundle):
    """The reviewer's D8a: cells.npz with two rows for one cell rendered and exported without
    a word (each reader takes a row for a cell: the cell's opacity counted twice)."""
    folder = bundle(lambda m: None)
    cpath = folder / "cells.npz"
    with np.load(cpath) as f:
        arrays = {k: f[k].copy() for k in f.files}
    arrays["coords"][0] = arrays["coords"][1]
    np.savez(cpath, **arrays)
    with pytest.raises(InputError, match=rf"^{cpath}: cells 0 and 1 both have coords \[1, 1, 1\]"):
        load_bundle(folder)


def test_a_repeated_cell_is_found_among_many():
    from treecore.bundle import _check_unique_cells

    rng = np.random.default_rng(0)
    n = 3 ** 5
    keys = rng.choice(n ** 3, 20000, replace=False)
    coords = np.stack([keys // (n * n), keys // n % n, keys % n], axis=1).astype(np.int32)
    _check_unique_cells(coords, n, "cells.npz")  # all distinct: no error
    coords[17000] = coords[123]
    with pytest.raises(InputError, match=r"^cells\.npz: cells 123 and 17000 both have coords"):
        _check_unique_cells(coords, n, "cells.npz")
