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
non-linear least squares (Levenberg–Marquardt, :func:`_levenberg_marquardt`, on an analytic
Jacobian; the residuals, the Jacobian and the solver are numba-compiled, see "The solver"
below) to three kinds of residual, each divided by its standard deviation:

1. **2D**: the projection of each joint the detector found minus the detection, over the
   detector's noise level σ_px = max(``pixel_sigma_floor_px``, ``pixel_sigma_limbs`` · L), L the
   diver's apparent limb length (px: the mean image length of the 8 limbs of the start's
   projection). A heatmap detector's error is a share of the person's size in the image
   (the shipped detector's fitted jitter: 0.059 · L, no floor), so a joint found 2 px off
   says as much at 11 m, where L is 12 px, as 7.5 px off at 3 m (L 45 px);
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
Jacobian by the chain rule), so a least-squares solver minimises Σρ directly.

The fit starts from the lifted shape where the paper's PnP put it, so it refines that
solution rather than searching; with the known lengths, the 2D fixes how far each bone
reaches out of the image plane and hence the depth. The result is checked (finite, in
front of the camera, the bones within ``max_bone_error_m`` of the diver's) and flagged
instead of returned wrong. The pipeline takes the fitted joints' own torso frame as the
diver's pose (:class:`~diverfollow.perception.pipeline.PerceptionPipeline`).

Measured choices (error-budget frames of ``synthetic``, 2 episodes each of close, medium
and long, per-frame PnP translation error): the fit is per frame. A causal window — the
previous frame's refined posture as a prior on this one's, σ 0.05–0.3 m per joint — was no
better (medium 37.0–40.7 cm against 37.4 cm without, close and long within 1 cm) and
sometimes unstable along the depth; the Kalman filter carries the time. A soft-L1 robust
loss (trust-region reflective) gave the same errors at five times the cost (11 ms
against 2.2 ms a frame): the pose solver's RANSAC and the filter's gate already keep
swaps and outliers out.

**The solver.** Levenberg–Marquardt with Nielsen's damping update (Madsen, Nielsen and
Tingleff, *Methods for non-linear least squares problems*, 2004, algorithm 3.16): the step
solves (JᵀJ + μI) h = −Jᵀr, a 48 × 48 system, and μ follows the gain ratio of each step. It
replaced MINPACK's ``lmder`` (SciPy's ``leastsq``), whose QR factorisation of the 92 × 48
Jacobian at every iteration, with the Python callbacks between, was half of a `synthetic`
frame's perception time (2.6 of 6.4 ms, profiled). On 2,222 fits recorded from `synthetic`
episodes (close, medium, long; seed 300; ``docs/benchmarks.md``, 2026-12-24, seventh session),
both capped at 30 residual evaluations: a median 1.2 ms a fit against 3.4 ms, and the fitted
Spine joint against the true one (mean over the fits, close / medium / long) 24.3 / 30.6 /
78.7 cm against MINPACK's 24.4 / 32.3 / 82.5 cm (MINPACK run to convergence: 21.5 / 32.9 / 75.9).
The two stop in different local minima of the robust loss now and then (in 12 % of the fits
the Spine ends over 5 cm apart even when both have converged), without a side that is better.

Pixels are OpenCV's (:mod:`diverfollow.camera`); joints and bones those of
:mod:`diverfollow.skeleton` (:func:`~diverfollow.skeleton.bone_lengths` order). numpy,
numba: no torch, no envs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from numba import njit
from numpy.typing import ArrayLike

from diverfollow.camera import PinholeCamera, project_to_pixels
from diverfollow.geometry import FloatArray
from diverfollow.skeleton import NUM_BONES, NUM_JOINTS, PARENTS, bone_lengths, limb_lengths

__all__ = ["RefinedShape", "RefinementConfig", "refine_shape"]

_CHILD = np.arange(1, NUM_JOINTS)
_PARENT = np.array(PARENTS[1:])
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class RefinementConfig:
    """Standard deviations of the residuals and the solver's limits (module docstring).

    ``pixel_sigma_limbs`` (a share of the apparent limb length, so the 2D weighs alike at
    every range) replaced a fixed 6 px, which at 11 m is half a limb and left the shape to
    the lifter there. On the held-out error-budget frames of ``synthetic`` (seeds 100–102,
    3 episodes each, filtered translation error on the frames every variant measured; the
    figures in docs/benchmarks.md), long / medium / close: 6 px 76.2 / 27.8 / 18.1 cm,
    0.06 · L 49.1 / 21.4 / 16.0, 0.10 · L 53.0 / 24.6 / 17.2, 0.15 · L 58.8 / 27.6 / 17.2. A
    second grid (other frames): 0.02 · L 46.0 / 18.0 / 14.9, 0.03 · L 45.6 / 18.6 / 14.4,
    0.045 · L 43.7 / 19.7 / 14.5, 0.06 · L 43.0 / 20.8 / 15.1 — a plateau (smaller shares
    suit medium range, larger long range), 0.045 its middle. At 0.045 · L, direction_sigma
    0.15 beat 0.08 and 0.3 (54.8 / 24.4 / 15.5 and 49.9 / 24.3 / 18.6): a weaker shape prior
    lets detector noise bend the limbs. ``robust_scale`` (σ units, the Cauchy loss's c;
    measured with the fixed 6 px): on the held-out error-budget frames (seeds 100–102) the overall
    translation error is the same for 0.5, 1, 2 and a quadratic loss (34.5, 34.1, 33.9,
    34.1 cm); with the exact 2D and a lifted shape whose shins are 50° off, 1 moves the
    diver half as far as the quadratic loss (``tests/test_shape_refinement.py``).
    ``pixel_sigma_floor_px`` only guards a diver a few pixels tall (at 14 m L is 9 px, 0.045 · L 0.4 px).
    Re-checked closed loop under the detector's replayed errors (scripted follow on ``medium``, held-out seeds
    200–205; docs/benchmarks.md, 2026-12-24, seventh session): direction_sigma 0.05 / 0.08 / 0.3 and
    pixel_sigma_limbs 0.065 / 0.1 followed at 0.522 / 0.506 / 0.550 and 0.412 / 0.462 m against the defaults'
    0.423 m, none with a lower range-estimate error.
    """

    pixel_sigma_limbs: float = 0.045
    pixel_sigma_floor_px: float = 0.25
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
    pixel_sigma_px: the σ the 2D residuals were divided by (px; :class:`RefinementConfig`).
    valid: finite, every joint in front of the camera, bones within ``max_bone_error_m``.
    reason: why not valid ("" when valid).
    """

    joints_camera: FloatArray
    reprojection_rms_px: float
    bone_error_max_m: float
    valid: bool
    reason: str
    pixel_sigma_px: float


@njit(cache=True)
def _cauchy_gain(s: float, c2: float) -> tuple[float, float]:
    """g(s) = √(ρ(s)/s) and g'(s) for the Cauchy loss ρ(s) = c²·log(1 + s/c²), s = ‖r‖² ≥ 0.

    A residual group r scaled by g(‖r‖²) has the squared norm ρ(‖r‖²). Below s = 1e-6·c²
    the series ρ/s = 1 − s/(2c²) + s²/(3c⁴) is used, where the closed form loses digits.
    """
    t = s / c2
    if t < 1e-6:
        h = 1.0 - t / 2.0 + t * t / 3.0  # ρ(s)/s
        dh = (-0.5 + 2.0 * t / 3.0) / c2
    else:
        h = math.log1p(t) / t
        dh = (t / (1.0 + t) - math.log1p(t)) / (t * t * c2)
    gain = math.sqrt(h)
    return gain, dh / (2.0 * gain)


@njit(cache=True)
def _raw_residuals(x: FloatArray, seen: IntArray, u: FloatArray, root_weight: FloatArray, lengths: FloatArray,
                   prior: FloatArray, camera: FloatArray, sigmas: FloatArray) -> FloatArray:  # fmt: skip
    """The residuals before the robust loss, each in σ units: 2D of the seen joints, bone lengths, directions.

    Rows: (x, y) of each seen joint (px, weighted by √confidence), then the 15 bone lengths,
    then the 15 bones' (x, y, z) direction residuals (zero where the lifter gave no direction:
    ``prior`` row of zeros). ``camera`` = (fx, fy, cx, cy), ``sigmas`` = (pixel, bone, direction).
    """
    fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
    n_px = 2 * seen.shape[0]
    r = np.empty(n_px + 4 * NUM_BONES)
    for k in range(seen.shape[0]):
        j = 3 * seen[k]
        z = max(x[j + 2], 1e-6)
        r[2 * k] = root_weight[k] * (fx * x[j] / z + cx - u[k, 0]) / sigmas[0]
        r[2 * k + 1] = root_weight[k] * (fy * x[j + 1] / z + cy - u[k, 1]) / sigmas[0]
    for b in range(NUM_BONES):
        c, p = 3 * _CHILD[b], 3 * _PARENT[b]
        bx, by, bz = x[c] - x[p], x[c + 1] - x[p + 1], x[c + 2] - x[p + 2]
        norm = max(math.sqrt(bx * bx + by * by + bz * bz), 1e-9)
        r[n_px + b] = (norm - lengths[b]) / sigmas[1]
        has = prior[b, 0] != 0.0 or prior[b, 1] != 0.0 or prior[b, 2] != 0.0
        row = n_px + NUM_BONES + 3 * b
        for a, component in enumerate((bx, by, bz)):
            r[row + a] = (component / norm - prior[b, a]) / sigmas[2] if has else 0.0
    return r


@njit(cache=True)
def _group_gains(r: FloatArray, n_px: int, c2: float) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
    """The robust groups of raw residuals ``r`` — each seen joint's (x, y), then each bone's direction — as
    (first row, width, Cauchy gain g(‖r_g‖²), its slope g'), one entry per group."""
    n = n_px // 2 + NUM_BONES
    starts, widths = np.empty(n, np.int64), np.empty(n, np.int64)
    gains, slopes = np.empty(n), np.empty(n)
    for g in range(n):
        start, width = (2 * g, 2) if g < n_px // 2 else (n_px + NUM_BONES + 3 * (g - n_px // 2), 3)
        s = 0.0
        for i in range(start, start + width):
            s += r[i] * r[i]
        starts[g], widths[g] = start, width
        gains[g], slopes[g] = _cauchy_gain(s, c2)
    return starts, widths, gains, slopes


@njit(cache=True)
def _robust_residuals(x: FloatArray, seen: IntArray, u: FloatArray, root_weight: FloatArray, lengths: FloatArray,
                      prior: FloatArray, camera: FloatArray, sigmas: FloatArray, c2: float) -> FloatArray:  # fmt: skip
    """:func:`_raw_residuals` with each joint's (x, y) and each bone's direction scaled by the Cauchy gain."""
    r = _raw_residuals(x, seen, u, root_weight, lengths, prior, camera, sigmas)
    starts, widths, gains, _ = _group_gains(r, 2 * seen.shape[0], c2)
    for g in range(starts.shape[0]):
        for i in range(starts[g], starts[g] + widths[g]):
            r[i] *= gains[g]
    return r


@njit(cache=True)
def _robust_jacobian(x: FloatArray, seen: IntArray, u: FloatArray, root_weight: FloatArray, lengths: FloatArray,
                     prior: FloatArray, camera: FloatArray, sigmas: FloatArray, c2: float) -> FloatArray:  # fmt: skip
    """The Jacobian of :func:`_robust_residuals` (rows × 48), analytic."""
    fx, fy = camera[0], camera[1]
    n_px = 2 * seen.shape[0]
    J = np.zeros((n_px + 4 * NUM_BONES, 3 * NUM_JOINTS))
    for k in range(seen.shape[0]):
        j = 3 * seen[k]
        z = max(x[j + 2], 1e-6)
        w = root_weight[k] / sigmas[0]
        J[2 * k, j] = w * fx / z
        J[2 * k, j + 2] = -w * fx * x[j] / (z * z)
        J[2 * k + 1, j + 1] = w * fy / z
        J[2 * k + 1, j + 2] = -w * fy * x[j + 1] / (z * z)
    for b in range(NUM_BONES):
        c, p = 3 * _CHILD[b], 3 * _PARENT[b]
        d = np.array([x[c] - x[p], x[c + 1] - x[p + 1], x[c + 2] - x[p + 2]])
        norm = max(math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-9)
        d /= norm
        for a in range(3):
            J[n_px + b, c + a] = d[a] / sigmas[1]
            J[n_px + b, p + a] = -d[a] / sigmas[1]
        if prior[b, 0] != 0.0 or prior[b, 1] != 0.0 or prior[b, 2] != 0.0:
            # d(b/|b|)/db = (I - d dᵀ) / |b|, for the child's coordinates and minus it for the parent's.
            row = n_px + NUM_BONES + 3 * b
            for a in range(3):
                for e in range(3):
                    value = ((1.0 if a == e else 0.0) - d[a] * d[e]) / (norm * sigmas[2])
                    J[row + a, c + e] = value
                    J[row + a, p + e] = -value
    r = _raw_residuals(x, seen, u, root_weight, lengths, prior, camera, sigmas)
    starts, widths, gains, slopes = _group_gains(r, n_px, c2)
    for g in range(starts.shape[0]):
        start, stop = starts[g], starts[g] + widths[g]
        # d(g(s)·r)/dx = g·dr/dx + 2·g'(s)·r·(rᵀ·dr/dx), s = ‖r‖²
        rJ = r[start:stop] @ J[start:stop]
        for i in range(start, stop):
            J[i] = gains[g] * J[i] + 2.0 * slopes[g] * r[i] * rJ
    return J


@njit(cache=True)
def _levenberg_marquardt(x0: FloatArray, seen: IntArray, u: FloatArray, root_weight: FloatArray,
                         lengths: FloatArray, prior: FloatArray, camera: FloatArray, sigmas: FloatArray, c2: float,
                         max_evaluations: int) -> FloatArray:  # fmt: skip
    """Minimise ½‖:func:`_robust_residuals`‖² from ``x0`` (module docstring, "The solver").

    Stops after ``max_evaluations`` residual evaluations, or once the gradient's largest
    component is below 1e-10, the step below 1e-8 of ‖x‖, or an accepted step lowers the
    cost by less than 1e-8 of it. A non-finite cost or gradient stops it where it is.
    """
    x = x0.copy()
    r = _robust_residuals(x, seen, u, root_weight, lengths, prior, camera, sigmas, c2)
    J = _robust_jacobian(x, seen, u, root_weight, lengths, prior, camera, sigmas, c2)
    A, g = J.T @ J, J.T @ r
    cost = float(0.5 * (r @ r))
    n = x.shape[0]
    mu = 1e-3 * max(np.max(np.diag(A)), 1e-12)
    nu = 2.0
    evaluations = 1
    while evaluations < max_evaluations:
        if not (np.isfinite(cost) and np.all(np.isfinite(g))) or np.max(np.abs(g)) <= 1e-10:
            break
        M = A.copy()
        for i in range(n):
            M[i, i] += mu
        h = np.linalg.solve(M, -g)
        if math.sqrt(h @ h) <= 1e-8 * (math.sqrt(x @ x) + 1e-8):
            break
        x_new = x + h
        r_new = _robust_residuals(x_new, seen, u, root_weight, lengths, prior, camera, sigmas, c2)
        evaluations += 1
        cost_new = float(0.5 * (r_new @ r_new))
        predicted = float(0.5 * (h @ (mu * h - g)))  # the reduction the damped linear model promises (> 0)
        gain = (cost - cost_new) / predicted if predicted > 0.0 and np.isfinite(cost_new) else -1.0
        if gain > 0.0:
            small = cost - cost_new <= 1e-8 * cost
            x, r, cost = x_new, r_new, cost_new
            J = _robust_jacobian(x, seen, u, root_weight, lengths, prior, camera, sigmas, c2)
            A, g = J.T @ J, J.T @ r
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
            nu = 2.0
            if small:
                break
        else:
            mu *= nu
            nu *= 2.0
    return x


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
    # A bone the lifter gave no direction has a zero prior row, which the kernels read as "no direction residual".
    direction_prior = np.where(has_direction[:, None], lifted_bones / np.maximum(lifted_norm, 1e-9)[:, None], 0.0)
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    # L: the mean image length of the start's 8 limbs (a joint behind the camera projects to NaN: the floor).
    limb_px = float(np.mean(limb_lengths(project_to_pixels(start, camera))))
    pixel_sigma = max(config.pixel_sigma_floor_px, config.pixel_sigma_limbs * limb_px) if math.isfinite(limb_px) \
        else config.pixel_sigma_floor_px
    weight = np.ones(NUM_JOINTS)
    if confidence is not None:
        weight = _check("confidence", confidence, (NUM_JOINTS,))
        if np.any((weight < 0.0) | (weight > 1.0)):
            raise ValueError(f"confidence must lie in [0, 1], got {weight.tolist()}")
    seen = np.flatnonzero(found).astype(np.int64)
    u = np.ascontiguousarray(detected[seen])
    arguments = (seen, u, np.sqrt(weight[seen]), np.ascontiguousarray(lengths), np.ascontiguousarray(direction_prior),
                 np.array([fx, fy, cx, cy]), np.array([pixel_sigma, config.bone_sigma_m,
                                                       config.direction_sigma]), config.robust_scale**2)  # fmt: skip
    x = _levenberg_marquardt(start.ravel(), *arguments, config.max_evaluations)
    X = x.reshape(NUM_JOINTS, 3)
    rms = float(np.sqrt(np.mean(np.sum((project_to_pixels(X[seen], camera) - u) ** 2, axis=1))))
    bone_error = float(np.max(np.abs(bone_lengths(X) - lengths)))
    reason = ""
    if not np.all(np.isfinite(X)):
        reason = "not finite"
    elif np.any(X[:, 2] <= 0.05):  # before the RMS: a joint at or behind the camera plane projects to NaN
        reason = "a joint behind the camera"
    elif not math.isfinite(rms):
        reason = "not finite"
    elif bone_error > config.max_bone_error_m:
        reason = f"bones {bone_error:.3f} m off the diver's (limit {config.max_bone_error_m:g} m)"
    return RefinedShape(X, rms, bone_error, not reason, reason, pixel_sigma)
