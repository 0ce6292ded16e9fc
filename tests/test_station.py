"""StationKeep-v0 and the scripted station keeper: checkers, reward sum, determinism, the hold, validation."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import diverfollow  # noqa: F401
from diverfollow.config import make_scenario
from diverfollow.policies.station import ScriptedStationKeeper, StationGains
from diverfollow.rollout import run_episode
from diverfollow.scoring import summarise
from diverfollow.skeleton import SPINE
from diverfollow.world.diver import DiverBody, DiverKinematics
from diverfollow.world.motion import BEHAVIOURS, STATION_BEHAVIOURS, DiverMotion, MotionConfig


def make(**kwargs):
    kwargs.setdefault("scenario", "station")
    kwargs.setdefault("perception", "oracle")
    return gym.make("diverfollow/StationKeep-v0", **kwargs)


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


def test_gymnasium_checker_passes_without_warnings():
    env = make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.slow  # importing stable-baselines3 (torch) takes most of it
def test_sb3_checker_passes_without_warnings():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_checker.check_env(make().unwrapped, warn=True)


def test_same_seed_same_rollout_bit_for_bit():
    a, b = make(), make()
    obs_a, rew_a = rollout(a, seed=5)
    obs_b, rew_b = rollout(b, seed=5)
    assert obs_a.tobytes() == obs_b.tobytes() and rew_a.tobytes() == rew_b.tobytes()
    obs_c, _ = rollout(a, seed=6)
    assert not np.array_equal(obs_a[:5], obs_c[:5])


def test_reward_is_the_sum_of_its_bounded_terms_and_the_position_error_is_the_goals():
    env = make(scenario="current")
    env.reset(seed=2)
    world = env.unwrapped.world
    rng = np.random.default_rng(0)
    for _ in range(40):
        _, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        terms = info["reward_terms"]
        assert set(terms) == {"position", "heading", "level", "effort"}
        assert reward == sum(terms.values())
        assert 0.0 < terms["position"] <= 0.5 and 0.0 < terms["heading"] <= 0.25 and 0.0 < terms["level"] <= 0.25
        assert -0.1 <= terms["effort"] <= 0.0
        offset = world.camera_pose_world().translation - world.goal_world()
        assert info["position_error_m"] == pytest.approx(float(np.linalg.norm(offset)), abs=1e-12)
        assert terms["position"] == pytest.approx(0.5 / (1.0 + (info["position_error_m"] / 0.5) ** 2))
        if terminated:
            break


def test_the_episode_starts_at_the_station_goal_in_front_of_the_diver_facing_it():
    env = make(station__start_jitter_m=0.0, station__distance_m=2.5)
    _, info = env.reset(seed=4)
    world = env.unwrapped.world
    assert info["position_error_m"] < 1e-9
    assert info["range_m"] == pytest.approx(2.5, abs=1e-9) and abs(info["bearing_rad"]) < 1e-9
    # in front: the camera sits along the diver's heading from the Spine joint
    offset = world.camera_pose_world().translation - world.diver_joints_world()[SPINE]
    heading = world.motion.heading_rad
    assert math.atan2(offset[1], offset[0]) == pytest.approx(heading, abs=1e-9)
    assert world.motion.behaviour in STATION_BEHAVIOURS


def test_station_behaviours_leave_follow_and_its_default_unchanged():
    assert make_scenario("station").diver.behaviours == BEHAVIOURS  # Follow-v0's diver is the swimming one
    assert make_scenario("default").station.behaviours == STATION_BEHAVIOURS
    env = make(scenario="medium", station__behaviours="hover")
    env.reset(seed=0)
    assert env.unwrapped.world.motion.behaviour == "hover"
    assert env.unwrapped.scenario.diver.behaviours == BEHAVIOURS


def test_a_swim_away_is_followed_by_a_swim_back_to_the_station():
    kinematics = DiverKinematics(DiverBody.from_height(1.75))
    config = MotionConfig(behaviours=("swim_away", "swim_back"), mean_behaviour_duration_s=10.0)
    for seed in range(3):
        motion = DiverMotion(kinematics, config, np.random.default_rng(seed))
        motion.reset(np.array([0.0, 0.0, -10.0]), 0.0)
        while motion.behaviour != "swim_away":
            motion.step(0.1)
        farthest, sequence = 0.0, []
        while len(sequence) < 2 or sequence[-1] == "swim_back":  # through one away-and-back excursion
            qpos = motion.step(0.1)
            if not sequence or sequence[-1] != motion.behaviour:
                sequence.append(motion.behaviour)
            distance = math.hypot(qpos[0], qpos[1])
            farthest = max(farthest, distance) if motion.behaviour == "swim_away" else farthest
        assert sequence[:2] == ["swim_away", "swim_back"], sequence
        assert farthest > 1.0 and distance < 0.35, (seed, farthest, distance)  # back within the station radius


@pytest.mark.parametrize(("scenario", "bound_m"), [("station", 0.35), ("current", 0.4)])
def test_scripted_station_keeper_holds_the_pose_in_oracle_mode(scenario, bound_m):
    env = make(scenario=scenario, episode__duration_s=40.0)
    policy = ScriptedStationKeeper.from_scenario(env.unwrapped.scenario)
    episodes = [run_episode(env, policy, seed) for seed in (0, 1)]
    assert all(e.ending == "time_limit" for e in episodes)
    summary = summarise(episodes)
    assert summary["position_error_rms_m"] < bound_m, summary
    assert summary["heading_error_mean_deg"] < 10.0 and summary["in_view_fraction"] > 0.95
    assert summary["collisions"] == 0


def test_a_controller_without_the_diver_heading_fails_the_hold():
    """The bound above is one a controller that ignores where the diver faces would miss."""
    env = make(episode__duration_s=40.0)
    policy = ScriptedStationKeeper.from_scenario(env.unwrapped.scenario)
    policy.bearing_rad += math.pi  # holds the pose behind the diver instead
    summary = summarise([run_episode(env, policy, 0)])
    assert summary["position_error_rms_m"] > 2.0


def test_reset_and_construction_validate_their_input():
    env = make()
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(seed=0, options={"distance": 2.0})
    with pytest.raises(ValueError, match=r"station\.distance_m"):
        make(station__distance_m=0.2)
    with pytest.raises(ValueError, match=r"station\.vertical_offset_m"):
        make(station__distance_m=2.0, station__vertical_offset_m=2.5)
    with pytest.raises(ValueError, match=r"station\.behaviours"):
        make(station__behaviours="moonwalk")
    with pytest.raises(ValueError, match="distance_m"):
        ScriptedStationKeeper(distance_m=-1.0)
    with pytest.raises(ValueError, match="vertical_offset_m"):
        ScriptedStationKeeper(distance_m=2.0, vertical_offset_m=3.0)


@pytest.mark.slow  # matplotlib and the policy loaders' imports
def test_eval_task_station_smoke(tmp_path):
    from diverfollow.eval import main

    out = tmp_path / "eval"
    assert main(["--task", "station", "--scenario", "current", "--episodes", "1", "--quiet", "--plots",
                 "--out", str(out), "--set", "episode.duration_s=3"]) == 0  # fmt: skip
    import json

    report = json.loads((out / "report.json").read_text())
    summary = report["summary"]
    for key in ("position_error_rms_m", "position_error_p95_m", "heading_error_mean_deg", "in_view_fraction",
                "collisions"):  # fmt: skip
        assert key in summary, key
    assert report["episodes"][0]["steps"] == 30
    assert (out / "errors.png").exists()


def test_each_task_has_its_scripted_controller_and_its_registered_env() -> None:
    from diverfollow import TASK_ENV_IDS, TASKS
    from diverfollow.policies import scripted_policy
    from diverfollow.policies.scripted import ScriptedFollower

    scenario = make_scenario("station")
    assert TASKS == ("follow", "station") and all(TASK_ENV_IDS[task] in gym.registry for task in TASKS)
    assert isinstance(scripted_policy("follow", scenario), ScriptedFollower)
    assert isinstance(scripted_policy("station", scenario), ScriptedStationKeeper)
    with pytest.raises(ValueError, match="task must be 'follow' or 'station', got 'hover'"):
        scripted_policy("hover", scenario)


class _HeadingFlipped:
    """The station keeper fed the diver's orientation turned 180° about the vertical: his front taken for his back."""

    def __init__(self, keeper: ScriptedStationKeeper) -> None:
        self.keeper = keeper

    def reset(self) -> None:
        self.keeper.reset()

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        flipped = np.array(observation, dtype=np.float32)
        flipped[3:9] *= np.array([-1.0, -1.0, 1.0, -1.0, -1.0, 1.0], dtype=np.float32)  # R_z(π) @ the two columns
        return self.keeper(flipped)


class _NearestApproach:
    def __init__(self) -> None:
        self.metres = math.inf

    def add(self, env, info) -> None:  # a rollout FrameSink
        self.metres = min(self.metres, float(np.linalg.norm(info["true_diver_position_camera"])))


def test_a_heading_taken_180_degrees_wrong_leads_around_the_diver_not_into_him():
    """The goal hangs on the estimated heading: flipped, it lies behind the diver. The keep-out barrier must
    keep the camera off him while the keeper goes for it; without it (a closing speed allowed that no vehicle
    reaches) the AUV hits him."""
    env = make(episode__duration_s=20.0)
    scenario = env.unwrapped.scenario
    nearest = _NearestApproach()
    episode = run_episode(env, _HeadingFlipped(ScriptedStationKeeper.from_scenario(scenario)), 0, nearest)
    assert episode.ending == "time_limit" and nearest.metres > 1.0, (episode.ending, nearest.metres)
    unguarded = ScriptedStationKeeper.from_scenario(scenario, StationGains(keep_out_m=0.0, keep_out_gain=1e9))
    assert run_episode(env, _HeadingFlipped(unguarded), 0).ending == "collision:diver"
    with pytest.raises(ValueError, match="gains.keep_out_gain must be a positive rate"):
        ScriptedStationKeeper.from_scenario(scenario, StationGains(keep_out_gain=0.0))
