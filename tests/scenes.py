"""Test photos with exact alpha: a procedural tree composited over a sky or a sheet.

Used by tests/test_matting.py and benchmarks/bench_matting.py (``from tests.scenes import``). The tree is ``treecore.synthetic``'s ray-traced tree; :func:`procedural_tree`
(recursive branches and leaf clusters drawn 4x supersampled, so that twigs and leaf edges
get fractional coverage) stands in where that package is missing.

Compositing is done in the image encoding (8-bit sRGB values), as the matting assumes:
``photo = alpha * fg + (1 - alpha) * background + noise``, then quantised to 8 bits.
"""
from __future__ import annotations

import cv2
import numpy as np


def procedural_tree(width: int, height: int, seed: int = 0, *, supersample: int = 4
                    ) -> tuple[np.ndarray, np.ndarray]:
    """A tree-like RGBA: trunk, recursive branches, clusters of leaves.

    Returns
    -------
    fg : np.ndarray [shape=(height, width, 3), dtype=float32, range [0, 1]] straight colour
    alpha : np.ndarray [shape=(height, width), dtype=float32, range [0, 1]] exact coverage
    """
    rng = np.random.default_rng(seed)
    s = supersample
    W, H = width * s, height * s
    premul = np.zeros((H, W, 3), np.float32)
    cover = np.zeros((H, W), np.float32)
    unit = min(W, H)

    def line(p, q, thick, colour):
        cv2.line(premul, p, q, tuple(float(v) for v in colour), thick, cv2.LINE_8)
        cv2.line(cover, p, q, 1.0, thick, cv2.LINE_8)

    def ellipse(c, axes, angle, colour):
        cv2.ellipse(premul, c, axes, angle, 0, 360, tuple(float(v) for v in colour), -1)
        cv2.ellipse(cover, c, axes, angle, 0, 360, 1.0, -1)

    leaves = []

    def branch(x, y, angle, length, thick, depth):
        x2, y2 = x + length * np.cos(angle), y - length * np.sin(angle)
        bark = np.array([0.32, 0.22, 0.13]) * rng.uniform(0.7, 1.2)
        line((int(x), int(y)), (int(x2), int(y2)), max(1, int(round(thick))), np.clip(bark, 0, 1))
        if depth == 0 or thick < 0.6:
            leaves.append((x2, y2))
            return
        for _ in range(rng.integers(2, 4)):
            branch(x2, y2, angle + rng.uniform(-0.7, 0.7), length * rng.uniform(0.6, 0.8),
                   thick * 0.62, depth - 1)
        if depth <= 2:
            leaves.append((x2, y2))

    branch(W * 0.5, H * 0.98, np.pi / 2 + rng.uniform(-0.1, 0.1), 0.33 * H, 0.035 * unit, 6)
    greens = np.array([[0.18, 0.42, 0.12], [0.28, 0.52, 0.15], [0.12, 0.30, 0.10],
                       [0.40, 0.55, 0.20], [0.22, 0.36, 0.08]])
    leaf_px = 0.006 * unit
    for (lx, ly) in leaves:
        base = greens[rng.integers(len(greens))]
        for _ in range(rng.integers(6, 14)):
            cx = lx + rng.normal(0, 6 * leaf_px)
            cy = ly + rng.normal(0, 6 * leaf_px)
            ax = max(1, int(leaf_px * rng.uniform(0.6, 1.6)))
            ay = max(1, int(ax * rng.uniform(0.35, 0.7)))
            colour = np.clip(base * rng.uniform(0.75, 1.25), 0, 1)
            ellipse((int(cx), int(cy)), (ax, ay), float(rng.uniform(0, 180)), colour)
    # area-average down to the output size: fractional coverage at every edge
    cover_lo = cv2.resize(cover, (width, height), interpolation=cv2.INTER_AREA)
    premul_lo = cv2.resize(premul, (width, height),
                           interpolation=cv2.INTER_AREA)
    alpha = np.clip(cover_lo, 0, 1).astype(np.float32)
    fg = np.where(alpha[:, :, None] > 1e-6, premul_lo / np.maximum(alpha, 1e-6)[:, :, None],
                  np.array([0.25, 0.4, 0.12], np.float32))
    return np.clip(fg, 0, 1).astype(np.float32), alpha


def tree_rgba(width: int, height: int, seed: int = 0, *, style: str = "sparse",
              samples: int = 4, framing: str = "ring") -> tuple[np.ndarray, np.ndarray]:
    """(fg, alpha) of a tree: ``treecore.synthetic`` when available, else procedural.

    The synthetic tree is ray traced with ``samples**2`` samples per pixel; its alpha (the
    fraction of samples that hit) is the exact coverage of the composite made from it.
    ``framing``: "ring" is the first ring camera of ``ring_cameras`` (the whole tree, 70 %
    of the frame height); "crown" is a photographer's framing, closer and aimed at the
    crown, which fills the frame and is cut by its bottom and sides.
    """
    try:
        from treecore.synthetic import make_tree, render_views, ring_cameras
    except ImportError:
        return procedural_tree(width, height, seed)
    from treecore.camera import look_at

    tree = make_tree(style, seed=seed)
    cams, _ = ring_cameras(tree, n_train=6, n_test=0, width=width, height=height)
    cam = cams[0]
    if framing == "crown":
        target = np.array([0.0, 0.0, 0.35])
        eye = target + 0.55 * (cam.centre - np.array([0.0, 0.0, 0.0]))
        cam = look_at("crown", eye, target, (0.0, 0.0, 1.0), width=width, height=height,
                      fov_x_rad=float(np.radians(40.0)))
    elif framing != "ring":
        raise ValueError(f"framing must be 'ring' or 'crown', got {framing!r}")
    rgba = render_views(tree, [cam], samples=samples)[0]
    # where nothing was hit the colour is 0: any value does, it is multiplied by alpha 0
    return np.ascontiguousarray(rgba[:, :, :3]), np.ascontiguousarray(rgba[:, :, 3])


def sky(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A clear-sky background: vertical gradient, a horizontal tilt and lens vignetting.

    Returns np.ndarray [shape=(height, width, 3), dtype=float32, range [0, 1]]
    """
    rng = np.random.default_rng(seed + 1000)
    y = np.linspace(0, 1, height, dtype=np.float32)[:, None, None]
    x = np.linspace(-1, 1, width, dtype=np.float32)[None, :, None]
    zenith = np.array([0.25, 0.45, 0.85], np.float32) * rng.uniform(0.9, 1.05)
    horizon = np.array([0.78, 0.86, 0.95], np.float32)
    img = zenith + (horizon - zenith) * y ** 1.5 + 0.04 * x * rng.uniform(-1, 1)
    return _vignette(np.clip(img, 0, 1), 0.25)


def sheet(width: int, height: int, seed: int = 0) -> np.ndarray:
    """A plain sheet behind the tree: one flat colour, a soft light fall-off, vignetting."""
    rng = np.random.default_rng(seed + 2000)
    colour = np.array([0.86, 0.85, 0.80], np.float32) * rng.uniform(0.9, 1.0)
    y = np.linspace(-1, 1, height, dtype=np.float32)[:, None, None]
    x = np.linspace(-1, 1, width, dtype=np.float32)[None, :, None]
    img = colour * (1.0 - 0.08 * (x - 0.3) ** 2 - 0.05 * y)
    return _vignette(np.clip(img, 0, 1), 0.2)


def _vignette(img: np.ndarray, strength: float) -> np.ndarray:
    h, w = img.shape[:2]
    y = np.linspace(-1, 1, h, dtype=np.float32)[:, None]
    x = np.linspace(-1, 1, w, dtype=np.float32)[None, :]
    r2 = (x * x * (w / max(h, w)) ** 2 + y * y * (h / max(h, w)) ** 2) * 2.0
    return (img * (1.0 - strength * r2 / 2.0)[:, :, None]).astype(np.float32)


def composite(fg: np.ndarray, alpha: np.ndarray, background: np.ndarray, *,
              noise: float = 0.01, seed: int = 0) -> np.ndarray:
    """``alpha * fg + (1 - alpha) * background`` + Gaussian noise, quantised to 8 bits.

    Returns np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]], multiples of 1/255
    """
    rng = np.random.default_rng(seed + 3000)
    a = alpha[:, :, None]
    img = a * fg + (1 - a) * background
    img = img + rng.normal(0, noise, img.shape).astype(np.float32)
    return (np.round(np.clip(img, 0, 1) * 255) / 255).astype(np.float32)
