"""The ``full`` perception mode: rendered frame → crop tracker / localiser → keypoint detector → pipeline.

The networks here are tiny and untrained (saved to tmp_path) or stand-ins that read the
world's true joints: these tests check the plumbing, determinism and robustness, not accuracy.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from numpy.typing import ArrayLike, NDArray

import diverfollow  # noqa: F401  (registers the environments)
from diverfollow import eval as evaluate
from diverfollow.envs.perception_modes import FullPerception
from diverfollow.perception import full_pipeline
from diverfollow.perception.detector_net import HeatmapNet
from diverfollow.perception.detector_weights import detector_payload, save_detector_weights
from diverfollow.perception.full_pipeline import STAGES, FullPipeline
from diverfollow.perception.keypoint_detector import KeypointDetection, TorchKeypointDetector
from diverfollow.perception.lifter_weights import WeightsFileError
from diverfollow.perception.localiser import LocaliserNet, LocatedDiver, localiser_payload, save_localiser_weights
from diverfollow.perception.pipeline import PerceptionPipeline
from diverfollow.policies.scripted import ScriptedFollower
from diverfollow.skeleton import NUM_JOINTS


def _tiny_weights(folder: Path, min_confidence: float = 0.0) -> tuple[Path, Path]:
    """An untrained tiny detector and localiser; ``min_confidence`` 0 makes both always answer."""
    torch.manual_seed(0)
    detector = folder / "detector_tiny.pt"
    save_detector_weights(detector, detector_payload(
        HeatmapNet(input_size=64, widths=(8, 16), stem_blocks=0, num_modules=1).eval(), 2.0, min_confidence, {}
    ))  # fmt: skip
    localiser = folder / "localiser_tiny.pt"
    save_localiser_weights(localiser, localiser_payload(
        LocaliserNet(widths=(8, 16), num_modules=1).eval(), 1.5, min_confidence, {}
    ))  # fmt: skip
    return detector, localiser


class _TrueJoints:
    """A keypoint detector that reads the world's projections (every joint in the image is found)."""

    name = "true-joints"
    min_confidence = 0.5

    def __init__(self) -> None:
        self.world: Any = None
        self.boxes: list[NDArray[np.float64] | None] = []

    def detect(self, frame_rgb: NDArray[np.uint8], box_px: ArrayLike | None = None) -> KeypointDetection:
        truth = self.world.diver_keypoints_2d()
        box = None if box_px is None else np.asarray(box_px, dtype=np.float64)
        self.boxes.append(box)
        return KeypointDetection(truth.pixels.copy(), truth.in_image.astype(float), ~truth.in_image, box)


class _TrueBox:
    """A localiser that finds the diver when 8 joints or more are in the image (never, when ``blind``)."""

    def __init__(self) -> None:
        self.world: Any = None
        self.blind = False

    def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
        truth = self.world.diver_keypoints_2d()
        if self.blind or np.count_nonzero(truth.in_image) < 8:
            return None
        points = truth.pixels[truth.in_image]
        box = np.concatenate([points.min(axis=0), points.max(axis=0)])
        return LocatedDiver(box, 1.0, 0.5 * (box[:2] + box[2:]))


def _truth_env() -> tuple[gym.Env, _TrueJoints]:
    env, detector, _ = _truth_env_and_localiser()
    return env, detector


def _truth_env_and_localiser() -> tuple[gym.Env, _TrueJoints, _TrueBox]:
    detector, localiser = _TrueJoints(), _TrueBox()
    env = gym.make("diverfollow/Follow-v0", perception=FullPerception(detector=detector, localiser=localiser),
                   scenario="medium")  # fmt: skip
    detector.world = localiser.world = env.unwrapped.world  # type: ignore[attr-defined]
    return env, detector, localiser


def _follow(env: gym.Env, seed: int, steps: int, render: bool = False) -> tuple[list[np.ndarray], list[dict]]:
    obs, info = env.reset(seed=seed)
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)  # type: ignore[attr-defined]
    policy.reset()
    observations, infos = [obs], [info]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        if render:
            env.render()
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            break
    return observations, infos


@pytest.mark.gl
@pytest.mark.slow
def test_full_env_is_deterministic_per_seed_and_reports_its_stages(tmp_path: Path) -> None:
    detector, localiser = _tiny_weights(tmp_path)
    plain = gym.make("diverfollow/Follow-v0", perception=FullPerception(detector, localiser, stage_timings=True),
                     scenario="medium")  # fmt: skip
    rendered = gym.make("diverfollow/Follow-v0", perception=FullPerception(detector, localiser), scenario="medium",
                        render_mode="rgb_array")  # fmt: skip
    obs_a, infos = _follow(plain, seed=3, steps=6)
    # Rendering for display reuses the perception's frame: same seed, same observations, bit for bit.
    obs_b, _ = _follow(rendered, seed=3, steps=6, render=True)
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_b))
    frame = rendered.render()
    assert frame is not None and frame.shape == (480, 640, 3)
    np.testing.assert_array_equal(frame, rendered.unwrapped.render())  # type: ignore[attr-defined]
    report = infos[-1]["perception"]
    assert set(report["stage_ms"]) == {"render", *STAGES}
    assert all(value >= 0.0 for value in report["stage_ms"].values())
    assert report["tracker"] in ("tracking", "acquiring", "lost")
    assert report["box_source"] in ("track", "localiser", "none")
    assert 0 <= report["joints_found"] <= NUM_JOINTS


@pytest.mark.gl
def test_check_env_passes_for_full(tmp_path: Path) -> None:
    detector, localiser = _tiny_weights(tmp_path)
    env = gym.make("diverfollow/Follow-v0", perception=FullPerception(detector, localiser), scenario="medium")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.gl
@pytest.mark.slow
def test_perfect_joints_track_the_diver_and_an_empty_view_is_invalid_not_wrong() -> None:
    env, detector = _truth_env()
    _, infos = _follow(env, seed=0, steps=30)
    fresh = [i for i in infos[5:] if i["estimate_valid"]]
    assert len(fresh) >= 20
    # True 2D joints through lifter, scale, PnP and filter: ~2-20 cm at 5 m here.
    assert max(i["estimate_position_error_m"] for i in fresh) < 0.35
    assert all(box is not None for box in detector.boxes[1:])  # the tracker's or the localiser's box
    # Turn away until the diver is out of view, and on: no box, no fresh estimate.
    hidden = 0
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32))
        if info["perception"]["box_source"] == "none":
            hidden += 1
            assert not info["estimate_valid"] and info["perception"]["joints_found"] == 0
        if terminated:
            break
    assert hidden >= 5


def test_no_box_means_no_detection_and_outside_joints_are_missing(tmp_path: Path) -> None:
    from diverfollow.camera import CameraIntrinsics

    intrinsics = CameraIntrinsics(160, 120, 60.0)
    pipeline = PerceptionPipeline.from_weights(intrinsics, np.full(8, 0.3), 10.0)

    class NoDiver:
        def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
            return None

    class Everywhere:
        def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
            return LocatedDiver(np.array([10.0, 10.0, 150.0, 110.0]), 1.0, np.array([80.0, 60.0]))

    class MustNotRun:
        name, min_confidence = "must-not-run", 0.5

        def detect(self, frame_rgb: NDArray[np.uint8], box_px: ArrayLike | None = None) -> KeypointDetection:
            raise AssertionError("the detector ran without a box")

    class HalfOutside:
        name, min_confidence = "half-outside", 0.5

        def detect(self, frame_rgb: NDArray[np.uint8], box_px: ArrayLike | None = None) -> KeypointDetection:
            points = np.tile([[80.0, 60.0]], (NUM_JOINTS, 1))
            points[:10, 0] = 400.0  # sure of itself, but outside the 160-px-wide image
            return KeypointDetection(points, np.ones(NUM_JOINTS), np.zeros(NUM_JOINTS, bool), None)

    black = np.zeros((120, 160, 3), dtype=np.uint8)
    empty = FullPipeline(MustNotRun(), NoDiver(), pipeline)
    for _ in range(3):
        step = empty.push(black, 0.1)
        assert step.box_px is None and step.detection is None and step.pipeline.solution is None
        assert not step.pipeline.filtered.valid and step.tracker_state in ("acquiring", "lost")
    # A uniform frame (a blackout) runs neither the localiser nor the detector, whatever they would say.
    blind = FullPipeline(MustNotRun(), Everywhere(), pipeline)
    step = blind.push(black, 0.1)
    assert step.box_px is None and step.box_source == "none" and step.joints_found == 0
    textured = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    outside = FullPipeline(HalfOutside(), Everywhere(), pipeline)
    step = outside.push(textured, 0.1)
    assert step.joints_found == 6 and step.pipeline.solution is None and not step.pipeline.filtered.valid
    with pytest.raises(ValueError, match=r"frame_rgb must be a \(120, 160, 3\) uint8 RGB image .* got \(120, 160\)"):
        outside.push(black[..., 0], 0.1)


def test_untrained_localiser_at_its_threshold_sees_no_diver_in_noise(tmp_path: Path) -> None:
    from diverfollow.camera import CameraIntrinsics

    detector, localiser = _tiny_weights(tmp_path, min_confidence=0.5)
    intrinsics = CameraIntrinsics(160, 120, 60.0)
    full = FullPipeline(
        TorchKeypointDetector.from_weights(detector), full_pipeline.make_localiser(localiser),
        PerceptionPipeline.from_weights(intrinsics, np.full(8, 0.3), 10.0),
    )  # fmt: skip
    rng = np.random.default_rng(0)
    for frame in (np.zeros((120, 160, 3), np.uint8), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)):
        step = full.push(frame, 0.1)
        assert step.box_px is None and not step.pipeline.filtered.valid


def test_bad_weights_and_options_are_one_line_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    detector, localiser = _tiny_weights(tmp_path)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch archive")
    cases = [({"detector_weights": garbage, "localiser_weights": localiser}, "detector weights"),
             ({"detector_weights": detector, "localiser_weights": garbage}, "localiser weights")]
    for kwargs, kind in cases:
        with pytest.raises(WeightsFileError) as error:
            FullPerception(**kwargs)
        assert str(error.value).startswith(f"{kind} '{garbage}'") and "\n" not in str(error.value)
    monkeypatch.setattr(full_pipeline, "WEIGHTS_DIR", tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match=r"perception 'full' needs detector weights, and no detector_\*\.pt"):
        FullPerception()
    with pytest.raises(ValueError, match="detector_backend must be one of"):
        FullPerception(detector_backend="tflite", localiser_weights=localiser)
    with pytest.raises(ValueError, match="detector_backend 'onnx' needs detector_onnx"):
        FullPerception(detector_backend="onnx", localiser_weights=localiser)
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["--perception", "full", "--detector-weights", str(garbage), "--localiser-weights",
                       str(localiser), "--out", str(tmp_path / "run"), "--episodes", "1", "--quiet"])  # fmt: skip
    text = str(exit_info.value)
    assert text.startswith(f"error: detector weights '{garbage}'") and "\n" not in text
    assert not (tmp_path / "run" / "report.json").exists()


@pytest.mark.gl
@pytest.mark.slow
def test_onnx_backend_runs_the_exported_detector_like_torch(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    from diverfollow.perception.detector_weights import load_detector
    from diverfollow.perception.keypoint_detector import export_onnx

    detector, localiser = _tiny_weights(tmp_path)
    export_onnx(load_detector(detector).model, tmp_path / "detector.onnx")
    torch_env = gym.make("diverfollow/Follow-v0", perception=FullPerception(detector, localiser), scenario="medium")
    onnx_env = gym.make("diverfollow/Follow-v0", scenario="medium", perception=FullPerception(
        detector_backend="onnx", detector_onnx=tmp_path / "detector.onnx", localiser_weights=localiser
    ))  # fmt: skip
    for steps in range(3):
        a, b = _follow(torch_env, seed=1, steps=steps)[1][-1], _follow(onnx_env, seed=1, steps=steps)[1][-1]
        assert a["perception"]["box_source"] == b["perception"]["box_source"]
        np.testing.assert_allclose(a["perception"]["box_px"], b["perception"]["box_px"], atol=1e-3)
        by_torch = torch_env.unwrapped.perception.last_step.detection  # type: ignore[attr-defined]
        by_onnx = onnx_env.unwrapped.perception.last_step.detection  # type: ignore[attr-defined]
        # An untrained net's flat heatmaps make DARK's sub-pixel step sensitive to 1e-7 differences.
        difference = np.linalg.norm(by_onnx.keypoints_px - by_torch.keypoints_px, axis=1)  # px
        assert np.median(difference) < 0.01 and difference.max() < 1.0
        np.testing.assert_allclose(by_onnx.confidence, by_torch.confidence, atol=1e-4)


@pytest.mark.gl
@pytest.mark.slow
def test_without_a_track_or_a_localiser_box_the_estimate_predicts_the_box() -> None:
    """The localiser misses some close side views: a valid estimate then says where to crop."""
    env, detector, localiser = _truth_env_and_localiser()
    observations, infos = _follow(env, seed=0, steps=30)
    assert infos[-1]["estimate_valid"] and infos[-1]["perception"]["box_source"] == "track"
    localiser.blind = True
    env.unwrapped.perception.full.tracker.reset()  # type: ignore[attr-defined]  # the track given up
    policy = ScriptedFollower.from_scenario(env.unwrapped.scenario)  # type: ignore[attr-defined]
    _, _, _, _, info = env.step(policy(observations[-1]))
    assert info["perception"]["box_source"] == "prediction"
    truth = env.unwrapped.world.diver_keypoints_2d()  # type: ignore[attr-defined]
    box, inside = info["perception"]["box_px"], truth.pixels[truth.in_image]
    centre = 0.5 * (inside.min(axis=0) + inside.max(axis=0))
    assert np.all(centre >= box[:2]) and np.all(centre <= box[2:])  # the crop is on the diver ...
    assert np.mean(np.all((inside >= box[:2]) & (inside <= box[2:]), axis=1)) >= 0.8  # ... and holds most of his joints
    assert info["estimate_valid"] and info["perception"]["tracker"] == "tracking"
    # with no valid estimate there is nothing to predict from: no box
    env.unwrapped.perception.full.reset()  # type: ignore[attr-defined]
    _, _, _, _, info = env.step(policy(observations[-1]))
    assert info["perception"]["box_source"] == "none"


def test_a_relocalised_box_elsewhere_starts_a_new_track_and_one_in_place_does_not() -> None:
    from diverfollow.camera import CameraIntrinsics

    intrinsics = CameraIntrinsics(160, 120, 60.0)
    pipeline = PerceptionPipeline.from_weights(intrinsics, np.full(8, 0.3), 10.0)
    boxes = {"left": np.array([5.0, 30.0, 55.0, 110.0]), "left_again": np.array([10.0, 28.0, 60.0, 108.0]),
             "right": np.array([100.0, 30.0, 150.0, 110.0])}  # fmt: skip

    class Scripted:
        place = "left"

        def locate(self, frame_rgb: NDArray[np.uint8]) -> LocatedDiver | None:
            box = boxes[self.place]
            return LocatedDiver(box, 1.0, 0.5 * (box[:2] + box[2:]))

    class FillsTheBox:
        name, min_confidence = "fills-the-box", 0.5

        def detect(self, frame_rgb: NDArray[np.uint8], box_px: ArrayLike | None = None) -> KeypointDetection:
            box = np.asarray(box_px, dtype=np.float64)
            grid = np.random.default_rng(0).uniform(0.1, 0.9, (NUM_JOINTS, 2))
            points = box[:2] + grid * (box[2:] - box[:2])
            return KeypointDetection(points, np.ones(NUM_JOINTS), np.zeros(NUM_JOINTS, bool), box)

    localiser = Scripted()
    full = FullPipeline(FillsTheBox(), localiser, pipeline)
    starts: list[int] = []
    reset = pipeline.reset
    pipeline.reset = lambda *a, **k: (starts.append(1), reset(*a, **k))[1]  # type: ignore[method-assign]
    frame = np.random.default_rng(1).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    for place, new_track in (("left", False), ("left_again", False), ("right", True), ("right", False)):
        full.push(frame, 0.1)  # tracks the box it was given
        full.tracker.reset()  # the tracker gives the track up (unconfirmed, too few joints) ...
        localiser.place = place  # ... and the localiser finds the diver here
        before = len(starts)
        step = full.push(frame, 0.1)
        assert step.box_source == "localiser" and np.array_equal(step.box_px, boxes[place])
        assert len(starts) - before == int(new_track), place  # a box sharing no pixel with the last crop


def test_the_scenarios_flip_test_key_sets_a_built_detectors_flip_test_not_a_ready_ones(tmp_path: Path) -> None:
    detector_file, localiser_file = _tiny_weights(tmp_path)
    payload = detector_payload(HeatmapNet(input_size=64, widths=(8, 16), stem_blocks=0, num_modules=1).eval(), 2.0,
                               0.0, {}, flip_test=True)  # fmt: skip
    save_detector_weights(detector_file, payload)  # a file that records the flip test: the key still decides
    ready = TorchKeypointDetector.from_weights(detector_file)
    assert ready.flip_test
    for flip, expected in (("off", False), ("on", True)):
        built = FullPerception(detector_file, localiser_file)
        env = gym.make("diverfollow/Follow-v0", perception=built, scenario="medium",
                       overrides={"perception.detector_flip_test": flip})  # fmt: skip
        env.reset(seed=0)
        assert built.detector.flip_test is expected  # type: ignore[attr-defined]
        kept = FullPerception(detector=ready, localiser_weights=localiser_file)
        env = gym.make("diverfollow/Follow-v0", perception=kept, scenario="medium",
                       overrides={"perception.detector_flip_test": flip})  # fmt: skip
        env.reset(seed=0)
        assert kept.detector.flip_test is True  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="detector_flip_test"):
        gym.make("diverfollow/Follow-v0", perception="oracle", scenario="medium",
                 overrides={"perception.detector_flip_test": "sometimes"})  # fmt: skip
