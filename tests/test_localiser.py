"""The person localiser: letterbox geometry, decoding, the weights file, and its training command end to end."""

import signal
from pathlib import Path

import numpy as np
import pytest
import torch

from diverfollow.io import write_atomic, write_json
from diverfollow.perception import train_localiser
from diverfollow.perception.detector_data import MANIFEST, DatasetSpec, manifest_for, npz_bytes, shard_path
from diverfollow.perception.heatmap_decoding import crop_to_heatmap, gaussian_heatmaps
from diverfollow.perception.lifter_weights import WeightsFileError
from diverfollow.perception.localiser import (
    LOCALISER_STRIDE,
    Letterbox,
    Localiser,
    LocaliserNet,
    box_iou,
    decode_localiser,
    load_localiser,
    localiser_payload,
    save_localiser_weights,
)
from diverfollow.skeleton import NUM_JOINTS

TINY = ["--widths", "8,16", "--num-modules", "1", "--batch-size", "8", "--threads", "1", "--quiet", "--lr", "0.005"]


def _frame(rng: np.random.Generator, width: int, height: int, empty: bool) -> dict[str, np.ndarray]:
    """A noisy dark frame with an orange rectangle as the 'diver' (or none), labelled as make_detector_data does."""
    image = rng.integers(20, 60, (height, width, 3)).astype(np.uint8)
    box, pixels = np.full(4, np.nan, np.float32), 0
    if not empty:
        w, h = rng.uniform(0.2, 0.5) * width, rng.uniform(0.2, 0.5) * height
        c0, r0 = int(rng.uniform(0, width - w)), int(rng.uniform(0, height - h))
        c1, r1 = c0 + int(w), r0 + int(h)
        image[r0:r1, c0:c1] = (220, 160, 40)
        box, pixels = np.array([c0 - 0.5, r0 - 0.5, c1 - 0.5, r1 - 0.5], np.float32), (r1 - r0) * (c1 - c0)
    return {
        "images": image, "joints_px": np.zeros((NUM_JOINTS, 2), np.float32), "in_image": np.ones(NUM_JOINTS, bool),
        "occluded": np.zeros(NUM_JOINTS, bool), "box_px": box, "diver_pixels": np.int32(pixels),
        "range_m": np.float32(rng.uniform(2.0, 12.0)), "visibility_range_m": np.float32(20.0),
    }  # fmt: skip


def _write_dataset(folder: Path, frames: int, seed: int, width: int = 160, height: int = 120) -> Path:
    """A dataset folder in make_detector_data's format: every fourth frame empty."""
    rng = np.random.default_rng(seed)
    made = [_frame(rng, width, height, i % 4 == 3) for i in range(frames)]
    spec = DatasetSpec(seed=seed, frames=frames, shard_size=frames, width=width, height=height)
    write_json(folder / MANIFEST, manifest_for(spec, "hand-made by the test"))
    arrays = {"frame_index": np.arange(frames, dtype=np.int64)}
    for key in made[0]:
        arrays[key] = np.stack([f[key] for f in made])
    write_atomic(shard_path(folder, 0), npz_bytes(arrays))
    return folder


def test_letterbox_keeps_the_aspect_and_maps_points_both_ways():
    box = Letterbox.fit(640, 360, 160, 120)  # 16:9 into 4:3: bars top and bottom
    assert box.scale == pytest.approx(0.25) and box.offset_x == 0 and box.offset_y == (120 - 90) // 2
    points = np.array([[-0.5, -0.5], [639.5, 359.5], [100.25, 33.0]])
    np.testing.assert_allclose(box.to_frame(box.to_input(points)), points, atol=1e-12)
    # Frame edges land on the scaled image's edges inside the bars.
    np.testing.assert_allclose(box.to_input(points[:2]), [[-0.5, 14.5], [159.5, 104.5]], atol=1e-12)
    frame = np.full((360, 640, 3), 200, np.uint8)
    image = box.apply(frame)
    assert image.shape == (120, 160, 3) and image[:15].max() == 0 and image[105:].max() == 0
    assert image[15:105].min() == 200
    with pytest.raises(ValueError, match=r"localiser frame must be \(360, 640, 3\) uint8"):
        box.apply(np.zeros((480, 640, 3), np.uint8))


def test_box_iou_of_known_boxes():
    a = np.array([0.0, 0.0, 10.0, 10.0])
    assert box_iou(a, a) == pytest.approx(1.0)
    assert box_iou(a, [5.0, 0.0, 15.0, 10.0]) == pytest.approx(50 / 150)
    assert box_iou(a, [20.0, 20.0, 30.0, 30.0]) == 0.0
    assert box_iou(a, np.full(4, np.nan)) == 0.0


def _output_for(centre_in: np.ndarray, size_in: np.ndarray, letterbox: Letterbox, peak: float) -> np.ndarray:
    """A network output with a centre Gaussian of height ``peak`` and the log size at every cell."""
    h, w = letterbox.input_height // LOCALISER_STRIDE, letterbox.input_width // LOCALISER_STRIDE
    heat = peak * gaussian_heatmaps(crop_to_heatmap(centre_in, LOCALISER_STRIDE)[None], (h, w))[0]
    logits = np.log(np.clip(heat, 1e-9, None) / np.clip(1 - heat, 1e-9, None))
    out = np.empty((1, 3, h, w))
    out[0, 0], out[0, 1], out[0, 2] = logits, np.log(size_in[0]), np.log(size_in[1])
    return out


def test_decoding_recovers_the_box_and_says_none_below_the_threshold():
    letterbox = Letterbox.fit(640, 480, 160, 120)
    true_box = np.array([201.5, 103.5, 361.5, 383.5])  # frame px, pixel edges
    box_in = letterbox.box_to_input(true_box)
    centre_in, size_in = 0.5 * (box_in[:2] + box_in[2:]), box_in[2:] - box_in[:2]
    (found,) = decode_localiser(_output_for(centre_in, size_in, letterbox, 0.9), letterbox, 0.5)
    assert found is not None and found.confidence == pytest.approx(0.9, abs=0.05)
    np.testing.assert_allclose(found.box_px, true_box, atol=0.5)  # DARK on a clean Gaussian: sub-pixel
    assert decode_localiser(_output_for(centre_in, size_in, letterbox, 0.3), letterbox, 0.5) == [None]
    # A box reaching past the frame is clipped to it: a box is never outside the image.
    (edge,) = decode_localiser(_output_for(np.array([2.0, 60.0]), np.array([40.0, 30.0]), letterbox, 0.9),
                               letterbox, 0.5)  # fmt: skip
    assert edge is not None and edge.box_px[0] == -0.5 and edge.box_px[2] > 50


def test_weights_round_trip_and_a_bad_file_is_one_line(tmp_path):
    torch.manual_seed(0)
    model = LocaliserNet(widths=(8, 16), num_modules=1)
    path = tmp_path / "loc.pt"
    save_localiser_weights(path, localiser_payload(model, 1.5, 0.42, {"command": "test"}))
    loaded = load_localiser(path)
    assert loaded.min_confidence == 0.42 and loaded.model.widths == (8, 16) and not loaded.model.training
    frame = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    a, b = Localiser(model.eval(), 0.0).raw_output([frame])[0], Localiser.from_weights(path).raw_output([frame])[0]
    np.testing.assert_array_equal(a, b)
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(WeightsFileError, match=r"^localiser weights '.*bad.pt': not a readable torch file"):
        load_localiser(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"localiser input must be a float tensor of shape \(N, 3, 120, 160\)"):
        model(torch.zeros(1, 3, 128, 128))


def test_the_loss_falls_when_the_net_fits_a_fixed_batch(tmp_path):
    frames = train_localiser.load_frames(_write_dataset(tmp_path, 8, seed=2), 160, 120)
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads on a shared 2-core machine run ten times slower
    model = LocaliserNet(widths=(8, 16), num_modules=1)
    optimiser = torch.optim.Adam(model.parameters(), lr=0.01)
    batch = train_localiser._batch(frames, np.arange(8), np.random.default_rng(0), model.output_size, 1.5)
    losses = []
    try:
        for _ in range(25):
            loss, _, _ = train_localiser.localiser_loss(model(batch[0]), *batch[1:])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
    finally:
        torch.set_num_threads(threads)
    assert losses[-1] < 0.3 * losses[0]


def test_mirror_augmentation_moves_the_box_with_the_pixels(tmp_path):
    frames = train_localiser.load_frames(_write_dataset(tmp_path, 8, seed=4), 160, 120)
    inputs, heatmaps, positive, size_and_cell, present = train_localiser._batch(
        frames, np.arange(8), np.random.default_rng(3), (30, 40), 1.5
    )
    for i in np.flatnonzero(present.numpy()):
        # The positive cell sits on the orange rectangle: high red (normalised) in the input there.
        cx, cy = size_and_cell[i, 2:].long().tolist()
        patch = inputs[i, 0, 4 * cy : 4 * cy + 4, 4 * cx : 4 * cx + 4]
        assert float(patch.mean()) > 0.0 and float(heatmaps[i].max()) == 1.0 and float(positive[i].sum()) == 1.0


def test_metrics_count_detections_false_positives_and_wrong_boxes(tmp_path):
    frames = train_localiser.load_frames(_write_dataset(tmp_path, 8, seed=5), 160, 120)
    boxes = frames.boxes_px.copy()
    confidence = np.full(8, 0.9)
    boxes[3] = [0.0, 0.0, 30.0, 30.0]  # frame 3 is empty: a box there is a false positive
    boxes[0] = boxes[0] + [200.0, 0.0, 200.0, 0.0]  # off the diver: a wrong box
    confidence[1] = 0.2  # below the threshold: not given
    confidence[[0, 3]] = 0.6
    m = train_localiser.evaluate(boxes, confidence, frames, 0.5)
    assert (m.frames, m.present_frames, m.empty_frames) == (8, 6, 2)
    assert m.detection_rate == pytest.approx(4 / 6) and m.false_positive_rate == pytest.approx(1 / 2)
    assert m.wrong_box_rate == pytest.approx(2 / 8) and m.bands["all"][0] == 6
    threshold, met = train_localiser.calibrate(boxes, confidence, frames, 0.0, np.ones(8, bool))
    assert (threshold, met) == (0.65, True)  # the wrong boxes are 0.6-confident: 0.65 is the first to drop them
    assert train_localiser.calibrate(boxes, np.full(8, 0.99), frames, 0.0, np.ones(8, bool)) == (0.95, False)


@pytest.mark.slow
def test_training_command_end_to_end_and_resume_gives_the_uninterrupted_run(tmp_path, monkeypatch):
    data, val = _write_dataset(tmp_path / "train", 30, seed=0), _write_dataset(tmp_path / "val", 12, seed=1)
    common = ["--data", str(data), "--val-data", str(val), "--steps", "6", *TINY]
    straight = tmp_path / "straight" / "loc.pt"
    assert train_localiser.main([*common, "--out", str(straight), "--checkpoint-dir", str(tmp_path / "c1")]) == 0
    card = straight.with_suffix(".md").read_text()
    assert "# Person localiser" in card and "| paper close |" in card and "Few empty frames" in card
    localiser = Localiser.from_weights(straight)
    assert 0.05 <= localiser.min_confidence <= 0.95
    assert load_localiser(straight).training["steps"] == 6

    real_loss, calls = train_localiser.localiser_loss, []

    def interrupted_loss(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(signal.SIGINT)  # Ctrl-C during the third step: it finishes, then the run stops
        return real_loss(*args, **kwargs)

    resumed = tmp_path / "resumed" / "loc.pt"
    args = [*common, "--out", str(resumed), "--checkpoint-dir", str(tmp_path / "c2")]
    monkeypatch.setattr(train_localiser, "localiser_loss", interrupted_loss)
    with pytest.raises(SystemExit, match="interrupted at step 3; .*last.pt holds it"):
        train_localiser.main(args)
    monkeypatch.setattr(train_localiser, "localiser_loss", real_loss)
    assert train_localiser.main(args) == 0
    a, b = load_localiser(straight).model.state_dict(), load_localiser(resumed).model.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6)
    with pytest.raises(SystemExit, match=r"made with other options \(lr 0.004 here, 0.005 there\)"):
        train_localiser.main([*args, "--lr", "0.004"])
