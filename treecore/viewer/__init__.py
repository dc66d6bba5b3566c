"""The interactive WebGL2 viewer of a bundle (docs/viewer.md): static page + JS, its data, a server."""
from .data import ViewerData, index_html, static_file, viewer_data
from .server import ViewerServer, make_server, serve

__all__ = ["ViewerData", "ViewerServer", "index_html", "make_server", "serve", "static_file",
           "viewer_data"]
