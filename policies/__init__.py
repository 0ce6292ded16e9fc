"""Follow and station-keeping policies: scripted controllers and trained agents."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from diverfollow.config import Scenario

__all__ = ["scripted_policy"]


def scripted_policy(task: str, scenario: Scenario) -> Any:
    """The scripted controller of ``task`` ("follow" or "station") for ``scenario``.

    Raises:
        ValueError: naming an unknown task.
    """
    if task == "follow":
        from diverfollow.policies.scripted import ScriptedFollower

        return ScriptedFollower.from_scenario(scenario)
    if task == "station":
        from diverfollow.policies.station import ScriptedStationKeeper

        return ScriptedStationKeeper.from_scenario(scenario)
    raise ValueError(f"task must be 'follow' or 'station', got {task!r}")
