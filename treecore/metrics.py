"""Image error measures used by the demo, the tests and the benchmarks."""
from __future__ import annotations

import numpy as np


def alpha_mae(rendered: np.ndarray, reference: np.ndarray) -> float:
    """Mean |alpha_rendered - alpha_reference| over all pixels. Inputs (h, w, 4) or (h, w)."""
    a = rendered[..., 3] if rendered.ndim == 3 else rendered
    b = reference[..., 3] if reference.ndim == 3 else reference
    return float(np.abs(a.astype(np.float64) - b).mean())


def over_white(rgba: np.ndarray) -> np.ndarray:
    """Straight-alpha RGBA (h, w, 4) over white: (h, w, 3) float64."""
    a = rgba[..., 3:4].astype(np.float64)
    return rgba[..., :3] * a + (1.0 - a)


def psnr_over_white(rendered: np.ndarray, reference: np.ndarray) -> float:
    """RGB PSNR in dB of both images composited over white (peak 1)."""
    mse = float(np.mean((over_white(rendered) - over_white(reference)) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def ssim_over_white(rendered: np.ndarray, reference: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004, 7x7 Gaussian window, sigma 1.5) of the grey images over white."""
    import cv2

    x = over_white(rendered).mean(axis=2)
    y = over_white(reference).mean(axis=2)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    blur = lambda img: cv2.GaussianBlur(img, (7, 7), 1.5)
    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    ssim = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(ssim.mean())
