"""Offline CPU rendering of a reconstructed tree."""
from .preview import MODES, over_background, render_bundle, render_preview
from .volume import render_volume

__all__ = ["MODES", "over_background", "render_bundle", "render_preview", "render_volume"]
