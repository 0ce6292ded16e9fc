"""Reading detector datasets (:mod:`~diverfollow.perception.detector_data` shards) into training samples.

Two layers:

* :class:`ShardReader` — a dataset folder (``manifest.json`` + ``shard_*.npz``) read shard
  by shard: :meth:`ShardReader.frames` yields every frame's image and labels
  (:class:`ShardFrame`), in frame-index order, one shard in memory at a time. Any module
  that needs the full frames (validation through the frame-level detector, a localiser's
  boxes) reads datasets through it.
* :class:`KeypointCrops` — the frames usable for keypoint training (:func:`usable_for_keypoints`),
  each kept in memory as a square uint8 region around the diver (``store_margin`` × the
  box's longer side, resized to ``store_size`` px; 160×160 is 77 kB against 0.9 MB for the
  640×480 frame) with the exact :class:`~diverfollow.perception.heatmap_decoding.CropTransform`
  that cut it, and :meth:`KeypointCrops.batch`, which draws a seeded, augmented batch of
  network crops and their heatmap targets. The augmentation is one affine map from the
  stored region to the network crop, composed from the image→crop transform the
  detector uses at run time (:meth:`CropTransform.from_box` with its margin, plus scale,
  rotation, translation jitter and a mirror), so the labels move with the pixels exactly.

Targets and weights (:meth:`KeypointCrops.batch`): an unbiased Gaussian at the joint's exact
sub-pixel heatmap location for every joint inside the crop; per joint a weight of

* 1 for a visible joint (in the image, not occluded);
* ``occluded_weight`` (default 0.5) for a joint in the image but hidden by another part of
  the diver: its place follows from the body, so the net is taught it (as COCO labels and
  HRNet train occluded joints), but less firmly than what it can see;
* 0 for a joint outside the image or outside the crop (or behind the camera): nothing in
  the pixels says where it is, so the loss says nothing about its heatmap.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from diverfollow.geometry import FloatArray
from diverfollow.perception.detector_data import FORMAT_VERSION, MANIFEST, shard_path
from diverfollow.perception.detector_net import HEATMAP_STRIDE
from diverfollow.perception.heatmap_decoding import (
    DEFAULT_MARGIN,
    DEFAULT_SIGMA,
    CropTransform,
    crop_to_heatmap,
    gaussian_heatmaps,
)
from diverfollow.skeleton import FLIP_PERMUTATION, JOINT_NAMES, NUM_JOINTS

__all__ = [
    "MIN_VISIBLE_JOINTS",
    "Augmentation",
    "DatasetError",
    "KeypointBatch",
    "KeypointCrops",
    "ShardFrame",
    "ShardReader",
    "usable_for_keypoints",
    "visible_joints",
]

#: A frame with fewer visible joints than this is not used for keypoint training or validation.
MIN_VISIBLE_JOINTS = 4


class DatasetError(ValueError):
    """A dataset folder that cannot be read: one line naming the folder and the problem."""


class ShardFrame(NamedTuple):
    """One labelled frame of a dataset (the labels as :mod:`~diverfollow.perception.detector_data` defines them).

    Attributes:
        frame_index: the frame's index in its dataset.
        image: (H, W, 3) uint8 RGB onboard frame.
        joints_px: (16, 2) projected joints (px, OpenCV convention); NaN behind the camera.
        in_image: (16,) the joint projects inside the image.
        occluded: (16,) another part of the diver hides the joint.
        box_px: (4,) tight box of the diver's pixels (x0, y0, x1, y1), pixel edges; NaN if none.
        diver_pixels: rendered diver pixels.
        range_m: camera-to-Spine distance (m).
        visibility_range_m: the water's visibility range (m).
        scene: the frame's scene draw as codes (``scene_<field>`` without the prefix;
            categorical fields as indices into the manifest's ``categories``).
    """

    frame_index: int
    image: NDArray[np.uint8]
    joints_px: FloatArray
    in_image: NDArray[np.bool_]
    occluded: NDArray[np.bool_]
    box_px: FloatArray
    diver_pixels: int
    range_m: float
    visibility_range_m: float
    scene: dict[str, float]


def visible_joints(in_image: NDArray[np.bool_], occluded: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """(…, 16) joints the camera sees: inside the image and not occluded."""
    return np.asarray(in_image, dtype=bool) & ~np.asarray(occluded, dtype=bool)


def usable_for_keypoints(
    box_px: FloatArray, in_image: NDArray[np.bool_], occluded: NDArray[np.bool_], range_m: float,
    visibility_range_m: float, min_visible: int = MIN_VISIBLE_JOINTS,
) -> bool:  # fmt: skip
    """Whether a frame can teach (or test) keypoints: a diver box, ``min_visible`` visible joints,
    and the diver nearer than the water's visibility range (beyond it the water hides the diver)."""
    box = np.asarray(box_px, dtype=np.float64)
    return bool(
        np.all(np.isfinite(box)) and box[2] > box[0] and box[3] > box[1]
        and int(visible_joints(in_image, occluded).sum()) >= min_visible and range_m <= visibility_range_m
    )  # fmt: skip


class ShardReader:
    """A detector dataset folder, read shard by shard.

    Args:
        folder: the folder ``make_detector_data --out`` wrote.
        max_frames: read at most this many frames (the first ones); 0: all.

    Raises:
        DatasetError: no such folder, no or unreadable manifest, another format version,
            another joint order, or a shard the manifest lists that is missing.
    """

    def __init__(self, folder: str | Path, max_frames: int = 0) -> None:
        self.folder = Path(folder)
        where = f"dataset {str(self.folder)!r}"
        if not self.folder.is_dir():
            raise DatasetError(f"{where}: no such folder (make_detector_data writes one)")
        try:
            manifest = json.loads((self.folder / MANIFEST).read_text())
            options = manifest["options"]
            version = manifest["format_version"]
            shards = int(manifest["shards"])
            joints = manifest["joint_names"]
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise DatasetError(f"{where}: {MANIFEST} is missing or unreadable ({error})") from None
        if version != FORMAT_VERSION:
            raise DatasetError(f"{where}: format_version {version!r}, this code reads {FORMAT_VERSION}")
        if list(joints) != list(JOINT_NAMES):
            raise DatasetError(f"{where}: joint order {joints!r} is not the Human3.6M 16-joint order")
        if not (isinstance(max_frames, int) and max_frames >= 0):
            raise DatasetError(f"{where}: max_frames must be an integer >= 0, got {max_frames!r}")
        self.manifest: dict[str, Any] = manifest
        self.options: dict[str, Any] = dict(options)
        self.shard_size = int(options["shard_size"])
        total = int(options["frames"])
        self.frames_total = min(total, max_frames) if max_frames else total
        self.shards = [s for s in range(shards) if s * self.shard_size < self.frames_total]
        missing = [s for s in self.shards if not shard_path(self.folder, s).is_file()]
        if missing:
            first = shard_path(self.folder, missing[0]).name
            raise DatasetError(
                f"{where}: {len(missing)} of its {shards} shards are missing (first: {first}); "
                "finish it by rerunning the make_detector_data command in its manifest"
            )

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the frames (px)."""
        return int(self.options["width"]), int(self.options["height"])

    def describe(self) -> dict[str, Any]:
        """What a model card says about the dataset: folder, seed, frames read, size, command."""
        return {
            "folder": str(self.folder), "seed": self.options.get("seed"), "frames": self.frames_total,
            "frames_in_dataset": self.options.get("frames"), "width": self.image_size[0], "height": self.image_size[1],
            "range_m": [self.options.get("range_min_m"), self.options.get("range_max_m")],
            "command": self.manifest.get("command", ""),
        }  # fmt: skip

    def shard_arrays(self, shard: int, *, images: bool = True) -> dict[str, np.ndarray]:
        """The label arrays of shard ``shard`` (and its images unless ``images`` is False), cut to ``frames_total``.

        Raises:
            DatasetError: an unreadable or incomplete shard file.
        """
        path = shard_path(self.folder, shard)
        stop = min(self.shard_size, self.frames_total - shard * self.shard_size)
        try:
            with np.load(path, allow_pickle=False) as archive:
                names = [n for n in archive.files if images or n != "images"]
                arrays = {name: archive[name][:stop] for name in names}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as error:
            raise DatasetError(f"dataset {str(self.folder)!r}: shard {path.name} is unreadable ({error}); "
                               "delete it and rerun the make_detector_data command to redo it") from None  # fmt: skip
        first = shard * self.shard_size
        expected = np.arange(first, first + stop, dtype=np.int64)
        if "frame_index" not in arrays or not np.array_equal(arrays["frame_index"], expected):
            raise DatasetError(f"dataset {str(self.folder)!r}: shard {path.name} does not hold frames "
                               f"{first}-{first + stop - 1}")  # fmt: skip
        return arrays

    def frames(self) -> Iterator[ShardFrame]:
        """Every frame with its labels, in index order (one shard in memory at a time)."""
        for shard in self.shards:
            arrays = self.shard_arrays(shard)
            scene_keys = [k for k in arrays if k.startswith("scene_")]
            for i in range(len(arrays["frame_index"])):
                yield ShardFrame(
                    int(arrays["frame_index"][i]), arrays["images"][i], arrays["joints_px"][i].astype(np.float64),
                    arrays["in_image"][i], arrays["occluded"][i], arrays["box_px"][i].astype(np.float64),
                    int(arrays["diver_pixels"][i]), float(arrays["range_m"][i]),
                    float(arrays["visibility_range_m"][i]),
                    {k[len("scene_"):]: float(arrays[k][i]) for k in scene_keys},
                )  # fmt: skip

    def __len__(self) -> int:
        return self.frames_total


@dataclass(frozen=True)
class Augmentation:
    """Random changes drawn per training sample (all uniform; zero turns one off).

    Attributes:
        scale: relative change of the crop side, U(1 − scale, 1 + scale) (0.25: ±25 %).
        rotation_deg: rotation of the crop about the box centre, U(−r, r) degrees.
        translation: shift of the crop centre on each axis, U(−t, t) × the box's longer side.
        flip_probability: chance of a left-right mirror (joints swapped by ``FLIP_PERMUTATION``).
        brightness: added intensity, U(−b, b) × 255.
        contrast: intensity scaled about the crop's mean by U(1 − c, 1 + c).
        colour: each channel scaled by U(1 − k, 1 + k) (a water colour cast).
    """

    scale: float = 0.25
    rotation_deg: float = 30.0
    translation: float = 0.1
    flip_probability: float = 0.5
    brightness: float = 0.15
    contrast: float = 0.25
    colour: float = 0.1

    def __post_init__(self) -> None:
        for name in ("scale", "translation", "brightness", "contrast", "colour"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value < 1.0):
                raise ValueError(f"augmentation {name} must be in [0, 1), got {value!r}")
        if not (math.isfinite(self.rotation_deg) and 0.0 <= self.rotation_deg <= 180.0):
            raise ValueError(f"augmentation rotation_deg must be in [0, 180] degrees, got {self.rotation_deg!r}")
        if not (0.0 <= self.flip_probability <= 1.0):
            raise ValueError(f"augmentation flip_probability must be in [0, 1], got {self.flip_probability!r}")

    @classmethod
    def none(cls) -> Augmentation:
        """No change: the crop the detector cuts at run time from the true box."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class KeypointBatch(NamedTuple):
    """A training batch.

    Attributes:
        crops: (B, S, S, 3) uint8 RGB network crops (``normalise_crops`` makes the input).
        heatmaps: (B, 16, S/4, S/4) float32 Gaussian targets.
        weights: (B, 16) float32 per-joint loss weights (module docstring).
        keypoints_crop: (B, 16, 2) the joints in crop pixels (NaN behind the camera).
        indices: (B,) the samples' indices in the :class:`KeypointCrops`.
    """

    crops: NDArray[np.uint8]
    heatmaps: NDArray[np.float32]
    weights: NDArray[np.float32]
    keypoints_crop: FloatArray
    indices: NDArray[np.intp]


def _homogeneous(matrix: FloatArray) -> FloatArray:
    return np.vstack([matrix, [0.0, 0.0, 1.0]])


class KeypointCrops:
    """The keypoint-training frames of a dataset, held in memory as stored regions (module docstring).

    Args:
        reader: the dataset, or several read in order as one set (a general set and one that
            adds hard cases, say).
        input_size: side of the network crop (px).
        margin: the network crop's side over the box's longer side (the detector's, at run time).
        store_size: side of each stored region (px).
        store_margin: the stored region's side over the box's longer side; larger than
            ``margin`` so that zooming out, turning and shifting stay inside it.
        sigma: the targets' Gaussian standard deviation (heatmap px).
        occluded_weight: loss weight of an occluded joint inside the image.
        min_visible: fewest visible joints for a frame to be kept.

    Attributes:
        skipped: frames left out, by reason ("no diver box", "too few visible joints",
            "beyond the visibility range"); a frame counts under its first reason.
        frame_index, range_m: (N,) of the kept frames (``frame_index`` within its dataset).
        dataset: (N,) which of the readers each kept frame came from (0 for a single reader).
        frames_read: frames read from all the readers.
    """

    def __init__(
        self,
        reader: ShardReader | Sequence[ShardReader],
        *,
        input_size: int = 128,
        margin: float = DEFAULT_MARGIN,
        store_size: int = 160,
        store_margin: float = 1.5,
        sigma: float = DEFAULT_SIGMA,
        occluded_weight: float = 0.5,
        min_visible: int = MIN_VISIBLE_JOINTS,
    ) -> None:
        if not (0.0 <= occluded_weight <= 1.0):
            raise ValueError(f"occluded_weight must be in [0, 1], got {occluded_weight!r}")
        if not (store_margin >= margin >= 1.0):
            raise ValueError(f"store_margin ({store_margin!r}) must be >= margin ({margin!r}) >= 1")
        if input_size % HEATMAP_STRIDE:
            raise ValueError(f"input_size must be a multiple of {HEATMAP_STRIDE} px, got {input_size!r}")
        self.input_size, self.margin, self.sigma = int(input_size), float(margin), float(sigma)
        self.store_size, self.store_margin = int(store_size), float(store_margin)
        self.occluded_weight = float(occluded_weight)
        self.heatmap_size = self.input_size // HEATMAP_STRIDE
        self.skipped = {"no diver box": 0, "too few visible joints": 0, "beyond the visibility range": 0}
        readers = [reader] if isinstance(reader, ShardReader) else list(reader)
        if not readers:
            raise ValueError("KeypointCrops needs at least one dataset reader")
        regions, matrices, joints, in_image, occluded, boxes, index, ranges = [], [], [], [], [], [], [], []
        dataset: list[int] = []
        for number, frame in ((n, f) for n, one in enumerate(readers) for f in one.frames()):
            box = frame.box_px
            if not (np.all(np.isfinite(box)) and box[2] > box[0] and box[3] > box[1]):
                self.skipped["no diver box"] += 1
            elif int(visible_joints(frame.in_image, frame.occluded).sum()) < min_visible:
                self.skipped["too few visible joints"] += 1
            elif frame.range_m > frame.visibility_range_m:
                self.skipped["beyond the visibility range"] += 1
            else:
                store = CropTransform.from_box(box, self.store_size, margin=self.store_margin)
                regions.append(store.crop(frame.image))
                matrices.append(store.matrix)
                joints.append(frame.joints_px)
                in_image.append(frame.in_image)
                occluded.append(frame.occluded)
                boxes.append(box)
                index.append(frame.frame_index)
                ranges.append(frame.range_m)
                dataset.append(number)
        self.frames_read = sum(len(one) for one in readers)
        if not regions:
            folders = ", ".join(repr(str(one.folder)) for one in readers)
            raise DatasetError(f"dataset {folders}: no frame is usable for keypoint training "
                               f"(of {self.frames_read}: {self.skipped})")  # fmt: skip
        self.regions = np.stack(regions)
        self.region_matrices = np.stack(matrices)
        self.joints_px = np.stack(joints)
        self.in_image = np.stack(in_image)
        self.occluded = np.stack(occluded)
        self.boxes_px = np.stack(boxes)
        self.frame_index = np.asarray(index, dtype=np.int64)
        self.range_m = np.asarray(ranges, dtype=np.float64)
        self.dataset = np.asarray(dataset, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.regions)

    def batch(self, indices: NDArray[np.intp], rng: np.random.Generator, augmentation: Augmentation) -> KeypointBatch:
        """Crops and targets of samples ``indices``, augmented with draws from ``rng`` (same draws, same batch)."""
        indices = np.asarray(indices, dtype=np.intp)
        size, n = self.input_size, len(indices)
        crops = np.empty((n, size, size, 3), dtype=np.uint8)
        points = np.empty((n, NUM_JOINTS, 2))
        weights = np.empty((n, NUM_JOINTS), dtype=np.float32)
        flip = np.array([[-1.0, 0.0, size - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # mirror about the crop centre
        permutation = np.asarray(FLIP_PERMUTATION)
        a = augmentation
        for row, i in enumerate(indices):
            draw = rng.uniform(-1.0, 1.0, size=8)
            box = self.boxes_px[i]
            shift = draw[2:4] * a.translation * float(max(box[2] - box[0], box[3] - box[1]))
            to_crop = CropTransform.from_box(
                box + np.tile(shift, 2), size, margin=self.margin, rotation_rad=math.radians(draw[1] * a.rotation_deg),
                scale=1.0 + draw[0] * a.scale,
            ).matrix  # fmt: skip
            image_to_crop = _homogeneous(to_crop)
            mirrored = rng.uniform() < a.flip_probability
            if mirrored:
                image_to_crop = flip @ image_to_crop
            region_to_crop = image_to_crop @ np.linalg.inv(_homogeneous(self.region_matrices[i]))
            crop = cv2.warpAffine(
                self.regions[i], region_to_crop[:2], (size, size), flags=cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=0,
            ).astype(np.float32)  # fmt: skip
            mean = crop.mean()
            contrasted = (crop - mean) * (1.0 + draw[7] * a.contrast) + mean
            offset = rng.uniform(-1.0, 1.0) * a.brightness * 255.0
            crops[row] = np.clip(contrasted * (1.0 + draw[4:7] * a.colour) + offset, 0, 255).round()
            joints = self.joints_px[i] @ image_to_crop[:2, :2].T + image_to_crop[:2, 2]
            weight = np.where(
                visible_joints(self.in_image[i], self.occluded[i]), 1.0,
                np.where(self.in_image[i], self.occluded_weight, 0.0),
            )  # fmt: skip
            if mirrored:
                joints, weight = joints[permutation], weight[permutation]
            points[row], weights[row] = joints, weight
        hm = crop_to_heatmap(points, HEATMAP_STRIDE)
        inside = np.all(np.isfinite(hm) & (hm >= -0.5) & (hm <= self.heatmap_size - 0.5), axis=-1)
        weights *= inside
        heatmaps = gaussian_heatmaps(hm, self.heatmap_size, self.sigma, visible=weights > 0)
        return KeypointBatch(crops, heatmaps, weights, points, indices)

    def epoch_order(self, rng: np.random.Generator, samples: int = 0) -> NDArray[np.intp]:
        """The sample order of one epoch: a permutation of every sample, or the first ``samples`` of one."""
        order = rng.permutation(len(self))
        return order[:samples] if samples else order
