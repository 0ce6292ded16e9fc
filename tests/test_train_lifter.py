"""Tiny-budget tests of the lifter training command and of the weights loader."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from diverfollow.perception import train_lifter
from diverfollow.perception.lifter import TemporalLifter, lift_sequence
from diverfollow.perception.lifter_weights import WeightsFileError, load_lifter, read_weights
from diverfollow.perception.streaming import StreamingLifter
from diverfollow.perception.train_lifter import TrainLifterOptions
from diverfollow.skeleton import HIP

TINY = ["--channels", "16", "--filter-widths", "3,3", "--train-sequences", "6", "--frames", "40",
        "--val-sequences", "4", "--batch-size", "256", "--lr", "0.003", "--threads", "1", "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("weights")
    code = train_lifter.main([*TINY, "--epochs", "3", "--seed", "5", "--out", str(out)])
    assert code == 0
    return out


def test_smoke_run_writes_weights_and_card_atomically(tmp_path):
    out = tmp_path / "w"
    assert train_lifter.main([*TINY, "--epochs", "1", "--out", str(out)]) == 0
    weights = out / "videopose5ch_c16_w33_10hz.pt"
    card = (out / "README.md").read_text()
    assert weights.stat().st_size > 1_000
    assert (out / "checkpoints" / "best.pt").is_file() and (out / "checkpoints" / "last.pt").is_file()
    assert not list(tmp_path.glob("**/.*tmp")), "a temporary file of an atomic write was left behind"
    for expected in ("--channels 16", "Seed 0", "| 1 |", "Detector noise", "Machine", "receptive field | 9 frames",
                     "3D MPJPE (mm)", "refined 2D (px)"):  # fmt: skip
        assert expected in card
    model = load_lifter(weights, camera_rate_hz=10.0)
    assert model.receptive_field == 9 and model.channels == 16 and not model.training


def test_validation_mpjpe_is_finite_and_decreases(tiny_run):
    payload = read_weights(tiny_run / "checkpoints" / "last.pt")
    assert payload["training"]["epoch"] == 3
    card = (tiny_run / "README.md").read_text()
    rows = [line.split("|") for line in card.splitlines() if line.startswith("| ") and line[2].isdigit()]
    mpjpe = [float(r[5]) for r in rows]
    loss = [float(r[4]) for r in rows]
    assert len(mpjpe) == 3 and all(np.isfinite(mpjpe))
    assert mpjpe[-1] < mpjpe[0] and loss[-1] < loss[0]


def test_load_lifter_round_trips(tiny_run):
    weights = tiny_run / "videopose5ch_c16_w33_10hz.pt"
    payload = read_weights(weights)
    reference = TemporalLifter(filter_widths=(3, 3), channels=16)
    reference.load_state_dict(payload["state_dict"])
    reference.eval()
    model = load_lifter(weights)
    keypoints = np.random.default_rng(0).normal(scale=0.2, size=(30, 16, 2)).astype(np.float32)
    out = lift_sequence(model, keypoints)
    np.testing.assert_array_equal(out, lift_sequence(reference, keypoints))
    # The shipped model is used in streaming form: it must agree with the full-sequence form.
    stream = StreamingLifter(model)
    streamed = np.stack([stream.push(k).pose for k in keypoints])
    np.testing.assert_allclose(streamed, out, atol=1e-4)
    assert payload["camera_rate_hz"] == 10.0 and payload["receptive_field"] == 9


def test_corrupt_or_mismatched_weights_give_clear_errors(tiny_run, tmp_path):
    weights = tiny_run / "videopose5ch_c16_w33_10hz.pt"
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(weights.read_bytes()[:200])
    with pytest.raises(ValueError, match=r"corrupt\.pt.*not a readable torch file"):
        load_lifter(corrupt)
    text = tmp_path / "text.pt"
    text.write_text("not weights")
    with pytest.raises(ValueError, match="text.pt"):
        load_lifter(text)
    with pytest.raises(ValueError, match="no such file"):
        load_lifter(tmp_path / "absent.pt")

    payload = read_weights(weights)
    wrong_shape = dict(payload, model_config=dict(payload["model_config"], channels=32))
    torch.save(wrong_shape, tmp_path / "shape.pt")
    with pytest.raises(ValueError, match=r"shape\.pt.*tensor 'expand_conv.weight' has shape"):
        load_lifter(tmp_path / "shape.pt")
    missing = dict(payload, state_dict={k: v for k, v in payload["state_dict"].items() if k != "shrink.bias"})
    torch.save(missing, tmp_path / "missing.pt")
    with pytest.raises(ValueError, match=r"missing \['shrink.bias'\]"):
        load_lifter(tmp_path / "missing.pt")
    no_field = {k: v for k, v in payload.items() if k != "model_config"}
    torch.save(no_field, tmp_path / "nofield.pt")
    with pytest.raises(ValueError, match="missing field 'model_config'"):
        load_lifter(tmp_path / "nofield.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="expected format"):
        load_lifter(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="trained at 10 Hz but the camera runs at 20 Hz"):
        load_lifter(weights, camera_rate_hz=20.0)


class _WritesAFileWhenUnpickled:
    """A crafted payload: unpickling it with weights_only=False would create ``path``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def test_a_crafted_pickle_is_refused_and_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "created_by_the_pickle"
    crafted = tmp_path / "crafted.pt"
    torch.save({"format": "diverfollow.videopose5ch/1", "payload": _WritesAFileWhenUnpickled(marker)}, crafted)
    with pytest.raises(WeightsFileError, match=r"crafted\.pt.*refused: it holds a pickled Python object \(\S*open\)"):
        load_lifter(crafted)
    assert not marker.exists()
    # Through the command: one line naming the file, no traceback, no advice to disable the check.
    argv = [*TINY, "--epochs", "1", "--init-weights", str(crafted), "--out", str(tmp_path / "o")]
    assert train_lifter.main(argv) == 2
    err = capsys.readouterr().err
    assert not marker.exists() and not (tmp_path / "o").exists()
    assert err.count("\n") == 1 and err.startswith("train_lifter: error: lifter weights") and str(crafted) in err
    assert "weights_only" not in err and "Traceback" not in err


@pytest.mark.parametrize("kind", ["missing", "empty", "truncated", "garbage", "directory", "raw_pickle", "not_weights"])
def test_bad_init_weights_give_one_line_and_no_traceback(kind, tiny_run, tmp_path, capsys):
    import pickle

    good = (tiny_run / "videopose5ch_c16_w33_10hz.pt").read_bytes()
    path = tmp_path / f"{kind}.pt"
    expected = {
        "missing": "no such file",
        "empty": "empty file",
        "truncated": "not a readable torch file",
        "garbage": "not a readable torch file",
        "directory": "not a file",
        "raw_pickle": "not a readable torch file",
        "not_weights": "expected format",
    }[kind]
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif kind == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "directory":
        path.mkdir()
    elif kind == "raw_pickle":
        path.write_bytes(pickle.dumps({"format": "diverfollow.videopose5ch/1"}))
    elif kind == "not_weights":
        torch.save({"weights": torch.zeros(3)}, path)
    out = tmp_path / "out"
    assert train_lifter.main([*TINY, "--epochs", "1", "--init-weights", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"train_lifter: error: lifter weights {str(path)!r}: ") and expected in err
    assert "Traceback" not in err and "weights_only" not in err
    assert not out.exists(), "a bad --init-weights must fail before any output is written"


def test_init_weights_of_another_size_give_one_line(tiny_run, tmp_path, capsys):
    weights = str(tiny_run / "videopose5ch_c16_w33_10hz.pt")
    argv = [*TINY, "--channels", "8", "--epochs", "1", "--init-weights", weights, "--out", str(tmp_path)]
    assert train_lifter.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "videopose5ch 16-channel" in err and "videopose5ch 8-channel" in err


def test_card_states_what_the_run_measured(tiny_run):
    card = (tiny_run / "README.md").read_text()
    payload = read_weights(tiny_run / "videopose5ch_c16_w33_10hz.pt")["training"]
    assert "no GPU" not in card and "MEASURED.md" not in card and "420 windows/s" not in card
    assert f"Trained on {payload['device']}" in card and payload["device"].startswith("CPU ")
    assert payload["train_windows"] > 0 and payload["train_loop_seconds"] > 0
    rate = payload["train_windows"] / payload["train_loop_seconds"]
    assert f"for {payload['train_windows']} windows: {rate:.0f}\nwindows/s" in card
    assert f"({payload['wall_seconds']:.0f} s)" in card


def test_saving_refuses_a_payload_the_loader_would_refuse(tmp_path):
    from diverfollow.perception.lifter_weights import save_weights

    with pytest.raises(ValueError, match="more than tensors and plain values"):
        save_weights(tmp_path / "w.pt", {"format": "x", "object": _WritesAFileWhenUnpickled(tmp_path / "m")})
    assert not (tmp_path / "w.pt").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--filter-widths", "3,4"], "--filter-widths must be comma-separated odd"),
        (["--filter-widths", "three"], "--filter-widths must be comma-separated odd"),
        (["--channels", "0"], "--channels must be an integer >= 1"),
        (["--lambda-3d", "1.5"], r"--lambda-3d must be in \[0, 1\]"),
        (["--terrestrial-fraction", "-0.1"], "--terrestrial-fraction"),
        (["--lr-decay", "0"], "--lr-decay"),
        (["--max-minutes", "-1"], "--max-minutes"),
        (["--bone-weight", "-1"], "--bone-weight must be >= 0"),
        (["--bone-weight", "nan"], "--bone-weight must be >= 0"),
        (["--size-weight", "-0.5"], "--size-weight must be >= 0"),
        (["--size-weight", "inf"], "--size-weight must be >= 0"),
        (["--follow-views", "1.5"], "--follow-views must be in"),
        (["--follow-views", "0.6", "--station-views", "0.5"], r"--station-views must be in \[0, 1 - --follow-views"),
        (["--station-motions", "-0.1"], "--station-motions must be in"),
        (["--range-balance"], "--range-balance needs --samples-per-epoch >= 1"),
        (["--camera-range", "1.5"], "--camera-range must be min,max in m"),
        (["--camera-range", "0.2,12"], "--camera-range must be min,max in m"),
        (["--station-range", "5,2"], "--station-range must be min,max in m"),
        (["--station-range", "nan,5"], "--station-range must be min,max in m"),
    ],
)
def test_bad_options_give_clear_errors(argv, message, capsys):
    assert train_lifter.main(argv) == 2
    assert "train_lifter: error:" in capsys.readouterr().err
    with pytest.raises(ValueError, match=message):
        train_lifter.parse_options(TrainLifterOptions, argv, "")


def test_unknown_augmentation_is_refused(capsys):
    with pytest.raises(SystemExit):
        train_lifter.main(["--augment", "flip"])
    assert "invalid choice" in capsys.readouterr().err


def test_unknown_selection_score_is_refused(capsys):
    with pytest.raises(SystemExit):
        train_lifter.main(["--select-by", "add"])
    assert "--select-by: invalid choice: 'add'" in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"^--select-by must be one of mpjpe, translation, got 'add'$"):
        TrainLifterOptions(select_by="add")


#: Windows per range bin of the toy set: skewed as the depth augmentation skews them, few close and most far.
SKEWED_COUNTS = (100, 300, 600, 1000, 1500, 2500, 4000, 10000)


def _skewed_ranges() -> np.ndarray:
    """Window ranges (m) from 2 to 16 m, SKEWED_COUNTS[b] of them in the b-th of 8 log-spaced bins, shuffled."""
    ratio = 2.0 ** (3 / 8)
    ranges = np.concatenate([np.full(n, 2.0 * ratio ** (b + 0.5)) for b, n in enumerate(SKEWED_COUNTS)])
    ranges[0], ranges[-1] = 2.0, 16.0  # the outer edges
    return np.random.default_rng(3).permutation(ranges)


def test_range_bins_are_log_spaced_between_the_quantiles():
    from diverfollow.perception.lifter_windows import range_bins

    ranges = _skewed_ranges()
    bins = range_bins(ranges)
    low, high = np.quantile(ranges, [0.01, 0.99])
    np.testing.assert_allclose(bins.edges_m, np.geomspace(low, high, 9))
    assert bins.counts.sum() == len(ranges) and bins.bin_of.min() == 0 and bins.bin_of.max() == 7
    np.testing.assert_array_equal(range_bins(ranges, quantiles=(0.0, 1.0)).counts, SKEWED_COUNTS)
    with pytest.raises(ValueError, match="finite range > 0"):
        range_bins([3.0, -1.0])


def test_range_balanced_draw_equalises_the_bins_and_repeats_per_seed_and_epoch():
    from diverfollow.perception.lifter_windows import range_balanced_draw, range_bins

    bins = range_bins(_skewed_ranges(), quantiles=(0.0, 1.0))
    assert bins.shares.max() == 100 * bins.shares.min()  # a uniform draw would keep this skew

    def draw(seed: int, epoch: int, n: int):
        return range_balanced_draw(bins, n, torch.Generator().manual_seed(train_lifter._epoch_seeds(seed, epoch)[0]))

    drawn = draw(0, 1, 800)
    assert len(set(drawn.tolist())) == 800  # without replacement
    np.testing.assert_array_equal(bins.drawn(drawn), 100)  # 800 / 8 from every bin, exactly
    assert torch.equal(drawn, draw(0, 1, 800)) and not torch.equal(drawn, draw(0, 2, 800))
    assert not torch.equal(drawn, draw(1, 1, 800))
    assert np.mean(np.diff(bins.bin_of[drawn.numpy()]) != 0) > 0.5  # shuffled, not bin after bin
    # The close bin has fewer windows than its share of 1600: it gives all 100, the others share the rest.
    counts = bins.drawn(draw(0, 1, 1600))
    assert counts[0] == 100 and counts.sum() == 1600 and set(counts[1:]) <= {214, 215}


def test_windows_know_their_target_frame_range():
    from diverfollow.camera import CameraIntrinsics, project_to_pixels
    from diverfollow.perception.lifter_windows import LifterWindows
    from diverfollow.perception.sequences import CameraSequence

    rng = np.random.default_rng(0)
    joints = rng.normal(scale=0.3, size=(11, 16, 3)) + np.array([0.5, -0.2, 6.0])
    K = CameraIntrinsics(640, 480, 64.0)
    windows = LifterWindows([CameraSequence(joints, project_to_pixels(joints, K), K, 10.0, "a", 0)], 3,
                            frame_stride=2)  # fmt: skip
    np.testing.assert_allclose(windows.target_range_m, np.linalg.norm(joints[::2, 7], axis=-1))
    assert len(windows.target_range_m) == len(windows) == 6


def test_validation_reports_the_pose_level_score(tiny_run):
    history = train_lifter.read_checkpoint(tiny_run / "checkpoints" / "last.pt")["history"]
    for record in history:
        pose = record["val"]["pose"]
        assert pose["frames"] == 4 * 8  # 4 validation divers, every 5th of 40 frames
        assert 0.0 <= pose["valid_share"] <= 1.0 and pose["close_frames"] >= 0
    card = (tiny_run / "README.md").read_text()
    assert "| t median (cm) | t mean (cm) | t median close / medium / long (cm) |" in card
    assert "val t median (cm) | val t mean (cm) | val t close / medium / long (cm) | val z error (cm)" in card
    assert "best epoch by validation MPJPE (`--select-by mpjpe`)" in card
    assert "### Range bins of the training windows" in card and "drawn uniformly (`--range-balance` off)" in card


def test_select_by_translation_ships_the_epoch_of_least_translation_error(tmp_path):
    out = tmp_path / "t"
    assert train_lifter.main([*TINY, "--epochs", "3", "--seed", "5", "--select-by", "translation", "--range-balance",
                              "--samples-per-epoch", "2000", "--out", str(out)]) == 0  # fmt: skip
    last = train_lifter.read_checkpoint(out / "checkpoints" / "last.pt")
    medians = [r["val"]["pose"]["median_cm"] for r in last["history"]]
    expected = 1 + int(np.argmin([m if np.isfinite(m) else np.inf for m in medians]))
    shipped = read_weights(out / "videopose5ch_c16_w33_10hz.pt")
    assert last["best_epoch"] == shipped["training"]["best_epoch"] == expected
    assert shipped["training"]["select_by"] == "translation"
    assert shipped["training"]["val_translation_cm"] == medians[expected - 1]
    for path, tensor in last["best_state_dict"].items():
        assert torch.equal(shipped["state_dict"][path], tensor), path
    card = (out / "README.md").read_text()
    assert "(`--select-by translation`)" in card and "share of the windows drawn (%, all epochs)" in card
    table = card[card.index("### Range bins"):card.index("## Training")]
    windows = [int(line.split("|")[2]) for line in table.splitlines() if line.startswith(("| <", "| [", "| ≥"))]
    assert len(windows) == 8
    for record in last["history"]:  # every bin gives its equal share, or all its windows where it has fewer
        drawn = record["range_drawn"]
        assert sum(drawn) == record["samples"] == 2000
        assert all(d == w or d >= max(drawn) - 1 for d, w in zip(drawn, windows, strict=True)), (drawn, windows)


def test_a_score_that_measured_nothing_is_never_the_best():
    from diverfollow.perception.lifter_validation import NO_POSE_SCORE

    nothing = train_lifter.ValidationResult(100.0, 1.0, 1.0, 10, 1.0, NO_POSE_SCORE)
    assert nothing.score("translation") == np.inf and nothing.score("mpjpe") == 100.0
    assert train_lifter.ValidationResult.from_plain(dict(nothing._asdict(), pose=None)) == nothing  # old records


def test_a_checkpoint_from_before_the_new_options_resumes_with_their_defaults(tiny_run, tmp_path):
    payload = train_lifter.read_checkpoint(tiny_run / "checkpoints" / "last.pt")
    for name in train_lifter.OPTIONS_BEFORE_RECORDED:
        del payload["options"][name]
    (tmp_path / "ckpt").mkdir()
    torch.save(payload, tmp_path / "ckpt" / "last.pt")
    run = [*TINY, "--seed", "5", "--epochs", "3", "--resume", "--checkpoint-dir", str(tmp_path / "ckpt")]

    def options(*more: str) -> TrainLifterOptions:
        return train_lifter.parse_options(TrainLifterOptions, [*run, *more], "")

    assert train_lifter._resumable_checkpoint(options())["best_epoch"] == payload["best_epoch"]
    with pytest.raises(WeightsFileError, match="--select-by 'translation' here, 'mpjpe' there"):
        train_lifter._resumable_checkpoint(options("--select-by", "translation"))


def test_max_minutes_stops_cleanly(tmp_path):
    opts = TrainLifterOptions(channels=16, filter_widths="3,3", train_sequences=6, frames=40, val_sequences=4,
                              epochs=50, batch_size=64, out=str(tmp_path), max_minutes=0.01, quiet=True)  # fmt: skip
    result = train_lifter.train(opts)
    assert result.stopped_early and len(result.history) < 50
    assert result.weights_path.is_file()
    assert train_lifter.read_checkpoint(tmp_path / "checkpoints" / "last.pt")["training"]["epoch"] == len(
        result.history
    )
    assert f"stopped after epoch {len(result.history)} of 50 at its wall-time budget" in result.card_path.read_text()


def _nan_equal(value):
    """``value`` with every NaN as the string "nan", so that == holds where the figures are the same (NaN != NaN)."""
    if isinstance(value, dict):
        return {k: _nan_equal(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nan_equal(v) for v in value]
    return "nan" if isinstance(value, float) and np.isnan(value) else value


def _figures(checkpoint: dict) -> list[dict]:
    """A checkpoint's per-epoch history without its wall times: what a resume must repeat exactly."""
    return [_nan_equal({k: v for k, v in r.items() if k not in ("seconds", "train_seconds")})
            for r in checkpoint["history"]]  # fmt: skip


def _tensors(state: dict) -> dict[str, torch.Tensor]:
    """Every tensor of a (nested) state dict, by its path: the optimiser's moments and steps too."""
    if isinstance(state, torch.Tensor):
        return {"": state}
    if isinstance(state, dict):
        items = state.items()
    elif isinstance(state, list | tuple):
        items = enumerate(state)
    else:
        return {}
    return {f"{k}/{path}": t for k, v in items for path, t in _tensors(v).items()}


BALANCED = ["--range-balance", "--samples-per-epoch", "2000", "--select-by", "translation"]


@pytest.mark.parametrize("options", [[], BALANCED], ids=["defaults", "range_balanced_by_translation"])
@pytest.mark.parametrize(
    "device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))]
)
def test_a_stopped_run_resumed_repeats_an_uninterrupted_one_bit_for_bit(device, options, tmp_path, capsys):
    name = "videopose5ch_c16_w33_10hz.pt"
    whole, split = tmp_path / "whole", tmp_path / "split"
    assert train_lifter.main([*TINY, *options, "--epochs", "3", "--device", device, "--out", str(whole)]) == 0
    # Stopped by the budget after epoch 1 (the first epoch always runs; a second never fits in 6 ms) ...
    run = [*TINY, *options, "--device", device, "--out", str(split)]
    assert train_lifter.main([*run, "--epochs", "3", "--max-minutes", "0.0001"]) == 0
    assert "stopped at the budget after epoch 1 of 3" in capsys.readouterr().out
    assert train_lifter.read_checkpoint(split / "checkpoints" / "last.pt")["training"]["epoch"] == 1
    assert "The run stopped after epoch 1 of 3" in (split / "README.md").read_text()
    # ... then resumed twice, one epoch at a time (--epochs may change: the schedule does not depend on it).
    assert train_lifter.main([*run, "--epochs", "2", "--resume"]) == 0
    assert train_lifter.main([*run, "--epochs", "3", "--resume"]) == 0
    ours, theirs = (train_lifter.read_checkpoint(d / "checkpoints" / "last.pt") for d in (split, whole))
    assert ours["training"]["epoch"] == theirs["training"]["epoch"] == 3
    assert _figures(ours) == _figures(theirs) and ours["best_epoch"] == theirs["best_epoch"]
    assert ours["scheduler"] == theirs["scheduler"]
    for key in ("state_dict", "best_state_dict", "optimiser"):
        expected = _tensors(theirs[key])
        assert expected and _tensors(ours[key]).keys() == expected.keys()
        for path, tensor in expected.items():
            assert torch.equal(_tensors(ours[key])[path], tensor), (key, path)
    for path, tensor in read_weights(whole / name)["state_dict"].items():
        assert torch.equal(read_weights(split / name)["state_dict"][path], tensor), path
    training = read_weights(split / name)["training"]
    invocations = training["invocations"]
    assert [(i["first_epoch"], i["last_epoch"]) for i in invocations] == [(1, 1), (2, 2), (3, 3)]
    assert training["wall_seconds"] == pytest.approx(sum(i["wall_seconds"] for i in invocations), abs=0.1)
    card = (split / "README.md").read_text()
    if options:  # the card's range table sums the draws of every invocation's epochs: the same as the whole run's
        assert [r["range_drawn"] for r in ours["history"]] == [r["range_drawn"] for r in theirs["history"]]
        table = card[card.index("### Range bins"):card.index("## Training")]
        whole_card = (whole / "README.md").read_text()
        assert table == whole_card[whole_card.index("### Range bins"):whole_card.index("## Training")]
        assert "6000 windows over the run's 3 epochs" in table
    assert "stopped and resumed" in card and "The run stopped after" not in card
    assert all(f"`{i['command']}` (epoch {i['first_epoch']}, " in card for i in invocations)
    assert f"Trained on {training['device']}" in card and training["device"].startswith("GPU" if device == "cuda"
                                                                                         else "CPU")  # fmt: skip


def test_a_resume_with_options_that_change_the_result_is_refused_in_one_line(tiny_run, capsys):
    last = tiny_run / "checkpoints" / "last.pt"
    before = last.stat().st_mtime_ns
    run = [*TINY, "--seed", "5", "--out", str(tiny_run), "--resume"]
    assert train_lifter.main([*run, "--epochs", "3", "--lr", "0.01", "--dropout", "0.1"]) == 2
    assert capsys.readouterr().err == (
        f"train_lifter: error: lifter checkpoint {str(last)!r}: --resume needs the checkpoint's options "
        "(--dropout 0.1 here, 0.25 there; --lr 0.01 here, 0.003 there)\n"
    )
    assert train_lifter.main([*run, "--epochs", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "it has trained 3 epochs already, more than --epochs 2" in err
    assert last.stat().st_mtime_ns == before


def _no_data(*args, **kwargs):
    raise AssertionError("training data was generated before the check")


@pytest.mark.parametrize("kind", ["missing", "truncated", "weights_file"])
def test_a_missing_or_corrupt_checkpoint_is_refused_before_any_data(kind, tiny_run, tmp_path, capsys, monkeypatch):
    checkpoints = tmp_path / "ckpt"
    checkpoints.mkdir()
    last = checkpoints / "last.pt"
    good = (tiny_run / "checkpoints" / "last.pt").read_bytes()
    if kind == "truncated":
        last.write_bytes(good[: len(good) // 2])
    elif kind == "weights_file":  # best.pt: weights without the training state
        last.write_bytes((tiny_run / "checkpoints" / "best.pt").read_bytes())
    expected = {"missing": "no such file", "truncated": "not a readable torch file",
                "weights_file": "missing field 'options'"}[kind]  # fmt: skip
    monkeypatch.setattr(train_lifter, "build_training_views", _no_data)
    out = tmp_path / "out"
    argv = [*TINY, "--epochs", "3", "--seed", "5", "--resume", "--checkpoint-dir", str(checkpoints), "--out", str(out)]
    assert train_lifter.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"train_lifter: error: lifter checkpoint {str(last)!r}: ")
    assert expected in err and "Traceback" not in err
    assert not out.exists() and [p.name for p in checkpoints.iterdir()] == ([] if kind == "missing" else ["last.pt"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for a machine without a GPU")
@pytest.mark.parametrize("device", ["cuda", "cuda:1"])
def test_a_device_that_is_not_here_is_refused_before_any_data(device, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(train_lifter, "build_training_views", _no_data)
    assert train_lifter.main([*TINY, "--device", device, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"train_lifter: error: --device {device!r}: no CUDA device here")
    assert err.endswith("; available: cpu\n") and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_device_auto_is_the_gpu_if_there_is_one_and_bad_names_are_refused():
    gpu = torch.cuda.is_available()
    assert train_lifter.training_device("auto") == (torch.device("cuda", 0) if gpu else torch.device("cpu"))
    assert train_lifter.training_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"^--device must be cpu, cuda, cuda:N or auto, got 'gpu'$"):
        TrainLifterOptions(device="gpu")


def test_shipped_weights_load_stream_and_have_their_card():
    from pathlib import Path

    import numpy as np
    weights = sorted((Path(__file__).parents[1] / "perception" / "weights").glob("videopose5ch_*.pt"))
    assert weights, "the lifter's weights ship in perception/weights/"
    for path in weights:
        card = path.with_name("README.md").read_text()
        assert path.name in card and "MPJPE" in card and "python -m diverfollow.perception.train_lifter" in card
        model = load_lifter(path, camera_rate_hz=10.0)
        stream = StreamingLifter(model)
        pose = stream.push(np.zeros((16, 2), dtype=np.float32)).pose
        assert pose.shape == (16, 5) and np.all(np.isfinite(pose))


def test_videopose3d_baseline_trains_and_loads(tmp_path):
    assert train_lifter.main([*TINY, "--epochs", "1", "--architecture", "videopose3d", "--out", str(tmp_path)]) == 0
    model = load_lifter(tmp_path / "videopose3d_c16_w33_10hz.pt", camera_rate_hz=10.0)
    assert model.out_features == 3 and not model.residual_2d
    assert "VideoPose3D (3D-only baseline)" in (tmp_path / "README.md").read_text()


def test_bone_length_and_image_size_terms_are_trained_and_reported(tmp_path):
    assert train_lifter.main([*TINY, "--epochs", "1", "--bone-weight", "0.5", "--size-weight", "0.25",
                              "--follow-views", "0.5", "--station-views", "0.25", "--station-motions", "0.5",
                              "--out", str(tmp_path)]) == 0  # fmt: skip
    card = (tmp_path / "README.md").read_text()
    assert "γ = 0.5" in card and "limb ratio" in card
    assert "γ_s = 0.25" in card and "image size error (%)" in card
    assert "50 % of the views from behind the diver's direction of travel" in card
    assert "25 % from in front of the diver's heading" in card and "with StationKeep-v0's behaviours" in card
    payload = read_weights(tmp_path / "videopose5ch_c16_w33_10hz.pt")
    assert 0.0 < payload["training"]["val_limb_ratio"] < 3.0
    # The scale checks a track start would meet, in the card and the file (a share of frames).
    assert "scale refused, all / track starts (%)" in card
    training = payload["training"]
    assert 0.0 <= training["val_start_scale_refused"] <= 1.0 and 0.0 <= training["val_scale_refused"] <= 1.0
    # The lifted shape's extent across the image: a log ratio's mean and spread over the validation frames.
    assert abs(training["val_size_bias"]) < 3.0 and 0.0 < training["val_size_spread"] < 3.0


def test_a_chain_of_fine_tunings_keeps_every_earlier_command(tmp_path):
    first, second, third = (tmp_path / name for name in ("a", "b", "c"))
    name = "videopose5ch_c16_w33_10hz.pt"
    assert train_lifter.main([*TINY, "--epochs", "1", "--out", str(first)]) == 0
    assert train_lifter.main([*TINY, "--epochs", "1", "--lr", "0.001", "--init-weights", str(first / name),
                              "--out", str(second)]) == 0  # fmt: skip
    assert train_lifter.main([*TINY, "--epochs", "1", "--lr", "0.0005", "--init-weights", str(second / name),
                              "--out", str(third)]) == 0  # fmt: skip
    lineage = read_weights(third / name)["training"]["lineage"]
    assert f"--out {first}" in lineage[0]["command"] and f"--out {second}" in lineage[1]["command"]
    card = (third / "README.md").read_text()
    listing = card[card.index("2 earlier training run(s)"):]
    assert f"1. `{lineage[0]['command']}`" in listing and f"2. `{lineage[1]['command']}`" in listing
    assert listing.index(f"--out {first}") < listing.index(f"--out {second}")


def test_files_written_before_the_2d_skip_load_without_it(tiny_run, tmp_path):
    payload = read_weights(tiny_run / "videopose5ch_c16_w33_10hz.pt")
    del payload["model_config"]["residual_2d"]
    torch.save(payload, tmp_path / "old.pt")
    assert not load_lifter(tmp_path / "old.pt").residual_2d
    assert load_lifter(tiny_run / "videopose5ch_c16_w33_10hz.pt").residual_2d


def test_ablation_command_trains_scores_and_tabulates_every_arm(tmp_path):
    import json

    from diverfollow import ablation

    out = tmp_path / "abl"
    assert ablation.main(["--table", "7", "--channels", "8", "--filter-widths", "3,3", "--minutes-per-arm", "0.2",
                          "--epochs", "1", "--train-sequences", "4", "--frames", "40", "--samples-per-epoch", "200",
                          "--episodes", "1", "--episode-s", "2", "--threads", "1", "--quiet", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [arm["arm"] for arm in report["arms"]] == ["detector2d_videopose3d", "refined2d_videopose5ch"]
    for arm in report["arms"]:
        assert arm["perception"]["frames"] > 0 and Path(arm["weights"]).is_file()
    readme = (out / "README.md").read_text()
    assert "Table 7: ours | paper" in readme and "67.49" in readme  # the paper's VideoPose3D translation error


def test_every_weights_read_goes_through_the_safe_loader():
    root = Path(__file__).parents[1]
    offenders = []
    for folder in ("diverfollow", "envs", "perception", "policies"):
        for path in (root / folder).rglob("*.py"):
            if path.name != "lifter_weights.py" and "torch.load(" in path.read_text():
                offenders.append(str(path.relative_to(root)))
    assert not offenders, f"torch.load outside perception/lifter_weights.py: {offenders}"


def test_the_card_names_each_device_a_resume_moved_the_run_to():
    from diverfollow.perception.lifter_card import trained_on

    cpu, gpu = "CPU x, torch device cpu", "GPU y, torch device cuda:0"
    same = [{"device": cpu, "first_epoch": 1, "last_epoch": 2}, {"device": cpu, "first_epoch": 3, "last_epoch": 3}]
    assert trained_on(same) == cpu
    moved = [{"device": cpu, "first_epoch": 1, "last_epoch": 2}, {"device": cpu, "first_epoch": 3, "last_epoch": 2},
             {"device": gpu, "first_epoch": 3, "last_epoch": 5}]  # fmt: skip
    assert trained_on(moved) == f"{cpu} (epochs 1–2); {gpu} (epochs 3–5)"  # the middle one trained no epoch


def test_detector_noise_file_noises_the_training_and_validation_views(tmp_path, capsys):
    """--detector-noise: the fitted model's noise reaches both splits (the defaults' without it); the card names
    the file; an unreadable file is refused in one line before any data is made."""
    from diverfollow.perception.detector_noise import DetectorNoiseModel

    fitted = DetectorNoiseModel(sigma0_px=0.0, sigma_limb_fraction=0.08, outlier_probability=0.05)
    path = tmp_path / "noise.json"
    fitted.save(path)
    tiny: dict[str, Any] = {"channels": 16, "filter_widths": "3,3", "train_sequences": 2, "frames": 40,
                            "val_sequences": 2}
    default_opts, fitted_opts = TrainLifterOptions(**tiny), TrainLifterOptions(**tiny, detector_noise=str(path))
    for build in (train_lifter.build_training_views, train_lifter.build_validation_views):
        plain, noised = build(default_opts), build(fitted_opts)
        first_plain, first_noised = (views[0] if isinstance(views, list) else views[0][0]
                                     for views in (plain, noised))  # fmt: skip
        np.testing.assert_array_equal(first_plain.joints_3d, first_noised.joints_3d)  # same motions and cameras
        assert not np.allclose(first_plain.keypoints_2d, first_noised.keypoints_2d, equal_nan=True)
    assert train_lifter.build_training_views(fitted_opts)[1]["noise"] == fitted
    assert train_lifter.build_training_views(default_opts)[1]["noise"] == DetectorNoiseModel()

    out = tmp_path / "w"
    assert train_lifter.main([*TINY, "--epochs", "1", "--detector-noise", str(path), "--out", str(out)]) == 0
    assert f"fitted, read from `{path}`" in (out / "README.md").read_text()

    (tmp_path / "bad.json").write_text("{")
    assert train_lifter.main([*TINY, "--detector-noise", str(tmp_path / "bad.json"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "train_lifter: error:" in err and "bad.json" in err and err.count("\n") == 1


def test_a_detector_error_bank_replays_its_errors_on_the_training_views(tmp_path, capsys):
    """--detector-noise with a bank (.npz): the training views carry the shipped detector's recorded errors, as
    `synthetic` replays them (one track per view, frame by frame), the card says so, and a bad bank is refused."""
    from diverfollow.perception.detector_error_bank import SHIPPED_BANK, ReplayedDetectorNoise

    tiny: dict[str, Any] = {"channels": 16, "filter_widths": "3,3", "train_sequences": 2, "frames": 40,
                            "val_sequences": 2, "augment": "none"}  # fmt: skip
    opts = TrainLifterOptions(**tiny, detector_noise=str(SHIPPED_BANK))
    views, recipe = train_lifter.build_training_views(opts)
    noise = recipe["noise"]
    assert isinstance(noise, ReplayedDetectorNoise) and len(noise.bank) > 1000
    plain = train_lifter.build_training_views(TrainLifterOptions(**tiny))[0]
    np.testing.assert_array_equal(views[0].joints_3d, plain[0].joints_3d)  # the noise draws come after the cameras
    seq = views[0]
    error = np.linalg.norm(seq.keypoints_2d - seq.keypoints_2d_true, axis=-1)
    size = train_lifter.DetectorNoiseModel.apparent_size_px(seq.keypoints_2d_true)
    assert np.nanmedian(error / size[:, None]) < 0.3  # errors in units of the diver's size, as recorded
    again = train_lifter.build_training_views(opts)[0]
    np.testing.assert_array_equal(again[0].keypoints_2d, seq.keypoints_2d)  # deterministic per seed

    out = tmp_path / "w"
    assert train_lifter.main([*TINY, "--epochs", "1", "--detector-noise", str(SHIPPED_BANK), "--out", str(out)]) == 0
    assert "recorded errors replayed by view and posture" in (out / "README.md").read_text()
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert train_lifter.main([*TINY, "--detector-noise", str(tmp_path / "bad.npz"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "train_lifter: error:" in err and "bad.npz" in err and err.count("\n") == 1


def test_camera_ranges_place_the_training_views_and_the_card_states_them(tmp_path):
    """--camera-range / --station-range: the views (before augmentation) are drawn within them, the defaults are
    the 2-12 / 2-5 m of the runs before the options, and the card names the ranges the run used."""
    tiny: dict[str, Any] = {"channels": 16, "filter_widths": "3,3", "train_sequences": 8, "frames": 40,
                            "val_sequences": 2, "augment": "none", "station_views": 0.5}  # fmt: skip
    default_views, recipe = train_lifter.build_training_views(TrainLifterOptions(**tiny))
    explicit = TrainLifterOptions(**tiny, camera_range="2,12", station_range="2,5")
    same_views = train_lifter.build_training_views(explicit)[0]
    np.testing.assert_array_equal(default_views[0].joints_3d, same_views[0].joints_3d)
    assert (recipe["camera"].range_m, recipe["camera"].station_range_m) == ((2.0, 12.0), (2.0, 5.0))

    close = TrainLifterOptions(**tiny, camera_range="1.2,1.6", station_range="1.2,1.6")
    views, recipe = train_lifter.build_training_views(close)
    assert (recipe["camera"].range_m, recipe["camera"].station_range_m) == ((1.2, 1.6), (1.2, 1.6))
    first_range = np.array([np.linalg.norm(v.joints_3d[0, HIP]) for v in views])  # the root at the rig's first frame
    assert views and np.all((first_range > 1.2 - 1e-6) & (first_range < 1.6 + 1e-6))
    default_first = np.array([np.linalg.norm(v.joints_3d[0, HIP]) for v in default_views])
    assert np.all(default_first > 2.0 - 1e-6)

    out = tmp_path / "w"
    assert train_lifter.main([*TINY, "--epochs", "1", "--camera-range", "1.5,12", "--out", str(out)]) == 0
    assert "range (1.5, 12.0) m" in (out / "README.md").read_text()
