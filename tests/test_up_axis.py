"""The bundle's up axis is estimated from the cameras, so a Y-up capture (a COLMAP model's
usual frame) is previewed upright and exported upright, exactly as its Z-up twin."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from treecore.bundle import (Bundle, estimate_up, load_bundle, orbit_axes, orbit_camera,
                             orbit_defaults)
from treecore.camera import look_at
from treecore.grid import Grid
from treecore.imageio import read_image

# +90 degrees about X: x -> x, y -> z, z -> -y (the Z-up scene becomes -Y up, as COLMAP's
# first camera usually sees it). Axis permutations keep the grid the same cells.
R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _ring(up=(0.0, 0.0, 1.0), n=8):
    up = np.asarray(up, float)
    e1, e2, _ = orbit_axes(up)
    return [look_at(f"v{k}", 3 * (math.cos(2 * math.pi * k / n) * e1 + math.sin(2 * math.pi * k / n) * e2)
                    + 0.8 * up, np.zeros(3), up, width=32, height=32, fov_x_rad=0.8) for k in range(n)]


def stored_sideways(cam, orientation):
    """The camera of ``cam``'s photo as a phone stores a portrait shot: pixels turned so that
    showing them by the EXIF ``orientation`` (6 or 8) gives ``cam``'s picture back."""
    import dataclasses

    right, up = cam.world_from_cam[:3, 0], cam.world_from_cam[:3, 1]
    m = cam.world_from_cam.copy()
    # 6: shown turned clockwise, so the stored x is the shown down and y the shown right
    m[:3, 0], m[:3, 1] = (-up, right) if orientation == 6 else (up, -right)
    return dataclasses.replace(cam, world_from_cam=m)


@pytest.mark.parametrize("orientation", [6, 8])
def test_portrait_photos_stored_sideways_keep_the_up_of_their_exif_tag(orientation):
    """A ring of portrait photos stored sideways, in a COLMAP model's -Y-up frame: their stored
    right axes all point up, so only the EXIF orientation tells where up is; with it the
    estimate is exactly the upright one, without it the +Z fallback."""
    cams = [stored_sideways(c, orientation) for c in _ring(up=(0.0, -1.0, 0.0))]
    np.testing.assert_array_equal(estimate_up(cams, [orientation] * len(cams)), [0, -1, 0])
    np.testing.assert_array_equal(estimate_up(cams), [0, 0, 1])


@pytest.mark.parametrize("orientation", range(1, 9))
def test_the_shown_up_of_the_cameras_is_the_shown_top_of_the_pixels(orientation):
    """camera.display_axes and imageio.stored_from_shown read the EXIF tag the same way: the
    top row of the picture as shown lies on the stored image's edge that display_axes calls
    up (camera axes: x right, y up)."""
    import dataclasses

    from treecore.camera import display_axes
    from treecore.imageio import stored_from_shown

    cam = dataclasses.replace(_ring()[0], world_from_cam=np.eye(4))
    up = display_axes(cam, orientation)[1]
    shown = np.zeros((6, 6))
    shown[0] = 1.0
    stored = stored_from_shown(shown, orientation)
    edge = {(0, 1): stored[0], (0, -1): stored[-1], (-1, 0): stored[:, 0], (1, 0): stored[:, -1]}
    assert edge[(int(up[0]), int(up[1]))].min() == 1.0 and stored.sum() == 6


@pytest.mark.parametrize("arc_deg, pitch_deg", [(360, 30), (120, 35), (60, 45), (180, 30)])
def test_estimate_up_ignores_the_cameras_pitch(arc_deg, pitch_deg):
    """Cameras looking down at the tree: their up axes lean towards it, their right axes stay
    level, so a partial arc still gives the world's up exactly."""
    cams = []
    for k in range(5):
        a = math.radians(arc_deg) * k / 5
        eye = 3 * np.array([math.cos(a), math.sin(a), 0.0]) + [0, 0, 3 * math.tan(math.radians(pitch_deg))]
        cams.append(look_at(f"v{k}", eye, np.zeros(3), [0, 0, 1], width=32, height=32, fov_x_rad=0.8))
    np.testing.assert_array_equal(estimate_up(cams), [0, 0, 1])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(0.6), -math.sin(0.6)], [0.0, math.sin(0.6), math.cos(0.6)]])
    turned = [look_at(c.name, tilt @ c.centre, np.zeros(3), tilt @ [0, 0, 1], width=32, height=32,
                      fov_x_rad=0.8) for c in cams]  # the same capture, world up 34 degrees off Z
    np.testing.assert_allclose(estimate_up(turned), tilt @ [0, 0, 1], atol=1e-9)


def test_estimate_up_snaps_to_the_cameras_axis_and_falls_back_to_z():
    np.testing.assert_array_equal(estimate_up(_ring()), [0, 0, 1])
    np.testing.assert_array_equal(estimate_up(_ring((0.0, -1.0, 0.0))), [0, -1, 0])
    tilted = np.array([0.0, math.sin(0.5), math.cos(0.5)])  # 29 degrees off Z: not snapped
    np.testing.assert_allclose(estimate_up(_ring(tilted)), tilted, atol=1e-9)
    np.testing.assert_array_equal(estimate_up([]), [0, 0, 1])
    # cameras whose up axes disagree (half of them upside down): +Z
    cams = _ring((1.0, 0.0, 0.0), 4) + _ring((-1.0, 0.0, 0.0), 4)
    np.testing.assert_array_equal(estimate_up(cams), [0, 0, 1])


@pytest.mark.parametrize("up", [(0, 0, 1), (0, -1, 0), (1, 0, 0), (0.3, -0.2, 0.93)])
def test_orbit_axes_are_a_right_handed_frame_with_up_last(up):
    axes = orbit_axes(up)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    np.testing.assert_allclose(axes[2], np.asarray(up) / np.linalg.norm(up), atol=1e-12)
    if up == (0, 0, 1):
        np.testing.assert_array_equal(axes, np.eye(3))


def _bundle_seen_from(azimuths_deg, elevation_deg=20.0, up=(0.0, 0.0, 1.0), size=(32, 32)):
    """A bundle (no cells) of cameras 3 units from the scene centre at these azimuths."""
    grid = Grid.root(np.full(3, -0.5), 1.0)
    e1, e2, u = orbit_axes(up)
    el = math.radians(elevation_deg)
    cams = [look_at(f"v{k}", 3 * (math.cos(el) * (math.cos(math.radians(a)) * e1
                                                  + math.sin(math.radians(a)) * e2) + math.sin(el) * u),
                    np.zeros(3), u, width=size[0], height=size[1], fov_x_rad=0.8)
            for k, a in enumerate(azimuths_deg)]
    return Bundle(Path("."), {"up": list(up)}, grid, np.zeros((0, 3), np.float32), cams)


def test_the_default_orbit_faces_the_side_the_photos_were_taken_from():
    around = orbit_defaults(_bundle_seen_from(range(0, 360, 30)))
    assert (around.azimuth_deg, around.elevation_deg) == (30.0, 15.0)
    assert around.distance == pytest.approx(3.0) and around.fov_x_deg == pytest.approx(math.degrees(0.8))
    # an arc of photos from azimuth 150 to 250 (none within 30 degrees of azimuth 30): its middle
    arc = orbit_defaults(_bundle_seen_from(range(150, 251, 10), elevation_deg=40.0))
    assert arc.azimuth_deg == pytest.approx(-160.0) and arc.elevation_deg == pytest.approx(40.0)
    # the same in a -Y-up frame, and the orbit camera then looks from that side
    bundle = _bundle_seen_from(range(150, 251, 10), elevation_deg=40.0, up=(0.0, -1.0, 0.0))
    tilted = orbit_defaults(bundle)
    assert (tilted.azimuth_deg, tilted.elevation_deg) == pytest.approx((-160.0, 40.0))
    cam = orbit_camera(bundle, width=32, height=32)
    nearest = max(bundle.cameras, key=lambda c: float(c.centre @ cam.centre))
    assert nearest.name == "v5" and np.allclose(cam.centre, nearest.centre, atol=1e-9)
    # what is given overrides the default (fov_deg: horizontal)
    given = orbit_camera(bundle, azimuth_deg=30.0, elevation_deg=15.0, width=32, height=32)
    assert float(given.centre @ cam.centre) < 0.5 * 9.0


def test_a_square_preview_of_portrait_photos_sees_their_whole_height():
    bundle = _bundle_seen_from(range(0, 360, 30), size=(32, 48))    # portrait: 0.8 rad across
    defaults = orbit_defaults(bundle)
    fov_y = 2 * math.atan(24 / bundle.cameras[0].fy)
    assert defaults.fov_y_deg == pytest.approx(math.degrees(fov_y))
    square = orbit_camera(bundle, width=64, height=64)
    assert 2 * math.atan(32 / square.fy) == pytest.approx(fov_y)    # the photos' height fits
    wide = orbit_camera(bundle, width=128, height=48)                # a landscape view: their width
    assert 2 * math.atan(64 / wide.fx) >= 0.8 - 1e-9
    assert 2 * math.atan(24 / wide.fy) >= fov_y - 1e-9
    given = orbit_camera(bundle, width=64, height=64, fov_deg=30.0)
    assert 2 * math.atan(32 / given.fx) == pytest.approx(math.radians(30.0))


def test_a_y_up_capture_gives_the_z_up_bundle_rotated(tmp_path):
    from treecore.cli import run_pipeline
    from treecore.export_gltf import export_glb, gltf_from_scene
    from treecore.params import PipelineParams, parse_params
    from treecore.synthetic import write_photoset

    z_up = write_photoset(tmp_path / "z_up", n_train=8, n_test=0, width=48, height=48, samples=1)
    y_up = tmp_path / "y_up"
    shutil.copytree(z_up, y_up)
    meta = json.loads((y_up / "transforms_train.json").read_text())
    r4 = np.eye(4)
    r4[:3, :3] = R
    for frame in meta["frames"]:
        frame["transform_matrix"] = (r4 @ np.asarray(frame["transform_matrix"])).tolist()
    (y_up / "transforms_train.json").write_text(json.dumps(meta))
    params = parse_params({"reconstruct": {"grid": {"level": 2}}, "preview_size": 48}, PipelineParams)
    bundles = {}
    for name, photos in (("z", z_up), ("y", y_up)):
        run_pipeline(photos, tmp_path / f"bundle_{name}", params, quiet=True)
        bundles[name] = load_bundle(tmp_path / f"bundle_{name}")
    assert bundles["z"].manifest["up"] == [0.0, 0.0, 1.0]
    assert bundles["y"].manifest["up"] == [0.0, -1.0, 0.0]
    # the orbit camera of the Y-up bundle is the Z-up one, rotated
    for az, el in ((30.0, 15.0), (200.0, -40.0)):
        cz, cy = (orbit_camera(bundles[k], azimuth_deg=az, elevation_deg=el, distance=None, width=48,
                               height=48) for k in "zy")
        np.testing.assert_allclose(cy.world_from_cam, r4 @ cz.world_from_cam, atol=1e-6)
    # so their previews agree (the grid is the same cells, axes permuted)
    pz, py = (read_image(tmp_path / f"bundle_{k}" / "preview.png") for k in "zy")
    assert py[..., 3].mean() > 0.02 and np.abs(py - pz).mean() < 0.01
    # and the GLB maps each bundle's up to glTF +Y
    np.testing.assert_allclose(gltf_from_scene([0, -1, 0]) @ [0, -1, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(gltf_from_scene([0, -1, 0]) @ R, gltf_from_scene([0, 0, 1]), atol=1e-12)
    export_glb(tmp_path / "bundle_y", tmp_path / "y.glb")
