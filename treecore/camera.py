"""The one camera type: pinhole intrinsics, OpenCV radial-tangential distortion, pose.

Conventions
-----------
* ``world_from_cam`` is camera-to-world, 4x4 float64, in OpenGL/Blender axes: the camera
  looks down its -Z axis, +Y is up in the image, +X is right (as in transforms.json).
* Pixel coordinates are continuous: pixel (row i, column j) covers [j, j+1) x [i, i+1),
  its centre is (j + 0.5, i + 0.5). ``cx = w / 2`` puts the optical axis at the image centre.
* Distortion ``(k1, k2, p1, p2)`` is OpenCV's, applied to normalised coordinates in the
  OpenCV camera frame (x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .errors import InputError

MAX_IMAGE_SIDE = 1_000_000
"""Largest image width or height a camera may have, pixels."""
MIN_FOCAL_FRACTION = 1e-3
"""Shortest focal length, as a fraction of the image's larger side (a field of view of
179.9 degrees): anything shorter is a unit or parsing mistake, not a lens."""
MAX_POSE_ANISOTROPY = 1.01
"""Largest ratio of a pose's rotation-part singular values: a rotation scaled evenly (some
exporters write one) has 1, float32 rounding about 1 + 1e-6; 1 % more is a shear."""

# OpenGL camera axes (x right, y up, looking down -z) to OpenCV axes (x right, y down, z forward)
_CV_FROM_GL = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Camera:
    """A calibrated view.

    Attributes
    ----------
    name : the frame's image name without folder and extension (``./train/r_0`` -> ``r_0``)
    width, height : image size in pixels
    fx, fy, cx, cy : focal lengths and principal point, pixels
    distortion : np.ndarray [shape=(4,), dtype=float64] OpenCV (k1, k2, p1, p2)
    world_from_cam : np.ndarray [shape=(4, 4), dtype=float64], camera-to-world, OpenGL axes
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_from_cam: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self):
        m = np.asarray(self.world_from_cam, dtype=np.float64)
        d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        where = f"camera {self.name!r}"
        if m.shape != (4, 4):
            raise InputError(f"{where}: world_from_cam has shape {m.shape}, expected (4, 4)")
        if d.shape != (4,):
            raise InputError(f"{where}: distortion has {d.size} values, expected k1 k2 p1 p2")
        values = np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)
        if not (np.isfinite(m).all() and np.isfinite(d).all() and np.isfinite(values).all()):
            raise InputError(f"{where}: non-finite value in intrinsics, distortion or pose")
        if self.width < 1 or self.height < 1:
            raise InputError(f"{where}: image size {self.width}x{self.height} is empty")
        if self.width > MAX_IMAGE_SIDE or self.height > MAX_IMAGE_SIDE:
            raise InputError(f"{where}: image size {self.width}x{self.height} exceeds {MAX_IMAGE_SIDE} px")
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"{where}: focal lengths must be positive, got {self.fx}, {self.fy}")
        if min(self.fx, self.fy) < MIN_FOCAL_FRACTION * max(self.width, self.height):
            raise InputError(f"{where}: focal lengths {self.fx}, {self.fy} px give a field of view "
                             f"of nearly 180 degrees on a {self.width}x{self.height} image")
        # Scaled rotations (some exporters), at any scale, are accepted; the pose is
        # re-orthonormalised. A rotation part whose axes are (nearly) dependent is not a pose,
        # nor one scaled unevenly (sheared or squashed: which rotation it meant is a guess).
        u, sv, vt = np.linalg.svd(m[:3, :3])
        if not np.allclose(m[3], [0, 0, 0, 1]) or not sv[0] > 0 or sv[2] < 1e-6 * sv[0]:
            raise InputError(f"{where}: its pose (camera-to-world matrix) is singular or not a rigid pose")
        if sv[0] > MAX_POSE_ANISOTROPY * sv[2]:
            raise InputError(f"{where}: its pose's rotation is scaled unevenly (its "
                             f"axes scaled {sv[2]:.4g} to {sv[0]:.4g}): not a rigid pose, even "
                             "scaled; check the exporter's camera scale")
        ortho = u @ vt
        if np.linalg.det(ortho) < 0:
            raise InputError(f"{where}: its pose (camera-to-world matrix) has a reflection (det < 0)")
        m = m.copy()
        m[:3, :3] = ortho
        m.setflags(write=False)
        d.setflags(write=False)
        object.__setattr__(self, "world_from_cam", m)
        object.__setattr__(self, "distortion", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ----------------------------------------------------------------- geometry
    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, shape (3,), float64."""
        return self.world_from_cam[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction in world coordinates (the camera's -Z), shape (3,)."""
        return -self.world_from_cam[:3, 2].copy()

    @property
    def cv_from_world(self) -> np.ndarray:
        """3x4 [R | t] mapping world points to the OpenCV camera frame."""
        rot_wc = self.world_from_cam[:3, :3]
        rot = _CV_FROM_GL @ rot_wc.T
        return np.hstack([rot, (-rot @ self.world_from_cam[:3, 3])[:, None]])

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.distortion != 0))

    def project(self, points_in_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels, with distortion.

        Parameters
        ----------
        points_in_world : np.ndarray [shape=(n, 3)], world units

        Returns
        -------
        pixels : np.ndarray [shape=(n, 2), dtype=float64] (x right, y down), continuous pixels
        depth : np.ndarray [shape=(n,), dtype=float64], distance along the viewing axis;
            <= 0 for points behind the camera (their pixels are meaningless)
        """
        pts = np.asarray(points_in_world, dtype=np.float64).reshape(-1, 3)
        cam = pts @ self.cv_from_world[:, :3].T + self.cv_from_world[:, 3]
        depth = cam[:, 2]
        safe = np.where(np.abs(depth) < 1e-300, 1e-300, depth)
        x, y = cam[:, 0] / safe, cam[:, 1] / safe
        if self.has_distortion:
            x, y = _distort(x, y, self.distortion)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=1), depth

    def pixel_rays(self, pixels: np.ndarray) -> np.ndarray:
        """Unit world-space ray directions through continuous pixel positions (undistorted).

        Parameters
        ----------
        pixels : np.ndarray [shape=(n, 2)] (x right, y down)

        Returns
        -------
        dirs : np.ndarray [shape=(n, 3), dtype=float64], unit vectors in world coordinates
        """
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self.has_distortion:
            norm = cv2.undistortPoints(px[:, None, :], self.K, self.distortion).reshape(-1, 2)
        else:
            norm = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], 1)
        d_cv = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
        d_world = d_cv @ (self.world_from_cam[:3, :3] @ _CV_FROM_GL).T
        return d_world / np.linalg.norm(d_world, axis=1, keepdims=True)

    def grid_rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Rays through the pixel centres of an image resampled to ``width x height``.

        Returns
        -------
        origin : np.ndarray [shape=(3,), dtype=float64], the camera centre
        dirs : np.ndarray [shape=(height * width, 3), dtype=float64], row-major unit directions
        """
        sx, sy = self.width / width, self.height / height
        jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        px = np.stack([jj.ravel() * sx, ii.ravel() * sy], axis=1)
        return self.centre, self.pixel_rays(px)

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera seen through an image resampled to ``width x height``."""
        sx, sy = width / self.width, height / self.height
        return replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                       cx=self.cx * sx, cy=self.cy * sy)

    def to_json(self) -> dict:
        """nerfstudio-style per-frame dict (``transform_matrix`` camera-to-world, OpenGL)."""
        k1, k2, p1, p2 = (float(v) for v in self.distortion)
        return {"name": self.name, "w": self.width, "h": self.height, "fl_x": self.fx,
                "fl_y": self.fy, "cx": self.cx, "cy": self.cy, "k1": k1, "k2": k2,
                "p1": p1, "p2": p2, "transform_matrix": self.world_from_cam.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "Camera":
        return cls(name=d["name"], width=int(d["w"]), height=int(d["h"]), fx=d["fl_x"],
                   fy=d["fl_y"], cx=d["cx"], cy=d["cy"],
                   world_from_cam=np.asarray(d["transform_matrix"], dtype=np.float64),
                   distortion=np.array([d.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")]))


# EXIF orientation -> the picture's right and up as seen, in the stored image's camera axes
# (x right, y up): 6 is a photo stored turned left, shown turned 90 degrees clockwise.
_DISPLAY_AXES = {1: ((1, 0), (0, 1)), 2: ((-1, 0), (0, 1)), 3: ((-1, 0), (0, -1)),
                 4: ((1, 0), (0, -1)), 5: ((0, -1), (-1, 0)), 6: ((0, 1), (-1, 0)),
                 7: ((0, 1), (1, 0)), 8: ((0, -1), (1, 0))}


def display_axes(camera: Camera, orientation: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World (3,) unit vectors of the photo's right and up as it is shown, its stored pixels
    turned by the EXIF ``orientation`` (1-8; any other value counts as 1)."""
    (rx, ry), (ux, uy) = _DISPLAY_AXES.get(int(orientation), _DISPLAY_AXES[1])
    x, y = camera.world_from_cam[:3, 0], camera.world_from_cam[:3, 1]
    return rx * x + ry * y, ux * x + uy * y


def shown_axes(cameras, orientations=None) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) world right and (n, 3) world up of n photos as shown (``display_axes``);
    ``orientations``: their EXIF tags, None for all upright (1)."""
    axes = [display_axes(c, o) for c, o in zip(cameras, orientations or [1] * len(cameras))]
    return (np.array([r for r, _ in axes]).reshape(-1, 3), np.array([u for _, u in axes]).reshape(-1, 3))


def look_at(name: str, eye, target, up, *, width: int, height: int, fov_x_rad: float) -> Camera:
    """A distortion-free camera at ``eye`` looking at ``target`` (OpenGL axes, world ``up``)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    norm = np.linalg.norm(back)
    if norm == 0 or not np.isfinite(norm):
        raise InputError(f"camera {name!r}: eye and target coincide")
    back /= norm
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:  # looking straight along 'up'
        right = np.cross([1.0, 0.0, 0.0] if abs(back[0]) < 0.9 else [0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, eye
    focal = 0.5 * width / np.tan(0.5 * fov_x_rad)
    return Camera(name=name, width=width, height=height, fx=focal, fy=focal, cx=width / 2,
                  cy=height / 2, world_from_cam=m)


def _distort(x: np.ndarray, y: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2 = dist
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd
