"""The keypoint detector's accuracy on a rendered dataset, through the frame-level path the env uses.

One path, shared by training's per-epoch validation (:func:`~diverfollow.perception.train_detector.validate`)
and the held-out evaluation command (:mod:`~diverfollow.perception.evaluate_detector`):

1. :func:`detect_dataset` runs a detector on every usable frame of a dataset
   (:func:`~diverfollow.perception.detector_dataset.usable_for_keypoints`: a diver box, ≥ 4
   visible joints, within the water's visibility range) with the full frame and the true
   diver box grown by ``box_expand`` about its centre, as a tracker's box would be
   (``detect_batch`` where the detector has it, else ``detect`` per frame), and keeps the
   detected and true joints, the visible and missing flags, the box and the range. With a
   crop orientation (:mod:`~diverfollow.perception.crop_orientation`) each frame is taken as
   the ``full`` mode takes a new track: the detector runs on the acquisition turns, the
   surest answer is kept, and the joints given are those of one more crop, levelled from it.
2. :func:`band_results` turns them into figures per range band (the eval's ``RANGE_BANDS_M``
   and all frames): PCK of the box diagonal over the visible joints (a joint reported
   missing counts as a miss), the mean pixel error of the found visible joints, and the
   missing rate; :func:`per_joint_pck` gives PCK per joint.

PCK@α (Andriluka et al., CVPR 2014, with the person box's diagonal as the reference length,
as the issue fixes it): a visible joint is a hit when it is found (not missing) and within
α × the true box's diagonal of its true pixel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.config import RANGE_BANDS_M
from diverfollow.perception.crop_orientation import CropOrientation, CropOrientationConfig
from diverfollow.perception.detector_dataset import (
    DatasetError,
    ShardFrame,
    ShardReader,
    usable_for_keypoints,
    visible_joints,
)
from diverfollow.perception.keypoint_detector import HeatmapKeypointDetector, KeypointDetection, KeypointDetector
from diverfollow.skeleton import JOINT_NAMES

__all__ = [
    "BANDS",
    "DEFAULT_BOX_EXPAND",
    "PCK_FRACTION",
    "BandResult",
    "DatasetDetections",
    "band_of",
    "band_results",
    "detect_dataset",
    "expand_box",
    "pck_hits",
    "per_category_pck",
    "per_joint_pck",
]

#: PCK threshold as a fraction of the person box's diagonal (the issue's metric).
PCK_FRACTION = 0.05
#: The range bands reported, then all frames (in or out of a band).
BANDS = ("close", "medium", "long", "all")
#: The validation box: the true box's sides scaled by this about its centre (a tracker's box).
DEFAULT_BOX_EXPAND = 1.1


class BandResult(NamedTuple):
    """Validation figures of one range band.

    frames: validation frames in the band; joints: visible joints among them.
    pck: share of visible joints found within 0.05 × the box diagonal (missing ones count as misses).
    mean_px: mean pixel error of the visible joints found (not missing).
    missing_rate: share of visible joints reported missing (confidence below the threshold).
    """

    frames: int
    joints: int
    pck: float
    mean_px: float
    missing_rate: float


class DatasetDetections(NamedTuple):
    """A detector's output on a dataset's usable frames, beside the truth (N frames, 16 joints).

    Attributes:
        frame_index: (N,) the frames' indices in the dataset.
        predicted_px, true_px: (N, 16, 2) detected and true joints (px).
        visible: (N, 16) the true joints the camera sees (in the image, not occluded).
        missing: (N, 16) joints the detector reported missing.
        box_px: (N, 4) the true person boxes (x0, y0, x1, y1), px.
        range_m: (N,) camera-to-Spine ranges (m).
        scene: (N,) per scene field of the frames' draws (``ShardFrame.scene``: categorical fields as
            codes into the manifest's ``categories``); fields some frame lacks are left out.
    """

    frame_index: NDArray[np.int64]
    predicted_px: NDArray[np.float64]
    true_px: NDArray[np.float64]
    visible: NDArray[np.bool_]
    missing: NDArray[np.bool_]
    box_px: NDArray[np.float64]
    range_m: NDArray[np.float64]
    scene: dict[str, NDArray[np.float64]] = {}  # a NamedTuple default: shared, never mutated

    def errors_px(self) -> NDArray[np.float64]:
        """(N, 16) pixel error of each visible joint found; NaN for the others."""
        error = np.linalg.norm(self.predicted_px - self.true_px, axis=-1)
        return np.where(self.visible & ~self.missing, error, np.nan)

    def hits(self, fraction: float = PCK_FRACTION) -> NDArray[np.bool_]:
        """(N, 16) PCK hits at ``fraction`` of the box diagonal (:func:`pck_hits`)."""
        return pck_hits(self.predicted_px, self.true_px, self.visible, self.missing, self.box_px, fraction)

    def rows(self, band: str) -> NDArray[np.bool_]:
        """(N,) the frames of ``band`` (one of :data:`BANDS`; "all": every frame)."""
        if band not in BANDS:
            raise ValueError(f"band must be one of {BANDS}, got {band!r}")
        return np.ones(len(self.range_m), bool) if band == "all" else band_of(self.range_m) == band


def pck_hits(
    predicted_px: NDArray[np.floating], true_px: NDArray[np.floating], visible: NDArray[np.bool_],
    missing: NDArray[np.bool_], box_px: NDArray[np.floating], fraction: float = PCK_FRACTION,
) -> NDArray[np.bool_]:  # fmt: skip
    """Per-joint PCK hits: visible, not missing, and within ``fraction`` × the box diagonal of the truth.

    Args:
        predicted_px, true_px: (N, 16, 2) joints (px).
        visible: (N, 16) the joints that count (the others are never hits).
        missing: (N, 16) joints the detector reported missing (never hits).
        box_px: (N, 4) the true person boxes (x0, y0, x1, y1), px.
        fraction: the threshold as a share of the box diagonal (0.05: PCK@0.05).

    Returns:
        (N, 16) bool; PCK = hits.sum() / visible.sum().
    """
    box = np.asarray(box_px, dtype=np.float64)
    diagonal = np.hypot(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])
    error = np.linalg.norm(np.asarray(predicted_px, np.float64) - np.asarray(true_px, np.float64), axis=-1)
    return np.asarray(visible, bool) & ~np.asarray(missing, bool) & (error <= fraction * diagonal[:, None])


def expand_box(box_px: NDArray[np.floating], factor: float) -> NDArray[np.float64]:
    """``box_px`` (…, 4) with its width and height scaled by ``factor`` about its centre."""
    box = np.asarray(box_px, dtype=np.float64)
    centre, half = 0.5 * (box[..., :2] + box[..., 2:]), 0.5 * factor * (box[..., 2:] - box[..., :2])
    return np.concatenate([centre - half, centre + half], axis=-1)


def band_of(range_m: NDArray[np.floating]) -> NDArray[np.str_]:
    """The eval's range band of each range (``RANGE_BANDS_M``), "" outside every band."""
    ranges = np.asarray(range_m, dtype=np.float64)
    names = np.full(ranges.shape, "", dtype=object)
    for name, (low, high) in RANGE_BANDS_M.items():
        names[(ranges >= low) & (ranges <= high)] = name
    return names.astype(str)


def _detect(
    detector: KeypointDetector, frames: Sequence[ShardFrame], boxes: Sequence[ArrayLike],
    orientation: CropOrientationConfig | None = None,
) -> list[KeypointDetection]:  # fmt: skip
    images = [f.image for f in frames]
    if orientation is not None and orientation.enabled and isinstance(detector, HeatmapKeypointDetector):
        return _detect_levelled(detector, images, boxes, orientation)
    batch = getattr(detector, "detect_batch", None)
    if batch is not None:
        detections: list[KeypointDetection] = batch(images, boxes)
        return detections
    return [detector.detect(image, box) for image, box in zip(images, boxes, strict=True)]


def _detect_levelled(
    detector: HeatmapKeypointDetector, images: Sequence[NDArray[np.uint8]], boxes: Sequence[ArrayLike],
    config: CropOrientationConfig,
) -> list[KeypointDetection]:  # fmt: skip
    """Each frame as a new track of the ``full`` mode: the surest acquisition turn, then a crop levelled from it."""
    orientations = [CropOrientation(config) for _ in images]
    turns = orientations[0].candidates(new_track=True)
    tried = detector.detect_batch([i for i in images for _ in turns], [b for b in boxes for _ in turns],
                                  turns * len(images))  # fmt: skip
    levelled = []
    for k, orientation in enumerate(orientations):
        options = tried[k * len(turns) : (k + 1) * len(turns)]
        best = orientation.choose(options)
        levelled.append(orientation.update(options[best], turns[best]))
    return detector.detect_batch(images, boxes, levelled)


def detect_dataset(
    detector: KeypointDetector, reader: ShardReader, *, box_expand: float = DEFAULT_BOX_EXPAND, batch_size: int = 32,
    orientation: CropOrientationConfig | None = None,
) -> DatasetDetections:
    """Run ``detector`` on ``reader``'s usable frames (module docstring, step 1); ``orientation``: levelled crops.

    Raises:
        ValueError: ``box_expand`` not a positive number or ``batch_size`` below 1.
        DatasetError: an unreadable dataset, or one without a usable frame.
    """
    if not (isinstance(box_expand, (int, float)) and math.isfinite(box_expand) and box_expand > 0):
        raise ValueError(f"box_expand must be a positive number, got {box_expand!r}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    index: list[int] = []
    predicted, truth, visible, missing, boxes, ranges = [], [], [], [], [], []
    scenes: list[dict[str, float]] = []

    def run(chunk: list[ShardFrame]) -> None:
        found = _detect(detector, chunk, [expand_box(f.box_px, box_expand) for f in chunk], orientation)
        for frame, detection in zip(chunk, found, strict=True):
            seen = visible_joints(frame.in_image, frame.occluded)
            index.append(frame.frame_index)
            predicted.append(np.asarray(detection.keypoints_px, np.float64))
            truth.append(np.asarray(frame.joints_px, np.float64))
            visible.append(seen)
            missing.append(np.asarray(detection.missing, bool) & seen)
            boxes.append(np.asarray(frame.box_px, np.float64))
            ranges.append(frame.range_m)
            scenes.append(frame.scene)

    chunk: list[ShardFrame] = []
    for frame in reader.frames():
        if usable_for_keypoints(frame.box_px, frame.in_image, frame.occluded, frame.range_m,
                                frame.visibility_range_m):  # fmt: skip
            chunk.append(frame)
        if len(chunk) == batch_size:
            run(chunk)
            chunk = []
    if chunk:
        run(chunk)
    if not index:
        raise DatasetError(f"dataset {str(reader.folder)!r}: no validation frame is usable (a diver box, "
                           "enough visible joints, within the visibility range)")  # fmt: skip
    fields = set.intersection(*(set(scene) for scene in scenes))
    return DatasetDetections(
        np.array(index, np.int64), np.stack(predicted), np.stack(truth), np.stack(visible), np.stack(missing),
        np.stack(boxes), np.array(ranges, np.float64),
        {field: np.array([scene[field] for scene in scenes], np.float64) for field in sorted(fields)},
    )  # fmt: skip


def band_results(detections: DatasetDetections, fraction: float = PCK_FRACTION) -> dict[str, BandResult]:
    """PCK at ``fraction``, mean pixel error and missing rate per band of :data:`BANDS` (module docstring, step 2).

    A band without a visible joint has NaN figures.
    """
    hit, error = detections.hits(fraction), detections.errors_px()
    results = {}
    for band in BANDS:
        rows = detections.rows(band)
        joints = int(detections.visible[rows].sum())
        found = error[rows][np.isfinite(error[rows])]
        results[band] = BandResult(
            int(rows.sum()), joints, float(hit[rows].sum() / joints) if joints else math.nan,
            float(found.mean()) if found.size else math.nan,
            float(detections.missing[rows].sum() / joints) if joints else math.nan,
        )  # fmt: skip
    return results


def per_joint_pck(detections: DatasetDetections, band: str = "all", fraction: float = PCK_FRACTION) -> dict[str, Any]:
    """PCK at ``fraction`` of each joint (by name, Human3.6M order) over ``band``'s frames; NaN where never visible."""
    rows = detections.rows(band)
    hits = detections.hits(fraction)[rows].sum(axis=0)
    counts = detections.visible[rows].sum(axis=0)
    return {name: float(h / n) if n else math.nan for name, h, n in zip(JOINT_NAMES, hits, counts, strict=True)}


def per_category_pck(
    detections: DatasetDetections, field: str, names: Sequence[str], fraction: float = PCK_FRACTION
) -> dict[str, dict[str, float | int]]:
    """PCK at ``fraction`` over all frames, per category of the scene field ``field`` (e.g. behaviour).

    ``names`` are the field's categories in code order (the manifest's ``categories[field]``).
    Returns ``{name: {"frames", "joints", "pck"}}`` for the categories that occur (PCK NaN without a
    visible joint). Raises ValueError when the detections have no such field.
    """
    if field not in detections.scene:
        raise ValueError(f"the detections have no scene field {field!r} (they have {sorted(detections.scene)})")
    codes = detections.scene[field]
    hits, visible = detections.hits(fraction).sum(axis=1), detections.visible.sum(axis=1)
    results: dict[str, dict[str, float | int]] = {}
    for code, name in enumerate(names):
        rows = codes == code
        if rows.any():
            joints = int(visible[rows].sum())
            results[name] = {"frames": int(rows.sum()), "joints": joints,
                             "pck": float(hits[rows].sum() / joints) if joints else math.nan}  # fmt: skip
    return results
