"""Alpha matting of tree photos taken against a distinct background (paper §4, Eq. 3).

The paper extracts alpha with Ruzon & Tomasi's method: pixels are clustered by colour in
LAB, and each unknown pixel is a best-fit interpolation between foreground and background
colour distributions, ``C_p = alpha C_f + (1 - alpha) C_b`` (Eq. 3). We keep that model
and exploit what the capture guarantees: the background (sky, a sheet) is *smooth*.

1. **Background model.** Colours are clustered in LAB (k-means) at ``stats_size``; the
   smooth clusters that own most of the image border seed the background. A polynomial in
   (x, y) per channel is fitted to them and regrown robustly over the image, from a plane
   up to ``bg_poly_degree`` (gradients and vignetting are low-order), and its residual on the
   background pixels, heavily blurred, adds what the polynomial misses. This is C_b at
   every pixel: a small smooth grid, sampled bilinearly.
2. **Trimap.** The noise covariance of the photo on the background is measured at full
   resolution. Certain background: the residual ``C - C_b`` is within ``bg_threshold``
   standard deviations (Mahalanobis). Certain foreground: ``|C - C_b|`` above
   ``fg_threshold`` times the typical foreground distance, eroded by ``erode_px`` so that no
   edge pixel stays certain. The rest is unknown. A user trimap ``<name>.trimap.png``
   beside the photo (0 background, 1 foreground, grey unknown) overrides it: its background
   seeds the model, its certain pixels are kept, and only its unknown pixels are estimated
   (those within the noise of the background still get alpha 0). Whatever is neither
   sky nor sheet (the ground, a building) is foreground to the automatic trimap: paint
   it black in a trimap.
3. **Unmixing.** For each unknown pixel C_b is known, and C_f is taken among candidates: a
   local estimate (certain-foreground colours nearby, filled outwards by push-pull) and the
   image-wide foreground clusters (LAB k-means of the certain foreground). Alpha is the
   projection of ``C - C_b`` on ``C_f - C_b`` for the candidate that fits best, and the
   pure foreground is the regularised solution of Eq. 3 for it. Every step is one pass over
   the pixels (numba), so the cost is linear in the image size and does not depend on how
   much of it is unknown.

The mix is taken as linear in the file's encoding (8-bit sRGB values): a pixel is close to
the area average of what it sees there, and the noise is measured there too. LAB serves the
clustering, as in the paper (which interpolates in LAB, where the mix is not linear).
``method="closed_form"`` runs Levin et al.'s closed-form matting (pymatting) on the same
trimap instead: the accuracy baseline, much slower (see benchmarks/bench_matting.py).
"""
from __future__ import annotations

import logging
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Iterator, Optional

import cv2
import numpy as np

from .._threads import over_range
from ..errors import InputError
from ..imageio import check_image, image_orientation, matte_of, read_image, stored_from_shown, write_image
from ..jsonio import write_json
from ..params import MatteParams
from ..photoset import check_photo_pixels, is_photo_name
from ..progress import Progress
from ._kernels import (CLASS_BACKGROUND, CLASS_FOREGROUND, CLASS_UNKNOWN, NO_CONSTRAINT,
                       _classify, _final_classes, _matte)

log = logging.getLogger(__name__)

__all__ = ["Matte", "auto_trimap", "background_model", "matte_folder",
           "matte_image", "read_trimap"]

BACKGROUND, UNKNOWN, FOREGROUND = 0.0, 0.5, 1.0
"""Trimap values of our arrays (files: 0, grey, 255)."""

_TRIMAP_OF_CLASS = np.array([BACKGROUND, UNKNOWN, FOREGROUND], np.float32)
_NOISE_SAMPLES = 10_000
"""Full-resolution pixels (a regular subsample) that measure the noise and the thresholds."""
_MIN_SEEDS = 32
"""Fewer certain-foreground pixels than this: the clearest unknown pixels seed the colours."""


@dataclass(frozen=True)
class Matte:
    """The matte of one photo.

    Attributes
    ----------
    alpha : np.ndarray [shape=(h, w), dtype=float32, range [0, 1]] coverage
    foreground : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]] pure foreground
        colour C_f of Eq. 3 at every pixel (the nearby foreground colour where alpha = 0)
    classes : np.ndarray [shape=(h, w), dtype=uint8] 0 background, 1 unknown, 2 foreground
    background : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]] the smooth
        model of C_b
    info : figures (noise level, fractions of the trimap, seconds)
    """

    alpha: np.ndarray
    foreground: np.ndarray
    classes: np.ndarray
    background: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def trimap(self) -> np.ndarray:
        """np.ndarray [shape=(h, w), dtype=float32]: 0 background, 0.5 unknown, 1 foreground."""
        return _TRIMAP_OF_CLASS[self.classes]


# --------------------------------------------------------------------------- whole photos
def matte_image(rgb: np.ndarray, trimap: np.ndarray | None = None,
                params: MatteParams | None = None) -> Matte:
    """Alpha and pure foreground colour of a photo of a tree against a smooth background.

    Parameters
    ----------
    rgb : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]] the photo (sRGB values)
    trimap : optional np.ndarray [shape=(h, w), dtype=float32]: 0 background, 1 foreground,
        anything between unknown (as :func:`read_trimap` returns). None: automatic trimap.
    params : :class:`treecore.params.MatteParams`

    Returns
    -------
    Matte

    Raises
    ------
    InputError for a wrong shape, dtype or non-finite values, or when no background can be
    found (the photo has no smooth region at its border and no user trimap is given).

    Examples
    --------
    >>> rgb = np.full((48, 64, 3), 0.8, np.float32); rgb[20:30, 25:35] = (0.2, 0.4, 0.1)
    >>> m = matte_image(rgb)
    >>> float(m.alpha[25, 30]), float(m.alpha[5, 5])
    (1.0, 0.0)
    """
    params = params or MatteParams()
    rgb = _as_rgb(rgb)
    user = _user_classes(trimap, rgb.shape[:2])
    with _threads(params.parallel):
        t0 = time.perf_counter()
        model = _Model.fit(rgb, user, params)
        classes, sums, weights = _classes(rgb, model, params, user)
        t1 = time.perf_counter()
        if params.method == "closed_form":
            alpha, fg = _closed_form(rgb, _TRIMAP_OF_CLASS[classes])
        else:
            alpha, fg = _unmix(rgb, model, classes, sums, weights, params)
    sub = classes[::4, ::4]
    counts = np.bincount(sub.ravel(), minlength=3) / sub.size
    info = dict(model.info)
    info.update(
        noise_rgb=round(float(model.noise_rms), 5),
        t_fg_rgb=round(float(model.t_fg), 4),
        background=round(float(counts[0]), 4),
        unknown=round(float(counts[1]), 4),
        foreground=round(float(counts[2]), 4),
        user_trimap=trimap is not None,
        seconds_trimap=round(t1 - t0, 4),
        seconds_alpha=round(time.perf_counter() - t1, 4),
    )
    return Matte(alpha=alpha, foreground=fg, classes=classes, background=model.bg, info=info)


def auto_trimap(rgb: np.ndarray, params: MatteParams | None = None) -> np.ndarray:
    """The automatic trimap of a photo (step 2 of the module docstring).

    Parameters
    ----------
    rgb : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]]

    Returns
    -------
    trimap : np.ndarray [shape=(h, w), dtype=float32] 0 background, 0.5 unknown, 1 foreground
    """
    params = params or MatteParams()
    rgb = _as_rgb(rgb)
    with _threads(params.parallel):
        model = _Model.fit(rgb, None, params)
        classes, _, _ = _classes(rgb, model, params, None)
    return _TRIMAP_OF_CLASS[classes]


def background_model(rgb: np.ndarray, seeds: np.ndarray | None = None,
                     params: MatteParams | None = None) -> tuple[np.ndarray, float]:
    """Smooth model of the background colour C_b at every pixel (step 1).

    Parameters
    ----------
    rgb : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]]
    seeds : optional np.ndarray [shape=(h, w), dtype=bool] pixels known to be background
        (a user trimap); None finds them by LAB clustering (smooth clusters owning the border)
    params : MatteParams

    Returns
    -------
    background : np.ndarray [shape=(h, w, 3), dtype=float32, range [0, 1]]
    noise_rgb : float, RMS noise of one channel on the background, RGB units
    """
    params = params or MatteParams()
    rgb = _as_rgb(rgb)
    h, w = rgb.shape[:2]
    user = None
    if seeds is not None:
        seeds = np.asarray(seeds, dtype=bool)
        if seeds.shape != (h, w):
            raise InputError(f"seeds has shape {seeds.shape}, expected {(h, w)} as the photo")
        user = np.where(seeds, np.uint8(CLASS_BACKGROUND), np.uint8(NO_CONSTRAINT))
    model = _Model.fit(rgb, user, params)
    return model.bg, float(model.noise_rms)


# --------------------------------------------------------------------------- steps
@dataclass
class _Model:
    """Background model and thresholds of one photo."""

    bg_small: np.ndarray   # [sh, sw, 3] float32
    bg: np.ndarray         # [h, w, 3] float32, bg_small resampled to the photo
    inv_cov: np.ndarray    # [3, 3] float32 inverse noise covariance
    noise_rms: float       # RMS noise per channel (RGB units)
    t_fg: float            # certain-foreground distance (RGB units)
    info: dict

    @classmethod
    def fit(cls, rgb, user, params) -> "_Model":
        h, w = rgb.shape[:2]
        user_bg = None if user is None else user == CLASS_BACKGROUND
        bg_small, inliers, info = _background_small(rgb, user_bg, params)
        bg = _upsample(bg_small, h, w)
        inv_cov, noise_rms, t_fg = _noise_and_thresholds(rgb, bg, inliers, user_bg, params)
        return cls(bg_small, bg, inv_cov, noise_rms, t_fg, info)


def _background_small(rgb, seeds, params) -> tuple[np.ndarray, np.ndarray, dict]:
    """The background model at stats size: (bg_small [sh, sw, 3], inliers [sh, sw], info)."""
    h, w = rgb.shape[:2]
    scale = min(1.0, params.stats_size / max(h, w))
    sw, sh = max(8, round(w * scale)), max(8, round(h * scale))
    step = max(1, int(1 / scale) // 2)  # a strided view first, then a 2x2+ area average
    small = cv2.resize(np.ascontiguousarray(rgb[::step, ::step]), (sw, sh),
                       interpolation=cv2.INTER_AREA)
    if seeds is not None:
        seed_small = cv2.resize(seeds[::step, ::step].astype(np.float32), (sw, sh),
                                interpolation=cv2.INTER_AREA) > 0.999
        if seed_small.sum() < 16:
            raise InputError("the trimap marks (almost) no background pixels (value 0)")
        grow = False
    else:
        seed_small = _background_seeds(cv2.cvtColor(small, cv2.COLOR_RGB2Lab), params)
        grow = True
    design = _grid_design(sh, sw, params.bg_poly_degree)
    values = small.reshape(-1, 3).astype(np.float64)
    seed_flat = seed_small.ravel()
    inliers = seed_flat.copy()
    # robust fit, from a plane up to the full degree: low degrees extrapolate tamely under
    # the tree while the inliers grow over the image; outliers (a trunk) are trimmed
    top = params.bg_poly_degree
    degrees = list(range(min(1, top), top + 1)) + [top]
    for degree in degrees:
        cols = (degree + 1) * (degree + 2) // 2
        fit = np.flatnonzero(inliers)
        fit = fit[:: max(1, len(fit) // 6000)]  # a smooth surface: a few thousand points do
        a = design[fit, :cols]
        coef = np.linalg.solve(a.T @ a + 1e-9 * np.eye(cols), a.T @ values[fit])
        pred = design[:, :cols] @ coef
        resid = np.sqrt(((values - pred) ** 2).sum(axis=1))
        sigma = 1.4826 * float(np.median(resid[inliers])) + 1e-4
        keep = resid < max(3.0 * sigma, 1.5 / 255)
        inliers = keep if grow else seed_flat & keep
        if inliers.sum() < 16:
            inliers = seed_flat.copy()
    pred = pred.reshape(sh, sw, 3).astype(np.float32)
    # what the polynomial misses (clouds, uneven light): the residual on the background
    # pixels, filled and blurred heavily
    mask = inliers.reshape(sh, sw).astype(np.float32)
    resid_img = (small - pred) * mask[:, :, None]
    sigma_px = params.bg_smoothing * max(sw, sh)
    num = cv2.GaussianBlur(resid_img, (0, 0), sigma_px)
    den = cv2.GaussianBlur(mask, (0, 0), sigma_px)
    weight = np.clip(den / 0.05, 0, 1) / np.maximum(den, 1e-3)
    bg_small = np.clip(pred + num * weight[:, :, None], 0, 1).astype(np.float32)
    info = {"background_rms": round(float(np.sqrt(np.mean(resid[inliers] ** 2))), 5),
            "background_inliers": round(float(inliers.mean()), 4)}
    return np.ascontiguousarray(bg_small), inliers.reshape(sh, sw), info


def _background_seeds(lab_small: np.ndarray, params: MatteParams) -> np.ndarray:
    """LAB k-means; the smooth clusters that own most of the border are the background."""
    sh, sw = lab_small.shape[:2]
    pixels = lab_small.reshape(-1, 3)
    rng = np.random.default_rng(0)
    sample = pixels[rng.choice(len(pixels), min(len(pixels), 4000), replace=False)]
    k = min(params.bg_clusters, len(sample))
    centres = _kmeans(sample, k)
    labels = _nearest(pixels, centres).reshape(sh, sw)
    light = lab_small[:, :, 0]
    mean = cv2.blur(light, (5, 5))
    texture = np.sqrt(np.maximum(cv2.blur(light * light, (5, 5)) - mean * mean, 0))
    ring = max(2, round(0.03 * max(sh, sw)))
    border = np.zeros((sh, sw), bool)
    border[:ring], border[-ring:], border[:, :ring], border[:, -ring:] = True, True, True, True
    scores = np.zeros(len(centres))
    for c in range(len(centres)):
        members = labels == c
        if not members.any():
            continue
        share = float((members & border).sum()) / border.sum()
        smooth = 1.0 / (1.0 + float(np.median(texture[members])) / params.bg_texture_l)
        scores[c] = share * smooth
    best = int(np.argmax(scores))
    if scores[best] < 0.02:
        raise InputError("no smooth background found at the photo's border: the automatic "
                         "matte needs the tree in front of sky or a sheet (or a trimap "
                         "<name>.trimap.png: 0 background, 1 tree, grey unknown)")
    # a sky gradient splits into several clusters: take every smooth cluster that owns a
    # good part of the border (the robust fit rejects what does not fit one smooth surface)
    chosen = scores >= 0.25 * scores[best]
    seeds = chosen[labels] & (texture < 3.0 * params.bg_texture_l)
    return seeds if seeds.sum() >= 16 else labels == best


def _noise_and_thresholds(rgb, bg, inliers_small, user_bg, params):
    """Noise covariance on the background (full resolution, subsampled) and t_fg.

    Returns (inverse covariance [3, 3] float32, RMS noise per channel, t_fg in RGB units).
    """
    h, w = rgb.shape[:2]
    sh, sw = inliers_small.shape
    step = max(1, int(np.sqrt(h * w / _NOISE_SAMPLES)))
    first = step // 2
    ii = np.arange(first, h, step)
    jj = np.arange(first, w, step)
    grid = (slice(first, None, step), slice(first, None, step))
    colours = rgb[grid].reshape(-1, 3).astype(np.float64)
    resid = colours - bg[grid].reshape(-1, 3)
    seeds = inliers_small[(ii * sh // h)][:, (jj * sw // w)].ravel()
    if user_bg is not None:
        seeds &= user_bg[grid].ravel()
    floor = np.eye(3) * (1.0 / 255) ** 2 / 12  # 8-bit quantisation
    r = resid[seeds] if seeds.sum() >= 16 else resid
    r = r - r.mean(axis=0)
    cov = r.T @ r / len(r) + floor
    for _ in range(3):  # trim what is not noise (mixed pixels): chi2(3) 99.9 % at d2 = 16.3
        d2 = ((r @ np.linalg.inv(cov)) * r).sum(axis=1)
        kept = r[d2 < 16.27]
        if len(kept) < 16:
            break
        cov = kept.T @ kept / len(kept) / 0.9733 + floor  # 0.9733: variance kept by the trim
    noise_rms = float(np.sqrt(np.trace(cov) / 3))
    dist = np.sqrt((resid ** 2).sum(axis=1))
    clear = dist > 8 * params.bg_threshold * noise_rms
    typical = float(np.median(dist[clear])) if clear.sum() > 16 else 0.0
    t_fg = max(params.fg_threshold * typical, 2.0 * params.bg_threshold * noise_rms * np.sqrt(3))
    return np.ascontiguousarray(np.linalg.inv(cov), np.float32), noise_rms, float(t_fg)


def _classes(rgb, model: _Model, params, user):
    """Classes (uint8 [h, w]: 0 background, 1 unknown, 2 foreground) and the foreground
    colours on tiles (sums [bh, bw, 3], weights [bh, bw]) that seed the fill."""
    h, w = rgb.shape[:2]
    block = params.fill_block
    bh, bw = -(-h // block), -(-w // block)
    sums = np.empty((bh, bw, 3), np.float32)
    weights = np.empty((bh, bw), np.float32)
    classes = np.empty((h, w), np.uint8)
    has_user = user is not None
    user = user if has_user else np.zeros((1, 1), np.uint8)
    t_bg2, t_fg = np.float32(params.bg_threshold ** 2), np.float32(model.t_fg)
    erode = params.erode_px
    raw = np.empty((h, w), np.uint8)
    over_range(_classify, h, rgb, model.bg, model.inv_cov, t_bg2, t_fg, raw)
    if erode > 1:  # the kernel below erodes once; the rest here
        fg = raw == CLASS_FOREGROUND
        core = cv2.erode(fg.view(np.uint8), np.ones((3, 3), np.uint8), iterations=erode - 1,
                         borderType=cv2.BORDER_REPLICATE)
        raw[fg & (core == 0)] = CLASS_UNKNOWN
    over_range(_final_classes, weights.shape[0], rgb, raw, user, has_user, erode > 0, block, classes, sums,
               weights)
    return classes, sums, weights


def _unmix(rgb, model: _Model, classes, sums, weights, params):
    h, w = classes.shape
    block = params.fill_block
    if weights.sum() * block * block < _MIN_SEEDS:
        # only thin structures, no certain foreground: the clearest unknown pixels seed
        unknown = classes == CLASS_UNKNOWN
        if not unknown.any():
            log.debug("no foreground found: the photo shows only background")
            return np.zeros((h, w), np.float32), np.ascontiguousarray(rgb.copy())
        resid = rgb - model.bg
        dist = np.linalg.norm(resid, axis=2)
        d2 = np.einsum("ijk,kl,ijl->ij", resid, model.inv_cov, resid)
        clear = unknown & (d2 >= (2 * params.bg_threshold) ** 2)  # not a noise outlier
        if not clear.any():
            log.debug("no foreground found: the photo shows only background")
            return np.zeros((h, w), np.float32), np.ascontiguousarray(rgb.copy())
        seeds = clear & (dist >= np.percentile(dist[clear], 90))
        sums, weights = _tile_sums(rgb, seeds, block)
    bh, bw = weights.shape
    # tile (a, b) covers pixels [block a, block (a + 1)): resampled onto the pixel grid, it
    # is the C_f of the background pixels and the local candidate of the unknown ones
    fg = cv2.resize(_push_pull(sums, weights), (bw * block, bh * block),
                    interpolation=cv2.INTER_LINEAR)
    if fg.shape[:2] != (h, w):
        fg = fg[:h, :w]
    fg = np.ascontiguousarray(fg, dtype=np.float32)
    clusters = _foreground_clusters(sums, weights, params)
    alpha = np.zeros((h, w), np.float32)
    good_fit = 9.0 * model.noise_rms ** 2  # 3 x the mean residual of pure noise, chi2(3)
    over_range(_matte, h, rgb, model.bg, classes, clusters, np.float32(params.cluster_penalty),
               np.float32(good_fit), np.float32(params.fg_regularisation), alpha, fg)
    return alpha, fg


def _foreground_clusters(sums, weights, params) -> np.ndarray:
    """Mean RGB of the LAB k-means clusters of the foreground tiles' colours, [k, 3] float32."""
    full = weights >= 0.5
    if full.sum() < 16:
        full = weights > 0
    colours = (sums[full] / weights[full][:, None]).astype(np.float32).reshape(-1, 3)
    rng = np.random.default_rng(1)
    if len(colours) > 2000:
        colours = colours[rng.choice(len(colours), 2000, replace=False)]
    lab = cv2.cvtColor(np.ascontiguousarray(colours[None]), cv2.COLOR_RGB2Lab)[0]
    k = max(1, min(params.fg_clusters, len(colours) // 8))
    centres = _kmeans(lab, k)
    labels = _nearest(lab, centres)
    out = np.array([colours[labels == j].mean(axis=0) for j in range(len(centres))
                    if (labels == j).any()], dtype=np.float32)
    return np.ascontiguousarray(out.reshape(-1, 3))


def _closed_form(rgb, tri) -> tuple[np.ndarray, np.ndarray]:
    try:
        from pymatting import estimate_alpha_cf, estimate_foreground_ml
    except ImportError:
        raise InputError("method 'closed_form' needs pymatting (pip install pymatting)") from None
    alpha = estimate_alpha_cf(rgb.astype(np.float64), tri.astype(np.float64)).astype(np.float32)
    fg = estimate_foreground_ml(rgb.astype(np.float64), alpha.astype(np.float64))
    return np.ascontiguousarray(alpha), np.ascontiguousarray(np.clip(fg, 0, 1), np.float32)


# --------------------------------------------------------------------------- files
def read_trimap(path: str | os.PathLike, shape: tuple[int, int] | None = None,
                orientation: int = 1) -> np.ndarray:
    """Read a user trimap image: black (0) background, white (1) foreground, grey unknown.

    Any image format and bit depth; colour trimaps are averaged to grey. Values below 0.1
    are background, above 0.9 foreground, the rest unknown. A trimap is painted on the photo
    as it is shown: for a photo with an EXIF ``orientation`` tag it is turned back to the
    stored pixels, unless it has their size where the shown photo is turned by 90 degrees
    (then it can only have been made on the stored pixels).

    Parameters
    ----------
    shape : (h, w) of the photo's stored pixels, which the trimap must match, or None
    orientation : the photo's EXIF orientation (``imageio.image_orientation``)

    Returns
    -------
    trimap : np.ndarray [shape=(h, w), dtype=float32] values in {0, 0.5, 1}

    Raises
    ------
    InputError when unreadable, of another size than the photo, or without background.
    """
    img = read_image(path)
    grey = img[:, :, :3].mean(axis=2) if img.shape[2] >= 3 else img[:, :, 0]
    if shape is not None and orientation != 1:
        shown = (shape[1], shape[0]) if orientation >= 5 else tuple(shape)
        if grey.shape == shown:
            grey = np.ascontiguousarray(stored_from_shown(grey, orientation))
    if shape is not None and grey.shape != tuple(shape):
        raise InputError(f"{path}: trimap is {grey.shape[1]}x{grey.shape[0]} but its photo is "
                         f"{shape[1]}x{shape[0]}")
    tri = _quantise_trimap(grey)
    if not (tri == BACKGROUND).any():
        raise InputError(f"{path}: the trimap has no background pixels (black, value 0)")
    return tri


def matte_folder(photos: list[tuple[str, str | os.PathLike]], out_dir: str | os.PathLike,
                 params: MatteParams | None = None, progress: Progress | None = None) -> dict:
    """Matte every photo that has no alpha yet.

    For each ``(name, path)`` writes ``out_dir/<name>.alpha.png`` (16-bit grey, linear
    coverage) and ``out_dir/<name>.fg.png`` (8-bit sRGB, the pure foreground colour C_f of
    Eq. 3), each atomically, then ``out_dir/manifest.json``. A user trimap beside the photo,
    ``<name><params.trimap_suffix>.png`` (default ``<name>.trimap.png``: 0 background,
    255 foreground, grey unknown), replaces the automatic one. Photos that carry a matte (an
    alpha channel with some pixel at least half background: ``treecore.imageio.is_matte``)
    are already matted and skipped; so are trimap files listed by mistake. A photo whose alpha is opaque
    everywhere (an RGBA export of a plain photo) is matted from its colour.

    Parameters
    ----------
    photos : list of (name, path): frame name (``stem`` of the file) and image file
    out_dir : output folder (created once every photo and trimap has been checked)
    params : MatteParams
    progress : optional ``progress(done, total)``, once per photo

    Returns
    -------
    report : dict with ``matted`` (names), ``skipped`` ({name: reason}), ``photos``
        ({name: figures of :attr:`Matte.info`}), ``seconds``

    Raises
    ------
    InputError naming the photo or trimap file that is unreadable or does not fit; every
    photo is decoded once first (``check_image``), so a bad one stops the run before any
    photo is matted or ``out_dir`` is made.
    """
    params = params or MatteParams()
    progress = progress or (lambda done, total: None)
    out_dir = Path(out_dir)
    start = time.perf_counter()
    report: dict = {"matted": [], "skipped": {}, "photos": {}}
    names = [str(name) for name, _ in photos]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"photos share the name(s) {', '.join(dup[:5])}")
    for name, path in photos:  # a bad photo or trimap found before any is matted: no half-matted folder
        check_photo_pixels(path)
        width, height, channels = check_image(path)
        tri_path = _trimap_of(str(name), Path(path), params)
        if tri_path is not None and channels in (2, 4) and matte_of(read_image(path)) is not None:
            tri_path = None  # a photo with a matte of its own: its trimap is not used (decoded only then)
        if tri_path is not None:
            read_trimap(tri_path, (height, width), image_orientation(path))
    out_dir.mkdir(parents=True, exist_ok=True)
    for k, (name, path) in enumerate(photos):
        path = Path(path)
        name = str(name)
        if name.endswith(params.trimap_suffix):
            report["skipped"][name] = "a trimap, not a photo"
            progress(k + 1, len(photos))
            continue
        img = read_image(path)
        if matte_of(img) is not None:
            report["skipped"][name] = "already has alpha"
            log.info("%s: has an alpha channel; not matted", path)
            progress(k + 1, len(photos))
            continue
        if img.shape[2] in (2, 4):
            log.info("%s: its alpha channel is opaque everywhere, no matte: matted from its colour", path)
        rgb = np.repeat(img[:, :, :1], 3, axis=2) if img.shape[2] <= 2 else img[:, :, :3]
        tri_path = _trimap_of(name, path, params)
        trimap = (read_trimap(tri_path, rgb.shape[:2], image_orientation(path))
                  if tri_path is not None else None)
        try:
            matte = matte_image(np.ascontiguousarray(rgb), trimap, params)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None
        if not (matte.alpha > 0).any():
            log.warning("%s: no foreground found: the photo shows only background", path)
        write_image(out_dir / f"{name}.alpha.png", matte.alpha, bits=16)
        write_image(out_dir / f"{name}.fg.png", matte.foreground, bits=8)
        report["matted"].append(name)
        report["photos"][name] = {"trimap": tri_path.name if trimap is not None else None,
                                  **matte.info}
        log.info("%s: matted (%s trimap, %.0f %% unknown) in %.2f s", path,
                 "user" if trimap is not None else "automatic", 100 * matte.info["unknown"],
                 matte.info["seconds_trimap"] + matte.info["seconds_alpha"])
        progress(k + 1, len(photos))
    report["seconds"] = round(time.perf_counter() - start, 3)
    write_json(out_dir / "manifest.json", {"stage": "matte", "params": params.model_dump(),
                                           **report})
    return report


# --------------------------------------------------------------------------- helpers
def _as_rgb(rgb) -> np.ndarray:
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(f"rgb has shape {arr.shape}, expected (h, w, 3)")
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise InputError(f"rgb is {arr.shape[1]}x{arr.shape[0]}; at least 8x8 pixels needed")
    if arr.dtype != np.float32:
        raise InputError(f"rgb has dtype {arr.dtype}, expected float32 in [0, 1]")
    if not np.isfinite(arr).all():
        raise InputError("rgb holds non-finite values")
    return np.ascontiguousarray(arr)


@contextmanager
def _threads(parallel: bool) -> Iterator[None]:
    """numba threads: all of them, or one (``parallel=False``); results are identical."""
    import numba

    old = numba.get_num_threads()
    numba.set_num_threads(old if parallel else 1)
    try:
        yield
    finally:
        numba.set_num_threads(old)


def _trimap_of(name: str, path: Path, params: MatteParams) -> Optional[Path]:
    """The user's trimap ``<name><trimap_suffix>.<image extension, any case>`` beside photo
    ``path`` (a photo, not itself a trimap), else None; InputError when there are two. The
    caller passes over a photo that carries a matte. (Only ``.png`` was looked for, while
    the photo listing passed over ``a.trimap.PNG`` or ``a.trimap.jpg`` as a trimap: such a
    file was used for nothing, without a word.)"""
    if name.endswith(params.trimap_suffix):
        return None
    wanted = f"{name}{params.trimap_suffix}"
    found = sorted(p for p in path.parent.iterdir()
                   if p.name.startswith(wanted) and is_photo_name(p.name)
                   and p.name[:-len(p.suffix)] == wanted and p.is_file())
    if len(found) > 1:
        raise InputError(f"{path}: two trimaps for this photo, {found[0].name} and "
                         f"{found[1].name}: keep one")
    return found[0] if found else None


def _user_classes(trimap, shape) -> np.ndarray | None:
    """A user trimap as classes (uint8 [h, w]: 0 background, 1 unknown, 2 foreground)."""
    if trimap is None:
        return None
    tri = np.asarray(trimap, dtype=np.float32)
    if tri.shape != tuple(shape):
        raise InputError(f"trimap has shape {tri.shape}, expected {tuple(shape)} as the photo")
    if not np.isfinite(tri).all():
        raise InputError("trimap holds non-finite values")
    user = np.full(tri.shape, CLASS_UNKNOWN, np.uint8)
    user[tri < 0.1] = CLASS_BACKGROUND
    user[tri > 0.9] = CLASS_FOREGROUND
    return user


def _tile_sums(rgb, mask, block) -> tuple[np.ndarray, np.ndarray]:
    """Premultiplied mean colour of ``mask`` pixels and their fraction per block-wide tile."""
    h, w = mask.shape
    bh, bw = -(-h // block), -(-w // block)
    m = np.zeros((bh * block, bw * block), np.float32)
    m[:h, :w] = mask
    c = np.zeros((bh * block, bw * block, 3), np.float32)
    c[:h, :w] = rgb * mask[:, :, None]
    weights = m.reshape(bh, block, bw, block).mean(axis=(1, 3))
    sums = c.reshape(bh, block, bw, block, 3).mean(axis=(1, 3))
    return np.ascontiguousarray(sums, np.float32), np.ascontiguousarray(weights, np.float32)


def _quantise_trimap(grey: np.ndarray) -> np.ndarray:
    tri = np.full(grey.shape, UNKNOWN, np.float32)
    tri[grey < 0.1] = BACKGROUND
    tri[grey > 0.9] = FOREGROUND
    return tri


def _upsample(grid: np.ndarray, h: int, w: int) -> np.ndarray:
    """A small smooth [gh, gw, 3] field resampled (bilinear) to [h, w, 3] float32."""
    if grid.shape[:2] == (h, w):
        return np.ascontiguousarray(grid, dtype=np.float32)
    return np.ascontiguousarray(cv2.resize(grid, (w, h), interpolation=cv2.INTER_LINEAR),
                                dtype=np.float32)


@lru_cache(maxsize=8)
def _grid_design(sh: int, sw: int, degree: int) -> np.ndarray:
    """:func:`_poly_design` of the pixel grid of a (sh, sw) image (cached, read-only)."""
    yy, xx = np.mgrid[0:sh, 0:sw]
    design = _poly_design(xx.ravel() / max(sw - 1, 1), yy.ravel() / max(sh - 1, 1), degree)
    design.setflags(write=False)
    return design


def _poly_design(x: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """Monomials x^i y^j, i + j <= degree, of coordinates in [0, 1] mapped to [-1, 1],
    ordered by total degree (the first (d + 1)(d + 2) / 2 columns span degree d)."""
    x = 2 * x.astype(np.float64) - 1
    y = 2 * y.astype(np.float64) - 1
    xp = [np.ones_like(x)]
    yp = [np.ones_like(y)]
    for _ in range(degree):
        xp.append(xp[-1] * x)
        yp.append(yp[-1] * y)
    return np.stack([xp[d - j] * yp[j] for d in range(degree + 1) for j in range(d + 1)], axis=1)


def _kmeans(samples: np.ndarray, k: int) -> np.ndarray:
    """k-means centres [k', 3] of samples [n, 3] (k' <= k; the mean when n < 2 k)."""
    data = np.ascontiguousarray(samples, dtype=np.float32).reshape(-1, 3)
    if len(data) < 2 * k:
        return data.mean(axis=0, keepdims=True)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, _, centres = cv2.kmeans(data, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32).reshape(-1, 3)


def _nearest(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest centre of each point (|p|^2 is common to all: left out)."""
    d = (centres * centres).sum(axis=1)[None, :] - 2.0 * (points @ centres.T)
    return np.argmin(d, axis=1)


def _push_pull(sums: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Fill colours where ``weights`` is 0 from nearby weighted ones (push-pull).

    sums [h, w, 3] float32: weight-premultiplied colours; weights [h, w] float32 in [0, 1].
    Returns the filled colours [h, w, 3] float32.
    """
    levels = [(sums, weights)]
    while min(levels[-1][1].shape) > 4:
        vw, wt = levels[-1]
        levels.append((cv2.pyrDown(vw), cv2.pyrDown(wt)))
    vw, wt = levels[-1]
    mean = vw.reshape(-1, 3).sum(axis=0) / max(float(wt.sum()), 1e-6)
    filled = np.where(wt[:, :, None] > 1e-6, vw / np.maximum(wt, 1e-6)[:, :, None], mean)
    for vw, wt in reversed(levels[:-1]):
        up = cv2.pyrUp(filled.astype(np.float32), dstsize=(wt.shape[1], wt.shape[0]))
        t = np.clip(wt / 0.2, 0, 1)[:, :, None]
        filled = t * (vw / np.maximum(wt, 1e-6)[:, :, None]) + (1 - t) * up
    return np.ascontiguousarray(filled, dtype=np.float32)
