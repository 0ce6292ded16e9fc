"""diverfollow: diver-following AUV control with the perception in the loop."""

from gymnasium.envs.registration import register

__version__ = "0.1.0"

register(
    id="diverfollow/Follow-v0",
    entry_point="diverfollow.envs.follow:FollowEnv",
    # No TimeLimit here: the env truncates itself after its scenario's
    # episode.duration_s (scenario.max_episode_steps), whatever the rate.
    max_episode_steps=None,
)

register(
    id="diverfollow/StationKeep-v0",
    entry_point="diverfollow.envs.station:StationKeepEnv",
    max_episode_steps=None,  # as Follow-v0: the env truncates itself at the scenario's time limit
)
