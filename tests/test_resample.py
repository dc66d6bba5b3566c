"""Photos resized with their cameras: colour premultiplied through the resize."""
from __future__ import annotations

import numpy as np

from treecore.camera import look_at
from treecore.resample import resample_photo, resize_premultiplied


def _photo(h=6, w=8, seed=3):
    rng = np.random.default_rng(seed)
    alpha = rng.uniform(0, 1, (h, w)).astype(np.float32)
    alpha[0, :2] = 0.0
    colour = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    return alpha, colour


def test_halving_is_the_premultiplied_mean_of_each_2x2_block():
    alpha, colour = _photo()
    a, col = resize_premultiplied(alpha, colour, 4, 3)
    blocks = lambda x: x.reshape(3, 2, 4, 2, *x.shape[2:]).mean(axis=(1, 3))  # plain numpy reference
    ref_a = blocks(alpha)
    ref_col = blocks(colour * alpha[:, :, None]) / ref_a[:, :, None]
    np.testing.assert_allclose(a, ref_a, atol=1e-6)
    np.testing.assert_allclose(col, ref_col, atol=1e-5)
    assert a.dtype == col.dtype == np.float32 and a.flags.c_contiguous and col.flags.c_contiguous


def test_an_edge_pixel_keeps_the_foreground_colour_and_empty_pixels_are_black():
    alpha = np.zeros((4, 4), np.float32)
    alpha[:2, :2] = 1.0                                    # a green leaf in one corner
    colour = np.ones((4, 4, 3), np.float32)                # white background colour elsewhere
    colour[:2, :2] = [0.0, 1.0, 0.0]
    a, col = resize_premultiplied(alpha, colour, 2, 2)
    np.testing.assert_allclose(a, [[1.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(col[0, 0], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(col[1, 1], 0.0)
    # enlarging is bilinear and stays within [0, 1]
    big_a, big_col = resize_premultiplied(alpha, colour, 9, 9)
    assert big_a.shape == (9, 9) and 0.0 <= big_a.min() and big_a.max() <= 1.0
    assert np.isfinite(big_col).all() and big_col.max() <= 1.0


def test_the_camera_follows_the_image_and_scale_one_is_the_photo_itself():
    alpha, colour = _photo()
    cam = look_at("v", [3.0, 0.0, 0.5], [0.0, 0.0, 0.0], [0, 0, 1], width=8, height=6, fov_x_rad=0.8)
    same = resample_photo(cam, alpha, colour, 1.0)
    assert same[0] is cam and same[1] is alpha and same[2] is colour
    half, a, col = resample_photo(cam, alpha, None, 0.5)
    assert (half.width, half.height, a.shape, col) == (4, 3, (3, 4), None)
    assert half.fx == cam.fx / 2 and half.cx == cam.cx / 2
    # a world point lands on the same place of the picture, in the new pixels
    point = np.array([[0.2, 0.1, 0.3]])
    np.testing.assert_allclose(half.project(point)[0], cam.project(point)[0] / 2, atol=1e-9)
