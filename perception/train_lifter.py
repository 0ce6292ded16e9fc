"""Train VideoPose5CH on generated diver and terrestrial data, and ship the weights with a model card.

Run as ``python -m diverfollow.perception.train_lifter``. The recipe:

1. **Data** (all seeded from ``--seed``): a training split of generated sequences — a
   ``--terrestrial-fraction`` of upright land motions (the paper's land-to-water transfer,
   :func:`datasets.generate_terrestrial_sequences`) and the rest swimming divers
   (:func:`datasets.generate_diver_sequences`) — each seen by 4 random following-camera
   placements with detector noise (:func:`datasets.make_camera_sequences`,
   :class:`datasets.DetectorNoiseModel` defaults), then the paper's augmentation recipe
   (:func:`augmentation.augment_dataset`, ``--augment``), cut into receptive-field windows
   (:class:`datasets.LifterWindows`). A validation split of divers only (the target
   domain) is generated from a different seed stream, so its divers, motions and camera
   placements are all new, and it is never augmented.
2. **Training**: the single-output strided form (:meth:`TemporalLifter.forward_strided`) on
   random windows, Adam with a per-epoch exponential learning-rate decay, the paper's loss
   (:func:`lifter.lifter_loss`, λ = 0.46, β = 0.2).
3. **Validation** each epoch in the form the model is used: the full-sequence form on whole,
   edge-padded validation sequences (:func:`lifter.lift_sequence`, equal to the streaming
   lifter up to float rounding): MPJPE (mm) of the root-relative 3D joints and the mean
   pixel error of the refined 2D against the clean projection, beside the raw detector's.
4. **Checkpoints** each epoch (``last.pt``, ``best.pt``, atomic writes); at the end the best
   epoch's weights go to ``<out>/videopose5ch_<config>.pt`` and the model card to
   ``<out>/README.md``.

:func:`load_lifter` rebuilds the model from a weights file and checks it first.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from diverfollow.perception.augmentation import augment_dataset
from diverfollow.perception.datasets import (
    CameraSequence,
    DetectorNoiseModel,
    LifterWindows,
    VirtualCamera,
    fill_missing_keypoints,
    generate_diver_sequences,
    generate_terrestrial_sequences,
    make_camera_sequences,
)
from diverfollow.perception.lifter import (
    TemporalLifter,
    bone_length_loss,
    lifter_loss,
    mpjpe,
    normalise_keypoints,
    pad_edges,
)
from torch.utils.data import DataLoader, RandomSampler
from tqdm import tqdm

from diverfollow.cli import option, parse_options
from diverfollow.io import write_atomic
from diverfollow.skeleton import limb_lengths

__all__ = [
    "WEIGHTS_FORMAT",
    "EpochRecord",
    "TrainLifterOptions",
    "TrainResult",
    "ValidationResult",
    "load_lifter",
    "main",
    "train",
    "validate",
]

#: Identifies a shipped lifter weights file; bumped when its layout changes.
WEIGHTS_FORMAT = "diverfollow.videopose5ch/1"
#: The lifter's input convention, stored in the file so a loader cannot mistake it.
INPUT_NORMALISATION = "normalised image coordinates ((u - cx)/fx, (v - cy)/fy), OpenCV pixel convention"
OUTPUT_LAYOUT = "(16, 5): root-relative camera-frame 3D (x, y, z) in m, then refined 2D (u, v) normalised"
#: A camera placement whose diver reaches this close to the camera plane (m) is discarded:
#: the follow-camera rig lags the diver and can be overtaken, which no real follower allows.
MIN_JOINT_DEPTH_M = 0.3
VIEWS_PER_ACTION = 4
MODEL_CONFIG_KEYS = (
    "num_joints_in", "in_features", "num_joints_out", "out_features", "filter_widths", "channels", "dropout", "causal",
    "residual_2d",
)  # fmt: skip
#: model_config keys that files written before them lack, with the value those files mean.
MODEL_CONFIG_DEFAULTS = {"residual_2d": False}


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
        positive_ints = ("channels", "epochs", "batch_size", "train_sequences", "frames", "val_sequences", "frame_stride")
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
        try:
            widths = tuple(int(w) for w in self.filter_widths.split(","))
        except ValueError:
            widths = ()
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
    epoch: int
    train_loss: float
    samples: int
    lr: float
    val: ValidationResult
    seconds: float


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
                inputs, fx, fy, cx, cy = [], [], [], [], []
                for v in group:
                    K = v.intrinsics
                    kp = fill_missing_keypoints(v.keypoints_2d)
                    inputs.append(normalise_keypoints(kp, K))
                    fx.append(K.fx), fy.append(K.fy), cx.append(K.cx), cy.append(K.cy)
                x = torch.as_tensor(np.stack(inputs), dtype=torch.float32)
                out = model(pad_edges(x, model.receptive_field, model.causal)).numpy().astype(np.float64)
                f = np.stack([fx, fy], axis=-1)[:, None, None, :]
                c = np.stack([cx, cy], axis=-1)[:, None, None, :]
                for i, v in enumerate(group):
                    errors_3d.append(np.linalg.norm(out[i, ..., :3] - v.joints_3d_root_relative, axis=-1).ravel())
                    ratios.append((limb_lengths(out[i, ..., :3]) / limb_lengths(v.joints_3d_root_relative)).ravel())
                    true_px = v.keypoints_2d_true
                    if model.out_features == 5:
                        refined_px = out[i, ..., 3:5] * f[i] + c[i]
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


# --------------------------------------------------------------------------- weights
def _model_config(model: TemporalLifter, dropout: float) -> dict[str, Any]:
    return {
        "num_joints_in": model.num_joints_in,
        "in_features": model.in_features,
        "num_joints_out": model.num_joints_out,
        "out_features": model.out_features,
        "filter_widths": list(model.filter_widths),
        "channels": model.channels,
        "dropout": dropout,
        "causal": model.causal,
        "residual_2d": model.residual_2d,
    }


def _weights_payload(
    state_dict: dict[str, torch.Tensor], config: dict[str, Any], camera_rate_hz: float, summary: dict[str, Any]
) -> dict[str, Any]:
    return {
        "format": WEIGHTS_FORMAT,
        "model_config": config,
        "state_dict": {k: v.detach().cpu().clone() for k, v in state_dict.items()},
        "receptive_field": math.prod(config["filter_widths"]),
        "input_normalisation": INPUT_NORMALISATION,
        "output_layout": OUTPUT_LAYOUT,
        "camera_rate_hz": float(camera_rate_hz),
        "training": summary,
    }


def _save_torch(path: Path, payload: dict[str, Any]) -> None:
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    write_atomic(path, buffer.getvalue())
    os.chmod(path, 0o644)  # a shipped file, readable by all (the temporary file was private)


def load_lifter(path: str | Path, camera_rate_hz: float | None = None) -> TemporalLifter:
    """Rebuild a trained lifter from a weights file written by this command, in eval mode.

    Args:
        path: the ``videopose5ch_<config>.pt`` file.
        camera_rate_hz: if given, the rate (Hz) the caller runs the camera at; it must equal
            the training rate stored in the file (a temporal model is rate-specific).

    Raises:
        ValueError: naming the path and what is wrong — not a file, not a torch file, not a
            lifter weights file, a missing field, a config that cannot build a model,
            missing/unexpected/wrongly shaped tensors, or a camera-rate mismatch.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"lifter weights {str(path)!r}: no such file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for a damaged file
        raise ValueError(
            f"lifter weights {str(path)!r}: not a readable torch file ({type(exc).__name__}: {exc}); "
            "re-run python -m diverfollow.perception.train_lifter or restore the file"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"lifter weights {str(path)!r}: expected format {WEIGHTS_FORMAT!r}, found {found!r}")
    for key in ("model_config", "state_dict", "camera_rate_hz", "input_normalisation"):
        if key not in payload:
            raise ValueError(f"lifter weights {str(path)!r}: missing field {key!r}")
    config = payload["model_config"]
    if isinstance(config, dict):
        config = {**MODEL_CONFIG_DEFAULTS, **config}
    missing_config = [k for k in MODEL_CONFIG_KEYS if not isinstance(config, dict) or k not in config]
    if missing_config:
        raise ValueError(f"lifter weights {str(path)!r}: model_config lacks {missing_config}")
    if payload["input_normalisation"] != INPUT_NORMALISATION:
        raise ValueError(
            f"lifter weights {str(path)!r}: input convention {payload['input_normalisation']!r} "
            f"is not this code's {INPUT_NORMALISATION!r}"
        )
    rate = float(payload["camera_rate_hz"])
    if camera_rate_hz is not None and not math.isclose(rate, camera_rate_hz, rel_tol=1e-6):
        raise ValueError(
            f"lifter weights {str(path)!r} were trained at {rate:g} Hz but the camera runs at {camera_rate_hz:g} Hz; "
            "the lifter's training rate must equal the camera rate (retrain with --camera-rate-hz)"
        )
    try:
        model = TemporalLifter(**{k: config[k] for k in MODEL_CONFIG_KEYS})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"lifter weights {str(path)!r}: bad model_config ({exc})") from exc
    state = payload["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"lifter weights {str(path)!r}: state_dict is a {type(state).__name__}, not a dict")  # noqa: TRY004 — a bad file is a ValueError
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"lifter weights {str(path)!r}: state_dict does not match model_config: "
            f"missing {missing[:5]}{'…' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'…' if len(unexpected) > 5 else ''}"
        )
    for key, tensor in expected.items():
        value = state[key]
        if not isinstance(value, torch.Tensor) or value.shape != tensor.shape:
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(
                f"lifter weights {str(path)!r}: tensor {key!r} has shape {shape}, model_config needs {tuple(tensor.shape)}"
            )
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise ValueError(f"lifter weights {str(path)!r}: tensor {key!r} holds non-finite values")
    model.load_state_dict(state)
    return model.eval()


# --------------------------------------------------------------------------- model card
def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} logical cores, {torch.get_num_threads()} torch threads, no GPU used; "
        f"{platform.system()} {platform.release()}, Python {platform.python_version()}, torch {torch.__version__}"
    )


def _model_card(
    opts: TrainLifterOptions,
    command: str,
    recipe: dict[str, Any],
    history: list[EpochRecord],
    best: EpochRecord,
    wall_seconds: float,
    parameters: int,
    train_windows: int,
    weights_name: str,
    stopped_early: bool,
    lineage: list[dict[str, Any]],
) -> str:
    final = history[-1]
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
        f"{r.val.refined_2d_px:.2f} | {r.val.detector_2d_px:.2f} | {r.val.limb_ratio:.3f} | {r.seconds:.0f} |"
        for r in history
    )
    paper_note = ""
    if opts.channels != 1024:
        paper_note = (
            f"\n**Trade-off against the paper.** The paper's VideoPose5CH uses C = 1024 channels. "
            f"This model uses C = {opts.channels} because the 1024-channel model could not be trained on this "
            "CPU within the budget: measured (MEASURED.md, 243-frame windows, 2 threads) the 256-channel model "
            "trains at about 420 windows/s and the 1024-channel one at about 58 windows/s, 7× slower, so in the same "
            f"wall time it would have seen about a seventh of the {final_samples(history)} training windows used "
            f"here. Capacity scales roughly with C² ({parameters / 1e6:.2f} M parameters here against "
            f"{_parameter_count(opts.widths, 1024) / 1e6:.1f} M at C = 1024). The figures below are therefore not the paper's model: how much "
            "the wider network would gain was not measured here; retrain with `--channels 1024` on a GPU to find out.\n"
        )
    stop_note = (
        f"Training stopped at the wall-time budget (--max-minutes {opts.max_minutes:g}) during epoch {final.epoch}; "
        "that epoch was validated and checkpointed as usual.\n"
        if stopped_early
        else ""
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
            f"{i}. `{stage['command']}` ({stage['wall_seconds'] / 60:.1f} min)" for i, stage in enumerate(lineage, 1)
        )
        init_note = (
            f"\n\nInitialised from `{opts.init_weights}` (not from random weights), which came from "
            f"{len(lineage)} earlier training run(s), oldest first; reproduce them in order, each writing the file "
            f"the next one starts from:\n\n{listed}"
        )
    title, outputs = {
        "videopose5ch": ("VideoPose5CH", "16 root-relative 3D joints (m,\nOpenCV camera axes) and 16 refined 2D joints"),
        "videopose3d": ("VideoPose3D (3D-only baseline)", "16 root-relative 3D joints (m,\nOpenCV camera axes)"),
    }[opts.architecture]
    skip_note = (
        "\nThe refined 2D is predicted as a correction to the frame's own input 2D (`residual_2d`, a\n"
        "parameter-free skip this project adds; see `diverfollow.perception.lifter`).\n"
        if opts.architecture == "videopose5ch"
        else ""
    )
    return f"""# {title} lifter weights — `{weights_name}`

Written by `python -m diverfollow.perception.train_lifter` at the end of training; do not edit by hand.

A causal dilated temporal convolution lifter (Wang et al., Sensors 2026, after VideoPose3D):
2D joints of the current camera frame and the {rf - 1} before it → {outputs}.{skip_note} Load with
`diverfollow.perception.train_lifter.load_lifter(path, camera_rate_hz=...)` (eval mode, file checked).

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
| best (shipped) | {best.epoch} | {best.val.mpjpe_mm:.1f} | {best.val.refined_2d_px:.2f} | {best.val.detector_2d_px:.2f} | {best.val.limb_ratio:.3f} |
| final | {final.epoch} | {final.val.mpjpe_mm:.1f} | {final.val.refined_2d_px:.2f} | {final.val.detector_2d_px:.2f} | {final.val.limb_ratio:.3f} |

The shipped weights are those of the best epoch by validation MPJPE. Refined 2D is measured
against the clean projection of the true 3D; the detector column is the raw (noisy) 2D the
lifter was fed, for comparison. The limb ratio is the mean estimated / true length of the 8 limbs
of the scale correction: below 1, that correction scales the pose up and the diver is placed too
far by the shortfall. {best.val.frames} validation frames.

{stop_note}
### Per epoch

| epoch | windows | lr | train loss | val MPJPE (mm) | val refined 2D (px) | val detector 2D (px) | val limb ratio | seconds |
| --- | --- | --- | --- | --- | --- | --- | --- | --- |
{rows}

## Command

```
{command}
```

Seed {opts.seed}. Wall time {wall_seconds / 60:.1f} min ({wall_seconds:.0f} s), data generation included.{init_note}

## Data recipe

* Training motions: {recipe["diver_sequences"]} swimming divers (`generate_diver_sequences`) and
  {recipe["terrestrial_sequences"]} terrestrial land motions (`generate_terrestrial_sequences`),
  {opts.frames} frames each at {opts.camera_rate_hz:g} Hz; seed stream SeedSequence([{opts.seed}, 0]).
* Cameras: {recipe["views_per_action"]} `VirtualCamera` placements per motion ({recipe["views"]} views):
  {K.width}×{K.height} px, vertical FOV {K.fovy_deg:g}°, range {camera.range_m} m, elevation
  {camera.elevation_deg}°, roll ±{camera.roll_deg:g}°, image margin {camera.image_margin:g}, follow time
  constant {camera.follow_time_constant_s:g} s. {recipe["views_dropped_too_close"]} views whose diver came within
  {MIN_JOINT_DEPTH_M} m of the camera plane (the lagging rig was overtaken) were dropped.
* Detector noise (`DetectorNoiseModel`): {", ".join(f"{k} = {v}" for k, v in noise.items())}.
* Augmentation (training split only): {augment}; {recipe["sequences_after_augmentation"]} sequences after it.
* Windows: {train_windows} receptive-field windows (frame stride {opts.frame_stride}); per epoch
  {"all of them" if opts.samples_per_epoch == 0 else f"{opts.samples_per_epoch} drawn without replacement"},
  batch {opts.batch_size}.
* Validation: {opts.val_sequences} new divers (seed stream SeedSequence([{opts.seed}, 1]): different
  bodies, motions and placements), one view each, same camera and noise models, no augmentation.

## Training

Adam, lr {opts.lr:g}, ×{opts.lr_decay:g} per epoch; loss {loss_text}; dropout {opts.dropout:g}; single-output strided form on
{rf}-frame windows.

## Machine

{_machine()}
"""


def _parameter_count(widths: Sequence[int], channels: int) -> int:
    model = TemporalLifter(filter_widths=widths, channels=channels)
    return sum(p.numel() for p in model.parameters())


def final_samples(history: list[EpochRecord]) -> int:
    return sum(r.samples for r in history)


# --------------------------------------------------------------------------- training
def _lineage(init_weights: str) -> list[dict[str, Any]]:
    """The training runs behind a weights file, oldest first: its own ``lineage`` and then itself.

    Files written before the lineage was recorded give only their own run (their card names
    the run before it).
    """
    training = torch.load(init_weights, map_location="cpu", weights_only=False).get("training", {})
    own = {
        "command": training.get("command") or "(command not recorded in that file)",
        "wall_seconds": float(training.get("wall_seconds", math.nan)),
    }
    return [*training.get("lineage", []), own]


def train(opts: TrainLifterOptions, command: str | None = None) -> TrainResult:
    """Run the whole recipe of the module docstring; returns where the weights and card went."""
    start = time.monotonic()
    budget = opts.max_minutes * 60.0 if opts.max_minutes > 0 else math.inf
    if opts.threads:
        torch.set_num_threads(opts.threads)
    command = command or " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.perception.train_lifter"])
    out_dir = Path(opts.out)
    ckpt_dir = Path(opts.checkpoint_dir) if opts.checkpoint_dir else out_dir / "checkpoints"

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
    lineage = _lineage(opts.init_weights) if opts.init_weights else []
    if opts.init_weights:
        start_model = load_lifter(opts.init_weights, camera_rate_hz=opts.camera_rate_hz)
        try:
            model.load_state_dict(start_model.state_dict())
        except RuntimeError as exc:
            raise ValueError(f"--init-weights {opts.init_weights!r} does not fit this architecture and size ({exc})") from None
    parameters = sum(p.numel() for p in model.parameters())
    config = _model_config(model, opts.dropout)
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
        scheduler.step()
        val_start = time.monotonic()
        val = validate(model, val_views)
        validation_seconds = time.monotonic() - val_start
        record = EpochRecord(epoch, total / max(seen, 1), seen, lr, val, time.monotonic() - epoch_start)
        history.append(record)
        if not opts.quiet:
            tqdm.write(
                f"epoch {epoch}: loss {record.train_loss:.4f}, val MPJPE {val.mpjpe_mm:.1f} mm, "
                f"refined 2D {val.refined_2d_px:.2f} px (detector {val.detector_2d_px:.2f} px), "
                f"limb ratio {val.limb_ratio:.3f}, {record.seconds:.0f} s"
            )
        summary = {
            "epoch": epoch, "val_mpjpe_mm": val.mpjpe_mm, "val_refined_2d_px": val.refined_2d_px,
            "val_limb_ratio": val.limb_ratio,
        }  # fmt: skip
        _save_torch(
            ckpt_dir / "last.pt",
            {
                **_weights_payload(model.state_dict(), config, opts.camera_rate_hz, summary),
                "optimiser": optimiser.state_dict(),
                "options": dataclasses.asdict(opts),
            },
        )
        if best is None or val.mpjpe_mm < best.val.mpjpe_mm:
            best = record
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            _save_torch(ckpt_dir / "best.pt", _weights_payload(best_state, config, opts.camera_rate_hz, summary))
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
        "lineage": lineage,
    }
    _save_torch(weights_path, _weights_payload(best_state, config, opts.camera_rate_hz, summary))
    card = _model_card(
        opts, command, recipe, history, best, wall, parameters, len(windows), weights_path.name, stopped_early,
        lineage,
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
    result = train(opts, command)
    best = result.history[result.best_epoch - 1]
    print(
        f"wrote {result.weights_path} (best epoch {result.best_epoch}: val MPJPE {best.val.mpjpe_mm:.1f} mm, "
        f"refined 2D {best.val.refined_2d_px:.2f} px) and {result.card_path} in {result.wall_seconds / 60:.1f} min"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
