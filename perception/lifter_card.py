"""The model card of a trained lifter: ``README.md`` beside its weights, written by the training command.

The card states what the run did and measured — options, data recipe, per-epoch figures,
the device torch trained on, wall time and training throughput of that run — and nothing
it did not measure. :func:`model_card` renders it; :func:`describe_device` names the
device. The training command (:mod:`diverfollow.perception.train_lifter`) writes it with
:func:`diverfollow.io.write_atomic`.
"""

from __future__ import annotations

import dataclasses
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from diverfollow.perception.lifter import TemporalLifter
from diverfollow.perception.lifter_weights import INPUT_NORMALISATION, OUTPUT_LAYOUT

if TYPE_CHECKING:
    from diverfollow.perception.train_lifter import EpochRecord, TrainLifterOptions

__all__ = ["describe_device", "model_card", "trained_on", "training_throughput"]


def _cpu_name() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def describe_device(device: torch.device) -> str:
    """The device a model's tensors live on, as torch reports it: ``GPU <name> (cuda:0)`` or ``CPU <name> (cpu)``."""
    if device.type == "cuda":
        return f"GPU {torch.cuda.get_device_name(device)}, torch device {device}"
    if device.type == "cpu":
        return f"CPU {_cpu_name()}, {os.cpu_count()} logical cores, torch device cpu"
    return f"torch device {device}"


def _epoch_span(invocation: dict[str, Any]) -> str:
    first, last = invocation["first_epoch"], invocation["last_epoch"]
    return f"epoch {first}" if first == last else f"epochs {first}–{last}" if last > first else "no epoch"


def trained_on(invocations: Sequence[dict[str, Any]]) -> str:
    """The device a run trained on, or each invocation's where a resume moved it to another.

    Args:
        invocations: the run's commands, oldest first, each with ``device`` (:func:`describe_device`),
            ``first_epoch`` and ``last_epoch``.
    """
    trained = [i for i in invocations if i["last_epoch"] >= i["first_epoch"]] or list(invocations[-1:])
    if len({i["device"] for i in trained}) == 1:
        return str(trained[0]["device"])
    return "; ".join(f"{i['device']} ({_epoch_span(i)})" for i in trained)


def training_throughput(history: Sequence[EpochRecord]) -> tuple[int, float, float]:
    """(windows trained on, seconds in the training loop, windows per second) over ``history``."""
    windows = sum(r.samples for r in history)
    seconds = sum(r.train_seconds for r in history)
    return windows, seconds, windows / seconds if seconds > 0 else float("nan")


def _parameter_count(widths: Sequence[int], channels: int) -> int:
    model = TemporalLifter(filter_widths=widths, channels=channels)
    return sum(p.numel() for p in model.parameters())


def model_card(
    opts: TrainLifterOptions,
    *,
    command: str,
    recipe: dict[str, Any],
    history: Sequence[EpochRecord],
    best: EpochRecord,
    wall_seconds: float,
    parameters: int,
    train_windows: int,
    weights_name: str,
    stopped_early: bool,
    lineage: Sequence[dict[str, Any]],
    device: str,
    invocations: Sequence[dict[str, Any]] = (),
) -> str:
    """The card's Markdown.

    Args:
        opts: the run's options.
        command: the command line that ran it.
        recipe: :func:`~diverfollow.perception.train_lifter.build_training_views`'s description of the data.
        history: one record per epoch, in order.
        best: the shipped (best-validation) epoch.
        wall_seconds: the run's wall time (s), data generation and validation included (of every
            invocation, for a resumed run).
        parameters: the model's parameter count.
        train_windows: receptive-field windows in the training split.
        weights_name: the weights file's name.
        stopped_early: the wall-time budget stopped the run before ``opts.epochs``.
        lineage: the earlier runs the initial weights came from, oldest first (empty: random init).
        device: :func:`describe_device` of the device the model trained on (of each invocation's,
            where a resume moved the run to another).
        invocations: the commands that trained this run, oldest first (more than one: it was
            resumed), each with ``command``, ``first_epoch``, ``last_epoch``, ``wall_seconds``, ``device``.
    """
    final = history[-1]
    loop_windows, loop_seconds, loop_rate = training_throughput(history)
    rf = opts.receptive_field
    noise = dataclasses.asdict(recipe["noise"])
    camera = recipe["camera"]
    K = camera.intrinsics
    augment = {
        "none": "none",
        "depth": "depth only: every view copied at Δz ∈ {2, 3, 4, 5} m and merged with the original (5×)",
        "depth_angle": "the paper's: depth (Δz ∈ {2, 3, 4, 5} m, merged, 5×), then 2 of the 4 views of each "
        "action — originals and their depth copies — rolled by θ = φ ± 5°, φ ∈ {n·30°}",
    }[opts.augment]
    rows = "\n".join(
        f"| {r.epoch} | {r.samples} | {r.lr:.3g} | {r.train_loss:.4f} | {r.val.mpjpe_mm:.1f} | "
        f"{r.val.refined_2d_px:.2f} | {r.val.detector_2d_px:.2f} | {r.val.limb_ratio:.3f} | {r.seconds:.0f} | "
        f"{r.samples / r.train_seconds if r.train_seconds > 0 else float('nan'):.0f} |"
        for r in history
    )
    results = "\n".join(
        f"| {label} | {r.epoch} | {r.val.mpjpe_mm:.1f} | {r.val.refined_2d_px:.2f} | {r.val.detector_2d_px:.2f} | "
        f"{r.val.limb_ratio:.3f} |"
        for label, r in (("best (shipped)", best), ("final", final))
    )
    paper_note = ""
    if opts.channels != 1024:
        paper_note = (
            f"\n**Trade-off against the paper.** The paper's VideoPose5CH uses C = 1024 channels; this model uses "
            f"C = {opts.channels} ({parameters / 1e6:.2f} M parameters against "
            f"{_parameter_count(opts.widths, 1024) / 1e6:.1f} M at C = 1024). The figures below are therefore not "
            "the paper's model; this run did not measure what the wider network would gain (retrain with "
            "`--channels 1024` to find out).\n"
        )
    stop_note = (
        f"The run stopped after epoch {final.epoch} of {opts.epochs} at its wall-time budget (--max-minutes "
        f"{opts.max_minutes:g}); resume it with the same command and `--resume`.\n"
        if stopped_early
        else ""
    )
    resumed_note = ""
    if len(invocations) > 1:
        listed = "\n".join(
            f"{i}. `{stage['command']}` ({_epoch_span(stage)}, {stage['wall_seconds'] / 60:.1f} min, {stage['device']})"
            for i, stage in enumerate(invocations, 1)
        )
        resumed_note = (
            "\n\nThe run was stopped and resumed (`--resume`, from its checkpoint); its invocations, oldest first "
            "(the same options in one invocation give the same weights, on the same device and torch thread "
            f"count):\n\n{listed}"
        )
    loss_text = (
        f"L = λ·MPJPE(3D) + (1 − λ)·SmoothL1_β(2D), λ = {opts.lambda_3d:g}, β = {opts.beta:g} (2D in normalised "
        "image coordinates)"
        if opts.architecture == "videopose5ch"
        else "MPJPE(3D)"
    )
    if opts.bone_weight > 0.0:
        loss_text += (
            f" + γ·mean|‖b̂‖ − ‖b‖| over the 15 bones (m), γ = {opts.bone_weight:g} (not the paper's: it keeps "
            "the limbs from shrinking, which the limb-length scale correction would turn into a depth bias)"
        )
    init_note = ""
    if lineage:
        listed = "\n".join(
            f"{i}. `{stage['command']}` ({stage['wall_seconds'] / 60:.1f} min"
            f"{', ' + stage['device'] if stage.get('device') else ''})"
            for i, stage in enumerate(lineage, 1)
        )
        init_note = (
            f"\n\nInitialised from `{opts.init_weights}` (not from random weights), which came from "
            f"{len(lineage)} earlier training run(s), oldest first; reproduce them in order, each writing the file "
            f"the next one starts from:\n\n{listed}"
        )
    title, outputs = {
        "videopose5ch": (
            "VideoPose5CH", "16 root-relative 3D joints (m,\nOpenCV camera axes) and 16 refined 2D joints"
        ),
        "videopose3d": ("VideoPose3D (3D-only baseline)", "16 root-relative 3D joints (m,\nOpenCV camera axes)"),
    }[opts.architecture]
    skip_note = (
        "\nThe refined 2D is predicted as a correction to the frame's own input 2D (`residual_2d`, a\n"
        "parameter-free skip this project adds; see `diverfollow.perception.lifter`).\n"
        if opts.architecture == "videopose5ch"
        else ""
    )
    # A backslash at the end of a template line continues it without a newline: the card keeps
    # its own line breaks (a test reads them) while the source stays within 120 columns.
    return f"""# {title} lifter weights — `{weights_name}`

Written by `python -m diverfollow.perception.train_lifter` at the end of training; do not edit by hand.

A causal dilated temporal convolution lifter (Wang et al., Sensors 2026, after VideoPose3D):
2D joints of the current camera frame and the {rf - 1} before it → {outputs}.{skip_note} Load with
`diverfollow.perception.lifter_weights.load_lifter(path, camera_rate_hz=...)` (eval mode, file checked;
the file holds only tensors and plain values and is read with `weights_only=True`).

| | |
| --- | --- |
| channels | {opts.channels} |
| filter widths | {", ".join(str(w) for w in opts.widths)} |
| receptive field | {rf} frames = {rf / opts.camera_rate_hz:.1f} s at {opts.camera_rate_hz:g} Hz |
| parameters | {parameters:,} |
| input | {INPUT_NORMALISATION} |
| output | {OUTPUT_LAYOUT} |
| camera rate | {opts.camera_rate_hz:g} Hz — run it only at this rate |
{paper_note}
## Results (validation divers, full-sequence form on whole sequences, eval mode)

| | epoch | 3D MPJPE (mm) | refined 2D (px) | detector 2D (px, input) | limb ratio (est./true) |
| --- | --- | --- | --- | --- | --- |
{results}

The shipped weights are those of the best epoch by validation MPJPE. Refined 2D is measured
against the clean projection of the true 3D; the detector column is the raw (noisy) 2D the
lifter was fed, for comparison. The limb ratio is the mean estimated / true length of the 8 limbs
of the scale correction: below 1, that correction scales the pose up and the diver is placed too
far by the shortfall. {best.val.frames} validation frames.

{stop_note}
### Per epoch

| epoch | windows | lr | train loss | val MPJPE (mm) | val refined 2D (px) | val detector 2D (px) | \
val limb ratio | seconds | windows/s (training loop) |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
{rows}

## Command

```
{command}
```

Seed {opts.seed}; epoch e's batch order and dropout from `SeedSequence([{opts.seed}, 3, e])`.{resumed_note}{init_note}

## Data recipe

* Training motions: {recipe["diver_sequences"]} swimming divers (`generate_diver_sequences`) and
  {recipe["terrestrial_sequences"]} terrestrial land motions (`generate_terrestrial_sequences`),
  {opts.frames} frames each at {opts.camera_rate_hz:g} Hz; seed stream SeedSequence([{opts.seed}, 0]).
* Cameras: {recipe["views_per_action"]} `VirtualCamera` placements per motion ({recipe["views"]} views):
  {K.width}×{K.height} px, vertical FOV {K.fovy_deg:g}°, range {camera.range_m} m, elevation
  {camera.elevation_deg}°, roll ±{camera.roll_deg:g}°, image margin {camera.image_margin:g}, follow time
  constant {camera.follow_time_constant_s:g} s. {recipe["views_dropped_too_close"]} views whose diver came within
  {recipe["min_joint_depth_m"]} m of the camera plane (the lagging rig was overtaken) were dropped.
* Detector noise (`DetectorNoiseModel`): {", ".join(f"{k} = {v}" for k, v in noise.items())}.
* Augmentation (training split only): {augment}; {recipe["sequences_after_augmentation"]} sequences after it.
* Windows: {train_windows} receptive-field windows (frame stride {opts.frame_stride}); per epoch
  {"all of them" if opts.samples_per_epoch == 0 else f"{opts.samples_per_epoch} drawn without replacement"},
  batch {opts.batch_size}.
* Validation: {opts.val_sequences} new divers (seed stream SeedSequence([{opts.seed}, 1]): different
  bodies, motions and placements), one view each, same camera and noise models, no augmentation.

## Training

Adam, lr {opts.lr:g}, ×{opts.lr_decay:g} per epoch; loss {loss_text}; dropout {opts.dropout:g}; \
single-output strided form on
{rf}-frame windows.

## Machine and speed (measured by this run)

Trained on {device}, {opts.threads or torch.get_num_threads()} torch threads; {platform.system()} {platform.release()},
Python {platform.python_version()}, torch {torch.__version__}. Wall time {wall_seconds / 60:.1f} min \
({wall_seconds:.0f} s), data
generation and validation included; the training loop took {loop_seconds:.0f} s for {loop_windows} windows: \
{loop_rate:.0f}
windows/s at batch {opts.batch_size}. These figures are this run's, on this device; another machine or load \
gives others.
"""
