"""Crop tracking on synthetic keypoint streams: follows a moving diver, re-acquires after loss, stays in the image."""

import numpy as np
import pytest

from diverfollow.perception.crop_tracker import BoxSource, CropTracker, CropTrackerConfig, TrackState
from diverfollow.perception.keypoint_detector import KeypointDetection
from diverfollow.perception.localiser import LocatedDiver
from diverfollow.skeleton import NUM_JOINTS

WIDTH, HEIGHT = 640, 480
FRAME = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
#: A diver's joints around its centre (px): a 60 × 120 px figure.
SHAPE = np.random.default_rng(0).uniform([-30.0, -60.0], [30.0, 60.0], (NUM_JOINTS, 2))


class ScriptedLocaliser:
    """Returns the box it is told to (or None), and counts its calls."""

    def __init__(self) -> None:
        self.box: np.ndarray | None = None
        self.calls = 0

    def locate(self, frame_rgb: np.ndarray) -> LocatedDiver | None:
        self.calls += 1
        if self.box is None:
            return None
        return LocatedDiver(self.box.copy(), 0.9, 0.5 * (self.box[:2] + self.box[2:]))


def detection_at(
    centre: np.ndarray, confident: int | np.ndarray = NUM_JOINTS, box: np.ndarray | None = None
) -> KeypointDetection:
    """The detector's answer for a diver at ``centre``: the first ``confident`` joints (or those of a mask) found."""
    found = np.arange(NUM_JOINTS) < confident if isinstance(confident, int) else confident
    confidence = np.where(found, 0.9, 0.05)
    return KeypointDetection(centre + SHAPE, confidence, confidence < 0.3, box)


def joints_inside(box: np.ndarray, centre: np.ndarray) -> bool:
    points = centre + SHAPE
    return bool(np.all((points >= box[:2]) & (points <= box[2:])))


def in_image(box: np.ndarray) -> bool:
    return bool(box[0] >= -0.5 and box[1] >= -0.5 and box[2] <= WIDTH - 0.5 and box[3] <= HEIGHT - 0.5
                and box[2] > box[0] and box[3] > box[1])  # fmt: skip


def test_follows_a_moving_diver_without_the_localiser():
    localiser = ScriptedLocaliser()
    start, velocity = np.array([150.0, 240.0]), np.array([12.0, 3.0])  # px per frame
    localiser.box = np.array([*(start - [40, 75]), *(start + [40, 75])])
    tracker = CropTracker(localiser)
    assert tracker.state is TrackState.ACQUIRING
    for k in range(30):
        centre = start + k * velocity
        box = tracker.box_for(FRAME)
        assert box is not None and in_image(box)
        assert joints_inside(box, centre), f"frame {k}: box {box} misses the diver at {centre}"
        assert tracker.update(detection_at(centre, box=box)) is TrackState.TRACKING
    assert localiser.calls == 1 and tracker.source is BoxSource.TRACK
    # The constant-velocity term has caught up: the box is centred on the diver, not lagging behind.
    box = tracker.box_for(FRAME)
    assert box is not None
    joints_centre = start + 30 * velocity + 0.5 * (SHAPE.min(axis=0) + SHAPE.max(axis=0))
    np.testing.assert_allclose(0.5 * (box[:2] + box[2:]), joints_centre, atol=2.0)


def test_too_few_confident_joints_fall_back_to_the_localiser_and_reacquire():
    localiser = ScriptedLocaliser()
    centre = np.array([320.0, 240.0])
    localiser.box = np.array([*(centre - [40, 75]), *(centre + [40, 75])])
    tracker = CropTracker(localiser, CropTrackerConfig(lost_after_frames=3))
    tracker.box_for(FRAME)
    tracker.update(detection_at(centre))
    assert tracker.state is TrackState.TRACKING
    # The diver vanishes: too few joints, the localiser sees nothing.
    localiser.box = None
    states = []
    for _ in range(4):
        box = tracker.box_for(FRAME)
        states.append(tracker.update(detection_at(centre, confident=3, box=box) if box is not None else None))
    assert states == [TrackState.ACQUIRING, TrackState.ACQUIRING, TrackState.LOST, TrackState.LOST]
    assert tracker.source is BoxSource.NONE and not tracker.has_track
    # It comes back elsewhere: the localiser's box is used, and the track resumes from it.
    calls = localiser.calls
    elsewhere = np.array([500.0, 150.0])
    localiser.box = np.array([*(elsewhere - [40, 75]), *(elsewhere + [40, 75])])
    box = tracker.box_for(FRAME)
    assert tracker.source is BoxSource.LOCALISER and localiser.calls == calls + 1
    assert box is not None and joints_inside(box, elsewhere)
    assert tracker.update(detection_at(elsewhere, box=box)) is TrackState.TRACKING
    box = tracker.box_for(FRAME)
    assert tracker.source is BoxSource.TRACK and box is not None and joints_inside(box, elsewhere)


def test_a_diver_leaving_the_image_drops_the_track_and_no_box_is_ever_outside():
    localiser = ScriptedLocaliser()
    start, velocity = np.array([560.0, 240.0]), np.array([25.0, 0.0])
    localiser.box = np.array([*(start - [40, 75]), *(start + [40, 75])])
    tracker = CropTracker(localiser)
    for k in range(12):
        centre = start + k * velocity
        box = tracker.box_for(FRAME)
        if box is None:
            tracker.update(None)
            continue
        assert in_image(box) and box[2] - box[0] >= 16 and box[3] - box[1] >= 16
        inside = (centre + SHAPE)[:, 0] < WIDTH  # the detector finds only the joints still in the image
        tracker.update(detection_at(centre, confident=inside, box=box))
        localiser.box = None  # once it has left, the localiser sees nothing
    assert localiser.calls > 1 and not tracker.has_track  # the track was dropped, the localiser asked again
    assert tracker.state in (TrackState.ACQUIRING, TrackState.LOST)


def test_a_track_the_pipeline_never_confirms_is_dropped_for_the_localiser():
    # A fast turn sweeps the diver out of the box; the detector keeps finding "joints" in the empty water
    # there, which would hold the track forever. Unconfirmed by the pose pipeline, it lasts 3 frames.
    localiser = ScriptedLocaliser()
    centre = np.array([320.0, 240.0])
    localiser.box = np.array([*(centre - [40, 75]), *(centre + [40, 75])])
    tracker = CropTracker(localiser)
    tracker.box_for(FRAME)
    tracker.update(detection_at(centre))
    tracker.confirm(True)
    localiser.box = None  # where the box is, there is no diver to find
    for frame in range(1, 4):
        assert tracker.box_for(FRAME) is not None and tracker.source is BoxSource.TRACK
        tracker.update(detection_at(centre))  # confident joints on nothing ...
        tracker.confirm(False)  # ... that give no accepted measurement
        assert tracker.has_track is (frame < 3)
    calls = localiser.calls
    assert tracker.box_for(FRAME) is None and localiser.calls == calls + 1 and tracker.source is BoxSource.NONE
    # A confirmed frame resets the count; max_unconfirmed_frames 0 keeps a track on joints alone.
    found = ScriptedLocaliser()
    found.box = np.array([*(centre - [40, 75]), *(centre + [40, 75])])
    kept = CropTracker(found, CropTrackerConfig(max_unconfirmed_frames=0))
    kept.box_for(FRAME)
    kept.update(detection_at(centre))
    for _ in range(10):
        kept.confirm(False)
    assert kept.has_track
    tracker.box_for(FRAME)  # nothing found: no track, so nothing to confirm
    tracker.confirm(False)
    assert tracker.unconfirmed_frames == 0
    with pytest.raises(ValueError, match=r"crop_tracker.max_unconfirmed_frames must be an integer >= 0, got -1"):
        CropTrackerConfig(max_unconfirmed_frames=-1)


def test_random_streams_never_give_a_box_outside_the_image():
    rng = np.random.default_rng(7)
    localiser = ScriptedLocaliser()
    tracker = CropTracker(localiser)
    for _ in range(300):
        localiser.box = None if rng.random() < 0.3 else np.sort(rng.uniform(-300, 900, (2, 2)), axis=0).ravel()
        box = tracker.box_for(FRAME)
        if box is not None:
            assert in_image(box) and box[2] - box[0] >= 16 and box[3] - box[1] >= 16
        centre = rng.uniform(-200, 800, 2)
        tracker.update(detection_at(centre, confident=int(rng.integers(0, 17))) if rng.random() < 0.8 else None)


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match=r"crop_tracker.min_joints must be an integer in \[2, 16\], got 1"):
        CropTrackerConfig(min_joints=1)
    with pytest.raises(ValueError, match=r"crop_tracker.beta must be in \[0, 1\], got 1.5"):
        CropTrackerConfig(beta=1.5)


def test_a_predicted_box_is_asked_only_when_the_track_and_the_localiser_have_none():
    localiser = ScriptedLocaliser()
    tracker = CropTracker(localiser)
    predicted = np.array([100.0, 120.0, 260.0, 300.0])
    box = tracker.box_for(FRAME, predicted)  # no track, the localiser finds nothing: the prediction
    assert tracker.source is BoxSource.PREDICTION and localiser.calls == 1
    np.testing.assert_allclose(box, predicted)
    # a prediction mostly outside the image is no box
    assert tracker.box_for(FRAME, np.array([-900.0, -900.0, -100.0, 100.0])) is None
    assert tracker.source is BoxSource.NONE
    # the localiser's box comes first ...
    localiser.box = np.array([300.0, 100.0, 380.0, 250.0])
    np.testing.assert_allclose(tracker.box_for(FRAME, predicted), localiser.box)
    assert tracker.source is BoxSource.LOCALISER
    # ... and a track's before both (the localiser is not even asked)
    centre = np.array([340.0, 175.0])
    tracker.update(detection_at(centre, box=localiser.box))
    calls = localiser.calls
    box = tracker.box_for(FRAME, predicted)
    assert tracker.source is BoxSource.TRACK and localiser.calls == calls and joints_inside(box, centre)
