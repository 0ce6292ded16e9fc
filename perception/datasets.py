"""Training data for the lifter: generated diver and terrestrial sequences, virtual cameras,
a parametric detector-noise model, a VideoPose3D-format Human3.6M loader and the window
dataset that feeds VideoPose5CH.

Frames and units
----------------
* World frame: MuJoCo's, z up (m). :class:`DiverSequence` holds world-frame joints.
* Camera frame: OpenCV's — x right, y down, z forward (m). :class:`CameraSequence` holds
  camera-frame joints, **absolute** (not root-relative), because the depth augmentation
  and the projections need the distance from the camera; the lifter's labels are made
  root-relative (minus the Hip joint) only when windows are cut (:class:`LifterWindows`).
* Pixels: OpenCV's convention of :mod:`diverfollow.camera` (u right, v down, the centre of
  the top-left pixel at (0, 0)). The lifter sees normalised image coordinates
  ((u − cx)/fx, (v − cy)/fy).

Joints are always the 16 of :data:`diverfollow.skeleton.JOINT_NAMES` (Human3.6M 16-joint
order). Every random draw comes from a ``numpy.random.Generator``; the same generator
state gives the same data bit for bit.

Pipeline::

    world = generate_diver_sequences(n, frames, rng)            # world frame, camera rate
    views = make_camera_sequences(world, rng, views_per_action=4) # camera frame + noisy 2D
    train = augment_dataset(views, rng)                          # perception.augmentation
    data = LifterWindows(train, receptive_field=243)             # torch Dataset
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, cast

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from scipy.signal import lfilter  # type: ignore[import-untyped]
from torch.utils.data import Dataset

from diverfollow.camera import (
    CameraIntrinsics,
    PinholeCamera,
    _project,
    normalise_pixels,
)
from diverfollow.geometry import FloatArray, quat_to_mat
from diverfollow.skeleton import FLIP_PERMUTATION, HIP, JOINT_NAMES, LIMBS, NUM_JOINTS
from diverfollow.world.diver import (
    HEIGHT_RANGE_M,
    HINGE_NAMES,
    ROOT_NQ,
    DiverBody,
    DiverKinematics,
)
from diverfollow.world.motion import BEHAVIOURS, DiverMotion, MotionConfig

__all__ = [
    "H36M_17_JOINT_NAMES",
    "H36M_17_TO_16",
    "H36M_32_TO_17",
    "CameraSequence",
    "DetectorNoiseModel",
    "DetectorNoiseStream",
    "DiverSequence",
    "H36MCamera",
    "LifterWindows",
    "PinholeIntrinsics",
    "VirtualCamera",
    "fill_missing_keypoints",
    "generate_diver_sequences",
    "generate_terrestrial_sequences",
    "h36m_camera_sequences",
    "load_h36m_2d",
    "load_h36m_3d",
    "make_camera_sequences",
    "project_to_pixels",
]


# --------------------------------------------------------------------------- cameras
class PinholeIntrinsics(PinholeCamera, Protocol):
    """What the datasets need of a camera: a pinhole model (px) and the image size."""

    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...


def project_to_pixels(points_cam: ArrayLike, intrinsics: PinholeIntrinsics) -> FloatArray:
    """Pinhole projection of OpenCV camera-frame points (…, 3) (m) to pixels (…, 2).

    u = fx·X/Z + cx, v = fy·Y/Z + cy; points at or behind the camera plane (Z ≤ 1e-6 m)
    get NaN. The one projection kernel of :mod:`diverfollow.camera`, for any leading shape
    and for cameras whose fx ≠ fy (Human3.6M's).
    """
    P = np.ascontiguousarray(points_cam, dtype=np.float64)
    if P.shape[-1] != 3:
        raise ValueError(f"points_cam must have shape (..., 3), got {P.shape}")
    pixels, _, _ = _project(
        P.reshape(-1, 3), float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
        intrinsics.width - 0.5, intrinsics.height - 0.5,
    )
    return pixels.reshape(P.shape[:-1] + (2,))


def _check_joints(name: str, array: ArrayLike, last: int) -> FloatArray:
    a = np.asarray(array, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (NUM_JOINTS, last) or a.shape[0] < 1:
        raise ValueError(f"{name} must have shape (T, {NUM_JOINTS}, {last}) with T >= 1, got {a.shape}")
    return a


# --------------------------------------------------------------------------- sequences
@dataclass(frozen=True)
class DiverSequence:
    """One generated motion in the world frame.

    joints_world: (T, 16, 3) joint positions (m, world frame, z up).
    rate_hz: frame rate (Hz) — the camera rate the lifter will run at.
    action: identifier of the motion (e.g. ``"diver00003"``); the camera views of one
        action share it (see :func:`make_camera_sequences`).
    source: ``"diver"`` (underwater motion library) or ``"terrestrial"`` (upright gait).
    height_m: the body height (m) of the skeleton.
    limb_lengths_m: (8,) true limb lengths (m) in :data:`diverfollow.skeleton.LIMBS` order.
    behaviours: (T,) name of the behaviour running at each frame.
    """

    joints_world: FloatArray
    rate_hz: float
    action: str
    source: str
    height_m: float
    limb_lengths_m: FloatArray
    behaviours: tuple[str, ...]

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
        j3 = _check_joints("joints_3d", self.joints_3d, 3)
        k2 = _check_joints("keypoints_2d", self.keypoints_2d, 2)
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


# --------------------------------------------------------------------------- detector noise
@dataclass(frozen=True)
class DetectorNoiseModel:
    """A parametric model of a 2D pose detector's errors, applied to true 2D joints (px).

    Per frame t and joint j (all draws from the Generator passed to :meth:`apply`):

    1. **Scale.** The frame's apparent size L_t (px) is the mean 2D length of the 8
       :data:`~diverfollow.skeleton.LIMBS` of the true pose; the joint's noise level is
       σ_tj = (sigma0_px + sigma_limb_fraction · L_t) · joint_sigma_factors[j]. A detector's
       heatmap error is a roughly constant fraction of the person's size in its input
       crop (the crop is resized to the person), plus a floor from the image resolution.
    2. **Temporal correlation.** The error follows a stationary AR(1) process,
       e_t = ρ·e_{t−1} + sqrt(1 − ρ²)·σ_t·ξ_t, ξ ~ N(0, I), e_0 = σ_0·ξ_0, with
       ρ = ``ar_coefficient``: per-frame std σ, lag-1 autocorrelation ρ (jitter that drifts
       over a few frames, as a per-frame detector's does on video).
    3. **Left/right swaps.** With probability ``swap_probability`` per frame the whole
       frame's left and right joints trade places (:data:`FLIP_PERMUTATION`).
    4. **Gross outliers.** With probability ``outlier_probability`` per joint and frame the
       joint lands uniformly in a disc of radius ``outlier_radius_limbs`` · L_t around its
       true position.
    5. **Missing joints** are NaN: joints behind the camera or outside the image, and each
       joint with probability ``dropout_probability`` per frame (a low-confidence
       detection that is discarded).
    6. **Occluded joints** (a mask from the caller, e.g. the world's ray casts, which flag
       joints hidden by the diver's own body or tank too) are still found, as a heatmap
       detector infers a hidden joint from the rest of the body, but with σ ×
       ``occluded_sigma_factor``, and they are dropped with probability
       ``occluded_dropout_probability`` (1 makes every occluded joint missing).

    The defaults are placeholders of the right order for HRNet-class detectors on a
    ~100 px person (≈2–3 px jitter); the detector's calibration replaces them.
    """

    sigma0_px: float = 1.0
    sigma_limb_fraction: float = 0.04
    joint_sigma_factors: tuple[float, ...] = (
        1.0, 1.0, 1.2, 1.5, 1.0, 1.2, 1.5, 1.0, 1.0, 1.0, 1.0, 1.2, 1.5, 1.0, 1.2, 1.5,
    )  # fmt: skip
    ar_coefficient: float = 0.6
    swap_probability: float = 0.01
    outlier_probability: float = 0.005
    outlier_radius_limbs: float = 2.0
    dropout_probability: float = 0.01
    occluded_sigma_factor: float = 2.0
    occluded_dropout_probability: float = 0.25

    def __post_init__(self) -> None:
        for name in ("sigma0_px", "sigma_limb_fraction", "outlier_radius_limbs", "occluded_sigma_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"DetectorNoiseModel.{name} must be finite and >= 0, got {value!r}")
        for name in ("swap_probability", "outlier_probability", "dropout_probability", "occluded_dropout_probability"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"DetectorNoiseModel.{name} must be a probability in [0, 1], got {value!r}")
        if not (math.isfinite(self.ar_coefficient) and 0.0 <= self.ar_coefficient < 1.0):
            raise ValueError(f"DetectorNoiseModel.ar_coefficient must be in [0, 1), got {self.ar_coefficient!r}")
        f = self.joint_sigma_factors
        if len(f) != NUM_JOINTS or not all(math.isfinite(x) and x >= 0.0 for x in f):
            raise ValueError(f"DetectorNoiseModel.joint_sigma_factors must be {NUM_JOINTS} values >= 0, got {f!r}")

    @classmethod
    def noiseless(cls) -> DetectorNoiseModel:
        """A model that returns the true 2D (still NaN outside the image)."""
        return cls(
            sigma0_px=0.0, sigma_limb_fraction=0.0, joint_sigma_factors=(1.0,) * NUM_JOINTS, ar_coefficient=0.0,
            swap_probability=0.0, outlier_probability=0.0, dropout_probability=0.0, occluded_dropout_probability=0.0,
        )  # fmt: skip

    def apparent_size_px(self, keypoints_2d: ArrayLike) -> FloatArray:
        """(T,) mean 2D length (px) of the 8 limbs of each frame (NaN limbs ignored; 0 if none)."""
        k = _check_joints("keypoints_2d", keypoints_2d, 2)
        a, b = np.array([i for i, _ in LIMBS]), np.array([j for _, j in LIMBS])
        lengths = np.linalg.norm(k[:, a] - k[:, b], axis=-1)
        valid = np.isfinite(lengths)
        counts = valid.sum(axis=1)
        total = np.where(valid, lengths, 0.0).sum(axis=1)
        return np.where(counts > 0, total / np.maximum(counts, 1), 0.0)

    def sigma_px(self, keypoints_2d: ArrayLike) -> FloatArray:
        """(T, 16) per-joint noise standard deviation σ_tj (px) per axis."""
        size = self.apparent_size_px(keypoints_2d)
        return (self.sigma0_px + self.sigma_limb_fraction * size)[:, None] * np.asarray(self.joint_sigma_factors)

    def apply(
        self,
        keypoints_2d: ArrayLike,
        rng: np.random.Generator,
        image_size: tuple[int, int] | None = None,
        occluded: ArrayLike | None = None,
    ) -> FloatArray:
        """The detector's output (T, 16, 2) (px) for true 2D joints ``keypoints_2d`` (T, 16, 2) (px).

        Args:
            keypoints_2d: true projections (px); NaN for joints behind the camera.
            rng: the source of every draw.
            image_size: (width, height) px; joints whose true position lies outside the
                image are NaN in the output. None: no image bounds.
            occluded: optional (T, 16) bool mask of occluded joints (step 6).
        """
        k = _check_joints("keypoints_2d", keypoints_2d, 2)
        T = k.shape[0]
        occ = _check_mask("occluded", occluded, (T, NUM_JOINTS))
        sigma = self.sigma_px(k)
        if occ is not None:
            sigma = np.where(occ, self.occluded_sigma_factor * sigma, sigma)
        xi = rng.standard_normal((T, NUM_JOINTS, 2))
        rho = self.ar_coefficient
        innovation = math.sqrt(1.0 - rho * rho)
        drive = innovation * sigma[..., None] * xi
        drive[0] = sigma[0, :, None] * xi[0]  # start in the stationary distribution
        error = lfilter([1.0], [1.0, -rho], drive, axis=0)  # e_t = ρ·e_{t−1} + drive_t
        return self._corrupt(k, k + error, rng, image_size, occ)

    def _corrupt(
        self,
        k: FloatArray,
        out: FloatArray,
        rng: np.random.Generator,
        image_size: tuple[int, int] | None,
        occluded: np.ndarray | None,
    ) -> FloatArray:
        """Steps 3–6 (swaps, outliers, missing joints) on ``out`` = true 2D ``k`` + jitter, (T, 16, 2)."""
        T = k.shape[0]
        swap = rng.random(T) < self.swap_probability
        out[swap] = out[swap][:, list(FLIP_PERMUTATION)]

        size = self.apparent_size_px(k)
        outlier = rng.random((T, NUM_JOINTS)) < self.outlier_probability
        radius = self.outlier_radius_limbs * size[:, None] * np.sqrt(rng.random((T, NUM_JOINTS)))
        angle = rng.uniform(0.0, 2.0 * math.pi, (T, NUM_JOINTS))
        jump = np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=-1)
        out = np.where(outlier[..., None], k + jump, out)

        missing = ~np.isfinite(k).all(axis=-1) | (rng.random((T, NUM_JOINTS)) < self.dropout_probability)
        if image_size is not None:
            w, h = image_size
            with np.errstate(invalid="ignore"):
                inside = (k[..., 0] >= -0.5) & (k[..., 0] <= w - 0.5) & (k[..., 1] >= -0.5) & (k[..., 1] <= h - 0.5)
            missing |= ~inside
        if occluded is not None:
            missing |= occluded & (rng.random((T, NUM_JOINTS)) < self.occluded_dropout_probability)
        out[missing] = np.nan
        return out

    def stream(self, rng: np.random.Generator) -> DetectorNoiseStream:
        """The same model applied online, one frame at a time (see :class:`DetectorNoiseStream`)."""
        return DetectorNoiseStream(self, rng)


class DetectorNoiseStream:
    """:class:`DetectorNoiseModel` one frame at a time, for a detector in the loop.

    Keeps the AR(1) jitter state between calls, so a stream of frames has the same
    statistics as :meth:`DetectorNoiseModel.apply` on the whole sequence: per-frame std σ,
    lag-1 autocorrelation ρ, the same swap, outlier and dropout rates (tested). The draws
    come in another order, so the two forms are equal in distribution, not bit for bit.
    :meth:`reset` starts a new track (the next error is drawn from the stationary law).
    """

    def __init__(self, model: DetectorNoiseModel, rng: np.random.Generator) -> None:
        self.model = model
        self.rng = rng
        self._error: FloatArray | None = None

    def reset(self) -> None:
        self._error = None

    def __call__(
        self,
        keypoints_2d: ArrayLike,
        image_size: tuple[int, int] | None = None,
        occluded: ArrayLike | None = None,
    ) -> FloatArray:
        """The detector's output (16, 2) px for this frame's true 2D joints (16, 2) px.

        Arguments as :meth:`DetectorNoiseModel.apply` for one frame; ``occluded`` is (16,) bool.
        """
        k = np.asarray(keypoints_2d, dtype=np.float64)
        if k.shape != (NUM_JOINTS, 2):
            raise ValueError(f"keypoints_2d must have shape ({NUM_JOINTS}, 2) px, got {k.shape}")
        k = k[None]
        occ = _check_mask("occluded", occluded, (NUM_JOINTS,))
        sigma = self.model.sigma_px(k)[0][:, None]
        if occ is not None:
            sigma = np.where(occ[:, None], self.model.occluded_sigma_factor * sigma, sigma)
        xi = self.rng.standard_normal((NUM_JOINTS, 2))
        if self._error is None:
            error = sigma * xi
        else:
            rho = self.model.ar_coefficient
            error = rho * self._error + math.sqrt(1.0 - rho * rho) * sigma * xi
        self._error = error
        return self.model._corrupt(k, k + error[None], self.rng, image_size, None if occ is None else occ[None])[0]


def _check_mask(name: str, mask: ArrayLike | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if mask is None:
        return None
    arr = np.asarray(mask, dtype=bool)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


# --------------------------------------------------------------------------- virtual camera
def _look_at(forward_world: FloatArray) -> FloatArray:
    """R_world_cam of an OpenCV camera looking along ``forward_world`` with no roll (x level)."""
    z = forward_world / np.linalg.norm(forward_world)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # down in the image
    return np.stack([x, y, z], axis=1)


def _rotation_taking(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b`` (Rodrigues)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


@dataclass(frozen=True)
class VirtualCamera:
    """Random camera placements around a moving diver, as a following AUV would see it.

    For each view: a range d ~ U(range_m) (m) from the camera to the diver's root, an
    azimuth ~ U(0, 2π) and an elevation ~ U(elevation_deg) of the camera above the diver
    (positive: camera above, looking down), a target pixel (u0, v0) uniform in the image
    shrunk by ``image_margin`` on every side (so the diver may sit anywhere in the frame),
    and a roll ~ U(±roll_deg) about the optical axis. The camera rig follows the diver:
    its anchor a_t is a first-order lag (time constant ``follow_time_constant_s``) of the
    diver's root, a_0 = root_0; the camera sits at a_t + d·(cos e cos az, cos e sin az,
    sin e) and is oriented so that the anchor projects to (u0, v0). The diver itself
    drifts about that pixel as it outruns or turns away from the lagging rig, like a
    target held by a real follower.

    The default intrinsics are the project's ROV camera, CameraIntrinsics(640, 480, 64).
    """

    intrinsics: CameraIntrinsics = field(default_factory=lambda: CameraIntrinsics(640, 480, 64.0))
    range_m: tuple[float, float] = (2.0, 12.0)
    elevation_deg: tuple[float, float] = (-30.0, 60.0)
    image_margin: float = 0.2
    roll_deg: float = 10.0
    follow_time_constant_s: float = 2.0

    def __post_init__(self) -> None:
        lo, hi = self.range_m
        if not (0.5 <= lo <= hi):
            raise ValueError(f"VirtualCamera.range_m must be (min, max) m with 0.5 <= min <= max, got {self.range_m!r}")
        lo, hi = self.elevation_deg
        if not (-80.0 <= lo <= hi <= 80.0):
            raise ValueError(f"VirtualCamera.elevation_deg must lie in [-80, 80] degrees, got {self.elevation_deg!r}")
        if not (0.0 <= self.image_margin < 0.5):
            raise ValueError(f"VirtualCamera.image_margin must be in [0, 0.5), got {self.image_margin!r}")
        if not (0.0 <= self.follow_time_constant_s):
            raise ValueError(
                f"VirtualCamera.follow_time_constant_s must be >= 0 s, got {self.follow_time_constant_s!r}"
            )

    def view(self, sequence: DiverSequence, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """One random placement for ``sequence``: (R_world_cam (T, 3, 3), camera position (T, 3) m, world)."""
        K = self.intrinsics
        distance = float(rng.uniform(*self.range_m))
        azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
        elevation = math.radians(float(rng.uniform(*self.elevation_deg)))
        m = self.image_margin
        u0 = float(rng.uniform(m * K.width, (1.0 - m) * K.width)) - 0.5
        v0 = float(rng.uniform(m * K.height, (1.0 - m) * K.height)) - 0.5
        roll = math.radians(float(rng.uniform(-self.roll_deg, self.roll_deg)))

        root = sequence.joints_world[:, HIP]
        T = root.shape[0]
        gain = (
            1.0
            if self.follow_time_constant_s == 0.0
            else 1.0 - math.exp(-1.0 / (sequence.rate_hz * self.follow_time_constant_s))
        )
        # a_t = a_{t−1} + g·(root_t − a_{t−1}), a_0 = root_0, as a linear filter of root − root_0.
        anchor = root[0] + lfilter([gain], [1.0, gain - 1.0], root - root[0], axis=0)
        offset = distance * np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
        position = anchor + offset
        # The ray through (u0, v0) must point at the anchor: R = R_lookat · Rz(roll) · Q, Q ray → e_z.
        ray = np.append(normalise_pixels((u0, v0), K), 1.0)
        ray /= np.linalg.norm(ray)
        c, s = math.cos(roll), math.sin(roll)
        aim = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ _rotation_taking(ray, np.array([0.0, 0.0, 1.0]))
        R0 = _look_at(-offset)  # the offset is constant, so is the rotation
        R = np.broadcast_to(R0 @ aim, (T, 3, 3)).copy()
        return R, position

    def observe(
        self,
        sequence: DiverSequence,
        rng: np.random.Generator,
        noise: DetectorNoiseModel,
        view: int = 0,
    ) -> CameraSequence:
        """A random view of ``sequence`` with detector noise: a :class:`CameraSequence`."""
        R, position = self.view(sequence, rng)
        joints_cam = np.einsum("tji,tik->tjk", sequence.joints_world - position[:, None], R)
        true_2d = project_to_pixels(joints_cam, self.intrinsics)
        noisy = noise.apply(true_2d, rng, image_size=(self.intrinsics.width, self.intrinsics.height))
        subject = f"{sequence.source}-h{sequence.height_m:.3f}"
        return CameraSequence(joints_cam, noisy, self.intrinsics, sequence.rate_hz, sequence.action, view, subject)


def make_camera_sequences(
    sequences: Sequence[DiverSequence],
    rng: np.random.Generator,
    views_per_action: int = 4,
    camera: VirtualCamera | None = None,
    noise: DetectorNoiseModel | None = None,
) -> list[CameraSequence]:
    """``views_per_action`` random views of every sequence (Human3.6M has 4 cameras per action).

    The views of one motion share its ``action`` and are numbered 0 … views − 1, so that the
    paper's "2 of the 4 views of each action" recipe (:func:`augmentation.augment_dataset`)
    applies to generated data as it does to Human3.6M.
    """
    if not (isinstance(views_per_action, int) and views_per_action >= 1):
        raise ValueError(f"views_per_action must be an integer >= 1, got {views_per_action!r}")
    camera = camera or VirtualCamera()
    noise = noise or DetectorNoiseModel()
    return [camera.observe(seq, rng, noise, view) for seq in sequences for view in range(views_per_action)]


# --------------------------------------------------------------------------- motion generation
def _check_generation(
    n_sequences: int, frames: int, camera_rate_hz: float, height_range_m: tuple[float, float]
) -> None:
    if not (isinstance(n_sequences, (int, np.integer)) and n_sequences >= 1):
        raise ValueError(f"n_sequences must be an integer >= 1, got {n_sequences!r}")
    if not (isinstance(frames, (int, np.integer)) and frames >= 1):
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    if not (math.isfinite(camera_rate_hz) and 0.5 <= camera_rate_hz <= 240.0):
        raise ValueError(f"camera_rate_hz must be in [0.5, 240] Hz, got {camera_rate_hz!r}")
    lo, hi = height_range_m
    if not (HEIGHT_RANGE_M[0] <= lo <= hi <= HEIGHT_RANGE_M[1]):
        raise ValueError(f"height_range_m must lie within {HEIGHT_RANGE_M} m, got {height_range_m!r}")


def generate_diver_sequences(
    n_sequences: int,
    frames: int,
    rng: np.random.Generator,
    camera_rate_hz: float = 10.0,
    height_range_m: tuple[float, float] = HEIGHT_RANGE_M,
    body_variation: float = 0.03,
    behaviours: tuple[str, ...] = BEHAVIOURS,
    speed_range_mps: tuple[float, float] = (0.2, 0.5),
) -> list[DiverSequence]:
    """World-frame joint sequences of swimming divers from the motion library, at the camera rate.

    Each sequence draws its own diver (height ~ U(height_range_m), proportions varied by
    ``body_variation``, see :meth:`DiverBody.from_height`), a behaviour mix (a random
    non-empty subset of ``behaviours``, always with ``"swim"`` when it is offered), a cruise
    speed ~ U(speed_range_mps), a mean behaviour duration ~ U(4, 12) s, a start depth and
    a heading, and its own seed for :class:`DiverMotion`. The motion is stepped at
    dt = 1/camera_rate_hz — the lifter's training rate must equal its camera rate — and
    the 16 keypoints are read from :class:`DiverKinematics` (so limb lengths are exact).

    Returns:
        ``n_sequences`` :class:`DiverSequence` of ``frames`` frames, actions
        ``"diver00000"``, ``"diver00001"``, ….
    """
    _check_generation(n_sequences, frames, camera_rate_hz, height_range_m)
    for name in behaviours:
        if name not in BEHAVIOURS:
            raise ValueError(f"behaviours: unknown behaviour {name!r}; choose from {BEHAVIOURS}")
    dt = 1.0 / camera_rate_hz
    out: list[DiverSequence] = []
    for index in range(n_sequences):
        seq_rng = np.random.default_rng(rng.integers(2**63))
        body = DiverBody.from_height(float(seq_rng.uniform(*height_range_m)), seq_rng, body_variation)
        kin = DiverKinematics(body)
        mix = tuple(b for b in behaviours if seq_rng.random() < 0.6) or (
            behaviours[int(seq_rng.integers(len(behaviours)))],
        )
        if "swim" in behaviours and "swim" not in mix:
            mix = ("swim",) + mix
        config = MotionConfig(
            speed_mps=float(seq_rng.uniform(*speed_range_mps)),
            behaviours=mix,
            mean_behaviour_duration_s=float(seq_rng.uniform(4.0, 12.0)),
        )
        motion = DiverMotion(kin, config, seq_rng)
        depth = float(seq_rng.uniform(6.0, 18.0))
        qpos = motion.reset(np.array([0.0, 0.0, -depth]), float(seq_rng.uniform(-math.pi, math.pi)))
        joints = np.empty((frames, NUM_JOINTS, 3))
        labels: list[str] = []
        for t in range(frames):
            if t:
                qpos = motion.step(dt)
            kin.set_qpos(qpos)
            joints[t] = kin.joints_world()
            labels.append(motion.behaviour)
        out.append(
            DiverSequence(
                joints, camera_rate_hz, f"diver{index:05d}", "diver", body.height_m, body.limb_lengths(), tuple(labels)
            )
        )
    return out


TERRESTRIAL_ACTIONS: tuple[str, ...] = ("walk", "stand", "gesture")
_HINGE = {name.removeprefix("diver_"): ROOT_NQ + i for i, name in enumerate(HINGE_NAMES)}


def _terrestrial_qpos(action: str, body: DiverBody, rng: np.random.Generator, frames: int, dt: float) -> FloatArray:
    """(frames, nq) qpos of one upright motion (see :func:`generate_terrestrial_sequences`)."""
    nq = ROOT_NQ + len(HINGE_NAMES)
    q = np.zeros((frames, nq))
    t = np.arange(frames) * dt
    deg = math.radians
    leg = body.thigh_m + body.shank_m + body.ankle_height_m
    heading0 = float(rng.uniform(-math.pi, math.pi))
    turn_rate = deg(float(rng.uniform(-10.0, 10.0)))
    heading = heading0 + turn_rate * t
    height = np.full(frames, leg)
    x = np.zeros(frames)
    y = np.zeros(frames)
    # Slow postural sway (rad) common to every action: weight shifts, head turns.
    sway_f = float(rng.uniform(0.1, 0.3))
    sway = deg(3.0) * np.sin(2 * math.pi * sway_f * t + rng.uniform(0, 2 * math.pi))
    q[:, _HINGE["lumbar_lateral"]] = sway
    q[:, _HINGE["neck_twist"]] = deg(float(rng.uniform(10.0, 40.0))) * np.sin(
        2 * math.pi * 0.1 * t + rng.uniform(0, 2 * math.pi)
    )
    q[:, _HINGE["neck_flex"]] = deg(float(rng.uniform(-5.0, 15.0)))
    if action == "walk":
        speed = float(rng.uniform(0.8, 1.6))
        stride = 0.8 * body.height_m * (0.7 + 0.3 * speed / 1.6)
        phase = 2 * math.pi * (speed / stride) * t + rng.uniform(0, 2 * math.pi)
        hip_amp, arm_amp = deg(18.0 + 8.0 * speed), deg(10.0 + 12.0 * speed)
        for side, offset in (("l", 0.0), ("r", math.pi)):
            p = phase + offset
            q[:, _HINGE[f"{side}_hip_flex"]] = deg(8.0) + hip_amp * np.sin(p)
            q[:, _HINGE[f"{side}_knee"]] = deg(5.0) + deg(55.0) * (0.5 + 0.5 * np.sin(p + deg(70.0))) ** 2
            q[:, _HINGE[f"{side}_ankle"]] = deg(8.0) * np.sin(p - deg(60.0))
            q[:, _HINGE[f"{side}_shoulder_flex"]] = -arm_amp * np.sin(p)
            q[:, _HINGE[f"{side}_shoulder_abd"]] = deg(6.0)
            q[:, _HINGE[f"{side}_elbow"]] = deg(15.0) + deg(10.0) * (0.5 - 0.5 * np.sin(p))
        q[:, _HINGE["lumbar_twist"]] = deg(5.0) * np.sin(phase)
        height = leg * np.cos(hip_amp * 0.5) + 0.015 * np.cos(2 * phase)
        # Integrate the path along the (slowly turning) heading.
        x = np.concatenate([[0.0], np.cumsum(speed * dt * np.cos(heading[:-1]))])
        y = np.concatenate([[0.0], np.cumsum(speed * dt * np.sin(heading[:-1]))])
    else:
        heading = heading0 + deg(float(rng.uniform(-20.0, 20.0))) * np.sin(2 * math.pi * 0.05 * t)
        knee = deg(float(rng.uniform(0.0, 15.0)))
        for side in ("l", "r"):
            q[:, _HINGE[f"{side}_hip_flex"]] = knee * 0.5
            q[:, _HINGE[f"{side}_knee"]] = knee
            q[:, _HINGE[f"{side}_hip_abd"]] = deg(float(rng.uniform(0.0, 8.0)))
            q[:, _HINGE[f"{side}_shoulder_flex"]] = deg(float(rng.uniform(-5.0, 30.0)))
            q[:, _HINGE[f"{side}_shoulder_abd"]] = deg(float(rng.uniform(3.0, 20.0)))
            q[:, _HINGE[f"{side}_elbow"]] = deg(float(rng.uniform(5.0, 90.0)))
        height = np.full(frames, leg * math.cos(knee * 0.5))
        if action == "gesture":
            side = "l" if rng.random() < 0.5 else "r"
            period = float(rng.uniform(2.0, 5.0))
            lift = 0.5 - 0.5 * np.cos(2 * math.pi * t / period)  # raise and lower the arm
            flex, abd = deg(float(rng.uniform(30.0, 150.0))), deg(float(rng.uniform(10.0, 80.0)))
            q[:, _HINGE[f"{side}_shoulder_flex"]] += flex * lift
            q[:, _HINGE[f"{side}_shoulder_abd"]] += abd * lift
            q[:, _HINGE[f"{side}_elbow"]] += deg(30.0) * np.sin(2 * math.pi * 1.2 * t) * lift
            q[:, _HINGE[f"{side}_shoulder_rot"]] = deg(20.0) * np.sin(2 * math.pi * 1.0 * t) * lift
    q[:, 0], q[:, 1], q[:, 2] = x, y, height
    q[:, 3], q[:, 6] = np.cos(0.5 * heading), np.sin(0.5 * heading)  # yaw about world z
    return q


def generate_terrestrial_sequences(
    n_sequences: int,
    frames: int,
    rng: np.random.Generator,
    camera_rate_hz: float = 10.0,
    height_range_m: tuple[float, float] = HEIGHT_RANGE_M,
    body_variation: float = 0.03,
    actions: tuple[str, ...] = TERRESTRIAL_ACTIONS,
) -> list[DiverSequence]:
    """Upright land motions on the same skeleton, mirroring the paper's land-to-water transfer.

    The paper trains on terrestrial motion capture (Human3.6M) and augments it for
    underwater use; this is a Human3.6M-like stand-in built on :class:`DiverKinematics`
    with a simple procedural generator of our own (no motion capture):

    * ``walk``: a sinusoidal gait, 0.8–1.6 m/s, stride ≈ 0.56–0.8 × height; hips in
      antiphase, knee flexion peaking in swing, counter-swinging arms, trunk twist and a
      2 Hz-ish pelvis bob; a slowly turning heading (±10°/s).
    * ``stand``: a random relaxed posture with sway, head turns and a slowly wandering heading.
    * ``gesture``: ``stand`` with one arm raised and lowered periodically (2–5 s period)
      while the forearm waves.

    The pelvis stands at leg height (thigh + shank + ankle height) above z = 0. The action
    of each sequence is drawn uniformly from ``actions``; actions are named
    ``"land-walk00003"`` etc.
    """
    _check_generation(n_sequences, frames, camera_rate_hz, height_range_m)
    if not actions or any(a not in TERRESTRIAL_ACTIONS for a in actions):
        raise ValueError(f"actions must be a non-empty subset of {TERRESTRIAL_ACTIONS}, got {actions!r}")
    dt = 1.0 / camera_rate_hz
    out: list[DiverSequence] = []
    for index in range(n_sequences):
        seq_rng = np.random.default_rng(rng.integers(2**63))
        body = DiverBody.from_height(float(seq_rng.uniform(*height_range_m)), seq_rng, body_variation)
        kin = DiverKinematics(body)
        action = actions[int(seq_rng.integers(len(actions)))]
        qpos = _terrestrial_qpos(action, body, seq_rng, frames, dt)
        joints = np.empty((frames, NUM_JOINTS, 3))
        for t in range(frames):
            kin.set_qpos(qpos[t])
            joints[t] = kin.joints_world()
        out.append(
            DiverSequence(
                joints,
                camera_rate_hz,
                f"land-{action}{index:05d}",
                "terrestrial",
                body.height_m,
                body.limb_lengths(),
                (action,) * frames,
            )
        )
    return out


# --------------------------------------------------------------------------- Human3.6M
#: VideoPose3D's 17-joint Human3.6M layout ("h36m"), in its order.
H36M_17_JOINT_NAMES: tuple[str, ...] = (
    "Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Neck/Nose", "Head",
    "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
)  # fmt: skip
#: Indices of the 17 kept joints among Human3.6M's 32 mocap joints, as VideoPose3D keeps
#: them (its ``Human36mDataset`` removes joints 4, 5, 9, 10, 11, 16, 20–24 and 28–31: the
#: toe/site markers, the duplicated thorax/neck markers and the hand/thumb sites).
H36M_32_TO_17: tuple[int, ...] = (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)
#: Indices into the 17 of our 16 joints: all but "Neck/Nose" (17-index 9), as Martinez et
#: al.'s 16-joint skeleton does. RFoot/LFoot are the ankle joint centres (our RAnkle/LAnkle).
H36M_17_TO_16: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15, 16)

_H36M_NAME_TO_OURS = {"RFoot": "RAnkle", "LFoot": "LAnkle"}
assert (
    tuple(_H36M_NAME_TO_OURS.get(H36M_17_JOINT_NAMES[i], H36M_17_JOINT_NAMES[i]) for i in H36M_17_TO_16) == JOINT_NAMES
)


def _load_npz_dict(path: str | Path, key: str) -> tuple[Mapping[str, Mapping[str, object]], np.lib.npyio.NpzFile]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path_npz: no such file {str(path)!r}")
    archive = np.load(path, allow_pickle=True)
    if key not in archive.files:
        raise ValueError(
            f"path_npz: {str(path)!r} has no key {key!r} (keys: {archive.files}); is it a VideoPose3D file?"
        )
    data = archive[key].item()
    if not isinstance(data, Mapping):
        raise ValueError(f"path_npz: {key!r} in {str(path)!r} must hold a dict subject → action → data")  # noqa: TRY004 (a bad file, not a bad type)
    return data, archive


def load_h36m_3d(path_npz: str | Path) -> dict[str, dict[str, FloatArray]]:
    """Load VideoPose3D's ``data_3d_h36m.npz``: subject → action → (T, 16, 3) world joints (m).

    The file's ``positions_3d`` holds (T, 32, 3) Human3.6M mocap joints in the world frame
    (metres, as VideoPose3D's ``prepare_data_h36m.py`` writes them). The 17 joints of
    :data:`H36M_32_TO_17` are kept, then the 16 of :data:`H36M_17_TO_16`. Already-17-joint
    arrays are accepted too. Use :meth:`H36MCamera.world_to_camera` for camera frames.
    """
    data, _ = _load_npz_dict(path_npz, "positions_3d")
    out: dict[str, dict[str, FloatArray]] = {}
    for subject, actions in data.items():
        out[subject] = {}
        for action, positions in actions.items():
            p = np.asarray(positions, dtype=np.float64)
            if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] not in (32, 17):
                raise ValueError(f"path_npz: positions_3d[{subject!r}][{action!r}] must be (T, 32, 3), got {p.shape}")
            if p.shape[1] == 32:
                p = p[:, list(H36M_32_TO_17)]
            out[subject][action] = p[:, list(H36M_17_TO_16)]
    return out


def load_h36m_2d(path_npz: str | Path) -> tuple[dict[str, dict[str, list[FloatArray]]], dict[str, object]]:
    """Load VideoPose3D's ``data_2d_h36m_*.npz``: (subject → action → 4 × (T, 16, 2) px, metadata).

    ``positions_2d[subject][action]`` is a list with one (T, 17, 2) pixel array per camera
    (VideoPose3D's order of the 4 Human3.6M cameras); ``metadata`` describes the layout
    (``num_joints`` 17, ``keypoints_symmetry``). Only the 17-joint "h36m" layout is
    accepted; the joints are mapped to our 16 with :data:`H36M_17_TO_16`.
    """
    data, archive = _load_npz_dict(path_npz, "positions_2d")
    metadata: dict[str, object] = archive["metadata"].item() if "metadata" in archive.files else {}
    if metadata.get("num_joints", 17) != 17:
        raise ValueError(
            f"path_npz: metadata num_joints must be 17 (the 'h36m' layout), got {metadata.get('num_joints')!r}"
        )
    out: dict[str, dict[str, list[FloatArray]]] = {}
    for subject, actions in data.items():
        out[subject] = {}
        for action, views in actions.items():
            arrays = []
            for cam, kp in enumerate(cast(Sequence[ArrayLike], views)):
                k = np.asarray(kp, dtype=np.float64)
                if k.ndim != 3 or k.shape[1] != 17 or k.shape[2] < 2:
                    raise ValueError(
                        f"path_npz: positions_2d[{subject!r}][{action!r}][{cam}] must be (T, 17, 2), got {k.shape}"
                    )
                arrays.append(k[:, list(H36M_17_TO_16), :2])
            out[subject][action] = arrays
    return out, metadata


@dataclass(frozen=True)
class H36MCamera:
    """A calibrated Human3.6M camera (pinhole part; the dataset's small lens distortion is ignored).

    The parameters are not shipped: take them from the dataset's calibration (as
    VideoPose3D tabulates them in ``common/h36m_dataset.py``: per camera ``center`` and
    ``focal_length`` in px, ``res_w``/``res_h``, and per subject ``orientation`` — a
    (w, x, y, z) quaternion, R_world_cam — and ``translation``, the camera centre in the
    world in mm; use :meth:`from_videopose3d`). The camera axes are OpenCV's.

    rotation_world_cam: (3, 3) R_world_cam.
    position_world_m: (3,) camera centre (m, world).
    fx, fy, cx, cy: px. width, height: px.
    """

    rotation_world_cam: FloatArray
    position_world_m: FloatArray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_videopose3d(
        cls,
        orientation_wxyz: ArrayLike,
        translation_mm: ArrayLike,
        center_px: ArrayLike,
        focal_length_px: ArrayLike,
        res_w: int,
        res_h: int,
    ) -> H36MCamera:
        """From VideoPose3D's calibration fields (translation in mm, as in its tables)."""
        cx, cy = (float(c) for c in np.asarray(center_px).reshape(2))
        fx, fy = (float(f) for f in np.asarray(focal_length_px).reshape(2))
        return cls(
            quat_to_mat(orientation_wxyz),
            np.asarray(translation_mm, dtype=np.float64).reshape(3) / 1000.0,
            fx,
            fy,
            cx,
            cy,
            int(res_w),
            int(res_h),
        )

    def world_to_camera(self, joints_world: ArrayLike) -> FloatArray:
        """World points (…, 3) (m) → OpenCV camera frame (m): R_world_camᵀ (p − c)."""
        return (np.asarray(joints_world, dtype=np.float64) - self.position_world_m) @ self.rotation_world_cam


def h36m_camera_sequences(
    positions_3d: Mapping[str, Mapping[str, FloatArray]],
    positions_2d: Mapping[str, Mapping[str, Sequence[FloatArray]]] | None,
    cameras: Mapping[str, Sequence[H36MCamera]],
    rate_hz: float,
) -> list[CameraSequence]:
    """Human3.6M as :class:`CameraSequence`: one per (subject, action, camera).

    Args:
        positions_3d: from :func:`load_h36m_3d` (world frame, m).
        positions_2d: from :func:`load_h36m_2d` (the detector's 2D, e.g. CPN), or None to
            use the exact projections of the 3D.
        cameras: subject → its 4 :class:`H36MCamera` in the 2D file's camera order.
        rate_hz: the frame rate of the arrays (Human3.6M is 50 Hz; subsample the arrays to
            the camera rate first, since the lifter's training rate must equal its camera rate).
    """
    out: list[CameraSequence] = []
    for subject, actions in positions_3d.items():
        if subject not in cameras:
            raise ValueError(f"cameras: no cameras for subject {subject!r}")
        for action, joints_world in actions.items():
            for view, cam in enumerate(cameras[subject]):
                joints_cam = cam.world_to_camera(joints_world)
                if positions_2d is None:
                    kp = project_to_pixels(joints_cam, cam)
                else:
                    kp = np.asarray(positions_2d[subject][action][view], dtype=np.float64)
                    n = min(kp.shape[0], joints_cam.shape[0])  # VideoPose3D trims the longer one too
                    kp, joints_cam = kp[:n], joints_cam[:n]
                out.append(CameraSequence(joints_cam, kp, cam, rate_hz, f"{subject}/{action}", view, subject))
    return out


# --------------------------------------------------------------------------- lifter windows
def fill_missing_keypoints(keypoints_2d: ArrayLike) -> FloatArray:
    """Replace NaN joints (T, 16, 2) for the lifter, which takes no missing values.

    Each joint holds its last detection (as the streaming lifter holds a missed frame);
    before its first detection it takes that first detection; a joint never detected in
    the sequence sits at the mean of the frame's detected joints; a frame with no
    detection at all takes the previous (else next) filled frame; an all-NaN sequence is 0.
    """
    k = _check_joints("keypoints_2d", keypoints_2d, 2).copy()
    T = k.shape[0]
    valid = np.isfinite(k).all(axis=-1)  # (T, 16)
    idx = np.where(valid, np.arange(T)[:, None], -1)
    np.maximum.accumulate(idx, axis=0, out=idx)  # last valid frame index at or before t
    first = np.where(valid.any(axis=0), valid.argmax(axis=0), -1)
    idx = np.where(idx < 0, first[None, :], idx)
    joint = np.arange(NUM_JOINTS)[None, :]
    filled = np.where((idx >= 0)[..., None], k[np.maximum(idx, 0), joint], np.nan)
    frame_any = np.asarray(np.isfinite(filled).all(axis=-1))
    with np.errstate(invalid="ignore"):
        counts = frame_any.sum(axis=1)
        mean = np.where(frame_any[..., None], filled, 0.0).sum(axis=1) / np.maximum(counts, 1)[:, None]
    has = counts > 0
    if has.any():
        fidx = np.where(has, np.arange(T), -1)
        fidx = np.maximum.accumulate(fidx)
        fidx = np.where(fidx < 0, int(np.argmax(has)), fidx)
        mean = mean[fidx]
    else:
        mean = np.zeros((T, 2))
    return np.where(frame_any[..., None], filled, mean[:, None, :])


class LifterWindows(Dataset):
    """Receptive-field windows of :class:`CameraSequence` for VideoPose5CH training.

    Item i is one frame t of one sequence:

    * input (RF, 16, 2) float32 — the detector's 2D of frames t − RF + 1 … t (causal) or
      t − (RF − 1)/2 … t + (RF − 1)/2 (``causal=False``), in normalised image coordinates
      ((u − cx)/fx, (v − cy)/fy); frames before the start (after the end) repeat the first
      (last) frame, as :func:`lifter.pad_edges` pads at test time; missing joints filled by
      :func:`fill_missing_keypoints`;
    * target 3D (16, 3) float32 — camera-frame joints of frame t minus its Hip joint (m);
    * target refined 2D (16, 2) float32 — the clean projection of frame t's camera-frame
      3D, in normalised image coordinates (X/Z, Y/Z): jitter-free, as DESIGN §2 says.

    ``frame_stride`` keeps every n-th target frame (neighbouring windows overlap almost
    entirely, so a stride > 1 thins the data at little cost).
    """

    def __init__(
        self,
        sequences: Sequence[CameraSequence],
        receptive_field: int = 243,
        causal: bool = True,
        frame_stride: int = 1,
    ) -> None:
        if not (isinstance(receptive_field, int) and receptive_field >= 1 and receptive_field % 2 == 1):
            raise ValueError(f"receptive_field must be an odd integer >= 1 (frames), got {receptive_field!r}")
        if not (isinstance(frame_stride, int) and frame_stride >= 1):
            raise ValueError(f"frame_stride must be an integer >= 1, got {frame_stride!r}")
        if len(sequences) == 0:
            raise ValueError("sequences must hold at least one CameraSequence")
        self.receptive_field = receptive_field
        self.causal = causal
        self._inputs: list[NDArray[np.float32]] = []
        self._targets_3d: list[NDArray[np.float32]] = []
        self._targets_2d: list[NDArray[np.float32]] = []
        index: list[tuple[int, int]] = []
        for s, seq in enumerate(sequences):
            K = seq.intrinsics
            kp = fill_missing_keypoints(seq.keypoints_2d)
            norm = normalise_pixels(kp, K)
            z = seq.joints_3d[..., 2]
            if not (z > 1e-6).all():
                raise ValueError(
                    f"sequences[{s}] ({seq.action!r} view {seq.view}) has joints at or behind the camera plane"
                )
            self._inputs.append(norm.astype(np.float32))
            self._targets_3d.append(seq.joints_3d_root_relative.astype(np.float32))
            self._targets_2d.append((seq.joints_3d[..., :2] / z[..., None]).astype(np.float32))
            index.extend((s, t) for t in range(0, seq.frames, frame_stride))
        self._index = np.array(index, dtype=np.int64)
        offset = np.arange(receptive_field)
        self._offsets = offset - (receptive_field - 1) if causal else offset - (receptive_field - 1) // 2

    def __len__(self) -> int:
        return int(self._index.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s, t = self._index[i]
        seq = self._inputs[s]
        frames = np.clip(t + self._offsets, 0, seq.shape[0] - 1)
        return (
            torch.from_numpy(seq[frames]),
            torch.from_numpy(self._targets_3d[s][t]),
            torch.from_numpy(self._targets_2d[s][t]),
        )
