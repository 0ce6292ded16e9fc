"""The noise mode's error model: fitting recovers known parameters, files round-trip, bad files fail clearly,
and coefficients outside physically plausible ranges are refused, so no model that loads can give a non-finite pose."""

import dataclasses
import json

import numpy as np
import pytest

from diverfollow.geometry import mat_from_euler, rotation_angle
from diverfollow.perception.error_model import (
    CHANNEL_LIMITS,
    DEFAULT_ERROR_MODEL,
    MAX_DEPTH_M,
    MIN_DEPTH_M,
    ChannelError,
    EpisodeErrors,
    PerceptionErrorModel,
    fit_error_model,
)

TRUE_MODEL = PerceptionErrorModel(
    position_m=ChannelError(
        (0.02, 0.0, 0.10), (0.01, 0.02, 0.08), (0.9, 0.85, 0.95),
        bias_slope=(0.005, -0.005, 0.01), std_slope=(0.01, 0.008, 0.03),
    ),
    rotation_rad=ChannelError((0.0, 0.02, 0.0), (0.08, 0.05, 0.12), (0.7, 0.6, 0.8), std_slope=(0.0, 0.0, 0.01)),
    velocity_mps=ChannelError((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.5, 0.5, 0.5), std_slope=(0.02, 0.02, 0.06)),
    miss_after_hit=0.05,
    hit_after_miss=0.4,
    camera_rate_hz=10.0,
)


def simulate(model, episodes=6, frames=2000, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        stream = model.stream(rng)
        depth = rng.uniform(2.0, 11.0)
        t = np.column_stack([rng.normal(0, 0.3, frames), rng.normal(0, 0.3, frames), np.full(frames, depth)])
        R = np.array([mat_from_euler(*rng.uniform(-np.pi, np.pi, 3)) for _ in range(frames)])
        v = rng.normal(0, 0.3, (frames, 3))
        draws = [stream(t[i], R[i], v[i]) for i in range(frames)]
        out.append(EpisodeErrors(
            t, R, v,
            np.array([d.position for d in draws]), np.array([d.rotation for d in draws]),
            np.array([d.velocity for d in draws]), np.array([d.measured for d in draws]),
        ))  # fmt: skip
    return out


def channel_at(channel, depth):
    """Bias and spread of an error channel at one depth."""
    bias = np.add(channel.bias, np.multiply(channel.bias_slope, depth))
    return bias, np.maximum(np.add(channel.std, np.multiply(channel.std_slope, depth)), 0.0)


@pytest.mark.slow
def test_fitting_recovers_the_parameters_of_simulated_errors():
    fitted = fit_error_model(simulate(TRUE_MODEL, episodes=12), camera_rate_hz=10.0)
    for name in ("position_m", "rotation_rad", "velocity_mps"):
        true, got = getattr(TRUE_MODEL, name), getattr(fitted, name)
        np.testing.assert_allclose(got.ar, true.ar, atol=0.06, err_msg=name)
        for depth in (3.0, 5.0, 10.0):  # bias and spread where the paper's bands lie
            true_bias, true_std = channel_at(true, depth)
            got_bias, got_std = channel_at(got, depth)
            np.testing.assert_allclose(got_std, true_std, rtol=0.2, atol=0.005, err_msg=f"{name} at {depth} m")
            np.testing.assert_allclose(got_bias, true_bias, atol=0.5 * max(true_std), err_msg=f"{name} at {depth} m")
    assert fitted.miss_after_hit == pytest.approx(0.05, abs=0.01)
    assert fitted.hit_after_miss == pytest.approx(0.4, abs=0.06)
    assert fitted.source["measured_frames"] > 10_000


def test_a_fit_at_one_depth_scales_translation_errors_with_depth():
    single = PerceptionErrorModel(**{**TRUE_MODEL.__dict__, "source": {}})
    rng = np.random.default_rng(4)
    episodes = []
    for _ in range(3):
        stream = single.stream(rng)
        t = np.column_stack([np.zeros(1500), np.zeros(1500), np.full(1500, 5.0)])
        R, v = np.tile(np.eye(3), (1500, 1, 1)), np.zeros((1500, 3))
        draws = [stream(t[i], R[i], v[i]) for i in range(1500)]
        episodes.append(EpisodeErrors(
            t, R, v, np.array([d.position for d in draws]), np.array([d.rotation for d in draws]),
            np.array([d.velocity for d in draws]), np.array([d.measured for d in draws]),
        ))  # fmt: skip
    fitted = fit_error_model(episodes, camera_rate_hz=10.0)
    assert fitted.position_m.bias == (0.0, 0.0, 0.0) and fitted.position_m.std == (0.0, 0.0, 0.0)
    assert fitted.rotation_rad.bias_slope == (0.0, 0.0, 0.0) and fitted.rotation_rad.std_slope == (0.0, 0.0, 0.0)
    _, true_std = channel_at(TRUE_MODEL.position_m, 5.0)
    _, got_std = channel_at(fitted.position_m, 5.0)
    np.testing.assert_allclose(got_std, true_std, rtol=0.2)


def test_errors_grow_with_depth_and_rotations_stay_rotations():
    near = simulate(TRUE_MODEL, episodes=1, frames=3000, seed=1)[0]
    stream = TRUE_MODEL.stream(np.random.default_rng(2))
    far_errors = []
    for _ in range(3000):
        d = stream(np.array([0.0, 0.0, 10.0]), np.eye(3), np.zeros(3))
        far_errors.append(d.position[2] - 10.0)
        assert np.allclose(d.rotation @ d.rotation.T, np.eye(3), atol=1e-9)
    near_stream = TRUE_MODEL.stream(np.random.default_rng(3))
    near_errors = [
        near_stream(np.array([0.0, 0.0, 2.0]), np.eye(3), np.zeros(3)).position[2] - 2.0 for _ in range(3000)
    ]
    _, far_std = channel_at(TRUE_MODEL.position_m, 10.0)
    _, near_std = channel_at(TRUE_MODEL.position_m, 2.0)
    assert np.std(far_errors) == pytest.approx(far_std[2], rel=0.2)
    assert np.std(near_errors) == pytest.approx(near_std[2], rel=0.2)
    assert np.std(far_errors) > 2.0 * np.std(near_errors)
    assert rotation_angle(near.est_rotation[0], near.true_rotation[0]) < 1.0


def test_files_round_trip_and_bad_files_fail_clearly(tmp_path):
    path = tmp_path / "model.json"
    TRUE_MODEL.save(path)
    assert PerceptionErrorModel.load(path) == TRUE_MODEL
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a readable JSON file"):
        PerceptionErrorModel.load(tmp_path / "junk.json")
    payload = json.loads(path.read_text())
    payload["format"] = "something/else"
    (tmp_path / "other.json").write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="expected format"):
        PerceptionErrorModel.load(tmp_path / "other.json")
    payload = json.loads(path.read_text())
    payload["rotation_rad"]["ar"] = [0.5, 1.5, 0.5]
    (tmp_path / "bad.json").write_text(json.dumps(payload))
    with pytest.raises(ValueError, match=r"bad.json': rotation_rad: error channel ar must be in \(-1, 1\)"):
        PerceptionErrorModel.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="no such file"):
        PerceptionErrorModel.load(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="at least 50 measured frames"):
        fit_error_model(simulate(TRUE_MODEL, episodes=1, frames=20), camera_rate_hz=10.0)


def test_the_shipped_model_loads_and_names_its_lifter():
    model = PerceptionErrorModel.load(DEFAULT_ERROR_MODEL)
    assert model.camera_rate_hz == 10.0
    assert model.source["lifter_weights"].endswith(".pt") and model.source["measured_frames"] >= 1000
    # Every channel of the shipped model lies well inside the plausible ranges.
    for name, (limit, _) in CHANNEL_LIMITS.items():
        for depth in (MIN_DEPTH_M, MAX_DEPTH_M):
            bias, std = channel_at(getattr(model, name), depth)
            assert np.abs(bias).max() < 0.5 * limit and std.max() < 0.5 * limit, (name, depth)


def with_channel(model, name, **fields):
    """``model`` with some fields of channel ``name`` replaced (validation runs again)."""
    return dataclasses.replace(model, **{name: dataclasses.replace(getattr(model, name), **fields)})


@pytest.mark.parametrize(
    ("name", "fields", "message"),
    [
        # The slope that once passed validation and made the env return NaN.
        (
            "position_m",
            {"bias_slope": (0.0, 0.0, 1e308)},
            r"position_m: .*bias \+ bias_slope·z of axis z must stay within ±30 m",
        ),
        ("position_m", {"std_slope": (2.0, 0.0, 0.0)}, r"position_m: .*std \+ std_slope·z of axis x .*reaching 60 m\)"),
        ("position_m", {"bias": (0.0, -31.0, 0.0)}, r"axis y must stay within ±30 m.*got bias -31\.0"),
        ("rotation_rad", {"std": (0.1, 3.5, 0.1)}, r"rotation_rad: .*within ±3\.14159 rad"),
        ("rotation_rad", {"bias_slope": (0.0, 0.0, 0.2)}, r"rotation_rad: .*bias_slope 0\.2 rad/m"),
        (
            "velocity_mps",
            {"std": (0.0, 0.0, 1.0), "std_slope": (0.0, 0.0, -0.5)},
            r"velocity_mps: .*within ±10 m/s.*reaching 14 m/s",
        ),
        ("velocity_mps", {"ar": (0.5, -1.0, 0.5)}, r"ar must be in \(-1, 1\)"),
        ("position_m", {"ar": (0.5, 0.5, 1.0)}, r"ar must be in \(-1, 1\)"),
        ("rotation_rad", {"bias": (0.0, float("nan"), 0.0)}, r"bias must be three finite numbers"),
    ],
)
def test_implausible_coefficients_are_refused_naming_field_value_and_range(name, fields, message):
    with pytest.raises(ValueError, match=message):
        with_channel(TRUE_MODEL, name, **fields)


def test_a_negative_lag1_correlation_is_a_valid_stationary_model():
    model = with_channel(TRUE_MODEL, "velocity_mps", ar=(-0.6, 0.0, 0.6))
    stream = model.stream(np.random.default_rng(5))
    errors = np.array([stream(np.array([0.0, 0.0, 5.0]), np.eye(3), np.zeros(3)).velocity for _ in range(4000)])
    lag1 = [np.corrcoef(errors[1:, a], errors[:-1, a])[0, 1] for a in range(3)]
    np.testing.assert_allclose(lag1, [-0.6, 0.0, 0.6], atol=0.05)
    _, std = channel_at(model.velocity_mps, 5.0)
    np.testing.assert_allclose(errors.std(axis=0), std, rtol=0.1)


def test_a_file_with_an_implausible_slope_fails_to_load_naming_the_file(tmp_path):
    path = tmp_path / "model.json"
    TRUE_MODEL.save(path)
    payload = json.loads(path.read_text())
    payload["position_m"]["bias_slope"] = [0.0, 0.0, 1e308]
    path.write_text(json.dumps(payload))
    with pytest.raises(ValueError, match=r"model.json.*position_m: .*bias_slope 1e\+308 m/m \(reaching inf m\)"):
        PerceptionErrorModel.load(path)
