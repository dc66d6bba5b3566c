"""Ray traversal of the recursive grid (paper §5, App. A)."""
from .api import RayCrossings, pixel_weights, trace_rays

__all__ = ["RayCrossings", "pixel_weights", "trace_rays"]
