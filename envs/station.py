"""``diverfollow/StationKeep-v0``: hold a pose relative to a diver who works in place."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import numpy as np

from diverfollow.config import Scenario
from diverfollow.envs.base import DiverEnv
from diverfollow.envs.perception_modes import PerceptionMode
from diverfollow.envs.reward import DEFAULT_STATION_REWARD_WEIGHTS, StationRewardWeights, station_reward
from diverfollow.geometry import FloatArray
from diverfollow.skeleton import SPINE
from diverfollow.world.world import StandoffGoal, World


class StationTruth(NamedTuple):
    """Ground truth of one step, for the reward and ``info`` (never the observation)."""

    diver_position_camera: FloatArray
    diver_rotation_camera: FloatArray
    joints_in_image: int
    position_error_world: FloatArray  # the camera's offset from the station goal (m, world)
    range_m: float
    bearing_rad: float
    vertical_error_m: float
    tilt_rad: float


def station_goal(scenario: Scenario) -> StandoffGoal:
    """The station pose of ``scenario`` (its ``station.*`` keys) as the world's goal."""
    st = scenario.station
    return StandoffGoal(st.distance_m, st.bearing_deg, st.vertical_offset_m, st.start_jitter_m)


class StationKeepEnv(DiverEnv[StationTruth]):
    """Hold station in front of a diver who hovers or works in place, seeing it through the onboard camera.

    ## Description
    A BlueROV2-Heavy-class AUV (eight thrusters, Fossen hydrodynamics, currents) must hold
    its onboard camera at a commanded pose relative to a procedurally animated scuba diver:
    ``station.distance_m`` from the diver's Spine joint (3 m by default),
    ``station.vertical_offset_m`` above it, at ``station.bearing_deg`` around the diver's
    heading (0, the default, is in front of it: of the chest of an upright diver, of the
    head of a horizontal one), facing the diver and level, against the water current
    (``current.*``) and the diver's own motion. The diver draws its behaviours from
    ``station.behaviours`` (in place of ``diver.behaviours``, which are Follow-v0's): by
    default it hovers, hangs upright, gestures, drifts slowly, turns on the spot and makes
    short swims away and back to its station (:data:`~diverfollow.world.motion.STATION_BEHAVIOURS`).
    What the agent knows of the diver comes from the perception mode, exactly as in
    Follow-v0 (``oracle``, ``synthetic``, ``noise``, ``full``:
    :mod:`diverfollow.envs.perception_modes`; the first three see nothing beyond the water's
    visibility range, the last sees what its murky pixels show); the estimate is refreshed once per camera
    frame (``info["camera_frame"]``), ``info["perception"]`` holds the mode's report of its
    latest frame where it keeps one, and ground truth and estimation errors go to ``info``
    only. An estimate with a non-finite entry is treated as no estimate (``estimate_valid``
    0, the last finite estimate held with its age, ``info["estimate_nonfinite"]`` set).

    ## Faults
    The ``faults.*`` scenario keys (latency, dropped frames, camera blackouts, a failed
    thruster, current gusts; all off by default) act exactly as in Follow-v0, whose manual
    (:class:`~diverfollow.envs.follow.FollowEnv`) describes them; ``info["faults"]`` reports
    them each step.

    ## Action space
    ``Box(-1, 1, (4,), float32)``: normalised body command (surge, sway, heave, yaw),
    allocated to the eight thrusters with saturation (50 N forward / 40 N reverse each).
    Non-finite entries are replaced by 0 and ``info["action_invalid"]`` is set.

    ## Observation space
    Follow-v0's: ``Box(low, high, (23,), float32)``, layout in :mod:`diverfollow.envs.observation`:
    estimated diver position (3, m), orientation (6-D, 6), relative velocity (3, m/s) in the
    AUV body frame, estimate validity (1) and age (1, s), the AUV's body velocity (3, m/s)
    and angular velocity (3, rad/s), depth (1, m), roll and pitch (2, rad). The goal is not
    in it: it follows from the estimated diver pose and the scenario's ``station.*`` keys.

    ## Rewards
    ``reward = position + heading + level + effort`` with
    ``position = 0.5·tol(‖p − g‖, 0.5 m)``, ``heading = 0.25·tol(|β|, 0.35 rad)``,
    ``level = 0.25·tol(θ, 0.1 rad)``, ``effort = −0.1·mean(a²)``, where
    ``tol(e, m) = 1 / (1 + (e/m)²)``, p is the camera's true position, g the station goal
    (:meth:`~diverfollow.world.world.World.goal_world`), β the diver's horizontal bearing
    from the AUV's nose (0 when the AUV faces it) and θ the AUV's tilt from level (the
    angle between its z axis and the vertical). Each signed term is in
    ``info["reward_terms"]``; they sum to the reward exactly. ``info`` also holds the true
    errors: ``position_error_m`` (‖p − g‖), ``position_error_world`` (p − g, m),
    ``bearing_rad`` (β), ``tilt_rad`` (θ), ``range_m``, ``range_error_m`` (range −
    ``station.distance_m``) and ``vertical_error_m``.

    ## Starting state
    A new diver (height ± proportion variation), depth and heading are drawn; the AUV
    starts level and at rest, facing the diver, with its onboard camera at the station goal
    plus Gaussian noise of ``station.start_jitter_m`` (m, per axis). ``reset(options=...)``
    accepts no keys; an unknown key is a ``ValueError``.

    ## Episode end
    ``terminated`` when the AUV hits the diver, the seafloor or the surface, or has had no
    valid estimate for ``follow.lost_timeout_s`` (the same key as Follow-v0's). ``truncated``
    at the time limit, which the env keeps itself: after ``scenario.max_episode_steps``
    steps (``episode.duration_s`` × ``episode.control_hz`` rounded up; 600 for the presets).
    Stepping before :meth:`reset` raises :class:`gymnasium.error.ResetNeeded`.

    ## Arguments
    ``perception`` ("oracle", "synthetic", "noise", "full", or a configured
    :class:`~diverfollow.envs.perception_modes.PerceptionMode`), ``scenario`` (a preset
    name or a :class:`Scenario`; the ``station`` preset is this task's reference, a light
    current, and ``current`` a strong one), ``render_mode`` (None or "rgb_array": the
    onboard camera with the water model), ``reward_weights``
    (:class:`~diverfollow.envs.reward.StationRewardWeights`), and any scenario key with its
    dots written as double underscores or passed in ``overrides``
    (``gymnasium.make(..., station__distance_m=2.5)``).

    ## Version history
    * v0: first release.
    """

    def __init__(
        self,
        perception: str | PerceptionMode = "oracle",
        scenario: str | Scenario = "station",
        render_mode: str | None = None,
        reward_weights: StationRewardWeights = DEFAULT_STATION_REWARD_WEIGHTS,
        overrides: dict[str, Any] | None = None,
        **scenario_keys: Any,
    ) -> None:
        super().__init__(perception, scenario, render_mode, overrides, **scenario_keys)
        self.reward_weights = reward_weights

    def _make_world(self) -> World:
        s = self.scenario
        diver = dataclasses.replace(s.diver, behaviours=s.station.behaviours)
        return World(dataclasses.replace(s, diver=diver), goal=station_goal(s))

    def _truth(self) -> StationTruth:
        pose = self.world.diver_pose_camera()
        x, y, _ = (self._R_body_cam @ pose.translation + self._p_body_cam).tolist()
        camera = self.world.camera_pose_world().translation
        vertical = float(camera[2] - self.world.diver_joints_world()[SPINE, 2])
        R_world_body = self.world.auv_pose_world().rotation
        return StationTruth(
            diver_position_camera=pose.translation,
            diver_rotation_camera=pose.rotation,
            joints_in_image=self._joints_in_image(),
            position_error_world=camera - self.world.goal_world(),
            range_m=math.hypot(*pose.translation.tolist()),
            bearing_rad=math.atan2(y, x),
            vertical_error_m=vertical - self.scenario.station.vertical_offset_m,
            tilt_rad=math.acos(min(1.0, max(-1.0, float(R_world_body[2, 2])))),
        )

    def _get_rew(self, truth: StationTruth, command: np.ndarray) -> tuple[float, dict[str, float]]:
        return station_reward(
            math.hypot(*truth.position_error_world.tolist()),
            abs(truth.bearing_rad),
            truth.tilt_rad,
            float(command @ command) / 4.0,
            self.reward_weights,
        )

    def _task_info(self, truth: StationTruth) -> dict[str, Any]:
        return {
            "position_error_m": math.hypot(*truth.position_error_world.tolist()),
            "position_error_world": truth.position_error_world,
            "range_m": truth.range_m,
            "range_error_m": truth.range_m - self.scenario.station.distance_m,
            "bearing_rad": truth.bearing_rad,
            "vertical_error_m": truth.vertical_error_m,
            "tilt_rad": truth.tilt_rad,
        }
