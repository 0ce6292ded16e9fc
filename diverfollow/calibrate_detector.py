"""``python -m diverfollow.calibrate_detector``: fit synthetic's detector-noise model to the learned detector.

Runs the scripted follower in ``full``-mode episodes (rendered video through the crop
tracker / localiser and the keypoint detector: the errors' temporal correlation needs
sequences, not stills) on each scenario of ``--scenario``, ``--episodes`` each from
``--seed`` (held out: the detector's training and validation data are stills drawn from
their own seeds), and the scripted station keeper on StationKeep-v0 on each of
``--station-scenario`` (none by default): a follower sees the diver from behind, mostly,
a station keeper from in front at 2–5 m, and the error bank replays each view's own errors.
Per camera frame it records the true 2D joints with their in-image and occlusion flags
(``World.diver_keypoints_2d``), the detector's joints, confidences and missing flags, the
apparent size, the range and the water; then fits every parameter of
:class:`~diverfollow.perception.detector_noise.DetectorNoiseModel`
(:func:`~diverfollow.perception.detector_noise_fit.fit_detector_noise`) and writes

* ``--out`` (JSON, :meth:`DetectorNoiseModel.save`; load it with ``python -m diverfollow.eval
  --perception synthetic --detector-noise PATH``), and
* its card beside it (same name, ``.md``): the command, the weights, the frames, the
  fitted values beside the placeholder defaults, the measured error statistics by range
  band, occlusion and water, and the check — the fitted model's simulated errors on the
  same true joints against the measured ones (median and p90 px error, missing rate).

``--records PATH.npz`` also keeps the per-frame records (with the recording options), and
``--from-records PATH.npz`` refits from such records instead of running episodes: seconds
instead of minutes, for a change of the model or the fit (the recording's scenario, episode,
seed and ``--set`` options must be given again, and are checked against the records).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import shlex
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from diverfollow import TASK_ENV_IDS  # (importing diverfollow registers the environments)
from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import RANGE_BANDS_M, Scenario, make_scenario, parse_scenario_names, parse_set_args
from diverfollow.envs.perception_modes import FullPerception
from diverfollow.io import check_output_file, write_atomic
from diverfollow.perception.detector_error_bank import MIN_CELL_ROWS, RANGE_EDGES_M, SHAPE_EDGES, DetectorErrorBank
from diverfollow.perception.detector_noise import ROLL_BIN_EDGES_DEG, DetectorNoiseModel, in_image
from diverfollow.perception.detector_noise_fit import (
    DetectorErrorFrames,
    DetectorNoiseFit,
    ErrorStatistics,
    error_statistics,
    fit_detector_noise,
    joint_bias,
    simulate_detections,
)
from diverfollow.perception.full_pipeline import shipped_weights
from diverfollow.perception.metrics import range_band
from diverfollow.perception.pipeline import DEFAULT_LIFTER_WEIGHTS
from diverfollow.policies import scripted_policy
from diverfollow.rollout import run_episode
from diverfollow.skeleton import JOINT_NAMES, NUM_JOINTS

__all__ = ["CalibrateDetectorOptions", "FrameRecorder", "calibrate", "main"]


@dataclass
class CalibrateDetectorOptions:
    """Options of ``python -m diverfollow.calibrate_detector``."""

    scenario: str = option("close,medium,long,turbid", "scenario presets of the follow episodes, comma-separated")
    station_scenario: str = option("", "scenario presets of station-keeping episodes (StationKeep-v0, the scripted "
                                       "station keeper: the diver seen from in front, near), comma-separated; "
                                       "none by default")
    episodes: int = option(3, "full-mode episodes per scenario")
    seed: int = option(100, "seed of each scenario's first episode; episode i uses seed + i")
    out: str = option("perception/weights/detector_noise.json", "the fitted model (.json); its card goes beside (.md)")
    set: list[str] = option(None, "scenario override key=value (repeatable)", repeat=True)
    detector_weights: str = option("", "keypoint detector weights file (default: the shipped one)")
    localiser_weights: str = option("", "person localiser weights file (default: the shipped one)")
    detector_onnx: str = option("", "run this ONNX heatmap model (onnxruntime) as the keypoint detector")
    lifter_weights: str = option("", "lifter weights file (default: the shipped one)")
    threads: int = option(0, "CPU threads for the networks; 0: the libraries' settings")
    check_seed: int = option(0, "seed of the fitted model's simulation in the card's check")
    records: str = option("", "also write the per-frame records to this .npz")
    from_records: str = option("", "fit to the records of an earlier run (.npz written by --records) instead of "
                                   "running episodes; give that run's --scenario, --station-scenario, --episodes, "
                                   "--seed and --set")
    bank: str = option("", "also write the detector's recorded errors, replayed by view by "
                           "perception.detector_noise=replay, to this .npz (its card beside, .md)")
    quiet: bool = option(False, "no progress bar")

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}")
        if self.threads < 0:
            raise ValueError(f"--threads must be >= 0, got {self.threads}")
        if not self.out.endswith(".json"):
            raise ValueError(f"--out must name a .json file, got {self.out!r}")
        if self.records and not self.records.endswith(".npz"):
            raise ValueError(f"--records must name an .npz file, got {self.records!r}")
        if self.from_records and not self.from_records.endswith(".npz"):
            raise ValueError(f"--from-records must name an .npz file, got {self.from_records!r}")
        if self.bank and not self.bank.endswith(".npz"):
            raise ValueError(f"--bank must name an .npz file, got {self.bank!r}")
        if self.from_records and self.records:
            raise ValueError("--from-records and --records exclude each other (the records are already written)")
        for flag, names in (("--scenario", self.scenario), ("--station-scenario", self.station_scenario)):
            if names:  # refused here, before any episode runs
                parse_scenario_names(names, flag)
        if self.detector_weights and self.detector_onnx:
            raise ValueError(
                "--detector-weights and --detector-onnx exclude each other (the ONNX model is the detector)"
            )

    @property
    def scenarios(self) -> list[str]:
        return parse_scenario_names(self.scenario)

    @property
    def station_scenarios(self) -> list[str]:
        return parse_scenario_names(self.station_scenario, "--station-scenario") if self.station_scenario else []

    def episode_sets(self) -> list[tuple[str, str]]:
        """(task, scenario name) of each scenario's episodes, the follow ones first."""
        return [("follow", name) for name in self.scenarios] + [("station", name) for name in self.station_scenarios]


def water_label(scenario: Scenario) -> str:
    """How the card names a scenario's water (Jerlov type and the extra turbidity)."""
    return f"Jerlov {scenario.water.jerlov_type}, turbidity {scenario.water.turbidity:g}"


class FrameRecorder:
    """A :class:`~diverfollow.rollout.FrameSink` that keeps, per camera frame of a ``full``-mode env,
    the truth and the detector's answer (the rows of :class:`DetectorErrorFrames`)."""

    def __init__(self) -> None:
        self.rows: dict[str, list[Any]] = {name: [] for name in (
            "true_px", "in_image", "occluded", "detected_px", "confidence", "detector_ran", "range_m", "water", "track",
        )}  # fmt: skip
        self.track = -1
        self.image_size: tuple[int, int] | None = None

    def start_track(self) -> None:
        """The frames that follow are a new sequence (an episode)."""
        self.track += 1

    def add(self, env: Any, info: dict[str, Any]) -> None:
        if not info["camera_frame"]:
            return
        unwrapped = env.unwrapped
        world, perception = unwrapped.world, unwrapped.perception
        if not isinstance(perception, FullPerception) or perception.last_step is None:
            raise ValueError("FrameRecorder needs a full-mode env that has processed this frame")
        width, height = world.intrinsics.width, world.intrinsics.height
        self.image_size = (width, height)
        truth = world.diver_keypoints_2d()
        detection = perception.last_step.detection
        detected = np.full((NUM_JOINTS, 2), np.nan)
        confidence = np.zeros(NUM_JOINTS)
        if detection is not None:
            # As the full pipeline passes them on: confident and inside the image (pixel edges).
            usable = ~detection.missing & in_image(detection.keypoints_px, (width, height))
            detected = np.where(usable[:, None], detection.keypoints_px, np.nan)
            confidence = np.asarray(detection.confidence, dtype=np.float64)
        values = {
            "true_px": truth.pixels, "in_image": truth.in_image, "occluded": truth.occluded, "detected_px": detected,
            "confidence": confidence, "detector_ran": detection is not None,
            "range_m": float(np.linalg.norm(info["true_diver_position_camera"])),
            "water": water_label(world.scenario), "track": self.track,
        }  # fmt: skip
        for name, value in values.items():
            self.rows[name].append(value)

    def frames(self) -> DetectorErrorFrames:
        if self.image_size is None:
            raise ValueError("no camera frame was recorded")
        arrays = {name: np.asarray(values) for name, values in self.rows.items()}
        return DetectorErrorFrames(
            true_px=arrays["true_px"].astype(np.float64), in_image=arrays["in_image"].astype(bool),
            occluded=arrays["occluded"].astype(bool), detected_px=arrays["detected_px"].astype(np.float64),
            confidence=arrays["confidence"].astype(np.float64), detector_ran=arrays["detector_ran"].astype(bool),
            range_m=arrays["range_m"].astype(np.float64), water=arrays["water"].astype(str),
            track=arrays["track"].astype(np.int64), image_size=self.image_size,
        )  # fmt: skip


def _weights_line(path: Path) -> str:
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:12]
    return f"`{path.name}` (sha256 {digest}…)"


def _figure(value: float, digits: int = 2, sign: str = "") -> str:
    return "–" if not math.isfinite(value) else f"{value:{sign}.{digits}f}"


def _stats_row(label: str, stats: ErrorStatistics) -> str:
    return (
        f"| {label} | {stats.frames} | {stats.joints} | {_figure(stats.median_px)} | {_figure(stats.p90_px)} | "
        f"{_figure(100 * stats.median_size_fraction, 1)} | {_figure(stats.missing_rate, 3)} | "
        f"{_figure(stats.no_detection_rate, 3)} |"
    )


_PAIRS = "hips, knees, ankles, shoulders, elbows, wrists"
_EDGES = (0.0, *ROLL_BIN_EDGES_DEG, 180.0)
#: How the card names the view bins of the roll factors.
_VIEW_BINS = "view bins: the diver's roll in the image " + ", ".join(
    f"{low:g}–{high:g}°" for low, high in zip(_EDGES[:-1], _EDGES[1:], strict=True))


def _episodes_line(options: CalibrateDetectorOptions) -> str:
    """What the card says of the recorded episodes."""
    station = options.station_scenarios
    return (f"`full` perception, {options.episodes} episodes each from seed {options.seed}: the scripted follower "
            f"on scenarios {', '.join(options.scenarios)}"
            + (f", the scripted station keeper (StationKeep-v0) on {', '.join(station)}" if station else "")
            + f" (scenario overrides: {', '.join(options.set) or 'none'})")  # fmt: skip


def _provenance(options: CalibrateDetectorOptions, recorded: str, wall_s: float) -> str:
    if not options.from_records:
        return f"wall time {wall_s / 60:.1f} min"
    digest = hashlib.sha256(Path(options.from_records).read_bytes()).hexdigest()[:12]
    return (f"frames read from the records `{Path(options.from_records).name}` (sha256 {digest}…; recorded by "
            f"{recorded}), not from new episodes; the fit took {wall_s:.1f} s")  # fmt: skip


def _groups(frames: DetectorErrorFrames) -> list[tuple[str, np.ndarray, str]]:
    """(label, frame rows, joints) of the card's measured-statistics table."""
    bands = range_band(frames.range_m)
    groups: list[tuple[str, np.ndarray, str]] = []
    for band, (low, high) in RANGE_BANDS_M.items():
        groups.append((f"range {band} ({low:.2f}–{high:.2f} m)", bands == band, "all"))
    groups.append(("range outside the bands", bands == "", "all"))
    view = DetectorNoiseModel.roll_bins(frames.true_px)
    for b, (low, high) in enumerate(zip(_EDGES[:-1], _EDGES[1:], strict=True)):
        groups.append((f"roll in the image {low:g}–{high:g}°", view == b, "all"))
    everything = np.ones(len(frames), dtype=bool)
    groups += [("visible joints", everything, "visible"), ("occluded joints", everything, "occluded")]
    groups += [(f"water {label}", frames.water == label, "all") for label in sorted(set(frames.water.tolist()))]
    groups.append(("all", everything, "all"))
    return groups


def card(
    options: CalibrateDetectorOptions,
    command: str,
    fit: DetectorNoiseFit,
    frames: DetectorErrorFrames,
    simulated: DetectorErrorFrames,
    weights: dict[str, str],
    wall_s: float,
    recorded: str = "",
) -> str:
    """The model card (Markdown) of a fit: what it was fitted to, the values, the statistics and the check.

    ``recorded``: with ``--from-records``, how the records were made (their command, or a note).
    """
    model, defaults = fit.model, DetectorNoiseModel()
    parameters = []
    for f in dataclasses.fields(DetectorNoiseModel):
        if f.name not in ("joint_sigma_factors", "bone_bias_limbs", "outlier_joint_factors"):  # the joints' table
            fitted, default = getattr(model, f.name), getattr(defaults, f.name)
            if isinstance(fitted, tuple):  # the left/right pairs' or the view bins'
                what = _VIEW_BINS if f.name.endswith("_roll_factors") else _PAIRS
                fitted, default = (", ".join(f"{v:.3g}" for v in value) for value in (fitted, default))
                parameters.append(f"| `{f.name}` ({what}) | {fitted} | {default} |")
            else:
                parameters.append(f"| `{f.name}` | {fitted:.4g} | {default:.4g} |")
    bias = joint_bias(frames)
    found = frames.in_image & ~frames.occluded & np.isfinite(frames.detected_px).all(axis=-1)
    joints = [
        f"| {JOINT_NAMES[j]} | {int(found[:, j].sum())} | {model.joint_sigma_factors[j]:.3f} | "
        f"{defaults.joint_sigma_factors[j]:.2f} | {_figure(100 * model.bone_bias_limbs[j], 1, '+')} | "
        f"{model.outlier_joint_factors[j]:.2f} | "
        f"{_figure(100 * bias[j, 0], 1, '+')} | {_figure(100 * bias[j, 1], 1, '+')} |"
        for j in range(NUM_JOINTS)
    ]
    header = (
        "| group | frames with a detection | joints in the image | median error (px) | p90 error (px) "
        "| median error (% of L) | missing rate | no-detection rate |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- |"
    )
    measured = [_stats_row(label, error_statistics(frames, rows, kind)) for label, rows, kind in _groups(frames)]
    check = []
    for label, rows, kind in _groups(frames):
        ours, sim = error_statistics(frames, rows, kind), error_statistics(simulated, rows, kind, simulated=True)
        if ours.joints == 0:
            continue
        check.append(
            f"| {label} | {_figure(ours.median_px)} / {_figure(sim.median_px)} | {_figure(ours.p90_px)} / "
            f"{_figure(sim.p90_px)} | {_figure(ours.missing_rate, 3)} / {_figure(sim.missing_rate, 3)} |"
        )
    counts = fit.counts
    line_note = ""
    if fit.proportional:
        line_note = " (σ₀ fixed at 0: the apparent sizes spread too little to separate it from f)"
    nl = "\n"
    return f"""# Detector-noise model — the `synthetic` mode's, fitted to the learned detector

Written by `python -m diverfollow.calibrate_detector` with `{Path(options.out).name}` beside it; do not edit by
hand. The model is described in `diverfollow.perception.detector_noise`, the fit in
`diverfollow.perception.detector_noise_fit`. Use it with
`python -m diverfollow.eval --perception synthetic --detector-noise {options.out}`; the one shipped as
`perception/weights/detector_noise.json` is `synthetic`'s `perception.detector_noise=calibrated` (and, under its
default `replay`, gives the joints the replayed detector error bank did not record and the bone bias).

## What it was fitted to

* detector: {weights["detector"]}; localiser: {weights["localiser"]}; lifter: {weights["lifter"]}
* {_episodes_line(options)}
* {counts["frames"]} camera frames, {counts["detected_frames"]} with a detection; {counts["visible_detections"]}
  visible and {counts["occluded_detections"]} occluded joints found; {counts["decidable_pairs"]} frame-and-pair
  cases where a left/right swap is decidable, {counts["swapped_pairs"]} of them swapped;
  {counts["outliers"]} gross outliers; {counts["ar_pairs"]} lag-1 pairs
* {_provenance(options, recorded, wall_s)}

```
{command}
```

## Fitted values

σ_tj = (σ₀ + f·L_t)·c_j px per axis, L_t the mean 2D length of the 8 limbs{line_note}.

| parameter | fitted | placeholder default |
| --- | --- | --- |
{nl.join(parameters)}

| joint | visible detections | c_j (fitted) | c_j (default) | bone bias b_j (% of L) | outlier factor \
| mean offset x (% of L) | mean offset y (% of L) |
| --- | --- | --- | --- | --- | --- | --- | --- |
{nl.join(joints)}

A joint without visible detections keeps the mean factor. The outlier factor multiplies
`outlier_probability` for that joint (step 4). The bone bias (the model's step 0) is
the detector's mean displacement of the joint along its bone, from its reference joint (parent;
the Spine for the Hip) to it, negative towards the reference. The mean offsets are the
detector's constant displacement of a joint from its label in image axes (visible joints
found); the part the bone bias does not take shows as persistence in the fitted AR coefficient
and as spread.

## Measured errors

Distances between the detected and the true joint over the joints found, as the pipeline gets
them (a left/right swap counts as its error); missing rate over the joints in the image on
frames where the detector ran; no-detection rate: frames with ≥ 8 joints in the image on which
no box was found (the detector did not run) — the model has no term for these, which reach
`synthetic` as frames with every joint detected.

{header}
{nl.join(measured)}

## Check: measured / simulated

The fitted model run on the same true joints (each episode one sequence, seed {options.check_seed}), on the
frames where the detector ran.

| group | median error (px) | p90 error (px) | missing rate |
| --- | --- | --- | --- |
{nl.join(check)}
"""


#: The options that say how records were made: written with them, checked against ``--from-records``'s.
_RECORDING_OPTIONS = ("scenario", "station-scenario", "episodes", "seed", "set")
#: Recording facts that records written before them do not hold, and what such records stand for (None:
#: not known, not checked).
_RECORDED_LATER: dict[str, Any] = {"detector_flip_test": None, "station_scenarios": []}
#: What the check reads for an ordinary recording fact that records lack (always a difference).
_NOT_RECORDED = "(not recorded)"


def _flip_test(options: CalibrateDetectorOptions) -> str:
    """The detector's flip test in the episodes (``perception.detector_flip_test`` of the scenarios and ``--set``)."""
    overrides = parse_set_args(options.set)
    return ",".join(sorted({make_scenario(name, overrides).perception.detector_flip_test
                            for _, name in options.episode_sets()}))  # fmt: skip


def _recording(options: CalibrateDetectorOptions) -> dict[str, Any]:
    return {"scenarios": options.scenarios, "station_scenarios": options.station_scenarios,
            "episodes": options.episodes, "seed": options.seed, "set": list(options.set),
            "detector_flip_test": _flip_test(options)}  # fmt: skip


def _save_records(path: Path, frames: DetectorErrorFrames, options: CalibrateDetectorOptions, command: str) -> None:
    buffer = io.BytesIO()
    arrays = {f.name: getattr(frames, f.name) for f in dataclasses.fields(frames)}
    recording = json.dumps({"command": command, **_recording(options)})
    np.savez_compressed(buffer, **arrays, recording=np.array(recording))
    write_atomic(path, buffer.getvalue())


def load_records(path: str | Path, options: CalibrateDetectorOptions) -> tuple[DetectorErrorFrames, str, str]:
    """The frames of records written by ``--records``, how they were recorded (the command, or a note) and the
    detector's flip test then ("on", "off", or a note where the records predate keeping it).

    Raises:
        ValueError: not a readable records file (naming it and what is wrong), or records whose
            recording options differ from ``options``'s (naming each).
    """
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"--from-records {where!r}: not a readable .npz file ({exc})") from None
    names = [f.name for f in dataclasses.fields(DetectorErrorFrames)]
    missing = [name for name in names if name not in arrays]
    if missing:
        raise ValueError(f"--from-records {where!r}: not detector records, {missing} missing (expected {names})")
    try:
        values: dict[str, Any] = {name: arrays[name] for name in names}
        values["image_size"] = tuple(int(v) for v in values["image_size"])
        values["water"] = values["water"].astype(str)
        frames = DetectorErrorFrames(**values)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--from-records {where!r}: {exc}") from None
    unkept = "as the records were made (they predate keeping it)"
    if "recording" not in arrays:
        return frames, ("a command the records do not store (written before they kept it; this command without "
                        "--from-records runs the same episodes)"), unkept
    recording = json.loads(str(arrays["recording"]))
    kept = {key: recording[key] if key in recording else _RECORDED_LATER.get(key, _NOT_RECORDED)
            for key in _recording(options)}  # fmt: skip
    differ = [f"{key}: records {kept[key]!r}, options {value!r}" for key, value in _recording(options).items()
              if kept[key] is not None and kept[key] != value]  # fmt: skip
    if differ:
        raise ValueError(f"--from-records {where!r} were recorded with other options ({'; '.join(differ)}): give "
                         f"those of the recording ({', '.join('--' + o for o in _RECORDING_OPTIONS)})")  # fmt: skip
    return frames, f"`{recording.get('command', '?')}`", recording.get("detector_flip_test", unkept)


def calibrate(options: CalibrateDetectorOptions, command: str) -> DetectorNoiseFit:
    """Run the episodes, fit the model, write the JSON and its card (and the records); return the fit.

    Raises:
        ValueError, OSError, ImportError: options that cannot run, unusable weights (one line each).
    """
    out = check_output_file(options.out, "--out")
    check_output_file(out.with_suffix(".md"), "--out")
    if options.records:
        check_output_file(options.records, "--records")
    if options.bank:
        check_output_file(options.bank, "--bank")
        check_output_file(Path(options.bank).with_suffix(".md"), "--bank")
    overrides = parse_set_args(options.set)
    scenarios = {(task, name): make_scenario(name, overrides) for task, name in options.episode_sets()}
    paths: dict[str, Path] = {
        "detector": Path(options.detector_onnx or options.detector_weights or shipped_weights("detector")),
        "localiser": Path(options.localiser_weights or shipped_weights("localiser")),
    }
    started = time.perf_counter()
    recorded, flip_test = "", _flip_test(options)
    if options.from_records:
        frames, recorded, flip_test = load_records(options.from_records, options)
        paths["lifter"] = Path(options.lifter_weights) if options.lifter_weights else DEFAULT_LIFTER_WEIGHTS
    else:
        frames = _record(options, scenarios, paths)
    fit = fit_detector_noise(frames)
    wall = time.perf_counter() - started
    simulated = simulate_detections(fit.model, frames, np.random.default_rng(options.check_seed))
    weights = {kind: _weights_line(path) for kind, path in paths.items()}
    weights["detector"] += f", flip test {flip_test} (`perception.detector_flip_test`)"
    source = {
        "command": command, "detector_weights": paths["detector"].name,
        "localiser_weights": paths["localiser"].name, "lifter_weights": paths["lifter"].name,
        "scenarios": options.scenarios, "station_scenarios": options.station_scenarios,
        "episodes_per_scenario": options.episodes, "seed": options.seed,
        "set": list(options.set), "detector_flip_test": flip_test, "counts": fit.counts,
        "proportional": fit.proportional, "wall_time_s": wall,
        **({"records": Path(options.from_records).name, "recorded_by": recorded} if options.from_records else {}),
    }  # fmt: skip
    fit.model.save(out, source)
    text = card(options, command, fit, frames, simulated, weights, wall, recorded)
    write_atomic(out.with_suffix(".md"), text.encode())
    if options.records:
        _save_records(Path(options.records), frames, options, command)
    if options.bank:
        recording = f"{recorded or command}; {weights['detector']}"
        bank = DetectorErrorBank.from_records(frames, source=recording)
        bank.save(options.bank)
        card_text = bank_card(bank, frames, command, weights, recorded, time.perf_counter() - started)
        write_atomic(Path(options.bank).with_suffix(".md"), card_text.encode())
    return fit


def _bin_names(edges: tuple[float, ...], unit: str) -> list[str]:
    """Names of the bins that ``edges`` split a line into ("below 4 m", "4–7.5 m", "above 7.5 m")."""
    inner = [f"{lo:g}–{hi:g}{unit}" for lo, hi in zip(edges[:-1], edges[1:], strict=True)]
    return [f"below {edges[0]:g}{unit}", *inner, f"above {edges[-1]:g}{unit}"]


def bank_card(
    bank: DetectorErrorBank, frames: DetectorErrorFrames, command: str, weights: dict[str, str], recorded: str,
    wall_s: float,
) -> str:
    """The card (Markdown) of a detector error bank: what it was recorded from (``recorded``: the records'
    own command with ``--from-records``, else empty), its rows and view cells, and the recorded errors by range
    and foreshortening bin."""
    name = "detector_error_bank"
    levels = []
    for level, what in enumerate(("range, side, foreshortening, roll, occlusion", "range, side, foreshortening, roll",
                                  "range, side, foreshortening", "range, side")):  # fmt: skip
        _, counts = np.unique(bank.cells[:, level], return_counts=True)
        sparse = counts < MIN_CELL_ROWS
        levels.append(f"| {what} | {len(counts)} | {int(sparse.sum())} | {int(counts[sparse].sum())} |")
    size = np.linalg.norm(bank.errors, axis=-1)  # in units of L_t
    rows = []
    range_names = _bin_names(RANGE_EDGES_M, " m")
    shape_names = _bin_names(SHAPE_EDGES, "")
    shape_bins = len(shape_names)
    for r, range_name in enumerate(range_names):
        for q, shape_name in enumerate(shape_names):
            shaped = bank.cells[:, 2]  # (range · 2 + side) · shape bins + shape bin
            pick = (shaped // shape_bins // 2 == r) & (shaped % shape_bins == q)
            errors = size[pick][bank.recorded[pick]]
            found = errors[np.isfinite(errors)]
            if not len(found):
                continue
            rows.append(f"| {range_name} | {shape_name} | {int(pick.sum())} | {np.median(found):.3f} | "
                        f"{np.percentile(found, 90):.3f} | {100 * np.mean(found > 0.5):.1f} | "
                        f"{100 * (1 - len(found) / len(errors)):.2f} |")  # fmt: skip
    ran = int(np.count_nonzero(frames.detector_ran))
    return "\n".join([
        f"# Detector error bank — `{name}.npz`, replayed by `perception.detector_noise=replay`",
        "",
        "Written by `python -m diverfollow.calibrate_detector --bank`; do not edit by hand. What it holds and how",
        "it is replayed: `diverfollow.perception.detector_error_bank`. Use it with",
        "`python -m diverfollow.eval --perception synthetic --set perception.detector_noise=replay` (the bank",
        "shipped as `perception/weights/detector_error_bank.npz`; the fitted model beside it, `detector_noise.json`,",
        "gives the joints the bank did not record and the bias along the bones the pipeline takes out).",
        "",
        "## What it was recorded from",
        "",
        *(f"* {kind}: {line}" for kind, line in weights.items()),
        f"* {len(frames)} camera frames of `full`-mode episodes, {ran} with a detection; the bank keeps the "
        f"{len(bank)} of them with a detection and the diver's size known, one row each",
        *([f"* the episodes recorded by {recorded}"] if recorded else []),
        "",
        "```",
        command,
        "```",
        "",
        f"This command's wall time {wall_s / 60.0:.1f} min. How well `synthetic` on a bank stands for `full`",
        "(Table 2 per band, and closed loop, against `full` on the same seeds) is measured in `docs/benchmarks.md`",
        "each time a bank is recorded (its sections on the calibration).",
        "",
        "## View cells",
        "",
        f"A frame draws from the finest level whose cell holds at least {MIN_CELL_ROWS} rows.",
        "",
        "| level | cells | cells with fewer rows | their rows |",
        "| --- | --- | --- | --- |",
        *levels,
        "",
        "## Recorded errors",
        "",
        "Distance between the detected and the true joint in units of the diver's apparent limb length L_t, over",
        "the joints in the image the detector found; gross: beyond half a limb; missed: reported missing. The",
        "foreshortening q = L_t · range / image width is about 0.2 for an adult seen side-on.",
        "",
        "| range | q | rows | median | p90 | gross (%) | missed (%) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
    ])


def _record(options: CalibrateDetectorOptions, scenarios: dict[tuple[str, str], Scenario], paths: dict[str, Path]
            ) -> DetectorErrorFrames:  # fmt: skip
    """Run the ``full``-mode episodes of each (task, scenario name) and return their frames; ``paths`` gains the
    lifter's weights."""
    perception = FullPerception(
        detector_weights=None if options.detector_onnx else paths["detector"], localiser_weights=paths["localiser"],
        detector_backend="onnx" if options.detector_onnx else "torch", detector_onnx=options.detector_onnx or None,
        lifter_weights=options.lifter_weights or None, num_threads=options.threads or None,
    )  # fmt: skip
    paths["lifter"] = perception.lifter_weights
    recorder = FrameRecorder()
    for (task, name), scenario in scenarios.items():
        env = gym.make(TASK_ENV_IDS[task], perception=perception, scenario=scenario,
                       max_episode_steps=scenario.max_episode_steps)  # fmt: skip
        try:
            policy = scripted_policy(task, scenario)
            for index in tqdm(range(options.episodes), desc=f"calibrate/{task}/{name}", disable=options.quiet,
                              unit="ep"):  # fmt: skip
                recorder.start_track()
                run_episode(env, policy, options.seed + index, recorder)
        finally:
            env.close()
    return recorder.frames()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        options = parse_options(CalibrateDetectorOptions, args, __doc__.splitlines()[0])
    except ValueError as error:  # a setting __post_init__ refuses
        raise error_exit(error) from None
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "diverfollow.calibrate_detector", *args])
    try:
        fit = calibrate(options, command)
    except (KeyError, ValueError, OSError, ImportError) as error:
        raise error_exit(error) from None
    print(f"detector-noise model: {options.out} (card {Path(options.out).with_suffix('.md')})")
    for f in dataclasses.fields(DetectorNoiseModel):
        value = getattr(fit.model, f.name)
        text = ", ".join(f"{v:.3f}" for v in value) if isinstance(value, tuple) else f"{value:.4g}"
        print(f"  {f.name}: {text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
