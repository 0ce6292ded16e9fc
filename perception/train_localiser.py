"""Train the person localiser on rendered frames, and write its weights with a model card beside them.

Run as ``python -m diverfollow.perception.train_localiser --data DIR --val-data DIR --out
perception/weights/localiser_<name>.pt``. The recipe:

1. **Data**: every frame of the ``--data`` and ``--val-data`` datasets
   (:mod:`~diverfollow.perception.detector_data` shards, read by
   :class:`~diverfollow.perception.detector_dataset.ShardReader`), letterboxed to the
   network input once and kept in memory (57.6 kB a frame at 160×120). A frame is
   *present* when its diver has at least :data:`MIN_DIVER_PIXELS` rendered pixels and is
   nearer than the water's visibility range; *empty* when no diver pixel is in the image;
   *faint* otherwise (a sliver at the edge, or a diver the water hides). Present frames
   teach a centre Gaussian and the box size; empty and faint frames an all-zero heatmap:
   "no diver" is what the localiser must say when nothing usable is in view.
2. **Training**: ``--steps`` Adam steps of ``--batch-size`` frames, cosine learning-rate
   decay over the steps, CenterNet's loss (penalty-reduced focal loss on the centre heatmap,
   L1 on the log box size at the centre cell); seeded augmentation per step (mirror, gain
   and offset of the intensities). Batch order and augmentation follow from
   (``--seed``, step) alone, so a resumed run draws what an uninterrupted one would.
3. **Checkpoints** every ``--checkpoint-every`` steps, at the budget (``--minutes``) and on
   Ctrl-C (after the step under way): ``<checkpoint-dir>/last.pt`` (model, optimiser, step, options; atomic). A rerun
   with the same options resumes from it; other options are refused (``--fresh`` starts over).
4. **Calibration and measurement** on the validation set: the no-diver threshold is the
   smallest of 0.05, 0.10, …, 0.95 whose wrong-box rate (a box on a frame without a diver,
   or a box with IoU < :data:`WRONG_IOU` to the diver's) is at most ``--max-wrong-rate`` on
   the even-indexed validation frames; every figure of the card is measured on the
   odd-indexed ones, which the threshold never saw: detection rate (IoU ≥
   :data:`DETECTED_IOU`) and mean IoU per range band, false-positive rate on empty frames,
   wrong-box rate, and the localiser's time per frame.

The weights go to ``--out`` (:func:`~diverfollow.perception.localiser.save_localiser_weights`),
the card to the same path with ``.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import shlex
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from tqdm import tqdm

from diverfollow.cli import error_exit, option, parse_integers, parse_options
from diverfollow.io import check_output_dir, check_output_file, write_atomic
from diverfollow.perception.detector_dataset import DatasetError, ShardReader
from diverfollow.perception.heatmap_decoding import crop_to_heatmap, gaussian_heatmaps
from diverfollow.perception.lifter_card import describe_device
from diverfollow.perception.lifter_weights import WeightsFileError, check_state_dict, read_weights
from diverfollow.perception.localiser import (
    LOCALISER_STRIDE,
    LOCALISER_WEIGHTS_FORMAT,
    Letterbox,
    Localiser,
    LocaliserNet,
    box_iou,
    decode_localiser,
    localiser_payload,
    normalise_frames,
    save_localiser_weights,
)
from diverfollow.perception.metrics import range_band

__all__ = [
    "LocaliserFrames",
    "LocaliserMetrics",
    "TrainLocaliserOptions",
    "evaluate",
    "load_frames",
    "localiser_loss",
    "main",
    "train",
]

#: A diver with fewer rendered pixels than this is not something to find (a sliver at the edge).
MIN_DIVER_PIXELS = 100
#: IoU at or above which a located box counts as a detection.
DETECTED_IOU = 0.5
#: IoU below which a located box counts as wrong.
WRONG_IOU = 0.3
#: The thresholds calibration chooses from.
THRESHOLDS = tuple(round(0.05 * k, 2) for k in range(1, 20))
#: Range bands of the card: the paper's, then the dataset's whole span in four bins (m).
RANGE_BINS_M = ((1.5, 3.0), (3.0, 6.0), (6.0, 10.0), (10.0, 14.0))
#: Fewer empty validation frames than this and the card says the false-positive rate is weak.
MIN_EMPTY_FRAMES = 50
CHECKPOINT_KIND = "localiser checkpoint"
COMMAND = "python -m diverfollow.perception.train_localiser"
#: Options that a resumed run may change (they do not change what is trained).
RESUMABLE_CHANGES = ("minutes", "quiet", "threads", "fresh", "checkpoint_every")


@dataclass
class TrainLocaliserOptions:
    """Options of ``python -m diverfollow.perception.train_localiser``."""

    data: str = option("", "training dataset folder (make_detector_data --out)")
    val_data: str = option("", "validation dataset folder (another seed than the training one)")
    out: str = option("perception/weights/localiser_w24_160x120.pt", "weights file; the card goes beside it (.md)")
    steps: int = option(20000, "Adam steps (the cosine learning-rate schedule spans them)")
    minutes: float = option(0.0, "wall-time budget (min): checkpoint, calibrate and write before it; 0: none")
    batch_size: int = option(32, "frames per step")
    lr: float = option(0.002, "peak Adam learning rate")
    widths: str = option("24,48", "channels of the stride-4 and stride-8 branches")
    num_modules: int = option(2, "HRNet fusion modules")
    input_width: int = option(160, "network input width (px, multiple of 8)")
    input_height: int = option(120, "network input height (px, multiple of 8)")
    sigma: float = option(1.5, "centre Gaussian sigma (output cells)")
    size_weight: float = option(1.0, "weight of the L1 log-size term")
    max_frames: int = option(0, "use only the first N training frames; 0: all")
    val_max_frames: int = option(0, "use only the first N validation frames; 0: all")
    max_wrong_rate: float = option(0.01, "calibration: largest wrong-box rate allowed on the calibration half")
    seed: int = option(0, "seed of initialisation, batch order and augmentation")
    checkpoint_dir: str = option("runs/train_localiser", "folder of last.pt (resumed from when it matches)")
    checkpoint_every: int = option(500, "steps between checkpoints")
    fresh: bool = option(False, "ignore an existing checkpoint and start over")
    threads: int = option(1, "torch CPU threads")
    quiet: bool = option(False, "no progress bar")

    def __post_init__(self) -> None:
        if not self.data or not self.val_data:
            raise ValueError("--data and --val-data must name dataset folders (make_detector_data --out)")
        for name in ("steps", "batch_size", "num_modules", "checkpoint_every", "threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value!r}")
        for name in ("max_frames", "val_max_frames", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 0, got {value!r}")
        for name in ("lr", "sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {value!r}")
        if not (math.isfinite(self.minutes) and self.minutes >= 0):
            raise ValueError(f"--minutes must be >= 0 (0: no budget), got {self.minutes!r}")
        if not (math.isfinite(self.size_weight) and self.size_weight >= 0):
            raise ValueError(f"--size-weight must be >= 0, got {self.size_weight!r}")
        if not (0.0 <= self.max_wrong_rate <= 1.0):
            raise ValueError(f"--max-wrong-rate must be in [0, 1], got {self.max_wrong_rate!r}")
        if not self.out.endswith(".pt"):
            raise ValueError(f"--out must be a .pt file path, got {self.out!r}")
        _ = self.branch_widths

    @property
    def branch_widths(self) -> tuple[int, int]:
        """``widths`` parsed: two positive integers."""
        parsed = parse_integers(self.widths)
        if len(parsed) != 2 or min(parsed) < 1:
            raise ValueError(f"--widths must be two comma-separated positive integers such as 24,48, "
                             f"got {self.widths!r}")  # fmt: skip
        return parsed[0], parsed[1]

    def training_options(self) -> dict[str, Any]:
        """The options that fix what is trained (a checkpoint must match them to be resumed)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in RESUMABLE_CHANGES}


# --------------------------------------------------------------------------- data
class LocaliserFrames(NamedTuple):
    """A dataset letterboxed for the localiser, in memory.

    Attributes:
        images: (N, h, w, 3) uint8 letterboxed frames.
        boxes_in: (N, 4) the diver's box in input px (NaN without a diver pixel).
        boxes_px: (N, 4) the same in frame px (the dataset's ``box_px``).
        present: (N,) a diver to find (module docstring); empty: (N,) no diver pixel at all.
        range_m: (N,) camera-to-Spine range (m).
        letterbox: the frames' letterbox.
        description: :meth:`ShardReader.describe` of the folder.
    """

    images: NDArray[np.uint8]
    boxes_in: NDArray[np.float64]
    boxes_px: NDArray[np.float64]
    present: NDArray[np.bool_]
    empty: NDArray[np.bool_]
    range_m: NDArray[np.float64]
    letterbox: Letterbox
    description: dict[str, Any]

    def __len__(self) -> int:
        return len(self.images)


def load_frames(folder: str | Path, input_width: int, input_height: int, max_frames: int = 0) -> LocaliserFrames:
    """Every frame of a dataset folder, letterboxed, with the labels the localiser learns (module docstring).

    Raises:
        DatasetError: the folder cannot be read (one line).
    """
    reader = ShardReader(folder, max_frames=max_frames)
    letterbox = Letterbox.fit(*reader.image_size, input_width, input_height)
    images: list[NDArray[np.uint8]] = []
    boxes, pixels, ranges, visibility = [], [], [], []
    for shard in reader.shards:
        arrays = reader.shard_arrays(shard)
        images.extend(letterbox.apply(image) for image in arrays["images"])
        boxes.append(arrays["box_px"].astype(np.float64))
        pixels.append(arrays["diver_pixels"])
        ranges.append(arrays["range_m"].astype(np.float64))
        visibility.append(arrays["visibility_range_m"].astype(np.float64))
    box_px = np.concatenate(boxes)
    diver_pixels = np.concatenate(pixels)
    range_m, visibility_m = np.concatenate(ranges), np.concatenate(visibility)
    has_box = np.all(np.isfinite(box_px), axis=1)
    present = has_box & (diver_pixels >= MIN_DIVER_PIXELS) & (range_m <= visibility_m)
    return LocaliserFrames(
        np.stack(images), letterbox.box_to_input(box_px), box_px, present, diver_pixels == 0, range_m, letterbox,
        reader.describe(),
    )  # fmt: skip


def _batch(
    frames: LocaliserFrames, indices: NDArray[np.intp], rng: np.random.Generator, heatmap_size: tuple[int, int],
    sigma: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """Augmented inputs and targets: (inputs, centre heatmaps, positive-cell masks, log sizes, present)."""
    images = frames.images[indices]
    boxes = frames.boxes_in[indices].copy()
    present = frames.present[indices]
    width = frames.letterbox.input_width
    flip = rng.random(len(indices)) < 0.5
    images = np.where(flip[:, None, None, None], images[:, :, ::-1], images)
    # A mirror maps every point u to (w − 1) − u, box edges included; x0 and x1 swap.
    boxes[flip] = np.stack([width - 1 - boxes[flip, 2], boxes[flip, 1], width - 1 - boxes[flip, 0], boxes[flip, 3]],
                           axis=1)  # fmt: skip
    gain = rng.uniform(0.75, 1.25, (len(indices), 1, 1, 1))
    offset = rng.uniform(-20.0, 20.0, (len(indices), 1, 1, 1))
    images = np.clip(images * gain + offset, 0, 255).astype(np.uint8)

    h, w = heatmap_size
    centre = crop_to_heatmap(0.5 * (boxes[:, :2] + boxes[:, 2:]), LOCALISER_STRIDE)
    centre = np.where(present[:, None], centre, 0.0)
    heatmaps = gaussian_heatmaps(centre[:, None, :], (h, w), sigma, visible=present[:, None])
    cell = np.clip(np.rint(centre).astype(int), 0, [w - 1, h - 1])
    positive = np.zeros((len(indices), h, w), dtype=np.float32)
    positive[np.arange(len(indices))[present], cell[present, 1], cell[present, 0]] = 1.0
    heatmaps[:, 0] = np.maximum(heatmaps[:, 0], positive)  # the positive cell is the target's 1
    sizes = np.where(present[:, None], boxes[:, 2:] - boxes[:, :2], 1.0)
    log_size = np.log(np.maximum(sizes, 1.0))
    return (
        torch.from_numpy(normalise_frames(images)), torch.from_numpy(heatmaps[:, 0]), torch.from_numpy(positive),
        torch.from_numpy(np.concatenate([log_size, cell], axis=1)), torch.from_numpy(present),
    )  # fmt: skip


def localiser_loss(
    output: torch.Tensor, heatmaps: torch.Tensor, positive: torch.Tensor, size_and_cell: torch.Tensor,
    present: torch.Tensor, size_weight: float = 1.0,
) -> tuple[torch.Tensor, float, float]:  # fmt: skip
    """CenterNet's loss: focal loss on the centre heatmap (α = 2, β = 4) + ``size_weight`` · L1 on log sizes.

    Args:
        output: (N, 3, h, w) network output.
        heatmaps: (N, h, w) centre targets (1 at the positive cell, Gaussian around it, 0 elsewhere).
        positive: (N, h, w) 1 at each present frame's centre cell.
        size_and_cell: (N, 4) log width, log height (input px), then the centre cell (x, y).
        present: (N,) bool.

    Returns:
        (total loss, focal term, size term), the focal term normalised by the number of diver centres.
    """
    logits = output[:, 0]
    p = torch.sigmoid(logits)
    pos = positive * (1 - p) ** 2 * F.logsigmoid(logits)
    neg = (1 - positive) * (1 - heatmaps) ** 4 * p**2 * F.logsigmoid(-logits)
    count = positive.sum().clamp(min=1.0)
    focal = -(pos.sum() + neg.sum()) / count
    if bool(present.any()):
        rows = torch.nonzero(present).squeeze(1)
        cell = size_and_cell[rows, 2:].long()
        predicted = output[rows, 1:3, cell[:, 1], cell[:, 0]]
        size = (predicted - size_and_cell[rows, :2].to(predicted.dtype)).abs().mean()
    else:
        size = logits.new_zeros(())
    total = focal + size_weight * size
    return total, float(focal.detach()), float(size.detach())


# --------------------------------------------------------------------------- evaluation
class LocaliserMetrics(NamedTuple):
    """The localiser's figures on a set of frames at one threshold.

    Attributes:
        threshold: the no-diver threshold.
        frames, present_frames, empty_frames: counts.
        detection_rate: share of present frames with a box of IoU ≥ DETECTED_IOU.
        mean_iou: mean IoU of the boxes given on present frames.
        false_positive_rate: share of empty frames given a box (NaN without empty frames).
        wrong_box_rate: share of all frames given a wrong box (on an empty frame, or IoU < WRONG_IOU).
        bands: {band: (frames, detection rate, mean IoU)} over the present frames.
    """

    threshold: float
    frames: int
    present_frames: int
    empty_frames: int
    detection_rate: float
    mean_iou: float
    false_positive_rate: float
    wrong_box_rate: float
    bands: dict[str, tuple[int, float, float]]


def _predictions(model: LocaliserNet, frames: LocaliserFrames, sigma: float) -> tuple[NDArray[np.float64], ...]:
    """Each frame's best box (frame px; NaN if none) and its confidence, in eval mode."""
    was_training = model.training
    model.eval()
    boxes = np.full((len(frames), 4), np.nan)
    confidence = np.zeros(len(frames))
    try:
        with torch.inference_mode():
            for start in range(0, len(frames), 64):
                chunk = frames.images[start : start + 64]
                out = model(torch.from_numpy(normalise_frames(chunk))).numpy()
                for i, found in enumerate(decode_localiser(out, frames.letterbox, 0.0, sigma)):
                    if found is not None:
                        boxes[start + i], confidence[start + i] = found.box_px, found.confidence
    finally:
        model.train(was_training)
    return boxes, confidence


def _rate(hits: NDArray[np.bool_]) -> float:
    return float(hits.mean()) if hits.size else math.nan


def _band_masks(range_m: NDArray[np.float64]) -> dict[str, NDArray[np.bool_]]:
    bands = range_band(range_m)
    masks = {f"paper {name}": bands == name for name in ("close", "medium", "long")}
    for low, high in RANGE_BINS_M:
        masks[f"{low:g}-{high:g} m"] = (range_m >= low) & (range_m < high)
    masks["all"] = np.ones(range_m.shape, dtype=bool)
    return masks


def evaluate(
    boxes: NDArray[np.float64], confidence: NDArray[np.float64], frames: LocaliserFrames, threshold: float,
    subset: NDArray[np.bool_] | None = None,
) -> LocaliserMetrics:  # fmt: skip
    """The figures of predictions (:func:`_predictions`) on ``frames`` (or the ``subset`` of them) at ``threshold``."""
    keep = np.ones(len(frames), dtype=bool) if subset is None else subset
    located = (confidence >= threshold) & np.all(np.isfinite(boxes), axis=1) & keep
    iou = box_iou(boxes, frames.boxes_px)
    present, empty = frames.present & keep, frames.empty & keep
    detected = located & (iou >= DETECTED_IOU)
    wrong = located & (frames.empty | (iou < WRONG_IOU))
    bands = {}
    for name, mask in _band_masks(frames.range_m).items():
        rows = present & mask
        given = rows & located
        bands[name] = (int(rows.sum()), _rate(detected[rows]), float(iou[given].mean()) if given.any() else math.nan)
    return LocaliserMetrics(
        float(threshold), int(keep.sum()), int(present.sum()), int(empty.sum()), _rate(detected[present]),
        float(iou[present & located].mean()) if (present & located).any() else math.nan, _rate(located[empty]),
        _rate(wrong[keep]), bands,
    )  # fmt: skip


def calibrate(
    boxes: NDArray[np.float64], confidence: NDArray[np.float64], frames: LocaliserFrames, max_wrong_rate: float,
    subset: NDArray[np.bool_],
) -> tuple[float, bool]:  # fmt: skip
    """The smallest threshold of :data:`THRESHOLDS` whose wrong-box rate on ``subset`` is ≤ ``max_wrong_rate``.

    Returns:
        (threshold, met): ``met`` is False when none meets it (the largest threshold is returned).
    """
    for threshold in THRESHOLDS:
        if evaluate(boxes, confidence, frames, threshold, subset).wrong_box_rate <= max_wrong_rate:
            return threshold, True
    return THRESHOLDS[-1], False


def time_per_frame_ms(model: LocaliserNet, threshold: float, sigma: float, frame_shape: tuple[int, int],
                      repeats: int = 30) -> float:  # fmt: skip
    """Median wall time (ms) of :meth:`Localiser.locate` on one random frame of ``frame_shape`` (H, W)."""
    localiser = Localiser(model, threshold, sigma)
    frame = np.random.default_rng(0).integers(0, 256, (*frame_shape, 3), dtype=np.uint8)
    localiser.locate(frame)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        localiser.locate(frame)
        times.append(time.perf_counter() - start)
    model.train()
    return 1e3 * float(np.median(times))


# --------------------------------------------------------------------------- checkpoints
def _save_checkpoint(path: Path, model: LocaliserNet, optimiser: torch.optim.Optimizer, step: int,
                     opts: TrainLocaliserOptions, history: list[dict[str, float]], seconds: float) -> None:  # fmt: skip
    payload = localiser_payload(model, opts.sigma, 0.5, {"step": step})
    payload.update(optimiser=optimiser.state_dict(), step=step, options=opts.training_options(), history=history,
                   train_seconds=seconds)  # fmt: skip
    save_localiser_weights(path, payload)


def _resume(path: Path, model: LocaliserNet, optimiser: torch.optim.Optimizer,
            opts: TrainLocaliserOptions) -> tuple[int, list[dict[str, float]], float]:  # fmt: skip
    """Load a matching checkpoint into ``model`` and ``optimiser``: (step, history, train seconds so far)."""
    fields = ("state_dict", "optimiser", "step", "options", "history")
    payload = read_weights(path, LOCALISER_WEIGHTS_FORMAT, fields, CHECKPOINT_KIND, COMMAND)
    theirs, ours = payload["options"], opts.training_options()
    if not isinstance(theirs, dict):
        raise WeightsFileError(path, "its options are not a dict", CHECKPOINT_KIND)
    differences = [f"{k} {ours[k]!r} here, {theirs.get(k)!r} there" for k in ours if theirs.get(k) != ours[k]]
    if differences:
        raise WeightsFileError(path, f"made with other options ({'; '.join(differences)}): rerun with the same "
                               "options to resume it, or pass --fresh to start over", CHECKPOINT_KIND)  # fmt: skip
    model.load_state_dict(check_state_dict(path, model, payload["state_dict"], CHECKPOINT_KIND))
    optimiser.load_state_dict(payload["optimiser"])
    return int(payload["step"]), list(payload["history"]), float(payload.get("train_seconds", 0.0))


# --------------------------------------------------------------------------- training
class TrainResult(NamedTuple):
    weights_path: Path
    card_path: Path
    steps_done: int
    finished: bool
    metrics: LocaliserMetrics
    wall_seconds: float


class _StopRequest:
    """Set by Ctrl-C: the step under way finishes, so the checkpoint is a step boundary."""

    requested = False


@contextlib.contextmanager
def _stop_on_interrupt() -> Iterator[_StopRequest]:
    """Ctrl-C sets the request (a second one interrupts at once); off the main thread, nothing is caught."""
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def request(signum: int, frame: FrameType | None) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.requested = True

    previous = signal.signal(signal.SIGINT, request)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGINT, previous)


def _lr(opts: TrainLocaliserOptions, step: int) -> float:
    return 0.5 * opts.lr * (1.0 + math.cos(math.pi * min(step, opts.steps) / opts.steps))


def _batch_indices(opts: TrainLocaliserOptions, n: int, step: int) -> NDArray[np.intp]:
    """Step ``step``'s frames: epochs of a seeded permutation, one batch after the other."""
    per_epoch = max(n // opts.batch_size, 1)
    epoch, k = divmod(step, per_epoch)
    order = np.random.default_rng([opts.seed, 1, epoch]).permutation(n)
    chosen = order[k * opts.batch_size : (k + 1) * opts.batch_size]
    return chosen if len(chosen) else order[: opts.batch_size]


def train(opts: TrainLocaliserOptions, command: str = COMMAND) -> TrainResult:
    """Run the recipe of the module docstring; returns where the weights and the card went."""
    start = time.monotonic()
    budget = opts.minutes * 60.0 if opts.minutes > 0 else math.inf
    torch.set_num_threads(opts.threads)
    out = check_output_file(opts.out, "--out")
    ckpt_dir = check_output_dir(opts.checkpoint_dir, "--checkpoint-dir")
    ckpt = ckpt_dir / "last.pt"
    train_frames = load_frames(opts.data, opts.input_width, opts.input_height, opts.max_frames)
    val_frames = load_frames(opts.val_data, opts.input_width, opts.input_height, opts.val_max_frames)
    if not train_frames.present.any():
        raise DatasetError(f"dataset {opts.data!r}: no frame has a diver to find (>= {MIN_DIVER_PIXELS} px, "
                           "within the visibility range)")  # fmt: skip

    torch.manual_seed(int(np.random.default_rng([opts.seed, 0]).integers(2**62)))
    model = LocaliserNet(opts.input_width, opts.input_height, opts.branch_widths, opts.num_modules)
    optimiser = torch.optim.Adam(model.parameters(), lr=opts.lr)
    step, train_seconds = 0, 0.0
    history: list[dict[str, float]] = []
    if ckpt.exists() and not opts.fresh:
        step, history, train_seconds = _resume(ckpt, model, optimiser, opts)
    heatmap_size = model.output_size
    model.train()
    eval_reserve = 10.0 + 0.02 * len(val_frames)  # s: calibrate, measure and write after the loop
    bar = tqdm(total=opts.steps, initial=step, unit="step", disable=opts.quiet)
    loop_start, steps_at_start = time.monotonic(), step
    with _stop_on_interrupt() as stop:
        try:
            while step < opts.steps and not stop.requested and time.monotonic() - start + eval_reserve < budget:
                indices = _batch_indices(opts, len(train_frames), step)
                batch = _batch(train_frames, indices, np.random.default_rng([opts.seed, 2, step]), heatmap_size,
                               opts.sigma)  # fmt: skip
                for group in optimiser.param_groups:
                    group["lr"] = _lr(opts, step)
                loss, focal, size = localiser_loss(model(batch[0]), *batch[1:], size_weight=opts.size_weight)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                step += 1
                bar.update(1)
                bar.set_postfix(focal=f"{focal:.3f}", size=f"{size:.3f}")
                if step % opts.checkpoint_every == 0:
                    history.append({"step": step, "focal": focal, "size": size})
                    _save_checkpoint(ckpt, model, optimiser, step, opts, history,
                                     train_seconds + time.monotonic() - loop_start)  # fmt: skip
        finally:
            bar.close()
    train_seconds += time.monotonic() - loop_start
    _save_checkpoint(ckpt, model, optimiser, step, opts, history, train_seconds)
    if stop.requested:
        raise KeyboardInterrupt(f"interrupted at step {step}; {ckpt} holds it: rerun the same command to resume")

    boxes, confidence = _predictions(model, val_frames, opts.sigma)
    index = np.arange(len(val_frames))
    calibration_half, report_half = index % 2 == 0, index % 2 == 1
    threshold, met = calibrate(boxes, confidence, val_frames, opts.max_wrong_rate, calibration_half)
    metrics = evaluate(boxes, confidence, val_frames, threshold, report_half)
    sweep = [evaluate(boxes, confidence, val_frames, t, report_half) for t in (0.3, 0.5, 0.7, 0.9)]
    frame_shape = (val_frames.letterbox.frame_height, val_frames.letterbox.frame_width)
    ms = time_per_frame_ms(model, threshold, opts.sigma, frame_shape)
    wall = time.monotonic() - start
    finished = step >= opts.steps
    device = describe_device(next(model.parameters()).device)
    record: dict[str, Any] = {
        "command": command, "seed": opts.seed, "steps": step, "finished": finished, "wall_seconds": wall,
        "train_seconds": train_seconds, "device": device, "threads": opts.threads,
        "data": train_frames.description, "val_data": val_frames.description, "threshold_met": met,
        "detection_rate": metrics.detection_rate, "mean_iou": metrics.mean_iou,
        "false_positive_rate": metrics.false_positive_rate, "wrong_box_rate": metrics.wrong_box_rate,
        "ms_per_frame": ms, "parameters": model.num_parameters,
    }  # fmt: skip
    save_localiser_weights(out, localiser_payload(model, opts.sigma, threshold, record))
    card = model_card(opts, record, metrics, sweep, train_frames, val_frames, steps_this_run=step - steps_at_start)
    card_path = out.with_suffix(".md")
    write_atomic(card_path, card.encode())
    return TrainResult(out, card_path, step, finished, metrics, wall)


# --------------------------------------------------------------------------- card
def _table(rows: list[tuple[str, str]]) -> str:
    """A two-column Markdown table without a header."""
    return "\n".join(["| | |", "| --- | --- |", *(f"| {key} | {value} |" for key, value in rows)])


def _pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{100 * x:.1f} %"


def model_card(
    opts: TrainLocaliserOptions, record: dict[str, Any], metrics: LocaliserMetrics, sweep: list[LocaliserMetrics],
    train_frames: LocaliserFrames, val_frames: LocaliserFrames, steps_this_run: int,
) -> str:  # fmt: skip
    """The Markdown card written beside the weights: what the run did and measured, nothing else."""
    bands = "\n".join(
        f"| {name} | {n} | {_pct(rate)} | {iou:.3f} |" if math.isfinite(iou) else f"| {name} | {n} | {_pct(rate)} | – |"
        for name, (n, rate, iou) in metrics.bands.items()
    )
    rows = "\n".join(
        f"| {m.threshold:.2f} | {_pct(m.detection_rate)} | {_pct(m.false_positive_rate)} | {_pct(m.wrong_box_rate)} |"
        for m in sweep
    )
    empty_note = ""
    if metrics.empty_frames < MIN_EMPTY_FRAMES:
        bound = 3.0 / metrics.empty_frames if metrics.empty_frames else math.nan
        empty_note = (
            f"\n**Few empty frames.** The report half holds only {metrics.empty_frames} frames without a diver "
            f"pixel (fewer than {MIN_EMPTY_FRAMES}): the false-positive rate is a weak estimate"
            + (f" (zero false positives in n frames bounds the rate below 3/n = {_pct(bound)} at 95 %)." if
               metrics.empty_frames else ".") + "\n"
        )  # fmt: skip
    calibration = (
        f"the smallest of 0.05…0.95 whose wrong-box rate on the even-indexed validation frames is ≤ "
        f"{_pct(opts.max_wrong_rate)}" if record["threshold_met"] else
        f"0.95: no threshold of 0.05…0.95 kept the wrong-box rate on the calibration half ≤ {_pct(opts.max_wrong_rate)}"
    )  # fmt: skip
    stop = "" if record["finished"] else (
        f"\n**Unfinished.** The run stopped at step {record['steps']} of {opts.steps} (wall-time budget "
        f"--minutes {opts.minutes:g}); the cosine schedule was cut there. Rerun the same command to continue.\n"
    )  # fmt: skip
    t, v = train_frames.description, val_frames.description
    facts = _table([
        ("command", f"`{record['command']}`"),
        ("network", f"LocaliserNet, widths {opts.widths}, {opts.num_modules} fusion module(s), "
                    f"{record['parameters']:,} parameters"),
        ("input", f"{opts.input_width}×{opts.input_height} letterboxed RGB, output "
                  f"{opts.input_width // 4}×{opts.input_height // 4} cells (stride 4)"),
        ("training data", f"`{t['folder']}`: {len(train_frames)} frames (seed {t['seed']}), "
                          f"{int(train_frames.present.sum())} with a diver to find, "
                          f"{int(train_frames.empty.sum())} empty"),
        ("validation data", f"`{v['folder']}`: {len(val_frames)} frames (seed {v['seed']}), "
                            f"{int(val_frames.present.sum())} with a diver, {int(val_frames.empty.sum())} empty"),
        ("seed", str(opts.seed)),
        ("steps", f"{record['steps']} of {opts.steps} (batch {opts.batch_size}, peak lr {opts.lr:g}, cosine decay); "
                  f"{steps_this_run} in this run"),
        ("device", f"{record['device']}, {record['threads']} torch thread(s)"),
        ("wall time", f"{record['wall_seconds'] / 60:.1f} min (training loop {record['train_seconds'] / 60:.1f} min "
                      "over all runs)"),
        ("no-diver threshold", f"{metrics.threshold:.2f}: {calibration}"),
        ("time per frame", f"{record['ms_per_frame']:.2f} ms (`locate`, letterbox and decoding included, median of "
                           f"30, {record['threads']} thread(s))"),
    ])  # fmt: skip
    return f"""# Person localiser — `{Path(opts.out).name}`

Written by `{COMMAND}` at the end of training; do not edit by hand. Load with
`diverfollow.perception.localiser.Localiser.from_weights(path)` (the file holds only tensors and plain
values and is read with `weights_only=True`). `locate(frame_rgb)` gives the diver's box in frame pixels
and a confidence, or None below the threshold: no diver.

{facts}
{stop}
## Results (odd-indexed validation frames: {metrics.frames}; the threshold never saw them)

A frame *has a diver to find* when ≥ {MIN_DIVER_PIXELS} of its pixels are diver and the diver is nearer than
the water's visibility range; *empty* when no pixel is. A detection is a box with IoU ≥ {DETECTED_IOU} to the
diver's visible-pixel box; a *wrong box* is a box on an empty frame or with IoU < {WRONG_IOU}.

| | |
| --- | --- |
| detection rate | {_pct(metrics.detection_rate)} of {metrics.present_frames} frames with a diver |
| mean box IoU (boxes given) | {metrics.mean_iou:.3f} |
| false-positive rate, empty frames | {_pct(metrics.false_positive_rate)} of {metrics.empty_frames} |
| wrong-box rate, all frames | {_pct(metrics.wrong_box_rate)} |
{empty_note}
Per range band (camera-to-Spine range; frames with a diver to find):

| band | frames | detection rate | mean IoU |
| --- | --- | --- | --- |
{bands}

Other thresholds (same frames):

| threshold | detection rate | false positives (empty) | wrong boxes (all) |
| --- | --- | --- | --- |
{rows}
"""


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, train, print where the weights and the card went."""
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        opts = parse_options(TrainLocaliserOptions, args, "Train the person localiser; write weights and card.")
    except ValueError as exc:
        raise error_exit(exc) from None
    command = " ".join(shlex.quote(a) for a in [*COMMAND.split(), *args])
    try:
        result = train(opts, command)
    except (ValueError, OSError, KeyboardInterrupt) as exc:  # DatasetError, WeightsFileError, OutputPathError
        raise error_exit(exc) from None
    m = result.metrics
    print(f"wrote {result.weights_path} and {result.card_path}: step {result.steps_done}/{opts.steps}, threshold "
          f"{m.threshold:.2f}, detection {_pct(m.detection_rate)}, mean IoU {m.mean_iou:.3f}, false positives "
          f"{_pct(m.false_positive_rate)}, wrong boxes {_pct(m.wrong_box_rate)}, {result.wall_seconds / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
