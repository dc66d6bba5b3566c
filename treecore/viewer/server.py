"""A small local HTTP server for one bundle and the viewer (``treecore view BUNDLE``).

Standard library only (treecore does not depend on a web framework). Routes:

    GET /                 the viewer page (URL parameters: docs/viewer.md)
    GET /static/<file>    the viewer's static files (viewer.js)
    GET /data/<file>      the bundle's viewer data (header.json, level_<k>.bin, tex/<k>/<page>.png)
    GET /bundle.glb       the glTF 2.0 export of the bundle (made on first request)

The service mirrors these under ``/jobs/{id}/viewer`` (``service/routers/viewer.py``).
"""
from __future__ import annotations

import logging
import tempfile
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Optional, Union
from urllib.parse import unquote, urlsplit

from ..errors import InputError
from .data import CONTENT_TYPES, ViewerData, index_html, static_file, viewer_data

log = logging.getLogger(__name__)


class _Handler(BaseHTTPRequestHandler):
    server: "ViewerServer"

    def log_message(self, fmt, *args):  # route the access log through logging, not stderr
        log.debug("%s " + fmt, self.address_string(), *args)

    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _error(self, status: int, message: str) -> None:
        import json
        self._send(status, json.dumps({"error": {"code": HTTPStatus(status).phrase.lower().replace(" ", "_"),
                                                 "message": message}}).encode(), "application/json")

    def do_HEAD(self):
        self.do_GET()

    def do_GET(self):
        path = unquote(urlsplit(self.path).path)
        try:
            if path in ("/", "/index.html"):
                self._send(200, index_html("/static/", "/data/",
                                           title=f"treecore viewer: {self.server.bundle_dir.name}"),
                           CONTENT_TYPES[".html"])
            elif path.startswith("/static/"):
                f = static_file(path[len("/static/"):])
                self._send(200, f.read_bytes(), CONTENT_TYPES.get(f.suffix, "application/octet-stream"))
            elif path.startswith("/data/"):
                content, ctype = self.server.data().file(path[len("/data/"):])
                body = content if isinstance(content, bytes) else Path(content).read_bytes()
                self._send(200, body, ctype)
            elif path == "/bundle.glb":
                self._send(200, self.server.glb().read_bytes(), "model/gltf-binary")
            elif path == "/favicon.ico":
                self._send(204, b"", "image/x-icon")
            else:
                self._error(404, f"no such page {path!r}")
        except InputError as exc:
            self._error(404, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as exc:  # one bad request must not stop the server
            log.exception("viewer server: %s failed", path)
            self._error(500, f"{type(exc).__name__}: {exc}")


class ViewerServer(ThreadingHTTPServer):
    """Serves one bundle; ``url`` is the viewer's address. Close with ``shutdown()`` + ``server_close()``."""

    daemon_threads = True

    def __init__(self, bundle_dir: Union[str, Path], host: str = "127.0.0.1", port: int = 8000, *,
                 lod: bool = True):
        self.bundle_dir = Path(bundle_dir).resolve()
        self._data: Optional[ViewerData] = None
        self._glb: Optional[Path] = None
        self._tmp = Path(tempfile.mkdtemp(prefix="treecore-view-"))
        self._lock = threading.Lock()
        self._data = viewer_data(self.bundle_dir, lod=lod)   # fail early on a bad bundle
        super().__init__((host, port), _Handler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"

    def data(self) -> ViewerData:
        return self._data

    def glb(self) -> Path:
        with self._lock:
            if self._glb is None:
                from ..export_gltf import export_glb
                out = self._tmp / "bundle.glb"
                export_glb(self.bundle_dir, out)
                self._glb = out
            return self._glb

    def server_close(self) -> None:
        super().server_close()
        if self._data is not None:
            self._data.close()
        import shutil
        shutil.rmtree(self._tmp, ignore_errors=True)


def make_server(bundle_dir: Union[str, Path], port: int = 8000, host: str = "127.0.0.1", *,
                lod: bool = True) -> ViewerServer:
    """A viewer server bound to ``host:port`` (port 0: any free port), not yet serving.

    lod : serve the bundle's levels of detail (built in memory when the bundle has none).

    Raises InputError when the folder is not a bundle with textures, OSError when the port is taken.
    """
    return ViewerServer(bundle_dir, host, port, lod=lod)


def serve(bundle_dir: Union[str, Path], port: int = 8000, host: str = "127.0.0.1", *,
          lod: bool = True, ready=None) -> None:
    """Serve ``bundle_dir`` and the viewer until interrupted. ``ready(url)`` is called once listening."""
    server = make_server(bundle_dir, port, host, lod=lod)
    try:
        if ready is not None:
            ready(server.url)
        server.serve_forever()
    finally:
        server.server_close()
