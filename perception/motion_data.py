"""Generated motions for the lifter's training data: swimming divers and upright land motions.

Both generators drive the world's diver skeleton (:class:`~diverfollow.world.diver.DiverKinematics`,
so limb lengths are exact and every diver's proportions differ a little) at the camera rate
and return world-frame :class:`~diverfollow.perception.sequences.DiverSequence` (m, z up):

* :func:`generate_diver_sequences` steps the world's diver motion library
  (:class:`~diverfollow.world.motion.DiverMotion`: swimming, turning, hovering, ...);
* :func:`generate_terrestrial_sequences` is a procedural stand-in for terrestrial motion
  capture (walking, standing, gesturing), mirroring the paper's land-to-water transfer.

Every random draw comes from the ``numpy.random.Generator`` passed in; each sequence draws
its own seed from it, so the same generator state gives the same data bit for bit.
"""

from __future__ import annotations

import math

import numpy as np

from diverfollow.geometry import FloatArray
from diverfollow.perception.sequences import DiverSequence
from diverfollow.skeleton import NUM_JOINTS
from diverfollow.world.diver import (
    HEIGHT_RANGE_M,
    HINGE_NAMES,
    ROOT_NQ,
    DiverBody,
    DiverKinematics,
)
from diverfollow.world.motion import ALL_BEHAVIOURS, BEHAVIOURS, DiverMotion, MotionConfig

__all__ = ["TERRESTRIAL_ACTIONS", "generate_diver_sequences", "generate_terrestrial_sequences"]


def _check_generation(
    n_sequences: int, frames: int, camera_rate_hz: float, height_range_m: tuple[float, float]
) -> None:
    if not (isinstance(n_sequences, (int, np.integer)) and n_sequences >= 1):
        raise ValueError(f"n_sequences must be an integer >= 1, got {n_sequences!r}")
    if not (isinstance(frames, (int, np.integer)) and frames >= 1):
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    if not (math.isfinite(camera_rate_hz) and 0.5 <= camera_rate_hz <= 240.0):
        raise ValueError(f"camera_rate_hz must be in [0.5, 240] Hz, got {camera_rate_hz!r}")
    lo, hi = height_range_m
    if not (HEIGHT_RANGE_M[0] <= lo <= hi <= HEIGHT_RANGE_M[1]):
        raise ValueError(f"height_range_m must lie within {HEIGHT_RANGE_M} m, got {height_range_m!r}")


def generate_diver_sequences(
    n_sequences: int,
    frames: int,
    rng: np.random.Generator,
    camera_rate_hz: float = 10.0,
    height_range_m: tuple[float, float] = HEIGHT_RANGE_M,
    body_variation: float = 0.03,
    behaviours: tuple[str, ...] = BEHAVIOURS,
    speed_range_mps: tuple[float, float] = (0.2, 0.5),
    action_prefix: str = "diver",
) -> list[DiverSequence]:
    """World-frame joint sequences of swimming divers from the motion library, at the camera rate.

    Each sequence draws its own diver (height ~ U(height_range_m), proportions varied by
    ``body_variation``, see :meth:`DiverBody.from_height`), a behaviour mix (a random
    non-empty subset of ``behaviours``, always with ``"swim"`` when it is offered), a cruise
    speed ~ U(speed_range_mps), a mean behaviour duration ~ U(4, 12) s, a start depth and
    a heading, and its own seed for :class:`DiverMotion`. The motion is stepped at
    dt = 1/camera_rate_hz — the lifter's training rate must equal its camera rate — and
    the 16 keypoints are read from :class:`DiverKinematics` (so limb lengths are exact).

    ``behaviours`` may name any of the library's (:data:`ALL_BEHAVIOURS`): StationKeep-v0's
    diver is :data:`STATION_BEHAVIOURS`; give such a split its own ``action_prefix`` so that
    its actions do not share names with another split's.

    Returns:
        ``n_sequences`` :class:`DiverSequence` of ``frames`` frames, actions
        ``"diver00000"``, ``"diver00001"``, … (``action_prefix`` then the index), with the
        motion's heading at every frame.
    """
    _check_generation(n_sequences, frames, camera_rate_hz, height_range_m)
    if not behaviours:
        raise ValueError(f"behaviours: name at least one of {ALL_BEHAVIOURS}, got ()")
    for name in behaviours:
        if name not in ALL_BEHAVIOURS:
            raise ValueError(f"behaviours: unknown behaviour {name!r}; choose from {ALL_BEHAVIOURS}")
    if not action_prefix.isidentifier():
        raise ValueError(f"action_prefix must be a name of letters, digits and _, got {action_prefix!r}")
    dt = 1.0 / camera_rate_hz
    out: list[DiverSequence] = []
    for index in range(n_sequences):
        seq_rng = np.random.default_rng(rng.integers(2**63))
        body = DiverBody.from_height(float(seq_rng.uniform(*height_range_m)), seq_rng, body_variation)
        kin = DiverKinematics(body)
        mix = tuple(b for b in behaviours if seq_rng.random() < 0.6) or (
            behaviours[int(seq_rng.integers(len(behaviours)))],
        )
        if "swim" in behaviours and "swim" not in mix:
            mix = ("swim",) + mix
        config = MotionConfig(
            speed_mps=float(seq_rng.uniform(*speed_range_mps)),
            behaviours=mix,
            mean_behaviour_duration_s=float(seq_rng.uniform(4.0, 12.0)),
        )
        motion = DiverMotion(kin, config, seq_rng)
        depth = float(seq_rng.uniform(6.0, 18.0))
        qpos = motion.reset(np.array([0.0, 0.0, -depth]), float(seq_rng.uniform(-math.pi, math.pi)))
        joints = np.empty((frames, NUM_JOINTS, 3))
        heading = np.empty(frames)
        labels: list[str] = []
        for t in range(frames):
            if t:
                qpos = motion.step(dt)
            kin.set_qpos(qpos)
            joints[t] = kin.joints_world()
            heading[t] = motion.heading_rad
            labels.append(motion.behaviour)
        out.append(
            DiverSequence(
                joints, camera_rate_hz, f"{action_prefix}{index:05d}", "diver", body.height_m, body.limb_lengths(),
                tuple(labels), heading,
            )
        )
    return out


TERRESTRIAL_ACTIONS: tuple[str, ...] = ("walk", "stand", "gesture")
_HINGE = {name.removeprefix("diver_"): ROOT_NQ + i for i, name in enumerate(HINGE_NAMES)}


def _terrestrial_qpos(action: str, body: DiverBody, rng: np.random.Generator, frames: int, dt: float) -> FloatArray:
    """(frames, nq) qpos of one upright motion (see :func:`generate_terrestrial_sequences`)."""
    nq = ROOT_NQ + len(HINGE_NAMES)
    q = np.zeros((frames, nq))
    t = np.arange(frames) * dt
    deg = math.radians
    leg = body.thigh_m + body.shank_m + body.ankle_height_m
    heading0 = float(rng.uniform(-math.pi, math.pi))
    turn_rate = deg(float(rng.uniform(-10.0, 10.0)))
    heading = heading0 + turn_rate * t
    height = np.full(frames, leg)
    x = np.zeros(frames)
    y = np.zeros(frames)
    # Slow postural sway (rad) common to every action: weight shifts, head turns.
    sway_f = float(rng.uniform(0.1, 0.3))
    sway = deg(3.0) * np.sin(2 * math.pi * sway_f * t + rng.uniform(0, 2 * math.pi))
    q[:, _HINGE["lumbar_lateral"]] = sway
    q[:, _HINGE["neck_twist"]] = deg(float(rng.uniform(10.0, 40.0))) * np.sin(
        2 * math.pi * 0.1 * t + rng.uniform(0, 2 * math.pi)
    )
    q[:, _HINGE["neck_flex"]] = deg(float(rng.uniform(-5.0, 15.0)))
    if action == "walk":
        speed = float(rng.uniform(0.8, 1.6))
        stride = 0.8 * body.height_m * (0.7 + 0.3 * speed / 1.6)
        phase = 2 * math.pi * (speed / stride) * t + rng.uniform(0, 2 * math.pi)
        hip_amp, arm_amp = deg(18.0 + 8.0 * speed), deg(10.0 + 12.0 * speed)
        for side, offset in (("l", 0.0), ("r", math.pi)):
            p = phase + offset
            q[:, _HINGE[f"{side}_hip_flex"]] = deg(8.0) + hip_amp * np.sin(p)
            q[:, _HINGE[f"{side}_knee"]] = deg(5.0) + deg(55.0) * (0.5 + 0.5 * np.sin(p + deg(70.0))) ** 2
            q[:, _HINGE[f"{side}_ankle"]] = deg(8.0) * np.sin(p - deg(60.0))
            q[:, _HINGE[f"{side}_shoulder_flex"]] = -arm_amp * np.sin(p)
            q[:, _HINGE[f"{side}_shoulder_abd"]] = deg(6.0)
            q[:, _HINGE[f"{side}_elbow"]] = deg(15.0) + deg(10.0) * (0.5 - 0.5 * np.sin(p))
        q[:, _HINGE["lumbar_twist"]] = deg(5.0) * np.sin(phase)
        height = leg * np.cos(hip_amp * 0.5) + 0.015 * np.cos(2 * phase)
        # Integrate the path along the (slowly turning) heading.
        x = np.concatenate([[0.0], np.cumsum(speed * dt * np.cos(heading[:-1]))])
        y = np.concatenate([[0.0], np.cumsum(speed * dt * np.sin(heading[:-1]))])
    else:
        heading = heading0 + deg(float(rng.uniform(-20.0, 20.0))) * np.sin(2 * math.pi * 0.05 * t)
        knee = deg(float(rng.uniform(0.0, 15.0)))
        for side in ("l", "r"):
            q[:, _HINGE[f"{side}_hip_flex"]] = knee * 0.5
            q[:, _HINGE[f"{side}_knee"]] = knee
            q[:, _HINGE[f"{side}_hip_abd"]] = deg(float(rng.uniform(0.0, 8.0)))
            q[:, _HINGE[f"{side}_shoulder_flex"]] = deg(float(rng.uniform(-5.0, 30.0)))
            q[:, _HINGE[f"{side}_shoulder_abd"]] = deg(float(rng.uniform(3.0, 20.0)))
            q[:, _HINGE[f"{side}_elbow"]] = deg(float(rng.uniform(5.0, 90.0)))
        height = np.full(frames, leg * math.cos(knee * 0.5))
        if action == "gesture":
            side = "l" if rng.random() < 0.5 else "r"
            period = float(rng.uniform(2.0, 5.0))
            lift = 0.5 - 0.5 * np.cos(2 * math.pi * t / period)  # raise and lower the arm
            flex, abd = deg(float(rng.uniform(30.0, 150.0))), deg(float(rng.uniform(10.0, 80.0)))
            q[:, _HINGE[f"{side}_shoulder_flex"]] += flex * lift
            q[:, _HINGE[f"{side}_shoulder_abd"]] += abd * lift
            q[:, _HINGE[f"{side}_elbow"]] += deg(30.0) * np.sin(2 * math.pi * 1.2 * t) * lift
            q[:, _HINGE[f"{side}_shoulder_rot"]] = deg(20.0) * np.sin(2 * math.pi * 1.0 * t) * lift
    q[:, 0], q[:, 1], q[:, 2] = x, y, height
    q[:, 3], q[:, 6] = np.cos(0.5 * heading), np.sin(0.5 * heading)  # yaw about world z
    return q


def generate_terrestrial_sequences(
    n_sequences: int,
    frames: int,
    rng: np.random.Generator,
    camera_rate_hz: float = 10.0,
    height_range_m: tuple[float, float] = HEIGHT_RANGE_M,
    body_variation: float = 0.03,
    actions: tuple[str, ...] = TERRESTRIAL_ACTIONS,
) -> list[DiverSequence]:
    """Upright land motions on the same skeleton, mirroring the paper's land-to-water transfer.

    The paper trains on terrestrial motion capture (Human3.6M) and augments it for
    underwater use; this is a Human3.6M-like stand-in built on :class:`DiverKinematics`
    with a simple procedural generator of our own (no motion capture):

    * ``walk``: a sinusoidal gait, 0.8–1.6 m/s, stride ≈ 0.56–0.8 × height; hips in
      antiphase, knee flexion peaking in swing, counter-swinging arms, trunk twist and a
      2 Hz-ish pelvis bob; a slowly turning heading (±10°/s).
    * ``stand``: a random relaxed posture with sway, head turns and a slowly wandering heading.
    * ``gesture``: ``stand`` with one arm raised and lowered periodically (2–5 s period)
      while the forearm waves.

    The pelvis stands at leg height (thigh + shank + ankle height) above z = 0. The action
    of each sequence is drawn uniformly from ``actions``; actions are named
    ``"land-walk00003"`` etc.
    """
    _check_generation(n_sequences, frames, camera_rate_hz, height_range_m)
    if not actions or any(a not in TERRESTRIAL_ACTIONS for a in actions):
        raise ValueError(f"actions must be a non-empty subset of {TERRESTRIAL_ACTIONS}, got {actions!r}")
    dt = 1.0 / camera_rate_hz
    out: list[DiverSequence] = []
    for index in range(n_sequences):
        seq_rng = np.random.default_rng(rng.integers(2**63))
        body = DiverBody.from_height(float(seq_rng.uniform(*height_range_m)), seq_rng, body_variation)
        kin = DiverKinematics(body)
        action = actions[int(seq_rng.integers(len(actions)))]
        qpos = _terrestrial_qpos(action, body, seq_rng, frames, dt)
        joints = np.empty((frames, NUM_JOINTS, 3))
        for t in range(frames):
            kin.set_qpos(qpos[t])
            joints[t] = kin.joints_world()
        out.append(
            DiverSequence(
                joints,
                camera_rate_hz,
                f"land-{action}{index:05d}",
                "terrestrial",
                body.height_m,
                body.limb_lengths(),
                (action,) * frames,
            )
        )
    return out

