"""The paper's augmentations of terrestrial 3D pose data for underwater use (DESIGN §6).

Wang et al. (Sensors 2026) train the lifter on land motion capture whose subjects stand
3–5 m from the camera and upright; underwater the diver is farther away and at any roll
in the image. Two augmentations close that gap, and a left/right flip is added:

* :func:`depth_augment` (paper eqs 15–19): push the whole sequence Δz along the optical
  axis and shrink the detector's 2D output about the principal point by the ratio of the
  pose's image sizes after and before;
* :func:`angle_augment` (eqs 20–21): roll the 3D pose about the optical axis by θ and the
  2D output about the principal point by the same θ;
* :func:`flip_augment`: the mirror image (x → −x, u → 2cx − u, left ↔ right joints).

All three act on a sequence's **absolute** camera-frame 3D joints (T, 16, 3) (m, OpenCV
axes: x right, y down, z forward) together with the detector's 2D output (T, 16, 2) (px),
and they transform the detector's output rather than re-project the 3D: the detector's
errors (jitter, swaps, outliers, missing joints as NaN) travel with the pose, so the
lifter still learns from detector-like input. The lifter's clean refined-2D labels are
re-projected from the new 3D (:class:`~diverfollow.perception.lifter_windows.LifterWindows`), so they stay exact.

:func:`augment_dataset` implements the paper's recipe on :class:`~diverfollow.perception.sequences.CameraSequence`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from diverfollow.camera import normalise_pixels, pixels_from_normalised
from diverfollow.geometry import FloatArray, rot_z
from diverfollow.perception.sequences import CameraSequence
from diverfollow.skeleton import FLIP_PERMUTATION, NUM_JOINTS

__all__ = [
    "PAPER_DEPTH_OFFSETS_M",
    "angle_augment",
    "augment_dataset",
    "depth_augment",
    "depth_scale_ratio",
    "flip_augment",
    "sample_angle",
]

#: Δz (m) of the paper's depth augmentation.
PAPER_DEPTH_OFFSETS_M: tuple[float, ...] = (2.0, 3.0, 4.0, 5.0)


def _check_pair(joints_3d: ArrayLike, keypoints_2d: ArrayLike) -> tuple[FloatArray, FloatArray]:
    P = np.asarray(joints_3d, dtype=np.float64)
    k = np.asarray(keypoints_2d, dtype=np.float64)
    if P.ndim != 3 or P.shape[1:] != (NUM_JOINTS, 3) or P.shape[0] < 1:
        raise ValueError(f"joints_3d must have shape (T, {NUM_JOINTS}, 3) with T >= 1, got {P.shape}")
    if k.shape != P.shape[:2] + (2,):
        raise ValueError(f"keypoints_2d must have shape {P.shape[:2] + (2,)} to match joints_3d, got {k.shape}")
    return P, k


class _Pinhole(NamedTuple):
    """A :class:`~diverfollow.camera.PinholeCamera` from a principal point and focal lengths (px)."""

    fx: float
    fy: float
    cx: float
    cy: float


def _check_point(name: str, value: ArrayLike, positive: bool = False) -> FloatArray:
    a = np.asarray(value, dtype=np.float64)
    if a.shape != (2,) or not np.isfinite(a).all() or (positive and not (a > 0).all()):
        kind = "two positive focal lengths (fx, fy) px" if positive else "(cx, cy) px"
        raise ValueError(f"{name} must be {kind}, got {value!r}")
    return a


def depth_scale_ratio(joints_3d: ArrayLike, delta_z_m: float, focal_px: ArrayLike | None = None) -> FloatArray:
    """Per-frame ratio r_t (T,) of the pose's image size after/before a shift Δz (eq 18).

    r_t = Σ_j ‖π(P_tj + Δz·e_z) − c‖ / Σ_j ‖π(P_tj) − c‖, the mean distance of the
    projections to the principal point c after the shift over the mean distance before,
    computed from the **3D** joints (not from the detector's 2D, whose noise and missing
    joints would bias it). With square pixels (fx = fy) the focal length cancels:
    ‖π(P) − c‖ = f·ρ/Z with ρ = sqrt(X² + Y²), and the shift changes only Z, so every
    projection moves radially by s_j = Z_j / (Z_j + Δz) and
    r_t = Σ_j s_j d_j / Σ_j d_j, the d-weighted mean of the s_j (d_j = ρ_j / Z_j). With
    ``focal_px = (fx, fy)`` the pixel distances d_j = ‖(fx·X, fy·Y)‖ / Z are used, which
    is the same formula for non-square pixels (None: square pixels). A frame whose joints all lie on the optical axis
    (Σ d = 0) gets the plain mean of the s_j.
    """
    P = np.asarray(joints_3d, dtype=np.float64)
    z = P[..., 2]
    if not (z > 1e-6).all():
        raise ValueError("joints_3d must all lie in front of the camera (z > 0) for depth augmentation")
    if not (math.isfinite(delta_z_m) and ((z + delta_z_m) > 1e-6).all()):
        raise ValueError(f"delta_z_m must keep every joint in front of the camera (z + Δz > 0), got {delta_z_m!r}")
    f = np.ones(2) if focal_px is None else _check_point("focal_px", focal_px, positive=True)
    s = z / (z + delta_z_m)
    d = np.hypot(f[0] * P[..., 0], f[1] * P[..., 1]) / z
    total = d.sum(axis=1)
    weighted = (s * d).sum(axis=1)
    return np.where(total > 0.0, weighted / np.where(total > 0.0, total, 1.0), s.mean(axis=1))


def depth_augment(
    joints_3d: ArrayLike,
    keypoints_2d: ArrayLike,
    delta_z_m: float,
    principal_point: ArrayLike,
    focal_px: ArrayLike | None = None,
    per_joint: bool = False,
) -> tuple[FloatArray, FloatArray]:
    """Move a sequence Δz along the camera's optical axis (paper eqs 15–19).

    3D: P'_tj = P_tj + (0, 0, Δz) for every joint and frame (m, camera frame).
    2D: k'_tj = c + r_t·(k_tj − c), the detector's output (px) scaled about the principal
    point c = (cx, cy) by the per-frame ratio r_t of :func:`depth_scale_ratio` — the mean
    distance to c of the 3D joints' projections after the shift over that before.

    Why scale the detector's output instead of re-projecting the 3D: the 2D must follow
    the 3D *with its detector noise*, and a detector's pixel error shrinks with the
    person's image size, which is what scaling does to it. Why one r per frame: it is
    the pose's image-size change, shared by all joints, so the noise pattern is preserved.

    Exactness: each joint's projection truly moves by s_j = Z_j / (Z_j + Δz) about c, so
    the one scale r_t is exact when all joints of the frame share a depth (a pose parallel
    to the image plane). In general r_t is a weighted mean of the s_j, so for noise-free
    input the error of every joint is bounded by
    ‖k'_tj − π(P'_tj)‖ ≤ (max_j s_j − min_j s_j)·‖k_tj − c‖, with
    max s − min s = Δz·(Z_max − Z_min) / ((Z_max + Δz)(Z_min + Δz)): small when the pose's
    depth extent (≈1.8 m at most, usually < 0.5 m) is small against its distance. The
    error also grows with the distance of the pose from the image centre: on generated
    views (2–12 m, diver anywhere in the image) it is a median 3 % of the pose's image
    extent, and up to ~30 % for a deep, off-centre pose shifted by 5 m.

    ``per_joint=True`` (not the paper's method) scales each joint by its own
    s_j = Z_j / (Z_j + Δz) instead: exact for noise-free input, and the noise still
    shrinks with the pose.

    Args:
        joints_3d: (T, 16, 3) absolute camera-frame joints (m), all with z > 0.
        keypoints_2d: (T, 16, 2) the detector's output (px); NaN (missing) stays NaN.
        delta_z_m: Δz (m); the paper uses {2, 3, 4, 5}. Negative values move closer.
        principal_point: (cx, cy) (px).
        focal_px: optional (fx, fy) (px) for the pixel distances of r_t; None: square pixels.
        per_joint: scale each joint by its own depth ratio (exact) instead of the paper's r_t.

    Returns:
        (joints_3d', keypoints_2d'), new arrays of the same shapes.
    """
    P, k = _check_pair(joints_3d, keypoints_2d)
    c = _check_point("principal_point", principal_point)
    r = depth_scale_ratio(P, float(delta_z_m), focal_px)
    scale = (P[..., 2] / (P[..., 2] + delta_z_m))[..., None] if per_joint else r[:, None, None]
    P_new = P.copy()
    P_new[..., 2] += delta_z_m
    return P_new, c + scale * (k - c)


def angle_augment(
    joints_3d: ArrayLike,
    keypoints_2d: ArrayLike,
    theta_rad: float,
    principal_point: ArrayLike,
    focal_px: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Roll a sequence by θ about the camera's optical axis (paper eqs 20–21).

    3D: P' = Rz(θ)·P with Rz(θ) = [[cos θ, −sin θ, 0], [sin θ, cos θ, 0], [0, 0, 1]], in the
    OpenCV camera frame (x right, y down), so a positive θ turns x toward y: **clockwise
    as seen in the image** (u right, v down).
    2D: k' = c + R2(θ)·(k − c) with R2 the same 2×2 rotation, about c = (cx, cy).

    The projection commutes with a rotation about the optical axis when fx = fy: Z is
    unchanged, so (u − cx, v − cy) = f·(X, Y)/Z rotates exactly as (X, Y) does. With
    ``focal_px = (fx, fy)`` and fx ≠ fy the rotation is applied in normalised image
    coordinates, which keeps it exact for any pixel aspect.

    Args:
        joints_3d: (T, 16, 3) camera-frame joints (m); absolute or root-relative.
        keypoints_2d: (T, 16, 2) the detector's output (px); NaN stays NaN.
        theta_rad: θ (rad); see :func:`sample_angle`.
        principal_point: (cx, cy) (px).
        focal_px: optional (fx, fy) (px); None means square pixels.
    """
    P, k = _check_pair(joints_3d, keypoints_2d)
    c = _check_point("principal_point", principal_point)
    if not math.isfinite(theta_rad):
        raise ValueError(f"theta_rad must be finite, got {theta_rad!r}")
    f = np.ones(2) if focal_px is None else _check_point("focal_px", focal_px, positive=True)
    R2 = rot_z(theta_rad)[:2, :2]
    P_new = P.copy()
    P_new[..., :2] = P[..., :2] @ R2.T
    camera = _Pinhole(float(f[0]), float(f[1]), float(c[0]), float(c[1]))
    return P_new, pixels_from_normalised(normalise_pixels(k, camera) @ R2.T, camera)


def sample_angle(rng: np.random.Generator, phi_step_deg: float = 30.0, jitter_deg: float = 5.0) -> float:
    """θ = φ + U(−jitter, jitter), φ uniform in {n·phi_step : n = 0 … 360/phi_step − 1} (rad).

    The paper's grid: φ ∈ {0°, 30°, …, 330°}, θ ∈ φ ± 5°. The result is in radians (not
    wrapped: θ ∈ [−5°, 335°] for the defaults).
    """
    if not (math.isfinite(phi_step_deg) and 0.0 < phi_step_deg <= 360.0):
        raise ValueError(f"phi_step_deg must be in (0, 360] degrees, got {phi_step_deg!r}")
    if not (math.isfinite(jitter_deg) and jitter_deg >= 0.0):
        raise ValueError(f"jitter_deg must be >= 0 degrees, got {jitter_deg!r}")
    steps = max(1, round(360.0 / phi_step_deg))
    phi = phi_step_deg * int(rng.integers(steps))
    return math.radians(phi + float(rng.uniform(-jitter_deg, jitter_deg)))


def flip_augment(
    joints_3d: ArrayLike,
    keypoints_2d: ArrayLike,
    principal_point: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """The mirror image of a sequence: x → −x and u → 2cx − u, left ↔ right joints swapped.

    Mirroring the camera frame's x axis mirrors the projection about the vertical line
    u = cx exactly (u − cx = fx·X/Z); the joints are then re-labelled with
    :data:`~diverfollow.skeleton.FLIP_PERMUTATION` so that "LWrist" is the mirrored right
    wrist. Applying it twice is the identity.
    """
    P, k = _check_pair(joints_3d, keypoints_2d)
    c = _check_point("principal_point", principal_point)
    perm = list(FLIP_PERMUTATION)
    P_new = P[:, perm].copy()
    P_new[..., 0] *= -1.0
    k_new = k[:, perm].copy()
    k_new[..., 0] = 2.0 * c[0] - k_new[..., 0]
    return P_new, k_new


def _principal_point(seq: CameraSequence) -> FloatArray:
    return np.array([seq.intrinsics.cx, seq.intrinsics.cy])


def augment_dataset(
    sequences: Sequence[CameraSequence],
    rng: np.random.Generator,
    depth_offsets_m: Sequence[float] = PAPER_DEPTH_OFFSETS_M,
    angle_views_per_action: int = 2,
    phi_step_deg: float = 30.0,
    jitter_deg: float = 5.0,
    keep_unrotated: bool = False,
    flip: bool = False,
) -> list[CameraSequence]:
    """The paper's augmentation recipe (DESIGN §6) on a set of camera-frame sequences.

    1. **Depth**: every sequence is copied once per Δz in ``depth_offsets_m``
       (:func:`depth_augment`); the copies are merged with the originals (1 + len(Δz)
       times the data: 5× for the paper's {2, 3, 4, 5} m).
    2. **Angle**: for each action, ``angle_views_per_action`` of its views (drawn without
       replacement from the views present, e.g. 2 of Human3.6M's 4 cameras) are chosen,
       and every sequence of the merged set that shows a chosen view of that action — the
       original and all its depth copies — is rolled by its own θ from
       :func:`sample_angle` (:func:`angle_augment`). They are rolled in place (the paper's
       "applied to 2 of the 4 views") unless ``keep_unrotated``, which appends the rolled
       copies instead.
    3. Optionally (``flip``), a mirrored copy of everything (:func:`flip_augment`).

    How views and actions map onto our data: a Human3.6M action of one subject, seen by
    its 4 cameras, is 4 :class:`CameraSequence` sharing ``action`` with ``view`` 0–3; a
    generated diver motion seen by 4 :class:`~diverfollow.perception.virtual_camera.VirtualCamera` placements
    (:func:`~diverfollow.perception.virtual_camera.make_camera_sequences`) is the same. Actions are keyed by
    (subject, action).

    Returns:
        A new list; the input is not modified. Each output keeps its action and view.
    """
    if not (isinstance(angle_views_per_action, int) and angle_views_per_action >= 0):
        raise ValueError(f"angle_views_per_action must be an integer >= 0, got {angle_views_per_action!r}")
    offsets = [float(dz) for dz in depth_offsets_m]
    merged: list[CameraSequence] = []
    for seq in sequences:
        merged.append(seq)
        for dz in offsets:
            K = seq.intrinsics
            P, k = depth_augment(seq.joints_3d, seq.keypoints_2d, dz, _principal_point(seq), (K.fx, K.fy))
            merged.append(replace(seq, joints_3d=P, keypoints_2d=k))

    views: dict[tuple[str, str], list[int]] = {}
    for seq in sequences:
        key = (seq.subject, seq.action)
        if seq.view not in views.setdefault(key, []):
            views[key].append(seq.view)
    chosen: set[tuple[str, str, int]] = set()
    for key in sorted(views):
        available = sorted(views[key])
        count = min(angle_views_per_action, len(available))
        for view in rng.choice(available, size=count, replace=False):
            chosen.add((key[0], key[1], int(view)))

    out: list[CameraSequence] = []
    for seq in merged:
        if (seq.subject, seq.action, seq.view) not in chosen:
            out.append(seq)
            continue
        K = seq.intrinsics
        theta = sample_angle(rng, phi_step_deg, jitter_deg)
        P, k = angle_augment(seq.joints_3d, seq.keypoints_2d, theta, _principal_point(seq), (K.fx, K.fy))
        if keep_unrotated:
            out.append(seq)
        out.append(replace(seq, joints_3d=P, keypoints_2d=k))

    if flip:
        for seq in list(out):
            P, k = flip_augment(seq.joints_3d, seq.keypoints_2d, _principal_point(seq))
            out.append(replace(seq, joints_3d=P, keypoints_2d=k))
    return out
