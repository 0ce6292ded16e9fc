"""Receptive-field windows of camera sequences: the torch Dataset that feeds VideoPose5CH training.

:class:`LifterWindows` cuts every frame of every
:class:`~diverfollow.perception.sequences.CameraSequence` into one training example: the
detector's 2D of the frames the lifter sees (normalised image coordinates), the frame's
root-relative 3D joints (m, OpenCV camera frame) and its clean refined 2D (DESIGN §2).
:func:`fill_missing_keypoints` fills the detector's missed joints as the streaming lifter
does at run time.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch.utils.data import Dataset

from diverfollow.camera import normalise_pixels
from diverfollow.geometry import FloatArray
from diverfollow.perception.sequences import CameraSequence, check_joint_array
from diverfollow.skeleton import NUM_JOINTS

__all__ = ["LifterWindows", "fill_missing_keypoints"]


def fill_missing_keypoints(keypoints_2d: ArrayLike) -> FloatArray:
    """Replace NaN joints (T, 16, 2) for the lifter, which takes no missing values.

    Each joint holds its last detection (as the streaming lifter holds a missed frame);
    before its first detection it takes that first detection; a joint never detected in
    the sequence sits at the mean of the frame's detected joints; a frame with no
    detection at all takes the previous (else next) filled frame; an all-NaN sequence is 0.
    """
    k = check_joint_array("keypoints_2d", keypoints_2d, 2).copy()
    T = k.shape[0]
    valid = np.isfinite(k).all(axis=-1)  # (T, 16)
    idx = np.where(valid, np.arange(T)[:, None], -1)
    np.maximum.accumulate(idx, axis=0, out=idx)  # last valid frame index at or before t
    first = np.where(valid.any(axis=0), valid.argmax(axis=0), -1)
    idx = np.where(idx < 0, first[None, :], idx)
    joint = np.arange(NUM_JOINTS)[None, :]
    filled = np.where((idx >= 0)[..., None], k[np.maximum(idx, 0), joint], np.nan)
    frame_any = np.asarray(np.isfinite(filled).all(axis=-1))
    with np.errstate(invalid="ignore"):
        counts = frame_any.sum(axis=1)
        mean = np.where(frame_any[..., None], filled, 0.0).sum(axis=1) / np.maximum(counts, 1)[:, None]
    has = counts > 0
    if has.any():
        fidx = np.where(has, np.arange(T), -1)
        fidx = np.maximum.accumulate(fidx)
        fidx = np.where(fidx < 0, int(np.argmax(has)), fidx)
        mean = mean[fidx]
    else:
        mean = np.zeros((T, 2))
    return np.where(frame_any[..., None], filled, mean[:, None, :])


class LifterWindows(Dataset):
    """Receptive-field windows of :class:`CameraSequence` for VideoPose5CH training.

    Item i is one frame t of one sequence:

    * input (RF, 16, 2) float32 — the detector's 2D of frames t − RF + 1 … t (causal) or
      t − (RF − 1)/2 … t + (RF − 1)/2 (``causal=False``), in normalised image coordinates
      ((u − cx)/fx, (v − cy)/fy); frames before the start (after the end) repeat the first
      (last) frame, as :func:`~diverfollow.perception.lifter.pad_edges` pads at test time; missing joints filled by
      :func:`fill_missing_keypoints`;
    * target 3D (16, 3) float32 — camera-frame joints of frame t minus its Hip joint (m);
    * target refined 2D (16, 2) float32 — the clean projection of frame t's camera-frame
      3D, in normalised image coordinates (X/Z, Y/Z): jitter-free, as DESIGN §2 says.

    ``frame_stride`` keeps every n-th target frame (neighbouring windows overlap almost
    entirely, so a stride > 1 thins the data at little cost).
    """

    def __init__(
        self,
        sequences: Sequence[CameraSequence],
        receptive_field: int = 243,
        causal: bool = True,
        frame_stride: int = 1,
    ) -> None:
        if not (isinstance(receptive_field, int) and receptive_field >= 1 and receptive_field % 2 == 1):
            raise ValueError(f"receptive_field must be an odd integer >= 1 (frames), got {receptive_field!r}")
        if not (isinstance(frame_stride, int) and frame_stride >= 1):
            raise ValueError(f"frame_stride must be an integer >= 1, got {frame_stride!r}")
        if len(sequences) == 0:
            raise ValueError("sequences must hold at least one CameraSequence")
        self.receptive_field = receptive_field
        self.causal = causal
        self._inputs: list[NDArray[np.float32]] = []
        self._targets_3d: list[NDArray[np.float32]] = []
        self._targets_2d: list[NDArray[np.float32]] = []
        index: list[tuple[int, int]] = []
        for s, seq in enumerate(sequences):
            K = seq.intrinsics
            kp = fill_missing_keypoints(seq.keypoints_2d)
            norm = normalise_pixels(kp, K)
            z = seq.joints_3d[..., 2]
            if not (z > 1e-6).all():
                raise ValueError(
                    f"sequences[{s}] ({seq.action!r} view {seq.view}) has joints at or behind the camera plane"
                )
            self._inputs.append(norm.astype(np.float32))
            self._targets_3d.append(seq.joints_3d_root_relative.astype(np.float32))
            self._targets_2d.append((seq.joints_3d[..., :2] / z[..., None]).astype(np.float32))
            index.extend((s, t) for t in range(0, seq.frames, frame_stride))
        self._index = np.array(index, dtype=np.int64)
        offset = np.arange(receptive_field)
        self._offsets = offset - (receptive_field - 1) if causal else offset - (receptive_field - 1) // 2

    def __len__(self) -> int:
        return int(self._index.shape[0])

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s, t = self._index[i]
        seq = self._inputs[s]
        frames = np.clip(t + self._offsets, 0, seq.shape[0] - 1)
        return (
            torch.from_numpy(seq[frames]),
            torch.from_numpy(self._targets_3d[s][t]),
            torch.from_numpy(self._targets_2d[s][t]),
        )
