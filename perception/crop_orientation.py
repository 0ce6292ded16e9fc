"""Crop orientation: turn the detector's crop so that a rolling diver is seen level.

The keypoint detector learnt from frames in which the diver's left-right axis (the line
through his shoulders and hips) lies within about 45° of the image's horizontal: every
behaviour but ``roll`` keeps the diver's back up, and training turns crops by at most
±30°. A diver rolling about his long axis, seen from behind by a following vehicle, turns
in the image by his whole roll angle, and the detector's PCK@0.05 falls with it (the
stage-5 detector on the held-out follow views: 93 % within ±45° of level, 65–84 % at 90°,
57 % upside down; every other behaviour 94–98 %). Cut at the angle that levels him, the
same crops give 88 % in roll (the true angle given; the figures in docs/benchmarks.md).

So the crop is turned, frame by frame, by an angle θ tracked from the detector's own joints
(the way MediaPipe's BlazePose aligns its crop from the previous frame's landmarks):

* the left-right vector s is the mean of (LShoulder − RShoulder) and (LHip − RHip) over the
  pairs found in this frame; in the crop just cut (turned by θ) its direction is θ's
  residual, taken modulo 180° (seen from the front or from behind, s is level both ways);
  θ moves by that residual. Roll rates of 25–45°/s are 2.5–4.5° a frame at 10 Hz, so the
  residual stays small and θ follows the diver through whole turns.
* s is trusted only when it is long enough against the joints' extent (``min_side_share``:
  a diver seen from the side has his shoulders one behind the other, and s says nothing)
  and its residual is below ``max_step_deg`` (a wrong detection does not throw θ; the default
  50° passes the up to 45° left by the acquisition's quarter turns).
* A new track (the crop tracker's box from the localiser: acquisition, re-acquisition) has
  no angle to follow, and the diver may already be upside down: the detector is run on the
  crop turned by each of ``acquire_turns`` angles spread over the full turn (one network
  call) and the answer with the highest mean joint confidence is kept, unless it beats the
  upright crop's by less than ``choose_margin`` (near-ties keep the upright crop, so that
  float rounding does not pick the turn). That mean picks the right one of a crop and its
  180°-turned twin in 97–99 % of held-out follow frames.

Pure numpy; the detector is a :class:`~diverfollow.perception.keypoint_detector.HeatmapKeypointDetector`
(its ``detect_batch`` takes crop rotations).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from diverfollow.config import CROP_ORIENTATIONS
from diverfollow.perception.keypoint_detector import KeypointDetection
from diverfollow.skeleton import LHIP, LSHOULDER, RHIP, RSHOULDER

__all__ = ["CropOrientation", "CropOrientationConfig", "side_vector"]

#: The left-right pairs whose difference (left − right) is the diver's left-right vector.
SIDE_PAIRS: tuple[tuple[int, int], ...] = ((LSHOULDER, RSHOULDER), (LHIP, RHIP))


@dataclass(frozen=True)
class CropOrientationConfig:
    """Settings of :class:`CropOrientation`.

    Attributes:
        enabled: turn crops at all (False: every crop upright, as before crop orientation).
        acquire_turns: crops tried on a new track, at 360°/n apart (1: only the upright one).
        min_side_share: the left-right vector must be at least this share of the found
            joints' extent (their box's longer side) to steer the angle.
        max_step_deg: a larger residual in one frame is not followed (a wrong detection); keep it
            above half the acquisition turns' spacing (180° / ``acquire_turns``), which a new
            track's first residual may reach.
        choose_margin: on a new track, a turned crop is kept only when its mean joint
            confidence beats the upright crop's by more than this.
    """

    enabled: bool = True
    acquire_turns: int = 4
    min_side_share: float = 0.2
    max_step_deg: float = 50.0
    choose_margin: float = 0.02

    @classmethod
    def named(cls, mode: str) -> CropOrientationConfig:
        """The settings of a scenario's ``perception.crop_orientation`` (:data:`~diverfollow.config.CROP_ORIENTATIONS`):
        "roll" turns crops with the diver, "upright" never does.

        Raises:
            ValueError: another name.
        """
        if mode not in CROP_ORIENTATIONS:
            raise ValueError(f"crop_orientation must be upright or roll, got {mode!r}")
        return cls(enabled=mode == "roll")

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"crop_orientation.enabled must be true or false, got {self.enabled!r}")
        if isinstance(self.acquire_turns, bool) or not isinstance(self.acquire_turns, int) or \
                not 1 <= self.acquire_turns <= 8:  # fmt: skip
            raise ValueError(f"crop_orientation.acquire_turns must be an integer in [1, 8], got {self.acquire_turns!r}")
        if not (math.isfinite(self.min_side_share) and 0.0 <= self.min_side_share <= 1.0):
            raise ValueError(f"crop_orientation.min_side_share must be in [0, 1], got {self.min_side_share!r}")
        if not (math.isfinite(self.max_step_deg) and 0.0 < self.max_step_deg <= 90.0):
            raise ValueError(f"crop_orientation.max_step_deg must be in (0, 90] degrees, got {self.max_step_deg!r}")
        if not (math.isfinite(self.choose_margin) and 0.0 <= self.choose_margin <= 1.0):
            raise ValueError(f"crop_orientation.choose_margin must be in [0, 1], got {self.choose_margin!r}")


def side_vector(detection: KeypointDetection) -> np.ndarray | None:
    """The diver's left-right vector (frame px): the mean of left − right over the pairs found, or None."""
    points = np.asarray(detection.keypoints_px, dtype=np.float64)
    found = ~np.asarray(detection.missing, dtype=bool) & np.all(np.isfinite(points), axis=1)
    pairs = [points[left] - points[right] for left, right in SIDE_PAIRS if found[left] and found[right]]
    return np.mean(pairs, axis=0) if pairs else None


def _wrap(angle: float) -> float:
    """``angle`` into [−π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class CropOrientation:
    """The angle the detector's crop is turned by, frame to frame (module docstring).

    Args:
        config: the settings.
    """

    def __init__(self, config: CropOrientationConfig | None = None) -> None:
        self.config = config or CropOrientationConfig()
        self.angle_rad = 0.0

    def reset(self) -> None:
        """Forget the angle (a new episode)."""
        self.angle_rad = 0.0

    def candidates(self, new_track: bool) -> list[float]:
        """The crop rotations (rad) to run the detector with in this frame.

        One, the tracked angle, while a track goes on; on a new track ``acquire_turns`` angles
        spread over the full turn (the upright crop first). Disabled: only the upright crop.
        """
        c = self.config
        if not c.enabled:
            return [0.0]
        if new_track:
            return [2.0 * math.pi * k / c.acquire_turns for k in range(c.acquire_turns)]
        return [self.angle_rad]

    def choose(self, detections: Sequence[KeypointDetection]) -> int:
        """The index of the detection to keep among those of :meth:`candidates`: the highest mean confidence.

        The first (the upright crop) stays unless another beats it by more than ``choose_margin``.
        """
        if not detections:
            raise ValueError("choose needs at least one detection")
        means = [float(np.mean(np.nan_to_num(np.asarray(d.confidence, dtype=np.float64)))) for d in detections]
        best = int(np.argmax(means))
        return best if means[best] > means[0] + self.config.choose_margin else 0

    def update(self, detection: KeypointDetection | None, used_rad: float) -> float:
        """Follow the diver's roll from the detection on the crop turned by ``used_rad``; the new angle.

        None (no detection) keeps the angle the crop was cut at.
        """
        c = self.config
        self.angle_rad = _wrap(used_rad) if c.enabled else 0.0
        if detection is None or not c.enabled:
            return self.angle_rad
        side = side_vector(detection)
        points = np.asarray(detection.keypoints_px, dtype=np.float64)[~np.asarray(detection.missing, dtype=bool)]
        if side is None or len(points) < 2:
            return self.angle_rad
        extent = float(np.max(points.max(axis=0) - points.min(axis=0)))
        length = float(np.hypot(*side))
        if not (np.isfinite(length) and length > 0.0 and length >= c.min_side_share * extent):
            return self.angle_rad
        # Image → crop turns an image direction at angle a (y down) to a − θ: s's residual in this crop.
        residual = math.atan2(side[1], side[0]) - self.angle_rad
        residual = (residual + 0.5 * math.pi) % math.pi - 0.5 * math.pi  # level either way round: modulo 180°
        if abs(residual) <= math.radians(c.max_step_deg):
            self.angle_rad = _wrap(self.angle_rad + residual)
        return self.angle_rad
