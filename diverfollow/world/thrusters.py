"""The BlueROV2 Heavy's eight T200 thrusters: geometry, allocation and saturation.

Geometry after von Benzon et al. (2022), Table A1 (positions) and ArduSub's VECTORED_6DOF
frame (directions; see :data:`THRUSTER_DIRECTIONS`). Body frame x forward, y left, z up,
origin at the centre of gravity; thrusts in N, wrenches as (force N, torque about the CG N·m)
ordered (surge, sway, heave, roll, pitch, yaw).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from diverfollow.geometry import FloatArray
from diverfollow.world.auv_params import AUVParams

__all__ = ["THRUSTER_DIRECTIONS", "THRUSTER_POSITIONS_M", "ThrusterAllocation", "allocate_into", "wrench_into"]

_HALF_SQRT2 = math.sqrt(0.5)

#: Thruster positions (m) in the body frame, von Benzon et al. (2022) Table A1, converted
#: from Fossen's axes (y starboard, z down) to ours (y left, z up). Order as ArduSub's
#: VECTORED_6DOF frame: horizontal front-right, front-left, rear-right, rear-left, then
#: vertical front-right, front-left, rear-right, rear-left.
THRUSTER_POSITIONS_M = np.array(
    [
        [0.156, -0.111, -0.085],
        [0.156, 0.111, -0.085],
        [-0.156, -0.111, -0.085],
        [-0.156, 0.111, -0.085],
        [0.120, -0.218, 0.0],
        [0.120, 0.218, 0.0],
        [-0.120, -0.218, 0.0],
        [-0.120, 0.218, 0.0],
    ]
)

#: Direction (unit, body frame) in which each thruster pushes the vehicle under forward
#: (positive) thrust. The axes follow von Benzon et al. Table A1 (45° in the horizontal
#: plane, vertical); which way along the axis is "forward" follows the motor factors of
#: ArduSub's VECTORED_6DOF frame (AP_Motors6DOF.cpp), which Blue Robotics state are set by
#: each thruster's physical forward direction: the front horizontal thrusters push
#: backward-outward and the rear ones forward-outward, and all four vertical thrusters
#: push down (ArduSub gives all four the throttle factor −1, climbing on reverse thrust).
THRUSTER_DIRECTIONS = np.array(
    [
        [-_HALF_SQRT2, -_HALF_SQRT2, 0.0],
        [-_HALF_SQRT2, _HALF_SQRT2, 0.0],
        [_HALF_SQRT2, -_HALF_SQRT2, 0.0],
        [_HALF_SQRT2, _HALF_SQRT2, 0.0],
        [0.0, 0.0, -1.0],
        [0.0, 0.0, -1.0],
        [0.0, 0.0, -1.0],
        [0.0, 0.0, -1.0],
    ]
)

#: Rows of the wrench (surge, sway, heave, roll, pitch, yaw) that the pilot's command sets,
#: and those that the attitude hold sets.
_COMMANDED_AXES = (0, 1, 2, 5)
_ATTITUDE_AXES = (3, 4)


# The allocation runs at every physics substep, inside the compiled loop of
# Hydrodynamics.step; on 4- and 8-element arrays numpy's per-call overhead (microseconds
# per reduction) would dominate, hence these kernels. ThrusterAllocation.allocate and the
# loop call the same allocate_into, so there is one allocation law.


@njit(cache=True)
def _saturation_scale(thrusts: np.ndarray, forward_limit: float, reverse_limit: float) -> float:
    """Largest s such that s·thrusts lies within [−reverse_limit, +forward_limit] (N) for every thruster."""
    scale = math.inf
    for t in thrusts:
        if t > 1e-12:
            scale = min(scale, forward_limit / t)
        elif t < -1e-12:
            scale = min(scale, reverse_limit / -t)
    return scale


@njit(cache=True)
def allocate_into(
    thrusts: np.ndarray,
    pilot: np.ndarray,
    unit_thrusts: np.ndarray,
    max_wrench: np.ndarray,
    command: np.ndarray,
    roll_torque: float,
    pitch_torque: float,
    forward_limit: float,
    reverse_limit: float,
) -> None:
    """Write into ``thrusts`` (8,) the thrusts (N) for a pilot ``command`` (4,) and the hold's torques.

    ``unit_thrusts`` (8, 6) holds the minimum-norm thrusts of a unit wrench on surge,
    sway, heave, yaw, roll and pitch (columns in that order); ``pilot`` (8,) is scratch
    space. The attitude torques (N·m about body x and y) come first: their thrusts,
    scaled down as a whole only if they alone pass a limit. The pilot's wrench
    ``clip(command, −1, 1) · max_wrench`` on (surge, sway, heave, yaw) is then added, its
    thrusts scaled as a whole by the largest factor in [0, 1] that keeps every thruster
    within [−reverse_limit, +forward_limit].
    """
    for k in range(4):
        if not math.isfinite(command[k]):
            raise ValueError("command must be four finite numbers (surge, sway, heave, yaw in [-1, 1])")
    surge = min(1.0, max(-1.0, command[0])) * max_wrench[0]
    sway = min(1.0, max(-1.0, command[1])) * max_wrench[1]
    heave = min(1.0, max(-1.0, command[2])) * max_wrench[2]
    yaw = min(1.0, max(-1.0, command[3])) * max_wrench[3]
    n = thrusts.shape[0]
    # 1. The attitude hold has the first call on the thrusters.
    for i in range(n):
        thrusts[i] = unit_thrusts[i, 4] * roll_torque + unit_thrusts[i, 5] * pitch_torque
    attitude_scale = min(1.0, _saturation_scale(thrusts, forward_limit, reverse_limit))
    # 2. The pilot's command, in the headroom that is left: the largest s with
    #    attitude + s·pilot within the limits for every thruster.
    pilot_scale = math.inf
    for i in range(n):
        thrusts[i] *= attitude_scale
        u = unit_thrusts[i]
        p = u[0] * surge + u[1] * sway + u[2] * heave + u[3] * yaw
        pilot[i] = p
        if p > 1e-12:
            pilot_scale = min(pilot_scale, (forward_limit - thrusts[i]) / p)
        elif p < -1e-12:
            pilot_scale = min(pilot_scale, (reverse_limit + thrusts[i]) / -p)
    pilot_scale = min(1.0, max(0.0, pilot_scale))
    for i in range(n):
        t = thrusts[i] + pilot_scale * pilot[i]
        # Rounding can pass a limit by an ulp; clamp that (a NaN compares false and passes through).
        if t > forward_limit:
            t = forward_limit
        elif t < -reverse_limit:
            t = -reverse_limit
        thrusts[i] = t


@njit(cache=True)
def wrench_into(matrix: np.ndarray, thrusts: np.ndarray, wrench: np.ndarray) -> None:
    """``wrench[:] = matrix @ thrusts``."""
    for k in range(wrench.shape[0]):
        wrench[k] = 0.0
    for i in range(thrusts.shape[0]):
        for k in range(wrench.shape[0]):
            wrench[k] += matrix[k, i] * thrusts[i]


@njit(cache=True)
def _wrench(matrix: np.ndarray, thrusts: np.ndarray) -> np.ndarray:
    """``matrix @ thrusts`` for finite thrusts."""
    for i in range(thrusts.shape[0]):
        if not math.isfinite(thrusts[i]):
            raise ValueError("thrusts must be eight finite numbers (N per thruster)")
    wrench = np.empty(matrix.shape[0])
    wrench_into(matrix, thrusts, wrench)
    return wrench


class ThrusterAllocation:
    """Maps a normalised (surge, sway, heave, yaw) command, plus roll/pitch hold torques, to the eight T200 thrusts.

    Attributes:
        positions: (8, 3) thruster positions in the body frame (m).
        directions: (8, 3) unit body-frame directions of forward thrust.
        matrix: (6, 8) allocation matrix B: body wrench (N, N·m, about the CG) = B @ thrusts (N).
        max_wrench: (4,) the largest surge force (N), sway force (N), heave force (N) and
            yaw torque (N·m) the allocation gives along that axis alone, in the stronger of
            its two directions (heave: up uses reverse thrust and is the weaker).
        max_attitude_torque: (2,) the same for roll and pitch torque (N·m).
        unit_thrusts: (8, 6) minimum-norm thrusts (N) of a unit wrench on surge, sway,
            heave, yaw, roll and pitch, in that order (columns), as :func:`allocate_into` reads them.
    """

    def __init__(self, params: AUVParams) -> None:
        self.forward_limit_n = params.thruster_max_forward_n
        self.reverse_limit_n = params.thruster_max_reverse_n
        self.positions: FloatArray = THRUSTER_POSITIONS_M.copy()
        self.directions: FloatArray = THRUSTER_DIRECTIONS.copy()
        self.matrix: FloatArray = np.vstack([self.directions.T, np.cross(self.positions, self.directions).T])
        # Minimum-norm (pseudo-inverse) thrusts for a unit wrench on surge, sway, heave,
        # yaw, roll and pitch, in that order: the pilot's axes, then the hold's.
        pinv = np.linalg.pinv(self.matrix)
        self.unit_thrusts: FloatArray = np.ascontiguousarray(pinv[:, _COMMANDED_AXES + _ATTITUDE_AXES])
        limits = (self.forward_limit_n, self.reverse_limit_n)
        strongest = [
            max(_saturation_scale(unit, *limits), _saturation_scale(-unit, *limits)) for unit in self.unit_thrusts.T
        ]
        self.max_wrench: FloatArray = np.array(strongest[:4])
        self.max_attitude_torque: FloatArray = np.array(strongest[4:])

    def allocate(self, command: FloatArray, attitude_torque: FloatArray | None = None) -> FloatArray:
        """Per-thruster thrust (8,) in N for a command (4,) of surge, sway, heave, yaw in [−1, 1].

        The pilot's wanted body wrench is ``command * max_wrench`` on (surge, sway, heave,
        yaw); ``attitude_torque`` (2,) adds roll and pitch torques (N·m, body x and y; None:
        zero), as the attitude hold of :class:`~diverfollow.world.auv.Hydrodynamics` asks. Thrusts are minimum-norm
        (pseudo-inverse) solutions; the attitude torques have priority: they are met in
        full unless they alone pass a thruster limit (then scaled down to fit), and the
        pilot's thrusts are added on top, scaled down as a whole until every thruster is
        within its limit (+forward / −reverse), which keeps the direction of the pilot's
        wrench and scales its size. Command values are clipped to [−1, 1].

        Raises:
            ValueError: ``command`` is not four finite numbers, or ``attitude_torque`` not two.
        """
        c = np.asarray(command, dtype=np.float64)
        if c.shape != (4,):
            raise ValueError(f"command must have shape (4,) (surge, sway, heave, yaw), got shape {c.shape}")
        roll = pitch = 0.0
        if attitude_torque is not None:
            torque = np.asarray(attitude_torque, dtype=np.float64)
            if torque.shape != (2,) or not np.all(np.isfinite(torque)):
                raise ValueError(
                    f"attitude_torque must be two finite numbers (roll, pitch; N·m), got {attitude_torque!r}"
                )
            roll, pitch = float(torque[0]), float(torque[1])
        thrusts, scratch = np.empty(8), np.empty(8)
        limits = (self.forward_limit_n, self.reverse_limit_n)
        allocate_into(thrusts, scratch, self.unit_thrusts, self.max_wrench, c, roll, pitch, *limits)
        return thrusts

    def wrench(self, thrusts: FloatArray) -> FloatArray:
        """Body-frame wrench (6,): force (N) and torque about the CG (N·m) of thrusts (8,) in N.

        Raises:
            ValueError: ``thrusts`` is not eight finite numbers.
        """
        t = np.asarray(thrusts, dtype=np.float64)
        if t.shape != (8,):
            raise ValueError(f"thrusts must have shape (8,) (N per thruster), got shape {t.shape}")
        return _wrench(self.matrix, t)
