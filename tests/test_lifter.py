"""Promises of the VideoPose5CH lifter: VideoPose3D's size, one set of weights for both
formulations, true causality, and a streaming form equal to the full-window forward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diverfollow.camera import CameraIntrinsics, normalise_pixels, pixels_from_normalised
from diverfollow.perception.lifter import TemporalLifter, lift_sequence, pad_edges
from diverfollow.perception.losses import (
    bone_direction_loss,
    bone_length_loss,
    image_size_loss,
    lifter_loss,
    mpjpe,
    with_true_bone_lengths,
)
from diverfollow.perception.pose_solver import with_bone_lengths
from diverfollow.perception.streaming import StreamingLifter

SMALL: dict[str, object] = {"channels": 64, "filter_widths": (3, 3, 3)}  # receptive field 27


def n_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def randomise_bn(model: TemporalLifter, seed: int) -> TemporalLifter:
    """Non-trivial BatchNorm statistics and affine terms, so BN folding is really tested."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                c = m.num_features
                assert m.running_mean is not None and m.running_var is not None
                m.running_mean.copy_(0.1 * torch.randn(c, generator=g))
                m.running_var.copy_(torch.rand(c, generator=g) * 0.5 + 0.02)
                m.weight.copy_(1.0 + 0.2 * torch.randn(c, generator=g))
                m.bias.copy_(0.1 * torch.randn(c, generator=g))
    return model.eval()


def make_model(seed: int = 0, **kwargs: object) -> TemporalLifter:
    torch.manual_seed(seed)
    return randomise_bn(TemporalLifter(**{**SMALL, **kwargs}), seed)  # type: ignore[arg-type]


def random_sequence(frames: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # A smooth random walk, like a tracked diver, in normalised image coordinates.
    base = rng.normal(scale=0.3, size=(16, 2))
    return (base + np.cumsum(rng.normal(scale=0.02, size=(frames, 16, 2)), axis=0)).astype(np.float32)


def edge_padded(seq: np.ndarray, receptive_field: int) -> np.ndarray:
    """The sequence with receptive_field − 1 copies of its first frame in front."""
    return np.concatenate([np.repeat(seq[:1], receptive_field - 1, axis=0), seq], axis=0)


def full_forward(model: TemporalLifter, seq: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(seq)[None])[0].numpy()


def stream(model: TemporalLifter, seq: list[np.ndarray | None]) -> np.ndarray:
    lifter = StreamingLifter(model)
    return np.stack([lifter.push(f).pose for f in seq])


@pytest.fixture(scope="module")
def paper_model() -> TemporalLifter:
    torch.manual_seed(1)
    return randomise_bn(TemporalLifter(), 1)


# --- architecture -----------------------------------------------------------------------


def test_parameter_counts_match_videopose3d() -> None:
    assert n_params(TemporalLifter(17, 2, 17, 3)) == 16_952_371
    assert n_params(TemporalLifter(16, 2, 16, 3)) == 16_943_152


def test_paper_model_size_and_receptive_field(paper_model: TemporalLifter) -> None:
    assert n_params(paper_model) == 16_975_952
    assert paper_model.receptive_field == 243
    assert paper_model.dilations == (3, 9, 27, 81)
    assert paper_model.output_lag == 0
    assert TemporalLifter(channels=8, causal=False).output_lag == 121
    assert all(m.momentum == 0.1 for m in paper_model.modules() if isinstance(m, torch.nn.BatchNorm1d))


def test_full_sequence_output_shape() -> None:
    model = make_model()
    out = model(torch.zeros(2, 40, 16, 2))
    assert out.shape == (2, 40 - 27 + 1, 16, 5)
    assert make_model(out_features=3)(torch.zeros(1, 27, 16, 2)).shape == (1, 1, 16, 3)


def test_input_shapes_checked_at_the_door() -> None:
    model = make_model()
    with pytest.raises(ValueError, match="receptive_field = 27"):
        model(torch.zeros(1, 26, 16, 2))
    with pytest.raises(ValueError, match=r"\(B, T, 16, 2\)"):
        model(torch.zeros(1, 30, 17, 2))
    with pytest.raises(ValueError, match=r"\(B, T, 16, 2\)"):
        model(torch.zeros(30, 16, 2))
    with pytest.raises(ValueError, match="exactly receptive_field = 27"):
        model.forward_strided(torch.zeros(1, 30, 16, 2))
    with pytest.raises(ValueError, match="filter_widths"):
        TemporalLifter(filter_widths=(3, 4))


@pytest.mark.parametrize("causal", [True, False])
def test_strided_form_equals_full_form(causal: bool) -> None:
    model = make_model(causal=causal)
    x = torch.from_numpy(np.stack([random_sequence(27, s) for s in range(4)]))
    with torch.no_grad():
        np.testing.assert_allclose(model.forward_strided(x).numpy(), model(x).numpy(), atol=1e-5)
    # The two forms share parameters, so one state dict serves both.
    assert set(model.state_dict()) == set(make_model(causal=not causal).state_dict())


def test_strided_form_equals_full_form_paper_size(paper_model: TemporalLifter) -> None:
    x = torch.from_numpy(np.stack([random_sequence(243, s) for s in range(2)]))
    with torch.no_grad():
        np.testing.assert_allclose(paper_model.forward_strided(x).numpy(), paper_model(x).numpy(), atol=1e-5)


def test_full_sequence_model_is_causal() -> None:
    model = make_model()
    seq = edge_padded(random_sequence(60, 0), 27)  # output n belongs to frame n
    t = 30
    changed = seq.copy()
    changed[26 + t + 1 :] += 0.5  # every frame after t
    a, b = full_forward(model, seq), full_forward(model, changed)
    np.testing.assert_array_equal(a[: t + 1], b[: t + 1])
    assert np.abs(a[t + 1] - b[t + 1]).max() > 1e-3  # the test would notice a leak


def test_centre_model_sees_the_future() -> None:
    # The check above is sharp: the centre-frame variant, whose output for frame t
    # depends on frames up to t + 13, fails it, as it should.
    model = make_model(causal=False)
    seq = random_sequence(60, 0)
    t = 30
    changed = seq.copy()
    changed[t + 13] += 0.5
    with torch.no_grad():
        a, b = (model(pad_edges(torch.from_numpy(s)[None], 27, causal=False))[0].numpy() for s in (seq, changed))
    assert a.shape[0] == 60  # output n belongs to frame n
    assert np.abs(a[t] - b[t]).max() > 1e-3
    np.testing.assert_array_equal(a[: t - 13], b[: t - 13])


def test_pad_edges() -> None:
    seq = torch.arange(5.0).reshape(1, 5, 1, 1)
    assert pad_edges(seq, 5, causal=True).flatten().tolist() == [0, 0, 0, 0, 0, 1, 2, 3, 4]
    assert pad_edges(seq, 5, causal=False).flatten().tolist() == [0, 0, 0, 1, 2, 3, 4, 4, 4]


def test_lift_sequence_one_output_per_frame() -> None:
    model = make_model()
    seq = random_sequence(40, 3)
    out = lift_sequence(model, seq)
    assert out.shape == (40, 16, 5)
    np.testing.assert_allclose(out, full_forward(model, edge_padded(seq, 27)), atol=1e-6)
    assert not model.training


# --- streaming --------------------------------------------------------------------------


@pytest.mark.parametrize("causal", [True, False])
def test_streaming_equals_full_window_forward(causal: bool) -> None:
    model = make_model(seed=2, causal=causal)
    seq = random_sequence(300, 4)
    streamed = stream(model, list(seq))
    # Push t gives the window ending at frame t of the edge-padded history (for the
    # centre model that output belongs to frame t − 13).
    reference = full_forward(model, edge_padded(seq, 27))
    assert np.abs(reference).max() > 0.1
    np.testing.assert_allclose(streamed, reference, atol=1e-4)


def test_streaming_equals_full_window_forward_paper_size(paper_model: TemporalLifter) -> None:
    seq = random_sequence(6, 5)
    streamed = stream(paper_model, list(seq))
    np.testing.assert_allclose(streamed, full_forward(paper_model, edge_padded(seq, 243)), atol=1e-4)


def test_streaming_is_causal() -> None:
    model = make_model()
    seq = random_sequence(80, 6)
    changed = seq.copy()
    changed[41:] = random_sequence(39, 7)
    a, b = stream(model, list(seq)), stream(model, list(changed))
    np.testing.assert_array_equal(a[:41], b[:41])
    assert np.abs(a[41] - b[41]).max() > 1e-3


def test_track_start_is_edge_padded() -> None:
    model = make_model()
    seq = random_sequence(5, 8)
    lifter = StreamingLifter(model)
    first = lifter.push(seq[0]).pose
    # The first output is that of a window holding only copies of frame 0.
    np.testing.assert_allclose(first, full_forward(model, np.repeat(seq[:1], 27, axis=0))[0], atol=1e-5)


def test_missing_detection_holds_last_input() -> None:
    model = make_model()
    seq = random_sequence(60, 9)
    frames: list[np.ndarray | None] = list(seq)
    held_reference = seq.copy()
    for t in (10, 11, 12, 30):
        frames[t] = None
        held_reference[t] = held_reference[t - 1]
    lifter = StreamingLifter(model)
    results = [lifter.push(f) for f in frames]
    np.testing.assert_allclose(
        np.stack([r.pose for r in results]), full_forward(model, edge_padded(held_reference, 27)), atol=1e-4
    )
    assert [t for t, r in enumerate(results) if r.input_held] == [10, 11, 12, 30]
    assert [r.frames_held for r in results[9:14]] == [0, 1, 2, 3, 0]
    assert results[-1].frame == 59


def test_no_detection_before_track_start() -> None:
    model = make_model()
    seq = random_sequence(10, 10)
    lifter = StreamingLifter(model)
    early = lifter.push(None)
    assert early.input_held and not lifter.started and np.isnan(early.pose).all()
    late = np.stack([lifter.push(f).pose for f in seq])
    np.testing.assert_allclose(late, stream(model, list(seq)), atol=1e-6)


def test_reset_starts_a_new_track() -> None:
    model = make_model()
    lifter = StreamingLifter(model)
    for f in random_sequence(30, 11):
        lifter.push(f)
    lifter.reset()
    seq = random_sequence(10, 12)
    np.testing.assert_allclose(np.stack([lifter.push(f).pose for f in seq]), stream(model, list(seq)), atol=1e-6)


def test_push_rejects_bad_input() -> None:
    lifter = StreamingLifter(make_model())
    with pytest.raises(ValueError, match=r"\(16, 2\)"):
        lifter.push(np.zeros((17, 2)))
    with pytest.raises(ValueError, match="pass None"):
        lifter.push(np.full((16, 2), np.nan))


# --- coordinates and loss ---------------------------------------------------------------


def test_lifter_input_normalisation_round_trip() -> None:
    # The lifter's input convention is the camera module's normalisation (the one implementation).
    cam = CameraIntrinsics(640, 480, 64.0)
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 640, size=(3, 16, 2))
    norm = normalise_pixels(pixels, cam)
    np.testing.assert_allclose(pixels_from_normalised(norm, cam), pixels, atol=1e-9)
    centre = np.tile([cam.cx + cam.fx, cam.cy], (16, 1))
    np.testing.assert_allclose(normalise_pixels(centre, cam), np.tile([1.0, 0.0], (16, 1)), atol=1e-12)


def test_lifter_loss_hand_computed() -> None:
    pred = torch.zeros(1, 16, 5, requires_grad=True)
    target_3d = torch.zeros(1, 16, 3)
    target_3d[0, 0] = torch.tensor([0.3, 0.4, 0.0])  # one joint 0.5 m off
    target_2d = torch.zeros(1, 16, 2)
    target_2d[0, 1, 0] = 0.1  # |e| < β: 0.5·0.01/0.2 = 0.025
    target_2d[0, 2, 1] = 1.0  # |e| ≥ β: 1.0 − 0.1 = 0.9
    loss = lifter_loss(pred, target_3d, target_2d)
    expected = 0.46 * (0.5 / 16) + 0.54 * ((0.025 + 0.9) / 32)
    assert math.isclose(loss.item(), expected, rel_tol=1e-6)
    loss.backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0
    assert math.isclose(lifter_loss(pred, target_3d, target_2d, lam=1.0).item(), 0.5 / 16, rel_tol=1e-6)
    assert math.isclose(mpjpe(pred[..., :3], target_3d).item(), 0.5 / 16, rel_tol=1e-6)
    with pytest.raises(ValueError, match="B, J, 5"):
        lifter_loss(torch.zeros(1, 16, 3), target_3d, target_2d)


def test_bone_length_loss_sees_lengths_not_positions() -> None:
    rng = np.random.default_rng(3)
    target = torch.as_tensor(rng.normal(scale=0.3, size=(2, 16, 3)))
    # A rigid motion changes every joint but no bone: no loss, although MPJPE is large.
    angle = 0.7
    rotation = torch.tensor(
        [[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0], [0.0, 0.0, 1.0]],
        dtype=target.dtype,
    )
    moved = target @ rotation.T + torch.tensor([0.5, -0.2, 1.0], dtype=target.dtype)
    assert bone_length_loss(moved, target).item() < 1e-9
    assert mpjpe(moved, target).item() > 0.3
    # Pulling one wrist (a leaf joint) towards its elbow shortens one of the 15 bones only.
    shrunk = target.clone().requires_grad_(True)
    with torch.no_grad():
        elbow, wrist = target[:, 11], target[:, 12]  # LElbow, LWrist
        shrunk[:, 12] = elbow + 0.8 * (wrist - elbow)
    expected = (0.2 * torch.linalg.vector_norm(wrist - elbow, dim=-1)).mean().item() / 15
    assert math.isclose(bone_length_loss(shrunk, target).item(), expected, rel_tol=1e-9)
    bone_length_loss(shrunk, target).backward()
    assert shrunk.grad is not None and shrunk.grad[:, 12].abs().sum() > 0
    with pytest.raises(ValueError, match="16, 3"):
        bone_length_loss(torch.zeros(1, 15, 3), torch.zeros(1, 15, 3))


def test_bone_direction_loss_sees_directions_not_lengths_or_places() -> None:
    rng = np.random.default_rng(5)
    target = torch.as_tensor(rng.normal(scale=0.3, size=(2, 16, 3)))
    # Scaled and moved, every bone keeps its direction: no loss.
    assert bone_direction_loss(2.5 * target + torch.tensor([0.3, 0.1, -2.0], dtype=target.dtype), target).item() < 1e-12
    # One leaf bone (LElbow -> LWrist) reversed: 1 - cos = 2 for that bone, 0 for the other 14.
    flipped = target.clone().requires_grad_(True)
    with torch.no_grad():
        elbow, wrist = target[:, 11], target[:, 12]
        flipped[:, 12] = elbow - (wrist - elbow)
    assert math.isclose(bone_direction_loss(flipped, target).item(), 2.0 / 15, rel_tol=1e-9)
    # A bone turned by a known angle gives 1 - cos of it.
    turned = target.clone()
    bone = target[:, 12] - target[:, 11]
    normal = torch.linalg.cross(bone, torch.tensor([0.0, 0.0, 1.0], dtype=target.dtype).expand_as(bone))
    length = torch.linalg.vector_norm(bone, dim=-1, keepdim=True)
    normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True) * length  # ⟂ the bone, its length
    angle = 0.6
    turned[:, 12] = target[:, 11] + math.cos(angle) * bone + math.sin(angle) * normal
    assert math.isclose(bone_direction_loss(turned, target).item(), (1.0 - math.cos(angle)) / 15, rel_tol=1e-9)
    bone_direction_loss(flipped, target).backward()
    assert flipped.grad is not None and torch.isfinite(flipped.grad).all()
    with pytest.raises(ValueError, match="16, 3"):
        bone_direction_loss(torch.zeros(1, 15, 3), torch.zeros(1, 15, 3))


def test_image_size_loss_is_the_log_extent_error_of_the_shape_with_the_true_bones() -> None:
    rng = np.random.default_rng(4)
    target = torch.as_tensor(rng.normal(scale=0.3, size=(3, 16, 3)))
    target = target - target[:, :1]
    # The torch rebuild along the lifted bones is the pose solver's numpy one.
    pred = target + torch.as_tensor(rng.normal(scale=0.05, size=(3, 16, 3)))
    pred = pred - pred[:, :1]
    rebuilt = with_true_bone_lengths(pred, target).numpy()
    for i in range(3):
        np.testing.assert_allclose(rebuilt[i], with_bone_lengths(pred[i].numpy(), target[i].numpy()), atol=1e-12)
    # The scale is the bones' business (the scale correction's), and a roll about the optical axis keeps the extent.
    angle = 0.9
    roll = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                         [0.0, 0.0, 1.0]], dtype=target.dtype)  # fmt: skip
    assert image_size_loss(1.6 * target, target).item() < 1e-12
    assert image_size_loss(target @ roll.T, target).item() < 1e-12
    # Flattened along the optical axis: the true bones laid out flatter are wider, by more the flatter.
    flat = [image_size_loss(target * torch.tensor([1.0, 1.0, f], dtype=target.dtype), target).item()
            for f in (0.8, 0.4)]  # fmt: skip
    assert 0.01 < flat[0] < flat[1]
    one = target.clone().requires_grad_(True)
    image_size_loss(one * torch.tensor([1.0, 1.0, 0.5], dtype=target.dtype), target).backward()
    assert one.grad is not None and torch.isfinite(one.grad).all() and one.grad[..., 2].abs().sum() > 0
    with pytest.raises(ValueError, match="16, 3"):
        image_size_loss(torch.zeros(1, 15, 3), torch.zeros(1, 15, 3))


@pytest.mark.parametrize("causal", [True, False])
def test_refined_2d_starts_as_the_output_frames_own_input(causal: bool) -> None:
    model = TemporalLifter(channels=16, filter_widths=(3, 3, 3), causal=causal).eval()
    x = torch.randn(1, 40, 16, 2)
    first = model.receptive_field - 1 - model.output_lag
    out = model(x)
    torch.testing.assert_close(out[0, :, :, 3:5], x[0, first : first + out.shape[1]])
    torch.testing.assert_close(model.forward_strided(x[:, :27])[0, 0, :, 3:5], x[0, first])
    stream = StreamingLifter(model)
    poses = [stream.push(x[0, t].numpy()).pose for t in range(40)]
    np.testing.assert_allclose(poses[-1][:, 3:5], x[0, 39 - model.output_lag].numpy(), atol=1e-6)
    assert not TemporalLifter(channels=16, filter_widths=(3,), out_features=3).residual_2d
    with pytest.raises(ValueError, match="residual_2d needs num_joints_in == num_joints_out"):
        TemporalLifter(channels=16, filter_widths=(3,), num_joints_out=17)
