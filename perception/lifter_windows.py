"""Receptive-field windows of camera sequences: the torch Dataset that feeds VideoPose5CH training.

:class:`LifterWindows` cuts every frame of every
:class:`~diverfollow.perception.sequences.CameraSequence` into one training example: the
detector's 2D of the frames the lifter sees (normalised image coordinates), the frame's
root-relative 3D joints (m, OpenCV camera frame) and its clean refined 2D (DESIGN §2).
:func:`fill_missing_keypoints` fills the detector's missed joints as the streaming lifter
does at run time.

``--range-balance`` of the training command draws the windows so that every camera-to-diver
range bin has the same share: :attr:`LifterWindows.target_range_m` is each window's range,
:func:`range_bins` bins it (log-spaced, :data:`RANGE_BINS` bins between the
:data:`RANGE_BIN_QUANTILES` of the data), and :func:`range_balanced_draw` draws an equal number
of windows from each bin, without replacement.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch.utils.data import Dataset

from diverfollow.camera import normalise_pixels
from diverfollow.geometry import FloatArray
from diverfollow.perception.sequences import CameraSequence, check_joint_array
from diverfollow.skeleton import NUM_JOINTS, SPINE

__all__ = [
    "RANGE_BINS",
    "RANGE_BIN_QUANTILES",
    "LifterWindows",
    "RangeBins",
    "fill_missing_keypoints",
    "range_balanced_draw",
    "range_bins",
]

#: Range bins of ``--range-balance``, log-spaced: the image scale of the diver goes as 1 / range,
#: so equal log steps are equal steps of apparent size. Over the default training data (the 1–99 %
#: quantiles are 2.8–16.5 m after the depth augmentation; measured on 100 motions) 8 bins are each
#: 1.25× wide, about as wide as the eval's close band (2.64–3.50 m, 1.32×): each of the eval's bands
#: is about one bin (edges 2.78, 3.47, 4.34, 5.42, 6.78, 8.47, 10.59, 13.24, 16.55 m).
RANGE_BINS = 8
#: The outer edges are these quantiles of the windows' ranges, and the windows beyond them count
#: in the end bins: a few windows far outside the bulk (a diver passing the lagging camera) would
#: otherwise make near-empty end bins whose handful of windows were drawn again every epoch.
RANGE_BIN_QUANTILES = (0.01, 0.99)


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


class RangeBins(NamedTuple):
    """Camera-to-diver range bins of a set of windows (:func:`range_bins`).

    edges_m: (B + 1,) increasing bin edges (m); bin b is [edges_m[b], edges_m[b + 1]), and the
        first and last bins also hold the windows below and above the outer edges.
    bin_of: (N,) the bin of each window, 0 … B − 1.
    counts: (B,) windows per bin.
    """

    edges_m: FloatArray
    bin_of: NDArray[np.int64]
    counts: NDArray[np.int64]

    @property
    def shares(self) -> FloatArray:
        """(B,) share of the windows in each bin."""
        return self.counts / max(int(self.counts.sum()), 1)

    def drawn(self, indices: ArrayLike) -> NDArray[np.int64]:
        """(B,) how many of the windows ``indices`` fall in each bin."""
        return np.bincount(self.bin_of[np.asarray(indices, dtype=np.int64)], minlength=len(self.counts))

    def balanced_quotas(self, num_samples: int, generator: torch.Generator) -> NDArray[np.int64]:
        """(B,) windows to draw from each bin: ``num_samples`` shared equally among the bins with windows.

        A bin with fewer windows than its share gives all of them and the others share the rest
        equally; the few windows left over by the integer division go to bins drawn at random.

        Raises:
            ValueError: ``num_samples`` not in [1, windows].
        """
        total = int(self.counts.sum())
        if not (isinstance(num_samples, int) and 1 <= num_samples <= total):
            raise ValueError(f"num_samples must be an integer in [1, {total}] (the windows), got {num_samples!r}")
        quotas = np.zeros_like(self.counts)
        left = num_samples
        while left > 0:
            open_bins = np.flatnonzero(quotas < self.counts)
            share = left // len(open_bins)
            if share == 0:  # fewer left than open bins: one more each for `left` of them, drawn at random
                chosen = open_bins[torch.randperm(len(open_bins), generator=generator)[:left].numpy()]
                quotas[chosen] += 1
                break
            added = np.minimum(share, self.counts[open_bins] - quotas[open_bins])
            quotas[open_bins] += added
            left -= int(added.sum())
        return quotas


def range_bins(
    ranges_m: ArrayLike, bins: int = RANGE_BINS, quantiles: tuple[float, float] = RANGE_BIN_QUANTILES
) -> RangeBins:
    """Bin ranges (m) into ``bins`` log-spaced bins between their ``quantiles``.

    Raises:
        ValueError: no ranges, a range that is not finite and positive, or a bad ``bins`` or ``quantiles``.
    """
    r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
    if r.size == 0 or not (np.all(np.isfinite(r)) and np.all(r > 0.0)):
        raise ValueError("ranges_m must be at least one finite range > 0 (m)")
    if not (isinstance(bins, int) and bins >= 1):
        raise ValueError(f"bins must be an integer >= 1, got {bins!r}")
    low_q, high_q = quantiles
    if not 0.0 <= low_q < high_q <= 1.0:
        raise ValueError(f"quantiles must be (low, high) with 0 <= low < high <= 1, got {quantiles!r}")
    low, high = (float(q) for q in np.quantile(r, [low_q, high_q]))
    high = max(high, low * (1.0 + 1e-6))  # every window at one range: one narrow bin holds them all
    edges = np.geomspace(low, high, bins + 1)
    bin_of = np.searchsorted(edges[1:-1], r, side="right").astype(np.int64)
    return RangeBins(edges, bin_of, np.bincount(bin_of, minlength=bins).astype(np.int64))


def range_balanced_draw(bins: RangeBins, num_samples: int, generator: torch.Generator) -> torch.Tensor:
    """``num_samples`` distinct window indices with every range bin equally represented, in random order.

    Each bin gives its :meth:`RangeBins.balanced_quotas` of windows, drawn uniformly without
    replacement within the bin; the union is then shuffled. Drawing whole bins to quota, not
    window by window with weight 1 / (windows in its bin) as
    :class:`torch.utils.data.WeightedRandomSampler` does, keeps the shares exact: a weighted
    draw without replacement thins the small bins as it goes and leaves them short (measured:
    11.4–13.5 % instead of 12.5 % per bin, drawing 30 000 of 594 000 default-recipe windows),
    and :func:`torch.multinomial` refuses more than 2^24 windows. All draws come from ``generator``.
    """
    quotas = bins.balanced_quotas(num_samples, generator)
    members = np.argsort(bins.bin_of, kind="stable")  # window indices, bin by bin
    starts = np.concatenate([[0], np.cumsum(bins.counts)])
    chosen = [
        members[starts[b] + torch.randperm(int(bins.counts[b]), generator=generator)[:quota].numpy()]
        for b, quota in enumerate(quotas)
        if quota > 0
    ]
    picked = torch.from_numpy(np.concatenate(chosen))
    return picked[torch.randperm(len(picked), generator=generator)]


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
    entirely, so a stride > 1 thins the data at little cost). :attr:`target_range_m` is each
    item's range: the distance (m) of frame t's Spine joint from the camera centre, the
    range ‖t‖ of the eval's bands.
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
        ranges: list[FloatArray] = []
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
            ranges.append(np.linalg.norm(seq.joints_3d[::frame_stride, SPINE], axis=-1))
        self._index = np.array(index, dtype=np.int64)
        #: (N,) range of each item's target frame (m): its Spine joint's distance from the camera.
        self.target_range_m: FloatArray = np.concatenate(ranges)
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
