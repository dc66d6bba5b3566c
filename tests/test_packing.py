"""Texture packing: lossless round trip, disjoint supports per RGB slot, atlas files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from treecore.billboard import Textures
from treecore.errors import InputError
from treecore.jsonio import format_json
from treecore.packing import Packed, pack, read_packed, unpack, write_packed
from treecore.packing import api as packing_api
from treecore.packing.api import HIDDEN, NO_TEXELS, UNSEEN

from .conftest import folder_bytes


def sparse_textures(seed=0, n_views=3, m=40, size=8, density=0.2):
    rng = np.random.default_rng(seed)
    rgba = rng.integers(1, 256, (n_views, m, size, size, 4)).astype(np.uint8)
    keep = rng.uniform(size=(n_views, m, size, size)) < rng.uniform(0, 2 * density, (n_views, m, 1, 1))
    rgba[~keep] = 0
    valid = rng.uniform(size=(n_views, m)) < 0.9
    rgba[~valid] = 0
    return Textures(rgba, valid)


def assert_round_trip(tex, packed):
    back = unpack(packed)
    a = tex.rgba[..., 3] > 0
    np.testing.assert_array_equal(back.rgba[..., 3], tex.rgba[..., 3])      # alpha everywhere
    np.testing.assert_array_equal(back.rgba[a], tex.rgba[a])                # RGB where alpha > 0
    np.testing.assert_array_equal(back.valid, tex.valid)


def supports_per_slot(tex, packed):
    """{rgb slot: [support masks]}"""
    out = {}
    for v, c in zip(*np.nonzero(packed.rgb_slot >= 0)):
        out.setdefault(int(packed.rgb_slot[v, c]), []).append(tex.rgba[v, c, :, :, 3] > 0)
    return out


@pytest.mark.parametrize("kw", [{}, {"max_per_slot": 2}, {"order": "view"}, {"window": 1}])
def test_round_trip_is_exact_and_slots_hold_disjoint_supports(kw):
    tex = sparse_textures()
    packed = pack(tex, **kw)
    assert_round_trip(tex, packed)
    slots = supports_per_slot(tex, packed)
    for masks in slots.values():
        assert (np.sum(masks, axis=0) <= 1).all()
        if kw.get("max_per_slot") == 2:
            assert len(masks) <= 2
    assert len(slots) == packed.rgb.shape[0]
    assert packed.alpha.shape[0] == int((tex.rgba[..., 3] > 0).any(axis=(2, 3)).sum())


def test_first_fit_comes_back_round_to_slots_opened_long_before():
    """An early slot with room stays on offer after newer slots were opened: the window goes
    round the open slots instead of trying the newest only (which never finds it here)."""
    supports = np.zeros((8, 4, 4), bool)
    supports[0, :2] = True                      # top half: slot 0
    supports[1:5, :2] = True                    # top half and a notch: each opens a slot
    supports[1:5, 2, 0] = True
    supports[5:7, 2:] = True                    # bottom halves: only slot 0 takes one
    supports[7, 3, 3] = True                    # one texel, keeps the slots open
    rgba = np.zeros((1, 8, 4, 4, 4), np.uint8)
    rgba[0][supports] = 200
    tex = Textures(rgba, np.ones((1, 8), bool))
    packed = pack(tex, order="view", window=2)
    assert_round_trip(tex, packed)
    slot = packed.rgb_slot[0]
    assert slot[5] == slot[0] and len(set(slot[1:5])) == 4 and slot[0] not in slot[1:5]


def test_sharing_beats_one_slot_per_texture_and_the_fraction_is_reported():
    tex = sparse_textures(density=0.1)
    packed = pack(tex)
    n = packed.alpha.shape[0]
    assert packed.rgb.shape[0] < n / 2
    unpacked = int(tex.valid.sum()) * 8 * 8 * 4
    assert packed.unpacked_nbytes == unpacked
    assert packed.packed_fraction == pytest.approx((packed.rgb.nbytes + packed.alpha.nbytes) / unpacked)
    assert packed.stats["rgb_slots"] == packed.rgb.shape[0]


def test_textures_culled_as_occluded_count_in_the_unpacked_size(tmp_path):
    tex = sparse_textures(density=0.1)
    tex.occluded = ~tex.valid & (np.arange(tex.valid.shape[1]) % 2 == 0)
    n = int(tex.occluded.sum())
    assert n > 0
    packed = pack(tex)
    assert packed.stats["textures_occluded"] == n
    np.testing.assert_array_equal(unpack(packed).occluded, tex.occluded)
    n_units = int(tex.valid.sum()) + n
    assert packed.unpacked_nbytes == n_units * 8 * 8 * 4
    assert packed.packed_fraction < packed.sharing_fraction
    assert packed.sharing_fraction == pytest.approx(packed.nbytes / (int(tex.valid.sum()) * 8 * 8 * 4))
    back = read_packed(tmp_path, manifest_copy(write_packed(packed, tmp_path)))
    np.testing.assert_array_equal(back.occluded, tex.occluded)
    assert back.packed_fraction == pytest.approx(packed.packed_fraction)


def test_empty_and_invalid_textures_take_no_slot():
    rgba = np.zeros((2, 3, 4, 4, 4), np.uint8)
    rgba[0, 1, 0, 0] = [10, 20, 30, 40]
    rgba[1, 2] = 99                                   # flagged invalid below: ignored
    valid = np.array([[True, True, False], [True, True, False]])
    packed = pack(Textures(rgba, valid))
    assert packed.alpha_slot.tolist() == [[-1, 0, -1], [-1, -1, -1]]
    assert packed.rgb.shape[0] == 1
    back = unpack(packed)
    assert (back.rgba[1, 2] == 0).all() and back.rgba[0, 1, 0, 0].tolist() == [10, 20, 30, 40]
    nothing = pack(Textures(np.zeros((1, 2, 4, 4, 4), np.uint8), np.zeros((1, 2), bool)))
    assert nothing.rgb.shape[0] == 0 and (unpack(nothing).rgba == 0).all()


def manifest_copy(entry):
    """The entry as a reader finds it: through the manifest's JSON text and back."""
    return json.loads(format_json(entry))


def test_atlas_files_round_trip(tmp_path, monkeypatch):
    tex = sparse_textures(m=60)
    packed = pack(tex)
    monkeypatch.setattr(packing_api, "MAX_ATLAS_SIDE", 64)   # force several pages
    entry = manifest_copy(write_packed(packed, tmp_path))
    assert len(entry["alpha"]["files"]) > 1
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(entry["rgb"]["files"] + entry["alpha"]["files"])
    back = read_packed(tmp_path, entry)
    for field in ("rgb", "alpha", "rgb_slot", "alpha_slot", "valid", "occluded"):
        np.testing.assert_array_equal(getattr(back, field), getattr(packed, field))
    assert_round_trip(tex, back)


def test_the_table_in_the_manifest_codes_every_pair(tmp_path):
    rgba = np.zeros((2, 4, 4, 4, 4), np.uint8)
    rgba[0, 0, 0, 0] = rgba[0, 3, 1, 1] = rgba[1, 3, 0, 0] = [9, 9, 9, 200]   # three textures
    valid = np.array([[True, True, False, True], [False, True, False, True]])
    occluded = np.array([[False, False, True, False], [True, False, False, False]])
    packed = pack(Textures(rgba, valid, occluded=occluded))
    table = manifest_copy(write_packed(packed, tmp_path))["table"]
    codes = np.asarray(table["rgb_slot"])
    # (0, 1) and (1, 1): seen, empty; (0, 2) and (1, 0): hidden; (1, 2): not seen
    assert codes[:, 1].tolist() == [NO_TEXELS] * 2 and codes[0, 2] == codes[1, 0] == HIDDEN
    assert codes[1, 2] == UNSEEN
    assert (codes[0, [0, 3]] >= 0).all() and codes[1, 3] >= 0
    # the alpha slots are the textures' ranks in row-major order
    np.testing.assert_array_equal(packed.alpha_slot[codes >= 0], [0, 1, 2])
    assert set(table["codes"]) == {">= 0", "-1", "-2", "-3"}


def test_alpha_atlas_is_written_in_table_order(tmp_path):
    tex = sparse_textures(m=12)
    packed = pack(tex)
    n = len(packed.alpha)
    perm = np.random.default_rng(1).permutation(n).astype(np.int32)   # slot k now holds texture perm[k]
    shuffled = Packed(rgb=packed.rgb, alpha=packed.alpha[perm], rgb_slot=packed.rgb_slot,
                      alpha_slot=np.where(packed.alpha_slot >= 0, np.argsort(perm)[packed.alpha_slot], -1),
                      valid=packed.valid)
    assert_round_trip(tex, shuffled)
    back = read_packed(tmp_path, manifest_copy(write_packed(shuffled, tmp_path)))
    np.testing.assert_array_equal(back.alpha, packed.alpha)
    assert_round_trip(tex, back)


def test_a_version_1_table_file_is_still_read(tmp_path):
    tex = sparse_textures(density=0.1)
    tex.occluded = ~tex.valid & (np.arange(tex.valid.shape[1]) % 3 == 0)
    packed = pack(tex)
    entry = manifest_copy(write_packed(packed, tmp_path))
    np.savez_compressed(tmp_path / "packing.npz", rgb_slot=packed.rgb_slot, alpha_slot=packed.alpha_slot,
                        valid=packed.valid, occluded=packed.occluded)
    back = read_packed(tmp_path, {**entry, "format_version": 1, "table": "packing.npz"})
    for field in ("rgb_slot", "alpha_slot", "valid", "occluded"):
        np.testing.assert_array_equal(getattr(back, field), getattr(packed, field))


@pytest.mark.parametrize("bad", ["packing.npz", [1, 2], {"rgb": []}, {"rgb_slot": [[0, 1], [2]]},
                                 {"rgb_slot": [[0.5] * 40] * 3}, {"rgb_slot": [[-4] * 40] * 3},
                                 {"rgb_slot": [[0] * 40] * 2}, {"rgb_slot": [[True] * 40] * 3},
                                 {"rgb_slot": [[2 ** 40] * 40] * 3}, {"rgb_slot": [[10 ** 30] * 40] * 3}])
def test_a_malformed_table_is_refused(tmp_path, bad):
    entry = manifest_copy(write_packed(pack(sparse_textures()), tmp_path))
    with pytest.raises(InputError, match="packing table"):
        read_packed(tmp_path, {**entry, "table": bad})


def test_a_table_pointing_past_the_atlases_is_refused(tmp_path):
    entry = manifest_copy(write_packed(pack(sparse_textures()), tmp_path))
    codes = np.asarray(entry["table"]["rgb_slot"])
    codes[codes >= 0] = entry["rgb"]["slots"]
    with pytest.raises(InputError, match="points outside the atlases") as err:
        read_packed(tmp_path, {**entry, "table": {"rgb_slot": codes.tolist()}})
    assert str(err.value).startswith(f"{tmp_path}: ")


def test_read_packed_reports_a_missing_file(tmp_path):
    entry = write_packed(pack(sparse_textures()), tmp_path)
    (tmp_path / entry["rgb"]["files"][0]).unlink()
    with pytest.raises(InputError, match="not found"):
        read_packed(tmp_path, entry)


@pytest.mark.parametrize("name", [".", "..", "sub/rgb_0.png", "..\\rgb_0.png", "rgb\x00.png"])
def test_an_atlas_name_that_is_not_a_plain_file_name_is_refused(tmp_path, name):
    """The reviewer's D6: read_packed followed any name (an absolute path, '../'); a name
    is now one file name in the folder, whatever is there."""
    folder = tmp_path / "textures"
    entry = manifest_copy(write_packed(pack(sparse_textures()), folder))
    (folder / "sub").mkdir()
    (folder / "sub" / "rgb_0.png").write_bytes((folder / "rgb_0.png").read_bytes())
    entry["rgb"]["files"][0] = name
    with pytest.raises(InputError) as err:
        read_packed(folder, entry)
    assert str(err.value).startswith(f"{folder}.rgb.files[0] {name!r} is not a plain file name")


def test_an_atlas_page_that_links_out_of_its_root_is_refused(tmp_path):
    folder = tmp_path / "bundle" / "textures"
    entry = write_packed(pack(sparse_textures()), folder)
    page = folder / entry["alpha"]["files"][0]
    page.rename(tmp_path / "elsewhere.png")
    page.symlink_to(tmp_path / "elsewhere.png")
    with pytest.raises(InputError, match=r"alpha\.files\[0\] 'alpha_0\.png' leads out of"):
        read_packed(folder, entry, root=tmp_path / "bundle")
    (tmp_path / "bundle" / "atlas.png").write_bytes((tmp_path / "elsewhere.png").read_bytes())
    page.unlink()
    page.symlink_to(tmp_path / "bundle" / "atlas.png")  # a link within the root is followed
    np.testing.assert_array_equal(read_packed(folder, entry, root=tmp_path / "bundle").alpha,
                                  read_packed(folder, entry, root=tmp_path).alpha)


def test_bad_textures_are_rejected():
    with pytest.raises(InputError, match="uint8"):
        pack(Textures(np.zeros((1, 2, 4, 4, 4), np.float32), np.ones((1, 2), bool)))
    with pytest.raises(InputError, match="valid"):
        pack(Textures(np.zeros((1, 2, 4, 4, 4), np.uint8), np.ones((2, 2), bool)))
    with pytest.raises(InputError, match="max_per_slot"):
        pack(sparse_textures(), max_per_slot=1)
    assert isinstance(pack(sparse_textures(m=2)), Packed)


def test_working_scales_round_trip_and_bad_ones_are_refused(tmp_path):
    tex = sparse_textures()
    tex.working_scale = np.array([1.0, 0.75, np.nan])
    entry = write_packed(pack(tex), tmp_path)
    assert entry["working_scale"] == [1.0, 0.75, None]
    back = read_packed(tmp_path, entry)
    np.testing.assert_array_equal(back.working_scale, [1.0, 0.75, np.nan])
    np.testing.assert_array_equal(unpack(back).working_scale, [1.0, 0.75, np.nan])
    old = {k: v for k, v in entry.items() if k != "working_scale"}   # bundles written before
    assert np.isnan(read_packed(tmp_path, old).working_scale).all()
    for bad, match in (("abc", "must be a list"), ([1.0, 0.5], "2 working scales for 3 views"),
                       ([1.0, "x", 1.0], "must be numbers"), ([1.0, [2.0], 1.0], "must be numbers")):
        with pytest.raises(InputError, match=match) as err:
            read_packed(tmp_path, {**entry, "working_scale": bad})
        assert str(err.value).startswith(f"{tmp_path}: ") and str(err.value).count(str(tmp_path)) == 1
    # zero, negative or infinite scales mean unknown
    assert np.isnan(read_packed(tmp_path, {**entry, "working_scale": [0, -1, 1e999]}).working_scale).all()


@pytest.fixture(scope="module")
def packed_job(tmp_path_factory):
    """A job folder (8 views at 96 px, level 3) whose stages ran up to and including pack."""
    from treecore import stages
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    base = tmp_path_factory.mktemp("pack_job")
    job = base / "job"
    job.mkdir()
    photos = write_photoset(base / "photos", n_train=8, n_test=0, width=96, height=96, samples=1)
    (job / "input").symlink_to(photos, target_is_directory=True)
    params = parse_params({"reconstruct": {"grid": {"level": 3}}}, PipelineParams)
    stages.run_all(job, params, stages=stages.STAGES[:5])
    return job, params


@pytest.mark.parametrize("target", ["treecore.packing.pack", "treecore.packing.write_packed",
                                    "treecore.report.write_report", "treecore.lod.build_lod"])
def test_a_pack_stage_failing_in_any_branch_keeps_the_last_bundle_whole(packed_job, monkeypatch, target):
    """The stage packs and writes the atlases in threads beside the cells and the report: a
    failure in either thread or in the main one raises, and leaves the bundle of the last
    successful run byte for byte, with no temporary folder beside it."""
    from treecore import stages

    job, params = packed_job
    before = folder_bytes(job / "bundle")
    assert "manifest.json" in before and any(k.startswith("textures/") for k in before)

    def fail(*args, **kwargs):
        raise OSError(f"{target} failed on purpose")

    monkeypatch.setattr(target, fail)
    with pytest.raises(OSError, match="on purpose"):
        stages.run("pack", job, params)
    assert folder_bytes(job / "bundle") == before
    assert [p.name for p in job.iterdir() if p.name.startswith(".bundle")] == []
    monkeypatch.undo()
    stages.run("pack", job, params)                      # and a later run writes it again
    assert folder_bytes(job / "bundle") == before
