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
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from diverfollow.geometry import FloatArray
from diverfollow.perception.detector_data import FORMAT_VERSION, MANIFEST, shard_path
from diverfollow.skeleton import JOINT_NAMES

__all__ = [
    "MIN_VISIBLE_JOINTS",
    "DatasetError",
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
