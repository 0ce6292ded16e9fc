"""The Follow observation vector: its layout and how it is built from an estimate.

All quantities are in the AUV body frame (x forward, y left, z up) unless noted.

| index | name | meaning | unit |
| --- | --- | --- | --- |
| 0–2 | diver_position | estimated Spine joint of the diver | m |
| 3–8 | diver_orientation | first two columns of R_body_diver (6-D rotation) | – |
| 9–11 | diver_velocity | estimated diver velocity relative to the camera | m/s |
| 12 | estimate_valid | 1 if this step's estimate is a fresh measurement | – |
| 13 | estimate_age | time since the last fresh measurement, capped at the lost timeout | s |
| 14–16 | auv_velocity | AUV linear velocity over ground (DVL) | m/s |
| 17–19 | auv_angular_velocity | AUV angular velocity (gyro) | rad/s |
| 20 | auv_depth | depth of the AUV (pressure sensor) | m |
| 21–22 | auv_roll_pitch | roll and pitch of the AUV (AHRS) | rad |
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from diverfollow.geometry import FloatArray

OBSERVATION_FIELDS: dict[str, slice] = {
    "diver_position": slice(0, 3),
    "diver_orientation": slice(3, 9),
    "diver_velocity": slice(9, 12),
    "estimate_valid": slice(12, 13),
    "estimate_age": slice(13, 14),
    "auv_velocity": slice(14, 17),
    "auv_angular_velocity": slice(17, 20),
    "auv_depth": slice(20, 21),
    "auv_roll_pitch": slice(21, 23),
}
OBSERVATION_SIZE = 23

#: Physical bounds of each field (the observation is clipped to them).
_FIELD_BOUNDS: dict[str, tuple[float, float]] = {
    "diver_position": (-100.0, 100.0),
    "diver_orientation": (-1.0, 1.0),
    "diver_velocity": (-20.0, 20.0),
    "estimate_valid": (0.0, 1.0),
    "estimate_age": (0.0, 120.0),
    "auv_velocity": (-10.0, 10.0),
    "auv_angular_velocity": (-20.0, 20.0),
    "auv_depth": (-5.0, 250.0),
    "auv_roll_pitch": (-math.pi, math.pi),
}


def _bounds_array(side: int) -> np.ndarray:
    """The lower (``side`` 0) or upper (1) bound of every observation entry, float32."""
    bounds = np.zeros(OBSERVATION_SIZE, dtype=np.float32)
    for name, limits in _FIELD_BOUNDS.items():
        bounds[OBSERVATION_FIELDS[name]] = limits[side]
    return bounds


OBSERVATION_LOW = _bounds_array(0)
OBSERVATION_HIGH = _bounds_array(1)


def observation_field(observation: np.ndarray, name: str) -> np.ndarray:
    """The named part of an observation (or of a batch of them, last axis)."""
    return observation[..., OBSERVATION_FIELDS[name]]


class ControllerView(NamedTuple):
    """The fields of one observation a controller reads, as float64 (layout in this module's table)."""

    diver_position: FloatArray  # a copy (m): controllers extrapolate it in place
    diver_velocity: FloatArray  # m/s
    valid: bool
    age_s: float
    auv_velocity: FloatArray  # m/s
    yaw_rate: float  # rad/s
    roll: float  # rad
    pitch: float  # rad


def controller_view(observation: np.ndarray) -> ControllerView:
    """The :class:`ControllerView` of one float64 observation."""
    roll, pitch = observation_field(observation, "auv_roll_pitch").tolist()
    return ControllerView(
        observation_field(observation, "diver_position").copy(),
        observation_field(observation, "diver_velocity"),
        bool(observation_field(observation, "estimate_valid")[0] > 0.5),
        float(observation_field(observation, "estimate_age")[0]),
        observation_field(observation, "auv_velocity"),
        float(observation_field(observation, "auv_angular_velocity")[2]),
        roll,
        pitch,
    )


def never_seen(observation: np.ndarray, camera_offset: FloatArray) -> bool:
    """Whether ``observation`` carries no estimate yet: not valid, and the diver at the camera-frame origin.

    Before the first estimate the env holds the camera frame's origin, which this observation's
    body frame puts at the camera mount (``camera_offset``, m; float32 in the observation): a
    controller aiming at it would turn at full rate, so it should wait instead.
    """
    valid = observation_field(observation, "estimate_valid")[0] > 0.5
    position = observation_field(observation, "diver_position")
    return not valid and bool(np.allclose(position, camera_offset, rtol=0.0, atol=1e-6))


def build_observation(
    out: np.ndarray,
    R_body_cam: FloatArray,
    p_body_cam: FloatArray,
    diver_position_cam: FloatArray,
    R_cam_diver: FloatArray,
    diver_velocity_cam: FloatArray,
    valid: bool,
    age_s: float,
    auv_velocity: FloatArray,
    auv_angular_velocity: FloatArray,
    auv_depth: float,
    R_world_body: FloatArray,
) -> np.ndarray:
    """Fill ``out`` (float32, :data:`OBSERVATION_SIZE`) and return it.

    The diver estimate comes in the onboard camera frame (OpenCV axes) and is moved into
    the AUV body frame with the camera mount (R_body_cam, p_body_cam); every field is
    clipped to its physical bounds.
    """
    _fill_observation(
        out, OBSERVATION_LOW, OBSERVATION_HIGH, R_body_cam, p_body_cam, diver_position_cam, R_cam_diver,
        diver_velocity_cam, 1.0 if valid else 0.0, age_s, auv_velocity, auv_angular_velocity, auv_depth, R_world_body,
    )
    return out


@njit(cache=True)
def _fill_observation(out, low, high, R_bc, p_bc, position, R_cd, velocity, valid, age, v, w, depth, R_wb):  # type: ignore[no-untyped-def]
    # Compiled: with numpy, the dozen small products and slice writes cost ~15 µs a step.
    for i in range(3):
        out[i] = R_bc[i, 0] * position[0] + R_bc[i, 1] * position[1] + R_bc[i, 2] * position[2] + p_bc[i]
        for column in range(2):
            out[3 + 3 * column + i] = (
                R_bc[i, 0] * R_cd[0, column] + R_bc[i, 1] * R_cd[1, column] + R_bc[i, 2] * R_cd[2, column]
            )
        out[9 + i] = R_bc[i, 0] * velocity[0] + R_bc[i, 1] * velocity[1] + R_bc[i, 2] * velocity[2]
        out[14 + i] = v[i]
        out[17 + i] = w[i]
    out[12] = valid
    out[13] = age
    out[20] = depth
    out[21] = math.atan2(R_wb[2, 1], R_wb[2, 2])
    out[22] = math.asin(max(-1.0, min(1.0, -R_wb[2, 0])))
    for i in range(out.shape[0]):
        out[i] = min(max(out[i], low[i]), high[i])
