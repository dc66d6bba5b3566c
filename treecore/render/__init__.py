"""Offline CPU rendering of a reconstructed tree."""
from .volume import render_volume

__all__ = ["render_volume"]
