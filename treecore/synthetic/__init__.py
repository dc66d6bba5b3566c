"""Synthetic trees rendered as photo sets: the ground truth of tests, benchmarks and the demo."""
from .api import (
    FOV_X_RAD,
    SUN_DIR,
    Tree,
    make_tree,
    render_views,
    ring_cameras,
    write_photoset,
)

__all__ = ["FOV_X_RAD", "SUN_DIR", "Tree", "make_tree", "render_views", "ring_cameras",
           "write_photoset"]
