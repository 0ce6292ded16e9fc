"""Scenario presets, overrides and their validation messages."""

import numpy as np
import pytest

from diverfollow.config import PRESET_NAMES, RANGE_BANDS_M, all_keys, make_scenario, parse_set_args
from diverfollow.skeleton import SPINE
from diverfollow.world.world import World

REQUIRED_KEYS = ("diver.height_m", "diver.speed_mps", "camera.fovy_deg", "camera.width", "camera.height",
                 "water.turbidity", "current.speed_mps", "follow.standoff_m")


def test_required_keys_and_presets_exist():
    assert set(REQUIRED_KEYS) <= set(all_keys())
    assert {"default", "close", "medium", "long", "turbid", "current"} <= set(PRESET_NAMES)
    for name in PRESET_NAMES:
        assert make_scenario(name).name == name


@pytest.mark.parametrize("band", ["close", "medium", "long"])
def test_range_presets_sit_in_the_paper_bands(band):
    lo, hi = RANGE_BANDS_M[band]
    assert lo < make_scenario(band).follow.standoff_m < hi


def test_overrides_from_cli_strings_and_python_values():
    overrides = parse_set_args(["diver.height_m=1.8", "camera.width=320", "diver.behaviours=swim,turn"])
    s = make_scenario("medium", overrides)
    assert s.diver.height_m == 1.8 and s.camera.width == 320 and s.diver.behaviours == ("swim", "turn")
    assert s.follow.standoff_m == make_scenario("medium").follow.standoff_m
    assert make_scenario("default", {"current.speed_mps": 0.5}).current.speed_mps == 0.5


@pytest.mark.parametrize(("overrides", "message"), [
    ({"diver.height_m": 2.3}, r"diver.height_m must be in \[1.55, 1.95\], got 2.3"),
    ({"camera.width": 12.5}, r"camera.width must be int in \[64, 1920\], got 12.5"),
    ({"water.turbidity": "murky"}, r"water.turbidity must be float in \[0, 1\], got 'murky'"),
    ({"water.jerlov_type": "XX"}, r"water.jerlov_type must be str one of"),
    ({"diver.behaviours": "swim,fly"}, r"diver.behaviours must be tuple one of"),
    ({"follow.standoff_m": float("nan")}, r"follow.standoff_m must be float"),
])
def test_bad_values_name_key_value_and_range(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_scenario("default", overrides)


def test_unknown_keys_and_bad_syntax():
    with pytest.raises(KeyError, match="unknown scenario key 'diver.weight'"):
        make_scenario("default", {"diver.weight": 80})
    with pytest.raises(ValueError, match="scenario must be one of"):
        make_scenario("deep")
    with pytest.raises(ValueError, match="--set expects key=value"):
        parse_set_args(["diver.height_m"])


def test_cross_field_consistency():
    with pytest.raises(ValueError, match="diver.depth_min_m"):
        make_scenario("default", {"diver.depth_min_m": 25.0})
    with pytest.raises(ValueError, match="physics_hz"):
        make_scenario("default", {"episode.control_hz": 7.0})


@pytest.mark.parametrize(("overrides", "message"), [
    ({"diver.behaviour_duration_s": 1.5}, r"diver.behaviour_duration_s must be in \[2, 3600\], got 1.5"),
    ({"diver.depth_min_m": 10.0, "diver.depth_max_m": 11.5},
     r"diver.depth_max_m \(11.5\) must be at least 2 m deeper than diver.depth_min_m \(10\)"),
    ({"diver.speed_mps": 1.2}, r"diver.speed_mps must be in \[0, 1\], got 1.2"),
])
def test_motion_bounds_fail_at_config_time_naming_the_real_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_scenario("default", overrides)


@pytest.mark.parametrize("overrides", [
    {"diver.behaviour_duration_s": 2.0, "diver.speed_mps": 1.0},
    {"diver.behaviour_duration_s": 3600.0, "diver.speed_mps": 0.0},
    {"diver.depth_min_m": 10.0, "diver.depth_max_m": 12.0},
])
def test_every_scenario_at_the_motion_bounds_builds_a_diver_motion(overrides):
    """The config's bounds are MotionConfig's: a scenario that passes resets a world, no later error."""
    scenario = make_scenario("default", overrides)
    world = World(scenario)
    world.reset(np.random.default_rng(0))
    world.step(np.zeros(4))
    depth = -world.diver_joints_world()[SPINE, 2]
    assert scenario.diver.depth_min_m <= depth <= scenario.diver.depth_max_m
