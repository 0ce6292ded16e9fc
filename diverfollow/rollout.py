"""Running evaluation episodes and recording them (the first room of ``python -m diverfollow.eval``).

:func:`run_episode` rolls one seeded episode of a policy in an env and returns its
:class:`EpisodeLog`: one row per control step (errors, visibility, effort, positions,
true and estimated pose) and one row per camera frame with the diver in view (the
records the perception scores and the error-model fit need). Scoring the logs is
:mod:`diverfollow.scoring`'s job; options, the report and the CLI are
:mod:`diverfollow.eval`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from diverfollow.geometry import FloatArray, euler_from_mat
from diverfollow.perception.error_model import EpisodeErrors
from diverfollow.skeleton import SPINE


class FrameSink(Protocol):
    """Something that takes the env's frames of an episode (e.g. :class:`~diverfollow.reporting.VideoRecorder`)."""

    def add(self, env: Any, info: dict[str, Any]) -> None: ...


@dataclass
class EpisodeLog:
    """Per-step records of one episode (lists, one entry per control step or camera frame).

    Step records: ``time_s`` (s), ``range_error_m`` (m), ``bearing_rad`` (rad),
    ``vertical_error_m`` (m), ``position_error_m`` (m: the camera's distance from the
    station goal, StationKeep-v0 only; empty for Follow-v0), ``in_view``, ``valid`` (an estimate exists), ``tracking``
    (the estimate is fresh), ``effort`` (mean squared action), ``auv_position`` and
    ``diver_position`` (world frame, m; the diver's Spine joint), ``true_pose`` and
    ``estimated_pose`` (X, Y, Z in m and roll, pitch, yaw in rad of the diver in the
    camera frame, for plots). Camera-frame records (``frame_*``, one per camera frame
    with the diver in view): the true and estimated rotation, position (m) and velocity
    (m/s) of the diver in the camera frame, the diver's joints in his body frame (16, 3)
    and his actual body height (m).
    """

    time_s: list[float] = dataclasses.field(default_factory=list)
    range_error_m: list[float] = dataclasses.field(default_factory=list)
    bearing_rad: list[float] = dataclasses.field(default_factory=list)
    vertical_error_m: list[float] = dataclasses.field(default_factory=list)
    position_error_m: list[float] = dataclasses.field(default_factory=list)
    in_view: list[bool] = dataclasses.field(default_factory=list)
    valid: list[bool] = dataclasses.field(default_factory=list)
    tracking: list[bool] = dataclasses.field(default_factory=list)
    effort: list[float] = dataclasses.field(default_factory=list)
    auv_position: list[FloatArray] = dataclasses.field(default_factory=list)
    diver_position: list[FloatArray] = dataclasses.field(default_factory=list)
    true_pose: list[FloatArray] = dataclasses.field(default_factory=list)
    estimated_pose: list[FloatArray] = dataclasses.field(default_factory=list)
    # Camera frames with the diver in view (perception scoring and error-model fitting):
    frame_measured: list[bool] = dataclasses.field(default_factory=list)
    frame_true_rotation: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_true_position: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_true_velocity: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_est_rotation: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_est_position: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_est_velocity: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_joints_body: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_body_height: list[float] = dataclasses.field(default_factory=list)

    def add_camera_frame(self, info: dict[str, Any], world: Any) -> None:
        """Record one camera frame with the diver in view (``info`` of that step, the env's world)."""
        R, t = info["true_diver_rotation_camera"], info["true_diver_position_camera"]
        self.frame_measured.append(bool(info["estimate_valid"]))
        self.frame_true_rotation.append(R)
        self.frame_true_position.append(t)
        self.frame_true_velocity.append(info["true_diver_velocity_camera"])
        self.frame_est_rotation.append(info["estimate_rotation_camera"])
        self.frame_est_position.append(info["estimate_position_camera"])
        self.frame_est_velocity.append(info["estimate_velocity_camera"])
        self.frame_joints_body.append((world.diver_joints_camera() - t) @ R)  # Rᵀ(p − t) per joint
        self.frame_body_height.append(world.diver_height_m)

    def extend(self, other: EpisodeLog) -> None:
        """Append every record of ``other`` (to score several episodes as one)."""
        for f in dataclasses.fields(EpisodeLog):
            getattr(self, f.name).extend(getattr(other, f.name))

    def errors(self) -> EpisodeErrors:
        """The camera-frame records as arrays, for :func:`~diverfollow.perception.error_model.fit_error_model`."""
        n = len(self.frame_measured)
        return EpisodeErrors(
            np.asarray(self.frame_true_position).reshape(n, 3), np.asarray(self.frame_true_rotation).reshape(n, 3, 3),
            np.asarray(self.frame_true_velocity).reshape(n, 3), np.asarray(self.frame_est_position).reshape(n, 3),
            np.asarray(self.frame_est_rotation).reshape(n, 3, 3), np.asarray(self.frame_est_velocity).reshape(n, 3),
            np.asarray(self.frame_measured, dtype=bool),
        )  # fmt: skip


@dataclass(frozen=True)
class Episode:
    """One rolled-out episode: its records, how it ended (``time_limit``, ``lost``,
    ``collision:<what>``) and its number of control steps."""

    log: EpisodeLog
    ending: str
    steps: int


def _pose_vector(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    return np.concatenate([translation, euler_from_mat(rotation)])


def run_episode(env: gym.Env, policy: Callable[[Any], Any], seed: int, frames: FrameSink | None = None) -> Episode:
    """Roll out one episode of ``policy`` (observation → action, with ``reset()``) from ``reset(seed=seed)``.

    ``frames``, if given, receives every step's env and info (the reset's too), e.g. to
    record a video. The episode runs until the env terminates or truncates it.
    """
    log = EpisodeLog()
    world = env.unwrapped.world  # type: ignore[attr-defined]
    # The track holds while the newest measurement is at most one camera frame old (steps
    # between frames carry the last estimate and are not losses).
    track_age_limit = 1.5 / world.scenario.camera.rate_hz
    observation, info = env.reset(seed=seed)
    policy.reset()  # type: ignore[attr-defined]
    if frames is not None:
        frames.add(env, info)
    ending = "time_limit"
    steps = 0
    while True:
        action = policy(observation)
        observation, _, terminated, truncated, info = env.step(action)
        steps += 1
        log.time_s.append(info["time_s"])
        log.range_error_m.append(info["range_error_m"])
        log.bearing_rad.append(info["bearing_rad"])
        log.vertical_error_m.append(info["vertical_error_m"])
        if "position_error_m" in info:  # a station-keeping env
            log.position_error_m.append(info["position_error_m"])
        log.in_view.append(info["in_view"])
        log.valid.append(info["estimate_valid"])
        log.tracking.append(info["estimate_age_s"] <= track_age_limit)
        log.effort.append(float(np.mean(np.square(action))))
        log.auv_position.append(world.auv_pose_world().translation)
        log.diver_position.append(world.diver_joints_world()[SPINE].copy())
        log.true_pose.append(_pose_vector(info["true_diver_rotation_camera"], info["true_diver_position_camera"]))
        log.estimated_pose.append(_pose_vector(info["estimate_rotation_camera"], info["estimate_position_camera"]))
        if info["camera_frame"] and info["in_view"]:
            log.add_camera_frame(info, world)
        if frames is not None:
            frames.add(env, info)
        if terminated:
            ending = f"collision:{info['collision']}" if info["collision"] else "lost"
            break
        if truncated:
            break
    return Episode(log, ending, steps)
