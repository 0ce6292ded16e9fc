"""From lifted 3D joints and refined 2D joints to the diver's 6-DoF pose (paper steps 3–5).

Wang et al. 2026 (VideoPose5CH) recover the diver's pose in three steps, each a function
here:

1. :func:`scale_correction` (eqs 4–5). The lifter's root-relative 3D pose has the right
   shape but an uncertain size; the diver's limb lengths, measured on land, fix it:
   s = mean over the 8 :data:`~diverfollow.skeleton.LIMBS` of (true / estimated length).
2. :func:`to_body_frame` (eqs 6–13). The scaled joints are re-expressed in the torso frame
   of :func:`diverfollow.skeleton.body_frame` (origin at Spine): P_body = Rᵀ (P − origin).
3. :class:`PoseSolver` (step 5). RANSAC PnP on the (refined 2D pixel, body-frame 3D)
   correspondences gives R_cam_body and t = the Spine in the OpenCV camera frame (x right,
   y down, z forward, metres), followed by a Levenberg–Marquardt refinement and checks that
   turn every doubtful answer into ``valid=False`` with a reason instead of a wild pose.

:func:`solve_diver_pose` chains the three.

Choice of OpenCV solvers
------------------------
OpenCV 5 renumbered the ``SOLVEPNP_*`` constants, so they are only ever used by name.

* ``cv2.solvePnPRansac(..., flags=cv2.SOLVEPNP_SQPNP)``. Inside RANSAC OpenCV fits each
  minimal sample with EPnP (its default kernel for every flag but P3P/AP3P);
  the flag picks the solver of the final fit on the consensus set. SQPnP (Terzakis &
  Lourakis, ECCV 2020) is globally optimal, needs no initial guess, works for any n ≥ 3
  and handles the near-planar configurations a diver's skeleton takes when it is prone
  and far away, where EPnP's control-point linearisation loses accuracy and the iterative
  solver can fall into the mirror-image local minimum.
* ``cv2.solvePnPRefineLM`` on the inliers. SQPnP minimises an algebraic (object-space)
  error; LM then minimises the reprojection error in pixels, the maximum-likelihood cost
  under Gaussian pixel noise. When a valid ``previous`` pose is given, it is refined with
  LM on the same inliers too and the candidate with the lower reprojection RMS wins: that
  keeps a tracked diver on the right branch of the near-planar two-fold ambiguity.
* RANSAC is deterministic (OpenCV seeds its RNG with a constant on every call), so the
  same inputs always give the same pose.

Thresholds (pixels refer to the image of ``intrinsics``; the defaults suit 640×480)
---------------------------------------------------------------------------------
``reprojection_threshold_px``
    A correspondence is an inlier when its reprojection error (Euclidean, pixels) is below
    this. 8 px is about 3σ of a HRNet-class detector's error at 640×480 (σ ≈ 2–3 px per
    axis after up-scaling its 256×256 heat maps), so a correct joint is rarely rejected
    while a joint swapped left/right or caught on the tank (tens of pixels) is.
``min_inliers``
    Fewer inliers than this and the pose is not trusted. 6 points give 12 equations for
    6 unknowns plus redundancy to expose a bad fit; the RANSAC kernel needs 5.
``max_rms_px``
    Root-mean-square reprojection error (pixels) over the inliers above which the fit is
    rejected: a right pose on σ ≈ 2.5 px detections has RMS ≈ 3.3 px; 5 px flags a pose
    that explains the inliers only loosely (a wrong skeleton scale, a wrong branch).
``depth_range_m``
    Allowed z (metres, along the optical axis) of the body origin. The paper's diver is at
    2.6–11.5 m; below 0.3 m the diver cannot fill the image, beyond 30 m no underwater
    camera resolves a diver. Any inlier joint at z ≤ 0 is reported as behind the camera.
``max_jump_m``
    Largest allowed distance (metres) between this translation and that of a *valid*
    ``previous`` pose. At 10 Hz a diver (≤ 1 m/s) and an AUV (≤ 1 m/s) move at most
    0.2 m apart per frame, but the depth of a far diver jitters by decimetres (the paper's
    mean Z error is 27 cm) and a previous pose may be a few frames old; 2 m passes all of
    that and still catches a flip to the wrong branch or a fit to another object. The
    caller decides how old a ``previous`` may be: after several failed frames it should
    pass ``None`` so that the solver can re-acquire the diver without the jump test.

Failure reasons: ``PnPResult.reason`` starts with one of :data:`FAILURE_REASONS`,
followed by ``": "`` and a human-readable detail.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.camera import CameraIntrinsics, project_to_pixels
from diverfollow.geometry import FloatArray, world_to_frame
from diverfollow.skeleton import LIMBS, NUM_JOINTS, PARENTS, BodyFrame, body_frame, limb_lengths

#: Estimated limb lengths below this (m) are degenerate and left out of the scale mean.
MIN_LIMB_LENGTH_M = 1e-3
#: Fewest non-degenerate limbs for which the scale correction is still trusted.
MIN_SCALE_LIMBS = 4

TOO_FEW_POINTS = "too_few_points"
OPENCV_FAILURE = "opencv_failure"
TOO_FEW_INLIERS = "too_few_inliers"
BEHIND_CAMERA = "behind_camera"
DEPTH_OUT_OF_RANGE = "depth_out_of_range"
REPROJECTION_TOO_HIGH = "reprojection_too_high"
JUMP_FROM_PREVIOUS = "jump_from_previous"
#: The codes a failed :class:`PnPResult`'s ``reason`` starts with.
FAILURE_REASONS: tuple[str, ...] = (
    TOO_FEW_POINTS,
    OPENCV_FAILURE,
    TOO_FEW_INLIERS,
    BEHIND_CAMERA,
    DEPTH_OUT_OF_RANGE,
    REPROJECTION_TOO_HIGH,
    JUMP_FROM_PREVIOUS,
)

_RANSAC_ITERATIONS = 200
_RANSAC_CONFIDENCE = 0.999
_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12)
_NO_DISTORTION = np.zeros(0)


class ScaledPose(NamedTuple):
    """Root-relative joints (16, 3) in metres after scale correction, and the factor ``s``."""

    joints: FloatArray
    scale: float


class BodyPose(NamedTuple):
    """Joints (16, 3) in the diver's torso frame (m), and that frame in the input frame."""

    joints_body: FloatArray
    frame: BodyFrame


class PnPResult(NamedTuple):
    """Pose of the diver's body frame in the OpenCV camera frame.

    ``rotation`` is R_cam_body (3×3, body axes as columns, in camera coordinates) and
    ``translation`` the body origin (Spine) in the camera frame (m): p_cam = R p_body + t.
    When ``valid`` is False both are NaN, ``reason`` says why (see
    :data:`FAILURE_REASONS`), and ``inliers``/``reprojection_rms_px`` describe the rejected
    fit where there was one. ``inliers`` is a (16,) mask over the joints;
    ``reprojection_rms_px`` is the RMS reprojection error over the inliers in pixels.
    """

    rotation: FloatArray
    translation: FloatArray
    inliers: NDArray[np.bool_]
    reprojection_rms_px: float
    valid: bool
    reason: str


class DiverPoseSolution(NamedTuple):
    """Output of :func:`solve_diver_pose`: the PnP result, the scale s and the body-frame joints."""

    pnp: PnPResult
    scale: float
    joints_body: FloatArray


def _as_joint_array(value: ArrayLike, name: str, columns: int) -> FloatArray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"{name} must be a numeric array of shape ({NUM_JOINTS}, {columns}), got {type(value).__name__}"
        ) from error
    if array.shape != (NUM_JOINTS, columns):
        raise ValueError(
            f"{name} must have shape ({NUM_JOINTS}, {columns}), got {array.shape}"
        )
    return array


def scale_correction(
    joints_root: ArrayLike, true_limb_lengths: ArrayLike
) -> ScaledPose:
    """Scale a root-relative 3D pose so that its limbs match the diver's (paper eqs 4–5).

    Args:
        joints_root: (16, 3) joints in the root (Hip) frame, metres, as the lifter gives them.
        true_limb_lengths: (8,) lengths (m) of :data:`~diverfollow.skeleton.LIMBS`, measured
            on the diver.

    Returns:
        ``joints_root · s`` and s = mean_k (true_k / estimated_k). Limbs whose estimated
        length is below :data:`MIN_LIMB_LENGTH_M` (the lifter collapsed them) are left out
        of the mean, as long as :data:`MIN_SCALE_LIMBS` remain.

    Raises:
        ValueError: on a wrong shape, non-finite values, a non-positive true limb length,
            or fewer than :data:`MIN_SCALE_LIMBS` usable limbs.
    """
    joints = _as_joint_array(joints_root, "joints_root", 3)
    true_lengths = np.asarray(true_limb_lengths, dtype=np.float64)
    if true_lengths.shape != (len(LIMBS),):
        raise ValueError(
            f"true_limb_lengths must have shape ({len(LIMBS)},), got {true_lengths.shape}"
        )
    if not np.all(np.isfinite(joints)):
        raise ValueError(
            "joints_root contains NaN or infinite values; the lifter output is unusable"
        )
    if not (np.all(np.isfinite(true_lengths)) and np.all(true_lengths > 0.0)):
        raise ValueError(
            f"true_limb_lengths must be finite and positive (m), got {true_lengths.tolist()}"
        )
    estimated = limb_lengths(joints)
    usable = estimated >= MIN_LIMB_LENGTH_M
    if np.count_nonzero(usable) < MIN_SCALE_LIMBS:
        raise ValueError(
            f"only {np.count_nonzero(usable)} of {len(LIMBS)} estimated limbs are longer than "
            f"{MIN_LIMB_LENGTH_M} m; need {MIN_SCALE_LIMBS} to correct the scale"
        )
    scale = float(np.mean(true_lengths[usable] / estimated[usable]))
    return ScaledPose(joints=joints * scale, scale=scale)


def with_bone_lengths(joints_root: ArrayLike, reference_joints: ArrayLike) -> FloatArray:
    """The pose ``joints_root`` with every bone as long as in ``reference_joints``: a perfect scale correction.

    Walking the skeleton's tree (:data:`~diverfollow.skeleton.PARENTS`) from the root, each
    bone keeps its direction in ``joints_root`` and takes its length from
    ``reference_joints``; the root stays where it is. With the diver's true joints as the
    reference, the result has the true skeleton's size and proportions (all 15 bones, the
    8 limbs of eqs 4–5 among them) and the estimate's joint angles: what the lifted shape is
    worth once its size is exactly right (the error budget's ``true_scale`` variant). A
    bone of zero length in ``joints_root`` (no direction) stays at zero length. Both poses
    may carry leading axes alike, (..., 16, 3): every frame of a sequence at once.

    Raises:
        ValueError: on a wrong or unequal shape or non-finite values in either pose.
    """
    joints = np.asarray(joints_root, dtype=np.float64)
    reference = np.asarray(reference_joints, dtype=np.float64)
    for name, array in (("joints_root", joints), ("reference_joints", reference)):
        if array.shape[-2:] != (NUM_JOINTS, 3):
            raise ValueError(f"{name} must have shape (..., {NUM_JOINTS}, 3), got {array.shape}")
    if joints.shape != reference.shape:
        raise ValueError(f"joints_root and reference_joints must have one shape, got {joints.shape} and "
                         f"{reference.shape}")  # fmt: skip
    if not (np.all(np.isfinite(joints)) and np.all(np.isfinite(reference))):
        raise ValueError("joints_root and reference_joints must be finite (no NaN or inf)")
    out = joints.copy()
    for child, parent in enumerate(PARENTS):
        if parent < 0:
            continue
        bone = joints[..., child, :] - joints[..., parent, :]
        norm = np.linalg.norm(bone, axis=-1, keepdims=True)
        length = np.linalg.norm(reference[..., child, :] - reference[..., parent, :], axis=-1, keepdims=True)
        out[..., child, :] = out[..., parent, :] + bone * np.divide(length, norm, out=np.zeros_like(norm),
                                                                    where=norm > 0.0)  # fmt: skip
    return out


def to_body_frame(joints: ArrayLike) -> BodyPose:
    """Express (16, 3) joints in the diver's torso frame (paper eqs 6–13).

    The frame is :func:`diverfollow.skeleton.body_frame` of the joints themselves; the
    result is P_body = Rᵀ (P − origin), so Spine lands on the origin, and
    ``frame_to_world(joints_body, frame.rotation, frame.origin)`` gives the input back.

    Raises:
        ValueError: on a wrong shape, non-finite values or a degenerate torso.
    """
    J = _as_joint_array(joints, "joints", 3)
    if not np.all(np.isfinite(J)):
        raise ValueError("joints contains NaN or infinite values")
    frame = body_frame(J)
    return BodyPose(
        joints_body=world_to_frame(J, frame.rotation, frame.origin), frame=frame
    )


def _invalid(
    reason: str, inliers: NDArray[np.bool_] | None = None, rms: float = math.nan
) -> PnPResult:
    return PnPResult(
        rotation=np.full((3, 3), np.nan),
        translation=np.full(3, np.nan),
        inliers=np.zeros(NUM_JOINTS, dtype=bool) if inliers is None else inliers,
        reprojection_rms_px=rms,
        valid=False,
        reason=reason,
    )


class PoseSolver:
    """RANSAC PnP with LM refinement and failure detection for the 16-joint diver.

    Args:
        intrinsics: the camera whose pixels ``points_2d`` are in (no lens distortion).
        reprojection_threshold_px: inlier threshold on the reprojection error (px).
        min_inliers: fewest inliers for a valid pose, in [5, 16].
        max_rms_px: largest RMS reprojection error over the inliers (px) for a valid pose.
        depth_range_m: (near, far) allowed z of the body origin in the camera frame (m).
        max_jump_m: largest distance (m) from a valid ``previous`` translation.

    See the module docstring for why these defaults.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        reprojection_threshold_px: float = 8.0,
        min_inliers: int = 6,
        max_rms_px: float = 5.0,
        depth_range_m: tuple[float, float] = (0.3, 30.0),
        max_jump_m: float = 2.0,
    ) -> None:
        if not isinstance(intrinsics, CameraIntrinsics):
            # ValueError, not TypeError: every bad argument of this module raises the same type.
            message = f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}"
            raise ValueError(message)
        if not (
            math.isfinite(reprojection_threshold_px) and reprojection_threshold_px > 0.0
        ):
            raise ValueError(
                f"reprojection_threshold_px must be a positive number of pixels, got {reprojection_threshold_px!r}"
            )
        if (
            isinstance(min_inliers, bool)
            or not isinstance(min_inliers, (int, np.integer))
            or not 5 <= min_inliers <= NUM_JOINTS
        ):
            raise ValueError(
                f"min_inliers must be an integer in [5, {NUM_JOINTS}], got {min_inliers!r}"
            )
        if not (math.isfinite(max_rms_px) and max_rms_px > 0.0):
            raise ValueError(
                f"max_rms_px must be a positive number of pixels, got {max_rms_px!r}"
            )
        try:
            near, far = (float(d) for d in depth_range_m)
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"depth_range_m must be a (near, far) pair in metres, got {depth_range_m!r}"
            ) from error
        if not (math.isfinite(near) and math.isfinite(far) and 0.0 < near < far):
            raise ValueError(
                f"depth_range_m must satisfy 0 < near < far (m), got {depth_range_m!r}"
            )
        if not (math.isfinite(max_jump_m) and max_jump_m > 0.0):
            raise ValueError(
                f"max_jump_m must be a positive distance in metres, got {max_jump_m!r}"
            )
        self.intrinsics = intrinsics
        self.reprojection_threshold_px = float(reprojection_threshold_px)
        self.min_inliers = int(min_inliers)
        self.max_rms_px = float(max_rms_px)
        self.depth_range_m = (near, far)
        self.max_jump_m = float(max_jump_m)
        self._K = intrinsics.K

    def __repr__(self) -> str:
        return (
            f"PoseSolver({self.intrinsics!r}, reprojection_threshold_px={self.reprojection_threshold_px:g}, "
            f"min_inliers={self.min_inliers}, max_rms_px={self.max_rms_px:g}, "
            f"depth_range_m={self.depth_range_m}, max_jump_m={self.max_jump_m:g})"
        )

    def _residuals_px(
        self,
        points_body: FloatArray,
        points_2d: FloatArray,
        R: FloatArray,
        t: FloatArray,
    ) -> FloatArray:
        """Reprojection error (px) of every joint under the camera's pinhole projection.

        A joint behind the camera is imaged mirrored through the camera centre (−P projects
        where P would under the plain formula), as ``cv2.projectPoints`` and so the LM
        refinement do: a pose behind the camera is then found and refused by the cheirality
        check, not this error. A joint within 1e-6 m of the camera plane has no pixel: its
        error is infinite.
        """
        P = points_body @ R.T + t
        pixels = project_to_pixels(np.where(P[:, 2:3] < 0.0, -P, P), self.intrinsics)
        with np.errstate(invalid="ignore"):
            error = np.hypot(pixels[:, 0] - points_2d[:, 0], pixels[:, 1] - points_2d[:, 1])
        return np.where(np.isfinite(pixels).all(axis=1), error, np.inf)

    def _refine_lm(
        self,
        object_points: FloatArray,
        image_points: FloatArray,
        rvec: np.ndarray,
        tvec: np.ndarray,
    ) -> tuple[FloatArray, FloatArray]:
        rvec, tvec = cv2.solvePnPRefineLM(
            object_points,
            image_points,
            self._K,
            _NO_DISTORTION,
            rvec.copy(),
            tvec.copy(),
            criteria=_LM_CRITERIA,
        )
        rotation = np.asarray(cv2.Rodrigues(rvec)[0], dtype=np.float64)
        return rotation, np.asarray(tvec, dtype=np.float64).reshape(3)

    def solve(
        self,
        points_2d: ArrayLike,
        points_body: ArrayLike,
        visible: ArrayLike | None = None,
        previous: PnPResult | None = None,
    ) -> PnPResult:
        """Pose of the body frame in the camera frame from 2D–3D joint correspondences.

        Args:
            points_2d: (16, 2) joint pixels (u, v) in the image of ``intrinsics``; NaN or
                infinite rows count as not visible.
            points_body: (16, 3) joints in the diver's body frame (m), e.g. from
                :func:`to_body_frame`; non-finite rows count as not visible.
            visible: (16,) bool mask of the joints to use; ``None`` uses all.
            previous: the last pose of this diver; when it is valid it seeds a second
                refinement and bounds the translation jump (``max_jump_m``).

        Returns:
            A :class:`PnPResult`; ``valid=False`` with a reason rather than a doubtful pose.

        Raises:
            ValueError: when an argument has the wrong shape or type.
        """
        uv = _as_joint_array(points_2d, "points_2d", 2)
        xyz = _as_joint_array(points_body, "points_body", 3)
        if visible is None:
            usable = np.ones(NUM_JOINTS, dtype=bool)
        else:
            mask = np.asarray(visible)
            if mask.shape != (NUM_JOINTS,) or mask.dtype != np.bool_:
                raise ValueError(
                    f"visible must be a bool array of shape ({NUM_JOINTS},), got {mask.dtype} {mask.shape}"
                )
            usable = mask.copy()
        if previous is not None and not isinstance(previous, PnPResult):
            raise ValueError(
                f"previous must be a PnPResult or None, got {type(previous).__name__}"
            )
        usable &= np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(xyz), axis=1)
        n_usable = int(np.count_nonzero(usable))
        if n_usable < self.min_inliers:
            return _invalid(
                f"{TOO_FEW_POINTS}: {n_usable} usable joints, need {self.min_inliers}"
            )

        index = np.flatnonzero(usable)
        object_points = np.ascontiguousarray(xyz[index])
        image_points = np.ascontiguousarray(uv[index])
        try:
            found, rvec, tvec, ransac_inliers = cv2.solvePnPRansac(
                object_points,
                image_points,
                self._K,
                _NO_DISTORTION,
                iterationsCount=_RANSAC_ITERATIONS,
                reprojectionError=self.reprojection_threshold_px,
                confidence=_RANSAC_CONFIDENCE,
                flags=cv2.SOLVEPNP_SQPNP,
            )
        except cv2.error as error:
            return _invalid(
                f"{OPENCV_FAILURE}: solvePnPRansac raised {str(error).strip().splitlines()[-1]}"
            )
        if (
            not found
            or ransac_inliers is None
            or len(ransac_inliers) < self.min_inliers
        ):
            count = 0 if ransac_inliers is None else len(ransac_inliers)
            return _invalid(
                f"{TOO_FEW_INLIERS}: RANSAC found {count} inliers, need {self.min_inliers}"
            )

        consensus = index[ransac_inliers.reshape(-1)]
        seeds: list[tuple[np.ndarray, np.ndarray]] = [
            (np.asarray(rvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64))
        ]
        t_previous: FloatArray | None = None
        if previous is not None and previous.valid:
            R_prev = np.asarray(previous.rotation, dtype=np.float64)
            t_prev = np.asarray(previous.translation, dtype=np.float64)
            if (
                R_prev.shape == (3, 3)
                and t_prev.shape == (3,)
                and np.all(np.isfinite(R_prev))
                and np.all(np.isfinite(t_prev))
            ):
                seeds.append((cv2.Rodrigues(R_prev)[0], t_prev.reshape(3, 1).copy()))
                t_previous = t_prev
            else:
                raise ValueError(
                    "previous is marked valid but its rotation is not a finite (3, 3) and translation a finite (3,)"
                )

        best: tuple[float, FloatArray, FloatArray, NDArray[np.bool_]] | None = None
        for seed_rvec, seed_tvec in seeds:
            try:
                R, t = self._refine_lm(
                    xyz[consensus], uv[consensus], seed_rvec, seed_tvec
                )
            except cv2.error:
                continue
            residuals = self._residuals_px(xyz, uv, R, t)
            inliers = usable & (residuals < self.reprojection_threshold_px)
            if np.count_nonzero(inliers) >= self.min_inliers and set(
                np.flatnonzero(inliers)
            ) != set(consensus):
                # The refined pose changed the consensus: refit on the new inlier set once.
                try:
                    R, t = self._refine_lm(
                        xyz[inliers], uv[inliers], cv2.Rodrigues(R)[0], t.reshape(3, 1)
                    )
                except cv2.error:
                    continue
                residuals = self._residuals_px(xyz, uv, R, t)
                inliers = usable & (residuals < self.reprojection_threshold_px)
            n_inliers = int(np.count_nonzero(inliers))
            rms = (
                float(np.sqrt(np.mean(residuals[inliers] ** 2)))
                if n_inliers
                else math.inf
            )
            # More inliers first, then the lower RMS.
            if best is None or (n_inliers, -rms) > (
                int(np.count_nonzero(best[3])),
                -best[0],
            ):
                best = (rms, R, t, inliers)
        if best is None:
            return _invalid(
                f"{OPENCV_FAILURE}: solvePnPRefineLM failed from every seed"
            )

        rms, R, t, inliers = best
        n_inliers = int(np.count_nonzero(inliers))
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            return _invalid(f"{OPENCV_FAILURE}: non-finite pose")
        if n_inliers < self.min_inliers:
            return _invalid(
                f"{TOO_FEW_INLIERS}: {n_inliers} inliers within {self.reprojection_threshold_px:g} px, "
                f"need {self.min_inliers}",
                inliers,
            )
        depth_joints = (xyz[usable] @ R.T + t)[:, 2]
        if t[2] <= 0.0 or np.any(depth_joints <= 0.0):
            return _invalid(
                f"{BEHIND_CAMERA}: body origin at z = {t[2]:.3f} m, nearest joint at z = {depth_joints.min():.3f} m",
                inliers,
                rms,
            )
        near, far = self.depth_range_m
        if not near <= t[2] <= far:
            return _invalid(
                f"{DEPTH_OUT_OF_RANGE}: body origin at z = {t[2]:.3f} m, allowed [{near:g}, {far:g}] m",
                inliers,
                rms,
            )
        if rms > self.max_rms_px:
            return _invalid(
                f"{REPROJECTION_TOO_HIGH}: RMS {rms:.2f} px over {n_inliers} inliers, allowed {self.max_rms_px:g} px",
                inliers,
                rms,
            )
        if t_previous is not None:
            jump = float(np.linalg.norm(t - t_previous))
            if jump > self.max_jump_m:
                return _invalid(
                    f"{JUMP_FROM_PREVIOUS}: translation moved {jump:.2f} m, allowed {self.max_jump_m:g} m",
                    inliers,
                    rms,
                )
        return PnPResult(
            rotation=R,
            translation=t,
            inliers=inliers,
            reprojection_rms_px=rms,
            valid=True,
            reason="",
        )


def solve_diver_pose(
    solver: PoseSolver,
    joints_root: ArrayLike,
    points_2d: ArrayLike,
    true_limb_lengths: ArrayLike,
    visible: ArrayLike | None = None,
    previous: PnPResult | None = None,
    correct_scale: bool = True,
) -> DiverPoseSolution:
    """Paper steps 3–5 in one call: scale correction → body frame → RANSAC PnP.

    Args:
        solver: the :class:`PoseSolver` of the camera.
        joints_root: (16, 3) root-relative 3D joints from the lifter (m).
        points_2d: (16, 2) refined 2D joints from the lifter (px).
        true_limb_lengths: (8,) measured limb lengths of the diver (m).
        visible, previous: as in :meth:`PoseSolver.solve`.
        correct_scale: False keeps the lifter's own scale (s = 1) instead of eqs 4–5.
    """
    if correct_scale:
        scaled = scale_correction(joints_root, true_limb_lengths)
    else:
        scaled = ScaledPose(joints=_as_joint_array(joints_root, "joints_root", 3), scale=1.0)
    body = to_body_frame(scaled.joints)
    pnp = solver.solve(points_2d, body.joints_body, visible=visible, previous=previous)
    return DiverPoseSolution(pnp=pnp, scale=scaled.scale, joints_body=body.joints_body)
