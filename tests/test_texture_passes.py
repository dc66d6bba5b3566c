"""The passes around §6's texture selection (completion, shared alpha, occlusion culling, hull
scores), each kernel called on small made-up inputs and compared with its plain-numpy
reference (``tests/reference/texture_passes.py``)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from treecore.billboard import _kernels
from treecore.camera import look_at
from treecore.hull import UNITS, WORDS

from .reference import texture_passes as ref
from .reference.billboard import footprint, pixel_range

VISIBLE, PARTIAL = _kernels.STATUS_VISIBLE, _kernels.STATUS_PARTIAL


def layout(rng, m, h, w, size, *, twins=2, spans=(0.6, 2.5)):
    """Footprints of ``m`` cells in an h x w view, as ``_footprints`` gives them: rect (m, 4),
    pixel ranges (m, 4), status (m,), and an order of the cells that cover a pixel (random: it
    stands for front to back). Spans from under M to over 2 M pixels, some partly out of the
    frame, and ``twins`` cells with the footprint of another (cells at equal depth)."""
    rect = np.zeros((m, 4))
    prange = np.zeros((m, 4), np.int32)
    status = np.zeros(m, np.uint8)
    for c in range(m):
        if c >= m - twins:
            rect[c] = rect[rng.integers(0, m - twins)]
        else:
            su, sv = rng.uniform(*spans, 2) * size
            u0, v0 = rng.uniform(-0.3 * size, w - 0.7 * su), rng.uniform(-0.3 * size, h - 0.7 * sv)
            rect[c] = u0, u0 + su, v0, v0 + sv
        u0, u1, v0, v1 = rect[c]
        (i0, i1), (j0, j1) = pixel_range(v0, v1, h), pixel_range(u0, u1, w)
        if i1 <= i0 or j1 <= j0:
            continue
        prange[c] = i0, i1, j0, j1
        hu, hv = (u1 - u0) / (2 * size), (v1 - v0) / (2 * size)
        seen = u0 + hu >= 0 and u1 - hu <= w and v0 + hv >= 0 and v1 - hv <= h
        status[c] = VISIBLE if seen else PARTIAL
    order = rng.permutation(np.flatnonzero(status >= PARTIAL)).astype(np.int64)
    return rect, prange, status, order


def photo(rng, h, w):
    """alpha (h, w) float32 with exact 0s and 1s, some below half of 1/255; colour (h, w, 3)."""
    alpha = rng.uniform(0, 1, (h, w)).astype(np.float32)
    alpha[rng.uniform(size=(h, w)) < 0.2] = 0.0
    alpha[rng.uniform(size=(h, w)) < 0.1] = 1.0
    alpha[rng.uniform(size=(h, w)) < 0.05] = 1e-3     # alpha > 0 that rounds to uint8 0
    return alpha, rng.uniform(0, 1, (h, w, 3)).astype(np.float32)


def selection(rng, rect, prange, status, order, size, h, w, alpha):
    """A state the selection loop can leave: times (h, w) int32 (1..3 on some pixels), stamp
    (h, w) int64 (the last cell that selected the pixel, -1 for none), rgba (m, M, M, 4) uint8:
    of the visible cells over a selected pixel, some carry it on all their texels there."""
    m = len(rect)
    times = np.zeros((h, w), np.int32)
    stamp = np.full((h, w), -1, np.int64)
    rgba = np.zeros((m, size, size, 4), np.uint8)
    picked = rng.uniform(size=(h, w)) < 0.4
    times[picked] = rng.integers(1, 4, picked.sum())
    for c in order:
        if status[c] != VISIBLE:
            continue
        mine = {}
        for x, p in ref.texel_pixels(rect, prange, c, size).items():
            mine.setdefault(p, []).append(x)
        for p, xs in mine.items():
            if picked[p] and rng.uniform() < 0.5 and ref.u8(float(alpha[p])) > 0:
                stamp[p] = c
                for x in xs:
                    rgba[c, x // size, x % size] = [*rng.integers(0, 256, 3), ref.u8(float(alpha[p]))]
    return times, stamp, rgba


# ---------------------------------------------------------------------------- completion
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("with_hull", [False, True])
def test_completion_matches_the_numpy_reference(seed, with_hull):
    rng = np.random.default_rng(seed)
    size, h, w = (4, 8)[seed % 2], 22, 26
    rect, prange, status, order = layout(rng, 14, h, w, size)
    alpha, colour = photo(rng, h, w)
    times, stamp, rgba = selection(rng, rect, prange, status, order, size, h, w, alpha)
    m = len(rect)
    # few score levels: ties between cells over a pixel are frequent
    hull = rng.integers(0, 3, (m if with_hull else 0, size * size)).astype(np.uint8)
    want = ref.complete(order, rect, prange, status, colour, alpha, size, times, stamp, hull, rgba)
    got_t, got_s, got_rgba = times.copy(), stamp.copy(), rgba.copy()
    n = _kernels._complete(order, rect, prange, status, colour, alpha, size, got_t, got_s, hull,
                           got_rgba)
    assert want[3] > 0 and (want[1] == 0).any()          # pixels taken, and some left (alpha 0, no cell)
    np.testing.assert_array_equal(got_rgba, want[0])
    np.testing.assert_array_equal(got_t, want[1])
    np.testing.assert_array_equal(got_s, want[2])
    assert n == want[3]


def test_completion_gives_a_tie_to_the_first_in_order_and_the_most_hull_otherwise():
    # one texel a pixel: cells 0 and 1 share the footprint [2, 6)^2 (equal depth), cell 2 is
    # over [4, 8) x [2, 6) behind them, cell 3 half out of the frame. Pixel columns: 2 alpha 0,
    # 3 alpha 1, 4 alpha 1e-3 (uint8 0), the others 0.5; with the hull, cell 2 scores most on
    # column 5 and cells 0 and 1 tie everywhere
    size, h, w = 4, 10, 10
    rect = np.array([[2.0, 6.0, 2.0, 6.0], [2.0, 6.0, 2.0, 6.0], [4.0, 8.0, 2.0, 6.0],
                     [7.0, 11.0, 2.0, 6.0]])
    prange = np.array([[2, 6, 2, 6], [2, 6, 2, 6], [2, 6, 4, 8], [2, 6, 7, 10]], np.int32)
    status = np.array([VISIBLE, VISIBLE, VISIBLE, PARTIAL], np.uint8)
    alpha = np.full((h, w), 0.5, np.float32)
    alpha[:, 2], alpha[:, 3], alpha[:, 4] = 0.0, 1.0, 1e-3
    colour = np.full((h, w, 3), 0.25, np.float32)
    scores = np.ones((4, size, size), np.uint8)
    scores[2] = 0
    scores[2, :, 1] = 2
    for order in ([0, 1, 2, 3], [1, 0, 2, 3]):
        first = order[0]
        order = np.array(order, np.int64)
        for hull in (np.zeros((0, 16), np.uint8), scores.reshape(4, 16)):
            times, stamp = np.zeros((h, w), np.int32), np.full((h, w), -1, np.int64)
            rgba = np.zeros((4, 4, 4, 4), np.uint8)
            want = ref.complete(order, rect, prange, status, colour, alpha, size, times, stamp, hull, rgba)
            n = _kernels._complete(order, rect, prange, status, colour, alpha, size, times, stamp, hull, rgba)
            np.testing.assert_array_equal(rgba, want[0])
            np.testing.assert_array_equal(times, want[1])
            np.testing.assert_array_equal(stamp, want[2])
            assert n == want[3] == 4 * 4                   # columns 3, 5, 6, 7 of rows 2..5
            taken = rgba[..., 3] > 0
            assert not taken[1 - first].any() and not taken[3].any()
            assert taken[first].sum() == (8 if len(hull) == 0 else 4)
            assert (rgba[first, :, 1, 3] == 255).all()
            assert taken[2].sum() == (8 if len(hull) == 0 else 12)
            assert (times[:, 2] == 0).all() and (times[:, 4] == 0).all() and (times[2:6, 8:] == 0).all()


# ---------------------------------------------------------------------------- shared alpha
@pytest.mark.parametrize("seed", range(6))
def test_shared_alpha_matches_the_numpy_reference(seed):
    rng = np.random.default_rng(100 + seed)
    size, h, w = (4, 8)[seed % 2], 20, 24
    rect, prange, status, order = layout(rng, 12, h, w, size)
    alpha, colour = photo(rng, h, w)
    alpha[rng.uniform(size=(h, w)) < 0.1] = 1 / 255       # 1 - (254/255) ** (1/k) rounds to 0
    times, stamp, rgba = selection(rng, rect, prange, status, order, size, h, w, alpha)
    times[rng.uniform(size=(h, w)) < 0.3] = rng.integers(1, 9)     # up to 8 billboards a pixel
    want = ref.share_alpha(order, rect, prange, status, alpha, size, times, rgba)
    got = rgba.copy()
    _kernels._share_alpha(order, rect, prange, status, alpha, size, times, got)
    assert (want[..., 3] != rgba[..., 3]).any() and (want[..., 3] == 1).any()
    np.testing.assert_array_equal(got, want)


# ---------------------------------------------------------------------------- culling
def _cull_case(seed):
    """Many small footprints crowded in a frame 2.2 M wide, texels of a few alphas (0 to 1):
    the textures behind are seen at many levels."""
    rng = np.random.default_rng(200 + seed)
    size = (4, 8)[seed % 2]
    h = w = int(2.2 * size)
    rect, prange, status, order = layout(rng, 40, h, w, size, twins=3, spans=(0.6, 1.6))
    m = len(rect)
    valid = (status == VISIBLE).astype(np.uint8)
    rgba = rng.integers(0, 256, (m, size, size, 4)).astype(np.uint8)
    rgba[..., 3] = rng.choice([0, 90, 160, 255], (m, size, size), p=[0.2, 0.3, 0.3, 0.2])
    rgba[valid == 0] = 0
    rgba[order[valid[order] == 1][-1], ..., 3] = 0        # a texture without texels: kept
    return order, rect, prange, size, h, w, rgba, valid


@pytest.mark.parametrize("seed", range(6))
def test_culling_matches_the_numpy_reference(seed):
    order, rect, prange, size, h, w, rgba, valid = _cull_case(seed)
    # thresholds at each level a texture is seen at and just above it: a texture's decision
    # flips between the two, so any error in what a texture sees changes a decision. The
    # levels with no culling, and those with culling at each of them (culled textures in
    # front hide nothing)
    seen = ref.cull_occluded(order, rect, prange, size, 1e-300, h, w, rgba, valid)[3]
    levels = set(seen[np.isfinite(seen)])
    for s in sorted(levels):
        seen = ref.cull_occluded(order, rect, prange, size, s, h, w, rgba, valid)[3]
        levels |= set(seen[np.isfinite(seen)])
    hidden = min(levels)
    counts = {}
    for cull_below in sorted(levels | {np.nextafter(s, 1.0) for s in levels} | {0.05, 0.3, 1.0}):
        want = ref.cull_occluded(order, rect, prange, size, cull_below, h, w, rgba, valid)
        got_rgba, got_valid = rgba.copy(), valid.copy()
        n = _kernels._cull_occluded(order, rect, prange, size, float(cull_below), h, w, got_rgba,
                                    got_valid)
        np.testing.assert_array_equal(got_valid, want[1], err_msg=f"cull_below {cull_below!r}")
        np.testing.assert_array_equal(got_rgba, want[0])
        assert n == want[2]
        counts[cull_below] = n
    # at the least-seen texture's own level nothing is dropped, just above it that one is
    assert counts[hidden] == 0 and (counts[np.nextafter(hidden, 1.0)] >= 1 or hidden == 1.0)
    assert len(levels) >= 3 or hidden == 1.0


def test_a_texture_wholly_hidden_is_culled_and_one_just_above_the_threshold_kept():
    # an opaque front billboard over pixels [2, 10)^2; behind it one wholly inside its shadow,
    # and one reaching a column past it with one faint texel (alpha 3/255) over column 9,
    # under the front, next to column 10, open: it is seen through the one-pixel window
    size, h, w = 4, 14, 14
    rect = np.array([[2.0, 10.0, 2.0, 10.0], [4.0, 8.0, 4.0, 8.0], [6.5, 10.5, 6.0, 10.0]])
    prange = np.array([pixel_range(r[2], r[3], h) + pixel_range(r[0], r[1], w) for r in rect], np.int32)
    rgba = np.zeros((3, size, size, 4), np.uint8)
    rgba[0, ..., 3] = 255
    rgba[1, ..., 3] = 200
    rgba[2, 1, 2, 3] = 3
    valid = np.ones(3, np.uint8)
    order = np.arange(3, dtype=np.int64)
    for cull_below, dropped in ((3 / 255, [1]), (np.nextafter(3 / 255, 1), [1, 2]), (1e-9, [1])):
        want = ref.cull_occluded(order, rect, prange, size, cull_below, h, w, rgba, valid)
        got_rgba, got_valid = rgba.copy(), valid.copy()
        n = _kernels._cull_occluded(order, rect, prange, size, cull_below, h, w, got_rgba, got_valid)
        np.testing.assert_array_equal(got_valid, want[1])
        np.testing.assert_array_equal(got_rgba, want[0])
        assert np.flatnonzero(got_valid == _kernels.TEXTURE_OCCLUDED).tolist() == dropped == \
            np.flatnonzero(want[1] == ref.OCCLUDED).tolist() and n == len(dropped)


# ---------------------------------------------------------------------------- hull scores
def _scored(camera, centres, cell_size, t, size, billboard, rng, with_density):
    """The inputs ``_hull_scores`` takes (footprints from the reference's projection) and the
    kernel's and the reference's scores."""
    m = len(centres)
    h, w = camera.height, camera.width
    rect = np.zeros((m, 4))
    prange = np.zeros((m, 4), np.int32)
    status = np.zeros(m, np.uint8)
    depth = centres @ camera.cv_from_world[2, :3] + camera.cv_from_world[2, 3]
    for c in range(m):
        half = 0.5 * cell_size
        if billboard == "area":
            d = camera.centre - centres[c]
            half *= math.sqrt(np.abs(d / np.linalg.norm(d)).sum())
        fp = footprint(camera, centres[c], half)
        if fp is None or t[c] >= 1:
            continue
        (i0, i1), (j0, j1) = pixel_range(fp[2], fp[3], h), pixel_range(fp[0], fp[1], w)
        if i1 <= i0 or j1 <= j0:
            continue
        rect[c], prange[c] = fp, (i0, i1, j0, j1)
        hu, hv = (fp[1] - fp[0]) / (2 * size), (fp[3] - fp[2]) / (2 * size)
        status[c] = VISIBLE if (fp[0] + hu >= 0 and fp[1] - hu <= w and fp[2] + hv >= 0
                                and fp[3] - hv <= h) else PARTIAL
    live = np.flatnonzero(status >= PARTIAL)
    order = live[np.argsort(depth[live], kind="stable")].astype(np.int64)
    alpha = rng.uniform(0, 1, (h, w)).astype(np.float32)
    alpha[rng.uniform(size=(h, w)) < 0.2] = 0.0
    bits = np.packbits(rng.uniform(size=(m, WORDS * 64)) < 0.5, axis=1,
                       bitorder="little").view(np.uint64)
    density = (rng.uniform(0, 2.5, (m, UNITS ** 3)).astype(np.float32) if with_density
               else np.zeros((0, UNITS ** 3), np.float32))
    got = np.zeros((m, size * size), np.uint8)
    right, up = (np.ascontiguousarray(camera.world_from_cam[:3, k]) for k in (0, 1))
    _kernels._hull_scores(order, rect, prange, status, alpha, np.ascontiguousarray(centres, np.float64),
                          float(cell_size), billboard == "area", camera.centre, right, up, size, bits,
                          density, got)
    want = ref.hull_scores(camera, centres, cell_size, rect, prange, status, alpha, size, bits, density)
    return got, want, status


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("billboard,size,with_density", [("cell", 4, False), ("area", 8, True),
                                                         ("area", 4, False), ("cell", 8, True)])
def test_hull_scores_match_the_numpy_reference(seed, billboard, size, with_density):
    rng = np.random.default_rng(300 + seed)
    coords = np.array(np.meshgrid(range(3), range(3), range(3), indexing="ij")).reshape(3, -1).T
    keep = rng.uniform(size=27) < 0.6
    cell_size = 0.5
    centres = (coords[keep] - 1.0) * cell_size
    t = np.where(rng.uniform(size=keep.sum()) < 0.1, 1.0, 0.5)
    az, el = rng.uniform(0, 2 * np.pi), rng.uniform(-0.6, 0.8)
    eye = 4.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cam = look_at("r", eye, rng.uniform(-0.2, 0.2, 3), [0, 0, 1], width=36, height=30, fov_x_rad=0.55)
    got, want, status = _scored(cam, centres, cell_size, t, size, billboard, rng, with_density)
    assert (status == VISIBLE).sum() >= 3 and want.max() > 1 and (want[status == VISIBLE] == 0).any()
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("billboard", ["cell", "area"])
def test_hull_scores_along_an_axis_and_at_the_footprint_edge(billboard):
    # the camera on the +z axis, a pixel centre on its optical axis (odd width): that pixel's
    # ray runs along -z through the middle cell; the cells beside it are seen at an angle, the
    # area billboard reaches past the cell (its edge texels' points clamp into the cell), and
    # one cell is half out of the frame (no scores)
    rng = np.random.default_rng(9)
    cam = look_at("z", [0.0, 0.0, 6.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], width=33, height=33,
                  fov_x_rad=0.45)
    centres = np.array([[0.03, -0.02, 0.0], [0.55, 0.0, -0.5], [-0.5, 0.5, 0.5], [1.3, 0.0, 0.0]])
    got, want, status = _scored(cam, centres, 0.5, np.full(4, 0.5), 8, billboard, rng, False)
    assert status.tolist() == [VISIBLE, VISIBLE, VISIBLE, PARTIAL] and not want[3].any()
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("transpose", [False, True])
def test_a_texel_narrower_than_a_pixel_at_the_footprint_edge_is_weighed_where_it_is(transpose):
    # the back cell's footprint spans columns [0.9, 3.4) (pixels 1 and 2); its last column of
    # texels, [2.78, 3.4), holds no pixel centre and the pixel under its middle (3) is past
    # the cell's: the texels are weighed over columns 2 and 3, under the opaque front
    # billboard, so the texture is hidden. (Clipping them to the cell's end once put them in
    # the frame's column 0, which the front leaves open, and kept the texture.) Transposed:
    # the same along the rows
    size, h, w = 4, 8, 8
    rect = np.array([[1.0, 7.0, 0.0, 8.0], [0.9, 3.4, 2.0, 6.0]])
    rgba = np.zeros((2, size, size, 4), np.uint8)
    rgba[0, ..., 3] = 255
    rgba[1, :, 3, 3] = 255
    if transpose:
        rect, rgba = rect[:, [2, 3, 0, 1]], np.ascontiguousarray(rgba.transpose(0, 2, 1, 3))
    prange = np.array([pixel_range(r[2], r[3], h) + pixel_range(r[0], r[1], w) for r in rect], np.int32)
    assert prange[1].tolist() == ([1, 3, 2, 6] if transpose else [2, 6, 1, 3])
    valid = np.ones(2, np.uint8)
    order = np.arange(2, dtype=np.int64)
    want = ref.cull_occluded(order, rect, prange, size, 0.01, h, w, rgba, valid)
    n = _kernels._cull_occluded(order, rect, prange, size, 0.01, h, w, rgba, valid)
    assert want[3][1] == 0.0 and want[1].tolist() == [1, ref.OCCLUDED]
    assert n == 1 and valid.tolist() == want[1].tolist()
    np.testing.assert_array_equal(rgba, want[0])


@pytest.mark.parametrize("transpose", [False, True])
@pytest.mark.parametrize("size, w, back_u, front_u, kept", [(4, 8, (5.375, 8.375), (0.0, 7.0), True),
                                                           (8, 6, (0.375, 6.375), (1.0, 6.0), False)])
def test_a_texel_centred_on_the_frames_far_edge_is_weighed_at_the_frames_last_pixel(
        transpose, size, w, back_u, front_u, kept):
    # a textured cell may reach past the frame by up to half a texel (its texel centres are
    # in the frame, edges included: VISIBLE). Its last texels here are 0.75 pixel wide and
    # centred on the frame's end, w: the pixel under their middle, w, is past the frame, and
    # clipped to the frame their pixels were "(0, 0)", i.e. nowhere ([5, 0) with the cell's
    # start: the texture seen only through the open last column was dropped) or, for a cell
    # from column 0, column 0 (the texture hidden behind the front billboard in the last
    # column was kept because column 0 was open). They are weighed at column w - 1, as the
    # pixel under them (the cell's last) and the reference have it
    h = w
    rect = np.array([[front_u[0], front_u[1], 0.0, float(h)], [back_u[0], back_u[1], 2.0, 6.0]])
    rgba = np.zeros((2, size, size, 4), np.uint8)
    rgba[0, ..., 3] = 255
    rgba[1, :, size - 1, 3] = 255
    if transpose:
        rect, rgba = rect[:, [2, 3, 0, 1]], np.ascontiguousarray(rgba.transpose(0, 2, 1, 3))
    prange = np.array([pixel_range(r[2], r[3], h) + pixel_range(r[0], r[1], w) for r in rect], np.int32)
    u0, u1, v0, v1 = rect[1]
    hu, hv = (u1 - u0) / (2 * size), (v1 - v0) / (2 * size)
    assert u0 + hu >= 0 and u1 - hu <= w and v0 + hv >= 0 and v1 - hv <= h  # VISIBLE
    valid = np.ones(2, np.uint8)
    order = np.arange(2, dtype=np.int64)
    want = ref.cull_occluded(order, rect, prange, size, 0.5, h, w, rgba, valid)
    n = _kernels._cull_occluded(order, rect, prange, size, 0.5, h, w, rgba, valid)
    assert want[1].tolist() == [1, 1 if kept else ref.OCCLUDED]
    assert valid.tolist() == want[1].tolist() and n == want[2]
    np.testing.assert_array_equal(rgba, want[0])


def test_a_pixel_under_two_texels_of_a_billboard_is_darkened_once_by_the_more_opaque():
    # the front billboard's columns [1, 4.2) in texels 0.8 pixel wide: texel column 2,
    # [2.6, 3.4), holds no pixel centre and takes the pixel under its middle, 3, which is
    # texel column 3's too. Columns 0 and 1 of texels are opaque, 2 has alpha 128/255, 3 has
    # 64/255: pixel column 3 keeps T = 1 - 128/255. The back texture is one texel over pixel
    # (3, 2), whose window, columns 1 to 3, sees that T at most
    size, h, w = 4, 8, 8
    rect = np.array([[1.0, 4.2, 0.0, 8.0], [2.0, 3.0, 3.0, 4.0]])
    prange = np.array([pixel_range(r[2], r[3], h) + pixel_range(r[0], r[1], w) for r in rect], np.int32)
    rgba = np.zeros((2, size, size, 4), np.uint8)
    rgba[0, :, :2, 3] = 255
    rgba[0, :, 2, 3] = 128
    rgba[0, :, 3, 3] = 64
    rgba[1, 0, 0, 3] = 255
    valid = np.ones(2, np.uint8)
    order = np.arange(2, dtype=np.int64)
    t3 = 1.0 - 128 / 255.0
    assert ref.cull_occluded(order, rect, prange, size, 1e-300, h, w, rgba, valid)[3][1] == t3
    for cull_below, kept in ((t3, True), (np.nextafter(t3, 1.0), False)):
        got_rgba, got_valid = rgba.copy(), valid.copy()
        n = _kernels._cull_occluded(order, rect, prange, size, cull_below, h, w, got_rgba, got_valid)
        want = ref.cull_occluded(order, rect, prange, size, cull_below, h, w, rgba, valid)
        assert got_valid.tolist() == want[1].tolist() == [1, 1 if kept else ref.OCCLUDED]
        assert n == want[2] == (0 if kept else 1)
