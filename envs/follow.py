"""``diverfollow/Follow-v0``: follow a swimming diver with a BlueROV2-class AUV."""

from __future__ import annotations

import math
import time
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from diverfollow.config import Scenario, make_scenario, with_overrides
from diverfollow.envs.observation import (
    OBSERVATION_FIELDS,
    OBSERVATION_HIGH,
    OBSERVATION_LOW,
    OBSERVATION_SIZE,
    build_observation,
)
from diverfollow.envs.perception_modes import (
    MIN_VISIBLE_JOINTS,
    DiverEstimate,
    PerceptionMode,
    make_perception,
    relative_velocity_camera,
)
from diverfollow.envs.reward import DEFAULT_REWARD_WEIGHTS, RewardWeights, follow_reward
from diverfollow.geometry import FloatArray, rotation_angle
from diverfollow.skeleton import SPINE
from diverfollow.world.world import CHASE_CAMERA, CHASE_SIZE, ONBOARD_CAMERA, World


class Truth(NamedTuple):
    """Ground truth of one step, for the reward and ``info`` (never the observation)."""

    diver_position_camera: FloatArray
    diver_rotation_camera: FloatArray
    range_m: float
    bearing_rad: float
    vertical_error_m: float
    joints_in_image: int


#: The keys ``reset(options=...)`` accepts (none yet: every episode setting is a scenario key).
RESET_OPTIONS: tuple[str, ...] = ()


def _is_finite(estimate: DiverEstimate) -> bool:
    return bool(
        np.isfinite(estimate.position).all() and np.isfinite(estimate.rotation).all()
        and np.isfinite(estimate.velocity).all() and math.isfinite(estimate.age_s)
    )  # fmt: skip


class FollowEnv(gym.Env[np.ndarray, np.ndarray]):
    """Follow a swimming diver at a standoff, seeing it through the onboard camera.

    ## Description
    A BlueROV2-Heavy-class AUV (eight thrusters, Fossen hydrodynamics, currents) must keep
    ``follow.standoff_m`` from a procedurally animated scuba diver, keep it centred in the
    forward camera and hold ``follow.vertical_offset_m`` above it. What the agent knows of
    the diver comes from the perception mode: ``oracle`` is the true relative pose of what
    the camera can see (≥ 8 joints in the image); ``synthetic`` runs the VideoPose5CH stack
    (streaming lifter, scale correction, torso frame, RANSAC PnP, Kalman filter) on the
    true 2D joints through a detector-noise model; ``noise`` draws the stack's errors from
    a model fitted to measured ``synthetic`` errors; ``full`` renders the onboard frame and
    runs it through the crop tracker (the full-frame localiser when there is no track), the
    heatmap keypoint detector and the same stack (:mod:`diverfollow.envs.perception_modes`).
    The estimate is refreshed once per camera frame (``info["camera_frame"]``);
    ``info["perception"]`` holds the mode's report of its latest frame where it keeps one
    (``full``: tracker state, box and its source, joints found). Ground truth and estimation
    errors go to ``info`` only.
    An estimate with a non-finite entry (NaN or inf, from any mode) is treated as no
    estimate: ``estimate_valid`` is 0, the last finite estimate is held with its age, and
    ``info["estimate_nonfinite"]`` is set on that step; the observation is always finite.

    ## Action space
    ``Box(-1, 1, (4,), float32)``: normalised body command (surge, sway, heave, yaw),
    allocated to the eight thrusters with saturation (50 N forward / 40 N reverse each).
    Non-finite entries are replaced by 0 and ``info["action_invalid"]`` is set.

    ## Observation space
    ``Box(low, high, (23,), float32)`` with physical bounds per field, layout in :mod:`diverfollow.envs.observation`:
    estimated diver position (3, m), orientation (6-D, 6), relative velocity (3, m/s) in the
    AUV body frame, estimate validity (1) and age (1, s), the AUV's body velocity (3, m/s)
    and angular velocity (3, rad/s), depth (1, m), roll and pitch (2, rad).

    ## Rewards
    ``reward = range + bearing + vertical + effort`` with
    ``range = 0.5·tol(|r − standoff|, 0.5 m)``, ``bearing = 0.25·tol(|β|, 0.35 rad)``,
    ``vertical = 0.25·tol(|Δz − offset|, 0.5 m)``, ``effort = −0.1·mean(a²)``, where
    ``tol(e, m) = 1 / (1 + (e/m)²)``, r is the true camera-to-Spine range, β the diver's
    horizontal bearing from the AUV's nose and Δz the camera's height above the Spine.
    Each signed term is in ``info["reward_terms"]``; they sum to the reward exactly.

    ## Starting state
    A new diver (height ± proportion variation), depth and heading are drawn; the AUV
    starts level and at rest, facing the diver, with its onboard camera at the follow goal
    (:meth:`~diverfollow.world.world.World.follow_goal_world`: ``follow.standoff_m`` from the
    Spine joint, where the range is measured, ``follow.vertical_offset_m`` above it, at
    ``follow.bearing_deg`` around the diver's heading) plus Gaussian noise of
    ``follow.start_jitter_m`` (m, per axis). ``reset(options=...)`` accepts no keys
    (:data:`RESET_OPTIONS`); an unknown key is a ``ValueError``.

    ## Episode end
    ``terminated`` when the AUV hits the diver, the seafloor or the surface, or has had no
    valid estimate for ``follow.lost_timeout_s``. ``truncated`` at the time limit, which the
    env keeps itself: after ``scenario.max_episode_steps`` steps, ``episode.duration_s`` ×
    ``episode.control_hz`` rounded up (600 for the presets: 60 s at 10 Hz). The registration
    has no ``max_episode_steps``, so the limit follows the scenario; pass one to
    ``gymnasium.make`` only for a shorter ``TimeLimit``. Stepping before :meth:`reset`
    raises :class:`gymnasium.error.ResetNeeded`.

    ## Arguments
    ``perception`` ("oracle", "synthetic", "noise", "full", or a configured
    :class:`~diverfollow.envs.perception_modes.PerceptionMode` such as
    ``SyntheticPerception(weights=...)`` or ``FullPerception(detector_onnx=...)``),
    ``scenario`` (a preset name or a :class:`Scenario`),
    ``render_mode`` (None or "rgb_array": the onboard camera with the water model),
    ``reward_weights`` (:class:`RewardWeights`), and any scenario key with its dots
    written as double underscores or passed in ``overrides``
    (``gymnasium.make(..., overrides={"diver.height_m": 1.8})``).

    ## Version history
    * v0: first release (before its first tagged release: the camera, not the centre of
      gravity, starts at the goal; the time limit follows ``episode.duration_s``).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        perception: str | PerceptionMode = "oracle",
        scenario: str | Scenario = "default",
        render_mode: str | None = None,
        reward_weights: RewardWeights = DEFAULT_REWARD_WEIGHTS,
        overrides: dict[str, Any] | None = None,
        **scenario_keys: Any,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        merged = dict(overrides or {})
        merged.update({key.replace("__", "."): value for key, value in scenario_keys.items()})
        if isinstance(scenario, Scenario):
            self.scenario = with_overrides(scenario, merged)
        else:
            self.scenario = make_scenario(scenario, merged)
        if isinstance(perception, str):
            self.perception: PerceptionMode = make_perception(perception)
        elif all(hasattr(perception, a) for a in ("name", "needs_frame", "reset", "update")):
            self.perception = perception
        else:
            raise ValueError(f"perception must be a mode name or a PerceptionMode, got {type(perception).__name__}")
        self.perception_mode = self.perception.name
        self.render_mode = render_mode
        self.reward_weights = reward_weights
        self.metadata = dict(self.metadata, render_fps=int(round(self.scenario.camera.rate_hz)))
        self.world = World(self.scenario)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Box(OBSERVATION_LOW, OBSERVATION_HIGH, dtype=np.float32)

        self._R_body_cam, self._p_body_cam = self.world.camera_mount()
        self._frames_per_image = int(round(self.scenario.episode.control_hz / self.scenario.camera.rate_hz))
        self._renderer: Any = None
        self._image_model: Any = None
        self._estimate: DiverEstimate | None = None
        self._last_finite: DiverEstimate | None = None
        self._last_finite_time = 0.0
        self._steps = 0
        self._image_rng = np.random.default_rng(0)
        self._perceived_frame: np.ndarray | None = None
        self._render_ms = 0.0

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        unknown = sorted(set(options or {}) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(
                f"reset(options=...) got unknown key(s) {', '.join(map(repr, unknown))}; accepted keys: "
                f"{', '.join(RESET_OPTIONS) or 'none'} (episode settings are scenario keys, set at gymnasium.make)"
            )
        super().reset(seed=seed)
        world_seed, perception_seed, image_seed = np.random.SeedSequence(int(self.np_random.integers(2**63))).spawn(3)
        self._image_rng = np.random.default_rng(image_seed)
        self.world.reset(np.random.default_rng(world_seed))
        self.perception.reset(self.world, np.random.default_rng(perception_seed))
        self._steps = 0
        self._last_finite, self._last_finite_time = None, self.world.time
        self._perceived_frame = None
        estimate, nonfinite = self._perceive()
        truth = self._truth()
        info = self._info(estimate, truth, {}, False, None)
        info["camera_frame"] = True
        info["estimate_nonfinite"] = nonfinite
        self._add_perception_info(info)
        return self._get_obs(estimate), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._estimate is None:
            raise ResetNeeded("call reset() before step(): the episode has not started")
        command, action_invalid = self._sanitise(action)
        self.world.step(command)
        self._steps += 1
        camera_frame = self._steps % self._frames_per_image == 0
        nonfinite = False
        if camera_frame:
            estimate, nonfinite = self._perceive()
        else:
            estimate = self._estimate = self._estimate._replace(valid=False, age_s=self._estimate.age_s + self.world.dt)
        observation = self._get_obs(estimate)
        truth = self._truth()
        reward, terms = self._get_rew(truth, command)
        collision = self.world.collision()
        lost = estimate.age_s > self.scenario.follow.lost_timeout_s
        terminated = collision is not None or lost
        truncated = self._steps >= self.scenario.max_episode_steps
        info = self._info(estimate, truth, terms, action_invalid, collision)
        info["lost"] = lost
        info["camera_frame"] = camera_frame
        info["estimate_nonfinite"] = nonfinite
        self._add_perception_info(info)
        return observation, reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The onboard view; for a mode that sees frames (``full``), the last camera frame it was given.

        The perception's frame is rendered once per camera frame and reused here, so that
        rendering for display neither costs a second render nor draws from the image
        noise stream the perception's frames come from (same seed, same frames, whether
        or not the env is rendered).
        """
        if self.render_mode is None:
            return None
        if self.perception.needs_frame and self._perceived_frame is not None:
            return self._perceived_frame.copy()
        return self.render_camera(ONBOARD_CAMERA)

    def render_camera(self, camera: str = ONBOARD_CAMERA) -> np.ndarray:
        """An RGB frame of ``camera``: 'onboard' (with the water model) or 'chase'."""
        if camera not in (ONBOARD_CAMERA, CHASE_CAMERA):
            raise ValueError(f"camera must be {ONBOARD_CAMERA!r} or {CHASE_CAMERA!r}, got {camera!r}")
        renderer = self._get_renderer()
        if camera == CHASE_CAMERA:
            return renderer[CHASE_CAMERA].render(self.world.data, CHASE_CAMERA, with_depth=False).rgb
        frame = renderer[ONBOARD_CAMERA].render(self.world.data, ONBOARD_CAMERA)
        return self._image_model.apply(frame.rgb, frame.depth, self._image_rng)

    def close(self) -> None:
        if self._renderer is not None:
            for renderer in self._renderer.values():
                renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a GL context cannot cross processes; it is rebuilt on demand
        return state

    # ------------------------------------------------------------------ parts
    def _sanitise(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,) (surge, sway, heave, yaw), got {a.shape}")
        finite = bool(np.isfinite(a).all())
        if not finite:
            a = np.where(np.isfinite(a), a, 0.0)
        return np.minimum(np.maximum(a, -1.0), 1.0), not finite

    def _frame_for_perception(self) -> np.ndarray | None:
        if not self.perception.needs_frame:
            return None
        started = time.perf_counter()
        self._perceived_frame = self.render_camera(ONBOARD_CAMERA)
        self._render_ms = 1e3 * (time.perf_counter() - started)
        return self._perceived_frame

    def _add_perception_info(self, info: dict[str, Any]) -> None:
        """``info["perception"]``: the mode's report of its latest camera frame, if it keeps one.

        A mode with a ``frame_info`` dict (``full``: tracker state, box, joints found,
        ``stage_ms``) has it copied here, with the onboard render's time as
        ``stage_ms["render"]`` (ms). ``info["camera_frame"]`` says whether it is this step's.
        """
        frame_info = getattr(self.perception, "frame_info", None)
        if not isinstance(frame_info, dict):
            return
        report = dict(frame_info)
        if "stage_ms" in report:
            report["stage_ms"] = {"render": self._render_ms, **report["stage_ms"]}
        info["perception"] = report

    def _perceive(self) -> tuple[DiverEstimate, bool]:
        """This camera frame's estimate, and whether the mode's answer was non-finite.

        A non-finite answer becomes an invalid estimate: the last finite one, held, with its
        age counted from that estimate's measurement (or from the reset if there was none).
        """
        estimate = self.perception.update(self.world, self._frame_for_perception())
        nonfinite = not _is_finite(estimate)
        if nonfinite:
            age = self.world.time - self._last_finite_time
            if self._last_finite is None:
                estimate = DiverEstimate(np.zeros(3), np.eye(3), np.zeros(3), False, age)
            else:
                estimate = self._last_finite._replace(valid=False, age_s=self._last_finite.age_s + age)
        else:
            self._last_finite, self._last_finite_time = estimate, self.world.time
        self._estimate = estimate
        return estimate, nonfinite

    def _get_obs(self, estimate: DiverEstimate) -> np.ndarray:
        v_body, w_body = self.world.auv_velocity_body()
        observation = build_observation(
            np.empty(OBSERVATION_SIZE, dtype=np.float32),
            self._R_body_cam,
            self._p_body_cam,
            estimate.position,
            estimate.rotation,
            estimate.velocity,
            estimate.valid,
            min(estimate.age_s, self.scenario.follow.lost_timeout_s),
            v_body,
            w_body,
            self.world.auv_depth(),
            self.world.auv_pose_world().rotation,
        )
        if not np.isfinite(observation).all():  # the estimate is finite here: the vehicle's state is not
            bad = [name for name, part in OBSERVATION_FIELDS.items() if not np.isfinite(observation[part]).all()]
            raise RuntimeError(
                f"the vehicle's simulated state became non-finite at t = {self.world.time:.2f} s "
                f"(observation fields {', '.join(bad)}); the physics diverged"
            )
        return observation

    def _truth(self) -> Truth:
        pose = self.world.diver_pose_camera()
        x, y, _ = (self._R_body_cam @ pose.translation + self._p_body_cam).tolist()
        cam = self.world.camera_pose_world()
        vertical = float(cam.translation[2] - self.world.diver_joints_world()[SPINE, 2])
        in_image = int(np.count_nonzero(self.world.diver_projection().in_image))
        return Truth(
            diver_position_camera=pose.translation,
            diver_rotation_camera=pose.rotation,
            range_m=math.hypot(*pose.translation.tolist()),
            bearing_rad=math.atan2(y, x),
            vertical_error_m=vertical - self.scenario.follow.vertical_offset_m,
            joints_in_image=in_image,
        )

    def _get_rew(self, truth: Truth, command: np.ndarray) -> tuple[float, dict[str, float]]:
        return follow_reward(
            abs(truth.range_m - self.scenario.follow.standoff_m),
            abs(truth.bearing_rad),
            abs(truth.vertical_error_m),
            float(command @ command) / 4.0,
            self.reward_weights,
        )

    def _info(
        self,
        estimate: DiverEstimate,
        truth: Truth,
        terms: dict[str, float],
        action_invalid: bool,
        collision: str | None,
    ) -> dict:
        return {
            "time_s": self.world.time,
            "reward_terms": terms,
            "range_m": truth.range_m,
            "range_error_m": truth.range_m - self.scenario.follow.standoff_m,
            "bearing_rad": truth.bearing_rad,
            "vertical_error_m": truth.vertical_error_m,
            "in_view": truth.joints_in_image >= MIN_VISIBLE_JOINTS,
            "true_diver_position_camera": truth.diver_position_camera,
            "true_diver_rotation_camera": truth.diver_rotation_camera,
            "true_diver_velocity_camera": relative_velocity_camera(self.world),
            "estimate_valid": estimate.valid,
            "estimate_age_s": estimate.age_s,
            "estimate_position_camera": estimate.position.copy(),  # held estimates share arrays
            "estimate_rotation_camera": estimate.rotation.copy(),
            "estimate_velocity_camera": estimate.velocity.copy(),
            "estimate_position_error_m": math.hypot(*(estimate.position - truth.diver_position_camera).tolist()),
            "estimate_rotation_error_rad": rotation_angle(estimate.rotation, truth.diver_rotation_camera),
            "collision": collision,
            "action_invalid": action_invalid,
        }

    def _get_renderer(self) -> dict[str, Any]:
        if self._renderer is None:
            from diverfollow.rendering import SceneRenderer
            from diverfollow.world.water import image_model_for

            cam = self.scenario.camera
            self._renderer = {
                ONBOARD_CAMERA: SceneRenderer(self.world.model, cam.width, cam.height),
                CHASE_CAMERA: SceneRenderer(self.world.model, *CHASE_SIZE, fog=True, skybox=True),
            }
            self._image_model = image_model_for(self.scenario.water, self.world.intrinsics)
        return self._renderer
