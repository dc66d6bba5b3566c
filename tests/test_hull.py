"""The sub-cell visual hull: its bits against a numpy reference, and how textures and the
volume render use it (hand-made cases whose answer is known)."""
from __future__ import annotations

import numpy as np
import pytest

from treecore.bundle import load_bundle, write_cells
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.hull import SUB, WORDS, hull_bits, hull_fraction
from treecore.render import render_volume

from .test_billboard import D, W, cells, frontal_camera, region, run

ALL = np.full((1, WORDS), np.iinfo(np.uint64).max, np.uint64)


def bits_where(keep) -> np.ndarray:
    """Hull bits (1, WORDS) of one cell from a predicate keep(i, j, k) on its sub-cells."""
    flat = np.zeros(SUB ** 3, np.uint8)
    for i in range(SUB):
        for j in range(SUB):
            for k in range(SUB):
                flat[(i * SUB + j) * SUB + k] = bool(keep(i, j, k))
    return np.packbits(flat, bitorder="little").view(np.uint64).reshape(1, WORDS).copy()


def reference_bits(grid, cameras, masks):
    """Plain numpy: a sub-cell is in when its centre lands on foreground in every mask whose
    frame holds it."""
    step = grid.cell_size / SUB
    ijk = np.stack(np.meshgrid(*[np.arange(SUB)] * 3, indexing="ij"), -1).reshape(-1, 3)
    out = np.zeros((len(grid), SUB ** 3), np.uint8)
    for c, corner in enumerate(grid.corners()):
        pts = corner + (ijk + 0.5) * step
        inside = np.ones(len(pts), bool)
        for cam, mask in zip(cameras, masks):
            px, depth = cam.project(pts)
            u, v = np.floor(px[:, 0]).astype(int), np.floor(px[:, 1]).astype(int)
            held = (depth > 0) & (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)
            inside &= ~held | (mask[np.clip(v, 0, cam.height - 1), np.clip(u, 0, cam.width - 1)] > 0)
        out[c] = inside
    return np.packbits(out, axis=1, bitorder="little").view(np.uint64)


def test_hull_bits_match_the_numpy_reference():
    rng = np.random.default_rng(5)
    grid = cells([[1, 1, 1], [0, 1, 1], [2, 0, 1]], [0.5, 0.7, 0.9])
    cams = [look_at(f"v{k}", [8 * np.cos(a), 1.5 * k - 1, 8 * np.sin(a)], [0, 0, 0], [0, 1, 0],
                    width=40, height=30, fov_x_rad=0.9) for k, a in enumerate([0.1, 1.3, 2.9])]
    masks = [(rng.uniform(size=(30, 40)) < 0.8).astype(np.float32) for _ in cams]
    got = hull_bits(grid, cams, masks, max_side=4096)
    assert got.shape == (3, WORDS) and got.dtype == np.uint64
    assert np.array_equal(got, reference_bits(grid, cams, masks))
    assert 0.0 < hull_fraction(got).min() and hull_fraction(got).max() < 1.0


def test_a_view_that_sees_only_background_empties_the_hull_and_one_outside_tests_nothing():
    grid = cells([[1, 1, 1]], [0.5])
    cam = frontal_camera()
    assert not hull_bits(grid, [cam], [np.zeros((W, W), np.float32)]).any()
    away = look_at("away", [0, 0, D], [0, 0, 2 * D], [0, 1, 0], width=W, height=W, fov_x_rad=0.5)
    assert np.array_equal(hull_bits(grid, [away], [np.zeros((W, W), np.float32)]), ALL)


def test_a_shrunk_silhouette_holds_every_pixel_a_photo_pixel_under_it_covers():
    # one faint foreground pixel (alpha 1.5 / 255, just over the threshold) in every 2 x 2 block
    # over the cell: at full size they leave holes in the hull; shrunk to half size (area
    # average: 0.375 / 255 a pixel) every shrunk pixel still holds foreground, so the whole cell
    grid = cells([[1, 1, 1]], [0.5])
    faint = np.zeros((W, W), np.float32)
    faint[12:20:2, 12:20:2] = 1.5 / 255
    assert not np.array_equal(hull_bits(grid, [frontal_camera()], [faint]), ALL)
    assert np.array_equal(hull_bits(grid, [frontal_camera()], [faint], max_side=W // 2), ALL)
    # and below the threshold at full size, nothing is foreground at half size either
    assert not hull_bits(grid, [frontal_camera()], [faint / 2], max_side=W // 2).any()


def _dilated(mask, d):
    """Plain numpy: the maximum of ``mask`` over the (2 d + 1)^2 window about each pixel."""
    h, w = mask.shape
    pad = np.pad(mask, d)
    return np.max([pad[d + dy:d + dy + h, d + dx:d + dx + w] for dy in range(-d, d + 1)
                   for dx in range(-d, d + 1)], axis=0)


def test_dilated_silhouettes_give_the_hull_of_the_masks_grown_by_that_many_pixels():
    rng = np.random.default_rng(7)
    grid = cells([[1, 1, 1], [0, 1, 1], [2, 0, 1]], [0.5, 0.7, 0.9])
    cams = [look_at(f"v{k}", [8 * np.cos(a), 1.5 * k - 1, 8 * np.sin(a)], [0, 0, 0], [0, 1, 0],
                    width=40, height=30, fov_x_rad=0.9) for k, a in enumerate([0.1, 1.3, 2.9])]
    masks = [(rng.uniform(size=(30, 40)) < 0.08).astype(np.float32) for _ in cams]   # sparse specks
    got = {d: hull_bits(grid, cams, masks, max_side=4096, dilate_px=d) for d in (1, 2)}
    for d in (1, 2):
        assert np.array_equal(got[d], reference_bits(grid, cams, [_dilated(m, d) for m in masks]))
    assert not np.array_equal(got[1], got[2])


# ---------------------------------------------------------------------------- textures
def test_a_pixel_goes_to_the_cell_its_ray_crosses_inside_the_hull():
    # two cells on the line of sight, opaque pixels over both; the hull holds only the back cell
    grid = cells([[1, 1, 2], [1, 1, 1]], [0.5, 0.5])   # front (z = 1), back (z = 0)
    alpha = region(np.full((8, 8), 1.0))
    plain = run(grid, alpha, complete=True)
    assert (plain.rgba[0, :, :, 3] > 0).sum() == 32      # the paper: the front cell takes its share
    hull = np.concatenate([np.zeros((1, WORDS), np.uint64), ALL])
    out = run(grid, alpha, complete=True, hull=hull)
    assert (out.rgba[0, :, :, 3] > 0).sum() == 0          # no hull on its rays: never taken
    assert (out.rgba[1, :, :, 3] > 0).sum() == 64         # the back cell takes every pixel
    # TextureParams.hull off: the bits are ignored, the paper's choice again
    assert np.array_equal(run(grid, alpha, complete=True, hull=hull, use_hull=False).rgba, plain.rgba)


def test_texels_whose_rays_cross_the_hull_are_taken_first():
    # the hull is the cell's left half (x < 0.5) seen from +z: the cell's 32 texels must be those
    grid = cells([[1, 1, 1]], [0.5])
    alpha = region(np.full((8, 8), 0.5))
    out = run(grid, alpha, hull=bits_where(lambda i, j, k: i < SUB // 2))
    taken = out.rgba[0, :, :, 3] > 0
    assert taken[:, :4].all() and not taken[:, 4:].any()
    # without the hull the dither spreads the 32 texels over both halves
    assert (run(grid, alpha).rgba[0, :, 4:, 3] > 0).any()


def test_textures_take_hull_bits_of_the_grid_shape_only():
    grid = cells([[1, 1, 1]], [0.5])
    with pytest.raises(InputError, match="hull bits"):
        run(grid, region(np.full((8, 8), 0.5)), hull=np.zeros((2, WORDS), np.uint64))


# ---------------------------------------------------------------------------- volume render
def axis_camera():
    return frontal_camera(width=W, span=8)


def test_volume_render_with_a_full_hull_is_the_uniform_render():
    grid = cells([[1, 1, 1], [1, 1, 2]], [0.3, 0.6])
    colour = np.array([[0.2, 0.5, 0.8], [0.9, 0.1, 0.1]], np.float32)
    for weighted in (False, True):
        plain = render_volume(grid, colour, axis_camera(), weighted=weighted)
        full = render_volume(grid, colour, axis_camera(), weighted=weighted, hull=np.repeat(ALL, 2, 0))
        assert np.allclose(plain, full, atol=1e-6)


def test_volume_render_concentrates_the_opacity_on_the_hull():
    # hull = left half in x: rays through it see t ** (1 / 0.5), rays through the right half t ** 0
    t = 0.6
    grid = cells([[1, 1, 1]], [t])
    colour = np.full((1, 3), 0.5, np.float32)
    hull = bits_where(lambda i, j, k: i < SUB // 2)
    assert hull_fraction(hull)[0] == 0.5
    img = render_volume(grid, colour, axis_camera(), weighted=True, hull=hull)
    a = img[:, :, 3]
    # the cell spans pixels [12, 20); its left half [12, 16) (x right in the image)
    assert np.allclose(a[13:19, 12:15], 1 - t ** 2, atol=2e-3)
    assert np.allclose(a[13:19, 17:20], 0.0, atol=1e-6)
    # an empty hull (phi 0) keeps the uniform cell, finite
    none = render_volume(grid, colour, axis_camera(), weighted=True, hull=np.zeros((1, WORDS), np.uint64))
    assert np.isfinite(none).all() and np.allclose(none[15, 15, 3], 1 - t, atol=2e-3)


@pytest.mark.parametrize("weighted", [True, False])
def test_a_ray_through_the_cells_depth_sees_its_transparency_whichever_slab_holds_the_hull(weighted):
    # the hull one slab of sub-cells across the line of sight (phi 1/8): a ray along it through
    # the whole depth of the cell crosses the slab for 1/8 of its length, t ** ((1/8) / (1/8)),
    # for the slabs at the cell's near and far faces as for those inside
    t = 0.6
    grid = cells([[1, 1, 1]], [t])
    for k0 in range(SUB):
        hull = bits_where(lambda i, j, k: k == k0)
        a = render_volume(grid, np.full((1, 3), 0.5, np.float32), axis_camera(), weighted=weighted,
                          hull=hull)[..., 3]
        np.testing.assert_allclose(a[13:19, 13:19], 1 - t, atol=2e-3, err_msg=f"slab k = {k0}")


# ---------------------------------------------------------------------------- bundle
def test_bundle_cells_carry_the_hull_and_refuse_a_malformed_one(tmp_path):
    import json

    from treecore.bundle import base_manifest

    grid = cells([[1, 1, 1], [0, 1, 1]], [0.5, 0.7])
    hull = np.concatenate([ALL, bits_where(lambda i, j, k: k < 2)])
    write_cells(tmp_path, grid, np.zeros((2, 3), np.float32), hull)
    manifest = base_manifest(grid, [frontal_camera()])
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert np.array_equal(load_bundle(tmp_path).hull, hull)
    with np.load(tmp_path / "cells.npz") as f:
        arrays = {k: f[k] for k in f.files}
    np.savez(tmp_path / "cells.npz", **{**arrays, "hull": hull[:1]})
    with pytest.raises(InputError, match="cells.npz: hull bits"):
        load_bundle(tmp_path)


def test_the_pipeline_records_the_hull_and_the_bundle_carries_it(tiny_bundle_dir):
    bundle = load_bundle(tiny_bundle_dir)
    assert bundle.hull is not None and bundle.hull.shape == (len(bundle.grid), WORDS)
    phi = hull_fraction(bundle.hull)
    # every kept cell is in the photos' hull somewhere, and the hull is finer than the cells
    assert (phi > 0).mean() > 0.9 and phi.mean() < 0.9


@pytest.mark.parametrize("front_half", ["far", "near"])
def test_a_cells_near_and_far_halves_score_alike_along_the_ray(front_half):
    """The hull score samples the ray evenly over the cell's depth (HULL_SAMPLES points from -1
    to +1 half edges): the near half of a cell (seen from +z, z > 0.5) scores as much as the
    far half. So where two cells on the line of sight hold one half of their hull each, their
    scores tie and completion gives the pixels to the front-most, as with no hull at all."""
    grid = cells([[1, 1, 2], [1, 1, 1]], [0.995, 0.995])   # (1, 1, 2) in front; no texel selected
    alpha = region(np.full((8, 8), 0.6))
    near = bits_where(lambda i, j, k: k >= SUB // 2)
    far = bits_where(lambda i, j, k: k < SUB // 2)
    hull = np.concatenate([far, near] if front_half == "far" else [near, far])
    out = run(grid, alpha, complete=True, hull=hull)
    plain = run(grid, alpha, complete=True)
    assert (out.rgba[0, ..., 3] > 0).sum() > 32 and (out.rgba[1, ..., 3] == 0).all()
    np.testing.assert_array_equal(out.rgba, plain.rgba)
