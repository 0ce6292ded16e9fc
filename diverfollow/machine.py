"""What this process may run on: one answer for the networks' thread counts, the bench and the sweeps."""

from __future__ import annotations

import os

__all__ = ["available_cores"]


def available_cores() -> int:
    """The CPU cores this process may run on: its affinity set where the platform has one (a process pinned to
    one core by ``taskset`` or ``diverfollow.bench --cores 1`` gets 1), else every core."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1
