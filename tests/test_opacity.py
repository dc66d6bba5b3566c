"""The §5 solver: analytic cases, the numpy reference, determinism, numerics."""
import numpy as np
import pytest

from treecore.camera import look_at
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.opacity import api, reconstruct
from treecore.params import GridParams, ReconstructParams
from tests.reference.opacity import box_means_reference, iterate_reference


def _single_cell_grid(level=1, cells=((1, 1, 1),), t=0.5):
    coords = np.array(cells, np.int32)
    return Grid(np.zeros(3), 3.0 ** level, level, coords, np.full(len(coords), t, np.float32))


def test_one_cell_one_ray_converges_to_pixel_transparency():
    g = _single_cell_grid()
    system = api.ray_system(g, np.array([[-5, 1.5, 1.5]]), np.array([[1.0, 0, 0]]), [0.3])
    p = ReconstructParams(max_iterations=5, parallel=False)
    api.iterate(g, system, p)
    assert g.t[0] == pytest.approx(0.7, abs=1e-6)
    assert api.fit_error(g, system, p) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("update", ["paper", "weighted"])
def test_two_cells_two_views(update):
    """A and B in a row along x; the x ray crosses both, the y ray only A."""
    g = _single_cell_grid(cells=((0, 1, 1), (1, 1, 1)), t=0.5)
    origins = np.array([[-5, 1.5, 1.5], [0.5, -5, 1.5]])
    dirs = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    t_a, t_b = 0.6, 0.5
    system = api.ray_system(g, origins, dirs, [1 - t_a * t_b, 1 - t_a])
    p = ReconstructParams(update=update, max_iterations=200, tolerance=1e-7, min_improvement=0,
                          parallel=False)
    api.solve(g, system, p)
    np.testing.assert_allclose(g.t, [t_a, t_b], atol=2e-3)


@pytest.mark.parametrize("update", ["paper", "weighted"])
def test_kernel_matches_numpy_reference(update):
    g = Grid.root(np.zeros(3), 1.0).subdivide().subdivide()
    rng = np.random.default_rng(0)
    g.t = rng.uniform(0.2, 1.0, len(g)).astype(np.float32)
    g.t[rng.random(len(g)) < 0.3] = 1.0
    g.t[:27:4] = 0.0                                  # opaque cells: log t is log t_floor
    o = rng.uniform(-1, 2, (300, 3))
    d = rng.uniform(0.1, 0.9, (300, 3)) - o
    alpha = rng.choice([0.0, 1.0, 0.3, 0.7], 300).astype(np.float32)
    system = api.ray_system(g, o, d, alpha, rng.uniform(0.5, 2, 300))
    p = ReconstructParams(update=update, cutoff=0.94, parallel=True)
    want_t, want_err = iterate_reference(system, g.t.copy(), weighted=update == "weighted",
                                         t_floor=p.t_floor, cutoff=p.cutoff)
    # fit_error (its own kernel, which picks the best iterate) is the reference's error before
    assert api.fit_error(g, system, p) == pytest.approx(want_err, rel=1e-6)
    err, _ = api.iterate(g, system, p)
    np.testing.assert_allclose(g.t, want_t, atol=1e-5)
    assert err == pytest.approx(want_err, rel=1e-5)


def _ring_views(size=24, n=8, alpha_fn=None):
    cams = [look_at(f"v{k}", [3 * np.cos(a), 3 * np.sin(a), 0.8], [0, 0, 0], [0, 0, 1],
                    width=size, height=size, fov_x_rad=0.8)
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]
    yy, xx = np.mgrid[0:size, 0:size]
    r = np.hypot(xx - size / 2 + 0.5, yy - size / 2 + 0.5)
    disc = (r < size / 5).astype(np.float32)
    alphas = [alpha_fn(disc, k) if alpha_fn else disc * 0.6 for k in range(n)]
    return cams, alphas


def _box_params(**kw):
    return ReconstructParams(grid=GridParams(level=2, box_min=(-1, -1, -1), box_max=(1, 1, 1)), **kw)


@pytest.mark.parametrize("case", ["zeros", "ones", "binary", "contradictory"])
def test_extreme_alpha_stays_finite(case):
    def alpha_fn(disc, k):
        if case == "zeros":
            return np.zeros_like(disc)
        if case == "ones":
            return np.ones_like(disc)
        if case == "binary":
            return disc
        return disc if k % 2 else 1 - disc  # views that cannot all be right
    cams, alphas = _ring_views(alpha_fn=alpha_fn)
    rec = reconstruct(cams, alphas, [None] * len(cams), _box_params())
    if case == "zeros":  # all background: every cell is carved away
        assert len(rec.grid) == 0
    elif case in ("ones", "binary"):
        assert len(rec.grid) > 0
    assert np.isfinite(rec.grid.t).all() and ((rec.grid.t > 0) & (rec.grid.t <= 1)).all()
    assert all(np.isfinite(h.get("fit_error", h.get("fit_error_before", 0))) for h in rec.history)


def test_results_are_deterministic():
    cams, alphas = _ring_views()
    a = reconstruct(cams, alphas, [None] * len(cams), _box_params())
    b = reconstruct(cams, alphas, [None] * len(cams), _box_params())
    np.testing.assert_array_equal(a.grid.coords, b.grid.coords)
    np.testing.assert_array_equal(a.grid.t, b.grid.t)


@pytest.mark.parametrize("scale", [1e-3, 1e4])
def test_tiny_and_huge_scenes_give_the_same_grid(scale):
    cams, alphas = _ring_views()
    big = [look_at(c.name, c.centre * scale, [0, 0, 0], [0, 0, 1], width=c.width, height=c.height,
                   fov_x_rad=0.8) for c in cams]
    p1 = _box_params()
    ps = ReconstructParams(grid=GridParams(level=2, box_min=(-scale,) * 3, box_max=(scale,) * 3))
    a = reconstruct(cams, alphas, [None] * len(cams), p1)
    b = reconstruct(big, alphas, [None] * len(cams), ps)
    np.testing.assert_array_equal(a.grid.coords, b.grid.coords)
    np.testing.assert_allclose(a.grid.t, b.grid.t, atol=1e-4)


@pytest.mark.parametrize("coarse_to_fine", [False, True])
def test_the_reconstruction_reports_one_rising_count_to_its_end(coarse_to_fine):
    # the trace, the solve, the hull and the sub-cell fit on one scale: a progress bar that
    # neither restarts nor changes its total between phases
    cams, alphas = _ring_views()
    calls = []
    reconstruct(cams, alphas, [None] * len(cams), _box_params(coarse_to_fine=coarse_to_fine),
                progress=lambda done, total: calls.append((done, total)))
    done = [d for d, _ in calls]
    assert {t for _, t in calls} == {100}
    assert done == sorted(done) and done[-1] == 100
    assert len(set(done)) >= 8  # the levels' traces and solves, the hull, the fit view by view


def test_one_view_is_refused():
    cams, alphas = _ring_views(n=1)
    with pytest.raises(InputError, match="at least 2"):
        reconstruct(cams, alphas, [None], _box_params())


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("what", ["alpha", "colour"])
def test_non_finite_input_is_refused_naming_the_view(what, bad):
    cams, alphas = _ring_views(n=3)
    colours = [np.full(a.shape + (3,), 0.5, np.float32) for a in alphas]
    (alphas if what == "alpha" else colours)[1][2, 3] = bad
    with pytest.raises(InputError, match=f"view 'v1': {what} holds non-finite"):
        reconstruct(cams, alphas, colours, _box_params())


def test_hull_box_encloses_the_object():
    cams, alphas = _ring_views(size=48, n=8)
    rec = reconstruct(cams, alphas, [None] * 8, ReconstructParams(grid=GridParams(level=2)))
    g = rec.grid
    # the disc in every view is a sphere-ish blob around the origin: the box holds the origin
    assert np.all(g.box_min < 0) and np.all(g.box_min + g.side > 0)
    assert g.side < 3.0


def test_views_without_foreground_are_named():
    cams, alphas = _ring_views(size=32, n=4)
    alphas[2] = np.zeros_like(alphas[2])
    with pytest.raises(InputError, match=r"1 of 4 views hold no foreground.*v2"):
        reconstruct(cams, alphas, [None] * 4, ReconstructParams(grid=GridParams(level=2)))


# ---------------------------------------------------------------------------- init and carving
def _frontal_view(alpha):
    """Looks down -Z from (0, 0, 10): the unit cells at x = -1, 0, 1 of ``_row_of_three`` have
    projected boxes over the pixel columns [3, 12), [12, 20), [20, 29), rows [12, 20); their
    central cubes of half the edge (carving's core 0.5) over [6, 10), [14, 18), [22, 26) by
    rows [14, 18)."""
    fov = 2 * np.arctan(0.5 * 32 / (8 * 10.0))
    cam = look_at("f", [0, 0, 10.0], [0, 0, 0], [0, 1, 0], width=32, height=32, fov_x_rad=fov)
    return api.ViewImages(cam, np.ascontiguousarray(alpha, np.float32))


def _row_of_three(t=0.5):
    return Grid(np.full(3, -1.5), 3.0, 1, np.array([[0, 1, 1], [1, 1, 1], [2, 1, 1]], np.int32),
                np.full(3, t, np.float32))


def test_initialisation_takes_the_least_opacity_any_view_sees_in_the_cell():
    a = np.zeros((32, 32), np.float32)
    b = np.zeros((32, 32), np.float32)
    a[12:20, 3:12], a[12:20, 12:20], a[12:20, 20:29] = 0.3, 0.8, 0.6
    b[12:20, 3:12], b[12:20, 12:20] = 0.7, 0.2
    b[12:16, 20:29], b[16:20, 20:29] = 0.4, 0.6                  # mean 0.5 over the third box
    away = api.ViewImages(look_at("away", [0, 0, 10.0], [0, 0, 20.0], [0, 1, 0], width=32, height=32,
                                  fov_x_rad=0.4), np.zeros((32, 32), np.float32))
    g = _row_of_three()
    t = api.initialise(g, [_frontal_view(a), _frontal_view(b), away])
    # alpha_c = min over the views that see c of the mean alpha over its box; the view
    # looking away sees no cell and does not vote (its mean would be 0)
    np.testing.assert_allclose(t, 1 - np.array([0.3, 0.2, 0.5]), atol=1e-6)
    assert api.initialise(g, [away]).tolist() == [1.0, 1.0, 1.0]   # seen by none: alpha 0


@pytest.mark.parametrize("distortion", [(0.0, 0.0, 0.0, 0.0), (0.08, -0.03, 0.002, -0.004)])
def test_box_means_match_the_numpy_reference(distortion):
    """The initialisation's and the colours' kernel against ``box_means_reference``: a box
    inside the frame, boxes on the frame's edges with more and less than half of their area in
    it (0.72, 0.4 and 0.45), one wholly out, cubes behind the camera and across its plane, a deep one near it; and
    boxes narrower than a pixel (the pixel under the centre, in or out of frame)."""
    from dataclasses import replace

    cam = replace(_frontal_view(np.zeros((32, 32))).camera, distortion=np.array(distortion))
    rng = np.random.default_rng(9)
    image = rng.uniform(0, 1, (32, 32, 4)).astype(np.float32)
    lo = np.array([[-0.33, 0.12, -0.21], [1.27, -0.41, 0.0], [1.6, 0.3, 0.0], [5.0, 0.0, 0.0],
                   [0.0, 0.0, 10.5], [0.0, 0.0, 9.5], [-0.6, -0.45, 7.2], [0.2, -2.3, -3.0],
                   [0.1, -2.55, 0.0]])
    for size, corners in ((1.0, lo), (0.03, lo + [[0.4, 0.4, 0.0]]),
                          (0.03, np.array([[1.9, 0.1, 0.0], [2.2, 0.1, 0.0]]))):
        g = Grid(np.full(3, -1.5), 3.0, 1, np.zeros((len(corners), 3), np.int32),  # lo: one row a cell
                 np.full(len(corners), 0.5, np.float32))
        got, vis = api.box_means(g, cam, image, lo=corners, size=size)
        want, want_vis = box_means_reference(corners, size, cam, image)
        assert vis.tolist() == want_vis.tolist()
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
        alpha, alpha_vis = api.box_means(g, cam, image[..., 3], lo=corners, size=size)
        assert alpha.shape == (len(corners), 1) and alpha_vis.tolist() == vis.tolist()
        np.testing.assert_allclose(alpha[:, 0], want[:, 3], rtol=0, atol=2e-6)
    assert want_vis.tolist() == [True, False]                # the narrow box just in frame, then out
    _, vis = box_means_reference(lo, 1.0, cam, image)
    assert vis.tolist() == [True, True, False, False, False, False, True, True, False]


def test_a_view_carves_a_cell_only_where_all_of_its_core_is_background():
    alpha = np.zeros((32, 32), np.float32)
    alpha[12:20, 3:12] = 1.0
    alpha[14:18, 6:10] = 0.0          # cell 0: foreground all round its core, none in it: carved
    alpha[15, 15] = 0.5               # cell 1: one pixel of 16 in its core: kept
    alpha[12:20, 20:29] = 0.5 / 255   # cell 2: below carve_alpha everywhere: carved
    seen_full = _frontal_view(np.ones((32, 32)))   # a view seeing foreground everywhere carves nothing
    g = _row_of_three()
    assert api.carve(g, [seen_full, _frontal_view(alpha)], carve_alpha=1 / 255, core=0.5) == 2
    assert g.t.tolist() == [1.0, 0.5, 1.0]
    g = _row_of_three()
    assert api.carve(g, [seen_full], carve_alpha=1 / 255, core=0.5) == 0 and (g.t == 0.5).all()


def test_a_rays_weight_factor_is_the_solid_angle_of_its_share_of_the_pixel():
    """App. A: A'_s / d_e^2 is the solid angle of the ray's share of its pixel, for a pinhole
    cos^3(theta) / (f_x f_y N) to second order in the pixel's size. Checked against the exact
    solid angle of each pixel's rectangle on the plane z = 1 (F(x, y) = atan(x y / sqrt(1 + x^2
    + y^2)) summed over its corners) on a 100-degree view: measured within 1.6e-4 (cos^2 would
    be off by 1 / cos, up to 1.7 at the corners)."""
    cam = look_at("wide", [0, 0, 5.0], [0, 0, 0], [0, 1, 0], width=96, height=64,
                  fov_x_rad=np.radians(100))
    view = api.ViewImages(cam, np.zeros((64, 96), np.float32))

    def f(x, y):
        return np.arctan(x * y / np.sqrt(1 + x * x + y * y))

    i, j = np.divmod(np.arange(64 * 96), 96)
    x0, x1 = (j - cam.cx) / cam.fx, (j + 1 - cam.cx) / cam.fx
    y0, y1 = (i - cam.cy) / cam.fy, (i + 1 - cam.cy) / cam.fy
    omega = f(x1, y1) - f(x0, y1) - f(x1, y0) + f(x0, y0)
    origin, dirs, _, factor, pixel = api.view_rays(view)
    np.testing.assert_array_equal(pixel, np.arange(64 * 96))
    np.testing.assert_allclose(origin, [0, 0, 5.0])
    np.testing.assert_allclose(factor, omega, rtol=1e-3)
    assert factor.min() < 0.25 * factor.max()   # the obliquity matters here (0.19 at the corners)
    _, _, _, f4, p4 = api.view_rays(view, rays_per_pixel=4)   # N rays share their pixel's
    np.testing.assert_allclose(np.bincount(p4, f4), omega, rtol=1e-3)


def test_box_means_refuses_corners_that_are_not_one_per_cell():
    """The kernel runs over len(grid) with no bounds check: a shorter ``lo`` was read past."""
    from treecore.camera import look_at
    from treecore.errors import InputError
    from treecore.grid import Grid
    from treecore.opacity.api import box_means

    grid = Grid(np.zeros(3), 1.0, 1, np.array([[0, 0, 0], [1, 1, 1]], np.int32), np.ones(2, np.float32))
    cam = look_at("v", [0.5, 0.5, 4.0], [0.5, 0.5, 0.5], [0, 1, 0], width=16, height=16, fov_x_rad=0.6)
    image = np.ones((16, 16), np.float32)
    for lo in (np.zeros((1, 3)), np.zeros((2, 2))):
        with pytest.raises(InputError, match=r"lo has shape"):
            box_means(grid, cam, image, lo=lo)
    means, vis = box_means(grid, cam, image, lo=grid.corners())
    assert means.shape[0] == 2 and vis.any()
