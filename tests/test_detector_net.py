"""The heatmap detector network, its training targets, DARK decoding and the crop transform."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diverfollow.perception.detector_net import HEATMAP_STRIDE, HeatmapNet, normalise_crops
from diverfollow.perception.heatmap_decoding import (
    CropTransform,
    crop_to_heatmap,
    decode_heatmaps,
    gaussian_heatmaps,
    heatmap_to_crop,
    missing_joints,
)
from diverfollow.skeleton import NUM_JOINTS


# --------------------------------------------------------------------------- network
def test_default_net_shapes_and_documented_size() -> None:
    torch.manual_seed(0)
    net = HeatmapNet().eval()
    assert net.num_parameters == 387_504  # the figure in the module docstring
    assert net.stride == HEATMAP_STRIDE == 4 and net.heatmap_size == 32
    with torch.inference_mode():
        out = net(torch.randn(2, 3, 128, 128))
    assert out.shape == (2, NUM_JOINTS, 32, 32)
    assert torch.isfinite(out).all()


def test_three_branch_net_and_gradients_reach_every_branch() -> None:
    torch.manual_seed(0)
    net = HeatmapNet(input_size=64, widths=(8, 16, 32), stem_blocks=0, num_modules=1)
    out = net(torch.randn(2, 3, 64, 64))
    assert out.shape == (2, NUM_JOINTS, 16, 16)
    out.square().mean().backward()
    # The lowest-resolution branch's blocks feed the head only through the fusion: a
    # broken fusion leaves them without gradient.
    lowest = net.modules_[0].branches[2][0].conv1[0].weight.grad
    assert lowest is not None and lowest.abs().sum() > 0


def test_a_grown_net_computes_the_smaller_ones_heatmaps_and_trains_its_new_branch() -> None:
    torch.manual_seed(0)
    small = HeatmapNet(input_size=64, widths=(8, 16), stem_blocks=0, num_modules=2)
    with torch.no_grad():  # trained-looking batch-norm statistics, not the identity ones
        for module in small.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 2.0)
                module.bias.uniform_(-0.1, 0.1)
    small.eval()
    grown = HeatmapNet(input_size=64, widths=(8, 16, 32), stem_blocks=0, num_modules=2)
    grown.grow_from(small)
    grown.eval()
    x = torch.randn(3, 3, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(grown(x), small(x), atol=1e-6, rtol=0)
    grown.train()
    grown(x).square().mean().backward()
    opened = grown.modules_[0].fuse[0][2][1].weight.grad  # the new branch into the old high-resolution one
    assert opened is not None and opened.abs().sum() > 0
    for bad in (HeatmapNet(input_size=64, widths=(8, 24), stem_blocks=0, num_modules=2),
                HeatmapNet(input_size=64, widths=(8, 16), stem_blocks=0, num_modules=1)):  # fmt: skip
        with pytest.raises(ValueError, match=r"^detector: can grow only from a net with fewer branches"):
            HeatmapNet(input_size=64, widths=(8, 16, 32), stem_blocks=0, num_modules=2).grow_from(bad)


@pytest.mark.parametrize(
    ("shape", "error"),
    [((1, 3, 96, 96), ValueError), ((1, 1, 128, 128), ValueError), ((3, 128, 128), ValueError)],
)
def test_input_shape_checked_at_the_door(shape: tuple[int, ...], error: type[Exception]) -> None:
    with pytest.raises(error, match=r"detector input must have shape \(N, 3, 128, 128\)"):
        HeatmapNet()(torch.zeros(shape))


def test_bad_config_names_the_field() -> None:
    with pytest.raises(ValueError, match=r"detector.input_size must be a positive multiple of 8.*got 100"):
        HeatmapNet(input_size=100)
    with pytest.raises(ValueError, match=r"detector.widths must be two or more"):
        HeatmapNet(widths=(32,))


def test_normalise_crops_layout_and_values() -> None:
    crops = np.zeros((2, 8, 8, 3), dtype=np.uint8)
    crops[1, 2, 3] = (255, 0, 124)
    x = normalise_crops(crops)
    assert x.shape == (2, 3, 8, 8) and x.dtype == np.float32 and x.flags.c_contiguous
    np.testing.assert_allclose(x[1, :, 2, 3], [(1 - 0.485) / 0.229, -0.456 / 0.224, (124 / 255 - 0.406) / 0.225],
                               rtol=1e-6)  # fmt: skip
    with pytest.raises(ValueError, match=r"crops must be \(N, S, S, 3\) uint8"):
        normalise_crops(crops.astype(np.float32))


# --------------------------------------------------------------------------- targets and decoding
def test_dark_decodes_subpixel_targets_far_better_than_argmax() -> None:
    rng = np.random.default_rng(3)
    truth = rng.uniform(3.0, 28.0, size=(8, NUM_JOINTS, 2))  # at least 3 px from the 32-px edges
    heatmaps = gaussian_heatmaps(truth, 32)
    dark = decode_heatmaps(heatmaps)
    argmax = decode_heatmaps(heatmaps, method="argmax")
    dark_err = np.linalg.norm(dark.keypoints_hm - truth, axis=-1)
    argmax_err = np.linalg.norm(argmax.keypoints_hm - truth, axis=-1)
    assert dark_err.max() < 0.05
    assert argmax_err.mean() > 0.3  # uniform sub-pixel offsets: ~0.38 px expected
    assert dark_err.mean() < argmax_err.mean() / 50
    np.testing.assert_allclose(dark.confidence, heatmaps.max(axis=(-2, -1)), rtol=1e-6)


def test_decoding_is_vectorised_over_batch_and_joints() -> None:
    rng = np.random.default_rng(4)
    heatmaps = gaussian_heatmaps(rng.uniform(4, 12, size=(3, 5, 2)), 16) + rng.uniform(0, 0.05, size=(3, 5, 16, 16))
    together = decode_heatmaps(heatmaps)
    assert together.keypoints_hm.shape == (3, 5, 2) and together.confidence.shape == (3, 5)
    for b in range(3):
        for j in range(5):
            alone = decode_heatmaps(heatmaps[b, j])
            np.testing.assert_allclose(together.keypoints_hm[b, j], alone.keypoints_hm, atol=1e-12)


def test_dark_recovers_a_wider_noisy_peak_better_than_argmax() -> None:
    # A network's output is blurrier than its targets: a sigma-2.5 peak with noise.
    rng = np.random.default_rng(5)
    truth = rng.uniform(6.0, 25.0, size=(200, 2))
    heatmaps = gaussian_heatmaps(truth[:, None], 32, sigma=2.5)[:, 0] * 0.8
    heatmaps += rng.normal(0.0, 0.01, size=heatmaps.shape)
    dark = np.linalg.norm(decode_heatmaps(heatmaps).keypoints_hm - truth, axis=-1).mean()
    argmax = np.linalg.norm(decode_heatmaps(heatmaps, method="argmax").keypoints_hm - truth, axis=-1).mean()
    assert dark < 0.1 < 0.3 < argmax


def test_targets_peak_and_invisible_joints() -> None:
    points = np.array([[5.0, 7.0], [2.5, 3.5], [np.nan, 1.0]])
    heatmaps = gaussian_heatmaps(points, (10, 12), sigma=1.0, visible=[True, False, True])
    assert heatmaps.shape == (3, 10, 12) and heatmaps.dtype == np.float32
    assert heatmaps[0, 7, 5] == pytest.approx(1.0) and heatmaps[0].argmax() == 7 * 12 + 5
    assert not heatmaps[1].any() and not heatmaps[2].any()  # not visible; not finite


def test_low_or_flat_heatmaps_are_missing_not_wrong() -> None:
    heatmaps = gaussian_heatmaps(np.array([[8.3, 9.6], [8.0, 8.0]]), 16)
    heatmaps[1] *= 0.1
    flat = np.zeros((1, 16, 16))
    decoded = decode_heatmaps(np.concatenate([heatmaps, flat]))
    assert np.all(np.isfinite(decoded.keypoints_hm))
    np.testing.assert_array_equal(missing_joints(decoded.confidence, 0.3), [False, True, True])
    assert missing_joints(np.array([np.nan]), 0.3).all()


# --------------------------------------------------------------------------- crop transform
def test_crop_transform_round_trip_is_exact() -> None:
    rng = np.random.default_rng(6)
    for rotation, scale in ((0.0, 1.0), (0.4, 1.3), (-2.0, 0.8)):
        transform = CropTransform.from_box((103.2, 40.7, 180.9, 310.4), 128, margin=1.25,
                                           rotation_rad=rotation, scale=scale)  # fmt: skip
        points = rng.uniform(-50, 700, size=(40, 2))
        np.testing.assert_allclose(transform.to_image(transform.to_crop(points)), points, rtol=0, atol=1e-9)


def test_crop_from_box_is_centred_square_and_keeps_aspect() -> None:
    box = np.array([100.0, 50.0, 200.0, 330.0])  # 100 × 280 px: the longer side is the height
    transform = CropTransform.from_box(box, 128, margin=1.25)
    centre = transform.to_crop(0.5 * (box[:2] + box[2:]))
    np.testing.assert_allclose(centre, [63.5, 63.5], atol=1e-12)
    zoom = 128 / (280 * 1.25)
    np.testing.assert_allclose(transform.matrix[:, :2], zoom * np.eye(2), atol=1e-15)  # one scale on both axes
    corners = transform.to_crop(np.array([[100.0, 50.0], [200.0, 330.0]]))
    assert np.all(corners > -0.5) and np.all(corners < 127.5)  # the whole box is in the crop
    np.testing.assert_allclose(corners[1, 1] - corners[0, 1], 280 * zoom)  # the margin: 1/1.25 of the side


def test_crop_image_follows_the_transform() -> None:
    frame = np.zeros((240, 320, 3), dtype=np.uint8)
    frame[100, 150] = (255, 128, 7)
    # A 64-px box at zoom 1, centred half a pixel off the marked one: the mark lands on crop pixel (31, 31).
    transform = CropTransform.from_box((118.5, 68.5, 182.5, 132.5), 64, margin=1.0)
    crop = transform.crop(frame)
    assert crop.shape == (64, 64, 3) and crop.dtype == np.uint8
    row, col = np.unravel_index(crop[..., 0].argmax(), crop.shape[:2])
    assert (row, col) == (31, 31)
    np.testing.assert_allclose(transform.to_crop([150.0, 100.0]), [col, row], atol=1e-9)
    np.testing.assert_array_equal(crop[row, col], (255, 128, 7))


def test_full_frame_crop_holds_the_whole_frame() -> None:
    transform = CropTransform.full_frame(640, 480, 128)
    corners = transform.to_crop(np.array([[-0.5, -0.5], [639.5, 479.5]]))
    np.testing.assert_allclose(corners[:, 0], [-0.5, 127.5], atol=1e-9)  # the wide axis fills the crop
    assert corners[0, 1] > -0.5 and corners[1, 1] < 127.5  # letterboxed top and bottom


def test_heatmap_crop_mapping_is_inverse_and_flip_symmetric() -> None:
    points = np.array([[0.0, 31.0], [12.25, 3.5]])
    crop = heatmap_to_crop(points, 4)
    np.testing.assert_allclose(crop[0], [1.5, 125.5])
    np.testing.assert_allclose(crop_to_heatmap(crop, 4), points)
    # Mirroring the 128-px crop (x → 127 − x) mirrors the 32-px heatmap (x → 31 − x).
    np.testing.assert_allclose(127 - crop[:, 0], heatmap_to_crop(31 - points[:, 0], 4))


def test_frame_joints_through_targets_and_decoding_come_back() -> None:
    rng = np.random.default_rng(7)
    box = np.array([250.0, 120.0, 330.0, 400.0])
    joints = rng.uniform(box[:2], box[2:], size=(NUM_JOINTS, 2))
    transform = CropTransform.from_box(box, 128)
    heatmaps = gaussian_heatmaps(crop_to_heatmap(transform.to_crop(joints), HEATMAP_STRIDE), 32)
    decoded = decode_heatmaps(heatmaps)
    back = transform.to_image(heatmap_to_crop(decoded.keypoints_hm, HEATMAP_STRIDE))
    px_per_heatmap_px = HEATMAP_STRIDE * 280 * 1.25 / 128
    assert np.abs(back - joints).max() < 0.05 * px_per_heatmap_px
