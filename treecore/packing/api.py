"""Texture packing (paper §6): alpha dissociated from RGB, disjoint RGB textures share a slot.

Every non-empty texture keeps its own alpha slot (M x M, one channel). Its RGB is needed
only where its alpha is > 0 (its *support*), so textures with pairwise disjoint supports
can share one RGB slot, each texel holding the RGB of the one texture that uses it. The
paper pairs two textures per slot; here any number may share one: greedy first fit,
largest supports first, over a window of open slots that goes round all of them (the
paper's greedy pairing is the special case of at most two, ``max_per_slot=2``). Textures
with no texel of alpha > 0 get no slot at all (table -1); invisible (cell, view) pairs
neither. Figures of the synthetic tree: README, Benchmarks.

On disk (``write_packed``) the slots are tiled into atlas pages of at most
``MAX_ATLAS_SIDE`` pixels: ``rgb_<p>.png`` (8-bit RGB) and ``alpha_<p>.png`` (8-bit grey),
slot k at page k // per_page, row (k % per_page) // columns, column k % columns. The
packing table goes into the manifest entry ``write_packed`` returns (``table.rgb_slot``,
one row per view, one code per cell; see ``table_codes``). Bundles of format version 1 kept
it in ``packing.npz`` beside the atlases; ``read_packed`` reads both.
"""
from __future__ import annotations

import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

import numpy as np

from .._threads import over_range
from ..billboard.api import Textures, occlusion_flags, working_scales
from ..errors import DAMAGED_NPZ, InputError
from ..imageio import read_image, write_image
from ..paths import is_plain_name, path_in
from . import _kernels

log = logging.getLogger(__name__)

MAX_ATLAS_SIDE = 4096
"""Largest atlas page side, pixels (what every WebGL implementation accepts)."""
TABLE_FILE = "packing.npz"
"""Where format version 1 kept the table (read only)."""
FORMAT_VERSION = 2
NO_TEXELS, UNSEEN, HIDDEN = -1, -2, -3
"""Table codes of a (view, cell) pair without a texture: the view sees the cell but no texel
has alpha > 0; the view cannot see it (outside its frame or behind it); its texture was
dropped as hidden in that view (``Textures.occluded``)."""
CODE_LEGEND = {">= 0": "RGB slot; the alpha slot is the entry's rank among those >= 0, row-major",
               str(NO_TEXELS): "seen, no texel with alpha > 0", str(UNSEEN): "outside the view or behind it",
               str(HIDDEN): "hidden in that view, texture dropped"}


@dataclass
class Packed:
    """Packed billboard textures.

    rgb : np.ndarray [shape=(n_rgb, M, M, 3), dtype=uint8]: RGB slots (the RGB atlas)
    alpha : np.ndarray [shape=(n_alpha, M, M), dtype=uint8]: alpha slots (the alpha atlas)
    rgb_slot : np.ndarray [shape=(n_views, m), dtype=int32]: RGB slot of each texture, -1 for none
    alpha_slot : np.ndarray [shape=(n_views, m), dtype=int32]: alpha slot, -1 for none
        (invisible, or visible but with no texel of alpha > 0)
    valid : np.ndarray [shape=(n_views, m), dtype=bool]: as Textures.valid
    mode : the texture mode ("paper" | "naive")
    stats : packing figures (slots, seconds, ...)
    billboard : the billboard edge rule of the textures ("cell" | "area", see Textures)
    occluded : np.ndarray [shape=(n_views, m), dtype=bool] or None: as Textures.occluded
        (textures dropped as hidden in their own view); counted in the unpacked size, which is
        that of every texture §6 makes
    working_scale : np.ndarray [shape=(n_views,), dtype=float64] or None: as
        Textures.working_scale (None: unknown, NaN)
    """

    rgb: np.ndarray
    alpha: np.ndarray
    rgb_slot: np.ndarray
    alpha_slot: np.ndarray
    valid: np.ndarray
    mode: str = "paper"
    stats: dict | None = None
    billboard: str = "cell"
    occluded: Optional[np.ndarray] = None
    working_scale: Optional[np.ndarray] = None

    def __post_init__(self):
        shape = np.shape(self.valid)
        for name in ("rgb_slot", "alpha_slot"):  # the kernels index the atlases by them unchecked
            if np.shape(getattr(self, name)) != shape:
                raise InputError(f"packed textures: {name} is {np.shape(getattr(self, name))}, valid {shape}")
        if np.max(self.rgb_slot, initial=-1) >= len(self.rgb) or \
                np.max(self.alpha_slot, initial=-1) >= len(self.alpha) or \
                min(np.min(self.rgb_slot, initial=-1), np.min(self.alpha_slot, initial=-1)) < -1:
            raise InputError(f"packed textures: the packing table points outside the atlases "
                             f"({len(self.rgb)} RGB and {len(self.alpha)} alpha slots; -1: none)")
        if not np.array_equal(np.asarray(self.rgb_slot) >= 0, np.asarray(self.alpha_slot) >= 0):
            raise InputError("packed textures: a texture has an RGB slot without an alpha slot, "
                             "or the other way round")
        self.occluded = occlusion_flags(self.occluded, shape)
        self.working_scale = working_scales(self.working_scale, int(shape[0]))

    @property
    def size(self) -> int:
        return int(self.alpha.shape[1]) if self.alpha.ndim == 3 else 0

    @property
    def n_views(self) -> int:
        return int(self.valid.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.valid.shape[1])

    @property
    def nbytes(self) -> int:
        """Texel bytes of the two atlases."""
        return int(self.rgb.nbytes + self.alpha.nbytes)

    @property
    def unpacked_nbytes(self) -> int:
        """Bytes of every texture §6 makes (valid ones and occluded ones) as unpacked RGBA."""
        return (int(self.valid.sum()) + int(self.occluded.sum())) * self.size * self.size * 4

    @property
    def packed_fraction(self) -> float:
        """Packed bytes / unpacked bytes (atlas texels only; the paper reports about 0.45)."""
        return self.nbytes / max(self.unpacked_nbytes, 1)

    @property
    def sharing_fraction(self) -> float:
        """Packed bytes / bytes of the kept (valid) textures: what slot sharing alone saves."""
        return self.nbytes / max(int(self.valid.sum()) * self.size * self.size * 4, 1)


SCAN_BUDGET = 8e8
"""Default window: about this many slot tests in all (window = budget / textures, clamped to
[256, 16384]): about a second whatever the number of textures."""


def pack(textures: Textures, *, window: Optional[int] = None,
         order: Literal["size", "view"] = "size", max_per_slot: int = 0) -> Packed:
    """Pack textures into an RGB atlas and an alpha atlas.

    Parameters
    ----------
    textures : Textures, rgba [shape=(n_views, m, M, M, 4), uint8], valid [shape=(n_views, m)]
    window : open slots tried per texture (more: tighter and slower); None: SCAN_BUDGET
    order : "size": largest supports first (first-fit decreasing); "view": view by view,
        front to back, as generated
    max_per_slot : 0 for any number of textures per RGB slot; 2 is the paper's pairing

    Returns
    -------
    Packed; ``unpack(pack(t))`` equals ``t`` on every texel with alpha > 0, and in alpha everywhere.
    """
    start = time.perf_counter()
    rgba, valid = _check_pack_args(textures, window, order, max_per_slot)
    n_views, m, size = rgba.shape[0], rgba.shape[1], rgba.shape[2]
    mm = size * size
    flat = rgba.reshape(n_views * m, mm, 4)
    alpha = np.ascontiguousarray(flat[:, :, 3])
    alpha[~valid.reshape(-1)] = 0                      # an invalid texture holds nothing
    masks, count = _supports(alpha)
    used = np.flatnonzero(count > 0)                   # textures that need slots
    n_used = len(used)
    if window is None:
        window = int(np.clip(SCAN_BUDGET / max(n_used, 1), 256, 16384))
    alpha_slot = np.full(n_views * m, -1, np.int32)
    alpha_slot[used] = np.arange(n_used, dtype=np.int32)
    slot_of, n_rgb = _rgb_slots(masks[used], count[used], order, window, mm, max_per_slot)
    rgb_slot = np.full(n_views * m, -1, np.int32)
    rgb_slot[used] = slot_of
    # fill the atlases: texel x of texture k goes to slot rgb_slot[k] where its alpha > 0
    # (a kernel: index arrays of every texel would take 16 bytes each, 27 GiB at level 5)
    rgb_atlas = np.zeros((n_rgb, mm, 3), np.uint8)
    alpha_atlas = np.ascontiguousarray(alpha[used])
    _kernels._fill_rgb(np.ascontiguousarray(flat), used.astype(np.int64), slot_of, rgb_atlas)
    packed = Packed(rgb=rgb_atlas.reshape(n_rgb, size, size, 3),
                    alpha=alpha_atlas.reshape(n_used, size, size),
                    rgb_slot=rgb_slot.reshape(n_views, m), alpha_slot=alpha_slot.reshape(n_views, m),
                    valid=valid.copy(), mode=getattr(textures, "mode", "paper"),
                    billboard=getattr(textures, "billboard", "cell"),
                    occluded=np.array(textures.occluded, bool),
                    working_scale=getattr(textures, "working_scale", None))
    packed.stats = {"textures_valid": int(valid.sum()), "textures_occluded": int(packed.occluded.sum()),
                    "textures_with_texels": n_used,
                    "rgb_slots": n_rgb, "alpha_slots": n_used,
                    "textures_per_rgb_slot": round(n_used / max(n_rgb, 1), 3), "window": int(window),
                    "packed_fraction": round(packed.packed_fraction, 4),
                    "sharing_fraction": round(packed.sharing_fraction, 4),
                    "seconds": round(time.perf_counter() - start, 4)}
    log.info("packed %d textures (%d with texels, %d more dropped as occluded) into %d RGB + %d "
             "alpha slots: %.1f%% of %d bytes", int(valid.sum()), n_used, packed.stats["textures_occluded"], n_rgb,
             n_used, 100 * packed.packed_fraction, packed.unpacked_nbytes)
    return packed


def _check_pack_args(textures: Textures, window: Optional[int], order: str,
                     max_per_slot: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgba [shape=(n_views, m, M, M, 4), uint8], valid [shape=(n_views, m), bool]) of
    ``textures``; InputError naming the first argument out of its range."""
    rgba = np.asarray(textures.rgba)
    if rgba.dtype != np.uint8 or rgba.ndim != 5 or rgba.shape[4] != 4 or rgba.shape[2] != rgba.shape[3]:
        raise InputError(f"textures.rgba must be uint8 (n_views, m, M, M, 4), got {rgba.dtype} {rgba.shape}")
    valid = np.asarray(textures.valid, bool)
    if valid.shape != rgba.shape[:2]:
        raise InputError(f"textures.valid has shape {valid.shape}, expected {rgba.shape[:2]}")
    if window is not None and window < 1:
        raise InputError(f"window must be >= 1, got {window}")
    if order not in ("size", "view"):
        raise InputError(f"unknown order {order!r}; one of size, view")
    if max_per_slot < 0 or max_per_slot == 1:
        raise InputError(f"max_per_slot must be 0 (any) or >= 2, got {max_per_slot}")
    return rgba, valid


def _supports(alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each texture's support (its texels with alpha > 0): alpha [shape=(k, M*M), uint8] ->
    (bit masks [shape=(k, ceil(M*M / 64)), uint64], texel counts [shape=(k,), int64])."""
    masks = np.zeros((len(alpha), (alpha.shape[1] + 63) // 64), np.uint64)
    count = np.zeros(len(alpha), np.int64)
    if len(alpha):
        over_range(_kernels._support_masks, len(alpha), alpha, masks, count)
    return masks, count


def _rgb_slots(masks: np.ndarray, count: np.ndarray, order: str, window: int, full_bits: int,
               max_per_slot: int) -> tuple[np.ndarray, int]:
    """First-fit of the supports into RGB slots whose supports do not intersect: (slot of each
    texture [shape=(k,), int32], number of slots). ``order`` "size" visits the largest
    supports first, "view" in the given order; ``window`` open slots are tried per texture."""
    n = len(count)
    if order == "size":
        visit = np.argsort(-count, kind="stable").astype(np.int64)
    else:
        visit = np.arange(n, dtype=np.int64)
    slot_of = np.zeros(n, np.int32)
    if n == 0:
        return slot_of, 0
    scratch = np.zeros((n, masks.shape[1]), np.uint64)
    n_rgb = int(_kernels._first_fit(np.ascontiguousarray(masks), np.ascontiguousarray(count), visit,
                                    int(window), full_bits, int(max_per_slot), slot_of, scratch))
    return slot_of, n_rgb


def unpack(packed: Packed) -> Textures:
    """The textures back: rgba [shape=(n_views, m, M, M, 4), uint8], RGB 0 where alpha is 0."""
    size = packed.size
    n_views, m = packed.n_views, packed.n_cells
    mm = size * size
    out = np.zeros((n_views * m, mm, 4), np.uint8)
    a_slot = packed.alpha_slot.reshape(-1)
    r_slot = packed.rgb_slot.reshape(-1)
    if len(a_slot):
        _kernels._unpack_rgba(np.ascontiguousarray(packed.rgb.reshape(-1, mm, 3)),
                              np.ascontiguousarray(packed.alpha.reshape(-1, mm)),
                              np.ascontiguousarray(r_slot, np.int32), np.ascontiguousarray(a_slot, np.int32),
                              out)
    return Textures(out.reshape(n_views, m, size, size, 4), packed.valid.copy(), packed.mode,
                    billboard=packed.billboard, occluded=packed.occluded.copy(),
                    working_scale=packed.working_scale.copy())


# ---------------------------------------------------------------------------- files
def _layout(n_slots: int, size: int) -> dict:
    cols_max = max(1, MAX_ATLAS_SIDE // size)
    columns = int(min(cols_max, max(1, math.ceil(math.sqrt(max(n_slots, 1))))))
    rows_per_page = cols_max
    return {"slots": int(n_slots), "columns": columns, "rows_per_page": rows_per_page,
            "per_page": columns * rows_per_page}


def _tile(slots: np.ndarray, layout: dict) -> list[np.ndarray]:
    """(n, M, M, c) slots -> atlas pages (h, w, c), slot order row-major."""
    n, size = slots.shape[0], slots.shape[1]
    c = slots.shape[3]
    cols, per_page = layout["columns"], layout["per_page"]
    pages = []
    for p0 in range(0, max(n, 1), per_page):
        chunk = slots[p0:p0 + per_page]
        rows = max(1, math.ceil(len(chunk) / cols))
        padded = np.zeros((rows * cols, size, size, c), np.uint8)
        padded[:len(chunk)] = chunk
        page = padded.reshape(rows, cols, size, size, c).transpose(0, 2, 1, 3, 4)
        pages.append(np.ascontiguousarray(page.reshape(rows * size, cols * size, c)))
    return pages


def _untile(pages: list[np.ndarray], layout: dict, size: int, c: int) -> np.ndarray:
    """The slots [shape=(n, M, M, c), uint8] of atlas pages laid out as ``_atlas_layouts``
    reads them (each page's height a multiple of M, its width columns x M)."""
    n, cols = layout["slots"], layout["columns"]
    out = []
    for page in pages:
        rows = page.shape[0] // size
        s = page.reshape(rows, size, cols, size, c).transpose(0, 2, 1, 3, 4).reshape(-1, size, size, c)
        out.append(s)
    allslots = np.concatenate(out) if out else np.zeros((0, size, size, c), np.uint8)
    return np.ascontiguousarray(allslots[:n])


def write_packed(packed: Packed, folder: str | Path) -> dict:
    """Write the atlases as PNG pages into ``folder``.

    Returns the manifest entry: file names (relative to ``folder``), layout, texture size,
    counts, packed_fraction and the packing table (``table_codes``). The alpha atlas is
    written in the table's row-major order of textures. Pass the entry to ``read_packed``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    size = packed.size
    codes = table_codes(packed)
    entry = {"format_version": FORMAT_VERSION, "texture_size": size, "mode": packed.mode,
             "billboard": packed.billboard,
             "n_views": packed.n_views, "n_cells": packed.n_cells,
             "packed_fraction": round(packed.packed_fraction, 6),
             "sharing_fraction": round(packed.sharing_fraction, 6),
             "packed_bytes": packed.nbytes, "unpacked_bytes": packed.unpacked_nbytes,
             "textures_occluded": int(packed.occluded.sum()),
             "working_scale": [None if np.isnan(v) else round(float(v), 6) for v in packed.working_scale]}
    pages = []
    for name, slots in (("rgb", packed.rgb), ("alpha", _alpha_in_table_order(packed)[..., None])):
        layout = _layout(len(slots), size)
        files = []
        if len(slots):
            for p, page in enumerate(_tile(slots, layout)):
                files.append(f"{name}_{p}.png")
                pages.append((folder / files[-1], page))
        entry[name] = {**layout, "files": files}
    # PNG encoding dominates packing; OpenImageIO releases the GIL, so pages encode in parallel
    with ThreadPoolExecutor(max_workers=max(1, min(len(pages), os.cpu_count() or 1))) as pool:
        list(pool.map(lambda item: write_image(*item), pages))
    entry["table"] = {"codes": CODE_LEGEND, "rgb_slot": codes}
    return entry


def table_codes(packed: Packed) -> np.ndarray:
    """The packing table: [shape=(n_views, m), dtype=int32], per (view, cell) the texture's
    RGB slot (>= 0; its alpha slot is its rank among the entries >= 0 in row-major order), or
    NO_TEXELS, UNSEEN or HIDDEN."""
    has = packed.alpha_slot >= 0
    if not np.array_equal(has, packed.rgb_slot >= 0) or (has & ~packed.valid).any() \
            or (packed.occluded & packed.valid).any():
        raise ValueError("packed textures break the table's rules: a texture has an alpha slot iff "
                         "it has an RGB slot, only valid pairs have one, hidden pairs are not valid")
    codes = np.where(packed.valid, NO_TEXELS, np.where(packed.occluded, HIDDEN, UNSEEN)).astype(np.int32)
    codes[has] = packed.rgb_slot[has]
    return codes


def _from_codes(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """rgb_slot, alpha_slot (int32), valid, occluded (bool), all (n_views, m), of a table."""
    has = codes >= 0
    alpha_slot = np.full(codes.shape, -1, np.int32)
    alpha_slot[has] = np.arange(int(has.sum()), dtype=np.int32)
    return (np.where(has, codes, -1).astype(np.int32), alpha_slot,
            has | (codes == NO_TEXELS), codes == HIDDEN)


def _alpha_in_table_order(packed: Packed) -> np.ndarray:
    """The alpha slots [shape=(n_textures, M, M), uint8] as the table numbers them."""
    order = packed.alpha_slot[packed.alpha_slot >= 0]
    if np.array_equal(order, np.arange(len(packed.alpha))):
        return packed.alpha
    return packed.alpha[order]


def read_packed(folder: str | Path, table: dict, *, root: str | Path | None = None,
                where: Optional[str] = None) -> Packed:
    """Read what ``write_packed`` wrote; ``table`` is the entry it returned (from the manifest).

    root : the folder that no file the entry names may leave (a bundle's; default ``folder``)
    where : what messages call the entry (default ``folder``; a bundle's: ``entry_name``)

    Raises InputError when a file is missing or disagrees with the entry, or when the entry
    names a file that is not a plain file name in ``folder`` or whose links lead out of
    ``root`` (``atlas_pages``).
    """
    folder = Path(folder)
    root = folder if root is None else Path(root)
    where = str(folder) if where is None else where
    size, layouts = _checked_layouts(table, where)
    paths = _page_paths(folder, layouts, root, where)
    if isinstance(table.get("table"), str):  # format version 1: the table in a file beside the atlases
        _file_in(folder, table["table"], root, f"{where}.table")
    try:
        rgb_slot, alpha_slot, valid, occluded = _read_table(folder, table)
    except (*DAMAGED_NPZ, TypeError) as exc:
        raise InputError(f"{where}: unreadable packing table ({exc})") from None
    files = [path for name in ("rgb", "alpha") for path in paths[name]]
    with ThreadPoolExecutor(max_workers=max(1, min(len(files), os.cpu_count() or 1))) as pool:
        decoded = dict(zip(files, pool.map(lambda f: read_image(f, uint8=True), files)))
    slots = {}
    for name, c in (("rgb", 3), ("alpha", 1)):
        info = layouts[name]
        pages = []
        for path in paths[name]:
            img = decoded[path]
            if img.shape[2] < c:
                raise InputError(f"{path}: {img.shape[2]} channel(s), expected {c}")
            if img.shape[0] % size or img.shape[1] != info["columns"] * size:
                raise InputError(f"{path}: {img.shape[1]}x{img.shape[0]} px is not "
                                 f"{info['columns']} columns of {size} px textures (the table's layout)")
            pages.append(np.ascontiguousarray(img[:, :, :c]))
        s = _untile(pages, info, size, c) if pages else np.zeros((0, size, size, c), np.uint8)
        if len(s) != info["slots"]:
            raise InputError(f"{folder}: {name} atlas holds {len(s)} slots, the table says {info['slots']}")
        slots[name] = s
    scales = table.get("working_scale")  # absent in bundles written before them: unknown, NaN
    if scales is not None and not isinstance(scales, list):
        raise InputError(f"{where}: working_scale must be a list, got {type(scales).__name__}")
    try:  # Packed checks the table against the atlases, and the working scales
        return Packed(rgb=slots["rgb"], alpha=np.ascontiguousarray(slots["alpha"][..., 0]),
                      rgb_slot=rgb_slot.astype(np.int32), alpha_slot=alpha_slot.astype(np.int32),
                      valid=valid.astype(bool), mode=str(table.get("mode", "paper")),
                      billboard=str(table.get("billboard", "cell")), occluded=occluded,
                      working_scale=scales)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def entry_name(root: str | Path, key: str) -> str:
    """How messages name the manifest entry ``key`` of the bundle ``root``:
    ``"<root>/manifest.json: <key>"`` (``key`` e.g. "textures", "lod.levels[1].textures")."""
    return f"{Path(root) / 'manifest.json'}: {key}"


def textures_key(level: int) -> str:
    """The manifest key of a bundle's textures entry at level of detail ``level``: 0 the
    bundle's own (``textures``), k the k-th coarser (``lod.levels[k].textures``)."""
    return "textures" if level == 0 else f"lod.levels[{level}].textures"


def bundle_atlas_pages(root: str | Path, entry: dict, key: str) -> dict[str, list[Path]]:
    """``atlas_pages`` of the textures entry ``key`` (``textures_key``) of the bundle
    ``root``: its folder and files confined to the bundle, errors naming the entry."""
    return atlas_pages(atlas_folder(root, entry, key), entry, root=root, where=entry_name(root, key))


def read_bundle_packed(root: str | Path, entry: dict, key: str) -> Packed:
    """``read_packed`` of the textures entry ``key`` (``textures_key``) of the bundle
    ``root``: its folder and files confined to the bundle, errors naming the entry."""
    return read_packed(atlas_folder(root, entry, key), entry, root=root, where=entry_name(root, key))


def atlas_folder(root: str | Path, entry: dict, key: str) -> Path:
    """The atlas folder of the textures entry ``key`` of the bundle ``root``: ``root /
    entry["folder"]`` ("textures" when absent); InputError naming the bundle's manifest, the
    entry and the name unless it is a folder in the bundle (``paths.path_in``), or the entry
    when it is not an object."""
    if not isinstance(entry, dict):
        raise InputError(f"{entry_name(root, key)} must be an object, got {type(entry).__name__}")
    return path_in(Path(root), entry.get("folder", "textures"), f"{entry_name(root, key)}.folder")


def atlas_pages(folder: str | Path, table: dict, *, root: str | Path | None = None,
                where: Optional[str] = None) -> dict[str, list[Path]]:
    """The atlas pages of a ``write_packed`` entry: {"rgb" | "alpha": [Path]} in ``folder``,
    in the entry's order.

    Raises InputError (naming ``where``, as ``read_packed``) for a name that is not a plain
    file name (a separator, '.' or '..') or whose file, links resolved, lies outside ``root``
    (default ``folder``), and for an entry ``read_packed`` could not read.
    """
    folder = Path(folder)
    where = str(folder) if where is None else where
    _, layouts = _checked_layouts(table, where)
    return _page_paths(folder, layouts, folder if root is None else Path(root), where)


def _checked_layouts(table: dict, where: str) -> tuple[int, dict]:
    """``_atlas_layouts(table)``; InputError ``"<where>: unreadable packing table (...)"``."""
    try:
        return _atlas_layouts(table)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{where}: unreadable packing table ({exc})") from None


def _page_paths(folder: Path, layouts: dict, root: Path, where: str) -> dict[str, list[Path]]:
    """{"rgb" | "alpha": [Path]}: the page files of ``_atlas_layouts``' entries, each checked
    by ``_file_in``."""
    return {name: [_file_in(folder, fname, root, f"{where}.{name}.files[{k}]")
                   for k, fname in enumerate(layouts[name]["files"])]
            for name in ("rgb", "alpha")}


def _file_in(folder: Path, name: str, root: Path, where: str) -> Path:
    """``folder / name``; InputError ``"<where> '<name>' ..."`` unless ``name`` is a plain
    file name (``paths.is_plain_name``) and that file, links resolved, lies in ``root``."""
    if not is_plain_name(name):
        raise InputError(f"{where} {repr(name)[:120]} is not a plain file name (of a file in {folder})")
    return path_in(folder, name, where, root=root)


def _atlas_layouts(table: dict) -> tuple[int, dict]:
    """(texture size M, {"rgb"|"alpha": {"files": [str], "columns", "per_page", "slots": int}}) of a
    manifest entry; ValueError or TypeError when a field is missing or out of its range (an
    atlas absent from the entry holds no slot)."""
    size = int(table["texture_size"])
    if not 1 <= size <= 64:
        raise ValueError(f"texture_size must be in 1 .. 64, got {size}")
    layouts = {}
    for name in ("rgb", "alpha"):
        info = table.get(name) or {}
        if not isinstance(info, dict):
            raise TypeError(f"{name} must be an object, got {type(info).__name__}")
        files = info.get("files", [])
        if not isinstance(files, list) or not all(isinstance(f, str) and f for f in files):
            raise TypeError(f"{name}.files must be a list of file names")
        columns = int(info["columns"] if files else info.get("columns", 1))
        per_page = int(info["per_page"] if files else info.get("per_page", 1))
        slots = int(info.get("slots", 0))
        if columns < 1 or per_page < 1 or slots < 0:
            raise ValueError(f"{name}: columns and per_page must be >= 1 and slots >= 0, got "
                             f"{columns}, {per_page}, {slots}")
        layouts[name] = {"files": files, "columns": columns, "per_page": per_page, "slots": slots}
    return size, layouts


def _read_table(folder: Path, entry: dict) -> tuple:
    """rgb_slot, alpha_slot, valid, occluded (None: absent) of a manifest entry: its inline
    table, or the ``packing.npz`` it names (format version 1)."""
    table = entry.get("table", TABLE_FILE)
    if isinstance(table, str):
        with np.load(folder / table) as f:
            return (f["rgb_slot"], f["alpha_slot"], f["valid"],
                    f["occluded"] if "occluded" in f.files else None)
    codes = np.asarray(table["rgb_slot"])
    shape = (int(entry["n_views"]), int(entry["n_cells"]))
    if codes.size == 0 and shape[0] * shape[1] == 0:
        codes = codes.reshape(shape).astype(np.int32)
    if codes.dtype.kind not in "iu" or codes.shape != shape:
        raise ValueError(f"table.rgb_slot must be {shape[0]} rows of {shape[1]} integers, "
                         f"got {codes.dtype} {codes.shape}")
    if codes.min(initial=0) < HIDDEN or codes.max(initial=0) > np.iinfo(np.int32).max:
        raise ValueError(f"table.rgb_slot holds a code outside [{HIDDEN}, int32]")
    return _from_codes(codes.astype(np.int32))
