"""The diver-pose Kalman filter and RTS smoother keep their promises."""

import math

import numpy as np
import pytest

from diverfollow.geometry import mat_from_euler, rot_z, rotation_angle
from diverfollow.perception.kalman import (
    DiverPoseFilter,
    FilterConfig,
    PoseMeasurement,
    rts_smooth,
)

DT = 0.1


def noisy_constant_velocity(rng, n=200, p0=(0.5, -0.2, 5.0), v=(0.2, 0.05, -0.02), sigma=(0.07, 0.045, 0.27)):
    # noise matched to FilterConfig's defaults at ~5 m (std 1.5 %, 1 %, 6 % of depth)
    t = np.arange(n) * DT
    truth = np.asarray(p0) + t[:, None] * np.asarray(v)
    meas = truth + rng.normal(size=truth.shape) * np.asarray(sigma)
    R = mat_from_euler(0.1, 0.2, 0.3)
    return truth, [PoseMeasurement(R, m) for m in meas], np.asarray(v)


def rms(err):
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1))))


def test_constant_velocity_is_smoothed_and_velocity_recovered():
    rng = np.random.default_rng(0)
    truth, meas, v = noisy_constant_velocity(rng)
    kf = DiverPoseFilter()
    out = [kf.update(m, DT) for m in meas]
    est = np.array([o.translation for o in out])
    raw = np.array([m.translation for m in meas])
    settle = 30
    assert all(o.valid for o in out)
    assert sum(o.accepted for o in out) >= len(out) - 2  # the 0.999 gate may reject a rare tail sample
    assert rms(est[settle:] - truth[settle:]) < 0.6 * rms(raw[settle:] - truth[settle:])
    vel = np.array([o.velocity for o in out])[-50:].mean(axis=0)
    assert np.linalg.norm(vel - v) < 0.06


def test_yaw_sweep_through_180_has_no_jump():
    rng = np.random.default_rng(1)
    kf = DiverPoseFilter()
    yaws = np.linspace(2.0, 2.0 + 2.5, 120)  # crosses +π → −π
    prev = None
    max_step = 0.0
    errs = []
    for yaw in yaws:
        noise = mat_from_euler(*rng.normal(scale=0.05, size=3))
        truth = rot_z(float(yaw)) @ mat_from_euler(0.2, -0.1, 0.0)
        out = kf.update(PoseMeasurement(truth @ noise, np.array([0.0, 0.0, 4.0])), DT)
        assert out.accepted
        if prev is not None:
            max_step = max(max_step, rotation_angle(prev, out.rotation))
        prev = out.rotation
        errs.append(rotation_angle(truth, out.rotation))
    true_step = (yaws[1] - yaws[0])
    assert max_step < true_step + 0.08  # 0.021 rad per frame of true motion plus some noise
    assert np.mean(errs[20:]) < 0.06
    assert abs(np.linalg.norm(out.angular_velocity) - true_step / DT) < 0.05


def test_outlier_is_gated_and_counts_as_missed():
    rng = np.random.default_rng(2)
    _, meas, _ = noisy_constant_velocity(rng, n=60)
    kf = DiverPoseFilter()
    for m in meas[:50]:
        kf.update(m, DT)
    before = kf.update(None, DT)  # prediction reference for the outlier frame
    kf2 = DiverPoseFilter()
    for m in meas[:50]:
        kf2.update(m, DT)
    jumped = PoseMeasurement(meas[50].rotation, meas[50].translation + np.array([5.0, 0.0, 0.0]))
    out = kf2.update(jumped, DT)
    assert not out.accepted and out.valid
    assert out.age_s == pytest.approx(DT)
    np.testing.assert_allclose(out.translation, before.translation, atol=1e-12)
    # A flipped orientation (PnP's mirror solution) is gated too.
    flipped = PoseMeasurement(meas[51].rotation @ rot_z(math.pi), meas[51].translation)
    assert not kf2.update(flipped, DT).accepted
    assert kf2.update(meas[52], DT).accepted


def test_missed_frames_grow_covariance_and_follow_constant_velocity():
    rng = np.random.default_rng(3)
    truth, meas, v = noisy_constant_velocity(rng, n=100, sigma=(0.01, 0.01, 0.02))
    cfg = FilterConfig(max_coast_s=1.0, coast_decay_s=0.0)  # constant rates while coasting
    kf = DiverPoseFilter(cfg)
    for m in meas[:80]:
        last = kf.update(m, DT)
    traces = [np.trace(last.position_covariance)]
    for k in range(1, 16):
        out = kf.update(None, DT)
        traces.append(np.trace(out.position_covariance))
        assert not out.accepted
        assert out.age_s == pytest.approx(k * DT)
        assert out.valid == (k * DT <= 1.0 + 1e-9)
        np.testing.assert_allclose(out.translation, last.translation + k * DT * last.velocity, atol=1e-9)
        np.testing.assert_allclose(out.translation, truth[79] + k * DT * v, atol=0.1)
    assert np.all(np.diff(traces) > 0)
    # Re-acquisition after a long loss re-initialises at the measurement, even far away.
    far = PoseMeasurement(np.eye(3), np.array([3.0, 1.0, 9.0]))
    out = kf.update(far, DT)
    assert out.accepted and out.valid and out.age_s == 0.0
    np.testing.assert_allclose(out.translation, far.translation)
    np.testing.assert_allclose(out.velocity, 0.0)


def test_rts_smoothing_beats_filtering():
    rng = np.random.default_rng(4)
    n = 150
    t = np.arange(n) * DT
    truth_p = np.stack([0.3 * np.sin(0.5 * t), 0.1 * t, 5.0 + 0.5 * np.cos(0.3 * t)], axis=1)
    truth_R = [rot_z(0.4 * tk) @ mat_from_euler(0.3, 0.1, 0.0) for tk in t]
    meas = []
    for k in range(n):
        if k % 7 == 3:
            meas.append(None)
            continue
        noise_R = mat_from_euler(*rng.normal(scale=0.1, size=3))
        meas.append(PoseMeasurement(truth_R[k] @ noise_R, truth_p[k] + rng.normal(size=3) * (0.08, 0.05, 0.3)))
    res = rts_smooth(meas, DT)
    assert len(res.filtered) == len(res.smoothed) == n
    f = np.array([p.translation for p in res.filtered])
    s = np.array([p.translation for p in res.smoothed])
    assert rms(s - truth_p) < 0.8 * rms(f - truth_p)
    f_rot = np.mean([rotation_angle(a, p.rotation) for a, p in zip(truth_R, res.filtered, strict=True)])
    s_rot = np.mean([rotation_angle(a, p.rotation) for a, p in zip(truth_R, res.smoothed, strict=True)])
    assert s_rot < 0.8 * f_rot
    # The last frame has no future: smoothing leaves it as filtered.
    np.testing.assert_allclose(res.smoothed[-1].translation, res.filtered[-1].translation)


def test_rts_handles_leading_misses_and_reinitialisation():
    R = np.eye(3)
    meas = [None, None] + [PoseMeasurement(R, np.array([0.0, 0.0, 4.0 + 0.01 * k])) for k in range(10)]
    meas += [None] * 30 + [PoseMeasurement(R, np.array([1.0, 0.0, 6.0 + 0.01 * k])) for k in range(10)]
    res = rts_smooth(meas, np.full(len(meas), DT))
    assert not res.smoothed[0].valid and np.all(np.isnan(res.smoothed[0].translation))
    assert res.smoothed[-1].valid
    assert abs(res.smoothed[42].translation[0] - 1.0) < 1e-6  # re-initialised segment starts afresh


def test_determinism():
    rng = np.random.default_rng(5)
    _, meas, _ = noisy_constant_velocity(rng, n=50)
    meas[10] = None
    kf1, kf2 = DiverPoseFilter(), DiverPoseFilter()
    a = [kf1.update(m, DT) for m in meas]
    b = [kf2.update(m, DT) for m in meas]
    kf1.reset()
    c = [kf1.update(m, DT) for m in meas]
    for x, y, z in zip(a, b, c, strict=True):
        for u, w, r in zip(x, y, z, strict=True):
            np.testing.assert_array_equal(u, w)
            np.testing.assert_array_equal(u, r)


def test_bad_inputs_raise_value_error_naming_the_argument():
    kf = DiverPoseFilter()
    good = PoseMeasurement(np.eye(3), np.array([0.0, 0.0, 3.0]))
    for dt in (0.0, -0.1, math.nan, math.inf, "x"):
        with pytest.raises(ValueError, match="dt"):
            kf.update(good, dt)
    with pytest.raises(ValueError, match="translation"):
        kf.update(PoseMeasurement(np.eye(3), np.array([0.0, math.nan, 3.0])), DT)
    with pytest.raises(ValueError, match="translation"):
        kf.update(PoseMeasurement(np.eye(3), np.zeros(4)), DT)
    with pytest.raises(ValueError, match="rotation"):
        kf.update(PoseMeasurement(np.eye(4), np.zeros(3)), DT)
    with pytest.raises(ValueError, match="rotation"):
        kf.update(PoseMeasurement(2 * np.eye(3), np.zeros(3)), DT)
    with pytest.raises(ValueError, match="rotation"):
        kf.update(PoseMeasurement(np.diag([1.0, 1.0, -1.0]), np.zeros(3)), DT)
    with pytest.raises(ValueError, match="measurement"):
        kf.update(np.zeros(3), DT)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="position_accel_psd"):
        FilterConfig(position_accel_psd=-1.0)
    with pytest.raises(ValueError, match="translation_noise_per_m"):
        FilterConfig(translation_noise_per_m=(0.1, 0.1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gate_probability"):
        FilterConfig(gate_probability=0.0)
    with pytest.raises(ValueError, match="dt"):
        rts_smooth([good, good], [DT])
    assert not kf.initialised  # nothing bad got in


def test_filtering_in_a_navigation_frame_is_the_camera_frame_filter_rotated():
    """Round trip: a static rotated navigation frame must give the camera-frame result, rotated."""
    rng = np.random.default_rng(3)
    _, meas, _ = noisy_constant_velocity(rng, n=60)
    R_nav_cam, p_nav_cam = mat_from_euler(0.3, -0.5, 2.0), np.array([4.0, -1.0, -10.0])
    in_camera, in_nav = DiverPoseFilter(), DiverPoseFilter()
    for m in meas:
        a = in_camera.update(m, DT)
        nav = PoseMeasurement(R_nav_cam @ m.rotation, R_nav_cam @ m.translation + p_nav_cam, R_nav_cam, p_nav_cam)
        b = in_nav.update(nav, DT)
        assert a.accepted == b.accepted
    np.testing.assert_allclose(R_nav_cam @ a.translation + p_nav_cam, b.translation, atol=1e-9)
    np.testing.assert_allclose(R_nav_cam @ a.velocity, b.velocity, atol=1e-9)
    np.testing.assert_allclose(R_nav_cam @ a.position_covariance @ R_nav_cam.T, b.position_covariance, atol=1e-12)
    assert rotation_angle(R_nav_cam @ a.rotation, b.rotation) < 1e-9
    with pytest.raises(ValueError, match="come together"):
        in_nav.update(PoseMeasurement(np.eye(3), np.ones(3), R_nav_cam, None), DT)


def test_a_track_acquired_on_a_bad_solution_is_reacquired():
    kf = DiverPoseFilter(FilterConfig(reacquire_after_rejections=3))
    kf.update(PoseMeasurement(np.eye(3), np.array([0.0, 0.0, 11.0])), DT)  # a wild first solution
    good = [kf.update(PoseMeasurement(np.eye(3), np.array([0.0, 0.0, 5.0])), DT) for _ in range(4)]
    assert [g.accepted for g in good] == [False, False, True, True]
    assert good[-1].translation[2] == pytest.approx(5.0, abs=0.05)
    with pytest.raises(ValueError, match="reacquire_after_rejections"):
        FilterConfig(reacquire_after_rejections=0)


def test_outliers_that_disagree_with_each_other_do_not_take_the_track_over():
    """Gated-out solutions re-initialise the track only when they agree (a flipped pose, then one a metre deeper)."""
    kf = DiverPoseFilter(FilterConfig(reacquire_after_rejections=3))
    for _ in range(20):
        kf.update(PoseMeasurement(np.eye(3), np.array([0.0, 0.0, 3.0])), DT)
    flipped = mat_from_euler(0.0, math.pi, 0.0)
    outliers = [np.array([0.0, 0.0, 3.1]), np.array([0.0, 0.0, 4.6]), np.array([1.2, 0.0, 3.2])]
    steps = [kf.update(PoseMeasurement(flipped, t), DT) for t in outliers]
    assert not any(s.accepted for s in steps)
    assert steps[-1].translation[2] == pytest.approx(3.0, abs=0.05)
    assert rotation_angle(steps[-1].rotation, np.eye(3)) < 1e-6
    # the same flipped pose three times in a row is a track the filter lost: it takes it
    again = [kf.update(PoseMeasurement(flipped, np.array([0.0, 0.0, 4.6])), DT) for _ in range(3)]
    assert [s.accepted for s in again] == [False, False, True]
    assert again[-1].translation[2] == pytest.approx(4.6, abs=1e-9)


def test_coasting_rates_decay_with_their_time_constant():
    """While coasting, the velocity decays e^(−t/τ) and the estimate moves by its integral: at most v·(dt + τ)."""
    rng = np.random.default_rng(3)
    _, meas, _ = noisy_constant_velocity(rng, n=100, sigma=(0.01, 0.01, 0.02))
    tau = 0.5
    kf = DiverPoseFilter(FilterConfig(coast_decay_s=tau))
    for m in meas[:80]:
        last = kf.update(m, DT)
    for k in range(1, 21):
        out = kf.update(None, DT)
        decayed = math.exp(-(k - 1) * DT / tau)  # the first step after a measurement still moves at the full rate
        np.testing.assert_allclose(out.velocity, decayed * last.velocity, atol=1e-9)
        np.testing.assert_allclose(out.translation, last.translation + (DT + tau * (1 - decayed)) * last.velocity,
                                   atol=1e-9)  # fmt: skip
    assert np.linalg.norm(out.translation - last.translation) < (DT + tau) * np.linalg.norm(last.velocity)
    assert kf.update(meas[99], DT).accepted  # 2 s later the track is picked up again
    with pytest.raises(ValueError, match="coast_decay_s"):
        FilterConfig(coast_decay_s=-1.0)


def test_a_run_whose_positions_agree_takes_over_though_its_orientations_scatter():
    """Near the diver, right positions can come with scattered orientations: the track must still give way to them."""
    kf = DiverPoseFilter(FilterConfig(reacquire_after_rejections=3))
    for _ in range(20):
        kf.update(PoseMeasurement(np.eye(3), np.array([0.0, 0.0, 2.9])), DT)
    turns = [mat_from_euler(0.0, math.pi, 0.0), mat_from_euler(0.0, 2.3, 0.0), mat_from_euler(0.9, 0.0, 0.0)]
    steps = [kf.update(PoseMeasurement(R, np.array([0.0, 0.0, 2.0])), DT) for R in turns]
    assert [s.accepted for s in steps] == [False, False, True]
    assert steps[-1].translation[2] == pytest.approx(2.0, abs=1e-9)
