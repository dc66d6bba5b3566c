"""Synthetic trees: determinism, coverage, the photo-set layout, the ray tracer against numpy."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from treecore.camera import look_at
from treecore.errors import InputError
from treecore.imageio import read_image
from treecore.photoset import load_transforms
from treecore.synthetic import Tree, make_tree, render_views, ring_cameras, write_photoset

from .conftest import folder_bytes


# --------------------------------------------------------------------------- determinism
def test_photoset_is_deterministic_per_seed(tmp_path):
    kw = dict(style="sparse", n_train=3, n_test=1, width=64, height=64, samples=2)
    a = folder_bytes(write_photoset(tmp_path / "a", seed=5, **kw))
    b = folder_bytes(write_photoset(tmp_path / "b", seed=5, **kw))
    assert sorted(a) == ["test/r_0.png", "train/r_0.png", "train/r_1.png", "train/r_2.png",
                         "transforms_test.json", "transforms_train.json", "tree.json"]
    assert a == b


def test_different_seeds_differ():
    t0, t1 = make_tree("sparse", seed=0), make_tree("sparse", seed=1)
    assert t0.n_leaves != t1.n_leaves or not np.array_equal(t0.leaf_centre, t1.leaf_centre)
    cams0, _ = ring_cameras(t0, n_train=2, n_test=0, width=48, height=48)
    cams1, _ = ring_cameras(t1, n_train=2, n_test=0, width=48, height=48)
    a0 = render_views(t0, cams0, samples=2)[..., 3]
    a1 = render_views(t1, cams1, samples=2)[..., 3]
    assert np.abs(a0 - a1).mean() > 0.02


@pytest.mark.parametrize("style", ["sparse", "dense"])
def test_tree_is_centred_two_units_tall(style):
    tree = make_tree(style, seed=2)
    lo, hi = tree.bbox
    assert hi[2] - lo[2] == pytest.approx(2.0)
    np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-12)
    assert tree.n_leaves > 1000 and tree.n_cones > 50
    assert (tree.cone_level == 0).any() and tree.cone_level.max() >= 3


# --------------------------------------------------------------------------- coverage
def _fractional_share(alpha):
    covered = alpha > 0
    return ((alpha > 0) & (alpha < 1)).sum() / covered.sum()


def test_sparse_has_much_fractional_alpha():
    shares = {}
    for style in ("sparse", "dense"):
        tree = make_tree(style, seed=0)
        cams, _ = ring_cameras(tree, n_train=6, n_test=0, width=128, height=128)
        img = render_views(tree, cams[:3], samples=4)
        alpha = img[..., 3]
        assert 0.05 < (alpha > 0).mean() < 0.6
        # straight colour: zero where nothing was hit, not black where something was
        assert (img[alpha == 0][:, :3] == 0).all()
        assert (img[alpha > 0][:, :3].max(axis=1) > 0).all()
        # 16 samples: alpha is a multiple of 1/16
        np.testing.assert_allclose(alpha * 16, np.round(alpha * 16), atol=1e-5)
        shares[style] = _fractional_share(alpha)
    # measured 0.66-0.71 for seeds 0-3 at 128 px (dense: 0.16-0.21)
    assert shares["sparse"] > 0.5
    assert shares["sparse"] > shares["dense"] + 0.2


# --------------------------------------------------------------------------- photo set
def test_written_set_loads_and_frames_the_tree(tmp_path):
    seen = []
    out = write_photoset(tmp_path / "set", style="dense", seed=3, n_train=12, n_test=2, width=64,
                         height=48, samples=2, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(k, 14) for k in range(1, 15)]
    info = json.loads((out / "tree.json").read_text())
    assert info["style"] == "dense" and info["seed"] == 3
    assert info["n_train"] == 12 and info["n_test"] == 2
    assert info["n_primitives"] == info["n_cones"] + info["n_leaves"]
    centre = 0.5 * (np.array(info["bbox_min"]) + np.array(info["bbox_max"]))

    train = load_transforms(out / "transforms_train.json")
    assert train.kind == "nerf_synthetic" and len(train) == 12
    assert [v.camera.name for v in train.views] == [f"r_{k}" for k in range(12)]
    expected, _ = ring_cameras(make_tree("dense", seed=3), n_train=12, n_test=2, width=64,
                               height=48)
    elevations = []
    for view, cam in zip(train.views, expected):
        c = view.camera
        assert (c.width, c.height) == (64, 48)
        np.testing.assert_allclose(c.world_from_cam, cam.world_from_cam, atol=1e-12)
        assert c.fx == pytest.approx(cam.fx)
        px, depth = c.project(centre[None])
        assert depth[0] > 0
        assert 0 <= px[0, 0] < 64 and 0 <= px[0, 1] < 48
        img = read_image(view.image_path)
        assert img.shape == (48, 64, 4) and img[..., 3].max() > 0
        rel = c.centre - centre
        elevations.append(math.degrees(math.asin(rel[2] / np.linalg.norm(rel))))
    assert sum(e > 40 for e in elevations) == 2  # 1/6 of the cameras look from above

    test = load_transforms(out / "transforms_test.json")
    assert len(test) == 2
    train_az = {round(math.atan2(v.camera.centre[1], v.camera.centre[0]), 6) for v in train.views}
    for v in test.views:
        assert round(math.atan2(v.camera.centre[1], v.camera.centre[0]), 6) not in train_az


def test_existing_foreign_folder_is_not_replaced(tmp_path):
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a synthetic photo set"):
        write_photoset(tmp_path / "keep", n_train=1, n_test=0, width=16, height=16, samples=1)
    assert (tmp_path / "keep" / "notes.txt").read_text() == "mine"
    # an earlier set is replaced, and nothing is left beside it
    write_photoset(tmp_path / "set", n_train=2, n_test=0, width=16, height=16, samples=1)
    write_photoset(tmp_path / "set", n_train=1, n_test=0, width=16, height=16, samples=1)
    assert sorted(p.name for p in (tmp_path / "set" / "train").iterdir()) == ["r_0.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep", "set"]


def test_bad_parameters_raise_input_error():
    with pytest.raises(InputError, match="style"):
        make_tree("bushy")
    with pytest.raises(InputError, match="scale"):
        make_tree("sparse", scale=0.0)
    tree = make_tree("sparse", seed=0)
    cams, _ = ring_cameras(tree, n_train=1, n_test=0, width=8, height=8)
    with pytest.raises(InputError, match="samples"):
        render_views(tree, cams, samples=0)
    with pytest.raises(InputError, match="n_train"):
        ring_cameras(tree, n_train=0)
    with pytest.raises(InputError, match="cone_radius"):
        Tree(cone_a=[[0, 0, 0]], cone_b=[[0, 0, 1]], cone_radius=[[0, 0]], cone_level=[0],
             bark_rgb=[[0.1, 0.1, 0.1]], leaf_centre=np.zeros((0, 3)), leaf_u=np.zeros((0, 3)),
             leaf_v=np.zeros((0, 3)), leaf_rgb=np.zeros((0, 3)))


# --------------------------------------------------------------------------- vs. plain numpy
def _reference_alpha(tree: Tree, cam, n: int) -> np.ndarray:
    """Brute force per sample: every ray against every primitive, solid-inside tests."""
    h, w = cam.height, cam.width
    sub = (np.arange(n) + 0.5) / n
    ii, jj, bb, aa = np.meshgrid(np.arange(h), np.arange(w), sub, sub, indexing="ij")
    px = np.stack([(jj + aa).ravel(), (ii + bb).ravel()], axis=1)
    d = cam.pixel_rays(px)
    o = cam.centre
    hit = np.zeros(len(d), bool)
    for c, u, v in zip(tree.leaf_centre, tree.leaf_u, tree.leaf_v):
        nrm = np.cross(u, v)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c - o) @ nrm) / (d @ nrm)
        q = o + t[:, None] * d - c
        st = np.linalg.lstsq(np.stack([u, v], axis=1), q.T, rcond=None)[0]
        hit |= (t > 0) & ((st ** 2).sum(axis=0) <= 1.0)
    for a, b, (ra, rb) in zip(tree.cone_a, tree.cone_b, tree.cone_radius):
        length = np.linalg.norm(b - a)
        ez = (b - a) / length
        ex = np.cross(ez, [0.3, 0.5, 0.8])
        ex /= np.linalg.norm(ex)
        ey = np.cross(ez, ex)
        basis = np.stack([ex, ey, ez])
        x0, y0, z0 = basis @ (o - a)
        dx, dy, dz = basis @ d.T
        k = (rb - ra) / length
        r0 = ra + k * z0
        qa = dx ** 2 + dy ** 2 - (k * dz) ** 2
        qb = 2 * (x0 * dx + y0 * dy - k * dz * r0)
        qc = x0 ** 2 + y0 ** 2 - r0 ** 2
        disc = qb ** 2 - 4 * qa * qc
        sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
        with np.errstate(divide="ignore", invalid="ignore"):
            cand = np.stack([(-qb - sq) / (2 * qa), (-qb + sq) / (2 * qa), -z0 / dz,
                             (length - z0) / dz], axis=1)
        cand = np.sort(np.where(np.isfinite(cand), cand, np.nan), axis=1)  # nan last
        mids = 0.5 * (cand[:, 1:] + cand[:, :-1])
        for t in mids.T:
            z = z0 + t * dz
            r = ra + k * z
            inside = (t > 0) & (z >= 0) & (z <= length) & \
                ((x0 + t * dx) ** 2 + (y0 + t * dy) ** 2 <= r ** 2)
            hit |= np.nan_to_num(inside, nan=0).astype(bool)
    return hit.reshape(h, w, n * n).mean(axis=2).astype(np.float32)


def test_ray_tracer_matches_numpy_reference():
    tree = Tree(cone_a=[[0.05, -0.02, -0.6]], cone_b=[[-0.1, 0.08, 0.5]],
                cone_radius=[[0.22, 0.07]], cone_level=[0], bark_rgb=[[0.2, 0.1, 0.05]],
                leaf_centre=[[0.25, 0.3, 0.35]], leaf_u=[[0.3, 0.1, 0.05]],
                leaf_v=[[0.12, 0.25, -0.2]], leaf_rgb=[[0.1, 0.4, 0.1]])
    cams = [look_at("a", (2.6, -1.1, 0.7), (0.02, 0.01, -0.03), (0, 0, 1), width=16, height=16,
                    fov_x_rad=0.9),
            look_at("b", (-0.4, 2.2, 1.9), (0.0, 0.0, 0.0), (0, 0, 1), width=16, height=16,
                    fov_x_rad=1.1)]
    got = render_views(tree, cams, samples=4, shadows=False)
    for k, cam in enumerate(cams):
        want = _reference_alpha(tree, cam, 4)
        assert 0.05 < (want > 0).mean() < 0.95 and ((want > 0) & (want < 1)).any()
        np.testing.assert_array_equal(got[k, ..., 3], want)
    # shadows change colour only
    shaded = render_views(tree, cams, samples=4, shadows=True)
    np.testing.assert_array_equal(shaded[..., 3], got[..., 3])


# --------------------------------------------------------------------------- world scale
def test_scale_leaves_alpha_unchanged():
    alphas = []
    for scale in (1.0, 1e-3, 1e4):
        tree = make_tree("sparse", seed=4, scale=scale)
        lo, hi = tree.bbox
        assert hi[2] - lo[2] == pytest.approx(2.0 * scale)
        cams, _ = ring_cameras(tree, n_train=6, n_test=0, width=64, height=64)
        alphas.append(render_views(tree, cams[::2], samples=4)[..., 3])
    assert (alphas[0] > 0).mean() > 0.1
    for other in alphas[1:]:
        assert np.abs(other - alphas[0]).max() <= 1.0 / 255.0
