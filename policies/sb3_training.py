"""Training follow and station-keeping policies with stable-baselines3 (``python -m diverfollow.train``).

:func:`train` builds the vector env (``--workers`` envs: ``SubprocVecEnv`` started
with ``forkserver`` — a forked child would inherit the parent's GL and torch thread
state — or ``DummyVecEnv`` in this process, as ``--vec-env`` and :func:`steps_in_subprocesses`
say), normalises observations (and for PPO the reward) with ``VecNormalize``, wraps every env
in :class:`~diverfollow.policies.trained.GoalObservation` so that one policy can serve several
scenarios (env ``i`` runs scenario ``i mod k`` of the ``k`` given), and runs PPO or SAC with the hyperparameters of
:mod:`diverfollow.policies.hyperparams`. Callbacks: a tqdm progress bar; ``EvalCallback``
every ``--eval-freq`` steps on one env per scenario (deterministic actions, fixed seeds),
whose new bests are written as ``OUT/best_policy.zip``; ``CheckpointCallback`` every
``--checkpoint-freq`` steps (model, ``VecNormalize`` stats and, for SAC, the replay buffer
under ``OUT/checkpoints``); an optional wall-clock budget (``--minutes``). TensorBoard logs
go to ``OUT/tb``. At the end ``OUT/policy.zip`` (the final policy) and ``OUT/policy.md`` (its
model card: command, timesteps, wall time, seed, hyperparameters, evaluation history) are
written. ``--resume`` continues from the newest checkpoint in ``OUT`` with the same options
(statistically, not bit for bit: the environments restart their episodes).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import platform
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from diverfollow import TASK_ENV_IDS, TASKS
from diverfollow.cli import option
from diverfollow.config import PRESET_NAMES, make_scenario, parse_scenario_names, parse_set_args
from diverfollow.envs.perception_modes import NoisePerception, PerceptionMode, make_perception
from diverfollow.io import check_output_dir, write_atomic, write_json
from diverfollow.policies.hyperparams import ALGORITHMS, Hyperparams, hyperparams_for, net_arch
from diverfollow.policies.trained import GOAL_KEYS, GoalObservation, Normalisation, ResidualAction, write_policy

#: Perception modes a policy trains in.
TRAIN_PERCEPTION_MODES = ("noise", "synthetic", "oracle")
#: Options that may change between a run and its ``--resume`` (the rest must match).
RESUMABLE_CHANGES = ("timesteps", "resume", "quiet", "minutes", "workers", "vec_env", "out")
#: ``--vec-env`` choices (see :func:`steps_in_subprocesses`).
VEC_ENVS = ("auto", "subprocess", "in-process")
_CHECKPOINT = re.compile(r"rl_model_(\d+)_steps\.zip$")


@dataclass
class TrainOptions:
    """Options of ``python -m diverfollow.train``."""

    task: str = option("follow", "task to train", choices=TASKS)
    algo: str = option("ppo", "algorithm", choices=ALGORITHMS)
    perception: str = option("noise", "perception mode in the loop", choices=TRAIN_PERCEPTION_MODES)
    timesteps: int = option(1_000_000, "total env steps (all workers together)")
    seed: int = option(0, "seed of the model and of env i's first episode (seed + i)")
    out: str = option("runs/train", "output folder: policy.zip + policy.md, best_policy.zip, checkpoints/, tb/")
    scenario: str = option(
        "medium,long", f"scenario preset, or several comma-separated (env i runs the i-th mod k); presets: "
        f"{', '.join(PRESET_NAMES)}",
    )  # fmt: skip
    set: list[str] = option(None, "scenario override key=value (repeatable)", repeat=True)
    hyper: list[str] = option(None, "hyperparameter override key=value (repeatable; see policies/hyperparams.py)",
                              repeat=True)  # fmt: skip
    residual: float = option(0.0, "act on top of the scripted controller: command = scripted + RESIDUAL x action, "
                             "clipped (0: a plain policy)")  # fmt: skip
    workers: int = option(0, "envs; a multiple of the scenarios (0: the CPU cores, rounded down to one, at least "
                             "one env per scenario)")  # fmt: skip
    vec_env: str = option(
        "auto", "where the envs step: subprocess (one process each, forkserver), in-process (one after another, "
        "DummyVecEnv), or auto: in-process on a machine of 2 cores or fewer, where the learner needs a core and a "
        "subprocess step costs as much in pickling and waking as the step itself; subprocess otherwise",
        choices=VEC_ENVS,
    )  # fmt: skip
    eval_freq: int = option(50_000, "env steps between two evaluations (0: none)")
    eval_episodes: int = option(2, "evaluation episodes per scenario")
    checkpoint_freq: int = option(100_000, "env steps between two checkpoints (0: none)")
    minutes: float = option(0.0, "stop after this many minutes of wall time (0: no limit)")
    error_model: str = option("", "noise: error model JSON (default: the shipped one)")
    resume: bool = option(False, "continue from the newest checkpoint in --out (same options)")
    tensorboard: bool = option(True, "write TensorBoard logs to OUT/tb")
    quiet: bool = option(False, "no progress bar")

    @property
    def scenarios(self) -> list[str]:
        return parse_scenario_names(self.scenario)


@dataclass(frozen=True)
class TrainResult:
    """What a training run wrote and measured."""

    policy_path: Path
    card_path: Path
    best_path: Path | None
    timesteps: int
    wall_time_s: float
    evaluations: list[dict[str, float]]


# ---------------------------------------------------------------------------- environments
def _perception(options: TrainOptions) -> PerceptionMode | str:
    if options.perception == "noise" and options.error_model:
        return NoisePerception(options.error_model)
    return options.perception


def make_env(task: str, perception: PerceptionMode | str, scenario_name: str, overrides: dict[str, str],
             residual: float = 0.0) -> gym.Env:  # fmt: skip
    """One training env: the task's env on ``scenario_name`` with ``overrides``, goal appended (picklable args).

    ``residual`` > 0 puts the scripted controller under the agent (:class:`ResidualAction`).
    """
    scenario = make_scenario(scenario_name, overrides)
    mode = make_perception(perception) if isinstance(perception, str) else perception
    env: gym.Env = gym.make(TASK_ENV_IDS[task], perception=mode, scenario=scenario)
    if residual > 0:
        env = ResidualAction(env, task, residual)
    return GoalObservation(env, task)


def _vec_env(options: TrainOptions, count: int, seed: int, subprocess: bool) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    overrides = parse_set_args(options.set)
    names = options.scenarios
    perception = _perception(options)
    factories: list[Callable[[], gym.Env]] = [
        functools.partial(make_env, options.task, perception, names[i % len(names)], overrides, options.residual)
        for i in range(count)
    ]
    venv = SubprocVecEnv(factories, start_method="forkserver") if subprocess else DummyVecEnv(factories)
    venv.seed(seed)
    return VecMonitor(venv)


# ---------------------------------------------------------------------------- callbacks
def _callbacks(options: TrainOptions, out: Path, metadata: dict[str, Any], evaluations: list[dict[str, float]],
               started: float, n_envs: int) -> list[Any]:  # fmt: skip
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
    from stable_baselines3.common.vec_env import VecNormalize

    class Progress(BaseCallback):
        """A tqdm bar over env steps, the latest evaluation in its postfix."""

        def _on_training_start(self) -> None:
            from tqdm import tqdm

            total = self.locals["total_timesteps"]
            self.bar = tqdm(total=total, initial=self.model.num_timesteps, unit="step", desc=options.task,
                            disable=options.quiet, dynamic_ncols=True)  # fmt: skip

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            if evaluations:
                self.bar.set_postfix(eval_reward=f"{evaluations[-1]['mean_reward']:.1f}", refresh=False)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    class WallClock(BaseCallback):
        """Stops training once ``--minutes`` of wall time have passed (checked every step)."""

        def _on_step(self) -> bool:
            return time.perf_counter() - started < 60.0 * options.minutes

    class SaveBest(BaseCallback):
        """On a new best evaluation: record it and write ``best_policy.zip`` with the current normalisation."""

        def _on_step(self) -> bool:
            venv = self.model.get_vec_normalize_env()
            assert venv is not None
            write_policy(self.model, _normalisation(venv), {**metadata, "timesteps": self.model.num_timesteps},
                         out / "best_policy.zip")  # fmt: skip
            return True

    class SeededEval(EvalCallback):
        """EvalCallback that reseeds its envs before every evaluation: each one scores the same episodes."""

        def _on_step(self) -> bool:
            if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
                self.eval_env.seed(options.seed + 10_000)
            return super()._on_step()

    class Record(BaseCallback):
        """Appends every evaluation (steps, mean and std of the episode reward, minutes) to the history."""

        def _on_step(self) -> bool:
            parent = self.parent
            assert parent is not None
            rewards = np.asarray(parent.evaluations_results[-1], dtype=np.float64)  # type: ignore[attr-defined]
            evaluations.append({"timesteps": int(self.model.num_timesteps), "mean_reward": float(rewards.mean()),
                                "std_reward": float(rewards.std()),
                                "minutes": (time.perf_counter() - started) / 60.0})  # fmt: skip
            return True

    callbacks: list[Any] = [Progress()]
    if options.minutes > 0:
        callbacks.append(WallClock())
    if options.checkpoint_freq > 0:
        callbacks.append(CheckpointCallback(
            max(options.checkpoint_freq // n_envs, 1), str(out / "checkpoints"), save_vecnormalize=True,
            save_replay_buffer=options.algo == "sac",
        ))  # fmt: skip
    if options.eval_freq > 0:
        names = options.scenarios
        eval_venv = VecNormalize(_vec_env(options, len(names), options.seed + 10_000, subprocess=False),
                                 training=False, norm_reward=False)  # fmt: skip
        callbacks.append(SeededEval(
            eval_venv, callback_on_new_best=SaveBest(), callback_after_eval=Record(),
            n_eval_episodes=options.eval_episodes * len(names), eval_freq=max(options.eval_freq // n_envs, 1),
            log_path=str(out / "eval"), deterministic=True, verbose=0,
        ))  # fmt: skip
    return callbacks


def _normalisation(venv: Any) -> Normalisation:
    stats = venv.obs_rms
    return Normalisation(np.asarray(stats.mean, dtype=np.float64), np.asarray(stats.var, dtype=np.float64),
                         float(venv.clip_obs), float(venv.epsilon))  # fmt: skip


# ---------------------------------------------------------------------------- checks
def check_options(options: TrainOptions) -> tuple[Hyperparams, dict[str, str]]:
    """Validate ``options`` before anything is built; ValueError with the first problem, naming the flag."""
    import diverfollow  # noqa: F401  (registers the environments)

    if options.task not in TASK_ENV_IDS:
        raise ValueError(f"--task must be one of {{{', '.join(TASKS)}}}, got {options.task!r}")
    if TASK_ENV_IDS[options.task] not in gym.registry:
        raise ValueError(
            f"--task {options.task} needs {TASK_ENV_IDS[options.task]}, which this installation does not register yet"
        )
    if options.task not in GOAL_KEYS:
        raise ValueError(f"--task {options.task}: its policy's goal keys are not defined yet (policies/trained.py)")
    if options.perception not in TRAIN_PERCEPTION_MODES:
        raise ValueError(f"--perception must be one of {{{', '.join(TRAIN_PERCEPTION_MODES)}}}, got "
                         f"{options.perception!r}")  # fmt: skip
    if options.timesteps < 1:
        raise ValueError(f"--timesteps must be at least 1, got {options.timesteps}")
    names = options.scenarios
    if options.workers < 0 or options.workers % len(names):
        raise ValueError(f"--workers must be 0 (the cores) or a positive multiple of the number of scenarios "
                         f"({len(names)}: {', '.join(names)}) so that each is trained on equally, got "
                         f"{options.workers}")  # fmt: skip
    for name in ("eval_freq", "checkpoint_freq"):
        if getattr(options, name) < 0:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(options, name)}")
    if options.eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be at least 1, got {options.eval_episodes}")
    if not (np.isfinite(options.minutes) and options.minutes >= 0):
        raise ValueError(f"--minutes must be >= 0, got {options.minutes}")
    if not (np.isfinite(options.residual) and options.residual >= 0):
        raise ValueError(f"--residual must be a number >= 0, got {options.residual}")
    if options.error_model and options.perception != "noise":
        raise ValueError("--error-model applies to --perception noise only")
    hyper = hyperparams_for(options.algo, options.hyper)
    overrides = parse_set_args(options.set)
    for name in names:
        make_scenario(name, overrides)  # a bad --set key or value fails here, with its message
    check_output_dir(options.out, "--out")
    if options.tensorboard:
        try:
            import tensorboard  # type: ignore[import-untyped]  # noqa: F401
        except ImportError:
            raise ValueError("TensorBoard logs need the tensorboard package: pip install -e '.[train]', or pass "
                             "--no-tensorboard") from None  # fmt: skip
    return hyper, overrides


def steps_in_subprocesses(options: TrainOptions, n_envs: int) -> bool:
    """Whether the ``n_envs`` training envs step in subprocesses (``--vec-env``; one env always steps in-process).

    ``auto`` keeps them in this process on 2 cores or fewer: measured here (noise mode, PPO,
    2 envs, a loaded 2-core machine), 886 steps/s in-process against 522 in subprocesses; each
    subprocess step pays ~60 µs of pickling its observation and info plus a pipe round trip and
    a wake-up, as much as the step itself, on the cores the learner needs.
    """
    if n_envs == 1 or options.vec_env == "in-process":
        return False
    return options.vec_env == "subprocess" or (os.cpu_count() or 1) > 2


def worker_count(options: TrainOptions) -> int:
    """``--workers``, or for 0 the CPU cores rounded down to a multiple of the scenarios (at least one each)."""
    if options.workers:
        return options.workers
    per_scenario = len(options.scenarios)
    return max((os.cpu_count() or 1) // per_scenario, 1) * per_scenario


def latest_checkpoint(out: Path) -> tuple[Path, Path, int] | None:
    """The newest (model zip, VecNormalize pickle, steps) in ``out/checkpoints``, or None."""
    found = []
    for path in (out / "checkpoints").glob("rl_model_*_steps.zip"):
        match = _CHECKPOINT.search(path.name)
        stats = path.with_name(f"rl_model_vecnormalize_{match.group(1)}_steps.pkl") if match else None
        if match and stats is not None and stats.is_file():
            found.append((int(match.group(1)), path, stats))
    if not found:
        return None
    steps, model, stats = max(found)
    return model, stats, steps


def _check_resume(options: TrainOptions, out: Path) -> tuple[Path, Path, int]:
    saved_path = out / "train_options.json"
    if not saved_path.is_file():
        raise ValueError(f"--resume: {saved_path} is missing; nothing to resume in --out {out}")
    saved = json.loads(saved_path.read_text())
    now = dataclasses.asdict(options)
    changed = sorted(k for k in now if k not in RESUMABLE_CHANGES and saved.get(k) != now[k])
    if changed:
        raise ValueError(f"--resume: options differ from the run in {out}: "
                         + ", ".join(f"--{k.replace('_', '-')} {saved.get(k)!r} -> {now[k]!r}" for k in changed))
    checkpoint = latest_checkpoint(out)
    if checkpoint is None:
        raise ValueError(f"--resume: no checkpoint (model zip + vecnormalize pkl) in {out / 'checkpoints'}")
    return checkpoint


# ---------------------------------------------------------------------------- training
def train(options: TrainOptions, command: str) -> TrainResult:
    """Train a policy as ``options`` say and write it, its card, checkpoints and logs under ``options.out``.

    Raises ValueError (one line) for options that cannot run, before any env is built.
    """
    hyper, _ = check_options(options)
    out = Path(options.out)
    checkpoint = _check_resume(options, out) if options.resume else None
    if checkpoint is not None and checkpoint[2] >= options.timesteps:
        raise ValueError(f"--resume: the newest checkpoint has {checkpoint[2]} steps, --timesteps "
                         f"{options.timesteps} is no more")  # fmt: skip
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)  # the envs take the other cores; a tiny MLP gains nothing from threads
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "train_options.json", dataclasses.asdict(options))
    n_envs = worker_count(options)
    raw = _vec_env(options, n_envs, options.seed, subprocess=steps_in_subprocesses(options, n_envs))
    algo_class: Any = PPO if options.algo == "ppo" else SAC
    policy_kwargs: dict[str, Any] = {"net_arch": net_arch(hyper)}
    if options.algo == "ppo":
        policy_kwargs["log_std_init"] = hyper.log_std_init  # type: ignore[union-attr]
    residual = {"base": "scripted", "scale": options.residual} if options.residual > 0 else None
    metadata = {"task": options.task, "algo": options.algo, "policy_kwargs": policy_kwargs,
                "perception": options.perception, "scenarios": options.scenarios, "seed": options.seed,
                "command": command, "residual": residual}  # fmt: skip
    evaluations: list[dict[str, float]] = []
    started = time.perf_counter()
    tb = str(out / "tb") if options.tensorboard else None
    if checkpoint is not None:
        model_path, stats_path, _ = checkpoint
        venv = VecNormalize.load(str(stats_path), raw)
        venv.training = True
        model = algo_class.load(str(model_path), env=venv, device="cpu", tensorboard_log=tb)
        buffer = model_path.with_name(f"rl_model_replay_buffer_{checkpoint[2]}_steps.pkl")
        if options.algo == "sac" and buffer.is_file():
            model.load_replay_buffer(str(buffer))
        history = out / "evaluations.json"
        if history.is_file():
            evaluations.extend(json.loads(history.read_text()))
    else:
        venv = VecNormalize(raw, norm_obs=True, norm_reward=hyper.normalize_reward, gamma=hyper.gamma)
        kwargs = {f.name: getattr(hyper, f.name) for f in dataclasses.fields(hyper)
                  if f.name not in ("net_width", "net_depth", "log_std_init", "normalize_reward")}  # fmt: skip
        model = algo_class("MlpPolicy", venv, policy_kwargs=policy_kwargs, seed=options.seed, device="cpu",
                           tensorboard_log=tb, verbose=0, **kwargs)  # fmt: skip
    callbacks = _callbacks(options, out, metadata, evaluations, started, n_envs)
    try:
        model.learn(options.timesteps - model.num_timesteps, callback=callbacks, reset_num_timesteps=checkpoint is None,
                    tb_log_name=options.algo)  # fmt: skip
    finally:
        venv.close()
    wall = time.perf_counter() - started
    segments_path = out / "segments.json"
    segments = json.loads(segments_path.read_text()) if checkpoint is not None and segments_path.is_file() else []
    segments.append({"command": command, "from_timesteps": checkpoint[2] if checkpoint is not None else 0,
                     "to_timesteps": int(model.num_timesteps), "wall_time_s": wall,
                     "load_average_1min": os.getloadavg()[0]})  # fmt: skip
    write_json(segments_path, segments)
    policy_path, card_path = out / "policy.zip", out / "policy.md"
    write_policy(model, _normalisation(venv), {**metadata, "timesteps": int(model.num_timesteps)}, policy_path)
    write_json(out / "evaluations.json", evaluations)
    best = out / "best_policy.zip"
    card = training_card(options, hyper, segments, evaluations, n_envs)
    write_atomic(card_path, card.encode())
    return TrainResult(policy_path, card_path, best if best.is_file() else None, int(model.num_timesteps), wall,
                       evaluations)  # fmt: skip


def training_card(options: TrainOptions, hyper: Hyperparams, segments: list[dict[str, Any]],
                  evaluations: list[dict[str, float]], n_envs: int) -> str:  # fmt: skip
    """The model card (Markdown) of a training run: what a reader needs to reproduce and judge it.

    ``segments`` are the run's ``train`` calls (the first, then each ``--resume``), with their
    commands, step ranges and wall times; the card's wall time is their sum.
    """
    command = segments[0]["command"]
    timesteps = segments[-1]["to_timesteps"]
    wall_time_s = sum(segment["wall_time_s"] for segment in segments)
    resumed = "".join(f"\n  - resumed: `{seg['command']}` ({seg['from_timesteps']:,} → {seg['to_timesteps']:,} steps, "
                      f"{seg['wall_time_s'] / 60:.1f} min)" for seg in segments[1:])  # fmt: skip
    loads = ", ".join(f"{seg['load_average_1min']:.1f}" for seg in segments)
    import stable_baselines3
    import torch

    rows = "\n".join(f"| {e['timesteps']:,} | {e['minutes']:.1f} | {e['mean_reward']:.2f} | {e['std_reward']:.2f} |"
                     for e in evaluations) or "| – | – | – | – |"  # fmt: skip
    hyper_rows = "\n".join(f"| `{f.name}` | {getattr(hyper, f.name)} |" for f in dataclasses.fields(hyper))
    goal = ", ".join(f"`{key}`" for key in GOAL_KEYS[options.task])
    return f"""# {options.algo.upper()} {options.task} policy ({options.perception} perception)

Written by `python -m diverfollow.train`.

- command: `{command}`{resumed}
- task: {options.task} ({TASK_ENV_IDS[options.task]}); scenarios: {", ".join(options.scenarios)}
  (env i runs the i-th mod {len(options.scenarios)}){"; overrides: " + ", ".join(options.set) if options.set else ""}
- perception in the loop: {options.perception}; the reward uses the true pose
- {f"residual on the scripted controller: command = clip(scripted + {options.residual:g} x action, ±1)"
   if options.residual > 0 else "a plain policy (no scripted base controller)"}
- policy input: the env observation, then the goal ({goal}), normalised by the
  `VecNormalize` statistics stored in the zip
- timesteps: {timesteps:,} over {n_envs} env(s); wall time: {wall_time_s / 60:.1f} min
  on {os.cpu_count()} CPU core(s), {platform.processor() or platform.machine()} (shared: 1-min load average
  at the end of each segment {loads})
- seed: {options.seed}
- stable-baselines3 {stable_baselines3.__version__}, torch {torch.__version__}

## Hyperparameters (`policies/hyperparams.py`{", overrides: " + ", ".join(options.hyper) if options.hyper else ""})

| name | value |
| --- | --- |
{hyper_rows}

## Evaluations during training

{options.eval_episodes} deterministic episode(s) per scenario, the same ones at every evaluation (env i of
the evaluation's vector env seeded {options.seed + 10_000} + i before each); the
episode reward (600 steps of at most 1.0 each on the presets). `best_policy.zip` holds the best.

| timesteps | minutes | mean reward | std |
| --- | --- | --- | --- |
{rows}
"""
