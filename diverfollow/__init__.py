"""diverfollow: diver-following AUV control with the perception in the loop."""

from gymnasium.envs.registration import register

__version__ = "0.1.0"

#: The env of each task, by its registered id.
TASK_ENV_IDS: dict[str, str] = {"follow": "diverfollow/Follow-v0", "station": "diverfollow/StationKeep-v0"}
#: The tasks, in that order.
TASKS: tuple[str, ...] = tuple(TASK_ENV_IDS)

register(
    id=TASK_ENV_IDS["follow"],
    entry_point="diverfollow.envs.follow:FollowEnv",
    # No TimeLimit here: the env truncates itself after its scenario's
    # episode.duration_s (scenario.max_episode_steps), whatever the rate.
    max_episode_steps=None,
)

register(
    id=TASK_ENV_IDS["station"],
    entry_point="diverfollow.envs.station:StationKeepEnv",
    max_episode_steps=None,  # as Follow-v0: the env truncates itself at the scenario's time limit
)
