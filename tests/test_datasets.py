"""Promises of the lifter's training data: seeded determinism, physically plausible motion at
the camera rate, cameras that see the diver, correct window cutting, and a Human3.6M loader
with the right joint mapping. The detector-noise model has its own tests (test_detector_noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.signal import lfilter

from diverfollow.camera import CameraIntrinsics, project_to_pixels
from diverfollow.perception.detector_noise import DetectorNoiseModel
from diverfollow.perception.h36m import (
    H36M_17_JOINT_NAMES,
    H36M_17_TO_16,
    H36M_32_TO_17,
    H36MCamera,
    h36m_camera_sequences,
    load_h36m_2d,
    load_h36m_3d,
)
from diverfollow.perception.lifter_windows import LifterWindows, fill_missing_keypoints
from diverfollow.perception.motion_data import generate_diver_sequences, generate_terrestrial_sequences
from diverfollow.perception.sequences import CameraSequence, DiverSequence
from diverfollow.perception.virtual_camera import VirtualCamera, make_camera_sequences
from diverfollow.skeleton import HEAD, HIP, JOINT_NAMES, LANKLE, limb_lengths
from diverfollow.world.motion import STATION_BEHAVIOURS

K = CameraIntrinsics(640, 480, 64.0)


@pytest.fixture(scope="module")
def divers() -> list[DiverSequence]:
    return generate_diver_sequences(4, 50, np.random.default_rng(0))


@pytest.fixture(scope="module")
def land() -> list[DiverSequence]:
    return generate_terrestrial_sequences(6, 50, np.random.default_rng(1))


# --------------------------------------------------------------------------- generation
def test_generation_is_seeded_and_deterministic(divers: list[DiverSequence]) -> None:
    again = generate_diver_sequences(4, 50, np.random.default_rng(0))
    assert all(np.array_equal(a.joints_world, b.joints_world) for a, b in zip(divers, again, strict=True))
    other = generate_diver_sequences(4, 50, np.random.default_rng(1))
    assert not np.array_equal(divers[0].joints_world, other[0].joints_world)
    views = [make_camera_sequences(divers[:2], np.random.default_rng(3)) for _ in range(2)]
    assert all(np.array_equal(a.keypoints_2d, b.keypoints_2d, equal_nan=True) for a, b in zip(*views, strict=True))
    l1 = generate_terrestrial_sequences(3, 20, np.random.default_rng(4))
    l2 = generate_terrestrial_sequences(3, 20, np.random.default_rng(4))
    assert all(np.array_equal(a.joints_world, b.joints_world) for a, b in zip(l1, l2, strict=True))


@pytest.mark.parametrize("which", ["divers", "land"])
def test_sequences_are_physically_plausible_at_the_camera_rate(which: str, request: pytest.FixtureRequest) -> None:
    sequences: list[DiverSequence] = request.getfixturevalue(which)
    heights = set()
    for seq in sequences:
        assert seq.joints_world.shape == (50, 16, 3) and seq.rate_hz == 10.0 and len(seq.behaviours) == 50
        lengths = limb_lengths(seq.joints_world)
        assert np.abs(lengths - lengths[0]).max() < 1e-6  # rigid limbs over time
        np.testing.assert_allclose(lengths[0], seq.limb_lengths_m, atol=1e-6)  # the scale prior
        speed = np.linalg.norm(np.diff(seq.joints_world[:, HIP], axis=0), axis=-1) * seq.rate_hz
        assert speed.max() < 2.0  # m/s: a frame step is 1/10 s of motion, not a physics step
        assert 1.55 <= seq.height_m <= 1.95
        heights.add(seq.height_m)
    assert len(heights) == len(sequences)


def test_terrestrial_motion_is_upright(land: list[DiverSequence]) -> None:
    actions = {seq.action.rstrip("0123456789") for seq in land}
    assert actions <= {"land-walk", "land-stand", "land-gesture"} and len(actions) >= 2
    for seq in land:
        J = seq.joints_world
        assert (J[:, HEAD, 2] > J[:, HIP, 2] + 0.3).all() and (J[:, HIP, 2] > J[:, LANKLE, 2] + 0.5).all()
        assert J[..., 2].min() > 0.0  # above the ground
        if seq.action.startswith("land-walk"):
            speed = np.linalg.norm(J[-1, HIP, :2] - J[0, HIP, :2]) / (seq.frames - 1) * seq.rate_hz
            assert 0.6 < speed < 1.8


def test_camera_rate_sets_the_frame_interval() -> None:
    rng = np.random.default_rng(5)
    fast = generate_terrestrial_sequences(1, 21, rng, camera_rate_hz=20.0, actions=("walk",))[0]
    rng = np.random.default_rng(5)
    slow = generate_terrestrial_sequences(1, 11, rng, camera_rate_hz=10.0, actions=("walk",))[0]
    # The same motion sampled twice as often (the path is integrated per frame, hence mm).
    np.testing.assert_allclose(fast.joints_world[::2], slow.joints_world, atol=5e-3)
    assert fast.rate_hz == 20.0 and slow.rate_hz == 10.0


def test_generation_validation_names_the_argument() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="n_sequences"):
        generate_diver_sequences(0, 10, rng)
    with pytest.raises(ValueError, match="frames"):
        generate_diver_sequences(1, 0, rng)
    with pytest.raises(ValueError, match="camera_rate_hz"):
        generate_terrestrial_sequences(1, 10, rng, camera_rate_hz=0.0)
    with pytest.raises(ValueError, match="height_range_m"):
        generate_diver_sequences(1, 10, rng, height_range_m=(1.2, 1.8))
    with pytest.raises(ValueError, match="behaviours"):
        generate_diver_sequences(1, 10, rng, behaviours=("moonwalk",))
    with pytest.raises(ValueError, match="actions"):
        generate_terrestrial_sequences(1, 10, rng, actions=("run",))


# --------------------------------------------------------------------------- cameras
def test_virtual_cameras_put_the_diver_in_view(divers: list[DiverSequence], land: list[DiverSequence]) -> None:
    camera = VirtualCamera()
    views = make_camera_sequences(divers + land, np.random.default_rng(9), views_per_action=4, camera=camera)
    assert len(views) == 4 * len(divers + land)
    m = camera.image_margin
    ranges = []
    for seq in views:
        assert (seq.joints_3d[..., 2] > 0.3).all()  # every joint in front of the camera
        root_px = seq.keypoints_2d_true[:, HIP]
        u, v = root_px[0]
        assert m * K.width - 1 <= u <= (1 - m) * K.width and m * K.height - 1 <= v <= (1 - m) * K.height
        inside = (root_px[:, 0] > 0) & (root_px[:, 0] < K.width) & (root_px[:, 1] > 0) & (root_px[:, 1] < K.height)
        assert inside.mean() >= 0.95
        ranges.append(np.linalg.norm(seq.joints_3d[:, HIP], axis=-1))
        np.testing.assert_allclose(seq.joints_3d_root_relative[:, HIP], 0.0)
        lengths = limb_lengths(seq.joints_3d)  # a rigid camera transform keeps the limbs
        assert np.abs(lengths - lengths[0]).max() < 1e-9
    r = np.concatenate(ranges)
    assert r.min() > 1.5 and r.max() < 13.0 and r.max() - r.min() > 5.0
    assert {s.view for s in views} == {0, 1, 2, 3}


def test_follow_views_are_taken_from_behind_the_divers_travel() -> None:
    """A diver swimming a straight line, seen by follow views: once the rig has caught his heading the camera sits
    behind him, its line of sight to him along his travel, and he stays in view; the fixed-azimuth views see him
    from any side, and asking for follow views leaves their draws as they were."""
    t = np.arange(120) / 10.0
    joints = np.zeros((120, 16, 3))
    joints[:] = np.linspace(-0.4, 0.4, 16)[None, :, None] * np.array([0.0, 0.3, 1.0])  # a body 0.8 m tall
    joints += np.stack([0.8 * t, 0.3 * t, np.zeros_like(t)], axis=1)[:, None, :]  # 0.85 m/s, heading 20.6°
    diver = DiverSequence(joints, 10.0, "line", "test", 1.8, limb_lengths(joints[0]), ("swim",) * 120)
    follow = VirtualCamera(follow_share=1.0)
    rng = np.random.default_rng(3)
    heading = np.array([0.8, 0.3]) / np.hypot(0.8, 0.3)
    for _ in range(5):
        R, position = follow.view(diver, rng)
        sight = (joints[:, HIP] - position)[60:, :2]
        assert np.all(sight @ heading / np.linalg.norm(sight, axis=1) > 0.99)
        view = follow.observe(diver, rng, DetectorNoiseModel())
        u, v = view.keypoints_2d_true[:, HIP].T
        assert np.all((u > 0) & (u < K.width) & (v > 0) & (v < K.height)) and np.all(view.joints_3d[..., 2] > 1.0)
    fixed = [VirtualCamera().view(diver, np.random.default_rng(s)) for s in range(8)]
    assert len({round(float(R[0, 0, 2]), 3) for R, _ in fixed}) == 8  # eight optical axes
    a, b = VirtualCamera().view(diver, np.random.default_rng(11)), VirtualCamera(follow_share=0.0).view(
        diver, np.random.default_rng(11))  # fmt: skip
    np.testing.assert_array_equal(a[1], b[1])
    with pytest.raises(ValueError, match="follow_share"):
        VirtualCamera(follow_share=1.5)


def test_station_views_face_the_divers_heading_as_station_keeping_holds_him() -> None:
    """A diver turning on the spot, seen by station views: the camera sits in front of his heading (the
    motion's, lagged as the rig is) at 2–5 m and looks at him; with a share of follow views, both kinds are
    drawn and a view is one or the other."""
    turns = np.linspace(0.0, 1.5, 200)  # 86° over 20 s
    joints = np.zeros((200, 16, 3))
    joints[:] = np.linspace(-0.4, 0.4, 16)[None, :, None] * np.array([0.0, 0.0, 1.0])  # upright, in place
    diver = DiverSequence(joints, 10.0, "spin", "test", 1.8, limb_lengths(joints[0]), ("turn_in_place",) * 200, turns)
    station = VirtualCamera(station_share=1.0)
    rng = np.random.default_rng(4)
    for _ in range(5):
        R, position = station.view(diver, rng)
        offset = position - joints[:, HIP]
        distance = np.linalg.norm(offset, axis=1)
        assert np.all((distance >= 2.0 - 1e-9) & (distance <= 5.0 + 1e-9)) and np.ptp(distance) < 1e-9
        lag = 1.0 - math.exp(-1.0 / (10.0 * station.follow_time_constant_s))
        expected = turns[0] + lfilter([lag], [1.0, lag - 1.0], turns - turns[0])
        bearing = np.arctan2(offset[:, 1], offset[:, 0])
        np.testing.assert_allclose(bearing, expected, atol=2e-3)  # in front of the lagged heading
        elevation = np.degrees(np.arcsin(offset[:, 2] / distance))
        assert np.all(np.abs(elevation) <= 15.0 + 1e-9)
        ray = -offset / distance[:, None]  # the diver lies ahead of the camera
        assert np.all(np.einsum("ti,ti->t", R[:, :, 2], ray) > 0.8)
    both = VirtualCamera(follow_share=0.5, station_share=0.5)
    travel = np.stack([0.3 * np.arange(200) / 10.0, np.zeros(200), np.zeros(200)], 1)[:, None]
    swimmer = DiverSequence(joints + travel, 10.0, "swim", "test", 1.8, limb_lengths(joints[0]), ("swim",) * 200,
                            np.zeros(200))  # fmt: skip
    sides = {int(np.sign(both.view(swimmer, np.random.default_rng(s))[1][-1, 0] - swimmer.joints_world[-1, HIP, 0]))
             for s in range(12)}  # fmt: skip
    assert sides == {-1, 1}  # behind him (follow) and in front of him (station)
    with pytest.raises(ValueError, match="station_share"):
        VirtualCamera(follow_share=0.7, station_share=0.5)


def test_station_motions_draw_station_keepings_behaviours_with_their_heading() -> None:
    """The lifter's station motions are StationKeep-v0's diver (its behaviours, its heading per frame, names of
    their own), and an unknown behaviour is refused by name."""
    motions = generate_diver_sequences(4, 120, np.random.default_rng(2), behaviours=STATION_BEHAVIOURS,
                                       action_prefix="station")  # fmt: skip
    assert [m.action for m in motions] == [f"station{i:05d}" for i in range(4)]
    assert set().union(*(m.behaviours for m in motions)) <= set(STATION_BEHAVIOURS)
    for m in motions:
        assert m.heading_rad is not None and m.heading_rad.shape == (120,) and np.all(np.isfinite(m.heading_rad))
    with pytest.raises(ValueError, match="moonwalk"):
        generate_diver_sequences(1, 10, np.random.default_rng(0), behaviours=("moonwalk",))
    with pytest.raises(ValueError, match="action_prefix"):
        generate_diver_sequences(1, 10, np.random.default_rng(0), action_prefix="a b")


# --------------------------------------------------------------------------- windows
def _indexed_sequence(frames: int) -> CameraSequence:
    """A sequence whose 2D u encodes the frame index: u = cx + fx·t/100."""
    t = np.arange(frames, dtype=np.float64)
    P = np.zeros((frames, 16, 3))
    P[..., 0] = np.arange(16) * 0.05
    P[..., 1] = 0.1
    P[..., 2] = 4.0 + t[:, None] * 0.01
    kp = np.zeros((frames, 16, 2))
    kp[..., 0] = K.cx + K.fx * t[:, None] / 100.0
    kp[..., 1] = K.cy
    return CameraSequence(P, kp, K, 10.0, "a", 0)


def test_windows_cut_and_pad_causally() -> None:
    seq = _indexed_sequence(30)
    data = LifterWindows([seq], receptive_field=9)
    assert len(data) == 30
    x, y3, y2 = data[0]
    assert x.shape == (9, 16, 2) and y3.shape == (16, 3) and y2.shape == (16, 2) and x.dtype == torch.float32
    frame_of = (x[:, 0, 0] * 100.0).round().long().tolist()
    assert frame_of == [0] * 9  # edge padding with the first frame
    assert (data[5][0][:, 0, 0] * 100).round().long().tolist() == [0, 0, 0, 0, 1, 2, 3, 4, 5]
    assert (data[20][0][:, 0, 0] * 100).round().long().tolist() == list(range(12, 21))  # ends at t: causal
    _, y3, y2 = data[20]
    np.testing.assert_allclose(y3.numpy(), seq.joints_3d_root_relative[20], atol=1e-6)
    assert torch.all(y3[HIP] == 0)
    np.testing.assert_allclose(y2.numpy(), seq.joints_3d[20, :, :2] / seq.joints_3d[20, :, 2:], rtol=1e-6)
    centred = LifterWindows([seq], receptive_field=9, causal=False, frame_stride=3)
    assert len(centred) == 10
    assert (centred[9][0][:, 0, 0] * 100).round().long().tolist() == [23, 24, 25, 26, 27, 28, 29, 29, 29]
    two = LifterWindows([seq, _indexed_sequence(5)], receptive_field=243)
    assert len(two) == 35 and two[34][0].shape == (243, 16, 2)


def test_missing_joints_are_held_then_filled() -> None:
    kp = np.arange(5 * 16 * 2, dtype=float).reshape(5, 16, 2)
    kp[1:3, 4] = np.nan  # held from frame 0
    kp[0:2, 6] = np.nan  # before the first detection: the first detection
    kp[:, 9] = np.nan  # never seen: the frame's mean
    kp[3] = np.nan  # a frame with no detection: all joints held
    filled = fill_missing_keypoints(kp)
    assert np.isfinite(filled).all()
    np.testing.assert_array_equal(filled[1:3, 4], kp[[0, 0], 4])
    np.testing.assert_array_equal(filled[0:2, 6], kp[[2, 2], 6])
    np.testing.assert_array_equal(filled[3], filled[2])
    np.testing.assert_allclose(filled[0, 9], np.delete(filled[0], 9, axis=0).mean(axis=0))
    assert np.all(fill_missing_keypoints(np.full((3, 16, 2), np.nan)) == 0.0)


def test_window_and_sequence_validation() -> None:
    seq = _indexed_sequence(10)
    with pytest.raises(ValueError, match="receptive_field"):
        LifterWindows([seq], receptive_field=8)
    with pytest.raises(ValueError, match="frame_stride"):
        LifterWindows([seq], frame_stride=0)
    with pytest.raises(ValueError, match="sequences"):
        LifterWindows([])
    with pytest.raises(ValueError, match="keypoints_2d"):
        CameraSequence(seq.joints_3d, seq.keypoints_2d[:9], K, 10.0, "a", 0)
    with pytest.raises(ValueError, match="joints_3d"):
        CameraSequence(seq.joints_3d[:, :15], seq.keypoints_2d, K, 10.0, "a", 0)
    with pytest.raises(ValueError, match="behind the camera"):
        LifterWindows([CameraSequence(-seq.joints_3d, seq.keypoints_2d, K, 10.0, "a", 0)])


# --------------------------------------------------------------------------- Human3.6M
def _write_h36m(tmp_path: object) -> tuple[str, str, np.ndarray]:
    rng = np.random.default_rng(0)
    mocap = rng.normal(size=(12, 32, 3))
    mocap[..., 0] = np.arange(32)  # x encodes the mocap joint index
    positions_3d = {"S1": {"Walking": mocap, "Eating 2": mocap[:7] + 1.0}, "S5": {"Walking": mocap[:5]}}
    path_3d = f"{tmp_path}/data_3d_h36m.npz"
    np.savez_compressed(path_3d, positions_3d=positions_3d)
    views = [np.stack([np.arange(17.0) + 100 * c, np.full(17, float(c))], -1)[None].repeat(12, 0) for c in range(4)]
    positions_2d = {
        "S1": {"Walking": views, "Eating 2": [v[:7] for v in views]},
        "S5": {"Walking": [v[:5] for v in views]},
    }
    metadata = {
        "layout_name": "h36m",
        "num_joints": 17,
        "keypoints_symmetry": [[4, 5, 6, 11, 12, 13], [1, 2, 3, 14, 15, 16]],
    }
    path_2d = f"{tmp_path}/data_2d_h36m_gt.npz"
    np.savez_compressed(path_2d, positions_2d=positions_2d, metadata=metadata)
    return path_3d, path_2d, mocap


def test_h36m_loader_maps_17_to_16_joints(tmp_path: object) -> None:
    path_3d, path_2d, mocap = _write_h36m(tmp_path)
    poses = load_h36m_3d(path_3d)
    assert set(poses) == {"S1", "S5"} and set(poses["S1"]) == {"Walking", "Eating 2"}
    walking = poses["S1"]["Walking"]
    assert walking.shape == (12, 16, 3)
    mocap_index = walking[0, :, 0].astype(int).tolist()
    # Human3.6M's 32 mocap indices of our 16 joints (VideoPose3D's selection minus Neck/Nose = 14).
    assert mocap_index == [0, 1, 2, 3, 6, 7, 8, 12, 13, 15, 17, 18, 19, 25, 26, 27]
    np.testing.assert_array_equal(walking, mocap[:, mocap_index])
    names = [H36M_17_JOINT_NAMES[i] for i in H36M_17_TO_16]
    assert [n.replace("Foot", "Ankle") for n in names] == list(JOINT_NAMES)
    assert "Neck/Nose" not in names and H36M_32_TO_17[9] == 14

    kp, meta = load_h36m_2d(path_2d)
    assert meta["num_joints"] == 17 and len(kp["S1"]["Walking"]) == 4
    cam2 = kp["S1"]["Walking"][2]
    assert cam2.shape == (12, 16, 2)
    assert (cam2[0, :, 0] - 200).astype(int).tolist() == list(H36M_17_TO_16)  # 17-index 9 dropped
    assert cam2[0, JOINT_NAMES.index("Head"), 0] - 200 == H36M_17_JOINT_NAMES.index("Head")


class _RunsCode:
    """Pickles to a call of ``os.system``: what a crafted VideoPose3D file could hold."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        import os

        return os.system, (f"touch {self.marker}",)


def test_h36m_loader_refuses_a_crafted_pickle_and_runs_nothing(tmp_path: object) -> None:
    from pathlib import Path

    marker = Path(f"{tmp_path}/ran")
    path = f"{tmp_path}/data_3d_h36m.npz"
    np.savez(path, positions_3d=np.array({"S1": {"Walking": _RunsCode(str(marker))}}, dtype=object))
    with pytest.raises(ValueError, match=r"path_npz: .*refused: .*system"):
        load_h36m_3d(path)
    assert not marker.exists()
    garbage = Path(f"{tmp_path}/garbage.npz")
    garbage.write_bytes(b"not a zip archive")
    with pytest.raises(ValueError, match="not a readable .npz file"):
        load_h36m_3d(garbage)


def test_h36m_camera_sequences(tmp_path: object) -> None:
    path_3d, path_2d, _ = _write_h36m(tmp_path)
    poses, (kp, _) = load_h36m_3d(path_3d), load_h36m_2d(path_2d)
    # A camera 5 m back along world −y, looking along +y (OpenCV axes: x right, y down = world −z).
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    from_table = H36MCamera.from_videopose3d([1, 0, 0, 0], [100.0, 0, 2000.0], [512, 515], [1150, 1148], 1000, 1002)
    np.testing.assert_allclose(from_table.position_world_m, [0.1, 0.0, 2.0])  # mm → m
    assert (from_table.cx, from_table.fy, from_table.height) == (512.0, 1148.0, 1002)
    cam = H36MCamera(R, np.array([0.0, -40.0, 0.0]), 1150.0, 1148.0, 512.0, 515.0, 1000, 1002)
    np.testing.assert_allclose(cam.world_to_camera([0.0, 0.0, 1.0]), [0.0, -1.0, 40.0])
    # fx != fy: u = fx·X/Z + cx, v = fy·Y/Z + cy; behind the camera plane there is no pixel.
    pixels = project_to_pixels([[0.4, -1.0, 40.0], [0.0, 0.0, -1.0]], cam)
    np.testing.assert_allclose(pixels[0], [512.0 + 1150.0 * 0.01, 515.0 - 1148.0 / 40.0], rtol=0, atol=1e-12)
    assert np.isnan(pixels[1]).all()
    seqs = h36m_camera_sequences(poses, kp, {"S1": [cam] * 4, "S5": [cam] * 4}, rate_hz=50.0)
    assert len(seqs) == 3 * 4 and {s.view for s in seqs} == {0, 1, 2, 3}
    assert seqs[0].action == "S1/Walking" and seqs[0].subject == "S1"
    clean = h36m_camera_sequences(poses, None, {"S1": [cam] * 4, "S5": [cam] * 4}, rate_hz=50.0)
    np.testing.assert_allclose(clean[0].keypoints_2d, project_to_pixels(clean[0].joints_3d, cam))
    with pytest.raises(ValueError, match="cameras"):
        h36m_camera_sequences(poses, kp, {"S1": [cam] * 4}, rate_hz=50.0)


def test_h36m_loader_validation(tmp_path: object) -> None:
    with pytest.raises(ValueError, match="path_npz"):
        load_h36m_3d(f"{tmp_path}/missing.npz")
    bad = f"{tmp_path}/bad.npz"
    np.savez_compressed(bad, positions_2d={"S1": {"A": [np.zeros((3, 17, 2))]}})
    with pytest.raises(ValueError, match="path_npz.*positions_3d"):
        load_h36m_3d(bad)
    wrong = f"{tmp_path}/wrong.npz"
    np.savez_compressed(wrong, positions_3d={"S1": {"A": np.zeros((3, 20, 3))}})
    with pytest.raises(ValueError, match="path_npz"):
        load_h36m_3d(wrong)
    coco = f"{tmp_path}/coco.npz"
    np.savez_compressed(coco, positions_2d={"S1": {"A": [np.zeros((3, 17, 2))]}}, metadata={"num_joints": 18})
    with pytest.raises(ValueError, match="num_joints"):
        load_h36m_2d(coco)
