"""Opacity estimation on the recursive grid (paper §5)."""
from .api import Reconstruction, ViewImages, initialise, reconstruct

__all__ = ["Reconstruction", "ViewImages", "initialise", "reconstruct"]
