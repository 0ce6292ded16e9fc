"""Pluggable keypoint detectors: the frame-level interface, the torch and ONNX adapters, the weights file."""

from __future__ import annotations

import copy
import importlib
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from detector_doubles import CropDrawingDetector
from numpy.typing import NDArray

from diverfollow.perception.detector_net import HEATMAP_STRIDE, HeatmapNet
from diverfollow.perception.detector_weights import (
    DETECTOR_WEIGHTS_FORMAT,
    detector_payload,
    load_detector,
    read_detector_weights,
    save_detector_weights,
)
from diverfollow.perception.heatmap_decoding import CropTransform, crop_to_heatmap, gaussian_heatmaps
from diverfollow.perception.keypoint_detector import (
    ONNX_FORMAT,
    KeypointDetector,
    OnnxKeypointDetector,
    TorchKeypointDetector,
    export_onnx,
)
from diverfollow.perception.lifter_weights import WeightsFileError, save_weights
from diverfollow.skeleton import FLIP_PERMUTATION, NUM_JOINTS


def _tiny_net(seed: int = 0) -> HeatmapNet:
    torch.manual_seed(seed)
    net = HeatmapNet(input_size=64, widths=(8, 16), stem_blocks=0, num_modules=1)
    with torch.no_grad():  # non-trivial BN statistics, so that eval mode differs from train mode
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 1.5)
    return net.eval()


def _frame(seed: int = 0) -> NDArray[np.uint8]:
    return np.random.default_rng(seed).integers(0, 256, size=(120, 160, 3), dtype=np.uint8)


class _OracleHeatmaps(CropDrawingDetector):
    """Draws the targets of known frame joints as its "network output": tests the frame plumbing alone."""

    def __init__(self, joints_px: NDArray[np.float64], amplitude: NDArray[np.float64]) -> None:
        super().__init__(input_size=128, stride=HEATMAP_STRIDE, name="oracle", min_confidence=0.3)
        self.joints_px, self.amplitude = joints_px, amplitude

    def heatmaps(self, crops: NDArray[np.float32]) -> NDArray[np.float32]:
        assert crops.shape == (len(self.transforms), 3, 128, 128) and crops.dtype == np.float32
        return super().heatmaps(crops)

    def draw(self, index: int, transform: CropTransform) -> NDArray[np.floating]:
        points = crop_to_heatmap(transform.to_crop(self.joints_px), HEATMAP_STRIDE)
        return gaussian_heatmaps(points, 32) * self.amplitude[:, None, None]


# --------------------------------------------------------------------------- the interface
def test_detect_returns_frame_pixels_with_missing_joints_as_nan() -> None:
    rng = np.random.default_rng(1)
    box = np.array([40.0, 10.0, 90.0, 110.0])
    joints = rng.uniform(box[:2], box[2:], size=(NUM_JOINTS, 2))
    amplitude = np.ones(NUM_JOINTS)
    amplitude[[3, 12]] = 0.1  # two joints the "network" barely sees
    detector = _OracleHeatmaps(joints, amplitude)
    assert isinstance(detector, KeypointDetector)
    detection = detector.detect(_frame(), box)
    assert detection.keypoints_px.shape == (NUM_JOINTS, 2) and detection.confidence.shape == (NUM_JOINTS,)
    seen = np.ones(NUM_JOINTS, dtype=bool)
    seen[[3, 12]] = False
    # 0.02 heatmap px at this crop scale is 0.06 frame px.
    assert np.abs(detection.keypoints_px[seen] - joints[seen]).max() < 0.06
    np.testing.assert_array_equal(detection.missing, ~seen)
    assert detection.num_found == NUM_JOINTS - 2
    as_nan = detection.keypoints_or_nan()
    assert np.isnan(as_nan[~seen]).all() and np.isfinite(as_nan[seen]).all()
    np.testing.assert_array_equal(detection.box_px, box)


def test_a_turned_crop_gives_the_joints_back_in_frame_pixels() -> None:
    rng = np.random.default_rng(2)
    box = np.array([40.0, 10.0, 90.0, 110.0])
    joints = rng.uniform([55.0, 40.0], [75.0, 80.0], size=(NUM_JOINTS, 2))  # inside the crop at any turn
    for turn in (0.0, 0.7, np.pi, -2.0):
        detector = _OracleHeatmaps(joints, np.ones(NUM_JOINTS))
        detection = detector.detect(_frame(), box, rotation_rad=turn)
        assert np.abs(detection.keypoints_px - joints).max() < 0.06
        # The crop really turned: a half turn mirrors each joint's crop position through the crop centre.
        if turn == np.pi:
            upright = CropTransform.from_box(box, 128).to_crop(joints)
            np.testing.assert_allclose(upright + detector.transforms[0].to_crop(joints), 127.0, atol=1e-9)


def test_detect_without_a_box_searches_the_whole_frame() -> None:
    # Joints near the frame's corners, 3 heatmap px or more inside the crop's edge.
    joints = np.array([[18.0, 9.0], [141.0, 108.0]] * (NUM_JOINTS // 2))
    detector = _OracleHeatmaps(joints, np.ones(NUM_JOINTS))
    detection = detector.detect(_frame(), None)
    assert detection.box_px is None
    # The whole 160-px-wide frame in 128 crop px: 5 frame px per heatmap px.
    assert np.abs(detection.keypoints_px - joints).max() < 0.05 * 5


def test_bad_frames_and_batches_are_refused_with_the_field_named() -> None:
    detector = _OracleHeatmaps(np.zeros((NUM_JOINTS, 2)), np.ones(NUM_JOINTS))
    with pytest.raises(ValueError, match=r"frame_rgb must be an \(H, W, 3\) uint8 RGB image, got \(120, 160\)"):
        detector.detect(_frame()[..., 0])
    with pytest.raises(ValueError, match=r"one box \(or None\) per frame, got 2 frames and 1 boxes"):
        detector.detect_batch([_frame(), _frame()], [None])
    with pytest.raises(ValueError, match=r"box_px must be finite \(x0, y0, x1, y1\)"):
        detector.detect(_frame(), (10, 10, 5, 20))
    with pytest.raises(ValueError, match=r"one crop rotation per frame, got 2 frames and 1 rotations"):
        detector.detect_batch([_frame(), _frame()], [None, None], [0.0])
    with pytest.raises(ValueError, match=r"crop rotation_rad must be a finite angle \(rad\), got nan"):
        detector.detect(_frame(), (10, 10, 50, 60), rotation_rad=float("nan"))
    with pytest.raises(ValueError, match=r"a crop rotation \(0.5 rad\) needs a box"):
        detector.detect(_frame(), None, rotation_rad=0.5)


def test_torch_detector_batch_equals_single_frames() -> None:
    detector = TorchKeypointDetector(_tiny_net())
    assert isinstance(detector, KeypointDetector)
    frames, boxes = [_frame(0), _frame(1)], [(20.0, 5.0, 60.0, 100.0), None]
    batch = detector.detect_batch(frames, boxes)
    for frame, box, together in zip(frames, boxes, batch, strict=True):
        alone = detector.detect(frame, box)
        np.testing.assert_allclose(together.keypoints_px, alone.keypoints_px, atol=1e-4)
        np.testing.assert_allclose(together.confidence, alone.confidence, atol=1e-6)
        assert np.all(np.isfinite(alone.keypoints_px)) and np.all((alone.confidence >= 0) & (alone.confidence <= 1))


def test_onnxruntime_engine_gives_pytorchs_joints_and_is_a_snapshot_of_the_net() -> None:
    net = _tiny_net(seed=5)
    frame, box = _frame(2), (25.0, 8.0, 75.0, 105.0)
    fast = TorchKeypointDetector(net, flip_test=True, min_confidence=0.0)
    live = TorchKeypointDetector(net, flip_test=True, min_confidence=0.0, engine="torch")
    assert (fast.engine, fast.name, live.name) == ("onnxruntime", "heatmapnet-onnxruntime", "heatmapnet-torch")
    ours, theirs = fast.detect(frame, box), live.detect(frame, box)
    np.testing.assert_allclose(ours.keypoints_px, theirs.keypoints_px, atol=1e-3)
    np.testing.assert_allclose(ours.confidence, theirs.confidence, atol=1e-5)
    np.testing.assert_array_equal(fast.detect(frame, box).keypoints_px, ours.keypoints_px)  # same frame, same answer
    copied = copy.deepcopy(fast)  # gymnasium's check_env deep-copies the env's arguments: a fresh session
    assert copied._session is not fast._session
    np.testing.assert_array_equal(copied.detect(frame, box).keypoints_px, ours.keypoints_px)
    with torch.no_grad():  # the session keeps the weights it was built with; the torch engine follows the net
        for parameter in net.parameters():
            parameter.mul_(0.5)
    np.testing.assert_array_equal(fast.detect(frame, box).keypoints_px, ours.keypoints_px)
    assert np.abs(live.detect(frame, box).confidence - theirs.confidence).max() > 1e-3
    with pytest.raises(ValueError, match=r"engine must be one of \('onnxruntime', 'torch'\), got 'jax'"):
        TorchKeypointDetector(net, engine="jax")


def test_flip_test_is_mirror_symmetric_and_averages_both_views() -> None:
    # The flip-tested detector of a mirrored frame is the mirror of its detection of the frame (left and right
    # swapped, x -> W - 1 - x): a wrong joint permutation or a heatmap column off by one breaks it. A plain
    # detector is not symmetric so (its network is not), and the flip test lands between it and its mirror.
    frame, box = _frame(3), (30.0, 10.0, 90.0, 110.0)
    width = frame.shape[1]
    mirrored_box = (width - 1 - box[2], box[1], width - 1 - box[0], box[3])

    def mirror(points: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.asarray(points, np.float64)[list(FLIP_PERMUTATION)].copy()
        out[:, 0] = width - 1 - out[:, 0]
        return out

    flipped = TorchKeypointDetector(_tiny_net(), flip_test=True, min_confidence=0.0)
    plain = TorchKeypointDetector(_tiny_net(), min_confidence=0.0)
    ours, theirs = flipped.detect(frame, box), flipped.detect(np.ascontiguousarray(frame[:, ::-1]), mirrored_box)
    np.testing.assert_allclose(theirs.keypoints_px, mirror(ours.keypoints_px), atol=1e-3)
    np.testing.assert_allclose(theirs.confidence, ours.confidence[list(FLIP_PERMUTATION)], atol=1e-5)
    a, b = plain.detect(frame, box), plain.detect(np.ascontiguousarray(frame[:, ::-1]), mirrored_box)
    assert np.abs(b.keypoints_px - mirror(a.keypoints_px)).max() > 0.5
    # The averaged heatmaps' peaks: at most the larger of the two views' confidences.
    assert np.all(ours.confidence <= np.maximum(a.confidence, b.confidence[list(FLIP_PERMUTATION)]) + 1e-6)


# --------------------------------------------------------------------------- weights
def test_weights_round_trip(tmp_path: Path) -> None:
    net = _tiny_net(seed=2)
    path = tmp_path / "detector.pt"
    save_detector_weights(path, detector_payload(net, sigma=1.75, min_confidence=0.4, training={"steps": 0}))
    assert read_detector_weights(path)["format"] == DETECTOR_WEIGHTS_FORMAT
    loaded = load_detector(path)
    assert (loaded.sigma, loaded.min_confidence, loaded.training) == (1.75, 0.4, {"steps": 0})
    assert not loaded.model.training
    x = torch.randn(2, 3, 64, 64)
    with torch.inference_mode():
        torch.testing.assert_close(loaded.model(x), net(x), rtol=0, atol=0)
    detector = TorchKeypointDetector.from_weights(path)
    assert (detector.sigma, detector.min_confidence, detector.input_size) == (1.75, 0.4, 64)
    assert not detector.flip_test and not loaded.flip_test
    # The flip test is part of the file (as validated); from_weights may override it.
    flipped = tmp_path / "flipped.pt"
    save_detector_weights(flipped, detector_payload(net, 1.75, 0.4, {}, flip_test=True))
    assert load_detector(flipped).flip_test and TorchKeypointDetector.from_weights(flipped).flip_test
    assert not TorchKeypointDetector.from_weights(flipped, flip_test=False).flip_test
    older = detector_payload(net, 1.75, 0.4, {})
    del older["flip_test"]  # a file from before the field: no flip test
    save_detector_weights(tmp_path / "older.pt", older)
    assert not load_detector(tmp_path / "older.pt").flip_test
    save_detector_weights(tmp_path / "bad.pt", {**older, "flip_test": "yes"})
    with pytest.raises(WeightsFileError, match=r"flip_test must be true or false, got 'yes'"):
        load_detector(tmp_path / "bad.pt")


def test_damaged_weights_are_one_line_errors(tmp_path: Path) -> None:
    path = tmp_path / "detector.pt"
    save_detector_weights(path, detector_payload(_tiny_net(), 1.5, 0.3, {}))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(WeightsFileError, match=r"^detector weights '.*truncated\.pt': not a readable torch file") as e:
        load_detector(truncated)
    assert "\n" not in str(e.value)
    with pytest.raises(WeightsFileError, match=r"^detector weights '.*nothing\.pt': no such file$"):
        load_detector(tmp_path / "nothing.pt")
    lifter_like = tmp_path / "lifter.pt"
    save_weights(lifter_like, {"format": "diverfollow.videopose5ch/1"})
    with pytest.raises(WeightsFileError, match=r"expected format 'diverfollow.heatmap-detector/1', found 'diverf"):
        load_detector(lifter_like)
    wrong = detector_payload(_tiny_net(), 1.5, 0.3, {})
    wrong["model_config"]["widths"] = [8, 24]
    save_detector_weights(tmp_path / "wrong.pt", wrong)
    with pytest.raises(WeightsFileError, match=r"tensor '.*' has shape .*, model_config needs"):
        load_detector(tmp_path / "wrong.pt")


def test_crafted_pickle_is_refused_before_it_runs(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "crafted.pt"
    torch.save({"format": DETECTOR_WEIGHTS_FORMAT, "x": _WritesAFileWhenUnpickled(marker)}, path)
    with pytest.raises(WeightsFileError, match=r"^detector weights .*refused: it holds a pickled Python object"):
        load_detector(path)
    assert not marker.exists()


class _WritesAFileWhenUnpickled:
    def __init__(self, target: Path) -> None:
        self.target = target

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.write_text, (self.target, "ran"))


# --------------------------------------------------------------------------- ONNX
@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[HeatmapNet, Path]:
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    net = _tiny_net(seed=3)
    path = tmp_path_factory.mktemp("onnx") / "detector.onnx"
    export_onnx(net, path, sigma=1.5)
    return net, path


def test_onnx_export_matches_pytorch(exported: tuple[HeatmapNet, Path]) -> None:
    net, path = exported
    assert not net.training  # the export restored eval mode
    detector = OnnxKeypointDetector(path)
    assert (detector.input_size, detector.stride, detector.sigma) == (64, HEATMAP_STRIDE, 1.5)
    assert detector.session.get_modelmeta().custom_metadata_map["diverfollow.format"] == ONNX_FORMAT
    x = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(4))  # batch 3: the batch axis is dynamic
    with torch.inference_mode():
        expected = net(x).numpy()
    np.testing.assert_allclose(detector.heatmaps(x.numpy()), expected, rtol=0, atol=1e-4)
    torch_detection = TorchKeypointDetector(net).detect(_frame(), (30.0, 10.0, 70.0, 100.0))
    onnx_detection = detector.detect(_frame(), (30.0, 10.0, 70.0, 100.0))
    np.testing.assert_allclose(onnx_detection.confidence, torch_detection.confidence, atol=1e-4)
    assert not detector.flip_test
    # Exported with the flip test, the ONNX detector runs it as the torch one does.
    flipped_path = path.with_name("flipped.onnx")
    export_onnx(net, flipped_path, sigma=1.5, flip_test=True)
    flipped = OnnxKeypointDetector(flipped_path)
    assert flipped.flip_test and not OnnxKeypointDetector(flipped_path, flip_test=False).flip_test
    torch_flipped = TorchKeypointDetector(net, flip_test=True).detect(_frame(), (30.0, 10.0, 70.0, 100.0))
    onnx_flipped = flipped.detect(_frame(), (30.0, 10.0, 70.0, 100.0))
    np.testing.assert_allclose(onnx_flipped.keypoints_px, torch_flipped.keypoints_px, atol=1e-2)


def test_onnx_bad_files_are_one_line_errors(tmp_path: Path, exported: tuple[HeatmapNet, Path]) -> None:
    with pytest.raises(ValueError, match=r"^ONNX detector '.*none\.onnx': no such file$"):
        OnnxKeypointDetector(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    with zipfile.ZipFile(junk, "w") as archive:
        archive.writestr("x", "not a model")
    with pytest.raises(ValueError, match=r"^ONNX detector '.*junk\.onnx': onnxruntime cannot load it") as e:
        OnnxKeypointDetector(junk)
    assert "\n" not in str(e.value)


def test_missing_onnxruntime_says_how_to_install(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    real = importlib.import_module

    def without_onnx(name: str, package: str | None = None) -> Any:
        if name in ("onnx", "onnxruntime"):
            raise ImportError(f"No module named {name!r}")
        return real(name, package)

    monkeypatch.setattr(importlib, "import_module", without_onnx)
    with pytest.raises(ImportError, match=r"needs the onnxruntime package.*one of diverfollow's dependencies"):
        OnnxKeypointDetector(tmp_path / "model.onnx")
    with pytest.raises(ImportError, match=r"needs the onnxruntime package"):
        TorchKeypointDetector(_tiny_net())  # our network runs in onnxruntime by default ...
    assert TorchKeypointDetector(_tiny_net(), engine="torch").engine == "torch"  # ... PyTorch needs none
    with pytest.raises(ImportError, match=r"needs the onnx package.*pip install 'diverfollow\[onnx\]'"):
        export_onnx(_tiny_net(), tmp_path / "model.onnx")


@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setaffinity"), reason="needs CPU affinity (Linux)")
def test_onnxruntime_runs_on_the_cores_the_process_may_use():
    # torch fixes its thread count when it is imported; a process pinned to one core later (the bench, taskset)
    # must not get two onnxruntime threads fighting for that core.
    import os

    cores = os.sched_getaffinity(0)
    torch_threads = torch.get_num_threads()
    try:
        os.sched_setaffinity(0, {min(cores)})
        pinned = TorchKeypointDetector(_tiny_net(), num_threads=None)
        assert pinned._session.get_session_options().intra_op_num_threads == 1
    finally:
        os.sched_setaffinity(0, cores)
    free = TorchKeypointDetector(_tiny_net(), num_threads=None)
    assert free._session.get_session_options().intra_op_num_threads == len(cores)
    assert TorchKeypointDetector(_tiny_net(), num_threads=3)._session.get_session_options().intra_op_num_threads == 3
    torch.set_num_threads(torch_threads)  # num_threads=3 set torch's too
