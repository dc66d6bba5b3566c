"""Traversal kernel against dense sampling; grazing rays; origins inside the box."""
import numpy as np
import pytest

from treecore._threads import over_range
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.traversal import pixel_weights, trace_rays
from tests.reference.traversal import dense_crossings


def _grid(level, fill=0.5, seed=0, box_min=(0, 0, 0), side=1.0):
    g = Grid.root(box_min, side)
    for _ in range(level):
        g = g.subdivide()
    rng = np.random.default_rng(seed)
    g.t[rng.random(len(g)) > fill] = 1.0
    return g.compact()


def _as_dict(rc, r):
    sl = rc.ray(r)
    return dict(zip(rc.cells[sl].tolist(), rc.length[sl].tolist()))


def _compare(g, origins, dirs, step=2e-4):
    rc = trace_rays(g, origins, dirs)
    for r in range(len(dirs)):
        ref = dense_crossings(g, origins[r], dirs[r], step)
        got = _as_dict(rc, r)
        # cells crossed for less than the sampling step may be missed by the reference
        big_ref = {k for k, v in ref.items() if v > 3 * step}
        assert big_ref <= set(got), (r, big_ref - set(got))
        for k, v in got.items():
            assert abs(v - ref.get(k, 0.0)) <= 3 * step, (r, k, v, ref.get(k))
        # front to back
        assert np.all(np.diff(rc.entry[rc.ray(r)]) > 0)
    return rc


@pytest.mark.parametrize("level", [1, 2, 3])
def test_random_rays_match_dense_sampling(level):
    g = _grid(level, seed=level)
    rng = np.random.default_rng(10 + level)
    n = 40
    origins = rng.uniform(-1, 2, (n, 3))
    targets = rng.uniform(0.1, 0.9, (n, 3))  # aim at the box so most rays hit
    _compare(g, origins, targets - origins, step=1e-4 * 3 ** level / 3)


def test_segments_sum_to_clipped_chord_in_a_full_grid():
    g = _grid(2, fill=1.1)  # every cell non-empty
    rng = np.random.default_rng(3)
    origins = rng.uniform(-1, 2, (200, 3))
    dirs = rng.uniform(0.2, 0.8, (200, 3)) - origins
    rc = trace_rays(g, origins, dirs)
    for r in range(200):
        o = g.to_grid_units(origins[r][None])[0]
        d = dirs[r] / np.linalg.norm(dirs[r])
        s0, s1 = (0 - o) / d, (g.n - o) / d  # random dirs: no zero component
        s_in = max(np.minimum(s0, s1).max(), 0.0)
        chord = max(0.0, np.maximum(s0, s1).min() - s_in)
        assert rc.length[rc.ray(r)].sum() == pytest.approx(chord, abs=1e-9)


@pytest.mark.parametrize("origin, direction", [
    ((-1, 1 / 3, 0.5), (1, 0, 0)),            # along a face between cells (x axis)
    ((0.5, -1, 2 / 3), (0, 1, 0)),            # along a face (y axis)
    ((-1, 1 / 3, 2 / 3), (1, 0, 0)),          # along an edge shared by four cells
    ((-1, -1, -1), (1, 1, 1)),                # through cell corners, main diagonal
    ((-1, 0.0, 0.5), (1, 0, 0)),              # on the box's own face
    ((1 / 3, 1 / 3, -1), (0, 0, 1)),          # along an edge, z axis
    ((0.5, 0.5, 0.5), (0.3, -0.2, 1)),        # origin inside the box
    ((0.99, 0.01, 0.5), (-1, 1, 0)),          # inside, diagonal through edges
])
def test_grazing_rays(origin, direction):
    g = _grid(1, fill=1.1)
    rc = _compare(g, np.array([origin], float), np.array([direction], float), step=1e-4)
    assert np.isfinite(rc.length).all() and (rc.length > 0).all()


def test_empty_space_is_skipped_not_stepped():
    """A ray through a nearly empty level-4 grid visits only the one non-empty cell."""
    g = _grid(4, fill=0.0)
    g = Grid(g.box_min, g.side, 4, np.array([[40, 40, 40]], np.int32), np.array([0.5], np.float32))
    c = g.centres()[0]
    rc = trace_rays(g, np.array([[-5, c[1], c[2]]]), np.array([[1.0, 0, 0]]))
    assert rc.cells.tolist() == [0]
    assert rc.length[0] == pytest.approx(1.0)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_scale_invariance(scale):
    g1 = _grid(3, seed=5)
    g2 = Grid(g1.box_min * scale, g1.side * scale, 3, g1.coords, g1.t)
    rng = np.random.default_rng(4)
    o = rng.uniform(-1, 2, (100, 3))
    d = rng.uniform(0.2, 0.8, (100, 3)) - o
    a, b = trace_rays(g1, o, d), trace_rays(g2, o * scale, d)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.cells, b.cells)
    np.testing.assert_allclose(a.length, b.length, atol=1e-6)


def test_weights_follow_appendix_a():
    g = _grid(1, fill=1.1)
    o = np.array([[-2.0, 0.5, 0.5]])
    rc = trace_rays(g, o, np.array([[1.0, 0, 0]]))
    w = pixel_weights(rc, np.array([0.01]))
    # w = l * d_e^2 * factor, grid units: entries at 6, 7, 8 cell edges from the origin
    np.testing.assert_allclose(rc.entry, [6, 7, 8])
    np.testing.assert_allclose(w, np.array([36, 49, 64]) * 0.01, rtol=1e-6)


def test_bad_rays_rejected():
    g = _grid(1)
    with pytest.raises(InputError, match="finite"):
        trace_rays(g, np.array([[np.nan, 0, 0]]), np.array([[1.0, 0, 0]]))
    with pytest.raises(InputError, match="zero-length"):
        trace_rays(g, np.zeros((1, 3)), np.zeros((1, 3)))


def test_skip_tables_name_the_coarsest_empty_ancestor():
    from treecore.traversal import walk_tables

    g = _grid(3, fill=0.05, seed=4)
    g.t[::3] = 1.0                       # emptied without compaction: empty for the walk too
    skip, corner = walk_tables(g)
    n = 27
    occupied = np.zeros((n, n, n), bool)  # [z, y, x]
    c = g.coords[g.t < 1.0]
    occupied[c[:, 2], c[:, 1], c[:, 0]] = True
    expected = np.full((n, n, n), 3, np.uint8)
    for k in range(2, -1, -1):           # coarser levels last: they win
        s = 3 ** (3 - k)
        block = occupied.reshape(n // s, s, n // s, s, n // s, s).any(axis=(1, 3, 5))
        empty = np.repeat(np.repeat(np.repeat(~block, s, 0), s, 1), s, 2)
        expected[empty] = k
    np.testing.assert_array_equal(skip.reshape(n, n, n), expected)
    assert (expected < 3).any() and (expected == 3).any() and (expected == 0).sum() == 0
    for k in range(4):
        np.testing.assert_array_equal(corner[k], np.arange(n) // 3 ** (3 - k) * 3 ** (3 - k))


def _rays_at_box(n, seed):
    rng = np.random.default_rng(seed)
    origins = rng.uniform(-1, 2, (n, 3))
    return origins, rng.uniform(0.1, 0.9, (n, 3)) - origins


def _walk_args(g, origins, dirs):
    from treecore.traversal import api as tapi

    return tapi._walk_args(g, *tapi._ray_arrays(g, origins, dirs))


def test_the_one_pass_trace_equals_counting_then_filling():
    from treecore.traversal import api as tapi

    g = _grid(4, fill=0.3, seed=5)
    origins, dirs = _rays_at_box(5000, 6)
    args = _walk_args(g, origins, dirs)
    one, two = tapi._trace_one_pass(args), tapi._trace_two_passes(args)
    assert one is not None and len(two.cells) > 5000
    for name in ("offsets", "cells", "entry", "length"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    # trace_rays takes the one pass; no rays or no cells give empty crossings
    np.testing.assert_array_equal(trace_rays(g, origins, dirs).cells, two.cells)
    assert trace_rays(g, origins[:0], dirs[:0]).offsets.tolist() == [0]


def test_a_region_too_small_stops_its_chunk_writing_and_is_flagged():
    from treecore.traversal import _kernels, api as tapi

    g = _grid(3, fill=1.1)
    origins, dirs = _rays_at_box(40, 7)
    args = _walk_args(g, origins, dirs)
    two = tapi._trace_two_passes(args)
    exact = np.diff(two.offsets)
    bounds = np.array([0, 20, 40], np.int64)
    need = [int(exact[:20].sum()), int(exact[20:].sum())]
    region = np.array([0, need[0], need[0] + need[1] - 1], np.int64)  # the second is one short
    size = int(region[-1]) + 5
    cells = np.full(size, -7, np.int32)
    entry, length = np.full(size, -7.0), np.full(size, -7.0)
    counts, overflow = np.zeros(40, np.int64), np.zeros(2, np.uint8)
    over_range(_kernels._walk_into_regions, 2, *args, bounds, region, counts, cells, entry, length, overflow)
    assert overflow.tolist() == [0, 1]
    np.testing.assert_array_equal(counts, exact)                 # counts stay exact
    assert (cells[region[-1]:] == -7).all() and (length[region[-1]:] == -7).all()  # nothing past the end
    np.testing.assert_array_equal(cells[:need[0]], two.cells[:need[0]])


def test_a_camera_far_from_the_grid_sees_what_a_near_one_sees():
    """From 1e8 box sides away, s + EPS == s in double precision: the walk stalled and traced
    a few cells of each ray (the volume render lost 90 % of its alpha, a reconstruction
    most of its crossings). A far ray is walked from where it meets the grid."""
    from treecore.camera import look_at
    from treecore.render import render_volume

    g = Grid.root(np.zeros(3), 1.0)
    for _ in range(3):
        g = g.subdivide()                      # level 3, every cell present
    g.t[:] = 0.9
    colour = np.full((len(g), 3), 0.5, np.float32)
    target, direction = np.full(3, 0.5), np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])
    alphas = []
    for dist in (1e3, 1e8, 1e9):
        cam = look_at("far", target + dist * direction, target, [0, 0, 1], width=16, height=16,
                      fov_x_rad=2 * np.arctan(0.9 / dist))   # the box fills the frame alike
        alphas.append(render_volume(g, colour, cam, weighted=True)[..., 3])
    assert alphas[0].mean() > 0.3
    for far in alphas[1:]:  # the same picture, to the rays' own rounding from so far off
        assert abs(far.mean() - alphas[0].mean()) < 1e-4
        np.testing.assert_allclose(far, alphas[0], atol=0.01)
