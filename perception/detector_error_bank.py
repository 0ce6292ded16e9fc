"""The learned detector's own recorded errors, replayed: ``synthetic``'s detector noise by example.

The parametric model (:mod:`~diverfollow.perception.detector_noise`) draws each joint's
error on its own, at rates fitted per joint and per view. The learned detector's errors
are not independent: its left/right pairs fail together (knees and ankles both swapped or
collapsed 2.9× as often as the product of their shares), and it fails on the views where
the lifter is weakest (rolled, end-on, legs towards the camera), so a `synthetic` stack
fed the fitted model stays below `full`'s pose errors however its rates are fitted
(``docs/benchmarks.md``, 2026-12-23). A :class:`DetectorErrorBank` keeps the detector's
whole-frame error patterns instead, recorded in `full`-mode episodes
(``python -m diverfollow.calibrate_detector --bank``), and
:class:`ReplayedDetectorNoise` lays them on the true joints of another frame of a like view
and posture.

**A recorded error.** Each camera frame of the records on which the detector ran gives,
per joint, the true joint its detection landed on — its own, or another whose true position
is nearer than :data:`ANCHOR_RATIO` times the distance to its own (a left knee found on
the right knee, a wrist on the head) — and the offset from that joint (px), turned into the
diver's image axes (rotated by minus the image angle of his Hip → Thorax line, the view
bin's roll) and divided by the frame's apparent size L_t (the mean image length of the 8
limbs, :meth:`~diverfollow.perception.detector_noise.DetectorNoiseModel.apparent_size_px`);
a joint the detector reported missing is NaN; a joint outside the image has no recorded
error (``recorded`` False). The angle of the landed-on joint's bone (from its
:data:`~diverfollow.perception.detector_noise.BIAS_REFERENCE` joint to it, in the diver's
image axes) is kept beside it (NaN where the bone is shorter than
``detector_noise_fit.BIAS_MIN_BONE`` · L_t in the image): laid on another frame, the offset
is also turned by the change of that bone's angle, so that an error along the limb stays
along it.

**Its view cell.** Frames are grouped by the diver's range (below 4 m, 4–7.5 m, beyond: the
image's pixels limit the detector far away), by which side of him the camera sees (his right
hip and shoulder on the image's left of his spine, seen from the front, or on its right, from
behind: a left/right swap or collapse moves a joint towards its partner, which lies on the
other side in the other view, so an error pattern of one view replayed on the other would
widen the body instead), by how foreshortened he looks — q = L_t · range / image width, which
is about 0.2 for an adult seen side-on at any range and drops as his limbs turn towards the
camera (edges :data:`SHAPE_EDGES`; measured on the shipped detector's records, q below 0.12
gave gross errors, over half a limb, on 30 % of the visible joints, q above 0.18 on 2–4 %) —
by the roll bin of :data:`~diverfollow.perception.detector_noise.ROLL_BIN_EDGES_DEG` and by the
number of the joints in the image that are occluded (0–3, 4–7, 8 or more), 3 × 2 × 4 × 4 × 3
cells. A cell with fewer than :data:`MIN_CELL_ROWS` rows draws from its coarser cell without
the occlusion split, then without the roll, then from its range and side alone.

**The replay** (:class:`DetectorErrorReplay`, one frame at a time): the learned detector's
errors depend on the diver's posture as much as on the view (it shortens a limb seen
foreshortened, puts a hidden wrist on the hip), so each frame draws from the rows of its
cell whose recorded posture is nearest its own — the true joints about the Hip in the
diver's image axes over L_t, mean squared distance over the joints both frames project —
one of the :data:`NEAREST_POSTURES` nearest at random. A recorded sequence then plays on,
the next recorded frame of the same track, while that one is in the frame's range bin, sees
the same side of him and is at least as near in posture as the frame's
:data:`NEAREST_POSTURES`-th nearest row, so that the errors keep their own persistence and
their joint-to-joint structure. Measured (``docs/benchmarks.md``, 2026-12-24, Table 2 layout
on seeds 0–2 against `full`): drawing at random within the cell instead gave `full`'s
translation error per band within 2–12 % but the follower's range error 1.5× `full`'s; with
the nearest postures, within 1–10 % and 1.09×. The output is, per joint, this frame's true
position of the joint the row's detection landed on plus the row's offset, turned by this
frame's roll and its bone's change of angle and scaled by its L_t (NaN where the row's joint
was missed); a joint in this frame's image whose error the row did not record
takes the parametric model's draw, and a joint outside the image or behind the camera is
missing, as from the model. The bias along the bones the pipeline takes out of the
detections is the parametric model's (the replayed errors carry the detector's own, as
`full`'s detections do).

Pixels are OpenCV's (:mod:`diverfollow.camera`), joints the 16 of
:data:`diverfollow.skeleton.JOINT_NAMES`. numpy only: no torch, no envs.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diverfollow.geometry import FloatArray
from diverfollow.io import write_atomic
from diverfollow.perception.detector_noise import (
    CALIBRATED_DETECTOR_NOISE,
    NUM_ROLL_BINS,
    DetectorNoiseModel,
    DetectorNoiseStream,
    calibrated_detector_noise,
    in_image,
)
from diverfollow.perception.detector_noise_fit import BIAS_MIN_BONE, SWAP_RATIO, DetectorErrorFrames
from diverfollow.perception.sequences import check_joint_array
from diverfollow.skeleton import HIP, LHIP, LSHOULDER, NUM_JOINTS, RHIP, RSHOULDER

__all__ = [
    "ANCHOR_RATIO",
    "BANK_FORMAT",
    "LEVELS",
    "MIN_CELL_ROWS",
    "NEAREST_POSTURES",
    "OCCLUDED_EDGES",
    "RANGE_EDGES_M",
    "SHAPE_EDGES",
    "DetectorErrorBank",
    "DetectorErrorReplay",
    "ReplayedDetectorNoise",
    "SHIPPED_BANK",
    "bank_replay",
    "shipped_replay",
    "view_cells",
]

BANK_FORMAT = "diverfollow.detector_error_bank/1"
#: The shipped detector's bank, beside its fitted noise model.
SHIPPED_BANK = CALIBRATED_DETECTOR_NOISE.with_name("detector_error_bank.npz")
#: A detection belongs to another true joint than its own where it lies nearer than this share of its
#: distance to its own (the noise fit's swap criterion, ``detector_noise_fit.SWAP_RATIO``).
ANCHOR_RATIO = SWAP_RATIO
#: Range bin edges, m (the paper's close | medium | long bands lie one in each).
RANGE_EDGES_M = (4.0, 7.5)
#: Bin edges of the foreshortening q = L_t · range / image width (module docstring).
SHAPE_EDGES = (0.12, 0.15, 0.18)
#: Bin edges of the count of occluded joints in the image.
OCCLUDED_EDGES = (4, 8)
#: The fewest rows a cell draws from; a sparser one draws from its coarser cell.
MIN_CELL_ROWS = 30
#: A frame draws from this many rows of its cell nearest its posture.
NEAREST_POSTURES = 8
#: The fewest joints two frames must both project for their postures to be compared.
MIN_SHARED_JOINTS = 6
#: Levels of detail of a view cell, finest first (:func:`view_cells`).
LEVELS = 4


def _anchors(detected: FloatArray, true: FloatArray) -> NDArray[np.int64]:
    """(T, 16) the true joint each detection landed on: the nearest true joint where it is nearer than
    :data:`ANCHOR_RATIO` times the distance to its own, else its own (also where it was missed)."""
    distance = np.linalg.norm(detected[:, :, None, :] - true[:, None, :, :], axis=-1)  # (T, detected j, true m)
    distance = np.where(np.isfinite(distance), distance, np.inf)
    own = np.broadcast_to(np.arange(NUM_JOINTS), detected.shape[:2])
    nearest = np.argmin(distance, axis=-1)
    own_distance = np.take_along_axis(distance, own[..., None], axis=-1)[..., 0]
    nearer = np.take_along_axis(distance, nearest[..., None], axis=-1)[..., 0] < ANCHOR_RATIO * own_distance
    return np.where(nearer, nearest, own).astype(np.int64)


def _bone_angles(k: FloatArray, roll: FloatArray, size: FloatArray) -> FloatArray:
    """(T, 16) each joint's bone angle (rad) in the diver's image axes (turned by minus ``roll``); NaN where the
    bone is shorter than BIAS_MIN_BONE · L_t (``size``) in the image."""
    unit, length = DetectorNoiseModel.bone_directions(k)
    body = _turn(unit, -roll)
    angle = np.arctan2(body[..., 1], body[..., 0])
    return np.where(length >= BIAS_MIN_BONE * size[:, None], angle, np.nan)


def _turn(vectors: FloatArray, angle: FloatArray) -> FloatArray:
    """(T, 16, 2) image vectors turned clockwise on screen (y down) by ``angle`` (T,) rad."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def view_cells(
    true_px: ArrayLike, in_image: ArrayLike, occluded: ArrayLike, range_m: ArrayLike, image_width_px: int
) -> NDArray[np.int64]:
    """(T, 4) each frame's view cell at the :data:`LEVELS` levels of detail, finest first (module docstring):
    range, side, foreshortening, roll and occlusion bins; without the occlusion; without the roll; the range
    and side bins alone (numbered per level)."""
    k = np.asarray(true_px, dtype=np.float64)
    return _view_cells(k, DetectorNoiseModel.apparent_size_px(k), DetectorNoiseModel.image_roll_rad(k), in_image,
                       occluded, range_m, image_width_px)  # fmt: skip


def _view_cells(
    k: FloatArray, size: FloatArray, roll: FloatArray, in_image: ArrayLike, occluded: ArrayLike, range_m: ArrayLike,
    image_width_px: int,
) -> NDArray[np.int64]:
    """:func:`view_cells` of joints ``k`` whose (T,) sizes and image rolls are already known."""
    distance = np.asarray(range_m, dtype=np.float64)
    across = np.nan_to_num((k[:, RHIP] - k[:, LHIP]) + (k[:, RSHOULDER] - k[:, LSHOULDER]))  # his right minus left
    from_behind = _turn(across[:, None], -roll)[:, 0, 0] > 0.0  # in his image axes: his right on the image's right
    sided = np.digitize(distance, RANGE_EDGES_M) * 2 + from_behind
    shaped = sided * (len(SHAPE_EDGES) + 1) + np.digitize(size * distance / image_width_px, SHAPE_EDGES)
    rolled = shaped * NUM_ROLL_BINS + DetectorNoiseModel.roll_bins(k)
    hidden = np.count_nonzero(np.asarray(in_image, dtype=bool) & np.asarray(occluded, dtype=bool), axis=1)
    finest = rolled * (len(OCCLUDED_EDGES) + 1) + np.digitize(hidden, OCCLUDED_EDGES)
    return np.stack([finest, rolled, shaped, sided], axis=1).astype(np.int64)


@dataclass(frozen=True, eq=False)
class DetectorErrorBank:
    """A detector's recorded whole-frame errors (module docstring), N rows; compared by identity (its arrays are
    large).

    Attributes:
        errors: (N, 16, 2) float32, each detection's offset from the true joint it landed on (``anchors``)
            in the diver's image axes, in units of L_t; NaN where the detector reported the joint
            missing (or it was not recorded).
        anchors: (N, 16) int, the true joint each detection landed on (its own, mostly).
        bone_angles: (N, 16) float32, the image angle (rad, the diver's image axes) of the bone of
            each anchor; NaN where that bone was too short in the image to have a direction.
        postures: (N, 16, 2) float32, the true joints about the Hip in the diver's image axes, in
            units of L_t (NaN where not projected).
        recorded: (N, 16) bool, the joint was in the image on that frame, so its error is known.
        cells: (N, 4) int, the row's view cell at each level of :func:`view_cells`.
        track: (N,) int, the recorded sequence of each row; rows i and i + 1 of one track are
            consecutive camera frames.
        source: what the errors were recorded from (detector, scenarios, seeds), for the card.
    """

    errors: NDArray[np.float32]
    anchors: NDArray[np.int64]
    bone_angles: NDArray[np.float32]
    postures: NDArray[np.float32]
    recorded: NDArray[np.bool_]
    cells: NDArray[np.int64]
    track: NDArray[np.int64]
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.track)
        shapes = {"errors": (n, NUM_JOINTS, 2), "anchors": (n, NUM_JOINTS), "bone_angles": (n, NUM_JOINTS),
                  "postures": (n, NUM_JOINTS, 2), "recorded": (n, NUM_JOINTS), "cells": (n, LEVELS)}  # fmt: skip
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"DetectorErrorBank.{name} must have shape {shape} ({n} rows), got "
                                 f"{np.shape(getattr(self, name))}")  # fmt: skip
        if n < 1:
            raise ValueError("DetectorErrorBank needs at least one row (a frame on which the detector ran)")
        if np.any((self.anchors < 0) | (self.anchors >= NUM_JOINTS)):
            raise ValueError(f"DetectorErrorBank.anchors must be joint indices 0–{NUM_JOINTS - 1}")
        known = self.errors[self.recorded]
        if np.isinf(known).any() or (np.abs(np.nan_to_num(known)) > 100.0).any():
            raise ValueError("DetectorErrorBank.errors must be finite (or NaN: missed) and within 100 L_t")
        object.__setattr__(self, "_rows", self._cell_rows())

    def __len__(self) -> int:
        return len(self.track)

    def _cell_rows(self) -> list[dict[int, NDArray[np.int64]]]:
        rows = []
        for level in range(LEVELS):
            ids = self.cells[:, level]
            rows.append({int(c): np.flatnonzero(ids == c) for c in np.unique(ids)})
        return rows

    def rows_for(self, cells: NDArray[np.int64]) -> tuple[int, NDArray[np.int64]]:
        """The level (0 finest; :data:`LEVELS`: every row) and the rows a frame of view cells ``cells`` (one per
        level) draws from: the finest level's cell with at least :data:`MIN_CELL_ROWS` rows."""
        rows: list[dict[int, NDArray[np.int64]]] = self._rows  # type: ignore[attr-defined]
        for level, cell in enumerate(cells):
            found = rows[level].get(int(cell))
            if found is not None and len(found) >= MIN_CELL_ROWS:
                return level, found
        return LEVELS, np.arange(len(self))

    # ------------------------------------------------------------------ making, files

    @classmethod
    def from_records(cls, frames: DetectorErrorFrames, source: str = "") -> DetectorErrorBank:
        """The bank of the frames of ``frames`` on which the detector ran with the diver's size known (L_t > 0)."""
        true = np.asarray(frames.true_px, dtype=np.float64)
        ran = np.asarray(frames.detector_ran, dtype=bool)
        if not ran.any():
            raise ValueError("DetectorErrorBank needs at least one row (a frame on which the detector ran)")
        size = DetectorNoiseModel.apparent_size_px(true)
        keep = ran & (size > 0.0)
        true, size = true[keep], size[keep]
        recorded = np.asarray(frames.in_image, dtype=bool)[keep] & np.isfinite(true).all(axis=-1)
        detected = np.asarray(frames.detected_px, dtype=np.float64)[keep]
        anchors = _anchors(detected, true)
        offset = detected - np.take_along_axis(true, anchors[..., None], axis=1)
        roll = DetectorNoiseModel.image_roll_rad(true)
        error = _turn(offset, -roll)
        angles = np.take_along_axis(_bone_angles(true, roll, size), anchors, axis=1)
        error = np.where(recorded[..., None], error / size[:, None, None], np.nan)
        cells = view_cells(true, frames.in_image[keep], frames.occluded[keep], frames.range_m[keep],
                           frames.image_size[0])  # fmt: skip
        return cls(error.astype(np.float32), anchors, angles.astype(np.float32),
                   _postures(true, roll, size).astype(np.float32), recorded, cells,
                   np.asarray(frames.track, dtype=np.int64)[keep], source)  # fmt: skip

    def save(self, path: Path | str) -> None:
        """Write the bank to ``path`` (.npz), atomically."""
        buffer = io.BytesIO()
        np.savez_compressed(buffer, format=np.array(BANK_FORMAT), errors=self.errors,
                            anchors=self.anchors.astype(np.int8), bone_angles=self.bone_angles,
                            postures=self.postures, recorded=self.recorded, cells=self.cells,
                            track=self.track, source=np.array(self.source))  # fmt: skip
        write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: Path | str) -> DetectorErrorBank:
        """The bank saved at ``path``; FileNotFoundError, or ValueError naming the file if it is not one."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no detector error bank at {path}: record one with python -m "
                                    "diverfollow.calibrate_detector --bank PATH")  # fmt: skip
        try:
            with np.load(path, allow_pickle=False) as data:
                if str(data["format"]) != BANK_FORMAT:
                    raise ValueError(f"format {str(data['format'])!r}, expected {BANK_FORMAT!r}")
                names = ("errors", "anchors", "bone_angles", "postures", "recorded", "cells", "track")
                arrays = {name: data[name] for name in names}
                source = str(data["source"])
            return cls(arrays["errors"].astype(np.float32), arrays["anchors"].astype(np.int64),
                       arrays["bone_angles"].astype(np.float32), arrays["postures"].astype(np.float32),
                       arrays["recorded"].astype(bool), arrays["cells"].astype(np.int64),
                       arrays["track"].astype(np.int64), source)  # fmt: skip
        except (ValueError, KeyError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"detector error bank {str(path)!r} is unusable: {exc}") from None


@dataclass(frozen=True, eq=False)
class ReplayedDetectorNoise:
    """``synthetic``'s detector noise replayed from ``bank``, the parametric ``model`` where the bank has no
    error for a joint (module docstring). Used as a :class:`DetectorNoiseModel` is: :meth:`stream`, and the
    ``bone_bias_limbs`` the pipeline takes out of the detections (the model's)."""

    model: DetectorNoiseModel
    bank: DetectorErrorBank

    @property
    def bone_bias_limbs(self) -> tuple[float, ...]:
        return self.model.bone_bias_limbs

    def stream(self, rng: np.random.Generator) -> DetectorErrorReplay:
        return DetectorErrorReplay(self, rng)

    def apply(
        self,
        keypoints_2d: ArrayLike,
        rng: np.random.Generator,
        image_size: tuple[int, int] | None = None,
        occluded: ArrayLike | None = None,
        range_m: ArrayLike | None = None,
    ) -> FloatArray:
        """The detector's output (T, 16, 2) px for a sequence of true 2D joints (T, 16, 2) px, as
        :meth:`~diverfollow.perception.detector_noise.DetectorNoiseModel.apply` gives it for the parametric
        model: one :meth:`stream` (one track) run over the frames.

        Args:
            keypoints_2d: true projections (px); NaN for joints behind the camera.
            rng: the source of every draw.
            image_size: (width, height) px; needed for the view cells.
            occluded: optional (T, 16) bool mask of occluded joints; None: none occluded.
            range_m: (T,) the diver's range in each frame (m, his Spine joint's distance from the camera);
                needed for the view cells.

        Raises:
            ValueError: a missing image size or range, or arrays of the wrong shape.
        """
        k = check_joint_array("keypoints_2d", keypoints_2d, 2)
        T = k.shape[0]
        if image_size is None or range_m is None:
            raise ValueError(f"a replayed detector needs image_size and range_m (the view cells), got image_size "
                             f"{image_size!r} and range_m {'None' if range_m is None else 'given'}")  # fmt: skip
        ranges = np.asarray(range_m, dtype=np.float64)
        if ranges.shape != (T,):
            raise ValueError(f"range_m must have one range per frame, shape ({T},), got {ranges.shape}")
        hidden = np.zeros((T, NUM_JOINTS), dtype=bool) if occluded is None else np.asarray(occluded, dtype=bool)
        if hidden.shape != (T, NUM_JOINTS):
            raise ValueError(f"occluded must have shape ({T}, {NUM_JOINTS}), got {hidden.shape}")
        replay = self.stream(rng)
        return np.stack([replay(k[t], image_size, hidden[t], float(ranges[t])) for t in range(T)])


class DetectorErrorReplay:
    """:class:`ReplayedDetectorNoise` one frame at a time; called as a
    :class:`~diverfollow.perception.detector_noise.DetectorNoiseStream` is."""

    def __init__(self, noise: ReplayedDetectorNoise, rng: np.random.Generator) -> None:
        self.noise = noise
        self.rng = rng
        self._model: DetectorNoiseStream = noise.model.stream(rng)
        self._row: int | None = None

    def reset(self) -> None:
        self._model.reset()
        self._row = None

    def __call__(
        self,
        keypoints_2d: ArrayLike,
        image_size: tuple[int, int] | None = None,
        occluded: ArrayLike | None = None,
        range_m: float | None = None,
    ) -> FloatArray:
        """The detector's output (16, 2) px for this frame's true 2D joints (16, 2) px (``occluded``: (16,) bool)
        of a diver at ``range_m`` (m, the norm of his position in the camera frame) in an image of
        ``image_size`` (width, height) px, both needed for the view cell."""
        if image_size is None or range_m is None or not (np.isfinite(range_m) and range_m > 0.0):
            raise ValueError(f"a replayed detector needs the image size and the diver's range > 0 m, got image_size "
                             f"{image_size!r} and range_m {range_m!r}")  # fmt: skip
        drawn = self._model(keypoints_2d, image_size, occluded)  # checks the arguments; keeps its own state
        k = np.asarray(keypoints_2d, dtype=np.float64)[None]
        size = DetectorNoiseModel.apparent_size_px(k)
        if size[0] <= 0.0:
            self._row = None
            return drawn
        shown = in_image(k[0], image_size)
        hidden = np.zeros(NUM_JOINTS, dtype=bool) if occluded is None else np.asarray(occluded, dtype=bool)
        roll = DetectorNoiseModel.image_roll_rad(k)
        cells = _view_cells(k, size, roll, shown[None], hidden[None], [range_m], image_size[0])[0]
        row = self._next_row(cells, _postures(k, roll, size)[0])
        bank = self.noise.bank
        anchors = bank.anchors[row]
        turn = _bone_angles(k, roll, size)[0, anchors] - bank.bone_angles[row]  # each anchor bone's change of angle
        error = _turn(bank.errors[row][:, None].astype(np.float64), np.nan_to_num(turn))[:, 0]
        error = _turn(error[None], roll)[0] * size[0]
        landed = k[0, anchors]  # the true joints the row's detections landed on, in this frame
        use = shown & bank.recorded[row] & np.isfinite(landed).all(axis=-1)
        out = drawn.copy()
        out[use] = landed[use] + error[use]  # NaN where the row's joint was missed
        out[~shown] = np.nan
        return out

    def _next_row(self, cells: NDArray[np.int64], posture: FloatArray) -> int:
        """The bank row for a frame of view cells ``cells`` and posture ``posture`` (16, 2): the recorded track's
        next frame while it is in the frame's range bin and side and as near in posture as the frame's
        :data:`NEAREST_POSTURES`-th nearest row of its cell, else one of those nearest rows at random."""
        bank = self.noise.bank
        _, rows = bank.rows_for(cells)
        distance = _posture_distance(bank.postures[rows], posture)
        k = min(NEAREST_POSTURES, len(rows))
        kth = np.partition(distance, k - 1)[k - 1]
        r = self._row
        if (r is not None and r + 1 < len(bank) and bank.track[r + 1] == bank.track[r]
                and bank.cells[r + 1, LEVELS - 1] == cells[LEVELS - 1]
                and _posture_distance(bank.postures[r + 1:r + 2], posture)[0] <= kth):  # fmt: skip
            self._row = r + 1
        else:
            nearest = np.argsort(distance, kind="stable")[:k]
            self._row = int(rows[nearest[self.rng.integers(k)]])
        return self._row


def _postures(k: FloatArray, roll: FloatArray, size: FloatArray) -> FloatArray:
    """(T, 16, 2) the joints ``k`` about the Hip, turned by minus ``roll`` into the diver's image axes, over L_t."""
    return _turn(k - k[:, HIP:HIP + 1], -roll) / np.maximum(size, 1e-9)[:, None, None]


def _posture_distance(postures: NDArray[np.float32], posture: FloatArray) -> FloatArray:
    """(n,) mean squared distance between each of ``postures`` (n, 16, 2) and ``posture`` (16, 2) over the joints
    both project; inf where they share fewer than :data:`MIN_SHARED_JOINTS`."""
    squared = np.sum((postures - posture[None]) ** 2, axis=-1)
    shared = np.isfinite(squared)
    count = shared.sum(axis=1)
    mean = np.where(shared, squared, 0.0).sum(axis=1) / np.maximum(count, 1)
    return np.where(count >= MIN_SHARED_JOINTS, mean, np.inf)


def bank_replay(path: str | Path, model: DetectorNoiseModel | None = None) -> ReplayedDetectorNoise:
    """The bank at ``path`` replayed over ``model`` (for the joints the bank did not record; default: the shipped
    detector's fitted model, :data:`~diverfollow.perception.detector_noise.CALIBRATED_DETECTOR_NOISE`).

    Raises:
        ValueError: the bank file is unusable (naming it).
    """
    return ReplayedDetectorNoise(model or calibrated_detector_noise(), DetectorErrorBank.load(path))


@lru_cache(maxsize=1)
def shipped_replay() -> ReplayedDetectorNoise:
    """The shipped detector's bank (:data:`SHIPPED_BANK`) over its fitted model, read once."""
    return bank_replay(SHIPPED_BANK)
