"""Billboard texture generation (paper §6): one M x M RGBA texture per (cell, view)."""
from .api import Textures, ViewTextures, generate_textures, generate_view_textures, texture_options

__all__ = ["Textures", "ViewTextures", "generate_textures", "generate_view_textures", "texture_options"]
