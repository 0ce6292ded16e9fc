"""Scripted station keeper: hold a pose relative to the diver, on the observation alone.

The controller is a kinematic guidance law on top of the scripted follower's velocity loops
(:class:`~diverfollow.policies.velocity_loop.BodyVelocityLoop`), worked in the AUV's level
frame (its body frame with roll and pitch taken out, from the observation's roll and pitch):

* the diver's heading comes from the estimated torso axes: with ``h`` the body's long axis
  (hip → thorax) and ``c`` its chest normal, the horizontal direction
  ``|h_xy|·h_xy + h_z·c_xy`` is the heading for any attitude of an unrolled diver (the head
  of a horizontal one, the chest of an upright one, and still defined head-down); it is
  low-passed as a unit vector, turned with the AUV's yaw rate between steps, and so is its
  rate of turn;
* the goal is where the environment puts it (:meth:`~diverfollow.world.world.World.goal_world`):
  ``distance_m`` from the Spine joint, ``vertical_offset_m`` above it, at ``bearing_deg``
  around the heading; the wanted velocity over ground is the diver's, plus the goal's
  swing as the diver turns, plus a proportional pull of the camera's offset from the goal;
* heading: a PD loop on the diver's bearing keeps the AUV facing it;
* a keep-out barrier on that velocity: the camera closes on the estimated diver at most
  ``keep_out_gain`` · (distance − ``keep_out_m``) faster than he moves, and inside ``keep_out_m``
  is pushed out at that rate, so a goal on his far side is reached around him, not through him.
  The goal hangs on the estimated heading, and a heading estimated 180° wrong — the diver's
  front taken for his back, as the learned detector does now and then at a track's start — puts
  it behind him (measured: `full` perception in `current`, seed 5, a collision with the diver
  3.5 s in, orientation error 173°, before the barrier).

When the estimate is stale the last one is propagated with its relative velocity for
``coast_s`` seconds, after which the AUV holds still and turns to the last bearing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diverfollow.config import Scenario
from diverfollow.envs.observation import controller_view, never_seen, observation_field
from diverfollow.geometry import FloatArray, rot_x, rot_y, wrap_angle
from diverfollow.policies.velocity_loop import BodyVelocityLoop
from diverfollow.world.auv_params import AUVParams


@dataclass(frozen=True)
class StationGains:
    position_gain: float = 1.2       # 1/s: the camera's offset from the goal → speed
    max_speed_mps: float = 0.9
    bearing_gain: float = 1.6        # normalised yaw per rad
    yaw_rate_damping: float = 0.5    # normalised yaw per rad/s
    coast_s: float = 1.5
    heading_time_constant_s: float = 0.8  # low-pass of the diver's estimated heading
    turn_rate_time_constant_s: float = 1.5  # low-pass of its rate of turn
    velocity_time_constant_s: float = 0.6
    velocity_integral_gain: float = 1.5   # 1/s² (the follower's 0.8 leaves a current's push for longer)
    velocity_integral_limit: float = 0.6  # m/s·s (anti-windup)
    keep_out_m: float = 1.5          # camera to the diver's Spine; at most 0.6 · distance_m
    keep_out_gain: float = 1.0       # 1/s: the closing speed allowed per metre outside keep_out_m


#: Below this horizontal size of the heading direction (an edge-on diver) the heading is held.
_MIN_HEADING_NORM = 0.3


class ScriptedStationKeeper:
    """Holds the camera ``distance_m`` from the diver at ``bearing_deg`` around its heading, facing it."""

    def __init__(
        self,
        distance_m: float = 3.0,
        bearing_deg: float = 0.0,
        vertical_offset_m: float = 0.0,
        camera_offset_m: tuple[float, float, float] = (0.24, 0.0, 0.0),
        control_period_s: float = 0.1,
        auv_params: AUVParams = AUVParams(),
        gains: StationGains = StationGains(),
    ) -> None:
        if not (math.isfinite(distance_m) and distance_m > 0):
            raise ValueError(f"distance_m must be a positive number of metres, got {distance_m!r}")
        if not (math.isfinite(vertical_offset_m) and abs(vertical_offset_m) < distance_m):
            raise ValueError(
                f"vertical_offset_m must be a number of metres smaller in size than distance_m ({distance_m:g}), "
                f"got {vertical_offset_m!r}"
            )
        if not math.isfinite(bearing_deg):
            raise ValueError(f"bearing_deg must be a finite number of degrees, got {bearing_deg!r}")
        self.distance_m = distance_m
        self.bearing_rad = math.radians(bearing_deg)
        self.vertical_offset_m = vertical_offset_m
        self.camera_offset = np.asarray(camera_offset_m, dtype=np.float64)
        self.control_period_s = control_period_s
        self.gains = gains
        self._loop = BodyVelocityLoop(
            control_period_s, gains.velocity_time_constant_s, gains.velocity_integral_gain,
            gains.velocity_integral_limit, auv_params,
        )  # fmt: skip
        self._horizontal_leg = math.sqrt(max(distance_m**2 - vertical_offset_m**2, 0.25))
        if not (math.isfinite(gains.keep_out_m) and gains.keep_out_m >= 0):
            raise ValueError(f"gains.keep_out_m must be a number of metres >= 0, got {gains.keep_out_m!r}")
        if not (math.isfinite(gains.keep_out_gain) and gains.keep_out_gain > 0):
            raise ValueError(f"gains.keep_out_gain must be a positive rate (1/s), got {gains.keep_out_gain!r}")
        self._keep_out_m = min(gains.keep_out_m, 0.6 * distance_m)  # the goal itself stays outside it
        self._heading: FloatArray | None = None  # filtered unit heading (level frame)
        self._turn_rate = 0.0  # filtered rate of turn of the diver's heading over ground (rad/s)

    @classmethod
    def from_scenario(cls, scenario: Scenario, gains: StationGains = StationGains()) -> ScriptedStationKeeper:
        st, cam = scenario.station, scenario.camera
        return cls(st.distance_m, st.bearing_deg, st.vertical_offset_m, (cam.mount_x_m, 0.0, cam.mount_z_m),
                   1.0 / scenario.episode.control_hz, gains=gains)  # fmt: skip

    def reset(self) -> None:
        """Clear the velocity integrators and the heading filter (call at the start of every episode)."""
        self._loop.reset()
        self._heading = None
        self._turn_rate = 0.0

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.act(observation)

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Normalised body command (surge, sway, heave, yaw) in [−1, 1] for one observation."""
        obs = np.asarray(observation, dtype=np.float64)
        g = self.gains
        position, relative_velocity, valid, age, v_auv, yaw_rate, roll, pitch = controller_view(obs)
        if never_seen(obs, self.camera_offset):
            return np.zeros(4, dtype=np.float32)

        self._turn_with_auv(yaw_rate)
        if valid:
            self._update_heading(obs, roll, pitch)
        else:
            position += relative_velocity * min(age, g.coast_s)
        line_of_sight = position - self.camera_offset
        bearing = math.atan2(line_of_sight[1], line_of_sight[0])
        yaw = g.bearing_gain * bearing - g.yaw_rate_damping * yaw_rate
        if self._heading is None or (not valid and age > g.coast_s):
            return self._loop.command(self._loop.force(np.zeros(3), v_auv), yaw)

        R_level_body = rot_y(pitch) @ rot_x(roll)
        spine = R_level_body @ position
        camera = R_level_body @ self.camera_offset
        heading = math.atan2(self._heading[1], self._heading[0]) + self.bearing_rad
        radial = self._horizontal_leg * np.array([math.cos(heading), math.sin(heading), 0.0])
        goal = spine + radial + np.array([0.0, 0.0, self.vertical_offset_m])
        diver_velocity = R_level_body @ (relative_velocity + v_auv)
        swing = self._turn_rate * np.array([-radial[1], radial[0], 0.0])  # the goal circles with the heading
        wanted = diver_velocity + swing + g.position_gain * (goal - camera)
        wanted = self._keep_out(wanted, spine - camera, diver_velocity)
        speed = float(np.linalg.norm(wanted))
        if speed > g.max_speed_mps:
            wanted *= g.max_speed_mps / speed
        return self._loop.command(self._loop.force(R_level_body.T @ wanted, v_auv), yaw)

    def _keep_out(self, wanted: FloatArray, to_diver: FloatArray, diver_velocity: FloatArray) -> FloatArray:
        """``wanted`` (level frame, m/s) with its closing speed on the diver (relative to his velocity) limited
        to ``keep_out_gain`` · (distance − keep_out): a barrier that keeps the camera outside the keep-out
        distance of a diver who holds his course, and pushes it back out from inside."""
        distance = float(np.linalg.norm(to_diver))
        if distance < 1e-6:
            return wanted
        towards = to_diver / distance
        closing = float((wanted - diver_velocity) @ towards)
        allowed = self.gains.keep_out_gain * (distance - self._keep_out_m)
        if closing <= allowed:
            return wanted
        return wanted - (closing - allowed) * towards

    def _turn_with_auv(self, yaw_rate: float) -> None:
        """Keep the filtered heading fixed over ground while the AUV's level frame yaws under it."""
        if self._heading is None:
            return
        angle = -yaw_rate * self.control_period_s
        c, s = math.cos(angle), math.sin(angle)
        x, y = self._heading.tolist()
        self._heading = np.array([c * x - s * y, s * x + c * y])

    def _update_heading(self, obs: np.ndarray, roll: float, pitch: float) -> None:
        """Low-pass the heading measured from this estimate's torso axes, and its rate of turn."""
        g, dt = self.gains, self.control_period_s
        R_level_body = rot_y(pitch) @ rot_x(roll)
        orientation = observation_field(obs, "diver_orientation")
        long_axis = R_level_body @ orientation[0:3]
        chest = R_level_body @ np.cross(orientation[0:3], orientation[3:6])
        direction = abs(math.hypot(long_axis[0], long_axis[1])) * long_axis[:2] + long_axis[2] * chest[:2]
        norm = float(np.linalg.norm(direction))
        if norm < _MIN_HEADING_NORM:
            return
        measured = direction / norm
        if self._heading is None:
            self._heading = measured
            return
        before = math.atan2(self._heading[1], self._heading[0])
        change = float(wrap_angle(math.atan2(measured[1], measured[0]) - before))
        step = change * (1.0 - math.exp(-dt / g.heading_time_constant_s))
        after = before + step
        self._heading = np.array([math.cos(after), math.sin(after)])
        # The AUV's own yaw is already taken out (_turn_with_auv): the step is the heading's turn over ground.
        self._turn_rate += (step / dt - self._turn_rate) * (1.0 - math.exp(-dt / g.turn_rate_time_constant_s))
