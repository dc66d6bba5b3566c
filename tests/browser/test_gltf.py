"""The GLB export: Khronos glTF validator (0 errors) and three.js GLTFLoader in headless Chromium."""
from __future__ import annotations

import functools
import http.server
import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from treecore.bundle import load_bundle
from treecore.imageio import read_image
from treecore.render.billboards import render_bundle_billboards

from .conftest import HERE, ROOT, node

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def glb(small_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("glb") / "tree.glb"
    # scaled to metres: the page places the input cameras through the root node's transform
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "export", str(small_bundle), "--glb", str(out),
                        "--height", "7"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "billboard quads on 4 faces" in r.stdout and "on the origin, 7.00 m tall" in r.stdout
    return out


def test_glb_passes_khronos_validator(glb):
    if not (HERE / "node_modules" / "gltf-validator" / "package.json").is_file():
        pytest.skip("the Khronos glTF validator is a node package of tests/browser: "
                    "cd tests/browser && npm ci (scripts/test.sh does it)")
    r = node(HERE / "validate.js", str(glb))
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    issues = report["issues"]
    print(f"gltf-validator: {issues['numErrors']} errors, {issues['numWarnings']} warnings, "
          f"{issues['numInfos']} infos ({sorted({m['code'] for m in issues['messages']})})")
    assert issues["numErrors"] == 0, json.dumps(issues["messages"], indent=1)[:4000]
    assert issues["numWarnings"] == 0, json.dumps(issues["messages"], indent=1)[:4000]


def _three_render(browser, glb, site, view: int, shot) -> dict:
    """three.js's stock GLTFLoader (no shader patch: as an engine loads it) renders ``glb``
    through input view ``view``'s camera over grey into ``shot``; its report."""
    handler = functools.partial(_Quiet, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/three_page.html?glb=tree.glb&view={view}"
        return browser({"url": url, "task": "three", "out": str(shot)})["three"]
    finally:
        server.shutdown()
        server.server_close()


def test_glb_loads_in_three_and_looks_like_the_bundle_from_front_side_and_back(browser, glb, small_bundle,
                                                                               tmp_path):
    """Through the input view's camera nearest the front, the side and the back face's normal,
    three.js's render of the GLB against treecore's compositor from that camera, both over
    grey. Measured on this tree: front 27.0 dB, IoU 0.80; side 26.6 dB, 0.81; back 27.3 dB,
    0.80. One double-sided plane facing the front (an earlier layout) gave the side 19.6 dB,
    0.48 (slivers) and the back 20.9 dB (the front mirrored); every quad showing tile 0,
    18.9 dB, 0.55 at the front."""
    from tests.test_export_gltf import read_glb, view_directions

    site = tmp_path / "site"
    site.mkdir()
    (site / "node_modules").symlink_to(HERE / "node_modules", target_is_directory=True)
    (site / "three_page.html").symlink_to(HERE / "three_page.html")
    (site / "tree.glb").symlink_to(glb)
    ex = read_glb(glb)[0]["extras"]["treecore"]
    assert ex["planes"] == 2 and len(ex["faces"]) == 4              # the default: front, back and sides
    dirs = view_directions(ex)

    def nearest(face: int) -> int:
        return int(np.argmax(dirs @ np.asarray(ex["faces"][face]["normal_gltf"])))

    assert nearest(0) == ex["front_view"]
    bundle = load_bundle(small_bundle)
    grey = np.full(3, 128 / 255)
    for name, view in (("front", nearest(0)), ("back", nearest(1)), ("side", nearest(2))):
        shot = tmp_path / f"{name}.png"
        result = _three_render(browser, glb, site, view, shot)
        assert "error" not in result, result
        assert result["meshes"] >= 4 and not result["instanced"] and result["quads"] == ex["quad_count"]
        assert result["has_map"] and result["material"] == "MeshBasicMaterial" and result["view"] == view
        want = render_bundle_billboards(bundle, bundle.cameras[view])     # straight RGBA
        want = want[..., :3] * want[..., 3:] + (1 - want[..., 3:]) * grey
        got = read_image(shot)[..., :3]
        assert got.shape == want.shape
        covered_got, covered_want = (np.abs(x - grey).sum(axis=2) > 12 / 255 for x in (got, want))
        iou = (covered_got & covered_want).sum() / (covered_got | covered_want).sum()
        psnr = -10 * np.log10(np.mean((got - want) ** 2))
        print(f"three.js GLTFLoader, {name} view {view}: {json.dumps(result)}; against the compositor: "
              f"coverage IoU {iou:.3f}, RGB PSNR {psnr:.2f} dB")
        assert covered_got.mean() > 0.02                            # the tree is on screen
        assert iou > 0.7 and psnr > 24, name


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def test_a_coarser_level_of_detail_stands_where_the_finest_does_in_three(browser, glb, small_bundle, tmp_path):
    """The GLB of the first coarser level (``--lod 1``) loads in three.js and, through the
    front view (placed in each file's root frame, which is the same for every level:
    tests/test_export_gltf.py), shows the finest level's tree: its outline overlaps and its
    centre stays put, so an engine's LOD group can swap them. Measured on this tree (1,617
    cells, 150 at level 1, 128 px): the outlines' IoU 0.725, their centres 0.83 px apart,
    RGB PSNR between the two renders 24.38 dB."""
    from tests.test_export_gltf import read_glb

    coarse = tmp_path / "lod1.glb"
    r = subprocess.run([sys.executable, "-m", "treecore", "export", str(small_bundle), "--glb", str(coarse),
                        "--height", "7", "--lod", "1"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "level of detail 1 (grid level 2)" in r.stdout and "on the origin, 7.00 m tall" in r.stdout
    grey = np.full(3, 128 / 255)
    shots = []
    for name, path in (("finest", glb), ("lod1", coarse)):
        site = tmp_path / name
        site.mkdir()
        (site / "node_modules").symlink_to(HERE / "node_modules", target_is_directory=True)
        (site / "three_page.html").symlink_to(HERE / "three_page.html")
        (site / "tree.glb").symlink_to(path)
        ex = read_glb(path)[0]["extras"]["treecore"]
        result = _three_render(browser, path, site, ex["front_view"], site / "shot.png")
        assert "error" not in result, result
        assert result["quads"] == ex["quad_count"]
        shots.append((ex, read_image(site / "shot.png")[..., :3]))
    (fine_ex, fine), (coarse_ex, lod1) = shots
    assert coarse_ex["cell_count"] < fine_ex["cell_count"] / 3 and coarse_ex["lod"]["index"] == 1
    covered = [np.abs(x - grey).sum(axis=2) > 12 / 255 for x in (fine, lod1)]
    iou = (covered[0] & covered[1]).sum() / (covered[0] | covered[1]).sum()
    centres = [np.argwhere(c).mean(axis=0) for c in covered]
    shift = float(np.linalg.norm(centres[0] - centres[1]))
    psnr = -10 * np.log10(np.mean((fine - lod1) ** 2))
    print(f"three.js, front view: level of detail 1 ({coarse_ex['cell_count']} cells) against the finest "
          f"({fine_ex['cell_count']}): coverage IoU {iou:.3f}, centres {shift:.2f} px apart, RGB PSNR {psnr:.2f} dB")
    assert iou > 0.6 and shift < 0.02 * fine.shape[1]
