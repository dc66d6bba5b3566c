"""Reconstruction against its bars (issue 2) and against a scipy lsqr peer.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_reconstruct.py [--size 512] [--repeats 3]

Prints: treecore reconstruction wall time (median, JIT warm) with the defaults and without
the sub-cell density fit (the system the peer solves too), ray-cell steps per second,
held-out alpha MAE of the volume render; the same for the lsqr peer on the same grid, and
for an lsqr peer of the whole default model (the cells, then the density fit's system,
``lsqr_subcell_peer``). For
context, what a grid of this level can show at this image size: the volume render's alpha
MAE on the very training views it was fitted to, on the held-out views when they are
fitted too (all views in the solve), and of the held-out alpha cut into cell-sized blocks
(``picture_floors``).
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import lsqr

from common import heldout_volume_error, load_set, synthetic_set, timed

from treecore.bench import lsqr_problem, transparency_from_log
from treecore.opacity import api, reconstruct
from treecore.params import GridParams, ReconstructParams


def lsqr_peer(cams, alphas, colours, params, iter_lims, test):
    """What a user might write: the same grid after init and carving, the log-linear system
    q_p = sum_i q_i (Eq. 9) solved by least squares; q clipped to [log t_floor, 0].

    Generous to the peer: it gets treecore's initialisation, carving and traversal kernel
    to build its matrix (its set-up time is ours up to the solve), then scipy does the rest.
    """
    t0 = time.perf_counter()
    start, views, a, b = lsqr_problem(cams, alphas, colours, params)
    grid = start.grid
    setup = time.perf_counter() - t0
    best = None
    for it in iter_lims:
        t1 = time.perf_counter()
        q = lsqr(a, b, iter_lim=it, x0=np.log(np.maximum(grid.t, params.t_floor)))[0]
        solve = time.perf_counter() - t1
        g = type(grid)(grid.box_min, grid.side, grid.level, grid.coords,
                       transparency_from_log(q, params)).compact()
        colour = api.cell_colours(g, views)
        mae, psnr = heldout_volume_error(g, colour, *test)
        row = {"iter_lim": it, "seconds": setup + solve, "solve": solve, "mae": mae, "psnr": psnr, "cells": len(g)}
        print(f"  lsqr iter_lim {it:4d}: {row['seconds']:.2f} s (setup {setup:.2f}), "
              f"held-out alpha MAE {mae:.4f}, cells {len(g)}")
        if best is None or mae < best["mae"]:
            best = row
    return best


def numpy_system(grid, views, params, step=0.5, chunk=20000):
    """The matrix a user would build without our kernel: rays sampled every ``step`` cell
    edges in numpy, samples binned into cells, one entry per (ray, cell). Rays of certain
    background are left out, as after carving. Returns (csr matrix, b)."""
    index = grid.flat_index()
    n = grid.n
    rows_all, cols_all, b_all = [], [], []
    base = 0
    for v in views:
        origin, dirs, alpha, _, _ = api.view_rays(v)
        keep = alpha > params.carve_alpha
        dirs, alpha = dirs[keep], alpha[keep]
        o = grid.to_grid_units(origin[None])[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            s0, s1 = (0 - o) / dirs, (n - o) / dirs
        s_in = np.clip(np.nanmax(np.minimum(s0, s1), axis=1), 0, None)
        s_out = np.nanmin(np.maximum(s0, s1), axis=1)
        for c0 in range(0, len(dirs), chunk):
            sl = slice(c0, c0 + chunk)
            k = int(np.ceil(np.max(s_out[sl] - s_in[sl], initial=0) / step)) + 1
            s = s_in[sl, None] + (np.arange(k) + 0.5) * step
            inside = s < s_out[sl, None]
            p = o + s[..., None] * dirs[sl, None, :]
            ijk = np.clip(np.floor(p).astype(np.int64), 0, n - 1)
            cell = index[(ijk[..., 2] * n + ijk[..., 1]) * n + ijk[..., 0]]
            ok = inside & (cell >= 0)
            ray = np.broadcast_to(np.arange(c0, min(c0 + chunk, len(dirs)))[:, None], ok.shape)
            pairs = np.unique((ray[ok] + base) * len(grid) + cell[ok])
            rows_all.append(pairs // len(grid))
            cols_all.append(pairs % len(grid))
        b_all.append(np.log(np.clip(1 - alpha.astype(np.float64), params.t_floor, 1)))
        base += len(dirs)
    rows, cols = np.concatenate(rows_all), np.concatenate(cols_all)
    a = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(base, len(grid)))
    return a, np.concatenate(b_all)


def lsqr_own_tracer(cams, alphas, colours, params, test, iter_lim):
    """The lsqr peer with its own numpy ray sampler (no treecore kernel in its matrix)."""
    t0 = time.perf_counter()
    start, views = api.initial_state(cams, alphas, colours, params)
    grid = start.grid
    a, b = numpy_system(grid, views, params)
    q = lsqr(a, b, iter_lim=iter_lim, x0=np.log(np.maximum(grid.t, params.t_floor)))[0]
    seconds = time.perf_counter() - t0
    grid.t = transparency_from_log(q, params)
    g = grid.compact()
    mae, _ = heldout_volume_error(g, api.cell_colours(g, views), *test)
    return seconds, mae


def lsqr_subcell_peer(rec, cams, alphas, params, test, iter_lims):
    """The density fit's system as a user might solve it: scipy lsqr on A g = tau_photo.

    Generous to the peer: it gets treecore's solved grid and sub-cell hull, the same rays
    (pixels near the silhouettes at the fit's resolution) and treecore's traversal kernel for
    their crossings; numpy then samples 8 points per crossing (as the fit does), bins them into
    the cells' 4^3 units inside the hull and builds the rays x units matrix of sigma_c ds;
    lsqr starts from g = 1 and g is clipped to [0, MAX_FACTOR]. Returns the best row
    {iter_lim, seconds (set-up + solve), mae, psnr} over ``iter_lims``.
    """
    from treecore.hull import SUB, UNITS
    from treecore.opacity.subcell import MAX_FACTOR, STEPS, _view_rays, cell_sigma
    from treecore.traversal import trace_rays

    grid, bits = rec.grid, rec.hull
    t0 = time.perf_counter()
    sigma = cell_sigma(grid.t, bits, params.t_floor)
    blocks, taus = [], []
    n_units = len(grid) * UNITS ** 3
    for cam, alpha in zip(cams, alphas):
        scale = api.working_scale(cam, grid.box_min, grid.side, grid.level, params.subcell_pixels_per_cell)
        o, d, tau = _view_rays(grid, cam, alpha, scale, params)
        rc = trace_rays(grid, grid.box_min + o * grid.cell_size, d)
        ray = np.repeat(np.arange(len(tau)), np.diff(rc.offsets))
        s = rc.entry[:, None] + (np.arange(STEPS) + 0.5) / STEPS * rc.length[:, None]
        f = o[ray][:, None, :] + d[ray][:, None, :] * s[..., None] - grid.coords[rc.cells][:, None, :]
        i, j, k = np.moveaxis(np.clip(np.floor(f * SUB).astype(np.int64), 0, SUB - 1), -1, 0)
        b = (i * SUB + j) * SUB + k
        word = bits[rc.cells[:, None], b >> 6]
        inside = ((word >> (b & 63).astype(np.uint64)) & np.uint64(1)) == 1
        r = SUB // UNITS
        col = rc.cells[:, None].astype(np.int64) * UNITS ** 3 + ((i // r) * UNITS + j // r) * UNITS + k // r
        coef = np.broadcast_to((sigma[rc.cells] * rc.length / STEPS)[:, None], inside.shape)
        rows = np.broadcast_to(ray[:, None], inside.shape)
        blocks.append(sp.csr_matrix((coef[inside], (rows[inside], col[inside])), shape=(len(tau), n_units)))
        taus.append(tau)
    a = sp.vstack(blocks).tocsr()
    b = np.concatenate(taus)
    setup = time.perf_counter() - t0
    best = None
    for it in iter_lims:
        t1 = time.perf_counter()
        g = np.clip(lsqr(a, b, iter_lim=it, x0=np.ones(n_units))[0], 0.0, MAX_FACTOR)
        solve = time.perf_counter() - t1
        mae, psnr = heldout_volume_error(grid, rec.colour, *test, weighted=params.update == "weighted",
                                         t_floor=params.t_floor, hull=bits,
                                         subcell=g.reshape(len(grid), -1).astype(np.float32))
        print(f"  sub-cell lsqr iter_lim {it:4d}: {setup + solve:.2f} s (set-up {setup:.2f}, "
              f"{a.shape[0]} rays x {a.shape[1]} units, {a.nnz} entries), held-out alpha MAE {mae:.4f}")
        if best is None or mae < best["mae"]:
            best = {"iter_lim": it, "seconds": setup + solve, "mae": mae, "psnr": psnr}
    return best


def picture_floors(cameras, alphas, grid):
    """{block px: (mean, median)} alpha MAE of the best picture per-cell opacity could show.

    Each held-out photo's alpha is cut into square blocks the size of a cell's projection at
    the scene centre (the two whole pixel sizes around it); each block is replaced by its mean
    (interpolated back bilinearly) or by its median (the constant with the least absolute
    error). A grid does not draw exactly such blocks (cells at other depths shift them), so
    these are indications, not proofs, of what level-L cells can reach."""
    from scipy.ndimage import zoom

    px = float(np.median([c.fx * grid.cell_size / np.linalg.norm(c.centre - (grid.box_min + grid.side / 2))
                          for c in cameras]))
    floors = {}
    for b in sorted({max(1, int(np.floor(px))), int(np.ceil(px))}):
        means, medians = [], []
        for a in alphas:
            h, w = (a.shape[0] // b) * b, (a.shape[1] // b) * b
            img = a[:h, :w].astype(np.float64)
            blocks = img.reshape(h // b, b, w // b, b).transpose(0, 2, 1, 3).reshape(h // b, w // b, b * b)
            means.append(np.abs(zoom(blocks.mean(-1), b, order=1)[:h, :w] - img).mean())
            medians.append(np.abs(np.kron(np.median(blocks, -1), np.ones((b, b))) - img).mean())
        floors[b] = (float(np.mean(means)), float(np.mean(medians)))
    return px, floors


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    path = synthetic_set(size=args.size)
    cams, alphas, colours, _ = load_set(path, "train")
    tc, ta, tcol, _ = load_set(path, "test")
    defaults = ReconstructParams(grid=GridParams(level=args.level))
    # the system lsqr solves too: the §5 solve and the sub-cell hull, no sub-cell density fit
    params = defaults.model_copy(update={"subcell_iterations": 0})
    reconstruct(cams, alphas, colours, defaults)  # warm the JIT cache
    full_s, full = timed(lambda: reconstruct(cams, alphas, colours, defaults), args.repeats)
    seconds, rec = timed(lambda: reconstruct(cams, alphas, colours, params), args.repeats)
    trace = sum(v for k, v in rec.timings.items() if k.startswith("trace"))
    steps = rec.skips["crossings"]
    vol = {"weighted": params.update == "weighted", "t_floor": params.t_floor}
    full_mae, full_psnr = heldout_volume_error(full.grid, full.colour, tc, ta, tcol, hull=full.hull,
                                               subcell=full.subcell, **vol)
    mae, psnr = heldout_volume_error(rec.grid, rec.colour, tc, ta, tcol, hull=rec.hull, **vol)
    uniform, uniform_psnr = heldout_volume_error(rec.grid, rec.colour, tc, ta, tcol, **vol)
    passes = ", ".join(f"{h['seconds']:.2f}" for h in full.subcell_history)
    print(f"synthetic sparse tree, {len(cams)} views at {args.size}px, level {args.level}")
    print(f"treecore defaults: reconstruction {full_s:.2f} s (median of {args.repeats}; the sub-cell "
          f"density fit {full.timings.get('subcell', 0.0):.2f} s of it, passes "
          f"{passes} s), {len(full.grid)} cells, "
          f"held-out alpha MAE {full_mae:.4f}, PSNR {full_psnr:.2f} dB (volume render)")
    print(f"treecore without the density fit: reconstruction {seconds:.2f} s (median of {args.repeats}; "
          f"its sub-cell hull {rec.timings.get('hull', 0.0):.2f} s of it), "
          f"{steps / max(trace, 1e-9) / 1e6:.1f} M ray-cell steps/s in tracing, "
          f"held-out alpha MAE {mae:.4f}, PSNR {psnr:.2f} dB (even spread on the sub-cell hull; "
          f"uniform cells: {uniform:.4f}, {uniform_psnr:.2f} dB)")
    print("  timings (defaults):", {k: round(v, 3) for k, v in full.timings.items()})
    print("  skips:", rec.skips)
    own, _ = heldout_volume_error(rec.grid, rec.colour, cams, alphas, colours,
                                  weighted=params.update == "weighted", t_floor=params.t_floor)
    everything = reconstruct(cams + tc, alphas + ta, colours + tcol, params)
    fitted, _ = heldout_volume_error(everything.grid, everything.colour, tc, ta, tcol,
                                     weighted=params.update == "weighted", t_floor=params.t_floor)
    print(f"context, level {args.level} at {args.size}px: alpha MAE on its own {len(cams)} training views "
          f"{own:.4f}; on the {len(tc)} held-out views when they are fitted too {fitted:.4f}")
    px, floors = picture_floors(tc, ta, rec.grid)
    print(f"context: a cell spans {px:.1f} px; the held-out alpha cut into blocks of "
          + "; ".join(f"{b} px: block means {m:.4f}, block medians {md:.4f}" for b, (m, md) in floors.items())
          + " (alpha MAE)")
    peer = lsqr_peer(cams, alphas, colours, params, [5, 10, 20, 50, 100], (tc, ta, tcol))
    print(f"lsqr peer (best iter_lim {peer['iter_lim']}): {peer['seconds']:.2f} s, held-out alpha MAE "
          f"{peer['mae']:.4f}")
    print(f"ratio (the same system, no density fit): treecore is {peer['seconds'] / seconds:.1f}x faster; "
          f"alpha MAE {mae:.4f} vs {peer['mae']:.4f} (both uniform cells: {uniform:.4f} vs "
          f"{peer['mae']:.4f}); the defaults, with the fit: alpha MAE {full_mae:.4f} in "
          f"{full_s / peer['seconds']:.1f}x the peer's time")
    solve = sum(v for k, v in rec.timings.items() if k.startswith("solve"))
    print(f"solve alone: treecore {solve:.2f} s vs lsqr {peer['solve']:.2f} s")
    runs = [lsqr_own_tracer(cams, alphas, colours, params, (tc, ta, tcol), peer["iter_lim"])
            for _ in range(args.repeats)]
    own_s, own_mae = statistics.median(r[0] for r in runs), runs[-1][1]
    print(f"lsqr peer with its own numpy ray sampler (every half cell): {own_s:.2f} s (median of "
          f"{args.repeats}), held-out alpha MAE {own_mae:.4f}; treecore is {own_s / seconds:.1f}x faster "
          f"without the density fit, {own_s / full_s:.1f}x with it")
    sub = lsqr_subcell_peer(rec, cams, alphas, defaults, (tc, ta, tcol), [5, 10, 20, 50, 100, 200])
    whole = own_s + sub["seconds"]
    print(f"lsqr peer of the whole default model (its own sampler for the cells, then the density "
          f"fit's system on treecore's grid, best iter_lim {sub['iter_lim']}): {whole:.2f} s, held-out "
          f"alpha MAE {sub['mae']:.4f}; treecore's defaults {full_s:.2f} s, {full_mae:.4f}: "
          f"{whole / full_s:.1f}x faster")


if __name__ == "__main__":
    main()
