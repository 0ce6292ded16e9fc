"""The lifter's training-data types: a generated motion in the world, and one camera's view of it.

Frames and units
----------------
* World frame: MuJoCo's, z up (m). :class:`DiverSequence` holds world-frame joints.
* Camera frame: OpenCV's — x right, y down, z forward (m). :class:`CameraSequence` holds
  camera-frame joints, **absolute** (not root-relative), because the depth augmentation
  and the projections need the distance from the camera; the lifter's labels are made
  root-relative (minus the Hip joint) only when windows are cut
  (:class:`~diverfollow.perception.lifter_windows.LifterWindows`).
* Pixels: OpenCV's convention of :mod:`diverfollow.camera` (u right, v down, the centre of
  the top-left pixel at (0, 0)). The lifter sees normalised image coordinates
  ((u − cx)/fx, (v − cy)/fy).

Joints are always the 16 of :data:`diverfollow.skeleton.JOINT_NAMES` (Human3.6M 16-joint
order). Every random draw comes from a ``numpy.random.Generator``; the same generator
state gives the same data bit for bit.

The training-data pipeline, one module per step::

    world = motion_data.generate_diver_sequences(n, frames, rng)          # world frame, camera rate
    views = virtual_camera.make_camera_sequences(world, rng)              # camera frame + noisy 2D
    train = augmentation.augment_dataset(views, rng)                      # the paper's augmentations
    data = lifter_windows.LifterWindows(train, receptive_field=243)       # torch Dataset

Human3.6M in VideoPose3D's format enters at the second step (:mod:`.h36m`); the detector's
noise model (:mod:`.detector_noise`) is shared with the synthetic perception mode at run time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from diverfollow.camera import PinholeCamera, project_to_pixels
from diverfollow.geometry import FloatArray
from diverfollow.skeleton import HIP, NUM_JOINTS

__all__ = ["CameraSequence", "DiverSequence", "PinholeIntrinsics", "check_joint_array"]


class PinholeIntrinsics(PinholeCamera, Protocol):
    """What the datasets need of a camera: a pinhole model (px) and the image size."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...


def check_joint_array(name: str, array: ArrayLike, last: int) -> FloatArray:
    """``array`` as float64 of shape (T, 16, ``last``) with T ≥ 1; ValueError naming ``name`` otherwise."""
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (NUM_JOINTS, last) or a.shape[0] < 1:
        raise ValueError(f"{name} must have shape (T, {NUM_JOINTS}, {last}) with T >= 1, got {a.shape}")
    return a


@dataclass(frozen=True)
class DiverSequence:
    """One generated motion in the world frame.

    joints_world: (T, 16, 3) joint positions (m, world frame, z up).
    rate_hz: frame rate (Hz) — the camera rate the lifter will run at.
    action: identifier of the motion (e.g. ``"diver00003"``); the camera views of one
        action share it (see :func:`~diverfollow.perception.virtual_camera.make_camera_sequences`).
    source: ``"diver"`` (underwater motion library) or ``"terrestrial"`` (upright gait).
    height_m: the body height (m) of the skeleton.
    limb_lengths_m: (8,) true limb lengths (m) in :data:`diverfollow.skeleton.LIMBS` order.
    behaviours: (T,) name of the behaviour running at each frame.
    heading_rad: (T,) the diver's heading (rad, about world z; the motion library's, which the
        station-keeping goal is placed around), or None where the generator has none.
    """

    joints_world: FloatArray
    rate_hz: float
    action: str
    source: str
    height_m: float
    limb_lengths_m: FloatArray
    behaviours: tuple[str, ...]
    heading_rad: FloatArray | None = None

    @property
    def frames(self) -> int:
        return int(self.joints_world.shape[0])


@dataclass(frozen=True)
class CameraSequence:
    """One view of one action, in a camera's frame: the unit of lifter training data.

    joints_3d: (T, 16, 3) absolute joint positions (m, OpenCV camera frame).
    keypoints_2d: (T, 16, 2) the detector's 2D output (px), NaN where a joint was missed.
    intrinsics: the camera (fx, fy, cx, cy in px; width, height).
    rate_hz: frame rate (Hz).
    action: the action identifier (shared by the views of one motion).
    view: index of the view of this action (0 … views − 1; Human3.6M: the camera index).
    subject: who moved (a generated diver's id, or a Human3.6M subject such as ``"S1"``).
    """

    joints_3d: FloatArray
    keypoints_2d: FloatArray
    intrinsics: PinholeIntrinsics
    rate_hz: float
    action: str
    view: int
    subject: str = ""

    def __post_init__(self) -> None:
        j3 = check_joint_array("joints_3d", self.joints_3d, 3)
        k2 = check_joint_array("keypoints_2d", self.keypoints_2d, 2)
        if j3.shape[0] != k2.shape[0]:
            raise ValueError(f"joints_3d has {j3.shape[0]} frames but keypoints_2d has {k2.shape[0]}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ValueError(f"rate_hz must be a positive frame rate in Hz, got {self.rate_hz!r}")

    @property
    def frames(self) -> int:
        return int(self.joints_3d.shape[0])

    @property
    def joints_3d_root_relative(self) -> FloatArray:
        """(T, 16, 3) camera-frame joints minus the Hip (root) joint (m): the 3D labels."""
        return self.joints_3d - self.joints_3d[:, HIP : HIP + 1]

    @property
    def keypoints_2d_true(self) -> FloatArray:
        """(T, 16, 2) exact projections (px) of :attr:`joints_3d`; NaN behind the camera."""
        return project_to_pixels(self.joints_3d, self.intrinsics)

