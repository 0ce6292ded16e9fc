"""Summary metrics of recorded episodes (the second room of ``python -m diverfollow.eval``).

Follow figures come from every control step: range error (m; mean, RMS, 95th percentile
of its magnitude), mean absolute bearing error (deg), RMS vertical error (m), the share
of steps with the diver in view, lost-track events and the mean squared action. Station
figures (a log with ``position_error_m``, from StationKeep-v0) replace the range and
bearing errors by the camera's distance from the station goal (m; mean, RMS, 95th
percentile) and the mean absolute heading error (deg: the diver's bearing from the nose). The
perception figures are the paper's Table 2 (:func:`~diverfollow.perception.metrics.pose_error_table`)
on the camera frames with a fresh estimate while the diver was in view, per range band
and overall; ADD(0.5) uses each episode's own diver's body height.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from diverfollow.perception.metrics import pose_error_table
from diverfollow.rollout import Episode, EpisodeLog

#: Each task's headline figure (a key of its summary): what a progress bar shows and comparisons rank by.
PRIMARY_METRIC: dict[str, str] = {"follow": "range_error_rms_m", "station": "position_error_rms_m"}

#: A held track counts as lost once no fresh estimate has come for longer than this (s):
#: a single gated or missed camera frame, which the filter bridges, is not a loss.
LOST_TRACK_AFTER_S = 0.5


def lost_track_events(tracking: np.ndarray, time_s: np.ndarray) -> int:
    """Times a held track was lost for longer than :data:`LOST_TRACK_AFTER_S`.

    ``tracking`` flags the steps whose estimate is fresh, ``time_s`` their times. The
    steps before the first fix do not count; a loss counts once however long it lasts.
    """
    if tracking.shape != time_s.shape:
        raise ValueError(f"tracking and time_s must have one shape, got {tracking.shape} and {time_s.shape}")
    events, last_fix, counted = 0, None, False
    for fresh, t in zip(tracking, time_s, strict=True):
        if fresh:
            last_fix, counted = t, False
        elif last_fix is not None and not counted and t - last_fix > LOST_TRACK_AFTER_S:
            events, counted = events + 1, True
    return events


def _log_lost_track_events(log: EpisodeLog) -> int:
    return lost_track_events(np.asarray(log.tracking, dtype=bool), np.asarray(log.time_s))


def perception_metrics(log: EpisodeLog) -> dict[str, Any]:
    """Table-2 pose errors of the camera frames with a fresh estimate, per band and overall.

    Also ``frames`` (in-view camera frames), ``measured_frames`` (those with a fresh
    estimate) and ``coverage`` (their share). A band without frames has ``None`` figures
    (null in the JSON report, not NaN).
    """
    measured = np.asarray(log.frame_measured, dtype=bool)
    result: dict[str, Any] = {
        "frames": int(measured.size),
        "measured_frames": int(measured.sum()),
        "coverage": float(measured.mean()) if measured.size else 0.0,
    }
    if measured.any():
        pick = np.flatnonzero(measured)
        table = pose_error_table(
            np.asarray(log.frame_true_rotation)[pick], np.asarray(log.frame_true_position)[pick],
            np.asarray(log.frame_est_rotation)[pick], np.asarray(log.frame_est_position)[pick],
            np.asarray(log.frame_joints_body)[pick], np.asarray(log.frame_body_height)[pick],
        )  # fmt: skip
        result.update(
            {band: {k: (v if np.isfinite(v) else None) for k, v in row.items()} for band, row in table.items()}
        )
    return result


def episode_metrics(log: EpisodeLog) -> dict[str, float]:
    """The task's figures of the steps of ``log``: :func:`station_metrics` for a station-keeping log, else
    :func:`follow_metrics`."""
    return station_metrics(log) if log.position_error_m else follow_metrics(log)


def station_metrics(log: EpisodeLog) -> dict[str, float]:
    """Station-keeping figures of the steps of ``log`` (m, deg, fractions; see the module docstring)."""
    e = np.asarray(log.position_error_m)
    if e.size != len(log.time_s):
        raise ValueError(f"a station log needs a position error per step, got {e.size} of {len(log.time_s)}")
    return {
        "position_error_mean_m": float(np.mean(e)),
        "position_error_rms_m": float(np.sqrt(np.mean(e**2))),
        "position_error_p95_m": float(np.percentile(e, 95)),
        "heading_error_mean_deg": float(np.degrees(np.mean(np.abs(log.bearing_rad)))),
        "vertical_error_rms_m": float(np.sqrt(np.mean(np.square(log.vertical_error_m)))),
        "in_view_fraction": float(np.mean(log.in_view)),
        "lost_track_events": _log_lost_track_events(log),
        "control_effort": float(np.mean(log.effort)),
    }


def follow_metrics(log: EpisodeLog) -> dict[str, float]:
    """Follow figures of the steps of ``log`` (m, deg, fractions; see the module docstring)."""
    r = np.abs(np.asarray(log.range_error_m))
    return {
        "range_error_mean_m": float(np.mean(r)),
        "range_error_rms_m": float(np.sqrt(np.mean(r**2))),
        "range_error_p95_m": float(np.percentile(r, 95)),
        "bearing_error_mean_deg": float(np.degrees(np.mean(np.abs(log.bearing_rad)))),
        "vertical_error_rms_m": float(np.sqrt(np.mean(np.square(log.vertical_error_m)))),
        "in_view_fraction": float(np.mean(log.in_view)),
        "lost_track_events": _log_lost_track_events(log),
        "control_effort": float(np.mean(log.effort)),
    }


def episode_row(episode: Episode, /, **labels: Any) -> dict[str, Any]:
    """The report's row of one episode: ``labels`` (scenario, index, seed), steps, ending, the task's
    figures (:func:`episode_metrics`) and perception figures."""
    perception = perception_metrics(episode.log)
    overall = perception.get("overall", {})
    return {
        **labels, "steps": episode.steps, "ending": episode.ending,
        **episode_metrics(episode.log),
        "perception_coverage": perception["coverage"],
        "perception_trans_err_cm": overall.get("trans_err_cm"),
        "perception_orient_err_deg": overall.get("orient_err_deg"),
    }  # fmt: skip


def summarise(episodes: list[Episode]) -> dict[str, Any]:
    """Summary over every step of every episode (so long episodes weigh more).

    Lost-track events are counted per episode (a gap never spans two episodes); also the
    number of collisions, lost episodes, episodes and steps, and ``perception``
    (:func:`perception_metrics` of every camera frame).
    """
    merged = EpisodeLog()
    for episode in episodes:
        merged.extend(episode.log)
    summary: dict[str, Any] = episode_metrics(merged)
    summary["lost_track_events"] = int(sum(_log_lost_track_events(e.log) for e in episodes))
    summary["collisions"] = sum(e.ending.startswith("collision") for e in episodes)
    summary["lost_episodes"] = sum(e.ending == "lost" for e in episodes)
    summary["episodes"] = len(episodes)
    summary["steps"] = len(merged.time_s)
    summary["perception"] = perception_metrics(merged)
    return summary
