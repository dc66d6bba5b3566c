"""Property: pack / unpack is lossless on every texel with alpha > 0, and in alpha everywhere."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as npst

from treecore.billboard import Textures
from treecore.packing import pack, unpack


@st.composite
def textures(draw):
    size = draw(st.sampled_from([4, 8]))
    n_views = draw(st.integers(1, 3))
    m = draw(st.integers(1, 5))
    shape = (n_views, m, size, size, 4)
    rgba = draw(npst.arrays(np.uint8, shape, elements=st.integers(0, 255)))
    # sparse supports so that slots get shared: zero most alphas
    keep = draw(npst.arrays(np.bool_, shape[:4], elements=st.booleans()))
    thin = draw(npst.arrays(np.bool_, shape[:4], elements=st.booleans()))
    rgba[..., 3] = np.where(keep & thin, rgba[..., 3], 0)
    valid = draw(npst.arrays(np.bool_, (n_views, m), elements=st.booleans()))
    return Textures(rgba, valid)


@settings(max_examples=200, deadline=None)
@given(textures(), st.sampled_from([0, 2]), st.sampled_from(["size", "view"]), st.integers(1, 8))
def test_pack_unpack_round_trip(tex, max_per_slot, order, window):
    packed = pack(tex, max_per_slot=max_per_slot, order=order, window=window)
    back = unpack(packed)
    alpha = np.where(tex.valid[:, :, None, None], tex.rgba[..., 3], 0)
    np.testing.assert_array_equal(back.rgba[..., 3], alpha)
    used = alpha > 0
    np.testing.assert_array_equal(back.rgba[used], tex.rgba[used])
    assert (back.rgba[~used] == 0).all()
    assert packed.packed_fraction <= 1.0 + 1e-9
