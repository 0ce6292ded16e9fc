"""The lifter's pose-level validation score: the run-time solver placing the diver from a (known) lifted output."""

import numpy as np
import pytest

from diverfollow.camera import CameraIntrinsics, normalise_pixels, project_to_pixels
from diverfollow.perception.lifter_validation import (
    POSE_BANDS,
    TRACK_START_S,
    image_size_errors,
    pose_score,
    scale_checks,
)
from diverfollow.perception.motion_data import generate_diver_sequences
from diverfollow.perception.pose_solver import with_bone_lengths
from diverfollow.perception.sequences import CameraSequence
from diverfollow.perception.virtual_camera import make_camera_sequences
from diverfollow.skeleton import SPINE

CAMERA = CameraIntrinsics(640, 480, 64.0)
#: A range inside each of the eval's bands (m): close 2.64–3.50, medium 4.48–6.03, long 10.07–11.48.
BAND_RANGES_M = {"close": 3.0, "medium": 5.2, "long": 10.8}


@pytest.fixture(scope="module")
def views() -> list[CameraSequence]:
    """One generated diver seen from one following camera, moved along the line of sight into each band."""
    rng = np.random.default_rng(7)
    seen = make_camera_sequences(generate_diver_sequences(1, 60, rng, 10.0), rng, 1)[0]
    out = []
    for view, range_m in enumerate(BAND_RANGES_M.values()):
        spine = seen.joints_3d[:, SPINE : SPINE + 1]
        joints = seen.joints_3d - spine + range_m * spine / np.linalg.norm(spine, axis=-1, keepdims=True)
        out.append(CameraSequence(joints, project_to_pixels(joints, CAMERA), CAMERA, 10.0, seen.action, view))
    return out


def _lifted(view: CameraSequence, depth_factor: float = 1.0, scale: float = 1.0) -> np.ndarray:
    """The output of a lifter that gets the truth: root-relative 3D (its camera-z axis × depth_factor, all × scale)
    and the clean projection as refined 2D."""
    root_relative = view.joints_3d_root_relative * np.array([1.0, 1.0, depth_factor]) * scale
    return np.concatenate([root_relative, normalise_pixels(view.keypoints_2d_true, view.intrinsics)], axis=-1)


def test_the_true_shape_and_clean_2d_place_the_diver_exactly_in_every_band(views):
    score = pose_score(views, [_lifted(v) for v in views])
    assert score.frames == 3 * 12 and score.valid_share == 1.0  # frames 0, 5, …, 55 of each view
    assert score.median_cm < 0.01 and score.mean_cm < 0.01 and abs(score.depth_error_cm) < 0.01
    for band in POSE_BANDS:
        assert score.band_frames(band) == 12, band
        assert score.band_median_cm(band) < 0.01 and abs(score.band_depth_error_cm(band)) < 0.01
    # A 3D-only lifter is placed on the detector's 2D (here the clean projection): the same.
    detector = pose_score(views, [_lifted(v)[..., :3] for v in views], points_2d="detector")
    assert detector.median_cm < 0.01 and detector.valid_share == 1.0


def test_a_uniformly_wrong_size_is_removed_by_the_limb_length_scale_correction(views):
    """The score runs the run-time stack: eqs 4–5 rescale a shape of the wrong size to the diver's limbs."""
    for scale in (0.8, 1.25):
        assert pose_score(views, [_lifted(v, scale=scale) for v in views]).median_cm < 0.01


def test_a_flattened_shape_places_the_diver_too_far_and_more_so_the_flatter(views):
    """Derivation of the sign: a lifted shape squashed along the optical axis has shorter limbs, so the
    scale correction s = mean(true / estimated limb length) is > 1 and enlarges the whole shape; a
    shape too wide for its image sits farther along the rays: t̂_z − t_z > 0. The error grows with
    the flattening and, at the same relative error, with the range."""
    scores = [pose_score(views, [_lifted(v, depth_factor=f) for v in views]) for f in (1.0, 0.8, 0.6)]
    depth = [s.depth_error_cm for s in scores]
    assert abs(depth[0]) < 0.01 and 1.0 < depth[1] < depth[2]
    assert scores[0].median_cm < scores[1].median_cm < scores[2].median_cm
    for score in scores[1:]:
        bands = [score.band_depth_error_cm(b) for b in POSE_BANDS]
        assert 0.0 < bands[0] < bands[1] < bands[2], bands


def test_frames_are_subsampled_and_mismatches_are_refused(views):
    assert pose_score(views[:1], [_lifted(views[0])], frame_stride=1).frames == 60
    assert pose_score(views[:1], [_lifted(views[0])], frame_stride=7).frames == 9
    with pytest.raises(ValueError, match="got 2 views but 1 lifter outputs"):
        pose_score(views[:2], [_lifted(views[0])])
    with pytest.raises(ValueError, match=r"lifted\[0\] must have shape \(60, 16, 5 or more\)"):
        pose_score(views[:1], [_lifted(views[0])[..., :3]])
    with pytest.raises(ValueError, match="frame_stride must be an integer >= 1"):
        pose_score(views[:1], [_lifted(views[0])], frame_stride=0)


def test_a_shape_the_solver_cannot_use_counts_as_no_pose(views):
    collapsed = _lifted(views[0])
    collapsed[..., :3] = 0.0  # every limb of length 0: no scale correction
    score = pose_score(views[:1], [collapsed])
    assert score.frames == 12 and score.valid_share == 0.0 and np.isnan(score.median_cm)


def test_scale_checks_count_the_frames_the_pose_checks_refuse_overall_and_at_track_starts(views):
    """A lifter that draws the diver at 1/3 of his size over the first second of each sequence and right after:
    the run-time checks (s within 0.8-1.25) refuse exactly those frames, all of them inside the track start."""
    start = round(TRACK_START_S * 10.0)  # frames of a track start at the views' 10 Hz
    shrunk = []
    for v in views:
        out = _lifted(v)
        out[:10, :, :3] /= 3.0  # s = 3 for the first 10 frames
        shrunk.append(out)
    checks = scale_checks(views, shrunk)
    assert checks.start_frames == 3 * start
    assert checks.refused_share == pytest.approx(10 / 60) and checks.start_refused_share == pytest.approx(10 / start)
    exact = scale_checks(views, [_lifted(v) for v in views])
    assert exact.refused_share == 0.0 and exact.start_refused_share == 0.0
    # Within the accepted range nothing is refused; just outside it, everything; an unusable shape is refused.
    assert scale_checks(views, [_lifted(v, scale=1 / 1.2) for v in views]).refused_share == 0.0
    assert scale_checks(views, [_lifted(v, scale=1 / 1.3) for v in views]).refused_share == 1.0
    collapsed = _lifted(views[0])
    collapsed[5, :, :3] = 0.0
    assert scale_checks(views[:1], [collapsed]).refused_share == pytest.approx(1 / 60)
    with pytest.raises(ValueError, match="got 2 views but 1 lifter outputs"):
        scale_checks(views[:2], [_lifted(views[0])])
    with pytest.raises(ValueError, match=r"lifted\[0\] must have shape \(60, 16, 3 or more\)"):
        scale_checks(views[:1], [_lifted(views[0])[..., :2]])


def test_the_image_size_error_predicts_the_depth_error_a_flattened_shape_gives_the_solver(views):
    """The true shape (at any size) has no image-size error; a shape flattened along the optical axis is
    too wide once its bones have the true lengths. A solver that kept the shape's orientation would place it
    that much too far (weak perspective); PnP, free to turn it, takes up part of the error, so the log of
    the ratio bounds the solver's depth ratio from above, with its sign (about half of it, on the medium view)."""
    for scale in (1.0, 1.3):
        exact = image_size_errors(views, [_lifted(v, scale=scale) for v in views])
        assert exact.frames == 3 * 60 and abs(exact.bias) < 1e-12 and exact.spread < 1e-12
    biases = []
    for flattening in (0.8, 0.6):
        lifted = [_lifted(v, depth_factor=flattening) for v in views]
        size = image_size_errors(views, lifted)
        biases.append(size.bias)
        medium, flat = views[1], lifted[1]
        rebuilt = np.stack([with_bone_lengths(flat[t, :, :3], medium.joints_3d_root_relative[t])
                            for t in range(medium.frames)])  # fmt: skip
        placed = pose_score([medium], [np.concatenate([rebuilt, flat[..., 3:]], axis=-1)], frame_stride=1)
        log_ratio = np.log(1.0 + placed.depth_error_cm / (100 * BAND_RANGES_M["medium"]))
        predicted = image_size_errors([medium], [flat]).bias
        assert 0.3 * predicted < log_ratio < predicted, (predicted, log_ratio)
    assert 0.01 < biases[0] < biases[1]
    assert image_size_errors([], []).frames == 0
    with pytest.raises(ValueError, match="lifted\\[0\\]"):
        image_size_errors(views[:1], [np.zeros((3, 16, 3))])
