"""The synthetic and noise perception modes in the Follow env."""

import itertools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import diverfollow  # noqa: F401
from diverfollow.config import make_scenario
from diverfollow.envs.perception_modes import NoisePerception, SyntheticPerception, scenario_detector_noise
from diverfollow.perception.detector_noise import CALIBRATED_DETECTOR_NOISE, DetectorNoiseModel
from diverfollow.perception.error_model import PerceptionErrorModel
from diverfollow.perception.kalman import FilterConfig
from diverfollow.policies.scripted import ScriptedFollower
from diverfollow.skeleton import bone_lengths


def make(perception, **kwargs):
    kwargs.setdefault("scenario", "medium")
    return gym.make("diverfollow/Follow-v0", perception=perception, **kwargs)


def follow(env, seed, steps):
    obs, info = env.reset(seed=seed)
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)
    policy.reset()
    infos = []
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        infos.append(info)
        if terminated or truncated:
            break
    return infos


@pytest.mark.parametrize("mode", ["synthetic", "noise"])
def test_check_env_passes_without_warnings(mode):
    env = make(mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("mode", ["synthetic", "noise"])
def test_seeded_rollouts_are_identical_and_pickle(mode):
    a, b = make(mode), make(mode)
    obs_a = [i["estimate_position_camera"] for i in follow(a, seed=4, steps=30)]
    obs_b = [i["estimate_position_camera"] for i in follow(b, seed=4, steps=30)]
    assert np.array_equal(np.array(obs_a), np.array(obs_b))
    clone = pickle.loads(pickle.dumps(a))
    step_a = a.step(np.zeros(4, dtype=np.float32))[0]
    step_b = clone.step(np.zeros(4, dtype=np.float32))[0]
    assert np.array_equal(step_a, step_b)


@pytest.mark.slow
def test_synthetic_estimates_track_the_diver_while_following():
    infos = follow(make("synthetic"), seed=0, steps=200)
    assert len(infos) == 200, infos[-1]
    fresh = [i for i in infos[50:] if i["estimate_valid"]]
    rte = np.array([i["estimate_position_error_m"] / np.linalg.norm(i["true_diver_position_camera"]) for i in fresh])
    angles = np.degrees([i["estimate_rotation_error_rad"] for i in fresh])
    # Steps 50-200 with a valid estimate, seeds 0-2: full 118 / 117 / 129, synthetic with the replayed detector
    # errors and the pose checks (the default) 75 / 109 / 140, without the checks 97 / 116 / 136, with the fitted
    # model 143 / 132 / 135; a broken chain gives none.
    assert len(fresh) > 0.4 * 150
    # The shipped 256-channel lifter measures 10 % RTE and 10° at medium range (README); a
    # frame or sign error in the chain gives metres and tens of degrees.
    assert np.median(rte) < 0.2 and np.median(angles) < 20.0


@pytest.mark.slow
def test_true_3d_shape_gives_the_floor_of_the_rest_of_the_stack():
    def median_rte(perception):
        infos = follow(make(perception), seed=0, steps=150)
        fresh = [i for i in infos[50:] if i["estimate_valid"]]
        return np.median(
            [i["estimate_position_error_m"] / np.linalg.norm(i["true_diver_position_camera"]) for i in fresh]
        )

    # Same detector noise (same seed), true 3D joints instead of the lifter's: the pose solver
    # then has the exact shape, so only pixel noise, PnP and the filter remain (~2 % at medium).
    floor = median_rte(SyntheticPerception(points_2d="detector", shape_3d="true"))
    assert floor < 0.05
    assert floor < median_rte(SyntheticPerception(points_2d="detector"))
    with pytest.raises(ValueError, match="shape_3d must be one of"):
        SyntheticPerception(shape_3d="perfect")


def test_synthetic_coasts_then_drops_a_diver_that_left_the_view():
    env = make("synthetic")
    env.reset(seed=2)
    for _ in range(10):
        env.step(np.zeros(4, dtype=np.float32))
    ages = []
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32))  # spin away
        ages.append(info["estimate_age_s"])
        if terminated:
            break
    assert not info["in_view"] and not info["estimate_valid"]
    assert ages[-1] > 1.0 and np.all(np.diff(ages[-5:]) > 0)


def test_a_lifter_at_another_camera_rate_is_refused_clearly(tmp_path):
    env = make(SyntheticPerception(), overrides={"camera.rate_hz": 5.0})
    with pytest.raises(ValueError, match="trained at 10 Hz but the camera runs at 5 Hz"):
        env.reset(seed=0)
    with pytest.raises(ValueError, match="no such file|not a file"):
        make(SyntheticPerception(weights=tmp_path / "missing.pt")).reset(seed=0)
    with pytest.raises(ValueError, match="fitted at 10 Hz but camera.rate_hz is 5"):
        make("noise", overrides={"camera.rate_hz": 5.0}).reset(seed=0)


def test_noise_errors_follow_the_fitted_model():
    perception = NoisePerception()
    model: PerceptionErrorModel = perception.model
    infos = follow(make(perception), seed=1, steps=400)
    measured = [i for i in infos if i["estimate_valid"]]
    coverage = len(measured) / len(infos)
    expected = model.hit_after_miss / (model.hit_after_miss + model.miss_after_hit)
    assert coverage == pytest.approx(expected, abs=0.1)
    # The fitted errors are slow (lag-1 near 1), so one episode's RMS is nearly one draw; the
    # AR innovations e_t − ρ·e_(t−1) are many independent draws of spread σ(z)·√(1 − ρ²).
    ch = model.position_m
    rho = ch.ar[2]
    rows = [(a, b) for a, b in itertools.pairwise(infos) if a["estimate_valid"] and b["estimate_valid"]]
    assert len(rows) > 200
    z = np.array([b["true_diver_position_camera"][2] for _, b in rows])
    e0, e1 = (np.array([r[k]["estimate_position_camera"][2] - r[k]["true_diver_position_camera"][2] for r in rows])
              for k in (0, 1))  # fmt: skip
    bias = ch.bias[2] + ch.bias_slope[2] * z
    std = np.maximum(ch.std[2] + ch.std_slope[2] * z, 0.0)
    innovation = e1 - rho * e0 - (1.0 - rho) * bias
    assert np.sqrt(np.mean(innovation**2)) == pytest.approx(np.sqrt(np.mean(std**2 * (1.0 - rho**2))), rel=0.3)


def test_scenario_filter_keys_default_to_the_filters_own_defaults():
    """The scenario's filter keys at their defaults build exactly FilterConfig() (the figures measured with it)."""
    env = make("synthetic")
    env.reset(seed=0)
    assert env.unwrapped.perception.pipeline.filter.config == FilterConfig()
    assert env.unwrapped.perception.pipeline.shape_refinement == "bones"


def test_scenario_perception_keys_reach_the_detector_and_filter():
    env = make("synthetic", overrides={"perception.detector_noise": "keys",
                                       "perception.detector_dropout_probability": 1.0, "follow.lost_timeout_s": 1.0,
                                       "perception.filter_accel_psd": 0.02, "perception.filter_gate_probability": 0.99,
                                       "perception.filter_depth_noise_per_m": 0.1,
                                       "perception.shape_refinement": "none"})  # fmt: skip
    env.reset(seed=0)
    pipeline = env.unwrapped.perception.pipeline
    assert pipeline.filter.config.position_accel_psd == 0.02
    assert pipeline.filter.config.gate_probability == 0.99
    assert pipeline.filter.config.translation_noise_per_m == (0.015, 0.010, 0.1)
    assert pipeline.shape_refinement == "none"
    np.testing.assert_allclose(pipeline.bone_lengths_m, bone_lengths(env.unwrapped.world.diver_joints_camera()))
    for _ in range(30):
        _, _, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert not info["estimate_valid"]  # the detector finds no joint: a flagged, not a fatal, state
        if terminated:
            break
    assert terminated and info["lost"] and info["in_view"]


def test_synthetic_replays_the_shipped_detectors_errors_unless_another_model_is_asked_for():
    """The default replays the shipped detector's recorded errors over the model fitted to them; ``calibrated``
    is that fitted model alone; ``keys`` builds the parametric one; a mix is refused."""
    from diverfollow.perception.detector_error_bank import DetectorErrorReplay, shipped_replay

    shipped = DetectorNoiseModel.load(CALIBRATED_DETECTOR_NOISE)
    env = make("synthetic")
    env.reset(seed=0)
    assert isinstance(env.unwrapped.perception._noise, DetectorErrorReplay)
    assert env.unwrapped.perception._noise.noise == shipped_replay() == scenario_detector_noise(make_scenario("medium"))
    assert shipped_replay().model == shipped and len(shipped_replay().bank) > 1000
    fitted = scenario_detector_noise(make_scenario("medium", {"perception.detector_noise": "calibrated"}))
    assert fitted == shipped
    assert any(shipped.bone_bias_limbs) and any(shipped.pair_collapse_probability)  # a fitted model, not defaults
    keys = scenario_detector_noise(make_scenario("medium", {"perception.detector_noise": "keys",
                                                             "perception.detector_jitter_px": 2.5}))  # fmt: skip
    assert keys == DetectorNoiseModel(sigma0_px=2.5)
    with pytest.raises(ValueError, match=r"perception.detector_jitter_px=2.5 set the parametric detector-noise model, "
                                         r"which perception.detector_noise='replay' does not use; set "
                                         r"perception.detector_noise=keys as well"):  # fmt: skip
        make_scenario("medium", {"perception.detector_jitter_px": 2.5})


def test_the_pipeline_takes_out_the_bias_of_the_model_that_stands_for_the_detector(tmp_path):
    """synthetic: its own noise model's bone bias (none for the keys model, none when switched off); full: the
    shipped calibration for the shipped detector only."""
    from test_full_mode import _tiny_weights

    from diverfollow.envs.perception_modes import FullPerception

    shipped = DetectorNoiseModel.load(CALIBRATED_DETECTOR_NOISE)
    env = make("synthetic")
    env.reset(seed=0)
    np.testing.assert_array_equal(env.unwrapped.perception.pipeline.bone_bias_limbs, shipped.bone_bias_limbs)
    for overrides in ({"perception.bone_bias_correction": "none"}, {"perception.detector_noise": "keys"}):
        env = gym.make("diverfollow/Follow-v0", perception="synthetic", scenario="medium", **{
            k.replace(".", "__"): v for k, v in overrides.items()})  # fmt: skip
        env.reset(seed=0)
        assert not np.any(env.unwrapped.perception.pipeline.bone_bias_limbs), overrides
    assert FullPerception().calibration == shipped
    detector, localiser = _tiny_weights(tmp_path)
    assert FullPerception(detector_weights=detector, localiser_weights=localiser).calibration is None
    with pytest.raises(ValueError, match="bone_bias_correction must be one of"):
        SyntheticPerception(bone_bias_correction="on")


@pytest.mark.parametrize("mode", ["synthetic", "full"])
def test_both_learned_modes_check_poses_unless_the_scenario_turns_it_off(mode):
    from diverfollow.perception.pipeline import DETECTION_RESIDUAL, SCALE_RANGE

    for value, expected in (("on", (DETECTION_RESIDUAL, SCALE_RANGE)), ("off", (None, None))):
        env = make(mode, scenario=make_scenario("medium", {"perception.pose_checks": value}))
        try:
            env.reset(seed=0)
            perception = env.unwrapped.perception
            pipeline = perception.pipeline if mode == "synthetic" else perception.full.pipeline
            assert (pipeline.max_detection_residual, pipeline.scale_range) == expected
        finally:
            env.close()
