"""Test doubles of the heatmap detector: a "network" that draws each crop's heatmaps from that crop's transform.

They check the crop plumbing (boxes cut, crops turned, peaks decoded and mapped back to the frame) without a
network: a subclass says what to draw for each crop (:meth:`CropDrawingDetector.draw`), usually the true joints
seen through the crop's transform.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.perception.heatmap_decoding import CropTransform
from diverfollow.perception.keypoint_detector import HeatmapKeypointDetector
from diverfollow.skeleton import LHIP, LSHOULDER, RHIP, RSHOULDER


class CropDrawingDetector(HeatmapKeypointDetector):
    """A :class:`HeatmapKeypointDetector` whose heatmaps of a batch are :meth:`draw` of each crop's transform.

    ``transforms`` keeps every crop's transform in the order cut (the last ``len(crops)`` are the batch's).
    """

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        self.transforms: list[CropTransform] = []

    def transform_for(
        self, frame_shape: tuple[int, ...], box_px: ArrayLike | None, rotation_rad: float = 0.0
    ) -> CropTransform:
        self.transforms.append(super().transform_for(frame_shape, box_px, rotation_rad))
        return self.transforms[-1]

    def heatmaps(self, crops: NDArray[np.float32]) -> NDArray[np.float32]:
        batch = self.transforms[-len(crops) :]
        return np.stack([self.draw(index, transform) for index, transform in enumerate(batch)]).astype(np.float32)

    def draw(self, index: int, transform: CropTransform) -> NDArray[np.floating]:
        """(16, S/stride, S/stride) heatmaps of the batch's crop ``index``, cut by ``transform``."""
        raise NotImplementedError


def levelness(crop_points: NDArray[np.floating]) -> float:
    """1 when the diver's left-right vector is level in the crop with his left on its left, 0 when turned over."""
    side = 0.5 * (crop_points[LSHOULDER] - crop_points[RSHOULDER] + crop_points[LHIP] - crop_points[RHIP])
    return float(0.5 * (1.0 - np.cos(np.arctan2(side[1], side[0]))))
