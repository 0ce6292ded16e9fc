"""Crop orientation: the detector's crop turns with a rolling diver and finds an upside-down one on a new track."""

from __future__ import annotations

import math

import numpy as np
import pytest
from detector_doubles import CropDrawingDetector, levelness
from numpy.typing import NDArray

from diverfollow.camera import CameraIntrinsics
from diverfollow.perception.crop_orientation import CropOrientation, CropOrientationConfig, side_vector
from diverfollow.perception.full_pipeline import FullPipeline
from diverfollow.perception.heatmap_decoding import CropTransform, crop_to_heatmap, gaussian_heatmaps
from diverfollow.perception.keypoint_detector import KeypointDetection
from diverfollow.perception.localiser import LocatedDiver
from diverfollow.perception.pipeline import PerceptionPipeline
from diverfollow.skeleton import LHIP, LSHOULDER, NUM_JOINTS, RHIP, RSHOULDER

CENTRE = np.array([80.0, 60.0])


def _diver(roll_rad: float, scale: float = 1.0) -> NDArray[np.float64]:
    """(16, 2) image joints of a diver seen from behind (left side on the image's left), turned by roll_rad.

    A positive roll turns him clockwise on screen (y down), as an image angle of +roll_rad.
    """
    rng = np.random.default_rng(3)
    points = rng.uniform([-8.0, -20.0], [8.0, 20.0], size=(NUM_JOINTS, 2))
    points[LSHOULDER], points[RSHOULDER] = (-10.0, -12.0), (10.0, -12.0)
    points[LHIP], points[RHIP] = (-7.0, 8.0), (7.0, 8.0)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    return CENTRE + scale * points @ np.array([[c, s], [-s, c]])


def _found(points: NDArray[np.float64]) -> KeypointDetection:
    return KeypointDetection(points, np.ones(NUM_JOINTS), np.zeros(NUM_JOINTS, bool), None)


def _level_angle(points: NDArray[np.float64], crop_rad: float) -> float:
    """The image angle of the diver's left-right vector in the crop turned by crop_rad (π: level, left on the left)."""
    side = side_vector(_found(points))
    assert side is not None
    return (math.atan2(side[1], side[0]) - crop_rad) % (2 * math.pi)


def test_the_angle_follows_a_steady_roll_through_whole_turns() -> None:
    orientation = CropOrientation()
    roll = 0.0
    for _ in range(120):  # 4 deg a frame (40 deg/s at 10 Hz): 480 deg in all
        roll += math.radians(4.0)
        (turn,) = orientation.candidates(new_track=False)
        orientation.update(_found(_diver(roll)), turn)
        # The next crop sees him level and the right way up (not turned over modulo 180 deg).
        assert abs(_level_angle(_diver(roll), orientation.angle_rad) - math.pi) < math.radians(0.5)
    assert abs(orientation.angle_rad - (roll - 2 * math.pi)) < math.radians(0.5)  # wrapped into [-pi, pi)


def test_short_or_jumping_side_vectors_and_missing_detections_keep_the_angle() -> None:
    orientation = CropOrientation()
    orientation.update(_found(_diver(0.3)), 0.0)
    kept = orientation.angle_rad
    assert abs(kept - 0.3) < 1e-9
    side_on = _diver(0.3)
    side_on[[LSHOULDER, LHIP]] = side_on[[RSHOULDER, RHIP]] + 0.5  # seen from the side: s is short
    assert orientation.update(_found(side_on), kept) == kept
    assert orientation.update(_found(_diver(0.3 + math.radians(55))), kept) == kept  # 55 deg in a frame: not followed
    assert orientation.update(None, kept) == kept
    no_pairs = _found(_diver(1.0))._replace(missing=np.isin(np.arange(NUM_JOINTS), [LSHOULDER, LHIP]))
    assert orientation.update(no_pairs, kept) == kept
    orientation.reset()
    assert orientation.angle_rad == 0.0 and orientation.candidates(new_track=True) == [0.0, 0.5 * math.pi,
                                                                                        math.pi, 1.5 * math.pi]
    upright = CropOrientation(CropOrientationConfig(enabled=False))
    assert upright.candidates(new_track=True) == [0.0] and upright.update(_found(_diver(0.5)), 0.0) == 0.0


def test_choose_keeps_the_upright_crop_unless_another_is_clearly_surer() -> None:
    orientation = CropOrientation(CropOrientationConfig(choose_margin=0.05))
    def sure(level: float) -> KeypointDetection:
        return _found(_diver(0.0))._replace(confidence=np.full(NUM_JOINTS, level))
    assert orientation.choose([sure(0.6), sure(0.64), sure(0.3)]) == 0
    assert orientation.choose([sure(0.6), sure(0.7), sure(0.9)]) == 2
    with pytest.raises(ValueError, match="at least one detection"):
        orientation.choose([])


@pytest.mark.parametrize(("field", "value", "message"), [
    ("acquire_turns", 0, r"acquire_turns must be an integer in \[1, 8\], got 0"),
    ("min_side_share", 1.5, r"min_side_share must be in \[0, 1\], got 1.5"),
    ("max_step_deg", 0.0, r"max_step_deg must be in \(0, 90\] degrees, got 0.0"),
    ("choose_margin", float("nan"), r"choose_margin must be in \[0, 1\], got nan"),
    ("enabled", 1, r"enabled must be true or false, got 1"),
])  # fmt: skip
def test_bad_settings_are_refused_with_the_field_named(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=rf"crop_orientation\.{message}"):
        CropOrientationConfig(**{field: value})  # type: ignore[arg-type]


class _SeesLevelDivers(CropDrawingDetector):
    """Draws the true joints through each crop's transform, surer the more level and upright he is in the crop."""

    def __init__(self, joints_px: NDArray[np.float64]) -> None:
        super().__init__(input_size=64, stride=4, name="sees-level", min_confidence=0.2)
        self.joints_px = joints_px

    def draw(self, index: int, transform: CropTransform) -> NDArray[np.floating]:
        crop_points = transform.to_crop(self.joints_px)
        return gaussian_heatmaps(crop_to_heatmap(crop_points, self.stride), 16) * (0.3 + 0.65 * levelness(crop_points))


class _Everywhere:
    def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
        return LocatedDiver(np.array([40.0, 20.0, 120.0, 100.0]), 1.0, CENTRE)


def test_a_new_track_finds_an_upside_down_diver_and_the_track_keeps_him_level() -> None:
    pipeline = PerceptionPipeline.from_weights(CameraIntrinsics(160, 120, 60.0), np.full(8, 0.3), 10.0)
    frame = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    roll = math.pi - 0.2  # nearly upside down
    detector = _SeesLevelDivers(_diver(roll))
    full = FullPipeline(detector, _Everywhere(), pipeline)
    step = full.push(frame, 0.1)
    assert step.box_source == "localiser"
    assert abs(step.crop_rotation_rad - math.pi) < 1e-9  # of the four turns, the half turn sees him surest
    np.testing.assert_allclose(step.detection.keypoints_px, _diver(roll), atol=0.3)  # back in frame pixels
    assert abs(full.orientation.angle_rad - roll) < math.radians(1.0)  # levelled from his joints
    for _ in range(5):
        roll += math.radians(4.0)
        detector.joints_px = _diver(roll)
        step = full.push(frame, 0.1)
        assert step.box_source == "track"
        assert abs(_level_angle(_diver(roll), step.crop_rotation_rad) - math.pi) < math.radians(5.0)
    # Turned off (the scenario's perception.crop_orientation=upright), every crop is upright.
    full.reset(orientation_config=CropOrientationConfig(enabled=False))
    assert full.push(frame, 0.1).crop_rotation_rad == 0.0
