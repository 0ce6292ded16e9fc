"""Promises of the paper's augmentations: the 2D follows the 3D (exactly for roll and flip,
within a stated bound for depth), detector noise travels with the pose, and the recipe
touches the views it says it does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from diverfollow.camera import CameraIntrinsics, project_to_pixels
from diverfollow.perception.augmentation import (
    PAPER_DEPTH_OFFSETS_M,
    angle_augment,
    augment_dataset,
    depth_augment,
    depth_scale_ratio,
    flip_augment,
    sample_angle,
)
from diverfollow.perception.detector_noise import DetectorNoiseModel
from diverfollow.perception.motion_data import generate_diver_sequences
from diverfollow.perception.sequences import CameraSequence
from diverfollow.perception.virtual_camera import make_camera_sequences
from diverfollow.skeleton import FLIP_PERMUTATION, JOINT_INDEX

K = CameraIntrinsics(640, 480, 64.0)
C = np.array([K.cx, K.cy])


@pytest.fixture(scope="module")
def clean_views() -> list[CameraSequence]:
    rng = np.random.default_rng(7)
    motions = generate_diver_sequences(2, 40, rng)
    return make_camera_sequences(motions, rng, views_per_action=4, noise=DetectorNoiseModel.noiseless())


@pytest.fixture(scope="module")
def noisy_views() -> list[CameraSequence]:
    rng = np.random.default_rng(8)
    motions = generate_diver_sequences(1, 40, rng)
    return make_camera_sequences(motions, rng, views_per_action=4)


def project(P: np.ndarray, intrinsics: object = K) -> np.ndarray:
    return project_to_pixels(P, intrinsics)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- depth
def test_depth_augment_exact_for_a_pose_parallel_to_the_image_plane() -> None:
    rng = np.random.default_rng(0)
    P = np.concatenate([rng.uniform(-0.8, 0.8, (5, 16, 2)), np.full((5, 16, 1), 3.0)], axis=-1)
    P[..., 2] += np.arange(5)[:, None]  # each frame at its own depth, all joints of a frame equal
    for dz in PAPER_DEPTH_OFFSETS_M:
        P2, k2 = depth_augment(P, project(P), dz, C)
        np.testing.assert_allclose(P2[..., 2], P[..., 2] + dz)
        np.testing.assert_allclose(k2, project(P2), atol=1e-9)


def test_depth_augment_2d_within_the_stated_bound_of_the_projection(clean_views: list[CameraSequence]) -> None:
    relative: list[np.ndarray] = []
    for seq in clean_views:
        P, k = seq.joints_3d, seq.keypoints_2d_true
        for dz in PAPER_DEPTH_OFFSETS_M:
            P2, k2 = depth_augment(P, k, dz, C)
            error = np.linalg.norm(k2 - project(P2), axis=-1)
            z = P[..., 2]
            zmax, zmin = z.max(axis=1, keepdims=True), z.min(axis=1, keepdims=True)
            spread = dz * (zmax - zmin) / ((zmax + dz) * (zmin + dz))  # max s − min s per frame
            bound = spread * np.linalg.norm(k - C, axis=-1)
            assert (error <= bound + 1e-9).all()
            extent = np.linalg.norm(k2.max(axis=1) - k2.min(axis=1), axis=-1)  # bounding-box diagonal (px)
            relative.append(error.max(axis=1) / extent)
            _, exact = depth_augment(P, k, dz, C, per_joint=True)
            np.testing.assert_allclose(exact, project(P2), atol=1e-9)
    # A real pose is not flat, so the paper's one-ratio model is approximate (the bound is
    # not vacuous), but typically by a few per cent of the pose's image extent.
    rel = np.concatenate(relative)
    assert rel.max() > 1e-3 and np.median(rel) < 0.06


def test_depth_scale_ratio_is_the_mean_distance_ratio_of_the_projections(clean_views: list[CameraSequence]) -> None:
    P = clean_views[0].joints_3d
    r = depth_scale_ratio(P, 3.0)
    before = np.linalg.norm(project(P) - C, axis=-1).mean(axis=1)
    after = np.linalg.norm(project(P + np.array([0.0, 0.0, 3.0])) - C, axis=-1).mean(axis=1)
    np.testing.assert_allclose(r, after / before, rtol=1e-12)


def test_depth_augment_carries_detector_noise_scaled_with_the_pose(noisy_views: list[CameraSequence]) -> None:
    seq = noisy_views[0]
    clean, noisy = seq.keypoints_2d_true, seq.keypoints_2d
    _, k_clean = depth_augment(seq.joints_3d, clean, 4.0, C)
    _, k_noisy = depth_augment(seq.joints_3d, noisy, 4.0, C)
    r = depth_scale_ratio(seq.joints_3d, 4.0)
    np.testing.assert_allclose(k_noisy - k_clean, r[:, None, None] * (noisy - clean), atol=1e-9)
    assert np.array_equal(np.isnan(k_noisy), np.isnan(noisy))  # missing joints stay missing
    assert (r < 1.0).all()


def test_depth_augment_validation_names_the_argument() -> None:
    P = np.zeros((3, 16, 3)) + [0.0, 0.0, 2.0]
    k = project(P)
    with pytest.raises(ValueError, match="joints_3d"):
        depth_augment(P[:, :15], k, 2.0, C)
    with pytest.raises(ValueError, match="keypoints_2d"):
        depth_augment(P, k[:2], 2.0, C)
    with pytest.raises(ValueError, match="principal_point"):
        depth_augment(P, k, 2.0, (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="delta_z_m"):
        depth_augment(P, k, -2.5, C)
    with pytest.raises(ValueError, match="in front of the camera"):
        depth_augment(P - [0.0, 0.0, 3.0], k, 2.0, C)


# --------------------------------------------------------------------------- angle
@pytest.mark.parametrize("theta_deg", [0.0, 17.0, 90.0, -123.0, 330.0])
def test_angle_augment_2d_equals_projection_of_rotated_3d_exactly(
    clean_views: list[CameraSequence], theta_deg: float
) -> None:
    seq = clean_views[1]
    P2, k2 = angle_augment(seq.joints_3d, seq.keypoints_2d_true, math.radians(theta_deg), C)
    np.testing.assert_allclose(k2, project(P2), atol=1e-9)
    np.testing.assert_allclose(P2[..., 2], seq.joints_3d[..., 2])  # depth unchanged
    np.testing.assert_allclose(np.linalg.norm(P2, axis=-1), np.linalg.norm(seq.joints_3d, axis=-1))


def test_angle_augment_is_exact_for_non_square_pixels_given_focal_lengths() -> None:
    class Aniso:
        fx, fy, cx, cy, width, height = 1145.0, 1100.0, 512.5, 515.4, 1000, 1002

    rng = np.random.default_rng(1)
    P = rng.uniform(-1.0, 1.0, (4, 16, 3)) + [0.0, 0.0, 5.0]
    c = np.array([Aniso.cx, Aniso.cy])
    P2, k2 = angle_augment(P, project(P, Aniso), 0.7, c, (Aniso.fx, Aniso.fy))
    np.testing.assert_allclose(k2, project(P2, Aniso), atol=1e-9)


def test_angle_augment_positive_theta_turns_clockwise_in_the_image() -> None:
    P = np.zeros((1, 16, 3)) + [0.0, 0.0, 4.0]
    P[0, 1] = [1.0, 0.0, 4.0]  # right of the centre
    _, k2 = angle_augment(P, project(P), math.pi / 2, C)
    assert k2[0, 1, 0] == pytest.approx(K.cx) and k2[0, 1, 1] > K.cy + 50  # now below it (v down)


def test_sample_angle_grid_and_jitter() -> None:
    rng = np.random.default_rng(3)
    draws = np.degrees([sample_angle(rng) for _ in range(2000)])
    phi = np.round(draws / 30.0) * 30.0
    assert np.abs(draws - phi).max() <= 5.0 + 1e-9
    assert set(np.mod(phi, 360).astype(int)) == set(range(0, 360, 30))
    a = [sample_angle(np.random.default_rng(5)) for _ in range(2)]
    assert a[0] == a[1]
    with pytest.raises(ValueError, match="phi_step_deg"):
        sample_angle(rng, phi_step_deg=0.0)
    with pytest.raises(ValueError, match="jitter_deg"):
        sample_angle(rng, jitter_deg=-1.0)


# --------------------------------------------------------------------------- flip
def test_flip_twice_is_identity_and_flip_follows_projection(noisy_views: list[CameraSequence]) -> None:
    seq = noisy_views[2]
    P1, k1 = flip_augment(seq.joints_3d, seq.keypoints_2d, C)
    P2, k2 = flip_augment(P1, k1, C)
    np.testing.assert_array_equal(P2, seq.joints_3d)
    np.testing.assert_allclose(k2, seq.keypoints_2d, atol=1e-12, equal_nan=True)
    _, k_true = flip_augment(seq.joints_3d, seq.keypoints_2d_true, C)
    np.testing.assert_allclose(k_true, project(P1), atol=1e-9)
    lw, rw = JOINT_INDEX["LWrist"], JOINT_INDEX["RWrist"]
    assert FLIP_PERMUTATION[lw] == rw
    np.testing.assert_allclose(P1[:, lw], seq.joints_3d[:, rw] * [-1.0, 1.0, 1.0])


# --------------------------------------------------------------------------- recipe
def test_augment_dataset_recipe(clean_views: list[CameraSequence]) -> None:
    out = augment_dataset(clean_views, np.random.default_rng(11))
    assert len(out) == len(clean_views) * (1 + len(PAPER_DEPTH_OFFSETS_M))
    by_key: dict[tuple[str, int], list[CameraSequence]] = {}
    for seq in out:
        by_key.setdefault((seq.action, seq.view), []).append(seq)
    originals = {(s.action, s.view): s for s in clean_views}
    rotated_views: dict[str, set[int]] = {}
    for key, group in by_key.items():
        orig = originals[key]
        assert len(group) == 5
        offsets = sorted(round(float(np.mean(g.joints_3d[..., 2] - orig.joints_3d[..., 2])), 9) for g in group)
        assert offsets == [0.0, 2.0, 3.0, 4.0, 5.0]
        rotated = [not np.allclose(g.joints_3d[..., :2], orig.joints_3d[..., :2]) for g in group]
        assert all(rotated) or not any(rotated)  # a view is rolled with all its depth copies
        if all(rotated):
            rotated_views.setdefault(key[0], set()).add(key[1])
        for g in group:
            assert np.array_equal(np.isnan(g.keypoints_2d), np.isnan(orig.keypoints_2d))  # missing stays missing
            if np.allclose(g.joints_3d[..., 2], orig.joints_3d[..., 2]):  # Δz = 0: the roll alone is exact
                seen = np.isfinite(g.keypoints_2d)
                np.testing.assert_allclose(g.keypoints_2d[seen], g.keypoints_2d_true[seen], atol=1e-9)
    assert {a: len(v) for a, v in rotated_views.items()} == dict.fromkeys({s.action for s in clean_views}, 2)
    again = augment_dataset(clean_views, np.random.default_rng(11))
    assert all(np.array_equal(a.keypoints_2d, b.keypoints_2d, equal_nan=True) for a, b in zip(out, again, strict=True))
    more = augment_dataset(clean_views, np.random.default_rng(11), keep_unrotated=True, flip=True)
    assert len(more) == 2 * (len(out) + 2 * 2 * 5)


def test_augment_dataset_validation() -> None:
    with pytest.raises(ValueError, match="angle_views_per_action"):
        augment_dataset([], np.random.default_rng(0), angle_views_per_action=-1)
