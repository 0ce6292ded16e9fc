"""What the diverfollow tasks share: a base env with the perception in the loop.

:class:`DiverEnv` holds everything Follow-v0 and StationKeep-v0 have in common — the
scenario and perception wiring, reset seeding, the step skeleton, the perception path
(:meth:`DiverEnv._perceive`, once per camera frame), the observation
(:mod:`diverfollow.envs.observation`), the ground truth and estimation errors in ``info``,
rendering, closing and pickling. A task subclass supplies its goal and reward:
:meth:`DiverEnv._truth` (the task's ground truth of one step), :meth:`DiverEnv._get_rew`
(reward and its signed terms) and :meth:`DiverEnv._task_info` (the task's keys of
``info``), and, where the world must start the AUV somewhere else than the follow goal,
:meth:`DiverEnv._make_world`.
"""

from __future__ import annotations

import math
import time
from typing import Any, Generic, Protocol, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from diverfollow.config import Scenario, make_scenario, with_overrides
from diverfollow.envs.faults import PerceptionFaults, dark_frame
from diverfollow.envs.observation import (
    OBSERVATION_FIELDS,
    OBSERVATION_HIGH,
    OBSERVATION_LOW,
    OBSERVATION_SIZE,
    build_observation,
)
from diverfollow.envs.perception_modes import (
    DiverEstimate,
    PerceptionMode,
    make_perception,
    relative_velocity_camera,
    sees_diver,
)
from diverfollow.geometry import FloatArray, rotation_angle
from diverfollow.world.world import CHASE_CAMERA, CHASE_SIZE, ONBOARD_CAMERA, World

#: The keys ``reset(options=...)`` accepts (none yet: every episode setting is a scenario key).
RESET_OPTIONS: tuple[str, ...] = ()


class TaskTruth(Protocol):
    """What the base env reads from a task's ground truth of one step (the rest is the task's)."""

    @property
    def diver_position_camera(self) -> FloatArray: ...

    @property
    def diver_rotation_camera(self) -> FloatArray: ...

    @property
    def joints_in_image(self) -> int: ...


TruthT = TypeVar("TruthT", bound=TaskTruth)


def _is_finite(estimate: DiverEstimate) -> bool:
    return bool(
        np.isfinite(estimate.position).all() and np.isfinite(estimate.rotation).all()
        and np.isfinite(estimate.velocity).all() and math.isfinite(estimate.age_s)
    )  # fmt: skip


class DiverEnv(gym.Env[np.ndarray, np.ndarray], Generic[TruthT]):
    """A BlueROV2-class AUV near a diver it sees through its onboard camera; the task is the subclass's.

    Action, observation, perception modes, the estimate's refresh once per camera frame,
    the non-finite-estimate rule, the lost timeout (``follow.lost_timeout_s``, shared by the
    tasks), collisions and the self-kept time limit are the same in every task; the
    subclass's docstring is its manual and states them.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        perception: str | PerceptionMode = "oracle",
        scenario: str | Scenario = "default",
        render_mode: str | None = None,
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
        self.metadata = dict(self.metadata, render_fps=int(round(self.scenario.camera.rate_hz)))
        self.world = self._make_world()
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
        self._faults = PerceptionFaults(self.scenario.faults)

    @property
    def lost_timeout_s(self) -> float:
        """Time without a valid estimate after which the episode ends (``follow.lost_timeout_s``)."""
        return self.scenario.follow.lost_timeout_s

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        unknown = sorted(set(options or {}) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(
                f"reset(options=...) got unknown key(s) {', '.join(map(repr, unknown))}; accepted keys: "
                f"{', '.join(RESET_OPTIONS) or 'none'} (episode settings are scenario keys, set at gymnasium.make)"
            )
        super().reset(seed=seed)
        # The fault stream is the last child, so the others are those of a spawn(3), as before faults.
        seeds = np.random.SeedSequence(int(self.np_random.integers(2**63))).spawn(4)
        world_seed, perception_seed, image_seed, fault_seed = seeds
        self._image_rng = np.random.default_rng(image_seed)
        self.world.reset(np.random.default_rng(world_seed))
        self.perception.reset(self.world, np.random.default_rng(perception_seed))
        self._faults.reset(np.random.default_rng(fault_seed), self.world.time)
        self._steps = 0
        self._last_finite, self._last_finite_time = None, self.world.time
        self._perceived_frame = None
        estimate, nonfinite = self._perceive()
        estimate = self._faults.deliver(estimate, self.world.time)
        truth = self._truth()
        info = self._info(estimate, truth, {}, False, None)
        info["camera_frame"] = True
        info["estimate_nonfinite"] = nonfinite
        info["faults"] = self._faults.step_info(self.world)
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
        estimate = self._faults.deliver(estimate, self.world.time)  # what the policy has: latency_s old
        observation = self._get_obs(estimate)
        truth = self._truth()
        reward, terms = self._get_rew(truth, command)
        collision = self.world.collision()
        lost = estimate.age_s > self.lost_timeout_s
        terminated = collision is not None or lost
        truncated = self._steps >= self.scenario.max_episode_steps
        info = self._info(estimate, truth, terms, action_invalid, collision)
        info["lost"] = lost
        info["camera_frame"] = camera_frame
        info["estimate_nonfinite"] = nonfinite
        info["faults"] = self._faults.step_info(self.world)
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

    # ------------------------------------------------------------------ the task's parts
    def _make_world(self) -> World:
        """The world of this task (the follow goal is where it starts the AUV)."""
        return World(self.scenario)

    def _truth(self) -> TruthT:
        """The task's ground truth of the present step (for the reward and ``info``)."""
        raise NotImplementedError

    def _get_rew(self, truth: TruthT, command: np.ndarray) -> tuple[float, dict[str, float]]:
        """(reward, signed terms that sum to it exactly) for ``truth`` and the applied command."""
        raise NotImplementedError

    def _task_info(self, truth: TruthT) -> dict[str, Any]:
        """The task's own keys of ``info`` (goal errors), placed after ``reward_terms``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ shared parts
    def _sanitise(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (4,):
            raise ValueError(f"action must have shape (4,) (surge, sway, heave, yaw), got {a.shape}")
        finite = bool(np.isfinite(a).all())
        if not finite:
            a = np.where(np.isfinite(a), a, 0.0)
        return np.minimum(np.maximum(a, -1.0), 1.0), not finite

    def _frame_for_perception(self, dark: str | None = None) -> np.ndarray | None:
        """The onboard frame for a mode that reads pixels; ``dark`` ("black", "saturated"): a blacked-out one."""
        if not self.perception.needs_frame:
            return None
        if dark is not None:
            self._perceived_frame = dark_frame(dark, self.scenario.camera.width, self.scenario.camera.height)
            self._render_ms = 0.0
            return self._perceived_frame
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

        The one perception path of every task, run once per camera frame (and at reset):
        the onboard frame, for a mode that needs one, then the mode's update. A non-finite
        answer becomes an invalid estimate: the last finite one, held, with its age counted
        from that estimate's measurement (or from the reset if there was none). The camera's
        faults (``faults.*``) decide first what becomes of the frame: one that gives the mode
        nothing (dropped; dark, for a mode that reads no pixels) is not perceived
        (:meth:`_no_frame`); a dark one is what a mode that reads pixels is given.
        """
        frame_fault = self._faults.camera_frame(self.world.time)
        if frame_fault.sees_nothing(self.perception.needs_frame):
            return self._no_frame(), False
        estimate = self.perception.update(self.world, self._frame_for_perception(frame_fault.dark))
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

    def _no_frame(self) -> DiverEstimate:
        """A camera frame that gives the perception nothing: the estimate held, invalid, its age growing.

        As on a step without a camera frame; a mode with a clock is told (``no_frame``), so
        its lifter and filter move on without a measurement. At reset: no estimate yet.
        """
        no_frame = getattr(self.perception, "no_frame", None)
        if no_frame is not None:
            no_frame(self.world)
        if self._steps == 0 or self._estimate is None:
            self._estimate = DiverEstimate(np.zeros(3), np.eye(3), np.zeros(3), False, 0.0)
        else:
            self._estimate = self._estimate._replace(valid=False, age_s=self._estimate.age_s + self.world.dt)
        return self._estimate

    def observation_for(self, estimate: DiverEstimate) -> np.ndarray:
        """The observation a policy would get this step if the perception had given ``estimate``.

        For harnesses that drive the vehicle on another estimate than the mode's (e.g. the
        truth's, :mod:`diverfollow.reacquisition`) while the mode under test runs as ever.
        """
        return self._get_obs(estimate)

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
            min(estimate.age_s, self.lost_timeout_s),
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

    def _joints_in_image(self) -> int:
        """How many of the diver's 16 joints project inside the onboard image (in front of the camera)."""
        return int(np.count_nonzero(self.world.diver_projection().in_image))

    def _info(
        self,
        estimate: DiverEstimate,
        truth: TruthT,
        terms: dict[str, float],
        action_invalid: bool,
        collision: str | None,
    ) -> dict:
        return {
            "time_s": self.world.time,
            "reward_terms": terms,
            **self._task_info(truth),
            "in_view": sees_diver(self.world),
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
