"""Crop tracking: the box the keypoint detector crops in each frame, from the last frame's joints or the localiser.

Between frames the diver moves little, so the top-down keypoint detector's box comes from
its own previous answer: the tight box of the joints it was sure of, expanded by a margin
(joints lie inside the body; the head, hands and fins reach past them), smoothed, and
moved on by the box centre's velocity (an alpha-beta filter, the fixed-gain steady state
of a constant-velocity Kalman filter; Kalman & Bucy's tracking literature calls it the
g-h filter). The whole-frame localiser (:mod:`~diverfollow.perception.localiser`) is asked
only when that fails: at the start, when too few joints were confident, or when the
predicted box leaves the image. That is acquisition and re-acquisition.

Per frame, the caller does::

    box = tracker.box_for(frame)          # the track's prediction, else the localiser's box, else None
    if box is not None:
        detection = detector.detect(frame, box)
        tracker.update(detection)         # the detector's joints steer the next box
    else:
        tracker.update(None)              # nothing seen in this frame
    tracker.confirm(accepted)             # whether the pose pipeline used this frame's joints

A track must also be *confirmed*: after ``max_unconfirmed_frames`` frames in a row whose
joints gave the pose pipeline no accepted measurement, the track is dropped and the
localiser looks at the whole frame again. The detector puts confident joints on whatever
its box holds, so a box left on empty water (the diver swept out of it by a fast turn) or
on a wrong part of the diver keeps itself alive on joints alone; the localiser, which
finds no diver in empty water, ends such a phantom track.

:attr:`CropTracker.state` says where the tracker stands, for the ``full`` perception mode
to report (:class:`TrackState`): ``tracking`` (the box follows confident joints),
``acquiring`` (no track: the localiser searches, for at most ``lost_after_frames`` frames
since the last confident detection) and ``lost`` (longer than that; the localiser keeps
searching every frame). Every box it returns lies inside the image (pixel-edge coordinates
[−½, W − ½] × [−½, H − ½]) with width and height of at least ``min_box_px``.

Pure numpy: the localiser is any object with ``locate(frame) -> LocatedDiver | None``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.geometry import FloatArray
from diverfollow.perception.heatmap_decoding import DEFAULT_MIN_CONFIDENCE
from diverfollow.perception.keypoint_detector import KeypointDetection
from diverfollow.perception.localiser import LocatedDiver, clip_box

__all__ = ["BoxSource", "CropTracker", "CropTrackerConfig", "FrameLocaliser", "TrackState"]


class TrackState(enum.Enum):
    """Where the crop tracker stands (the ``full`` mode reports ``value``)."""

    TRACKING = "tracking"
    ACQUIRING = "acquiring"
    LOST = "lost"


class BoxSource(enum.Enum):
    """Where the last box came from."""

    TRACK = "track"
    LOCALISER = "localiser"
    PREDICTION = "prediction"
    NONE = "none"


class FrameLocaliser(Protocol):
    """What the tracker needs of a localiser: the diver's box in a whole frame, or None."""

    def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None: ...


@dataclass(frozen=True)
class CropTrackerConfig:
    """Settings of :class:`CropTracker`.

    Attributes:
        min_joints: confident joints needed to keep the track (fewer: re-acquire).
        min_confidence: joint confidence at or above which a joint steers the box (the
            keypoint detector's missing-joint threshold by default).
        margin: each side of the joints' box grows by this share of its longer side
            (head top, hands and fins lie past the joints).
        min_box_px: smallest width and height of a returned box (px).
        alpha: gain on the measured box centre and size (1: no smoothing).
        beta: gain on the centre's velocity (0: no constant-velocity term).
        min_inside: share of the predicted box's area that must lie in the image; less
            and the diver is leaving the view: re-acquire.
        lost_after_frames: frames without a confident detection after which the state is
            ``lost`` rather than ``acquiring`` (10 = 1 s at the default 10 Hz camera).
        max_unconfirmed_frames: frames in a row without an accepted measurement (:meth:`CropTracker.confirm`)
            after which the track is dropped and the localiser asked (0: the joints alone keep a track).
    """

    min_joints: int = 6
    min_confidence: float = DEFAULT_MIN_CONFIDENCE
    margin: float = 0.15
    min_box_px: float = 16.0
    alpha: float = 0.7
    beta: float = 0.3
    min_inside: float = 0.3
    lost_after_frames: int = 10
    max_unconfirmed_frames: int = 3

    def __post_init__(self) -> None:
        if not (isinstance(self.min_joints, int) and 2 <= self.min_joints <= 16):
            raise ValueError(f"crop_tracker.min_joints must be an integer in [2, 16], got {self.min_joints!r}")
        if not (isinstance(self.lost_after_frames, int) and self.lost_after_frames >= 1):
            raise ValueError(f"crop_tracker.lost_after_frames must be an integer >= 1, got {self.lost_after_frames!r}")
        if not (isinstance(self.max_unconfirmed_frames, int) and self.max_unconfirmed_frames >= 0):
            raise ValueError("crop_tracker.max_unconfirmed_frames must be an integer >= 0, "
                             f"got {self.max_unconfirmed_frames!r}")  # fmt: skip
        for name, low, high in (("min_confidence", 0.0, 1.0), ("margin", 0.0, 2.0), ("alpha", 0.0, 1.0),
                                ("beta", 0.0, 1.0), ("min_inside", 0.0, 1.0)):  # fmt: skip
            value = getattr(self, name)
            if not (np.isfinite(value) and low <= value <= high):
                raise ValueError(f"crop_tracker.{name} must be in [{low:g}, {high:g}], got {value!r}")
        if self.alpha == 0.0:
            raise ValueError("crop_tracker.alpha must be > 0 (0 would never follow the measurements)")
        if not (np.isfinite(self.min_box_px) and self.min_box_px >= 1.0):
            raise ValueError(f"crop_tracker.min_box_px must be >= 1 px, got {self.min_box_px!r}")


def _centre_size(box: FloatArray) -> tuple[FloatArray, FloatArray]:
    return 0.5 * (box[:2] + box[2:]), box[2:] - box[:2]


def _box(centre: FloatArray, size: FloatArray) -> FloatArray:
    return np.concatenate([centre - size / 2, centre + size / 2])


def _area(box: FloatArray) -> float:
    return float(max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0))


class CropTracker:
    """The keypoint detector's box from frame to frame (module docstring).

    Args:
        localiser: the whole-frame localiser asked when there is no track.
        config: the tracker's settings.
    """

    def __init__(self, localiser: FrameLocaliser, config: CropTrackerConfig | None = None) -> None:
        self.localiser = localiser
        self.config = config or CropTrackerConfig()
        self.reset()

    def reset(self) -> None:
        """Forget the track (a new episode): the next frame asks the localiser."""
        self._centre: FloatArray | None = None
        self._velocity = np.zeros(2)
        self._size: FloatArray | None = None
        self._image_size: tuple[int, int] | None = None
        self._last_box: FloatArray | None = None
        self.source = BoxSource.NONE
        self.frames_since_confident = 0
        self.unconfirmed_frames = 0
        self.state = TrackState.ACQUIRING

    @property
    def has_track(self) -> bool:
        """Whether the next box comes from the track (no localiser call)."""
        return self._centre is not None

    def _fit(self, box: FloatArray) -> FloatArray | None:
        """``box`` clipped to the image and grown to ``min_box_px``; None if too little of it is inside."""
        assert self._image_size is not None
        width, height = self._image_size
        inside = clip_box(box, width, height)
        if _area(inside) < self.config.min_inside * max(_area(box), 1e-9):
            return None
        centre, size = _centre_size(inside)
        size = np.maximum(size, self.config.min_box_px)
        size = np.minimum(size, [width, height])
        # Shift a grown box back inside rather than clip it again, so it keeps its size.
        low = np.array([-0.5, -0.5]) + size / 2
        high = np.array([width - 0.5, height - 0.5]) - size / 2
        return _box(np.clip(centre, low, high), size)

    def box_for(self, frame_rgb: NDArray[np.uint8], predicted_box: ArrayLike | None = None) -> FloatArray | None:
        """The box (x0, y0, x1, y1, frame px, inside the image) to crop in this frame, or None (no diver seen).

        From the track when there is one; otherwise from the localiser (acquisition); when the
        localiser finds no diver, ``predicted_box`` (where the caller's pose estimate puts him,
        frame px) if given and inside the image.
        """
        frame = np.asarray(frame_rgb)
        if frame.ndim != 3:
            raise ValueError(f"crop tracker frame must be an (H, W, 3) image, got shape {frame.shape}")
        self._image_size = (int(frame.shape[1]), int(frame.shape[0]))
        box: FloatArray | None = None
        if self._centre is not None and self._size is not None:
            box = self._fit(_box(self._centre + self._velocity, self._size))
            if box is None:  # the diver leaves the view: drop the track
                self._drop_track()
            else:
                self.source = BoxSource.TRACK
        if box is None:
            located = self.localiser.locate(frame)
            box = None if located is None else self._fit(np.asarray(located.box_px, dtype=np.float64))
            self.source = BoxSource.NONE if box is None else BoxSource.LOCALISER
            if box is None and predicted_box is not None:
                box = self._fit(np.asarray(predicted_box, dtype=np.float64))
                self.source = BoxSource.NONE if box is None else BoxSource.PREDICTION
        self._last_box = box
        return box

    def _drop_track(self) -> None:
        self._centre, self._size = None, None
        self._velocity = np.zeros(2)

    def joints_box(self, detection: KeypointDetection) -> FloatArray | None:
        """The box of ``detection``'s confident joints grown by the margin, or None if fewer than ``min_joints``."""
        c = self.config
        confident = ~np.asarray(detection.missing, dtype=bool) & (np.asarray(detection.confidence) >= c.min_confidence)
        points = np.asarray(detection.keypoints_px, dtype=np.float64)[confident]
        points = points[np.all(np.isfinite(points), axis=1)]
        if len(points) < c.min_joints:
            return None
        low, high = points.min(axis=0), points.max(axis=0)
        grow = c.margin * float(np.max(high - low))
        return np.concatenate([low - grow, high + grow])

    def update(self, detection: KeypointDetection | None) -> TrackState:
        """Feed this frame's detection on the box :meth:`box_for` gave (None: no box or none found); the new state."""
        c = self.config
        measured = None if detection is None else self.joints_box(detection)
        if measured is not None and self._image_size is not None:
            measured = self._fit(measured)
        if measured is None:
            self._drop_track()
            self.frames_since_confident += 1
            self.state = TrackState.LOST if self.frames_since_confident >= c.lost_after_frames else TrackState.ACQUIRING
            return self.state
        centre, size = _centre_size(measured)
        if self._centre is None or self._size is None:
            # A new track: no velocity yet, and the joints' box is the best size there is.
            self._centre, self._size, self._velocity = centre, size, np.zeros(2)
        else:
            predicted = self._centre + self._velocity
            residual = centre - predicted
            self._centre = predicted + c.alpha * residual
            self._velocity = self._velocity + c.beta * residual
            self._size = self._size + c.alpha * (size - self._size)
        self.frames_since_confident = 0
        self.state = TrackState.TRACKING
        return self.state

    def confirm(self, accepted: bool) -> None:
        """Whether the pose pipeline accepted a measurement from this frame's joints (module docstring).

        ``max_unconfirmed_frames`` unaccepted frames in a row while the tracker holds a track
        drop it: the next :meth:`box_for` asks the localiser.
        """
        limit = self.config.max_unconfirmed_frames
        self.unconfirmed_frames = 0 if accepted or not self.has_track else self.unconfirmed_frames + 1
        if limit and self.unconfirmed_frames >= limit:
            self._drop_track()
            self.unconfirmed_frames = 0
