"""``python -m diverfollow.bench``: speed figures of the environment and the onboard camera.

Prints a table and writes ``--out FILE`` (JSON): ``env_steps_per_s`` maps each perception
mode (oracle, synthetic, noise) to env steps per second without rendering, ``oracle_render``
to the same with the onboard camera rendered every step, and ``full`` to the ``full`` mode's
(which renders the onboard frame itself, once per camera frame); ``stage_ms`` gives the
``full`` mode's time per stage of a camera frame (``{stage: {"p50", "p95"}}`` in ms for
render, tracker, localiser, detector, lifter, pnp, kalman; the localiser runs only when the
crop tracker has no track) and ``perception_fps`` its frames per second with rendering
excluded (1000 / the mean of the other stages' sum). The ``full`` figures need the shipped
detector and localiser weights; without them ``full_unavailable`` says why and the rest is
still measured. ``render_fps`` is the onboard frame
rate (MuJoCo render + water model) at the scenario's resolution; ``reset_ms`` the time of
one reset (a new diver model is compiled); ``lifter_ms_per_frame`` the VideoPose5CH
lifter at the paper's size on one thread, streaming vs recomputing the window. Step
figures time ``step`` alone, resets are outside the clock. Every figure is the median of
``--repeats`` runs. By default the process is pinned to one CPU core.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import PRESET_NAMES
from diverfollow.envs.perception_modes import FullPerception
from diverfollow.io import check_output_file, write_json
from diverfollow.policies.scripted import ScriptedFollower


@dataclass
class BenchOptions:
    """Options of ``python -m diverfollow.bench``."""

    scenario: str = option("medium", "scenario preset", choices=PRESET_NAMES)
    steps: int = option(2000, "env steps per timed run without rendering")
    render_steps: int = option(150, "env steps (frames) per timed run with rendering")
    repeats: int = option(5, "timed runs per figure; the median is reported")
    cores: int = option(1, "CPU cores to pin the process to (0: leave as is)")
    out: str = option("", "write the figures to this JSON file")
    seed: int = option(0, "seed of the rollouts")
    lifter_frames: int = option(50, "frames per timing of the streaming lifter at the paper's size (243, 1024)")


#: The modes timed without rendering; ``full`` (which renders for itself) is timed apart.
FRAME_FREE_MODES = ("oracle", "synthetic", "noise")


def _timed_rollout(
    env: gym.Env, steps: int, seed: int, render: bool, stage_ms: list[dict[str, float]] | None = None
) -> float:
    """Env steps per second of a rollout under the scripted follower.

    The follower keeps the diver in view, so the perception modes do their whole work
    every camera frame. Only ``step`` (and ``render``) calls are timed: the policy and
    the resets of episodes that end are outside the clock. ``stage_ms``, if given,
    receives ``info["perception"]["stage_ms"]`` of every camera frame (the ``full`` mode's).
    """
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)  # type: ignore[attr-defined]
    observation, _ = env.reset(seed=seed)
    policy.reset()
    if render:
        env.render()  # builds the GL context outside the timed part
    elapsed = 0.0
    for i in range(steps):
        action = policy(observation)
        started = time.perf_counter()
        observation, _, terminated, truncated, info = env.step(action)
        if render:
            env.render()
        elapsed += time.perf_counter() - started
        if stage_ms is not None and info["camera_frame"] and "perception" in info:
            stage_ms.append(info["perception"]["stage_ms"])
        if terminated or truncated:
            observation, _ = env.reset(seed=seed + i + 1)
            policy.reset()
    return steps / elapsed


def _reset_ms(env: gym.Env, seed: int, repeats: int) -> float:
    times = []
    for r in range(repeats):
        started = time.perf_counter()
        env.reset(seed=seed + r)
        times.append(1e3 * (time.perf_counter() - started))
    return statistics.median(times)


def _render_fps(env: gym.Env, frames: int, seed: int) -> float:
    env.reset(seed=seed)
    env.render()
    started = time.perf_counter()
    for _ in range(frames):
        env.render()
    return frames / (time.perf_counter() - started)


def _full_figures(options: BenchOptions) -> dict[str, Any]:
    """``env_steps_per_s.full``, ``stage_ms`` and ``perception_fps``, or ``full_unavailable`` with the reason.

    Timed over ``render_steps`` steps per repeat (each step renders a frame at the default
    rates); the stage times pool every camera frame of the timed runs.
    """
    try:
        perception = FullPerception(stage_timings=True)
    except (OSError, ValueError, ImportError) as error:  # no shipped weights, damaged ones, no onnxruntime
        return {"full_unavailable": str(error.args[0]) if error.args else type(error).__name__}
    env = gym.make("diverfollow/Follow-v0", perception=perception, scenario=options.scenario)
    try:
        env.unwrapped.reset(seed=options.seed)
        _timed_rollout(env, min(20, options.render_steps), options.seed, render=False)  # GL context, caches
        samples: list[dict[str, float]] = []
        runs = [
            _timed_rollout(env, options.render_steps, options.seed + r, render=False, stage_ms=samples)
            for r in range(options.repeats)
        ]
    finally:
        env.close()
    stages = list(samples[0])
    table = np.array([[sample[stage] for stage in stages] for sample in samples])
    perception_ms = table[:, [i for i, stage in enumerate(stages) if stage != "render"]].sum(axis=1)
    return {
        "env_steps_per_s_full": statistics.median(runs),
        "stage_ms": {
            stage: {"p50": float(np.percentile(table[:, i], 50)), "p95": float(np.percentile(table[:, i], 95))}
            for i, stage in enumerate(stages)
        },
        "perception_fps": float(1e3 / perception_ms.mean()),
        "stage_frames": len(samples),
    }


def run(options: BenchOptions) -> dict[str, Any]:
    if options.cores > 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: options.cores]))
    figures: dict[str, Any] = {"env_steps_per_s": {}}
    for mode in FRAME_FREE_MODES:
        env = gym.make("diverfollow/Follow-v0", perception=mode, scenario=options.scenario, render_mode="rgb_array")
        env.unwrapped.reset(seed=options.seed)
        _timed_rollout(env, min(200, options.steps), options.seed, render=False)  # warm-up (JIT, caches)
        runs = [_timed_rollout(env, options.steps, options.seed + r, render=False) for r in range(options.repeats)]
        figures["env_steps_per_s"][mode] = statistics.median(runs)
        if mode == "oracle":
            runs = [
                _timed_rollout(env, options.render_steps, options.seed + r, render=True) for r in range(options.repeats)
            ]
            figures["env_steps_per_s"]["oracle_render"] = statistics.median(runs)
            figures["reset_ms"] = _reset_ms(env, options.seed, 5 * options.repeats)
            scenario = env.unwrapped.scenario  # type: ignore[attr-defined]
            fps = [_render_fps(env, options.render_steps, options.seed) for _ in range(options.repeats)]
            figures["render_fps"] = statistics.median(fps)
            figures["render_size"] = [scenario.camera.width, scenario.camera.height]
        env.close()
    full = _full_figures(options)
    if "env_steps_per_s_full" in full:
        figures["env_steps_per_s"]["full"] = full.pop("env_steps_per_s_full")
    figures.update(full)
    from diverfollow.perception.streaming import time_streaming_step

    timing = time_streaming_step(repeats=options.lifter_frames, threads=1, seed=options.seed)
    figures["lifter_ms_per_frame"] = {"stream": timing.streaming_ms, "window": timing.window_ms}
    figures["machine"] = {
        "cpu_cores_used": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
    }
    figures["options"] = asdict(options)
    return figures


def main(argv: list[str] | None = None) -> int:
    options = parse_options(BenchOptions, argv, __doc__.splitlines()[0])
    for name in ("steps", "render_steps", "repeats", "lifter_frames"):
        if getattr(options, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be at least 1, got {getattr(options, name)}")
    try:
        if options.out:
            check_output_file(options.out, "--out")
        figures = run(options)
    except (ValueError, OSError) as error:  # an unwritable --out, damaged shipped weights or error model
        raise error_exit(error) from None
    print(f"\n{'figure':<28}{'median':>12}")
    for key, value in figures["env_steps_per_s"].items():
        print(f"{'env_steps_per_s.' + key:<28}{value:>12.1f}")
    print(
        f"{'render_fps':<28}{figures['render_fps']:>12.1f}  ({figures['render_size'][0]}x{figures['render_size'][1]})"
    )
    print(f"{'reset_ms':<28}{figures['reset_ms']:>12.2f}")
    if "full_unavailable" in figures:
        print(f"{'full':<28}{'unavailable':>12}  ({figures['full_unavailable']})")
    else:
        print(f"{'perception_fps':<28}{figures['perception_fps']:>12.1f}  (full, rendering excluded)")
        for stage, quantiles in figures["stage_ms"].items():
            print(f"{'stage_ms.' + stage:<28}{quantiles['p50']:>12.2f}  (p95 {quantiles['p95']:.2f})")
    for key, value in figures["lifter_ms_per_frame"].items():
        print(f"{'lifter_ms_per_frame.' + key:<28}{value:>12.2f}  (243 frames, 1024 channels, 1 thread)")
    if options.out:
        write_json(Path(options.out), figures)
        print(f"\nwritten: {options.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
