"""``python -m diverfollow.eval``: score a policy closed-loop on a scenario.

Runs ``--episodes`` seeded episodes of the task (``--task follow``: Follow-v0, range and
bearing errors; ``--task station``: StationKeep-v0, the distance from the station goal and
the heading error, :mod:`diverfollow.scoring`) on each scenario of ``--scenario``
(one preset, or several comma-separated), prints a summary table and writes
``OUT/report.json`` (options, scenarios, one row per episode, summary; with several
scenarios also ``summary.by_scenario``). ``summary.perception`` scores the perception
in the loop as the paper's Table 2 does, per range band, the bands pooled and overall, on the camera
frames with a fresh estimate while the diver was in view (``coverage`` is their share of
those frames). ``--plots`` adds PNG figures of the first episode and ``--video`` an MP4
of its onboard view with the true (solid) and estimated (thin) diver axes drawn on it.
``--fit-error-model PATH`` (with ``--perception synthetic``) fits the ``noise`` mode's
error model to the errors of this run and writes it to PATH.

This module holds the options, the CLI and the report; running and recording episodes is
:mod:`diverfollow.rollout`, their summary metrics :mod:`diverfollow.scoring`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
from tqdm import tqdm

from diverfollow import TASK_ENV_IDS, TASKS  # (importing diverfollow registers the environments)
from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import (
    PRESET_NAMES,
    describe_keys,
    make_scenario,
    parse_scenario_names,
    parse_set_args,
)
from diverfollow.envs.perception_modes import (
    PERCEPTION_MODES,
    FullPerception,
    NoisePerception,
    PerceptionMode,
    SyntheticPerception,
    make_perception,
)
from diverfollow.io import check_output_dir, check_output_file, write_atomic, write_json
from diverfollow.perception.error_model import fit_error_model
from diverfollow.perception.metrics import BANDS, format_table
from diverfollow.perception.pipeline import POINTS_2D, SHAPES_3D
from diverfollow.policies import scripted_policy
from diverfollow.policies.trained import SHIPPED_POLICIES
from diverfollow.rollout import Episode, run_episode
from diverfollow.scoring import PRIMARY_METRIC, episode_row, summarise

POLICIES = ("scripted",)


@dataclass
class EvalOptions:
    """Options of ``python -m diverfollow.eval``."""

    task: str = option("follow", "task to score", choices=TASKS)
    policy: str = option(
        "scripted",
        f"policy to score: {', '.join(POLICIES)}, a shipped trained policy ({', '.join(SHIPPED_POLICIES)}) or the "
        "path of a policy zip from python -m diverfollow.train",
    )
    perception: str = option(
        "oracle",
        f"perception mode in the loop ({', '.join(PERCEPTION_MODES)}); with --compare, several comma-separated",
    )
    compare: str = option(
        "",
        "compare these policies (comma-separated, as --policy takes them) under every --perception mode on the same "
        "seeds: a side-by-side table, OUT/report.json and OUT/compare.md (e.g. --compare scripted,rl-follow "
        "--perception noise,synthetic)",
    )
    scenario: str = option(
        "medium",
        f"scenario preset, or several comma-separated (e.g. close,medium,long); presets: {', '.join(PRESET_NAMES)}",
    )
    episodes: int = option(10, "number of episodes (per scenario)")
    seed: int = option(0, "seed of the first episode; episode i uses seed + i")
    out: str = option("runs/eval", "output folder for report.json, plots and video")
    set: list[str] = option(None, "scenario override key=value (repeatable)", repeat=True)
    video: str = option("", "write the first episode's onboard view to this MP4 path")
    plots: bool = option(False, "write PNG figures of the first episode beside the report")
    lifter_weights: str = option("", "synthetic, full: lifter weights file (default: the shipped one)")
    detector_weights: str = option("", "full: keypoint detector weights file (default: the shipped one)")
    localiser_weights: str = option("", "full: person localiser weights file (default: the shipped one)")
    detector_onnx: str = option("", "full: run this ONNX heatmap model (onnxruntime) as the keypoint detector")
    pnp_2d: str = option(
        "refined", "synthetic: the 2D joints PnP takes (the lifter's refined ones or the detector's)", choices=POINTS_2D
    )
    shape_3d: str = option(
        "lifter",
        "synthetic: the 3D joints the pose solver and the shape refinement take (the lifter's, or the true "
        "ones: the error floor of detector noise, the fit, PnP and filter, or the lifter's with the true bone "
        "lengths: a perfect scale correction)",
        choices=SHAPES_3D,
    )
    detector_noise: str = option(
        "",
        "synthetic: a fitted detector-noise model JSON (python -m diverfollow.calibrate_detector; "
        "default: the scenario's perception.detector_noise: the shipped detector's replayed errors, the model "
        "fitted to them or the keys)",
    )
    detector_bank: str = option(
        "",
        "synthetic: replay this detector error bank (.npz, python -m diverfollow.calibrate_detector --bank) over "
        "--detector-noise's model (default: the shipped fitted one) for the joints it did not record",
    )
    error_model: str = option("", "noise: error model JSON (default: the shipped one)")
    fit_error_model: str = option(
        "", "synthetic: fit the noise mode's error model to this run and write it here (.json)"
    )
    quiet: bool = option(False, "no progress bar")

    @property
    def scenarios(self) -> list[str]:
        return parse_scenario_names(self.scenario)


def _detector_noise(options: EvalOptions) -> Any:
    """``synthetic``'s detector noise of ``--detector-noise`` and ``--detector-bank`` (None: the scenario's)."""
    if not options.detector_bank:
        return options.detector_noise or None
    from diverfollow.perception.detector_error_bank import bank_replay
    from diverfollow.perception.detector_noise import DetectorNoiseModel

    return bank_replay(options.detector_bank,
                       DetectorNoiseModel.load(options.detector_noise) if options.detector_noise else None)


def make_perception_mode(options: EvalOptions) -> PerceptionMode:
    """The perception module of ``options`` (weights, PnP points and error model applied)."""
    if options.perception == "synthetic":
        return SyntheticPerception(
            weights=options.lifter_weights or None,
            points_2d=options.pnp_2d,
            shape_3d=options.shape_3d,
            detector_noise=_detector_noise(options),
        )
    if options.perception == "noise":
        return NoisePerception(options.error_model or None)
    if options.perception == "full":
        return FullPerception(
            detector_weights=options.detector_weights or None, localiser_weights=options.localiser_weights or None,
            detector_backend="onnx" if options.detector_onnx else "torch", detector_onnx=options.detector_onnx or None,
            lifter_weights=options.lifter_weights or None,
        )  # fmt: skip
    return make_perception(options.perception)


def make_policy(options: EvalOptions, scenario: Any) -> Any:
    if options.policy == "scripted":
        return scripted_policy(options.task, scenario)
    from diverfollow.policies.trained import load_policy

    return load_policy(options.policy, options.task, scenario)


def print_summary(summary: dict[str, Any], title: str) -> None:
    scalars = {k: v for k, v in summary.items() if not isinstance(v, dict)}
    width = max(len(k) for k in scalars)
    print(f"\n{title}")
    print("-" * (width + 16))
    for key, value in scalars.items():
        text = f"{value:.4f}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text:>12}")
    perception = summary["perception"]
    print(
        f"\nperception: {perception['measured_frames']} of {perception['frames']} in-view camera frames "
        f"with a fresh estimate (coverage {perception['coverage']:.3f})"
    )
    if perception["measured_frames"]:
        print(format_table({band: perception[band] for band in BANDS}))
        print("(in_bands: the frames of the three bands pooled; overall: every measured frame, those between and "
              "beyond the bands included)")  # fmt: skip


def _check_options(options: EvalOptions) -> tuple[list[str], dict[str, Any]]:
    """Validate what the dataclass cannot, output paths included, before any episode runs.

    Raises SystemExit with a one-line message for the first problem found.
    """
    if options.episodes < 1:
        raise SystemExit(f"error: --episodes must be at least 1, got {options.episodes}")
    if options.perception not in PERCEPTION_MODES:
        raise SystemExit(f"error: --perception must be one of {{{', '.join(PERCEPTION_MODES)}}}, got "
                         f"{options.perception!r} (several modes need --compare)")  # fmt: skip
    if options.video and not options.video.lower().endswith(".mp4"):
        raise SystemExit(f"error: --video must name an .mp4 file, got {options.video!r}")
    if options.fit_error_model and options.perception != "synthetic":
        raise SystemExit(f"error: --fit-error-model needs --perception synthetic, got {options.perception!r}")
    if options.fit_error_model and not options.fit_error_model.endswith(".json"):
        raise SystemExit(f"error: --fit-error-model must name a .json file, got {options.fit_error_model!r}")
    for name, modes in (("lifter_weights", ("synthetic", "full")), ("error_model", ("noise",)),
                        ("detector_noise", ("synthetic",)), ("detector_bank", ("synthetic",)),
                        ("detector_weights", ("full",)), ("localiser_weights", ("full",)),
                        ("detector_onnx", ("full",))):  # fmt: skip
        if getattr(options, name) and options.perception not in modes:
            raise SystemExit(f"error: --{name.replace('_', '-')} applies to --perception {' or '.join(modes)} only")
    if options.detector_weights and options.detector_onnx:
        raise SystemExit("error: --detector-weights and --detector-onnx exclude each other (the ONNX model is the "
                         "detector)")  # fmt: skip
    for name, default in (("pnp_2d", "refined"), ("shape_3d", "lifter")):
        if getattr(options, name) != default and options.perception != "synthetic":
            raise SystemExit(f"error: --{name.replace('_', '-')} applies to --perception synthetic only")
    try:
        names, overrides = options.scenarios, parse_set_args(options.set)
        check_output_dir(options.out, "--out")
        check_output_file(Path(options.out) / "report.json", "--out")
        if options.video:
            check_output_file(options.video, "--video")
        if options.fit_error_model:
            check_output_file(options.fit_error_model, "--fit-error-model")
    except (KeyError, ValueError) as error:
        raise error_exit(error) from None
    return names, overrides


def main(argv: list[str] | None = None) -> int:
    options = parse_options(
        EvalOptions, argv, __doc__.splitlines()[0], epilog="scenario keys for --set:\n" + describe_keys()
    )
    command = "python -m diverfollow.eval " + " ".join(sys.argv[1:] if argv is None else argv)
    if options.compare:
        from diverfollow.compare import compare

        comparison = compare(options, command)
        print(f"\n{options.task} · compare {options.compare} · perception {options.perception} · scenario "
              f"{options.scenario} · {options.episodes} episodes each from seed {options.seed}")  # fmt: skip
        print(comparison["table"])
        print(f"\nreport: {Path(options.out) / 'report.json'}")
        return 0
    report = evaluate(options, command)
    print_summary(
        report["summary"],
        f"{options.task} · policy {options.policy} · perception {options.perception} · "
        f"scenario {options.scenario} · {options.episodes} episodes each from seed {options.seed}",
    )
    print(f"\nreport: {Path(options.out) / 'report.json'}")
    if options.fit_error_model:
        print(f"error model: {options.fit_error_model}")
    return 0


def evaluate(options: EvalOptions, command: str) -> dict[str, Any]:
    """Run the episodes of ``options``, write ``report.json`` (and plots, video, error model); return the report.

    Raises SystemExit with a clear message for options that cannot run.
    """
    names, overrides = _check_options(options)
    try:
        scenarios = {name: make_scenario(name, overrides) for name in names}
        perception = make_perception_mode(options)
    except (KeyError, ValueError, OSError, ImportError) as error:
        raise error_exit(error) from None
    out = Path(options.out)
    video = None
    if options.video:
        from diverfollow.reporting import VideoRecorder

        video = VideoRecorder(Path(options.video), fps=scenarios[names[0]].camera.rate_hz)
    rows: list[dict[str, Any]] = []
    episodes: dict[str, list[Episode]] = {name: [] for name in names}
    started = time.perf_counter()
    try:
        for name, scenario in scenarios.items():
            env = gym.make(
                TASK_ENV_IDS[options.task],
                perception=perception,
                scenario=scenario,
                render_mode="rgb_array" if options.video else None,
                max_episode_steps=scenario.max_episode_steps,
            )
            try:
                try:
                    policy = make_policy(options, scenario)
                except ValueError as error:  # a trained policy's file that is missing, damaged or of another task
                    raise error_exit(error) from None
                progress = tqdm(
                    range(options.episodes), desc=f"{options.task}/{name}", disable=options.quiet, unit="ep"
                )
                for index in progress:
                    seed = options.seed + index
                    first = not rows
                    try:
                        episode = run_episode(env, policy, seed, video if first else None)
                    except (
                        ValueError,
                        OSError,
                    ) as error:  # e.g. lifter weights that are damaged or do not suit the camera
                        raise error_exit(error) from None
                    if first and video is not None:
                        video.close()
                    episodes[name].append(episode)
                    rows.append(episode_row(episode, scenario=name, episode=index, seed=seed))
                    progress.set_postfix(rms=f"{rows[-1][PRIMARY_METRIC[options.task]]:.3f}")
            finally:
                env.close()
    finally:
        if video is not None:
            video.discard()  # a run that failed leaves no partial video (no-op once closed)
    every_episode = [episode for name in names for episode in episodes[name]]
    summary = summarise(every_episode)
    summary["wall_time_s"] = time.perf_counter() - started
    if len(names) > 1:
        summary["by_scenario"] = {name: summarise(episodes[name]) for name in names}
    report: dict[str, Any] = {
        "command": command,
        "options": dataclasses.asdict(options),
        "scenarios": {name: scenario.to_dict() for name, scenario in scenarios.items()},
        "episodes": rows,
        "summary": summary,
    }
    if len(names) == 1:
        report["scenario"] = scenarios[names[0]].to_dict()
    if options.fit_error_model:
        assert isinstance(perception, SyntheticPerception)
        model = fit_error_model(
            [episode.log.errors() for episode in every_episode],
            scenarios[names[0]].camera.rate_hz,
            source={"command": report["command"], "lifter_weights": perception.weights.name,
                    "detector_noise": options.detector_noise or "the scenario's perception.detector_noise "
                                      f"({scenarios[names[0]].perception.detector_noise})",
                    **({"detector_bank": options.detector_bank} if options.detector_bank else {}),
                    "scenarios": names, "episodes_per_scenario": options.episodes, "seed": options.seed,
                    "wall_time_s": summary["wall_time_s"]},
        )  # fmt: skip
        path = Path(options.fit_error_model)
        model.save(path)
        table = format_table({band: summary["perception"][band] for band in BANDS if band in summary["perception"]})
        fitted_to = f"\nPose errors of the frames it was fitted to (Table-2 layout):\n\n```\n{table}\n```\n"
        write_atomic(path.with_suffix(".md"), model.card(fitted_to).encode())
        report["fitted_error_model"] = str(path)
    write_json(out / "report.json", report)
    if options.plots:
        from diverfollow.reporting import write_plots

        write_plots(out, every_episode[0].log, scenarios[names[0]])
    return report


if __name__ == "__main__":
    sys.exit(main())
