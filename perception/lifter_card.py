"""The model card of a trained lifter: ``README.md`` beside its weights, written by the training command.

The card states what the run did and measured — options, data recipe, per-epoch figures,
the device torch trained on, wall time and training throughput of that run — and nothing
it did not measure. :func:`model_card` renders it; :func:`describe_device` names the
device. The training command (:mod:`diverfollow.perception.train_lifter`) writes it with
:func:`diverfollow.io.write_atomic`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from diverfollow.config import RANGE_BANDS_M
from diverfollow.perception.detector_error_bank import ReplayedDetectorNoise
from diverfollow.perception.detector_noise import CALIBRATED_DETECTOR_NOISE, DetectorNoiseModel
from diverfollow.perception.lifter import TemporalLifter
from diverfollow.perception.lifter_validation import POSE_BANDS, POSE_FRAME_STRIDE, TRACK_START_S
from diverfollow.perception.lifter_weights import INPUT_NORMALISATION, OUTPUT_LAYOUT
from diverfollow.perception.lifter_windows import RANGE_BIN_QUANTILES, RangeBins
from diverfollow.perception.pipeline import SCALE_RANGE

if TYPE_CHECKING:
    from diverfollow.perception.train_lifter import EpochRecord, TrainLifterOptions, ValidationResult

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


def _cm(value: float, signed: bool = False) -> str:
    """A length in cm for a table cell; "–" where there was nothing to measure (NaN)."""
    return "–" if math.isnan(value) else f"{value:+.1f}" if signed else f"{value:.1f}"


def _bands(values: Sequence[float], signed: bool = False) -> str:
    return " / ".join(_cm(v, signed) for v in values)


def _pose_columns(val: ValidationResult) -> str:
    """The per-epoch table's pose-level cells: translation median, mean, per band; depth error."""
    pose = val.pose
    return (f"{_cm(pose.median_cm)} | {_cm(pose.mean_cm)} | {_bands([pose.band_median_cm(b) for b in POSE_BANDS])} | "
            f"{_cm(pose.depth_error_cm, signed=True)}")  # fmt: skip


def _refused(val: ValidationResult) -> str:
    """The scale-check cell: the share of frames refused, over all frames / at track starts (%), – before it existed."""
    if not (math.isfinite(val.scale_refused) and math.isfinite(val.start_scale_refused)):
        return "–"
    return f"{100 * val.scale_refused:.1f} / {100 * val.start_scale_refused:.1f}"


def _size(val: ValidationResult) -> str:
    """The image-size cell: the log extent ratio's mean ± standard deviation (%), – before it existed."""
    if not (math.isfinite(val.size_bias) and math.isfinite(val.size_spread)):
        return "–"
    return f"{100 * val.size_bias:+.1f} ± {100 * val.size_spread:.1f}"


def _range_table(bins: RangeBins, history: Sequence[EpochRecord], balanced: bool) -> str:
    """The training windows per range bin: in the data, and (``--range-balance``) in the run's draws."""
    edges = bins.edges_m
    drawn = [sum(r.range_drawn[b] for r in history if r.range_drawn) for b in range(len(bins.counts))]
    total_drawn = sum(drawn)
    lines = []
    for b, (count, share) in enumerate(zip(bins.counts, bins.shares, strict=True)):
        # No row starts with a digit: the per-epoch table's rows are the card's only ones that do.
        if b == 0:
            span = f"< {edges[1]:.2f}"
        elif b == len(bins.counts) - 1:
            span = f"≥ {edges[b]:.2f}"
        else:
            span = f"[{edges[b]:.2f}, {edges[b + 1]:.2f})"
        after = f" {100 * drawn[b] / total_drawn:.1f} |" if balanced and total_drawn else ""
        lines.append(f"| {span} | {count} | {100 * share:.1f} |{after}")
    low, high = (100 * q for q in RANGE_BIN_QUANTILES)
    head = "| range (m) | windows | share of the data (%) |"
    rule = "| --- | --- | --- |"
    if balanced:
        head += " share of the windows drawn (%, all epochs) |"
        rule += " --- |"
        how = (f"With `--range-balance` every bin gave an equal share of each epoch's windows, drawn without "
               f"replacement within it: {total_drawn} windows over the run's {len(history)} epochs. A bin with fewer "
               "windows than its share gives all of them, and the other bins share the rest.")  # fmt: skip
    else:
        how = "The windows were drawn uniformly (`--range-balance` off): each epoch's draw has the data's shares."
    return f"""### Range bins of the training windows

The range is the target frame's Spine joint distance from the camera (m, the eval's ‖t‖); {len(bins.counts)} \
log-spaced bins
between the {low:g} % and {high:g} % quantiles of the windows' ranges, the windows beyond them counted in the end \
bins.
{how}

{head}
{rule}
{chr(10).join(lines)}
"""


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
    range_bins: RangeBins | None = None,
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
        range_bins: the training windows' range bins (:func:`~diverfollow.perception.lifter_windows.range_bins`),
            tabulated with the shares drawn; None: no table.
    """
    final = history[-1]
    loop_windows, loop_seconds, loop_rate = training_throughput(history)
    rf = opts.receptive_field
    noise_line = _noise_line(recipe["noise"], opts.detector_noise)
    camera = recipe["camera"]
    K = camera.intrinsics
    follow_note = (
        f"; {100 * camera.follow_share:g} % of the views from behind the diver's direction of travel, as the follow "
        f"task sees him (elevation {camera.follow_elevation_deg}°, `--follow-views`)"
        if camera.follow_share > 0.0 else ""
    ) + (
        f"; {100 * camera.station_share:g} % from in front of the diver's heading at {camera.station_range_m} m, "
        f"as station keeping holds him (elevation {camera.station_elevation_deg}°, `--station-views`)"
        if camera.station_share > 0.0 else ""
    )  # fmt: skip
    n_station = recipe["station_sequences"]
    station_note = (
        f"; {n_station} of them with StationKeep-v0's behaviours, `--station-motions`" if n_station else ""
    )
    augment = {
        "none": "none",
        "depth": "depth only: every view copied at Δz ∈ {2, 3, 4, 5} m and merged with the original (5×)",
        "depth_angle": "the paper's: depth (Δz ∈ {2, 3, 4, 5} m, merged, 5×), then 2 of the 4 views of each "
        "action — originals and their depth copies — rolled by θ = φ ± 5°, φ ∈ {n·30°}",
    }[opts.augment]
    rows = "\n".join(
        f"| {r.epoch} | {r.samples} | {r.lr:.3g} | {r.train_loss:.4f} | {r.val.mpjpe_mm:.1f} | "
        f"{r.val.refined_2d_px:.2f} | {r.val.detector_2d_px:.2f} | {r.val.limb_ratio:.3f} | {_refused(r.val)} | "
        f"{_size(r.val)} | {_pose_columns(r.val)} | {r.seconds:.0f} | "
        f"{r.samples / r.train_seconds if r.train_seconds > 0 else float('nan'):.0f} |"
        for r in history
    )
    results = "\n".join(
        f"| {label} | {r.epoch} | {r.val.mpjpe_mm:.1f} | {r.val.refined_2d_px:.2f} | {r.val.detector_2d_px:.2f} | "
        f"{r.val.limb_ratio:.3f} | {_refused(r.val)} | {_size(r.val)} |"
        for label, r in (("best (shipped)", best), ("final", final))
    )
    pose_results = "\n".join(
        f"| {label} | {r.epoch} | {r.val.pose.frames} | {100 * r.val.pose.valid_share:.1f} | "
        f"{_cm(r.val.pose.median_cm)} | {_cm(r.val.pose.mean_cm)} | "
        f"{_bands([r.val.pose.band_median_cm(b) for b in POSE_BANDS])} | {_cm(r.val.pose.depth_error_cm, True)} | "
        f"{_bands([r.val.pose.band_depth_error_cm(b) for b in POSE_BANDS], signed=True)} |"
        for label, r in (("best (shipped)", best), ("final", final))
    )
    band_spans = ", ".join(f"{name} {low:.2f}–{high:.2f} m" for name, (low, high) in RANGE_BANDS_M.items())
    band_frames = ", ".join(f"{b} {best.val.pose.band_frames(b)}" for b in POSE_BANDS)
    selected_by = {"mpjpe": "validation MPJPE", "translation": "the pose-level median validation translation error"}[
        opts.select_by
    ]
    range_section = "" if range_bins is None else "\n" + _range_table(range_bins, history, opts.range_balance)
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
    if opts.size_weight > 0.0:
        loss_text += (
            f" + γ_s·mean|log(size(p̂′) / size(p))|, γ_s = {opts.size_weight:g}, p̂′ the lifted pose with the true "
            "bone lengths along its bone directions and size its RMS extent across the image (not the paper's: "
            "the log of the depth ratio the pose solver makes of the shape, `losses.image_size_loss`)"
        )
    if opts.direction_weight > 0.0:
        loss_text += (
            f" + γ_d·mean(1 − cos(b̂, b)) over the 15 bones, γ_d = {opts.direction_weight:g} (not the paper's: "
            "every bone's direction weighed alike, `losses.bone_direction_loss`)"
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

| | epoch | 3D MPJPE (mm) | refined 2D (px) | detector 2D (px, input) | limb ratio (est./true) | \
scale refused, all / track starts (%) | image size error (%) |
| --- | --- | --- | --- | --- | --- | --- | --- |
{results}

The shipped weights are those of the best epoch by {selected_by} (`--select-by {opts.select_by}`). \
Refined 2D is measured
against the clean projection of the true 3D; the detector column is the raw (noisy) 2D the
lifter was fed, for comparison. The limb ratio is the mean estimated / true length of the 8 limbs
of the scale correction: below 1, that correction scales the pose up and the diver is placed too
far by the shortfall. Scale refused: the share of frames whose scale correction lies outside the run-time pose
checks' range ({SCALE_RANGE[0]:g}–{SCALE_RANGE[1]:g}: their poses give no measurement), over every frame and over each
sequence's first {TRACK_START_S:g} s, a track's start, when the streaming lifter's window is mostly its first frame
repeated. Image size error: the lifted shape rebuilt with the true bone lengths along its own bone directions, its
RMS extent across the image against the true pose's, log ratio's mean ± standard deviation over the frames — the
depth error (positive: too far) a solver keeping the shape's orientation would make of it (PnP, free to turn the
shape, takes up part of it). {best.val.frames} validation frames.

Pose level: the run-time pose solver (limb-length scale correction from the true limb lengths, torso frame,
RANSAC PnP on the {"refined" if opts.architecture == "videopose5ch" else "detector's"} 2D) places the diver from \
the lifted output on every {POSE_FRAME_STRIDE}th validation frame;
translation error ‖t̂ − t‖ of the torso origin (Spine) in cm over the frames with a valid pose, per eval range band
by the true range ({band_spans}; valid frames of the best epoch:
{band_frames}), and the signed depth error t̂_z − t_z (cm, positive: placed too far).

| | epoch | frames solved | valid pose (%) | t median (cm) | t mean (cm) | t median close / medium / long (cm) | \
z error (cm) | z error close / medium / long (cm) |
| --- | --- | --- | --- | --- | --- | --- | --- | --- |
{pose_results}

{stop_note}
### Per epoch

| epoch | windows | lr | train loss | val MPJPE (mm) | val refined 2D (px) | val detector 2D (px) | \
val limb ratio | val scale refused, all / starts (%) | val image size error (%) | val t median (cm) | \
val t mean (cm) | val t close / medium / long (cm) | val z error (cm) | seconds | windows/s (training loop) |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
{rows}

## Command

```
{command}
```

Seed {opts.seed}; epoch e's batch order and dropout from `SeedSequence([{opts.seed}, 3, e])`.{resumed_note}{init_note}

## Data recipe

* Training motions: {recipe["diver_sequences"]} swimming divers (`generate_diver_sequences`{station_note}) and
  {recipe["terrestrial_sequences"]} terrestrial land motions (`generate_terrestrial_sequences`),
  {opts.frames} frames each at {opts.camera_rate_hz:g} Hz; seed stream SeedSequence([{opts.seed}, 0]).
* Cameras: {recipe["views_per_action"]} `VirtualCamera` placements per motion ({recipe["views"]} views):
  {K.width}×{K.height} px, vertical FOV {K.fovy_deg:g}°, range {camera.range_m} m, elevation
  {camera.elevation_deg}°, roll ±{camera.roll_deg:g}°, image margin {camera.image_margin:g}, follow time
  constant {camera.follow_time_constant_s:g} s{follow_note}. {recipe["views_dropped_too_close"]} views whose diver came
  within {recipe["min_joint_depth_m"]} m of the camera plane (the lagging rig was overtaken) were dropped.
* Detector noise: {noise_line}.
* Augmentation (training split only): {augment}; {recipe["sequences_after_augmentation"]} sequences after it.
* Windows: {train_windows} receptive-field windows (frame stride {opts.frame_stride}); per epoch
  {"all of them" if opts.samples_per_epoch == 0 else f"{opts.samples_per_epoch} drawn without replacement"}\
{", range-balanced (below)" if opts.range_balance else ""},
  batch {opts.batch_size}.
* Validation: {opts.val_sequences} new divers (seed stream SeedSequence([{opts.seed}, 1]): different
  bodies, motions and placements), one view each, same camera and noise models, no augmentation.
{range_section}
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


#: The shipped fitted noise model a replayed bank falls back on, as the repository names it.
_FITTED_MODEL = CALIBRATED_DETECTOR_NOISE.relative_to(CALIBRATED_DETECTOR_NOISE.parents[2]).as_posix()


def _noise_line(noise: DetectorNoiseModel | ReplayedDetectorNoise, path: str) -> str:
    """The card's words for the training views' detector noise (``path``: ``--detector-noise``, empty for defaults)."""
    def parameters(model: DetectorNoiseModel) -> str:
        return ", ".join(f"{k} = {v}" for k, v in dataclasses.asdict(model).items())

    if isinstance(noise, ReplayedDetectorNoise):
        bank = noise.bank
        return (f"a detector's recorded errors replayed by view and posture (`ReplayedDetectorNoise`, the bank "
                f"`{path}`: {len(bank)} recorded frames of {bank.source or 'an unnamed source'}), one track per "
                f"view; joints the bank did not record from the shipped fitted model "
                f"(`{_FITTED_MODEL}`: {parameters(noise.model)})")  # fmt: skip
    source = f"fitted, read from `{path}`" if path else "the model's defaults"
    return f"`DetectorNoiseModel`, {source}: {parameters(noise)}"
