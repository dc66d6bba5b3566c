"""A photo (alpha and straight colour) resized, alone or together with its camera.

Colour goes through the resize premultiplied, so a pixel's colour is the alpha-weighted
mean of what it covers: a leaf's edge pixel keeps the leaf's colour instead of taking the
background's. One implementation for every stage that works below (or above) a photo's
size: the reconstruction's image pyramid, the §6 textures' working scale and the
preview stage's input-view fit.
"""
from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from .camera import Camera


def resize_premultiplied(alpha: np.ndarray, colour: Optional[np.ndarray], width: int,
                         height: int) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """``alpha`` (h, w) and straight ``colour`` (h, w, 3) or None at ``width x height``.

    Shrinking averages over areas, enlarging is bilinear. Returns alpha (height, width) and
    colour (height, width, 3) straight (0 where alpha is 0) or None, float32, C-contiguous,
    in [0, 1].
    """
    shrink = width <= alpha.shape[1] and height <= alpha.shape[0]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    a = np.clip(cv2.resize(alpha, (width, height), interpolation=interp), 0.0, 1.0)
    col = None
    if colour is not None:
        pre = cv2.resize(colour * alpha[:, :, None], (width, height), interpolation=interp)
        col = np.where(a[:, :, None] > 1e-6, pre / np.maximum(a[:, :, None], 1e-6), 0.0)
        col = np.ascontiguousarray(np.clip(col, 0.0, 1.0), np.float32)
    return np.ascontiguousarray(a, np.float32), col


def resample_photo(camera: Camera, alpha: np.ndarray, colour: Optional[np.ndarray],
                   scale: float) -> tuple[Camera, np.ndarray, Optional[np.ndarray]]:
    """(camera, alpha, colour) at ``scale`` of the photo's size (see ``resize_premultiplied``).

    The size is rounded to whole pixels (at least 1) and the camera scaled to it. At scale 1
    the inputs come back as they are, not copied.
    """
    if abs(scale - 1.0) < 1e-9:
        return camera, alpha, colour
    w = max(1, int(round(camera.width * scale)))
    h = max(1, int(round(camera.height * scale)))
    a, col = resize_premultiplied(alpha, colour, w, h)
    return camera.scaled(w, h), a, col
