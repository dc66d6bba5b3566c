"""``treecore view`` and ``treecore export`` from the command line (no browser needed)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    from treecore.cli import run_pipeline
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    base = tmp_path_factory.mktemp("cli-view")
    photos = write_photoset(base / "photos", n_train=6, n_test=0, width=64, height=64, samples=1)
    run_pipeline(photos, base / "bundle", parse_params({"reconstruct": {"grid": {"level": 2}}},
                                                       PipelineParams), quiet=True)
    return base / "bundle"


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "treecore.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, **kw)


def _check_volume(entry: dict, blob: bytes, folder: Path) -> None:
    """The viewer's volume blob holds the bundle's volume model, read by the viewer's rules:
    hull sub-cell bit b is bit b & 31 of uint32 word b >> 5, as treecore.hull's uint64 words say."""
    from treecore.bundle import load_bundle
    from treecore.hull import SUB, hull_fraction

    b = load_bundle(folder)
    m, off = entry["cells"], entry["offsets"]
    assert len(blob) == entry["bytes"] and m == len(b.grid) and entry["cells_per_axis"] == 3 ** b.grid.level
    coords = np.frombuffer(blob, "<i4", 4 * m, off["coords"]).reshape(m, 4)
    cell = np.frombuffer(blob, "<f4", 8 * m, off["cell"]).reshape(m, 8)
    words = np.frombuffer(blob, "<u4", 16 * m, off["hull"]).reshape(m, 16)
    density = np.frombuffer(blob, "<f4", 64 * m, off["density"]).reshape(m, 64)
    assert (coords[:, :3] == b.grid.coords).all() and (cell[:, 0] == b.grid.t).all()
    assert np.allclose(cell[:, 1], hull_fraction(b.hull)) and (cell[:, 2:5] == b.colour).all()
    assert (density == b.subcell).all()
    bit = np.arange(SUB ** 3)
    viewer_bits = (words[:, bit >> 5] >> (bit & 31).astype(np.uint32)) & 1
    hull_bits = (b.hull[:, bit >> 6] >> (bit & 63).astype(np.uint64)) & np.uint64(1)
    assert viewer_bits.any() and (viewer_bits == hull_bits).all()


def test_viewer_data_without_the_density_fit_has_no_volume(bundle, tmp_path):
    """A bundle without the sub-cell density fit: no volume for the guide, as on the CPU."""
    import shutil

    from treecore.viewer import viewer_data

    folder = tmp_path / "no_fit"
    shutil.copytree(bundle, folder)
    with np.load(folder / "cells.npz") as z:
        kept = {k: z[k] for k in z.files if k != "subcell"}
    np.savez(folder / "cells.npz", **kept)
    data = viewer_data(folder, lod=False)
    try:
        assert data.header["volume"] is None and "volume.bin" not in data.blobs
    finally:
        data.close()
    assert viewer_data(bundle, lod=False).header["volume"]["cells"] > 0


def test_view_serves_the_bundle(bundle):
    p = subprocess.Popen([sys.executable, "-m", "treecore.cli", "view", str(bundle), "--port", "0"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        line = p.stdout.readline()
        assert "http://127.0.0.1:" in line, line
        url = next(w for w in line.split() if w.startswith("http://"))
        with httpx.Client(base_url=url, timeout=60) as c:
            page = c.get("/")
            assert page.status_code == 200 and "/static/viewer.js" in page.text
            assert 'data-data="/data/"' in page.text
            assert c.get("/static/viewer.js").headers["content-type"].startswith("text/javascript")
            header = c.get("/data/header.json").json()
            assert header["format"] == "treecore-viewer" and header["n_views"] == 6
            lv = header["levels"][0]
            table = c.get("/data/" + lv["table"])
            assert len(table.content) == lv["bytes"]
            coords = np.frombuffer(table.content, "<i4", 3 * lv["cells"], lv["offsets"]["coords"])
            assert coords.min() >= 0 and coords.max() < 3 ** lv["level"]
            page0 = lv["atlas"]["alpha"]["pages"][0]["url"]
            assert c.get("/data/" + page0).content[:8] == b"\x89PNG\r\n\x1a\n"
            assert c.get("/bundle.glb").content[:4] == b"glTF"
            _check_volume(header["volume"], c.get("/data/" + header["volume"]["file"]).content, bundle)
            missing = c.get("/data/../manifest.json")
            assert missing.status_code == 404 and "error" in missing.json()
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)
        p.stdout.close()
        p.stderr.close()


def test_view_and_export_errors(tmp_path, bundle):
    r = _cli("view", str(tmp_path / "nothing"))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0
    assert "treecore view: error:" in r.stderr and "not a bundle" in r.stderr
    r = _cli("export", str(tmp_path / "nothing"), "--glb", str(tmp_path / "x.glb"))
    assert r.returncode == 2 and "treecore export: error:" in r.stderr
    out = tmp_path / "tree.glb"
    r = _cli("export", str(bundle), "--glb", str(out))
    assert r.returncode == 0 and out.read_bytes()[:4] == b"glTF", r.stderr
    n_json = int.from_bytes(out.read_bytes()[12:16], "little")
    gltf = json.loads(out.read_bytes()[20:20 + n_json])
    assert gltf["asset"]["version"] == "2.0"
