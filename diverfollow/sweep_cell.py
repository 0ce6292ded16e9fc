"""One cell of a sweep: its episodes of one policy, perception mode, scenario and factor values.

A cell is plain data (:class:`Cell`, sent as a JSON-able dict) so that it travels to a Ray
worker and back unchanged and its identity, :attr:`Cell.id`, hashes the same on every
machine and in every run: the sweep's resumable result files are named by it.
:func:`run_cell` runs one anywhere (a Ray worker or this process) and depends on the cell
alone: episode ``i`` of every cell is seeded ``seed + i``, so the cells of a sweep see the
same divers and start states and differ only by their factors (common random numbers).

The policy and the perception mode are built by :mod:`diverfollow.eval`'s
:func:`~diverfollow.eval.make_policy` and :func:`~diverfollow.eval.make_perception_mode`,
so a sweep takes exactly the names ``python -m diverfollow.eval`` takes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.config import Scenario, make_scenario

#: A scenario value as a cell holds it: what :func:`~diverfollow.config.with_overrides` takes
#: and a JSON file and a table column hold unchanged (a tuple key is its comma-joined names).
FactorValue = float | int | str


@dataclass(frozen=True)
class Cell:
    """One cell: ``episodes`` episodes from ``seed`` of the ``task`` (as ``python -m diverfollow.eval
    --task`` names it) by ``policy`` with ``perception`` on the preset ``scenario`` with ``overrides``
    (the sweep's fixed ``--set`` keys) and ``factors`` (this cell's values of the swept keys, in the
    sweep's factor order) applied."""

    task: str
    scenario: str
    perception: str
    policy: str
    factors: tuple[tuple[str, FactorValue], ...]
    overrides: tuple[tuple[str, FactorValue], ...]
    episodes: int
    seed: int

    def spec(self) -> dict[str, Any]:
        """The cell as a JSON-able dict (:meth:`from_spec` reads it back)."""
        return {
            "task": self.task, "scenario": self.scenario, "perception": self.perception, "policy": self.policy,
            "factors": dict(self.factors), "overrides": dict(self.overrides),
            "episodes": self.episodes, "seed": self.seed,
        }  # fmt: skip

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any]) -> Cell:
        return cls(
            task=spec["task"], scenario=spec["scenario"], perception=spec["perception"], policy=spec["policy"],
            factors=tuple(spec["factors"].items()), overrides=tuple(spec["overrides"].items()),
            episodes=int(spec["episodes"]), seed=int(spec["seed"]),
        )  # fmt: skip

    @property
    def id(self) -> str:
        """16 hex digits of the SHA-256 of the canonical JSON of :meth:`spec`: the cell's file name."""
        canonical = json.dumps(self.spec(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]

    @property
    def episode_seeds(self) -> list[int]:
        return [self.seed + index for index in range(self.episodes)]

    def make_scenario(self) -> Scenario:
        """The cell's validated scenario (ValueError/KeyError naming the key and the value)."""
        return make_scenario(self.scenario, {**dict(self.overrides), **dict(self.factors)})

    def describe(self) -> str:
        """``perception/policy/scenario key=value ...`` for messages."""
        factors = " ".join(f"{key}={value}" for key, value in self.factors)
        return f"{self.perception}/{self.policy}/{self.scenario}" + (f" {factors}" if factors else "")

    def eval_options(self) -> Any:
        """The :class:`~diverfollow.eval.EvalOptions` that build this cell's policy and perception mode."""
        from diverfollow.eval import EvalOptions

        return EvalOptions(task=self.task, policy=self.policy, perception=self.perception, scenario=self.scenario)


def _run_on_one_thread() -> None:
    # A learned perception's torch ops may sum in another order on more threads: one thread
    # per cell keeps a cell's figures independent of where and beside what it runs.
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _non_finite_figure(rows: list[dict[str, Any]]) -> str | None:
    for row in rows:
        for key, value in row.items():
            if isinstance(value, float) and not math.isfinite(value):
                return f"episode {row['episode']} has {key} = {value}"
    return None


def check_task_and_policy(spec: Mapping[str, Any], policy: str) -> None:
    """Check the task of the cell ``spec`` and build ``policy`` for it; ValueError naming the option.

    A sweep checks each of its policies so once, before its cells' retries could repeat the error.
    """
    from diverfollow import TASKS
    from diverfollow.eval import make_policy

    cell = dataclasses.replace(Cell.from_spec(spec), policy=policy)
    if cell.task not in TASKS:
        raise ValueError(f"--task must be one of {{{', '.join(TASKS)}}}, got {cell.task!r}")
    try:
        make_policy(cell.eval_options(), cell.make_scenario())
    except Exception as error:  # whatever the policy's loader raises: told in one line, with its type
        raise ValueError(f"--policy {policy!r}: {type(error).__name__}: {error}") from None


def run_cell(spec: Mapping[str, Any]) -> dict[str, Any]:
    """Run the cell ``spec`` (:meth:`Cell.spec`); return ``{"rows": [...], "wall_time_s": ...}``.

    One row per episode: :func:`~diverfollow.scoring.episode_row` with ``seed`` and ``episode``.
    Raises whatever building or running it raises, and ValueError for a non-finite figure
    (a sweep retries and then reports a failed cell; it never stores NaN as a result).
    """
    from diverfollow import TASK_ENV_IDS
    from diverfollow.eval import make_perception_mode, make_policy
    from diverfollow.rollout import run_episode
    from diverfollow.scoring import episode_row

    started = time.perf_counter()
    cell = Cell.from_spec(spec)
    scenario = cell.make_scenario()
    options = cell.eval_options()
    perception = make_perception_mode(options)
    policy = make_policy(options, scenario)
    _run_on_one_thread()
    env = gym.make(
        TASK_ENV_IDS[cell.task], perception=perception, scenario=scenario, max_episode_steps=scenario.max_episode_steps
    )
    try:
        rows = [
            episode_row(run_episode(env, policy, seed), seed=seed, episode=index)
            for index, seed in enumerate(cell.episode_seeds)
        ]
    finally:
        env.close()
    problem = _non_finite_figure(rows)
    if problem is not None:
        raise ValueError(f"cell {cell.describe()}: {problem}")
    return {"rows": rows, "wall_time_s": time.perf_counter() - started}
