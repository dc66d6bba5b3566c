"""The GLB export (treecore.export_gltf): a plain glTF 2.0 file of one-sided quads on crossed
faces, each showing its own cell's texture, read back through the file's own bytes (the browser tests load it in
three.js)."""
from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from treecore.bundle import load_bundle
from treecore.errors import InputError
from treecore.export_gltf import FACE_OFFSET, _bleed, _foot, export_glb, gltf_from_scene
from treecore.imageio import read_image
from treecore.packing import unpack


@pytest.fixture(scope="module")
def bundle(tiny_bundle_dir):
    return load_bundle(tiny_bundle_dir)


def read_glb(source) -> tuple[dict, bytes]:
    """(glTF JSON, binary chunk) of a .glb file (a path) or its bytes, its header checked."""
    data = source if isinstance(source, bytes) else source.read_bytes()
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


def mesh_nodes(gltf: dict) -> list[dict]:
    """The mesh nodes of a GLB: the children, in order, of its one root node ``tree``."""
    (root,) = [gltf["nodes"][k] for k in gltf["scenes"][gltf["scene"]]["nodes"]]
    assert root["name"] == "tree" and "mesh" not in root
    return [gltf["nodes"][k] for k in root["children"]]


def view_directions(extras: dict) -> np.ndarray:
    """(n_views, 3) unit directions, glTF axes, from the tree centre to the input cameras of a
    GLB's ``extras.treecore``."""
    dirs = np.array([v["eye_gltf"] for v in extras["views"]], np.float64) - np.asarray(extras["tree_centre_gltf"])
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def _view_bytes(gltf, binary, index) -> bytes:
    view = gltf["bufferViews"][index]
    return binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]]


def _accessor(gltf, binary, index) -> np.ndarray:
    acc = gltf["accessors"][index]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}[acc["componentType"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3}[acc["type"]]
    a = np.frombuffer(_view_bytes(gltf, binary, acc["bufferView"]), dtype).reshape(acc["count"], n)
    if acc.get("normalized"):                              # glTF's unsigned normalized integers
        a = a / float(np.iinfo(dtype).max)
    return a[:, 0] if n == 1 else a


def _quad_table(gltf, binary) -> dict:
    ex = gltf["extras"]["treecore"]
    return {"cell": np.frombuffer(_view_bytes(gltf, binary, ex["quad_cell"]), "<i4"),
            "face": np.frombuffer(_view_bytes(gltf, binary, ex["quad_face"]), np.uint8),
            "view": np.frombuffer(_view_bytes(gltf, binary, ex["quad_view"]), "<i4")}


@pytest.fixture(scope="module", params=[(2, False, None, 0), (1, True, None, 0), (2, False, 100, 0),
                                        (2, True, None, 1)],
                ids=["two_planes", "one_plane_view_dependent", "many_pages", "level_of_detail_1"])
def glb(request, bundle, tmp_path_factory):
    """The small tree exported four ways; "many_pages" caps atlases at 100 px (100 tiles of
    8 + 2 texels), so every face spills over many pages, meshes and nodes; "level_of_detail_1"
    shows the first coarser level of detail (with its view-dependent sets)."""
    import treecore.export_gltf as export_gltf

    planes, view_dependent, max_side, lod = request.param
    path = tmp_path_factory.mktemp("glb") / "tree.glb"
    with pytest.MonkeyPatch.context() as mp:
        if max_side:
            mp.setattr(export_gltf, "MAX_ATLAS_SIDE", max_side)
        info = export_glb(bundle.path, path, planes=planes, view_dependent=view_dependent, lod=lod)
    assert info["bytes"] == path.stat().st_size and info["planes"] == planes and info["lod"] == lod
    if max_side:
        assert info["pages"] >= 4 * (len(bundle.grid) // 100)
    return read_glb(path), tmp_path_factory.mktemp("pages")


@pytest.fixture(scope="module")
def shown(glb, bundle):
    """The cells the GLB shows, read from the bundle: its level of detail (``treecore.lod``;
    level 0 is the bundle's own cells), with ``textures`` its manifest entry."""
    from types import SimpleNamespace

    from treecore.lod import read_lod

    (gltf, _), _ = glb
    index = gltf["extras"]["treecore"]["lod"]["index"]
    level = read_lod(bundle).levels[index]
    entry = bundle.manifest["textures"] if index == 0 else bundle.manifest["lod"]["levels"][index]["textures"]
    assert (level.level == bundle.grid.level) == (index == 0)
    return SimpleNamespace(centres=level.centres(), cell_size=level.cell_size, packed=level.packed,
                           count=len(level), textures=entry, grid_level=level.level)


def test_the_glb_is_plain_gltf_with_one_quad_per_cell_and_face(glb, bundle, shown):
    (gltf, binary), _ = glb
    m = shown.count
    assert "extensionsRequired" not in gltf               # any engine loads it as it is
    assert gltf["extensionsUsed"] == ["KHR_materials_unlit"]
    n_quads = 0
    for node in mesh_nodes(gltf):
        (prim,) = gltf["meshes"][node["mesh"]]["primitives"]
        n_vert = gltf["accessors"][prim["attributes"]["POSITION"]]["count"]
        indices = _accessor(gltf, binary, prim["indices"])
        assert n_vert % 4 == 0 and len(indices) == 6 * (n_vert // 4) and indices.max() == n_vert - 1
        # compact texture coordinates: uint16 normalized (core glTF)
        uv_acc = gltf["accessors"][prim["attributes"]["TEXCOORD_0"]]
        assert uv_acc["componentType"] == 5123 and uv_acc["normalized"] is True
        material = gltf["materials"][prim["material"]]
        assert material["alphaMode"] == "BLEND" and material["doubleSided"] is False
        n_quads += n_vert // 4
    ex = gltf["extras"]["treecore"]
    assert ex["format"] == "treecore-gltf-extras" and ex["version"] == 4 and ex["cell_count"] == m
    assert ex["lod"]["grid_level"] == shown.grid_level and ex["cell_size"] == pytest.approx(shown.cell_size)
    q = _quad_table(gltf, binary)
    assert n_quads == ex["quad_count"] == len(q["cell"]) == len(q["face"]) == len(q["view"])
    # each face has one quad for every cell with texels in some view, and no other
    assert len(ex["faces"]) == 2 * ex["planes"]
    textured = (shown.packed.alpha_slot >= 0).any(axis=0)
    for k in range(len(ex["faces"])):
        assert np.array_equal(np.sort(q["cell"][q["face"] == k]), np.flatnonzero(textured))
    # and a mesh holds the quads of one face
    first = 0
    for node in mesh_nodes(gltf):
        n = gltf["accessors"][gltf["meshes"][node["mesh"]]["primitives"][0]["attributes"]["POSITION"]]["count"] // 4
        assert len(np.unique(q["face"][first:first + n])) == 1
        first += n
    assert len(ex["views"]) == len(bundle.cameras)
    vd = ex["view_dependent"]
    if vd is None:                                        # the default: what an engine reads, only
        assert len(gltf["images"]) == len(mesh_nodes(gltf))
        return
    # the bundle's own atlas pages (its level of detail's), byte for byte, and its packing table
    entry = shown.textures
    folder = bundle.path / entry.get("folder", "textures")
    for kind in ("rgb", "alpha"):
        got = [_view_bytes(gltf, binary, gltf["images"][i]["bufferView"]) for i in vd[kind]["images"]]
        assert got == [(folder / name).read_bytes() for name in entry[kind]["files"]]
    packed = shown.packed
    assert vd["table_shape"] == [len(bundle.cameras), m]
    for key in ("rgb_slot", "alpha_slot"):
        table = np.frombuffer(_view_bytes(gltf, binary, vd[key]), "<i4").reshape(len(bundle.cameras), m)
        assert np.array_equal(table, getattr(packed, key))
    # and the scale each view's textures were sampled at, which a texel filter needs
    scales = np.array([np.nan if s is None else s for s in vd["working_scale"]], float)
    np.testing.assert_allclose(scales, packed.working_scale, rtol=1e-6, equal_nan=True)
    if ex["lod"]["index"] == 0:                           # (a coarser level's are composited: unknown)
        assert np.isfinite(scales).all() and (scales > 0).all()


def test_every_quad_sits_on_its_cell_upright_facing_its_face_back_to_front(glb, bundle, shown):
    (gltf, binary), _ = glb
    ex = gltf["extras"]["treecore"]
    q = _quad_table(gltf, binary)
    to_gltf = gltf_from_scene(bundle.manifest["up"])
    np.testing.assert_allclose(np.asarray(ex["gltf_from_bundle"]), to_gltf, atol=1e-12)
    pos = np.concatenate([_accessor(gltf, binary, gltf["meshes"][n["mesh"]]["primitives"][0]
                                    ["attributes"]["POSITION"]) + n["translation"]
                          for n in mesh_nodes(gltf)]).reshape(-1, 4, 3)
    centres = shown.centres[q["cell"]] @ to_gltf.T
    front = np.asarray(ex["front_direction_gltf"])
    normals = np.array([f["normal_gltf"] for f in ex["faces"]])
    # a quad stands FACE_OFFSET of a cell edge out from its cell's centre, along its face's normal
    out = FACE_OFFSET * shown.cell_size * normals[q["face"]]
    np.testing.assert_allclose(pos.mean(axis=1), centres + out, atol=1e-4 * shown.cell_size)
    n_planes = ex["planes"]
    # the faces: the front turned about +Y by k * 180 / planes degrees, each both ways
    turns = (180.0 * np.arange(n_planes)[:, None] / n_planes + [0.0, 180.0]).reshape(-1)
    turn = np.degrees(np.arctan2(np.cross(front, normals)[:, 1], normals @ front)) % 360
    np.testing.assert_allclose(np.minimum(np.abs(turn - turns), 360 - np.abs(turn - turns)), 0, atol=1e-6)
    np.testing.assert_allclose(normals[:, 1], 0, atol=1e-12)
    edge = np.full(len(normals), shown.cell_size)              # the billboard edge rule:
    if ex["billboard"] == "area":                                   # the cell's area seen along the normal
        edge *= np.sqrt(np.abs(normals @ to_gltf).sum(axis=1))
    np.testing.assert_allclose([f["edge"] for f in ex["faces"]], edge, rtol=1e-12)
    e, n = edge[q["face"]], normals[q["face"]]
    edge_r, edge_u = pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]
    np.testing.assert_allclose(np.linalg.norm(edge_r, axis=1), e, rtol=1e-4)
    np.testing.assert_allclose(edge_u, np.stack([0 * e, e, 0 * e], 1), atol=1e-4 * e.max())   # upright
    # triangle (0, 1, 2) turns counter-clockwise, its front, to the face's normal
    facing = np.cross(edge_r, edge_u) / (e * e)[:, None]
    np.testing.assert_allclose(facing, n, atol=1e-4)
    for k in range(len(normals)):                                   # back to front seen from the face
        depth = centres[q["face"] == k] @ normals[k]
        assert np.all(np.diff(depth) >= -1e-6 * shown.cell_size)
    # each node sits at its mesh's bounds centre; a one-page face's centre is the common centre
    # moved FACE_OFFSET cells along its normal, so from any direction d the faces' centres lie
    # in the order of their turning to d (an engine's back-to-front sort by bounds centre)
    first, bounds_centre, face_of = 0, [], []
    for node in mesh_nodes(gltf):
        acc = gltf["accessors"][gltf["meshes"][node["mesh"]]["primitives"][0]["attributes"]["POSITION"]]
        np.testing.assert_allclose(np.add(acc["min"], acc["max"]), 0, atol=1e-5 * shown.cell_size)
        bounds_centre.append(node["translation"])
        face_of.append(int(q["face"][first]))
        first += acc["count"] // 4
    bounds_centre, face_of = np.array(bounds_centre), np.array(face_of)
    if len(face_of) == len(normals):                                # one page a face
        assert np.array_equal(face_of, np.arange(len(normals)))
        moved = bounds_centre - bounds_centre.mean(axis=0)
        np.testing.assert_allclose(moved, FACE_OFFSET * shown.cell_size * (normals - normals.mean(axis=0)),
                                   atol=1e-4 * shown.cell_size)
        for az in np.radians(np.arange(0, 360, 15)):                 # cameras all round
            d = np.array([np.cos(az), 0.3, np.sin(az)])
            for j in range(len(normals)):
                for k in range(len(normals)):
                    turn = (normals[k] - normals[j]) @ d
                    if abs(turn) > 0.1:                             # k turns more to d: k is nearer
                        assert np.sign((bounds_centre[k] - bounds_centre[j]) @ d) == np.sign(turn)
    else:                                                           # a face's pages: slabs back to front
        for k in range(len(normals)):
            along = bounds_centre[face_of == k] @ normals[k]
            assert len(along) > 1 and np.all(np.diff(along) >= -1e-6 * shown.cell_size)


def test_every_quad_shows_its_cells_texture_from_the_view_nearest_its_face(glb, shown):
    """The atlas texels under each quad's texture coordinates, decoded from the GLB's own PNG
    (OpenImageIO), are the texels of the cell's texture in the quad's view (``unpack``): alpha
    exactly, colour exactly where alpha > 0; that view is the one closest to the face's
    normal among those with texels for the cell."""
    (gltf, binary), tmp = glb
    ex = gltf["extras"]["treecore"]
    packed = shown.packed
    q = _quad_table(gltf, binary)
    has = packed.alpha_slot >= 0
    assert np.all(has[q["view"], q["cell"]])
    dirs = view_directions(ex)
    normals = np.array([f["normal_gltf"] for f in ex["faces"]])
    cosine = dirs @ normals.T                                            # (n_views, faces)
    best = np.where(has[:, q["cell"]], cosine[:, q["face"]], -np.inf).max(axis=0)
    np.testing.assert_allclose(cosine[q["view"], q["face"]], best, atol=1e-9)
    expected = unpack(packed).rgba[q["view"], q["cell"]]
    size, first = packed.size, 0
    shown = np.zeros_like(expected)
    for p, node in enumerate(mesh_nodes(gltf)):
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
        np.testing.assert_allclose(uv * [w_px, h_px], np.rint(uv * [w_px, h_px]), atol=0.05)   # texel edges
        np.testing.assert_allclose((uv[:, 1, 0] - uv[:, 0, 0]) * w_px, size, atol=0.1)
        np.testing.assert_allclose((uv[:, 0, 1] - uv[:, 2, 1]) * h_px, size, atol=0.1)
        for i in range(len(uv)):
            shown[first + i] = page[y0[i]:y0[i] + size, x0[i]:x0[i] + size]
        first += len(uv)
    assert first == len(q["cell"])
    assert np.array_equal(shown[..., 3], expected[..., 3])
    seen = expected[..., 3] > 0
    assert seen.any() and np.array_equal(shown[..., :3][seen], expected[..., :3][seen])
    assert len(np.unique(shown.reshape(len(shown), -1), axis=0)) > 0.5 * len(shown)   # not one tile


def _world_positions(gltf, binary) -> np.ndarray:
    """Every quad vertex [shape=(n, 3)] where an engine puts it: root(mesh node(vertex))."""
    (root,) = [gltf["nodes"][k] for k in gltf["scenes"][0]["nodes"]]
    local = np.concatenate([_accessor(gltf, binary, gltf["meshes"][n["mesh"]]["primitives"][0]
                                      ["attributes"]["POSITION"]) + n["translation"]
                            for n in mesh_nodes(gltf)])
    return np.asarray(root["scale"]) * local + np.asarray(root["translation"])


@pytest.mark.parametrize("height", [None, 12.5])
def test_the_tree_stands_on_the_origin_at_its_height_in_metres(bundle, tmp_path, height):
    """glTF readers take units for metres and place a model's origin on the ground: the root
    node puts the foot of the tree (below its lowest cells) at the origin and, given the
    tree's height, scales it to metres."""
    info = export_glb(bundle.path, tmp_path / "t.glb", height=height)
    gltf, binary = read_glb(tmp_path / "t.glb")
    ex = gltf["extras"]["treecore"]
    world = _world_positions(gltf, binary)
    tall = world[:, 1].max() - world[:, 1].min()
    # on the ground: the foot from the vertices as stored (float32 about each node), so exactly
    np.testing.assert_allclose(world[:, 1].min(), 0, atol=1e-12 * tall)
    np.testing.assert_allclose(tall, ex["height"] if height is None else height, rtol=1e-6)
    assert info["height"] == pytest.approx(ex["height"])
    assert ex["metres_per_unit"] == (None if height is None else pytest.approx(height / ex["height"]))
    # the origin is under the lowest cells, whose centres lie about it
    lowest = world[world[:, 1] <= world[:, 1].min() + 2.5 * bundle.grid.cell_size * (ex["metres_per_unit"] or 1)]
    spread = np.ptp(world[:, [0, 2]], axis=0).max()
    assert np.abs(lowest[:, [0, 2]].mean(axis=0)).max() < 0.1 * spread


def test_the_levels_of_detail_line_up_as_one_tree(bundle, tmp_path):
    """An engine's LOD group swaps one file for the next with the distance: every level's
    root places and scales it as level 0's (the same foot and height), and its quads, fewer,
    cover the same tree: their bounds about level 0's, within a coarse quad's edge."""
    from treecore.lod import read_lod

    levels = read_lod(bundle).levels
    assert len(levels) == 3                               # the tiny tree: grid levels 3, 2, 1
    got = []
    for lod in range(len(levels)):
        info = export_glb(bundle.path, tmp_path / f"lod{lod}.glb", height=7.5, lod=lod)
        gltf, binary = read_glb(tmp_path / f"lod{lod}.glb")
        (root,) = [gltf["nodes"][k] for k in gltf["scenes"][0]["nodes"]]
        got.append((info, gltf["extras"]["treecore"], root, _world_positions(gltf, binary)))
    info0, ex0, root0, world0 = got[0]
    for lod, (info, ex, root, world) in enumerate(got[1:], start=1):
        assert info["cells"] == len(levels[lod]) < got[lod - 1][0]["cells"]
        assert info["quads"] < got[lod - 1][0]["quads"] and info["bytes"] < got[lod - 1][0]["bytes"]
        assert info["grid_level"] == bundle.grid.level - lod == ex["lod"]["grid_level"]
        assert root["translation"] == root0["translation"] and root["scale"] == root0["scale"]
        assert ex["foot_gltf"] == ex0["foot_gltf"] and ex["height"] == ex0["height"] == info["height"]
        reach = np.sqrt(2) * levels[lod].cell_size * ex["metres_per_unit"]   # a quad's widest edge
        np.testing.assert_allclose(world.min(axis=0), world0.min(axis=0), atol=reach)
        np.testing.assert_allclose(world.max(axis=0), world0.max(axis=0), atol=reach)


@pytest.mark.parametrize("lod", [3, -1, 1.0, True])
def test_a_level_of_detail_the_bundle_lacks_is_a_clear_error(bundle, tmp_path, lod):
    match = "no level of detail 3: the bundle has levels 0 to 2" if lod == 3 else "lod must be"
    with pytest.raises(InputError, match=match):
        export_glb(bundle.path, tmp_path / "x.glb", lod=lod)
    assert not (tmp_path / "x.glb").exists()


def test_a_bundle_without_levels_of_detail_exports_its_own_cells_only(bundle, tmp_path, capsys):
    import shutil

    from treecore.cli import main
    from treecore.jsonio import write_json

    copy = tmp_path / "bundle"
    shutil.copytree(bundle.path, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    del manifest["lod"]
    write_json(copy / "manifest.json", manifest)
    assert main(["export", str(copy), "--glb", str(tmp_path / "l1.glb"), "--lod", "1"]) == 2
    assert "no level of detail 1: the bundle has only its own cells" in capsys.readouterr().err
    assert main(["export", str(copy), "--glb", str(tmp_path / "l0.glb"), "--lod", "0"]) == 0
    assert not (tmp_path / "l1.glb").exists() and (tmp_path / "l0.glb").is_file()
    assert main(["export", str(bundle.path), "--glb", str(tmp_path / "b1.glb"), "--lod", "1"]) == 0
    assert "level of detail 1 (grid level 2)" in capsys.readouterr().out


def test_the_foot_is_below_the_lowest_cells_not_below_the_crown():
    # a leaning tree (glTF axes, +Y up): two trunk cells near the ground about x = 0.1, the
    # crown off to +x and higher; the lowest cells are those within FOOT_LAYER = 2 edges (1.0)
    cells = np.array([[0.0, 0.0, 0.0], [0.2, 0.9, 0.0], [3.0, 1.2, 1.0], [4.0, 5.0, 1.0], [5.0, 4.0, 2.0]])
    np.testing.assert_allclose(_foot(cells, 0.5, -0.3), [0.1, -0.3, 0.0])


@pytest.mark.parametrize("height", [0, -3, float("nan"), 1e6, True])
def test_a_height_out_of_range_is_a_clear_error(bundle, tmp_path, height):
    with pytest.raises(InputError, match="height must be a number of metres"):
        export_glb(bundle.path, tmp_path / "x.glb", height=height)
    assert not (tmp_path / "x.glb").exists()


@pytest.mark.parametrize("planes", [0, 5, 1.5, True, "2"])
def test_planes_out_of_range_is_a_clear_error(bundle, tmp_path, planes):
    with pytest.raises(InputError, match="planes must be an integer from 1 to 4"):
        export_glb(bundle.path, tmp_path / "x.glb", planes=planes)
    assert not (tmp_path / "x.glb").exists()


def test_bleed_gives_transparent_texels_their_tiles_mean_colour():
    tex = np.zeros((2, 2, 2, 4), np.uint8)
    tex[0, 0, 0] = [200, 0, 0, 255]
    tex[0, 1, 1] = [0, 0, 100, 85]                            # weights 3 : 1
    out = _bleed(tex)
    assert np.array_equal(out[0, 0, 1], [150, 0, 25, 0]) and np.array_equal(out[0, 1, 0], [150, 0, 25, 0])
    assert np.array_equal(out[0, 0, 0], tex[0, 0, 0]) and np.array_equal(out[0, 1, 1], tex[0, 1, 1])
    assert np.array_equal(out[1], tex[1])                      # no alpha: stays black
    assert np.array_equal(out[..., 3], tex[..., 3])


def test_the_cli_refuses_a_glb_name_without_the_glb_suffix_before_any_work(bundle, tmp_path, capsys):
    from treecore.cli import main

    assert main(["export", str(bundle.path), "--glb", str(tmp_path / "tree.gltf")]) == 2
    assert main(["run", str(tmp_path / "no_photos_needed"), "--out", str(tmp_path / "b"),
                 "--glb", str(tmp_path / "tree.obj")]) == 2
    err = capsys.readouterr().err
    assert "tree.gltf: the file name must end in .glb" in err and "tree.obj: the file name must end in .glb" in err
    assert list(tmp_path.iterdir()) == []
    assert main(["export", str(bundle.path), "--glb", str(tmp_path / "tree.GLB"), "--planes", "1"]) == 0
    assert read_glb(tmp_path / "tree.GLB")[0]["extras"]["treecore"]["planes"] == 1


def test_every_position_accessor_bounds_its_own_vertices(glb):
    """glTF requires a POSITION accessor's min and max: engines cull and sort meshes by them."""
    (gltf, binary), _ = glb
    for node in mesh_nodes(gltf):
        index = gltf["meshes"][node["mesh"]]["primitives"][0]["attributes"]["POSITION"]
        pos = _accessor(gltf, binary, index)
        acc = gltf["accessors"][index]
        np.testing.assert_array_equal(acc["min"], pos.min(axis=0))
        np.testing.assert_array_equal(acc["max"], pos.max(axis=0))
        assert np.all(np.less(acc["min"], acc["max"]))
