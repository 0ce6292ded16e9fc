"""The online VideoPose5CH pipeline: per-frame 2D joints → filtered 6-DoF diver pose.

Per camera frame (paper steps 2–5, then the smoother):

0. with ``bone_bias_limbs`` (a detector's calibrated bias along the bones, beyond the
   paper) the detections are moved back by it
   (:func:`~diverfollow.perception.detector_noise.remove_bone_bias`), so that every later
   step sees joints the detector does not draw consistently inside the body;
1. the 2D joints (pixels) are normalised through the camera's K, missing joints are
   filled with their last seen position carried along by the found joints' mean image
   motion since (a joint missed while the vehicle turns moves with the body, not left
   where it was), and the frame is pushed into the streaming
   lifter, which returns root-relative 3D joints and refined 2D joints for this frame;
2. the 3D pose is scaled by the diver's known limb lengths (eqs 4–5) and re-expressed in
   its torso frame (eqs 6–13);
3. RANSAC PnP on (refined 2D, body-frame 3D) gives the torso pose in the camera frame,
   seeded with the previous valid solution (``points_2d="detector"`` uses the detector's
   own 2D instead, joints it missed left out: the VideoPose3D arm of the paper's Table 7,
   and the only choice for a 3D-only lifter); with ``shape_refinement="bones"`` (beyond
   the paper) the placed shape is then fitted to the diver's bone lengths and the detected
   2D (:mod:`~diverfollow.perception.shape_refinement`), and the torso pose is the fitted
   joints' own torso frame (the fit places them in the camera frame; a second RANSAC PnP of
   the fitted shape on the lifter's refined 2D measured worse at long range and cost 2–3 ms);
4. the Kalman smoother turns valid solutions into a filtered pose and predicts through
   frames without one — in the camera frame, or, given the camera's pose in a navigation
   frame (the vehicle's own INS/DVL estimate), in that frame, where the diver's motion is
   that of a swimmer and not also the vehicle's turns.

A frame with fewer than :data:`MIN_DETECTED_JOINTS` joints counts as no detection: the
lifter holds its last input and the filter coasts. After :data:`RESTART_AFTER_FRAMES` such
frames in a row the next detection starts a new track (lifter, PnP seed and filter
restart), so that the lifter does not mix the diver before the gap with the diver after it.
Everything is in the OpenCV camera frame of ``intrinsics``; the torso pose is R_cam_diver
with its origin at the Spine joint.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

from diverfollow.camera import CameraIntrinsics, normalise_pixels, pixels_from_normalised, project_to_pixels
from diverfollow.config import SCALE_CORRECTIONS, SHAPE_REFINEMENTS
from diverfollow.geometry import FloatArray, frame_to_world, world_to_frame
from diverfollow.perception.detector_noise import remove_bone_bias
from diverfollow.perception.kalman import (
    DiverPoseFilter,
    FilterConfig,
    FilteredPose,
    PoseMeasurement,
)
from diverfollow.perception.lifter_weights import load_lifter
from diverfollow.perception.pose_solver import (
    DiverPoseSolution,
    PnPResult,
    PoseSolver,
    solve_diver_pose,
    to_body_frame,
    with_bone_lengths,
)
from diverfollow.perception.shape_refinement import refine_shape
from diverfollow.perception.streaming import StreamingLifter, StreamingOutput
from diverfollow.skeleton import LIMBS, NUM_BONES, NUM_JOINTS

#: Fewer detected joints than this and the frame is treated as having no detection.
MIN_DETECTED_JOINTS = 8
#: The lifter weights shipped with the package (card: ``perception/weights/README.md``).
DEFAULT_LIFTER_WEIGHTS = Path(__file__).resolve().parent / "weights" / "videopose5ch_c256_w33333_10hz.pt"
#: Frames in a row without an accepted solution after which PnP's previous pose is dropped.
MAX_MISSES_WITH_PREVIOUS = 3
#: Frames in a row without a detection after which the next one starts a new track: the
#: lifter's 243-frame window would otherwise mix the held pose from before the gap with the
#: diver after it for seconds (measured: after a 4-s look-away in ``synthetic``, the scale
#: correction swung 1.3–4.7 and PnP jumped metres for 2.4 s before settling).
RESTART_AFTER_FRAMES = 3
#: A fresh pose must reproject onto the detected joints within this share of their box's
#: diagonal (median over joints; the pipeline's ``max_detection_residual`` as the modes run it):
#: a lifter misled by a partial view or stale joints gives no measurement, not a wrong one.
DETECTION_RESIDUAL = 0.1
#: The scale correction s a fresh pose may need (the pipeline's ``scale_range`` as the modes run it):
#: the lifter learnt metric divers, so a skeleton it made 25 % too small or large is not trusted — unless the
#: shape refinement fitted the pose to the diver's own bones within :data:`NEAR_EXEMPT_M`.
SCALE_RANGE = (0.8, 1.25)
#: A pose the shape refinement fitted nearer than this (m) is exempt from :data:`SCALE_RANGE`. That near,
#: the lifter, which saw few divers so close, shrinks a diver it otherwise gets right (station keeping at
#: 1.6–2 m: s 1.2–1.75, every pose refused and the track lost), and the fit to the diver's bones places him
#: anyway: `synthetic`, close / medium / long seeds 0–2, per-frame PnP error of the poses with s outside the
#: range, median 26.5 cm under 4 m (118 frames; 18.1 cm inside the range), 4.5 m beyond 8 m (85 frames: there a
#: scale out of range is a lifter that mixed the views before and after a gap, which no fit mends).
NEAR_EXEMPT_M = 4.0
#: Which 2D joints PnP takes: the lifter's refined 2D (the paper's) or the detector's.
POINTS_2D = ("refined", "detector")
#: 3D joints the pose solver takes: the lifter's, the true ones given by the caller (an
#: error-budget study: what the rest of the stack achieves with a perfect lifter), or the
#: lifter's with the true bone lengths (a perfect scale correction: ``true_bones_3d`` of push).
SHAPES_3D = ("lifter", "true", "true_scale")


class FrameLifter(Protocol):
    """What the pipeline needs of a lifter (:class:`~diverfollow.perception.streaming.StreamingLifter`)."""

    def reset(self) -> None: ...

    def push(self, keypoints_2d_normalised: ArrayLike | None) -> StreamingOutput: ...


class PipelineStep(NamedTuple):
    """One frame through the pipeline.

    ``filtered`` is the smoother's output (check ``filtered.valid``); ``solution`` is this
    frame's pose-solver result, None when the frame had no detection; ``lifted`` is the
    lifter's (16, 5) output (root-relative 3D in m, refined 2D normalised), None likewise.
    ``stage_ms`` is this frame's wall time per stage (ms): ``lifter`` (normalising, filling
    and the streaming lifter), ``pnp`` (scale correction, torso frame and RANSAC PnP; 0
    without a detection) and ``kalman`` (the smoother's update), for benchmarks.
    """

    filtered: FilteredPose
    solution: DiverPoseSolution | None
    lifted: np.ndarray | None
    stage_ms: dict[str, float]


class PerceptionPipeline:
    """2D joints per frame in, the diver's filtered torso pose in the camera frame out."""

    def __init__(
        self,
        lifter: FrameLifter,
        intrinsics: CameraIntrinsics,
        limb_lengths_m: ArrayLike,
        solver: PoseSolver | None = None,
        filter_config: FilterConfig | None = None,
        points_2d: str = "refined",
        scale_correction: str = "limbs",
        max_detection_residual: float | None = None,
        scale_range: tuple[float, float] | None = None,
        shape_refinement: str = "none",
        bone_lengths_m: ArrayLike | None = None,
        bone_bias_limbs: ArrayLike | None = None,
    ) -> None:
        self.bone_bias_limbs = None if bone_bias_limbs is None else _bone_bias(bone_bias_limbs)
        if shape_refinement not in SHAPE_REFINEMENTS:
            raise ValueError(f"shape_refinement must be one of {SHAPE_REFINEMENTS}, got {shape_refinement!r}")
        self.shape_refinement = shape_refinement
        self.bone_lengths_m = None if bone_lengths_m is None else _bone_lengths(bone_lengths_m)
        if scale_range is not None and not (0.0 < scale_range[0] <= 1.0 <= scale_range[1]):
            raise ValueError(f"scale_range must be (low, high) with 0 < low <= 1 <= high, or None, got {scale_range!r}")
        self.scale_range = scale_range
        if max_detection_residual is not None and not (0.0 < max_detection_residual < 1.0):
            raise ValueError(f"max_detection_residual must be in (0, 1) (a share of the detected joints' box "
                             f"diagonal) or None, got {max_detection_residual!r}")  # fmt: skip
        self.max_detection_residual = max_detection_residual
        if scale_correction not in SCALE_CORRECTIONS:
            raise ValueError(f"scale_correction must be one of {SCALE_CORRECTIONS}, got {scale_correction!r}")
        self.scale_correction = scale_correction
        if points_2d not in POINTS_2D:
            raise ValueError(f"points_2d must be one of {POINTS_2D}, got {points_2d!r}")
        if points_2d == "refined" and getattr(lifter, "out_features", 5) < 5:
            raise ValueError("points_2d='refined' needs a lifter with refined-2D outputs (out_features = 5); "
                             "a 3D-only lifter runs with points_2d='detector'")
        self.points_2d = points_2d
        self.lifter = lifter
        self.intrinsics = intrinsics
        self.solver = solver if solver is not None else PoseSolver(intrinsics)
        self.filter = DiverPoseFilter(filter_config)
        self.limb_lengths_m = _limb_lengths(limb_lengths_m)
        self._last_seen = np.full((NUM_JOINTS, 2), np.nan)
        # The last accepted PnP solution and its frame's camera pose (None without navigation).
        self._previous: tuple[PnPResult, tuple[FloatArray, FloatArray] | None] | None = None
        self._misses = 0
        self._frames_without_detection = 0

    @classmethod
    def from_weights(
        cls,
        intrinsics: CameraIntrinsics,
        limb_lengths_m: ArrayLike,
        camera_rate_hz: float,
        weights: str | Path = DEFAULT_LIFTER_WEIGHTS,
        filter_config: FilterConfig | None = None,
        points_2d: str = "refined",
        scale_correction: str = "limbs",
        max_detection_residual: float | None = None,
        scale_range: tuple[float, float] | None = None,
        shape_refinement: str = "none",
        bone_lengths_m: ArrayLike | None = None,
    ) -> PerceptionPipeline:
        """A pipeline around the streaming form of a trained lifter weights file.

        Raises :class:`~diverfollow.perception.lifter_weights.WeightsFileError` (a ValueError)
        naming the file when it is missing, corrupt, refused (not plain tensors and values) or
        was trained at another camera rate (see :func:`~diverfollow.perception.lifter_weights.load_lifter`).
        """
        lifter = StreamingLifter(load_lifter(weights, camera_rate_hz=camera_rate_hz))
        return cls(
            lifter, intrinsics, limb_lengths_m, filter_config=filter_config, points_2d=points_2d,
            scale_correction=scale_correction, max_detection_residual=max_detection_residual, scale_range=scale_range,
            shape_refinement=shape_refinement, bone_lengths_m=bone_lengths_m,
        )  # fmt: skip

    def reset(
        self, limb_lengths_m: ArrayLike | None = None, filter_config: FilterConfig | None = None,
        bone_lengths_m: ArrayLike | None = None, bone_bias_limbs: ArrayLike | None = None,
    ) -> None:  # fmt: skip
        """Start a new track (optionally for a diver with other limb or bone lengths, other filter parameters,
        or a detector with another bone bias: zeros for none)."""
        if bone_bias_limbs is not None:
            self.bone_bias_limbs = _bone_bias(bone_bias_limbs)
        if limb_lengths_m is not None:
            self.limb_lengths_m = _limb_lengths(limb_lengths_m)
        if bone_lengths_m is not None:
            self.bone_lengths_m = _bone_lengths(bone_lengths_m)
        if filter_config is not None:
            self.filter = DiverPoseFilter(filter_config)
        self._new_track()

    def _new_track(self) -> None:
        self.lifter.reset()
        self.filter.reset()
        self._last_seen[:] = np.nan
        self._previous = None
        self._misses = 0
        self._frames_without_detection = 0

    def push(
        self,
        keypoints_px: ArrayLike | None,
        dt: float,
        camera_pose: tuple[FloatArray, FloatArray] | None = None,
        true_joints_3d: ArrayLike | None = None,
        true_bones_3d: ArrayLike | None = None,
        keypoint_confidence: ArrayLike | None = None,
    ) -> PipelineStep:
        """Process one camera frame.

        Args:
            keypoints_px: (16, 2) detected joints in pixels, NaN for joints not found, or
                None when the detector found no diver.
            dt: time since the previous frame (s).
            camera_pose: (R_nav_cam, p_nav_cam), the camera's pose in a navigation frame at
                this frame, to filter there; ``filtered`` is then in that frame. None: the
                filter runs in the camera frame (a fixed camera, or no navigation).
            true_joints_3d: (16, 3) true joints (m, camera frame) to give the pose solver, and
                the shape refinement where it runs, instead of the lifter's 3D (``shape_3d="true"``
                of the caller); the lifter still runs (its state, its refined 2D).
            true_bones_3d: (16, 3) true joints (m) whose bone lengths the lifter's 3D takes,
                its bone directions kept (:func:`~diverfollow.perception.pose_solver.with_bone_lengths`;
                ``shape_3d="true_scale"``: the scale correction made perfect); excludes
                ``true_joints_3d``.
            keypoint_confidence: (16,) the detector's per-joint confidence in [0, 1], which
                weights each joint's 2D in the shape refinement (``shape_refinement="bones"``;
                ignored otherwise); None: every found joint alike.
        """
        if true_joints_3d is not None and true_bones_3d is not None:
            raise ValueError("true_joints_3d and true_bones_3d exclude each other (pass at most one)")
        started = time.perf_counter()
        detected = self._detected(keypoints_px)
        if detected is not None and self.bone_bias_limbs is not None and np.any(self.bone_bias_limbs):
            detected = remove_bone_bias(detected[None], self.bone_bias_limbs)[0]
        if detected is not None and self._frames_without_detection >= RESTART_AFTER_FRAMES:
            self._new_track()
        self._frames_without_detection = 0 if detected is not None else self._frames_without_detection + 1
        if detected is None:
            self.lifter.push(None)
            lifted_at = time.perf_counter()
            filtered = self.filter.update(None, dt)
            self._track_previous(None, False, camera_pose)
            stage_ms = _stage_ms(started, lifted_at, lifted_at, time.perf_counter())
            return PipelineStep(filtered, None, None, stage_ms)
        found = np.all(np.isfinite(detected), axis=1)
        # Joints missed now keep their last place, moved by the mean image motion of the joints found in
        # both frames: the diver's image can sweep 100+ px a frame while the vehicle turns.
        both = found & np.all(np.isfinite(self._last_seen), axis=1)
        if both.any():
            self._last_seen[~found] += (detected[both] - self._last_seen[both]).mean(axis=0)
        self._last_seen[found] = detected[found]
        filled = np.where(found[:, None], detected, self._last_seen)
        # Joints never seen in this track take the mean of the others (the lifter needs all 16).
        unseen = ~np.all(np.isfinite(filled), axis=1)
        filled[unseen] = filled[~unseen].mean(axis=0)
        lifted = self.lifter.push(normalise_pixels(filled, self.intrinsics)).pose
        lifted_at = time.perf_counter()
        joints_3d: np.ndarray = lifted[:, 0:3]
        if true_joints_3d is not None:
            truth = np.asarray(true_joints_3d, dtype=np.float64)
            if truth.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(truth)):
                raise ValueError(f"true_joints_3d must be ({NUM_JOINTS}, 3) finite joints (m), got shape {truth.shape}")
            joints_3d = truth - truth[0]
        elif true_bones_3d is not None:
            joints_3d = with_bone_lengths(joints_3d, true_bones_3d)
        # "detected": NaN rows (missed joints) are left out of PnP.
        points_px = pixels_from_normalised(lifted[:, 3:5], self.intrinsics) if self.points_2d == "refined" else detected
        previous = self._previous_now(camera_pose)
        solution = solve_diver_pose(
            self.solver, joints_3d, points_px, self.limb_lengths_m, previous=previous,
            correct_scale=self.scale_correction == "limbs",
        )  # fmt: skip
        pnp_own = solution.pnp  # PnP's seed and jump reference: its own solution, not the refined pose
        fitted = False
        if self.shape_refinement == "bones" and true_bones_3d is None:
            # With the true joints, the refinement's shape (its start's and its bone directions') is the true one:
            # the refined stack with a perfect lifter, the floor its detector noise and fit set.
            shape = joints_3d if true_joints_3d is not None else np.asarray(lifted[:, 0:3], np.float64)
            refined = self._refined(solution, shape, detected, keypoint_confidence)
            fitted, solution = refined is not solution, refined
        solved_at = time.perf_counter()
        measurement = None
        if solution.pnp.valid:
            measurement = PoseMeasurement(solution.pnp.rotation, solution.pnp.translation)
            if camera_pose is not None:
                R_nav_cam, p_nav_cam = camera_pose
                measurement = PoseMeasurement(
                    R_nav_cam @ solution.pnp.rotation, R_nav_cam @ solution.pnp.translation + p_nav_cam,
                    R_nav_cam, p_nav_cam,
                )  # fmt: skip
        if measurement is not None and not self._explains_detection(solution, detected, fitted):
            measurement = None
        filtered = self.filter.update(measurement, dt)
        self._track_previous(pnp_own, filtered.accepted, camera_pose)
        return PipelineStep(filtered, solution, lifted, _stage_ms(started, lifted_at, solved_at, time.perf_counter()))

    def _refined(
        self, solution: DiverPoseSolution, lifted_3d: FloatArray, detected: FloatArray,
        confidence: ArrayLike | None = None,
    ) -> DiverPoseSolution:  # fmt: skip
        """``solution`` with its shape fitted to the bone lengths and the detected 2D, posed by the fitted joints.

        The fitted joints lie in the camera frame, so their torso frame (eqs 6–13) is the
        pose: no second PnP. On the held-out error-budget frames of ``synthetic`` (seeds
        100–102, 3 episodes each, filtered translation / orientation error; docs/benchmarks.md)
        a RANSAC PnP of the fitted shape on the lifter's refined 2D gave long 48.3 cm / 11.3°,
        medium 20.1 / 9.1, close 15.1 / 9.4, the fitted joints' own frame 37.4 / 10.0,
        21.5 / 9.4, 15.1 / 9.8, 2–3 ms a frame sooner. The paper's solution stays where the
        fit is not valid; ``inliers`` are the joints the fit saw, ``reprojection_rms_px`` its
        RMS. The returned ``scale`` is the paper's scale correction of the lifted shape (the
        fitted one needs none): the check of ``scale_range`` judges the lifter, as without the fit.
        """
        if not solution.pnp.valid:
            return solution
        if self.bone_lengths_m is None:
            raise ValueError("shape_refinement 'bones' needs the diver's bone lengths: pass bone_lengths_m to the "
                             "pipeline or to reset()")  # fmt: skip
        pnp = solution.pnp
        placed = solution.joints_body @ pnp.rotation.T + pnp.translation
        fitted = refine_shape(placed, detected, self.bone_lengths_m, lifted_3d, self.intrinsics,
                              confidence=confidence)  # fmt: skip
        if not fitted.valid:
            return solution
        body = to_body_frame(fitted.joints_camera)
        seen = np.all(np.isfinite(detected), axis=1)
        posed = PnPResult(body.frame.rotation, body.frame.origin, seen, fitted.reprojection_rms_px, True, "")
        return DiverPoseSolution(posed, solution.scale, body.joints_body)

    def _explains_detection(self, solution: DiverPoseSolution, detected: FloatArray, fitted: bool = False) -> bool:
        """Whether a valid PnP pose is plausible for the detection (always, without the two checks' settings).

        ``scale_range``: the scale correction s (eqs 4–5) must lie in it. The lifter learnt
        metric divers, so s far from 1 means its 3D is not to be trusted (a temporal window
        that mixes the pose before a gap with the one after it shrinks the skeleton, and
        the pose then lands metres too far along the ray, where the reprojection check
        below cannot see it). Not checked for a pose the shape refinement ``fitted``
        within :data:`NEAR_EXEMPT_M`: its joints have the diver's own
        bone lengths, and there the lifter's scale strays for a diver it otherwise gets
        right (the constant's measurements).

        ``max_detection_residual``: PnP fits the lifter's 3D to its own refined 2D, so a lifter misled by a
        partial view or stale filled-in joints can give a self-consistent pose far from the
        image. The check: the median distance (px) between the pose's reprojected body
        joints and the joints the detector found is at most ``max_detection_residual`` ×
        the diagonal of the found joints' box, or the solver's inlier threshold if larger.
        """
        near = fitted and float(np.linalg.norm(solution.pnp.translation)) <= NEAR_EXEMPT_M
        if self.scale_range is not None and not near \
                and not (self.scale_range[0] <= solution.scale <= self.scale_range[1]):  # fmt: skip
            return False
        if self.max_detection_residual is None:
            return True
        found = np.all(np.isfinite(detected), axis=1)
        pnp = solution.pnp
        reprojected = project_to_pixels(solution.joints_body @ pnp.rotation.T + pnp.translation, self.intrinsics)
        residual = np.linalg.norm(reprojected[found] - detected[found], axis=1)
        if not np.all(np.isfinite(residual)):
            return False
        extent = float(np.linalg.norm(detected[found].max(axis=0) - detected[found].min(axis=0)))
        limit = max(self.max_detection_residual * extent, self.solver.reprojection_threshold_px)
        return bool(np.median(residual) <= limit)

    def _track_previous(
        self, pnp: PnPResult | None, accepted: bool, camera_pose: tuple[FloatArray, FloatArray] | None
    ) -> None:
        """Keep PnP's own solution of the last frame the filter accepted as its seed and jump reference, with
        that frame's camera pose.

        PnP's own, not the refined pose the filter got: the two estimators sit apart by their
        biases (the paper's PnP puts the diver some 5 % too far), so a refined reference made
        PnP's next solution look like a jump and seeded it off its own solution (measured: fewer
        valid frames, a lower coverage, docs/benchmarks.md 2026-12-24).

        After ``MAX_MISSES_WITH_PREVIOUS`` frames in a row without an accepted solution it
        is dropped, so that a wrong reference (a bad first solution, a diver who moved
        while unseen) cannot lock every later solution out as a jump.
        """
        if accepted and pnp is not None:
            then = None if camera_pose is None else (np.array(camera_pose[0], np.float64),
                                                     np.array(camera_pose[1], np.float64))  # a copy  # fmt: skip
            self._previous, self._misses = (pnp, then), 0
            return
        self._misses += 1
        if self._misses >= MAX_MISSES_WITH_PREVIOUS:
            self._previous = None

    def _previous_now(self, camera_pose: tuple[FloatArray, FloatArray] | None) -> PnPResult | None:
        """The kept solution in this frame's camera frame: the camera's own motion since then taken out.

        PnP's seed and jump test compare poses in the camera frame; a camera that turned
        (the follower's turn, a search sweep) moves the diver there though the diver stayed
        put (a 30° yaw at 5.5 m: 2.8 m, past the 2 m jump limit). With both frames' camera
        poses in the navigation frame, the kept pose is carried through it; without them it
        is used as it is.
        """
        if self._previous is None:
            return None
        previous, then = self._previous
        if then is None or camera_pose is None or not previous.valid:
            return previous
        (R_then, p_then), (R_now, p_now) = then, camera_pose
        rotation = np.asarray(R_now, np.float64).T @ np.asarray(R_then, np.float64) @ previous.rotation
        translation = world_to_frame(frame_to_world(previous.translation, R_then, p_then), R_now, p_now)
        return previous._replace(rotation=rotation, translation=translation)

    @staticmethod
    def _detected(keypoints_px: ArrayLike | None) -> FloatArray | None:
        if keypoints_px is None:
            return None
        points = np.asarray(keypoints_px, dtype=np.float64)
        if points.shape != (NUM_JOINTS, 2):
            raise ValueError(
                f"keypoints_px must have shape ({NUM_JOINTS}, 2) pixels (NaN: not found), got {points.shape}"
            )
        if int(np.count_nonzero(np.all(np.isfinite(points), axis=1))) < MIN_DETECTED_JOINTS:
            return None
        return points


def _lengths(values: ArrayLike, name: str, count: int, unit: str) -> FloatArray:
    """``values`` as ``count`` positive finite lengths, or ValueError naming ``name``."""
    lengths = np.asarray(values, dtype=np.float64)
    if lengths.shape != (count,) or not np.all(np.isfinite(lengths)) or np.any(lengths <= 0):
        raise ValueError(f"{name} must be {count} positive lengths ({unit}), got {values!r}")
    return lengths


def _limb_lengths(values: ArrayLike) -> FloatArray:
    return _lengths(values, "limb_lengths_m", len(LIMBS), "m")


def _bone_bias(values: ArrayLike) -> FloatArray:
    """``values`` as a detector's (16,) bias along the bones, or ValueError (checked as remove_bone_bias does)."""
    bias = np.array(values, dtype=np.float64)
    remove_bone_bias(np.zeros((1, NUM_JOINTS, 2)), bias)
    return bias


def _bone_lengths(values: ArrayLike) -> FloatArray:
    return _lengths(values, "bone_lengths_m", NUM_BONES, "m, skeleton.bone_lengths order")


def _stage_ms(started: float, lifted: float, solved: float, filtered: float) -> dict[str, float]:
    """:attr:`PipelineStep.stage_ms` from the ``time.perf_counter`` marks of one frame (s)."""
    return {"lifter": 1e3 * (lifted - started), "pnp": 1e3 * (solved - lifted), "kalman": 1e3 * (filtered - solved)}
