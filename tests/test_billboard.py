"""§6 texture generation: hand-made cases, the numpy reference, visibility, numerics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from treecore.billboard import Textures, generate_textures, generate_view_textures
from treecore.billboard.api import bayer, tie_order
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.params import TextureParams

from .reference.billboard import view_textures as reference_view_textures

M = 8
W = 32          # image side; a cell of edge 1 at distance D spans exactly M pixels
D = 10.0


def frontal_camera(width=W, span=M, name="v"):
    """Looks down -Z from (0, 0, D): the unit cell at the origin spans ``span`` pixels
    (with the defaults, the pixels [12, 20)^2)."""
    fov = 2 * math.atan(0.5 * width / (span * D))
    return look_at(name, [0.0, 0.0, D], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], width=width, height=width,
                   fov_x_rad=fov)


def cells(coords, t, level=1):
    """Unit cells of a level-1 grid centred on the origin: coords (1, 1, 1) is the origin."""
    side = 3.0 ** level
    return Grid(np.full(3, -side / 2), side, level, np.asarray(coords, np.int32),
                np.asarray(t, np.float32))


def region(values, fill=0.0):
    """A W x W image holding ``values`` (8 x 8[, c]) over the pixels [12, 20)^2."""
    values = np.asarray(values, np.float32)
    img = np.full((W, W) + values.shape[2:], fill, np.float32)
    img[12:20, 12:20] = values
    return img


def run(grid, alpha, colour=None, **kw):
    colour = np.full((W, W, 3), 0.5, np.float32) if colour is None else colour
    kw.setdefault("pixels_per_texel", None)
    params = TextureParams(size=M, mode=kw.pop("mode", "paper"), hull=kw.pop("use_hull", True))
    return generate_view_textures(grid, frontal_camera(), colour, alpha, params, **kw)


# ---------------------------------------------------------------------------- hand-made cases
def test_one_cell_selects_the_texels_whose_pixels_match_its_transparency():
    rng = np.random.default_rng(3)
    a = rng.permutation(np.linspace(0.02, 0.98, 64)).reshape(8, 8).astype(np.float32)
    colour = region(rng.uniform(0, 1, (8, 8, 3)))
    out = run(cells([[1, 1, 1]], [0.5]), region(a), colour)
    assert out.valid.tolist() == [True]
    # one billboard: N_curr = 1, t_curr = t_p, so H = 1 / |t_p - 0.5|: the 32 closest to 0.5
    expected = np.zeros(64, bool)
    expected[np.argsort(np.abs((1 - a.ravel()) - 0.5), kind="stable")[:32]] = True
    got = out.rgba[0, :, :, 3] > 0
    assert np.array_equal(got.ravel(), expected)
    np.testing.assert_array_equal(out.rgba[0, :, :, 3][got], np.floor(a[got] * 255 + 0.5))
    np.testing.assert_array_equal(out.rgba[0, :, :, :3][got],
                                  np.floor(colour[12:20, 12:20][got] * 255 + 0.5))
    assert (out.rgba[0][~got] == 0).all()
    assert out.stats["texels_selected"] == 32


def test_two_cells_in_a_row_share_the_pixels():
    # alpha_p = 0.75 = 1 - 0.5 * 0.5: both cells have t_c = 0.5, t_curr == t_c ** N_curr exactly
    g = cells([[1, 1, 1], [1, 1, 0]], [0.5, 0.5])  # the origin (front) and one cell behind
    out = run(g, region(np.full((8, 8), 0.75)))
    front, back = out.rgba[0, :, :, 3] > 0, out.rgba[1, :, :, 3] > 0
    # front: every H is 1 / eps (finite), ties go in ordered-dither order: Bayer ranks < 32
    assert np.array_equal(front, bayer(8) < 32)
    # back: the front's left-over pixels are older, so it takes exactly those
    assert np.array_equal(back, ~front)
    assert set(np.unique(out.rgba[:, :, :, 3])) == {0, 191}
    assert np.isfinite(out.rgba.astype(float)).all()


def test_removed_pixels_are_filled_from_their_neighbours():
    colour = region(np.concatenate([np.tile([1.0, 0, 0], (4, 8, 1)), np.tile([0, 0, 1.0], (4, 8, 1))]))
    g = cells([[1, 1, 1], [1, 1, 0]], [0.5, 1e-3])
    out = run(g, region(np.full((8, 8), 0.75)), colour, ties="index")
    front, back = out.rgba[0], out.rgba[1]
    assert (front[:4, :, 3] > 0).all() and (front[4:, :, 3] == 0).all()   # rows 0-3, in index order
    assert (front[:4, :, :3] == [255, 0, 0]).all()
    # the back cell takes floor(0.999 * 64) = 63 texels, the front's left-overs (older) first,
    # and finds the front's red pixels refilled from the blue rows below them
    taken = back[:, :, 3] > 0
    assert taken.sum() == math.floor((1 - 1e-3) * 64 + 1e-6)
    assert (back[taken][:, :3] == [0, 0, 255]).all()


def test_naive_mode_shares_the_pixel_opacity_between_its_billboards():
    g = cells([[1, 1, 1], [1, 1, 0]], [0.5, 0.5])
    out = run(g, region(np.full((8, 8), 0.75)), mode="naive")
    # every texel of both: alpha 1 - 0.25 ** (1 / 2) = 0.5
    assert (out.rgba[:, :, :, 3] == 128).all()


# ---------------------------------------------------------------------------- visibility
def layers_and_one_behind(t_layer, t_back, n_layers=2):
    """3 x 3 layers of unit cells at z = 1 (pixels [2.7, 29.3)^2) and z = 0 ([4, 28)^2), and
    one cell behind their middle at z = -1."""
    layers = [[x, y, z] for z in (2, 1)[:n_layers] for x in range(3) for y in range(3)]
    return cells(layers + [[1, 1, 0]], [t_layer] * len(layers) + [t_back])


def test_a_texture_hidden_behind_opaque_billboards_is_culled():
    # an opaque cell takes floor(0.999 * 64) = 63 texels: the layer behind the first takes its
    # one hole, so two layers hide the last cell
    g = layers_and_one_behind(1e-3, 0.5)
    opaque = np.ones((W, W), np.float32)
    kept = run(g, opaque, complete=True)
    assert kept.valid.all() and (kept.rgba[18, :, :, 3] > 0).any()   # §6 textures it all the same
    culled = run(g, opaque, complete=True, cull_below=0.002)
    gone = ~culled.valid
    assert culled.valid[:9].all() and gone[18]          # the first layer shows, the last cell not
    assert culled.stats["cells_occluded"] == gone.sum() < 9   # most of the second shows through holes
    assert (culled.rgba[gone] == 0).all()
    np.testing.assert_array_equal(culled.rgba[~gone], kept.rgba[~gone])   # the rest is untouched


def test_a_texture_seen_through_translucent_billboards_is_kept():
    # alpha_p = 0.75: the layers leave pixels open
    g = layers_and_one_behind(0.5, 0.5)
    out = run(g, np.full((W, W), 0.75, np.float32), cull_below=0.002)
    assert out.valid.all() and out.stats["cells_occluded"] == 0
    # one opaque layer leaves a hole (63 of 64 texels) the last cell shows through
    one = run(layers_and_one_behind(1e-3, 0.5, n_layers=1), np.ones((W, W), np.float32),
              complete=True, cull_below=0.002)
    assert one.valid.all() and one.stats["cells_occluded"] == 0


def test_cells_the_view_cannot_see_get_no_texture():
    # behind the camera (z = 13 > D), out of frame (x = 13), partly out of frame (x = 2 pixels
    # from the edge), and one fully in view
    g = Grid(np.array([-13.5, -13.5, -13.5]), 27.0, 3, np.array(
        [[13, 13, 26], [26, 13, 13], [13 + 2, 13, 13], [13, 13, 13]], np.int32),
        np.full(4, 0.5, np.float32))
    alpha = np.full((W, W), 0.5, np.float32)
    out = generate_view_textures(g, frontal_camera(), np.full((W, W, 3), 0.5, np.float32), alpha,
                                 TextureParams(size=M), pixels_per_texel=None)
    assert out.valid.tolist() == [False, False, False, True]
    assert (out.rgba[:3] == 0).all()
    assert out.stats["cells_partly_out_of_frame"] == 1
    assert out.stats["cells_behind_or_empty"] == 2


def test_empty_and_opaque_cells_keep_everything_finite():
    # an empty cell (t = 1), a fully opaque one (t = 0, clamped), alpha exactly 1 everywhere
    g = cells([[1, 1, 2], [1, 1, 1], [1, 1, 0]], [1.0, 0.0, 1e-3])
    alpha = np.ones((W, W), np.float32)
    out = run(g, alpha)
    assert out.valid.tolist() == [False, True, True]
    assert (out.rgba[0] == 0).all()
    assert (out.rgba[1, :, :, 3] == 255).sum() == 63  # floor((1 - 1e-6) * 64)
    assert (out.rgba[2, :, :, 3] == 255).sum() == 63  # floor(0.999 * 64)


def test_zero_opacity_everywhere_selects_nothing():
    g = cells([[1, 1, 1]], [0.999])
    out = run(g, np.zeros((W, W), np.float32))
    assert out.valid.tolist() == [True] and (out.rgba == 0).all()


# ---------------------------------------------------------------------------- reference
def _random_scene(seed, width=40):
    rng = np.random.default_rng(seed)
    coords = np.array(np.meshgrid(range(3), range(3), range(3), indexing="ij")).reshape(3, -1).T
    keep = rng.uniform(size=27) < 0.7
    t = rng.uniform(0.05, 0.95, 27).astype(np.float32)
    t[rng.uniform(size=27) < 0.1] = 1.0
    g = Grid(np.full(3, -0.75), 1.5, 1, coords[keep].astype(np.int32), t[keep])
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.6, 0.8)
    eye = 6.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cam = look_at("r", eye, rng.uniform(-0.2, 0.2, 3), [0, 0, 1], width=width, height=width - 4,
                  fov_x_rad=0.5)
    alpha = rng.uniform(0, 1, (width - 4, width)).astype(np.float32)
    alpha[alpha < 0.2] = 0.0
    alpha[alpha > 0.9] = 1.0
    colour = rng.uniform(0, 1, (width - 4, width, 3)).astype(np.float32)
    return g, cam, colour, alpha


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("mode,ties,billboard,size", [
    ("paper", "dither", "cell", 4), ("paper", "index", "area", 4), ("naive", "dither", "area", 4),
    ("paper", "dither", "area", 8)])  # 4 texels over ~6.5 pixels, and 8: several texels a pixel
def test_kernel_matches_the_numpy_reference(seed, mode, ties, billboard, size):
    g, cam, colour, alpha = _random_scene(seed)
    out = generate_view_textures(g, cam, colour, alpha, TextureParams(size=size, mode=mode),
                                 pixels_per_texel=None, ties=ties, billboard=billboard)
    rgba, valid = reference_view_textures(g.centres(), g.cell_size, g.t, cam, colour, alpha, size,
                                          mode=mode, ties=ties, billboard=billboard)
    assert valid.any()
    np.testing.assert_array_equal(out.valid, valid)
    np.testing.assert_array_equal(out.rgba, rgba)


# ---------------------------------------------------------------------------- API
def test_all_views_in_parallel_equal_one_by_one():
    g, cam, colour, alpha = _random_scene(7, width=48)
    cams = [cam, look_at("b", [0, -6, 1], [0, 0, 0], [0, 0, 1], width=48, height=44, fov_x_rad=0.5)]
    calls = []
    kw = dict(params=TextureParams(size=4), pixels_per_texel=1.0)
    par = generate_textures(g, cams, [colour] * 2, [alpha] * 2, progress=lambda d, n: calls.append(d), **kw)
    ser = generate_textures(g, cams, [colour] * 2, [alpha] * 2, parallel=False, **kw)
    one = generate_textures(g, cams, [colour] * 2, [alpha] * 2, view_indices=[1], **kw)
    assert isinstance(par, Textures) and par.rgba.shape == (2, len(g), 4, 4, 4)
    np.testing.assert_array_equal(par.rgba, ser.rgba)
    np.testing.assert_array_equal(one.rgba[0], ser.rgba[1])
    assert sorted(calls) == [1, 2]


def test_working_resolution_puts_about_one_pixel_under_each_texel():
    g = cells([[1, 1, 1]], [0.5])
    cam = frontal_camera(width=128, span=32)  # the cell spans 32 pixels: the view is shrunk 4x
    out = generate_view_textures(g, cam, np.full((128, 128, 3), 0.5, np.float32),
                                 np.full((128, 128), 0.5, np.float32), TextureParams(size=M))
    assert out.stats["working_size"] == [32, 32]
    assert (out.rgba[0, :, :, 3] > 0).sum() == 32


def test_tie_order_is_a_permutation():
    for size in (4, 8, 16):
        for ties in ("dither", "index"):
            assert sorted(tie_order(size, ties)) == list(range(size * size))


def test_bad_inputs_are_rejected_with_the_argument_named():
    g = cells([[1, 1, 1]], [0.5])
    cam = frontal_camera()
    good_c, good_a = np.zeros((W, W, 3), np.float32), np.zeros((W, W), np.float32)
    with pytest.raises(InputError, match="alpha"):
        generate_view_textures(g, cam, good_c, np.zeros((W, W + 1), np.float32))
    with pytest.raises(InputError, match="colour"):
        generate_view_textures(g, cam, np.zeros((W, W), np.float32), good_a)
    bad = good_a.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        generate_view_textures(g, cam, good_c, bad)
    with pytest.raises(InputError, match="alpha_mode"):
        generate_view_textures(g, cam, good_c, good_a, alpha_mode="bogus")
    with pytest.raises(InputError, match="one entry per view"):
        generate_textures(g, [cam], [good_c], [])


def test_view_textures_file_round_trip(tmp_path):
    g, cam, colour, alpha = _random_scene(2)
    out = generate_view_textures(g, cam, colour, alpha, TextureParams(size=4), billboard="area")
    back = type(out).load(out.save(tmp_path / "view_0.npz"))
    np.testing.assert_array_equal(back.rgba, out.rgba)
    np.testing.assert_array_equal(back.valid, out.valid)
    assert back.stats == out.stats and back.billboard == "area"
    assert Textures.stack([back, out]).billboard == "area"
    with pytest.raises(InputError, match="view-textures"):
        type(out).load(tmp_path / "missing.npz")


def test_completion_gives_unselected_pixels_to_the_front_most_billboard():
    """Beyond the paper: a nearly empty cell selects no texel, yet its pixels hold alpha 0.6;
    with ``complete`` the front cell takes them all, the back cell none, and alpha is kept."""
    grid = cells([[1, 1, 2], [1, 1, 1]], [0.995, 0.995])  # (1, 1, 2) is nearer the camera
    alpha = region(np.full((8, 8), 0.6))
    plain = run(grid, alpha)
    assert (plain.rgba[..., 3] == 0).all()  # floor(0.005 * 64) = 0 texels each
    done = run(grid, alpha, complete=True)
    front, back = done.rgba[0], done.rgba[1]
    assert (front[..., 3] == round(0.6 * 255)).sum() > 0
    assert (back[..., 3] == 0).all()
    # the front billboard covers its footprint fully where the photo has alpha
    assert (front[..., 3] > 0).mean() > 0.5


def test_shared_alpha_never_drops_a_selected_texel():
    """ALPHA_SHARED: a texel's alpha becomes 1 - t_p ** (1 / k) but stays at least 1/255 where
    selected. Three opaque cells in a row each take 63 texels over pixels of alpha 1/255: most
    are taken 3 times, 1 - (254/255) ** (1/3) rounds to 0, and every texel taken in the
    pixel mode must still show."""
    g = cells([[1, 1, 2], [1, 1, 1], [1, 1, 0]], [1e-3, 1e-3, 1e-3])
    alpha = region(np.full((8, 8), 1 / 255))
    pixel = run(g, alpha)
    shared = run(g, alpha, alpha_mode="shared")
    taken = pixel.rgba[..., 3] > 0
    assert taken.sum() >= 3 * 60
    np.testing.assert_array_equal(shared.rgba[..., 3] > 0, taken)
    assert (shared.rgba[..., 3][taken] == 1).all()
