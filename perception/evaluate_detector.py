"""Evaluate a 2D keypoint detector on a rendered dataset: PCK per range band, per joint, errors and misses.

Run as python -m diverfollow.perception.evaluate_detector:

    python -m diverfollow.perception.evaluate_detector --data runs/det_heldout_nominal --out runs/det_eval/nominal.json

The frames go through the path training validates on (diverfollow.perception.detector_eval:
the full frame and the true diver box grown by --box-expand, the frames usable for
keypoints only), so the figures here are the ones train_detector reports for the same
weights and data. Per range band (close, medium, long, all): PCK@0.05 and PCK@0.1 of the box
diagonal (a missing joint is a miss), the mean pixel error of the visible joints found, the
missing rate, PCK@0.05 per joint, and PCK@0.05 per behaviour and suit colour. Writes --out
(JSON) and a Markdown table beside it (.md), both atomically. The detector is our weights
file (--detector-weights, default the shipped one) or any ONNX heatmap model (--detector-onnx,
run by onnxruntime).

Held-out sets come from make_detector_data with other seeds and, where the training set
left them out, other suits, behaviours and body heights (--suits, --behaviours,
--height-range); --water medium gives the nominal water, --water turbid the murky preset.
"""

from __future__ import annotations

import hashlib
import math
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from diverfollow.cli import command_name, error_exit, option, parse_options
from diverfollow.config import CROP_ORIENTATIONS
from diverfollow.io import OutputPathError, check_output_file, write_atomic, write_json
from diverfollow.perception.crop_orientation import CropOrientationConfig
from diverfollow.perception.detector_eval import (
    BANDS,
    DEFAULT_BOX_EXPAND,
    PCK_FRACTION,
    band_results,
    detect_dataset,
    per_category_pck,
    per_joint_pck,
)
from diverfollow.perception.detector_scenes import SCENE_LIMIT_FIELDS
from diverfollow.perception.keypoint_detector import KeypointDetector

__all__ = ["REPORT_FORMAT", "EvaluateDetectorOptions", "evaluate", "main", "report_markdown"]

#: ``format`` of the JSON report.
REPORT_FORMAT = "diverfollow.detector-evaluation/1"
#: The looser PCK threshold reported beside PCK@0.05 (a share of the box diagonal).
LOOSE_PCK_FRACTION = 0.1
#: The categorical scene fields the report breaks PCK@0.05 down by (all frames): a weak
#: category (the stage-5 detector's roll views) shows here before it shows in the closed loop.
CATEGORY_FIELDS: tuple[str, ...] = ("behaviour", "suit_colour")


@dataclass
class EvaluateDetectorOptions:
    """Options of ``python -m diverfollow.perception.evaluate_detector``."""

    data: str = option("", "dataset folder (make_detector_data --out), held out from the detector's training")
    detector_weights: str = option("", "keypoint detector weights file (default: the shipped one)")
    detector_onnx: str = option("", "run this ONNX heatmap model (onnxruntime) as the keypoint detector instead")
    out: str = option("", "report file (.json); the Markdown table goes beside it (.md)")
    box_expand: float = option(DEFAULT_BOX_EXPAND, "detector box: the true box's sides scaled by this about its centre")
    max_frames: int = option(0, "read at most this many frames (the first); 0: all")
    batch_size: int = option(32, "frames per detector call")
    threads: int = option(0, "CPU threads for the network; 0: the library's setting")
    crop_orientation: str = option(
        "upright", "upright crops (as training validates), or roll: each frame as the full mode's new track "
        "(the surest of the acquisition turns, then a crop levelled from its joints)", choices=CROP_ORIENTATIONS,
    )
    flip_test: str = option(
        "model", "model (as the weights file or ONNX metadata says), on or off: the flip test "
        "(heatmaps averaged with the mirrored crop's)", choices=("model", "on", "off"),
    )

    def __post_init__(self) -> None:
        if not self.data:
            raise ValueError("--data is required: a dataset folder written by make_detector_data")
        if not self.out:
            raise ValueError("--out is required: the report's .json file")
        if not self.out.endswith(".json"):
            raise ValueError(f"--out must name a .json file, got {self.out!r}")
        if self.detector_weights and self.detector_onnx:
            raise ValueError(
                "--detector-weights and --detector-onnx exclude each other (the ONNX model is the detector)"
            )
        if not (math.isfinite(self.box_expand) and self.box_expand > 0):
            raise ValueError(f"--box-expand must be a positive number, got {self.box_expand!r}")
        for name, low in (("max_frames", 0), ("batch_size", 1), ("threads", 0)):
            if getattr(self, name) < low:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= {low}, got {getattr(self, name)}")

    @property
    def markdown_path(self) -> Path:
        return Path(self.out).with_suffix(".md")


def _plain(value: float) -> float | None:
    """A figure for JSON: NaN (no joint to measure) as null."""
    return None if math.isnan(value) else value


def evaluate(
    detector: KeypointDetector, data: str | Path, *, box_expand: float = DEFAULT_BOX_EXPAND, max_frames: int = 0,
    batch_size: int = 32, crop_orientation: str = "upright",
) -> dict[str, Any]:  # fmt: skip
    """The report of ``detector`` on the dataset ``data`` (module docstring), as plain JSON values.

    ``crop_orientation`` "roll" levels each crop as the ``full`` mode does on a new track
    (:func:`~diverfollow.perception.detector_eval.detect_dataset`); "upright" cuts them upright.

    ``report["bands"][band]`` holds frames, joints, pck (PCK@0.05), pck_0_1 (PCK@0.1), mean_px,
    missing_rate and per_joint_pck (PCK@0.05 by joint name); NaN figures (no visible joint) are null.

    Raises:
        DatasetError: an unreadable dataset, or one without a usable frame.
        ValueError: a bad ``box_expand`` or ``batch_size``.
    """
    from diverfollow.perception.detector_dataset import ShardReader

    reader = ShardReader(data, max_frames)
    orientation = CropOrientationConfig.named(crop_orientation)
    detections = detect_dataset(detector, reader, box_expand=box_expand, batch_size=batch_size,
                                orientation=orientation)  # fmt: skip
    strict, loose = band_results(detections, PCK_FRACTION), band_results(detections, LOOSE_PCK_FRACTION)
    bands = {}
    for band in BANDS:
        result = strict[band]
        bands[band] = {
            "frames": result.frames, "joints": result.joints, "pck": _plain(result.pck),
            "pck_0_1": _plain(loose[band].pck), "mean_px": _plain(result.mean_px),
            "missing_rate": _plain(result.missing_rate),
            "per_joint_pck": {k: _plain(v) for k, v in per_joint_pck(detections, band, PCK_FRACTION).items()},
        }  # fmt: skip
    options = reader.options
    categories = reader.manifest.get("categories", {})
    by_category = {
        field: {name: {**c, "pck": _plain(float(c["pck"]))} for name, c in
                per_category_pck(detections, field, categories[field], PCK_FRACTION).items()}
        for field in CATEGORY_FIELDS if field in categories and field in detections.scene
    }  # fmt: skip
    return {
        "format": REPORT_FORMAT,
        "data": {**reader.describe(), **{key: options.get(key) for key in SCENE_LIMIT_FIELDS if key in options},
                 "usable_frames": len(detections.frame_index)},  # fmt: skip
        "detector": {"name": detector.name, "min_confidence": detector.min_confidence,
                     "flip_test": bool(getattr(detector, "flip_test", False))},
        "box_expand": box_expand,
        "crop_orientation": crop_orientation,
        "pck_fractions": [PCK_FRACTION, LOOSE_PCK_FRACTION],
        "bands": bands,
        "categories": by_category,
    }


def _figure(value: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "–" if value is None else f"{scale * value:.{digits}f}"


def report_markdown(report: dict[str, Any]) -> str:
    """The report as Markdown: where it came from, a table per band, and PCK@0.05 per joint and band."""
    data, bands = report["data"], report["bands"]
    held_out = ", ".join(
        f"{key} {data[key]!r}" for key in SCENE_LIMIT_FIELDS if data.get(key)
    )
    lines = [
        f"# Detector evaluation: `{Path(str(data['folder'])).name}`",
        "",
        f"- detector: {report['detector'].get('file') or report['detector']['name']}"
        + (" (flip test)" if report["detector"].get("flip_test") else ""),
        f"- data: `{data['folder']}`, seed {data['seed']}, {data['frames']} frames read, {data['usable_frames']} "
        f"usable for keypoints{f'; {held_out}' if held_out else ''}",
        f"- path: the full frame and the true diver box x{report['box_expand']:g} through the detector, "
        "visible joints only; a missing joint is a miss",
    ]
    if report.get("crop_orientation") == "roll":
        lines.append("- crops levelled as the full mode's new track does: the surest of the acquisition turns, "
                     "then one crop levelled from its joints")
    if report.get("command"):
        lines.append(f"- command: `{report['command']}`")
    lines += [
        "",
        "| band | frames | visible joints | PCK@0.05 (%) | PCK@0.1 (%) | mean error (px) | missing (%) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for band, b in bands.items():
        lines.append(
            f"| {band} | {b['frames']} | {b['joints']} | {_figure(b['pck'], 100)} | {_figure(b['pck_0_1'], 100)} | "
            f"{_figure(b['mean_px'])} | {_figure(b['missing_rate'], 100)} |"
        )
    lines += ["", "PCK@0.05 (%) per joint:", "", f"| joint | {' | '.join(bands)} |",
              f"| --- |{' ---: |' * len(bands)}"]  # fmt: skip
    for joint in bands["all"]["per_joint_pck"]:
        cells = " | ".join(_figure(bands[band]["per_joint_pck"][joint], 100) for band in bands)
        lines.append(f"| {joint} | {cells} |")
    for field, found in report.get("categories", {}).items():
        label = field.replace("_", " ")
        lines += ["", f"PCK@0.05 (%) per {label}, all frames:", "",
                  f"| {label} | frames | visible joints | PCK@0.05 (%) |", "| --- | ---: | ---: | ---: |"]  # fmt: skip
        lines += [f"| {name} | {c['frames']} | {c['joints']} | {_figure(c['pck'], 100)} |"
                  for name, c in found.items()]  # fmt: skip
    return "\n".join(lines) + "\n"


def _detector(options: EvaluateDetectorOptions) -> tuple[KeypointDetector, dict[str, str]]:
    """The detector the options name, and its file with the sha256 of the bytes read before loading it
    (a training run may replace the file meanwhile)."""
    from diverfollow.perception.full_pipeline import shipped_weights
    from diverfollow.perception.keypoint_detector import OnnxKeypointDetector, TorchKeypointDetector

    threads = options.threads or None
    flip = None if options.flip_test == "model" else options.flip_test == "on"
    path = Path(options.detector_onnx or options.detector_weights or shipped_weights("detector"))
    source = {"file": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""}
    if options.detector_onnx:
        return OnnxKeypointDetector(path, num_threads=threads, flip_test=flip), source
    return TorchKeypointDetector.from_weights(path, num_threads=threads, flip_test=flip), source


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Entry point: parse, evaluate, write the report and its table, print the table (``error:`` on bad input)."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        options = parse_options(EvaluateDetectorOptions, args, __doc__ or "")
        check_output_file(options.out, "--out")
        check_output_file(options.markdown_path, "--out's .md")
        detector, source = _detector(options)
        report = evaluate(detector, options.data, box_expand=options.box_expand, max_frames=options.max_frames,
                          batch_size=options.batch_size, crop_orientation=options.crop_orientation)  # fmt: skip
    except (ValueError, OutputPathError, OSError, ImportError, FileNotFoundError) as error:
        raise error_exit(error) from None
    report["detector"] = {**report["detector"], **source}
    report["command"] = " ".join(shlex.quote(a) for a in [*command_name(EvaluateDetectorOptions).split(), *args])
    markdown = report_markdown(report)
    write_json(options.out, report)
    write_atomic(options.markdown_path, markdown.encode())
    print(markdown, end="")
    return report


if __name__ == "__main__":
    main()
