"""glTF 2.0 (binary .glb) export of a bundle for engines (docs/viewer.md "GLB layout").

Layout
------
* Plain glTF 2.0 with no required extension, so any engine loads it as it is: triangle
  meshes of quads (4 vertices, 2 triangles) whose ``TEXCOORD_0`` spans each its own tile of
  the mesh's atlas page.
* The quads are static (glTF has no camera-facing primitive), upright and one-sided. Every
  cell has one quad per *face*: ``planes`` plane normals, the *front* direction turned about
  the up axis by multiples of 180 / ``planes`` degrees (default 2: the front and the side),
  each taken both ways, so 2 ``planes`` faces (default 4: front, back, left, right). A face's
  quads turn their front to its normal (counter-clockwise seen from there; engines cull them
  from behind) and are ordered back to front as seen from that side, in meshes of their own,
  so from any direction an engine draws the faces that turn to it, each in its own order.
  A face's quads stand ``FACE_OFFSET`` of a cell edge out from their cells' centres along
  its normal, so the faces' meshes have distinct centres, each moved toward the side it
  faces: an engine that sorts transparent meshes back to front by their bounds' centre (as
  three.js does) draws the face turned most toward the camera last, whatever order the file
  was loaded in. Each node's translation is its mesh's bounds centre (its vertices relative
  to it), so an engine that sorts by the node's origin orders them the same way.
  The front direction is the horizontal direction of the input view closest to the
  horizontal plane (smallest |elevation| seen from the tree centre; ties: lowest index).
* Textures (view-independent): the quad of the face with normal n shows the cell's texture
  in the input view closest in direction to n that has texels for the cell
  (``extras.treecore.quad_view``); a cell without texels in any view has no quads. Unlit
  (``KHR_materials_unlit``: the textures carry the photos' lighting; an engine without it
  shades them as rough dielectrics), alpha BLEND, linear filtering without mipmaps (every
  tile has a 1-texel gutter of its edge texels, and its transparent texels carry the tile's
  mean colour, so filtering draws no dark fringes).
* The input cameras ride along in the root's ``extras.treecore.views``; with
  ``view_dependent``, so do the view-dependent sets (every input view's textures, paper §6):
  the packed RGB and alpha atlas pages as PNG images of the GLB and the packing table
  (``rgb_slot``, ``alpha_slot`` int32 [n_views, m], ``valid`` uint8) with each view's
  ``working_scale`` (textured size / photo size, ``null``: unknown), for a renderer that
  blends the two closest views as ``treecore view`` does.
* Axes: glTF is +Y up; a bundle point (x, y, z) (+Z up) is stored as (x, z, -y). Units: the
  bundle's scene units (metres when the cameras were metric; a calibrated tree is about 2
  across), scaled to metres by ``height``.
* One root node, ``tree``, holds the mesh nodes: its translation puts the *foot* of the
  tree at the origin (the lowest quad's height, below the mean of the lowest cells), its
  scale is ``extras.treecore.metres_per_unit`` (1 without ``height``). Every ``*_gltf``
  point and the views in the extras are in its local frame, before that transform.
* Levels of detail: a file shows one level, the bundle's cells or (``lod`` K) the K-th
  coarser level of its ``lod/``, placed and scaled as level 0 (its foot, its height), so
  one file a level makes an engine's LOD group.
"""
from __future__ import annotations

import json
import logging
import math
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .bundle import bundle_up, load_bundle, orbit_axes
from .errors import InputError
from .imageio import write_image
from .packing.api import bundle_atlas_pages, textures_key
from .paths import atomic_file

log = logging.getLogger(__name__)

MAX_ATLAS_SIDE = 4096
MAX_PLANES = 4
MIN_HEIGHT_M, MAX_HEIGHT_M = 0.01, 1000.0
"""The ``height`` a GLB may be scaled to, in metres (a sprig to the tallest trees, with room)."""
FACE_OFFSET = 0.05
"""How far a face's quads stand out from their cells' centres, in cell edges (see Layout)."""
FOOT_LAYER = 2.0
"""The lowest cells, whose mean gives the foot's horizontal place: within this many cell
edges of the lowest cell's centre."""
EXTRAS_FORMAT = "treecore-gltf-extras"
EXTRAS_VERSION = 4
"""4 (2026-12-24): ``lod``, the level of detail a file shows, and the view-dependent sets'
``working_scale``; 3 (2026-12-24): the root node `tree` (foot at the origin, scale to metres) and its extras;
2: one quad per cell and face; 1: an instanced quad with a shader patch."""


def gltf_from_scene(up) -> np.ndarray:
    """(3, 3) rotation from bundle axes to glTF's (+Y up): rows (e1, up, -e2) of
    ``bundle.orbit_axes(up)``. For +Z up, (x, y, z) -> (x, z, -y)."""
    e1, e2, u = orbit_axes(up)
    return np.stack([e1, u, -e2])


def _png_bytes(image: np.ndarray) -> bytes:
    with tempfile.TemporaryDirectory(prefix="treecore-glb-") as tmp:
        path = Path(tmp) / "page.png"
        write_image(path, image)
        return path.read_bytes()


class _Bin:
    """The GLB's binary chunk: bufferViews appended 8-byte aligned."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []

    def add(self, data: bytes, target: int | None = None) -> int:
        pad = (-self.size) % 8
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.parts.append(data)
        self.size += len(data)
        self.views.append(view)
        return len(self.views) - 1

    def blob(self) -> bytes:
        out = b"".join(self.parts)
        return out + b"\0" * ((-len(out)) % 4)


def _accessor(accessors: list, view: int, array: np.ndarray, type_: str, *, minmax: bool = False,
              normalized: bool = False) -> int:
    comp = {np.dtype(np.float32): 5126, np.dtype(np.uint16): 5123, np.dtype(np.uint32): 5125}[array.dtype]
    n_comp = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[type_]
    acc = {"bufferView": view, "componentType": comp, "count": int(len(array)), "type": type_}
    if normalized:
        acc["normalized"] = True
    if minmax:
        a = array.reshape(len(array), n_comp)
        acc["min"] = [float(v) for v in a.min(axis=0)]
        acc["max"] = [float(v) for v in a.max(axis=0)]
    accessors.append(acc)
    return len(accessors) - 1


class _Scene:
    """The glTF document being built: its arrays of objects and the binary chunk."""

    def __init__(self):
        self.bin = _Bin()
        self.accessors: list = []
        self.images: list = []
        self.textures: list = []
        self.materials: list = []
        self.meshes: list = []
        self.nodes: list = []

    def add_image(self, data: bytes, name: str) -> int:
        self.images.append({"bufferView": self.bin.add(data), "mimeType": "image/png", "name": name})
        return len(self.images) - 1

    def add_billboards(self, name: str, atlas: np.ndarray, positions: np.ndarray, uv: np.ndarray,
                       indices: np.ndarray, origin: np.ndarray, extras: dict) -> None:
        """One node at ``origin`` (glTF axes) with a mesh of quads (positions relative to it)
        showing the RGBA ``atlas`` page: unlit, alpha BLEND, one-sided."""
        self.textures.append({"sampler": 0, "source": self.add_image(_png_bytes(atlas), f"{name}_atlas")})
        self.materials.append({"name": name, "doubleSided": False, "alphaMode": "BLEND",
                               "pbrMetallicRoughness": {"baseColorTexture": {"index": len(self.textures) - 1},
                                                        "metallicFactor": 0.0, "roughnessFactor": 1.0},
                               "extensions": {"KHR_materials_unlit": {}}})
        attributes = {
            "POSITION": _accessor(self.accessors, self.bin.add(positions.tobytes(), 34962), positions,
                                  "VEC3", minmax=True),
            "TEXCOORD_0": _accessor(self.accessors, self.bin.add(uv.tobytes(), 34962), uv, "VEC2",
                                    normalized=True)}
        a_idx = _accessor(self.accessors, self.bin.add(indices.tobytes(), 34963), indices, "SCALAR")
        self.meshes.append({"name": name, "primitives": [{
            "attributes": attributes, "indices": a_idx, "material": len(self.materials) - 1, "mode": 4}]})
        self.nodes.append({"name": name, "mesh": len(self.meshes) - 1,
                           "translation": [float(v) for v in origin], "extras": extras})

    def add_root(self, foot: np.ndarray, scale: float) -> None:
        """The node ``tree`` over every mesh node: ``foot`` (glTF axes) to the origin, then
        ``scale``."""
        self.nodes.append({"name": "tree", "children": list(range(len(self.nodes))),
                           "translation": [float(-scale * v) for v in foot],
                           "scale": [float(scale)] * 3})

    def glb(self, extras: dict) -> bytes:
        """The binary glTF file: header, JSON chunk, binary chunk."""
        binary = self.bin.blob()
        gltf = {
            "asset": {"version": "2.0", "generator": "treecore export_glb"},
            "extensionsUsed": ["KHR_materials_unlit"],
            "scene": 0, "scenes": [{"name": "treecore", "nodes": [len(self.nodes) - 1]}],  # the root
            "nodes": self.nodes, "meshes": self.meshes, "materials": self.materials,
            "textures": self.textures, "images": self.images,
            "samplers": [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}],
            "accessors": self.accessors, "bufferViews": self.bin.views,
            "buffers": [{"byteLength": len(binary)}], "extras": {"treecore": extras},
        }
        js = json.dumps(gltf, separators=(",", ":")).encode()
        js += b" " * ((-len(js)) % 4)
        total = 12 + 8 + len(js) + 8 + len(binary)
        return b"".join([struct.pack("<III", 0x46546C67, 2, total), struct.pack("<II", len(js), 0x4E4F534A),
                         js, struct.pack("<II", len(binary), 0x004E4942), binary])


def _unit_directions(centre: np.ndarray, eyes: np.ndarray) -> np.ndarray:
    """(n, 3) unit directions from ``centre`` to the camera centres ``eyes`` (n, 3)."""
    d = eyes - centre
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _front(dirs: np.ndarray, up: np.ndarray) -> tuple[int, np.ndarray]:
    """(front view index, unit horizontal front direction) from the views' unit directions
    ``dirs`` (n, 3) seen from the tree centre, ``up`` the unit up axis."""
    elev = np.abs(np.arcsin(np.clip(dirs @ up, -1.0, 1.0)))
    front = int(np.argmin(elev))                           # first of the smallest
    f = dirs[front] - (dirs[front] @ up) * up
    if np.linalg.norm(f) < 1e-9:                           # every view looks straight down
        f = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    return front, f / np.linalg.norm(f)


def plane_directions(front: np.ndarray, up: np.ndarray, planes: int) -> np.ndarray:
    """(planes, 3) unit normals of the quads' planes: ``front`` turned about ``up`` by
    k * 180 / planes degrees, k = 0 .. planes - 1 (scene axes)."""
    side = np.cross(up, front)
    side /= np.linalg.norm(side)
    th = np.pi * np.arange(planes) / planes
    return np.cos(th)[:, None] * front[None] + np.sin(th)[:, None] * side[None]


def _gutter_tiles(tex: np.ndarray) -> np.ndarray:
    """(m, M, M, 4) -> (m, M + 2, M + 2, 4): each tile framed by copies of its edge texels."""
    return np.pad(tex, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")


def _atlas(tiles: np.ndarray, per_side: int) -> tuple[np.ndarray, int]:
    """(k, T, T, 4) tiles -> (atlas uint8 (rows T, cols T, 4), cols): tile i at row i // cols,
    column i % cols, a square-ish page at most ``per_side`` tiles across."""
    k, tile = len(tiles), tiles.shape[1]
    cols = min(per_side, max(1, math.ceil(math.sqrt(k))))
    rows = math.ceil(k / cols)
    padded = np.zeros((rows * cols, tile, tile, 4), np.uint8)
    padded[:k] = tiles
    return padded.reshape(rows, cols, tile, tile, 4).transpose(0, 2, 1, 3, 4).reshape(rows * tile, cols * tile, 4), cols


def _bleed(tex: np.ndarray) -> np.ndarray:
    """(m, M, M, 4) uint8 straight-alpha tiles -> the same with every texel of alpha 0 given
    its tile's alpha-weighted mean colour (black for a tile without alpha), so that bilinear
    filtering next to the tile's edges blends toward the tile's colour, not toward black."""
    a = tex[..., 3:].astype(np.float64)
    total = a.sum(axis=(1, 2))                                            # (m, 1)
    mean = (tex[..., :3] * a).sum(axis=(1, 2)) / np.maximum(total, 1.0)   # (m, 3)
    out = tex.copy()
    empty = tex[..., 3] == 0
    out[..., :3] = np.where(empty[..., None], np.rint(mean)[:, None, None, :].astype(np.uint8),
                            tex[..., :3])
    return out


def _textures_facing(packed, dirs: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the view closest in direction to ``direction`` that has texels for the cell,
    and that texture.

    dirs (n_views, 3) the views' unit directions from the tree centre. Returns ``view`` int32
    (m,) (-1: no view has texels for the cell) and ``tex`` uint8 (m, M, M, 4), straight alpha,
    RGB 0 where alpha is 0 (as ``packing.unpack``)."""
    m, size = packed.alpha_slot.shape[1], packed.size
    by_angle = np.argsort(np.arccos(np.clip(dirs @ direction, -1.0, 1.0)), kind="stable")
    has = packed.alpha_slot >= 0
    view = np.full(m, -1, np.int32)
    for v in by_angle[::-1]:                               # the closest view written last wins
        view[has[v]] = v
    tex = np.zeros((m, size, size, 4), np.uint8)
    ok = view >= 0
    if ok.any():
        cells_ok = np.flatnonzero(ok)
        a = packed.alpha[packed.alpha_slot[view[ok], cells_ok]]
        rgb = packed.rgb[packed.rgb_slot[view[ok], cells_ok]]
        tex[ok, :, :, 3] = a
        tex[ok, :, :, :3] = np.where(a[..., None] > 0, rgb, 0)
    return view, tex


def _quads(packed, centres: np.ndarray, dirs: np.ndarray, normals: np.ndarray) -> dict:
    """Every cell's quad on every face that has texels: face by face, each face's quads back
    to front as seen from its side (farthest along -normal first).

    centres (m, 3), dirs (n_views, 3) unit view directions, normals (faces, 3) unit face
    normals. Returns arrays over quads: ``cell`` int32, ``face`` uint8, ``view`` int32 (the
    input view whose texture the quad shows), ``tex`` uint8 (q, M, M, 4), bled."""
    cell, face, view, tex = [], [], [], []
    for k, normal in enumerate(normals):
        v, t = _textures_facing(packed, dirs, normal)
        keep = np.flatnonzero(v >= 0)
        keep = keep[np.argsort(centres[keep] @ normal, kind="stable")]
        cell.append(keep.astype(np.int32))
        face.append(np.full(len(keep), k, np.uint8))
        view.append(v[keep])
        tex.append(t[keep])
    return {"cell": np.concatenate(cell), "face": np.concatenate(face), "view": np.concatenate(view),
            "tex": _bleed(np.concatenate(tex))}


def _chunks(face: np.ndarray, per_page: int) -> list[slice]:
    """Runs of quads of one face, at most ``per_page`` long: one atlas page and mesh each,
    slabs back to front along the face's normal."""
    starts = np.flatnonzero(np.r_[True, face[1:] != face[:-1]])
    ends = np.r_[starts[1:], len(face)]
    return [slice(int(i), int(min(i + per_page, e))) for s0, e in zip(starts, ends)
            for i in range(int(s0), int(e), per_page)]


# a quad's corners (-r -u), (+r -u), (-r +u), (+r +u) in units of the billboard edge, and its
# two triangles; texture v grows downwards: (0, 0) is the tile's top-left texel
_CORNER_R = np.array([-0.5, 0.5, -0.5, 0.5])
_CORNER_U = np.array([-0.5, -0.5, 0.5, 0.5])
_QUAD_TRIANGLES = np.array([0, 1, 2, 2, 1, 3], np.uint32)


def _quad_positions(centres: np.ndarray, right: np.ndarray, up: np.ndarray, edge: np.ndarray) -> np.ndarray:
    """Vertices [shape=(4k, 3), float64] of k quads, quad i centred on ``centres[i]``.

    centres float64 (k, 3) and right float64 (k, 3) unit, up unit float64 (3,) (glTF axes),
    edge float64 (k,) the billboard edges (scene units)."""
    corner = _CORNER_R[None, :, None] * right[:, None, :] + _CORNER_U[None, :, None] * up  # (k, 4, 3)
    return (centres[:, None, :] + edge[:, None, None] * corner).reshape(-1, 3)


def _quad_uv(k: int, size: int, cols: int, w_px: int, h_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(uv uint16 (4k, 2), indices uint32 (6k,)) of k quads, quad i showing tile i of a page
    ``cols`` tiles of M + 2 texels across (``size`` M), ``w_px`` x ``h_px``. uv is read
    normalized (value / 65535: within 0.04 texel of the texel edges at 4096 px; 8 bytes a
    vertex fewer than float32)."""
    tile = size + 2
    slot = np.arange(k)
    u0 = (slot % cols) * tile + 1.0                                          # texels, the gutter skipped
    v0 = (slot // cols) * tile + 1.0
    u = (u0[:, None] + (_CORNER_R + 0.5) * size) / w_px
    v = (v0[:, None] + (0.5 - _CORNER_U) * size) / h_px
    uv = np.rint(np.stack([u, v], -1).reshape(-1, 2) * 65535.0).astype(np.uint16)
    indices = (4 * slot.astype(np.uint32)[:, None] + _QUAD_TRIANGLES[None]).reshape(-1)
    return uv, indices


def _page_positions(quads: dict, chunk: slice, centres: np.ndarray, cell_size: float, normals: np.ndarray,
                    edges: np.ndarray, up: np.ndarray, to_gltf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [shape=(4k, 3), float32] relative to the node, the node's origin [shape=(3,),
    float64]: its bounds' centre) of the quads ``chunk`` of one page, glTF axes.

    quads: ``_quads``' cell, face; centres [shape=(m, 3), float64] the cells' centres in
    bundle units; normals [shape=(faces, 3)] unit, bundle axes; edges [shape=(faces,)] the
    billboard edge per face; up [shape=(3,)] the bundle's up; to_gltf [shape=(3, 3)] glTF
    from bundle axes."""
    cells, face = quads["cell"][chunk], quads["face"][chunk]
    rights = np.cross(up, normals)                         # a camera's right looking along -n
    rights /= np.linalg.norm(rights, axis=1, keepdims=True)
    at = (centres[cells] + FACE_OFFSET * cell_size * normals[face]) @ to_gltf.T
    positions = _quad_positions(at, rights[face] @ to_gltf.T, to_gltf @ up, edges[face])
    origin = 0.5 * (positions.min(axis=0) + positions.max(axis=0))
    return (positions - origin).astype(np.float32), origin


def _view_dependent(bundle, level: "_Level", scene: _Scene) -> dict:
    """The level's packed atlas pages (images of ``scene``) and packing table (its
    bufferViews): every input view's textures, for a renderer that blends views as §6 does."""
    entry, packed = level.textures, level.packed
    files = bundle_atlas_pages(bundle.path, entry, textures_key(level.index))
    pages = {}
    for kind in ("rgb", "alpha"):
        ids = []
        for path in files[kind]:
            ids.append(scene.add_image(path.read_bytes(), f"view_{kind}_{path.name}"))
        pages[kind] = {"images": ids, "columns": int(entry[kind]["columns"]),
                       "per_page": int(entry[kind]["per_page"]), "slots": int(entry[kind]["slots"])}
    return {
        "about": "every input view's M x M texture per cell (paper §6): slot k of an atlas "
                 "is at page k // per_page, row (k % per_page) // columns, column k % columns; "
                 "blend the two views closest in direction (from tree_centre) with the "
                 "unstructured lumigraph weights, as docs/viewer.md describes",
        "rgb": pages["rgb"], "alpha": pages["alpha"],
        "rgb_slot": scene.bin.add(packed.rgb_slot.astype("<i4").tobytes()),
        "alpha_slot": scene.bin.add(packed.alpha_slot.astype("<i4").tobytes()),
        "valid": scene.bin.add(packed.valid.astype(np.uint8).tobytes()),
        "table_shape": [packed.n_views, packed.n_cells],
        "working_scale": [None if np.isnan(v) else round(float(v), 6) for v in packed.working_scale]}


@dataclass
class _Level:
    """The cells a GLB shows: the bundle's own (``index`` 0) or a coarser level of detail.

    index : 0 the bundle's cells, k >= 1 the k-th coarser level of ``manifest.lod.levels``
    grid_level : its grid level (3**grid_level cells per axis)
    centres : np.ndarray [shape=(m, 3), dtype=float64], the cells' centres, scene units
    cell_size : float, a cell's edge, scene units
    packed : Packed, the textures of the m cells for every input view
    textures : dict, their manifest entry (atlas files, ``folder`` relative to the bundle)
    """

    index: int
    grid_level: int
    centres: np.ndarray
    cell_size: float
    packed: object
    textures: dict

    def __len__(self) -> int:
        return len(self.centres)


def _levels(bundle, packed, lod: int) -> tuple[_Level, _Level]:
    """(the bundle's own cells, the cells of level of detail ``lod``): the same level when
    ``lod`` is 0; InputError naming the bundle when it has no such level."""
    grid = bundle.grid
    finest = _Level(0, int(grid.level), grid.centres(), float(grid.cell_size), packed,
                    bundle.manifest["textures"])
    if lod == 0:
        return finest, finest
    from .lod import read_lod

    tree = read_lod(bundle)
    count = 1 if tree is None else len(tree.levels)
    if lod >= count:
        raise InputError(f"{bundle.path}: no level of detail {lod}: the bundle has "
                         + (f"levels 0 to {count - 1}" if tree is not None else
                            "only its own cells (level 0; a bundle from treecore run has coarser ones)"))
    chosen = tree.levels[lod]
    return finest, _Level(lod, int(chosen.level), chosen.centres(), float(chosen.cell_size), chosen.packed,
                          bundle.manifest["lod"]["levels"][lod]["textures"])


def _faces_of(level: _Level, dirs: np.ndarray, normals: np.ndarray) -> tuple[dict, np.ndarray]:
    """(``_quads`` of the level, the billboard edge per face [shape=(faces,)]: the cell's
    edge, or its projected area's side seen along the face's normal)."""
    edges = np.full(len(normals), level.cell_size)
    if level.packed.billboard == "area":
        edges *= np.sqrt(np.abs(normals).sum(axis=1))
    return _quads(level.packed, level.centres, dirs, normals), edges


def _page_meshes(level: _Level, quads: dict, edges: np.ndarray, normals: np.ndarray, up: np.ndarray,
                 to_gltf: np.ndarray) -> list[tuple[slice, np.ndarray, np.ndarray]]:
    """The level's quads page by page, as the GLB stores them: (the page's quads, a slice of
    ``quads``; ``_page_positions``' vertices and origin), one page at most MAX_ATLAS_SIDE
    square and of one face."""
    per_side = MAX_ATLAS_SIDE // (level.packed.size + 2)
    return [(chunk, *_page_positions(quads, chunk, level.centres, level.cell_size, normals, edges, up, to_gltf))
            for chunk in _chunks(quads["face"], per_side * per_side)]


def _placement(level: _Level, quads: dict, meshes: list, to_gltf: np.ndarray) -> tuple[np.ndarray, float]:
    """(the foot [shape=(3,)], glTF axes: below the mean of the lowest textured cells, at
    the lowest quad's height; the quads' extent along up, scene units) of the level's quads,
    from their vertices as the GLB stores them (``_page_meshes``)."""
    lo = min(float(origin[1] + positions[:, 1].min()) for _, positions, origin in meshes)
    hi = max(float(origin[1] + positions[:, 1].max()) for _, positions, origin in meshes)
    cells = level.centres[np.unique(quads["cell"])] @ to_gltf.T
    return _foot(cells, level.cell_size, lo), hi - lo


def export_glb(bundle_dir: Union[str, Path], out_path: Union[str, Path], *, planes: int = 2,
               view_dependent: bool = False, height: Optional[float] = None, lod: int = 0) -> dict:
    """Write the bundle as a binary glTF 2.0 file (layout: the module docstring).

    Parameters
    ----------
    bundle_dir : a bundle with billboard textures
    out_path : the .glb to write (atomically: temporary name, then rename)
    planes : int in 1 .. MAX_PLANES, the planes of quads per cell, 2 faces each (1: the front
        and the back only)
    view_dependent : also carry every input view's textures and the packing table in the
        extras (the bundle's atlases: most of the file; engines do not read them)
    height : the tree's height in metres (the quads' extent along up), for the root's scale;
        None keeps the scene units (glTF readers take them for metres)
    lod : int >= 0, the level of detail to show: 0 the bundle's cells, k the k-th coarser
        level of ``manifest.lod`` (3**k times the cell edge). Every level is placed and
        scaled as level 0 is (its foot, its height), so the files of one bundle's levels
        line up in an engine's LOD group

    Returns
    -------
    dict: cells, quads, planes, faces, pages (atlas pages = meshes = mesh nodes), front_view,
    bytes, height (level 0's quads' extent along up, scene units), height_m (``height``),
    lod, grid_level

    Raises
    ------
    InputError when the folder is not a bundle with textures, or ``planes``, ``height`` or
    ``lod`` is out of range.
    """
    if isinstance(planes, bool) or not isinstance(planes, int) or not 1 <= planes <= MAX_PLANES:
        raise InputError(f"planes must be an integer from 1 to {MAX_PLANES}, got {planes!r}")
    if isinstance(lod, bool) or not isinstance(lod, int) or lod < 0:
        raise InputError(f"lod must be a level of detail, an integer >= 0, got {lod!r}")
    check_height(height)
    bundle, packed = _exportable(bundle_dir)
    finest, level = _levels(bundle, packed, lod)
    up = bundle_up(bundle)
    to_gltf = gltf_from_scene(up)
    tree_centre = finest.centres.mean(axis=0)             # every level's view directions from it
    eyes = np.array([c.centre for c in bundle.cameras], np.float64).reshape(-1, 3)
    dirs = _unit_directions(tree_centre, eyes)
    front, f = _front(dirs, up)
    planes_n = plane_directions(f, up, planes)
    normals = np.stack([planes_n, -planes_n], axis=1).reshape(-1, 3)   # faces: +n0, -n0, +n1, ...
    quads, edges = _faces_of(level, dirs, normals)
    n_quads = len(quads["cell"])
    if n_quads == 0:
        shown = "" if level is finest else f" at level of detail {lod} (lod.levels[{lod}])"
        raise InputError(f"{bundle.path}: no cell{shown} has a texture with texels to export")
    meshes = _page_meshes(level, quads, edges, normals, up, to_gltf)
    if level is finest:
        foot, tall = _placement(finest, quads, meshes, to_gltf)
    else:                                                 # every level placed as level 0
        finest_quads, finest_edges = _faces_of(finest, dirs, normals)
        foot, tall = _placement(finest, finest_quads,
                                _page_meshes(finest, finest_quads, finest_edges, normals, up, to_gltf), to_gltf)
    scene = _Scene()
    pages = _add_pages(scene, quads, meshes, level.packed.size)
    metres_per_unit = None if height is None else float(height) / tall
    scene.add_root(foot, 1.0 if metres_per_unit is None else metres_per_unit)
    extras = {
        "format": EXTRAS_FORMAT, "version": EXTRAS_VERSION,
        "axes": "glTF (x, y, z) = gltf_from_bundle @ bundle (x, y, z); the bundle's up is glTF +Y",
        "gltf_from_bundle": to_gltf.tolist(), "bundle_up": up.tolist(),
        "units": bundle.manifest.get("units"),
        "cell_count": len(level), "cell_size": level.cell_size, "texture_size": level.packed.size,
        "lod": {"index": level.index, "grid_level": level.grid_level,
                "about": "the cells shown: index 0 the bundle's (cells.npz), k the k-th coarser "
                         "level of detail (manifest lod.levels[k], lod/level_<grid_level>/cells.npz); "
                         "every level of a bundle is placed and scaled as index 0"},
        "billboard": level.packed.billboard, "front_view": front,
        "front_direction_gltf": [float(v) for v in to_gltf @ f],
        "tree_centre_gltf": [float(v) for v in to_gltf @ tree_centre],
        "planes": planes,
        "root": "node 'tree': its translation puts foot_gltf at the origin, its scale is "
                "metres_per_unit (1 when unknown); every *_gltf point here and the views' "
                "transform_matrix (bundle axes: gltf_from_bundle turns them) are in its local frame",
        "foot_gltf": [float(v) for v in foot], "height": tall, "metres_per_unit": metres_per_unit,
        "faces": [{"normal_gltf": [float(v) for v in to_gltf @ n], "edge": float(e)}
                  for n, e in zip(normals, edges)],
        "quad_count": n_quads,
        "quad_cell": scene.bin.add(quads["cell"].astype("<i4").tobytes()),
        "quad_face": scene.bin.add(quads["face"].astype(np.uint8).tobytes()),
        "quad_view": scene.bin.add(quads["view"].astype("<i4").tobytes()),
        "views": [{**cam.to_json(), "eye_gltf": [float(v) for v in to_gltf @ cam.centre]}
                  for cam in bundle.cameras],
        "view_dependent": _view_dependent(bundle, level, scene) if view_dependent else None,
        "buffer_views": "quad_cell, quad_face, quad_view, rgb_slot, alpha_slot, valid are "
                        "bufferView indices (little-endian int32; quad_face and valid uint8)",
    }
    data = scene.glb(extras)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out_path) as tmp:
        tmp.write_bytes(data)
    log.info("GLB %s: %d cells, %d quads on %d faces, %d atlas page(s), front view %d, %d bytes",
             out_path, len(level), n_quads, len(normals), pages, front, len(data))
    return {"cells": len(level), "quads": n_quads, "planes": planes, "faces": len(normals),
            "pages": pages, "front_view": front, "bytes": len(data), "height": tall,
            "height_m": None if height is None else float(height), "lod": level.index,
            "grid_level": level.grid_level}


def _foot(cells: np.ndarray, cell_size: float, lowest: float) -> np.ndarray:
    """The foot of the tree, glTF axes: below the mean of the lowest textured cells (within
    ``FOOT_LAYER`` cell edges of the lowest centre; cells [shape=(m, 3)] their centres), at
    ``lowest``, the lowest quad's height."""
    low = cells[cells[:, 1] <= cells[:, 1].min() + FOOT_LAYER * cell_size]
    return np.array([low[:, 0].mean(), lowest, low[:, 2].mean()])


def check_height(height) -> None:
    """InputError unless ``height`` is None or a number of metres in [MIN_HEIGHT_M, MAX_HEIGHT_M]."""
    if height is not None and (isinstance(height, bool) or not isinstance(height, (int, float))
                               or not MIN_HEIGHT_M <= height <= MAX_HEIGHT_M):
        raise InputError(f"height must be a number of metres from {MIN_HEIGHT_M:g} to {MAX_HEIGHT_M:g}, "
                         f"got {height!r}")


def _exportable(bundle_dir: Union[str, Path]):
    """(Bundle, PackedTextures) of a bundle that has textures, cells and input views;
    InputError naming the bundle otherwise."""
    from .render.billboards import bundle_packed

    bundle = load_bundle(bundle_dir)
    if not isinstance(bundle.manifest.get("textures"), dict):
        raise InputError(f"{bundle.path}: the bundle has no billboard textures to export")
    packed = bundle_packed(bundle)
    if len(bundle.grid) == 0:
        raise InputError(f"{bundle.path}: the bundle has no cells to export")
    if packed.n_views == 0:
        raise InputError(f"{bundle.path}: the bundle has no input views to take textures from")
    return bundle, packed


def _add_pages(scene: "_Scene", quads: dict, meshes: list, size: int) -> int:
    """Add the quads to ``scene`` as meshes of atlas pages (``_page_meshes``: up to
    MAX_ATLAS_SIDE square, one face a page); returns the number of pages.

    quads: ``_quads``' cell, face, tex; size M, the texture side in texels."""
    per_side = MAX_ATLAS_SIDE // (size + 2)
    for p, (chunk, positions, origin) in enumerate(meshes):
        atlas, cols = _atlas(_gutter_tiles(quads["tex"][chunk]), per_side)
        uv, indices = _quad_uv(len(positions) // 4, size, cols, atlas.shape[1], atlas.shape[0])
        face = quads["face"][chunk]
        scene.add_billboards(f"tree_face_{int(face[0])}_{p}", atlas, positions, uv, indices, origin,
                             {"quads": f"quad i (vertices 4i..4i+3) is quad {chunk.start} + i of "
                                       "extras.treecore.quad_cell"})
    return len(meshes)
