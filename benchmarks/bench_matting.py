"""Matting accuracy and time: per-pixel unmixing against closed-form matting (pymatting).

Synthetic trees (``treecore.synthetic``, ray traced with 16 samples per pixel: their alpha
is the exact coverage) are composited at 1600x1200 over a sky (gradient, tilt, vignetting)
and a sheet, with Gaussian noise (sigma 0.01) and 8-bit quantisation. For each photo the
automatic trimap is computed once; then :func:`treecore.matting.matte_image` (unmix) and
pymatting's ``estimate_alpha_cf`` on that same trimap are timed (median of several runs)
and their alpha compared with the exact one: MAE over all pixels and over the unknown band.
``estimate_foreground_ml`` is timed too, since the stage needs the pure foreground C_f as
well, which unmixing gives at no extra cost.

Targets (sky): alpha MAE <= 0.03 and >= 10x faster than estimate_alpha_cf.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_matting.py [--runs 5] [--quick]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.scenes import composite, sheet, sky, tree_rgba  # noqa: E402

from treecore.matting import matte_image  # noqa: E402
from treecore.matting.api import _TRIMAP_OF_CLASS  # noqa: E402
from treecore.params import MatteParams  # noqa: E402


def timed(fn, runs: int) -> tuple[float, float, object]:
    """Median wall time, median CPU time (all threads of the process) and the last result."""
    walls, cpus, out = [], [], None
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="runs of unmix per photo (CF: 3)")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1200)
    ap.add_argument("--quick", action="store_true", help="one tree per case, CF once")
    args = ap.parse_args(argv)
    from pymatting import estimate_alpha_cf, estimate_foreground_ml

    w, h = args.width, args.height
    params = MatteParams()
    seeds = [0] if args.quick else [0, 1, 2]
    cf_runs = 1 if args.quick else 3
    rows = []
    warm = np.full((64, 64, 3), 0.8, np.float32)
    warm[20:40, 20:40] = (0.2, 0.4, 0.1)
    matte_image(warm)  # compile the kernels
    print(f"{'case':28s} {'unknown':>7s} | {'unmix MAE':>9s} {'band':>6s} {'s':>6s} | "
          f"{'CF MAE':>7s} {'band':>6s} {'s':>6s} {'+fg s':>6s} | {'speed-up':>8s}")
    for framing in ("ring", "crown"):
        for style in ("sparse", "dense"):
            for seed in seeds:
                fg, alpha = tree_rgba(w, h, seed, style=style, framing=framing)
                for bg_name, bg_fn in (("sky", sky), ("sheet", sheet)):
                    photo = composite(fg, alpha, bg_fn(w, h, seed), noise=0.01, seed=seed)
                    t_ours, c_ours, matte = timed(lambda: matte_image(photo, None, params),
                                                  args.runs)
                    tri = _TRIMAP_OF_CLASS[matte.classes].astype(np.float64)
                    band = matte.classes == 1
                    img64 = photo.astype(np.float64)
                    t_cf, c_cf, a_cf = timed(lambda: estimate_alpha_cf(img64, tri), cf_runs)
                    t_fg, _, _ = timed(lambda: estimate_foreground_ml(img64, a_cf), 1)
                    err_ours = np.abs(matte.alpha - alpha)
                    err_cf = np.abs(a_cf - alpha)
                    row = dict(case=f"{framing}/{style}/{seed}/{bg_name}", bg=bg_name,
                               unknown=float(band.mean()), mae=float(err_ours.mean()),
                               band=float(err_ours[band].mean()), t=t_ours,
                               mae_cf=float(err_cf.mean()), band_cf=float(err_cf[band].mean()),
                               t_cf=t_cf, t_fg=t_fg, c=c_ours, c_cf=c_cf)
                    rows.append(row)
                    print(f"{row['case']:28s} {row['unknown']:7.3f} | {row['mae']:9.4f} "
                          f"{row['band']:6.3f} {row['t']:6.3f} | {row['mae_cf']:7.4f} "
                          f"{row['band_cf']:6.3f} {row['t_cf']:6.2f} {row['t_fg']:6.2f} | "
                          f"{row['t_cf'] / row['t']:7.1f}x", flush=True)
    ok = True
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared machine)")
    for bg_name in ("sky", "sheet"):
        for framing in ("ring", "crown"):
            for style in ("sparse", "dense", "all"):
                part = [r for r in rows if r["bg"] == bg_name and r["case"].startswith(framing)
                        and (style == "all" or f"/{style}/" in r["case"])]
                speed = statistics.median(r["t_cf"] / r["t"] for r in part)
                speed_cpu = statistics.median(r["c_cf"] / r["c"] for r in part)
                speed_fg = statistics.median((r["t_cf"] + r["t_fg"]) / r["t"] for r in part)
                worst = max(r["mae"] for r in part)
                print(f"{bg_name:5s} {framing:5s} {style:6s}: MAE max unmix {worst:.4f} CF "
                      f"{max(r['mae_cf'] for r in part):.4f} | median s unmix "
                      f"{statistics.median(r['t'] for r in part):.3f} CF "
                      f"{statistics.median(r['t_cf'] for r in part):.2f} | speed-up wall "
                      f"{speed:.1f}x, CPU {speed_cpu:.1f}x, alpha+C_f vs CF+fg_ml {speed_fg:.1f}x")
                if bg_name == "sky" and style == "all":
                    ok &= worst <= 0.03 and speed >= 10
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
