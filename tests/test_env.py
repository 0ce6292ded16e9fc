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
    return gym.make("diverfollow/Follow-v0", perception="oracle", **kwargs)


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


@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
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


def test_observation_layout_and_no_ground_truth_leak():
    env = make()
    obs, info = env.reset(seed=1)
    assert obs.shape == (OBSERVATION_SIZE,) and obs.dtype == np.float32
    assert observation_field(obs, "estimate_valid")[0] == 1.0
    # oracle: the observed diver position is the true one, moved into the body frame
    rng_obs = float(np.linalg.norm(observation_field(obs, "diver_position") - np.array([0.24, 0.0, 0.0])))
    assert rng_obs == pytest.approx(info["range_m"], abs=1e-4)
    assert "true_diver_position_camera" in info and "reward_terms" in info


def test_nan_action_is_flagged_not_fatal_and_bad_shape_is_an_error():
    env = make()
    env.reset(seed=2)
    obs, _, _, _, info = env.step(np.array([np.nan, 0.0, np.inf, 0.0], dtype=np.float32))
    assert info["action_invalid"] and np.all(np.isfinite(obs))
    with pytest.raises(ValueError, match="action must have shape"):
        env.step(np.zeros(3, dtype=np.float32))


def test_bad_arguments_give_clear_errors():
    with pytest.raises(NotImplementedError, match="not available yet"):
        gym.make("diverfollow/Follow-v0", perception="full")
    with pytest.raises(ValueError, match="perception must be a mode name or a PerceptionMode"):
        gym.make("diverfollow/Follow-v0", perception=3)
    with pytest.raises(ValueError, match="perception must be one of"):
        gym.make("diverfollow/Follow-v0", perception="telepathy")
    with pytest.raises(ValueError, match=r"diver.height_m must be in \[1.55, 1.95\], got 2.5"):
        make(overrides={"diver.height_m": 2.5})
    with pytest.raises(ValueError, match="follow.standoff_m"):
        make(follow__standoff_m=0.1)


def test_scenario_keyword_arguments_reach_the_world():
    env = make(diver__height_m=1.6, follow__standoff_m=3.0)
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


@pytest.mark.parametrize("vec_cls", ["DummyVecEnv", "SubprocVecEnv"])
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
