"""Promises of the runtime detector-noise model: statistics that match its parameters, the
online stream equal in distribution to the batch form, swaps, outliers, missing and occluded
joints at their rates, and validation that names the field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from diverfollow.perception.detector_noise import BIAS_REFERENCE, LR_PAIRS, DetectorNoiseModel
from diverfollow.skeleton import FLIP_PERMUTATION, HEAD, HIP, SPINE, THORAX


def _still_pose(frames: int) -> np.ndarray:
    rng = np.random.default_rng(2)
    pose = rng.uniform(200.0, 400.0, (16, 2))
    return np.broadcast_to(pose, (frames, 16, 2)).copy()


def test_noise_statistics_match_the_parameters() -> None:
    clean = _still_pose(6000)
    model = DetectorNoiseModel(
        sigma0_px=1.5,
        sigma_limb_fraction=0.02,
        ar_coefficient=0.7,
        swap_probability=0.0,
        outlier_probability=0.0,
        dropout_probability=0.0,
    )
    noisy = model.apply(clean, np.random.default_rng(3))
    error = noisy - clean
    sigma = model.sigma_px(clean)[0]
    np.testing.assert_allclose(error.std(axis=0), np.stack([sigma, sigma], -1), rtol=0.12)
    lag1 = np.mean([np.corrcoef(error[1:, j, a], error[:-1, j, a])[0, 1] for j in range(16) for a in range(2)])
    assert lag1 == pytest.approx(0.7, abs=0.03)
    assert sigma[3] == pytest.approx(1.5 * sigma[0])  # ankles are noisier than the hip


def test_noise_stream_has_the_statistics_of_the_batch_form() -> None:
    clean = _still_pose(5000)
    model = DetectorNoiseModel(sigma0_px=1.5, sigma_limb_fraction=0.02, ar_coefficient=0.7,
                               swap_probability=0.05, outlier_probability=0.0, dropout_probability=0.03)  # fmt: skip
    stream = model.stream(np.random.default_rng(7))
    online = np.stack([stream(frame, image_size=(640, 480)) for frame in clean])
    batch = model.apply(clean, np.random.default_rng(8), image_size=(640, 480))
    for noisy in (online, batch):
        swapped = np.all(np.abs(noisy[:, 10] - clean[0, FLIP_PERMUTATION[10]]) < 15.0, axis=-1)
        assert swapped.mean() == pytest.approx(0.05 * 0.97, abs=0.012)
        assert np.isnan(noisy[..., 0]).mean() == pytest.approx(0.03, abs=0.006)
    sigma = model.sigma_px(clean)[0]
    keep = ~np.any(np.abs(online - clean) > 15.0, axis=(1, 2))  # frames without a swap
    error = (online - clean)[keep]
    finite = np.isfinite(error).all(axis=(1, 2))
    np.testing.assert_allclose(np.nanstd(error, axis=0), np.stack([sigma, sigma], -1), rtol=0.12)
    pair = finite[1:] & finite[:-1]  # both frames of a lag-1 pair finite
    lag1 = np.nanmean([np.corrcoef(error[1:, j, a][pair], error[:-1, j, a][pair])[0, 1]
                       for j in range(16) for a in range(2)])  # fmt: skip
    assert lag1 == pytest.approx(0.7, abs=0.05)
    stream.reset()
    occluded = np.zeros(16, dtype=bool)
    occluded[HEAD] = True
    plain = DetectorNoiseModel(swap_probability=0.0, outlier_probability=0.0, dropout_probability=0.0)
    stream = plain.stream(np.random.default_rng(9))
    hidden = np.stack([stream(frame, occluded=occluded) for frame in clean[:3000]]) - clean[:3000]
    assert np.isnan(hidden[:, HEAD, 0]).mean() == pytest.approx(plain.occluded_dropout_probability, abs=0.03)
    assert not np.isnan(hidden[:, HIP]).any()
    ratio = np.nanstd(hidden[:, HEAD]) / np.nanstd(hidden[:, HIP])
    sigma = plain.sigma_px(clean[:1])[0]
    assert ratio == pytest.approx(plain.occluded_sigma_factor * sigma[HEAD] / sigma[HIP], rel=0.1)
    with pytest.raises(ValueError, match="keypoints_2d must have shape"):
        stream(clean[:2])


def test_noise_swaps_outliers_and_missing_joints() -> None:
    clean = _still_pose(4000)
    clean[:, 1, 0] = 800.0  # RHip outside a 640-wide image
    model = DetectorNoiseModel(
        sigma0_px=0.0,
        sigma_limb_fraction=0.0,
        swap_probability=0.05,
        outlier_probability=0.02,
        dropout_probability=0.03,
    )
    noisy = model.apply(clean, np.random.default_rng(4), image_size=(640, 480))
    assert np.isnan(noisy[:, 1]).all()
    others = [j for j in range(16) if j not in (1, 4)]  # RHip and its mirror LHip aside
    missing = np.isnan(noisy[:, others, 0]).mean()
    assert missing == pytest.approx(0.03, abs=0.006)
    swapped = np.all(np.isclose(noisy[:, 10], clean[0, FLIP_PERMUTATION[10]]), axis=-1)
    assert swapped.mean() == pytest.approx(0.05 * (1 - 0.02) * (1 - 0.03), abs=0.012)
    seen = np.isfinite(noisy[..., 0])
    at_own = np.isclose(noisy, clean).all(-1)
    at_mirror = np.isclose(noisy, clean[:, list(FLIP_PERMUTATION)]).all(-1)
    outlier = seen & ~at_own & ~at_mirror  # with σ = 0 only an outlier lands elsewhere
    assert outlier.sum() / seen.sum() == pytest.approx(0.02, abs=0.005)
    occluded = np.zeros((4000, 16), dtype=bool)
    occluded[:, HEAD] = True
    hidden = dataclasses.replace(model, occluded_dropout_probability=1.0)
    assert np.isnan(hidden.apply(clean, np.random.default_rng(5), occluded=occluded)[:, HEAD]).all()
    exact = DetectorNoiseModel.noiseless().apply(clean, np.random.default_rng(6))
    np.testing.assert_array_equal(exact, clean)


def test_noise_model_validation() -> None:
    with pytest.raises(ValueError, match="swap_probability"):
        DetectorNoiseModel(swap_probability=1.5)
    with pytest.raises(ValueError, match="ar_coefficient"):
        DetectorNoiseModel(ar_coefficient=1.0)
    with pytest.raises(ValueError, match="joint_sigma_factors"):
        DetectorNoiseModel(joint_sigma_factors=(1.0,) * 15)
    with pytest.raises(ValueError, match="keypoints_2d"):
        DetectorNoiseModel().apply(np.zeros((5, 17, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="occluded"):
        DetectorNoiseModel().apply(np.zeros((5, 16, 2)), np.random.default_rng(0), occluded=np.zeros((4, 16)))


def _pair_swaps(out: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(T, 6) whether each left/right pair of the output is the truth's pair crossed."""
    swapped = []
    for a, b in LR_PAIRS:
        direct = np.linalg.norm(out[:, a] - truth[:, a], axis=1) + np.linalg.norm(out[:, b] - truth[:, b], axis=1)
        crossed = np.linalg.norm(out[:, a] - truth[:, b], axis=1) + np.linalg.norm(out[:, b] - truth[:, a], axis=1)
        swapped.append(crossed < direct)
    return np.stack(swapped, axis=1)


_STREAM_SHARE = 4
"""The stream form draws frame by frame in Python (~1 ms a frame): its statistical tests run on a quarter
of the batch form's frames, their tolerances twice as wide (the spread of a share goes as 1/√frames)."""


def _frames(frames: int, form: str) -> int:
    return frames if form == "batch" else frames // _STREAM_SHARE


def _tol(atol: float, form: str) -> float:
    return atol if form == "batch" else atol * _STREAM_SHARE**0.5


def _drawn(model: DetectorNoiseModel, truth: np.ndarray, rng: np.random.Generator, form: str) -> np.ndarray:
    """The model's output on ``truth`` (T, 16, 2), as one batch or as a stream of frames."""
    if form == "batch":
        return model.apply(truth, rng)
    stream = model.stream(rng)
    return np.stack([stream(frame) for frame in truth])


@pytest.mark.parametrize("form", ["batch", "stream"])
def test_pair_swaps_are_markov_chains_with_the_fitted_share_and_persistence(form: str) -> None:
    share, stay = (0.1, 0.5, 0.65, 0.0, 0.38, 0.49), (0.2, 0.74, 0.74, 0.0, 0.8, 0.73)
    model = dataclasses.replace(DetectorNoiseModel.noiseless(), pair_swap_probability=share, pair_swap_persistence=stay)
    truth = _still_pose(_frames(20000, form))
    out = _drawn(model, truth, np.random.default_rng(5), form)
    swapped = _pair_swaps(out, truth)
    np.testing.assert_allclose(swapped.mean(axis=0), share, atol=_tol(0.03, form))
    for p in range(len(LR_PAIRS)):
        if share[p] > 0:
            before, after = swapped[:-1, p], swapped[1:, p]
            assert after[before].mean() == pytest.approx(stay[p], abs=_tol(0.03, form))
    unswapped = ~swapped.any(axis=1)
    np.testing.assert_array_equal(out[unswapped], truth[unswapped])  # a noiseless model moves nothing else


def test_a_model_without_pair_swaps_draws_as_before() -> None:
    """Zero pair shares draw nothing for the chains: the same Generator gives the same output as ever."""
    truth = _still_pose(50)
    plain = DetectorNoiseModel()
    off = dataclasses.replace(plain, pair_swap_persistence=(0.5,) * 6)  # persistence alone swaps nothing
    expected = plain.apply(truth, np.random.default_rng(1))
    np.testing.assert_array_equal(off.apply(truth, np.random.default_rng(1)), expected)


def test_collapsed_pairs_put_both_joints_on_one_limb() -> None:
    share, stay = (0.0, 0.3, 0.6, 0.0, 0.2, 0.0), (0.0, 0.8, 0.85, 0.0, 0.5, 0.0)
    model = dataclasses.replace(DetectorNoiseModel.noiseless(), pair_collapse_probability=share,
                                pair_collapse_persistence=stay)  # fmt: skip
    truth = _still_pose(20000)
    out = model.apply(truth, np.random.default_rng(8))
    for p, (a, b) in enumerate(LR_PAIRS):
        collapsed = np.all(out[:, a] == out[:, b], axis=1)
        assert collapsed.mean() == pytest.approx(share[p], abs=0.03)
        if share[p] > 0:
            assert collapsed[1:][collapsed[:-1]].mean() == pytest.approx(stay[p], abs=0.03)
            on_b = np.all(out[collapsed, a] == truth[collapsed, b], axis=1)
            assert on_b.mean() == pytest.approx(0.5, abs=0.1)  # either limb, even odds per collapse
            assert np.all(on_b | np.all(out[collapsed, b] == truth[collapsed, a], axis=1))


def test_bone_bias_moves_each_joint_along_its_bone_by_a_share_of_the_size() -> None:
    """Step 0, batch and stream alike: joint j moves b_j·L_t along the image direction from its reference to it."""
    bias = tuple(np.linspace(-0.1, 0.05, 16))
    model = dataclasses.replace(DetectorNoiseModel.noiseless(), bone_bias_limbs=bias)
    truth = _still_pose(3)
    truth[1, 2] = np.nan  # a knee not projected: its ankle has no direction and stays put
    out = model.apply(truth, np.random.default_rng(0))
    streamed = model.stream(np.random.default_rng(0))(truth[1])
    size = model.apparent_size_px(truth)
    assert BIAS_REFERENCE[HIP] == SPINE
    for t in range(3):
        for j in range(16):
            bone = truth[t, j] - truth[t, BIAS_REFERENCE[j]]
            if not np.all(np.isfinite(truth[t, j])):
                assert np.all(np.isnan(out[t, j]))
                continue
            expected = truth[t, j] if not np.all(np.isfinite(bone)) else (
                truth[t, j] + bias[j] * size[t] * bone / np.linalg.norm(bone))
            np.testing.assert_allclose(out[t, j], expected, atol=1e-9)
    np.testing.assert_allclose(streamed, out[1], atol=1e-9, equal_nan=True)
    with pytest.raises(ValueError, match=r"bone_bias_limbs must be 16 values in \[-1, 1\]"):
        DetectorNoiseModel(bone_bias_limbs=(2.0,) * 16)


@pytest.mark.parametrize("form", ["batch", "stream"])
def test_persistent_outliers_are_chains_that_keep_their_offset_and_lean_inward(form: str) -> None:
    """Step 4 with a persistence: the share and the stay of each joint's chain, the offset kept while it lasts,
    the offsets' mean moved towards the body's centre by outlier_inward_limbs · L."""
    model = dataclasses.replace(DetectorNoiseModel.noiseless(), outlier_probability=0.2, outlier_persistence=0.7,
                                outlier_radius_limbs=0.5, outlier_inward_limbs=0.3)  # fmt: skip
    truth = _still_pose(_frames(12000, form))
    out = _drawn(model, truth, np.random.default_rng(4), form)
    offset = out - truth
    outlier = np.any(offset != 0.0, axis=-1)
    assert outlier.mean() == pytest.approx(0.2, abs=_tol(0.01, form))
    assert outlier[1:][outlier[:-1]].mean() == pytest.approx(0.7, abs=_tol(0.02, form))
    kept = outlier[1:] & outlier[:-1]
    np.testing.assert_array_equal(offset[1:][kept], offset[:-1][kept])  # a still pose: the same offset, exactly
    size = model.apparent_size_px(truth[:1])[0]
    inward = np.sum(offset * model.toward_centre(truth), axis=-1)[outlier] / size
    assert inward.mean() == pytest.approx(0.3, abs=_tol(0.02, form))
    assert np.linalg.norm(offset[outlier], axis=-1).max() <= (0.3 + 0.5) * size + 1e-9
    with pytest.raises(ValueError, match="outliers cannot be a share 0.8 of the frames staying with probability 0.1"):
        DetectorNoiseModel(outlier_probability=0.8, outlier_persistence=0.1)
    with pytest.raises(ValueError, match=r"outlier_inward_limbs must be in \[-1, 1\]"):
        DetectorNoiseModel(outlier_inward_limbs=1.5)


def _upright_pose(frames: int) -> np.ndarray:
    """:func:`_still_pose` with the Thorax straight above the Hip on screen (view bin 0)."""
    pose = _still_pose(frames)
    pose[:, THORAX] = pose[:, HIP] + [0.0, -80.0]
    return pose


def _rolled(pose: np.ndarray, degrees: float) -> np.ndarray:
    """``pose`` (T, 16, 2) turned in the image by ``degrees`` about its Hip (clockwise on screen, y down)."""
    a = np.radians(degrees)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (pose - pose[:, HIP:HIP + 1]) @ R.T + pose[:, HIP:HIP + 1]


@pytest.mark.parametrize("form", ["batch", "stream"])
def test_view_factors_scale_the_pair_and_outlier_shares_by_the_bodys_roll_in_the_image(form: str) -> None:
    """Step 3b: a diver turned 0, 45, 75 and 135° in the image is in view bins 0-3, and each bin's
    collapses and outliers come at the base share times that bin's factor (an outlier's times its
    joint's too), persistence unchanged."""
    upright = _upright_pose(1)
    angles, factors, outlier_factors = (0.0, 45.0, 75.0, 135.0), (0.25, 1.5, 2.0, 1.0), (0.5, 1.0, 2.0, 3.0)
    pairs = dataclasses.replace(
        DetectorNoiseModel.noiseless(), pair_collapse_probability=(0.0, 0.2, 0.3, 0.0, 0.0, 0.0),
        pair_collapse_persistence=(0.0, 0.6, 0.6, 0.0, 0.0, 0.0), pair_collapse_roll_factors=factors,
    )  # fmt: skip
    joint_factors = np.ones(16)
    joint_factors[HEAD], joint_factors[SPINE] = 2.0, 0.0  # the head twice as often, the spine never
    outliers = dataclasses.replace(DetectorNoiseModel.noiseless(), outlier_probability=0.05, outlier_persistence=0.5,
                                   outlier_radius_limbs=0.5, outlier_roll_factors=outlier_factors,
                                   outlier_joint_factors=tuple(joint_factors))  # fmt: skip
    stays, outlier_stays = [], []
    for b, angle in enumerate(angles):
        truth = _rolled(np.broadcast_to(upright, (_frames(5000, form), 16, 2)).copy(), angle)
        np.testing.assert_array_equal(pairs.roll_bins(truth[:2]), [b, b])
        out = _drawn(pairs, truth, np.random.default_rng(10 + b), form)
        for p, share in ((1, 0.2), (2, 0.3)):
            a_, b_ = LR_PAIRS[p]
            collapsed = np.all(out[:, a_] == out[:, b_], axis=1)
            assert collapsed.mean() == pytest.approx(min(share * factors[b], 1.0), abs=_tol(0.035, form)), (angle, p)
            stays.append(collapsed[1:][collapsed[:-1]])
        moved = np.any(_drawn(outliers, truth, np.random.default_rng(20 + b), form) != truth, axis=-1)
        np.testing.assert_allclose(moved.mean(axis=0), 0.05 * outlier_factors[b] * joint_factors,
                                   atol=_tol(0.03, form))  # fmt: skip
        assert moved.mean() == pytest.approx(0.05 * outlier_factors[b], abs=_tol(0.01, form)), angle
        outlier_stays.append(moved[1:][moved[:-1]])
    assert np.concatenate(stays).mean() == pytest.approx(0.6, abs=_tol(0.03, form))  # every bin's chains persist alike
    assert np.concatenate(outlier_stays).mean() == pytest.approx(0.5, abs=_tol(0.03, form))
    no_spine = _still_pose(1)
    no_spine[0, THORAX] = np.nan
    assert pairs.roll_bins(no_spine)[0] == 0
    with pytest.raises(ValueError, match=r"outlier_roll_factors must be 4 values >= 0 \(one per view bin\)"):
        DetectorNoiseModel(outlier_roll_factors=(1.0, 1.0))


def test_unit_view_factors_draw_as_before() -> None:
    """Factors of 1 (every model before step 3b) leave each draw as it was: the same Generator, the same output."""
    truth = _rolled(_upright_pose(300), 75.0)
    plain = dataclasses.replace(DetectorNoiseModel(), pair_collapse_probability=(0.0, 0.2, 0.3, 0.0, 0.1, 0.2),
                                outlier_persistence=0.4)  # fmt: skip
    expected = plain.apply(truth, np.random.default_rng(3))
    scaled = dataclasses.replace(plain, pair_collapse_roll_factors=(1.0, 1.0, 2.0, 1.0))  # bin 2 (75°) scaled
    assert not np.array_equal(scaled.apply(truth, np.random.default_rng(3)), expected, equal_nan=True)
    unit = dataclasses.replace(plain, pair_collapse_roll_factors=(5.0, 1.0, 1.0, 1.0))  # bin 0 is not drawn here
    np.testing.assert_array_equal(unit.apply(truth, np.random.default_rng(3)), expected)
