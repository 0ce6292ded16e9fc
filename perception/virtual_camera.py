"""Virtual following cameras: random views of generated motions, with detector noise.

A :class:`VirtualCamera` places a camera around a moving diver as a following AUV would
(a lagging rig at 2–12 m, the diver anywhere in the frame) and turns a world-frame
:class:`~diverfollow.perception.sequences.DiverSequence` into a
:class:`~diverfollow.perception.sequences.CameraSequence`: joints in the OpenCV camera frame
(m) and the detector's 2D output (px) from :mod:`.detector_noise`.
:func:`make_camera_sequences` takes several views of every motion, as Human3.6M has four
cameras per action.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

from diverfollow.camera import CameraIntrinsics, normalise_pixels, project_to_pixels
from diverfollow.geometry import FloatArray, rot_z
from diverfollow.perception.detector_error_bank import ReplayedDetectorNoise
from diverfollow.perception.detector_noise import DetectorNoiseModel
from diverfollow.perception.sequences import CameraSequence, DiverSequence
from diverfollow.skeleton import HIP, SPINE

__all__ = ["VirtualCamera", "make_camera_sequences"]


#: Below this horizontal speed (m/s) of the rig's anchor a follow view keeps its last heading.
FOLLOW_MIN_SPEED_M_S = 0.05
#: The nearest a camera range (``range_m``, ``station_range_m``) may start (m).
MIN_RANGE_M = 0.5


def _travel_heading(anchor: FloatArray, rate_hz: float, gain: float, fallback_rad: float) -> FloatArray:
    """(T, 2) unit horizontal heading of the anchor's travel, held while it is slower than
    :data:`FOLLOW_MIN_SPEED_M_S` and lagged by ``gain`` per frame (the rig's own lag); before its
    first such motion, its first heading; one that never moves faces ``fallback_rad``."""
    velocity = np.diff(anchor[:, :2], axis=0, prepend=anchor[:1, :2]) * rate_hz
    speed = np.linalg.norm(velocity, axis=1)
    moving = np.flatnonzero(speed >= FOLLOW_MIN_SPEED_M_S)
    current = (velocity[moving[0]] / speed[moving[0]] if moving.size
               else np.array([math.cos(fallback_rad), math.sin(fallback_rad)]))  # fmt: skip
    out = np.empty((anchor.shape[0], 2))
    for t in range(anchor.shape[0]):
        if speed[t] >= FOLLOW_MIN_SPEED_M_S:
            target = velocity[t] / speed[t]
            blended = current + gain * (target - current)
            norm = float(np.linalg.norm(blended))
            current = blended / norm if norm > 1e-9 else target
        out[t] = current
    return out


def _lag(x: FloatArray, gain: float) -> FloatArray:
    """The first-order lag of the rig along axis 0: y_t = y_{t−1} + gain·(x_t − y_{t−1}), y_0 = x_0."""
    return x[0] + lfilter([gain], [1.0, gain - 1.0], x - x[0], axis=0)


def _lagged_heading(heading_rad: FloatArray, gain: float) -> FloatArray:
    """(T, 2) unit vectors of ``heading_rad`` (T,) lagged by ``gain`` per frame (the rig's lag), from the first."""
    unit = np.stack([np.cos(heading_rad), np.sin(heading_rad)], axis=1)
    lagged = _lag(unit, gain)
    norm = np.linalg.norm(lagged, axis=1, keepdims=True)
    # A lag through an exact reversal can pass through zero: keep the heading itself there.
    return np.where(norm > 1e-9, lagged / np.maximum(norm, 1e-9), unit)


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

    A share ``follow_share`` of the views are instead taken as the env's follower takes them:
    from behind the diver's direction of travel. The rig's offset then turns with the anchor's
    heading h_t (its horizontal velocity's direction, held while it moves slower than
    :data:`FOLLOW_MIN_SPEED_M_S`, and lagged by the same time constant): the camera sits at
    a_t + d·(−cos e·h_t, sin e), e ~ U(``follow_elevation_deg``), and turns with it to keep
    the anchor on (u0, v0). A swimmer seen so has his body along the optical axis, the
    most foreshortened view there is, and the one the follow task lives in; among the
    fixed-azimuth views it is rare (the lifter trained on them alone placed a swimming
    diver 7 % too far in the follow loop, ``docs/benchmarks.md``, 2026-12-24, eighth session).

    A share ``station_share`` are taken as StationKeep-v0's vehicle holds its station: in front of
    the diver's heading ψ_t (the motion's own, :attr:`DiverSequence.heading_rad`; the travel
    heading where a sequence has none), lagged as the rig is, at a range ~ U(``station_range_m``)
    and an elevation ~ U(``station_elevation_deg``): the camera sits at a_t + d·(cos e·f_t, sin e),
    f_t the lagged (cos ψ, sin ψ), and faces the diver's front — the chest of an upright diver,
    the head of a horizontal one — whose heading is what the station goal hangs on.

    The default intrinsics are the project's ROV camera, CameraIntrinsics(640, 480, 64).
    """

    intrinsics: CameraIntrinsics = field(default_factory=lambda: CameraIntrinsics(640, 480, 64.0))
    range_m: tuple[float, float] = (2.0, 12.0)
    elevation_deg: tuple[float, float] = (-30.0, 60.0)
    image_margin: float = 0.2
    roll_deg: float = 10.0
    follow_time_constant_s: float = 2.0
    follow_share: float = 0.0
    follow_elevation_deg: tuple[float, float] = (-10.0, 30.0)
    station_share: float = 0.0
    station_range_m: tuple[float, float] = (2.0, 5.0)
    station_elevation_deg: tuple[float, float] = (-15.0, 15.0)

    def __post_init__(self) -> None:
        for name in ("range_m", "station_range_m"):
            lo, hi = getattr(self, name)
            if not (MIN_RANGE_M <= lo <= hi):
                raise ValueError(
                    f"VirtualCamera.{name} must be (min, max) m with {MIN_RANGE_M:g} <= min <= max, "
                    f"got {getattr(self, name)!r}"
                )
        for name in ("elevation_deg", "follow_elevation_deg", "station_elevation_deg"):
            lo, hi = getattr(self, name)
            if not (-80.0 <= lo <= hi <= 80.0):
                raise ValueError(f"VirtualCamera.{name} must lie in [-80, 80] degrees, got {getattr(self, name)!r}")
        if not (0.0 <= self.image_margin < 0.5):
            raise ValueError(f"VirtualCamera.image_margin must be in [0, 0.5), got {self.image_margin!r}")
        if not (0.0 <= self.follow_share <= 1.0):
            raise ValueError(f"VirtualCamera.follow_share must be in [0, 1], got {self.follow_share!r}")
        if not (0.0 <= self.station_share <= 1.0 - self.follow_share):
            raise ValueError(
                f"VirtualCamera.station_share must be in [0, 1 - follow_share = {1.0 - self.follow_share:g}], "
                f"got {self.station_share!r}"
            )
        if not (self.follow_time_constant_s >= 0.0):
            raise ValueError(
                f"VirtualCamera.follow_time_constant_s must be >= 0 s, got {self.follow_time_constant_s!r}"
            )

    def view(self, sequence: DiverSequence, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """One random placement for ``sequence``: (R_world_cam (T, 3, 3), camera position (T, 3) m, world)."""
        K = self.intrinsics
        distance = float(rng.uniform(*self.range_m))
        azimuth = float(rng.uniform(0.0, 2.0 * math.pi))
        elevation = math.radians(float(rng.uniform(*self.elevation_deg)))
        # Drawn only when follow or station views are asked for: the fixed-azimuth views' draws stay as they were.
        kind = float(rng.uniform()) if self.follow_share > 0.0 or self.station_share > 0.0 else 1.0
        behind = kind < self.follow_share
        in_front = not behind and kind < self.follow_share + self.station_share
        if behind:
            elevation = math.radians(float(rng.uniform(*self.follow_elevation_deg)))
        elif in_front:
            distance = float(rng.uniform(*self.station_range_m))
            elevation = math.radians(float(rng.uniform(*self.station_elevation_deg)))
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
        anchor = _lag(root, gain)
        # The ray through (u0, v0) must point at the anchor: R = R_lookat · Rz(roll) · Q, Q ray → e_z.
        ray = np.append(normalise_pixels((u0, v0), K), 1.0)
        ray /= np.linalg.norm(ray)
        aim = rot_z(roll) @ _rotation_taking(ray, np.array([0.0, 0.0, 1.0]))
        if not (behind or in_front):
            offset = distance * np.array(
                [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
            )
            R0 = _look_at(-offset)  # the offset is constant, so is the rotation
            return np.broadcast_to(R0 @ aim, (T, 3, 3)).copy(), anchor + offset
        # The offset turns with a heading: back along the travel (follow), or along the diver's own (station).
        if behind:
            heading = -_travel_heading(anchor, sequence.rate_hz, gain, azimuth)
        elif sequence.heading_rad is None:
            heading = _travel_heading(anchor, sequence.rate_hz, gain, azimuth)
        else:
            heading = _lagged_heading(sequence.heading_rad, gain)
        level = np.full((T, 1), math.sin(elevation))
        offset = distance * np.concatenate([math.cos(elevation) * heading, level], axis=1)
        R = np.stack([_look_at(-o) @ aim for o in offset])
        return R, anchor + offset

    def observe(
        self,
        sequence: DiverSequence,
        rng: np.random.Generator,
        noise: DetectorNoiseModel | ReplayedDetectorNoise,
        view: int = 0,
    ) -> CameraSequence:
        """A random view of ``sequence`` with detector noise (the parametric model's or a detector's recorded
        errors replayed): a :class:`CameraSequence`."""
        R, position = self.view(sequence, rng)
        joints_cam = np.einsum("tji,tik->tjk", sequence.joints_world - position[:, None], R)
        true_2d = project_to_pixels(joints_cam, self.intrinsics)
        noisy = noise.apply(true_2d, rng, image_size=(self.intrinsics.width, self.intrinsics.height),
                            range_m=np.linalg.norm(joints_cam[:, SPINE], axis=-1))  # fmt: skip
        subject = f"{sequence.source}-h{sequence.height_m:.3f}"
        return CameraSequence(joints_cam, noisy, self.intrinsics, sequence.rate_hz, sequence.action, view, subject)


def make_camera_sequences(
    sequences: Sequence[DiverSequence],
    rng: np.random.Generator,
    views_per_action: int = 4,
    camera: VirtualCamera | None = None,
    noise: DetectorNoiseModel | ReplayedDetectorNoise | None = None,
) -> list[CameraSequence]:
    """``views_per_action`` random views of every sequence (Human3.6M has 4 cameras per action).

    The views of one motion share its ``action`` and are numbered 0 … views − 1, so that the
    paper's "2 of the 4 views of each action" recipe (:func:`~diverfollow.perception.augmentation.augment_dataset`)
    applies to generated data as it does to Human3.6M.
    """
    if not (isinstance(views_per_action, int) and views_per_action >= 1):
        raise ValueError(f"views_per_action must be an integer >= 1, got {views_per_action!r}")
    camera = camera or VirtualCamera()
    noise = noise or DetectorNoiseModel()
    return [camera.observe(seq, rng, noise, view) for seq in sequences for view in range(views_per_action)]

