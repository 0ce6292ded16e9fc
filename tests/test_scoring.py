"""The eval's rooms: rollout records and their scores (ADD(0.5) with each episode's own diver height)."""

import gymnasium as gym
import numpy as np
import pytest

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow.config import make_scenario
from diverfollow.policies.scripted import ScriptedFollower
from diverfollow.rollout import run_episode
from diverfollow.scoring import episode_row, perception_metrics, summarise
from diverfollow.world.diver import DiverBody


def test_a_bodys_stature_is_its_drawn_segments_not_the_nominal_height():
    assert DiverBody.from_height(1.75).stature_m == pytest.approx(1.75, abs=1e-12)
    statures = [DiverBody.from_height(1.75, rng=np.random.default_rng(seed)).stature_m for seed in range(20)]
    assert min(statures) < 1.745
    assert max(statures) > 1.755  # 3 % variation per segment: divers differ by centimetres
    assert all(abs(s - 1.75) < 0.06 * 1.75 for s in statures)  # each factor is clipped at ±2σ = ±6 %


@pytest.fixture(scope="module")
def oracle_episode():
    scenario = make_scenario("close", {"episode.duration_s": 2.0})
    env = gym.make("diverfollow/Follow-v0", perception="oracle", scenario=scenario,
                   max_episode_steps=scenario.max_episode_steps)  # fmt: skip
    try:
        episode = run_episode(env, ScriptedFollower.from_scenario(scenario), seed=5)
        height = env.unwrapped.world.diver_height_m
    finally:
        env.close()
    return episode, height, scenario.diver.height_m


def test_the_log_records_the_episodes_diver_height(oracle_episode):
    episode, height, nominal = oracle_episode
    assert episode.steps == 20
    assert episode.ending == "time_limit"
    assert len(episode.log.frame_body_height) > 10
    assert np.all(np.asarray(episode.log.frame_body_height) == height)
    assert abs(height - nominal) > 1e-4  # the drawn diver, not the scenario's 1.75 m


def test_add_0_5_is_judged_against_the_recorded_height(oracle_episode):
    episode, _, _ = oracle_episode
    log = episode.log
    # Every estimate off by 0.885 m along x, the rotation exact: ADD is 0.885 m on every frame,
    # under half of a 1.80 m diver, over half of a 1.75 m one.
    log.frame_est_position = [t + np.array([0.885, 0.0, 0.0]) for t in log.frame_true_position]
    log.frame_est_rotation = list(log.frame_true_rotation)
    log.frame_measured = [True] * len(log.frame_measured)
    for height, share in ((1.80, 1.0), (1.75, 0.0)):
        log.frame_body_height = [height] * len(log.frame_measured)
        overall = perception_metrics(log)["overall"]
        assert overall["trans_err_cm"] == pytest.approx(88.5, abs=1e-6)  # = ADD: the rotation is exact
        assert overall["add_0_5"] == share


def test_summary_and_rows_count_the_episode(oracle_episode):
    episode, _, _ = oracle_episode
    summary = summarise([episode, episode])
    assert summary["episodes"] == 2
    assert summary["steps"] == 2 * episode.steps
    row = episode_row(episode, scenario="close", episode=0, seed=5)
    assert list(row)[:5] == ["scenario", "episode", "seed", "steps", "ending"]
    assert row["range_error_rms_m"] == pytest.approx(summary["range_error_rms_m"])
