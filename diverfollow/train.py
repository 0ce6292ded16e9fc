"""``python -m diverfollow.train``: train a follow or station-keeping policy with stable-baselines3.

PPO or SAC on ``--workers`` envs of the task (one per process), the perception mode in the
loop (``noise`` by default: the stack's calibrated errors at the oracle's speed), the
reward on the true pose. Writes ``OUT/policy.zip`` (weights + observation normalisation +
metadata, loadable by ``python -m diverfollow.eval --policy OUT/policy.zip``), its model
card ``OUT/policy.md``, ``OUT/best_policy.zip`` (best periodic evaluation), checkpoints
(``--resume`` continues from the newest) and TensorBoard logs (``tensorboard --logdir
OUT/tb``). The training itself is :mod:`diverfollow.policies.sb3_training`; the
hyperparameters are :mod:`diverfollow.policies.hyperparams`.
"""

from __future__ import annotations

import sys

from diverfollow.cli import error_exit, parse_options
from diverfollow.config import describe_keys
from diverfollow.policies.sb3_training import TrainOptions, train


def main(argv: list[str] | None = None) -> int:
    options = parse_options(
        TrainOptions, argv, __doc__.splitlines()[0], epilog="scenario keys for --set:\n" + describe_keys()
    )
    command = "python -m diverfollow.train " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        result = train(options, command)
    except (KeyError, ValueError, OSError) as error:
        raise error_exit(error) from None
    print(f"\ntrained {result.timesteps:,} steps in {result.wall_time_s / 60:.1f} min")
    if result.evaluations:
        last = result.evaluations[-1]
        best = max(result.evaluations, key=lambda e: e["mean_reward"])
        print(f"evaluation reward: last {last['mean_reward']:.2f} ± {last['std_reward']:.2f} at "
              f"{last['timesteps']:,} steps, best {best['mean_reward']:.2f} at {best['timesteps']:,}")  # fmt: skip
    print(f"policy: {result.policy_path}\ncard: {result.card_path}")
    if result.best_path is not None:
        print(f"best: {result.best_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
