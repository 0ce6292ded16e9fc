"""The ``faults.*`` scenario keys: each one's flagged state, determinism per seed, and faults off changing nothing."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.config import FaultsConfig, make_scenario
from diverfollow.envs.faults import DARK_KINDS, FrameFault, PerceptionFaults, dark_frame
from diverfollow.envs.observation import observation_field
from diverfollow.envs.perception_modes import DiverEstimate, FullPerception
from diverfollow.perception.pipeline import MIN_DETECTED_JOINTS
from diverfollow.policies.scripted import ScriptedFollower
from diverfollow.world.auv import Hydrodynamics
from diverfollow.world.faults import GUST_DECAY_S, GUST_RISE_S, CurrentGusts
from diverfollow.world.world import World

# ---------------------------------------------------------------------------- scenario keys


def test_faults_are_off_by_default_in_every_preset():
    for name in ("default", "medium", "long", "turbid", "current"):
        assert make_scenario(name).faults == FaultsConfig()
    off = FaultsConfig()
    assert (off.latency_s, off.frame_drop_probability, off.blackout_every_s, off.blackout_s) == (0, 0, 0, 0)
    assert off.failed_thruster == -1 and off.current_gust_mps == 0


@pytest.mark.parametrize(("overrides", "message"), [
    ({"faults.latency_s": 1.5}, r"faults.latency_s must be in \[0, 1\], got 1.5"),
    ({"faults.frame_drop_probability": -0.1}, r"faults.frame_drop_probability must be in \[0, 1\], got -0.1"),
    ({"faults.failed_thruster": 8}, r"faults.failed_thruster must be in \[-1, 7\], got 8"),
    ({"faults.failed_thruster": 2.5}, r"faults.failed_thruster must be int in \[-1, 7\], got 2.5"),
    ({"faults.current_gust_mps": "strong"}, r"faults.current_gust_mps must be float in \[0, 1.5\], got 'strong'"),
    ({"faults.blackout_s": 2.0}, r"faults.blackout_s \(2\) and faults.blackout_every_s \(0\) must both be 0"),
    ({"faults.blackout_every_s": 10.0}, r"faults.blackout_s \(0\) and faults.blackout_every_s \(10\) must both"),
    ({"faults.blackout_every_s": 2.0, "faults.blackout_s": 2.0},
     r"faults.blackout_every_s \(2\), the mean time from one blackout's onset to the next, must be longer than "
     r"faults.blackout_s \(2\)"),
])  # fmt: skip
def test_bad_fault_values_are_rejected_naming_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_scenario("default", overrides)


def test_fault_keys_parse_from_cli_strings():
    s = make_scenario("medium", {"faults.failed_thruster": "3", "faults.latency_s": "0.2"})
    assert s.faults.failed_thruster == 3 and s.faults.latency_s == 0.2


# ---------------------------------------------------------------------------- the world's faults


def _world(seed: int = 0, **faults: float) -> World:
    world = World(make_scenario("medium", {f"faults.{k}": v for k, v in faults.items()}))
    world.reset(np.random.default_rng(seed))
    return world


def test_gusts_are_smooth_bounded_seeded_and_leave_the_worlds_other_draws_alone():
    def gust_speeds(seed: int) -> np.ndarray:
        gusts = CurrentGusts(0.8)
        gusts.reset(np.random.default_rng(seed))
        return np.array([gusts.velocity(t) for t in np.arange(0.0, 300.0, 0.1)])

    a, b, c = gust_speeds(1), gust_speeds(1), gust_speeds(2)
    assert a.tobytes() == b.tobytes() and not np.array_equal(a, c)
    speed = np.linalg.norm(a, axis=1)
    assert speed.max() <= 0.8 + 1e-12 and speed.max() > 0.4 and np.all(a[:, 2] == 0.0)
    assert 0.05 < np.mean(speed > 0.0) < 0.95  # gusts come and go
    # Smooth: a raised-cosine rise of 0.8 m/s over 2 s changes at most 0.8·π/4 m/s per second.
    assert np.abs(np.diff(a, axis=0)).max() <= 0.8 * math.pi / (2 * min(GUST_RISE_S, GUST_DECAY_S)) * 0.1 + 1e-9
    off = CurrentGusts(0.0)
    off.reset(np.random.default_rng(1))
    assert not off.enabled and np.all(off.velocity(5.0) == 0.0)
    gusts = CurrentGusts(0.8)
    gusts.reset(np.random.default_rng(1))
    gusts.velocity(3.0)
    with pytest.raises(ValueError, match="time must not go back"):
        gusts.velocity(2.0)


def test_world_gusts_add_to_the_mean_current_deterministically():
    calm, gusty, again = _world(5), _world(5, current_gust_mps=1.0), _world(5, current_gust_mps=1.0)
    # The gusts draw from a child generator: the diver and the start are the same as without them.
    assert np.array_equal(calm.diver_joints_world(), gusty.diver_joints_world())
    assert np.array_equal(calm.auv_pose_world().translation, gusty.auv_pose_world().translation)
    differs = False
    for _ in range(120):
        for w in (calm, gusty, again):
            w.step(np.zeros(4))
        assert np.array_equal(gusty.current_world(), again.current_world())
        np.testing.assert_allclose(gusty.current_world() - gusty.current_gust_world(), calm.current_world())
        differs |= bool(np.linalg.norm(gusty.current_gust_world()) > 0.3)
    assert differs and np.all(calm.current_gust_world() == 0.0)
    # The gusts push the vehicle: at rest in still water it would not drift like this.
    assert np.linalg.norm(gusty.auv_pose_world().translation - calm.auv_pose_world().translation) > 0.2


def test_a_failed_thruster_produces_nothing_and_the_allocation_does_not_know():
    nominal, failed = _world(2), _world(2, failed_thruster=0)
    command = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(20):
        nominal.step(command)
        failed.step(command)
    thrusts = failed.hydro.last_thrusts
    assert thrusts[0] == 0.0 and abs(nominal.hydro.last_thrusts[0]) > 1.0
    # The allocation still commands it as usual (same law; the state moved by one substep since).
    commanded = failed.hydro.thrusts(failed.physics_data, command)
    assert abs(commanded[0]) > 1.0
    np.testing.assert_allclose(thrusts[1:], commanded[1:], atol=1e-3)
    # Front-right's thrust missing: less surge, and a yaw the nominal vehicle does not have.
    v_nominal, w_nominal = nominal.auv_velocity_body()
    v_failed, w_failed = failed.auv_velocity_body()
    assert v_failed[0] < 0.9 * v_nominal[0] and abs(w_failed[2]) > abs(w_nominal[2]) + 0.05
    with pytest.raises(ValueError, match="failed_thruster must be -1 .none. or a thruster index 0-7, got 8"):
        Hydrodynamics(failed.auv_params, failed.physics_model, failed_thruster=8)


# ---------------------------------------------------------------------------- the camera's faults


def _estimate(t: float, valid: bool = True, age: float = 0.0) -> DiverEstimate:
    return DiverEstimate(np.array([t, 0.0, 5.0]), np.eye(3), np.zeros(3), valid, age)


def test_latency_delivers_the_estimate_of_latency_ago_with_the_delay_in_its_age():
    faults = PerceptionFaults(FaultsConfig(latency_s=0.25))
    faults.reset(np.random.default_rng(0), 0.0)
    dt, delivered = 0.1, []
    t = 0.0
    for step in range(30):
        valid = step % 2 == 0  # a camera frame every other step, held (invalid, older) in between
        delivered.append((t, faults.deliver(_estimate(t, valid, 0.0 if valid else dt), t)))
        t += dt
    # Rounded up to whole control steps: 0.25 s is 3 steps of 0.1 s.
    for step, (t, estimate) in enumerate(delivered):
        if step < 3:
            assert not estimate.valid and estimate.age_s == pytest.approx(t)
            continue
        made_at = delivered[step - 3][0]
        assert estimate.position[0] == made_at and estimate.valid == ((step - 3) % 2 == 0)
        assert estimate.age_s == pytest.approx((0.0 if estimate.valid else dt) + 3 * dt)
    estimate = _estimate(1.0)
    no_latency = PerceptionFaults(FaultsConfig())
    no_latency.reset(np.random.default_rng(0), 0.0)
    assert no_latency.deliver(estimate, 1.0) is estimate


def test_drop_probability_one_drops_every_frame_and_zero_draws_nothing():
    always = PerceptionFaults(FaultsConfig(frame_drop_probability=1.0))
    always.reset(np.random.default_rng(0), 0.0)
    assert all(always.camera_frame(0.1 * i).dropped for i in range(50))
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    never = PerceptionFaults(FaultsConfig())
    never.reset(rng, 0.0)
    assert all(never.camera_frame(0.1 * i) == FrameFault(False, None) for i in range(50))
    assert rng.bit_generator.state == state
    some = PerceptionFaults(FaultsConfig(frame_drop_probability=0.3))
    some.reset(np.random.default_rng(1), 0.0)
    assert 0.25 < np.mean([some.camera_frame(0.1 * i).dropped for i in range(4000)]) < 0.35


def test_blackouts_last_blackout_s_and_come_at_the_mean_spacing():
    config = FaultsConfig(blackout_every_s=10.0, blackout_s=2.0)
    faults = PerceptionFaults(config)
    faults.reset(np.random.default_rng(3), 0.0)
    dt = 0.1
    dark = [faults.camera_frame(dt * i).dark for i in range(60_000)]  # 6000 s
    is_dark = np.array([d is not None for d in dark])
    onsets = np.flatnonzero(is_dark[1:] & ~is_dark[:-1]) + 1
    ends = np.flatnonzero(~is_dark[1:] & is_dark[:-1]) + 1
    lengths = (ends - onsets[: len(ends)]) * dt
    # Each lasts 2 s; a gap shorter than a frame joins two into one run.
    assert lengths.min() >= 2.0 - dt - 1e-9 and np.mean(np.abs(lengths - 2.0) <= dt + 1e-9) > 0.95
    assert 8.5 < np.mean(np.diff(onsets)) * dt < 11.5  # ~600 onsets, mean 10 s
    assert np.mean(is_dark) == pytest.approx(0.2, abs=0.03)
    kinds = {dark[i] for i in onsets}
    assert kinds == set(DARK_KINDS)
    # One kind per blackout (runs that are one blackout alone).
    single = [(a, b) for a, b in zip(onsets, ends[: len(onsets)], strict=False) if (b - a) * dt <= 2.0 + dt]
    assert all(len({dark[i] for i in range(a, b)}) == 1 for a, b in single)
    assert FrameFault(False, "black").sees_nothing(needs_frame=False)
    assert not FrameFault(False, "black").sees_nothing(needs_frame=True)
    assert FrameFault(True, None).sees_nothing(needs_frame=True)
    assert dark_frame("black", 8, 6).shape == (6, 8, 3) and dark_frame("saturated", 8, 6).min() == 255
    with pytest.raises(ValueError, match="kind must be one of"):
        dark_frame("grey", 8, 6)


# ---------------------------------------------------------------------------- in the env


def _make(perception="oracle", **faults):
    overrides = {f"faults.{k}": v for k, v in faults.items()}
    return gym.make("diverfollow/Follow-v0", perception=perception, scenario="medium", overrides=overrides)


def _random_actions(env, seed, steps):
    """(obs, info) per step under a fixed random action sequence: the world does not depend on the estimates."""
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    records = [(obs, info)]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(rng.uniform(-0.5, 0.5, 4).astype(np.float32))
        records.append((obs, info))
        if terminated or truncated:
            break
    return records


def _follow(env, seed, steps):
    obs, info = env.reset(seed=seed)
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)
    policy.reset()
    records = [(obs, info)]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        records.append((obs, info))
        if terminated or truncated:
            break
    return records


def test_camera_faults_leave_the_world_alone_and_latency_delivers_the_estimate_of_latency_ago():
    plain = _random_actions(_make(), seed=5, steps=50)
    delayed_env = _make(latency_s=0.3, frame_drop_probability=0.3)
    delayed = _random_actions(delayed_env, seed=5, steps=50)
    assert len(plain) == len(delayed) > 30
    # The fault stream is a stream of its own: the world runs bit for bit as without faults.
    for (_, a), (_, b) in zip(plain, delayed, strict=True):
        assert a["time_s"] == b["time_s"] and a["range_m"] == b["range_m"]
        assert np.array_equal(a["true_diver_position_camera"], b["true_diver_position_camera"])
    # Latency alone: what the policy receives at step n is the estimate of step n - 3 (0.3 s).
    latency_only = _random_actions(_make(latency_s=0.3), seed=5, steps=50)
    R_body_cam, p_body_cam = _make().unwrapped.world.camera_mount()
    for n, (obs, info) in enumerate(latency_only):
        assert info["faults"]["frame_dropped"] is False and info["faults"]["blackout"] is False
        if n < 3:
            assert not info["estimate_valid"] and info["estimate_age_s"] == pytest.approx(0.1 * n)
            continue
        then = plain[n - 3][1]
        assert info["faults"]["latency_s"] == pytest.approx(0.3)
        assert info["estimate_valid"] == then["estimate_valid"]
        assert info["estimate_age_s"] == pytest.approx(then["estimate_age_s"] + 0.3)
        np.testing.assert_array_equal(info["estimate_position_camera"], then["estimate_position_camera"])
        np.testing.assert_allclose(
            observation_field(obs, "diver_position"), R_body_cam @ then["estimate_position_camera"] + p_body_cam,
            atol=1e-5,
        )  # fmt: skip
    # Drops: a dropped frame gives no fresh estimate; a frame that arrives gives the oracle's.
    camera = [(a, b) for (_, a), (_, b) in zip(plain, delayed, strict=True) if b["camera_frame"]]
    dropped = [b["faults"]["frame_dropped"] for _, b in camera]
    assert 0 < sum(dropped) < len(camera)


def test_drop_probability_one_means_never_valid_and_the_diver_is_lost():
    env = _make(frame_drop_probability=1.0)
    records = _follow(env, seed=1, steps=80)
    assert not any(info["estimate_valid"] for _, info in records)
    assert all(info["faults"]["frame_dropped"] for _, info in records if info["camera_frame"])
    final = records[-1][1]
    assert final["lost"] and final["time_s"] == pytest.approx(env.unwrapped.scenario.follow.lost_timeout_s + 0.1)


def test_blackout_frames_are_invalid_and_the_diver_is_seen_again_after():
    env = _make(blackout_every_s=6.0, blackout_s=1.5)
    records = _follow(env, seed=2, steps=100)
    camera = [info for _, info in records if info["camera_frame"]]
    dark = [n for n, info in enumerate(camera) if info["faults"]["blackout"]]
    assert len(dark) >= 10 and not any(camera[n]["estimate_valid"] for n in dark)
    # Outside the blackouts the oracle is the true pose whenever the diver is in view.
    assert all(info["estimate_valid"] == info["in_view"] for info in camera if not info["faults"]["blackout"])
    assert any(info["estimate_valid"] for info in camera[dark[0] :])  # seen again after the first one


@pytest.mark.slow
def test_synthetic_stack_moves_on_through_frames_that_give_it_nothing():
    relative_errors, fresh_counts = [], []
    for seed in range(6):
        env = _make("synthetic", frame_drop_probability=0.3, blackout_every_s=3.0, blackout_s=0.5)
        records = _follow(env, seed=seed, steps=40)
        camera = [info for _, info in records if info["camera_frame"]]
        nothing = [i["faults"]["frame_dropped"] or i["faults"]["blackout"] for i in camera]
        assert 5 <= sum(nothing) < len(camera)
        assert not any(info["estimate_valid"] for info, none in zip(camera, nothing, strict=True) if none)
        fresh = [info for info, none in zip(camera, nothing, strict=True) if not none and info["estimate_valid"]]
        assert len(fresh) >= 1, seed  # none if stuck
        fresh_counts.append(len(fresh))
        relative_errors += [i["estimate_position_error_m"] / np.linalg.norm(i["true_diver_position_camera"])
                            for i in fresh[3:]]  # fmt: skip
    # Fresh estimates pooled over the seeds: a loop this chaotic (30 % of the frames dropped, a blackout every 3 s,
    # so tracks restart often and the lifter's scale at a restart can stray past the pose checks for 2 s) gives
    # 2-18 of 23-28 usable frames per seed, 69-75 over these six (2026-12-24, two solvers of the shape refinement);
    # over seeds 6-29, 421 and 424 (docs/benchmarks.md, seventh session). A stack stuck after a gap gives none.
    assert sum(fresh_counts) >= 5 * len(fresh_counts), fresh_counts
    # The filter's clock ran on through the gaps: its fresh estimates still sit on the diver. Pooled over six
    # seeds (one seed's errors are a chaotic loop's few noisy draws: its median moved 0.60 -> 0.63 m between two
    # machines), the median is 12.9 % of the range and the 90th percentile 39 % with the replayed detector errors
    # (the default), 7.2 and 13 % with the fitted noise model, 8.5 and 33 % in `full` (2026-12-24); a stack that
    # lost the diver or its frame convention is off by the whole range.
    assert np.median(relative_errors) < 0.2 and np.percentile(relative_errors, 90) < 0.6


def test_every_fault_on_the_scripted_follower_runs_without_crash_nan_or_collision():
    faults = {"latency_s": 0.2, "frame_drop_probability": 0.2, "blackout_every_s": 10.0, "blackout_s": 1.5,
              "failed_thruster": 1, "current_gust_mps": 0.3}  # fmt: skip
    records = _follow(_make(**faults), seed=3, steps=250)
    again = _follow(_make(**faults), seed=3, steps=250)
    assert len(records) == 251
    assert np.array([o for o, _ in records]).tobytes() == np.array([o for o, _ in again]).tobytes()
    assert all(np.isfinite(obs).all() and info["collision"] is None for obs, info in records)
    reported = [info["faults"] for _, info in records]
    assert any(f["frame_dropped"] for f in reported) and any(f["blackout"] for f in reported)
    assert max(f["gust_mps"] for f in reported) > 0.1 and all(f["latency_s"] >= 0.2 - 1e-9 for f in reported[2:])
    assert np.mean([info["estimate_valid"] for _, info in records if info["camera_frame"]]) > 0.5
    assert np.sqrt(np.mean([info["range_error_m"] ** 2 for _, info in records])) < 1.5


@pytest.mark.gl
@pytest.mark.slow
def test_full_mode_is_given_the_dark_frame_and_detects_no_diver_in_it():
    # The shipped detector and localiser: the real path must flag a dark frame invalid, never wrong.
    env = gym.make("diverfollow/Follow-v0", perception=FullPerception(num_threads=1), scenario="close",
                   render_mode="rgb_array",
                   overrides={"faults.blackout_every_s": 2.5, "faults.blackout_s": 1.5})  # fmt: skip
    obs, info = env.reset(seed=0)
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)
    policy.reset()
    dark_frames = 0
    for _ in range(40):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        frame = env.render()
        if info["faults"]["blackout"]:
            assert info["camera_frame"] and not info["estimate_valid"]
            assert frame.min() == frame.max() and int(frame[0, 0, 0]) in (0, 255)
            # A uniform frame runs neither the localiser nor the detector (FEATURELESS_RANGE): no joint, no box.
            assert info["perception"]["joints_found"] == 0 < MIN_DETECTED_JOINTS
            dark_frames += 1
        else:
            assert frame.min() < frame.max()  # a rendered frame
        if terminated or truncated:
            break
    assert dark_frames >= 10


def test_the_scripted_follower_holds_still_until_the_first_delayed_estimate_arrives():
    env = _make(latency_s=0.3)
    obs, info = env.reset(seed=0)
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)
    policy.reset()
    for _ in range(3):  # no estimate yet: the camera-frame origin, at the camera mount in the body frame
        assert not info["estimate_valid"] and not np.any(info["estimate_position_camera"])
        action = policy(obs)
        assert np.array_equal(action, np.zeros(4))
        obs, _, _, _, info = env.step(action)
    assert info["estimate_valid"] and abs(policy(obs)[3]) < 0.5  # then it follows, not spinning away
