"""The sub-cell density fit: its kernel against a numpy reference, cases whose answer is known,
and the held-out volume render of the synthetic tree."""
from __future__ import annotations

import numpy as np
import pytest

from treecore._threads import over_range
from treecore.errors import InputError
from treecore.hull import SUB, UNITS, WORDS, hull_fraction
from treecore.metrics import alpha_mae
from treecore.opacity import _subcell_kernels, reconstruct
from treecore.opacity.subcell import (RECORD_AUTO_MAX_MB, RECORD_FALLBACK_MB, record_budget_mb,
                                      refine_subcells)
from treecore.params import GridParams, ReconstructParams
from treecore.render import render_volume
from treecore.traversal import trace_rays
from treecore.traversal.api import _ray_arrays, walk_tables

from .test_billboard import cells, frontal_camera, region
from .test_hull import ALL, bits_where
from .test_reconstruct import _load


def reference_pass(grid, o_world, d_world, tau_photo, bits, sigma, density, steps, weighted):
    """Plain numpy: one pass's accumulators (num, den per unit), hit flags and error sum, from
    the crossings of ``trace_rays`` (checked against its own reference elsewhere); a ray's
    consecutive points in one unit are one term, its coefficient rounded to float32."""
    rc = trace_rays(grid, o_world, d_world)
    o, d = _ray_arrays(grid, o_world, d_world)
    num = np.zeros(len(grid) * UNITS ** 3)
    den = np.zeros_like(num)
    hit = np.zeros(len(tau_photo), np.uint8)
    err = 0.0
    for r in range(rc.n_rays):
        terms = []
        for c, s0, length in zip(rc.cells[rc.ray(r)], rc.entry[rc.ray(r)], rc.length[rc.ray(r)]):
            s = s0 + (np.arange(steps) + 0.5) * length / steps
            f = o[r] + d[r] * s[:, None] - grid.coords[c]
            i, j, k = np.clip(np.floor(f * SUB).astype(int), 0, SUB - 1).T
            b = (i * SUB + j) * SUB + k
            inside = (bits[c, b >> 6] >> (b & 63).astype(np.uint64)) & np.uint64(1) == 1
            unit = ((i // (SUB // UNITS)) * UNITS + j // (SUB // UNITS)) * UNITS + k // (SUB // UNITS)
            a = sigma[c] * (length / steps if weighted else 1.0 / steps)
            for u in unit[inside]:  # consecutive points of one unit make one term
                g = c * UNITS ** 3 + u
                if terms and terms[-1][0] == g:
                    terms[-1][1] += a
                else:
                    terms.append([g, a, float(density[c, u])])
        for term in terms:  # each term's coefficient is kept as a float32
            term[1] = float(np.float32(term[1]))
        if not terms:
            continue
        hit[r] = 1
        tau = sum(a * g for _, a, g in terms)
        total = sum(a for _, a, _ in terms)
        err += abs(np.exp(-tau) - np.exp(-tau_photo[r]))
        w = np.exp(-min(tau, tau_photo[r]))
        for u, a, _ in terms:
            num[u] += w * a * (tau_photo[r] - tau) / total
            den[u] += w * a
    return num, den, hit, err


def random_pass_case(n=400, seed=3):
    """3 cells with random hull bits, transparencies and factors, and n random rays over them:
    (grid, world origins, world dirs, tau_photo, bits, sigma, density)."""
    rng = np.random.default_rng(seed)
    grid = cells([[1, 1, 1], [1, 1, 2], [0, 1, 1]], [0.4, 0.7, 0.2])
    bits = (rng.integers(0, 2 ** 63, size=(3, WORDS), dtype=np.uint64)
            & rng.integers(0, 2 ** 63, size=(3, WORDS), dtype=np.uint64))  # about a quarter set
    sigma = -np.log(grid.t.astype(np.float64)) / hull_fraction(bits)
    density = rng.uniform(0.2, 3.0, size=(3, UNITS ** 3)).astype(np.float32)
    origins = np.array([0.0, 0.0, 12.0]) + rng.normal(0, 0.8, size=(n, 3))
    targets = rng.uniform(-1.6, 1.6, size=(n, 3))
    tau_photo = -np.log(rng.uniform(0.05, 1.0, size=n))
    return grid, origins, targets - origins, tau_photo, bits, sigma, density


def kernel_pass(grid, origins, dirs, tau_photo, bits, sigma, density, weighted, record_cap=0, chunks=2):
    """``_refine_pass`` over the rays: (num, den, hit, err, (rec_units, rec_coef, rec_count,
    rec_used)), recording up to ``record_cap`` terms a chunk."""
    o, d = _ray_arrays(grid, origins, dirs)
    skip, corner = walk_tables(grid)
    num = np.zeros((chunks, len(grid) * UNITS ** 3))
    den = np.zeros_like(num)
    hit = np.zeros(len(tau_photo), np.uint8)
    err = np.zeros(chunks)
    rec = (np.zeros((chunks, record_cap), np.int32), np.zeros((chunks, record_cap), np.float32),
           np.zeros(len(tau_photo), np.int32), np.zeros(chunks, np.int64))
    over_range(_subcell_kernels._refine_pass, chunks, o, d, tau_photo, grid.level, skip, corner,
               grid.flat_index(), grid.t, grid.coords, bits, sigma, weighted, 8, density, num, den, hit,
               err, *rec)
    return num, den, hit, err, rec


@pytest.mark.parametrize("weighted", [True, False])
def test_refine_pass_matches_the_numpy_reference(weighted):
    grid, origins, dirs, tau_photo, bits, sigma, density = random_pass_case()
    n = len(tau_photo)
    num, den, hit, err, _ = kernel_pass(grid, origins, dirs, tau_photo, bits, sigma, density, weighted)
    ref_num, ref_den, ref_hit, ref_err = reference_pass(grid, origins, dirs, tau_photo, bits, sigma,
                                                        density, 8, weighted)
    assert 50 < hit.sum() < n  # some rays miss the hull, many meet it
    assert np.array_equal(hit, ref_hit)
    assert np.allclose(num.sum(0), ref_num, rtol=1e-9, atol=1e-12)
    assert np.allclose(den.sum(0), ref_den, rtol=1e-9, atol=1e-12)
    assert np.isclose(err.sum(), ref_err, rtol=1e-9)


@pytest.mark.parametrize("weighted", [True, False])
def test_a_pass_over_recorded_terms_gives_the_walks_accumulators_to_the_last_bit(weighted):
    grid, origins, dirs, tau_photo, bits, sigma, density = random_pass_case(seed=5)
    num, den, hit, err, (units, coef, count, used) = kernel_pass(
        grid, origins, dirs, tau_photo, bits, sigma, density, weighted, record_cap=20000)
    plain = kernel_pass(grid, origins, dirs, tau_photo, bits, sigma, density, weighted)
    assert (used > 0).all() and used.sum() == count.sum() > hit.sum()  # several terms a ray
    for a, b in zip((num, den, hit, err), plain[:4]):  # recording changes nothing
        assert np.array_equal(a, b)
    # a later pass, with other factors: the recorded terms against walking the kept rays again
    keep = hit == 1
    moved = (density * np.random.default_rng(6).uniform(0.5, 2.0, density.shape)).astype(np.float32)
    walked = kernel_pass(grid, origins[keep], dirs[keep], tau_photo[keep], bits, sigma, moved, weighted)
    offsets = np.concatenate([[0], np.cumsum(count[keep])]).astype(np.int64)
    num2, den2, err2 = np.zeros_like(num), np.zeros_like(den), np.zeros(2)
    over_range(_subcell_kernels._refine_recorded, 2, offsets,
               np.concatenate([units[c, :used[c]] for c in range(2)]),
               np.concatenate([coef[c, :used[c]] for c in range(2)]),
               np.ascontiguousarray(tau_photo[keep]), moved, num2, den2, err2)
    assert np.array_equal(num2, walked[0]) and np.array_equal(den2, walked[1])
    assert np.array_equal(err2, walked[3]) and walked[2].all()
    assert not np.array_equal(num2, num)  # the factors moved the update


def test_a_chunk_whose_terms_overflow_says_so_and_the_pass_is_unchanged():
    grid, origins, dirs, tau_photo, bits, sigma, density = random_pass_case(seed=5)
    num, den, hit, err, (_, _, _, used) = kernel_pass(grid, origins, dirs, tau_photo, bits, sigma,
                                                      density, True, record_cap=50)
    plain = kernel_pass(grid, origins, dirs, tau_photo, bits, sigma, density, True)
    assert (used == -1).all()
    for a, b in zip((num, den, hit, err), plain[:4]):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("record_mb", [0.0, 4.0])
def test_the_fit_with_recorded_terms_is_the_fit_without(tree128, record_mb):
    """Level 3 at 128 px, 3 passes: every view recorded (the default budget, chosen from the
    memory available), some (4 MB: the first 7 of 18 views take it) or none (0) give the same
    factors to the last bit."""
    cams, alphas, colours = _load(tree128, "train")
    params = ReconstructParams(grid=GridParams(level=3), subcell_iterations=0)
    rec = reconstruct(cams, alphas, colours, params)
    runs = []
    for mb in (None, record_mb):
        history: list = []
        runs.append((refine_subcells(rec.grid, rec.hull, cams, alphas, params.model_copy(
            update={"subcell_iterations": 3, "subcell_record_mb": mb}), history), history))
    (a, history_a), (b, history_b) = runs
    assert np.array_equal(a, b) and not np.all(a == 1.0)
    assert [h["fit_error"] for h in history_a] == [h["fit_error"] for h in history_b]
    assert [h["rays"] for h in history_a] == [h["rays"] for h in history_b]
    rays = history_a[0]["rays"]
    assert history_a[0]["rays_walked"] == history_b[0]["rays_walked"] > rays  # some miss the hull
    assert [h["rays_walked"] for h in history_a[1:]] == [0, 0]
    assert history_b[0]["record_budget_mb"] == record_mb and "record_budget_mb" not in history_b[1]
    if record_mb == 0:
        assert [h["rays_walked"] for h in history_b[1:]] == [rays, rays]
    else:
        assert 0 < history_b[1]["rays_walked"] == history_b[2]["rays_walked"] < rays


@pytest.mark.parametrize("meminfo, expected", [
    ("MemTotal:       25000000 kB\nMemFree:  100 kB\nMemAvailable:    4194304 kB\n", 1024.0),
    ("MemAvailable:   20971520 kB\n", RECORD_AUTO_MAX_MB),
    ("MemTotal:       25000000 kB\n", RECORD_FALLBACK_MB),
    ("MemAvailable:   lots\n", RECORD_FALLBACK_MB),
    (None, RECORD_FALLBACK_MB),
])
def test_the_default_record_budget_is_a_quarter_of_the_memory_available(tmp_path, meminfo, expected):
    path = tmp_path / "meminfo"
    if meminfo is not None:
        path.write_text(meminfo)
    assert record_budget_mb(None, str(path)) == expected
    assert record_budget_mb(3.5, str(path)) == 3.5 and record_budget_mb(0.0, str(path)) == 0.0


@pytest.mark.parametrize("update", ["weighted", "paper"])
def test_one_pass_fits_a_cell_whose_halves_differ(update):
    # the photo shows the cell's left half (x < 0.5, units a < 2) at alpha 0.8 and its right
    # half at 0.2; the even spread of t = 0.5 shows 0.5 on both. Every ray crosses 4 units along
    # z whose other rays share its target, so one SART pass meets every target exactly.
    grid = cells([[1, 1, 1]], [0.5])
    cam = frontal_camera()
    left = np.zeros((8, 8), np.float32)
    left[:, :4] = 1
    alpha = region(0.2 + 0.6 * left)
    params = ReconstructParams(update=update, subcell_iterations=2, subcell_pixels_per_cell=64)
    history: list = []
    density = refine_subcells(grid, ALL, [cam], [alpha], params, history)
    assert density.shape == (1, UNITS ** 3) and density.dtype == np.float32
    weighted = update == "weighted"
    even = render_volume(grid, np.ones((1, 3), np.float32), cam, weighted=weighted, hull=ALL)[..., 3]
    fitted = render_volume(grid, np.ones((1, 3), np.float32), cam, weighted=weighted, hull=ALL,
                           subcell=density)[..., 3]
    # (a ray off the axis crosses slightly more than one edge: 1e-3 of alpha at the corners)
    assert np.allclose(even[12:20, 12:20], 0.5, atol=1e-3)
    assert np.allclose(fitted[12:20, 12:16], 0.8, atol=1e-3)
    assert np.allclose(fitted[12:20, 16:20], 0.2, atol=1e-3)
    assert history[0]["fit_error"] == pytest.approx(0.3, abs=1e-3) and history[1]["fit_error"] < 1e-3
    assert history[0]["rays"] == 64  # the 8 x 8 pixels over the cell; the rest meet no hull


@pytest.mark.parametrize("update", ["weighted", "paper"])
def test_a_photo_of_the_even_spread_over_a_half_hull_keeps_the_factors_at_one(update):
    """The fit starts from the cell's opacity spread evenly over its hull (sigma / phi a
    unit): a photo of that very render is already met, so the factors stay 1 and the fit
    error is about 0, with the hull only half the cell (phi 1/2)."""
    grid = cells([[1, 1, 1]], [0.5])
    cam = frontal_camera()
    hull = bits_where(lambda i, j, k: i < SUB // 2)
    photo = render_volume(grid, np.ones((1, 3), np.float32), cam, weighted=update == "weighted",
                          hull=hull)[..., 3]
    assert photo[16, 13] == pytest.approx(0.75, abs=2e-3)   # the hull's half: 1 - 0.5 ** 2
    history: list = []
    density = refine_subcells(grid, hull, [cam], [photo], ReconstructParams(
        update=update, subcell_iterations=1, subcell_pixels_per_cell=64), history)
    assert history[0]["fit_error"] < 2e-3 and history[0]["rays"] == 32
    np.testing.assert_allclose(density, 1.0, atol=1e-2)


def test_factors_of_one_are_the_even_spread_and_no_passes_give_them():
    grid = cells([[1, 1, 1], [1, 1, 2]], [0.3, 0.6])
    colour = np.array([[0.2, 0.5, 0.8], [0.9, 0.1, 0.1]], np.float32)
    hull = np.concatenate([ALL, bits_where(lambda i, j, k: i < SUB // 2)])
    ones = refine_subcells(grid, hull, [frontal_camera()], [region(np.full((8, 8), 0.5))],
                           ReconstructParams(subcell_iterations=0))
    assert np.array_equal(ones, np.ones((2, UNITS ** 3), np.float32))
    for weighted in (False, True):
        even = render_volume(grid, colour, frontal_camera(), weighted=weighted, hull=hull)
        same = render_volume(grid, colour, frontal_camera(), weighted=weighted, hull=hull, subcell=ones)
        assert np.allclose(even, same, atol=1e-6)


def test_with_factors_a_cell_outside_every_silhouette_renders_empty():
    """The fit sees a cell without hull (phi 0) as empty, and so does the render with its
    factors; without them the cell keeps its uniform t (``test_hull``)."""
    grid = cells([[1, 1, 1]], [0.6])
    none = np.zeros((1, WORDS), np.uint64)
    for weighted in (False, True):
        img = render_volume(grid, np.full((1, 3), 0.5, np.float32), frontal_camera(), weighted=weighted,
                            hull=none, subcell=np.ones((1, UNITS ** 3), np.float32))
        assert (img == 0).all()


def test_the_volume_render_refuses_malformed_factors():
    grid = cells([[1, 1, 1]], [0.5])
    for bad in (np.ones((2, UNITS ** 3), np.float32), np.full((1, UNITS ** 3), np.nan, np.float32),
                -np.ones((1, UNITS ** 3), np.float32)):
        with pytest.raises(InputError, match="sub-cell densities"):
            render_volume(grid, np.ones((1, 3), np.float32), frontal_camera(), hull=ALL, subcell=bad)


def test_the_fit_lowers_the_held_out_error_of_the_synthetic_tree(tree128):
    """Level 3 at 128 px (a cell spans 5.4 px, as level 4 does at 512): the held-out volume
    render with the fitted factors against the even spread on the same grid (measured 0.0279
    against 0.0313: 0.89x), and every pass lowers the training fit."""
    cams, alphas, colours = _load(tree128, "train")
    rec = reconstruct(cams, alphas, colours, ReconstructParams(grid=GridParams(level=3)))
    assert rec.subcell is not None and np.isfinite(rec.subcell).all()
    errors = [h["fit_error"] for h in rec.subcell_history]
    assert len(errors) == 2 and errors[1] < errors[0]
    even, fitted = [], []
    for cam, alpha, _ in zip(*_load(tree128, "test")):
        even.append(alpha_mae(render_volume(rec.grid, rec.colour, cam, weighted=True, hull=rec.hull), alpha))
        img = render_volume(rec.grid, rec.colour, cam, weighted=True, hull=rec.hull, subcell=rec.subcell)
        assert np.isfinite(img).all()
        fitted.append(alpha_mae(img, alpha))
    print(f"held-out alpha MAE: even spread {np.mean(even):.4f}, fitted {np.mean(fitted):.4f}")
    assert np.mean(fitted) < 0.95 * np.mean(even)


def test_the_pipeline_records_the_factors_and_the_bundle_carries_them(tiny_bundle_dir, tmp_path):
    from treecore.bundle import load_bundle, write_cells

    bundle = load_bundle(tiny_bundle_dir)
    assert bundle.subcell is not None and bundle.subcell.shape == (len(bundle.grid), UNITS ** 3)
    assert np.isfinite(bundle.subcell).all() and (bundle.subcell >= 0).all()
    assert not np.all(bundle.subcell == 1.0)  # the passes moved them
    assert len(bundle.manifest["reconstruct"]["subcell_history"]) == 2
    grid = cells([[1, 1, 1]], [0.5])
    with pytest.raises(InputError, match="cells.npz: sub-cell densities"):
        write_cells(tmp_path, grid, np.zeros((1, 3), np.float32), ALL, np.ones((1, 8), np.float32))


def test_the_fit_reports_its_progress_view_by_view_then_pass_by_pass():
    grid = cells([[1, 1, 1]], [0.5])
    calls = []
    refine_subcells(grid, ALL, [frontal_camera(name="a"), frontal_camera(name="b")],
                    [region(np.full((8, 8), 0.7))] * 2, ReconstructParams(subcell_iterations=3),
                    progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 4), (2, 4), (3, 4), (4, 4)]
