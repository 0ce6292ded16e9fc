"""Scripted follow controller: range, bearing, depth and heading loops on the observation alone.

The controller is a kinematic guidance law on top of model-based velocity loops:

* guidance: the wanted AUV velocity (body frame) is the diver's velocity over ground plus
  a proportional pull of the line-of-sight range error, the vertical offset error and a
  slow lateral pull towards the wanted side of the diver (behind it by default);
* velocity loops (:class:`~diverfollow.policies.velocity_loop.BodyVelocityLoop`): surge, sway
  and heave forces are the vehicle's own damping at the wanted velocity (feed-forward, from
  the AUV parameters) plus a proportional-integral correction (the integral takes out the
  bias a water current puts on the feed-forward);
* heading: a PD loop on the diver's bearing keeps it centred in the camera.

When the estimate is stale the last estimate is propagated with its relative velocity for
``coast_s`` seconds, after which the AUV stops translating and turns to the last bearing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diverfollow.config import Scenario
from diverfollow.envs.observation import controller_view, never_seen, observation_field
from diverfollow.geometry import FloatArray
from diverfollow.policies.velocity_loop import BodyVelocityLoop
from diverfollow.world.auv_params import AUVParams


@dataclass(frozen=True)
class FollowGains:
    range_gain: float = 0.6          # 1/s: range error → closing speed
    vertical_gain: float = 0.6       # 1/s
    side_gain: float = 0.08          # 1/s: lateral pull towards the wanted side of the diver
    velocity_time_constant_s: float = 0.6
    max_speed_mps: float = 0.9
    bearing_gain: float = 1.6        # normalised yaw per rad
    yaw_rate_damping: float = 0.5    # normalised yaw per rad/s
    coast_s: float = 1.5
    velocity_integral_gain: float = 0.8   # 1/s²
    velocity_integral_limit: float = 0.6  # m/s·s (anti-windup)


class ScriptedFollower:
    """Keeps ``standoff_m`` from the diver, centred in view, ``vertical_offset_m`` above it."""

    def __init__(
        self,
        standoff_m: float,
        vertical_offset_m: float = 0.0,
        bearing_deg: float = 180.0,
        camera_offset_m: tuple[float, float, float] = (0.24, 0.0, 0.0),
        control_period_s: float = 0.1,
        auv_params: AUVParams = AUVParams(),
        gains: FollowGains = FollowGains(),
    ) -> None:
        if not (math.isfinite(standoff_m) and standoff_m > 0):
            raise ValueError(f"standoff_m must be a positive number of metres, got {standoff_m!r}")
        self.standoff_m = standoff_m
        self.vertical_offset_m = vertical_offset_m
        self.bearing_rad = math.radians(bearing_deg)
        self.camera_offset = np.asarray(camera_offset_m, dtype=np.float64)
        self.params = auv_params
        self.gains = gains
        self.control_period_s = control_period_s
        self._loop = BodyVelocityLoop(
            control_period_s, gains.velocity_time_constant_s, gains.velocity_integral_gain,
            gains.velocity_integral_limit, auv_params,
        )  # fmt: skip

    @classmethod
    def from_scenario(cls, scenario: Scenario, gains: FollowGains = FollowGains()) -> ScriptedFollower:
        f, cam = scenario.follow, scenario.camera
        return cls(f.standoff_m, f.vertical_offset_m, f.bearing_deg, (cam.mount_x_m, 0.0, cam.mount_z_m),
                   1.0 / scenario.episode.control_hz, gains=gains)

    def reset(self) -> None:
        """Clear the velocity integrators (call at the start of every episode)."""
        self._loop.reset()

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.act(observation)

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Normalised body command (surge, sway, heave, yaw) in [−1, 1] for one observation."""
        obs = np.asarray(observation, dtype=np.float64)
        g = self.gains
        position, relative_velocity, valid, age, v_auv, yaw_rate, _, _ = controller_view(obs)
        if never_seen(obs, self.camera_offset):
            return np.zeros(4)
        if not valid:
            position += relative_velocity * min(age, g.coast_s)
        line_of_sight = position - self.camera_offset
        bearing = math.atan2(line_of_sight[1], line_of_sight[0])
        yaw = g.bearing_gain * bearing - g.yaw_rate_damping * yaw_rate
        if not valid and age > g.coast_s:
            return self._loop.command(self._loop.force(np.zeros(3), v_auv), yaw)

        diver_ground_velocity = relative_velocity + v_auv
        horizontal = np.array([line_of_sight[0], line_of_sight[1], 0.0])
        horizontal_range = float(np.linalg.norm(horizontal))
        # Split the standoff between the horizontal and the vertical leg of the sight line.
        vertical_gap = -self.vertical_offset_m
        wanted_horizontal = math.sqrt(max(self.standoff_m**2 - vertical_gap**2, 0.25))
        unit_los = horizontal / max(horizontal_range, 1e-6)
        wanted = diver_ground_velocity.copy()
        wanted += g.range_gain * (horizontal_range - wanted_horizontal) * unit_los
        wanted[2] = diver_ground_velocity[2] + g.vertical_gain * (line_of_sight[2] + self.vertical_offset_m)
        wanted += g.side_gain * self._side_error(obs, line_of_sight)
        speed = float(np.linalg.norm(wanted))
        if speed > g.max_speed_mps:
            wanted *= g.max_speed_mps / speed
        return self._loop.command(self._loop.force(wanted, v_auv), yaw)

    def _side_error(self, obs: np.ndarray, line_of_sight: FloatArray) -> FloatArray:
        """Horizontal displacement (body frame) from where the AUV sits to the wanted side of the diver."""
        orientation = observation_field(obs, "diver_orientation")
        head_direction = orientation[0:3]  # the diver's body x axis (hip → thorax) in AUV axes
        flat = np.array([head_direction[0], head_direction[1], 0.0])
        weight = float(np.linalg.norm(flat))
        if weight < 0.3:  # upright or head-down: the diver's heading is undefined
            return np.zeros(3)
        heading = math.atan2(flat[1], flat[0])
        goal_angle = heading + self.bearing_rad
        offset_now = -np.array([line_of_sight[0], line_of_sight[1], 0.0])
        radius = float(np.linalg.norm(offset_now))
        goal = radius * np.array([math.cos(goal_angle), math.sin(goal_angle), 0.0])
        error = goal - offset_now
        error -= np.dot(error, offset_now) / max(radius**2, 1e-6) * offset_now  # range is the range loop's job
        return weight * error
