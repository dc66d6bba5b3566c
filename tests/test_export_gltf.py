"""The GLB export (treecore.export_gltf): a plain glTF 2.0 file whose every quad shows its own
cell's texture, read back through the file's own bytes (the browser tests load it in three.js)."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from treecore.bundle import load_bundle
from treecore.export_gltf import _bleed, export_glb, gltf_from_scene
from treecore.imageio import read_image
from treecore.packing import unpack
from treecore.render.billboards import bundle_packed


@pytest.fixture(scope="module")
def bundle(tiny_bundle_dir):
    return load_bundle(tiny_bundle_dir)


def read_glb(path) -> tuple[dict, bytes]:
    """(glTF JSON, binary chunk) of a .glb, its header checked."""
    data = path.read_bytes()
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    n_json, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A and n_json % 4 == 0
    gltf = json.loads(data[20:20 + n_json])
    n_bin, kind = struct.unpack_from("<II", data, 20 + n_json)
    assert kind == 0x004E4942
    binary = data[28 + n_json:28 + n_json + n_bin]
    assert len(binary) == gltf["buffers"][0]["byteLength"]
    return gltf, binary


def _view_bytes(gltf, binary, index) -> bytes:
    view = gltf["bufferViews"][index]
    return binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]


def _accessor(gltf, binary, index) -> np.ndarray:
    acc = gltf["accessors"][index]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}[acc["componentType"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc["type"]]
    a = np.frombuffer(_view_bytes(gltf, binary, acc["bufferView"]), dtype).reshape(acc["count"], n)
    return a[:, 0] if n == 1 else a


@pytest.fixture(scope="module")
def glb(bundle, tmp_path_factory):
    path = tmp_path_factory.mktemp("glb") / "tree.glb"
    info = export_glb(bundle.path, path)
    assert info["bytes"] == path.stat().st_size
    return read_glb(path), tmp_path_factory.mktemp("pages")


def test_the_glb_is_plain_gltf_with_one_quad_per_cell(glb, bundle):
    (gltf, binary), _ = glb
    m = len(bundle.grid)
    assert "extensionsRequired" not in gltf               # any engine loads it as it is
    assert gltf["extensionsUsed"] == ["KHR_materials_unlit"]
    quads = 0
    for node in gltf["nodes"]:
        (prim,) = gltf["meshes"][node["mesh"]]["primitives"]
        n_vert = gltf["accessors"][prim["attributes"]["POSITION"]]["count"]
        indices = _accessor(gltf, binary, prim["indices"])
        assert n_vert % 4 == 0 and len(indices) == 6 * (n_vert // 4) and indices.max() == n_vert - 1
        assert gltf["materials"][prim["material"]]["alphaMode"] == "BLEND"
        quads += n_vert // 4
    assert quads == m
    ex = gltf["extras"]["treecore"]
    assert ex["format"] == "treecore-gltf-extras" and ex["version"] == 2 and ex["cell_count"] == m
    order = np.frombuffer(_view_bytes(gltf, binary, ex["cell_order"]), "<i4")
    assert np.array_equal(np.sort(order), np.arange(m))
    vd = ex["view_dependent"]
    assert vd["table_shape"] == [len(bundle.cameras), m]
    assert len(_view_bytes(gltf, binary, vd["alpha_slot"])) == 4 * len(bundle.cameras) * m


def test_every_quad_sits_on_its_cell_faces_the_front_and_goes_back_to_front(glb, bundle):
    (gltf, binary), _ = glb
    ex = gltf["extras"]["treecore"]
    order = np.frombuffer(_view_bytes(gltf, binary, ex["cell_order"]), "<i4")
    to_gltf = gltf_from_scene(bundle.manifest["up"])
    np.testing.assert_allclose(np.asarray(ex["gltf_from_bundle"]), to_gltf, atol=1e-12)
    pos = np.concatenate([_accessor(gltf, binary, gltf["meshes"][n["mesh"]]["primitives"][0]
                                    ["attributes"]["POSITION"]) for n in gltf["nodes"]]).reshape(-1, 4, 3)
    centres = bundle.grid.centres()[order] @ to_gltf.T
    np.testing.assert_allclose(pos.mean(axis=1), centres, atol=1e-4 * bundle.grid.cell_size)
    front = np.asarray(ex["front_direction_gltf"])
    edge = bundle.grid.cell_size                                     # the billboard edge rule:
    if ex["billboard"] == "area":                                    # the cell's area seen from the front
        edge *= np.sqrt(np.abs(to_gltf.T @ front).sum())
    edge_r, edge_u = pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]
    np.testing.assert_allclose(np.linalg.norm(edge_r, axis=1), edge, rtol=1e-4)
    np.testing.assert_allclose(edge_u, np.broadcast_to([0, edge, 0], edge_u.shape),
                               atol=1e-4 * edge)                     # upright: glTF +Y
    np.testing.assert_allclose(edge_r @ front, 0, atol=1e-4 * bundle.grid.cell_size)
    depth = centres @ front
    assert np.all(np.diff(depth) >= -1e-6 * bundle.grid.cell_size)   # farthest from the front first


def test_every_quad_shows_its_own_cells_texture(glb, bundle):
    """The atlas texels under each quad's texture coordinates, decoded from the GLB's own PNG
    (OpenImageIO), are the texels of the cell's texture in its default view (``unpack``):
    alpha exactly, colour exactly where alpha > 0; the front view wherever it has texels."""
    (gltf, binary), tmp = glb
    ex = gltf["extras"]["treecore"]
    packed = bundle_packed(bundle)
    order = np.frombuffer(_view_bytes(gltf, binary, ex["cell_order"]), "<i4")
    default_view = np.frombuffer(_view_bytes(gltf, binary, ex["default_view"]), "<i4")
    cells = np.arange(len(order))
    has = packed.alpha_slot >= 0
    assert np.array_equal(default_view >= 0, has.any(axis=0))
    assert np.all(has[default_view[default_view >= 0], cells[default_view >= 0]])
    assert np.all(default_view[has[ex["front_view"]]] == ex["front_view"])
    expected = unpack(packed).rgba[np.maximum(default_view, 0), cells]
    expected[default_view < 0] = 0
    size, first = packed.size, 0
    shown = np.zeros_like(expected)
    for p, node in enumerate(gltf["nodes"]):
        prim = gltf["meshes"][node["mesh"]]["primitives"][0]
        tex = gltf["textures"][gltf["materials"][prim["material"]]["pbrMetallicRoughness"]
                               ["baseColorTexture"]["index"]]
        png = tmp / f"page{p}.png"
        png.write_bytes(_view_bytes(gltf, binary, gltf["images"][tex["source"]]["bufferView"]))
        page = read_image(png, uint8=True)
        h_px, w_px = page.shape[:2]
        uv = _accessor(gltf, binary, prim["attributes"]["TEXCOORD_0"]).reshape(-1, 4, 2)
        x0 = np.rint(uv[:, 0, 0] * w_px).astype(int)         # corner 0: the tile's left ...
        y0 = np.rint(uv[:, 2, 1] * h_px).astype(int)         # ... and corner 2 its top edge
        np.testing.assert_allclose((uv[:, 1, 0] - uv[:, 0, 0]) * w_px, size, atol=1e-3)
        np.testing.assert_allclose((uv[:, 0, 1] - uv[:, 2, 1]) * h_px, size, atol=1e-3)
        for i in range(len(uv)):
            shown[order[first + i]] = page[y0[i]:y0[i] + size, x0[i]:x0[i] + size]
        first += len(uv)
    assert first == len(order)
    assert np.array_equal(shown[..., 3], expected[..., 3])
    seen = expected[..., 3] > 0
    assert seen.any() and np.array_equal(shown[..., :3][seen], expected[..., :3][seen])
    assert len(np.unique(shown.reshape(len(shown), -1), axis=0)) > 0.5 * len(shown)   # not one tile


def test_bleed_gives_transparent_texels_their_tiles_mean_colour():
    tex = np.zeros((2, 2, 2, 4), np.uint8)
    tex[0, 0, 0] = [200, 0, 0, 255]
    tex[0, 1, 1] = [0, 0, 100, 85]                            # weights 3 : 1
    out = _bleed(tex)
    assert np.array_equal(out[0, 0, 1], [150, 0, 25, 0]) and np.array_equal(out[0, 1, 0], [150, 0, 25, 0])
    assert np.array_equal(out[0, 0, 0], tex[0, 0, 0]) and np.array_equal(out[0, 1, 1], tex[0, 1, 1])
    assert np.array_equal(out[1], tex[1])                      # no alpha: stays black
    assert np.array_equal(out[..., 3], tex[..., 3])
