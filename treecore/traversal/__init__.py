"""Ray traversal of the recursive grid (paper §5, App. A)."""
from .api import RayCrossings, pixel_weights, trace_rays, walk_tables

__all__ = ["RayCrossings", "pixel_weights", "trace_rays", "walk_tables"]
