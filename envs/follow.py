"""``diverfollow/Follow-v0``: follow a swimming diver with a BlueROV2-class AUV."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from diverfollow.config import Scenario
from diverfollow.envs.base import RESET_OPTIONS, DiverEnv
from diverfollow.envs.perception_modes import PerceptionMode
from diverfollow.envs.reward import DEFAULT_REWARD_WEIGHTS, RewardWeights, follow_reward
from diverfollow.geometry import FloatArray
from diverfollow.skeleton import SPINE

__all__ = ["RESET_OPTIONS", "FollowEnv", "Truth"]


class Truth(NamedTuple):
    """Ground truth of one step, for the reward and ``info`` (never the observation)."""

    diver_position_camera: FloatArray
    diver_rotation_camera: FloatArray
    range_m: float
    bearing_rad: float
    vertical_error_m: float
    joints_in_image: int


class FollowEnv(DiverEnv[Truth]):
    """Follow a swimming diver at a standoff, seeing it through the onboard camera.

    ## Description
    A BlueROV2-Heavy-class AUV (eight thrusters, Fossen hydrodynamics, currents) must keep
    ``follow.standoff_m`` from a procedurally animated scuba diver, keep it centred in the
    forward camera and hold ``follow.vertical_offset_m`` above it. What the agent knows of
    the diver comes from the perception mode: ``oracle`` is the true relative pose of what
    the camera can see (≥ 8 joints in the image and the diver within the water's visibility
    range, ``info["in_view"]``); ``synthetic`` runs the VideoPose5CH stack
    (streaming lifter, scale correction, torso frame, RANSAC PnP, Kalman filter) on the
    true 2D joints through a detector-noise model, which finds nothing beyond the visibility
    range; ``noise`` draws the stack's errors from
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

    ## Faults
    The ``faults.*`` scenario keys inject faults, all off by default (then nothing is
    drawn for them and rollouts are those without the section). ``latency_s``: the policy
    receives the estimate of the first step at least that long ago (whole control steps),
    in the camera frame it was measured in, its age including the delay.
    ``frame_drop_probability``: a camera frame does not arrive; the estimate is held,
    invalid, its age growing. ``blackout_every_s`` / ``blackout_s``: the camera goes black
    or saturated for ``blackout_s`` at random times, ``blackout_every_s`` apart on average;
    ``full`` is given the dark frame (and detects no diver in it), the other modes do not see
    the diver meanwhile. ``failed_thruster`` (0–7): that thruster produces nothing and the
    allocation does not know. ``current_gust_mps``: smooth random gusts of up to that speed
    on top of the mean current. The draws come from a stream of their own, spawned at
    reset after the world's, the perception's and the image's, which stay as they were.
    ``info["faults"]`` reports each step: ``frame_dropped``, ``blackout``, ``latency_s``
    (the delivered estimate's delay) and ``gust_mps`` (:mod:`diverfollow.envs.faults`,
    :mod:`diverfollow.world.faults`).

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
    (:meth:`~diverfollow.world.world.World.goal_world`: ``follow.standoff_m`` from the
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
      gravity, starts at the goal; the time limit follows ``episode.duration_s``; the
      ``faults.*`` keys, off by default, leave rollouts without them unchanged).
    """

    def __init__(
        self,
        perception: str | PerceptionMode = "oracle",
        scenario: str | Scenario = "default",
        render_mode: str | None = None,
        reward_weights: RewardWeights = DEFAULT_REWARD_WEIGHTS,
        overrides: dict[str, Any] | None = None,
        **scenario_keys: Any,
    ) -> None:
        super().__init__(perception, scenario, render_mode, overrides, **scenario_keys)
        self.reward_weights = reward_weights

    def _truth(self) -> Truth:
        pose = self.world.diver_pose_camera()
        x, y, _ = (self._R_body_cam @ pose.translation + self._p_body_cam).tolist()
        cam = self.world.camera_pose_world()
        vertical = float(cam.translation[2] - self.world.diver_joints_world()[SPINE, 2])
        return Truth(
            diver_position_camera=pose.translation,
            diver_rotation_camera=pose.rotation,
            range_m=math.hypot(*pose.translation.tolist()),
            bearing_rad=math.atan2(y, x),
            vertical_error_m=vertical - self.scenario.follow.vertical_offset_m,
            joints_in_image=self._joints_in_image(),
        )

    def _get_rew(self, truth: Truth, command: np.ndarray) -> tuple[float, dict[str, float]]:
        return follow_reward(
            abs(truth.range_m - self.scenario.follow.standoff_m),
            abs(truth.bearing_rad),
            abs(truth.vertical_error_m),
            float(command @ command) / 4.0,
            self.reward_weights,
        )

    def _task_info(self, truth: Truth) -> dict[str, Any]:
        return {
            "range_m": truth.range_m,
            "range_error_m": truth.range_m - self.scenario.follow.standoff_m,
            "bearing_rad": truth.bearing_rad,
            "vertical_error_m": truth.vertical_error_m,
        }
