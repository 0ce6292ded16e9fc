"""The pixel path: one RGB camera frame → diver box → 16 2D joints → the VideoPose5CH pipeline.

Per camera frame (the ``full`` perception mode, DESIGN "The observation an agent sees"):

1. the :class:`~diverfollow.perception.crop_tracker.CropTracker` gives the box to crop —
   from the previous frame's confident joints while it tracks, otherwise from the
   whole-frame :class:`~diverfollow.perception.localiser.Localiser` (acquisition and
   re-acquisition); no box means no diver in this frame;
2. a :class:`~diverfollow.perception.keypoint_detector.KeypointDetector` (ours, run by onnxruntime,
   or any ONNX heatmap model) finds the 16 joints in that box with a confidence each;
   joints below its threshold, and joints placed outside the image (a detector cannot
   have seen them), are *missing* (NaN rows). A heatmap detector's crop is turned with the
   diver's roll (:mod:`~diverfollow.perception.crop_orientation`: the angle followed from
   its own joints, and on a new track the best of several turns); a plug-in detector with
   only ``detect(frame, box)`` gets upright crops;
3. :class:`~diverfollow.perception.pipeline.PerceptionPipeline` lifts, scales, builds the
   torso frame, solves RANSAC PnP and filters (in a navigation frame when given the
   camera's pose there).

What keeps a wrong estimate out: no box (empty frame, murky water, diver out of view) →
the detector is not run and the filter coasts; fewer than
:data:`~diverfollow.perception.pipeline.MIN_DETECTED_JOINTS` confident joints → no
detection; PnP's inlier, RMS, depth and jump checks → no measurement; the Kalman gate →
no update. In each case the frame's estimate is flagged invalid; the tracker goes back to
the localiser when too few joints were confident, or after
``CropTrackerConfig.max_unconfirmed_frames`` frames in a row without an accepted measurement
(a box on empty water keeps itself alive on the detector's joints alone). After
:data:`~diverfollow.perception.pipeline.RESTART_AFTER_FRAMES` frames without a detection
the pipeline starts a new track with the next one, so that the lifter does not mix the
diver before and after the gap; so does a box from the localiser that does not overlap the
previous frame's crop (the track had followed something else, or the view swung: the
lifter's window and the filter hold what was seen there, not this diver). When there is no
track and the localiser finds no diver, the box is where the still-valid estimate puts the
last accepted pose's joints (``prediction``): the localiser misses some close side views.

Everything here is deterministic: the networks run in eval mode, and the same frames give
the same estimates. ``stage_ms`` times each stage of the frame (ms) for reports and
:mod:`diverfollow.bench`.

Weights: the shipped detector and localiser are the single ``detector_*.pt`` and
``localiser_*.pt`` in ``perception/weights/`` (:func:`shipped_weights`); a path overrides
either, and ``detector_backend="onnx"`` with ``detector_onnx`` runs a user's own ONNX model.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.camera import CameraIntrinsics, project_to_pixels
from diverfollow.geometry import FloatArray, world_to_frame
from diverfollow.perception.crop_orientation import CropOrientation, CropOrientationConfig
from diverfollow.perception.crop_tracker import BoxSource, CropTracker, CropTrackerConfig, FrameLocaliser
from diverfollow.perception.kalman import FilterConfig, FilteredPose
from diverfollow.perception.keypoint_detector import (
    HeatmapKeypointDetector,
    KeypointDetection,
    KeypointDetector,
    OnnxKeypointDetector,
    TorchKeypointDetector,
)
from diverfollow.perception.localiser import Localiser, LocatedDiver, box_iou
from diverfollow.perception.pipeline import (
    DEFAULT_LIFTER_WEIGHTS,
    DETECTION_RESIDUAL,
    MIN_DETECTED_JOINTS,
    SCALE_RANGE,
    PerceptionPipeline,
    PipelineStep,
)

__all__ = [
    "DETECTION_RESIDUAL",
    "FEATURELESS_RANGE",
    "DETECTOR_BACKENDS",
    "SCALE_RANGE",
    "STAGES",
    "WEIGHTS_DIR",
    "FullPipeline",
    "FullStep",
    "make_detector",
    "make_localiser",
    "shipped_weights",
]

#: Where the shipped weights live (their cards beside them).
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
#: Which keypoint network runs: "torch", our weights file (a PyTorch HeatmapNet, run by onnxruntime:
#: ``TorchKeypointDetector``'s default engine), or "onnx", a user's ONNX model in onnxruntime.
DETECTOR_BACKENDS: tuple[str, ...] = ("torch", "onnx")
#: A frame whose intensities all lie within this many levels of each other (a dark or saturated
#: blackout, a lens cap) shows no diver: neither the localiser nor the detector runs on it. A
#: learned detector still puts joints over its threshold on such a uniform crop (the stage-4
#: one: 8 of 16, as many as a detection needs), and nothing it could find there is a diver.
FEATURELESS_RANGE = 2
#: The stages :attr:`FullStep.stage_ms` times, in the order they run (``render`` is the env's).
STAGES: tuple[str, ...] = ("tracker", "localiser", "detector", "lifter", "pnp", "kalman")
_TRAIN_COMMANDS = {
    "detector": "python -m diverfollow.perception.train_detector",
    "localiser": "python -m diverfollow.perception.train_localiser",
}


def shipped_weights(kind: str) -> Path:
    """The shipped weights file of ``kind`` ("detector" or "localiser"): the one ``<kind>_*.pt`` in :data:`WEIGHTS_DIR`.

    Raises:
        FileNotFoundError: none is shipped, or several are (one line: what to pass instead).
    """
    if kind not in _TRAIN_COMMANDS:
        raise ValueError(f"kind must be one of {tuple(_TRAIN_COMMANDS)}, got {kind!r}")
    found = sorted(WEIGHTS_DIR.glob(f"{kind}_*.pt"))
    if len(found) != 1:
        what = "no" if not found else f"{len(found)} ({', '.join(p.name for p in found)})"
        raise FileNotFoundError(
            f"perception 'full' needs {kind} weights, and {what} {kind}_*.pt files are shipped in {WEIGHTS_DIR}; "
            f"train them with {_TRAIN_COMMANDS[kind]} or pass the {kind} weights path"
        )
    return found[0]


class FullStep(NamedTuple):
    """One camera frame through the pixel path.

    Attributes:
        pipeline: the lifter-to-filter step (``pipeline.filtered`` is the estimate).
        box_px: (x0, y0, x1, y1) the box the detector cropped (frame px), None when no diver was seen.
        box_source: where the box came from: "track", "localiser", "prediction" (the estimate's, when
            neither had one) or "none".
        detection: the detector's answer on that box, None when it did not run.
        joints_found: joints passed to the pipeline (confident and inside the image).
        tracker_state: the crop tracker's state after this frame ("tracking", "acquiring", "lost").
        crop_rotation_rad: the angle the detector's crop was turned by (0 when it did not run).
        stage_ms: this frame's wall time per stage of :data:`STAGES` (ms; 0 for a stage that did not run).
    """

    pipeline: PipelineStep
    box_px: FloatArray | None
    box_source: str
    detection: KeypointDetection | None
    joints_found: int
    tracker_state: str
    crop_rotation_rad: float
    stage_ms: dict[str, float]


class _TimedLocaliser:
    """The localiser with the time of its calls kept: the tracker decides when to call it."""

    def __init__(self, localiser: FrameLocaliser) -> None:
        self.localiser = localiser
        self.elapsed_ms = 0.0

    def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
        started = time.perf_counter()
        try:
            return self.localiser.locate(frame_rgb)
        finally:
            self.elapsed_ms += 1e3 * (time.perf_counter() - started)


def _inside_image(points_px: FloatArray, width: int, height: int) -> NDArray[np.bool_]:
    """(16,) whether each joint lies inside a ``width × height`` image (pixel edges [−½, W − ½] × [−½, H − ½])."""
    u, v = points_px[:, 0], points_px[:, 1]
    return (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)


class FullPipeline:
    """RGB camera frames in, the diver's filtered torso pose out (module docstring).

    Args:
        detector: the keypoint detector (:class:`~diverfollow.perception.keypoint_detector.KeypointDetector`).
        localiser: the whole-frame person localiser (:class:`~diverfollow.perception.localiser.Localiser`,
            or any object with ``locate(frame) -> LocatedDiver | None``).
        pipeline: the lifter → PnP → Kalman pipeline of the camera the frames come from.
        tracker_config: the crop tracker's settings (default: its own).
        orientation_config: how the detector's crop turns with the diver's roll (default: its own;
            only a :class:`~diverfollow.perception.keypoint_detector.HeatmapKeypointDetector` turns crops).
    """

    def __init__(
        self,
        detector: KeypointDetector,
        localiser: FrameLocaliser,
        pipeline: PerceptionPipeline,
        tracker_config: CropTrackerConfig | None = None,
        orientation_config: CropOrientationConfig | None = None,
    ) -> None:
        if not isinstance(detector, KeypointDetector):
            raise ValueError(f"detector must be a KeypointDetector (name, min_confidence, detect), "
                             f"got {type(detector).__name__}")  # fmt: skip
        self.detector = detector
        self.pipeline = pipeline
        self._localiser = _TimedLocaliser(localiser)
        self.tracker = CropTracker(self._localiser, tracker_config)
        self.orientation = CropOrientation(orientation_config)
        self._last_box: FloatArray | None = None  # the previous frame's crop
        # The filter's valid estimate after the last frame with that frame's camera pose, and the body-frame joints
        # of the last accepted pose: where the diver should be when neither the track nor the localiser has a box.
        self._estimate: tuple[FilteredPose, tuple[FloatArray, FloatArray] | None] | None = None
        self._joints_body: FloatArray | None = None

    @property
    def localiser(self) -> FrameLocaliser:
        return self._localiser.localiser

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.pipeline.intrinsics

    @classmethod
    def from_weights(
        cls,
        intrinsics: CameraIntrinsics,
        limb_lengths_m: ArrayLike,
        camera_rate_hz: float,
        detector_weights: str | Path | None = None,
        localiser_weights: str | Path | None = None,
        detector_backend: str = "torch",
        detector_onnx: str | Path | None = None,
        lifter_weights: str | Path = DEFAULT_LIFTER_WEIGHTS,
        filter_config: FilterConfig | None = None,
        scale_correction: str = "limbs",
        num_threads: int | None = None,
        shape_refinement: str = "none",
        bone_lengths_m: ArrayLike | None = None,
    ) -> FullPipeline:
        """The pixel path built from weights files.

        Args:
            intrinsics: the camera the frames come from.
            limb_lengths_m: (8,) the diver's measured limb lengths (m), for the scale correction.
            camera_rate_hz: the camera's frame rate; the lifter must have been trained at it.
            detector_weights: our keypoint detector's weights (default: :func:`shipped_weights`;
                unused with ``detector_backend="onnx"``).
            localiser_weights: the localiser's weights (default: the shipped one).
            detector_backend: "torch" (our weights file) or "onnx" (``detector_onnx`` in onnxruntime).
            detector_onnx: the ONNX heatmap model (required with ``detector_backend="onnx"``).
            lifter_weights: the lifter's weights.
            filter_config: Kalman parameters.
            scale_correction: "limbs" (paper eqs 4–5) or "none".
            num_threads: CPU threads for the networks (None: the libraries' settings; onnxruntime: the cores
                the process may run on).
            shape_refinement: "none" (the paper's) or "bones", which needs ``bone_lengths_m``,
                the diver's 15 bone lengths (:class:`~diverfollow.perception.pipeline.PerceptionPipeline`).

        Raises:
            ValueError: a bad backend choice or an unusable weights or ONNX file (one line;
                :class:`~diverfollow.perception.lifter_weights.WeightsFileError` for weights files).
            FileNotFoundError: no weights given and none shipped.
            ImportError: the ONNX backend without onnxruntime installed (says how to install it).
        """
        detector = make_detector(detector_weights, detector_backend, detector_onnx, num_threads)
        localiser = make_localiser(localiser_weights, num_threads)
        pipeline = PerceptionPipeline.from_weights(
            intrinsics, limb_lengths_m, camera_rate_hz, lifter_weights, filter_config=filter_config,
            scale_correction=scale_correction, max_detection_residual=DETECTION_RESIDUAL, scale_range=SCALE_RANGE,
            shape_refinement=shape_refinement, bone_lengths_m=bone_lengths_m,
        )  # fmt: skip
        return cls(detector, localiser, pipeline)

    def reset(
        self, limb_lengths_m: ArrayLike | None = None, filter_config: FilterConfig | None = None,
        bone_lengths_m: ArrayLike | None = None, orientation_config: CropOrientationConfig | None = None,
        bone_bias_limbs: ArrayLike | None = None,
    ) -> None:  # fmt: skip
        """Start a new track: the tracker forgets its box and angle, the pipeline its history (optionally new diver,
        filter, crop orientation settings, the detector's bone bias: :meth:`PerceptionPipeline.reset`)."""
        self.tracker.reset()
        self._last_box = None
        self._estimate = self._joints_body = None
        if orientation_config is not None:
            self.orientation.config = orientation_config
        self.orientation.reset()
        self.pipeline.reset(limb_lengths_m, filter_config, bone_lengths_m, bone_bias_limbs)

    def _remember(self, step: PipelineStep, camera_pose: tuple[FloatArray, FloatArray] | None) -> None:
        """Keep the valid estimate with this frame's camera pose (a copy) and an accepted pose's body-frame joints."""
        pose = None
        if camera_pose is not None:
            pose = (np.array(camera_pose[0], dtype=np.float64), np.array(camera_pose[1], dtype=np.float64))
        self._estimate = (step.filtered, pose) if step.filtered.valid else None
        if step.filtered.accepted and step.solution is not None and step.solution.pnp.valid:
            self._joints_body = np.array(step.solution.joints_body, dtype=np.float64)

    def _predicted_box(self, dt: float, camera_pose: tuple[FloatArray, FloatArray] | None) -> FloatArray | None:
        """The box (frame px) of the diver's joints where the valid estimate puts him after ``dt``, or None.

        The localiser misses a diver seen side-on at close range with his legs cut off by the
        image edge (`full` Table 2, `close` seed 0: 5 s without a box at 2.2–2.7 m, the episode
        lost); the estimate, still valid for ``max_coast_s``, knows where he is. The last
        accepted pose's joints are placed at the estimate moved on by its velocity (ignoring the
        camera's own motion since the last frame) and projected; their box is grown by the
        tracker's margin.
        """
        if self._estimate is None or self._joints_body is None:
            return None
        f, camera_pose = self._estimate
        rotation, translation, velocity = f.rotation, f.translation, f.velocity
        if camera_pose is not None:  # the filter's frame is the navigation frame: into that frame's camera
            R_nav_cam, p_nav_cam = camera_pose
            rotation, velocity = R_nav_cam.T @ rotation, R_nav_cam.T @ velocity
            translation = world_to_frame(translation, R_nav_cam, p_nav_cam)
        joints = self._joints_body @ rotation.T + translation + velocity * float(dt)
        if np.any(joints[:, 2] <= 0.1):
            return None
        points = project_to_pixels(joints, self.intrinsics)
        if not np.all(np.isfinite(points)):
            return None
        low, high = points.min(axis=0), points.max(axis=0)
        grow = self.tracker.config.margin * float(np.max(high - low))
        return np.concatenate([low - grow, high + grow])

    def _moved_elsewhere(self, box: FloatArray) -> bool:
        """Whether a localiser's ``box`` shares no pixel with the previous frame's crop (none: not elsewhere)."""
        return self._last_box is not None and float(box_iou(box, self._last_box)) <= 0.0

    def _detect(self, frame: NDArray[np.uint8], box: FloatArray) -> tuple[KeypointDetection, float]:
        """The detection on ``box`` and the crop rotation it was found at (:mod:`.crop_orientation`)."""
        if not isinstance(self.detector, HeatmapKeypointDetector):
            return self.detector.detect(frame, box), 0.0
        turns = self.orientation.candidates(new_track=self.tracker.source is BoxSource.LOCALISER)
        found = self.detector.detect_batch([frame] * len(turns), [box] * len(turns), turns)
        best = self.orientation.choose(found) if len(found) > 1 else 0
        return found[best], turns[best]

    def push(
        self, frame_rgb: NDArray[np.uint8], dt: float, camera_pose: tuple[FloatArray, FloatArray] | None = None
    ) -> FullStep:
        """Process one camera frame.

        Args:
            frame_rgb: (H, W, 3) uint8 RGB frame of the pipeline's camera.
            dt: time since the previous frame (s).
            camera_pose: (R_nav_cam, p_nav_cam), as :meth:`PerceptionPipeline.push`.
        """
        frame = np.asarray(frame_rgb)
        width, height = self.intrinsics.width, self.intrinsics.height
        if frame.dtype != np.uint8 or frame.shape != (height, width, 3):
            raise ValueError(f"frame_rgb must be a ({height}, {width}, 3) uint8 RGB image of the pipeline's camera, "
                             f"got {frame.shape} {frame.dtype}")  # fmt: skip
        self._localiser.elapsed_ms = 0.0
        started = time.perf_counter()
        featureless = int(frame.max()) - int(frame.min()) <= FEATURELESS_RANGE
        predicted = None if featureless or self.tracker.has_track else self._predicted_box(dt, camera_pose)
        box = None if featureless else self.tracker.box_for(frame, predicted)
        boxed = time.perf_counter()
        source = BoxSource.NONE.value if featureless else self.tracker.source.value
        if box is not None and source == BoxSource.LOCALISER.value and self._moved_elsewhere(box):
            self.pipeline.reset()
        self._last_box = None if box is None else np.array(box, dtype=np.float64)
        detection: KeypointDetection | None = None
        keypoints: FloatArray | None = None
        found = 0
        turn = 0.0
        if box is not None:
            detection, turn = self._detect(frame, box)
            self.orientation.update(detection, turn)
            usable = ~np.asarray(detection.missing, dtype=bool) & _inside_image(detection.keypoints_px, width, height)
            found = int(np.count_nonzero(usable))
            keypoints = np.where(usable[:, None], detection.keypoints_px, np.nan)
        detected = time.perf_counter()
        state = self.tracker.update(detection)
        tracked = time.perf_counter()
        if found < MIN_DETECTED_JOINTS:
            keypoints = None
        confidence = None if detection is None else np.clip(
            np.nan_to_num(np.asarray(detection.confidence, dtype=np.float64)), 0.0, 1.0)  # a plug-in's scale too
        step = self.pipeline.push(keypoints, dt, camera_pose=camera_pose, keypoint_confidence=confidence)
        self.tracker.confirm(step.filtered.accepted)
        self._remember(step, camera_pose)
        localiser_ms = self._localiser.elapsed_ms
        stage_ms = {
            "tracker": 1e3 * ((boxed - started) + (tracked - detected)) - localiser_ms,
            "localiser": localiser_ms,
            "detector": 1e3 * (detected - boxed),
            **step.stage_ms,
        }
        return FullStep(step, box, source, detection, found, state.value, turn, stage_ms)

    def no_frame(self, dt: float, camera_pose: tuple[FloatArray, FloatArray] | None = None) -> PipelineStep:
        """A camera frame that did not arrive: the tracker keeps its state; lifter and filter see no detection.

        It counts as a frame without a detection (towards the pipeline's new track after
        :data:`~diverfollow.perception.pipeline.RESTART_AFTER_FRAMES`). Arguments as :meth:`push`.
        """
        step = self.pipeline.push(None, dt, camera_pose=camera_pose)
        self._remember(step, camera_pose)
        return step


def make_detector(
    weights: str | Path | None = None,
    backend: str = "torch",
    onnx_path: str | Path | None = None,
    num_threads: int | None = None,
) -> KeypointDetector:
    """The keypoint detector of a backend choice (arguments as :meth:`FullPipeline.from_weights`)."""
    if backend not in DETECTOR_BACKENDS:
        raise ValueError(f"detector_backend must be one of {DETECTOR_BACKENDS}, got {backend!r}")
    if backend == "onnx":
        if onnx_path is None:
            raise ValueError("detector_backend 'onnx' needs detector_onnx, the path of the ONNX heatmap model")
        if weights is not None:
            raise ValueError("detector_weights and detector_backend 'onnx' exclude each other: the ONNX model "
                             "is the detector")  # fmt: skip
        return OnnxKeypointDetector(onnx_path, num_threads=num_threads)
    if onnx_path is not None:
        raise ValueError(f"detector_onnx {str(onnx_path)!r} needs detector_backend 'onnx', got 'torch'")
    return TorchKeypointDetector.from_weights(weights if weights is not None else shipped_weights("detector"),
                                              num_threads=num_threads)  # fmt: skip


def make_localiser(weights: str | Path | None = None, num_threads: int | None = None) -> Localiser:
    """The person localiser of a weights file (None: the shipped one, :func:`shipped_weights`)."""
    return Localiser.from_weights(weights if weights is not None else shipped_weights("localiser"), num_threads)
