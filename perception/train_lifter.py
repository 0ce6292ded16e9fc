"""Train VideoPose5CH on generated diver and terrestrial data, and ship the weights with a model card.

Run as ``python -m diverfollow.perception.train_lifter``. The recipe:

1. **Data** (all seeded from ``--seed``): a training split of generated sequences — a
   ``--terrestrial-fraction`` of upright land motions (the paper's land-to-water transfer,
   :func:`motion_data.generate_terrestrial_sequences`) and the rest swimming divers
   (:func:`motion_data.generate_diver_sequences`) — each seen by 4 random following-camera
   placements with detector noise (:func:`virtual_camera.make_camera_sequences`,
   :class:`detector_noise.DetectorNoiseModel` defaults), then the paper's augmentation recipe
   (:func:`augmentation.augment_dataset`, ``--augment``), cut into receptive-field windows
   (:class:`lifter_windows.LifterWindows`). A validation split of divers only (the target
   domain) is generated from a different seed stream, so its divers, motions and camera
   placements are all new, and it is never augmented.
2. **Training**: the single-output strided form (:meth:`TemporalLifter.forward_strided`) on
   random windows, Adam with a per-epoch exponential learning-rate decay, the paper's loss
   (:func:`losses.lifter_loss`, λ = 0.46, β = 0.2).
3. **Validation** each epoch in the form the model is used: the full-sequence form on whole,
   edge-padded validation sequences (:func:`lifter.lift_sequence`, equal to the streaming
   lifter up to float rounding): MPJPE (mm) of the root-relative 3D joints and the mean
   pixel error of the refined 2D against the clean projection, beside the raw detector's.
4. **Checkpoints** each epoch (``last.pt``, ``best.pt``, atomic writes); at the end the best
   epoch's weights go to ``<out>/videopose5ch_<config>.pt`` and the model card to
   ``<out>/README.md``.

Beside it: :mod:`~diverfollow.perception.lifter_weights` (the weights format, its writer
and the one safe loader, :func:`~diverfollow.perception.lifter_weights.load_lifter`) and
:mod:`~diverfollow.perception.lifter_card` (the model card). ``--init-weights`` is read
through that loader and checked before any data is generated.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler
from tqdm import tqdm

from diverfollow.camera import normalise_pixels, pixels_from_normalised
from diverfollow.cli import option, parse_integers, parse_options
from diverfollow.io import write_atomic
from diverfollow.perception.augmentation import augment_dataset
from diverfollow.perception.detector_noise import DetectorNoiseModel
from diverfollow.perception.lifter import TemporalLifter, pad_edges
from diverfollow.perception.lifter_card import describe_device, model_card
from diverfollow.perception.lifter_weights import (
    WeightsFileError,
    load_lifter,
    model_config,
    save_weights,
    training_lineage,
    weights_payload,
)
from diverfollow.perception.lifter_windows import LifterWindows, fill_missing_keypoints
from diverfollow.perception.losses import bone_length_loss, lifter_loss, mpjpe
from diverfollow.perception.motion_data import generate_diver_sequences, generate_terrestrial_sequences
from diverfollow.perception.sequences import CameraSequence
from diverfollow.perception.virtual_camera import VirtualCamera, make_camera_sequences
from diverfollow.skeleton import limb_lengths

__all__ = [
    "EpochRecord",
    "TrainLifterOptions",
    "TrainResult",
    "ValidationResult",
    "main",
    "train",
    "validate",
]

#: A camera placement whose diver reaches this close to the camera plane (m) is discarded:
#: the follow-camera rig lags the diver and can be overtaken, which no real follower allows.
MIN_JOINT_DEPTH_M = 0.3
VIEWS_PER_ACTION = 4

#: Lifter variants: output channels per joint.
ARCHITECTURES = ("videopose5ch", "videopose3d")
OUT_FEATURES = {"videopose5ch": 5, "videopose3d": 3}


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
    train_sequences: int = option(400, "generated training motions (each seen by 4 cameras, before augmentation)")
    frames: int = option(200, "frames per generated sequence (at --camera-rate-hz)")
    val_sequences: int = option(64, "generated validation divers (one camera view each, no augmentation)")
    augment: str = option(
        "depth_angle", "augmentation of the training split: none, depth (Δz ∈ {2,3,4,5} m), "
        "depth_angle (depth, then roll 2 of the 4 views of each action: the paper's recipe)",
        choices=("none", "depth", "depth_angle"),
    )
    terrestrial_fraction: float = option(0.5, "share of the training motions that are terrestrial (upright land)")
    frame_stride: int = option(1, "keep every n-th frame of a training sequence as a window target")
    samples_per_epoch: int = option(0, "windows drawn (without replacement) per epoch; 0: all of them")
    seed: int = option(0, "seed of every random draw (data, initialisation, batch order)")
    camera_rate_hz: float = option(10.0, "frame rate (Hz) of the data: the camera rate the lifter will run at")
    out: str = option("perception/weights", "directory of the weights file and its model card")
    checkpoint_dir: str = option("", "directory of the per-epoch checkpoints; empty: <out>/checkpoints")
    max_minutes: float = option(0.0, "wall-time budget in minutes: stop cleanly (validate, save) before it; 0: none")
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
    """

    mpjpe_mm: float
    refined_2d_px: float
    detector_2d_px: float
    frames: int
    limb_ratio: float = math.nan


class EpochRecord(NamedTuple):
    """One epoch: ``seconds`` is its whole wall time (s), ``train_seconds`` that of its training loop alone."""

    epoch: int
    train_loss: float
    samples: int
    lr: float
    val: ValidationResult
    seconds: float
    train_seconds: float


class TrainResult(NamedTuple):
    weights_path: Path
    card_path: Path
    history: list[EpochRecord]
    best_epoch: int
    wall_seconds: float
    stopped_early: bool


# --------------------------------------------------------------------------- data
def _split_rng(seed: int, split: int) -> np.random.Generator:
    """Independent seed streams: 0 training data, 1 validation data, 2 torch initialisation."""
    return np.random.default_rng(np.random.SeedSequence([seed, split]))


def _in_front(views: list[CameraSequence]) -> list[CameraSequence]:
    return [v for v in views if float(np.min(v.joints_3d[..., 2])) > MIN_JOINT_DEPTH_M]


def build_training_views(opts: TrainLifterOptions) -> tuple[list[CameraSequence], dict[str, Any]]:
    """The training split after augmentation, and a description of it for the model card."""
    rng = _split_rng(opts.seed, 0)
    n_land = round(opts.terrestrial_fraction * opts.train_sequences)
    n_diver = opts.train_sequences - n_land
    motions = []
    if n_diver:
        motions += generate_diver_sequences(n_diver, opts.frames, rng, opts.camera_rate_hz)
    if n_land:
        motions += generate_terrestrial_sequences(n_land, opts.frames, rng, opts.camera_rate_hz)
    camera, noise = VirtualCamera(), DetectorNoiseModel()
    views = make_camera_sequences(motions, rng, VIEWS_PER_ACTION, camera, noise)
    kept = _in_front(views)
    if opts.augment == "none":
        train = kept
    else:
        train = augment_dataset(kept, rng, angle_views_per_action=2 if opts.augment == "depth_angle" else 0)
    recipe = {
        "diver_sequences": n_diver,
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
    for motion in motions:
        for _ in range(20):
            kept = _in_front(make_camera_sequences([motion], rng, 1))
            if kept:
                views.append(kept[0])
                break
    if not views:
        raise ValueError("no validation view kept the diver in front of the camera; try more --val-sequences")
    return views


# --------------------------------------------------------------------------- validation
@torch.no_grad()
def validate(model: TemporalLifter, views: Sequence[CameraSequence], batch_size: int = 16) -> ValidationResult:
    """MPJPE (mm) and refined-2D error (px) of ``model`` over whole sequences, in eval mode.

    Each sequence is edge-padded in front (the streaming lifter's track start) and run
    through the full-sequence form, one output per frame.
    """
    was_training = model.training
    model.eval()
    errors_3d, errors_2d, errors_det, ratios = [], [], [], []
    try:
        for start in range(0, len(views), batch_size):
            chunk = views[start : start + batch_size]
            by_length: dict[int, list[CameraSequence]] = {}
            for v in chunk:
                by_length.setdefault(v.frames, []).append(v)
            for group in by_length.values():
                inputs = [normalise_pixels(fill_missing_keypoints(v.keypoints_2d), v.intrinsics) for v in group]
                x = torch.as_tensor(np.stack(inputs), dtype=torch.float32)
                out = model(pad_edges(x, model.receptive_field, model.causal)).numpy().astype(np.float64)
                for i, v in enumerate(group):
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
    return ValidationResult(
        float(1e3 * e3.mean()),
        float(np.concatenate(errors_2d).mean()) if errors_2d else math.nan,
        float(np.concatenate(errors_det).mean()),
        int(sum(v.frames for v in views)),
        float(np.concatenate(ratios).mean()),
    )


# --------------------------------------------------------------------------- training
def _describe_model(model: TemporalLifter) -> str:
    widths = ",".join(str(w) for w in model.filter_widths)
    kind = "videopose5ch" if model.out_features == 5 else f"{model.out_features}-channel"
    return f"{kind} {model.channels}-channel, filter widths {widths}"


def train(opts: TrainLifterOptions, command: str | None = None) -> TrainResult:
    """Run the whole recipe of the module docstring; returns where the weights and card went."""
    start = time.monotonic()
    budget = opts.max_minutes * 60.0 if opts.max_minutes > 0 else math.inf
    if opts.threads:
        torch.set_num_threads(opts.threads)
    command = command or " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.perception.train_lifter"])
    out_dir = Path(opts.out)
    ckpt_dir = Path(opts.checkpoint_dir) if opts.checkpoint_dir else out_dir / "checkpoints"

    # The start weights are read (safely) and checked before any data is generated.
    start_model = load_lifter(opts.init_weights, camera_rate_hz=opts.camera_rate_hz) if opts.init_weights else None
    lineage = training_lineage(opts.init_weights) if opts.init_weights else []
    train_views, recipe = build_training_views(opts)
    if not train_views:
        raise ValueError("every training view was dropped (diver too close to the camera); use more --train-sequences")
    val_views = build_validation_views(opts)
    rf = opts.receptive_field
    windows = LifterWindows(train_views, rf, causal=True, frame_stride=opts.frame_stride)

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
    parameters = sum(p.numel() for p in model.parameters())
    device = describe_device(next(model.parameters()).device)
    config = model_config(model, opts.dropout)
    optimiser = torch.optim.Adam(model.parameters(), lr=opts.lr)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=opts.lr_decay)
    batch_order = torch.Generator().manual_seed(opts.seed)
    per_epoch = len(windows) if opts.samples_per_epoch == 0 else min(opts.samples_per_epoch, len(windows))
    sampler = RandomSampler(windows, replacement=False, num_samples=per_epoch, generator=batch_order)
    loader = DataLoader(windows, batch_size=opts.batch_size, sampler=sampler, drop_last=False)

    history: list[EpochRecord] = []
    best: EpochRecord | None = None
    best_state: dict[str, torch.Tensor] | None = None
    validation_seconds = 0.0
    stopped_early = False
    for epoch in range(1, opts.epochs + 1):
        epoch_start = time.monotonic()
        model.train()
        lr = optimiser.param_groups[0]["lr"]
        total, seen = 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch}/{opts.epochs}", unit="batch", disable=opts.quiet, leave=False)
        for inputs, target_3d, target_2d in bar:
            pred = model.forward_strided(inputs)[:, 0]
            if model.out_features == 5:
                loss = lifter_loss(pred, target_3d, target_2d, opts.lambda_3d, opts.beta)
            else:  # the VideoPose3D baseline: 3D only
                loss = mpjpe(pred, target_3d)
            if opts.bone_weight > 0.0:
                loss = loss + opts.bone_weight * bone_length_loss(pred[..., :3], target_3d)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * inputs.shape[0]
            seen += inputs.shape[0]
            bar.set_postfix(loss=f"{total / seen:.4f}")
            # Leave room to validate and save this epoch before the budget runs out.
            if time.monotonic() - start + 1.5 * validation_seconds + 5.0 > budget:
                stopped_early = True
                break
        bar.close()
        train_seconds = time.monotonic() - epoch_start
        scheduler.step()
        val_start = time.monotonic()
        val = validate(model, val_views)
        validation_seconds = time.monotonic() - val_start
        record = EpochRecord(epoch, total / max(seen, 1), seen, lr, val, time.monotonic() - epoch_start, train_seconds)
        history.append(record)
        if not opts.quiet:
            tqdm.write(
                f"epoch {epoch}: loss {record.train_loss:.4f}, val MPJPE {val.mpjpe_mm:.1f} mm, "
                f"refined 2D {val.refined_2d_px:.2f} px (detector {val.detector_2d_px:.2f} px), "
                f"limb ratio {val.limb_ratio:.3f}, {record.seconds:.0f} s"
            )
        # The file's "training" record: this epoch's figures in checkpoints, the run's in the final file.
        summary: dict[str, Any] = {
            "epoch": epoch, "val_mpjpe_mm": val.mpjpe_mm, "val_refined_2d_px": val.refined_2d_px,
            "val_limb_ratio": val.limb_ratio,
        }  # fmt: skip
        save_weights(
            ckpt_dir / "last.pt",
            {
                **weights_payload(model.state_dict(), config, opts.camera_rate_hz, summary),
                "optimiser": optimiser.state_dict(),
                "options": dataclasses.asdict(opts),
            },
        )
        if best is None or val.mpjpe_mm < best.val.mpjpe_mm:
            best = record
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            save_weights(ckpt_dir / "best.pt", weights_payload(best_state, config, opts.camera_rate_hz, summary))
        if stopped_early or time.monotonic() - start + validation_seconds + 10.0 > budget:
            stopped_early = stopped_early or epoch < opts.epochs
            break
    assert best is not None and best_state is not None
    wall = time.monotonic() - start
    weights_path = out_dir / f"{opts.architecture}_{opts.config_name}.pt"
    summary = {
        "command": command,
        "seed": opts.seed,
        "best_epoch": best.epoch,
        "val_mpjpe_mm": best.val.mpjpe_mm,
        "val_refined_2d_px": best.val.refined_2d_px,
        "val_limb_ratio": best.val.limb_ratio,
        "final_val_mpjpe_mm": history[-1].val.mpjpe_mm,
        "wall_seconds": wall,
        "parameters": parameters,
        "device": device,
        "train_windows": sum(r.samples for r in history),
        "train_loop_seconds": sum(r.train_seconds for r in history),
        "lineage": lineage,
    }
    save_weights(weights_path, weights_payload(best_state, config, opts.camera_rate_hz, summary))
    card = model_card(
        opts, command=command, recipe=recipe, history=history, best=best, wall_seconds=wall, parameters=parameters,
        train_windows=len(windows), weights_name=weights_path.name, stopped_early=stopped_early, lineage=lineage,
        device=device,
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
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.perception.train_lifter", *args])
    try:
        result = train(opts, command)
    except WeightsFileError as exc:  # a bad --init-weights: one line, no traceback
        print(f"train_lifter: error: {exc}", file=sys.stderr)
        return 2
    best = result.history[result.best_epoch - 1]
    print(
        f"wrote {result.weights_path} (best epoch {result.best_epoch}: val MPJPE {best.val.mpjpe_mm:.1f} mm, "
        f"refined 2D {best.val.refined_2d_px:.2f} px) and {result.card_path} in {result.wall_seconds / 60:.1f} min"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
