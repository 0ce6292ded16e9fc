"""Rotations, frames and the single MuJoCo↔OpenCV camera conversion.

Conventions (DESIGN.md): rotations are 3×3 matrices in every interface; quaternions are
(w, x, y, z) and appear only where MuJoCo needs them; Euler angles (roll, pitch, yaw about
x, y, z, composed R = Rz(yaw) · Ry(pitch) · Rx(roll)) are for reporting only.

A rotation ``R_a_b`` maps coordinates in frame ``b`` to frame ``a``: ``p_a = R_a_b @ p_b``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

#: Rotation from OpenCV's camera axes (x right, y down, z forward) to MuJoCo's camera axes
#: (x right, y up, looking along −z). It is its own inverse.
_MUJOCO_CAMERA_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])


def opencv_camera_rotation(R_world_mjcam: ArrayLike) -> FloatArray:
    """World rotation of the OpenCV camera frame, given that of a MuJoCo camera.

    MuJoCo cameras look along their −z axis with y up (``data.cam_xmat``); OpenCV's look
    along +z with y down. This is the one place in the project that converts between the
    two: ``R_world_cvcam = R_world_mjcam @ diag(1, −1, −1)``. The same formula converts
    back, since the axis flip is its own inverse.
    """
    R = np.asarray(R_world_mjcam, dtype=np.float64).reshape(3, 3)
    return R @ _MUJOCO_CAMERA_FROM_OPENCV


def world_to_frame(points_world: ArrayLike, R_world_frame: ArrayLike, p_world_frame: ArrayLike) -> FloatArray:
    """Express world points (…, 3) in a frame with world rotation ``R`` and origin ``p``."""
    P = np.asarray(points_world, dtype=np.float64)
    R = np.asarray(R_world_frame, dtype=np.float64)
    return (P - np.asarray(p_world_frame, dtype=np.float64)) @ R


def frame_to_world(points_frame: ArrayLike, R_world_frame: ArrayLike, p_world_frame: ArrayLike) -> FloatArray:
    """Inverse of :func:`world_to_frame`."""
    P = np.asarray(points_frame, dtype=np.float64)
    R = np.asarray(R_world_frame, dtype=np.float64)
    return P @ R.T + np.asarray(p_world_frame, dtype=np.float64)


def quat_to_mat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first (SciPy's ``Rotation``)."""
    quat = np.asarray(q, dtype=np.float64).reshape(4)
    return np.asarray(Rotation.from_quat(quat, scalar_first=True).as_matrix(), dtype=np.float64)


def mat_to_quat(R: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z) with w ≥ 0 of a rotation matrix (SciPy's ``Rotation``)."""
    q = np.asarray(Rotation.from_matrix(np.asarray(R, dtype=np.float64).reshape(3, 3)).as_quat(scalar_first=True))
    return -q if q[0] < 0 else q


def rot_x(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mat_from_euler(roll: float, pitch: float, yaw: float) -> FloatArray:
    """R = Rz(yaw) · Ry(pitch) · Rx(roll)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def euler_from_mat(R: ArrayLike) -> FloatArray:
    """(roll, pitch, yaw) in radians of R = Rz(yaw) · Ry(pitch) · Rx(roll); for reports."""
    M = np.asarray(R, dtype=np.float64).reshape(3, 3)
    pitch = math.asin(max(-1.0, min(1.0, -M[2, 0])))
    roll = math.atan2(M[2, 1], M[2, 2])
    yaw = math.atan2(M[1, 0], M[0, 0])
    return np.array([roll, pitch, yaw])


def wrap_angle(angle: ArrayLike) -> FloatArray | float:
    """Wrap angles to [−π, π)."""
    wrapped = (np.asarray(angle, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi
    return float(wrapped) if wrapped.ndim == 0 else wrapped


def rotation_angle(R_a: ArrayLike, R_b: ArrayLike) -> float:
    """Geodesic angle (rad, in [0, π]) between two rotations: arccos((tr(R_a R_bᵀ) − 1) / 2).

    Evaluated as atan2(‖vee(E − Eᵀ)‖ / 2, (tr E − 1) / 2) with E = R_a R_bᵀ, which equals
    the arccos form for rotations but keeps full precision near 0 and π, where arccos
    loses about half the digits. The paper's eq (23),
    :func:`diverfollow.perception.metrics.rotation_error`, calls this. Scalar arithmetic,
    since it runs every env step.
    """
    E = np.asarray(R_a, dtype=np.float64).reshape(3, 3) @ np.asarray(R_b, dtype=np.float64).reshape(3, 3).T
    (e00, e01, e02), (e10, e11, e12), (e20, e21, e22) = E.tolist()
    sin = 0.5 * math.sqrt((e21 - e12) ** 2 + (e02 - e20) ** 2 + (e10 - e01) ** 2)
    return math.atan2(sin, 0.5 * (e00 + e11 + e22 - 1.0))


def mat_from_rotvec(phi: ArrayLike) -> FloatArray:
    """Rotation matrix exp([φ]×) of a rotation vector φ (rad).

    SciPy's ``Rotation.from_rotvec(φ).as_matrix()`` operation for operation (the unit
    quaternion (sin(θ/2)/θ · φ, cos(θ/2)), its Taylor series below θ = 1e-3, then the
    quaternion's matrix), so the result is SciPy's bit for bit (tests/test_frames.py checks
    it), in scalar arithmetic: it runs every camera frame of the ``noise`` mode and the
    Kalman filter, where building a ``Rotation`` cost 6× the arithmetic.
    """
    x, y, z = np.asarray(phi, dtype=np.float64).reshape(3).tolist()
    angle = math.sqrt(x * x + y * y + z * z)
    if angle <= 1e-3:
        angle2 = angle * angle
        scale = 0.5 - angle2 / 48 + angle2 * angle2 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    qx, qy, qz, qw = scale * x, scale * y, scale * z, math.cos(angle / 2)
    xx, yy, zz, ww = qx * qx, qy * qy, qz * qz, qw * qw
    xy, zw, xz, yw, yz, xw = qx * qy, qz * qw, qx * qz, qy * qw, qy * qz, qx * qw
    return np.array([
        xx - yy - zz + ww, 2 * (xy - zw), 2 * (xz + yw),
        2 * (xy + zw), -xx + yy - zz + ww, 2 * (yz - xw),
        2 * (xz - yw), 2 * (yz + xw), -xx - yy + zz + ww,
    ]).reshape(3, 3)  # fmt: skip


def rotvec_from_mat(R: ArrayLike) -> FloatArray:
    """Rotation vector (rad, norm ≤ π) of a rotation matrix, the inverse of :func:`mat_from_rotvec`; robust near π."""
    return np.asarray(Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec(), dtype=np.float64)


def cross3(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Cross product of two 3-vectors (scalar arithmetic: ~25× faster than np.cross here)."""
    a0, a1, a2 = np.asarray(a, dtype=np.float64).tolist()
    b0, b1, b2 = np.asarray(b, dtype=np.float64).tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def unit(v: ArrayLike, axis: int = -1) -> FloatArray:
    """Vectors scaled to unit length along ``axis``; raises on a zero-length vector."""
    a = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(a, axis=axis, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero-length vector")
    return a / n
