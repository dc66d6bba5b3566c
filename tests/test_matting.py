"""Matting (paper §4, Eq. 3): alpha of a synthetic tree composited over a sky and a sheet."""
from __future__ import annotations

import cv2
import numpy as np
import OpenImageIO as oiio
import pytest

from tests.reference.matting import classify_reference, matte_reference
from tests.scenes import composite, sheet, sky, tree_rgba
from treecore._threads import over_range
from treecore.errors import InputError
from treecore.imageio import read_image, write_image
from treecore.matting import auto_trimap, background_model, matte_folder, matte_image, read_trimap
from treecore.matting._kernels import NO_CONSTRAINT, _classify, _final_classes, _matte
from treecore.matting.api import _tile_sums
from treecore.params import MatteParams

W, H = 320, 240


@pytest.fixture(scope="module")
def trees():
    """(fg, alpha) of two synthetic trees: the whole tree (ring view) and a crown close-up."""
    return {framing: tree_rgba(W, H, seed=1, framing=framing) for framing in ("ring", "crown")}


# Measured at 320x240 on seeds 0-3, both framings, sigma 0.01 noise, 8-bit: all-pixel MAE
# 0.005-0.012, unknown-band MAE 0.021-0.049, C_f error on alpha > 0.5 pixels 0.013-0.029.
# The bounds leave ~1.7x room; a hard 0/1 segmentation of the same photos scores 2-4x worse.
MAE_BOUND = 0.02
BAND_BOUND = 0.07
FG_BOUND = 0.05


@pytest.mark.parametrize("framing", ["ring", "crown"])
@pytest.mark.parametrize("background", ["sky", "sheet"])
def test_alpha_matches_the_exact_coverage(trees, framing, background):
    fg, alpha = trees[framing]
    bg = (sky if background == "sky" else sheet)(W, H, seed=1)
    photo = composite(fg, alpha, bg, noise=0.01, seed=1)
    matte = matte_image(photo)
    assert matte.alpha.shape == (H, W) and matte.alpha.dtype == np.float32
    assert matte.foreground.shape == (H, W, 3) and matte.foreground.dtype == np.float32
    assert 0 <= matte.alpha.min() and matte.alpha.max() <= 1
    err = np.abs(matte.alpha - alpha)
    band = matte.classes == 1
    assert err.mean() <= MAE_BOUND
    assert err[band].mean() <= BAND_BOUND
    # fractional coverage is estimated, not thresholded: far better than a hard matte
    hard = (matte.classes > 0).astype(np.float32)
    assert err.mean() < 0.5 * np.abs(hard - alpha).mean()
    # the pure foreground colour of Eq. 3 where the tree covers most of the pixel
    opaque = alpha > 0.5
    assert np.abs(matte.foreground - fg)[opaque].mean() <= FG_BOUND
    # the background model reproduces the sky / sheet under the tree
    assert np.abs(matte.background - bg).mean() < 0.01


def test_flat_background_and_square(tmp_path):
    rgb = np.full((48, 64, 3), 0.8, np.float32)
    rgb[20:30, 25:35] = (0.2, 0.4, 0.1)
    m = matte_image(rgb)
    assert m.alpha[22:28, 27:33].min() == 1.0 and m.alpha[:10].max() == 0.0
    assert np.allclose(m.foreground[22:28, 27:33], (0.2, 0.4, 0.1))
    tri = auto_trimap(rgb)
    assert set(np.unique(tri)) <= {0.0, 0.5, 1.0}
    bg, noise = background_model(rgb)
    assert np.allclose(bg, 0.8, atol=1e-3) and noise < 0.01


def test_thin_twigs_only_and_empty_sky():
    """No certain foreground at all (sub-pixel twigs) still mattes; an empty sky gives 0."""
    h, w = 96, 128
    hi = np.zeros((h * 4, w * 4), np.float32)
    for k in range(6):  # 1 px wide at 4x: a quarter-pixel twig
        cv2.line(hi, (40 + 70 * k, 20), (10 + 75 * k, 370), 1.0, 1)
    alpha = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA)
    assert 0 < alpha.max() < 0.9
    bark = np.broadcast_to(np.array([0.30, 0.22, 0.12], np.float32), (h, w, 3))
    photo = composite(bark, alpha, sky(w, h), noise=0.004)
    m = matte_image(photo)
    assert (m.classes != 2).all()
    assert np.abs(m.alpha - alpha).mean() < 0.02
    assert m.alpha[alpha > 0.2].mean() > 0.1
    empty = matte_image(composite(bark, np.zeros((h, w), np.float32), sky(w, h), noise=0.004))
    assert empty.alpha.max() == 0.0


def test_user_trimap_overrides_the_automatic_one(trees, tmp_path):
    fg, alpha = trees["crown"]
    photo = composite(fg, alpha, sky(W, H, seed=1), noise=0.01, seed=1)
    auto = matte_image(photo)
    left = np.zeros((H, W), bool)
    left[:, : W // 3] = True
    assert auto.alpha[left].max() > 0.5  # the tree reaches into the left third
    user = np.full((H, W), 0.5, np.float32)
    user[left] = 0.0  # "that is background", although the tree is there
    user[(alpha == 0) & ~left] = 0.0
    square = (slice(100, 110), slice(150, 160))
    user[square] = 1.0
    m = matte_image(photo, user)
    assert m.alpha[left].max() == 0.0
    assert m.alpha[square].min() == 1.0
    assert m.info["user_trimap"]
    rest = ~left & (user == 0.5)
    assert np.abs(m.alpha - alpha)[rest].mean() < BAND_BOUND
    # the same through files: <name>.trimap.png beside the photo (0, grey, 255)
    write_image(tmp_path / "tree.png", photo)
    write_image(tmp_path / "tree.trimap.png", user)
    assert np.array_equal(read_trimap(tmp_path / "tree.trimap.png", (H, W)), user)
    report = matte_folder([("tree", tmp_path / "tree.png")], tmp_path / "out")
    assert report["photos"]["tree"]["trimap"] == "tree.trimap.png"  # its name: no server path in a job record
    out = read_image(tmp_path / "out" / "tree.alpha.png")[:, :, 0]
    assert out[left].max() == 0.0 and out[square].min() == 1.0


@pytest.mark.parametrize("name", ["tree.trimap.PNG", "tree.trimap.jpg", "tree.trimap.tif"])
def test_a_user_trimap_in_another_format_or_case_is_used(trees, tmp_path, name):
    """The photo listing passes over ``tree.trimap.PNG`` or ``.jpg`` as a trimap, but only
    ``tree.trimap.png`` was looked for: such a trimap was used for nothing, without a word.
    Any image extension is taken now (JPEG's ringing stays within the 0.1 / 0.9 thresholds)."""
    fg, alpha = trees["crown"]
    photo = composite(fg, alpha, sky(W, H, seed=1), noise=0.01, seed=1)
    user = np.full((H, W), 0.5, np.float32)
    user[:, : W // 3] = 0.0           # "that is background", although the tree is there
    write_image(tmp_path / "tree.png", photo)
    write_image(tmp_path / name, user)
    report = matte_folder([("tree", tmp_path / "tree.png")], tmp_path / "out")
    assert report["photos"]["tree"]["trimap"] == name and report["photos"]["tree"]["user_trimap"]
    assert read_image(tmp_path / "out" / "tree.alpha.png")[:, : W // 3].max() == 0.0


def test_two_trimaps_for_one_photo_are_refused(trees, tmp_path):
    fg, alpha = trees["crown"]
    write_image(tmp_path / "tree.png", composite(fg, alpha, sky(W, H, seed=1), noise=0.01, seed=1))
    for name in ("tree.trimap.png", "tree.trimap.jpg"):
        write_image(tmp_path / name, np.full((H, W), 0.5, np.float32) * (np.arange(W) > 5))
    with pytest.raises(InputError, match=r"tree\.png: two trimaps for this photo, tree\.trimap\.jpg "
                                         r"and tree\.trimap\.png: keep one"):
        matte_folder([("tree", tmp_path / "tree.png")], tmp_path / "out")
    assert not (tmp_path / "out").exists()


SHOWN = {2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
         5: lambda a: a.T, 6: lambda a: np.rot90(a, -1), 7: lambda a: a[::-1, ::-1].T,
         8: lambda a: np.rot90(a, 1)}  # EXIF orientation: the stored pixels as shown


@pytest.mark.parametrize("orientation", sorted(SHOWN))
def test_a_trimap_painted_on_the_photo_as_shown_is_turned_to_its_pixels(tmp_path, orientation):
    stored = np.full((30, 40), 0.5, np.float32)
    stored[:5, :8] = 0.0   # background in the stored top-left corner
    stored[20:, 30:] = 1.0
    write_image(tmp_path / "t.png", SHOWN[orientation](stored))
    assert np.array_equal(read_trimap(tmp_path / "t.png", (30, 40), orientation), stored)
    if orientation >= 5:  # the stored size, where the shown photo is 40 x 30: made on the pixels
        write_image(tmp_path / "s.png", stored)
        assert np.array_equal(read_trimap(tmp_path / "s.png", (30, 40), orientation), stored)


def test_photos_with_alpha_are_skipped_and_outputs_are_16_bit(tmp_path):
    fg, alpha = tree_rgba(96, 72, seed=2)
    photo = composite(fg, alpha, sky(96, 72), noise=0.01)
    write_image(tmp_path / "plain.png", photo)
    write_image(tmp_path / "matted.png", np.dstack([fg, alpha]))
    # an RGBA export of the plain photo: its alpha, opaque everywhere, is no matte
    write_image(tmp_path / "opaque.png", np.dstack([photo, np.ones_like(alpha)]))
    calls = []
    report = matte_folder([("plain", tmp_path / "plain.png"), ("matted", tmp_path / "matted.png"),
                           ("opaque", tmp_path / "opaque.png")],
                          tmp_path / "out", progress=lambda d, t: calls.append((d, t)))
    assert report["matted"] == ["plain", "opaque"]
    assert report["skipped"] == {"matted": "already has alpha"}
    assert calls[-1] == (3, 3)
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "opaque.alpha.png", "opaque.fg.png",
                                                     "plain.alpha.png", "plain.fg.png"]
    assert np.array_equal(read_image(out / "opaque.alpha.png"), read_image(out / "plain.alpha.png"))
    spec = oiio.ImageInput.open(str(out / "plain.alpha.png")).spec()
    assert spec.format == oiio.UINT16 and spec.nchannels == 1
    back = read_image(out / "plain.alpha.png")[:, :, 0]
    direct = matte_image(photo).alpha
    assert np.abs(back - direct).max() <= 1 / 65535 + 1e-6


@pytest.mark.parametrize("alpha_min, matte", [(0.0, True), (0.49, True), (0.5, False), (254 / 255, False),
                                              (0.99998, False), (1.0, False)])
def test_an_alpha_is_a_matte_when_some_pixel_is_at_least_half_background(alpha_min, matte):
    """A float file's 0.99998 or an 8-bit 254 is opaque (it was taken for a matte and the view
    for all tree); a matte of a photo of a tree shows its background somewhere."""
    from treecore.imageio import is_matte, matte_of

    alpha = np.ones((6, 8), np.float32)
    alpha[2, 3] = alpha_min
    assert is_matte(alpha) is matte and is_matte(None) is False
    img = np.dstack([np.full((6, 8, 3), 0.3, np.float32), alpha])
    assert (matte_of(img) is not None) is matte and matte_of(img[..., :3]) is None


def test_a_bad_photo_stops_the_folder_before_any_photo_is_matted(tmp_path):
    fg, alpha = tree_rgba(96, 72, seed=2)
    write_image(tmp_path / "good.png", composite(fg, alpha, sky(96, 72), noise=0.01))
    (tmp_path / "bad.jpg").write_bytes(b"")
    with pytest.raises(InputError, match=r"bad\.jpg: empty file"):
        matte_folder([("good", tmp_path / "good.png"), ("bad", tmp_path / "bad.jpg")], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_trimap_that_does_not_fit_stops_the_folder_before_any_photo_is_matted(tmp_path):
    """kermit with a 100x100 kermit002.trimap.png: kermit000's and kermit001's mattes were
    written before the trimap was refused."""
    fg, alpha = tree_rgba(96, 72, seed=2)
    for name in ("a", "b"):
        write_image(tmp_path / f"{name}.png", composite(fg, alpha, sky(96, 72), noise=0.01))
    write_image(tmp_path / "b.trimap.png", np.full((40, 40, 1), 0.5, np.float32))
    with pytest.raises(InputError, match=r"b\.trimap\.png: trimap is 40x40 but its photo is 96x72"):
        matte_folder([("a", tmp_path / "a.png"), ("b", tmp_path / "b.png")], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_photo_with_no_foreground_is_named_in_the_warning(tmp_path, caplog):
    bark = np.zeros((72, 96, 3), np.float32)
    write_image(tmp_path / "sky.png", composite(bark, np.zeros((72, 96), np.float32), sky(96, 72),
                                                noise=0.004))
    with caplog.at_level("WARNING"):
        matte_folder([("sky", tmp_path / "sky.png")], tmp_path / "out")
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert warnings == [f"{tmp_path / 'sky.png'}: no foreground found: the photo shows only background"]


def test_bad_inputs_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="shape"):
        matte_image(np.zeros((10, 10), np.float32))
    with pytest.raises(InputError, match="dtype"):
        matte_image(np.zeros((16, 16, 3), np.float64))
    nan = np.zeros((16, 16, 3), np.float32)
    nan[3, 3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        matte_image(nan)
    noise = np.random.default_rng(0).random((64, 64, 3)).astype(np.float32)
    with pytest.raises(InputError, match="no smooth background"):
        matte_image(noise)
    photo = np.full((32, 32, 3), 0.7, np.float32)
    write_image(tmp_path / "p.png", photo)
    write_image(tmp_path / "p.trimap.png", np.zeros((16, 16), np.float32))
    with pytest.raises(InputError, match=r"p\.trimap\.png.*16x16.*32x32"):
        matte_folder([("p", tmp_path / "p.png")], tmp_path / "out")
    write_image(tmp_path / "q.png", photo)
    write_image(tmp_path / "q.trimap.png", np.ones((32, 32), np.float32))
    with pytest.raises(InputError, match="no background"):
        matte_folder([("q", tmp_path / "q.png")], tmp_path / "out")
    (tmp_path / "broken.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="broken.png"):
        matte_folder([("broken", tmp_path / "broken.png")], tmp_path / "out")


def test_kernels_match_the_numpy_reference():
    rng = np.random.default_rng(3)
    h, w = 9, 11
    rgb = rng.random((h, w, 3), dtype=np.float32)
    bg = np.ascontiguousarray(np.clip(rgb + rng.normal(0, 0.2, (h, w, 3)), 0, 1), np.float32)
    bg[::3] = rgb[::3] + 0.01  # some pixels within the noise
    inv_cov = np.ascontiguousarray(np.linalg.inv(np.diag([1e-3, 2e-3, 1.5e-3])), np.float32)
    cls = np.empty((h, w), np.uint8)
    over_range(_classify, h, rgb, bg, inv_cov, np.float32(16.0), np.float32(0.3), cls)
    ref_cls, _ = classify_reference(rgb, bg, inv_cov, 16.0, 0.3)
    assert np.array_equal(cls, ref_cls)
    assert set(np.unique(cls)) == {0, 1, 2}
    # final classes: 3x3 erosion of the foreground, user classes win
    user = np.full((h, w), NO_CONSTRAINT, np.uint8)
    user[0, 0], user[1, 1], user[2, 2] = 0, 2, 1
    final = np.empty_like(cls)
    sums = np.empty((5, 6, 3), np.float32)
    weights = np.empty((5, 6), np.float32)
    over_range(_final_classes, 5, rgb, cls, user, True, True, 2, final, sums, weights)
    eroded = cv2.erode((cls == 2).astype(np.uint8), np.ones((3, 3), np.uint8),
                       borderType=cv2.BORDER_REPLICATE)
    expect = np.where((cls == 2) & (eroded == 0), 1, cls)
    expect[0, 0], expect[1, 1] = 0, 2
    if expect[2, 2] == 2:
        expect[2, 2] = 1
    assert np.array_equal(final, expect)
    ref_sums, ref_weights = _tile_sums(rgb, final == 2, 2)
    np.testing.assert_allclose(sums, ref_sums, atol=1e-6)
    np.testing.assert_allclose(weights, ref_weights, atol=1e-6)
    # unmixing
    fill = rng.random((h, w, 3), dtype=np.float32)
    clusters = rng.random((4, 3), dtype=np.float32)
    for good_fit in (0.0, 0.01):
        alpha = np.zeros((h, w), np.float32)
        fg = fill.copy()
        over_range(_matte, h, rgb, bg, cls, clusters, np.float32(2e-4), np.float32(good_fit),
                   np.float32(0.05), alpha, fg)
        ref_alpha, ref_fg = matte_reference(rgb, bg, fill, cls, clusters, 2e-4, 0.05, good_fit)
        np.testing.assert_allclose(alpha, ref_alpha, atol=1e-5)
        np.testing.assert_allclose(fg, ref_fg, atol=1e-4)


@pytest.mark.parametrize("erode_px", [0, 2])
def test_other_erosions(trees, erode_px):
    fg, alpha = trees["crown"]
    photo = composite(fg, alpha, sky(W, H, seed=1), noise=0.01, seed=1)
    m = matte_image(photo, params=MatteParams(erode_px=erode_px))
    assert np.abs(m.alpha - alpha).mean() <= 2 * MAE_BOUND


def test_serial_and_parallel_agree(trees):
    fg, alpha = trees["ring"]
    photo = composite(fg, alpha, sheet(W, H), noise=0.01)
    a = matte_image(photo, params=MatteParams(parallel=True))
    b = matte_image(photo, params=MatteParams(parallel=False))
    assert np.array_equal(a.alpha, b.alpha) and np.array_equal(a.foreground, b.foreground)
