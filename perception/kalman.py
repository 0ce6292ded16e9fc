"""Kalman smoothing of the diver's torso pose, in a navigation (world) frame or the camera frame.

The pose solver (RANSAC PnP on the lifter's output, DESIGN §5) gives, once per camera
frame, the rotation ``R_cam_diver`` and translation ``t_cam_diver`` (m) of the diver's
body frame in the OpenCV camera frame (x right, y down, z forward) — or nothing, when the
detector found no diver or PnP failed. :class:`DiverPoseFilter` turns that stream into a
smooth estimate with velocities, covariances and a validity flag; :func:`rts_smooth` runs
the same filter over a recorded sequence and then the Rauch–Tung–Striebel smoother
backwards, for offline analysis.

The filter runs in the frame its measurements are given in (:class:`PoseMeasurement`).
The env and the eval give them in the world frame together with the camera's pose there
(exact navigation), so that the diver's constant-velocity model does not see the
vehicle's own turns; with no camera pose the frame is the camera's (a fixed camera).

Model
-----
Position and orientation are two independent filters (the PnP errors of the two are
weakly coupled, and keeping them apart keeps each linear or nearly so).

* **Position**: filterpy ``KalmanFilter`` with state ``(p, v)`` ∈ R⁶ (the filter's
  frame, m and m/s), constant velocity driven by continuous white acceleration of power
  spectral density ``q`` (m²/s³) per axis — the discrete ``Q`` is exactly
  ``q·[[dt³/3, dt²/2], [dt²/2, dt]]`` per axis, so it is correct for any frame interval.
* **Orientation**: an error-state (multiplicative) Kalman filter. The nominal rotation
  ``R̂`` lives on SO(3); the filter state is ``(δθ, ω)`` ∈ R⁶ with the true rotation
  ``R = R̂ · Exp(δθ)`` (δθ a rotation vector in the diver's body frame, rad) and ``ω`` the
  body-frame angular rate (rad/s), constant and driven by white angular acceleration of
  spectral density ``q_ω`` (rad²/s³). After every predict and update the error ``δθ`` is
  folded into ``R̂`` and reset to zero. The innovation of a measured rotation ``R_m`` is
  ``Log(R̂ᵀ R_m)``, a vector relative to the current estimate, so nothing in the filter
  ever sees an Euler angle or a quaternion sign: a yaw sweep through ±180° is as smooth
  as one through 0°. (The alternative, a quaternion filter with hemisphere alignment,
  needs a renormalisation and a rank-deficient 4×4 covariance; the error state is
  minimal and its covariance is in rad², which is what gating and users want.)

Measurement noise
-----------------
PnP's depth error dominates: the paper's Table 2 gives mean absolute errors of
X 7.3 cm, Y 4.0 cm, Z 27.2 cm overall, and every axis grows roughly in proportion to the
range (Z: 12.8 cm at ~3 m, 29.9 cm at ~5 m, 43.0 cm at ~11 m). The standard deviation of
the translation noise on camera axis i is therefore ``max(floor, c_i · depth)`` (so the
variance scales with depth²), with ``c = (0.015, 0.010, 0.060)`` per metre of depth —
the paper's mean absolute errors divided by the band's range and multiplied by
√(π/2) ≈ 1.25 (mean absolute → standard deviation of a Gaussian), rounded up. The depth
used is the filter's predicted z (the measured z when there is no prediction yet), so a
noisy measurement does not choose its own weight.

The rotation noise is isotropic, ``σ_R = 0.14 rad`` per body axis: the paper's 12.6°
mean geodesic error is the mean norm of a 3-D isotropic Gaussian, 1.596 σ. Its per-Euler
errors (roll 7.0°, pitch 8.5°, yaw 2.6°) are about camera-fixed axes and do not map onto
the body axes, so they are not used per axis.

Gating
------
Each half of a measurement is tested against its predicted distribution by its squared
Mahalanobis distance ``d² = yᵀ S⁻¹ y`` (3 degrees of freedom each); the threshold is the
chi-square quantile at ``gate_probability`` (0.999 → 16.27, so a consistent measurement
is wrongly rejected once in a thousand frames). A PnP solution is one hypothesis from one
set of correspondences, so if either half fails, the whole measurement is rejected and
counted as missed.

Coasting, validity and re-acquisition
-------------------------------------
Without an accepted measurement the filter keeps predicting (its covariance grows), its
velocity and angular rate decaying with the time constant ``coast_decay_s``, and
``age_s`` counts the time since the last accepted one; the estimate is ``valid`` while
``age_s ≤ max_coast_s``. The first measurement after the estimate went invalid
re-initialises the filter instead of being gated against a stale prediction, and so
does the ``reacquire_after_rejections``-th gated-out measurement in a row when the run's
positions agree: the first rejected measurement starts a candidate track, each later one
must pass that candidate's position gate (or starts it afresh), so scattered outliers — a
pose flipped front to back, then another a metre deeper — never take the track over.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from filterpy.kalman import rts_smoother as _filterpy_rts_smoother
from numpy.typing import ArrayLike
from scipy.stats import chi2

from diverfollow.geometry import FloatArray, mat_from_rotvec, rotvec_from_mat

__all__ = [
    "DiverPoseFilter",
    "FilterConfig",
    "FilteredPose",
    "PoseMeasurement",
    "SmoothingResult",
    "rts_smooth",
]

_ROTATION_TOLERANCE = 1e-4  # max |RᵀR − I| accepted as a rotation before re-orthonormalising


class PoseMeasurement(NamedTuple):
    """One pose-solver output: the diver's body frame in the filter's frame.

    ``rotation`` is R_frame_diver (3×3, body axes as columns); ``translation`` is the
    body frame's origin (the Spine joint) in the filter's frame (3,), metres. By default
    the filter's frame is the OpenCV camera frame. To filter in a navigation frame instead
    (world-fixed, so that the diver's constant-velocity model is not broken by the
    vehicle's own turns), give the pose in that frame together with the camera's pose in
    it, ``camera_rotation`` R_frame_cam and ``camera_position`` (m): the depth-scaled
    camera-axis noise is then rotated into the frame.
    """

    rotation: FloatArray
    translation: FloatArray
    camera_rotation: FloatArray | None = None
    camera_position: FloatArray | None = None


class FilteredPose(NamedTuple):
    """The filter's estimate after one frame, in the filter's frame (the measurements'; by default the camera's).

    Before the first measurement, the arrays are NaN and ``valid`` is False.
    """

    rotation: FloatArray  #: R_frame_diver (3×3), frame = the measurements' frame.
    translation: FloatArray  #: diver origin in the filter's frame (3,), m.
    velocity: FloatArray  #: d/dt of ``translation`` (3,), m/s, filter's frame.
    angular_velocity: FloatArray  #: diver's angular rate (3,), rad/s, diver body frame.
    position_covariance: FloatArray  #: covariance of ``translation`` (3×3), m².
    rotation_covariance: FloatArray  #: covariance of the body-frame rotation error (3×3), rad².
    valid: bool  #: initialised and ``age_s ≤ max_coast_s``.
    age_s: float  #: seconds since the last accepted measurement (inf before the first).
    accepted: bool  #: this frame's measurement was used (present and inside the gate).


@dataclass(frozen=True)
class FilterConfig:
    """Noise and bookkeeping parameters of :class:`DiverPoseFilter` (see the module docstring)."""

    position_accel_psd: float = 0.1
    """Power spectral density of the white relative acceleration, m²/s³ per axis of the filter's frame.
    0.1 lets the velocity wander by √(0.1·1 s) ≈ 0.32 m/s in one second: a diver's
    speed changes by a few tenths of a m/s within a kick cycle or a turn (cruise
    0.2–0.5 m/s). Filtered in the camera frame, the vehicle's own turns also appear as
    apparent acceleration, which the filter does not compensate; in a navigation frame
    they do not."""

    angular_accel_psd: float = 0.3
    """Power spectral density of the white angular acceleration, rad²/s³ per body axis;
    √(0.3·1 s) ≈ 0.55 rad/s of rate change in a second covers a diver's banked turn."""

    translation_noise_per_m: tuple[float, float, float] = (0.015, 0.010, 0.060)
    """Translation measurement noise std per metre of depth, (x, y, z) camera axes, m/m.
    Depth (z) is about five times noisier than x and y (paper Table 2)."""

    translation_noise_floor_m: float = 0.02
    """Lower bound of the translation noise std per axis, m (close range, pixel noise)."""

    min_depth_m: float = 0.3
    """Depth below which the noise scaling uses this value instead, m."""

    rotation_noise_rad: float = 0.14
    """Rotation measurement noise std per body axis, rad (≈ 8°; paper's 12.6° geodesic)."""

    initial_velocity_std: float = 1.0
    """Std of the velocity at (re-)initialisation, m/s per axis (a sprinting diver)."""

    initial_angular_rate_std: float = 1.0
    """Std of the angular rate at (re-)initialisation, rad/s per axis."""

    gate_probability: float = 0.999
    """Chi-square probability (3 DoF per half) of the Mahalanobis gate; 1.0 disables it."""

    max_coast_s: float = 2.0
    """Seconds without an accepted measurement after which the estimate is invalid, s."""

    coast_decay_s: float = 0.5
    """Time constant (s) with which the velocity and the angular rate decay while the filter
    coasts (after a step without an accepted measurement); 0: they hold (constant rates).
    A rate estimated from the first frames of a track can be wild (a 0.8 m step in 0.1 s
    after a re-initialisation gave 2 m/s towards the camera, and the prediction carried the
    diver 2 m in 1 s, out of reach of every later measurement's gate); decaying, a coast
    moves the estimate at most rate · (dt + τ). Held-out closed loop (docs/benchmarks.md,
    2026-12-25, eleventh session): no change in follow or station keeping on average, and
    the station episode that the constant-rate coast lost was kept."""

    reacquire_after_rejections: int = 3
    """Consecutive measurements rejected by the gate after which the filter re-initialises
    from the latest one, if their positions agree with each other (each inside the position
    gate of a candidate track started on the first): a run of mutually consistent
    measurements that all disagree with the prediction means the track, not the
    measurements, is wrong (e.g. acquired on a bad first solution). 3 frames at 10 Hz: one or two outliers in a row are
    still rejected, and so is any run of outliers that disagree with one another."""

    def __post_init__(self) -> None:
        positive = {
            "position_accel_psd": self.position_accel_psd,
            "angular_accel_psd": self.angular_accel_psd,
            "translation_noise_floor_m": self.translation_noise_floor_m,
            "min_depth_m": self.min_depth_m,
            "rotation_noise_rad": self.rotation_noise_rad,
            "initial_velocity_std": self.initial_velocity_std,
            "initial_angular_rate_std": self.initial_angular_rate_std,
            "max_coast_s": self.max_coast_s,
        }
        for name, value in positive.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"FilterConfig.{name} must be a finite number > 0, got {value!r}")
        decay = self.coast_decay_s
        if not (isinstance(decay, (int, float)) and math.isfinite(decay) and decay >= 0):
            raise ValueError(f"FilterConfig.coast_decay_s must be a finite number >= 0 (0: no decay), got {decay!r}")
        c = tuple(self.translation_noise_per_m)
        if len(c) != 3 or not all(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 for v in c):
            raise ValueError(
                "FilterConfig.translation_noise_per_m must be three finite numbers ≥ 0 (x, y, z), "
                f"got {self.translation_noise_per_m!r}"
            )
        r = self.reacquire_after_rejections
        if isinstance(r, bool) or not isinstance(r, int) or r < 1:
            raise ValueError(f"FilterConfig.reacquire_after_rejections must be an integer >= 1, got {r!r}")
        if not (0.0 < self.gate_probability <= 1.0):
            raise ValueError(f"FilterConfig.gate_probability must be in (0, 1], got {self.gate_probability!r}")

    @property
    def gate_threshold(self) -> float:
        """Squared-Mahalanobis threshold for one 3-DoF half of a measurement (inf: no gate)."""
        return math.inf if self.gate_probability >= 1.0 else float(chi2.ppf(self.gate_probability, df=3))


# --------------------------------------------------------------------------- SO(3) helpers


def _orthonormalise(R: FloatArray) -> FloatArray:
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


# --------------------------------------------------------------------------- input checks


def _check_dt(dt: float) -> float:
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"dt must be a finite number of seconds > 0, got {dt!r}")
    return value


def _check_measurement(measurement: PoseMeasurement | None) -> PoseMeasurement | None:
    if measurement is None:
        return None
    if not isinstance(measurement, PoseMeasurement):
        raise ValueError(
            f"measurement must be a PoseMeasurement(rotation, translation) or None, got {type(measurement).__name__}"
        )
    rotation, translation, camera_rotation, camera_position = measurement
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"measurement.rotation must have shape (3, 3), got {R.shape}")
    if t.shape != (3,):
        raise ValueError(f"measurement.translation must have shape (3,), got {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError("measurement.rotation and measurement.translation must be finite (no NaN or inf)")
    if np.max(np.abs(R.T @ R - np.eye(3))) > _ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise ValueError("measurement.rotation must be a proper rotation matrix (RᵀR = I, det = +1)")
    if (camera_rotation is None) != (camera_position is None):
        raise ValueError("measurement.camera_rotation and camera_position come together (or neither)")
    if camera_rotation is None:
        return PoseMeasurement(_orthonormalise(R), t.copy())
    Rc = np.asarray(camera_rotation, dtype=np.float64)
    pc = np.asarray(camera_position, dtype=np.float64)
    if Rc.shape != (3, 3) or pc.shape != (3,) or not (np.all(np.isfinite(Rc)) and np.all(np.isfinite(pc))):
        raise ValueError(
            f"measurement.camera_rotation must be a finite (3, 3) and camera_position a finite (3,), "
            f"got {Rc.shape} and {pc.shape}"
        )
    return PoseMeasurement(_orthonormalise(R), t.copy(), _orthonormalise(Rc), pc.copy())


# --------------------------------------------------------------------------- the filter


@dataclass
class _StepRecord:
    """What the RTS pass needs from one forward step (private)."""

    segment: int  # −1 before the first acquisition; +1 at every (re-)initialisation
    initialised_here: bool
    x_pos: FloatArray
    P_pos: FloatArray
    F_pos: FloatArray  # transition from the previous step to this one
    Q_pos: FloatArray
    R_nominal: FloatArray
    omega: FloatArray
    P_rot: FloatArray
    F_rot: FloatArray
    Q_rot: FloatArray
    R_predicted: FloatArray  # nominal rotation predicted from the previous step
    omega_predicted: FloatArray
    pose: FilteredPose


@dataclass
class _History:
    records: list[_StepRecord] = field(default_factory=list)


def _cv_transition(reach: float, decay: float = 1.0) -> FloatArray:
    """Transition of (position, rate): position += reach · rate, rate *= decay (constant rate: reach = dt, decay 1)."""
    F = np.eye(6)
    F[0:3, 3:6] = reach * np.eye(3)
    F[3:6, 3:6] = decay * np.eye(3)
    return F


class DiverPoseFilter:
    """Constant-velocity position and error-state orientation filter for the diver's pose.

    Call :meth:`update` once per camera frame with the pose solver's output (or None)
    and the time since the previous call; see the module docstring for the model.
    """

    def __init__(self, config: FilterConfig | None = None) -> None:
        self.config = config if config is not None else FilterConfig()
        if not isinstance(self.config, FilterConfig):
            # ValueError, not TypeError: one error type for every bad argument.
            raise ValueError(f"config must be a FilterConfig, got {type(self.config).__name__}")
        self._gate = self.config.gate_threshold
        self._is_candidate = False  # a re-acquisition candidate: position gate only, no candidate of its own
        self._history: _History | None = None
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next measurement initialises the filter."""
        self._position = KalmanFilter(dim_x=6, dim_z=3)
        self._position.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self._orientation = KalmanFilter(dim_x=6, dim_z=3)
        self._orientation.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        self._R_nominal = np.eye(3)
        self._initialised = False
        self._age_s = math.inf
        self._segment = -1
        self._candidate: DiverPoseFilter | None = None
        self._candidate_run = 0

    @property
    def initialised(self) -> bool:
        """Whether a measurement has initialised the filter since the last reset."""
        return self._initialised

    # -- one frame -------------------------------------------------------------------

    def update(self, measurement: PoseMeasurement | None, dt: float) -> FilteredPose:
        """Advance by ``dt`` seconds and fuse this frame's measurement, if any.

        ``dt`` (s, > 0) is the time since the previous call; it is checked but unused on
        the call that initialises the filter. ``measurement`` is None for a frame with no
        detection or no valid PnP solution.
        """
        dt = _check_dt(dt)
        m = _check_measurement(measurement)
        F_pos = Q_pos = F_rot = Q_rot = np.eye(6)
        R_predicted, omega_predicted = self._R_nominal.copy(), self._orientation.x[3:, 0].copy()
        if self._initialised:
            F_pos, Q_pos, F_rot, Q_rot = self._predict(dt)
            R_predicted, omega_predicted = self._R_nominal.copy(), self._orientation.x[3:, 0].copy()
            self._age_s += dt

        accepted = initialised_here = False
        if m is not None:
            if not self._initialised or self._age_s > self.config.max_coast_s:
                self._initialise(m)
                accepted = initialised_here = True
            else:
                accepted = self._correct(m)
                if not accepted and not self._is_candidate and self._confirmed_by_candidate(m, dt):
                    self._initialise(m)
                    accepted = initialised_here = True
            if accepted:
                self._age_s = 0.0
                self._candidate = None
        elif self._candidate is not None:
            self._candidate.update(None, dt)

        pose = self._pose(accepted)
        if self._history is not None:
            self._history.records.append(
                _StepRecord(
                    segment=self._segment,
                    initialised_here=initialised_here,
                    x_pos=self._position.x[:, 0].copy(),
                    P_pos=self._position.P.copy(),
                    F_pos=F_pos,
                    Q_pos=Q_pos,
                    R_nominal=self._R_nominal.copy(),
                    omega=self._orientation.x[3:, 0].copy(),
                    P_rot=self._orientation.P.copy(),
                    F_rot=F_rot,
                    Q_rot=Q_rot,
                    R_predicted=R_predicted,
                    omega_predicted=omega_predicted,
                    pose=pose,
                )
            )
        return pose

    # -- internals -------------------------------------------------------------------

    def _translation_noise(self, position: FloatArray, m: PoseMeasurement) -> FloatArray:
        """Measurement covariance of a diver at ``position`` (filter frame).

        The noise is set along the camera's axes and rotated into the filter frame.
        """
        if m.camera_rotation is None or m.camera_position is None:
            depth_m = float(position[2])
        else:
            depth_m = float(m.camera_rotation[:, 2] @ (position - m.camera_position))
        depth = max(depth_m, self.config.min_depth_m)
        per_m = np.asarray(self.config.translation_noise_per_m)
        sigma = np.maximum(self.config.translation_noise_floor_m, per_m * depth)
        if m.camera_rotation is None:
            return np.diag(sigma**2)
        return (m.camera_rotation * sigma**2) @ m.camera_rotation.T

    def _initialise(self, m: PoseMeasurement) -> None:
        cfg = self.config
        self._position.x = np.concatenate([m.translation, np.zeros(3)]).reshape(6, 1)
        P = np.zeros((6, 6))
        P[0:3, 0:3] = self._translation_noise(m.translation, m)
        P[3:6, 3:6] = cfg.initial_velocity_std**2 * np.eye(3)
        self._position.P = P
        self._R_nominal = m.rotation.copy()
        self._orientation.x = np.zeros((6, 1))
        self._orientation.P = np.diag([cfg.rotation_noise_rad**2] * 3 + [cfg.initial_angular_rate_std**2] * 3)
        self._initialised = True
        self._segment += 1

    def _predict(self, dt: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        cfg = self.config
        # Coasting (no measurement accepted at the last step): the rates decay, e^(−dt/τ), and the pose moves by
        # their integral τ·(1 − e^(−dt/τ)) instead of dt (FilterConfig.coast_decay_s).
        decay, reach = 1.0, dt
        if self._age_s > 0.0 and cfg.coast_decay_s > 0.0:
            decay = math.exp(-dt / cfg.coast_decay_s)
            reach = cfg.coast_decay_s * (1.0 - decay)
        F_pos = _cv_transition(reach, decay)
        Q_pos = Q_continuous_white_noise(
            2, dt=dt, spectral_density=cfg.position_accel_psd, block_size=3, order_by_dim=False
        )
        self._position.predict(F=F_pos, Q=Q_pos)

        # Error-state transition: δθ' = Exp(ω dt)ᵀ δθ + dt·δω (right Jacobian of Exp taken as I,
        # a first-order approximation that is exact as ω·dt → 0). Acting on the state mean
        # (δθ = 0, ω) it yields δθ' = ω·dt, which is then folded into the nominal rotation.
        omega = self._orientation.x[3:, 0]
        F_rot = _cv_transition(reach, decay)
        F_rot[0:3, 0:3] = mat_from_rotvec(omega * reach).T
        Q_rot = Q_continuous_white_noise(
            2, dt=dt, spectral_density=cfg.angular_accel_psd, block_size=3, order_by_dim=False
        )
        self._orientation.predict(F=F_rot, Q=Q_rot)
        self._fold_rotation_error()
        return F_pos, Q_pos, F_rot, Q_rot

    def _fold_rotation_error(self) -> None:
        delta = self._orientation.x[0:3, 0]
        self._R_nominal = _orthonormalise(self._R_nominal @ mat_from_rotvec(delta))
        self._orientation.x[0:3, 0] = 0.0

    def _confirmed_by_candidate(self, m: PoseMeasurement, dt: float) -> bool:
        """Whether gated-out ``m`` ends a run of ``reacquire_after_rejections`` rejected measurements that agree.

        The run's first measurement starts a candidate track (a filter of the same
        configuration); each later rejected one must pass the candidate's position gate, or it
        starts the candidate afresh. Outliers that disagree with the track and with each other
        (a pose flipped front to back, then one a metre deeper) therefore never take it over.
        The orientation is not asked to agree: near the diver the solutions' positions can be
        right while their orientations scatter (flipped, 50–130° off), and a track coasting at
        the wrong range must still give way to them (station keeping in `full`, `current`
        seed 3: the estimate held 2.9 m while the diver came from 2 m to 0.5 m).
        """
        candidate, agrees = self._candidate, False
        if candidate is not None:
            segment = candidate._segment  # a candidate that re-initialises on m has not confirmed it
            agrees = candidate.update(m, dt).accepted and candidate._segment == segment
        if agrees:
            self._candidate_run += 1
        else:
            self._candidate = DiverPoseFilter(self.config)
            self._candidate._is_candidate = True
            self._candidate.update(m, dt)
            self._candidate_run = 1
        return self._candidate_run >= self.config.reacquire_after_rejections

    def _correct(self, m: PoseMeasurement) -> bool:
        R_pos = self._translation_noise(self._position.x[0:3, 0], m)
        y_pos = m.translation - self._position.x[0:3, 0]
        S_pos = self._position.P[0:3, 0:3] + R_pos
        R_rot = self.config.rotation_noise_rad**2 * np.eye(3)
        y_rot = rotvec_from_mat(self._R_nominal.T @ m.rotation)
        S_rot = self._orientation.P[0:3, 0:3] + R_rot
        d2_pos = float(y_pos @ np.linalg.solve(S_pos, y_pos))
        d2_rot = float(y_rot @ np.linalg.solve(S_rot, y_rot))
        if d2_pos > self._gate or (d2_rot > self._gate and not self._is_candidate):
            return False
        self._position.update(m.translation.reshape(3, 1), R=R_pos)
        self._orientation.update(y_rot.reshape(3, 1), R=R_rot)  # δθ is 0 before, so the innovation is y_rot
        self._fold_rotation_error()
        return True

    def _pose(self, accepted: bool) -> FilteredPose:
        if not self._initialised:
            nan3, nan33 = np.full(3, np.nan), np.full((3, 3), np.nan)
            return FilteredPose(
                nan33, nan3, nan3.copy(), nan3.copy(), nan33.copy(), nan33.copy(), False, math.inf, False
            )
        x = self._position.x[:, 0]
        return FilteredPose(
            rotation=self._R_nominal.copy(),
            translation=x[0:3].copy(),
            velocity=x[3:6].copy(),
            angular_velocity=self._orientation.x[3:6, 0].copy(),
            position_covariance=self._position.P[0:3, 0:3].copy(),
            rotation_covariance=self._orientation.P[0:3, 0:3].copy(),
            valid=self._age_s <= self.config.max_coast_s,
            age_s=self._age_s,
            accepted=accepted,
        )


# --------------------------------------------------------------------------- offline smoothing


class SmoothingResult(NamedTuple):
    """Forward-filtered and RTS-smoothed estimates, one per input frame."""

    filtered: list[FilteredPose]
    smoothed: list[FilteredPose]


def rts_smooth(
    measurements: Sequence[PoseMeasurement | None],
    dt: float | Sequence[float] | ArrayLike,
    config: FilterConfig | None = None,
) -> SmoothingResult:
    """Filter a recorded sequence forwards, then smooth it backwards (Rauch–Tung–Striebel).

    ``dt`` is one frame interval (s) for the whole sequence or one per frame (the first
    is unused, as in :meth:`DiverPoseFilter.update`). The position part uses filterpy's
    ``rts_smoother``; the orientation part runs the same recursion on the error state,
    with the smoothed correction ``G·[Log(R̂ₖ₊₁|ₖᵀ R̂ˢₖ₊₁), ωˢₖ₊₁ − ωₖ₊₁|ₖ]`` folded into
    the filtered rotation. Each stretch between (re-)initialisations is smoothed on its
    own; frames before the first acquisition stay invalid and NaN. The flags ``valid``,
    ``age_s`` and ``accepted`` are those of the forward pass.
    """
    n = len(measurements)
    if np.ndim(dt) == 0:
        dts = np.full(n, _check_dt(dt))  # type: ignore[arg-type]
    else:
        dts = np.asarray(dt, dtype=np.float64)
        if dts.shape != (n,):
            raise ValueError(f"dt must be a scalar or have one entry per measurement ({n}), got shape {dts.shape}")
        for value in dts:
            _check_dt(value)

    kf = DiverPoseFilter(config)
    kf._history = _History()
    filtered = [kf.update(m, float(d)) for m, d in zip(measurements, dts, strict=True)]
    records = kf._history.records

    smoothed = list(filtered)
    start = 0
    while start < n:
        end = start + 1
        while end < n and records[end].segment == records[start].segment and not records[end].initialised_here:
            end += 1
        if records[start].segment >= 0:
            smoothed[start:end] = _smooth_segment(records[start:end])
        start = end
    return SmoothingResult(filtered=filtered, smoothed=smoothed)


def _smooth_segment(seg: list[_StepRecord]) -> list[FilteredPose]:
    n = len(seg)
    # filterpy convention: Fs[k], Qs[k] take step k to k+1.
    Fs = np.array([seg[k + 1].F_pos for k in range(n - 1)] + [np.eye(6)])
    Qs = np.array([seg[k + 1].Q_pos for k in range(n - 1)] + [np.zeros((6, 6))])
    xs, Ps, _, _ = _filterpy_rts_smoother(np.array([r.x_pos for r in seg]), np.array([r.P_pos for r in seg]), Fs, Qs)

    R_s = [r.R_nominal for r in seg]
    w_s = [r.omega for r in seg]
    P_s = [r.P_rot for r in seg]
    for k in range(n - 2, -1, -1):
        nxt = seg[k + 1]
        P_pred = nxt.F_rot @ seg[k].P_rot @ nxt.F_rot.T + nxt.Q_rot
        G = seg[k].P_rot @ nxt.F_rot.T @ np.linalg.inv(P_pred)
        d = np.concatenate([rotvec_from_mat(nxt.R_predicted.T @ R_s[k + 1]), w_s[k + 1] - nxt.omega_predicted])
        delta = G @ d
        R_s[k] = _orthonormalise(seg[k].R_nominal @ mat_from_rotvec(delta[0:3]))
        w_s[k] = seg[k].omega + delta[3:6]
        P_s[k] = seg[k].P_rot + G @ (P_s[k + 1] - P_pred) @ G.T

    return [
        r.pose._replace(
            rotation=R_s[k],
            translation=xs[k, 0:3].copy(),
            velocity=xs[k, 3:6].copy(),
            angular_velocity=np.asarray(w_s[k]).copy(),
            position_covariance=Ps[k, 0:3, 0:3].copy(),
            rotation_covariance=P_s[k][0:3, 0:3].copy(),
        )
        for k, r in enumerate(seg)
    ]
