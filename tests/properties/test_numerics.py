"""Numerical-stability stress tests (hypothesis): every output finite, in range, repeatable.

Examples are bounded (``max_examples``) so the folder runs in CI; set
HYPOTHESIS_PROFILE=thorough for a longer hunt.
"""
import os

import numpy as np
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as npst

from treecore.camera import look_at
from treecore.grid import Grid
from treecore.opacity import api, reconstruct
from treecore.params import GridParams, ReconstructParams
from treecore.traversal import pixel_weights, trace_rays

settings.register_profile("ci", max_examples=40, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

scales = st.sampled_from([1e-3, 1e-1, 1.0, 37.0, 1e4])
coord = st.floats(-2.0, 3.0, allow_nan=False, width=64)
# directions: generic, axis-parallel, and diagonal (through edges and corners)
special_dirs = st.sampled_from([(1, 0, 0), (0, -1, 0), (0, 0, 1), (1, 1, 0), (1, 1, 1), (-1, 1, -1),
                                (1, 1e-12, 0), (1e-30, 1, 0)])
generic_dirs = st.tuples(*[st.floats(-1, 1, allow_nan=False, width=64)] * 3).filter(
    lambda d: np.linalg.norm(d) > 1e-6)
# origins on cell boundaries (multiples of 1/9 of the unit box) make rays graze faces
on_grid = st.integers(-9, 18).map(lambda k: k / 9.0)


def _grid(level, occupancy, box_min, side):
    g = Grid.root(np.asarray(box_min, float), side)
    for _ in range(level):
        g = g.subdivide()
    g.t[np.resize(np.asarray(occupancy, bool), len(g)) == 0] = 1.0
    return g.compact()


@given(level=st.integers(1, 3), scale=scales,
       occupancy=st.lists(st.booleans(), min_size=1, max_size=64),
       origin=st.tuples(st.one_of(coord, on_grid), st.one_of(coord, on_grid), st.one_of(coord, on_grid)),
       direction=st.one_of(special_dirs, generic_dirs))
def test_traversal_finite_and_consistent(level, scale, occupancy, origin, direction):
    g = _grid(level, occupancy, np.array([0.0, 0.0, 0.0]) * scale, 1.0 * scale)
    o = np.array([origin], float) * scale
    d = np.array([direction], float)
    rc = trace_rays(g, o, d)
    assert np.isfinite(rc.entry).all() and np.isfinite(rc.length).all()
    assert (rc.length > 0).all() and (rc.entry >= -1e-9).all()
    assert np.all(np.diff(rc.entry) > 0)  # front to back, no cell twice
    assert len(set(rc.cells.tolist())) == len(rc.cells)
    # the crossed lengths never exceed the chord of the cube (grid units)
    assert rc.length.sum() <= np.sqrt(3) * g.n + 1e-6
    w = pixel_weights(rc, np.ones(1))
    assert np.isfinite(w).all()
    again = trace_rays(g, o, d)
    np.testing.assert_array_equal(rc.cells, again.cells)


@given(alpha=npst.arrays(np.float32, st.integers(1, 40),
                         elements=st.sampled_from([0.0, 1.0, 0.5, 1e-7, 1 - 1e-7, 0.999])),
       t0=st.sampled_from([1e-3, 0.5, 0.999999, 1e-30]),
       update=st.sampled_from(["paper", "weighted"]), seed=st.integers(0, 2 ** 16))
def test_solver_iteration_finite_and_in_range(alpha, t0, update, seed):
    g = _grid(2, [True], np.zeros(3), 1.0)
    g.t[:] = np.float32(t0)
    rng = np.random.default_rng(seed)
    o = rng.uniform(-1, 2, (len(alpha), 3))
    d = rng.uniform(0.2, 0.8, (len(alpha), 3)) - o
    system = api.ray_system(g, o, d, alpha)
    p = ReconstructParams(update=update, max_iterations=3)
    for _ in range(3):
        err, dt = api.iterate(g, system, p)
        assert np.isfinite(err) and np.isfinite(dt)
        assert np.isfinite(g.t).all() and (g.t >= p.t_floor).all() and (g.t <= 1).all()


def _ring(n, size, alpha_fn, scale=1.0, inside=False):
    radius = 0.3 if inside else 3.0
    cams = [look_at(f"v{k}", np.array([radius * np.cos(a), radius * np.sin(a), 0.5]) * scale,
                    [0, 0, 0], [0, 0, 1], width=size, height=size, fov_x_rad=0.9)
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]
    return cams, [alpha_fn(k, size) for k in range(n)]


@given(kind=st.sampled_from(["empty", "opaque", "binary", "contradictory", "noise"]),
       n=st.integers(2, 5), scale=scales, inside=st.booleans(), seed=st.integers(0, 99))
@settings(max_examples=25)
def test_reconstruction_finite_for_hostile_scenes(kind, n, scale, inside, seed):
    rng = np.random.default_rng(seed)

    def alpha_fn(k, size):
        yy, xx = np.mgrid[0:size, 0:size]
        disc = (np.hypot(xx - size / 2, yy - size / 2) < size / 4).astype(np.float32)
        return {"empty": np.zeros_like(disc), "opaque": np.ones_like(disc), "binary": disc,
                "contradictory": disc if k % 2 else 1 - disc,
                "noise": rng.random(disc.shape).astype(np.float32)}[kind]

    cams, alphas = _ring(n, 16, alpha_fn, scale, inside)
    p = ReconstructParams(grid=GridParams(level=2, box_min=(-scale,) * 3, box_max=(scale,) * 3),
                          max_iterations=3)
    rec = reconstruct(cams, alphas, [None] * n, p)
    assert np.isfinite(rec.grid.t).all() and ((rec.grid.t > 0) & (rec.grid.t < 1)).all()
    assert np.isfinite(rec.colour).all()
    for h in rec.history:
        assert all(np.isfinite(v) for v in h.values() if isinstance(v, float))
    again = reconstruct(cams, alphas, [None] * n, p)
    np.testing.assert_array_equal(rec.grid.t, again.grid.t)  # identical across runs
