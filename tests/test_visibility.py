"""The water's visibility range limits what the oracle, noise and synthetic modes can see."""

import math

import gymnasium as gym
import numpy as np
import pytest

import diverfollow  # noqa: F401
from diverfollow.config import WaterConfig, make_scenario, with_overrides
from diverfollow.envs.perception_modes import MIN_VISIBLE_JOINTS, sees_diver
from diverfollow.world.optics import jerlov_water_type, turbid_optics, visibility_range_m
from diverfollow.world.water import UnderwaterImageModel, image_model_for
from diverfollow.world.world import World

# Jerlov 9C at full turbidity: β^B = 0.48 · 5 = 2.4 /m in its clearest channel, so the diver
# vanishes at ln(50) / 2.4 ≈ 1.6 m, well inside the medium preset's follow standoff (5.26 m).
MURKY = {"water__jerlov_type": "9C", "water__turbidity": 1.0}


def rollout(mode: str, steps: int, **keys: object) -> tuple[gym.Env, list[dict]]:
    """``steps`` zero-command steps of Follow-v0 (medium) from seed 3, with the scenario ``keys``."""
    env = gym.make("diverfollow/Follow-v0", perception=mode, scenario="medium", **keys)
    env.reset(seed=3)
    infos = [env.step(np.zeros(4, dtype=np.float32))[4] for _ in range(steps)]
    return env, infos


@pytest.mark.parametrize(
    ("jerlov_type", "turbidity", "threshold"),
    [("II", 0.2, 0.02), ("I", 0.0, 0.02), ("3C", 0.5, 0.05), ("9C", 1.0, 0.1)],
)
def test_one_visibility_range_for_the_world_and_the_image_model(
    jerlov_type: str, turbidity: float, threshold: float
) -> None:
    water = WaterConfig(jerlov_type=jerlov_type, turbidity=turbidity)
    scenario = with_overrides(make_scenario("medium"), {"water.jerlov_type": jerlov_type, "water.turbidity": turbidity})
    world = World(scenario)
    model = UnderwaterImageModel(jerlov_water_type(jerlov_type), world.intrinsics, turbidity=turbidity)
    assert visibility_range_m(water, threshold) == model.visibility_range_m(threshold)
    assert world.visibility_range_m == model.visibility_range_m()
    assert world.visibility_range_m == image_model_for(scenario.water, world.intrinsics).visibility_range_m()
    optics = turbid_optics(jerlov_water_type(jerlov_type), turbidity)
    assert visibility_range_m(optics) == pytest.approx(math.log(50.0) / min(optics.beta_backscatter), rel=1e-12)
    with pytest.raises(ValueError, match="contrast_threshold must be in"):
        visibility_range_m(water, 0.0)


def test_within_visibility_is_the_camera_to_spine_range() -> None:
    world = World(make_scenario("turbid"))
    world.reset(np.random.default_rng(0))
    for _ in range(20):
        world.step(np.zeros(4))
        distance = float(np.linalg.norm(world.diver_pose_camera().translation))
        assert world.diver_within_visibility() == (distance <= world.visibility_range_m)
    world.visibility_range_m = 0.5 * distance  # the same diver, now beyond the water's reach
    assert not world.diver_within_visibility() and not sees_diver(world)
    assert int(np.count_nonzero(world.diver_projection().in_image)) >= MIN_VISIBLE_JOINTS


@pytest.mark.parametrize("mode", ["oracle", "noise", "synthetic"])
def test_a_diver_beyond_visibility_is_not_seen_and_within_it_is(mode: str) -> None:
    clear_env, clear = rollout(mode, 12)
    murky_env, murky = rollout(mode, 12, **MURKY)
    world = murky_env.unwrapped.world
    # The water changes no draw of the world: the same diver in the same place, in the image.
    assert np.array_equal(world.diver_joints_world(), clear_env.unwrapped.world.diver_joints_world())
    assert np.count_nonzero(world.diver_projection().in_image) >= MIN_VISIBLE_JOINTS
    assert np.linalg.norm(world.diver_pose_camera().translation) > world.visibility_range_m
    assert all(i["in_view"] for i in clear) and not any(i["in_view"] for i in murky)
    # In clear water the diver is seen (synthetic's replayed detector errors get a frame gated out now and then),
    # beyond the visibility range never.
    assert any(i["estimate_valid"] for i in clear[-4:]) and not any(i["estimate_valid"] for i in murky)
    assert murky[-1]["estimate_age_s"] == pytest.approx(murky[-1]["time_s"])  # nothing seen since the reset


def test_synthetic_draws_no_detector_noise_beyond_visibility() -> None:
    env, infos = rollout("synthetic", 1, **MURKY)
    perception = env.unwrapped.perception
    before = perception._noise.rng.bit_generator.state
    for _ in range(5):
        env.step(np.zeros(4, dtype=np.float32))
    assert perception._noise.rng.bit_generator.state == before
    assert perception.last_step.solution is None and perception.last_step.lifted is None  # no detection pushed
