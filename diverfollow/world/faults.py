"""Faults of the world: random current gusts (``faults.current_gust_mps``).

A failed thruster (``faults.failed_thruster``) is the vehicle's own business:
:class:`~diverfollow.world.auv.Hydrodynamics` zeroes its column of the thrust-to-wrench map,
so the allocation, which does not know, still commands it. The camera's faults (dropped
frames, blackouts, latency) belong to the env (:mod:`diverfollow.envs.faults`).

Gusts. One gust at a time, each a smooth pulse on top of the mean current: it rises over
:data:`GUST_RISE_S`, holds for a time drawn uniformly from :data:`GUST_HOLD_RANGE_S`, then
decays over :data:`GUST_DECAY_S` (raised-cosine ramps, so the velocity is continuous and so
is its derivative); its horizontal direction is uniform on the circle and its peak speed
uniform in [:data:`GUST_MIN_FRACTION`, 1] × ``current_gust_mps``. The quiet time from one
gust's end to the next one's onset is exponential with mean :data:`GUST_MEAN_GAP_S`
(the first onset too, counted from the reset). The speed never exceeds ``current_gust_mps``.
Gusts are drawn as time reaches them, from a generator the world spawns at each reset, so
the world's other draws are the same with gusts on or off.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from diverfollow.geometry import FloatArray

#: Rise and decay time of a gust (s): a few seconds, as the gusts of a tidal flow around
#: an obstacle or a passing vessel's wake build up and die away.
GUST_RISE_S = 2.0
GUST_DECAY_S = 3.0
#: Range (s) of a gust's time at its peak.
GUST_HOLD_RANGE_S = (1.0, 5.0)
#: Mean quiet time (s) from the end of one gust to the onset of the next.
GUST_MEAN_GAP_S = 8.0
#: The weakest gust's peak, as a fraction of ``current_gust_mps``.
GUST_MIN_FRACTION = 0.5


class Gust(NamedTuple):
    """One gust: onset time (s), peak velocity (3,) world frame (m/s, horizontal) and time at the peak (s)."""

    onset_s: float
    peak_world: FloatArray
    hold_s: float

    @property
    def end_s(self) -> float:
        return self.onset_s + GUST_RISE_S + self.hold_s + GUST_DECAY_S

    def envelope(self, t: float) -> float:
        """The gust's fraction of its peak at time ``t`` (0 outside it, raised-cosine ramps)."""
        since = t - self.onset_s
        if since <= 0.0 or t >= self.end_s:
            return 0.0
        if since < GUST_RISE_S:
            return 0.5 - 0.5 * math.cos(math.pi * since / GUST_RISE_S)
        to_end = self.end_s - t
        if to_end < GUST_DECAY_S:
            return 0.5 - 0.5 * math.cos(math.pi * to_end / GUST_DECAY_S)
        return 1.0


class CurrentGusts:
    """The seeded gust process of one episode; :meth:`velocity` is queried at non-decreasing times.

    Args:
        peak_mps: ``faults.current_gust_mps``, the strongest gust's speed (m/s); 0 turns gusts off.
    """

    def __init__(self, peak_mps: float) -> None:
        if not (math.isfinite(peak_mps) and peak_mps >= 0.0):
            raise ValueError(f"peak_mps (faults.current_gust_mps) must be a number >= 0 m/s, got {peak_mps!r}")
        self.peak_mps = float(peak_mps)
        self._rng: np.random.Generator | None = None
        self._gust: Gust | None = None
        self._time = 0.0

    @property
    def enabled(self) -> bool:
        return self.peak_mps > 0.0

    def reset(self, rng: np.random.Generator | None, time: float = 0.0) -> None:
        """Start a new episode at ``time`` (s), drawing from ``rng`` (which this keeps); None: no gusts in it."""
        self._rng, self._time = rng, time
        self._gust = self._draw(time) if self.enabled and rng is not None else None

    def velocity(self, t: float) -> FloatArray:
        """The gust's water velocity (3,) in the world frame at time ``t`` (m/s); zeros with gusts off.

        Raises:
            ValueError: ``t`` is earlier than a time already asked for (gusts are drawn as time advances).
        """
        if self._gust is None or self._rng is None:
            return np.zeros(3)
        if t < self._time:
            raise ValueError(f"gust velocity asked for t = {t:g} s after t = {self._time:g} s; time must not go back")
        self._time = t
        while t >= self._gust.end_s:
            self._gust = self._draw(self._gust.end_s)
        return self._gust.envelope(t) * self._gust.peak_world

    def _draw(self, quiet_from_s: float) -> Gust:
        assert self._rng is not None
        rng = self._rng
        onset = quiet_from_s + rng.exponential(GUST_MEAN_GAP_S)
        heading = rng.uniform(-math.pi, math.pi)
        speed = self.peak_mps * rng.uniform(GUST_MIN_FRACTION, 1.0)
        hold = rng.uniform(*GUST_HOLD_RANGE_S)
        return Gust(onset, np.array([speed * math.cos(heading), speed * math.sin(heading), 0.0]), hold)
