"""The detector training command and its data path: labels through augmentation, PCK, end to end, resume."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from diverfollow.io import write_atomic, write_json
from diverfollow.perception import train_detector
from diverfollow.perception.detector_data import MANIFEST, DatasetSpec, manifest_for, npz_bytes, shard_path
from diverfollow.perception.detector_dataset import Augmentation, DatasetError, KeypointCrops, ShardReader
from diverfollow.perception.detector_weights import load_detector
from diverfollow.perception.keypoint_detector import TorchKeypointDetector
from diverfollow.skeleton import FLIP_PERMUTATION, JOINT_INDEX, NUM_JOINTS

LWRIST, RWRIST = JOINT_INDEX["LWrist"], JOINT_INDEX["RWrist"]
TINY = ["--widths", "8,16", "--num-modules", "1", "--input-size", "64", "--store-size", "80", "--batch-size", "8",
        "--threads", "1", "--quiet", "--lr", "0.003"]  # fmt: skip


def _blob(image: np.ndarray, channel: int, centre: np.ndarray, sigma: float = 2.5, peak: float = 200.0) -> None:
    rows, cols = np.mgrid[: image.shape[0], : image.shape[1]]
    blob = peak * np.exp(-((cols - centre[0]) ** 2 + (rows - centre[1]) ** 2) / (2 * sigma**2))
    image[..., channel] = np.maximum(image[..., channel], blob.round()).astype(np.uint8)


def _write_dataset(folder: Path, frames: list[dict[str, np.ndarray]], width: int = 320, height: int = 240) -> None:
    """A dataset folder in make_detector_data's format from hand-made frames (one shard)."""
    spec = DatasetSpec(seed=0, frames=len(frames), shard_size=len(frames), width=width, height=height)
    write_json(folder / MANIFEST, manifest_for(spec, "hand-made by the test"))
    arrays = {"frame_index": np.arange(len(frames), dtype=np.int64)}
    for key in frames[0]:
        arrays[key] = np.stack([f[key] for f in frames])
    write_atomic(shard_path(folder, 0), npz_bytes(arrays))


def _dotted_frame(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A black frame, a red dot at the left wrist, a green one at the right wrist; the other joints near them."""
    centre = np.array([160.0, 120.0]) + rng.uniform(-20, 20, 2)
    joints = centre + rng.uniform(-25, 25, (NUM_JOINTS, 2))
    image = np.zeros((240, 320, 3), np.uint8)
    _blob(image, 0, joints[LWRIST])
    _blob(image, 1, joints[RWRIST])
    return {
        "images": image, "joints_px": joints.astype(np.float32), "in_image": np.ones(NUM_JOINTS, bool),
        "occluded": np.zeros(NUM_JOINTS, bool), "box_px": np.array([*(centre - 40), *(centre + 40)], np.float32),
        "diver_pixels": np.int32(5000), "range_m": np.float32(4.0), "visibility_range_m": np.float32(20.0),
    }  # fmt: skip


def _centroid(channel: np.ndarray) -> np.ndarray:
    weights = channel.astype(np.float64)
    rows, cols = np.mgrid[: channel.shape[0], : channel.shape[1]]
    return np.array([(weights * cols).sum(), (weights * rows).sum()]) / weights.sum()


def test_augmentation_moves_the_labels_with_the_pixels(tmp_path):
    rng = np.random.default_rng(3)
    _write_dataset(tmp_path, [_dotted_frame(rng) for _ in range(6)])
    crops = KeypointCrops(ShardReader(tmp_path), input_size=128, store_size=160)
    geometric = dataclasses.replace(Augmentation(), brightness=0.0, contrast=0.0, colour=0.0)
    batch = crops.batch(np.tile(np.arange(6), 5), np.random.default_rng(0), geometric)
    flipped = 0
    for crop, points in zip(batch.crops, batch.keypoints_crop, strict=True):
        red, green = _centroid(crop[..., 0]), _centroid(crop[..., 1])
        # A mirror swaps the wrists' labels: the left wrist's dot is then the right wrist's label.
        mirrored = np.linalg.norm(red - points[RWRIST]) < np.linalg.norm(red - points[LWRIST])
        flipped += mirrored
        np.testing.assert_allclose(red, points[RWRIST if mirrored else LWRIST], atol=0.15)
        np.testing.assert_allclose(green, points[LWRIST if mirrored else RWRIST], atol=0.15)
    assert 0 < flipped < len(batch.crops)
    assert FLIP_PERMUTATION[LWRIST] == RWRIST
    # Targets peak where the labels are (heatmap px = (crop px - 1.5) / 4), weights 1 for visible joints in the crop.
    inside = batch.weights > 0
    assert inside.mean() > 0.9 and set(np.unique(batch.weights)) <= {0.0, 1.0}


def test_same_seed_same_batch_and_occluded_joints_weigh_less(tmp_path):
    rng = np.random.default_rng(4)
    frames = [_dotted_frame(rng) for _ in range(4)]
    frames[0]["occluded"][[2, 5]] = True
    frames[0]["in_image"][7] = False
    _write_dataset(tmp_path, frames)
    crops = KeypointCrops(ShardReader(tmp_path), input_size=64, store_size=80, occluded_weight=0.5)
    first = crops.batch(np.arange(4), np.random.default_rng(9), Augmentation())
    again = crops.batch(np.arange(4), np.random.default_rng(9), Augmentation())
    np.testing.assert_array_equal(first.crops, again.crops)
    np.testing.assert_array_equal(first.heatmaps, again.heatmaps)
    plain = crops.batch(np.arange(4), np.random.default_rng(9), Augmentation.none())
    assert plain.weights[0, 2] == plain.weights[0, 5] == 0.5 and plain.weights[0, 7] == 0.0
    assert plain.weights[0, 0] == 1.0 and plain.heatmaps[0, 7].max() == 0.0


def test_frames_the_detector_cannot_see_are_skipped(tmp_path):
    rng = np.random.default_rng(5)
    frames = [_dotted_frame(rng) for _ in range(4)]
    frames[1]["box_px"][:] = np.nan
    frames[2]["in_image"][3:] = False  # 3 visible joints
    frames[3]["range_m"] = np.float32(25.0)  # beyond the visibility range of 20 m
    _write_dataset(tmp_path, frames)
    crops = KeypointCrops(ShardReader(tmp_path), input_size=64, store_size=80)
    assert len(crops) == 1 and crops.frame_index.tolist() == [0]
    assert crops.skipped == {"no diver box": 1, "too few visible joints": 1, "beyond the visibility range": 1}


def test_several_datasets_are_one_training_set_in_order(tmp_path):
    rng = np.random.default_rng(6)
    first, second = [_dotted_frame(rng) for _ in range(3)], [_dotted_frame(rng) for _ in range(2)]
    second[0]["box_px"][:] = np.nan  # skipped, and counted, in the second set too
    _write_dataset(tmp_path / "a", first)
    _write_dataset(tmp_path / "b", second)
    crops = KeypointCrops([ShardReader(tmp_path / "a"), ShardReader(tmp_path / "b")], input_size=64, store_size=80)
    assert len(crops) == 4 and crops.frames_read == 5 and crops.skipped["no diver box"] == 1
    assert crops.dataset.tolist() == [0, 0, 0, 1] and crops.frame_index.tolist() == [0, 1, 2, 1]
    np.testing.assert_array_equal(crops.joints_px[3], second[1]["joints_px"])
    alone = KeypointCrops(ShardReader(tmp_path / "b"), input_size=64, store_size=80)
    np.testing.assert_array_equal(alone.regions[0], crops.regions[3])
    opts = train_detector.TrainDetectorOptions(data=f"{tmp_path / 'a'}, {tmp_path / 'b'},", val_data="v")
    assert opts.data_folders == (str(tmp_path / "a"), str(tmp_path / "b"))
    with pytest.raises(ValueError, match="at least one dataset reader"):
        KeypointCrops([], input_size=64, store_size=80)


def test_reader_refuses_an_incomplete_dataset_in_one_line(tmp_path):
    _write_dataset(tmp_path, [_dotted_frame(np.random.default_rng(0))])
    shard_path(tmp_path, 0).unlink()
    with pytest.raises(DatasetError, match=r"1 of its 1 shards are missing \(first: shard_00000.npz\)"):
        ShardReader(tmp_path)
    with pytest.raises(DatasetError, match="no such folder"):
        ShardReader(tmp_path / "absent")


def test_pck_on_a_hand_made_case():
    box = np.array([[0.0, 0.0, 60.0, 80.0]])  # diagonal 100 px: PCK@0.05 threshold 5 px
    truth = np.zeros((1, NUM_JOINTS, 2))
    predicted = truth.copy()
    predicted[0, :, 0] = 10.0  # every joint 10 px off ...
    predicted[0, 0] = [3.0, 4.0]  # ... but joint 0 (5 px: a hit)
    predicted[0, 1] = [3.0, 4.1]  # joint 1 just outside
    predicted[0, 2] = [0.0, 0.0]  # exact, but reported missing
    predicted[0, 3] = [0.0, 0.0]  # exact, but not visible: not counted
    visible = np.ones((1, NUM_JOINTS), bool)
    visible[0, 3] = False
    missing = np.zeros((1, NUM_JOINTS), bool)
    missing[0, 2] = True
    hits = train_detector.pck_hits(predicted, truth, visible, missing, box)
    assert hits[0].tolist() == [True] + [False] * (NUM_JOINTS - 1)
    assert hits.sum() / visible.sum() == pytest.approx(1 / 15)
    bands = train_detector.band_of(np.array([3.0, 5.0, 11.0, 8.0]))
    assert bands.tolist() == ["close", "medium", "long", ""]


def test_bad_options_give_one_line_errors(tmp_path):
    with pytest.raises(SystemExit, match="^error: --data is required"):
        train_detector.main(["--val-data", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"^error: dataset '.*absent': no such folder"):
        train_detector.main(["--data", str(tmp_path / "absent"), "--val-data", str(tmp_path), "--out",
                             str(tmp_path / "d.pt")])  # fmt: skip
    with pytest.raises(SystemExit, match="^error: --resume: no checkpoint"):
        train_detector.main(["--data", "a", "--val-data", "b", "--out", str(tmp_path / "d.pt"), "--resume"])
    with pytest.raises(SystemExit, match="^error: --widths must be two or more"):
        train_detector.main(["--data", "a", "--val-data", "b", "--widths", "32"])


@pytest.fixture(scope="module")
def rendered_dataset(tmp_path_factory):
    from diverfollow.perception import make_detector_data

    folder = tmp_path_factory.mktemp("det_tiny")
    make_detector_data.main(["--out", str(folder), "--frames", "30", "--shard-size", "15", "--seed", "5",
                             "--width", "320", "--height", "240", "--no-progress"])  # fmt: skip
    return folder


def _run(data: Path, out: Path, *extra: str) -> int:
    return train_detector.main([*TINY, "--data", str(data), "--val-data", str(data), "--out", str(out), *extra])


@pytest.mark.gl
@pytest.mark.slow
def test_command_end_to_end_and_resume_repeats_an_uninterrupted_run(rendered_dataset, tmp_path, capsys):
    whole = tmp_path / "whole" / "det.pt"
    assert _run(rendered_dataset, whole, "--epochs", "2") == 0
    assert "wrote" in capsys.readouterr().out
    loaded = load_detector(whole)
    assert loaded.model.widths == (8, 16) and loaded.model.input_size == 64 and not loaded.model.training
    assert loaded.training["best_epoch"] in (1, 2) and "--epochs 2" in loaded.training["command"]
    detector = TorchKeypointDetector.from_weights(whole)
    frame = next(ShardReader(rendered_dataset).frames())
    assert detector.detect(frame.image, (100, 80, 180, 160)).keypoints_px.shape == (NUM_JOINTS, 2)
    card = whole.with_suffix(".md").read_text()
    for expected in ("PCK@0.05", "close (2.64–3.50 m)", "all usable frames", "Seed 0", "| 2 |", "crops/s",
                     "Trained on CPU", "seed 5"):  # fmt: skip
        assert expected in card

    # Stopped by the budget after epoch 1 (the first epoch always runs; a second never fits 6 ms) ...
    split = tmp_path / "split" / "det.pt"
    assert _run(rendered_dataset, split, "--epochs", "2", "--minutes", "0.0001") == 0
    assert train_detector.read_checkpoint(Path(str(split)[:-3] + ".ckpt.pt"))["epoch"] == 1
    assert "stopped after epoch 1 of 2" in split.with_suffix(".md").read_text()
    # ... then resumed: the same weights, bit for bit.
    assert _run(rendered_dataset, split, "--epochs", "2", "--resume") == 0
    ours = train_detector.read_checkpoint(Path(str(split)[:-3] + ".ckpt.pt"))
    theirs = train_detector.read_checkpoint(Path(str(whole)[:-3] + ".ckpt.pt"))
    assert ours["epoch"] == theirs["epoch"] == 2
    for name, tensor in theirs["state_dict"].items():
        assert torch.equal(ours["state_dict"][name], tensor), name
    assert [r["train_loss"] for r in ours["history"]] == [r["train_loss"] for r in theirs["history"]]
    assert "Earlier training of these weights" in split.with_suffix(".md").read_text()
    # A resume with other options is refused in one line.
    with pytest.raises(SystemExit, match=r"^error: detector checkpoint .*--resume needs the checkpoint's options "
                                         r"\(--lr 0.01 here, 0.003 there\)"):  # fmt: skip
        _run(rendered_dataset, split, "--epochs", "2", "--resume", "--lr", "0.01")

    # Fine-tuning from shipped weights starts from them and names them in the card's lineage.
    tuned = tmp_path / "tuned" / "det.pt"
    assert _run(rendered_dataset, tuned, "--epochs", "1", "--lr", "1e-9", "--init-weights", str(whole)) == 0
    start = load_detector(whole).model.state_dict()
    for name, tensor in load_detector(tuned).model.state_dict().items():
        if tensor.is_floating_point() and "running" not in name:  # BN statistics move without the optimiser
            torch.testing.assert_close(tensor, start[name], atol=1e-5, rtol=0), name
    card = tuned.with_suffix(".md").read_text()
    assert "Earlier training of these weights" in card and f"`{whole}` were this run's --init-weights" in card
    with pytest.raises(SystemExit, match=r"^error: detector weights .*--init-weights has the architecture"):
        _run(rendered_dataset, tmp_path / "other" / "det.pt", "--widths", "8,24", "--init-weights", str(whole))
    # More branches: the net grows from the weights (the same heatmaps until it trains; detector_net's test).
    grown = tmp_path / "grown" / "det.pt"
    # It validates with the flip test when asked, and the weights file says so.
    assert _run(rendered_dataset, grown, "--epochs", "1", "--widths", "8,16,32", "--init-weights", str(whole),
                "--flip-test") == 0  # fmt: skip
    assert load_detector(grown).model.widths == (8, 16, 32) and load_detector(grown).flip_test
    # Two training folders (here the same one twice): one set, both named in the card.
    both = tmp_path / "both" / "det.pt"
    assert train_detector.main([*TINY, "--data", f"{rendered_dataset},{rendered_dataset}", "--val-data",
                                str(rendered_dataset), "--out", str(both), "--epochs", "1"]) == 0  # fmt: skip
    card = both.with_suffix(".md").read_text()
    assert "* Training (1 of 2):" in card and "* Training (2 of 2):" in card
    assert not load_detector(whole).flip_test
    card = grown.with_suffix(".md").read_text()
    assert f"`{whole}` were this run's --init-weights" in card and "(flip test:" in card


def test_foreground_weighted_loss_is_the_weighted_sum_of_its_pixels() -> None:
    target = torch.zeros(1, 2, 4, 4)
    target[0, 0, 1, 2] = 1.0
    predicted = torch.full((1, 2, 4, 4), 0.5)
    weights = torch.tensor([[1.0, 0.5]])
    plain = train_detector.weighted_mse(predicted, target, weights)
    assert float(plain) == pytest.approx((16 * 0.25 + 16 * 0.5 * 0.25) / 32)
    weighted = train_detector.weighted_mse(predicted, target, weights, foreground_weight=9.0)
    # only the peak pixel (target 1) of the weighted joint gains (1 + 9·1)
    assert float(weighted) == pytest.approx(float(plain) + 9.0 * 0.25 / 32)
    with pytest.raises(ValueError, match="--foreground-weight must be >= 0"):
        train_detector.TrainDetectorOptions(data="x", val_data="y", foreground_weight=-1.0)
