"""Calibration accuracy and time on instant-ngp's "fox" (67 real photos 1080x1920).

Runs :func:`treecore.calibration.calibrate_folder` on the photos alone, aligns the recovered
camera centres to the reference poses of ``fox/transforms.json`` by a similarity (Umeyama),
and prints: registered count, median / max rotation error (degrees), median camera-centre
error as a fraction of the scene size (the diagonal of the reference camera centres' box),
and the time per step. Targets: >= 60/67 registered, median rotation error <= 1 deg, median
centre error <= 2 % of the scene size, <= 120 s.

    OMP_NUM_THREADS=2 python benchmarks/bench_fox_sfm.py [--out DIR] [--max-image-size N]
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from treecore.calibration import calibrate_folder
from treecore.params import CalibrateParams
from treecore.photoset import load_transforms, stem

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "fox"


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |s R src_i + t - dst_i|^2 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, d, vt = np.linalg.svd(cov)
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1
    rot = u @ e @ vt
    var_s = (xs ** 2).sum() / len(src)
    scale = np.trace(np.diag(d) @ e) / var_s
    return scale, rot, mu_d - scale * rot @ mu_s


def compare(est: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict:
    """Pose errors of camera-to-world matrices ``est`` against ``ref`` after a similarity."""
    names = sorted(set(est) & set(ref))
    c_est = np.array([est[n][:3, 3] for n in names])
    c_ref = np.array([ref[n][:3, 3] for n in names])
    s, rot, t = umeyama(c_est, c_ref)
    centre_err = np.linalg.norm((s * c_est @ rot.T + t) - c_ref, axis=1)
    rot_err = []
    for n in names:
        r = ref[n][:3, :3].T @ rot @ est[n][:3, :3]
        rot_err.append(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
    size = float(np.linalg.norm(c_ref.max(0) - c_ref.min(0)))
    return {"compared": len(names), "scene_size": size,
            "rot_err_deg_median": float(np.median(rot_err)), "rot_err_deg_max": float(np.max(rot_err)),
            "centre_err_median": float(np.median(centre_err)),
            "centre_err_median_frac": float(np.median(centre_err) / size),
            "centre_err_max_frac": float(np.max(centre_err) / size)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temp dir)")
    ap.add_argument("--max-image-size", type=int, default=1000)
    ap.add_argument("--max-num-features", type=int, default=4096)
    ap.add_argument("--overlap", type=int, default=CalibrateParams().sequential_overlap)
    ap.add_argument("--camera-model", default="OPENCV")
    ap.add_argument("--fixed-principal-point", action="store_true",
                    help="keep cx, cy at the image centre (COLMAP's default)")
    args = ap.parse_args(argv)
    if not DATA.is_dir():
        print(f"fox data not found at {DATA}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    params = CalibrateParams(max_image_size=args.max_image_size,
                             max_num_features=args.max_num_features,
                             sequential_overlap=args.overlap, camera_model=args.camera_model,
                             refine_principal_point=False if args.fixed_principal_point else None)
    out = args.out or Path(tempfile.mkdtemp(prefix="fox_sfm_"))
    photos = DATA / "images"
    t = time.perf_counter()
    report = calibrate_folder(photos, out, params)
    wall = time.perf_counter() - t
    est = {v.camera.name: v.camera.world_from_cam
           for v in load_transforms(out / "transforms.json", image_root=photos).views}
    meta = json.loads((DATA / "transforms.json").read_text())
    ref = {stem(f["file_path"]): np.asarray(f["transform_matrix"], float) for f in meta["frames"]}
    errors = compare(est, ref)
    print(f"registered {report['registered']}/{report['total']}  pairs {report['pairs']} "
          f"({report['matching']})  mean reprojection {report['mean_reprojection_px']:.3f} px")
    print(f"rotation error  median {errors['rot_err_deg_median']:.3f} deg  "
          f"max {errors['rot_err_deg_max']:.3f} deg")
    print(f"centre error    median {100 * errors['centre_err_median_frac']:.3f} % "
          f"max {100 * errors['centre_err_max_frac']:.3f} % of scene size "
          f"{errors['scene_size']:.3f}")
    print(f"seconds {report['seconds']}  wall {wall:.1f} s  (load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    ok = (report["registered"] >= 60 and errors["rot_err_deg_median"] <= 1.0
          and errors["centre_err_median_frac"] <= 0.02 and wall <= 120)
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
