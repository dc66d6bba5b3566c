"""Frozen parameter models of every stage (resolved values go into each manifest).

treecore takes these as arguments only; ``worker.settings.Settings`` nests them and reads
the environment. Unknown fields are rejected so that a typo in a params JSON is an error.
"""
from __future__ import annotations

from typing import Annotated, Literal, Optional, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import InputError


class _Params(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    """Unknown fields and non-finite numbers (NaN, Infinity) are errors (DESIGN "Numerics")."""


_Unit = Annotated[float, Field(ge=0.0, le=1.0)]
MAX_LEVEL = 5
"""Deepest grid level (243^3 finest cells; level 5 already takes 1.7 GB and 29 s here)."""
MAX_PHOTO_PIXELS = 80_000_000
"""Largest width x height of one photo, checked from its header before it is decoded: a
photo is held as float32 RGBA (16 bytes a pixel: 1.3 GB at this size), and a small file
can name a huge image (a 16384² PNG of 1.3 MB asked for 4 GiB)."""


BillboardRule = Literal["cell", "area"]
BILLBOARD_RULES = get_args(BillboardRule)
"""The billboard edge rules (``TextureParams.billboard``): a textures' or a manifest's must be one."""
MIN_BOX_EXTENT, MAX_BOX_EXTENT = 1e-6, 1e12
"""A scene box's extent on each axis and its corner's distance from the origin on each
axis, scene units: beyond these its cells' float32 centres and sizes underflow or overflow
the projections (the cameras' units are the same)."""


def box_problem(box_min, side: float) -> Optional[str]:
    """What is wrong with a root cell (``box_min`` 3 floats, ``side``, scene units), as the
    end of a sentence naming it, or None when the corner is finite and within
    ``MAX_BOX_EXTENT`` of the origin on every axis and the side in [MIN_BOX_EXTENT,
    MAX_BOX_EXTENT]. The one test of every scene box: a user's, the visual hull's, a bundle's."""
    try:
        if isinstance(box_min, (str, bytes)):  # "123" is no 3-vector
            raise TypeError
        corner = [float(x) for x in box_min]
        side = float(side)
    except (TypeError, ValueError):
        corner, side = [], float("nan")
    if len(corner) != 3 or not all(abs(x) < float("inf") for x in corner + [side]):
        return "needs a finite 3-vector corner and a finite side"
    if max(abs(x) for x in corner) <= MAX_BOX_EXTENT and MIN_BOX_EXTENT <= side <= MAX_BOX_EXTENT:
        return None
    shown = ", ".join(f"{x:.9g}" for x in corner)  # 9 digits: 1.0000001e+12 is not 1e+12
    return (f"(min [{shown}], side {side:.9g}) is not within {MAX_BOX_EXTENT:g} scene units of the "
            f"origin with a side of {MIN_BOX_EXTENT:g} to {MAX_BOX_EXTENT:g}")


class GridParams(_Params):
    level: int = Field(4, ge=1, le=MAX_LEVEL)
    """Subdivision depth of the 3x3x3 recursive grid: level L has 3**L finest cells per axis."""
    box_min: Optional[tuple[float, float, float]] = None
    """Scene box corner, world units; with box_max overrides the visual-hull box."""
    box_max: Optional[tuple[float, float, float]] = None
    hull_resolution: int = Field(64, ge=8, le=512)
    """Voxels per axis of the visual hull that finds the scene box."""
    hull_padding: float = Field(0.04, ge=0.0, le=1.0)
    """Margin added around the visual hull, as a fraction of its largest extent."""

    @model_validator(mode="after")
    def _box_is_whole(self):
        if (self.box_min is None) != (self.box_max is None):
            raise ValueError("give both box_min and box_max, or neither")
        if self.box_min is not None:
            extent = [hi - lo for lo, hi in zip(self.box_min, self.box_max)]
            if not all(0.0 < e < float("inf") for e in extent):
                raise ValueError(f"box_max {self.box_max} must exceed box_min {self.box_min} "
                                 "by a finite extent on every axis")
            if not all(MIN_BOX_EXTENT <= e <= MAX_BOX_EXTENT for e in extent):
                raise ValueError(f"the box's extent {extent} must lie in [{MIN_BOX_EXTENT:g}, "
                                 f"{MAX_BOX_EXTENT:g}] scene units on every axis")
            problem = box_problem(*self.root_cell())
            if problem:
                raise ValueError(f"box_min, box_max: their cube {problem}")
        return self

    def root_cell(self) -> Optional[tuple[tuple[float, float, float], float]]:
        """The given box made a cube about its centre, (corner, side) in scene units, or None
        without a given box (the visual hull's box is used)."""
        if self.box_min is None:
            return None
        side = max(hi - lo for lo, hi in zip(self.box_min, self.box_max))
        corner = tuple((lo + hi) / 2 - side / 2 for lo, hi in zip(self.box_min, self.box_max))
        return corner, side


class ReconstructParams(_Params):
    grid: GridParams = GridParams()
    update: Literal["paper", "weighted"] = "weighted"
    """'paper': project Q onto sum(q) = q_p (§5, Eq. 9); 'weighted': project onto
    sum(a q) = q_p with a the path length in cell edges (SART; Beer-Lambert per cell). The
    benchmark decided the default: 'weighted' fits the training views better and wins on
    held-out views (README, Benchmarks); 'paper' stays available."""
    coarse_to_fine: bool = False
    """Solve level 1..L in turn, children starting from their parent (beyond the paper)."""
    carve: bool = True
    """Cells crossed by certain-background rays are emptied once; those rays are not traced again."""
    carve_core: float = Field(0.5, gt=0.0, le=1.0)
    """A view carves a cell when the projection of the cell's central cube of this fraction
    of the edge falls on certain background only (1: the whole cell)."""
    carve_alpha: float = Field(1.0 / 255.0, ge=0.0, lt=0.5)
    """Pixels with alpha <= carve_alpha are certain background."""
    cutoff: float = Field(0.94, gt=0.0, le=1.0)
    """Transparency cutoff (§7): a cell with t above it becomes empty."""
    t_floor: float = Field(1e-3, gt=0.0, lt=1.0)
    """Smallest transparency of a pixel or cell: alpha 1 gives log t = log t_floor, not -inf."""
    max_iterations: int = Field(8, ge=0, le=200)
    tolerance: float = Field(2e-3, gt=0.0, le=1.0)
    """Converged when max |change of t| over cells is below it."""
    min_improvement: float = Field(1e-4, ge=0.0, le=1.0)
    """Stop early when the fit error improves by less than this between iterations."""
    rays_per_pixel: Literal[1, 4] = 1
    pixels_per_cell: float = Field(2.5, ge=0.5, le=64.0)
    """Image pyramid: reconstruct at the coarsest resolution where a finest cell still spans
    this many pixels across (full resolution never exceeded)."""
    parallel: bool = True
    """Threads over chunks of rays (``treecore._threads``); the result is deterministic for a
    fixed thread count."""
    hull: bool = True
    """Beyond the paper: also record each cell's sub-cell visual hull (``treecore.hull``,
    8^3 bits a cell), which the textures and the volume render use."""
    hull_dilate_px: int = Field(0, ge=0, le=8)
    """Grow the silhouettes by this many pixels before the sub-cell hull is taken (calibration
    error); 0 keeps the photos' outline."""
    subcell_iterations: int = Field(2, ge=0, le=20)
    """Beyond the paper, with ``hull``: SART passes that fit a density factor to each of a
    cell's 4^3 units (``treecore.opacity.subcell``), which the volume render uses; 0: off
    (the cell's opacity spread evenly over its hull). Held-out volume render of the synthetic
    tree, alpha MAE: 0.0378 without, 0.0304 / 0.0296 / 0.0288 after 1 / 2 / 3 passes, the
    first about 3 s, the later ones 0.15-0.4 s each as they read ``subcell_record_mb``'s
    terms; more passes do not help the billboards (0.0301-0.0302 for 3 to 8; README,
    Benchmarks)."""
    subcell_pixels_per_cell: float = Field(6.0, ge=1.0, le=64.0)
    """The photos' resolution for those passes: a finest cell spans this many pixels (full
    resolution never exceeded). 6 keeps the synthetic tree's 512 px photos (5.1 px a cell) at
    full size; 5 shrinks them to 0.98, measured 0.0295 against 0.0288 (3 passes)."""
    subcell_record_mb: Optional[float] = Field(None, ge=0.0, le=65536.0)
    """Memory the first of those passes may fill with each ray's terms (8 bytes a unit it
    meets), so that the later passes read them instead of walking the rays again: the same
    factors to the last bit, faster. Views whose terms do not fit are walked each pass; 0:
    every view. None (default): a quarter of the memory available when the fit starts, at
    most 2048 MB (``treecore.opacity.subcell.record_budget_mb``). The synthetic tree needs
    164 MB; lego-25 1.6 GB, its reconstruction 20.6 s with it all against 24.2 s with 256
    (README, Known limits)."""


class TextureParams(_Params):
    size: Literal[4, 8, 16] = 8
    """M: every (cell, view) texture is M x M texels."""
    mode: Literal["paper", "naive"] = "paper"
    """'paper': the §6 selection heuristic; 'naive': projective texturing (Fig. 7 baseline)."""
    billboard: BillboardRule = "area"
    """Billboard edge: 'cell' (the paper: the cell's edge) or 'area' (scaled so the square has
    the area of the cell's projection). 'area' measured better on held-out and training views
    of the synthetic tree (README, Benchmarks), so it is the default."""
    complete: bool = True
    """Beyond the paper: a pixel with alpha > 0 that no billboard selected goes to the
    front-most billboard over it, so the textures keep all of the view's opacity."""
    alpha: Literal["pixel", "shared"] = "shared"
    """Texel alpha: 'pixel' (the paper: the alpha image's value) or 'shared' (1 - t_p^(1/k),
    k the billboards that selected the pixel, so their composite is the pixel's alpha).
    complete + shared: training views 19.9 -> 24.8 dB, held-out 17.9 -> 18.6 dB (README)."""
    cull_occluded: float = Field(0.002, ge=0.0, le=1.0)
    """Beyond the paper: a texture none of whose texels shows in its own view with more
    opacity than this (alpha times the transmittance of the billboards in front) is hidden
    and dropped; the compositor uses the next closest view's texture for that cell. 0 keeps
    every texture (the paper). 0.002 is half an 8-bit level."""
    hull: bool = True
    """Beyond the paper: texels are chosen by the sub-cell visual hull (``treecore.hull``):
    a pixel's content goes to the billboards whose cells its ray crosses inside every
    photo's silhouette. Held-out views of the synthetic tree 18.44 -> 19.9 dB (README)."""
    max_enlarge: float = Field(1.0, ge=1.0, le=4.0)
    """A photo whose billboards span fewer than M pixels is enlarged (bilinear) by up to this
    factor before its textures are made. 1 (default) keeps texels on photo pixels, so the
    input views come back exactly; enlarging smooths the texels, which new views of fine
    grids prefer (README, Benchmarks: level 5)."""


class RenderParams(_Params):
    mode: Literal["billboards", "volume"] = "billboards"
    """How the preview stage renders the bundle (preview.png and the input-view fit)."""
    guide: _Unit = 0.5
    """Beyond the paper: the share of the volume render's coverage in the billboards' midway
    between two input views, none at an input view (``treecore.render.guide``; 0: the
    billboards alone). Held-out views of the synthetic tree 20.32 -> 20.77 dB, alpha MAE
    0.0302 -> 0.0287 (README)."""
    background: tuple[_Unit, _Unit, _Unit] = (1.0, 1.0, 1.0)
    """Colour (RGB in [0, 1]) under the tree in the report's opaque images (the cutoff
    strip); previews and renders are RGBA and keep their alpha."""


class MatteParams(_Params):
    trimap_suffix: str = Field(".trimap", pattern=r"^[^/\\\x00-\x1f]{1,32}$")
    """A user trimap beside a photo: ``<name>.trimap.png`` (0 background, 1 foreground, grey unknown).
    1 to 32 characters, no folder separator or control character: part of a file name."""
    method: Literal["unmix", "closed_form"] = "unmix"
    """'unmix': per-pixel unmixing against the smooth background model (fast); 'closed_form':
    Levin et al.'s closed-form matting on the same trimap (pymatting; the slow baseline)."""
    stats_size: int = Field(128, ge=64, le=4096)
    """Colour statistics and the background fit work on the photo resized to this many pixels across."""
    bg_clusters: int = Field(6, ge=2, le=32)
    """LAB k-means clusters among which the background seed is chosen."""
    bg_texture_l: float = Field(2.0, gt=0.0, le=100.0)
    """Texture scale (std of L in 5x5 windows, LAB units) that halves a cluster's background score."""
    bg_poly_degree: int = Field(4, ge=0, le=8)
    """Degree of the polynomial in (x, y) fitted to the background (gradient, vignetting)."""
    bg_smoothing: float = Field(0.06, gt=0.0, le=1.0)
    """Blur (fraction of the image size) of the background residual the polynomial misses."""
    bg_threshold: float = Field(4.0, gt=0.0, le=1000.0)
    """Certain background: the residual to the background model is within this many standard
    deviations of the photo's noise (Mahalanobis, noise covariance measured on the background)."""
    fg_threshold: float = Field(0.3, gt=0.0, le=1.0)
    """Certain foreground: distance to the background above this fraction of the median
    distance of clearly foreground pixels..."""
    erode_px: int = Field(1, ge=0, le=16)
    """...eroded by this many pixels, so that edge pixels stay unknown."""
    fill_block: int = Field(4, ge=1, le=16)
    """The local foreground colours are gathered on tiles of this many pixels across, then
    filled outwards by push-pull (finer tiles follow colour changes closer, at more cost)."""
    fg_clusters: int = Field(6, ge=1, le=32)
    """LAB k-means clusters of the certain foreground: image-wide candidates for C_f."""
    cluster_penalty: float = Field(2e-4, ge=0.0, le=3.0)
    """Squared RGB residual added to image-wide candidates so that the local one wins ties."""
    fg_regularisation: float = Field(0.05, gt=0.0, le=1000.0)
    """lambda of C_f = (a (C - (1 - a) C_b) + lambda F) / (a^2 + lambda): pulls C_f of faint pixels
    towards the candidate colour F instead of amplifying noise by 1 / a."""
    parallel: bool = True
    """numba prange over pixels (deterministic: pixels are independent)."""


class CalibrateParams(_Params):
    max_image_size: int = Field(1600, ge=256, le=65536)
    """Feature extraction works on images downscaled to at most this many pixels across."""
    max_num_features: int = Field(4096, ge=256, le=65536)
    """SIFT keypoints kept per photo (COLMAP's default 8192 doubles matching time for no gain here)."""
    first_octave: Optional[int] = Field(None, ge=-1, le=2)
    """SIFT's first octave: -1 doubles the image first (finds small features, ~2x slower).
    None: -1 when the working image is under 1000 pixels across, else 0."""
    exhaustive_up_to: int = Field(60, ge=2, le=100_000)
    """Exhaustive matching up to this many photos; sequential matching beyond."""
    sequential_overlap: int = Field(5, ge=1, le=100_000)
    """Sequential matching: each photo (in name order) is paired with the next this many,
    and with photos 2**k further on beyond them (quadratic overlap)."""
    sequential_loop: bool = True
    """Sequential matching wraps around, so that a ring of photos around the tree closes."""
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL"
    """COLMAP camera model refined by bundle adjustment (all map to OpenCV k1 k2 p1 p2)."""
    single_camera: bool = True
    """All photos share one camera (intrinsics) when they have the same size."""
    min_registered: int = Field(3, ge=2, le=100_000)
    """Fewer registered photos than this is a CalibrationError."""
    min_registered_fraction: float = Field(0.5, ge=0.0, le=1.0)
    """Fewer registered photos than this fraction of the set is a CalibrationError."""
    ba_global_ratio: float = Field(1.3, ge=1.01, le=100.0)
    """Global bundle adjustment runs when the model has grown by this factor (COLMAP: 1.1);
    local adjustments run after every photo, and a final global one at the end."""
    ba_global_max_iterations: int = Field(25, ge=1, le=10_000)
    """Iterations of each global bundle adjustment but the last (COLMAP: 50)."""
    ba_ignore_redundant_points: bool = True
    """Global bundle adjustment skips 3D points that add no constraint (COLMAP 3.12+)."""
    refine_principal_point: Optional[bool] = None
    """Bundle adjustment refines cx, cy too (COLMAP keeps them at the image centre: an offset
    principal point then turns every camera by the same small angle; on fox 0.67 -> 0.06 deg).
    None: refine when there are at least 20 photos, enough to constrain it."""
    max_num_models: int = Field(5, ge=1, le=1000)
    """Incremental mapping stops after this many separate models; the largest is kept."""
    target_size: float = Field(2.0, ge=1e-3, le=1e6)
    """The normalised scene (robust box of the sparse points) spans this many units."""
    num_threads: int = Field(-1, ge=-1, le=1024)
    """Threads of extraction, matching and mapping; -1 uses every core."""
    seed: Optional[int] = Field(0, ge=0, le=2**31 - 1)
    """COLMAP's random seed (RANSAC, mapping); None draws one."""
    colmap_log_level: int = Field(3, ge=0, le=3)
    """COLMAP's own log lines below this level are hidden (0 info, 1 warning, 2 error, 3 fatal):
    treecore reports failures itself, as CalibrationError."""


class PipelineParams(_Params):
    """All parameters of one job (the ``params`` JSON of the API, the CLI options)."""

    calibrate: CalibrateParams = CalibrateParams()
    matte: MatteParams = MatteParams()
    reconstruct: ReconstructParams = ReconstructParams()
    textures: TextureParams = TextureParams()
    render: RenderParams = RenderParams()
    preview_size: int = Field(512, ge=16, le=4096)
    drop_empty_views: float = Field(0.25, ge=0.0, le=0.5)
    """Largest fraction of the views whose alpha holds no foreground (a failed matte, a photo
    that missed the tree) that a job leaves out, with a warning and their names in the
    manifest, rather than stopping (one such view would carve the whole tree away). 0: stop
    at any, naming them."""
    cutoff_strip: bool = False
    """Add report/cutoff_strip.png: the tree reconstructed with the cutoffs 0.9, 0.94 and 1.0
    and rendered from the first view (the paper's Fig. 10); costs three more reconstructions."""


def parse_params(data: dict | str | None, model: type[_Params] = PipelineParams) -> _Params:
    """Validate user parameters; InputError lists every offending field."""
    if data is None or data == "":
        return model()
    try:
        if isinstance(data, str):
            return model.model_validate_json(data)
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'params'}: {e['msg']}"
                             for e in exc.errors())
        raise InputError(f"invalid parameters: {problems}") from None
