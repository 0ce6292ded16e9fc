"""Faults of the camera and of the perception's timing (the scenario's ``faults.*`` keys).

The env asks :class:`PerceptionFaults` once per camera frame what became of the frame
(:meth:`~PerceptionFaults.camera_frame`) and once per step which estimate the policy
receives (:meth:`~PerceptionFaults.deliver`):

* ``faults.frame_drop_probability``: the frame does not arrive; the perception gets
  nothing, and the estimate is held (invalid, its age growing) as on steps without a frame.
* ``faults.blackout_every_s`` / ``faults.blackout_s``: the camera goes dark for
  ``blackout_s``, its frames all black or all saturated (drawn per blackout). Onsets are a
  renewal process: from one blackout's end to the next one's onset is exponential with mean
  ``blackout_every_s − blackout_s`` (the first onset too, from the reset), so the mean time
  between onsets is ``blackout_every_s`` and the camera is dark ``blackout_s /
  blackout_every_s`` of the time. A mode that reads pixels (``full``) is given the dark frame
  (and must detect no diver in it); for the others the diver is not seen while it lasts.
* ``faults.latency_s``: the estimate the policy receives is that of the first control step
  at least ``latency_s`` back (the perception's processing delay; the delay is a whole
  number of control steps, ``latency_s`` rounded up), in the camera frame it was measured
  in; its ``age_s`` includes the delay. Until the first estimate is that old the policy
  receives none (invalid, age counted from the reset).

Every draw comes from the generator given at :meth:`~PerceptionFaults.reset` (the env's
fault stream); with every key off nothing is drawn and the estimates pass unchanged.
"""

from __future__ import annotations

import collections
import math
from typing import Any, NamedTuple

import numpy as np

from diverfollow.config import FaultsConfig
from diverfollow.envs.perception_modes import DiverEstimate
from diverfollow.world.world import World

#: What a blacked-out camera shows: nothing (lens covered, lights out) or a white-out
#: (the sun or the lamp's backscatter straight into the lens), chosen per blackout.
DARK_KINDS: tuple[str, ...] = ("black", "saturated")
_DARK_LEVELS = {"black": 0, "saturated": 255}
#: Slack (s) when comparing step times that are sums of control periods.
_TIME_SLACK_S = 1e-9


class FrameFault(NamedTuple):
    """What became of one camera frame: ``dropped`` (it did not arrive) or ``dark`` ("black", "saturated", None)."""

    dropped: bool
    dark: str | None

    def sees_nothing(self, needs_frame: bool) -> bool:
        """Whether a mode that does (``needs_frame``) or does not read pixels gets no measurement from it."""
        return self.dropped or (self.dark is not None and not needs_frame)


def dark_frame(kind: str, width: int, height: int) -> np.ndarray:
    """The (height, width, 3) uint8 frame of a blacked-out camera: all 0 ("black") or all 255 ("saturated")."""
    if kind not in _DARK_LEVELS:
        raise ValueError(f"kind must be one of {DARK_KINDS}, got {kind!r}")
    return np.full((height, width, 3), _DARK_LEVELS[kind], dtype=np.uint8)


def _no_estimate(age_s: float) -> DiverEstimate:
    return DiverEstimate(np.zeros(3), np.eye(3), np.zeros(3), False, age_s)


class PerceptionFaults:
    """The camera and latency faults of one env (see the module docstring)."""

    def __init__(self, faults: FaultsConfig) -> None:
        self.config = faults
        self._rng = np.random.default_rng(0)
        self._reset_time = 0.0
        self._onset: float | None = None
        self._dark_kind = DARK_KINDS[0]
        self._frame_time = -math.inf
        self._frame = FrameFault(False, None)
        self._queue: collections.deque[tuple[float, DiverEstimate]] = collections.deque()
        self._delay_s = 0.0

    def reset(self, rng: np.random.Generator, time: float) -> None:
        """Start an episode at ``time`` (s) with the fault stream ``rng`` (kept for the episode)."""
        self._rng, self._reset_time = rng, time
        self._frame_time, self._frame = -math.inf, FrameFault(False, None)
        self._queue.clear()
        self._delay_s = 0.0
        self._onset = None
        if self.config.blackout_every_s > 0.0:
            self._schedule_blackout(time)

    def camera_frame(self, time: float) -> FrameFault:
        """What becomes of the camera frame taken at ``time`` (s); call once per frame, in time order."""
        dropped = self.config.frame_drop_probability > 0.0 and bool(
            self._rng.random() < self.config.frame_drop_probability
        )
        self._frame_time, self._frame = time, FrameFault(dropped, self._dark_at(time))
        return self._frame

    def deliver(self, estimate: DiverEstimate, time: float) -> DiverEstimate:
        """The estimate the policy receives at ``time`` (s), given this step's undelayed ``estimate``; once per step."""
        if self.config.latency_s <= 0.0:
            return estimate
        self._queue.append((time, estimate))
        cutoff = time - self.config.latency_s + _TIME_SLACK_S
        while len(self._queue) > 1 and self._queue[1][0] <= cutoff:
            self._queue.popleft()
        stamp, delayed = self._queue[0]
        if stamp > cutoff:
            self._delay_s = time - self._reset_time
            return _no_estimate(time - self._reset_time)
        self._delay_s = time - stamp
        return delayed._replace(age_s=delayed.age_s + self._delay_s)

    def step_info(self, world: World) -> dict[str, Any]:
        """``info["faults"]`` at the world's time.

        ``frame_dropped``: this step's camera frame did not arrive; ``blackout``: the camera
        is dark now; ``latency_s``: how long ago (s) the step whose estimate the policy
        receives was (0 without latency; before the first, the time since the reset);
        ``gust_mps``: the current gust's speed now (m/s).
        """
        time = world.time
        this_frame = abs(self._frame_time - time) <= _TIME_SLACK_S
        gusts = self.config.current_gust_mps > 0.0
        return {
            "frame_dropped": this_frame and self._frame.dropped,
            "blackout": self._dark_at(time) is not None,
            "latency_s": self._delay_s,
            "gust_mps": float(np.linalg.norm(world.current_gust_world())) if gusts else 0.0,
        }

    def _dark_at(self, time: float) -> str | None:
        """The blackout's kind if the camera is dark at ``time`` (times must not go back), else None."""
        if self._onset is None:
            return None
        while time >= self._onset + self.config.blackout_s:
            self._schedule_blackout(self._onset + self.config.blackout_s)
        return self._dark_kind if time >= self._onset else None

    def _schedule_blackout(self, quiet_from: float) -> None:
        gap = self._rng.exponential(self.config.blackout_every_s - self.config.blackout_s)
        self._onset = quiet_from + gap
        self._dark_kind = DARK_KINDS[int(self._rng.integers(len(DARK_KINDS)))]
