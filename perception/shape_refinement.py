"""Model-based refinement of the lifted 3D pose: the diver's bone lengths and the detected 2D (beyond the paper).

The paper's stack (Wang et al. 2026) hands the lifter's root-relative 3D joints, scaled by
one factor from the limb lengths (eqs 4–5), to PnP. The error budget
(``python -m diverfollow.error_budget``) shows where that loses most: the lifted shape.
At close range the lifter flattens the diver (its bones lie too much in the image plane),
the flattened limbs measure short, the scale correction then enlarges the whole skeleton,
and PnP puts it too far away. The diver's bone lengths are known (measured on land, as the
paper's limb lengths are), and the detector sees where the joints are, so the shape can be
fitted to both.

:func:`refine_shape` fits the diver's 16 joints X (OpenCV camera frame, metres) by
non-linear least squares (SciPy's ``least_squares`` with MINPACK's Levenberg–Marquardt and
an analytic Jacobian) to three kinds of residual, each divided by its standard deviation:

1. **2D**: the projection of each joint the detector found minus the detection (px /
   ``pixel_sigma_px``);
2. **bone lengths**: each of the 15 bones' length minus the diver's (m / ``bone_sigma_m``);
3. **the lifter's shape**: each bone's unit direction minus the lifter's (/
   ``direction_sigma``): the lifter decides which way a bone points out of the image
   plane, which the 2D alone cannot (a bone seen foreshortened could point towards or
   away from the camera).

The 2D residual of a joint (its x and y together) and the direction residual of a bone
(its three components together) each enter through a Cauchy loss on their norm in σ units,
ρ(s) = c²·log(1 + s/c²) of s = ‖r‖² with c = ``robust_scale``: a joint or a bone that
disagrees by a few σ pulls little more than one that disagrees by c. The lifter gets a
bone's direction badly wrong now and then (a swimmer's shins 50° off, measured with the
true 2D), and a detector misplaces a joint now and then; with squared residuals the fit
then moved the whole skeleton to share the disagreement out — with the exact 2D, 0.7 m
nearer at 5.3 m, where the paper's PnP, whose RANSAC drops such joints, placed it within
2 cm. The loss is applied in residual form (each group's residual scaled by √(ρ(s)/s), its
Jacobian by the chain rule), so MINPACK's Levenberg–Marquardt minimises Σρ directly.

The fit starts from the lifted shape where the paper's PnP put it, so it refines that
solution rather than searching; with the known lengths, the 2D fixes how far each bone
reaches out of the image plane and hence the depth. The result is checked (finite, in
front of the camera, the bones within ``max_bone_error_m`` of the diver's) and flagged
instead of returned wrong.

Measured choices (error-budget frames of ``synthetic``, 2 episodes each of close, medium
and long, per-frame PnP translation error): the fit is per frame. A causal window — the
previous frame's refined posture as a prior on this one's, σ 0.05–0.3 m per joint — was no
better (medium 37.0–40.7 cm against 37.4 cm without, close and long within 1 cm) and
sometimes unstable along the depth; the Kalman filter carries the time. A soft-L1 robust
loss (trust-region reflective) gave the same errors at five times the cost (11 ms
against 2.2 ms a frame): the pose solver's RANSAC and the filter's gate already keep
swaps and outliers out.

Pixels are OpenCV's (:mod:`diverfollow.camera`); joints and bones those of
:mod:`diverfollow.skeleton` (:func:`~diverfollow.skeleton.bone_lengths` order). Pure
numpy/scipy: no torch, no envs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from diverfollow.camera import PinholeCamera
from diverfollow.geometry import FloatArray
from diverfollow.skeleton import NUM_BONES, NUM_JOINTS, PARENTS, bone_lengths

__all__ = ["RefinedShape", "RefinementConfig", "refine_shape"]

_CHILD = np.arange(1, NUM_JOINTS)
_PARENT = np.array(PARENTS[1:])
#: (15, 3) the x, y, z columns of each bone's child and parent joint in the fit's Jacobian.
_CHILD_COLUMNS = 3 * _CHILD[:, None] + np.arange(3)
_PARENT_COLUMNS = 3 * _PARENT[:, None] + np.arange(3)


@dataclass(frozen=True)
class RefinementConfig:
    """Standard deviations of the residuals and the solver's limits (module docstring).

    Measured on the error-budget frames of ``synthetic`` (close, medium, long): the
    translation error falls over a wide plateau of pixel_sigma_px 3–6 px with
    direction_sigma 0.1–0.2; a weaker shape prior (0.3 and above) lets detector noise
    bend the limbs and is worse than no refinement at long range. ``robust_scale`` (σ units,
    the Cauchy loss's c): on the held-out error-budget frames (seeds 100–102) the overall
    translation error is the same for 0.5, 1, 2 and a quadratic loss (34.5, 34.1, 33.9,
    34.1 cm); with the exact 2D and a lifted shape whose shins are 50° off, 1 moves the
    diver half as far as the quadratic loss (``tests/test_shape_refinement.py``).
    """

    pixel_sigma_px: float = 6.0
    bone_sigma_m: float = 0.01
    direction_sigma: float = 0.15
    robust_scale: float = 1.0
    max_evaluations: int = 30
    max_bone_error_m: float = 0.05

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name == "max_evaluations":
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ValueError(f"RefinementConfig.max_evaluations must be an integer >= 1, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                      and value > 0):  # fmt: skip
                raise ValueError(f"RefinementConfig.{field.name} must be a positive number, got {value!r}")


class RefinedShape(NamedTuple):
    """The refined joints and how well they fit.

    joints_camera: (16, 3) joints in the camera frame (m).
    reprojection_rms_px: RMS distance (px) between the found joints' projections and detections.
    bone_error_max_m: the largest |bone length − the diver's| (m).
    valid: finite, every joint in front of the camera, bones within ``max_bone_error_m``.
    reason: why not valid ("" when valid).
    """

    joints_camera: FloatArray
    reprojection_rms_px: float
    bone_error_max_m: float
    valid: bool
    reason: str


def _cauchy_gain(s: FloatArray, c2: float) -> tuple[FloatArray, FloatArray]:
    """g(s) = √(ρ(s)/s) and g'(s) for the Cauchy loss ρ(s) = c²·log(1 + s/c²), s = ‖r‖² ≥ 0.

    A residual group r scaled by g(‖r‖²) has the squared norm ρ(‖r‖²). Below s = 1e-6·c²
    the series ρ/s = 1 − s/(2c²) + s²/(3c⁴) is used, where the closed form loses digits.
    """
    t = s / c2
    small = t < 1e-6
    safe = np.where(small, 1.0, t)
    h = np.where(small, 1.0 - t / 2.0 + t * t / 3.0, np.log1p(safe) / safe)  # ρ(s)/s
    dh = np.where(small, (-0.5 + 2.0 * t / 3.0) / c2, (safe / (1.0 + safe) - np.log1p(safe)) / (safe * safe * c2))
    gain = np.sqrt(h)
    return gain, dh / (2.0 * gain)


def _check(name: str, value: ArrayLike, shape: tuple[int, ...], allow_nan: bool = False) -> FloatArray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    if not (allow_nan or np.all(np.isfinite(array))):
        raise ValueError(f"{name} must be finite")
    return array


def refine_shape(
    initial_camera: ArrayLike,
    keypoints_px: ArrayLike,
    diver_bone_lengths_m: ArrayLike,
    lifted_root_relative: ArrayLike,
    camera: PinholeCamera,
    config: RefinementConfig | None = None,
    confidence: ArrayLike | None = None,
) -> RefinedShape:
    """Fit the diver's joints to the detections, its bone lengths and the lifter's shape (module docstring).

    Args:
        initial_camera: (16, 3) start (m, camera frame): the scaled lifted joints where PnP put them.
        keypoints_px: (16, 2) detected joints (px), NaN rows for joints not found.
        diver_bone_lengths_m: (15,) the diver's bone lengths (m, :func:`~diverfollow.skeleton.bone_lengths` order).
        lifted_root_relative: (16, 3) the lifter's root-relative joints (camera axes; only
            the bones' directions are used).
        camera: the pinhole camera of the detections.
        config: residual weights and limits (default :class:`RefinementConfig`).
        confidence: (16,) the detector's per-joint confidence in [0, 1]: joint j's 2D
            residual is weighted by √c_j (its σ divided by it), so a doubtful joint pulls
            less and a zero-confidence one not at all; None: every found joint alike.

    Raises:
        ValueError: an argument of the wrong shape, a non-finite start, shape or bone
            length, a bone length that is not positive, a confidence outside [0, 1], or
            fewer than 3 detected joints.
    """
    config = config or RefinementConfig()
    start = _check("initial_camera", initial_camera, (NUM_JOINTS, 3))
    detected = _check("keypoints_px", keypoints_px, (NUM_JOINTS, 2), allow_nan=True)
    lengths = _check("diver_bone_lengths_m", diver_bone_lengths_m, (NUM_BONES,))
    if np.any(lengths <= 0):
        raise ValueError(f"diver_bone_lengths_m must be positive, got {lengths.tolist()}")
    lifted = _check("lifted_root_relative", lifted_root_relative, (NUM_JOINTS, 3))
    found = np.all(np.isfinite(detected), axis=1)
    if int(found.sum()) < 3:
        raise ValueError(f"keypoints_px must have at least 3 detected joints, got {int(found.sum())}")
    lifted_bones = lifted[_CHILD] - lifted[_PARENT]
    lifted_norm = np.linalg.norm(lifted_bones, axis=1)
    has_direction = lifted_norm > 1e-9
    direction_prior = np.where(has_direction[:, None], lifted_bones / np.maximum(lifted_norm, 1e-9)[:, None], 0.0)
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    weight = np.ones(NUM_JOINTS)
    if confidence is not None:
        weight = _check("confidence", confidence, (NUM_JOINTS,))
        if np.any((weight < 0.0) | (weight > 1.0)):
            raise ValueError(f"confidence must lie in [0, 1], got {weight.tolist()}")
    seen = np.flatnonzero(found)
    u = detected[seen]
    root_weight = np.repeat(np.sqrt(weight[seen]), 2)  # per residual row (x, y of each seen joint)
    s_px, s_bone, s_dir = config.pixel_sigma_px, config.bone_sigma_m, config.direction_sigma
    n_px = 2 * len(seen)
    n_res = n_px + 4 * NUM_BONES
    c2 = config.robust_scale**2
    # The robust loss's groups: each seen joint's (x, y) and each bone's direction (3 components).
    groups = ((slice(0, n_px), 2), (slice(n_px + NUM_BONES, n_res), 3))
    bone_rows = (n_px + np.arange(NUM_BONES))[:, None]  # (15, 1) with the (15, 3) columns
    direction_rows = (n_px + NUM_BONES + 3 * np.arange(NUM_BONES))[:, None, None] + np.arange(3)[None, :, None]

    def geometry(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        X = x.reshape(NUM_JOINTS, 3)
        bones = X[_CHILD] - X[_PARENT]
        return X, bones, np.maximum(np.linalg.norm(bones, axis=1), 1e-9)

    def raw_residuals(x: FloatArray) -> FloatArray:
        X, bones, norm = geometry(x)
        P = X[seen]
        z = np.maximum(P[:, 2], 1e-6)
        pixel = np.stack([fx * P[:, 0] / z + cx, fy * P[:, 1] / z + cy], axis=1) - u
        return np.concatenate([root_weight * pixel.ravel() / s_px, (norm - lengths) / s_bone,
                               ((bones / norm[:, None] - direction_prior) * has_direction[:, None]).ravel() / s_dir])

    last: list[FloatArray] = []  # [x, raw residuals at x]: MINPACK asks for the Jacobian where it just evaluated

    def residuals(x: FloatArray) -> FloatArray:
        r = raw_residuals(x)
        last[:] = [x.copy(), r.copy()]
        for rows, width in groups:
            block = r[rows].reshape(-1, width)
            r[rows] = (block * _cauchy_gain(np.sum(block * block, axis=1), c2)[0][:, None]).ravel()
        return r

    def jacobian(x: FloatArray) -> FloatArray:
        r = last[1] if last and np.array_equal(last[0], x) else raw_residuals(x)
        J = raw_jacobian(x)
        for rows, width in groups:
            block = r[rows].reshape(-1, width)
            gain, slope = _cauchy_gain(np.sum(block * block, axis=1), c2)
            Jb = J[rows].reshape(len(block), width, -1)
            # d(g(s)·r)/dx = g·dr/dx + 2·g'(s)·r·(rᵀ·dr/dx), s = ‖r‖²
            Jb = gain[:, None, None] * Jb + 2.0 * slope[:, None, None] * block[:, :, None] * np.einsum(
                "gw,gwk->gk", block, Jb)[:, None, :]
            J[rows] = Jb.reshape(len(block) * width, -1)
        return J

    def raw_jacobian(x: FloatArray) -> FloatArray:
        X, bones, norm = geometry(x)
        J = np.zeros((n_res, 3 * NUM_JOINTS))
        P = X[seen]
        z = np.maximum(P[:, 2], 1e-6)
        rows = 2 * np.arange(len(seen))
        cols = 3 * seen
        J[rows, cols] = fx / (z * s_px)
        J[rows, cols + 2] = -fx * P[:, 0] / (z * z * s_px)
        J[rows + 1, cols + 1] = fy / (z * s_px)
        J[rows + 1, cols + 2] = -fy * P[:, 1] / (z * z * s_px)
        J[:n_px] *= root_weight[:, None]
        d = bones / norm[:, None]
        J[bone_rows, _CHILD_COLUMNS] = d / s_bone
        J[bone_rows, _PARENT_COLUMNS] = -d / s_bone
        # d(b/|b|)/db = (I - d dᵀ) / |b|, for the child's coordinates and minus it for the parent's.
        block = (np.eye(3)[None] - d[:, :, None] * d[:, None, :]) / (norm * s_dir)[:, None, None]
        block *= has_direction[:, None, None]
        J[direction_rows, _CHILD_COLUMNS[:, None, :]] = block
        J[direction_rows, _PARENT_COLUMNS[:, None, :]] = -block
        return J

    fit = least_squares(
        residuals, start.ravel(), jac=jacobian, method="lm", x_scale=0.05, max_nfev=config.max_evaluations,
    )  # fmt: skip
    X = fit.x.reshape(NUM_JOINTS, 3)
    projected = np.stack([fx * X[seen, 0] / X[seen, 2] + cx, fy * X[seen, 1] / X[seen, 2] + cy], axis=1)
    rms = float(np.sqrt(np.mean(np.sum((projected - u) ** 2, axis=1))))
    bone_error = float(np.max(np.abs(bone_lengths(X) - lengths)))
    reason = ""
    if not np.all(np.isfinite(X)) or not math.isfinite(rms):
        reason = "not finite"
    elif np.any(X[:, 2] <= 0.05):
        reason = "a joint behind the camera"
    elif bone_error > config.max_bone_error_m:
        reason = f"bones {bone_error:.3f} m off the diver's (limit {config.max_bone_error_m:g} m)"
    return RefinedShape(X, rms, bone_error, not reason, reason)
