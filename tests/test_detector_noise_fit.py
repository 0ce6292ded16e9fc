"""Promises of the detector-noise calibration: the fit recovers a model from data that model made,
the fitted model's JSON round-trips and refuses bad files naming the field, and the
calibration command runs on a tiny budget and writes the model and its card."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from diverfollow.perception.detector_error_bank import DetectorErrorBank
from diverfollow.perception.detector_noise import DETECTOR_NOISE_FORMAT, DetectorNoiseModel, calibrated_detector_noise
from diverfollow.perception.detector_noise_fit import (
    DetectorErrorFrames,
    error_statistics,
    fit_detector_noise,
    simulate_detections,
)

IMAGE = (640, 480)
#: A frontal 2D pose as fractions of body height (x right, y down), Human3.6M order.
TEMPLATE = np.array([
    (0.0, 0.47), (-0.095, 0.47), (-0.1, 0.715), (-0.1, 0.96), (0.095, 0.47), (0.1, 0.715), (0.1, 0.96),
    (0.0, 0.33), (0.0, 0.18), (0.0, 0.07), (0.13, 0.18), (0.2, 0.35), (0.25, 0.48), (-0.13, 0.18), (-0.2, 0.35),
    (-0.25, 0.48),
])  # fmt: skip
TRUTH = DetectorNoiseModel(
    sigma0_px=1.5, sigma_limb_fraction=0.03,
    joint_sigma_factors=(1.0, 0.8, 1.2, 1.6, 0.8, 1.2, 1.6, 0.9, 0.9, 1.1, 1.0, 1.3, 1.7, 1.0, 1.3, 1.7),
    ar_coefficient=0.7, swap_probability=0.0, outlier_probability=0.02, outlier_radius_limbs=1.5,
    outlier_persistence=0.6, outlier_inward_limbs=0.4,
    dropout_probability=0.03, occluded_sigma_factor=2.0, occluded_dropout_probability=0.3,
    pair_swap_probability=(0.06, 0.3, 0.3, 0.05, 0.2, 0.25), pair_swap_persistence=(0.3, 0.75, 0.75, 0.3, 0.8, 0.7),
    pair_collapse_probability=(0.0, 0.2, 0.4, 0.0, 0.1, 0.3), pair_collapse_persistence=(0.0, 0.8, 0.85, 0.0, 0.6, 0.7),
    bone_bias_limbs=(-0.08, -0.06, 0.0, 0.0, -0.06, 0.0, 0.0, 0.0, 0.03, 0.0, -0.05, -0.05, -0.03, 0.0, -0.04, 0.02),
    pair_swap_roll_factors=(0.4, 1.2, 1.6, 0.8), pair_collapse_roll_factors=(0.2, 1.4, 1.6, 0.8),
    outlier_roll_factors=(0.5, 1.0, 1.5, 1.0),
)  # fmt: skip
#: Each track's roll in the image (deg), one per view bin in turn: the bins get equal shares of the frames.
ROLLS = (0.0, 45.0, 75.0, 135.0)


def _generated(model: DetectorNoiseModel, tracks: int = 24, frames: int = 250, seed: int = 0) -> DetectorErrorFrames:
    """Tracks of a drifting diver 100-440 px tall (sizes L ≈ 20-90 px), each with its own occluded joints and
    turned in the image by its :data:`ROLLS` angle about the body's middle."""
    rng = np.random.default_rng(seed)
    parts = []
    for track in range(tracks):
        height = rng.uniform(100.0, 440.0)
        drift = rng.normal(0.0, 0.5, (frames, 1, 2)).cumsum(axis=0)
        a = np.radians(ROLLS[track % len(ROLLS)])
        turn = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        true = (TEMPLATE - [0.0, 0.5]) @ turn.T * height + np.array([320.0, 20.0 + 0.5 * height]) + drift
        # Occlusion persists over a track, as it does on video (flags that flip every frame
        # would mix the occluded and visible spreads through the AR(1) jitter).
        occluded = np.broadcast_to(rng.random(16) < 0.15, (frames, 16)).copy()
        detected = model.apply(true, rng, IMAGE, occluded)
        parts.append(DetectorErrorFrames(
            true, np.ones((frames, 16), dtype=bool), occluded, detected, np.isfinite(detected[..., 0]).astype(float),
            np.ones(frames, dtype=bool), np.full(frames, 5.0), np.full(frames, "II"), np.full(frames, track), IMAGE,
        ))  # fmt: skip
    return DetectorErrorFrames.concatenate(parts)


def test_fit_recovers_the_model_that_made_the_data() -> None:
    frames = _generated(TRUTH)
    fit = fit_detector_noise(frames)
    model = fit.model
    assert not fit.proportional
    # The factors are normalised to mean 1; σ₀ and f carry the scale.
    scale = float(np.mean(TRUTH.joint_sigma_factors))
    np.testing.assert_allclose(model.joint_sigma_factors, np.array(TRUTH.joint_sigma_factors) / scale, rtol=0.05)
    assert model.sigma0_px == pytest.approx(TRUTH.sigma0_px * scale, rel=0.1)
    assert model.sigma_limb_fraction == pytest.approx(TRUTH.sigma_limb_fraction * scale, rel=0.06)
    np.testing.assert_allclose(model.sigma_px(frames.true_px[::250]), TRUTH.sigma_px(frames.true_px[::250]), rtol=0.06)
    assert model.ar_coefficient == pytest.approx(0.7, abs=0.03)
    assert model.swap_probability == 0.0  # the pairs carry the swaps
    # A swap shows only where its pair is not collapsed (the ankles: 60 % of the frames, 36 % in view bin 2), and
    # the fit finds the ankles' and wrists' swaps 0.02-0.05 short on turned divers (0.273 and 0.236 of 0.3 and 0.25
    # with 96 tracks and no view factors; 0.253 and 0.224 with them): 3 sigma and that bias.
    np.testing.assert_allclose(model.pair_swap_probability, TRUTH.pair_swap_probability, atol=0.065)
    np.testing.assert_allclose(model.pair_swap_persistence, TRUTH.pair_swap_persistence, atol=0.08)
    np.testing.assert_allclose(model.pair_collapse_probability, TRUTH.pair_collapse_probability, atol=0.04)
    # A chain never entered has no persistence to recover (persistent outliers that land on the other hip make a
    # few collapses of the hips' pair, which the truth has none of).
    entered = np.array(TRUTH.pair_collapse_probability) > 0
    np.testing.assert_allclose(np.array(model.pair_collapse_persistence)[entered],
                               np.array(TRUTH.pair_collapse_persistence)[entered], atol=0.08)  # fmt: skip
    assert model.outlier_probability == pytest.approx(0.02, abs=0.005)  # pair errors it misses count as outliers
    assert model.outlier_radius_limbs == pytest.approx(1.5, rel=0.06)
    assert model.outlier_persistence == pytest.approx(0.6, abs=0.05)
    assert model.outlier_inward_limbs == pytest.approx(0.4, abs=0.05)
    assert model.dropout_probability == pytest.approx(0.03, abs=0.004)
    assert model.occluded_sigma_factor == pytest.approx(2.0, rel=0.06)
    assert model.occluded_dropout_probability == pytest.approx(0.3, abs=0.03)
    np.testing.assert_allclose(model.bone_bias_limbs, TRUTH.bone_bias_limbs, atol=0.01)
    np.testing.assert_array_equal(np.bincount(model.roll_bins(frames.true_px)), [1500] * 4)
    np.testing.assert_allclose(model.pair_swap_roll_factors, TRUTH.pair_swap_roll_factors, atol=0.12)
    np.testing.assert_allclose(model.pair_collapse_roll_factors, TRUTH.pair_collapse_roll_factors, atol=0.1)
    np.testing.assert_allclose(model.outlier_roll_factors, TRUTH.outlier_roll_factors, atol=0.15)
    np.testing.assert_allclose(model.outlier_joint_factors, 1.0, atol=0.6)  # 0.02 of 6000 frames: a few dozen runs

    assert fit.counts["frames"] == fit.counts["detected_frames"] == 6000
    # The check the card prints: the fitted model reproduces the measured errors.
    measured = error_statistics(frames)
    simulated = error_statistics(simulate_detections(model, frames, np.random.default_rng(1)), simulated=True)
    assert simulated.median_px == pytest.approx(measured.median_px, rel=0.05)
    assert simulated.p90_px == pytest.approx(measured.p90_px, rel=0.05)
    assert simulated.missing_rate == pytest.approx(measured.missing_rate, abs=0.005)


def test_fit_recovers_each_joints_outlier_share() -> None:
    """Step 4's per-joint factors, with outliers common enough (0.08, short runs) to be counted per joint."""
    joints = (0.5, 1.0, 1.0, 1.5, 1.0, 1.0, 1.5, 0.5, 0.5, 1.0, 1.0, 1.0, 1.5, 1.0, 1.0, 1.5)  # mean 1
    truth = dataclasses.replace(DetectorNoiseModel(), outlier_probability=0.08, outlier_persistence=0.3,
                                outlier_radius_limbs=1.5, outlier_roll_factors=(0.5, 1.0, 1.5, 1.0),
                                outlier_joint_factors=joints)  # fmt: skip
    model = fit_detector_noise(_generated(truth)).model
    assert model.outlier_probability == pytest.approx(0.08, abs=0.01)
    np.testing.assert_allclose(model.outlier_joint_factors, joints, atol=0.2)
    np.testing.assert_allclose(model.outlier_roll_factors, truth.outlier_roll_factors, atol=0.12)


def test_fit_without_noise_and_without_data() -> None:
    frames = _generated(DetectorNoiseModel.noiseless(), tracks=3, frames=40)
    fit = fit_detector_noise(frames)
    assert fit.model.sigma0_px == pytest.approx(0.0, abs=1e-9)
    assert fit.model.sigma_limb_fraction == pytest.approx(0.0, abs=1e-9)
    assert fit.model.swap_probability == fit.model.outlier_probability == fit.model.dropout_probability == 0.0
    # Frames without a detection are not joint dropouts: the detector did not run.
    blank = dataclasses.replace(frames, detected_px=np.full_like(frames.detected_px, np.nan),
                                detector_ran=np.zeros(len(frames), dtype=bool))  # fmt: skip
    with pytest.raises(ValueError, match="needs >= 10 frames with a detection .* got 0 frames"):
        fit_detector_noise(blank)
    assert error_statistics(blank).no_detection_rate == 1.0
    with pytest.raises(ValueError, match=r"DetectorErrorFrames.range_m must have shape \(120,\)"):
        dataclasses.replace(frames, range_m=np.zeros(3))


def test_json_round_trip_and_validation(tmp_path: Path) -> None:
    path = tmp_path / "noise.json"
    TRUTH.save(path, source={"command": "test"})
    assert DetectorNoiseModel.load(path) == TRUTH
    payload = json.loads(path.read_text())
    assert payload["format"] == DETECTOR_NOISE_FORMAT and payload["source"] == {"command": "test"}

    def write(model: object, **top: object) -> Path:
        bad = tmp_path / f"bad_{len(list(tmp_path.iterdir()))}.json"
        bad.write_text(json.dumps({**payload, "model": model, **top}))
        return bad

    good = payload["model"]
    cases = [
        (write(good, format="other/1"), f"expected format '{DETECTOR_NOISE_FORMAT}', found 'other/1'"),
        (write({k: v for k, v in good.items() if k != "ar_coefficient"}), r"fields missing \['ar_coefficient'\]"),
        (write({**good, "jitter": 1.0}), r"unknown \['jitter'\]"),
        (write({**good, "swap_probability": 1.5}), "swap_probability must be a probability in \\[0, 1\\], got 1.5"),
        (write({**good, "sigma0_px": "2"}), "sigma0_px must be a number, got '2'"),
        (write({**good, "dropout_probability": True}), "dropout_probability must be a number, got True"),
        (write({**good, "joint_sigma_factors": [1.0] * 15}), "joint_sigma_factors must be 16 values"),
        (write({**good, "pair_swap_probability": [0.1] * 5}), "pair_swap_probability must be 6 values in"),
        (write({**good, "pair_swap_persistence": "high"}), "pair_swap_persistence must be a list of 6 numbers"),
        (write({**good, "pair_swap_probability": [0.9] * 6, "pair_swap_persistence": [0.5] * 6}),
         "pair_swap: pair 0 .* cannot be in that state in a share 0.9 of the frames staying with probability 0.5"),
        (write({**good, "bone_bias_limbs": [0.0] * 15 + [1.5]}), r"bone_bias_limbs must be 16 values in \[-1, 1\]"),
        (write([1, 2]), "'model' must be an object"),
    ]
    for bad, message in cases:
        with pytest.raises(ValueError, match=message):
            DetectorNoiseModel.load(bad)
    path.write_text("{")
    with pytest.raises(ValueError, match="not a readable JSON file"):
        DetectorNoiseModel.load(path)
    with pytest.raises(ValueError, match="no such file"):
        DetectorNoiseModel.load(tmp_path / "absent.json")


def test_synthetic_mode_loads_a_fitted_model(tmp_path: Path) -> None:
    from diverfollow.envs.perception_modes import SyntheticPerception

    path = tmp_path / "noise.json"
    TRUTH.save(path)
    assert SyntheticPerception(detector_noise=path).detector_noise == TRUTH
    assert SyntheticPerception(detector_noise=str(path)).detector_noise == TRUTH
    with pytest.raises(ValueError, match="absent.json'.*no such file"):
        SyntheticPerception(detector_noise=tmp_path / "absent.json")
    with pytest.raises(FileNotFoundError, match="no calibrated detector-noise model at .*absent.json: fit one with "
                                                "python -m diverfollow.calibrate_detector, or set "
                                                "perception.detector_noise=keys"):  # fmt: skip
        calibrated_detector_noise(tmp_path / "absent.json")
    from diverfollow import eval as evaluate

    with pytest.raises(SystemExit, match="--detector-noise applies to --perception synthetic only"):
        evaluate.main(["--perception", "oracle", "--detector-noise", str(path), "--out", str(tmp_path / "run")])
    with pytest.raises(SystemExit, match="error: detector noise model .*absent.json'.*no such file"):
        evaluate.main(["--perception", "synthetic", "--detector-noise", str(tmp_path / "absent.json"),
                       "--out", str(tmp_path / "run")])  # fmt: skip


@pytest.mark.gl
@pytest.mark.slow
def test_calibrate_command_on_a_tiny_budget(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from test_full_mode import _tiny_weights

    from diverfollow import calibrate_detector

    detector, localiser = _tiny_weights(tmp_path)
    out = tmp_path / "model" / "detector_noise.json"
    records = tmp_path / "records.npz"
    argv = ["--scenario", "medium", "--station-scenario", "station", "--episodes", "1", "--set",
            "episode.duration_s=3", "--out", str(out), "--detector-weights", str(detector), "--localiser-weights",
            str(localiser), "--records", str(records), "--threads", "1", "--quiet"]  # fmt: skip
    assert calibrate_detector.main(argv) == 0
    model = DetectorNoiseModel.load(out)  # an untrained detector: large errors, but a valid model
    source = json.loads(out.read_text())["source"]
    # 31 camera frames of 3 s at 10 Hz, of a follow episode and of a station-keeping one, two tracks
    assert source["detector_weights"] == "detector_tiny.pt" and source["counts"]["frames"] == 62
    assert source["scenarios"] == ["medium"] and source["station_scenarios"] == ["station"]
    text = out.with_suffix(".md").read_text()
    assert "detector_tiny.pt" in text and "## Check: measured / simulated" in text and "range medium" in text
    assert "the scripted follower on scenarios medium, the scripted station keeper (StationKeep-v0) on station" in text
    assert f"{model.ar_coefficient:.4g}" in text
    with np.load(records) as saved:
        assert saved["true_px"].shape == (62, 16, 2) and np.array_equal(np.unique(saved["track"]), [0, 1])
    assert "detector-noise model:" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--out must name a .json file"):
        calibrate_detector.main(["--out", str(tmp_path / "x.txt")])
    # A refit from the records: the same model; the recording's options are checked, a damaged file refused.
    again = tmp_path / "again.json"
    refit = ["--scenario", "medium", "--episodes", "1", "--set", "episode.duration_s=3", "--station-scenario",
             "station", "--out", str(again), "--detector-weights", str(detector), "--localiser-weights",
             str(localiser), "--from-records", str(records), "--quiet"]  # fmt: skip
    bank = tmp_path / "bank" / "detector_error_bank.npz"
    assert calibrate_detector.main([*refit, "--bank", str(bank)]) == 0
    assert json.loads(again.read_text())["model"] == json.loads(out.read_text())["model"]
    replayed = DetectorErrorBank.load(bank)  # the frames with a detection, each error in units of the size
    with np.load(records) as saved:
        assert len(replayed) == int(saved["detector_ran"].sum()) > 0
    assert "detector_tiny.pt" in replayed.source and "## View cells" in bank.with_suffix(".md").read_text()
    with pytest.raises(SystemExit, match="--bank must name an .npz file"):
        calibrate_detector.main([*refit, "--bank", str(tmp_path / "bank.json")])
    # The eval replays a recorded bank over a fitted model (synthetic only; an unusable bank named).
    from diverfollow import eval as evaluate

    run = tmp_path / "run"
    assert evaluate.main(["--perception", "synthetic", "--detector-bank", str(bank), "--detector-noise", str(again),
                          "--episodes", "1", "--set", "episode.duration_s=10", "--out", str(run), "--quiet"]) == 0
    report = json.loads((run / "report.json").read_text())
    assert report["options"]["detector_bank"] == str(bank) and report["summary"]["perception"]["frames"] > 0
    assert evaluate.main(["--perception", "synthetic", "--episodes", "1", "--set", "episode.duration_s=10",
                          "--out", str(tmp_path / "run_shipped"), "--quiet"]) == 0  # fmt: skip
    shipped = json.loads((tmp_path / "run_shipped" / "report.json").read_text())
    # the untrained detector's errors, replayed, leave the pose solver fewer frames than the shipped detector's
    assert report["summary"]["perception"]["coverage"] < shipped["summary"]["perception"]["coverage"]
    with pytest.raises(SystemExit, match="--detector-bank applies to --perception synthetic only"):
        evaluate.main(["--perception", "noise", "--detector-bank", str(bank), "--out", str(tmp_path / "r2")])
    with pytest.raises(SystemExit, match="detector error bank .*records.npz' is unusable"):
        evaluate.main(["--perception", "synthetic", "--detector-bank", str(records), "--out", str(tmp_path / "r3")])
    assert "frames read from the records `records.npz`" in again.with_suffix(".md").read_text()
    # The detector's flip test (the scenario's perception.detector_flip_test) is recorded, carded and checked.
    assert "flip test off (`perception.detector_flip_test`)" in text and source["detector_flip_test"] == "off"
    assert "flip test off" in again.with_suffix(".md").read_text()
    with pytest.raises(SystemExit, match=r"recorded with other options \(episodes: records 1, options 2"):
        calibrate_detector.main([*refit[:3], "2", *refit[4:]])
    with pytest.raises(SystemExit, match=r"detector_flip_test: records 'off', options 'on'"):
        calibrate_detector.main([*refit, "--set", "perception.detector_flip_test=on"])
    with pytest.raises(SystemExit, match=r"station_scenarios: records \['station'\], options \[\]"):
        calibrate_detector.main([*refit[:6], *refit[8:]])
    with pytest.raises(SystemExit, match="--station-scenario must be presets from .*got 'atlantis'"):
        calibrate_detector.main([*refit[:7], "atlantis", *refit[8:]])
    damaged = tmp_path / "damaged.npz"
    damaged.write_bytes(records.read_bytes()[:500])
    with pytest.raises(SystemExit, match="--from-records .*damaged.npz.*: not a readable .npz file"):
        calibrate_detector.main([*refit[:-2], str(damaged), "--quiet"])
    with pytest.raises(SystemExit, match="--from-records and --records exclude each other"):
        calibrate_detector.main([*refit, "--records", str(tmp_path / "r.npz")])
