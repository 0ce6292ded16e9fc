"""Train VideoPose5CH on generated diver and terrestrial data, and ship the weights with a model card.

Run as ``python -m diverfollow.perception.train_lifter``. The recipe:

1. **Data** (all seeded from ``--seed``): a training split of generated sequences — a
   ``--terrestrial-fraction`` of upright land motions (the paper's land-to-water transfer,
   :func:`motion_data.generate_terrestrial_sequences`) and the rest swimming divers
   (:func:`motion_data.generate_diver_sequences`; a ``--station-motions`` share of them with
   StationKeep-v0's behaviours) — each seen by 4 random following-camera placements (a
   ``--follow-views`` share from behind the diver's travel, a ``--station-views`` share from in
   front of his heading at 2–5 m) with detector noise (:func:`virtual_camera.make_camera_sequences`,
   :class:`detector_noise.DetectorNoiseModel` defaults), then the paper's augmentation recipe
   (:func:`augmentation.augment_dataset`, ``--augment``), cut into receptive-field windows
   (:class:`lifter_windows.LifterWindows`). A validation split of divers only (the target
   domain) is generated from a different seed stream, so its divers, motions and camera
   placements are all new, and it is never augmented.
2. **Training**: the single-output strided form (:meth:`TemporalLifter.forward_strided`) on
   random windows, Adam with a per-epoch exponential learning-rate decay, the paper's loss
   (:func:`losses.lifter_loss`, λ = 0.46, β = 0.2), on ``--device`` (``cpu``, ``cuda``,
   ``cuda:N`` or ``auto``; one that does not exist is refused before any data is made).
   Epoch e's batch order and dropout come from ``SeedSequence([seed, 3, e])`` alone, so
   they do not depend on how many epochs ran before in the same process. The windows are
   drawn uniformly, or with ``--range-balance`` so that each camera-to-diver range bin
   (:func:`lifter_windows.range_bins`: 8 log-spaced bins over the data's 1–99 % range
   quantiles) has the same share of the draw: after the depth augmentation close views are
   a small share of the data (with the default recipe 3.8 % of the windows lie below 4 m and
   1.5 % in the eval's close band, 2.64–3.50 m), and the lifter learnt them flattened. Each
   bin gives an equal share of the epoch's windows, drawn without replacement within it
   (:func:`lifter_windows.range_balanced_draw`; it needs ``--samples-per-epoch``, since a
   draw of every window cannot change the shares). The card tabulates the bins, their share
   of the data and of the windows drawn.
3. **Validation** each epoch in the form the model is used: the full-sequence form on whole,
   edge-padded validation sequences (:func:`lifter.lift_sequence`, equal to the streaming
   lifter up to float rounding): MPJPE (mm) of the root-relative 3D joints and the mean
   pixel error of the refined 2D against the clean projection, beside the raw detector's;
   and the pose-level score (:func:`lifter_validation.pose_score`): the run-time pose solver
   (limb-length scale correction, torso frame, RANSAC PnP on the refined 2D) places the
   diver from the lifted output on every 5th frame, and the translation error (cm; median,
   mean, median per eval range band) and signed depth error (cm, positive: too far) of the
   solved position are recorded (the scoring measured 3.4 s an epoch for the default 64 × 200
   validation frames, 2560 of them solved, on a 2-core CPU busy with another training; all
   12 800 took 16.7 s and moved the median by 0.01 cm). ``--select-by`` picks the score that
   chooses the best epoch: ``mpjpe`` or ``translation`` (the median translation error).
4. **Checkpoints** each epoch in ``--checkpoint-dir`` (atomic writes): ``best.pt``, the best
   epoch's weights, and ``last.pt``, everything a resume needs (model, optimiser, schedule,
   history, the best epoch and its weights, wall time, lineage). ``--resume`` continues from
   ``last.pt``: the training data is made again from the seed, and the run ends with the
   weights and history of an uninterrupted run, bit for bit on the same device and torch
   thread count (another device or thread count may round differently). Options that
   would change the result must be the checkpoint's (:data:`RESUMABLE_CHANGES` may differ;
   ``--epochs`` too, the schedule does not depend on it). ``--max-minutes`` stops
   cleanly after the last epoch that fits. At the end, the best epoch's weights go to
   ``<out>/<architecture>_<config>.pt`` (CPU tensors, whatever the device) and the model
   card to ``<out>/README.md``.

Beside it: :mod:`~diverfollow.perception.lifter_weights` (the weights format, its writer
and the one safe loader, :func:`~diverfollow.perception.lifter_weights.load_lifter`) and
:mod:`~diverfollow.perception.lifter_card` (the model card). ``--init-weights`` is read
through that loader and checked before any data is generated.

To fine-tune the shipped lifter (its card: ``perception/weights/README.md``; its last stage's
options) on range-balanced windows, with the shipped epoch chosen by where the solver places the
diver, over sessions of 45 minutes — the first without ``--resume``, each later one the same
command with ``--resume`` (the data is made again from the seed; the run continues from
``last.pt``)::

    python -m diverfollow.perception.train_lifter --channels 256 --filter-widths 3,3,3,3,3 \
        --epochs 60 --batch-size 256 --lr 0.00024 --lr-decay 0.95 --beta 0.002 --bone-weight 1.0 \
        --train-sequences 800 --frames 300 --val-sequences 64 --augment depth_angle \
        --terrestrial-fraction 0.5 --samples-per-epoch 30000 --seed 0 --camera-rate-hz 10 \
        --range-balance --select-by translation \
        --init-weights perception/weights/videopose5ch_c256_w33333_10hz.pt \
        --out runs/lifter_rb --checkpoint-dir runs/lifter_rb/ckpt --max-minutes 45 --threads 2 [--resume]
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import shlex
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler
from tqdm import tqdm

from diverfollow.camera import normalise_pixels, pixels_from_normalised
from diverfollow.cli import option, parse_floats, parse_integers, parse_options
from diverfollow.io import write_atomic
from diverfollow.perception.augmentation import augment_dataset
from diverfollow.perception.detector_error_bank import ReplayedDetectorNoise, bank_replay
from diverfollow.perception.detector_noise import DetectorNoiseModel
from diverfollow.perception.lifter import TemporalLifter, pad_edges
from diverfollow.perception.lifter_card import describe_device, model_card, trained_on
from diverfollow.perception.lifter_validation import (
    NO_POSE_SCORE,
    PoseScore,
    image_size_errors,
    pose_score,
    scale_checks,
)
from diverfollow.perception.lifter_weights import (
    TRAIN_COMMAND,
    WEIGHTS_FORMAT,
    WeightsFileError,
    check_resume_options,
    check_state_dict,
    load_lifter,
    model_config,
    read_weights,
    save_weights,
    training_lineage,
    weights_payload,
)
from diverfollow.perception.lifter_windows import LifterWindows, fill_missing_keypoints, range_balanced_draw, range_bins
from diverfollow.perception.losses import bone_direction_loss, bone_length_loss, image_size_loss, lifter_loss, mpjpe
from diverfollow.perception.motion_data import generate_diver_sequences, generate_terrestrial_sequences
from diverfollow.perception.sequences import CameraSequence
from diverfollow.perception.virtual_camera import MIN_RANGE_M, VirtualCamera, make_camera_sequences
from diverfollow.skeleton import limb_lengths
from diverfollow.world.motion import STATION_BEHAVIOURS

__all__ = [
    "RESUMABLE_CHANGES",
    "SELECTION_SCORES",
    "EpochRecord",
    "TrainLifterOptions",
    "TrainResult",
    "ValidationResult",
    "main",
    "read_checkpoint",
    "train",
    "training_device",
    "validate",
]

#: A camera placement whose diver reaches this close to the camera plane (m) is discarded:
#: the follow-camera rig lags the diver and can be overtaken, which no real follower allows.
MIN_JOINT_DEPTH_M = 0.3
VIEWS_PER_ACTION = 4

#: Lifter variants: output channels per joint.
ARCHITECTURES = ("videopose5ch", "videopose3d")
OUT_FEATURES = {"videopose5ch": 5, "videopose3d": 3}

#: What ``last.pt`` holds beside a weights file's fields: everything a resume needs.
CHECKPOINT_FIELDS = (
    "model_config", "state_dict", "camera_rate_hz", "input_normalisation", "options", "optimiser", "scheduler",
    "history", "best_epoch", "best_state_dict", "wall_seconds", "lineage", "invocations",
)  # fmt: skip
#: Options that may differ between a checkpoint's run and the run resuming it: they change no
#: result (``epochs`` not below the epochs trained: the schedule does not depend on it;
#: ``device`` and ``threads`` may change the float rounding, and the card names each invocation's device).
RESUMABLE_CHANGES = ("resume", "max_minutes", "threads", "quiet", "device", "epochs", "out", "checkpoint_dir")
#: The values of options newer than a checkpoint's run: that run had them so (they did not exist).
OPTIONS_BEFORE_RECORDED = {
    "range_balance": False, "select_by": "mpjpe", "detector_noise": "", "size_weight": 0.0, "follow_views": 0.0,
    "station_views": 0.0, "station_motions": 0.0, "direction_weight": 0.0, "camera_range": "2,12",
    "station_range": "2,5",
}
#: ``--select-by``: the validation score that picks the best epoch (lower is better).
SELECTION_SCORES = ("mpjpe", "translation")
DEVICE_FORMS = "cpu, cuda, cuda:N or auto"
#: What the checkpoint's read errors call it.
CHECKPOINT = "lifter checkpoint"


@dataclass
class TrainLifterOptions:
    """Options of ``python -m diverfollow.perception.train_lifter``."""

    architecture: str = option(
        "videopose5ch", "videopose5ch (3D + refined 2D, the paper's) or videopose3d (3D only, the Table 7 baseline)",
        choices=ARCHITECTURES,
    )
    channels: int = option(1024, "hidden width C of every conv layer (the paper's 1024)")
    filter_widths: str = option("3,3,3,3,3", "comma-separated odd kernel widths; receptive field = their product")
    dropout: float = option(0.25, "dropout probability after every ReLU")
    epochs: int = option(20, "number of training epochs")
    batch_size: int = option(1024, "windows per optimisation step")
    lr: float = option(0.00038, "Adam learning rate (the paper's)")
    lr_decay: float = option(0.95, "learning-rate factor applied after every epoch")
    lambda_3d: float = option(0.46, "λ, the weight of the 3D MPJPE term of the loss (the paper's)")
    beta: float = option(
        0.002, "β of the smooth-L1 refined-2D term, in normalised image coordinates (≈ 0.8 px); the paper's 0.2 "
        "is quadratic, and so nearly flat, for every error of a few pixels in these units",
    )
    bone_weight: float = option(
        0.0, "γ of a bone-length term γ·mean|‖b̂‖ − ‖b‖| (m) added to the loss (0: the paper's loss alone)"
    )
    size_weight: float = option(
        0.0, "γ_s of an image-size term γ_s·mean|log(size(p̂′)/size(p))| added to the loss: p̂′ the lifted pose "
        "with the true bone lengths, size its RMS extent across the image, so the term is the log depth-ratio "
        "error it brings to the pose solver (0: off)",
    )
    direction_weight: float = option(
        0.0, "γ_d of a bone-direction term γ_d·mean(1 − cos(b̂, b)) over the 15 bones added to the loss (0: off)"
    )
    train_sequences: int = option(400, "generated training motions (each seen by 4 cameras, before augmentation)")
    frames: int = option(200, "frames per generated sequence (at --camera-rate-hz)")
    val_sequences: int = option(64, "generated validation divers (one camera view each, no augmentation)")
    augment: str = option(
        "depth_angle", "augmentation of the training split: none, depth (Δz ∈ {2,3,4,5} m), "
        "depth_angle (depth, then roll 2 of the 4 views of each action: the paper's recipe)",
        choices=("none", "depth", "depth_angle"),
    )
    terrestrial_fraction: float = option(0.5, "share of the training motions that are terrestrial (upright land)")
    follow_views: float = option(
        0.0, "share of the training views taken from behind the diver's direction of travel, as the follow task "
        "sees him (VirtualCamera.follow_share); the validation views stay the fixed-azimuth ones",
    )
    station_views: float = option(
        0.0, "share of the training views taken from in front of the diver's heading at --station-range, as "
        "station keeping holds them (VirtualCamera.station_share); with --follow-views at most 1 in all",
    )
    camera_range: str = option(
        "2,12", "min,max range (m) of the training views' camera from the diver's root, drawn uniformly "
        "(VirtualCamera.range_m; depth augmentation then moves copies further); the validation views keep 2,12",
    )
    station_range: str = option(
        "2,5", "min,max range (m) of the --station-views (VirtualCamera.station_range_m)"
    )
    station_motions: float = option(
        0.0, "share of the diver (not terrestrial) training motions drawn from StationKeep-v0's behaviours "
        "(hover, upright, gesture, drift, turn_in_place, swim_away, swim_back) instead of Follow-v0's",
    )
    frame_stride: int = option(1, "keep every n-th frame of a training sequence as a window target")
    samples_per_epoch: int = option(0, "windows drawn (without replacement) per epoch; 0: all of them")
    range_balance: bool = option(
        False, "draw the windows so that every camera-to-diver range bin (8 log-spaced bins between the 1st "
        "and 99th percentiles of the data's ranges) has the same share; needs --samples-per-epoch",
    )
    select_by: str = option(
        "mpjpe", "the validation score that picks the best epoch (the shipped weights): mpjpe (3D MPJPE) or "
        "translation (median error of the diver's position as the run-time pose solver places it)",
        choices=SELECTION_SCORES,
    )
    detector_noise: str = option(
        "", "the detector noise of the 2D of the training and validation views: a fitted detector-noise model "
        "JSON (python -m diverfollow.calibrate_detector; the shipped detector's: "
        "perception/weights/detector_noise.json), or a detector error bank .npz whose recorded errors are "
        "replayed by view and posture as the synthetic mode replays them (calibrate_detector --bank; the "
        "shipped detector's: perception/weights/detector_error_bank.npz); empty: DetectorNoiseModel's own defaults",
    )
    seed: int = option(0, "seed of every random draw (data, initialisation, batch order)")
    camera_rate_hz: float = option(10.0, "frame rate (Hz) of the data: the camera rate the lifter will run at")
    out: str = option("perception/weights", "directory of the weights file and its model card")
    checkpoint_dir: str = option("", "directory of the per-epoch checkpoints; empty: <out>/checkpoints")
    max_minutes: float = option(0.0, "wall-time budget in minutes: stop after the last epoch that fits; 0: none")
    resume: bool = option(False, "continue from <checkpoint-dir>/last.pt (same options, but --epochs may change)")
    device: str = option("cpu", f"torch device to train on: {DEVICE_FORMS} (cuda if there is one, else cpu)")
    init_weights: str = option("", "start from this weights file (same architecture and size) instead of a random init")
    threads: int = option(0, "torch CPU threads; 0: torch's default")
    quiet: bool = option(False, "no progress bar")

    def __post_init__(self) -> None:
        _ = self.widths  # raises on a bad --filter-widths
        positive_ints = (
            "channels", "epochs", "batch_size", "train_sequences", "frames", "val_sequences", "frame_stride"
        )
        for name in positive_ints:
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        for name in ("samples_per_epoch", "threads"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 0, got {value!r}")
        if not (0.0 <= self.dropout < 1.0):
            raise ValueError(f"--dropout must be in [0, 1), got {self.dropout!r}")
        if not (math.isfinite(self.lr) and self.lr > 0.0):
            raise ValueError(f"--lr must be > 0, got {self.lr!r}")
        if not (0.0 < self.lr_decay <= 1.0):
            raise ValueError(f"--lr-decay must be in (0, 1], got {self.lr_decay!r}")
        if not (0.0 <= self.lambda_3d <= 1.0):
            raise ValueError(f"--lambda-3d must be in [0, 1], got {self.lambda_3d!r}")
        if not (math.isfinite(self.beta) and self.beta > 0.0):
            raise ValueError(f"--beta must be > 0, got {self.beta!r}")
        if not (math.isfinite(self.bone_weight) and self.bone_weight >= 0.0):
            raise ValueError(f"--bone-weight must be >= 0, got {self.bone_weight!r}")
        if not (math.isfinite(self.size_weight) and self.size_weight >= 0.0):
            raise ValueError(f"--size-weight must be >= 0, got {self.size_weight!r}")
        if not (math.isfinite(self.direction_weight) and self.direction_weight >= 0.0):
            raise ValueError(f"--direction-weight must be >= 0, got {self.direction_weight!r}")
        if not (0.0 <= self.follow_views <= 1.0):
            raise ValueError(f"--follow-views must be in [0, 1], got {self.follow_views!r}")
        if not (0.0 <= self.station_views <= 1.0 - self.follow_views):
            raise ValueError(
                f"--station-views must be in [0, 1 - --follow-views = {1.0 - self.follow_views:g}], "
                f"got {self.station_views!r}"
            )
        for name in ("camera_range", "station_range"):
            _ = self.view_range(name)  # raises on a bad range
        if not (0.0 <= self.station_motions <= 1.0):
            raise ValueError(f"--station-motions must be in [0, 1], got {self.station_motions!r}")
        if not (0.0 <= self.terrestrial_fraction <= 1.0):
            raise ValueError(f"--terrestrial-fraction must be in [0, 1], got {self.terrestrial_fraction!r}")
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"--architecture must be one of {', '.join(ARCHITECTURES)}, got {self.architecture!r}")
        if self.augment not in ("none", "depth", "depth_angle"):
            raise ValueError(f"--augment must be one of none, depth, depth_angle, got {self.augment!r}")
        if not (math.isfinite(self.camera_rate_hz) and 0.5 <= self.camera_rate_hz <= 240.0):
            raise ValueError(f"--camera-rate-hz must be in [0.5, 240] Hz, got {self.camera_rate_hz!r}")
        if not (math.isfinite(self.max_minutes) and self.max_minutes >= 0.0):
            raise ValueError(f"--max-minutes must be >= 0 (0: no budget), got {self.max_minutes!r}")
        if not self.out:
            raise ValueError("--out must name a directory")
        training_noise(self)  # a bad --detector-noise file fails here, before any data is made
        if self.select_by not in SELECTION_SCORES:
            raise ValueError(f"--select-by must be one of {', '.join(SELECTION_SCORES)}, got {self.select_by!r}")
        if self.range_balance and self.samples_per_epoch == 0:
            raise ValueError("--range-balance needs --samples-per-epoch >= 1: a draw of every window without "
                             "replacement cannot change the range bins' shares")  # fmt: skip
        if not re.fullmatch(r"cpu|cuda(:\d+)?|auto", self.device):
            raise ValueError(f"--device must be {DEVICE_FORMS}, got {self.device!r}")

    def view_range(self, name: str) -> tuple[float, float]:
        """``camera_range`` or ``station_range`` parsed: (min, max) m, :data:`MIN_RANGE_M` <= min <= max."""
        text = getattr(self, name)
        values = parse_floats(text)
        if len(values) != 2 or not (MIN_RANGE_M <= values[0] <= values[1]):
            raise ValueError(
                f"--{name.replace('_', '-')} must be min,max in m with {MIN_RANGE_M:g} <= min <= max (e.g. 1.5,12), "
                f"got {text!r}"
            )
        return values[0], values[1]

    @property
    def widths(self) -> tuple[int, ...]:
        """``filter_widths`` parsed: odd positive integers."""
        widths = parse_integers(self.filter_widths)
        if not widths or not all(w >= 1 and w % 2 == 1 for w in widths):
            raise ValueError(
                f"--filter-widths must be comma-separated odd positive integers such as 3,3,3,3,3, "
                f"got {self.filter_widths!r}"
            )
        return widths

    @property
    def checkpoint_folder(self) -> Path:
        return Path(self.checkpoint_dir) if self.checkpoint_dir else Path(self.out) / "checkpoints"

    @property
    def receptive_field(self) -> int:
        return math.prod(self.widths)

    @property
    def config_name(self) -> str:
        """Names the weights file: ``c256_w33333_10hz``."""
        rate = f"{self.camera_rate_hz:g}".replace(".", "p")
        return f"c{self.channels}_w{''.join(str(w) for w in self.widths)}_{rate}hz"


class ValidationResult(NamedTuple):
    """Validation figures over whole sequences (full-sequence form, eval mode).

    mpjpe_mm: mean per-joint position error of the root-relative 3D joints (mm).
    refined_2d_px: mean distance (px) of the refined 2D output from the clean projection.
    detector_2d_px: the same for the detector's raw output the lifter was fed (detected joints only).
    frames: frames evaluated.
    limb_ratio: mean over frames and the 8 limbs of the scale correction of estimated /
        true limb length (1: unbiased; below 1 the limb-length correction scales the pose
        up, and the solver places the diver too far, by the shortfall).
    pose: where the run-time pose solver places the diver from the lifted output
        (:func:`~diverfollow.perception.lifter_validation.pose_score`).
    scale_refused, start_scale_refused: the share of frames, and of the frames of each sequence's first
        :data:`~diverfollow.perception.lifter_validation.TRACK_START_S`, whose scale correction the run-time
        pose checks refuse (:func:`~diverfollow.perception.lifter_validation.scale_checks`).
    size_bias, size_spread: mean and standard deviation over the frames of the log ratio of the lifted
        shape's image-plane extent, with the true bone lengths, to the truth's: the depth error the shape
        brings to the pose solver (:func:`~diverfollow.perception.lifter_validation.image_size_errors`).
    """

    mpjpe_mm: float
    refined_2d_px: float
    detector_2d_px: float
    frames: int
    limb_ratio: float = math.nan
    pose: PoseScore = NO_POSE_SCORE
    scale_refused: float = math.nan
    start_scale_refused: float = math.nan
    size_bias: float = math.nan
    size_spread: float = math.nan

    def score(self, select_by: str) -> float:
        """The ``--select-by`` score (lower is better; NaN, no valid pose at all, counts as the worst)."""
        value = self.mpjpe_mm if select_by == "mpjpe" else self.pose.median_cm
        return value if math.isfinite(value) else math.inf

    def to_plain(self) -> dict[str, Any]:
        return {**self._asdict(), "pose": self.pose._asdict()}

    @classmethod
    def from_plain(cls, record: dict[str, Any]) -> ValidationResult:
        pose = record.get("pose")
        return cls(**{**record, "pose": NO_POSE_SCORE if pose is None else PoseScore(**pose)})


class EpochRecord(NamedTuple):
    """One epoch: ``seconds`` is its whole wall time (s), ``train_seconds`` that of its training loop alone.

    ``range_drawn``: the windows drawn from each range bin (``--range-balance``; empty otherwise).
    """

    epoch: int
    train_loss: float
    samples: int
    lr: float
    val: ValidationResult
    seconds: float
    train_seconds: float
    range_drawn: tuple[int, ...] = ()

    def to_plain(self) -> dict[str, Any]:
        return {**self._asdict(), "val": self.val.to_plain()}

    @classmethod
    def from_plain(cls, record: dict[str, Any]) -> EpochRecord:
        return cls(**{**record, "val": ValidationResult.from_plain(record["val"]),
                      "range_drawn": tuple(record.get("range_drawn", ()))})  # fmt: skip


class TrainResult(NamedTuple):
    weights_path: Path
    card_path: Path
    history: list[EpochRecord]
    best_epoch: int
    wall_seconds: float
    stopped_early: bool


# --------------------------------------------------------------------------- data
def _split_rng(seed: int, split: int) -> np.random.Generator:
    """Independent seed streams: 0 training data, 1 validation data, 2 torch initialisation; 3 is the epochs'."""
    return np.random.default_rng(np.random.SeedSequence([seed, split]))


def _epoch_seeds(seed: int, epoch: int) -> tuple[int, int]:
    """Epoch ``epoch``'s (batch order, dropout) torch seeds: from (seed, epoch) alone, so a resume repeats them."""
    order, dropout = np.random.SeedSequence([seed, 3, epoch]).generate_state(2, dtype=np.uint64)
    return int(order), int(dropout)


def _in_front(views: list[CameraSequence]) -> list[CameraSequence]:
    return [v for v in views if float(np.min(v.joints_3d[..., 2])) > MIN_JOINT_DEPTH_M]


def training_noise(opts: TrainLifterOptions) -> DetectorNoiseModel | ReplayedDetectorNoise:
    """The detector noise of the training and validation views: ``--detector-noise``'s file — a fitted model
    (``.json``) or a detector's recorded errors replayed (a bank, ``.npz``, over the shipped fitted model for
    the joints it did not record) — or the parametric model's defaults.

    Raises ValueError naming the file when it cannot be read as either.
    """
    if not opts.detector_noise:
        return DetectorNoiseModel()
    if Path(opts.detector_noise).suffix == ".npz":
        return bank_replay(opts.detector_noise)
    return DetectorNoiseModel.load(opts.detector_noise)


def build_training_views(opts: TrainLifterOptions) -> tuple[list[CameraSequence], dict[str, Any]]:
    """The training split after augmentation, and a description of it for the model card."""
    rng = _split_rng(opts.seed, 0)
    n_land = round(opts.terrestrial_fraction * opts.train_sequences)
    n_diver = opts.train_sequences - n_land
    n_station = round(opts.station_motions * n_diver)
    motions = []
    if n_diver - n_station:
        motions += generate_diver_sequences(n_diver - n_station, opts.frames, rng, opts.camera_rate_hz)
    if n_land:
        motions += generate_terrestrial_sequences(n_land, opts.frames, rng, opts.camera_rate_hz)
    if n_station:  # drawn last, so that a run without them draws the same data as before they existed
        motions += generate_diver_sequences(
            n_station, opts.frames, rng, opts.camera_rate_hz, behaviours=STATION_BEHAVIOURS, action_prefix="station"
        )
    camera = VirtualCamera(
        range_m=opts.view_range("camera_range"),
        follow_share=opts.follow_views,
        station_share=opts.station_views,
        station_range_m=opts.view_range("station_range"),
    )
    noise = training_noise(opts)
    views = make_camera_sequences(motions, rng, VIEWS_PER_ACTION, camera, noise)
    kept = _in_front(views)
    if opts.augment == "none":
        train = kept
    else:
        train = augment_dataset(kept, rng, angle_views_per_action=2 if opts.augment == "depth_angle" else 0)
    recipe = {
        "diver_sequences": n_diver,
        "station_sequences": n_station,
        "terrestrial_sequences": n_land,
        "views_per_action": VIEWS_PER_ACTION,
        "views": len(views),
        "views_dropped_too_close": len(views) - len(kept),
        "sequences_after_augmentation": len(train),
        "camera": camera,
        "noise": noise,
        "min_joint_depth_m": MIN_JOINT_DEPTH_M,
    }
    return train, recipe


def build_validation_views(opts: TrainLifterOptions) -> list[CameraSequence]:
    """Validation divers from their own seed stream: new bodies, motions and placements; no augmentation."""
    rng = _split_rng(opts.seed, 1)
    views: list[CameraSequence] = []
    # Redraw placements that come too close, so the split always has val_sequences views.
    motions = generate_diver_sequences(opts.val_sequences, opts.frames, rng, opts.camera_rate_hz)
    noise = training_noise(opts)
    for motion in motions:
        for _ in range(20):
            kept = _in_front(make_camera_sequences([motion], rng, 1, noise=noise))
            if kept:
                views.append(kept[0])
                break
    if not views:
        raise ValueError("no validation view kept the diver in front of the camera; try more --val-sequences")
    return views


# --------------------------------------------------------------------------- validation
@torch.no_grad()
def validate(model: TemporalLifter, views: Sequence[CameraSequence], batch_size: int = 16) -> ValidationResult:
    """MPJPE (mm), refined-2D error (px) and the pose-level score of ``model`` over whole sequences, in eval mode.

    Each sequence is edge-padded in front (the streaming lifter's track start) and run
    through the full-sequence form, one output per frame; the pose solver then places the
    diver from those outputs (:func:`~diverfollow.perception.lifter_validation.pose_score`,
    every :data:`~diverfollow.perception.lifter_validation.POSE_FRAME_STRIDE`-th frame; a
    3D-only model's with the detector's 2D, as the pipeline runs it), and the run-time pose checks
    judge the outputs' scale (:func:`~diverfollow.perception.lifter_validation.scale_checks`).
    """
    was_training = model.training
    device = next(model.parameters()).device
    model.eval()
    errors_3d, errors_2d, errors_det, ratios = [], [], [], []
    scored: list[CameraSequence] = []
    outputs: list[np.ndarray] = []
    try:
        for start in range(0, len(views), batch_size):
            chunk = views[start : start + batch_size]
            by_length: dict[int, list[CameraSequence]] = {}
            for v in chunk:
                by_length.setdefault(v.frames, []).append(v)
            for group in by_length.values():
                inputs = [normalise_pixels(fill_missing_keypoints(v.keypoints_2d), v.intrinsics) for v in group]
                x = torch.as_tensor(np.stack(inputs), dtype=torch.float32, device=device)
                out = model(pad_edges(x, model.receptive_field, model.causal)).cpu().numpy().astype(np.float64)
                for i, v in enumerate(group):
                    scored.append(v)
                    outputs.append(out[i])
                    errors_3d.append(np.linalg.norm(out[i, ..., :3] - v.joints_3d_root_relative, axis=-1).ravel())
                    ratios.append((limb_lengths(out[i, ..., :3]) / limb_lengths(v.joints_3d_root_relative)).ravel())
                    true_px = v.keypoints_2d_true
                    if model.out_features == 5:
                        refined_px = pixels_from_normalised(out[i, ..., 3:5], v.intrinsics)
                        errors_2d.append(np.linalg.norm(refined_px - true_px, axis=-1).ravel())
                    det = np.linalg.norm(v.keypoints_2d - true_px, axis=-1).ravel()
                    errors_det.append(det[np.isfinite(det)])
    finally:
        model.train(was_training)
    e3 = np.concatenate(errors_3d)
    checks = scale_checks(scored, outputs)
    size = image_size_errors(scored, outputs)
    return ValidationResult(
        float(1e3 * e3.mean()),
        float(np.concatenate(errors_2d).mean()) if errors_2d else math.nan,
        float(np.concatenate(errors_det).mean()),
        int(sum(v.frames for v in views)),
        float(np.concatenate(ratios).mean()),
        pose_score(scored, outputs, points_2d="refined" if model.out_features == 5 else "detector"),
        scale_refused=checks.refused_share,
        start_scale_refused=checks.start_refused_share,
        size_bias=size.bias,
        size_spread=size.spread,
    )


# --------------------------------------------------------------------------- device and checkpoints
def training_device(spec: str) -> torch.device:
    """The torch device ``--device`` names, checked to exist here (``auto``: cuda if there is one, else cpu).

    Raises:
        ValueError: a CUDA device this machine does not have (the message names ``--device``,
            the value and the devices there are).
    """
    name = ("cuda" if torch.cuda.is_available() else "cpu") if spec == "auto" else spec
    if name == "cpu":
        return torch.device("cpu")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    available = ", ".join(["cpu", *(f"cuda:{i}" for i in range(count))])
    if count == 0:
        why = "this torch is built without CUDA" if torch.version.cuda is None else "torch finds no CUDA GPU"
        raise ValueError(f"--device {spec!r}: no CUDA device here ({why}: torch {torch.__version__}); "
                         f"available: {available}")  # fmt: skip
    index = int(name.partition(":")[2] or 0)
    if index >= count:
        raise ValueError(f"--device {spec!r}: there is no CUDA device {index}; available: {available}")
    return torch.device("cuda", index)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A ``last.pt`` training checkpoint, read safely (tensors and plain values only) and checked for its fields.

    Raises:
        WeightsFileError: as :func:`~diverfollow.perception.lifter_weights.read_weights`.
    """
    return read_weights(path, WEIGHTS_FORMAT, CHECKPOINT_FIELDS, CHECKPOINT)


def _resumable_checkpoint(opts: TrainLifterOptions) -> dict[str, Any]:
    """``last.pt``'s contents, refused unless written with the same options (except those changing nothing)."""
    path = opts.checkpoint_folder / "last.pt"
    if not path.exists():
        raise WeightsFileError(path, "no such file: --resume continues the last.pt that a run with these --out "
                               "and --checkpoint-dir writes after every epoch", CHECKPOINT)  # fmt: skip
    payload = read_checkpoint(path)
    if not isinstance(payload["history"], list):
        raise WeightsFileError(path, "its history is not a list", CHECKPOINT)
    theirs = payload["options"]
    if isinstance(theirs, dict):
        theirs = {**OPTIONS_BEFORE_RECORDED, **theirs}
    check_resume_options(path, theirs, dataclasses.asdict(opts), RESUMABLE_CHANGES, CHECKPOINT)
    if len(payload["history"]) > opts.epochs:
        raise WeightsFileError(path, f"--resume: it has trained {len(payload['history'])} epochs already, more "
                               f"than --epochs {opts.epochs}", CHECKPOINT)  # fmt: skip
    return payload


def _restore_training(
    path: Path, payload: dict[str, Any], model: TemporalLifter, optimiser: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> tuple[list[EpochRecord], int, dict[str, torch.Tensor]]:  # fmt: skip
    """Load a checkpoint's state into ``model`` (on its device), ``optimiser`` and ``scheduler``.

    Returns:
        The history so far, the best epoch and its weights (CPU).

    Raises:
        WeightsFileError: a state that does not fit the model these options build.
    """
    model.load_state_dict(check_state_dict(path, model, payload["state_dict"], CHECKPOINT))
    best_state = check_state_dict(path, model, payload["best_state_dict"], CHECKPOINT)
    try:
        optimiser.load_state_dict(payload["optimiser"])
        scheduler.load_state_dict(payload["scheduler"])
        history = [EpochRecord.from_plain(record) for record in payload["history"]]
        best_epoch = int(payload["best_epoch"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        problem = (str(exc).strip().splitlines() or [""])[0][:160]
        raise WeightsFileError(path, f"its training state does not fit these options ({type(exc).__name__}: "
                               f"{problem})", CHECKPOINT) from None  # fmt: skip
    if not 1 <= best_epoch <= len(history):
        raise WeightsFileError(path, f"best epoch {best_epoch} is not one of its {len(history)} epochs", CHECKPOINT)
    return history, best_epoch, best_state


def _on_cpu(value: Any) -> Any:
    """``value`` (an optimiser's state dict) with its tensors on the CPU, so a checkpoint loads anywhere."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _on_cpu(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_on_cpu(v) for v in value)
    return value


# --------------------------------------------------------------------------- training
def _describe_model(model: TemporalLifter) -> str:
    widths = ",".join(str(w) for w in model.filter_widths)
    kind = "videopose5ch" if model.out_features == 5 else f"{model.out_features}-channel"
    return f"{kind} {model.channels}-channel, filter widths {widths}"


def train(opts: TrainLifterOptions, command: str | None = None) -> TrainResult:
    """Run the whole recipe of the module docstring; returns where the weights and card went.

    Raises:
        ValueError: a ``--device`` this machine does not have, or data without a usable view.
        WeightsFileError: an unusable ``--init-weights``, or ``--resume`` with an unreadable
            checkpoint or one written with other options. Both are raised before any data is made.
    """
    start = time.monotonic()
    budget = opts.max_minutes * 60.0 if opts.max_minutes > 0 else math.inf
    device = training_device(opts.device)
    if opts.threads:
        torch.set_num_threads(opts.threads)
    if device.type == "cuda":
        # cuDNN's default convolution kernels may add in any order: a resume must repeat the bits.
        torch.backends.cudnn.deterministic = True
    command = command or TRAIN_COMMAND
    out_dir = Path(opts.out)
    ckpt_dir = opts.checkpoint_folder

    # The checkpoint or the start weights are read (safely) and checked before any data is generated;
    # a resume starts from its checkpoint, not from --init-weights again.
    resumed = _resumable_checkpoint(opts) if opts.resume else None
    initial = opts.init_weights and resumed is None
    start_model = load_lifter(opts.init_weights, camera_rate_hz=opts.camera_rate_hz) if initial else None
    if resumed is not None:
        lineage = list(resumed["lineage"])
    else:
        lineage = training_lineage(opts.init_weights) if opts.init_weights else []

    torch.manual_seed(int(_split_rng(opts.seed, 2).integers(2**62)))
    model = TemporalLifter(
        filter_widths=opts.widths, channels=opts.channels, dropout=opts.dropout, causal=True,
        out_features=OUT_FEATURES[opts.architecture],
    )  # fmt: skip
    if start_model is not None:
        try:
            model.load_state_dict(start_model.state_dict())
        except RuntimeError:
            raise WeightsFileError(
                opts.init_weights, f"--init-weights is a {_describe_model(start_model)} model; these options build a "
                f"{_describe_model(model)} one (same --architecture, --channels and --filter-widths needed)",
            ) from None
    model.to(device)
    parameters = sum(p.numel() for p in model.parameters())
    config = model_config(model, opts.dropout)
    optimiser = torch.optim.Adam(model.parameters(), lr=opts.lr)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=opts.lr_decay)
    history: list[EpochRecord] = []
    best: EpochRecord | None = None
    best_state: dict[str, torch.Tensor] | None = None
    prior_seconds = 0.0
    earlier: list[dict[str, Any]] = []  # the invocations this one resumes, oldest first
    if resumed is not None:
        history, best_epoch, best_state = _restore_training(
            ckpt_dir / "last.pt", resumed, model, optimiser, scheduler
        )
        best = history[best_epoch - 1]
        prior_seconds = float(resumed["wall_seconds"])
        earlier = list(resumed["invocations"])
    device_name = describe_device(device)
    first_epoch = len(history) + 1

    def invocation(last_epoch: int) -> dict[str, Any]:
        return {"command": command, "first_epoch": first_epoch, "last_epoch": last_epoch,
                "wall_seconds": time.monotonic() - start, "device": device_name}  # fmt: skip

    train_views, recipe = build_training_views(opts)
    if not train_views:
        raise ValueError("every training view was dropped (diver too close to the camera); use more --train-sequences")
    val_views = build_validation_views(opts)
    windows = LifterWindows(train_views, opts.receptive_field, causal=True, frame_stride=opts.frame_stride)
    per_epoch = len(windows) if opts.samples_per_epoch == 0 else min(opts.samples_per_epoch, len(windows))
    bins = range_bins(windows.target_range_m)

    last_epoch_seconds = 0.0
    for epoch in range(first_epoch, opts.epochs + 1):
        if history and time.monotonic() - start + last_epoch_seconds > budget:
            break
        epoch_start = time.monotonic()
        order_seed, dropout_seed = _epoch_seeds(opts.seed, epoch)
        torch.manual_seed(dropout_seed)  # dropout draws from torch's default generators (CPU and CUDA)
        order = torch.Generator().manual_seed(order_seed)
        sampler: Iterable[int]
        range_drawn: tuple[int, ...] = ()
        if not opts.range_balance:
            sampler = RandomSampler(windows, replacement=False, num_samples=per_epoch, generator=order)
        else:
            drawn = range_balanced_draw(bins, per_epoch, order).tolist()
            sampler, range_drawn = drawn, tuple(int(n) for n in bins.drawn(drawn))
        loader = DataLoader(windows, batch_size=opts.batch_size, sampler=sampler, drop_last=False)
        model.train()
        lr = optimiser.param_groups[0]["lr"]
        total, seen = 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch}/{opts.epochs}", unit="batch", disable=opts.quiet, leave=False)
        for batch in bar:
            inputs, target_3d, target_2d = (t.to(device) for t in batch)
            pred = model.forward_strided(inputs)[:, 0]
            if model.out_features == 5:
                loss = lifter_loss(pred, target_3d, target_2d, opts.lambda_3d, opts.beta)
            else:  # the VideoPose3D baseline: 3D only
                loss = mpjpe(pred, target_3d)
            if opts.bone_weight > 0.0:
                loss = loss + opts.bone_weight * bone_length_loss(pred[..., :3], target_3d)
            if opts.size_weight > 0.0:
                loss = loss + opts.size_weight * image_size_loss(pred[..., :3], target_3d)
            if opts.direction_weight > 0.0:
                loss = loss + opts.direction_weight * bone_direction_loss(pred[..., :3], target_3d)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * inputs.shape[0]
            seen += inputs.shape[0]
            bar.set_postfix(loss=f"{total / seen:.4f}")
        bar.close()
        train_seconds = time.monotonic() - epoch_start
        scheduler.step()
        val = validate(model, val_views)
        last_epoch_seconds = time.monotonic() - epoch_start
        record = EpochRecord(epoch, total / max(seen, 1), seen, lr, val, last_epoch_seconds, train_seconds,
                             range_drawn)  # fmt: skip
        history.append(record)
        if not opts.quiet:
            tqdm.write(
                f"epoch {epoch}: loss {record.train_loss:.4f}, val MPJPE {val.mpjpe_mm:.1f} mm, "
                f"refined 2D {val.refined_2d_px:.2f} px (detector {val.detector_2d_px:.2f} px), "
                f"limb ratio {val.limb_ratio:.3f}, scale refused {100 * val.scale_refused:.1f} % "
                f"({100 * val.start_scale_refused:.1f} % at track starts), "
                f"image size {100 * val.size_bias:+.1f} ± {100 * val.size_spread:.1f} %, "
                f"translation {val.pose.median_cm:.1f} cm median "
                f"(depth {val.pose.depth_error_cm:+.1f} cm), {record.seconds:.0f} s"
            )
        # The file's "training" record: this epoch's figures in checkpoints, the run's in the final file.
        summary: dict[str, Any] = {
            "epoch": epoch, "val_mpjpe_mm": val.mpjpe_mm, "val_refined_2d_px": val.refined_2d_px,
            "val_limb_ratio": val.limb_ratio, "val_start_scale_refused": val.start_scale_refused,
            "val_size_bias": val.size_bias, "val_size_spread": val.size_spread,
            "val_translation_cm": val.pose.median_cm,
            "val_depth_error_cm": val.pose.depth_error_cm, "device": device_name,
        }  # fmt: skip
        if best is None or val.score(opts.select_by) < best.val.score(opts.select_by):
            best = record
            best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            save_weights(ckpt_dir / "best.pt", weights_payload(best_state, config, opts.camera_rate_hz, summary))
        assert best_state is not None
        save_weights(
            ckpt_dir / "last.pt",
            {
                **weights_payload(model.state_dict(), config, opts.camera_rate_hz, summary),
                "options": dataclasses.asdict(opts),
                "optimiser": _on_cpu(optimiser.state_dict()),
                "scheduler": scheduler.state_dict(),
                "history": [r.to_plain() for r in history],
                "best_epoch": best.epoch,
                "best_state_dict": best_state,
                "wall_seconds": prior_seconds + time.monotonic() - start,
                "lineage": lineage,
                "invocations": [*earlier, invocation(epoch)],
            },
        )
    assert best is not None and best_state is not None
    stopped_early = len(history) < opts.epochs
    wall = prior_seconds + time.monotonic() - start
    invocations = [*earlier, invocation(len(history))]
    device_names = trained_on(invocations)
    weights_path = out_dir / f"{opts.architecture}_{opts.config_name}.pt"
    summary = {
        "command": command,
        "seed": opts.seed,
        "best_epoch": best.epoch,
        "val_mpjpe_mm": best.val.mpjpe_mm,
        "val_refined_2d_px": best.val.refined_2d_px,
        "val_limb_ratio": best.val.limb_ratio,
        "val_scale_refused": best.val.scale_refused,
        "val_start_scale_refused": best.val.start_scale_refused,
        "val_size_bias": best.val.size_bias,
        "val_size_spread": best.val.size_spread,
        "val_translation_cm": best.val.pose.median_cm,
        "val_depth_error_cm": best.val.pose.depth_error_cm,
        "select_by": opts.select_by,
        "final_val_mpjpe_mm": history[-1].val.mpjpe_mm,
        "wall_seconds": wall,
        "parameters": parameters,
        "device": device_names,
        "train_windows": sum(r.samples for r in history),
        "train_loop_seconds": sum(r.train_seconds for r in history),
        "lineage": lineage,
        "invocations": invocations,
    }
    save_weights(weights_path, weights_payload(best_state, config, opts.camera_rate_hz, summary))
    card = model_card(
        opts, command=command, recipe=recipe, history=history, best=best, wall_seconds=wall, parameters=parameters,
        train_windows=len(windows), weights_name=weights_path.name, stopped_early=stopped_early, lineage=lineage,
        device=device_names, invocations=invocations, range_bins=bins,
    )  # fmt: skip
    card_path = out_dir / "README.md"
    write_atomic(card_path, card.encode())
    os.chmod(card_path, 0o644)
    return TrainResult(weights_path, card_path, history, best.epoch, wall, stopped_early)


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse the options, train, print where the weights and the card went."""
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        opts = parse_options(
            TrainLifterOptions, args, "Train the VideoPose5CH lifter and write its weights and model card."
        )
    except ValueError as exc:
        print(f"train_lifter: error: {exc}", file=sys.stderr)
        return 2
    command = " ".join(shlex.quote(a) for a in [*TRAIN_COMMAND.split(), *args])
    try:
        result = train(opts, command)
    except ValueError as exc:  # a bad --device, --init-weights or checkpoint (WeightsFileError): one line
        print(f"train_lifter: error: {exc}", file=sys.stderr)
        return 2
    best = result.history[result.best_epoch - 1]
    stopped = (f"; stopped at the budget after epoch {result.history[-1].epoch} of {opts.epochs}: continue with "
               "the same command and --resume" if result.stopped_early else "")  # fmt: skip
    print(
        f"wrote {result.weights_path} (best epoch {result.best_epoch} by {opts.select_by}: val MPJPE "
        f"{best.val.mpjpe_mm:.1f} mm, refined 2D {best.val.refined_2d_px:.2f} px, translation "
        f"{best.val.pose.median_cm:.1f} cm median) and {result.card_path} in {result.wall_seconds / 60:.1f} min"
        f"{stopped}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
