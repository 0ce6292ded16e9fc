"""The perception seam of the environments: what turns the world into a diver estimate.

Modes (DESIGN.md, "The observation an agent sees"):

* ``oracle`` — the true relative pose of what the camera can see (:func:`sees_diver`:
  enough joints in the image, the diver within the water's visibility range);
* ``synthetic`` — the true 2D joints through a detector-noise model, then the whole
  VideoPose5CH stack (streaming lifter → scale → torso frame → RANSAC PnP → Kalman);
  beyond the visibility range the detector finds nothing;
* ``noise`` — the true pose corrupted by an error model fitted to measured ``synthetic``
  errors (:mod:`diverfollow.perception.error_model`): the stack's statistics at the cost
  of the oracle;
* ``full`` — the rendered onboard frame through the crop tracker / person localiser and
  the learned 2D keypoint detector, then the same stack
  (:mod:`diverfollow.perception.full_pipeline`).

Every mode returns the same :class:`DiverEstimate`, so one policy runs in all of them.
Each mode imports the perception code it runs when it is built, so that the oracle and
noise modes never load torch or the lifter (``import diverfollow.envs.follow`` stays cheap).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

from diverfollow.config import BONE_BIAS_CORRECTIONS, SHAPE_REFINEMENTS, Scenario
from diverfollow.geometry import FloatArray, world_to_frame
from diverfollow.skeleton import NUM_JOINTS
from diverfollow.world.world import World

if TYPE_CHECKING:  # the learned stack (torch) loads only when a mode that needs it is built
    from diverfollow.perception.crop_tracker import FrameLocaliser
    from diverfollow.perception.detector_error_bank import DetectorErrorReplay, ReplayedDetectorNoise
    from diverfollow.perception.detector_noise import DetectorNoiseModel, DetectorNoiseStream
    from diverfollow.perception.error_model import PerceptionErrorModel
    from diverfollow.perception.full_pipeline import FullPipeline, FullStep
    from diverfollow.perception.kalman import FilterConfig, FilteredPose
    from diverfollow.perception.keypoint_detector import KeypointDetector
    from diverfollow.perception.pipeline import PerceptionPipeline, PipelineStep

PERCEPTION_MODES: tuple[str, ...] = ("oracle", "noise", "synthetic", "full")
#: The oracle sees the diver when at least this many joints project inside the image (and it is within visibility).
MIN_VISIBLE_JOINTS = 8


class DiverEstimate(NamedTuple):
    """The diver's torso pose relative to the onboard camera (OpenCV frame).

    ``position`` is the Spine joint (m); ``rotation`` is R_cam_diver; ``velocity`` is the
    diver's velocity relative to the camera (m/s), in camera axes. ``valid`` is False when
    this frame gave no measurement; the other fields then hold the last estimate and
    ``age_s`` counts the time since it was made.
    """

    position: FloatArray
    rotation: FloatArray
    velocity: FloatArray
    valid: bool
    age_s: float


class PerceptionMode(Protocol):
    """What the env calls: :meth:`reset` per episode and :meth:`update` per camera frame.

    A mode that keeps a clock (a filter, a temporal lifter) may also have
    ``no_frame(world)``, which the env calls for a camera frame that gives it nothing (the
    ``faults.*`` keys: a dropped frame, or a blackout for a mode that reads no pixels), so
    that time moves on in it without a measurement.
    """

    name: str
    #: Whether :meth:`update` needs the rendered onboard frame.
    needs_frame: bool

    def reset(self, world: World, rng: np.random.Generator) -> None: ...

    def update(self, world: World, frame: np.ndarray | None) -> DiverEstimate: ...


def relative_velocity_camera(world: World) -> FloatArray:
    """True velocity of the diver's root relative to the onboard camera, in camera axes."""
    return (world.diver_velocity_world() - world.camera_velocity_world()) @ world.camera_pose_world().rotation


def sees_diver(world: World) -> bool:
    """Whether the camera could see the diver: ≥ MIN_VISIBLE_JOINTS joints in the image, within the water's visibility.

    Visibility is :attr:`World.visibility_range_m <diverfollow.world.world.World.visibility_range_m>`,
    the 2 % contrast range of a black target that the detector's training data also uses
    as the limit of a usable frame. The oracle and noise modes measure only then, and the
    env's ``info["in_view"]`` is this.
    """
    return (
        int(np.count_nonzero(world.diver_projection().in_image)) >= MIN_VISIBLE_JOINTS
        and world.diver_within_visibility()
    )


class _HeldEstimate:
    """The last estimate and its time: a mode's answer on a frame that gives none."""

    def __init__(self) -> None:
        self.last: DiverEstimate | None = None
        self.time = 0.0

    def reset(self, time: float) -> None:
        self.last, self.time = None, time

    def fresh(self, position: FloatArray, rotation: FloatArray, velocity: FloatArray, time: float) -> DiverEstimate:
        return self.keep(DiverEstimate(position, rotation, velocity, True, 0.0), time)

    def keep(self, estimate: DiverEstimate, measured_at: float) -> DiverEstimate:
        """Keep ``estimate``, whose last measurement was at ``measured_at`` (s), for the frames without one."""
        self.last, self.time = estimate, measured_at
        return estimate

    def held(self, time: float) -> DiverEstimate:
        age = time - self.time
        if self.last is None:
            return DiverEstimate(np.zeros(3), np.eye(3), np.zeros(3), False, age)
        return self.last._replace(valid=False, age_s=age)


def _world_filter_estimate(world: World, f: FilteredPose, hold: _HeldEstimate) -> DiverEstimate:
    """The estimate in the current camera frame of a Kalman output in the world frame.

    ``valid`` when this frame's measurement was accepted; the filter's prediction otherwise
    (``age_s`` since its last measurement), and ``hold``'s last estimate once the filter has
    given up. ``velocity`` is relative to the camera (its own velocity from navigation).
    """
    if not f.valid:
        return hold.held(world.time)
    camera = world.camera_pose_world()
    R_world_cam = camera.rotation
    estimate = DiverEstimate(
        world_to_frame(f.translation, R_world_cam, camera.translation),
        R_world_cam.T @ f.rotation,
        R_world_cam.T @ (f.velocity - world.camera_velocity_world()),
        f.accepted,
        f.age_s,
    )
    return hold.keep(estimate, world.time - f.age_s)


def scenario_detector_noise(scenario: Scenario) -> DetectorNoiseModel | ReplayedDetectorNoise:
    """The ``synthetic`` mode's detector-noise model for the scenario's ``perception.detector_noise``.

    ``calibrated``: the model fitted to the shipped detector
    (:func:`~diverfollow.perception.detector_noise.calibrated_detector_noise`); ``replay``: the shipped
    detector's recorded errors (:func:`~diverfollow.perception.detector_error_bank.shipped_replay`);
    ``keys``: the parametric model of the ``perception.detector_*`` keys (every other field at its default).
    """
    from diverfollow.perception.detector_noise import DetectorNoiseModel, calibrated_detector_noise

    keys = scenario.perception
    if keys.detector_noise == "calibrated":
        return calibrated_detector_noise()
    if keys.detector_noise == "replay":
        from diverfollow.perception.detector_error_bank import shipped_replay

        return shipped_replay()
    return DetectorNoiseModel(
        sigma0_px=keys.detector_jitter_px, sigma_limb_fraction=keys.detector_jitter_size_fraction,
        swap_probability=keys.detector_swap_probability, outlier_probability=keys.detector_outlier_probability,
        dropout_probability=keys.detector_dropout_probability,
        occluded_dropout_probability=keys.detector_occluded_dropout,
    )  # fmt: skip


def _bone_bias(
    scenario: Scenario, model: DetectorNoiseModel | ReplayedDetectorNoise | None, correction: str | None = None
) -> FloatArray:
    """The bias along the bones the pipeline takes out of the detections (``correction``, None: the scenario's
    ``perception.bone_bias_correction``): ``model``'s (None: no model stands for the detector), or zeros."""
    if (correction or scenario.perception.bone_bias_correction) == "none" or model is None:
        return np.zeros(NUM_JOINTS)
    return np.asarray(model.bone_bias_limbs, dtype=np.float64)


def _episode_pipeline(
    world: World, current: PerceptionPipeline | None, weights: Any, filter_config: FilterConfig | None,
    shape_refinement: str | None = None, **options: Any,
) -> tuple[PerceptionPipeline, FilterConfig]:
    """The learned stack for this episode's world, and the filter settings to reset it with.

    ``current`` is kept when it suits the world's camera, ``perception.scale_correction``,
    ``perception.pose_checks`` and the shape refinement (``shape_refinement``, None: the
    scenario's ``perception.shape_refinement``); otherwise a pipeline is built from the lifter
    ``weights`` with ``options``. The filter settings are ``filter_config`` or the scenario's
    ``perception.filter_*`` keys. With ``perception.pose_checks=on`` the pipeline checks each
    fresh pose as the ``full`` mode always has (:data:`~diverfollow.perception.pipeline.SCALE_RANGE`,
    :data:`~diverfollow.perception.pipeline.DETECTION_RESIDUAL`), so that ``synthetic`` runs the
    stack ``full`` runs downstream of the detector.
    """
    from diverfollow.perception.kalman import FilterConfig
    from diverfollow.perception.pipeline import DETECTION_RESIDUAL, SCALE_RANGE, PerceptionPipeline

    keys = world.scenario.perception
    residual, scale_range = (DETECTION_RESIDUAL, SCALE_RANGE) if keys.pose_checks == "on" else (None, None)
    defaults = FilterConfig()
    config = filter_config or FilterConfig(
        position_accel_psd=keys.filter_accel_psd, max_coast_s=keys.filter_max_coast_s,
        coast_decay_s=keys.filter_coast_decay_s,
        translation_noise_per_m=(*defaults.translation_noise_per_m[:2], keys.filter_depth_noise_per_m),
        gate_probability=keys.filter_gate_probability,
    )  # fmt: skip
    refinement = shape_refinement or keys.shape_refinement
    if (current is None or current.intrinsics != world.intrinsics or current.scale_correction != keys.scale_correction
            or current.shape_refinement != refinement or current.scale_range != scale_range
            or current.max_detection_residual != residual):  # fmt: skip
        current = PerceptionPipeline.from_weights(
            world.intrinsics, world.diver_limb_lengths(), world.scenario.camera.rate_hz, weights,
            filter_config=config, scale_correction=keys.scale_correction, shape_refinement=refinement,
            max_detection_residual=residual, scale_range=scale_range, **options,
        )  # fmt: skip
    return current, config


class OraclePerception:
    """The true relative pose, whenever the camera could see the diver at all."""

    name = "oracle"
    needs_frame = False

    def __init__(self) -> None:
        self._hold = _HeldEstimate()

    def reset(self, world: World, rng: np.random.Generator) -> None:
        self._hold.reset(world.time)

    def update(self, world: World, frame: np.ndarray | None) -> DiverEstimate:
        if sees_diver(world):
            pose = world.diver_pose_camera()
            return self._hold.fresh(pose.translation, pose.rotation, relative_velocity_camera(world), world.time)
        return self._hold.held(world.time)


class SyntheticPerception:
    """The VideoPose5CH stack on the true 2D joints corrupted by a detector-noise model.

    Per camera frame: the world's projections of the 16 joints (with its in-image and
    ray-cast occlusion flags and the diver's range) go through the scenario's detector noise — by default
    the shipped detector's own recorded errors of a like view and posture
    (:class:`~diverfollow.perception.detector_error_bank.DetectorErrorReplay`), else a parametric
    :class:`~diverfollow.perception.detector_noise.DetectorNoiseStream` (jitter, swaps, outliers,
    dropouts); joints outside the image are missing —
    then through :class:`~diverfollow.perception.pipeline.PerceptionPipeline` with the
    diver's known limb lengths. Beyond the water's visibility range
    (:meth:`~diverfollow.world.world.World.diver_within_visibility`) the detector finds
    nothing: the frame goes through :meth:`no_frame`, with no draw from the noise stream.
    The estimate is the Kalman filter's: ``valid`` when this
    frame's PnP solution was accepted, otherwise the filter's prediction with ``age_s``
    since the last accepted one (the last pose is held once the filter gives up).

    The Kalman filter runs in the world frame, given the camera's pose from the vehicle's
    navigation (taken as exact here: INS/DVL drift is not modelled), so that the diver's
    constant-velocity model is not broken by the vehicle's own turns; the estimate is
    brought back into the current camera frame every step, with ``velocity`` the diver's
    velocity relative to the camera (the camera's own velocity from navigation), as the
    oracle's is.

    Args:
        weights: lifter weights file (default: the shipped one); its training rate must
            equal the scenario's camera rate.
        detector_noise: the detector-noise model (parametric, or a
            :class:`~diverfollow.perception.detector_error_bank.ReplayedDetectorNoise`), or the path
            of a fitted one's JSON (``python -m diverfollow.calibrate_detector``; read here, ValueError naming the
            file if it is unusable); default: the scenario's ``perception.detector_noise``
            (:func:`scenario_detector_noise`) at each reset.
        filter_config: Kalman parameters (default: :class:`~diverfollow.perception.kalman.FilterConfig`
            with the scenario's ``perception.filter_*`` keys).
        points_2d: "refined" (the lifter's refined 2D, the paper's) or "detector" for PnP.
        shape_3d: "lifter" (the paper's) or "true": the pose solver (and the shape refinement,
            where it runs, as its lifted shape) gets the diver's true 3D joints instead of the
            lifter's, everything else unchanged — the error floor that the detector noise, the
            fit, PnP and the filter set, for error-budget studies;
            "true_scale": the lifter's 3D with every bone given its true length (a perfect
            scale correction, :func:`~diverfollow.perception.pose_solver.with_bone_lengths`).
        shape_refinement: "none" or "bones" (:mod:`~diverfollow.perception.shape_refinement`);
            default: the scenario's ``perception.shape_refinement``.
        bone_bias_correction: "model" (the noise model's bias along the bones taken out of
            the detections) or "none"; default: the scenario's ``perception.bone_bias_correction``.

    After each :meth:`update`, :attr:`last_step` is the pipeline's step (its per-frame PnP
    ``solution`` as well as the ``filtered`` pose) and :attr:`last_detection` the noisy 2D
    joints (px, NaN: missing) the pipeline was given (None on a frame without one).
    """

    name = "synthetic"
    needs_frame = False

    def __init__(
        self,
        weights: str | Path | None = None,
        detector_noise: DetectorNoiseModel | ReplayedDetectorNoise | str | Path | None = None,
        filter_config: FilterConfig | None = None,
        points_2d: str = "refined",
        shape_3d: str = "lifter",
        shape_refinement: str | None = None,
        bone_bias_correction: str | None = None,
    ) -> None:
        from diverfollow.perception.pipeline import DEFAULT_LIFTER_WEIGHTS, SHAPES_3D

        if bone_bias_correction is not None and bone_bias_correction not in BONE_BIAS_CORRECTIONS:
            raise ValueError(f"bone_bias_correction must be one of {BONE_BIAS_CORRECTIONS} or None, got "
                             f"{bone_bias_correction!r}")  # fmt: skip
        self.bone_bias_correction = bone_bias_correction

        if shape_3d not in SHAPES_3D:
            raise ValueError(f"shape_3d must be one of {SHAPES_3D}, got {shape_3d!r}")
        self.shape_3d = shape_3d
        if shape_refinement is not None and shape_refinement not in SHAPE_REFINEMENTS:
            raise ValueError(f"shape_refinement must be one of {SHAPE_REFINEMENTS} or None, got {shape_refinement!r}")
        self.shape_refinement = shape_refinement
        self.weights = Path(weights) if weights is not None else DEFAULT_LIFTER_WEIGHTS
        if isinstance(detector_noise, (str, Path)):
            from diverfollow.perception.detector_noise import DetectorNoiseModel

            detector_noise = DetectorNoiseModel.load(detector_noise)
        self.detector_noise = detector_noise
        self.filter_config = filter_config
        self.points_2d = points_2d
        self.pipeline: PerceptionPipeline | None = None
        self.last_step: PipelineStep | None = None
        self.last_detection: np.ndarray | None = None
        self._noise: DetectorNoiseStream | DetectorErrorReplay | None = None
        self._hold = _HeldEstimate()
        self._period = 0.0

    def reset(self, world: World, rng: np.random.Generator) -> None:
        self._period = 1.0 / world.scenario.camera.rate_hz
        self.pipeline, filter_config = _episode_pipeline(
            world, self.pipeline, self.weights, self.filter_config, self.shape_refinement, points_2d=self.points_2d
        )
        detector = self.detector_noise or scenario_detector_noise(world.scenario)
        self.pipeline.reset(world.diver_limb_lengths(), filter_config, world.diver_bone_lengths(),
                            _bone_bias(world.scenario, detector, self.bone_bias_correction))  # fmt: skip
        self._noise = detector.stream(rng)
        self._hold.reset(world.time)
        self.last_step, self.last_detection = None, None

    def update(self, world: World, frame: np.ndarray | None) -> DiverEstimate:
        if self.pipeline is None or self._noise is None:
            raise RuntimeError("SyntheticPerception.update() before reset(): call reset(world, rng) first")
        if not world.diver_within_visibility():  # the water hides the diver: nothing to detect
            return _world_filter_estimate(world, self._push_no_detection(world).filtered, self._hold)
        truth = world.diver_keypoints_2d()
        intrinsics = world.intrinsics
        detected = self._noise(truth.pixels, (intrinsics.width, intrinsics.height), truth.occluded,
                               float(np.linalg.norm(world.diver_pose_camera().translation)))  # fmt: skip
        camera = world.camera_pose_world()
        truth_3d = world.diver_joints_camera() if self.shape_3d != "lifter" else None
        step = self.pipeline.push(
            detected, self._period, camera_pose=(camera.rotation, camera.translation),
            true_joints_3d=truth_3d if self.shape_3d == "true" else None,
            true_bones_3d=truth_3d if self.shape_3d == "true_scale" else None,
        )  # fmt: skip
        self.last_detection, self.last_step = detected, step
        return _world_filter_estimate(world, step.filtered, self._hold)

    def no_frame(self, world: World) -> None:
        """A camera frame that gave nothing (dropped, or dark): lifter and filter move on without a detection."""
        if self.pipeline is None:
            raise RuntimeError("SyntheticPerception.no_frame() before reset(): call reset(world, rng) first")
        self._push_no_detection(world)

    def _push_no_detection(self, world: World) -> PipelineStep:
        """One camera period through the pipeline without a detection (no draw from the noise stream)."""
        assert self.pipeline is not None  # the callers check reset() came first
        camera = world.camera_pose_world()
        self.last_step = self.pipeline.push(None, self._period, camera_pose=(camera.rotation, camera.translation))
        self.last_detection = None
        return self.last_step


class NoisePerception:
    """The true pose corrupted by a :class:`~diverfollow.perception.error_model.PerceptionErrorModel`.

    Sees the diver when the oracle does (:func:`sees_diver`); then the fitted model
    decides whether this frame has an estimate and how wrong it is (position and
    velocity errors growing with depth, a body-frame orientation error, each drifting as
    an AR(1) process, and Markov-chained missed frames). Without an estimate the last
    one is held with its age, as in the other modes.

    Args:
        model: a fitted model or the path of its JSON file (default: the shipped one,
            fitted to the shipped lifter); its camera rate must equal the scenario's.
    """

    name = "noise"
    needs_frame = False

    def __init__(self, model: PerceptionErrorModel | str | Path | None = None) -> None:
        from diverfollow.perception.error_model import DEFAULT_ERROR_MODEL, PerceptionErrorModel

        if model is None:
            model = DEFAULT_ERROR_MODEL
        self.model = model if isinstance(model, PerceptionErrorModel) else PerceptionErrorModel.load(model)
        self._stream = self.model.stream(np.random.default_rng(0))
        self._hold = _HeldEstimate()

    def reset(self, world: World, rng: np.random.Generator) -> None:
        rate = world.scenario.camera.rate_hz
        if not np.isclose(rate, self.model.camera_rate_hz):
            raise ValueError(
                f"the perception error model was fitted at {self.model.camera_rate_hz:g} Hz but camera.rate_hz is "
                f"{rate:g}; refit it at this rate (python -m diverfollow.eval --perception synthetic --fit-error-model)"
            )
        self._stream = self.model.stream(rng)
        self._hold.reset(world.time)

    def update(self, world: World, frame: np.ndarray | None) -> DiverEstimate:
        if sees_diver(world):
            pose = world.diver_pose_camera()
            noisy = self._stream(pose.translation, pose.rotation, relative_velocity_camera(world))
            if noisy.measured:
                return self._hold.fresh(noisy.position, noisy.rotation, noisy.velocity, world.time)
        return self._hold.held(world.time)


class FullPerception:
    """The whole pixel path: the rendered onboard frame → box → learned 2D joints → the VideoPose5CH stack.

    Per camera frame the env renders the onboard view (MuJoCo + the water model) once and
    passes it here; :class:`~diverfollow.perception.full_pipeline.FullPipeline` runs the
    crop tracker (the whole-frame localiser when it has no track), the keypoint detector
    on the box (joints below its confidence threshold are missing), then lifter → scale →
    torso frame → RANSAC PnP → Kalman, the filter in the world frame as in
    :class:`SyntheticPerception` (whose estimate conversion this shares). No box, too few
    joints, a PnP solution that fails its checks or a measurement the filter gates out give
    an invalid estimate (the filter's prediction, or the held one), never a fresh wrong one.
    Deterministic: the same frames give the same estimates (the frames' noise comes from
    the env's seeded image stream).

    After each :meth:`update`, :attr:`frame_info` holds what the env reports in
    ``info["perception"]``: ``tracker`` (tracking / acquiring / lost), ``box_source``
    (track / localiser / prediction / none), ``box_px`` (the cropped box, frame px, or None),
    ``joints_found``, and with ``stage_timings`` ``stage_ms`` (ms per stage of
    :data:`~diverfollow.perception.full_pipeline.STAGES`; the env adds ``render``).
    Timings are off by default because they differ from run to run, and ``info`` is
    deterministic per seed like everything else (gymnasium's ``check_env`` checks it);
    :attr:`last_step` always has them.

    A heatmap detector built here (from weights or an ONNX file) runs the flip test as the
    scenario's ``perception.detector_flip_test`` says, set at every :meth:`reset` (off by
    default: on the held-out Table 2 episodes the closed-loop errors were the same with it,
    and it doubles the network's time); a ready ``detector`` keeps its own setting.

    The networks load when the mode is built (torch, and onnxruntime for the ONNX backend,
    are imported then, never by the other modes).

    Args:
        detector_weights: our keypoint detector's weights (default: the shipped ``detector_*.pt``).
        detector: a ready :class:`~diverfollow.perception.keypoint_detector.KeypointDetector`
            (a user's own) instead of a weights file; excludes the other detector arguments.
        localiser: a ready localiser (``locate(frame) -> LocatedDiver | None``) instead of ``localiser_weights``.
        localiser_weights: the localiser's weights (default: the shipped ``localiser_*.pt``).
        detector_backend: "torch" (our weights) or "onnx" (a user's own ONNX heatmap model,
            the contract of :mod:`~diverfollow.perception.keypoint_detector`).
        detector_onnx: the ``.onnx`` file, with ``detector_backend="onnx"``.
        lifter_weights: lifter weights (default: the shipped one); trained at the camera rate.
        filter_config: Kalman parameters (default: the scenario's ``perception.filter_*`` keys).
        num_threads: CPU threads for the networks (None: the libraries' settings).
        stage_timings: report each frame's ``stage_ms`` in ``info["perception"]`` (benchmarks).

    Raises:
        FileNotFoundError: a default weights file is not shipped (one line: what to pass).
        ValueError: an unusable weights or ONNX file, or a bad backend choice (one line).
        ImportError: the ONNX backend without onnxruntime (says how to install it).
    """

    name = "full"
    needs_frame = True

    def __init__(
        self,
        detector_weights: str | Path | None = None,
        localiser_weights: str | Path | None = None,
        detector_backend: str = "torch",
        detector_onnx: str | Path | None = None,
        lifter_weights: str | Path | None = None,
        filter_config: FilterConfig | None = None,
        num_threads: int | None = None,
        detector: KeypointDetector | None = None,
        localiser: FrameLocaliser | None = None,
        stage_timings: bool = False,
    ) -> None:
        from diverfollow.perception.full_pipeline import make_detector, make_localiser
        from diverfollow.perception.pipeline import DEFAULT_LIFTER_WEIGHTS

        if detector is not None:
            if detector_weights is not None or detector_onnx is not None or detector_backend != "torch":
                raise ValueError("detector (a ready KeypointDetector) excludes detector_weights, detector_backend "
                                 "and detector_onnx")  # fmt: skip
            self.detector: KeypointDetector = detector
        else:
            self.detector = make_detector(detector_weights, detector_backend, detector_onnx, num_threads)
        # The scenario's perception.detector_flip_test sets the flip test of a detector built here, at every reset.
        self._built_detector = detector is None
        if localiser is not None:
            if localiser_weights is not None:
                raise ValueError("localiser (a ready localiser) excludes localiser_weights")
            self.localiser: FrameLocaliser = localiser
        else:
            self.localiser = make_localiser(localiser_weights, num_threads)
        self.detector_backend = detector_backend
        self.calibration = self._shipped_calibration(detector, detector_weights, detector_onnx)
        self.lifter_weights = Path(lifter_weights) if lifter_weights is not None else DEFAULT_LIFTER_WEIGHTS
        self.filter_config = filter_config
        self.stage_timings = stage_timings
        self.full: FullPipeline | None = None
        self.last_step: FullStep | None = None
        self.frame_info: dict[str, Any] = {}
        self._hold = _HeldEstimate()
        self._period = 0.0

    def reset(self, world: World, rng: np.random.Generator) -> None:
        from diverfollow.perception.crop_orientation import CropOrientationConfig
        from diverfollow.perception.full_pipeline import FullPipeline
        from diverfollow.perception.keypoint_detector import HeatmapKeypointDetector

        self._period = 1.0 / world.scenario.camera.rate_hz
        pipeline, filter_config = _episode_pipeline(
            world, self.full.pipeline if self.full is not None else None, self.lifter_weights, self.filter_config,
        )  # fmt: skip
        if self.full is None or self.full.pipeline is not pipeline:
            self.full = FullPipeline(self.detector, self.localiser, pipeline)
        orientation = CropOrientationConfig.named(world.scenario.perception.crop_orientation)
        if self._built_detector and isinstance(self.detector, HeatmapKeypointDetector):
            self.detector.flip_test = world.scenario.perception.detector_flip_test == "on"
        self.full.reset(world.diver_limb_lengths(), filter_config, world.diver_bone_lengths(), orientation,
                        _bone_bias(world.scenario, self.calibration))  # fmt: skip
        self._hold.reset(world.time)
        self.last_step = None
        self.frame_info = {}

    @staticmethod
    def _shipped_calibration(
        detector: KeypointDetector | None, weights: str | Path | None, onnx: str | Path | None
    ) -> DetectorNoiseModel | None:
        """The shipped detector's calibrated noise model when the detector is the shipped one, else None."""
        from diverfollow.perception.detector_noise import calibrated_detector_noise
        from diverfollow.perception.full_pipeline import shipped_weights

        if detector is not None or onnx is not None:
            return None
        if weights is not None and Path(weights).resolve() != shipped_weights("detector").resolve():
            return None
        try:
            return calibrated_detector_noise()
        except FileNotFoundError:  # no calibration shipped: nothing to correct by
            return None

    def update(self, world: World, frame: np.ndarray | None) -> DiverEstimate:
        if self.full is None:
            raise RuntimeError("FullPerception.update() before reset(): call reset(world, rng) first")
        if frame is None:
            raise ValueError("perception 'full' needs the rendered onboard frame (needs_frame is True), got None")
        camera = world.camera_pose_world()
        step = self.full.push(frame, self._period, camera_pose=(camera.rotation, camera.translation))
        self.last_step = step
        self.frame_info = {
            "tracker": step.tracker_state,
            "box_source": step.box_source,
            "box_px": None if step.box_px is None else step.box_px.copy(),
            "joints_found": step.joints_found,
            "crop_rotation_deg": float(np.degrees(step.crop_rotation_rad)),
        }
        if self.stage_timings:
            self.frame_info["stage_ms"] = dict(step.stage_ms)
        return _world_filter_estimate(world, step.pipeline.filtered, self._hold)

    def no_frame(self, world: World) -> None:
        """A camera frame that did not arrive: the tracker keeps its box, lifter and filter move on without one."""
        if self.full is None:
            raise RuntimeError("FullPerception.no_frame() before reset(): call reset(world, rng) first")
        camera = world.camera_pose_world()
        self.full.no_frame(self._period, camera_pose=(camera.rotation, camera.translation))


def make_perception(mode: str) -> PerceptionMode:
    """The perception module for ``mode`` with its default (shipped) weights.

    Raises:
        ValueError: an unknown mode.
        FileNotFoundError: ``full`` without shipped detector or localiser weights (one line).
    """
    if mode not in PERCEPTION_MODES:
        raise ValueError(f"perception must be one of {{{', '.join(PERCEPTION_MODES)}}}, got {mode!r}")
    if mode == "oracle":
        return OraclePerception()
    if mode == "synthetic":
        return SyntheticPerception()
    if mode == "noise":
        return NoisePerception()
    return FullPerception()
