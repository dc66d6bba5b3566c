"""The browser side: the front page at /, the WebGL viewer of a job's bundle, its GLB export.

    GET /                                 upload page (photos folder + optional cameras, progress, links)
    GET /static/{name}                    the front page's script
    GET /viewer/static/{name}             the viewer's script (treecore/viewer/static)
    GET /jobs/{id}/viewer                 the viewer page of the job's bundle
    GET /jobs/{id}/viewer/data/{name}     its data (``treecore.viewer.data``: header, tables, atlases)
    GET /jobs/{id}/glb[?planes=&view_dependent=&height=]  the bundle as glTF 2.0 binary (made once, kept in the job)

The page and script files are public (no job data in them). Job routes need the bearer token
when ``TREECORE_API_TOKEN`` is set; since a browser cannot add a header to a link or an
``<img>``, the viewer and GLB routes also take it as ``?token=`` (the viewer passes it on).
"""
from __future__ import annotations

import logging
import secrets
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Optional

from fastapi import APIRouter, Depends, Query
from fastapi.responses import HTMLResponse, Response
from fastapi.security import HTTPAuthorizationCredentials

from treecore.errors import InputError
from treecore.export_gltf import MAX_HEIGHT_M, MAX_PLANES, MIN_HEIGHT_M
from treecore.params import MAX_LEVEL
from treecore.viewer.data import CONTENT_TYPES, ViewerData, index_html, static_file, viewer_data
from worker.jobs import JobStore
from worker.settings import Settings

from ..deps import _bearer, get_settings, get_store, job_record, require_token
from ..errors import ERROR_RESPONSES, ApiError
from ..files import FileResponse, gone, gone_if_deleted, job_deleted, make_job_file
from .jobs import _error_doc, _require_succeeded

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parents[1] / "static"
FRONT_FILES = ("front.js",)

router = APIRouter(tags=["viewer"], responses=ERROR_RESPONSES)


def token_or_query(token: Optional[str] = Query(None, description="the API token, for browser links"),
                   credentials: Optional[HTTPAuthorizationCredentials] = Depends(_bearer),
                   settings: Settings = Depends(get_settings)) -> None:
    """``require_token``, or the same token given as ``?token=``."""
    if settings.api_token is not None and token is not None:
        if secrets.compare_digest(token.encode(), settings.api_token.get_secret_value().encode()):
            return
    require_token(credentials, settings)


# --------------------------------------------------------------------------- pages
@router.get("/", response_class=HTMLResponse, include_in_schema=True)
def front_page():
    """The upload page: pick a folder of photos (and a cameras file), follow the job, open it."""
    return HTMLResponse((STATIC / "front.html").read_text())


@router.get("/static/{name}", include_in_schema=False)
def front_static(name: str):
    if name not in FRONT_FILES:
        raise ApiError(404, "not_found", f"no static file {name!r}")
    path = STATIC / name
    return FileResponse(path, media_type=CONTENT_TYPES.get(path.suffix, "application/octet-stream"))


@router.get("/viewer/static/{name}", include_in_schema=False)
def viewer_static(name: str):
    try:
        path = static_file(name)
    except InputError as exc:
        raise ApiError(404, "not_found", str(exc)) from None
    return FileResponse(path, media_type=CONTENT_TYPES.get(path.suffix, "application/octet-stream"))


# --------------------------------------------------------------------------- viewer data
class _Cache:
    """Viewer data of the last few bundles (keyed by folder and manifest time)."""

    def __init__(self, size: int = 4):
        self.size = size
        self.items: "OrderedDict[tuple, ViewerData]" = OrderedDict()
        self.lock = threading.Lock()
        self.building: dict = {}

    def get(self, folder: Path) -> ViewerData:
        manifest = folder / "manifest.json"
        key = (str(folder), manifest.stat().st_mtime_ns)
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
            lock = self.building.setdefault(key, threading.Lock())
        with lock:                          # one build per bundle, however many requests wait
            with self.lock:
                if key in self.items:
                    return self.items[key]
            data = viewer_data(folder)
            with self.lock:
                self.items[key] = data
                self.building.pop(key, None)
                while len(self.items) > self.size:
                    _, old = self.items.popitem(last=False)
                    old.close()
            return data


_cache = _Cache()


def _bundle_dir(record: dict, store: JobStore, what: str) -> Path:
    _require_succeeded(record, what)
    folder = store.job_dir(record["id"]) / "bundle"
    if not (folder / "manifest.json").is_file():
        raise ApiError(409, "not_finished", f"job {record['id']} has no bundle folder")
    return folder


@router.get("/jobs/{job_id}/viewer", response_class=HTMLResponse, dependencies=[Depends(token_or_query)],
            responses={200: {"content": {"text/html": {}}, "description": "the viewer page"},
                       **_error_doc((409, "the job has not succeeded"))})
def get_viewer(record: dict = Depends(job_record), store: JobStore = Depends(get_store)):
    """The interactive WebGL2 viewer of the job's bundle (URL parameters: docs/viewer.md)."""
    _bundle_dir(record, store, "viewer")
    job_id = record["id"]
    return HTMLResponse(index_html("/viewer/static/", f"/jobs/{job_id}/viewer/data/",
                                   title=f"treecore viewer: job {job_id}"))


@router.get("/jobs/{job_id}/viewer/data/{name:path}", dependencies=[Depends(token_or_query)],
            include_in_schema=False)
def get_viewer_data(name: str, record: dict = Depends(job_record), store: JobStore = Depends(get_store)):
    folder = _bundle_dir(record, store, "viewer")
    try:
        content, ctype = _cache.get(folder).file(name)
    except InputError as exc:
        raise ApiError(404, "not_found", str(exc)) from None
    if isinstance(content, bytes):
        return Response(content, media_type=ctype)
    return FileResponse(content, media_type=ctype)


@router.get("/jobs/{job_id}/glb", response_class=FileResponse, dependencies=[Depends(token_or_query)],
            responses={200: {"content": {"model/gltf-binary": {}}, "description": "glTF 2.0 binary"},
                       **_error_doc((409, "the job has not succeeded"))})
async def get_glb(record: dict = Depends(job_record), store: JobStore = Depends(get_store),
                  settings: Settings = Depends(get_settings),
                  planes: int = Query(2, ge=1, le=MAX_PLANES, description="planes of quads per cell, two "
                                                                          "faces each (treecore export --planes)"),
                  view_dependent: bool = Query(False, description="also carry every input view's textures "
                                                                  "in the extras (about 3x the file)"),
                  height: Optional[float] = Query(None, ge=MIN_HEIGHT_M, le=MAX_HEIGHT_M,
                                                  allow_inf_nan=False,
                                                  description="the tree's height in metres: the root node "
                                                              "scales it (treecore export --height)"),
                  lod: int = Query(0, ge=0, le=MAX_LEVEL, description="the level of detail: 0 the "
                                                                       "bundle's cells, K the K-th coarser "
                                                                       "(treecore export --lod)")):
    """The bundle as glTF 2.0 (.glb): billboard quads on 2 x ``planes`` faces (layout:
    docs/viewer.md). Made on the first request for each variant and kept in the job folder,
    one file per layout version (a job done before an upgrade gets the new layout)."""
    from treecore.export_gltf import EXTRAS_VERSION, export_glb

    folder = _bundle_dir(record, store, "GLB")
    height = None if height is None else round(height, 3)  # to the millimetre: one file a height
    variant = (f"p{planes}" + ("-vd" if view_dependent else "") + ("" if height is None else f"-h{height:.3f}")
               + ("" if lod == 0 else f"-l{lod}"))
    out = store.job_dir(record["id"]) / "exports" / f"tree.layout{EXTRAS_VERSION}.{variant}.glb"
    manifest = folder / "manifest.json"
    try:
        stale = not out.is_file() or out.stat().st_mtime_ns < manifest.stat().st_mtime_ns
    except FileNotFoundError:  # the job deleted since _bundle_dir looked (or the file evicted)
        if job_deleted(folder.parent):
            raise gone(record["id"]) from None
        stale = True
    if stale:  # made once however many ask at once
        await make_job_file(out, lambda: export_glb(folder, out, planes=planes, height=height, lod=lod,
                                                    view_dependent=view_dependent),
                            job_id=record["id"], store=store, settings=settings,
                            fresh=lambda: out.stat().st_mtime_ns >= manifest.stat().st_mtime_ns)
    name = f"tree-{record['id']}" + ("" if variant == "p2" else f"-{variant}")  # one name a variant
    return FileResponse(out, media_type="model/gltf-binary", headers={
        "Content-Disposition": f'attachment; filename="{name}.glb"'},
        missing=gone_if_deleted(folder.parent, record["id"]))
