"""The hyperparameters of ``python -m diverfollow.train``: the one place they are set and documented.

Each algorithm has one frozen dataclass whose defaults are the values the shipped
policies were trained with; ``--hyper key=value`` overrides a field for one run (the
model card records the values used). The PPO defaults follow RL Zoo's MuJoCo settings
(Raffin et al., rl-baselines3-zoo ``hyperparams/ppo.yml``), scaled to the budget of a
2-core machine: a rollout of ``n_steps`` per env, ten epochs over minibatches of 256,
observations and rewards normalised by ``VecNormalize``. SAC follows Haarnoja et al.
(2018) with a smaller buffer.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

ALGORITHMS = ("ppo", "sac")


@dataclass(frozen=True)
class PPOHyperparams:
    """Proximal Policy Optimisation (Schulman et al. 2017) as SB3 runs it."""

    learning_rate: float = 3e-4  #: Adam step size, constant
    n_steps: int = 1024  #: steps per env between two updates (rollout = n_steps × envs)
    batch_size: int = 256  #: minibatch size of an update epoch
    n_epochs: int = 10  #: passes over a rollout per update
    gamma: float = 0.99  #: discount (a 10 Hz step: a horizon of ~10 s)
    gae_lambda: float = 0.95  #: GAE λ
    clip_range: float = 0.2  #: PPO ratio clip
    ent_coef: float = 0.0  #: entropy bonus
    vf_coef: float = 0.5  #: value loss weight
    max_grad_norm: float = 0.5  #: gradient clip
    log_std_init: float = -0.5  #: initial log σ of the Gaussian actions (σ ≈ 0.6 of the ±1 range)
    net_width: int = 128  #: units per hidden layer, actor and critic apart
    net_depth: int = 2  #: hidden layers
    normalize_reward: bool = True  #: VecNormalize's discounted-return scaling of the reward


@dataclass(frozen=True)
class SACHyperparams:
    """Soft Actor-Critic (Haarnoja et al. 2018) as SB3 runs it."""

    learning_rate: float = 3e-4  #: Adam step size of actor, critics and entropy coefficient
    buffer_size: int = 300_000  #: replay buffer (transitions)
    learning_starts: int = 5_000  #: random steps before the first update
    batch_size: int = 256  #: minibatch size
    tau: float = 0.005  #: target network update rate
    gamma: float = 0.99  #: discount
    train_freq: int = 1  #: env steps (per env) between updates
    gradient_steps: int = 1  #: gradient steps per update
    net_width: int = 256  #: units per hidden layer
    net_depth: int = 2  #: hidden layers
    normalize_reward: bool = False  #: SAC learns from the raw reward


Hyperparams = PPOHyperparams | SACHyperparams

DEFAULT_HYPERPARAMS: dict[str, Hyperparams] = {"ppo": PPOHyperparams(), "sac": SACHyperparams()}


def _coerce(algo: str, key: str, kind: type, text: str) -> Any:
    where = f"--hyper {key} ({algo})"
    if kind is bool:
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"{where} must be true or false, got {text!r}")
    try:
        value = kind(text)
    except ValueError:
        raise ValueError(f"{where} must be {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if key == "log_std_init":  # a log: any finite value
        if not math.isfinite(value):
            raise ValueError(f"{where} must be a finite number, got {text!r}")
    elif key == "ent_coef":
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{where} must be a finite number >= 0, got {text!r}")
    elif not (math.isfinite(value) and value > 0):
        raise ValueError(f"{where} must be a positive finite number, got {text!r}")
    return value


def hyperparams_for(algo: str, overrides: Sequence[str] = ()) -> Hyperparams:
    """The hyperparameters of ``algo`` with ``key=value`` ``overrides`` applied (ValueError naming the field)."""
    if algo not in DEFAULT_HYPERPARAMS:
        raise ValueError(f"--algo must be one of {{{', '.join(ALGORITHMS)}}}, got {algo!r}")
    base = DEFAULT_HYPERPARAMS[algo]
    kinds = {f.name: type(getattr(base, f.name)) for f in dataclasses.fields(base)}
    changes: dict[str, Any] = {}
    for pair in overrides:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--hyper must be key=value, got {pair!r}")
        if key not in kinds:
            raise ValueError(f"--hyper {key!r} is not a {algo} hyperparameter; known: {', '.join(kinds)}")
        changes[key] = _coerce(algo, key, kinds[key], text)
    return dataclasses.replace(base, **changes)


def net_arch(hyper: Hyperparams) -> list[int]:
    """The hidden layer widths of the networks."""
    return [hyper.net_width] * hyper.net_depth
