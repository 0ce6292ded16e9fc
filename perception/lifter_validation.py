"""The lifter's pose-level validation score: where the run-time pose solver places the diver from its output.

MPJPE judges the lifted shape joint by joint; what the follower needs is where the diver
ends up. :func:`pose_score` takes the lifter's output on whole validation sequences and
places the diver as the run-time stack does
(:class:`~diverfollow.perception.pipeline.PerceptionPipeline`): the limb-length scale
correction from the diver's true limb lengths (eqs 4–5), the torso frame (eqs 6–13) and
RANSAC PnP (:func:`~diverfollow.perception.pose_solver.solve_diver_pose`, a default
:class:`~diverfollow.perception.pose_solver.PoseSolver` of the view's camera) on the
lifter's refined 2D — or on the detector's 2D for a 3D-only lifter, as the pipeline's
``points_2d="detector"``. Each frame is solved on its own (no previous pose: the pipeline
seeds PnP with the last accepted one, which only picks between near-equal fits).

The score is the translation error ‖t̂ − t‖ (paper eq 22) of the solved torso origin (the
Spine joint) against the true one, in cm, its median and mean overall and its median per
range band of the eval (:func:`~diverfollow.perception.metrics.range_band`, by the true
range ‖t‖), and the signed mean depth error t̂_z − t_z (cm; positive: placed too far) so
that a depth bias shows. Frames where PnP gives no valid pose are counted
(:attr:`PoseScore.valid_share`) and left out of the errors.

:func:`scale_checks` judges the lifted skeleton's size as the run-time pose checks do: the
share of frames whose limb-length scale correction s lies outside the pipeline's
:data:`~diverfollow.perception.pipeline.SCALE_RANGE` (their poses give no measurement), over
every frame and over each sequence's first :data:`TRACK_START_S`, when the streaming lifter's
window is still mostly the track's first frame repeated. A lifter can be right on average and
wrong there: a candidate fine-tuned on the detector's replayed errors (validation MPJPE 124 mm
against the lifter then shipped 146, mean limb ratio 0.987) shrank the diver at a track's start (s 4.1 →
1.3 over its first 2 s), so the checks refused its first seconds of poses and lost a
closed-loop episode (``docs/benchmarks.md``, 2026-12-24, sixth session).

:func:`image_size_errors` judges the lifted shape by what sets the pose's depth: rebuilt with the
diver's true bone lengths along its own bone directions (what the scale correction and the shape
refinement make of it), its RMS extent across the image against the true pose's, whatever the pose's
roll about the optical axis. A solver that kept the shape's orientation would place the diver at that
ratio times his distance (weak perspective); PnP, free to turn the shape, takes up part of it (about
half, for a shape flattened along the optical axis: ``tests/test_lifter_validation.py``), so the log
ratio bounds the depth error the shape gives, with its sign
(:func:`~diverfollow.perception.losses.image_size_loss` is its training term).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from diverfollow.camera import CameraIntrinsics, pixels_from_normalised
from diverfollow.perception.metrics import range_band
from diverfollow.perception.pipeline import SCALE_RANGE
from diverfollow.perception.pose_solver import PoseSolver, scale_correction, solve_diver_pose, with_bone_lengths
from diverfollow.perception.sequences import CameraSequence
from diverfollow.skeleton import SPINE, bone_lengths, limb_lengths

__all__ = [
    "NO_POSE_SCORE",
    "POSE_BANDS",
    "POSE_FRAME_STRIDE",
    "TRACK_START_S",
    "ImageSizeErrors",
    "PoseScore",
    "ScaleChecks",
    "image_size_errors",
    "pose_score",
    "scale_checks",
]

#: The eval's range bands, as :func:`~diverfollow.perception.metrics.range_band` names them.
POSE_BANDS = ("close", "medium", "long")
#: Every n-th validation frame is solved: neighbouring frames of a 10-Hz sequence are nearly the same
#: pose. Measured with the shipped lifter on the default 64 × 200 validation frames (2-core CPU, busy):
#: every 5th frame 3.4 s, every frame 16.7 s, medians 37.14 and 37.13 cm.
POSE_FRAME_STRIDE = 5
#: A track's start, as :func:`scale_checks` judges it (s): the first seconds of a sequence.
TRACK_START_S = 2.0


class PoseScore(NamedTuple):
    """Where the pose solver places the diver from the lifter's output (:func:`pose_score`).

    frames: frames solved; valid_share: the share of them with a valid PnP pose.
    median_cm, mean_cm: median and mean translation error ‖t̂ − t‖ (cm) over the valid frames.
    depth_error_cm: mean signed depth error t̂_z − t_z (cm; positive: placed too far).
    close_/medium_/long_median_cm, close_/medium_/long_depth_error_cm: the same per range band of
        the eval (by the true range ‖t‖); NaN for a band without valid frames.
    close_/medium_/long_frames: the valid frames in each band.
    """

    frames: int
    valid_share: float
    median_cm: float
    mean_cm: float
    depth_error_cm: float
    close_median_cm: float
    medium_median_cm: float
    long_median_cm: float
    close_depth_error_cm: float
    medium_depth_error_cm: float
    long_depth_error_cm: float
    close_frames: int
    medium_frames: int
    long_frames: int

    def band_median_cm(self, band: str) -> float:
        return float(getattr(self, f"{band}_median_cm"))

    def band_depth_error_cm(self, band: str) -> float:
        return float(getattr(self, f"{band}_depth_error_cm"))

    def band_frames(self, band: str) -> int:
        return int(getattr(self, f"{band}_frames"))


#: The score of no frames (an epoch record written before the score existed).
NO_POSE_SCORE = PoseScore(
    frames=0, valid_share=math.nan, median_cm=math.nan, mean_cm=math.nan, depth_error_cm=math.nan,
    close_median_cm=math.nan, medium_median_cm=math.nan, long_median_cm=math.nan, close_depth_error_cm=math.nan,
    medium_depth_error_cm=math.nan, long_depth_error_cm=math.nan, close_frames=0, medium_frames=0, long_frames=0,
)  # fmt: skip


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if values.size else math.nan


def _mean(values: np.ndarray) -> float:
    return float(np.mean(values)) if values.size else math.nan


def pose_score(
    views: Sequence[CameraSequence],
    lifted: Sequence[ArrayLike],
    frame_stride: int = POSE_FRAME_STRIDE,
    points_2d: str = "refined",
) -> PoseScore:
    """Solve the diver's pose on every ``frame_stride``-th frame of each view from the lifter's output.

    Args:
        views: the validation sequences (camera-frame truth, the detector's 2D, the camera).
        lifted: per view, the lifter's (T, 16, 5) output on it — root-relative 3D (m), then
            refined 2D (normalised image coordinates) — or (T, 16, 3) with ``points_2d="detector"``.
        frame_stride: solve frames 0, n, 2n, … of each view.
        points_2d: ``"refined"`` (the lifter's, the paper's) or ``"detector"`` (the view's
            detected 2D, missed joints left out) as PnP's 2D.

    Raises:
        ValueError: views and outputs that do not match, a camera that is not a
            :class:`~diverfollow.camera.CameraIntrinsics`, or a bad ``frame_stride`` or ``points_2d``.
    """
    if len(views) != len(lifted):
        raise ValueError(f"got {len(views)} views but {len(lifted)} lifter outputs")
    if not (isinstance(frame_stride, int) and frame_stride >= 1):
        raise ValueError(f"frame_stride must be an integer >= 1, got {frame_stride!r}")
    if points_2d not in ("refined", "detector"):
        raise ValueError(f"points_2d must be 'refined' or 'detector', got {points_2d!r}")
    errors, depth_errors, ranges = [], [], []
    solved = 0
    for i, (view, output) in enumerate(zip(views, lifted, strict=True)):
        out = np.asarray(output, dtype=np.float64)
        channels = 5 if points_2d == "refined" else 3
        if out.shape[:2] != (view.frames, view.joints_3d.shape[1]) or out.ndim != 3 or out.shape[2] < channels:
            raise ValueError(f"lifted[{i}] must have shape ({view.frames}, 16, {channels} or more), got {out.shape}")
        if not isinstance(view.intrinsics, CameraIntrinsics):
            raise ValueError(f"views[{i}].intrinsics must be a CameraIntrinsics, got {type(view.intrinsics).__name__}")
        solver = PoseSolver(view.intrinsics)
        for t in range(0, view.frames, frame_stride):
            truth = view.joints_3d[t]
            solved += 1
            if points_2d == "refined":
                points_px = pixels_from_normalised(out[t, :, 3:5], view.intrinsics)
            else:
                points_px = view.keypoints_2d[t]
            try:
                solution = solve_diver_pose(solver, out[t, :, :3], points_px, limb_lengths(truth))
            except ValueError:  # a shape the scale correction or the torso frame cannot use: no pose
                continue
            if not solution.pnp.valid:
                continue
            error = solution.pnp.translation - truth[SPINE]
            errors.append(float(np.linalg.norm(error)))
            depth_errors.append(float(error[2]))
            ranges.append(float(np.linalg.norm(truth[SPINE])))
    e, dz = 100.0 * np.asarray(errors), 100.0 * np.asarray(depth_errors)
    band = range_band(np.asarray(ranges))
    per_band = [(_median(e[band == b]), _mean(dz[band == b]), int(np.count_nonzero(band == b))) for b in POSE_BANDS]
    medians, depth, counts = zip(*per_band, strict=True)
    return PoseScore(
        solved, len(errors) / solved if solved else math.nan, _median(e), _mean(e), _mean(dz),
        *medians, *depth, *counts,
    )  # fmt: skip


class ScaleChecks(NamedTuple):
    """The share of frames whose scale correction the pose checks refuse (:func:`scale_checks`).

    refused_share: over every frame; start_refused_share: over each sequence's first
    :data:`TRACK_START_S`; start_frames: the frames that counted as starts, all sequences together.
    """

    refused_share: float
    start_refused_share: float
    start_frames: int


def scale_checks(
    views: Sequence[CameraSequence], lifted: Sequence[ArrayLike], scale_range: tuple[float, float] = SCALE_RANGE
) -> ScaleChecks:
    """The share of frames whose limb-length scale correction s of the lifted 3D lies outside ``scale_range``.

    s is :func:`~diverfollow.perception.pose_solver.scale_correction`'s from the view's true
    limb lengths; a frame it cannot scale (too few usable limbs) counts as refused. Sequences
    are taken from their first frame, as a track starts (the caller runs the lifter on them
    edge-padded in front); a sequence's start is its first :data:`TRACK_START_S` at its own rate.

    Args:
        views: the validation sequences.
        lifted: per view, the lifter's (T, 16, ≥3) output on it; the first three channels are
            root-relative 3D (m).
        scale_range: (low, high) s the checks accept.

    Raises:
        ValueError: views and outputs that do not match.
    """
    if len(views) != len(lifted):
        raise ValueError(f"got {len(views)} views but {len(lifted)} lifter outputs")
    refused: list[np.ndarray] = []
    starts: list[np.ndarray] = []
    for i, (view, output) in enumerate(zip(views, lifted, strict=True)):
        out = np.asarray(output, dtype=np.float64)
        if out.ndim != 3 or out.shape[:2] != (view.frames, view.joints_3d.shape[1]) or out.shape[2] < 3:
            raise ValueError(f"lifted[{i}] must have shape ({view.frames}, 16, 3 or more), got {out.shape}")
        true_limbs = limb_lengths(view.joints_3d_root_relative)
        flags = np.empty(view.frames, dtype=bool)
        for t in range(view.frames):
            try:
                s = scale_correction(out[t, :, :3], true_limbs[t]).scale
            except ValueError:  # too few usable limbs, or a non-finite output: no pose
                flags[t] = True
                continue
            flags[t] = not (scale_range[0] <= s <= scale_range[1])
        refused.append(flags)
        starts.append(flags[: max(1, round(TRACK_START_S * view.rate_hz))])
    if not refused:
        return ScaleChecks(math.nan, math.nan, 0)
    start = np.concatenate(starts)
    return ScaleChecks(float(np.concatenate(refused).mean()), float(start.mean()), int(start.size))


class ImageSizeErrors(NamedTuple):
    """The lifted shape's extent across the image against the truth (:func:`image_size_errors`).

    bias: mean of log(size(p̂′) / size(p)) over the frames (positive: too wide, placed too far);
    spread: its standard deviation; frames: the frames measured (NaN figures for none).
    """

    bias: float
    spread: float
    frames: int


def _image_size(joints: np.ndarray) -> np.ndarray:
    xy = joints[..., :2] - joints[..., :2].mean(axis=-2, keepdims=True)
    return np.sqrt(np.square(xy).sum(axis=-1).mean(axis=-1))


def image_size_errors(views: Sequence[CameraSequence], lifted: Sequence[ArrayLike]) -> ImageSizeErrors:
    """The log ratio of the lifted shape's image-plane extent, with the true bone lengths, to the truth's.

    Per frame, the lifted root-relative 3D is rebuilt from its root along its own bone
    directions with the view's true bone lengths
    (:func:`~diverfollow.perception.pose_solver.with_bone_lengths`), and its RMS (x, y) extent
    about its joints' mean is set against the true pose's; frames with a non-finite output or a
    bone of zero lifted length are left out.

    Args:
        views: the validation sequences.
        lifted: per view, the lifter's (T, 16, ≥3) output on it; the first three channels are
            root-relative 3D (m, camera axes).

    Raises:
        ValueError: views and outputs that do not match.
    """
    if len(views) != len(lifted):
        raise ValueError(f"got {len(views)} views but {len(lifted)} lifter outputs")
    ratios: list[np.ndarray] = []
    for i, (view, output) in enumerate(zip(views, lifted, strict=True)):
        out = np.asarray(output, dtype=np.float64)
        if out.ndim != 3 or out.shape[:2] != (view.frames, view.joints_3d.shape[1]) or out.shape[2] < 3:
            raise ValueError(f"lifted[{i}] must have shape ({view.frames}, 16, 3 or more), got {out.shape}")
        pred, true = out[..., :3], view.joints_3d_root_relative
        usable = np.all(np.isfinite(pred), axis=(1, 2))
        usable[usable] = np.all(bone_lengths(pred[usable]) > 0.0, axis=-1)
        sized = with_bone_lengths(pred[usable], true[usable])
        ratios.append(np.log(_image_size(sized) / _image_size(true[usable])))
    values = np.concatenate(ratios) if ratios else np.empty(0)
    if not values.size:
        return ImageSizeErrors(math.nan, math.nan, 0)
    return ImageSizeErrors(float(values.mean()), float(values.std()), int(values.size))
