"""Held-out detector evaluation: figures of known detections by hand, the same figures as training's
validation for the same weights (torch and ONNX), the report files, and one-line errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from detector_doubles import CropDrawingDetector, levelness
from test_train_detector import _dotted_frame, _write_dataset

from diverfollow.perception import evaluate_detector, train_detector
from diverfollow.perception.detector_dataset import ShardReader
from diverfollow.perception.detector_eval import expand_box
from diverfollow.perception.detector_net import HeatmapNet
from diverfollow.perception.detector_weights import detector_payload, save_detector_weights
from diverfollow.perception.heatmap_decoding import CropTransform, crop_to_heatmap, gaussian_heatmaps
from diverfollow.perception.keypoint_detector import KeypointDetection
from diverfollow.skeleton import JOINT_NAMES, LHIP, LSHOULDER, NUM_JOINTS, RHIP, RSHOULDER
from diverfollow.world.motion import BEHAVIOURS

# Frames at 3, 5, 11 and 8 m: close, medium, long and no band (the eval's RANGE_BANDS_M).
RANGES = (3.0, 5.0, 11.0, 8.0)


@pytest.fixture
def dotted_dataset(tmp_path: Path) -> tuple[Path, list[dict[str, np.ndarray]]]:
    rng = np.random.default_rng(11)
    frames = [_dotted_frame(rng) for _ in range(5)]
    for frame, range_m in zip(frames, RANGES, strict=False):
        frame["range_m"] = np.float32(range_m)
    frames[0]["occluded"][9] = True  # not visible: never counted
    frames[4]["box_px"][:] = np.nan  # no diver box: not usable, skipped
    for frame, behaviour in zip(frames, ("roll", "roll", "swim", "swim", "swim"), strict=True):
        frame["scene_behaviour"] = np.float32(BEHAVIOURS.index(behaviour))
    folder = tmp_path / "data"
    _write_dataset(folder, frames)
    return folder, frames


class ScriptedDetector:
    """A detector that answers each frame (told apart by its pixels) with the truth moved as the test says."""

    name = "scripted"
    min_confidence = 0.5

    def __init__(self, frames: list[dict[str, np.ndarray]]) -> None:
        self.answers: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self.boxes: list[np.ndarray] = []
        self.frames = frames

    def answer(self, index: int, keypoints: np.ndarray, missing: np.ndarray) -> None:
        self.answers[self.frames[index]["images"].tobytes()] = (keypoints, missing)

    def detect(self, frame_rgb: np.ndarray, box_px: np.ndarray | None = None) -> KeypointDetection:
        keypoints, missing = self.answers[frame_rgb.tobytes()]
        self.boxes.append(np.asarray(box_px))
        return KeypointDetection(keypoints, np.where(missing, 0.0, 1.0), missing, np.asarray(box_px))


def test_figures_of_known_detections_by_band_and_joint(dotted_dataset):
    folder, frames = dotted_dataset
    detector = ScriptedDetector(frames)
    none = np.zeros(NUM_JOINTS, bool)
    # Box 80 x 80 px: diagonal 113.1 px, so PCK@0.05 needs <= 5.66 px and PCK@0.1 <= 11.3 px.
    close = frames[0]["joints_px"].astype(np.float64).copy()
    close[5, 0] += 6.0  # a miss at 0.05, a hit at 0.1
    detector.answer(0, close, none)
    medium_missing = none.copy()
    medium_missing[2] = True
    detector.answer(1, frames[1]["joints_px"].astype(np.float64), medium_missing)
    detector.answer(2, frames[2]["joints_px"] + np.array([20.0, 0.0]), none)  # every joint 20 px off
    detector.answer(3, frames[3]["joints_px"].astype(np.float64), none)

    report = evaluate_detector.evaluate(detector, folder, batch_size=3)
    bands = report["bands"]
    assert report["data"]["usable_frames"] == 4 and bands["all"]["frames"] == 4
    assert [bands[b]["frames"] for b in ("close", "medium", "long")] == [1, 1, 1]
    assert bands["close"]["joints"] == 15 and bands["all"]["joints"] == 15 + 16 * 3
    assert bands["close"]["pck"] == pytest.approx(14 / 15) and bands["close"]["pck_0_1"] == pytest.approx(1.0)
    assert bands["close"]["mean_px"] == pytest.approx(6.0 / 15, abs=1e-5)
    assert bands["medium"]["pck"] == pytest.approx(15 / 16) and bands["medium"]["missing_rate"] == pytest.approx(1 / 16)
    assert bands["long"]["pck"] == 0.0 and bands["long"]["pck_0_1"] == 0.0
    assert bands["long"]["mean_px"] == pytest.approx(20.0, abs=1e-5)
    assert bands["all"]["pck"] == pytest.approx((14 + 15 + 0 + 16) / 63)
    assert bands["all"]["missing_rate"] == pytest.approx(1 / 63)
    per_joint = bands["all"]["per_joint_pck"]
    assert list(per_joint) == list(JOINT_NAMES)
    assert per_joint["LKnee"] == pytest.approx(2 / 4)  # joint 5: off in the close frame, off in the long one
    assert per_joint["Head"] == pytest.approx(2 / 3)  # joint 9: occluded in the close frame, off in the long one
    assert bands["close"]["per_joint_pck"]["Head"] is None  # never visible there: null, not 0
    # The detector saw each usable frame once, with the true box grown by 1.1 about its centre.
    assert len(detector.boxes) == 4
    np.testing.assert_allclose(detector.boxes[0], expand_box(frames[0]["box_px"], 1.1), atol=1e-5)
    # Per behaviour (every frame): roll is the close and medium frames, swim the long and the unbanded one.
    assert report["categories"]["behaviour"] == {
        "swim": {"frames": 2, "joints": 32, "pck": pytest.approx(16 / 32)},
        "roll": {"frames": 2, "joints": 31, "pck": pytest.approx(29 / 31)},
    }
    assert "| roll | 2 | 31 | 93.5 |" in evaluate_detector.report_markdown(report)
    json.dumps(report, allow_nan=False)  # plain JSON values


def _tiny_weights(path: Path) -> HeatmapNet:
    torch.manual_seed(0)
    model = HeatmapNet(input_size=64, widths=(8, 16), num_modules=1)
    # min_confidence 0: every joint is found, so the pixel errors (not only the misses) are compared.
    save_detector_weights(path, detector_payload(model, 2.0, 0.0, {"command": "made by the test"}))
    return model


@pytest.mark.slow
def test_the_command_reports_what_training_validation_reports(dotted_dataset, tmp_path, capsys):
    folder, _ = dotted_dataset
    weights = tmp_path / "det.pt"
    model = _tiny_weights(weights)
    out = tmp_path / "reports" / "eval.json"
    report = evaluate_detector.main(["--data", str(folder), "--detector-weights", str(weights), "--out", str(out),
                                     "--threads", "1"])  # fmt: skip
    assert json.loads(out.read_text()) == report
    validated = train_detector.validate(model, ShardReader(folder), sigma=2.0, min_confidence=0.0, box_expand=1.1)
    for band, result in validated.items():
        ours = report["bands"][band]
        assert (ours["frames"], ours["joints"]) == (result.frames, result.joints)
        for key in ("pck", "mean_px", "missing_rate"):
            expected = getattr(result, key)
            assert (ours[key] is None) if np.isnan(expected) else ours[key] == pytest.approx(expected, abs=1e-9), key
    assert report["bands"]["all"]["mean_px"] > 1.0  # an untrained net: real errors were compared
    assert report["detector"]["file"] == str(weights) and len(report["detector"]["sha256"]) == 64
    assert "--detector-weights" in report["command"]
    markdown = out.with_suffix(".md").read_text()
    assert markdown == capsys.readouterr().out
    all_row = report["bands"]["all"]
    assert f"| all | 4 | 63 | {100 * all_row['pck']:.1f} | {100 * all_row['pck_0_1']:.1f} |" in markdown
    assert "| Head |" in markdown


@pytest.mark.slow
def test_an_onnx_detector_gives_the_torch_figures(dotted_dataset, tmp_path):
    pytest.importorskip("onnxruntime")
    from diverfollow.perception.keypoint_detector import OnnxKeypointDetector, TorchKeypointDetector, export_onnx

    folder, _ = dotted_dataset
    model = _tiny_weights(tmp_path / "det.pt")
    export_onnx(model, tmp_path / "det.onnx", sigma=2.0)
    ours = evaluate_detector.evaluate(TorchKeypointDetector.from_weights(tmp_path / "det.pt"), folder)["bands"]
    onnx = OnnxKeypointDetector(tmp_path / "det.onnx", min_confidence=0.0, num_threads=1)
    theirs = evaluate_detector.evaluate(onnx, folder)["bands"]
    for band in ("close", "medium", "long", "all"):
        assert theirs[band]["joints"] == ours[band]["joints"]
        assert theirs[band]["mean_px"] == pytest.approx(ours[band]["mean_px"], abs=1e-3)
        assert theirs[band]["pck"] == pytest.approx(ours[band]["pck"], abs=1.01 / ours[band]["joints"])
    report = evaluate_detector.main(["--data", str(folder), "--detector-onnx", str(tmp_path / "det.onnx"),
                                     "--out", str(tmp_path / "onnx.json")])  # fmt: skip
    assert report["detector"]["name"] == "onnx:det.onnx" and report["detector"]["file"] == str(tmp_path / "det.onnx")


def test_bad_input_gives_one_line_errors(dotted_dataset, tmp_path):
    folder, _ = dotted_dataset
    main = evaluate_detector.main
    with pytest.raises(SystemExit, match="^error: --data is required"):
        main(["--out", str(tmp_path / "r.json")])
    with pytest.raises(SystemExit, match="^error: --out is required"):
        main(["--data", str(folder)])
    with pytest.raises(SystemExit, match=r"^error: --out must name a \.json file, got 'r\.txt'$"):
        main(["--data", str(folder), "--out", "r.txt"])
    with pytest.raises(SystemExit, match="^error: --detector-weights and --detector-onnx exclude each other"):
        main(["--data", str(folder), "--out", str(tmp_path / "r.json"), "--detector-weights", "a.pt",
              "--detector-onnx", "b.onnx"])  # fmt: skip
    with pytest.raises(SystemExit, match=r"^error: --box-expand must be a positive number, got 0\.0$"):
        main(["--data", str(folder), "--out", str(tmp_path / "r.json"), "--box-expand", "0"])
    weights = tmp_path / "det.pt"
    _tiny_weights(weights)
    with pytest.raises(SystemExit, match=r"^error: dataset '.*absent': no such folder"):
        main(["--data", str(tmp_path / "absent"), "--out", str(tmp_path / "r.json"), "--detector-weights",
              str(weights)])  # fmt: skip
    with pytest.raises(SystemExit, match=r"^error: detector weights '.*nothing\.pt'"):
        main(["--data", str(folder), "--out", str(tmp_path / "r.json"), "--detector-weights",
              str(tmp_path / "nothing.pt")])  # fmt: skip
    assert not (tmp_path / "r.json").exists()  # refused before anything is written


def test_help_reads_as_a_user_meets_it(capsys):
    with pytest.raises(SystemExit) as exited:
        evaluate_detector.main(["--help"])
    assert exited.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith("usage: python -m diverfollow.perception.evaluate_detector ")
    assert "``" not in text and "--detector-onnx" in text and "(default: )" not in text


class _SeesLevelDivers(CropDrawingDetector):
    """Draws each frame's true joints, up to 3 heatmap px off and less sure the less level the diver is in the crop."""

    def __init__(self, frames: list[dict[str, np.ndarray]]) -> None:
        super().__init__(input_size=64, stride=4, name="sees-level", min_confidence=0.2)
        self.truth = {f["images"].tobytes(): f["joints_px"].astype(np.float64) for f in frames}
        self.calls: list[list[np.ndarray]] = []  # per detect_batch call, the true joints of each crop

    def detect_batch(self, frames_rgb, boxes_px, rotations_rad=None):  # type: ignore[no-untyped-def]
        self.calls.append([self.truth[f.tobytes()] for f in frames_rgb])
        return super().detect_batch(frames_rgb, boxes_px, rotations_rad)

    def draw(self, index: int, transform: CropTransform) -> np.ndarray:
        crop = transform.to_crop(self.calls[-1][index])
        level = levelness(crop)
        peaks = crop_to_heatmap(crop, self.stride) + 3.0 * (1.0 - level)
        return gaussian_heatmaps(peaks, 16) * (0.3 + 0.65 * level)


def test_levelled_crops_are_cut_as_the_full_modes_new_track_cuts_them(tmp_path):
    rng = np.random.default_rng(5)
    frames = []
    for roll_deg in (20.0, 100.0, 200.0, 290.0):  # divers seen from behind, rolled clockwise on screen
        frame = _dotted_frame(rng)
        centre = 0.5 * (frame["box_px"][:2] + frame["box_px"][2:]).astype(np.float64)
        body = rng.uniform([-8.0, -25.0], [8.0, 25.0], (NUM_JOINTS, 2))
        body[[LSHOULDER, RSHOULDER, LHIP, RHIP]] = [(-12.0, -15.0), (12.0, -15.0), (-8.0, 10.0), (8.0, 10.0)]
        c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
        frame["joints_px"] = (centre + body @ np.array([[c, s], [-s, c]])).astype(np.float32)
        frames.append(frame)
    folder = tmp_path / "rolled"
    _write_dataset(folder, frames)
    upright = evaluate_detector.evaluate(_SeesLevelDivers(frames), folder, box_expand=1.1)
    detector = _SeesLevelDivers(frames)
    levelled = evaluate_detector.evaluate(detector, folder, box_expand=1.1, crop_orientation="roll")
    assert levelled["crop_orientation"] == "roll" and upright["crop_orientation"] == "upright"
    assert levelled["bands"]["all"]["pck"] > upright["bands"]["all"]["pck"]
    assert levelled["bands"]["all"]["mean_px"] < 0.3 * upright["bands"]["all"]["mean_px"]
    # One batch: the 4 acquisition turns of the 4 usable frames; then the kept one, levelled from its joints.
    acquisition, kept = detector.calls
    assert len(acquisition) == 16 and len(kept) == 4 and len(detector.transforms) == 20
    for transform, joints in zip(detector.transforms[-4:], kept, strict=True):
        crop = transform.to_crop(joints)
        side = 0.5 * (crop[LSHOULDER] - crop[RSHOULDER] + crop[LHIP] - crop[RHIP])
        assert abs(abs(np.degrees(np.arctan2(side[1], side[0]))) - 180.0) < 1.0  # level, the right way up
    with pytest.raises(ValueError, match="crop_orientation must be upright or roll, got 'tilted'"):
        evaluate_detector.evaluate(detector, folder, crop_orientation="tilted")
