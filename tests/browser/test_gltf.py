"""The GLB export: Khronos glTF validator (0 errors) and three.js GLTFLoader in headless Chromium."""
from __future__ import annotations

import functools
import http.server
import json
import struct
import subprocess
import sys
import threading

import pytest

from treecore.bundle import load_bundle

from .conftest import HERE, ROOT, node

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def glb(small_bundle, tmp_path_factory):
    out = tmp_path_factory.mktemp("glb") / "tree.glb"
    r = subprocess.run([sys.executable, "-m", "treecore.cli", "export", str(small_bundle), "--glb", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "billboards" in r.stdout
    return out


def _chunks(data: bytes) -> tuple[dict, bytes]:
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    n_json, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A and n_json % 4 == 0
    gltf = json.loads(data[20:20 + n_json])
    n_bin, kind = struct.unpack_from("<II", data, 20 + n_json)
    assert kind == 0x004E4942
    return gltf, data[28 + n_json:28 + n_json + n_bin]


def test_glb_layout(glb, small_bundle):
    gltf, binary = _chunks(glb.read_bytes())
    bundle = load_bundle(small_bundle)
    m = len(bundle.grid)
    assert gltf["extensionsRequired"] == ["EXT_mesh_gpu_instancing"]
    inst = gltf["nodes"][0]["extensions"]["EXT_mesh_gpu_instancing"]["attributes"]
    assert set(inst) == {"TRANSLATION", "SCALE", "_TEXCOORD_OFFSET"}
    assert sum(gltf["accessors"][n["extensions"]["EXT_mesh_gpu_instancing"]["attributes"]["TRANSLATION"]]
               ["count"] for n in gltf["nodes"]) == m
    ex = gltf["extras"]["treecore"]
    assert ex["format"] == "treecore-gltf-extras" and ex["cell_count"] == m
    vd = ex["view_dependent"]
    assert vd["table_shape"] == [len(bundle.cameras), m]
    view = gltf["bufferViews"][vd["alpha_slot"]]
    assert view["byteLength"] == 4 * len(bundle.cameras) * m
    assert len(binary) == gltf["buffers"][0]["byteLength"]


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


def test_glb_loads_in_three(browser, glb, tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "node_modules").symlink_to(HERE / "node_modules", target_is_directory=True)
    (site / "three_page.html").symlink_to(HERE / "three_page.html")
    (site / "tree.glb").symlink_to(glb)
    handler = functools.partial(_Quiet, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/three_page.html?glb=tree.glb&size=256"
        result = browser({"url": url, "task": "three", "out": str(tmp_path / "three.png"),
                          "width": 300, "height": 300})["three"]
    finally:
        server.shutdown()
        server.server_close()
    print(f"three.js GLTFLoader: {json.dumps(result)}")
    assert "error" not in result, result
    assert result["instanced_meshes"] >= 1 and result["instances"] == result["cell_count"]
    assert result["has_offsets"] and result["has_map"] and result["material"] == "MeshBasicMaterial"
    assert result["covered_fraction"] > 0.02   # the tree is on screen


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass
