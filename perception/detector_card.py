"""The model card of a trained keypoint detector: ``<weights>.md`` beside its weights, written by the training command.

Like the lifter's (:mod:`~diverfollow.perception.lifter_card`), the card states what the
run did and measured — command, seed, data (both datasets' recipes and how many frames were
used or skipped, and why), augmentation, loss, schedule, per-epoch figures, the validation
PCK per range band of the shipped epoch, the device, threads, wall time and training
throughput of that run — and nothing it did not measure.
:mod:`~diverfollow.perception.train_detector` writes it with :func:`diverfollow.io.write_atomic`
every time it writes the weights, and once more at the end.
"""

from __future__ import annotations

import math
import platform
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch

from diverfollow.config import RANGE_BANDS_M
from diverfollow.perception.detector_weights import INPUT_NORMALISATION

if TYPE_CHECKING:
    from diverfollow.perception.train_detector import EpochRecord, TrainDetectorOptions

__all__ = ["detector_card"]


def _band_label(band: str) -> str:
    if band == "all":
        return "all usable frames"
    low, high = RANGE_BANDS_M[band]
    return f"{band} ({low:.2f}–{high:.2f} m)"


def _figure(value: float, digits: int = 3) -> str:
    return "–" if not math.isfinite(value) else f"{value:.{digits}f}"


def _dataset_line(name: str, described: dict[str, Any]) -> str:
    return (
        f"* {name}: `{described['folder']}`, {described['frames']} of its {described['frames_in_dataset']} frames "
        "read, "
        f"seed {described['seed']}, {described['width']}×{described['height']} px, range "
        f"{described['range_m'][0]}–{described['range_m'][1]} m; made by `{described['command']}`"
    )


def _training_lines(described: dict[str, Any] | Sequence[dict[str, Any]]) -> str:
    """The training datasets' lines: one, or one per folder of a set read from several."""
    sets = [described] if isinstance(described, dict) else list(described)
    if len(sets) == 1:
        return _dataset_line("Training", sets[0])
    return "\n".join(_dataset_line(f"Training ({i} of {len(sets)})", one) for i, one in enumerate(sets, 1))


def detector_card(
    opts: TrainDetectorOptions,
    *,
    command: str,
    history: Sequence[EpochRecord],
    best_epoch: int,
    data: dict[str, Any],
    device: str,
    threads: int,
    parameters: int,
    wall_seconds: float,
    weights_name: str,
    stopped_early: bool,
    lineage: Sequence[dict[str, Any]],
) -> str:
    """The card's Markdown.

    Args:
        opts: the run's options.
        command: the command line that ran it (the last one, for a resumed run).
        history: one record per epoch so far, in order.
        best_epoch: the epoch whose weights the file holds (1-based).
        data: what the training command recorded about its data (``describe`` of both
            readers, frames used and skipped, the stored region, loading time).
        device: :func:`~diverfollow.perception.lifter_card.describe_device` of the training device.
        threads: torch CPU threads.
        parameters: the network's parameter count.
        wall_seconds: the run's wall time so far (s), earlier runs it resumed included.
        weights_name: the weights file's name.
        stopped_early: the run ended before ``opts.epochs`` (the ``--minutes`` budget).
        lineage: earlier invocations this run resumed from, oldest first.
    """
    best = history[best_epoch - 1]
    rows = "\n".join(
        f"| {r.epoch} | {r.samples} | {r.lr:.3g} | {r.train_loss:.5f} | {_figure(r.val['all'].pck)} | "
        f"{_figure(r.val['close'].pck)} | {_figure(r.val['medium'].pck)} | {_figure(r.val['long'].pck)} | "
        f"{_figure(r.val['all'].mean_px, 2)} | {_figure(r.val['all'].missing_rate)} | {r.seconds:.0f} | "
        f"{r.samples / r.train_seconds if r.train_seconds > 0 else math.nan:.0f} |"
        for r in history
    )
    bands = "\n".join(
        f"| {_band_label(band)} | {result.frames} | {result.joints} | {_figure(result.pck)} | "
        f"{_figure(result.mean_px, 2)} | {_figure(result.missing_rate)} |"
        for band, result in best.val.items()
    )
    samples = sum(r.samples for r in history)
    loop_seconds = sum(r.train_seconds for r in history)
    skipped = ", ".join(f"{count} {reason}" for reason, count in data["train_skipped"].items())
    stop_note = (
        f"\nThe run stopped after epoch {history[-1].epoch} of {opts.epochs}"
        + (f" at its wall-time budget (--minutes {opts.minutes:g})" if opts.minutes else "")
        + "; resume it with the same command and `--resume`.\n"
        if stopped_early
        else ""
    )
    resumed = ""
    if lineage:
        resumed = "\n\nEarlier training of these weights, oldest first:\n\n" + "\n".join(
            f"{i}. `{stage['command']}` (to epoch {stage['epochs']}"
            + (f"; its weights `{stage['weights']}` were this run's --init-weights)" if "weights" in stage else ")")
            for i, stage in enumerate(lineage, 1)
        )
    aug = opts.augmentation()
    schedule = (
        f"cosine from {opts.lr:g} to {opts.lr / 100:g} over {opts.epochs} epochs"
        if opts.lr_schedule == "cosine"
        else f"step: {opts.lr:g}, ×0.1 at 2/3 and 8/9 of {opts.epochs} epochs"
    )
    flip = (
        " after averaging them with the mirrored crop's, left and right swapped back (flip test: validated so, and "
        "recorded in the file, so a loaded detector runs it)"
        if opts.flip_test
        else ""
    )
    return f"""# 2D diver keypoint detector — `{weights_name}`

Written by `python -m diverfollow.perception.train_detector`; do not edit by hand. It is rewritten
with the weights at every improvement of the validation PCK, and at the end of the run.

An HRNet-style top-down heatmap network (`diverfollow.perception.detector_net.HeatmapNet`):
a {opts.input_size}×{opts.input_size} RGB crop around one diver → 16 heatmaps
({opts.input_size // 4}×{opts.input_size // 4}, stride 4, Human3.6M 16-joint order), decoded with DARK{flip};
a joint whose heatmap peak is below {opts.min_confidence:g} is missing. Load with
`TorchKeypointDetector.from_weights(path)` or `diverfollow.perception.detector_weights.load_detector(path)`
(the file holds only tensors and plain values and is read with `weights_only=True`).

| | |
| --- | --- |
| branches (channels) | {opts.widths} |
| stem blocks, fusion modules, blocks per module | {opts.stem_blocks}, {opts.num_modules}, {opts.blocks_per_module} |
| parameters | {parameters:,} |
| input | {INPUT_NORMALISATION["layout"]}, mean {INPUT_NORMALISATION["mean"]}, std {INPUT_NORMALISATION["std"]} |
| targets | unbiased Gaussians, σ = {opts.sigma:g} heatmap px |

## Validation (epoch {best.epoch}, the weights in this file)

Through the frame-level path the env uses: `detect_batch` on the full frame, the crop cut around
the true diver box with its sides ×{opts.val_box_expand:g} (as a tracker's box). PCK@0.05: share of the
visible joints (in the image, not occluded) found within 0.05 × the true box diagonal; a joint
reported missing counts as a miss. Mean error over the visible joints found; missing rate over
the visible joints. Frames used: a diver box, ≥ 4 visible joints, within the water's visibility range.

| range band | frames | visible joints | PCK@0.05 | mean error (px) | missing rate |
| --- | --- | --- | --- | --- | --- |
{bands}
{stop_note}
### Per epoch

| epoch | crops | lr | train loss | PCK all | PCK close | PCK medium | PCK long | mean px | missing | seconds | \
crops/s (training loop) |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
{rows}

## Command

```
{command}
```

Seed {opts.seed}: initialisation `torch.manual_seed({opts.seed})`, epoch e's sample order and augmentation
from `SeedSequence([{opts.seed}, 3, e])`.{resumed}

## Data

{_training_lines(data["train"])}
{_dataset_line("Validation", data["val"])}
* Training frames used: {data["train_frames_used"]} (skipped: {skipped}); each kept in memory as the
  {data["store_size"]}×{data["store_size"]} region of {data["store_margin"]:g}× the box's longer side around the diver
  (loaded in {data["load_seconds"]:.0f} s).
* Augmentation per crop: scale ±{aug.scale:.0%}, rotation ±{aug.rotation_deg:g}°, shift ±{aug.translation:g} × the \
box's longer side,
  mirror with probability {aug.flip_probability:g} (left/right joints swapped), brightness ±{aug.brightness:.0%} of \
full scale, contrast ±{aug.contrast:.0%},
  per-channel gain ±{aug.colour:.0%}; crop side {opts.input_size} px at 1.25 × the box's longer side before the scale.
* Loss weights per joint: 1 visible, {opts.occluded_weight:g} occluded inside the image, 0 outside the image \
or the crop.
  {opts.samples_per_epoch or "all usable"} crops per epoch, batch {opts.batch_size}.

## Training

Adam (weight decay {opts.weight_decay:g}), learning rate {schedule}, stepped per epoch; loss: the
visibility-weighted squared heatmap error with the pixels under each target peak weighted up,
w·(1 + {opts.foreground_weight:g}·target)·(pred − target)² (`--foreground-weight`).

## Machine and speed (measured by this run)

Trained on {device}, {threads} torch threads (in the last invocation); {platform.system()} {platform.release()}, Python
{platform.python_version()}, torch {torch.__version__}. Wall time {wall_seconds / 60:.1f} min ({wall_seconds:.0f} s),
data loading and validation included; the training loop took {loop_seconds:.0f} s for {samples} crops:
{samples / loop_seconds if loop_seconds > 0 else math.nan:.0f} crops/s at batch {opts.batch_size}. These figures are \
this run's, on this device; another machine or load gives others.
"""
