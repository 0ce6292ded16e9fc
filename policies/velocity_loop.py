"""The scripted controllers' shared inner loop: body velocity → force → normalised command.

Surge, sway and heave forces are the vehicle's own damping at the wanted velocity
(feed-forward, from the AUV parameters) plus a proportional-integral correction (the
integral takes out the bias a water current puts on the feed-forward), with the net
buoyancy cancelled; the force is then normalised by the thrusters' largest body wrench.
"""

from __future__ import annotations

import math

import numpy as np

from diverfollow.geometry import FloatArray
from diverfollow.world.auv_params import AUVParams
from diverfollow.world.thrusters import ThrusterAllocation


class BodyVelocityLoop:
    """Drives the AUV's velocity over ground (body frame) to a wanted one, step by step.

    Args:
        control_period_s: time between calls (s), for the integral.
        time_constant_s: time constant (s) of the proportional correction.
        integral_gain: gain (1/s²) of the integral correction.
        integral_limit: anti-windup bound of the integral (m/s·s, per axis).
        auv_params: the vehicle's parameters (mass, added mass, damping, buoyancy, thrusters).
    """

    def __init__(
        self,
        control_period_s: float,
        time_constant_s: float,
        integral_gain: float,
        integral_limit: float,
        auv_params: AUVParams = AUVParams(),
    ) -> None:
        if not (math.isfinite(control_period_s) and control_period_s > 0):
            raise ValueError(f"control_period_s must be a positive number of seconds, got {control_period_s!r}")
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise ValueError(f"time_constant_s must be a positive number of seconds, got {time_constant_s!r}")
        self.control_period_s = control_period_s
        self.time_constant_s = time_constant_s
        self.integral_gain = integral_gain
        self.integral_limit = integral_limit
        self.params = auv_params
        self._max_wrench = ThrusterAllocation(auv_params).max_wrench
        self._integral = np.zeros(3)
        # Translational rigid + added mass and damping of the vehicle.
        self._inertia = auv_params.mass + np.asarray(auv_params.added_mass[:3])
        self._linear_damping = np.asarray(auv_params.linear_damping[:3])
        self._quadratic_damping = np.asarray(auv_params.quadratic_damping[:3])

    def reset(self) -> None:
        """Clear the integrator (at the start of every episode)."""
        self._integral[:] = 0.0

    def force(self, wanted: FloatArray, v_auv: FloatArray) -> FloatArray:
        """Body force (N) that drives the AUV's velocity over ground ``v_auv`` to ``wanted`` (m/s, body)."""
        error = wanted - v_auv
        limit = self.integral_limit
        self._integral = np.clip(self._integral + error * self.control_period_s, -limit, limit)
        correction = error / self.time_constant_s + self.integral_gain * self._integral
        force = self._damping_force(wanted) + self._inertia * correction
        force[2] -= self.params.buoyancy_n - self.params.weight_n
        return force

    def command(self, force: FloatArray, yaw: float) -> np.ndarray:
        """The normalised body command (surge, sway, heave, yaw) in [−1, 1] for ``force`` (N) and ``yaw``."""
        command = np.array([force[0], force[1], force[2], 0.0]) / np.maximum(self._max_wrench, 1e-9)
        command[3] = yaw
        return np.clip(command, -1.0, 1.0).astype(np.float32)

    def _damping_force(self, velocity: FloatArray) -> FloatArray:
        return self._linear_damping * velocity + self._quadratic_damping * np.abs(velocity) * velocity
