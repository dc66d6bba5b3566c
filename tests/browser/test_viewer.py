"""The WebGL2 viewer in headless Chromium (software GL) against the CPU compositor."""
from __future__ import annotations

import json
from urllib.parse import urlencode

import numpy as np
import pytest

from treecore.bundle import load_bundle, orbit_camera
from treecore.imageio import read_image
from treecore.lod import bundle_lod, render_lod, select_cells
from treecore.render.billboards import bundle_packed, render_billboards
from treecore.render.guide import GUIDE, guide_bundle_render, midway

from .conftest import Served, make_big_bundle, psnr

pytestmark = pytest.mark.browser

BG = (0.5, 0.55, 0.6)


def _url(base: str, **params) -> str:
    """The viewer's URL; the billboards alone (guide 0) unless ``guide`` is given."""
    params.setdefault("hud", 0)
    params.setdefault("guide", 0)
    params.setdefault("bg", ",".join(str(v) for v in BG))
    return base + "?" + urlencode(params)


def _shot(browser, url: str, out, w: int, h: int) -> tuple[np.ndarray, dict]:
    result = browser({"url": url, "task": "viewer", "out": str(out), "width": w + 40, "height": h + 40})
    img = read_image(out)[:, :, :3] * 255.0
    assert img.shape[:2] == (h, w), img.shape
    return img, result


def _finest(bundle, cam, texel_filter: str = "area", views: str = "tree") -> np.ndarray:
    """The CPU compositor (finest cells) over BG."""
    return render_billboards(bundle.grid.centres(), bundle.grid.cell_size, bundle_packed(bundle),
                             bundle.cameras, cam, background=BG, texel_filter=texel_filter,
                             view_selection=views)


def _finest_straight(bundle, cam) -> np.ndarray:
    """The CPU compositor (finest cells), straight RGBA over nothing, as the guide takes it."""
    return render_billboards(bundle.grid.centres(), bundle.grid.cell_size, bundle_packed(bundle),
                             bundle.cameras, cam)


def _cpu(rgba: np.ndarray) -> np.ndarray:
    """The compositor's float RGBA over BG as 8-bit values."""
    return np.rint(np.clip(rgba[:, :, :3], 0, 1) * 255.0)


@pytest.mark.parametrize("az, el, dist, texel_filter, views, draw", [
    (30.0, 15.0, None, "area", "tree", "pulled"),
    (115.0, 40.0, 2.6, "area", "tree", "instanced"),
    (-60.0, 5.0, 3.2, "bilinear", "tree", "pulled"),
    (200.0, 25.0, 3.0, "area", "cell", "pulled")])
def test_viewer_matches_cpu_compositor(browser, viewer_url, small_bundle, tmp_path, az, el, dist,
                                       texel_filter, views, draw):
    bundle = load_bundle(small_bundle)
    w, h = 256, 192
    params = {"az": az, "el": el, "w": w, "h": h, "lod": 0, "filter": texel_filter, "views": views,
              "draw": draw}
    if dist is not None:
        params["dist"] = dist
    gl, result = _shot(browser, _url(viewer_url, **params), tmp_path / "gl.png", w, h)
    cam = orbit_camera(bundle, azimuth_deg=az, elevation_deg=el, distance=dist, width=w, height=h)
    ref = _cpu(_finest(bundle, cam, texel_filter, views))
    value = psnr(gl, ref)
    print(f"viewer vs CPU compositor az={az} el={el} dist={dist} {texel_filter} views={views} draw={draw}: PSNR {value:.1f} dB, "
          f"max |diff| {np.abs(gl - ref).max():.0f}/255, stats {json.dumps(result['stats'])}")
    assert value >= 30.0
    assert result["stats"]["cells"] > 0.9 * len(bundle.grid) and result["stats"]["draw"] == draw


@pytest.mark.parametrize("az, el, draw", [(18.0, 20.0, "pulled"), (-54.0, 10.0, "instanced")])
def test_viewer_volume_guide_matches_cpu(browser, viewer_url, small_bundle, tmp_path, az, el, draw):
    """The viewer's default between input views: the billboards' coverage guided by the volume,
    as treecore.render.guide gives it on the CPU (at the same share), and not the billboards alone."""
    bundle = load_bundle(small_bundle)
    w, h = 256, 192
    cam = orbit_camera(bundle, azimuth_deg=az, elevation_deg=el, distance=None, width=w, height=h)
    share = GUIDE * midway(bundle.cameras, bundle.grid.centres().mean(axis=0), cam)
    assert share > 0.2, share   # a view well away from the input views
    gl, result = _shot(browser, _url(viewer_url, az=az, el=el, w=w, h=h, lod=0, guide=GUIDE, draw=draw),
                       tmp_path / "guided.png", w, h)
    alone = _finest(bundle, cam)
    guided = guide_bundle_render(bundle, cam, _finest_straight(bundle, cam))
    over = guided[:, :, :3] * guided[:, :, 3:] + (1.0 - guided[:, :, 3:]) * np.asarray(BG, np.float32)
    ref, ref_alone = _cpu(over), _cpu(alone)
    value, vs_alone = psnr(gl, ref), psnr(gl, ref_alone)
    print(f"viewer guided vs CPU guided az={az} el={el} share={share:.2f}: PSNR {value:.1f} dB "
          f"(against the billboards alone {vs_alone:.1f} dB; CPU guided vs alone {psnr(ref, ref_alone):.1f} dB), "
          f"max |diff| {np.abs(gl - ref).max():.0f}/255, stats {json.dumps(result['stats'])}")
    assert result["stats"]["guide"] == pytest.approx(share, abs=1e-6) and result["stats"]["guide_off"] is None
    assert value >= 40.0
    assert value >= vs_alone + 5.0   # the guide is drawn, not the billboards alone


def test_viewer_orbits_about_the_bundles_up_axis(browser, small_bundle, tmp_path):
    """A bundle whose manifest says -Y up: the viewer's orbit is treecore.bundle.orbit_camera's."""
    import shutil

    from treecore.viewer import make_server

    from .conftest import Served

    folder = tmp_path / "y_up"
    shutil.copytree(small_bundle, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["up"] = [0.0, -1.0, 0.0]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    bundle = load_bundle(folder)
    served = Served(make_server(folder, port=0))
    try:
        w, h = 256, 192
        gl, _ = _shot(browser, _url(served.url, az=70.0, el=25.0, w=w, h=h, lod=0), tmp_path / "gl.png", w, h)
    finally:
        served.close()
    cam = orbit_camera(bundle, azimuth_deg=70.0, elevation_deg=25.0, distance=None, width=w, height=h)
    ref = _cpu(_finest(bundle, cam))
    z_cam = orbit_camera(load_bundle(small_bundle), azimuth_deg=70.0, elevation_deg=25.0, distance=None,
                         width=w, height=h)
    assert psnr(_cpu(_finest(bundle, z_cam)), ref) < 25.0  # the up axis changes the view
    value = psnr(gl, ref)
    print(f"viewer vs CPU compositor, -Y up bundle: PSNR {value:.1f} dB")
    assert value >= 30.0


def test_viewer_lod_matches_cpu_lod(browser, viewer_url, small_bundle, tmp_path):
    """From far away the viewer and treecore.lod.render_lod pick the same coarse cells."""
    bundle = load_bundle(small_bundle)
    lod = bundle_lod(bundle)
    w = h = 200
    cam = orbit_camera(bundle, azimuth_deg=-40, elevation_deg=20, distance=14.0, width=w, height=h)
    picks = select_cells(lod, cam)
    counts = {lv.level: len(p) for lv, p in zip(lod.levels, picks)}
    assert counts[lod.levels[0].level] == 0 and sum(counts.values()) > 0, counts  # coarse only
    gl, result = _shot(browser, _url(viewer_url, az=-40, el=20, dist=14.0, w=w, h=h),
                       tmp_path / "lod.png", w, h)
    assert {int(k): v for k, v in result["stats"]["levels"].items()} == counts
    ref = _cpu(render_lod(bundle, cam, lod=lod, background=BG))
    full = _cpu(_finest(bundle, cam))
    value, vs_full = psnr(gl, ref), psnr(ref, full)
    print(f"LOD far view: levels {counts}; viewer vs CPU LOD PSNR {value:.1f} dB; CPU LOD vs CPU "
          f"finest {vs_full:.1f} dB")
    assert value >= 30.0
    assert vs_full >= 25.0   # the coarse level stands for its children


def test_viewer_explicit_camera_and_errors(browser, viewer_url, small_bundle, tmp_path):
    """?camera= takes a nerfstudio frame (an input view here); a bad parameter is reported."""
    bundle = load_bundle(small_bundle)
    frame = bundle.manifest["views"][3]
    w, h = frame["w"], frame["h"]
    gl, _ = _shot(browser, _url(viewer_url, camera=json.dumps(frame), w=w, h=h, lod=0),
                  tmp_path / "input.png", w, h)
    ref = _cpu(_finest(bundle, bundle.cameras[3]))
    print(f"viewer vs CPU compositor at input view 3 (the exact filter): PSNR {psnr(gl, ref):.1f} dB")
    assert psnr(gl, ref) >= 30.0
    bad = browser({"url": _url(viewer_url, filter="nearest"), "task": "viewer", "expect_error": True})
    assert "filter=nearest" in bad["error"]


def test_orbit_zoom_and_keys(browser, viewer_url):
    r = browser({"url": _url(viewer_url, az=30, el=15, dist=4.0, w=200, h=200), "task": "viewer",
                 "drag": [50, -25], "wheel": 200, "key": "l", "width": 300, "height": 300})
    after = r["after"]
    assert after["orbit"]["az"] == pytest.approx(30 - 0.4 * 50, abs=0.5)
    assert after["orbit"]["el"] == pytest.approx(15 - 0.4 * 25, abs=0.5)
    assert after["orbit"]["dist"] == pytest.approx(4.0 * np.exp(0.2), rel=0.05)
    assert after["lod"] is False and after["frames"] > 1
    assert "az=10" in after["url"]


def test_key_g_toggles_the_volume_guide(browser, viewer_url):
    """G: from the bundle's guide (0.5) to the billboards alone, and the frame drawn so."""
    url = _url(viewer_url, az=18, el=20, w=160, h=120, guide=GUIDE)
    before = browser({"url": url, "task": "viewer"})["stats"]
    r = browser({"url": url, "task": "viewer", "drag": [0, 0], "key": "g", "width": 300, "height": 300})
    assert before["guide"] > 0.2 and r["after"]["guide"] == 0 and r["after"]["share"] == 0


def test_frame_time_50k_cells(browser, tmp_path_factory, capsys):
    """Frame time of 50,000 cells at 1024 x 1024 in software GL (printed; no bound asserted)."""
    from treecore.viewer import make_server

    folder = make_big_bundle(tmp_path_factory.mktemp("big") / "bundle", n_cells=50_000)
    served = Served(make_server(folder, port=0, lod=False))
    try:
        out = {}
        for mode in ("pulled", "instanced"):
            r = browser({"url": _url(served.url, w=1024, h=1024, draw=mode), "task": "viewer",
                         "width": 1100, "height": 1100, "benchmark": 5, "timeout_ms": 600000},
                        timeout=900)
            out[mode] = r["benchmark"]
            assert r["stats"]["guide"] == 0 and "no sub-cell density fit" in r["stats"]["guide_off"]
        for mode, b in out.items():
            with capsys.disabled():   # shown in the CI log even when the test passes
                print(f"\nviewer frame time, {b['cells']} cells at {b['width']}x{b['height']}, {mode} "
                      f"({b['framebuffer']}, {b['renderer']}): median {b['median_ms']:.0f} ms, "
                      f"min {b['min_ms']:.0f} ms over {b['frames']} frames")
            assert b["cells"] == 50_000 and b["width"] == 1024
    finally:
        served.close()
