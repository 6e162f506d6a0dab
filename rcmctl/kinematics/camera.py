"""Pinhole camera model in the OpenCV convention.

Camera frame: z along the optical axis, x right, y down. Pixels (u, v) are
measured from the top-left corner of the image, u to the right, v down:

    u = fx x / z + cx,   v = fy y / z + cy

`T_cam_world` is the pose of the camera frame in the world: a point with camera
coordinates p_c has world coordinates p_w = R p_c + t. Depth is the z
coordinate in the camera frame (not the Euclidean range).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InvalidShape, InvalidValue, PointBehindCamera

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics [px]; width and height of the image [px]."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InvalidValue(f"Intrinsics.{name} must be > 0 [px], got {value}")
        for name in ("cx", "cy"):
            if not np.isfinite(getattr(self, name)):
                raise InvalidValue(f"Intrinsics.{name} must be finite, got {getattr(self, name)}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not np.isfinite(value) or int(value) != value or value <= 0:
                raise InvalidValue(f"Intrinsics.{name} must be a positive integer, got {value}")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view."""
        if not (0.0 < hfov_deg < 180.0):
            raise InvalidValue(f"hfov_deg must be in (0, 180), got {hfov_deg}")
        f = 0.5 * width / np.tan(0.5 * np.deg2rad(hfov_deg))
        return cls(f, f, 0.5 * width, 0.5 * height, int(width), int(height))

    @property
    def K(self) -> Vec:
        """3 x 3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def center(self) -> Vec:
        """Principal point (cx, cy) [px]."""
        return np.array([self.cx, self.cy])

    @property
    def diagonal(self) -> float:
        """Image diagonal [px]."""
        return float(np.hypot(self.width, self.height))


def _pose(T_cam_world: pin.SE3 | ArrayLike) -> tuple[Vec, Vec]:
    if isinstance(T_cam_world, pin.SE3):
        return T_cam_world.rotation, T_cam_world.translation
    M = np.asarray(T_cam_world, dtype=float)
    if M.shape != (4, 4):
        raise InvalidShape("T_cam_world", (4, 4), M.shape)
    if not np.all(np.isfinite(M)):
        raise InvalidValue(f"T_cam_world must be finite, got {M}")
    return M[:3, :3], M[:3, 3]


def project(
    point_world: ArrayLike, T_cam_world: pin.SE3 | ArrayLike, intrinsics: Intrinsics
) -> tuple[Vec, float]:
    """Pixel (u, v) [px] and depth z [m] of a world point.

    Raises `PointBehindCamera` when z <= 0.
    """
    p_w = _validate.vector("point_world", point_world, 3)
    R, t = _pose(T_cam_world)
    p_c = R.T @ (p_w - t)
    z = float(p_c[2])
    if z <= 1e-12:
        raise PointBehindCamera(
            f"point {p_w.tolist()} is behind the camera (depth {z:.6g} m, expected > 0)"
        )
    pixel = np.array(
        [intrinsics.fx * p_c[0] / z + intrinsics.cx, intrinsics.fy * p_c[1] / z + intrinsics.cy]
    )
    return pixel, z


def pixel_ray(pixel: ArrayLike, intrinsics: Intrinsics) -> Vec:
    """Camera-frame direction (x/z, y/z, 1) of a pixel."""
    uv = _validate.vector("pixel", pixel, 2)
    return np.array(
        [(uv[0] - intrinsics.cx) / intrinsics.fx, (uv[1] - intrinsics.cy) / intrinsics.fy, 1.0]
    )


def backproject(
    pixel: ArrayLike, depth: float, T_cam_world: pin.SE3 | ArrayLike, intrinsics: Intrinsics
) -> Vec:
    """World point seen at `pixel` with camera-frame depth z = `depth` [m] (> 0)."""
    z = _validate.scalar("depth", depth)
    if z <= 0:
        raise InvalidValue(f"depth must be > 0 [m], got {z}")
    R, t = _pose(T_cam_world)
    return R @ (pixel_ray(pixel, intrinsics) * z) + t
