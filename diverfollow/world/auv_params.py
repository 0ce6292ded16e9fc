"""Physical parameters of the BlueROV2 Heavy (SI units; body frame x forward, y left, z up).

Source: von Benzon et al., "An Open-Source Benchmark Simulator: Control of a BlueROV2
Underwater Robot", J. Mar. Sci. Eng. 2022, 10(12):1898, the Fossen-form model of the
BlueROV2 Heavy in fresh water (mass, displaced volume, inertia, centre of buoyancy, added
mass, linear and quadratic damping); T200 thrust limits after the Blue Robotics T200
performance charts. ``diverfollow/models/auv/README.md`` lists every figure with its source.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

__all__ = ["AUVParams"]


@dataclass(frozen=True)
class AUVParams:
    """Physical parameters of the BlueROV2 Heavy (SI units; body frame x fwd, y left, z up).

    Defaults are those of von Benzon et al. (2022) for the BlueROV2 Heavy in fresh water.

    Attributes:
        mass: rigid-body mass m (kg).
        displaced_volume: displaced water volume ∇ (m³).
        water_density: ρ (kg/m³).
        gravity: g (m/s²); the MuJoCo model's gravity must be (0, 0, −g).
        inertia: principal rigid-body moments of inertia (I_x, I_y, I_z) about the CG (kg·m²).
        center_of_buoyancy: r_b, the centre of buoyancy relative to the CG in the body frame (m);
            above the CG (z > 0) for passive roll/pitch stability.
        added_mass: (X_u̇, Y_v̇, Z_ẇ, K_ṗ, M_q̇, N_ṙ) as non-negative magnitudes (kg, kg·m²).
        linear_damping: (X_u, Y_v, Z_w, K_p, M_q, N_r) magnitudes (N·s/m, N·m·s/rad).
        quadratic_damping: (X_u|u|, …, N_r|r|) magnitudes (N·s²/m², N·m·s²/rad²).
        thruster_max_forward_n: largest forward thrust of one T200 (N).
        thruster_max_reverse_n: largest reverse thrust of one T200, as a magnitude (N).
        hull_half_extents: half sizes (x, y, z) of the collision box centred at the CG (m);
            the defaults cover the Heavy's 457 × 575 × 254 mm outline.
        attitude_hold: whether :meth:`diverfollow.world.auv.Hydrodynamics.step` runs the roll/pitch autopilot
            (ArduSub's "stabilize"); False leaves roll and pitch passive (open loop).
        attitude_kp: proportional gains (roll, pitch) of the hold (N·m/rad), on the tilt
            error (see :func:`diverfollow.world.auv._attitude_hold_torque`).
        attitude_kd: derivative gains (roll, pitch) on the body rates p, q (N·m·s/rad).
            The defaults give natural frequencies √(kp / (I + added mass)) of 13.3 rad/s
            (roll) and 14.8 rad/s (pitch) at damping ratios 1.00 and 1.11 (before the
            vehicle's own damping), and a steady tilt of 1° per 1.4 N·m of disturbing moment.
    """

    mass: float = 13.5
    displaced_volume: float = 0.0134
    water_density: float = 1000.0
    gravity: float = 9.81
    inertia: tuple[float, float, float] = (0.26, 0.23, 0.37)
    center_of_buoyancy: tuple[float, float, float] = (0.0, 0.0, 0.01)
    added_mass: tuple[float, float, float, float, float, float] = (6.36, 7.12, 18.69, 0.189, 0.135, 0.222)
    linear_damping: tuple[float, float, float, float, float, float] = (13.7, 0.0, 33.0, 0.0, 0.8, 0.0)
    quadratic_damping: tuple[float, float, float, float, float, float] = (141.0, 217.0, 190.0, 1.19, 0.47, 1.50)
    thruster_max_forward_n: float = 50.0
    thruster_max_reverse_n: float = 40.0
    hull_half_extents: tuple[float, float, float] = (0.23, 0.29, 0.13)
    attitude_hold: bool = True
    attitude_kp: tuple[float, float] = (80.0, 80.0)
    attitude_kd: tuple[float, float] = (12.0, 12.0)

    def __post_init__(self) -> None:
        expected = {
            "mass": "a positive number (kg)",
            "displaced_volume": "a positive number (m³)",
            "water_density": "a positive number (kg/m³)",
            "gravity": "a positive number (m/s²)",
            "thruster_max_forward_n": "a positive number (N)",
            "thruster_max_reverse_n": "a positive number (N)",
        }
        for name, what in expected.items():
            value = getattr(self, name)
            is_number = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if not (is_number and math.isfinite(value) and value > 0):
                raise ValueError(f"AUVParams.{name} must be {what}, got {value!r}")
            object.__setattr__(self, name, float(value))
        vectors = {
            "inertia": (3, "positive", "kg·m²"),
            "center_of_buoyancy": (3, "finite", "m"),
            "added_mass": (6, "non-negative", "kg, kg·m²"),
            "linear_damping": (6, "non-negative", "N·s/m, N·m·s/rad"),
            "quadratic_damping": (6, "non-negative", "N·s²/m², N·m·s²/rad²"),
            "hull_half_extents": (3, "positive", "m"),
            "attitude_kp": (2, "non-negative", "N·m/rad, roll and pitch"),
            "attitude_kd": (2, "non-negative", "N·m·s/rad, roll and pitch"),
        }
        if not isinstance(self.attitude_hold, (bool, np.bool_)):
            raise ValueError(f"AUVParams.attitude_hold must be True or False, got {self.attitude_hold!r}")
        object.__setattr__(self, "attitude_hold", bool(self.attitude_hold))
        for name, (length, sign, unit) in vectors.items():
            value = getattr(self, name)
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                array = np.empty(0)
            valid = array.shape == (length,) and bool(np.all(np.isfinite(array)))
            if sign == "positive":
                valid = valid and bool(np.all(array > 0))
            elif sign == "non-negative":
                valid = valid and bool(np.all(array >= 0))
            if not valid:
                raise ValueError(f"AUVParams.{name} must be {length} {sign} numbers ({unit}), got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in array))
        ix, iy, iz = self.inertia
        if ix + iy < iz or iy + iz < ix or iz + ix < iy:
            raise ValueError(
                f"AUVParams.inertia must satisfy the triangle inequality of a rigid body "
                f"(each moment ≤ the sum of the other two), got {self.inertia!r}"
            )

    @property
    def weight_n(self) -> float:
        """Weight m g (N)."""
        return self.mass * self.gravity

    @property
    def buoyancy_n(self) -> float:
        """Buoyancy ρ ∇ g (N)."""
        return self.water_density * self.displaced_volume * self.gravity
