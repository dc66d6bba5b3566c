"""The volume render mode against its plain-numpy reference (``tests/reference/volume.py``)."""
from __future__ import annotations

import numpy as np
import pytest

from treecore.camera import look_at
from treecore.grid import Grid
from treecore.hull import UNITS, WORDS
from treecore.render import render_volume

from .reference.volume import render_volume as reference_render_volume


def _scene(seed=7):
    """Eight cells of a level-1 grid (side 3, centred on the origin; six on its boundary faces),
    among them an empty one (t 1) and an opaque one (t 0: the floor); random colours."""
    rng = np.random.default_rng(seed)
    coords = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [2, 2, 2], [1, 0, 1], [2, 1, 0], [0, 0, 0],
                       [1, 2, 2]], np.int32)
    t = np.array([0.4, 0.7, 1.0, 0.0, 0.55, 0.25, 0.8, 0.6], np.float32)
    grid = Grid(np.full(3, -1.5), 3.0, 1, coords, t)
    colour = rng.uniform(0, 1, (len(coords), 3)).astype(np.float32)
    bits = (rng.integers(0, 2 ** 63, size=(len(coords), WORDS), dtype=np.uint64)
            | rng.integers(0, 2 ** 63, size=(len(coords), WORDS), dtype=np.uint64))  # about 3/4 set
    bits[1] = 0                                                   # a cell with phi 0
    density = rng.uniform(0.2, 3.0, (len(coords), UNITS ** 3)).astype(np.float32)
    return grid, colour, bits, density


CAMERAS = [
    # odd size: the middle column and row of rays run exactly along -z, x = 0 and y = 0
    look_at("axis", [0.0, 0.0, 9.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], width=11, height=11, fov_x_rad=0.5),
    look_at("oblique", [5.0, -3.5, 4.0], [0.1, 0.05, -0.1], [0.0, 0.0, 1.0], width=12, height=10,
            fov_x_rad=0.8),
]


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("model", ["uniform", "hull", "hull+subcell"])
@pytest.mark.parametrize("cam", CAMERAS, ids=lambda c: c.name)
def test_volume_render_matches_the_numpy_reference(cam, model, weighted):
    grid, colour, bits, density = _scene()
    kw = {} if model == "uniform" else {"hull": bits}
    if model == "hull+subcell":
        kw["subcell"] = density
    got = render_volume(grid, colour, cam, weighted=weighted, **kw)
    want = reference_render_volume(grid, colour, cam, weighted=weighted, **kw)
    assert got.shape == want.shape and got.dtype == np.float32
    a = want[..., 3]
    assert (a == 0).any() and (a > 0.99).any() and ((a > 0.05) & (a < 0.95)).any()
    np.testing.assert_allclose(got[..., 3], a, atol=2e-6)
    # colour compared premultiplied: straight colour is ill-conditioned where alpha is tiny
    np.testing.assert_allclose(got[..., :3] * got[..., 3:], want[..., :3] * want[..., 3:], atol=2e-6)


def test_volume_render_of_an_empty_grid_is_clear():
    grid = Grid(np.full(3, -1.5), 3.0, 1, np.zeros((0, 3), np.int32), np.zeros(0, np.float32))
    got = render_volume(grid, np.zeros((0, 3), np.float32), CAMERAS[0])
    assert got.shape == (11, 11, 4) and not got.any()
    assert not reference_render_volume(grid, np.zeros((0, 3)), CAMERAS[0]).any()
