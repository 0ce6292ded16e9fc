"""Pinhole camera model in OpenCV's convention, with intrinsics taken from a MuJoCo camera.

MuJoCo renders a perspective camera with square pixels and a vertical field of view
``fovy``; the optical axis goes through the centre of the image. With OpenCV's pixel
convention (pixel centres at integer coordinates, origin at the top-left pixel's centre)
that centre is at ((W − 1) / 2, (H − 1) / 2).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Protocol

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from diverfollow.geometry import FloatArray


class Projection(NamedTuple):
    """Pixel coordinates (N, 2) of camera-frame points, with flags per point."""

    pixels: FloatArray
    in_front: NDArray[np.bool_]
    in_image: NDArray[np.bool_]


@njit(cache=True)
def _project(
    P: np.ndarray, fx: float, fy: float, cx: float, cy: float, u_max: float, v_max: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Compiled: projection runs several times per env step, where numpy's per-call
    # overhead on a (16, 3) array is ten times the arithmetic.
    n = P.shape[0]
    pixels = np.full((n, 2), np.nan)
    in_front = np.zeros(n, dtype=np.bool_)
    in_image = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        z = P[i, 2]
        if z > 1e-6:
            u = fx * P[i, 0] / z + cx
            v = fy * P[i, 1] / z + cy
            pixels[i, 0] = u
            pixels[i, 1] = v
            in_front[i] = True
            in_image[i] = -0.5 <= u <= u_max and -0.5 <= v <= v_max
    return pixels, in_front, in_image


class PinholeCamera(Protocol):
    """Any pinhole camera model with focal lengths and principal point in pixels."""

    @property
    def fx(self) -> float: ...
    @property
    def fy(self) -> float: ...
    @property
    def cx(self) -> float: ...
    @property
    def cy(self) -> float: ...


def normalise_pixels(pixels: ArrayLike, camera: PinholeCamera) -> FloatArray:
    """Normalised image coordinates ((u − cx)/fx, (v − cy)/fy) of pixels (…, 2)."""
    uv = np.asarray(pixels, dtype=np.float64)
    return np.stack([(uv[..., 0] - camera.cx) / camera.fx, (uv[..., 1] - camera.cy) / camera.fy], axis=-1)


def pixels_from_normalised(normalised: ArrayLike, camera: PinholeCamera) -> FloatArray:
    """Pixels (x·fx + cx, y·fy + cy) of normalised image coordinates (…, 2); inverse of :func:`normalise_pixels`."""
    xy = np.asarray(normalised, dtype=np.float64)
    return np.stack([xy[..., 0] * camera.fx + camera.cx, xy[..., 1] * camera.fy + camera.cy], axis=-1)


def project_to_pixels(points_cam: ArrayLike, camera: PinholeCamera) -> FloatArray:
    """Pinhole projection of OpenCV camera-frame points (…, 3) (m) to pixels (…, 2).

    u = fx·X/Z + cx, v = fy·Y/Z + cy, for any leading shape and for any pinhole camera,
    also one whose fx ≠ fy (Human3.6M's). Points at or behind the camera plane
    (Z ≤ 1e-6 m) get NaN; there are no image bounds (see :meth:`CameraIntrinsics.project`
    for the in-image flags). The same compiled kernel as :meth:`CameraIntrinsics.project`.
    """
    P = np.ascontiguousarray(points_cam, dtype=np.float64)
    if P.shape[-1] != 3:
        raise ValueError(f"points_cam must have shape (..., 3) (m), got {P.shape}")
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    pixels, _, _ = _project(P.reshape(-1, 3), fx, fy, cx, cy, math.inf, math.inf)
    return pixels.reshape(P.shape[:-1] + (2,))


class CameraIntrinsics:
    """Intrinsics of a MuJoCo camera of vertical field of view ``fovy_deg`` and image size."""

    def __init__(self, width: int, height: int, fovy_deg: float) -> None:
        if not (isinstance(width, (int, np.integer)) and 16 <= width <= 4096):
            raise ValueError(f"camera.width must be an integer in [16, 4096] pixels, got {width!r}")
        if not (isinstance(height, (int, np.integer)) and 16 <= height <= 4096):
            raise ValueError(f"camera.height must be an integer in [16, 4096] pixels, got {height!r}")
        if not (math.isfinite(fovy_deg) and 0.0 < fovy_deg < 180.0):
            raise ValueError(f"camera.fovy must be in (0, 180) degrees, got {fovy_deg!r}")
        self.width = int(width)
        self.height = int(height)
        self.fovy_deg = float(fovy_deg)
        self.fy = 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2.0)
        self.fx = self.fy
        self.cx = (self.width - 1) / 2.0
        self.cy = (self.height - 1) / 2.0

    @classmethod
    def from_mujoco(cls, model: object, camera: int | str, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of camera ``camera`` (id or name) of a compiled ``mujoco.MjModel``."""
        import mujoco

        cam_id = camera if isinstance(camera, int) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"the MuJoCo model has no camera named {camera!r}")
        return cls(width, height, float(model.cam_fovy[cam_id]))  # type: ignore[attr-defined]

    @property
    def K(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fovx_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    def project(self, points_cam: ArrayLike) -> Projection:
        """Project OpenCV camera-frame points (N, 3) to pixels (N, 2).

        Points at or behind the camera plane get NaN pixels and ``in_front = False``.
        """
        P = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        return Projection(*_project(P, self.fx, self.fy, self.cx, self.cy, self.width - 0.5, self.height - 0.5))

    def __repr__(self) -> str:
        return f"CameraIntrinsics(width={self.width}, height={self.height}, fovy_deg={self.fovy_deg:g})"
