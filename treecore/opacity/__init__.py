"""Opacity estimation on the recursive grid (paper §5)."""
from .api import Reconstruction, ViewImages, initialise, reconstruct, views_without_foreground

__all__ = ["Reconstruction", "ViewImages", "initialise", "reconstruct", "views_without_foreground"]
