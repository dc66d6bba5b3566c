"""The WebGL viewer at issue 3's held-out views, guided by the volume and alone, beside the CPU.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_viewer.py [--frames 10] [--json OUT]

The bars' tree (sparse seed 0, 24 views at 512 px, 6 held out, level 4, M = 8) goes through
``treecore run``; the viewer (``treecore.viewer``, headless Chromium with SwiftShader, driven by
``tests/browser/drive.js``: ``scripts/test.sh`` installs both) renders each held-out camera with
the volume guide (its default) and without (``guide=0``), over white. Printed per view and as
means: the RGB PSNR over white against the photo, of the viewer's screenshots and of the CPU
compositor's renders (``treecore.render``; 8-bit like the screenshots), and the viewer's
agreement with the CPU (PSNR of the two 8-bit images); then the viewer's frame time at 512 px
orbiting in 3 degree steps, guided and alone alternating (medians over the frames of each
run, then the median of the runs). Software GL: a GPU draws these frames far faster.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
from pathlib import Path
from urllib.parse import urlencode

import numpy as np

from common import synthetic_set

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from tests.browser.conftest import browser_missing, drive, psnr  # noqa: E402

from treecore.bundle import load_bundle  # noqa: E402
from treecore.cli import run_pipeline  # noqa: E402
from treecore.imageio import read_image  # noqa: E402
from treecore.metrics import over_white  # noqa: E402
from treecore.params import PipelineParams, parse_params  # noqa: E402
from treecore.photoset import load_transforms, read_rgba  # noqa: E402
from treecore.render.billboards import render_bundle_billboards  # noqa: E402
from treecore.render.guide import GUIDE, guide_bundle_render  # noqa: E402
from treecore.viewer import make_server  # noqa: E402


def eight_bit(rgb: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] as the 8-bit values a screenshot holds (0..255, float64), for ``psnr``."""
    return np.rint(np.clip(rgb, 0.0, 1.0) * 255.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10, help="frames a frame-time run (default 10)")
    ap.add_argument("--runs", type=int, default=3, help="frame-time runs of each mode (default 3)")
    ap.add_argument("--json", type=Path, help="write the figures here as JSON")
    args = ap.parse_args()
    why = browser_missing()
    if why:
        raise SystemExit(f"bench_viewer needs headless Chromium: {why}")
    photos = synthetic_set()
    work = Path(tempfile.mkdtemp(prefix="treecore-bench-viewer-"))
    run_pipeline(photos, work / "bundle", parse_params({"reconstruct": {"grid": {"level": 4}}}, PipelineParams),
                 quiet=True)
    bundle = load_bundle(work / "bundle")
    server = make_server(work / "bundle", port=0, lod=False)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    rows = []
    try:
        for view in load_transforms(photos / "transforms_test.json").views:
            cam = view.camera
            rgb, alpha = read_rgba(view)
            truth = 255.0 * over_white(np.concatenate([rgb, alpha[:, :, None]], axis=2))
            alone = render_bundle_billboards(bundle, cam)
            cpu = {"guided": eight_bit(over_white(guide_bundle_render(bundle, cam, alone))),
                   "alone": eight_bit(over_white(alone))}
            row = {"view": cam.name}
            for mode, guide in (("guided", GUIDE), ("alone", 0.0)):
                shot = work / f"{cam.name}-{mode}.png"
                url = server.url + "?" + urlencode({"hud": 0, "camera": json.dumps(cam.to_json()), "w": cam.width,
                                                    "h": cam.height, "lod": 0, "guide": guide, "bg": "1,1,1"})
                result = drive({"url": url, "task": "viewer", "out": str(shot), "width": cam.width + 40,
                                "height": cam.height + 40}, timeout=1800)
                gl = eight_bit(read_image(shot)[:, :, :3])
                row[mode] = {"viewer_db": psnr(gl, truth), "cpu_db": psnr(cpu[mode], truth),
                             "viewer_vs_cpu_db": psnr(gl, cpu[mode]), "share": result["stats"]["guide"]}
            rows.append(row)
            print(f"{cam.name}: guided (share {row['guided']['share']:.2f}) viewer {row['guided']['viewer_db']:.2f} "
                  f"dB, CPU {row['guided']['cpu_db']:.2f} dB, agreement {row['guided']['viewer_vs_cpu_db']:.1f} dB; "
                  f"alone viewer {row['alone']['viewer_db']:.2f} dB, CPU {row['alone']['cpu_db']:.2f} dB, "
                  f"agreement {row['alone']['viewer_vs_cpu_db']:.1f} dB", flush=True)
        means = {mode: {k: float(np.mean([r[mode][k] for r in rows])) for k in ("viewer_db", "cpu_db",
                                                                                "viewer_vs_cpu_db")}
                 for mode in ("guided", "alone")}
        for mode, m in means.items():
            print(f"held-out mean, {mode}: viewer {m['viewer_db']:.2f} dB, CPU {m['cpu_db']:.2f} dB, "
                  f"viewer vs CPU {m['viewer_vs_cpu_db']:.1f} dB")
        frame_ms = {"guided": [], "alone": []}
        for _ in range(args.runs):
            for mode, guide in (("guided", GUIDE), ("alone", 0.0)):
                url = server.url + "?" + urlencode({"hud": 0, "az": 20, "el": 15, "w": 512, "h": 512, "lod": 0,
                                                    "guide": guide})
                r = drive({"url": url, "task": "viewer", "width": 560, "height": 560, "benchmark": args.frames,
                           "timeout_ms": 900000}, timeout=1800)
                frame_ms[mode].append(r["benchmark"]["median_ms"])
        renderer = r["benchmark"]["renderer"]
        for mode, v in frame_ms.items():
            print(f"frame time at 512 px, {mode}: median {statistics.median(v):.0f} ms (runs: "
                  f"{', '.join(f'{x:.0f}' for x in v)}; {renderer})")
        print(f"guided / alone: {statistics.median(frame_ms['guided']) / statistics.median(frame_ms['alone']):.2f}")
    finally:
        server.shutdown()
        server.server_close()
    if args.json:
        args.json.write_text(json.dumps({"views": rows, "means": means, "frame_ms": frame_ms}, indent=1))


if __name__ == "__main__":
    main()
