"""Figures and videos of evaluation runs (matplotlib for plots, imageio-ffmpeg for H.264 MP4)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from diverfollow.camera import CameraIntrinsics
from diverfollow.geometry import FloatArray
from diverfollow.io import write_atomic

AXIS_LENGTH_M = 0.4
_AXIS_COLOURS = ((255, 60, 60), (60, 255, 60), (80, 140, 255))  # x red, y green, z blue (RGB)


def draw_axes(
    image: np.ndarray, intrinsics: CameraIntrinsics, rotation: FloatArray, origin: FloatArray, thickness: int
) -> None:
    """Draw a frame's x, y, z axes (camera-frame pose) onto an RGB image in place."""
    points = np.vstack([origin, origin + AXIS_LENGTH_M * rotation.T])
    projection = intrinsics.project(points)
    if not projection.in_front.all():
        return
    pixels = np.round(projection.pixels).astype(int)
    for axis in range(3):
        cv2.line(image, tuple(pixels[0]), tuple(pixels[axis + 1]), _AXIS_COLOURS[axis], thickness, cv2.LINE_AA)


class VideoRecorder:
    """Writes onboard frames with true (thick) and estimated (thin) diver axes to an MP4 file.

    The file is written under a temporary name and renamed when closed, so a crash never
    leaves a half-written video at ``path``.
    """

    def __init__(self, path: Path, fps: float) -> None:
        import imageio.v2 as imageio

        if path.suffix.lower() != ".mp4":
            raise ValueError(f"--video must name an .mp4 file, got {str(path)!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._tmp = path.with_name(f".{path.stem}.partial.mp4")
        self._writer: Any = imageio.get_writer(
            self._tmp, fps=fps, codec="libx264", quality=5, macro_block_size=8, ffmpeg_params=["-preset", "veryfast"]
        )

    def add(self, env: Any, info: dict[str, Any]) -> None:
        frame = np.ascontiguousarray(env.render())
        intrinsics = env.unwrapped.world.intrinsics
        draw_axes(frame, intrinsics, info["true_diver_rotation_camera"], info["true_diver_position_camera"], 3)
        if info["estimate_valid"]:
            draw_axes(frame, intrinsics, info["estimate_rotation_camera"], info["estimate_position_camera"], 1)
        text = f"t={info['time_s']:5.1f}s  range err={info['range_error_m']:+.2f} m"
        if "position_error_m" in info:  # station keeping
            text += f"  position err={info['position_error_m']:.2f} m"
        cv2.putText(frame, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        self._writer.append_data(frame)

    def close(self) -> None:
        """Finish the video and move it to :attr:`path`."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            self._tmp.replace(self.path)

    def discard(self) -> None:
        """Drop an unfinished video (its temporary file); nothing happens once :meth:`close` has run."""
        if self._writer is not None:
            try:
                self._writer.close()
            finally:
                self._writer = None
                self._tmp.unlink(missing_ok=True)


def write_plots(out: Path, log: Any, scenario: Any) -> list[Path]:
    """PNG figures of one episode: paths (top and side), errors over time, pose per axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(log.time_s)
    auv = np.asarray(log.auv_position)
    diver = np.asarray(log.diver_position)
    written = []

    fig, (top, side) = plt.subplots(1, 2, figsize=(12, 5))
    top.plot(diver[:, 0], diver[:, 1], label="diver (Spine)")
    top.plot(auv[:, 0], auv[:, 1], label="AUV")
    top.plot(diver[0, 0], diver[0, 1], "ko", ms=4)
    top.set(xlabel="x (m)", ylabel="y (m)", title="top-down view", aspect="equal")
    top.legend()
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(diver[:, :2], axis=0), axis=1))])
    side.plot(along, -diver[:, 2], label="diver")
    side.plot(along, -auv[:, 2], label="AUV")
    side.invert_yaxis()
    side.set(xlabel="distance along the diver's path (m)", ylabel="depth (m)", title="side view")
    side.legend()
    written.append(_save(fig, out / "paths.png"))

    fig, (rng_ax, brg_ax) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    rng_ax.axhline(0.0, color="k", lw=0.5)
    if log.position_error_m:  # station keeping: the distance from the goal, and the range error beside it
        st = scenario.station
        rng_ax.plot(t, log.position_error_m, label="position error (from the goal)")
        rng_ax.plot(t, log.range_error_m, lw=0.8, label="range error")
        rng_ax.legend()
        rng_ax.set(ylabel="error (m)", title=f"station {st.distance_m:g} m at {st.bearing_deg:g}° around the diver")
    else:
        rng_ax.plot(t, log.range_error_m)
        rng_ax.set(ylabel="range error (m)", title=f"standoff {scenario.follow.standoff_m:g} m")
    brg_ax.plot(t, np.degrees(log.bearing_rad))
    brg_ax.axhline(0.0, color="k", lw=0.5)
    brg_ax.set(xlabel="time (s)", ylabel="bearing error (deg)")
    written.append(_save(fig, out / "errors.png"))

    true_pose = np.asarray(log.true_pose)
    est_pose = np.asarray(log.estimated_pose)
    valid = np.asarray(log.valid, dtype=bool)
    fig, axes = plt.subplots(2, 3, figsize=(14, 6), sharex=True)
    labels = ("X (m)", "Y (m)", "Z (m)", "roll (deg)", "pitch (deg)", "yaw (deg)")
    for i, ax in enumerate(axes.ravel()):
        scale = 1.0 if i < 3 else 180.0 / np.pi
        ax.plot(t, true_pose[:, i] * scale, label="true", lw=1.5)
        ax.plot(t[valid], est_pose[valid, i] * scale, ".", ms=2, label="estimated")
        ax.set(ylabel=labels[i])
        if i >= 3:
            ax.set(xlabel="time (s)")
    axes[0, 0].legend()
    fig.suptitle("diver pose in the camera frame: estimated vs true")
    written.append(_save(fig, out / "pose.png"))
    return written


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_atomic(path, buffer.getvalue())
    return path
