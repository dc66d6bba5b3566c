"""Fixtures of the browser tests: headless Chromium driven by ``drive.js`` (playwright-core),
small bundles, the viewer server.

``scripts/test.sh`` installs Debian's chromium and this folder's npm packages when they are
missing; where either is still missing, every browser test skips and says why.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import threading
from pathlib import Path
from typing import Optional

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
NODE_MODULES = HERE / "node_modules"


def browser_missing() -> Optional[str]:
    """Why the browser tests cannot run here, or None."""
    if shutil.which("node") is None:
        return "node is not installed"
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        return f"{CHROMIUM} not found (apt-get install chromium; scripts/test.sh does it)"
    for pkg in ("playwright-core", "gltf-validator", "three"):
        if not (NODE_MODULES / pkg / "package.json").is_file():
            return f"npm package {pkg} missing in {NODE_MODULES} (cd tests/browser && npm install)"
    return None


def drive(spec: dict, timeout: float = 300) -> dict:
    """Run drive.js with a spec; returns its JSON result (RuntimeError with its output if it fails)."""
    env = dict(os.environ, NODE_PATH=str(NODE_MODULES), CHROMIUM=CHROMIUM)
    p = subprocess.run(["node", str(HERE / "drive.js"), json.dumps(spec)], cwd=HERE, env=env,
                       capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"drive.js failed ({p.returncode}):\n{p.stderr[-4000:]}\n{p.stdout[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="session")
def browser():
    """``drive``, for tests: skips where the browser is missing, fails the test if drive.js fails."""
    why = browser_missing()
    if why:
        pytest.skip(f"browser tests need headless Chromium and node packages: {why}")

    def run(spec: dict, timeout: float = 300) -> dict:
        try:
            return drive(spec, timeout)
        except RuntimeError as exc:
            pytest.fail(str(exc))

    return run


def node(script: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, NODE_PATH=str(NODE_MODULES))
    return subprocess.run(["node", str(script), *args], cwd=HERE, env=env, capture_output=True,
                          text=True, timeout=timeout)


# --------------------------------------------------------------------------- bundles
@pytest.fixture(scope="session")
def small_bundle(tmp_path_factory) -> Path:
    """A synthetic tree through the whole pipeline: 12 views at 128 px, level 3 (about 1200 cells)."""
    from treecore.cli import run_pipeline
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    base = tmp_path_factory.mktemp("viewer")
    photos = write_photoset(base / "photos", n_train=12, n_test=0, width=128, height=128, samples=1)
    params = parse_params({"reconstruct": {"grid": {"level": 3}}}, PipelineParams)
    run_pipeline(photos, base / "bundle", params, quiet=True)
    return base / "bundle"


def make_big_bundle(folder: Path, n_cells: int = 50_000, n_views: int = 24, size: int = 8,
                    seed: int = 0) -> Path:
    """A bundle of ``n_cells`` cells at level 5 (a canopy shell and a trunk) with random textures,
    for frame times only: every (view, cell) pair has a texture, atlases share a few thousand slots."""
    from treecore.bundle import base_manifest, write_cells
    from treecore.camera import look_at
    from treecore.grid import Grid
    from treecore.packing.api import Packed, write_packed
    from treecore.jsonio import write_json

    rng = np.random.default_rng(seed)
    level = 5
    n = 3 ** level
    cells: set = set()
    centre = np.array([n / 2, n / 2, n * 0.6])
    while len(cells) < n_cells:
        d = rng.normal(size=(n_cells, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = n * (0.30 + 0.08 * rng.random(n_cells))[:, None]
        pts = np.floor(centre + d * r * np.array([1.0, 1.0, 0.8])).astype(int)
        pts = pts[(pts >= 0).all(1) & (pts < n).all(1)]
        for p in map(tuple, pts):
            cells.add(p)
            if len(cells) >= n_cells:
                break
    coords = np.array(sorted(cells), np.int32)
    grid = Grid(np.array([-1.0, -1.0, -1.0]), 2.0, level, coords,
                rng.uniform(0.2, 0.9, len(coords)).astype(np.float32))
    cams = []
    for k in range(n_views):
        az, el = 2 * math.pi * k / n_views, math.radians(15 if k % 4 else 45)
        eye = 3.6 * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cams.append(look_at(f"r_{k}", eye, [0, 0, 0], [0, 0, 1], width=512, height=512,
                            fov_x_rad=math.radians(40)))
    n_slots = 4096
    yy, xx = np.mgrid[0:size, 0:size]
    blob = ((xx - size / 2 + 0.5) ** 2 + (yy - size / 2 + 0.5) ** 2) <= (size / 2) ** 2
    alpha = (rng.uniform(0.3, 1.0, (n_slots, size, size)) * blob * (rng.random((n_slots, size, size)) < 0.8)
             * 255).astype(np.uint8)
    rgb = (rng.uniform(0.1, 0.6, (n_slots, size, size, 3)) * [0.6, 1.0, 0.4] * 255).astype(np.uint8)
    m = len(coords)
    slot = rng.integers(0, n_slots, (n_views, m)).astype(np.int32)
    packed = Packed(rgb=rgb, alpha=alpha, rgb_slot=slot, alpha_slot=slot,
                    valid=np.ones((n_views, m), bool))
    folder.mkdir(parents=True, exist_ok=True)
    write_cells(folder, grid, np.full((m, 3), 0.3, np.float32))
    manifest = base_manifest(grid, cams)
    manifest["textures"] = {**write_packed(packed, folder / "textures"), "folder": "textures"}
    write_json(folder / "manifest.json", manifest)
    return folder


class Served:
    def __init__(self, server):
        self.server = server
        self.url = server.url
        self.thread = threading.Thread(target=server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="session")
def viewer_url(small_bundle):
    """The local viewer server (``treecore.viewer``) on the small bundle."""
    from treecore.viewer import make_server

    s = Served(make_server(small_bundle, port=0))
    yield s.url
    s.close()


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8-range float arrays."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)
