"""``python -m diverfollow.bench``: speed figures of the environment and the onboard camera.

Prints a table and writes ``--out FILE`` (JSON): ``env_steps_per_s`` maps each available
perception mode (oracle, synthetic, noise) to env steps per second without rendering,
and ``oracle_render`` to the same with the onboard camera rendered every step (no mode
uses the frame yet, so rendering costs the same in each); ``render_fps`` is the onboard frame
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

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.cli import error_exit, option, parse_options
from diverfollow.config import PRESET_NAMES
from diverfollow.envs.perception_modes import AVAILABLE_MODES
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


def _timed_rollout(env: gym.Env, steps: int, seed: int, render: bool) -> float:
    """Env steps per second of a rollout under the scripted follower.

    The follower keeps the diver in view, so the perception modes do their whole work
    every camera frame. Only ``step`` (and ``render``) calls are timed: the policy and
    the resets of episodes that end are outside the clock.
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
        observation, _, terminated, truncated, _ = env.step(action)
        if render:
            env.render()
        elapsed += time.perf_counter() - started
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


def run(options: BenchOptions) -> dict[str, Any]:
    if options.cores > 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(sorted(os.sched_getaffinity(0))[: options.cores]))
    figures: dict[str, Any] = {"env_steps_per_s": {}}
    for mode in AVAILABLE_MODES:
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
    for key, value in figures["lifter_ms_per_frame"].items():
        print(f"{'lifter_ms_per_frame.' + key:<28}{value:>12.2f}  (243 frames, 1024 channels, 1 thread)")
    if options.out:
        write_json(Path(options.out), figures)
        print(f"\nwritten: {options.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
