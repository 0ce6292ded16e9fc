"""The Follow and StationKeep rewards: bounded, shaped terms whose sum is the reward.

Each tracking term is a weight times a tolerance in (0, 1] (1 at zero error, 1/2 at
``margin``); effort is a non-positive penalty. So the follow reward lies in
[−w_effort, w_range + w_bearing + w_vertical], the station reward in
[−w_effort, w_position + w_heading + w_level].
"""

from __future__ import annotations

from dataclasses import dataclass


def tolerance(error: float, margin: float) -> float:
    """1 / (1 + (error / margin)²): 1 at zero error, 0.5 at ``margin``, → 0 far away."""
    x = error / margin
    return 1.0 / (1.0 + x * x)


@dataclass(frozen=True)
class RewardWeights:
    range: float = 0.5
    bearing: float = 0.25
    vertical: float = 0.25
    effort: float = 0.1
    range_margin_m: float = 0.5
    bearing_margin_rad: float = 0.35
    vertical_margin_m: float = 0.5


#: The weights and margins of the ``FollowEnv`` docstring's reward formula.
DEFAULT_REWARD_WEIGHTS = RewardWeights()


def follow_reward(
    range_error_m: float, bearing_error_rad: float, vertical_error_m: float, command_sq_mean: float,
    weights: RewardWeights = DEFAULT_REWARD_WEIGHTS,
) -> tuple[float, dict[str, float]]:
    """(reward, terms): the terms are signed and sum to the reward exactly."""
    terms = {
        "range": weights.range * tolerance(range_error_m, weights.range_margin_m),
        "bearing": weights.bearing * tolerance(bearing_error_rad, weights.bearing_margin_rad),
        "vertical": weights.vertical * tolerance(vertical_error_m, weights.vertical_margin_m),
        "effort": -weights.effort * command_sq_mean,
    }
    return _total(terms), terms


@dataclass(frozen=True)
class StationRewardWeights:
    position: float = 0.5
    heading: float = 0.25
    level: float = 0.25
    effort: float = 0.1
    position_margin_m: float = 0.5
    heading_margin_rad: float = 0.35
    level_margin_rad: float = 0.1


#: The weights and margins of the ``StationKeepEnv`` docstring's reward formula.
DEFAULT_STATION_REWARD_WEIGHTS = StationRewardWeights()


def station_reward(
    position_error_m: float, heading_error_rad: float, tilt_rad: float, command_sq_mean: float,
    weights: StationRewardWeights = DEFAULT_STATION_REWARD_WEIGHTS,
) -> tuple[float, dict[str, float]]:
    """(reward, terms) of holding the station pose: the terms are signed and sum to the reward exactly."""
    terms = {
        "position": weights.position * tolerance(position_error_m, weights.position_margin_m),
        "heading": weights.heading * tolerance(heading_error_rad, weights.heading_margin_rad),
        "level": weights.level * tolerance(tilt_rad, weights.level_margin_rad),
        "effort": -weights.effort * command_sq_mean,
    }
    return _total(terms), terms


def _total(terms: dict[str, float]) -> float:
    """The terms' sum, added in their order (the reward the tests compare with ``sum(terms.values())``)."""
    reward = 0.0
    for value in terms.values():
        reward += value
    return reward
