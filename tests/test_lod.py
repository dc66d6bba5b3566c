"""Levels of detail (treecore.lod): parent opacity, the switching rule, the mixed-level compositor."""
from __future__ import annotations

import math

import numpy as np
import pytest

from treecore.bundle import load_bundle, orbit_camera
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.lod import build_lod, bundle_lod, merge_transparency, read_lod, render_lod, select_cells
from treecore.render.billboards import bundle_packed, render_bundle_billboards


@pytest.fixture(scope="module")
def bundle(tiny_bundle_dir):
    return load_bundle(tiny_bundle_dir)


def test_merge_inverts_subdivide():
    g = Grid(np.zeros(3), 1.0, 1, np.array([[0, 0, 0], [2, 1, 0]], np.int32),
             np.array([0.3, 0.8], np.float32))
    fine = g.subdivide()
    parent_of = np.repeat([0, 1], 27)
    np.testing.assert_allclose(merge_transparency(fine.t, parent_of, 2), g.t, rtol=1e-5)
    # empty children count t = 1: one child of t alone gives t ** (1/9)
    np.testing.assert_allclose(merge_transparency(np.array([0.5], np.float32), np.array([0]), 1),
                               [0.5 ** (1 / 9)], rtol=1e-6)


def test_levels_are_read_back_from_the_bundle(bundle):
    lod = read_lod(bundle)
    assert lod is not None, "the pack stage writes lod/"
    built = build_lod(bundle.grid, bundle_packed(bundle), bundle.cameras)
    assert [lv.level for lv in lod.levels] == [lv.level for lv in built.levels] == [3, 2, 1]
    for a, b in zip(lod.levels, built.levels):
        np.testing.assert_array_equal(a.coords, b.coords)
        np.testing.assert_array_equal(a.parent, b.parent)
        np.testing.assert_array_equal(a.packed.valid, b.packed.valid)
        assert np.all((a.t > 0) & (a.t <= 1))
    finest, parent = lod.levels[0], lod.levels[1]
    np.testing.assert_array_equal(parent.coords[finest.parent], finest.coords // 3)


def test_every_finest_cell_is_drawn_once(bundle):
    lod = bundle_lod(bundle)
    for dist in (None, 6.0, 12.0, 40.0):
        cam = orbit_camera(bundle, azimuth_deg=20, elevation_deg=10, distance=dist, width=128, height=128)
        picks = select_cells(lod, cam)
        count = np.zeros(len(lod.levels[0]), int)
        for k, idx in enumerate(picks):
            anc = idx
            for j in range(k, 0, -1):       # map level-k cells down to their finest descendants
                anc = np.flatnonzero(np.isin(lod.levels[j - 1].parent, anc))
            np.add.at(count, anc, 1)
        assert (count == 1).all(), (dist, [len(p) for p in picks])
    near = select_cells(lod, orbit_camera(bundle, azimuth_deg=0, elevation_deg=0, distance=None,
                                          width=256, height=256))
    far = select_cells(lod, orbit_camera(bundle, azimuth_deg=0, elevation_deg=0, distance=40.0,
                                         width=128, height=128))
    assert len(near[0]) == len(lod.levels[0]) and len(far[0]) == 0 and len(far[-1]) > 0
    with pytest.raises(InputError, match="texel_px"):
        select_cells(lod, orbit_camera(bundle, azimuth_deg=0, elevation_deg=0, distance=None,
                                       width=16, height=16), texel_px=-1)


def test_coarse_levels_leave_cells_behind_the_camera_to_their_children(bundle):
    """A camera amid the tree looking out: a coarse cell whose centre is behind it may have
    children in front, so it never stands for them; every cell a coarse level draws is in
    front of the camera, and the finest cells are each still drawn once."""
    from treecore.bundle import bundle_up, orbit_axes
    from treecore.camera import look_at

    lod = bundle_lod(bundle)
    e1, _, up = orbit_axes(bundle_up(bundle))
    cam = look_at("amid", lod.tree_centre, lod.tree_centre + e1, up, width=64, height=64, fov_x_rad=1.2)
    picks = select_cells(lod, cam, texel_px=1e6)          # everything in front may go coarse
    row = cam.cv_from_world[2]
    behind = 0
    for k in range(1, len(lod.levels)):
        depth = lod.levels[k].centres() @ row[:3] + row[3]
        assert (depth[picks[k]] > 0).all(), k
        behind += int((depth <= 0).sum())
    assert behind > 0 and len(picks[0]) > 0 and sum(len(p) for p in picks[1:]) > 0
    assert len(picks[0]) + sum(len(p) for p in picks[1:]) < len(lod.levels[0])


def test_render_lod_is_the_compositor_at_full_detail(bundle):
    cam = orbit_camera(bundle, azimuth_deg=35, elevation_deg=12, distance=None, width=96, height=80)
    a = render_lod(bundle, cam, texel_px=0.0)
    np.testing.assert_array_equal(a, render_bundle_billboards(bundle, cam))


def test_coarse_levels_look_like_the_finest_from_afar(bundle):
    cam = orbit_camera(bundle, azimuth_deg=-50, elevation_deg=20, distance=14.0, width=160, height=160)
    lod = bundle_lod(bundle)
    assert len(select_cells(lod, cam)[0]) == 0
    bg = (1.0, 1.0, 1.0)
    coarse = render_lod(bundle, cam, lod=lod, background=bg)[..., :3]
    finest = render_lod(bundle, cam, lod=lod, texel_px=0.0, background=bg)[..., :3]
    mse = float(np.mean((coarse - finest) ** 2))
    psnr = 10 * math.log10(1.0 / max(mse, 1e-12))
    print(f"far view ({[len(p) for p in select_cells(lod, cam)]} cells per level): "
          f"LOD vs finest PSNR {psnr:.1f} dB")
    assert psnr >= 28.0


def test_children_hidden_in_a_view_leave_their_parent_whole_there(bundle):
    from treecore.packing import unpack

    tex = unpack(bundle_packed(bundle))
    base = build_lod(bundle.grid, tex, bundle.cameras, coarse_levels=1)
    parent_of = base.levels[0].parent
    whole = base.levels[1].packed.valid[0]
    # a parent whole in view 0 with at least two textured children
    kids_of = {p: np.flatnonzero(parent_of == p) for p in np.flatnonzero(whole)}
    p, kids = next((p, k) for p, k in kids_of.items() if tex.valid[0, k].sum() >= 2)
    child = kids[tex.valid[0, kids]][0]

    def without(cells, hidden):
        t = unpack(bundle_packed(bundle))
        t.valid[0, cells] = False
        t.rgba[0, cells] = 0
        t.occluded[0, cells] = hidden
        return build_lod(bundle.grid, t, bundle.cameras, coarse_levels=1).levels[1].packed

    assert without([child], hidden=True).valid[0, p]            # hidden: accounted for
    assert not without([child], hidden=False).valid[0, p]       # missing: the parent is not whole
    all_hidden = without(kids, hidden=True)
    assert all_hidden.occluded[0, p] and not all_hidden.valid[0, p]


def test_lod_on_a_bundle_without_levels_is_a_clear_error(bundle, tmp_path):
    import dataclasses

    from treecore.render import render_bundle

    manifest = {k: v for k, v in bundle.manifest.items() if k != "lod"}
    bare = dataclasses.replace(bundle, manifest=manifest)
    cam = orbit_camera(bundle, azimuth_deg=0.0, elevation_deg=10.0, distance=None, width=32, height=32)
    with pytest.raises(InputError, match="no levels of detail"):
        render_bundle(bare, cam, lod=True)
    np.testing.assert_array_equal(render_bundle(bare, cam, guide=0.0), render_bundle_billboards(bundle, cam))


def test_a_level_with_a_broken_table_names_its_manifest_entry_once(bundle):
    import copy
    import dataclasses

    manifest = copy.deepcopy(bundle.manifest)
    level = manifest["lod"]["levels"][1]["textures"]
    level["table"]["rgb_slot"] = level["table"]["rgb_slot"][:-1]  # a view's row missing
    broken = dataclasses.replace(bundle, manifest=manifest)
    with pytest.raises(InputError, match="unreadable packing table") as err:
        read_lod(broken)
    message = str(err.value)  # the table is in the manifest (bundle version 2), not in the folder
    assert message.startswith(f"{bundle.path / 'manifest.json'}: lod.levels[1].textures: unreadable "
                              f"packing table") and "unreadable LOD levels" not in message, message


def test_a_version_1_bundle_reads_and_renders_as_its_version_2_self(bundle, tmp_path):
    """Version 1 kept each packing table in the textures folder's ``packing.npz``."""
    import json
    import shutil

    from treecore.packing import read_packed
    from treecore.jsonio import write_json

    old = tmp_path / "v1"
    shutil.copytree(bundle.path, old)
    manifest = json.loads((old / "manifest.json").read_text())
    entries = [(old / "textures", manifest["textures"])]
    entries += [(old / lv["textures"]["folder"], lv["textures"]) for lv in manifest["lod"]["levels"][1:]]
    for folder, entry in entries:
        packed = read_packed(folder, entry)
        np.savez_compressed(folder / "packing.npz", rgb_slot=packed.rgb_slot, alpha_slot=packed.alpha_slot,
                            valid=packed.valid, occluded=packed.occluded)
        entry["table"], entry["format_version"] = "packing.npz", 1
    manifest["version"] = 1
    write_json(old / "manifest.json", manifest)
    v1 = load_bundle(old)
    cam = orbit_camera(bundle, azimuth_deg=40.0, elevation_deg=20.0, distance=None, width=64, height=64)
    np.testing.assert_array_equal(render_bundle_billboards(v1, cam), render_bundle_billboards(bundle, cam))
    assert len(read_lod(v1).levels) == len(read_lod(bundle).levels) == 3
    for a, b in zip(read_lod(v1).levels, read_lod(bundle).levels):
        for field in ("rgb", "alpha", "rgb_slot", "alpha_slot", "valid", "occluded"):
            np.testing.assert_array_equal(getattr(a.packed, field), getattr(b.packed, field))


def test_build_lod_takes_the_packing_it_is_given(bundle):
    from treecore.billboard import Textures
    from treecore.packing import pack, unpack

    packed = bundle_packed(bundle)
    textures = unpack(packed)
    given = build_lod(bundle.grid, textures, bundle.cameras, packed=packed)
    assert given.levels[0].packed is packed
    fresh = build_lod(bundle.grid, textures, bundle.cameras)
    for a, b in zip(given.levels, fresh.levels):
        for field in ("rgb", "alpha", "rgb_slot", "alpha_slot", "valid"):
            np.testing.assert_array_equal(getattr(a.packed, field), getattr(b.packed, field))
    other = pack(Textures(textures.rgba[:, :-1], textures.valid[:, :-1]))
    with pytest.raises(InputError, match="packed textures are"):
        build_lod(bundle.grid, textures, bundle.cameras, packed=other)


@pytest.mark.parametrize("fail_at", ["write_lod", "manifest"])
def test_add_lod_stopped_midway_leaves_a_whole_bundle(bundle, tmp_path, monkeypatch, fail_at):
    """Wherever add_lod stops, the manifest's lod entry (if any) matches the files in lod/;
    a bundle left without one renders and builds its levels in memory."""
    import shutil

    import treecore.lod as lod_module
    from treecore.jsonio import write_json

    copy = tmp_path / "bundle"
    shutil.copytree(bundle.path, copy)
    assert len(load_bundle(copy).manifest["lod"]["levels"]) == 3
    real_write_lod, writes = lod_module.write_lod, []

    def write_lod(folder, lod, **kw):
        if fail_at == "write_lod":
            real_write_lod(folder, lod, **kw)
            raise OSError("disk full")
        return real_write_lod(folder, lod, **kw)

    def write_manifest(path, data):
        writes.append(data)
        if fail_at == "manifest" and "lod" in data:
            raise OSError("disk full")
        write_json(path, data)

    monkeypatch.setattr(lod_module, "write_lod", write_lod)
    monkeypatch.setattr(lod_module, "write_json", write_manifest)
    with pytest.raises(OSError, match="disk full"):
        lod_module.add_lod(copy, coarse_levels=1)
    assert ["lod" in w for w in writes] == ([False] if fail_at == "write_lod" else [False, True])
    left = load_bundle(copy)
    assert "lod" not in left.manifest
    assert sorted(p.name for p in copy.iterdir() if p.name.startswith(".")) == []  # no temporary left
    levels = len([p for p in (copy / "lod").iterdir() if p.is_dir()])
    assert levels == (2 if fail_at == "write_lod" else 1)  # the old lod/ untouched, or the new one whole
    cam = orbit_camera(left, azimuth_deg=40.0, elevation_deg=20.0, distance=None, width=48, height=48)
    np.testing.assert_array_equal(render_bundle_billboards(left, cam), render_bundle_billboards(bundle, cam))
    assert len(bundle_lod(left, coarse_levels=1).levels) == 2

    monkeypatch.undo()
    lod_module.add_lod(copy, coarse_levels=1)
    assert len(load_bundle(copy).manifest["lod"]["levels"]) == len(read_lod(load_bundle(copy)).levels) == 2


def test_parent_textures_match_the_numpy_reference():
    """The LOD kernel against ``tests/reference/lod.py`` on hand-sized footprints: child
    footprints whose edges fall on canvas texel centres (half-open: the low edge's centre is
    in, the high edge's out), overlapping at several depths, one reaching past its parent, one
    degenerate; children without a texture or off screen; a parent off screen, one with no
    drawable child, one of zero width."""
    from treecore._lod_kernels import _parent_textures

    from .reference.lod import parent_textures

    rng = np.random.default_rng(4)
    size = 4                                      # canvas 12 x 12
    rgba = rng.integers(0, 256, (11, size, size, 4)).astype(np.uint8)
    rgba[..., 3][rng.uniform(size=(11, size, size)) < 0.3] = 0          # clear texels
    rgba[2, ..., 3] = 255                                                # an opaque child
    child_rect = np.array([
        [2.5, 6.5, 2.5, 6.5], [4.5, 11.5, 0.5, 8.5], [-3.0, 4.0, 5.0, 14.0], [1.0, 9.0, 3.0, 7.0],
        [0.0, 12.0, 0.0, 12.0], [3.0, 3.0, 0.0, 5.0],                    # parent 0 (5: degenerate)
        [0.0, 5.0, 0.0, 5.0],                                            # parent 1 (off screen)
        [0.0, 5.0, 0.0, 5.0],                                            # parent 2 (no texture)
        [0.0, 5.0, 0.0, 5.0],                                            # parent 3 (zero width)
        [10.3, 17.9, 20.2, 26.6], [12.7, 21.4, 18.9, 24.1],              # parent 4
    ])
    child_depth = np.array([3.0, 5.0, 4.0, 6.0, 2.0, 1.0, 1.0, 1.0, 1.0, 7.5, 7.25])
    child_ok = np.array([1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1], np.uint8)
    child_valid = np.array([1, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1], np.uint8)
    child_ok[4] = 0                               # child 4 off screen; child 3 has no texture
    child_valid[3] = 0
    parent_rect = np.array([[0.0, 12.0, 0.0, 12.0], [0.0, 6.0, 0.0, 6.0], [0.0, 6.0, 0.0, 6.0],
                            [2.0, 2.0, 0.0, 6.0], [9.1, 22.3, 17.6, 27.0]])
    parent_ok = np.array([1, 0, 1, 1, 1], np.uint8)
    children = [[0, 1, 2, 3, 4, 5], [6], [7], [8], [9, 10]]
    start = np.cumsum([0] + [len(k) for k in children]).astype(np.int64)
    kids = np.concatenate(children).astype(np.int64)
    out = np.full((5, size, size, 4), 7, np.uint8)                      # stale values are cleared
    n_valid = np.full(5, -1, np.int32)
    n_kids = np.full(5, -1, np.int32)
    _parent_textures(child_rect, child_depth, child_ok, child_valid, rgba, parent_rect, parent_ok,
                     start, kids, out, n_valid, n_kids)
    want, want_valid, want_kids = parent_textures(child_rect, child_depth, child_ok, child_valid, rgba,
                                                  parent_rect, parent_ok, children)
    assert n_kids.tolist() == want_kids.tolist() == [6, 1, 1, 1, 2]
    assert n_valid.tolist() == want_valid.tolist() == [4, 0, 0, 0, 2]
    assert (want[0, ..., 3] > 0).mean() > 0.5 and (want[0, ..., 3] < 255).any() and not want[1:4].any()
    assert (want[4, ..., 3] > 0).any()
    np.testing.assert_array_equal(out, want)
