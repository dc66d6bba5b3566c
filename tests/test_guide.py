"""The billboards' coverage guided by the volume (``treecore.render.guide``)."""
from __future__ import annotations

import numpy as np
import pytest

from treecore.bundle import load_bundle
from treecore.camera import look_at
from treecore.errors import InputError
from treecore.render import guided, render_bundle, render_bundle_billboards, render_volume
from treecore.render.guide import blend_coverage, check_guide, midway, traced_pixels


def _ring(degrees, radius=4.0, size=32):
    """Cameras on a horizontal circle about the origin, looking at it, at these azimuths."""
    return [look_at(f"c{d}", [radius * np.cos(np.radians(d)), 0.0, radius * np.sin(np.radians(d))],
                    [0, 0, 0], [0, 1, 0], width=size, height=size, fov_x_rad=0.6) for d in degrees]


def test_midway_is_zero_at_an_input_view_and_one_between_two():
    inputs = _ring([0, 90, 180, 270])
    at = [midway(inputs, np.zeros(3), cam) for cam in _ring([0, 10, 20, 30, 45, 90, 135])]
    assert at[0] == 0.0 and at[5] == 0.0                 # the input views' own directions
    assert at[4] == pytest.approx(1.0) and at[6] == pytest.approx(1.0)   # midway between two
    assert all(a < b for a, b in zip(at[:5], at[1:5]))   # grows away from the view
    assert midway(inputs[:1], np.zeros(3), _ring([45])[0]) == 0.0   # one input view: nothing to guide


def test_blend_coverage_against_the_formula():
    rng = np.random.default_rng(3)
    bb, vol = rng.random((2, 5, 7, 4)).astype(np.float32)
    bb[0, :, 3] = 0.0                                     # no billboard coverage on this row
    bb[1, :3, 3] = [1e-4, np.nextafter(np.float32(1e-4), np.float32(1)), 0.0]  # at the threshold
    for share in (0.3, 0.45637778863886086, 1.0):  # 1 - share rounds apart from f32(1) - f32(share) at the 2nd
        out = blend_coverage(bb, vol, share)
        # the kernel against numpy's float32 expression of the formula, to the bit
        np.testing.assert_array_equal(out[..., 3], (1.0 - share) * bb[..., 3] + share * vol[..., 3])
        np.testing.assert_array_equal(out[..., :3], np.where(bb[..., 3:] > 1e-4, bb[..., :3], vol[..., :3]))
        assert out.dtype == np.float32
    np.testing.assert_array_equal(out[2:, :, :3], bb[2:, :, :3])   # the billboards' own colour
    np.testing.assert_array_equal(out[0, :, :3], vol[0, :, :3])    # the volume's where they have none
    np.testing.assert_array_equal(out[1, :3, :3], [vol[1, 0, :3], bb[1, 1, :3], vol[1, 2, :3]])
    with pytest.raises(InputError, match="shapes"):
        blend_coverage(bb, vol[:, 1:], 0.3)


def test_traced_pixels_are_the_coverage_and_its_neighbours():
    img = np.zeros((6, 6, 4), np.float32)
    img[2, 3, 3] = 0.01
    mask = traced_pixels(img)
    assert mask.sum() == 9 and mask[1:4, 2:5].all()


def test_a_masked_volume_render_traces_exactly_the_masked_rays(tiny_bundle_dir):
    bundle = load_bundle(tiny_bundle_dir)
    cam = bundle.cameras[0]
    full = render_volume(bundle.grid, bundle.colour, cam, weighted=True, hull=bundle.hull,
                         subcell=bundle.subcell)
    mask = np.random.default_rng(0).random((cam.height, cam.width)) < 0.4
    part = render_volume(bundle.grid, bundle.colour, cam, weighted=True, hull=bundle.hull,
                         subcell=bundle.subcell, pixels=mask, rows_per_batch=7)
    np.testing.assert_array_equal(part[mask], full[mask])
    assert (part[~mask] == 0).all() and full[..., 3].max() > 0.5
    with pytest.raises(InputError, match="pixels has shape"):
        render_volume(bundle.grid, bundle.colour, cam, pixels=mask[1:])


def test_the_guide_leaves_input_views_alone_and_blends_between_them(tiny_bundle_dir):
    bundle = load_bundle(tiny_bundle_dir)
    for cam in bundle.cameras[:3]:
        np.testing.assert_array_equal(render_bundle(bundle, cam), render_bundle(bundle, cam, guide=0.0))
    a, b = bundle.cameras[0], bundle.cameras[1]
    centre = bundle.grid.centres().mean(axis=0)
    between = look_at("between", centre + (a.centre + b.centre - 2 * centre) / 2, centre,
                      a.world_from_cam[:3, 1], width=a.width, height=a.height, fov_x_rad=0.8)
    share = 0.5 * midway(bundle.cameras, centre, between)
    assert share > 0.2
    alone = render_bundle_billboards(bundle, between)
    recon = bundle.manifest["reconstruct"]
    vol = render_volume(bundle.grid, bundle.colour, between, weighted=recon["update"] == "weighted",
                        hull=bundle.hull, subcell=bundle.subcell)
    got = render_bundle(bundle, between)
    want = (1 - share) * alone[..., 3] + share * vol[..., 3]
    assert np.isfinite(got).all() and not np.array_equal(got, alone)
    assert np.abs(got[..., 3] - want).mean() < 1e-4     # the untraced pixels hold next to nothing
    mask = traced_pixels(alone)
    np.testing.assert_allclose(got[..., 3][mask], want[mask], atol=1e-6)
    # without the sub-cell density fit the volume is the worse model: the billboards stay alone
    assert guided(alone, between, bundle.cameras, bundle.grid, bundle.colour, weighted=True,
                  hull=bundle.hull, subcell=None) is alone


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), "x", None])
def test_a_bad_guide_is_refused(bad, tiny_bundle_dir):
    with pytest.raises(InputError, match="guide must be a number in"):
        check_guide(bad)
    with pytest.raises(InputError, match="guide must be a number in"):
        render_bundle(load_bundle(tiny_bundle_dir), load_bundle(tiny_bundle_dir).cameras[0], guide=bad)
