"""The online perception pipeline: lifter → scale → body frame → PnP → Kalman."""

import numpy as np
import pytest

from diverfollow.camera import normalise_pixels, project_to_pixels
from diverfollow.config import make_scenario
from diverfollow.geometry import rotation_angle
from diverfollow.perception.lifter import TemporalLifter
from diverfollow.perception.pipeline import RESTART_AFTER_FRAMES, PerceptionPipeline
from diverfollow.perception.streaming import StreamingLifter, StreamingOutput
from diverfollow.skeleton import HIP, JOINT_INDEX
from diverfollow.world.world import World


def true_frames(steps=40, seed=0, scenario="medium"):
    world = World(make_scenario(scenario, {"follow.start_jitter_m": 0.0}))
    world.reset(np.random.default_rng(seed))
    frames = []
    for _ in range(steps):
        world.step(np.zeros(4))
        joints = world.diver_joints_camera().copy()
        frames.append((joints, world.diver_projection().pixels.copy(), world.diver_pose_camera()))
    return world, frames


class TruthLifter:
    """Stands in for a perfect lifter: returns the true root-relative pose (at a wrong scale)."""

    def __init__(self, frames, scale):
        self.frames, self.scale, self.index = frames, scale, 0

    def reset(self):
        self.index = 0

    def push(self, keypoints):
        joints = self.frames[min(self.index, len(self.frames) - 1)][0]
        self.index += 1
        pose = np.zeros((16, 5), dtype=np.float32)
        pose[:, 0:3] = (joints - joints[HIP]) * self.scale
        pose[:, 3:5] = joints[:, :2] / joints[:, 2:3]
        return StreamingOutput(pose, keypoints is None, 0, self.index - 1)


def test_a_perfect_lifter_gives_the_true_pose_through_scale_pnp_and_filter():
    world, frames = true_frames()
    pipeline = PerceptionPipeline(TruthLifter(frames, scale=0.8), world.intrinsics, world.diver_limb_lengths())
    for _joints, pixels, _pose in frames:
        step = pipeline.push(pixels, dt=0.1)
        assert step.solution is not None and step.solution.pnp.valid, step.solution.pnp.reason
        assert step.solution.scale == pytest.approx(1.25, rel=1e-6)
    pose = frames[-1][2]  # the filter's last estimate against the last frame's true pose
    assert step.filtered.valid
    assert np.linalg.norm(step.filtered.translation - pose.translation) < 0.05
    assert np.degrees(rotation_angle(step.filtered.rotation, pose.rotation)) < 3.0


def test_the_jump_check_takes_the_cameras_own_turn_out():
    # A still diver; between two frames the camera yaws 35 deg on the spot (a search sweep, a fast turn back).
    # In the camera frame the diver moved 3.3 m (past PnP's 2 m jump limit); in the navigation frame, not at all.
    world, frames = true_frames(steps=1)
    joints_nav, pixels, _ = frames[0]  # the first camera pose is the navigation frame
    angle = np.radians(35.0)
    turn = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    joints_turned = joints_nav @ turn  # rows: turn.T @ joint, the joints in the turned camera's frame
    turned = (joints_turned, project_to_pixels(joints_turned, world.intrinsics), None)
    assert np.linalg.norm(joints_turned[0] - joints_nav[0]) > 3.0
    poses = [(np.eye(3), np.zeros(3)), (turn, np.zeros(3))]
    for camera_poses, expected in ((poses, True), ([None, None], False)):
        pipeline = PerceptionPipeline(TruthLifter([frames[0], turned], scale=1.0), world.intrinsics,
                                      world.diver_limb_lengths())  # fmt: skip
        first = pipeline.push(pixels, dt=0.1, camera_pose=camera_poses[0])
        assert first.filtered.accepted
        second = pipeline.push(turned[1], dt=0.1, camera_pose=camera_poses[1])
        assert second.solution.pnp.valid is expected, second.solution.pnp.reason
    assert second.solution.pnp.reason.startswith("jump_from_previous")  # without the camera's poses


def test_a_missed_joint_is_filled_where_the_body_moved_not_where_it_was():
    # The diver's image sweeps 120 px a frame (the vehicle turning); the right wrist is missed in the second
    # frame. The lifter is given the wrist's last place moved with the other joints: exactly the truth here.
    world, frames = true_frames(steps=1)
    pixels = frames[0][1]
    seen: list[np.ndarray] = []

    class Recording(TruthLifter):
        def push(self, keypoints):
            seen.append(np.asarray(keypoints, np.float64).copy())
            return super().push(keypoints)

    pipeline = PerceptionPipeline(Recording(frames, scale=1.0), world.intrinsics, world.diver_limb_lengths())
    pipeline.push(pixels, dt=0.1)
    moved = pixels + np.array([120.0, 0.0])
    missed = moved.copy()
    missed[JOINT_INDEX["RWrist"]] = np.nan
    pipeline.push(missed, dt=0.1)
    np.testing.assert_allclose(seen[1], normalise_pixels(moved, world.intrinsics), atol=1e-9)


def test_missed_frames_coast_and_sparse_frames_count_as_missed():
    world, frames = true_frames(steps=30)
    pipeline = PerceptionPipeline(TruthLifter(frames, scale=1.0), world.intrinsics, world.diver_limb_lengths())
    for _, pixels, _ in frames[:20]:
        pipeline.push(pixels, dt=0.1)
    coast = pipeline.push(None, dt=0.1)
    assert coast.solution is None and coast.filtered.valid and not coast.filtered.accepted
    sparse = frames[21][1].copy()
    sparse[:10] = np.nan  # 6 joints left: not a detection
    step = pipeline.push(sparse, dt=0.1)
    assert step.solution is None and step.filtered.age_s == pytest.approx(0.2)


class CountingLifter(TruthLifter):
    """A TruthLifter that counts its resets (the starts of new tracks)."""

    def __init__(self, frames, scale):
        super().__init__(frames, scale)
        self.resets = 0

    def reset(self):
        super().reset()
        self.resets += 1


def test_a_gap_of_restart_after_frames_starts_a_new_track():
    """Shorter gaps keep the track (the lifter holds, the filter coasts); a longer one restarts both."""
    world, frames = true_frames(steps=30)
    lifter = CountingLifter(frames, scale=1.0)
    pipeline = PerceptionPipeline(lifter, world.intrinsics, world.diver_limb_lengths())
    for _, pixels, _ in frames[:10]:
        pipeline.push(pixels, dt=0.1)
    for _ in range(RESTART_AFTER_FRAMES - 1):
        pipeline.push(None, dt=0.1)
    step = pipeline.push(frames[12][1], dt=0.1)
    assert lifter.resets == 0 and step.filtered.accepted  # the same track, measured again
    for _ in range(RESTART_AFTER_FRAMES):
        pipeline.push(None, dt=0.1)
    step = pipeline.push(frames[16][1], dt=0.1)
    assert lifter.resets == 1  # a new track: lifter and filter start again on this detection
    assert step.filtered.valid and step.filtered.accepted
    # The stand-in lifter starts its frames again from the first, and the restarted filter
    # takes that pose as it is (no prediction from the old track blended in).
    assert np.linalg.norm(step.filtered.translation - frames[0][2].translation) < 1e-6


def test_runs_with_a_real_streaming_lifter_and_rejects_bad_input():
    world, frames = true_frames(steps=12)
    lifter = StreamingLifter(TemporalLifter(channels=16, filter_widths=(3, 3)).eval())
    pipeline = PerceptionPipeline(lifter, world.intrinsics, world.diver_limb_lengths())
    for _, pixels, _ in frames:
        step = pipeline.push(pixels, dt=0.1)
        assert step.lifted is not None and step.lifted.shape == (16, 5)
        assert step.filtered.valid == bool(np.all(np.isfinite(step.filtered.translation)))
    with pytest.raises(ValueError, match="keypoints_px must have shape"):
        pipeline.push(np.zeros((17, 2)), dt=0.1)
    with pytest.raises(ValueError, match="limb_lengths_m"):
        pipeline.reset(limb_lengths_m=np.zeros(8))


def test_inference_does_not_import_the_training_code():
    import subprocess
    import sys

    code = (
        "import sys, diverfollow.perception.pipeline; "
        "print(sorted(m for m in sys.modules if m.endswith(('train_lifter', 'lifter_card', 'augmentation'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


class RecordingLifter(TruthLifter):
    """:class:`TruthLifter` that keeps the normalised 2D it is given."""

    def __init__(self, frames, scale):
        super().__init__(frames, scale)
        self.inputs = []

    def push(self, keypoints):
        self.inputs.append(None if keypoints is None else np.array(keypoints))
        return super().push(keypoints)


def test_a_detectors_bone_bias_is_taken_out_before_the_stack():
    """Detections drawn short along the bones (the model's step 0) reach the lifter within a fraction of a pixel
    of the truth when the pipeline knows the bias, and as drawn without it; bad biases are refused."""
    from diverfollow.perception.detector_noise import DetectorNoiseModel

    world, frames = true_frames(steps=5)
    bias = np.zeros(16)
    bias[[0, 1, 4, 11, 12, 14, 15]] = [-0.08, -0.05, -0.05, -0.06, -0.05, -0.07, -0.05]
    biased = DetectorNoiseModel(bone_bias_limbs=tuple(bias)).biased_px(np.stack([f[1] for f in frames]))
    size = DetectorNoiseModel.apparent_size_px(np.stack([f[1] for f in frames]))
    for correction in (bias, None):
        lifter = RecordingLifter(frames, scale=1.0)
        pipeline = PerceptionPipeline(lifter, world.intrinsics, world.diver_limb_lengths(), bone_bias_limbs=correction)
        for t, (_joints, pixels, _pose) in enumerate(frames):
            pipeline.push(biased[t], dt=0.1)
            seen = project_to_pixels(np.c_[lifter.inputs[-1], np.ones(16)], world.intrinsics)
            moved = np.linalg.norm(seen - pixels, axis=1).max()
            if correction is not None:  # undone to second order in the bias: < 1 % of the limb size
                assert moved < 0.01 * size[t], (t, moved)
            else:
                assert moved > 0.04 * size[t]
    pipeline.reset(bone_bias_limbs=np.zeros(16))  # zeros: no correction
    with pytest.raises(ValueError, match="bone_bias_limbs must be 16 finite values"):
        pipeline.reset(bone_bias_limbs=np.zeros(15))
    with pytest.raises(ValueError, match="bone_bias_limbs must be 16 finite values"):
        PerceptionPipeline(RecordingLifter(frames, 1.0), world.intrinsics, world.diver_limb_lengths(),
                           bone_bias_limbs=np.full(16, np.nan))  # fmt: skip


def test_true_joints_replace_the_lifters_shape_in_the_refinement_too(monkeypatch: pytest.MonkeyPatch) -> None:
    """shape_3d="true" with the shape refinement on: the fit starts from, and keeps the bone directions of, the
    true joints (the refined stack's floor), not the lifter's; true bone lengths alone leave the fit out."""
    import diverfollow.perception.pipeline as pipeline_module

    shapes: list[np.ndarray] = []
    real = pipeline_module.refine_shape

    def recording(initial, keypoints, bones, lifted, camera, config=None, confidence=None):  # type: ignore[no-untyped-def]
        shapes.append(np.array(lifted))
        return real(initial, keypoints, bones, lifted, camera, config, confidence)

    monkeypatch.setattr(pipeline_module, "refine_shape", recording)
    world, frames = true_frames(steps=6)
    pipeline = PerceptionPipeline(TruthLifter(frames, scale=0.8), world.intrinsics, world.diver_limb_lengths(),
                                  shape_refinement="bones", bone_lengths_m=world.diver_bone_lengths())  # fmt: skip
    for joints, pixels, pose in frames:
        truth = joints + np.array([0.0, 0.0, 0.5])  # any placement: only the root-relative shape is used
        step = pipeline.push(pixels, dt=0.1, true_joints_3d=truth)
        np.testing.assert_allclose(shapes[-1], truth - truth[0], atol=1e-12)
        assert np.linalg.norm(step.solution.pnp.translation - pose.translation) < 0.01
    assert len(shapes) == len(frames)
    for _joints, pixels, _pose in frames:
        pipeline.push(pixels, dt=0.1, true_bones_3d=frames[0][0])
    assert len(shapes) == len(frames)


def test_the_pose_checks_turn_an_implausible_pose_into_no_measurement():
    """scale_range: a lifter's skeleton half the diver's size (s = 2) is not trusted; max_detection_residual: a
    pose that does not reproject onto the detections (shifted 150 px) is not either; without the checks the
    filter takes both. Plausible poses pass the checks."""
    from diverfollow.perception.pipeline import DETECTION_RESIDUAL, SCALE_RANGE

    world, frames = true_frames(steps=8)
    cases = [(0.5, 0.0, "scale"), (1.0, 150.0, "residual"), (1.0, 0.0, None)]
    for scale, shift, refused_by in cases:
        for checked in (True, False):
            pipeline = PerceptionPipeline(
                TruthLifter(frames, scale=scale), world.intrinsics, world.diver_limb_lengths(),
                max_detection_residual=DETECTION_RESIDUAL if checked else None,
                scale_range=SCALE_RANGE if checked else None,
            )  # fmt: skip
            accepted = [pipeline.push(pixels + shift, dt=0.1).filtered.accepted for _j, pixels, _p in frames]
            assert all(accepted) == (not checked or refused_by is None), (scale, shift, checked)
            assert any(accepted) == (not checked or refused_by is None), (scale, shift, checked)


def test_a_near_pose_fitted_to_the_divers_bones_is_not_refused_for_the_lifters_scale():
    """Within NEAR_EXEMPT_M the refined pose's depth comes from the diver's bone lengths and the detections, not from
    the lifter's scale: a lifter that made the diver 0.7 of his size (s = 1.43, outside SCALE_RANGE) still gives
    measurements at close range, at the true pose, where its unrefined pose is refused; farther away the scale
    check holds for refined poses too."""
    from diverfollow.perception.pipeline import DETECTION_RESIDUAL, NEAR_EXEMPT_M, SCALE_RANGE

    for scenario, refinement, expected in (("close", "bones", True), ("close", "none", False),
                                           ("medium", "bones", False)):  # fmt: skip
        world, frames = true_frames(steps=8, scenario=scenario)
        near = [np.linalg.norm(pose.translation) <= NEAR_EXEMPT_M for _j, _p, pose in frames]
        assert all(near) == (scenario == "close") and any(near) == (scenario == "close")
        pipeline = PerceptionPipeline(
            TruthLifter(frames, scale=0.7), world.intrinsics, world.diver_limb_lengths(),
            max_detection_residual=DETECTION_RESIDUAL, scale_range=SCALE_RANGE, shape_refinement=refinement,
            bone_lengths_m=world.diver_bone_lengths(),
        )  # fmt: skip
        steps = [(pipeline.push(pixels, dt=0.1), pose) for _j, pixels, pose in frames]
        assert all(step.filtered.accepted for step, _ in steps) == expected, (scenario, refinement)
        assert any(step.filtered.accepted for step, _ in steps) == expected, (scenario, refinement)
        for step, pose in steps:
            assert step.solution.scale == pytest.approx(1 / 0.7, rel=1e-6)  # the lifter's scale, reported either way
            if expected:
                assert np.linalg.norm(step.solution.pnp.translation - pose.translation) < 0.02
