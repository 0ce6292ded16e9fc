"""Promises of the replayed detector errors: a recorded error comes back on another frame turned with the
diver's roll and scaled by his size, a track replays its recorded frames in order while the view stays in
the cell, missed joints stay missed, joints the records lack take the fitted model's draw, the bank file
round-trips and refuses a bad one naming it, and `synthetic` runs on it deterministically per seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_detector_noise_fit import TEMPLATE  # a frontal 2D pose as fractions of body height

from diverfollow.perception.detector_error_bank import (
    MIN_CELL_ROWS,
    DetectorErrorBank,
    ReplayedDetectorNoise,
    view_cells,
)
from diverfollow.perception.detector_noise import DetectorNoiseModel
from diverfollow.perception.detector_noise_fit import DetectorErrorFrames
from diverfollow.skeleton import HIP, NUM_JOINTS

IMAGE = (640, 480)


def _pose(height_px: float, roll_deg: float, centre: tuple[float, float] = (320.0, 240.0)) -> np.ndarray:
    """(16, 2) the template ``height_px`` tall, turned ``roll_deg`` clockwise on screen about its Hip."""
    a = np.radians(roll_deg)
    turn = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    body = (TEMPLATE - TEMPLATE[HIP]) * height_px
    return body @ turn.T + np.asarray(centre)


def _records(errors_body: np.ndarray, height_px: float = 300.0, roll_deg: float = 0.0) -> DetectorErrorFrames:
    """One track of ``len(errors_body)`` frames of an upright (or rolled) diver whose detections are the truth plus
    ``errors_body`` (T, 16, 2) in units of his apparent size, in his own image axes."""
    frames = len(errors_body)
    true = np.broadcast_to(_pose(height_px, roll_deg), (frames, NUM_JOINTS, 2)).copy()
    size = DetectorNoiseModel.apparent_size_px(true)[:, None, None]
    a = np.radians(roll_deg)
    turn = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    detected = true + (errors_body @ turn.T) * size
    return DetectorErrorFrames(
        true_px=true, in_image=np.ones((frames, NUM_JOINTS), bool), occluded=np.zeros((frames, NUM_JOINTS), bool),
        detected_px=detected, confidence=np.ones((frames, NUM_JOINTS)), detector_ran=np.ones(frames, bool),
        range_m=np.full(frames, 5.0), water=np.full(frames, "nominal"), track=np.zeros(frames, np.int64),
        image_size=IMAGE,
    )  # fmt: skip


def _errors(frames: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 0.1, (frames, NUM_JOINTS, 2))


def test_a_recorded_error_comes_back_turned_with_the_roll_and_scaled_by_the_size() -> None:
    errors = _errors(MIN_CELL_ROWS)
    bank = DetectorErrorBank.from_records(_records(errors, height_px=300.0, roll_deg=40.0))
    np.testing.assert_allclose(bank.errors, errors, atol=1e-5)  # stored in the diver's own axes
    noise = ReplayedDetectorNoise(DetectorNoiseModel.noiseless(), bank)
    stream = noise.stream(np.random.default_rng(3))
    # Another frame in the same cell (same size bin, roll bin 30-60°), twice as far turned and a little smaller.
    truth = _pose(280.0, 55.0)
    out = stream(truth, IMAGE, range_m=5.0)
    row = stream._row
    assert row is not None
    size = DetectorNoiseModel.apparent_size_px(truth[None])[0]
    a = np.radians(55.0)
    turn = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(out, truth + (errors[row] @ turn.T) * size, atol=1e-4)


def test_a_track_replays_its_recorded_frames_in_order_while_range_and_side_hold() -> None:
    errors = _errors(3 * MIN_CELL_ROWS)
    rolled = _records(_errors(MIN_CELL_ROWS, seed=1), roll_deg=50.0)  # a second track, in another roll bin
    rolled = dataclasses.replace(rolled, track=np.ones(MIN_CELL_ROWS, np.int64))
    bank = DetectorErrorBank.from_records(DetectorErrorFrames.concatenate([_records(errors), rolled]))
    stream = ReplayedDetectorNoise(DetectorNoiseModel.noiseless(), bank).stream(np.random.default_rng(1))
    rows = []
    for i in range(10):  # the roll changes the finest cell every other frame, not the range bin or the side
        stream(_pose(300.0, 50.0 * (i % 2)), IMAGE, range_m=5.0)
        rows.append(stream._row)
    first = rows[0]
    assert first is not None
    end = len(errors) if first < len(errors) else len(bank)
    expected = [first + i if first + i < end else None for i in range(10)]
    run = next((i for i, r in enumerate(expected) if r is None), 10)
    assert run >= 5 and rows[:run] == expected[:run]  # consecutive recorded frames until the track ends
    # The same view at 10 m is in another range bin, whose cell has no rows: it draws from the whole bank.
    truth = _pose(300.0, 0.0)
    far = view_cells(truth[None], np.ones((1, 16), bool), np.zeros((1, 16), bool), [10.0], IMAGE[0])[0]
    assert far[3] != bank.cells[0, 3] and bank.rows_for(far)[0] == 4
    assert np.all(np.isfinite(stream(truth, IMAGE, range_m=10.0)))
    with pytest.raises(ValueError, match="needs the image size and the diver's range"):
        stream(truth, IMAGE)
    stream.reset()
    assert stream._row is None


def test_missed_joints_stay_missed_and_unrecorded_ones_take_the_models_draw() -> None:
    errors = _errors(MIN_CELL_ROWS)
    errors[:, 3] = np.nan  # the right ankle always missed
    records = _records(errors)
    records.in_image[:, 12] = False  # the left wrist never in the image: no error recorded for it
    records.detected_px[:, 12] = np.nan
    bank = DetectorErrorBank.from_records(records)
    assert not bank.recorded[:, 12].any() and bank.recorded[:, 3].all()
    model = DetectorNoiseModel(sigma0_px=2.0, sigma_limb_fraction=0.0, swap_probability=0.0,
                               outlier_probability=0.0, dropout_probability=0.0)  # fmt: skip
    stream = ReplayedDetectorNoise(model, bank).stream(np.random.default_rng(2))
    truth = _pose(300.0, 0.0)
    truth[9] = [700.0, 100.0]  # the head outside the image: missing, as from the model
    out = stream(truth, IMAGE, range_m=5.0)
    assert np.all(np.isnan(out[3])) and np.all(np.isnan(out[9]))
    assert np.all(np.isfinite(out[12])) and 0.0 < np.linalg.norm(out[12] - truth[12]) < 20.0  # the model's jitter
    row = stream._row
    assert row is not None
    size = DetectorNoiseModel.apparent_size_px(truth[None])[0]
    np.testing.assert_allclose(out[0], truth[0] + errors[row, 0] * size, atol=1e-4)


def test_view_cells_split_by_range_side_foreshortening_roll_and_occlusion() -> None:
    q = [DetectorNoiseModel.apparent_size_px(_pose(h, 0.0)[None])[0] * 5.0 / IMAGE[0] for h in (130.0, 45.0)]
    assert q[0] > 0.18 > 0.12 > q[1]  # a diver 130 px tall at 5 m seen side-on; 45 px: limbs towards the camera
    poses = np.stack([_pose(130.0, 0.0), _pose(130.0, 0.0), _pose(45.0, 0.0), _pose(130.0, 45.0),
                      _pose(130.0, 45.0)])  # fmt: skip
    ranges = [3.0, 5.0, 5.0, 5.0, 5.0]
    occluded = np.zeros((5, 16), bool)
    occluded[4, :9] = True
    cells = view_cells(poses, np.ones((5, 16), bool), occluded, ranges, IMAGE[0])
    assert list(cells[:, 3]) == [0, 2, 2, 2, 2]  # range bins (the template seen from the front: side 0)
    behind = poses[3].copy()
    behind[:, 0] = 2 * behind[HIP, 0] - behind[:, 0]  # mirrored: his right on the image's right, turned -45°
    turned = view_cells(behind[None], np.ones((1, 16), bool), np.zeros((1, 16), bool), [5.0], IMAGE[0])[0]
    assert turned[3] == 3
    assert cells[1, 2] != cells[2, 2]  # half the image size at the same range: foreshortened
    assert cells[1, 2] == cells[3, 2] and cells[1, 1] != cells[3, 1]  # the roll splits the next level
    assert cells[3, 1] == cells[4, 1] and cells[3, 0] != cells[4, 0]  # and the occlusion the finest


def test_the_bank_file_round_trips_and_a_bad_one_is_refused_naming_it(tmp_path) -> None:
    bank = DetectorErrorBank.from_records(_records(_errors(MIN_CELL_ROWS)), source="unit test")
    path = tmp_path / "bank.npz"
    bank.save(path)
    loaded = DetectorErrorBank.load(path)
    np.testing.assert_array_equal(loaded.errors, bank.errors)
    np.testing.assert_array_equal(loaded.cells, bank.cells)
    assert loaded.source == "unit test"
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="bad.npz"):
        DetectorErrorBank.load(bad)
    with pytest.raises(FileNotFoundError, match="calibrate_detector --bank"):
        DetectorErrorBank.load(tmp_path / "none.npz")
    records = _records(_errors(5))
    records.detector_ran[:] = False
    records.detected_px[:] = np.nan
    with pytest.raises(ValueError, match="at least one row"):
        DetectorErrorBank.from_records(records)


def test_synthetic_runs_on_the_shipped_bank_deterministically_per_seed() -> None:
    import gymnasium as gym

    import diverfollow  # noqa: F401

    def run(seed: int) -> list[float]:
        env = gym.make("diverfollow/Follow-v0", perception="synthetic", scenario="medium",
                       overrides={"perception.detector_noise": "replay"})  # fmt: skip
        obs, _ = env.reset(seed=seed)
        values = []
        for _ in range(30):
            obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
            values.append(float(np.sum(obs)))
        env.close()
        return values

    first = run(4)
    assert first == run(4)
    assert first != run(5)


def _arms_up(height_px: float) -> np.ndarray:
    """The template with both arms raised above the shoulders (elbows and wrists mirrored about them)."""
    pose = _pose(height_px, 0.0)
    for shoulder, elbow, wrist in ((10, 11, 12), (13, 14, 15)):
        for joint in (elbow, wrist):
            pose[joint, 1] = 2 * pose[shoulder, 1] - pose[joint, 1]
    return pose


def test_a_frame_draws_from_the_rows_nearest_its_posture() -> None:
    down = _records(np.full((MIN_CELL_ROWS, NUM_JOINTS, 2), [0.1, 0.0]))
    up = _records(np.zeros((MIN_CELL_ROWS, NUM_JOINTS, 2)))
    up = dataclasses.replace(up, track=np.ones(MIN_CELL_ROWS, np.int64),
                             true_px=np.broadcast_to(_arms_up(300.0), up.true_px.shape).copy())  # fmt: skip
    up.detected_px[:] = up.true_px - [0.1 * DetectorNoiseModel.apparent_size_px(up.true_px[:1])[0], 0.0]
    bank = DetectorErrorBank.from_records(DetectorErrorFrames.concatenate([down, up]))
    assert len(set(bank.cells[:, 0])) == 1  # one cell: only the posture tells the two apart
    stream = ReplayedDetectorNoise(DetectorNoiseModel.noiseless(), bank).stream(np.random.default_rng(0))
    for pose, shift in ((_arms_up(280.0), -0.1), (_pose(280.0, 0.0), 0.1), (_arms_up(280.0), -0.1)):
        out = stream(pose, IMAGE, range_m=5.0)
        size = DetectorNoiseModel.apparent_size_px(pose[None])[0]
        np.testing.assert_allclose(out - pose, np.broadcast_to([shift * size, 0.0], pose.shape), atol=1e-3)


def test_a_detection_on_another_joint_lands_on_that_joint_again() -> None:
    records = _records(_errors(MIN_CELL_ROWS) * 0.05)
    knees = records.true_px[:, [2, 5]]  # the right and the left knee
    records.detected_px[:, 5] = knees[:, 0] + [1.0, 0.0]  # the left knee found on the right one, 1 px off
    bank = DetectorErrorBank.from_records(records)
    assert np.all(bank.anchors[:, 5] == 2) and np.all(bank.anchors[:, 0] == 0)
    truth = _pose(280.0, 0.0)
    truth[2] += [-20.0, 0.0]  # the right knee further out than in any recorded frame
    out = ReplayedDetectorNoise(DetectorNoiseModel.noiseless(), bank).stream(np.random.default_rng(0))(
        truth, IMAGE, range_m=5.0)
    size_ratio = DetectorNoiseModel.apparent_size_px(truth[None])[0] / DetectorNoiseModel.apparent_size_px(
        records.true_px[:1])[0]
    # On the right knee's new place (it moved 20 px); the 1 px offset scaled, and turned with the knee's bone.
    assert np.linalg.norm(out[5] - truth[2]) == pytest.approx(size_ratio, abs=0.01)


def test_a_sequence_is_noised_as_one_replayed_track_frame_by_frame() -> None:
    bank = DetectorErrorBank.from_records(_records(_errors(3 * MIN_CELL_ROWS)))
    noise = ReplayedDetectorNoise(DetectorNoiseModel.noiseless(), bank)
    truth = np.stack([_pose(300.0 - 2.0 * t, 5.0 * t) for t in range(8)])
    ranges = np.full(8, 5.0)
    out = noise.apply(truth, np.random.default_rng(4), IMAGE, range_m=ranges)
    stream = noise.stream(np.random.default_rng(4))
    none = np.zeros(NUM_JOINTS, bool)  # no occlusion mask: no joint occluded
    np.testing.assert_array_equal(out, np.stack([stream(truth[t], IMAGE, none, range_m=5.0) for t in range(8)]))
    with pytest.raises(ValueError, match="needs image_size and range_m"):
        noise.apply(truth, np.random.default_rng(4), IMAGE)
    with pytest.raises(ValueError, match=r"range_m must have one range per frame, shape \(8,\)"):
        noise.apply(truth, np.random.default_rng(4), IMAGE, range_m=ranges[:3])
    with pytest.raises(ValueError, match=r"occluded must have shape \(8, 16\)"):
        noise.apply(truth, np.random.default_rng(4), IMAGE, occluded=np.zeros(16, bool), range_m=ranges)
