"""The keypoint detector's weights file: its format, how it is written, and the one safe way to read it.

Like the lifter's (:mod:`~diverfollow.perception.lifter_weights`, whose reader, writer and
checks this module calls), a detector weights file is **data, never code**: a ``torch.save``
archive of plain values and tensors, read only through
:func:`~diverfollow.perception.lifter_weights.read_weights` (torch's loader with ``weights_only=True``).

Layout (``format`` = :data:`DETECTOR_WEIGHTS_FORMAT`)::

    format               "diverfollow.heatmap-detector/1"
    model_config         HeatmapNet keyword arguments (DETECTOR_CONFIG_KEYS)
    state_dict           {name: tensor} of the model
    input_normalisation  {"layout", "mean", "std"}: the crops the model was trained on
    heatmap_stride       crop pixels per heatmap pixel (4)
    sigma                the training targets' Gaussian sigma (heatmap px): DARK's kernel
    min_confidence       heatmap peak below which a joint is missing (calibrated on held-out renders)
    flip_test            optional (absent: false): heatmaps averaged with the mirrored crop's, as trained
    joint_order          the 16 joint names, Human3.6M order
    training             what the run that wrote it recorded (command, figures, wall time)

A file that cannot be used — missing, empty, truncated, not a torch archive, holding
objects other than plain data, of another format, with missing fields, another input
convention or joint order, or tensors that do not fit its ``model_config`` — raises
:class:`~diverfollow.perception.lifter_weights.WeightsFileError` (a ValueError) naming the
file and what is wrong, in one line: ``detector weights '<path>': <problem>``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

from diverfollow.perception.detector_net import HEATMAP_STRIDE, INPUT_MEAN, INPUT_STD, HeatmapNet
from diverfollow.perception.lifter_weights import WeightsFileError, check_state_dict, read_weights, save_weights
from diverfollow.skeleton import JOINT_NAMES

__all__ = [
    "DETECTOR_CONFIG_KEYS",
    "DETECTOR_WEIGHTS_FORMAT",
    "INPUT_NORMALISATION",
    "LoadedDetector",
    "detector_config",
    "detector_payload",
    "load_detector",
    "read_detector_weights",
    "save_detector_weights",
]

#: Identifies a detector weights file; bumped when its layout changes.
DETECTOR_WEIGHTS_FORMAT = "diverfollow.heatmap-detector/1"
DETECTOR_CONFIG_KEYS = ("input_size", "widths", "stem_blocks", "num_modules", "blocks_per_module", "num_joints")
#: The input convention, stored in the file so a loader cannot mistake it.
INPUT_NORMALISATION: dict[str, Any] = {
    "layout": "(N, 3, S, S) float32 RGB, (intensity / 255 - mean) / std per channel",
    "mean": list(INPUT_MEAN),
    "std": list(INPUT_STD),
}
REQUIRED_FIELDS = (
    "model_config", "state_dict", "input_normalisation", "heatmap_stride", "sigma", "min_confidence", "joint_order",
)  # fmt: skip
KIND = "detector weights"
#: The command that writes detector weights (named in read errors).
TRAIN_COMMAND = "python -m diverfollow.perception.train_detector"


class LoadedDetector(NamedTuple):
    """A detector rebuilt from its weights file.

    Attributes:
        model: the network, in eval mode.
        sigma: its targets' Gaussian sigma (heatmap px), for DARK decoding.
        min_confidence: its missing-joint threshold.
        training: the file's ``training`` record.
        flip_test: whether it runs with the flip test (the file's ``flip_test``; False when absent).
    """

    model: HeatmapNet
    sigma: float
    min_confidence: float
    training: dict[str, Any]
    flip_test: bool = False


def detector_config(model: HeatmapNet) -> dict[str, Any]:
    """The ``model_config`` entry of ``model``: the keyword arguments that rebuild it."""
    return {
        "input_size": model.input_size,
        "widths": list(model.widths),
        "stem_blocks": model.stem_blocks,
        "num_modules": model.num_modules,
        "blocks_per_module": model.blocks_per_module,
        "num_joints": model.num_joints,
    }


def detector_payload(
    model: HeatmapNet, sigma: float, min_confidence: float, training: dict[str, Any], flip_test: bool = False
) -> dict[str, Any]:
    """The contents of a detector weights file (module docstring), tensors copied to the CPU.

    Args:
        model: the trained network.
        sigma: the Gaussian sigma (heatmap px) of its training targets.
        min_confidence: the heatmap peak below which a joint is missing.
        training: what the run records about itself (plain values only).
        flip_test: whether it is run with the flip test (its validation was).
    """
    return {
        "format": DETECTOR_WEIGHTS_FORMAT,
        "model_config": detector_config(model),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "input_normalisation": dict(INPUT_NORMALISATION),
        "heatmap_stride": model.stride,
        "sigma": float(sigma),
        "min_confidence": float(min_confidence),
        "flip_test": bool(flip_test),
        "joint_order": list(JOINT_NAMES),
        "training": training,
    }


def save_detector_weights(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (:func:`detector_payload`, optionally with more plain entries) atomically, mode 0644."""
    save_weights(path, payload)


def read_detector_weights(path: str | Path) -> dict[str, Any]:
    """Read a detector weights file safely and check its format and fields (module docstring).

    Raises:
        WeightsFileError: as :func:`~diverfollow.perception.lifter_weights.read_weights`.
    """
    return read_weights(path, DETECTOR_WEIGHTS_FORMAT, REQUIRED_FIELDS, KIND, TRAIN_COMMAND)


def load_detector(path: str | Path) -> LoadedDetector:
    """Rebuild a trained detector from its weights file, in eval mode, after checking every part of it.

    Raises:
        WeightsFileError: as :func:`read_detector_weights`, or another input convention,
            stride or joint order, a sigma or threshold out of range, a config that cannot
            build a model, or missing/unexpected/wrongly shaped/non-finite tensors.
    """
    payload = read_detector_weights(path)
    config = payload["model_config"]
    missing = [k for k in DETECTOR_CONFIG_KEYS if not isinstance(config, dict) or k not in config]
    if missing:
        raise WeightsFileError(path, f"model_config lacks {missing}", KIND)
    normalisation = payload["input_normalisation"]
    ours = [INPUT_NORMALISATION["mean"], INPUT_NORMALISATION["std"]]
    if not isinstance(normalisation, dict) or [normalisation.get("mean"), normalisation.get("std")] != ours:
        problem = f"input normalisation {normalisation!r} is not this code's {INPUT_NORMALISATION!r}"
        raise WeightsFileError(path, problem, KIND)
    stride = payload["heatmap_stride"]
    if stride != HEATMAP_STRIDE:
        raise WeightsFileError(path, f"heatmap_stride {stride!r}, but this code's net has {HEATMAP_STRIDE}", KIND)
    joints = payload["joint_order"]
    if not isinstance(joints, (list, tuple)) or list(joints) != list(JOINT_NAMES):
        problem = f"joint_order {joints!r} is not the Human3.6M 16-joint order {list(JOINT_NAMES)!r}"
        raise WeightsFileError(path, problem, KIND)
    sigma, threshold = payload["sigma"], payload["min_confidence"]
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise WeightsFileError(path, f"sigma must be a positive number of heatmap px, got {sigma!r}", KIND)
    if not (isinstance(threshold, (int, float)) and 0.0 <= threshold <= 1.0):
        raise WeightsFileError(path, f"min_confidence must be in [0, 1], got {threshold!r}", KIND)
    try:
        model = HeatmapNet(**{k: config[k] for k in DETECTOR_CONFIG_KEYS})
    except (TypeError, ValueError) as exc:
        raise WeightsFileError(path, f"bad model_config ({exc})", KIND) from None
    flip_test = payload.get("flip_test", False)
    if not isinstance(flip_test, bool):
        raise WeightsFileError(path, f"flip_test must be true or false, got {flip_test!r}", KIND)
    state = check_state_dict(path, model, payload["state_dict"], KIND)
    model.load_state_dict(state)
    training = payload.get("training", {})
    return LoadedDetector(
        model.eval(), float(sigma), float(threshold), training if isinstance(training, dict) else {}, flip_test
    )

