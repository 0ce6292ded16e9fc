"""Train the 2D diver keypoint detector (HeatmapNet) on rendered datasets, with validation PCK per range band.

Run as ``python -m diverfollow.perception.train_detector``::

    python -m diverfollow.perception.train_detector --data runs/det_train --val-data runs/det_val \\
        --out perception/weights/detector_w32-64_s128.pt --checkpoint runs/detector.ckpt.pt --minutes 60

The recipe:

1. **Data**: the training dataset's usable frames (:class:`~diverfollow.perception.detector_dataset.KeypointCrops`:
   a diver box, ≥ 4 visible joints, within the water's visibility range) held in memory as
   regions around the diver, each batch augmented (scale, rotation, shift, mirror, colour)
   with the labels moved exactly; Gaussian heatmap targets with visibility weights.
2. **Training**: Adam, a cosine or step learning-rate schedule stepped once per epoch,
   the visibility-weighted mean squared heatmap error. Every draw (initialisation, sample
   order, augmentation) comes from ``--seed``: epoch e's order and augmentation from
   ``SeedSequence([seed, 3, e])`` alone, so a resumed run repeats an uninterrupted one bit
   for bit.
3. **Validation** each epoch through the frame-level path the env uses, shared with the
   held-out evaluation command (:mod:`~diverfollow.perception.detector_eval`;
   :class:`~diverfollow.perception.keypoint_detector.TorchKeypointDetector.detect_batch` on
   the full frame, crop cut around the true diver box grown by ``--val-box-expand`` as a
   tracker's box would be): PCK@0.05 of the box diagonal over the visible joints (a joint
   reported missing counts as a miss), the mean pixel error of the found visible joints and
   the missing rate, for the eval's range bands (``RANGE_BANDS_M``) and all frames.
4. **Checkpoint** every epoch to ``--checkpoint`` (atomic; ``--resume`` continues from it);
   on every improvement of the validation PCK (all frames), the weights (``--out``,
   :mod:`~diverfollow.perception.detector_weights`) and their model card (``--out`` with
   ``.md``, :mod:`~diverfollow.perception.detector_card`), so a killed run leaves its best
   weights with a card. ``--minutes`` stops cleanly after the last epoch that fits.
"""

from __future__ import annotations

import dataclasses
import math
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from diverfollow.cli import error_exit, option, parse_integers, parse_options
from diverfollow.io import OutputPathError, check_output_file, write_atomic
from diverfollow.perception.detector_card import detector_card
from diverfollow.perception.detector_dataset import Augmentation, KeypointCrops, ShardReader
from diverfollow.perception.detector_eval import (
    BANDS,
    DEFAULT_BOX_EXPAND,
    PCK_FRACTION,
    BandResult,
    band_of,
    band_results,
    detect_dataset,
    expand_box,
    pck_hits,
)
from diverfollow.perception.detector_net import HeatmapNet, normalise_crops
from diverfollow.perception.detector_weights import (
    TRAIN_COMMAND,
    detector_config,
    detector_payload,
    load_detector,
    save_detector_weights,
)
from diverfollow.perception.heatmap_decoding import DEFAULT_MIN_CONFIDENCE, DEFAULT_SIGMA
from diverfollow.perception.keypoint_detector import TorchKeypointDetector
from diverfollow.perception.lifter_card import describe_device
from diverfollow.perception.lifter_weights import WeightsFileError, check_resume_options, read_weights

__all__ = [
    "BANDS",
    "PCK_FRACTION",
    "BandResult",
    "EpochRecord",
    "TrainDetectorOptions",
    "TrainResult",
    "band_of",
    "expand_box",
    "main",
    "pck_hits",
    "read_checkpoint",
    "train",
    "validate",
]

#: ``format`` of a training checkpoint (model, optimiser, schedule, history: everything a resume needs).
CHECKPOINT_FORMAT = "diverfollow.detector-checkpoint/1"
CHECKPOINT_FIELDS = ("options", "epoch", "model_config", "state_dict", "optimiser", "scheduler", "history")
#: Options that may differ between a checkpoint's run and the run resuming it (they change no result).
RESUMABLE_CHANGES = ("resume", "minutes", "threads", "quiet", "checkpoint")


@dataclass
class TrainDetectorOptions:
    """Options of ``python -m diverfollow.perception.train_detector``."""

    data: str = option(
        "", "training dataset folder (make_detector_data --out); several, comma-separated, are read in order as one "
        "training set (e.g. a general set and one that adds a hard behaviour)",
    )
    val_data: str = option("", "validation dataset folder: other seeds than --data")
    out: str = option("perception/weights/detector.pt", "weights file; its model card goes beside it as <out>.md")
    checkpoint: str = option("", "per-epoch checkpoint file; empty: <out without .pt>.ckpt.pt")
    resume: bool = option(False, "continue from --checkpoint (same options; --epochs may not change)")
    init_weights: str = option(
        "", "start from this detector weights file (fine-tuning; its architecture must match the options, or "
        "have fewer branches: the net is then grown from it, HeatmapNet.grow_from); its training record joins the "
        "card's lineage",
    )
    epochs: int = option(40, "training epochs (the cosine schedule spans them)")
    minutes: float = option(0.0, "wall-time budget (min): stop after the last epoch that fits; 0: none")
    batch_size: int = option(32, "crops per optimisation step")
    samples_per_epoch: int = option(0, "training crops per epoch; 0: every usable frame once")
    lr: float = option(0.002, "Adam learning rate at the start")
    lr_schedule: str = option(
        "cosine", "cosine (to lr/100 at the last epoch) or step (x0.1 at 2/3 and 8/9 of the epochs)",
        choices=("cosine", "step"),
    )
    weight_decay: float = option(0.0, "Adam L2 weight decay")
    input_size: int = option(128, "network crop side (px)")
    widths: str = option("32,64", "channels of each branch, highest resolution first (comma-separated)")
    stem_blocks: int = option(1, "basic blocks in the stem")
    num_modules: int = option(3, "multi-resolution fusion modules")
    blocks_per_module: int = option(1, "basic blocks per branch in each module")
    sigma: float = option(DEFAULT_SIGMA, "Gaussian sigma of the heatmap targets (heatmap px)")
    occluded_weight: float = option(0.5, "loss weight of an occluded joint inside the image (visible: 1)")
    foreground_weight: float = option(
        9.0, "extra loss weight of heatmap pixels under the target peak: w·(1 + a·target)·(pred − target)²; "
        "0 is plain MSE (measured: plain MSE sat at the all-zero plateau for 7 epochs)",
    )
    aug_scale: float = option(0.25, "crop scale jitter: U(1 - s, 1 + s)")
    aug_rotation_deg: float = option(30.0, "crop rotation jitter: U(-r, r) degrees")
    aug_translation: float = option(0.1, "crop shift jitter per axis: U(-t, t) x the box's longer side")
    aug_flip: float = option(0.5, "probability of a left-right mirror")
    aug_colour: float = option(0.1, "per-channel gain jitter U(1 - k, 1 + k); brightness and contrast scale with it")
    store_size: int = option(160, "side (px) of the region kept in memory per training frame")
    max_train_frames: int = option(
        0, "read at most this many training frames (the first) of each --data folder; 0: all"
    )
    max_val_frames: int = option(0, "read at most this many validation frames (the first); 0: all")
    val_box_expand: float = option(
        DEFAULT_BOX_EXPAND, "validation box: the true box's sides scaled by this about its centre"
    )
    min_confidence: float = option(DEFAULT_MIN_CONFIDENCE, "heatmap peak below which a joint is missing")
    flip_test: bool = option(
        False, "validate with the flip test (heatmaps averaged with the mirrored crop's) and record it in the weights"
    )
    seed: int = option(0, "seed of every random draw (initialisation, sample order, augmentation)")
    threads: int = option(0, "torch CPU threads; 0: torch's default")
    quiet: bool = option(False, "no per-epoch lines")

    def __post_init__(self) -> None:
        if not self.data_folders:
            raise ValueError("--data is required: a dataset folder written by make_detector_data (or several, "
                             "comma-separated)")  # fmt: skip
        if not self.val_data:
            raise ValueError("--val-data is required: a dataset folder of other seeds than --data")
        for name in ("epochs", "batch_size", "input_size", "num_modules", "blocks_per_module", "store_size"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        for name in ("samples_per_epoch", "stem_blocks", "max_train_frames", "max_val_frames", "threads", "seed"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 0, got {value!r}")
        for name in ("lr", "sigma", "val_box_expand"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {value!r}")
        for name in ("weight_decay", "foreground_weight"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {value!r}")
        if not (math.isfinite(self.minutes) and self.minutes >= 0):
            raise ValueError(f"--minutes must be >= 0 (0: no budget), got {self.minutes!r}")
        for name in ("occluded_weight", "min_confidence"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise ValueError(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(self, name)!r}")
        if self.lr_schedule not in ("cosine", "step"):
            raise ValueError(f"--lr-schedule must be cosine or step, got {self.lr_schedule!r}")
        if not self.out.endswith(".pt"):
            raise ValueError(f"--out must name a .pt weights file, got {self.out!r}")
        _ = self.branch_widths
        try:
            self.augmentation()
        except ValueError as error:
            raise ValueError(f"--aug-*: {error}") from None

    @property
    def data_folders(self) -> tuple[str, ...]:
        """``data`` split into its folders (empty entries dropped)."""
        return tuple(folder.strip() for folder in self.data.split(",") if folder.strip())

    @property
    def branch_widths(self) -> tuple[int, ...]:
        """``widths`` parsed."""
        widths = parse_integers(self.widths)
        if len(widths) < 2 or min(widths) < 1:
            raise ValueError(f"--widths must be two or more comma-separated positive integers, got {self.widths!r}")
        return widths

    @property
    def checkpoint_path(self) -> Path:
        return Path(self.checkpoint) if self.checkpoint else Path(self.out[: -len(".pt")] + ".ckpt.pt")

    @property
    def card_path(self) -> Path:
        return Path(self.out).with_suffix(".md")

    def augmentation(self) -> Augmentation:
        return Augmentation(
            scale=self.aug_scale, rotation_deg=self.aug_rotation_deg, translation=self.aug_translation,
            flip_probability=self.aug_flip, brightness=1.5 * self.aug_colour, contrast=2.5 * self.aug_colour,
            colour=self.aug_colour,
        )  # fmt: skip

    def build_model(self) -> HeatmapNet:
        return HeatmapNet(
            input_size=self.input_size, widths=self.branch_widths, stem_blocks=self.stem_blocks,
            num_modules=self.num_modules, blocks_per_module=self.blocks_per_module,
        )  # fmt: skip


class EpochRecord(NamedTuple):
    """One epoch: ``seconds`` its whole wall time, ``train_seconds`` its training loop's (s)."""

    epoch: int
    train_loss: float
    samples: int
    lr: float
    val: dict[str, BandResult]
    seconds: float
    train_seconds: float

    def to_plain(self) -> dict[str, Any]:
        return {**self._asdict(), "val": {k: v._asdict() for k, v in self.val.items()}}

    @classmethod
    def from_plain(cls, record: dict[str, Any]) -> EpochRecord:
        return cls(**{**record, "val": {k: BandResult(**v) for k, v in record["val"].items()}})


class TrainResult(NamedTuple):
    weights_path: Path
    card_path: Path
    checkpoint_path: Path
    history: list[EpochRecord]
    best_epoch: int
    wall_seconds: float
    stopped_early: bool


# --------------------------------------------------------------------------- validation
def validate(
    model: HeatmapNet, reader: ShardReader, *, sigma: float, min_confidence: float, box_expand: float,
    batch_size: int = 32, flip_test: bool = False,
) -> dict[str, BandResult]:  # fmt: skip
    """The detector's figures per range band on ``reader``'s usable frames, through ``detect_batch`` (module doc).

    The path is :mod:`~diverfollow.perception.detector_eval`'s, which the held-out evaluation
    command shares: the figures here are the ones it reports for the same weights and data.
    """
    was_training = model.training
    detector = TorchKeypointDetector(model, sigma=sigma, min_confidence=min_confidence, flip_test=flip_test)
    try:
        detections = detect_dataset(detector, reader, box_expand=box_expand, batch_size=batch_size)
    finally:
        model.train(was_training)
    return band_results(detections, PCK_FRACTION)


# --------------------------------------------------------------------------- training
def _epoch_rng(seed: int, epoch: int) -> np.random.Generator:
    """Epoch ``epoch``'s sample order and augmentation: from (seed, epoch) alone, so a resume repeats them."""
    return np.random.default_rng(np.random.SeedSequence([seed, 3, epoch]))


def _scheduler(optimiser: torch.optim.Optimizer, opts: TrainDetectorOptions) -> torch.optim.lr_scheduler.LRScheduler:
    if opts.lr_schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(
            optimiser, T_max=max(opts.epochs - 1, 1), eta_min=opts.lr / 100.0
        )
    milestones = sorted({max(1, round(opts.epochs * 2 / 3)), max(1, round(opts.epochs * 8 / 9))})
    return torch.optim.lr_scheduler.MultiStepLR(optimiser, milestones=milestones, gamma=0.1)


def weighted_mse(
    predicted: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, foreground_weight: float = 0.0
) -> torch.Tensor:
    """Visibility-weighted heatmap MSE: mean over batch, joints and pixels of w_j·(1 + a·target)·(pred − target)².

    ``a`` = ``foreground_weight`` weighs the pixels under the Gaussian peak up. With plain
    MSE (a = 0) the ~1 % of pixels near a joint carry almost none of the loss, and a net
    from scratch first learns to output zeros and stays there for thousands of steps
    (measured here: 300 steps on 600 frames, median error 62 px of a 128 px crop with
    a = 0 and lr 1e-3, i.e. chance, against 32 px with a = 9 and lr 2e-3).
    """
    pixel_weights = weights[:, :, None, None] * (1.0 + foreground_weight * target)
    return (pixel_weights * (predicted - target) ** 2).mean()


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A training checkpoint, read safely (tensors and plain values only) and checked for its fields.

    Raises:
        WeightsFileError: as :func:`~diverfollow.perception.lifter_weights.read_weights`.
    """
    return read_weights(path, CHECKPOINT_FORMAT, CHECKPOINT_FIELDS, "detector checkpoint", TRAIN_COMMAND)


def _resumable_checkpoint(opts: TrainDetectorOptions) -> dict[str, Any]:
    """``--checkpoint``'s contents, refused unless written with the same options (except those changing nothing)."""
    path = opts.checkpoint_path
    payload = read_checkpoint(path)
    check_resume_options(path, payload["options"], dataclasses.asdict(opts), RESUMABLE_CHANGES, "detector checkpoint")
    return payload


def train(opts: TrainDetectorOptions, command: str = "") -> TrainResult:
    """Run the recipe of the module docstring; returns where the weights, card and checkpoint went.

    Raises:
        DatasetError: an unreadable dataset, or one without a usable frame.
        WeightsFileError: ``--resume`` with an unreadable checkpoint or one of other options.
    """
    start = time.monotonic()
    budget = opts.minutes * 60.0 if opts.minutes > 0 else math.inf
    if opts.threads:
        torch.set_num_threads(opts.threads)
    command = command or TRAIN_COMMAND
    resumed = _resumable_checkpoint(opts) if opts.resume else None
    initial = load_detector(opts.init_weights) if opts.init_weights and resumed is None else None  # before the data
    train_readers = [ShardReader(folder, opts.max_train_frames) for folder in opts.data_folders]
    val_reader = ShardReader(opts.val_data, opts.max_val_frames)
    crops = KeypointCrops(
        train_readers, input_size=opts.input_size, store_size=opts.store_size, sigma=opts.sigma,
        occluded_weight=opts.occluded_weight,
    )  # fmt: skip
    load_seconds = time.monotonic() - start
    augmentation = opts.augmentation()

    torch.manual_seed(opts.seed)
    model = opts.build_model()
    optimiser = torch.optim.Adam(model.parameters(), lr=opts.lr, weight_decay=opts.weight_decay)
    scheduler = _scheduler(optimiser, opts)
    history: list[EpochRecord] = []
    prior_seconds = 0.0
    lineage: list[dict[str, Any]] = []  # earlier training runs, oldest first
    if initial is not None:
        if detector_config(initial.model) == detector_config(model):
            model.load_state_dict(initial.model.state_dict())
        elif len(initial.model.widths) < len(model.widths):
            try:
                model.grow_from(initial.model)
            except ValueError as error:
                raise WeightsFileError(opts.init_weights, f"--init-weights: {error}", "detector weights") from None
        else:
            raise WeightsFileError(
                opts.init_weights, f"--init-weights has the architecture {detector_config(initial.model)}, "
                f"these options build {detector_config(model)}", "detector weights",
            )  # fmt: skip
        earlier = initial.training
        lineage = [*earlier.get("lineage", []), {
            "command": earlier.get("command", ""), "epochs": earlier.get("epoch", 0), "weights": opts.init_weights,
        }]  # fmt: skip
    if resumed is not None:
        model.load_state_dict(resumed["state_dict"])
        optimiser.load_state_dict(resumed["optimiser"])
        scheduler.load_state_dict(resumed["scheduler"])
        history = [EpochRecord.from_plain(r) for r in resumed["history"]]
        prior_seconds = float(resumed.get("wall_seconds", 0.0))
        lineage = [*resumed.get("lineage", []), {"command": resumed.get("command", ""), "epochs": len(history)}]
    device = describe_device(next(model.parameters()).device)
    threads = torch.get_num_threads()
    data = {
        "train": [reader.describe() for reader in train_readers], "val": val_reader.describe(),
        "train_frames_used": len(crops),
        "train_skipped": dict(crops.skipped), "store_size": opts.store_size, "store_margin": crops.store_margin,
        "load_seconds": load_seconds,
    }  # fmt: skip
    per_epoch = min(opts.samples_per_epoch, len(crops)) if opts.samples_per_epoch else len(crops)
    best_of = [r.val["all"].pck for r in history]
    best_epoch = history[int(np.nanargmax(best_of))].epoch if history and np.any(np.isfinite(best_of)) else 0
    stopped_early = False

    def summary(epoch: int) -> dict[str, Any]:
        return {
            "command": command, "seed": opts.seed, "epoch": epoch, "best_epoch": best_epoch,
            "wall_seconds": prior_seconds + time.monotonic() - start, "device": device, "threads": threads,
            "val": {k: v._asdict() for k, v in history[best_epoch - 1].val.items()} if best_epoch else {},
            "lineage": lineage,
        }  # fmt: skip

    def write_card() -> None:
        card = detector_card(
            opts, command=command, history=history, best_epoch=best_epoch, data=data, device=device, threads=threads,
            parameters=model.num_parameters, wall_seconds=prior_seconds + time.monotonic() - start,
            weights_name=Path(opts.out).name, stopped_early=stopped_early, lineage=lineage,
        )  # fmt: skip
        write_atomic(opts.card_path, card.encode())

    last_epoch_seconds = 0.0
    for epoch in range(len(history) + 1, opts.epochs + 1):
        if history and time.monotonic() - start + last_epoch_seconds > budget:
            stopped_early = True
            break
        epoch_start = time.monotonic()
        rng = _epoch_rng(opts.seed, epoch)
        order = crops.epoch_order(rng, per_epoch)
        lr = float(optimiser.param_groups[0]["lr"])
        model.train()
        total, seen = 0.0, 0
        for first in range(0, len(order), opts.batch_size):
            batch = crops.batch(order[first : first + opts.batch_size], rng, augmentation)
            predicted = model(torch.from_numpy(normalise_crops(batch.crops)))
            loss = weighted_mse(predicted, torch.from_numpy(batch.heatmaps), torch.from_numpy(batch.weights),
                                opts.foreground_weight)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(batch.indices)
            seen += len(batch.indices)
        train_seconds = time.monotonic() - epoch_start
        scheduler.step()
        val = validate(model, val_reader, sigma=opts.sigma, min_confidence=opts.min_confidence,
                       box_expand=opts.val_box_expand, flip_test=opts.flip_test)  # fmt: skip
        last_epoch_seconds = time.monotonic() - epoch_start
        record = EpochRecord(epoch, total / max(seen, 1), seen, lr, val, last_epoch_seconds, train_seconds)
        history.append(record)
        improved = best_epoch == 0 or val["all"].pck > history[best_epoch - 1].val["all"].pck
        if improved:
            best_epoch = epoch
            payload = detector_payload(model, opts.sigma, opts.min_confidence, summary(epoch), opts.flip_test)
            save_detector_weights(opts.out, payload)
        save_detector_weights(opts.checkpoint_path, {
            "format": CHECKPOINT_FORMAT, "options": dataclasses.asdict(opts), "epoch": epoch,
            "model_config": detector_config(model),
            "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
            "optimiser": optimiser.state_dict(), "scheduler": scheduler.state_dict(),
            "history": [r.to_plain() for r in history], **summary(epoch),
        })  # fmt: skip
        if improved:
            write_card()
        if not opts.quiet:
            v = val["all"]
            print(f"epoch {epoch}/{opts.epochs}: loss {record.train_loss:.5f}, lr {lr:.2g}, val PCK@0.05 {v.pck:.3f} "
                  f"(close {val['close'].pck:.3f}, medium {val['medium'].pck:.3f}, long {val['long'].pck:.3f}), "
                  f"{v.mean_px:.2f} px, missing {v.missing_rate:.3f}, {seen / train_seconds:.0f} crops/s, "
                  f"{record.seconds:.0f} s{' *' if improved else ''}", flush=True)  # fmt: skip
    if not history:
        raise ValueError("no epoch ran")
    stopped_early = stopped_early or len(history) < opts.epochs
    write_card()
    return TrainResult(Path(opts.out), opts.card_path, opts.checkpoint_path, history, best_epoch,
                       prior_seconds + time.monotonic() - start, stopped_early)  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, train, print where the weights and card went (one ``error:`` line on bad input)."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        opts = parse_options(TrainDetectorOptions, args, __doc__ or "")
        check_output_file(opts.out, "--out")
        check_output_file(opts.checkpoint_path, "--checkpoint")
        if opts.resume and not opts.checkpoint_path.is_file():
            raise ValueError(f"--resume: no checkpoint {str(opts.checkpoint_path)!r} to continue from")
        command = " ".join(shlex.quote(a) for a in [*TRAIN_COMMAND.split(), *args])
        result = train(opts, command)
    except (ValueError, OutputPathError, OSError) as error:
        raise error_exit(error) from None
    best = result.history[result.best_epoch - 1].val["all"]
    print(f"wrote {result.weights_path} (best epoch {result.best_epoch}: val PCK@0.05 {best.pck:.3f}, "
          f"{best.mean_px:.2f} px) and {result.card_path} in {result.wall_seconds / 60:.1f} min")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
