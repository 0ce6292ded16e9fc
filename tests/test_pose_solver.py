"""Scale correction, body frame and RANSAC PnP of the diver (paper steps 3–5)."""

import math

import cv2
import numpy as np
import pytest

from diverfollow import geometry as G
from diverfollow.camera import CameraIntrinsics
from diverfollow.perception.pose_solver import (
    BEHIND_CAMERA,
    DEPTH_OUT_OF_RANGE,
    FAILURE_REASONS,
    JUMP_FROM_PREVIOUS,
    REPROJECTION_TOO_HIGH,
    TOO_FEW_INLIERS,
    TOO_FEW_POINTS,
    PnPResult,
    PoseSolver,
    scale_correction,
    solve_diver_pose,
    to_body_frame,
)
from diverfollow.skeleton import LIMBS, SPINE, limb_lengths

CAMERA = CameraIntrinsics(640, 480, 64)
HEIGHT_M = 1.75


def diver_skeleton(height: float = HEIGHT_M) -> np.ndarray:
    """A 16-joint diver (x forward, y left, z up; m) from Drillis & Contini proportions.

    Knees bent and arms reaching forward, so the joints are far from coplanar.
    """
    h = height
    hip_half, shoulder_half, shoulder_z = (
        0.191 * h / 2,
        0.259 * h / 2,
        (0.818 - 0.530) * h,
    )
    J = np.zeros((16, 3))
    J[1], J[4] = [0.0, -hip_half, 0.0], [0.0, hip_half, 0.0]
    J[2], J[5] = [0.08, -hip_half, -0.232 * h], [0.05, hip_half, -0.240 * h]
    J[3], J[6] = [0.0, -hip_half, -0.47 * h], [-0.03, hip_half, -0.475 * h]
    J[7], J[8], J[9] = (
        [0.02, 0.0, 0.14 * h],
        [0.0, 0.0, shoulder_z],
        [0.04, 0.0, shoulder_z + 0.12],
    )
    J[10], J[13] = [0.0, shoulder_half, shoulder_z], [0.0, -shoulder_half, shoulder_z]
    J[11], J[12] = (
        [0.12, shoulder_half + 0.05, shoulder_z - 0.15],
        [0.35, shoulder_half + 0.02, shoulder_z - 0.2],
    )
    J[14], J[15] = (
        [0.05, -shoulder_half - 0.05, shoulder_z - 0.17],
        [0.2, -shoulder_half - 0.1, shoulder_z - 0.35],
    )
    return J


BODY = to_body_frame(diver_skeleton()).joints_body


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return G.quat_to_mat(rng.normal(size=4))


def random_pose(
    rng: np.random.Generator, range_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """A random orientation, with the diver near the optical axis at distance ``range_m``."""
    direction = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), 1.0])
    return random_rotation(rng), range_m * direction / np.linalg.norm(direction)


def image_of(R: np.ndarray, t: np.ndarray, body: np.ndarray = BODY) -> np.ndarray:
    projection = CAMERA.project(body @ R.T + t)
    assert projection.in_front.all()
    return projection.pixels


def pose_errors(result: PnPResult, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres)."""
    return math.degrees(G.rotation_angle(result.rotation, R)), float(
        np.linalg.norm(result.translation - t)
    )


# --- scale correction (eqs 4–5) -------------------------------------------------------


def test_scale_correction_recovers_a_known_scale():
    skeleton = diver_skeleton()
    true_lengths = limb_lengths(skeleton)
    scaled = scale_correction(0.8 * skeleton, true_lengths)
    assert scaled.scale == pytest.approx(1.25, abs=1e-12)
    np.testing.assert_allclose(scaled.joints, skeleton, atol=1e-12)


def test_scale_correction_is_invariant_to_rotation():
    rng = np.random.default_rng(4)
    skeleton = 1.1 * diver_skeleton()
    true_lengths = limb_lengths(diver_skeleton())
    reference = scale_correction(skeleton, true_lengths)
    for _ in range(5):
        R = random_rotation(rng)
        rotated = scale_correction(skeleton @ R.T, true_lengths)
        assert rotated.scale == pytest.approx(reference.scale, rel=1e-12)
        np.testing.assert_allclose(rotated.joints, reference.joints @ R.T, atol=1e-12)


def test_scale_correction_is_the_mean_of_the_limb_ratios():
    skeleton = diver_skeleton()
    true_lengths = limb_lengths(skeleton) * np.linspace(0.9, 1.1, len(LIMBS))
    expected = np.mean(true_lengths / limb_lengths(skeleton))
    assert scale_correction(skeleton, true_lengths).scale == pytest.approx(
        expected, rel=1e-12
    )


def test_scale_correction_skips_a_collapsed_limb_and_rejects_bad_input():
    skeleton = diver_skeleton()
    true_lengths = limb_lengths(skeleton)
    collapsed = skeleton.copy()
    collapsed[12] = collapsed[11]  # the left forearm has zero estimated length
    assert scale_correction(collapsed, true_lengths).scale == pytest.approx(
        1.0, abs=1e-12
    )
    flat = skeleton.copy()
    flat[[11, 12, 14, 15, 5, 6, 2, 3]] = flat[
        [10, 10, 13, 13, 4, 4, 1, 1]
    ]  # every limb collapsed
    with pytest.raises(ValueError, match="need 4"):
        scale_correction(flat, true_lengths)
    nan_pose = skeleton.copy()
    nan_pose[3, 0] = np.nan
    with pytest.raises(ValueError, match="joints_root"):
        scale_correction(nan_pose, true_lengths)
    with pytest.raises(ValueError, match="true_limb_lengths"):
        scale_correction(skeleton, np.r_[true_lengths[:-1], 0.0])
    with pytest.raises(ValueError, match=r"true_limb_lengths must have shape \(8,\)"):
        scale_correction(skeleton, true_lengths[:7])
    with pytest.raises(ValueError, match=r"joints_root must have shape \(16, 3\)"):
        scale_correction(skeleton[:15], true_lengths)


# --- body frame (eqs 6–13) ------------------------------------------------------------


def test_body_frame_round_trip_and_spine_at_origin():
    rng = np.random.default_rng(5)
    for _ in range(10):
        joints = diver_skeleton() @ random_rotation(rng).T + rng.normal(size=3)
        pose = to_body_frame(joints)
        np.testing.assert_allclose(
            G.frame_to_world(pose.joints_body, pose.frame.rotation, pose.frame.origin),
            joints,
            atol=1e-12,
        )
        np.testing.assert_allclose(pose.joints_body[SPINE], 0.0, atol=1e-12)
        # the body-frame joints do not depend on where the diver is or how it is turned
        np.testing.assert_allclose(pose.joints_body, BODY, atol=1e-12)


# --- PnP ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def solver() -> PoseSolver:
    return PoseSolver(CAMERA)


@pytest.mark.parametrize("range_m", [2.0, 3.5, 5.0, 8.0, 11.0])
def test_pnp_recovers_exact_pose(solver, range_m):
    rng = np.random.default_rng(int(range_m * 10))
    for _ in range(10):
        R, t = random_pose(rng, range_m)
        result = solver.solve(image_of(R, t), BODY)
        assert result.valid, result.reason
        assert result.reason == ""
        assert result.inliers.all()
        rotation_error_deg, translation_error_m = pose_errors(result, R, t)
        assert rotation_error_deg < 0.01
        assert translation_error_m < 1e-3
        assert result.reprojection_rms_px < 1e-4


def test_pnp_is_deterministic(solver):
    rng = np.random.default_rng(6)
    R, t = random_pose(rng, 6.0)
    uv = image_of(R, t) + rng.normal(0.0, 1.0, (16, 2))
    first, second = solver.solve(uv, BODY), solver.solve(uv, BODY)
    np.testing.assert_array_equal(first.rotation, second.rotation)
    np.testing.assert_array_equal(first.translation, second.translation)


def test_pnp_with_one_pixel_noise_reaches_the_maximum_likelihood_pose(solver):
    """1 px Gaussian noise per axis at 5 m, 40 random orientations.

    The diver is ~135 px tall at 5 m, so 1 px shifts a joint by ~0.7 % of the body: the
    in-plane angles are good to a fraction of a degree, but the out-of-plane tilt and the
    depth are ill-conditioned under near-weak perspective (errors of a few degrees and a
    few centimetres in the worst of 40 draws, as a simulation of the same estimator shows).
    Hence a median and a worst-case bound, and a sharp check that the solver's answer is
    the least-squares optimum itself: LM started from the true pose lands on the same pose.
    """
    rng = np.random.default_rng(7)
    range_m = 5.0
    rotation_errors, translation_errors = [], []
    for _ in range(40):
        R, t = random_pose(rng, range_m)
        uv = image_of(R, t) + rng.normal(0.0, 1.0, (16, 2))
        result = solver.solve(uv, BODY)
        assert result.valid, result.reason
        assert result.reprojection_rms_px < 2.5
        rotation_error_deg, translation_error_m = pose_errors(result, R, t)
        rotation_errors.append(rotation_error_deg)
        translation_errors.append(translation_error_m / range_m)
        rvec, tvec = cv2.solvePnPRefineLM(
            BODY,
            uv,
            CAMERA.K,
            None,
            cv2.Rodrigues(R)[0],
            t.reshape(3, 1).copy(),
            criteria=(3, 100, 1e-14),
        )
        np.testing.assert_allclose(result.rotation, cv2.Rodrigues(rvec)[0], atol=1e-4)
        np.testing.assert_allclose(result.translation, tvec.reshape(3), atol=1e-4)
    assert np.median(rotation_errors) < 2.0 and max(rotation_errors) < 6.0
    assert np.median(translation_errors) < 0.015 and max(translation_errors) < 0.04


def test_pnp_flags_gross_outliers(solver):
    rng = np.random.default_rng(8)
    for range_m in (2.5, 5.0, 10.0):
        for _ in range(5):
            R, t = random_pose(rng, range_m)
            uv = image_of(R, t)
            outliers = rng.choice(16, size=2, replace=False)
            angle = rng.uniform(0.0, 2 * math.pi, 2)
            uv[outliers] += 40.0 * np.column_stack([np.cos(angle), np.sin(angle)])
            result = solver.solve(uv, BODY)
            assert result.valid, result.reason
            np.testing.assert_array_equal(
                np.flatnonzero(~result.inliers), np.sort(outliers)
            )
            rotation_error_deg, translation_error_m = pose_errors(result, R, t)
            assert rotation_error_deg < 0.01 and translation_error_m < 1e-3


def test_pnp_ignores_invisible_and_nan_points(solver):
    rng = np.random.default_rng(9)
    R, t = random_pose(rng, 4.0)
    uv = image_of(R, t)
    uv[3] = np.nan
    uv[12] = [1e4, -1e4]  # garbage, but masked out
    visible = np.ones(16, dtype=bool)
    visible[12] = False
    result = solver.solve(uv, BODY, visible=visible)
    assert result.valid, result.reason
    assert (
        not result.inliers[3] and not result.inliers[12] and result.inliers.sum() == 14
    )
    assert pose_errors(result, R, t)[0] < 0.01


def assert_failed(result: PnPResult, reason: str) -> None:
    assert reason in FAILURE_REASONS
    assert not result.valid
    assert result.reason.split(":")[0] == reason, result.reason
    assert np.isnan(result.rotation).all() and np.isnan(result.translation).all()


def test_pnp_too_few_visible_points(solver):
    rng = np.random.default_rng(10)
    R, t = random_pose(rng, 4.0)
    uv = image_of(R, t)
    visible = np.zeros(16, dtype=bool)
    visible[:5] = True
    assert_failed(solver.solve(uv, BODY, visible=visible), TOO_FEW_POINTS)
    uv[5:] = np.nan
    assert_failed(solver.solve(uv, BODY), TOO_FEW_POINTS)


def test_pnp_rejects_garbage_2d(solver):
    rng = np.random.default_rng(11)
    for _ in range(30):
        garbage = np.column_stack([rng.uniform(0, 640, 16), rng.uniform(0, 480, 16)])
        result = solver.solve(garbage, BODY)
        assert not result.valid
        assert result.reason.split(":")[0] in (
            TOO_FEW_INLIERS,
            REPROJECTION_TOO_HIGH,
            DEPTH_OUT_OF_RANGE,
        )
        assert np.isnan(result.rotation).all() and np.isnan(result.translation).all()


def test_pnp_rejects_a_pose_behind_the_camera(solver):
    """Joints 2 m behind the camera, imaged mirrored (as cv2.projectPoints does), with a
    tracker's ``previous`` stuck there: the best fit lies behind the camera and is refused."""
    rng = np.random.default_rng(12)
    R, t = random_rotation(rng), np.array([0.0, 0.0, -2.0])
    uv = cv2.projectPoints(BODY, cv2.Rodrigues(R)[0], t, CAMERA.K, None)[0].reshape(
        16, 2
    )
    previous = PnPResult(R, t, np.ones(16, dtype=bool), 0.0, True, "")
    assert_failed(solver.solve(uv, BODY, previous=previous), BEHIND_CAMERA)


def test_pnp_rejects_a_jump_from_previous(solver):
    rng = np.random.default_rng(13)
    R, t = random_pose(rng, 6.0)
    previous = solver.solve(image_of(R, t), BODY)
    assert previous.valid
    moved = t + np.array([0.0, 0.0, 2.5])
    assert_failed(
        solver.solve(image_of(R, moved), BODY, previous=previous), JUMP_FROM_PREVIOUS
    )
    # a small move is fine, and an invalid previous is ignored
    assert solver.solve(image_of(R, t + [0.0, 0.0, 0.5]), BODY, previous=previous).valid
    stale = previous._replace(valid=False, reason=TOO_FEW_POINTS)
    assert solver.solve(image_of(R, moved), BODY, previous=stale).valid


def test_pnp_seeded_with_previous_converges(solver):
    rng = np.random.default_rng(14)
    for range_m in (3.0, 10.0):
        R, t = random_pose(rng, range_m)
        seed_R = R @ G.mat_from_euler(0.05, -0.04, 0.06)
        previous = PnPResult(
            seed_R, t + [0.05, -0.05, 0.2], np.ones(16, dtype=bool), 1.0, True, ""
        )
        result = solver.solve(image_of(R, t), BODY, previous=previous)
        assert result.valid, result.reason
        rotation_error_deg, translation_error_m = pose_errors(result, R, t)
        assert rotation_error_deg < 0.01 and translation_error_m < 1e-3
        # a seed is refined on the inliers alone: an outlier does not pull it off the pose
        uv = image_of(R, t)
        uv[9] += [35.0, -30.0]
        result = solver.solve(uv, BODY, previous=previous)
        assert result.valid and not result.inliers[9]
        assert pose_errors(result, R, t)[0] < 0.01


def test_solve_diver_pose_chains_the_steps(solver):
    rng = np.random.default_rng(15)
    R, t = random_pose(rng, 5.0)
    skeleton = diver_skeleton()
    joints_root = (
        0.9 * (skeleton - skeleton[0]) @ G.rot_z(0.3).T
    )  # lifter output: right shape, wrong size
    solution = solve_diver_pose(
        solver, joints_root, image_of(R, t), limb_lengths(skeleton)
    )
    assert solution.scale == pytest.approx(1 / 0.9, rel=1e-12)
    np.testing.assert_allclose(solution.joints_body, BODY, atol=1e-12)
    assert solution.pnp.valid
    assert pose_errors(solution.pnp, R, t)[0] < 0.01


# --- argument checking ----------------------------------------------------------------


def test_bad_shapes_and_types_name_the_argument(solver):
    uv, body = np.zeros((16, 2)), BODY
    with pytest.raises(ValueError, match=r"points_2d must have shape \(16, 2\)"):
        solver.solve(np.zeros((15, 2)), body)
    with pytest.raises(ValueError, match=r"points_2d must have shape \(16, 2\)"):
        solver.solve(np.zeros((16, 3)), body)
    with pytest.raises(ValueError, match=r"points_body must have shape \(16, 3\)"):
        solver.solve(uv, body.T)
    with pytest.raises(
        ValueError, match=r"visible must be a bool array of shape \(16,\)"
    ):
        solver.solve(uv, body, visible=np.ones(15, dtype=bool))
    with pytest.raises(ValueError, match="visible"):
        solver.solve(uv, body, visible=np.ones(16))
    with pytest.raises(ValueError, match="previous"):
        solver.solve(uv, body, previous=(np.eye(3), np.zeros(3)))
    with pytest.raises(ValueError, match="points_2d"):
        solver.solve("sixteen joints", body)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"reprojection_threshold_px": 0.0}, "reprojection_threshold_px"),
        ({"min_inliers": 4}, "min_inliers"),
        ({"min_inliers": 6.0}, "min_inliers"),
        ({"max_rms_px": float("nan")}, "max_rms_px"),
        ({"depth_range_m": (5.0, 1.0)}, "depth_range_m"),
        ({"depth_range_m": 3.0}, "depth_range_m"),
        ({"max_jump_m": -1.0}, "max_jump_m"),
    ],
)
def test_solver_settings_are_validated(kwargs, name):
    with pytest.raises(ValueError, match=name):
        PoseSolver(CAMERA, **kwargs)


def test_solver_needs_camera_intrinsics():
    with pytest.raises(ValueError, match="intrinsics"):
        PoseSolver(CAMERA.K)


def test_the_lifters_own_scale_can_be_kept():
    from diverfollow.perception.pose_solver import PoseSolver, solve_diver_pose
    from diverfollow.skeleton import LIMBS

    solver = PoseSolver(CameraIntrinsics(640, 480, 64.0))
    joints = np.random.default_rng(0).normal(scale=0.3, size=(16, 3))
    kept = solve_diver_pose(solver, joints, np.full((16, 2), np.nan), np.full(len(LIMBS), 0.4), correct_scale=False)
    assert kept.scale == 1.0 and not kept.pnp.valid  # no 2D: an invalid solution, not a crash
    scaled = solve_diver_pose(solver, joints, np.full((16, 2), np.nan), np.full(len(LIMBS), 0.4))
    assert scaled.scale != 1.0
