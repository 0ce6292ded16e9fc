"""The Follow env: gymnasium's checker, determinism, the reward sum, pickling, vector envs."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import diverfollow  # noqa: F401
from diverfollow.envs.observation import OBSERVATION_SIZE, observation_field


def make(**kwargs):
    kwargs.setdefault("scenario", "medium")
    kwargs.setdefault("perception", "oracle")
    return gym.make("diverfollow/Follow-v0", **kwargs)


def rollout(env, seed, steps=60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    observations, rewards = [obs], []
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            break
    return np.array(observations), np.array(rewards)


@pytest.mark.parametrize("render_mode", [None, pytest.param("rgb_array", marks=pytest.mark.gl)])
def test_check_env_passes_without_warnings(render_mode):
    env = make(render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=render_mode is None)


def test_same_seed_same_rollout_bit_for_bit():
    a, b = make(), make()
    obs_a, rew_a = rollout(a, seed=7)
    obs_b, rew_b = rollout(b, seed=7)
    assert obs_a.tobytes() == obs_b.tobytes() and rew_a.tobytes() == rew_b.tobytes()
    obs_c, _ = rollout(a, seed=8)
    assert not np.array_equal(obs_a[:5], obs_c[:5])


def test_reward_is_the_sum_of_its_terms():
    env = make()
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(40):
        _, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        terms = info["reward_terms"]
        assert set(terms) == {"range", "bearing", "vertical", "effort"}
        assert reward == sum(terms.values())
        assert 0.0 <= terms["range"] <= 0.5 and -0.1 <= terms["effort"] <= 0.0
        if terminated:
            break


def test_observation_layout_oracle_sees_the_true_pose():
    env = make()
    obs, info = env.reset(seed=1)
    assert obs.shape == (OBSERVATION_SIZE,) and obs.dtype == np.float32
    assert observation_field(obs, "estimate_valid")[0] == 1.0
    # oracle: the observed diver position is the true one, moved into the body frame
    rng_obs = float(np.linalg.norm(observation_field(obs, "diver_position") - np.array([0.24, 0.0, 0.0])))
    assert rng_obs == pytest.approx(info["range_m"], abs=1e-4)
    assert "true_diver_position_camera" in info and "reward_terms" in info


class ScriptedEstimates:
    """A perception mode that replays a list of estimates, one per camera frame (the last repeats)."""

    name = "scripted"
    needs_frame = False

    def __init__(self, estimates):
        self.estimates = estimates

    def reset(self, world, rng):
        self.frame = 0

    def update(self, world, frame):
        estimate = self.estimates[min(self.frame, len(self.estimates) - 1)]
        self.frame += 1
        return estimate


def expected_observation(env, position, rotation, velocity, valid, age_s):
    """The observation as DESIGN.md defines it: the estimate in the body frame, then the vehicle's own sensors."""
    world = env.unwrapped.world
    R_bc, p_bc = world.camera_mount()
    R_wb = world.auv_pose_world().rotation
    v_body, w_body = world.auv_velocity_body()
    roll, pitch = np.arctan2(R_wb[2, 1], R_wb[2, 2]), np.arcsin(-R_wb[2, 0])
    return np.concatenate([
        R_bc @ position + p_bc, (R_bc @ rotation)[:, 0], (R_bc @ rotation)[:, 1], R_bc @ velocity,
        [float(valid), min(age_s, env.unwrapped.scenario.follow.lost_timeout_s)],
        v_body, w_body, [world.auv_depth(), roll, pitch],
    ])  # fmt: skip


def test_no_ground_truth_leak_the_observation_is_perception_and_own_state_only():
    from diverfollow.envs.perception_modes import DiverEstimate

    # A made-up estimate that no diver is at: the observation must carry it and nothing of the truth.
    fake = DiverEstimate(np.array([0.3, -0.2, 2.0]), np.eye(3), np.array([0.1, 0.0, -0.05]), True, 0.0)
    observations = {}
    for height in (1.6, 1.9):  # the hidden truth differs (the diver's size, so its pose); the estimate does not
        env = make(perception=ScriptedEstimates([fake]), diver__height_m=height)
        obs, info = env.reset(seed=4)
        rng = np.random.default_rng(0)
        for _ in range(15):
            expected = expected_observation(env, fake.position, fake.rotation, fake.velocity, True, 0.0)
            np.testing.assert_allclose(obs, expected, atol=1e-5)
            assert np.linalg.norm(info["true_diver_position_camera"] - fake.position) > 1.0
            obs, _, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        observations[height] = obs
    diver_fields = ("diver_position", "diver_orientation", "diver_velocity", "estimate_valid", "estimate_age")
    for field in diver_fields:
        assert np.array_equal(observation_field(observations[1.6], field), observation_field(observations[1.9], field))


@pytest.mark.parametrize("mode", ["noise", "synthetic"])
def test_no_ground_truth_leak_in_the_estimating_modes(mode):
    env = make(perception=mode)
    obs, info = env.reset(seed=2)
    rng = np.random.default_rng(0)
    fresh = 0
    for _ in range(40):
        obs, _, _, _, info = env.step(rng.uniform(-0.3, 0.3, 4).astype(np.float32))
        estimated = expected_observation(
            env, info["estimate_position_camera"], info["estimate_rotation_camera"], info["estimate_velocity_camera"],
            info["estimate_valid"], info["estimate_age_s"],
        )  # fmt: skip
        np.testing.assert_allclose(obs, estimated, atol=1e-4)
        if info["estimate_valid"]:
            fresh += 1
            truth = expected_observation(
                env, info["true_diver_position_camera"], info["true_diver_rotation_camera"],
                info["true_diver_velocity_camera"], True, 0.0,
            )  # fmt: skip
            # the estimate is centimetres off the truth: the observation must be too
            assert np.abs(observation_field(obs - truth, "diver_position")).max() > 1e-3
    assert fresh >= 5


def test_nan_action_is_flagged_not_fatal_and_bad_shape_is_an_error():
    env = make()
    env.reset(seed=2)
    obs, _, _, _, info = env.step(np.array([np.nan, 0.0, np.inf, 0.0], dtype=np.float32))
    assert info["action_invalid"] and np.all(np.isfinite(obs))
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(np.zeros(3, dtype=np.float32))


def test_bad_arguments_give_clear_errors():
    with pytest.raises(ValueError, match="perception must be a mode name or a PerceptionMode"):
        gym.make("diverfollow/Follow-v0", perception=3)
    with pytest.raises(ValueError, match="perception must be one of"):
        gym.make("diverfollow/Follow-v0", perception="telepathy")
    with pytest.raises(ValueError, match=r"diver.height_m must be in \[1.55, 1.95\], got 2.5"):
        make(overrides={"diver.height_m": 2.5})
    with pytest.raises(ValueError, match="follow.standoff_m"):
        make(follow__standoff_m=0.1)


def test_scenario_keyword_arguments_reach_the_world():
    env = make(diver__height_m=1.6, diver__height_variation=0.0, follow__standoff_m=3.0)
    assert env.unwrapped.scenario.follow.standoff_m == 3.0
    env.reset(seed=0)
    assert env.unwrapped.world.diver_height_m == pytest.approx(1.6)


def test_env_pickles_and_continues_identically():
    env = make()
    env.reset(seed=5)
    for _ in range(5):
        env.step(np.full(4, 0.2, dtype=np.float32))
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(np.full(4, 0.1, dtype=np.float32))[0]
    b = clone.step(np.full(4, 0.1, dtype=np.float32))[0]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("vec_cls", ["DummyVecEnv", pytest.param("SubprocVecEnv", marks=pytest.mark.slow)])
def test_runs_under_sb3_vector_envs(vec_cls):
    from stable_baselines3.common import vec_env

    cls = getattr(vec_env, vec_cls)
    kwargs = {"start_method": "spawn"} if vec_cls == "SubprocVecEnv" else {}
    venv = cls([lambda: make() for _ in range(2)], **kwargs)
    try:
        venv.seed(0)
        obs = venv.reset()
        assert obs.shape == (2, OBSERVATION_SIZE)
        for _ in range(10):
            obs, rewards, dones, infos = venv.step(np.zeros((2, 4), dtype=np.float32))
        assert np.all(np.isfinite(obs)) and rewards.shape == (2,)
    finally:
        venv.close()


def test_scripted_follower_keeps_the_standoff():
    from diverfollow.policies.scripted import ScriptedFollower

    env = make()
    obs, _ = env.reset(seed=11)
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)
    errors = []
    for _ in range(300):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        errors.append(info["range_error_m"])
        assert not terminated, info
    # Measured 0.112 m RMS on this seed over these 300 steps (README: 0.089 m over 10 full
    # episodes on medium); the bound is that plus 20 %, so a real regression crosses it.
    assert np.sqrt(np.mean(np.square(errors))) < 0.135


@pytest.mark.parametrize("scenario", ["close", "medium", "long"])
def test_the_camera_starts_at_the_standoff(scenario):
    for seed in range(3):
        _, info = make(scenario=scenario, follow__start_jitter_m=0.0).reset(seed=seed)
        standoff = gym.make("diverfollow/Follow-v0", scenario=scenario).unwrapped.scenario.follow.standoff_m
        # range is measured from the camera, 0.24 m ahead of the centre of gravity
        assert info["range_m"] == pytest.approx(standoff, abs=1e-6)
        assert abs(info["bearing_rad"]) < 1e-6 and abs(info["vertical_error_m"]) < 1e-6
    _, info = make(scenario=scenario, follow__start_jitter_m=0.0, follow__vertical_offset_m=1.5).reset(seed=0)
    assert info["range_m"] == pytest.approx(standoff, abs=1e-6) and abs(info["vertical_error_m"]) < 1e-6


def test_start_jitter_is_centred_on_the_standoff():
    env = make(follow__start_jitter_m=0.3)
    errors = [env.reset(seed=seed)[1]["range_error_m"] for seed in range(24)]
    # unbiased: N(0, 0.3 m) along the sight line gives a mean within ±0.12 m (2σ of 24 draws); the
    # centre of gravity at the goal gave −0.24 m on every seed
    assert abs(np.mean(errors)) < 0.12 and 0.1 < np.std(errors) < 0.6


@pytest.mark.parametrize(("duration_s", "control_hz", "steps"), [(1.5, 10.0, 15), (1.0, 20.0, 20)])
def test_episode_duration_sets_the_time_limit(duration_s, control_hz, steps):
    env = make(episode__duration_s=duration_s, episode__control_hz=control_hz)
    assert env.spec.max_episode_steps is None  # the env keeps the limit of its own scenario
    env.reset(seed=0)
    for step in range(1, steps + 1):
        _, _, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        assert not terminated and truncated == (step == steps), step
    assert info["time_s"] == pytest.approx(duration_s)
    assert make().unwrapped.scenario.max_episode_steps == 600


def test_reset_rejects_unknown_options_and_step_needs_a_reset():
    from gymnasium.error import ResetNeeded

    from diverfollow.envs.follow import FollowEnv

    env = make()
    env.reset(seed=0, options={})
    with pytest.raises(ValueError, match=r"unknown key\(s\) 'diver_height'; accepted keys: none"):
        env.reset(seed=0, options={"diver_height": 1.8})
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before step\(\)"):
        FollowEnv(scenario="medium").step(np.zeros(4, dtype=np.float32))  # no OrderEnforcing wrapper here


def test_a_non_finite_estimate_becomes_an_invalid_one():
    from diverfollow.envs.perception_modes import DiverEstimate

    good = DiverEstimate(np.array([0.0, 0.1, 5.0]), np.eye(3), np.zeros(3), True, 0.0)
    nan_position = good._replace(position=np.array([np.nan, 0.0, 5.0]))
    huge = good._replace(velocity=np.array([0.0, np.inf, 0.0]), rotation=np.full((3, 3), -np.inf))
    env = make(perception=ScriptedEstimates([good, nan_position, huge, good._replace(age_s=np.nan), good]))
    obs, info = env.reset(seed=0)
    assert not info["estimate_nonfinite"] and info["estimate_valid"]
    held = observation_field(obs, "diver_position").copy()
    for step in range(1, 5):
        obs, _, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert env.observation_space.contains(obs) and np.all(np.isfinite(obs)) and not terminated
        bad = step < 4
        assert info["estimate_nonfinite"] == bad and info["estimate_valid"] == (not bad)
        if bad:  # the last finite estimate is held, ageing from its measurement
            assert observation_field(obs, "estimate_valid")[0] == 0.0
            assert info["estimate_age_s"] == pytest.approx(0.1 * step)
            # held in the camera frame, so the body-frame value moves only with the mount: not at all
            np.testing.assert_allclose(observation_field(obs, "diver_position"), held, atol=1e-6)
            assert np.all(np.isfinite(info["estimate_position_camera"]))


def test_never_a_finite_estimate_ends_as_lost_with_finite_observations():
    from diverfollow.envs.perception_modes import DiverEstimate

    nan = DiverEstimate(np.full(3, np.nan), np.full((3, 3), np.nan), np.full(3, np.nan), True, 0.0)
    env = make(perception=ScriptedEstimates([nan]), follow__lost_timeout_s=1.0)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["estimate_nonfinite"] and not info["estimate_valid"]
    steps, terminated = 0, False
    while not terminated and steps < 30:
        obs, _, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
        steps += 1
        assert env.observation_space.contains(obs) and info["estimate_nonfinite"]
    assert info["lost"] and steps == 11  # age counted from the reset passes 1 s


_TORCH_FREE_SCRIPT = """
import json, sys
import diverfollow.envs.follow
import gymnasium as gym
import numpy as np
loaded = {"import": "torch" in sys.modules}
for mode in ("oracle", "noise"):
    env = gym.make("diverfollow/Follow-v0", perception=mode, scenario="medium")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(4, dtype=np.float32))
    loaded[mode] = "torch" in sys.modules
loaded["cv2"] = "cv2" in sys.modules  # the water's optics come without the image model
stack = ("diverfollow.perception.pipeline", "diverfollow.perception.lifter")
loaded["stack"] = sorted(m for m in sys.modules if m.startswith(stack))
gym.make("diverfollow/Follow-v0", perception="synthetic", scenario="medium")
loaded["synthetic"] = "torch" in sys.modules
print(json.dumps(loaded))
"""


def test_the_oracle_and_noise_envs_load_no_torch():
    import json
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-c", _TORCH_FREE_SCRIPT], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    assert loaded == {"import": False, "oracle": False, "noise": False, "cv2": False, "stack": [], "synthetic": True}
