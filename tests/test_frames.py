"""Frame conventions by round trips: rotations, the MuJoCo↔OpenCV camera flip, the body frame."""

import math

import numpy as np
import pytest

from diverfollow import geometry as G
from diverfollow.camera import CameraIntrinsics, normalise_pixels
from diverfollow.skeleton import FLIP_PERMUTATION, JOINT_NAMES, LIMBS, body_frame, limb_lengths


def random_rotation(rng):
    q = rng.normal(size=4)
    return G.quat_to_mat(q / np.linalg.norm(q))


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        R = random_rotation(rng)
        assert np.allclose(G.quat_to_mat(G.mat_to_quat(R)), R, atol=1e-12)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_euler_round_trip_and_order():
    rng = np.random.default_rng(2)
    for _ in range(200):
        roll, yaw = rng.uniform(-math.pi, math.pi, 2)
        pitch = rng.uniform(-1.5, 1.5)
        R = G.mat_from_euler(roll, pitch, yaw)
        assert np.allclose(G.euler_from_mat(R), [roll, pitch, yaw], atol=1e-9)
    # yaw of +90° turns the x axis onto y (z up, right-handed)
    assert np.allclose(G.mat_from_euler(0, 0, math.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_mat_from_rotvec_is_scipys_bit_for_bit():
    # The noise mode's seeded rollouts stay as they were with SciPy's Rotation only if
    # the scalar exponential map is SciPy's arithmetic exactly, on both sides of its
    # small-angle Taylor branch (1e-3 rad) and up to and beyond a half turn.
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    for magnitude in (0.0, 1e-9, 1e-5, 5e-4, 1e-3, 1.0001e-3, 0.02, 0.3, 1.0, math.pi, 7.0):
        directions = rng.normal(size=(100, 3))
        for phi in magnitude * directions / np.linalg.norm(directions, axis=1, keepdims=True):
            R = G.mat_from_rotvec(phi)
            assert np.array_equal(R, Rotation.from_rotvec(phi).as_matrix()), (magnitude, phi)
    assert np.allclose(G.mat_from_rotvec([0.0, 0.0, 0.4]), G.rot_z(0.4), atol=1e-15)
    assert np.allclose(G.rotvec_from_mat(G.mat_from_rotvec([0.3, -0.2, 0.1])), [0.3, -0.2, 0.1], atol=1e-14)


def test_world_frame_round_trip():
    rng = np.random.default_rng(3)
    R, p = random_rotation(rng), rng.normal(size=3)
    points = rng.normal(size=(16, 3))
    local = G.world_to_frame(points, R, p)
    assert np.allclose(G.frame_to_world(local, R, p), points, atol=1e-12)
    assert np.allclose(local[0], R.T @ (points[0] - p))


def test_opencv_camera_conversion():
    # A MuJoCo camera looks along its −z with y up; OpenCV's looks along +z with y down.
    R_world_mjcam = G.rot_z(0.3) @ G.rot_x(0.7)
    R_cv = G.opencv_camera_rotation(R_world_mjcam)
    assert np.allclose(R_cv[:, 2], -R_world_mjcam[:, 2])  # optical axis
    assert np.allclose(R_cv[:, 1], -R_world_mjcam[:, 1])  # image down
    assert np.allclose(R_cv[:, 0], R_world_mjcam[:, 0])   # image right
    assert np.allclose(G.opencv_camera_rotation(R_cv), R_world_mjcam)  # its own inverse
    assert np.isclose(np.linalg.det(R_cv), 1.0)


def test_wrap_and_rotation_angle():
    assert G.wrap_angle(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)
    assert np.allclose(G.wrap_angle(np.array([0.0, 2 * math.pi, -3 * math.pi])), [0.0, 0.0, -math.pi])
    assert G.rotation_angle(G.rot_x(0.4), np.eye(3)) == pytest.approx(0.4)


def test_camera_intrinsics_and_projection_round_trip():
    cam = CameraIntrinsics(640, 480, 64.0)
    assert cam.fy == pytest.approx(240.0 / math.tan(math.radians(32.0)))
    assert cam.fovx_deg == pytest.approx(math.degrees(2 * math.atan(320 / cam.fx)))
    assert 79.0 < cam.fovx_deg < 81.0  # DESIGN: ~80° horizontally in water
    rng = np.random.default_rng(4)
    points = np.column_stack([rng.uniform(-2, 2, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(1, 12, 50)])
    proj = cam.project(points)
    rays = np.column_stack([normalise_pixels(proj.pixels, cam), np.ones(50)])
    assert np.allclose(rays * points[:, 2:3], points, atol=1e-9)
    behind = cam.project([[0.0, 0.0, -1.0]])
    assert not behind.in_front[0] and not behind.in_image[0]
    assert cam.project([[0.0, 0.0, 5.0]]).pixels[0] == pytest.approx([319.5, 239.5])


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"width": 640, "height": 480, "fovy_deg": 190.0}, "camera.fovy must be in (0, 180) degrees, got 190"),
    ({"width": 0, "height": 480, "fovy_deg": 60.0}, "camera.width"),
    ({"width": 640, "height": 2.5, "fovy_deg": 60.0}, "camera.height"),
])
def test_camera_rejects_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CameraIntrinsics(**kwargs)


def _standing_skeleton() -> np.ndarray:
    J = np.zeros((16, 3))
    names = dict(zip(JOINT_NAMES, range(16), strict=True))
    # a person standing, facing +x, z up, y to their left
    J[names["Hip"]] = [0, 0, 1.0]
    J[names["RHip"]] = [0, -0.1, 1.0]
    J[names["LHip"]] = [0, 0.1, 1.0]
    J[names["RKnee"]], J[names["LKnee"]] = [0, -0.1, 0.55], [0, 0.1, 0.55]
    J[names["RAnkle"]], J[names["LAnkle"]] = [0, -0.1, 0.1], [0, 0.1, 0.1]
    J[names["Spine"]] = [0, 0, 1.2]
    J[names["Thorax"]] = [0, 0, 1.45]
    J[names["Head"]] = [0, 0, 1.62]
    J[names["LShoulder"]], J[names["RShoulder"]] = [0, 0.2, 1.42], [0, -0.2, 1.42]
    J[names["LElbow"]], J[names["RElbow"]] = [0, 0.22, 1.12], [0, -0.22, 1.12]
    J[names["LWrist"]], J[names["RWrist"]] = [0, 0.23, 0.86], [0, -0.23, 0.86]
    return J


def test_body_frame_definition_and_invariance():
    J = _standing_skeleton()
    frame = body_frame(J)
    R = frame.rotation
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 0], [0, 0, 1])   # x: Hip → Thorax
    assert np.allclose(R[:, 1], [0, -1, 0])  # y: towards the right shoulder
    assert np.allclose(R[:, 2], [1, 0, 0])   # z = x × y: out of the chest
    assert np.allclose(frame.origin, J[7])
    # moving the skeleton moves its frame the same way
    rng = np.random.default_rng(5)
    Q, t = random_rotation(rng), rng.normal(size=3)
    moved = body_frame(J @ Q.T + t)
    assert np.allclose(moved.rotation, Q @ R, atol=1e-12)
    assert np.allclose(moved.origin, Q @ frame.origin + t, atol=1e-12)


def test_body_frame_rejects_degenerate_skeleton():
    with pytest.raises(ValueError, match="shape"):
        body_frame(np.zeros((17, 3)))
    with pytest.raises(ValueError, match="degenerate"):
        body_frame(np.zeros((16, 3)))


def test_skeleton_tables():
    assert len(JOINT_NAMES) == 16 and JOINT_NAMES[0] == "Hip"
    flipped = [JOINT_NAMES[i] for i in FLIP_PERMUTATION]
    assert flipped[1] == "LHip" and flipped[10] == "RShoulder" and flipped[7] == "Spine"
    assert sorted(FLIP_PERMUTATION) == list(range(16))
    lengths = limb_lengths(_standing_skeleton())
    assert lengths.shape == (len(LIMBS),) and np.all(lengths > 0.2)
