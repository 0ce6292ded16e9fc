"""Trained policies: their file format, the goal they are conditioned on, and loading one by name or path.

A diverfollow policy file is the zip that stable-baselines3 saves (``model.save``) with one
member more, ``diverfollow_policy.json`` (format ``diverfollow.policy/1``): the task, the
algorithm, the network's ``policy_kwargs``, the goal keys and the observation
normalisation (``VecNormalize``'s running mean and variance, clip and epsilon), so that the
normalisation travels with the weights. Loading reads that member and the zip's
``policy.pth`` with torch's weights-only loader and builds the policy network from the
recorded ``policy_kwargs``: nothing in the file is unpickled, so a shipped or downloaded
policy runs no code.

**Goal conditioning.** One policy serves several standoffs (the shipped follow policy is
trained on ``medium`` and ``long``), so it sees the goal it must hold: the policy's input is
the env's observation (:mod:`diverfollow.envs.observation`) followed by the scenario values
of :data:`GOAL_KEYS` for its task (follow: ``follow.standoff_m``,
``follow.vertical_offset_m``; station: ``station.distance_m``, ``station.bearing_deg``,
``station.vertical_offset_m``). :class:`GoalObservation` appends them during training;
:class:`TrainedPolicy` appends them at run time from the scenario it is built for, as
:class:`~diverfollow.policies.scripted.ScriptedFollower` takes its goal from the scenario.

**Residual policies.** A policy trained with ``--residual`` acts on top of the task's
scripted controller (residual policy learning: Silver et al. 2018, "Residual Policy
Learning"; Johannink et al. 2019): the command is ``clip(base(obs) + scale · network(obs), ±1)``,
so it starts as the scripted controller and learns the corrections the scripted one cannot
make (such as the perception's range-dependent bias, which it cannot see but the reward on
the true range reveals). The file records ``residual: {"base": "scripted", "scale": s}``;
:class:`ResidualAction` applies it in training, :class:`TrainedPolicy` at run time.

Shipped policies (:data:`SHIPPED_POLICIES`) live in ``policies/trained/`` beside their
model cards; :func:`load_policy` takes a shipped name or a path.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from diverfollow.config import Scenario
from diverfollow.io import write_atomic
from diverfollow.policies import scripted_policy

POLICY_FORMAT = "diverfollow.policy/1"
METADATA_MEMBER = "diverfollow_policy.json"
TRAINED_DIR = Path(__file__).resolve().parent / "trained"
#: Shipped policy name → file in ``policies/trained/`` (its card: the same name with ``.md``).
SHIPPED_POLICIES: dict[str, str] = {"rl-follow": "rl-follow.zip", "rl-station": "rl-station.zip"}
#: The scenario keys a task's policy is conditioned on, in the order appended to the observation.
GOAL_KEYS: dict[str, tuple[str, ...]] = {
    "follow": ("follow.standoff_m", "follow.vertical_offset_m"),
    "station": ("station.distance_m", "station.bearing_deg", "station.vertical_offset_m"),
}
#: Bounds of the appended goal entries (m): wide enough for every scenario key range.
_GOAL_BOUND = 100.0


def task_goal(task: str, scenario: Scenario) -> np.ndarray:
    """The goal entries of ``task`` for ``scenario`` (float32), as appended to the observation."""
    if task not in GOAL_KEYS:
        raise ValueError(f"task must be one of {{{', '.join(GOAL_KEYS)}}}, got {task!r}")
    return np.array([scenario.get(key) for key in GOAL_KEYS[task]], dtype=np.float32)


class GoalObservation(gym.ObservationWrapper[np.ndarray, np.ndarray, np.ndarray]):
    """Appends the task's goal (:func:`task_goal` of the env's scenario) to every observation."""

    def __init__(self, env: gym.Env, task: str) -> None:
        super().__init__(env)
        self.goal = task_goal(task, env.unwrapped.scenario)  # type: ignore[attr-defined]
        base = env.observation_space
        assert isinstance(base, spaces.Box)
        bound = np.full(self.goal.shape, _GOAL_BOUND, dtype=np.float32)
        self.observation_space = spaces.Box(
            np.concatenate([base.low, -bound]), np.concatenate([base.high, bound]), dtype=np.float32
        )

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(observation, dtype=np.float32), self.goal])


class ResidualAction(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """The env's command is the scripted controller's plus ``scale`` × the agent's action, clipped to ±1.

    Wraps the task env directly (below :class:`GoalObservation`): the base controller sees
    the env's own observation, is reset with every episode and steps once per env step.
    """

    def __init__(self, env: gym.Env, task: str, scale: float) -> None:
        super().__init__(env)
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"residual scale must be a positive number, got {scale!r}")
        self.base = scripted_policy(task, env.unwrapped.scenario)  # type: ignore[attr-defined]
        self.scale = scale
        self._observation: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        self.base.reset()
        self._observation = observation
        return observation, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        assert self._observation is not None, "reset() first"
        command = residual_command(self.base(self._observation), action, self.scale)
        observation, reward, terminated, truncated, info = self.env.step(command)
        self._observation = observation
        return observation, reward, terminated, truncated, info


def residual_command(base: np.ndarray, action: np.ndarray, scale: float) -> np.ndarray:
    """clip(base + scale · action, ±1) as float32: the command of a residual policy."""
    return np.clip(np.asarray(base, dtype=np.float64) + scale * np.asarray(action, dtype=np.float64), -1.0, 1.0
                   ).astype(np.float32)  # fmt: skip


@dataclass(frozen=True)
class Normalisation:
    """``VecNormalize``'s observation normalisation: clip((obs − mean) / sqrt(var + epsilon), ±clip)."""

    mean: np.ndarray
    var: np.ndarray
    clip: float
    epsilon: float

    def apply(self, observation: np.ndarray) -> np.ndarray:
        scaled = (observation - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "clip": self.clip, "epsilon": self.epsilon}


def write_policy(model: Any, normalisation: Normalisation, metadata: dict[str, Any], path: Path | str) -> None:
    """Save the SB3 ``model`` with its ``normalisation`` and ``metadata`` as a diverfollow policy file (atomic).

    ``metadata`` must hold ``task``, ``algo`` and ``policy_kwargs``; the format, the goal keys
    and the normalisation are added here.
    """
    for key in ("task", "algo", "policy_kwargs"):
        if key not in metadata:
            raise ValueError(f"policy metadata needs {key!r}")
    buffer = io.BytesIO()
    model.save(buffer)
    record = {
        "format": POLICY_FORMAT, **metadata, "goal_keys": list(GOAL_KEYS[metadata["task"]]),
        "observation_size": int(normalisation.mean.shape[0]), "normalisation": normalisation.to_dict(),
    }  # fmt: skip
    with zipfile.ZipFile(buffer, "a") as archive:
        archive.writestr(METADATA_MEMBER, json.dumps(record, indent=2))
    write_atomic(path, buffer.getvalue())


def resolve_policy_path(name_or_path: str) -> Path:
    """The file of a shipped policy name or of a path (ValueError when neither exists)."""
    if name_or_path in SHIPPED_POLICIES:
        path = TRAINED_DIR / SHIPPED_POLICIES[name_or_path]
        if not path.is_file():
            raise ValueError(
                f"policy {name_or_path!r} is not shipped in this installation ({path} is missing); "
                f"train one with python -m diverfollow.train"
            )
        return path
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(
            f"policy {name_or_path!r}: no such file (a policy is a scripted name, one of "
            f"{', '.join(SHIPPED_POLICIES)}, or the path of a .zip from python -m diverfollow.train)"
        )
    return path


def _read_metadata(path: Path) -> dict[str, Any]:
    where = f"policy '{path}'"
    try:
        with zipfile.ZipFile(path) as archive:
            if METADATA_MEMBER not in archive.namelist():
                raise ValueError(
                    f"{where} has no {METADATA_MEMBER}: not a diverfollow policy (save one with python -m "
                    f"diverfollow.train)"
                )
            record = json.loads(archive.read(METADATA_MEMBER))
    except (zipfile.BadZipFile, OSError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{where}: not a readable policy zip ({type(error).__name__}: {error})") from None
    if not isinstance(record, dict) or record.get("format") != POLICY_FORMAT:
        found = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise ValueError(f"{where}: format must be {POLICY_FORMAT!r}, got {found!r}")
    for key in ("task", "algo", "policy_kwargs", "goal_keys", "observation_size", "normalisation"):
        if key not in record:
            raise ValueError(f"{where}: {METADATA_MEMBER} lacks {key!r}")
    return record


def _build_network(record: dict[str, Any], path: Path) -> Any:
    """The SB3 policy network of ``record``, weights loaded from the zip's ``policy.pth`` (weights only)."""
    from stable_baselines3.common.save_util import load_from_zip_file

    where = f"policy '{path}'"
    size = int(record["observation_size"])
    observation_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
    action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
    kwargs = dict(record["policy_kwargs"])
    if record["algo"] == "ppo":
        from stable_baselines3.common.policies import ActorCriticPolicy

        network: Any = ActorCriticPolicy(observation_space, action_space, lambda _: 0.0, **kwargs)
    elif record["algo"] == "sac":
        from stable_baselines3.sac.policies import SACPolicy

        network = SACPolicy(observation_space, action_space, lambda _: 0.0, **kwargs)
    else:
        raise ValueError(f"{where}: algo must be ppo or sac, got {record['algo']!r}")
    try:
        _, params, _ = load_from_zip_file(path, load_data=False, device="cpu")
        if params is None or "policy" not in params:
            raise ValueError("no policy.pth in the zip")
        network.load_state_dict(params["policy"])
    except (RuntimeError, ValueError, KeyError, OSError, zipfile.BadZipFile) as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ValueError(f"{where}: the network's weights do not load ({message})") from None
    network.set_training_mode(False)
    return network


class TrainedPolicy:
    """A trained policy as a deterministic callable observation → action, like the scripted ones.

    Built for one scenario (its goal is appended to every observation); stateless, so
    :meth:`reset` does nothing.
    """

    def __init__(self, path: Path, record: dict[str, Any], network: Any, goal: np.ndarray, base: Any = None) -> None:
        self.path = path
        self.record = record
        self.task: str = record["task"]
        self.network = network
        self.goal = goal
        self.base = base
        self.residual_scale = float(record["residual"]["scale"]) if record.get("residual") else 0.0
        stats = record["normalisation"]
        self.normalisation = Normalisation(
            np.asarray(stats["mean"], dtype=np.float64), np.asarray(stats["var"], dtype=np.float64),
            float(stats["clip"]), float(stats["epsilon"]),
        )  # fmt: skip

    def reset(self) -> None:
        """Reset the base controller of a residual policy (the network itself has no memory)."""
        if self.base is not None:
            self.base.reset()

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        return self.act(observation)

    def act(self, observation: np.ndarray) -> np.ndarray:
        """Normalised body command (surge, sway, heave, yaw) in [−1, 1] for one env observation."""
        full = np.concatenate([np.asarray(observation, dtype=np.float32), self.goal])
        if full.shape != self.normalisation.mean.shape:
            raise ValueError(
                f"observation must have {self.normalisation.mean.shape[0] - self.goal.shape[0]} entries for policy "
                f"'{self.path}', got {np.asarray(observation).shape}"
            )
        action, _ = self.network.predict(self.normalisation.apply(full), deterministic=True)
        if self.base is not None:
            return residual_command(self.base(observation), action, self.residual_scale)
        return np.asarray(action, dtype=np.float32)


def load_policy(name_or_path: str, task: str, scenario: Scenario) -> TrainedPolicy:
    """The trained policy ``name_or_path`` (shipped name or zip path) for ``task`` on ``scenario``.

    Raises ValueError with one line naming the file for a missing, corrupt or foreign
    file, or a policy of another task.
    """
    path = resolve_policy_path(name_or_path)
    record = _read_metadata(path)
    if record["task"] != task:
        raise ValueError(f"policy '{path}' was trained for --task {record['task']}, not {task}")
    goal = task_goal(task, scenario)
    if list(record["goal_keys"]) != list(GOAL_KEYS[task]):
        raise ValueError(f"policy '{path}': goal keys {record['goal_keys']} differ from {list(GOAL_KEYS[task])}")
    stats = record["normalisation"]
    for key in ("mean", "var", "clip", "epsilon"):
        if key not in stats:
            raise ValueError(f"policy '{path}': normalisation lacks {key!r}")
    if len(stats["mean"]) != record["observation_size"] or len(stats["var"]) != record["observation_size"]:
        raise ValueError(f"policy '{path}': normalisation size differs from observation_size")
    residual = record.get("residual")
    if residual is not None and not (isinstance(residual, dict) and residual.get("base") == "scripted"
                                     and isinstance(residual.get("scale"), (int, float))):  # fmt: skip
        raise ValueError(f"policy '{path}': residual must be {{'base': 'scripted', 'scale': s}}, got {residual!r}")
    base = scripted_policy(task, scenario) if residual else None
    return TrainedPolicy(path, record, _build_network(record, path), goal, base)
