"""Texture packing (paper §6): alpha apart from RGB, disjoint RGB textures share a slot."""
from .api import Packed, pack, read_packed, unpack, write_packed

__all__ = ["Packed", "pack", "read_packed", "unpack", "write_packed"]
