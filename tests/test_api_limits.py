"""The library's public calls refuse, with an InputError, inputs their kernels would read
past their arrays or turn into NaN (a numerical stress review found each one taken)."""
import numpy as np
import pytest

from treecore.billboard import Textures
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.grid import Grid
from treecore.opacity import reconstruct
from treecore.packing import pack
from treecore.packing.api import Packed
from treecore.params import GridParams, ReconstructParams
from treecore.render import render_volume


def _full_grid(level=2):
    g = Grid.root(np.zeros(3), 1.0)
    for _ in range(level):
        g = g.subdivide()
    g.t[:] = 0.9
    return g


CAMERA = look_at("c", [3.0, 0.4, 0.5], [0.5, 0.5, 0.5], [0, 0, 1], width=12, height=10, fov_x_rad=0.6)


@pytest.mark.parametrize("change, match", [
    (lambda g, c: (g, c[:1]), r"colour must be \(729, 3\)"),
    (lambda g, c: (g, np.where(np.arange(729)[:, None] == 5, np.nan, c)), "colour holds non-finite"),
    (lambda g, c: (Grid(g.box_min, g.side, g.level, g.coords, np.where(np.arange(729) == 3, np.nan, g.t)
                        .astype(np.float32)), c), r"grid\.t must be"),
    (lambda g, c: (Grid(g.box_min, g.side, g.level, g.coords + 9, g.t), c), "grid coords must be"),
])
def test_render_volume_checks_the_grid_and_its_colours(change, match):
    grid, colour = change(_full_grid(), np.full((729, 3), 0.5, np.float32))
    with pytest.raises(InputError, match=match):
        render_volume(grid, colour, CAMERA)


def test_packed_textures_whose_table_points_past_their_atlases_are_refused():
    rgba = np.zeros((2, 3, 4, 4, 4), np.uint8)
    rgba[0, 0, ..., 3] = 255
    packed = pack(Textures(rgba, np.ones((2, 3), bool)))
    bad = packed.alpha_slot.copy()
    bad[1, 2] = 99
    with pytest.raises(InputError, match="points outside the atlases"):
        Packed(packed.rgb, packed.alpha, packed.rgb_slot, bad, packed.valid)
    low = packed.rgb_slot.copy()
    low[0, 0] = -(1 << 30)                   # unpack once read there and crashed (SIGSEGV)
    with pytest.raises(InputError, match="points outside the atlases"):
        Packed(packed.rgb, packed.alpha, low, packed.alpha_slot, packed.valid)
    lone = packed.rgb_slot.copy()
    lone[0, 0] = -1                          # an alpha slot without its RGB slot
    with pytest.raises(InputError, match="RGB slot without an alpha slot"):
        Packed(packed.rgb, packed.alpha, lone, packed.alpha_slot, packed.valid)
    with pytest.raises(InputError, match="alpha_slot is"):
        Packed(packed.rgb, packed.alpha, packed.rgb_slot, packed.alpha_slot[:1], packed.valid)


@pytest.mark.parametrize("bad", [-0.5, 3.0])
def test_reconstruct_refuses_alpha_outside_0_1(bad):
    cams = [look_at(f"v{k}", [3 * np.cos(a), 3 * np.sin(a), 0.5], [0, 0, 0], [0, 0, 1], width=16,
                    height=16, fov_x_rad=0.8) for k, a in enumerate(np.linspace(0, 6, 4))]
    alphas = [np.full((16, 16), 0.5, np.float32) for _ in cams]
    alphas[2][3, 4] = bad
    params = ReconstructParams(grid=GridParams(level=2, box_min=(-1, -1, -1), box_max=(1, 1, 1)))
    with pytest.raises(InputError, match=r"view 'v2': alpha holds values outside \[0, 1\]"):
        reconstruct(cams, alphas, [None] * len(cams), params)


def test_an_eps_whose_inverse_overflows_is_refused():
    from treecore.billboard import generate_view_textures
    from treecore.params import TextureParams

    grid = _full_grid(1)
    with pytest.raises(InputError, match="eps must be a number >= 1e-300"):
        generate_view_textures(grid, CAMERA, np.zeros((10, 12, 3), np.float32),
                               np.zeros((10, 12), np.float32), TextureParams(), eps=5e-324)
