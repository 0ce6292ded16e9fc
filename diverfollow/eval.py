"""``python -m diverfollow.eval``: score a policy closed-loop on a scenario.

Runs ``--episodes`` seeded episodes of the task on each scenario of ``--scenario``
(one preset, or several comma-separated), prints a summary table and writes
``OUT/report.json`` (options, scenarios, one row per episode, summary; with several
scenarios also ``summary.by_scenario``). ``summary.perception`` scores the perception
in the loop as the paper's Table 2 does, per range band and overall, on the camera
frames with a fresh estimate while the diver was in view (``coverage`` is their share of
those frames). ``--plots`` adds PNG figures of the first episode and ``--video`` an MP4
of its onboard view with the true (solid) and estimated (thin) diver axes drawn on it.
``--fit-error-model PATH`` (with ``--perception synthetic``) fits the ``noise`` mode's
error model to the errors of this run and writes it to PATH.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.cli import option, parse_options
from diverfollow.io import write_atomic, write_json
from diverfollow.config import (
    PRESET_NAMES,
    describe_keys,
    make_scenario,
    parse_set_args,
)
from diverfollow.envs.perception_modes import (
    PERCEPTION_MODES,
    NoisePerception,
    PerceptionMode,
    SyntheticPerception,
    make_perception,
)
from diverfollow.geometry import FloatArray, euler_from_mat
from diverfollow.perception.error_model import EpisodeErrors, fit_error_model
from diverfollow.perception.metrics import BANDS, format_table, pose_error_table
from diverfollow.perception.pipeline import POINTS_2D, SHAPES_3D
from diverfollow.skeleton import SPINE

TASKS = ("follow",)
POLICIES = ("scripted",)


@dataclass
class EvalOptions:
    """Options of ``python -m diverfollow.eval``."""

    task: str = option("follow", "task to score", choices=TASKS)
    policy: str = option("scripted", "policy to score", choices=POLICIES)
    perception: str = option("oracle", "perception mode in the loop", choices=PERCEPTION_MODES)
    scenario: str = option("medium", "scenario preset, or several comma-separated (e.g. close,medium,long)")
    episodes: int = option(10, "number of episodes (per scenario)")
    seed: int = option(0, "seed of the first episode; episode i uses seed + i")
    out: str = option("runs/eval", "output folder for report.json, plots and video")
    set: list[str] = option(None, "scenario override key=value (repeatable)", repeat=True)
    video: str = option("", "write the first episode's onboard view to this MP4 path")
    plots: bool = option(False, "write PNG figures of the first episode beside the report")
    lifter_weights: str = option("", "synthetic: lifter weights file (default: the shipped one)")
    pnp_2d: str = option("refined", "synthetic: the 2D joints PnP takes (the lifter's refined ones or the detector's)",
                         choices=POINTS_2D)
    shape_3d: str = option("lifter", "synthetic: the 3D joints the pose solver takes (the lifter's, or the true "
                           "ones: the error floor of detector noise, PnP and filter)", choices=SHAPES_3D)
    error_model: str = option("", "noise: error model JSON (default: the shipped one)")
    fit_error_model: str = option("", "synthetic: fit the noise mode's error model to this run and write it here (.json)")
    quiet: bool = option(False, "no progress bar")

    @property
    def scenarios(self) -> list[str]:
        names = [name.strip() for name in self.scenario.split(",")]
        for name in names:
            if name not in PRESET_NAMES:
                raise ValueError(f"--scenario must be presets from {{{', '.join(PRESET_NAMES)}}}, got {name!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"--scenario names a preset twice: {self.scenario!r}")
        return names


@dataclass
class EpisodeLog:
    """Per-step records of one episode (arrays, one row per step)."""

    time_s: list[float] = dataclasses.field(default_factory=list)
    range_error_m: list[float] = dataclasses.field(default_factory=list)
    bearing_rad: list[float] = dataclasses.field(default_factory=list)
    vertical_error_m: list[float] = dataclasses.field(default_factory=list)
    in_view: list[bool] = dataclasses.field(default_factory=list)
    valid: list[bool] = dataclasses.field(default_factory=list)
    tracking: list[bool] = dataclasses.field(default_factory=list)
    effort: list[float] = dataclasses.field(default_factory=list)
    auv_position: list[FloatArray] = dataclasses.field(default_factory=list)
    diver_position: list[FloatArray] = dataclasses.field(default_factory=list)
    true_pose: list[FloatArray] = dataclasses.field(default_factory=list)
    estimated_pose: list[FloatArray] = dataclasses.field(default_factory=list)
    # Camera frames with the diver in view (perception scoring and error-model fitting):
    frame_measured: list[bool] = dataclasses.field(default_factory=list)
    frame_true_rotation: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_true_position: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_true_velocity: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_est_rotation: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_est_position: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_est_velocity: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_joints_body: list[FloatArray] = dataclasses.field(default_factory=list)
    frame_body_height: list[float] = dataclasses.field(default_factory=list)

    def add_camera_frame(self, info: dict[str, Any], world: Any) -> None:
        R, t = info["true_diver_rotation_camera"], info["true_diver_position_camera"]
        self.frame_measured.append(bool(info["estimate_valid"]))
        self.frame_true_rotation.append(R)
        self.frame_true_position.append(t)
        self.frame_true_velocity.append(info["true_diver_velocity_camera"])
        self.frame_est_rotation.append(info["estimate_rotation_camera"])
        self.frame_est_position.append(info["estimate_position_camera"])
        self.frame_est_velocity.append(info["estimate_velocity_camera"])
        self.frame_joints_body.append((world.diver_joints_camera() - t) @ R)  # Rᵀ(p − t) per joint
        self.frame_body_height.append(world.diver_height_m)

    def errors(self) -> EpisodeErrors:
        """The camera-frame records as arrays, for :func:`~diverfollow.perception.error_model.fit_error_model`."""
        n = len(self.frame_measured)
        return EpisodeErrors(
            np.asarray(self.frame_true_position).reshape(n, 3), np.asarray(self.frame_true_rotation).reshape(n, 3, 3),
            np.asarray(self.frame_true_velocity).reshape(n, 3), np.asarray(self.frame_est_position).reshape(n, 3),
            np.asarray(self.frame_est_rotation).reshape(n, 3, 3), np.asarray(self.frame_est_velocity).reshape(n, 3),
            np.asarray(self.frame_measured, dtype=bool),
        )  # fmt: skip


def make_perception_mode(options: EvalOptions) -> PerceptionMode:
    """The perception module of ``options`` (weights, PnP points and error model applied)."""
    if options.perception == "synthetic":
        return SyntheticPerception(
            weights=options.lifter_weights or None, points_2d=options.pnp_2d, shape_3d=options.shape_3d
        )
    if options.perception == "noise":
        return NoisePerception(options.error_model or None)
    return make_perception(options.perception)


def make_policy(options: EvalOptions, scenario: Any) -> Any:
    if options.policy == "scripted":
        from diverfollow.policies.scripted import ScriptedFollower

        return ScriptedFollower.from_scenario(scenario)
    raise ValueError(f"policy must be one of {POLICIES}, got {options.policy!r}")


def _pose_vector(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    return np.concatenate([translation, euler_from_mat(rotation)])


def run_episode(env: gym.Env, policy: Any, seed: int, video: Any = None) -> tuple[EpisodeLog, str, int]:
    """Roll out one episode; returns its log, how it ended and its number of steps."""
    log = EpisodeLog()
    world = env.unwrapped.world  # type: ignore[attr-defined]
    # The track holds while the newest measurement is at most one camera frame old (steps
    # between frames carry the last estimate and are not losses).
    track_age_limit = 1.5 / world.scenario.camera.rate_hz
    observation, info = env.reset(seed=seed)
    policy.reset()
    if video is not None:
        video.add(env, info)
    ending = "time_limit"
    steps = 0
    while True:
        action = policy(observation)
        observation, _, terminated, truncated, info = env.step(action)
        steps += 1
        log.time_s.append(info["time_s"])
        log.range_error_m.append(info["range_error_m"])
        log.bearing_rad.append(info["bearing_rad"])
        log.vertical_error_m.append(info["vertical_error_m"])
        log.in_view.append(info["in_view"])
        log.valid.append(info["estimate_valid"])
        log.tracking.append(info["estimate_age_s"] <= track_age_limit)
        log.effort.append(float(np.mean(np.square(action))))
        log.auv_position.append(world.auv_pose_world().translation)
        log.diver_position.append(world.diver_joints_world()[SPINE].copy())
        log.true_pose.append(_pose_vector(info["true_diver_rotation_camera"], info["true_diver_position_camera"]))
        log.estimated_pose.append(_pose_vector(info["estimate_rotation_camera"], info["estimate_position_camera"]))
        if info["camera_frame"] and info["in_view"]:
            log.add_camera_frame(info, world)
        if video is not None:
            video.add(env, info)
        if terminated:
            ending = f"collision:{info['collision']}" if info["collision"] else "lost"
            break
        if truncated:
            break
    return log, ending, steps


#: A held track counts as lost once no fresh estimate has come for longer than this (s):
#: a single gated or missed camera frame, which the filter bridges, is not a loss.
LOST_TRACK_AFTER_S = 0.5


def lost_track_events(tracking: np.ndarray, time_s: np.ndarray) -> int:
    """Times a held track was lost for longer than :data:`LOST_TRACK_AFTER_S`.

    ``tracking`` flags the steps whose estimate is fresh, ``time_s`` their times. The
    steps before the first fix do not count; a loss counts once however long it lasts.
    """
    if tracking.shape != time_s.shape:
        raise ValueError(f"tracking and time_s must have one shape, got {tracking.shape} and {time_s.shape}")
    events, last_fix, counted = 0, None, False
    for fresh, t in zip(tracking, time_s):
        if fresh:
            last_fix, counted = t, False
        elif last_fix is not None and not counted and t - last_fix > LOST_TRACK_AFTER_S:
            events, counted = events + 1, True
    return events


def perception_metrics(log: EpisodeLog) -> dict[str, Any]:
    """Table-2 pose errors of the camera frames with a fresh estimate, per band and overall."""
    measured = np.asarray(log.frame_measured, dtype=bool)
    result: dict[str, Any] = {
        "frames": int(measured.size),
        "measured_frames": int(measured.sum()),
        "coverage": float(measured.mean()) if measured.size else 0.0,
    }
    if measured.any():
        pick = np.flatnonzero(measured)
        table = pose_error_table(
            np.asarray(log.frame_true_rotation)[pick], np.asarray(log.frame_true_position)[pick],
            np.asarray(log.frame_est_rotation)[pick], np.asarray(log.frame_est_position)[pick],
            np.asarray(log.frame_joints_body)[pick], np.asarray(log.frame_body_height)[pick],
        )  # fmt: skip
        # A band without frames has NaN figures: null in the JSON report.
        result.update({band: {k: (v if np.isfinite(v) else None) for k, v in row.items()} for band, row in table.items()})
    return result


def episode_metrics(log: EpisodeLog) -> dict[str, float]:
    r = np.abs(np.asarray(log.range_error_m))
    return {
        "range_error_mean_m": float(np.mean(r)),
        "range_error_rms_m": float(np.sqrt(np.mean(r**2))),
        "range_error_p95_m": float(np.percentile(r, 95)),
        "bearing_error_mean_deg": float(np.degrees(np.mean(np.abs(log.bearing_rad)))),
        "vertical_error_rms_m": float(np.sqrt(np.mean(np.square(log.vertical_error_m)))),
        "in_view_fraction": float(np.mean(log.in_view)),
        "lost_track_events": lost_track_events(np.asarray(log.tracking, dtype=bool), np.asarray(log.time_s)),
        "control_effort": float(np.mean(log.effort)),
    }


def summarise(logs: list[EpisodeLog], endings: list[str]) -> dict[str, Any]:
    """Summary over every step of every episode (so long episodes weigh more)."""
    merged = EpisodeLog()
    for log in logs:
        for f in dataclasses.fields(EpisodeLog):
            getattr(merged, f.name).extend(getattr(log, f.name))
    summary: dict[str, Any] = episode_metrics(merged)
    summary["lost_track_events"] = int(
        sum(lost_track_events(np.asarray(l.tracking, dtype=bool), np.asarray(l.time_s)) for l in logs)
    )
    summary["collisions"] = sum(e.startswith("collision") for e in endings)
    summary["lost_episodes"] = sum(e == "lost" for e in endings)
    summary["episodes"] = len(logs)
    summary["steps"] = len(merged.time_s)
    summary["perception"] = perception_metrics(merged)
    return summary


def print_summary(summary: dict[str, Any], title: str) -> None:
    scalars = {k: v for k, v in summary.items() if not isinstance(v, dict)}
    width = max(len(k) for k in scalars)
    print(f"\n{title}")
    print("-" * (width + 16))
    for key, value in scalars.items():
        text = f"{value:.4f}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text:>12}")
    perception = summary["perception"]
    print(f"\nperception: {perception['measured_frames']} of {perception['frames']} in-view camera frames "
          f"with a fresh estimate (coverage {perception['coverage']:.3f})")
    if perception["measured_frames"]:
        print(format_table({band: perception[band] for band in BANDS}))


def _check_options(options: EvalOptions) -> tuple[list[str], dict[str, Any]]:
    """Validate what the dataclass cannot; SystemExit with a clear message otherwise."""
    if options.episodes < 1:
        raise SystemExit(f"error: --episodes must be at least 1, got {options.episodes}")
    if options.video and not options.video.lower().endswith(".mp4"):
        raise SystemExit(f"error: --video must name an .mp4 file, got {options.video!r}")
    if options.fit_error_model and options.perception != "synthetic":
        raise SystemExit(f"error: --fit-error-model needs --perception synthetic, got {options.perception!r}")
    if options.fit_error_model and not options.fit_error_model.endswith(".json"):
        raise SystemExit(f"error: --fit-error-model must name a .json file, got {options.fit_error_model!r}")
    for name, mode in (("lifter_weights", "synthetic"), ("error_model", "noise")):
        if getattr(options, name) and options.perception != mode:
            raise SystemExit(f"error: --{name.replace('_', '-')} applies to --perception {mode} only")
    for name, default in (("pnp_2d", "refined"), ("shape_3d", "lifter")):
        if getattr(options, name) != default and options.perception != "synthetic":
            raise SystemExit(f"error: --{name.replace('_', '-')} applies to --perception synthetic only")
    try:
        return options.scenarios, parse_set_args(options.set)
    except (KeyError, ValueError) as error:
        raise SystemExit(f"error: {error.args[0]}") from None


def main(argv: list[str] | None = None) -> int:
    options = parse_options(
        EvalOptions, argv, __doc__.splitlines()[0], epilog="scenario keys for --set:\n" + describe_keys()
    )
    report = evaluate(options, "python -m diverfollow.eval " + " ".join(sys.argv[1:] if argv is None else argv))
    print_summary(report["summary"], f"{options.task} · policy {options.policy} · perception {options.perception} · "
                  f"scenario {options.scenario} · {options.episodes} episodes each from seed {options.seed}")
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
    except (KeyError, ValueError, NotImplementedError) as error:
        raise SystemExit(f"error: {error.args[0]}") from None
    out = Path(options.out)
    video = None
    if options.video:
        from diverfollow.reporting import VideoRecorder

        video = VideoRecorder(Path(options.video), fps=scenarios[names[0]].camera.rate_hz)
    rows: list[dict[str, Any]] = []
    logs: dict[str, list[EpisodeLog]] = {name: [] for name in names}
    endings: dict[str, list[str]] = {name: [] for name in names}
    started = time.perf_counter()
    for name, scenario in scenarios.items():
        env = gym.make(
            "diverfollow/Follow-v0",
            perception=perception,
            scenario=scenario,
            render_mode="rgb_array" if options.video else None,
            max_episode_steps=scenario.max_episode_steps,
        )
        try:
            policy = make_policy(options, scenario)
            progress = tqdm(range(options.episodes), desc=f"{options.task}/{name}", disable=options.quiet, unit="ep")
            for episode in progress:
                seed = options.seed + episode
                first = not rows
                try:
                    log, ending, steps = run_episode(env, policy, seed, video if first else None)
                except ValueError as error:  # e.g. lifter weights that do not suit the camera
                    raise SystemExit(f"error: {error.args[0]}") from None
                if first and video is not None:
                    video.close()
                logs[name].append(log)
                endings[name].append(ending)
                perception_row = perception_metrics(log)
                rows.append({
                    "scenario": name, "episode": episode, "seed": seed, "steps": steps, "ending": ending,
                    **episode_metrics(log),
                    "perception_coverage": perception_row["coverage"],
                    "perception_trans_err_cm": perception_row.get("overall", {}).get("trans_err_cm"),
                    "perception_orient_err_deg": perception_row.get("overall", {}).get("orient_err_deg"),
                })  # fmt: skip
                progress.set_postfix(rms=f"{rows[-1]['range_error_rms_m']:.3f}")
        finally:
            env.close()
    every_log = [log for name in names for log in logs[name]]
    summary = summarise(every_log, [e for name in names for e in endings[name]])
    summary["wall_time_s"] = time.perf_counter() - started
    if len(names) > 1:
        summary["by_scenario"] = {name: summarise(logs[name], endings[name]) for name in names}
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
            [log.errors() for log in every_log],
            scenarios[names[0]].camera.rate_hz,
            source={"command": report["command"], "lifter_weights": perception.weights.name,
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

        write_plots(out, every_log[0], scenarios[names[0]])
    return report


if __name__ == "__main__":
    sys.exit(main())
