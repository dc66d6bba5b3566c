"""The billboard compositor against the plain-numpy reference, view choice, packed input."""
from __future__ import annotations

import numpy as np
import pytest

from treecore.billboard import Textures
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.packing import pack
from treecore.render.billboards import ALPHA_BLEND, render_billboards, straight_rgba

from .reference.billboard import composite as reference_composite
from .reference.billboard import view_weights


def ring(n, radius=6.0, z=1.0, size=24, name="c"):
    return [look_at(f"{name}{k}", [radius * np.cos(a), radius * np.sin(a), z], [0, 0, 0], [0, 0, 1],
                    width=size, height=size - 2, fov_x_rad=0.45)
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]


def random_textures(rng, n_views, m, size, p_valid=0.8, density=0.5):
    rgba = rng.integers(0, 256, (n_views, m, size, size, 4)).astype(np.uint8)
    rgba[..., 3] = np.where(rng.uniform(size=rgba.shape[:-1]) < density, rgba[..., 3], 0)
    rgba[rgba[..., 3] == 0] = 0
    valid = rng.uniform(size=(n_views, m)) < p_valid
    rgba[~valid] = 0
    return Textures(rgba, valid)


def premultiplied(rgba):
    return np.concatenate([rgba[..., :3] * rgba[..., 3:], rgba[..., 3:]], axis=-1)


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("billboard,selection,filt,size", [
    ("cell", "tree", "area", 4), ("area", "cell", "area", 8), ("cell", "tree", "bilinear", 8)])
def test_compositor_matches_the_numpy_reference(seed, billboard, selection, filt, size):
    # 4 texels over ~4 pixels and 8 over ~4 pixels: magnified, about 1:1 and minified billboards
    rng = np.random.default_rng(seed)
    m = 7
    centres = rng.uniform(-0.6, 0.6, (m, 3))
    inputs = ring(5)
    tex = random_textures(rng, len(inputs), m, size)
    az = rng.uniform(0, 2 * np.pi)
    cam = look_at("new", [5 * np.cos(az), 5 * np.sin(az), 1.5], [0, 0, 0], [0, 0, 1], width=26,
                  height=22, fov_x_rad=0.5)
    got = render_billboards(centres, 0.4, tex, inputs, cam, billboard=billboard,
                            view_selection=selection, texel_filter=filt)
    want = reference_composite(centres, 0.4, tex.rgba, tex.valid, inputs, cam, billboard=billboard,
                               view_selection=selection, texel_filter=filt)
    assert got.shape == (22, 26, 4) and got.dtype == np.float32
    assert want[..., 3].max() > 0.3  # the billboards are on screen
    np.testing.assert_allclose(premultiplied(got.astype(np.float64)), want, atol=2e-5)


def test_an_input_view_is_rendered_from_its_own_textures_only():
    rng = np.random.default_rng(1)
    inputs = ring(4)
    tex = random_textures(rng, 4, 3, 4, p_valid=1.0)
    centres = rng.uniform(-0.3, 0.3, (3, 3))
    only = Textures(np.where(np.arange(4)[:, None, None, None, None] == 2, tex.rgba, 0), tex.valid)
    a = render_billboards(centres, 0.3, tex, inputs, inputs[2])
    b = render_billboards(centres, 0.3, only, inputs, inputs[2])
    np.testing.assert_array_equal(a, b)
    assert a[..., 3].max() > 0


def test_ulr_weights_vanish_when_a_third_view_takes_over():
    eyes = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])
    # the new view is at 30 deg from view 0, 60 deg from view 1, 150 deg from view 2
    eye = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6), 0])
    picks = dict(view_weights(np.zeros(3), eye, eyes, [True] * 3))
    p1, p2, p3 = np.pi / 6, np.pi / 3, 5 * np.pi / 6
    r1, r2 = (1 - p1 / p3) / p1, (1 - p2 / p3) / p2
    assert picks[0] == pytest.approx(r1 / (r1 + r2)) and picks[1] == pytest.approx(r2 / (r1 + r2))
    # halfway between views 0 and 1 with the third at the same angle as both: equal weights
    assert dict(view_weights(np.zeros(3), [1, 1, 0], eyes[:2], [True, True])) == \
        pytest.approx({0: 0.5, 1: 0.5})


def test_a_cell_missing_a_texture_uses_the_next_closest_view():
    inputs = ring(4)
    centres = np.zeros((1, 3))
    rgba = np.zeros((4, 1, 4, 4, 4), np.uint8)
    rgba[1, 0] = [255, 0, 0, 255]   # view 1 red, view 3 blue; views 0 and 2 lack the cell
    rgba[3, 0] = [0, 0, 255, 255]
    valid = np.array([[False], [True], [False], [True]])
    out = render_billboards(centres, 0.5, Textures(rgba, valid), inputs, inputs[0])
    inside = out[..., 3] > 0.99
    assert inside.sum() > 4
    # views 1 and 3 are both 90 degrees away: an even blend
    np.testing.assert_allclose(out[inside][:, :3], [[0.5, 0, 0.5]] * int(inside.sum()), atol=1e-6)
    none = Textures(rgba, np.zeros_like(valid))
    assert (render_billboards(centres, 0.5, none, inputs, inputs[0]) == 0).all()


def test_packed_and_unpacked_render_the_same():
    rng = np.random.default_rng(4)
    inputs = ring(6)
    tex = random_textures(rng, 6, 20, 8, density=0.2)
    centres = rng.uniform(-0.7, 0.7, (20, 3))
    cam = look_at("n", [4, 3, 2], [0, 0, 0], [0, 0, 1], width=40, height=30, fov_x_rad=0.6)
    a = render_billboards(centres, 0.3, tex, inputs, cam)
    b = render_billboards(centres, 0.3, pack(tex), inputs, cam)
    np.testing.assert_array_equal(a, b)


def test_a_clear_texture_blends_the_same_packed_as_unpacked():
    """A view that sees a cell and finds no texel above 0 has no slot in the packing: it
    still blends as zeros, pulling alpha down, as unpacked and in the numpy reference (it
    once counted as no texture: twice the alpha between the two views)."""
    inputs = [look_at(f"v{k}", [6 * np.cos(a), 6 * np.sin(a), 0.0], [0, 0, 0], [0, 0, 1], width=16,
                      height=16, fov_x_rad=0.5) for k, a in enumerate([0.0, 0.6])]
    rgba = np.zeros((2, 1, 8, 8, 4), np.uint8)
    rgba[1, 0] = [200, 100, 50, 255]                 # view 1 opaque; view 0 clear, yet valid
    tex = Textures(rgba, np.ones((2, 1), bool))
    packed = pack(tex)
    assert packed.alpha_slot[0, 0] == -1 and packed.alpha_slot[1, 0] == 0
    cam = look_at("mid", [6 * np.cos(0.25), 6 * np.sin(0.25), 0.0], [0, 0, 0], [0, 0, 1], width=16,
                  height=16, fov_x_rad=0.5)
    centres = np.zeros((1, 3))
    want = reference_composite(centres, 0.5, tex.rgba, tex.valid, inputs, cam)
    for t in (tex, packed):
        got = render_billboards(centres, 0.5, t, inputs, cam)
        np.testing.assert_allclose(premultiplied(got.astype(np.float64)), want, atol=2e-5)
    assert 0 < want[..., 3].max() < 0.5                 # between an opaque and a clear view


@pytest.mark.parametrize("floor", [1e-8, 1e-6])
def test_straight_rgba_is_numpys_expression_to_the_bit(floor):
    rng = np.random.default_rng(11)
    pre = rng.uniform(0.0, 1.2, (9, 13, 4)).astype(np.float32)   # over 1 where a splat overshoots
    pre[0, :, 3] = 0.0
    f = np.float32(floor)
    pre[1, :4, 3] = [f, np.nextafter(f, np.float32(1)), np.nextafter(f, np.float32(0)), 1.0]
    pre[2, :, :3] = pre[2, :, 3:] * 2.0                           # colour brighter than its alpha
    a = pre[:, :, 3:4]
    expected = np.concatenate([np.clip(np.where(a > floor, pre[:, :, :3] / np.maximum(a, floor), 0.0), 0, 1),
                               np.clip(a, 0, 1)], axis=2)
    got = straight_rgba(pre.copy(), floor)
    assert got.dtype == np.float32 and got.tobytes() == expected.astype(np.float32).tobytes()
    assert (got[0, :, :3] == 0).all() and (got[1, 0, :3] == 0).all() and (got[1, 1, :3] > 0).all()


def test_background_and_parallel_bands():
    rng = np.random.default_rng(5)
    inputs = ring(3)
    tex = random_textures(rng, 3, 10, 4)
    centres = rng.uniform(-0.5, 0.5, (10, 3))
    cam = inputs[1]
    straight = render_billboards(centres, 0.3, tex, inputs, cam)
    serial = render_billboards(centres, 0.3, tex, inputs, cam, parallel=False)
    np.testing.assert_array_equal(straight, serial)
    on_grey = render_billboards(centres, 0.3, tex, inputs, cam, background=(0.5, 0.5, 0.5))
    a = straight[..., 3:]
    np.testing.assert_allclose(on_grey[..., :3], straight[..., :3] * a + 0.5 * (1 - a), atol=1e-5)
    np.testing.assert_array_equal(on_grey[..., 3], straight[..., 3])


def test_bad_inputs_are_rejected():
    inputs = ring(2)
    tex = Textures(np.zeros((2, 3, 4, 4, 4), np.uint8), np.ones((2, 3), bool))
    with pytest.raises(InputError, match="cells"):
        render_billboards(np.zeros((4, 3)), 0.1, tex, inputs, inputs[0])
    with pytest.raises(InputError, match="views"):
        render_billboards(np.zeros((3, 3)), 0.1, tex, inputs[:1], inputs[0])
    with pytest.raises(InputError, match="cell_size"):
        render_billboards(np.zeros((3, 3)), 0.0, tex, inputs, inputs[0])
    with pytest.raises(InputError, match="view_selection"):
        render_billboards(np.zeros((3, 3)), 0.1, tex, inputs, inputs[0], view_selection="x")
    with pytest.raises(InputError, match="texel_spread"):
        render_billboards(np.zeros((3, 3)), 0.1, tex, inputs, inputs[0], texel_spread=float("nan"))


def test_a_bundle_renders_from_its_packed_atlases(tmp_path):
    from types import SimpleNamespace

    from treecore.grid import Grid
    from treecore.packing import write_packed
    from treecore.render.billboards import render_bundle_billboards

    rng = np.random.default_rng(6)
    inputs = ring(3)
    grid = Grid(np.full(3, -0.75), 1.5, 1, np.array([[0, 1, 1], [1, 1, 1], [2, 1, 2]], np.int32),
                np.full(3, 0.5, np.float32))
    tex = random_textures(rng, 3, 3, 4)
    entry = write_packed(pack(tex), tmp_path / "textures")
    bundle = SimpleNamespace(path=tmp_path, manifest={"textures": entry}, grid=grid, cameras=inputs)
    want = render_billboards(grid.centres(), grid.cell_size, tex, inputs, inputs[0])
    np.testing.assert_array_equal(render_bundle_billboards(bundle, inputs[0]), want)
    np.testing.assert_array_equal(render_bundle_billboards(bundle, inputs[0]), want)  # cached
    with pytest.raises(InputError, match="no billboard textures"):
        render_bundle_billboards(SimpleNamespace(path=tmp_path, manifest={}), inputs[0])


def test_an_input_view_is_re_rendered_from_its_textures_exactly():
    """At an input view the minifying filter takes exactly the texels that sampled each pixel
    (spread 0) and a selected pixel is on every texel of its cell over it, so the view's
    opacity comes back wherever a billboard covers it (shared among the billboards that took
    the pixel), to 8-bit rounding, and its colour wherever one billboard covers it (behind the
    first, a pixel's colour is the paper's fill from its neighbours). On the previous filter
    and selection this scene came back at alpha MAE 0.12 (max 0.57)."""
    from treecore.billboard import generate_textures
    from treecore.params import TextureParams
    from treecore.render.billboards import screen_rects

    from .test_billboard import _random_scene

    g, cam, colour, alpha = _random_scene(2, width=32)
    others = [look_at(f"o{k}", [6 * np.cos(a), 6 * np.sin(a), 1.0], [0, 0, 0], [0, 0, 1], width=32,
                      height=28, fov_x_rad=0.5) for k, a in enumerate((0.5, 2.5, 4.5))]
    cams = [cam] + others
    tex = generate_textures(g, cams, [colour] * 4, [alpha] * 4, TextureParams(size=8), alpha_mode="shared",
                            complete=True, billboard="area", pixels_per_texel=None)
    out = render_billboards(g.centres(), g.cell_size, tex, cams, cam)
    rect, _, ok = screen_rects(g.centres()[g.t < 1], g.cell_size, cam, True)
    cover = np.zeros(alpha.shape, int)
    for (u0, u1, v0, v1), o in zip(rect, ok):
        if o:
            cover[int(np.ceil(v0 - 0.5)):int(np.floor(v1 - 0.5)) + 1,
                  int(np.ceil(u0 - 0.5)):int(np.floor(u1 - 0.5)) + 1] += 1
    covered, once = cover > 0, cover == 1
    assert covered.mean() > 0.3 and once.sum() > 20
    assert (rect[ok == 1, 1] - rect[ok == 1, 0]).max() < 8  # 8 texels over fewer pixels
    got, want = premultiplied(out.astype(np.float64)), premultiplied(np.dstack([colour, alpha]))
    err = np.abs(got - want)
    assert err[covered, 3].max() < 2 / 255 and err[covered, 3].mean() < 0.5 / 255
    assert err[once, :3].max() < 1 / 255


def test_the_filter_narrows_only_on_the_pixels_the_textures_were_sampled_on():
    """pixel_match: 1 for the camera at the textures' working size, 0 a quarter octave off or
    for an unknown scale; the kernel and the reference agree where it lies between."""
    from treecore.render.billboards import pixel_match

    inputs = ring(3, size=40)
    cam = inputs[1]
    assert pixel_match(cam, inputs, [1.0, 1.0, 1.0])[1] == pytest.approx(1.0)
    assert pixel_match(cam.scaled(20, 19), inputs, [1.0, 0.5, 1.0])[1] == pytest.approx(1.0)
    assert pixel_match(cam.scaled(20, 19), inputs, [1.0, 1.0, 1.0])[1] == 0.0
    assert pixel_match(cam, inputs, [1.0, np.nan, 1.0])[1] == 0.0
    assert (pixel_match(cam, inputs, None) == 0).all()
    rng = np.random.default_rng(9)
    tex = random_textures(rng, 3, 7, 8)
    tex.working_scale = np.array([1.0, 0.95, 1.0])  # 0.074 octave: pixel_match 0.70
    centres = rng.uniform(-0.6, 0.6, (7, 3))
    got = render_billboards(centres, 0.4, tex, inputs, cam)
    want = reference_composite(centres, 0.4, tex.rgba, tex.valid, inputs, cam,
                               working_scale=tex.working_scale)
    assert want[..., 3].max() > 0.3
    np.testing.assert_allclose(premultiplied(got.astype(np.float64)), want, atol=2e-5)
    unknown = render_billboards(centres, 0.4, Textures(tex.rgba, tex.valid), inputs, cam)
    assert np.abs(unknown - got).max() > 1e-3  # the match changes the filter


@pytest.mark.parametrize("alpha_a,alpha_b", [(255, 0), (153, 153), (255, 64)])
def test_two_views_blend_their_alphas_by_the_geometric_mean_as_far_as_alpha_blend(alpha_a, alpha_b):
    # disagreeing views (1 and 0) keep (1 - ALPHA_BLEND) of their weighted sum; agreeing ones
    # (0.6 and 0.6) keep 0.6; in between, the mix of the two means
    a, b = alpha_a / 255, alpha_b / 255
    want = (1 - ALPHA_BLEND) * (0.5 * a + 0.5 * b) + ALPHA_BLEND * a ** 0.5 * b ** 0.5
    inputs = ring(4)   # views at 0, 90, 180 and 270 degrees; the new one at 45: weights 0.5 and 0.5
    cam = look_at("mid", [6 * np.cos(np.pi / 4), 6 * np.sin(np.pi / 4), 1.0], [0, 0, 0], [0, 0, 1],
                  width=24, height=22, fov_x_rad=0.45)
    rgba = np.zeros((4, 1, 4, 4, 4), np.uint8)
    rgba[0, 0] = [255, 0, 0, alpha_a]
    rgba[1, 0] = [0, 0, 255, alpha_b]
    valid = np.array([[True], [True], [False], [False]])
    out = render_billboards(np.zeros((1, 3)), 0.5, Textures(rgba, valid), inputs, cam)
    centre = out[11, 12]
    assert centre[3] == pytest.approx(want, abs=1e-5)
    plain = render_billboards(np.zeros((1, 3)), 0.5, Textures(rgba, valid), inputs, cam, alpha_blend=0.0)
    assert plain[11, 12, 3] == pytest.approx(0.5 * (alpha_a + alpha_b) / 255, abs=1e-5)
    with pytest.raises(InputError, match="alpha_blend"):
        render_billboards(np.zeros((1, 3)), 0.5, Textures(rgba, valid), inputs, cam, alpha_blend=1.5)


def _by_texel(pairs) -> dict:
    out: dict = {}
    for k, v in pairs:
        out[k] = out.get(k, 0.0) + v
    return out


def test_texel_taps_match_the_reference_and_stay_quick_for_tiny_billboards():
    """The kernel's 1-D taps against the plain-Python reference, from magnified pixels to
    pixels millions of texels wide (a billboard far smaller than a pixel: such a footprint
    once took a loop over every texel it spans, and a bundle of a tiny scene hung)."""
    import time

    from treecore.render._kernels import _taps

    from .reference.billboard import taps as reference_taps

    rng = np.random.default_rng(5)
    idx, w = np.zeros(20, np.int64), np.zeros(20, np.float64)
    cases = [(rng.uniform(-1, 9), scale, 8, spread)
             for scale in (0.5, 1.5, 7.0, 40.0, 300.0, 4e3)
             for spread in (0.0, 0.25, 0.5, 1.5) for _ in range(20)]
    cases += [(-0.5 * 6e6, 6e6, 8, 0.5), (3e6, 6e6, 4, 0.0), (4.0, 6e6, 8, 0.25)]
    for s, scale, size, spread in cases:
        n = _taps(s, scale, size, True, spread, idx, w)
        ref = _by_texel(reference_taps(s, scale, size, True, spread)) if scale < 1e5 else None
        got = _by_texel(zip(idx[:n].tolist(), w[:n].tolist()))
        assert abs(sum(got.values()) - 1.0) < 1e-9 and all(0 <= k < size for k in got)
        if ref is not None:
            assert got.keys() == ref.keys()
            np.testing.assert_allclose([got[k] for k in ref], list(ref.values()), rtol=1e-9, atol=1e-12)
    start = time.perf_counter()
    for _ in range(1000):
        _taps(1.0, 6e6, 8, True, 0.5, idx, w)
    assert time.perf_counter() - start < 0.5          # a loop over 6e6 texels would take ~10 ms each


def test_at_its_own_size_a_pixel_takes_exactly_the_texels_whose_samples_fell_in_it():
    """Spread 0: a pixel's footprint [s - scale/2, s + scale/2) is half-open as texture
    generation's floor is (``_texel_pixel``: a texel whose centre lies on a pixel boundary
    sampled the pixel to its right). Billboards whose texel centres land on pixel boundaries
    exactly (quarter-pixel corners), no texel clamped into the pixel range: the texels each
    pixel's taps hold are those that sampled it (beyond the texture, its edge texel repeats)."""
    from treecore.billboard._kernels import _pixel_range, _texel_pixel
    from treecore.render._kernels import _taps

    from .reference.billboard import taps as reference_taps

    idx, w = np.zeros(40, np.int64), np.zeros(40, np.float64)
    cases = [(11.75, 13.75, 4), (11.875, 13.875, 8), (12.125, 13.875, 7), (3.75, 5.75, 4), (0.875, 3.875, 12)]
    for u0, u1, size in cases:
        j0, j1 = _pixel_range(u0, u1, 64)
        sampled = {}
        for k in range(size):
            sampled.setdefault(_texel_pixel(u0, u1, k, size, j0, j1), set()).add(k)
        centres = [u0 + (k + 0.5) * (u1 - u0) / size for k in range(size)]
        assert any(float(c).is_integer() for c in centres)
        assert all(j0 <= np.floor(c) < j1 for c in centres)   # no texel clamped into the range
        su = size / (u1 - u0)
        for j in range(j0, j1):
            s = (j + 0.5 - u0) * su
            n = _taps(s, su, size, True, 0.0, idx, w)
            got = _by_texel(zip(idx[:n].tolist(), w[:n].tolist()))
            assert set(got) == sampled[j], (u0, u1, size, j)
            ref = _by_texel(reference_taps(s, su, size, True, 0.0))   # edge texels repeat outside
            assert ref.keys() == got.keys()
            np.testing.assert_allclose([got[k] for k in ref], list(ref.values()), rtol=1e-12)


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_a_billboard_across_the_frame_edge_is_drawn_on_its_visible_part(side):
    """A cell whose billboard straddles an edge of the new view is splatted over the pixels of
    it in frame (the compositor culls only billboards wholly off screen), as in the reference."""
    from treecore.render.billboards import screen_rects

    inputs = ring(4)
    cam = look_at("new", [6.0, 0.0, 0.0], [0, 0, 0], [0, 0, 1], width=24, height=20, fov_x_rad=0.45)
    offset = {"left": [0, -1.3, 0], "right": [0, 1.3, 0], "top": [0, 0, 1.1], "bottom": [0, 0, -1.1]}[side]
    centres = np.array([offset], float)
    rgba = np.zeros((4, 1, 4, 4, 4), np.uint8)
    rgba[:, 0] = [200, 100, 50, 255]
    tex = Textures(rgba, np.ones((4, 1), bool))
    rect, _, _ = screen_rects(centres, 0.5, cam, False)
    u0, u1, v0, v1 = rect[0]
    assert {"left": u0 < 0 < u1, "right": u0 < 24 < u1, "top": v0 < 0 < v1, "bottom": v0 < 20 < v1}[side]
    got = render_billboards(centres, 0.5, tex, inputs, cam)
    want = reference_composite(centres, 0.5, tex.rgba, tex.valid, inputs, cam)
    assert (want[..., 3] > 0.99).sum() >= 4
    np.testing.assert_allclose(premultiplied(got.astype(np.float64)), want, atol=2e-5)
