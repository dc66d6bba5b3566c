"""Offline CPU rendering of a reconstructed tree."""
from .preview import MODES, over_background, render_bundle, render_preview
from .volume import render_volume
from .guide import guided
from .billboards import render_billboards, render_bundle_billboards

__all__ = ["MODES", "over_background", "render_bundle", "render_preview", "render_volume",
           "render_billboards", "render_bundle_billboards", "guided"]
