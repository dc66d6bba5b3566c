"""How time and memory grow with views, image size and grid level.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_scaling.py [--out out/scaling]

Synthetic sparse tree; one factor at a time around 24 views, 512 px, level 4. For every
point: reconstruction time, its tracing share, ray-cell crossings, texture time, peak traced
memory. Writes scaling.csv and scaling.png and prints fitted growth exponents
(time ~ x^k, least squares in log-log).
"""
from __future__ import annotations

import argparse
import csv
import time
import tracemalloc
from pathlib import Path

import numpy as np

from common import load_set, synthetic_set

from treecore.billboard import generate_textures, texture_options
from treecore.opacity import reconstruct
from treecore.params import GridParams, ReconstructParams, TextureParams


def point(views, size, level):
    path = synthetic_set(size=size, n_train=views, n_test=1)
    cams, alphas, colours, _ = load_set(path, "train")
    params = ReconstructParams(grid=GridParams(level=level))
    tracemalloc.start()
    t0 = time.perf_counter()
    rec = reconstruct(cams, alphas, colours, params)
    t_rec = time.perf_counter() - t0
    t0 = time.perf_counter()
    generate_textures(rec.grid, cams, colours, alphas, TextureParams(), **texture_options(TextureParams()))
    t_tex = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    trace = sum(v for k, v in rec.timings.items() if k.startswith("trace"))
    return {"views": views, "size": size, "level": level, "cells": len(rec.grid),
            "crossings": rec.skips.get("crossings", 0), "seconds_reconstruct": t_rec,
            "seconds_trace": trace, "seconds_textures": t_tex, "peak_mb": peak,
            "working_px": int(np.prod(rec.working_sizes[0])) * views}


def slope(xs, ys):
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/scaling")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    point(6, 256, 2)  # warm the JIT
    sweeps = {"views": [(v, 512, 4) for v in (6, 12, 24, 48)],
              "size": [(24, s, 4) for s in (256, 512, 1024, 2048)],
              "level": [(24, 512, l) for l in (2, 3, 4, 5)]}
    rows = []
    for name, pts in sweeps.items():
        for v, s, l in pts:
            r = point(v, s, l)
            r["sweep"] = name
            rows.append(r)
            print(f"{name:6s} views {v:3d} size {s:5d} level {l}: recon {r['seconds_reconstruct']:6.2f} s "
                  f"(trace {r['seconds_trace']:.2f}), textures {r['seconds_textures']:6.2f} s, "
                  f"{r['cells']:7d} cells, {r['crossings']:9d} crossings, peak {r['peak_mb']:6.0f} MB",
                  flush=True)
    with open(out / "scaling.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    for name, key in (("views", "views"), ("size", "size")):
        sub = [r for r in rows if r["sweep"] == name]
        xs = [r[key] for r in sub]
        print(f"growth with {name}: reconstruction ~ {name}^{slope(xs, [r['seconds_reconstruct'] for r in sub]):.2f}, "
              f"textures ~ {name}^{slope(xs, [r['seconds_textures'] for r in sub]):.2f}, "
              f"memory ~ {name}^{slope(xs, [r['peak_mb'] for r in sub]):.2f}")
    sub = [r for r in rows if r["sweep"] == "level"]
    print("growth with level: reconstruction ~ cells^%.2f, textures ~ cells^%.2f" % (
        slope([r["cells"] for r in sub], [r["seconds_reconstruct"] for r in sub]),
        slope([r["cells"] for r in sub], [r["seconds_textures"] for r in sub])))
    allr = [r for r in rows if r["crossings"]]
    print("reconstruction time against crossings (all points): ~ crossings^%.2f" % slope(
        [r["crossings"] for r in allr], [r["seconds_reconstruct"] for r in allr]))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    for ax, (name, key) in zip(axes, (("views", "views"), ("size", "size"), ("level", "cells"))):
        sub = [r for r in rows if r["sweep"] == name]
        xs = [r[key] for r in sub]
        for col, label in (("seconds_reconstruct", "reconstruct s"), ("seconds_textures", "textures s"),
                           ("peak_mb", "peak MB / 100")):
            ys = [r[col] / (100 if col == "peak_mb" else 1) for r in sub]
            ax.loglog(xs, ys, marker="o", label=label)
        ax.set_xlabel({"views": "views", "size": "image side, px", "level": "cells (levels 2-5)"}[name])
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.savefig(out / "scaling.png", dpi=100)
    print(f"wrote {out / 'scaling.csv'} and {out / 'scaling.png'}")


if __name__ == "__main__":
    main()
