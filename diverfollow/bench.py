"""``python -m diverfollow.bench``: speed figures of the environment and the onboard camera.

Prints a table and writes ``--out FILE`` (JSON): ``env_steps_per_s`` maps each perception
mode (oracle, noise, synthetic) to env steps per second without rendering, ``oracle_render``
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
lifter at the paper's size on one thread, streaming vs recomputing the window;
``detector_ms_by_engine`` the shipped keypoint detector's ``detect`` (one box, the flip test
as the scenario's ``perception.detector_flip_test`` says, as in the ``full`` mode) on one thread per
engine (onnxruntime, the default, and PyTorch),
the median of ``--lifter-frames`` calls each, the engines alternated call by call. Step
figures time ``step`` alone, resets are outside the clock. By default the process is pinned
to one CPU core (steadier ratios); ``--cores 2`` gives the ``full`` figures on both of the reference
machine's cores, where the detector's onnxruntime session runs two threads (``available_cores``).

How the modes without rendering are compared. On a shared machine the load swings two- to
threefold from one minute to the next, so modes timed one after another in long blocks give
ratios that scatter as widely (noise / oracle measured from 0.45 to 1.3 that way). The bench
therefore keeps one rollout per mode open and times them in ``--rounds`` interleaved rounds:
each round advances every mode's rollout by ``--steps`` steps, in the order oracle, noise,
synthetic on even rounds and the reverse on odd ones (oracle and noise, the pair the
throughput target compares, always run back to back). Each round's time is read on two
clocks around every ``step``: the wall clock (``time.perf_counter``) and the process's CPU
time (``time.process_time``: every thread's, so work a library hands to its own threads is
counted; the time the process waits for the core while other processes run is not).
``env_steps_per_s`` holds the median over rounds of the wall-clock steps/s and
``env_steps_per_s_cpu`` that of the CPU-time steps/s; ``ratio_to_oracle`` gives, for each
other mode, ``{"wall": ..., "cpu": ...}``: its steps/s divided by the oracle's *in the same
round*, then the median over rounds, so that a load swing, which slows both modes of a round
alike, cancels before the median. ``round_steps_per_s`` keeps every round's figures
(``{mode: {"wall": [...], "cpu": [...]}}``). CPU time is the steadier figure on a loaded
machine; the wall clock is what a training run sees. The oracle with rendering, the ``full``
mode, ``render_fps`` and ``reset_ms`` are timed apart, each the median of ``--repeats`` runs.
``machine.load_average`` is the 1/5/15-minute load at the start and the end of the run.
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
from diverfollow.config import PRESET_NAMES, make_scenario
from diverfollow.envs.perception_modes import FullPerception
from diverfollow.io import check_output_file, write_json
from diverfollow.machine import available_cores
from diverfollow.policies.scripted import ScriptedFollower


@dataclass
class BenchOptions:
    """Options of ``python -m diverfollow.bench``."""

    scenario: str = option("medium", "scenario preset", choices=PRESET_NAMES)
    steps: int = option(250, "env steps per mode and round, modes without rendering (oracle, noise, synthetic)")
    rounds: int = option(40, "interleaved rounds of the modes without rendering; medians over rounds are reported")
    render_steps: int = option(150, "env steps (frames) per timed run with rendering")
    repeats: int = option(5, "timed runs of the rendered, full-mode and reset figures; the median is reported")
    cores: int = option(1, "CPU cores to pin the process to (0: leave as is)")
    out: str = option("", "write the figures to this JSON file")
    seed: int = option(0, "seed of the rollouts")
    lifter_frames: int = option(50, "frames per timing of the streaming lifter at the paper's size (243, 1024)")


#: The modes timed without rendering, in interleaved rounds (reversed on odd rounds): the oracle
#: first and noise beside it, so the pair compared by the throughput target runs back to back.
#: ``full`` (which renders for itself) is timed apart.
FRAME_FREE_MODES = ("oracle", "noise", "synthetic")

#: Untimed steps each rollout takes before its first timed round (JIT, caches).
WARMUP_STEPS = 200

#: The clocks of the interleaved rounds: wall clock and the process's CPU time.
CLOCKS = ("wall", "cpu")


class _Rollout:
    """One env driven by the scripted follower, advanced in timed stretches of steps.

    The follower keeps the diver in view, so the perception modes do their whole work
    every camera frame. Only ``step`` (and ``render``) calls are timed: the policy and
    the resets of episodes that end (seeded ``seed`` + steps so far) are outside the clock.
    """

    def __init__(self, env: gym.Env, seed: int, render: bool) -> None:
        self.env = env
        self.seed = seed
        self.render = render
        self.policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)  # type: ignore[attr-defined]
        self.steps_done = 0
        self.observation, _ = env.reset(seed=seed)
        self.policy.reset()
        if render:
            env.render()  # builds the GL context outside the timed part

    def advance(self, steps: int, stage_ms: list[dict[str, float]] | None = None) -> tuple[float, float]:
        """Wall-clock and CPU seconds that ``steps`` more steps took.

        ``stage_ms``, if given, receives ``info["perception"]["stage_ms"]`` of every camera
        frame (the ``full`` mode's).
        """
        wall = cpu = 0.0
        for _ in range(steps):
            action = self.policy(self.observation)
            wall_started = time.perf_counter()
            cpu_started = time.process_time()
            self.observation, _, terminated, truncated, info = self.env.step(action)
            if self.render:
                self.env.render()
            cpu += time.process_time() - cpu_started
            wall += time.perf_counter() - wall_started
            if stage_ms is not None and info["camera_frame"] and "perception" in info:
                stage_ms.append(info["perception"]["stage_ms"])
            self.steps_done += 1
            if terminated or truncated:
                self.observation, _ = self.env.reset(seed=self.seed + self.steps_done)
                self.policy.reset()
        return wall, cpu


def _timed_rollout(
    env: gym.Env, steps: int, seed: int, render: bool, stage_ms: list[dict[str, float]] | None = None
) -> float:
    """Wall-clock env steps per second of a new rollout of ``steps`` steps (see :class:`_Rollout`)."""
    wall, _ = _Rollout(env, seed, render).advance(steps, stage_ms)
    return steps / wall


def interleaved_steps_per_s(
    scenario: str, modes: tuple[str, ...] = FRAME_FREE_MODES, rounds: int = 40, steps: int = 250, seed: int = 0
) -> dict[str, Any]:
    """Env steps/s of perception ``modes`` (without rendering) timed in interleaved rounds.

    Every mode gets a ``Follow-v0`` env on ``scenario`` and one rollout under the scripted
    follower (seeded ``seed``), warmed up by ``min(WARMUP_STEPS, steps)`` untimed steps;
    then each of ``rounds`` rounds advances every rollout by ``steps`` steps, in the order of
    ``modes`` on even rounds and the reverse on odd ones. Returns ``env_steps_per_s`` and
    ``env_steps_per_s_cpu`` (``{mode: median over rounds}`` on the wall clock and in the
    process's CPU time), ``ratio_to_oracle`` (``{mode: {"wall", "cpu"}}`` for every mode but
    the oracle: the median over rounds of the round's ratio of steps/s) and
    ``round_steps_per_s`` (``{mode: {"wall": [...], "cpu": [...]}}``, one figure per round).
    """
    if "oracle" not in modes or len(set(modes)) != len(modes):
        raise ValueError(f"modes must be distinct perception modes including 'oracle', got {modes!r}")
    for name, value in (("rounds", rounds), ("steps", steps)):
        if value < 1:
            raise ValueError(f"{name} must be at least 1, got {value}")
    envs = {mode: gym.make("diverfollow/Follow-v0", perception=mode, scenario=scenario) for mode in modes}
    per_round: dict[str, dict[str, list[float]]] = {mode: {clock: [] for clock in CLOCKS} for mode in modes}
    try:
        rollouts = {mode: _Rollout(env, seed, render=False) for mode, env in envs.items()}
        for rollout in rollouts.values():
            rollout.advance(min(WARMUP_STEPS, steps))
        for r in range(rounds):
            for mode in modes if r % 2 == 0 else modes[::-1]:
                wall, cpu = rollouts[mode].advance(steps)
                per_round[mode]["wall"].append(steps / wall)
                per_round[mode]["cpu"].append(steps / cpu)
    finally:
        for env in envs.values():
            env.close()
    oracle = per_round["oracle"]
    return {
        "env_steps_per_s": {mode: statistics.median(per_round[mode]["wall"]) for mode in modes},
        "env_steps_per_s_cpu": {mode: statistics.median(per_round[mode]["cpu"]) for mode in modes},
        "ratio_to_oracle": {
            mode: {
                clock: statistics.median(m / o for m, o in zip(per_round[mode][clock], oracle[clock], strict=True))
                for clock in CLOCKS
            }
            for mode in modes
            if mode != "oracle"
        },
        "round_steps_per_s": per_round,
    }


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


def detector_ms_by_engine(calls: int, seed: int = 0, flip_test: bool = False) -> dict[str, float]:
    """The shipped detector's ``detect`` time (ms, median of ``calls``) per engine, alternated call by call,
    with the flip test or without it.

    One thread each, one 640×480 frame of seeded noise and a diver-sized box: the network's
    work does not depend on what the crop shows. Raises what loading the weights raises.
    """
    from diverfollow.perception.full_pipeline import shipped_weights
    from diverfollow.perception.keypoint_detector import ENGINES, TorchKeypointDetector

    frame = np.random.default_rng(seed).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    box = (280.0, 200.0, 360.0, 300.0)
    detectors = {e: TorchKeypointDetector.from_weights(shipped_weights("detector"), num_threads=1, engine=e,
                                                       flip_test=flip_test) for e in ENGINES}  # fmt: skip
    times: dict[str, list[float]] = {engine: [] for engine in ENGINES}
    for call in range(calls + 3):  # three untimed calls each first
        for engine, detector in detectors.items():
            started = time.perf_counter()
            detector.detect(frame, box)
            if call >= 3:
                times[engine].append(1e3 * (time.perf_counter() - started))
    return {engine: statistics.median(series) for engine, series in times.items()}


def run(options: BenchOptions) -> dict[str, Any]:
    """All the figures as one dict (what ``--out`` holds); the process's core pinning is restored after."""
    pinnable = options.cores > 0 and hasattr(os, "sched_setaffinity")
    previous_cores = os.sched_getaffinity(0) if pinnable else set()
    if pinnable:
        os.sched_setaffinity(0, set(sorted(previous_cores)[: options.cores]))
    try:
        return _figures(options)
    finally:
        if pinnable:
            os.sched_setaffinity(0, previous_cores)


def _figures(options: BenchOptions) -> dict[str, Any]:
    load_at_start = os.getloadavg()
    figures = interleaved_steps_per_s(options.scenario, FRAME_FREE_MODES, options.rounds, options.steps, options.seed)
    env = gym.make("diverfollow/Follow-v0", perception="oracle", scenario=options.scenario, render_mode="rgb_array")
    try:
        runs = [
            _timed_rollout(env, options.render_steps, options.seed + r, render=True) for r in range(options.repeats)
        ]
        figures["env_steps_per_s"]["oracle_render"] = statistics.median(runs)
        figures["reset_ms"] = _reset_ms(env, options.seed, 5 * options.repeats)
        scenario = env.unwrapped.scenario  # type: ignore[attr-defined]
        fps = [_render_fps(env, options.render_steps, options.seed) for _ in range(options.repeats)]
        figures["render_fps"] = statistics.median(fps)
        figures["render_size"] = [scenario.camera.width, scenario.camera.height]
    finally:
        env.close()
    full = _full_figures(options)
    if "env_steps_per_s_full" in full:
        figures["env_steps_per_s"]["full"] = full.pop("env_steps_per_s_full")
    figures.update(full)
    from diverfollow.perception.streaming import time_streaming_step

    timing = time_streaming_step(repeats=options.lifter_frames, threads=1, seed=options.seed)
    figures["lifter_ms_per_frame"] = {"stream": timing.streaming_ms, "window": timing.window_ms}
    if "full_unavailable" not in figures:
        flip = make_scenario(options.scenario).perception.detector_flip_test == "on"
        figures["detector_ms_by_engine"] = detector_ms_by_engine(options.lifter_frames, options.seed, flip)
    figures["machine"] = {
        "cpu_cores_used": available_cores(),
        "cpu_cores": os.cpu_count(),
        "load_average": {"start": list(load_at_start), "end": list(os.getloadavg())},
        "platform": platform.platform(),
        "python": platform.python_version(),
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
    }
    figures["options"] = asdict(options)
    return figures


def main(argv: list[str] | None = None) -> int:
    options = parse_options(BenchOptions, argv, __doc__.splitlines()[0])
    for name in ("steps", "rounds", "render_steps", "repeats", "lifter_frames"):
        if getattr(options, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be at least 1, got {getattr(options, name)}")
    try:
        if options.out:
            check_output_file(options.out, "--out")
        figures = run(options)
    except (ValueError, OSError) as error:  # an unwritable --out, damaged shipped weights or error model
        raise error_exit(error) from None
    cpu = figures["env_steps_per_s_cpu"]
    print(f"\n{'figure':<28}{'wall':>12}{'cpu':>12}  (medians; cpu: process CPU time, interleaved modes)")
    for key, value in figures["env_steps_per_s"].items():
        cpu_text = f"{cpu[key]:>12.1f}" if key in cpu else ""
        print(f"{'env_steps_per_s.' + key:<28}{value:>12.1f}{cpu_text}")
    for key, ratio in figures["ratio_to_oracle"].items():
        print(f"{'ratio_to_oracle.' + key:<28}{ratio['wall']:>12.3f}{ratio['cpu']:>12.3f}  (per round, then median)")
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
    for key, value in figures.get("detector_ms_by_engine", {}).items():
        print(f"{'detector_ms_by_engine.' + key:<28}{value:>12.2f}  (shipped detector, one box, 1 thread)")
    load = figures["machine"]["load_average"]
    print(f"{'load_average (1 min)':<28}{load['start'][0]:>12.2f}  (start; {load['end'][0]:.2f} at the end)")
    if options.out:
        write_json(Path(options.out), figures)
        print(f"\nwritten: {options.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
