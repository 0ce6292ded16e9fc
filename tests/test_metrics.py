"""Paper metrics (eqs 22–25), Table-2 layout and the copied reference figures."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from diverfollow.geometry import mat_from_euler, rot_x, rot_y, rot_z
from diverfollow.perception import metrics as M
from diverfollow.perception.paper_results import (
    RANGE_BANDS_M,
    TABLE2_KEYS,
    TABLE2_VIDEOPOSE5CH,
    TABLE7_ABLATION_OVERALL,
    TABLE9_AUGMENTATION_OVERALL,
)


def skeleton(rng=None):
    rng = rng or np.random.default_rng(0)
    return rng.normal(scale=0.4, size=(16, 3))


def test_translation_metrics_by_hand():
    t = np.array([0.0, 0.0, 5.0])
    t_hat = t + np.array([0.1, 0.0, 0.0])
    np.testing.assert_allclose(M.translation_axis_errors(t, t_hat), [0.1, 0.0, 0.0], atol=1e-12)
    assert M.translation_error(t, t_hat) == pytest.approx(0.1)
    assert M.relative_translation_error(t, t_hat) == pytest.approx(0.02)
    batch = M.translation_error(np.stack([t, t]), np.stack([t_hat, t + [0.0, 0.3, 0.4]]))
    np.testing.assert_allclose(batch, [0.1, 0.5])


def test_rotation_error_by_hand():
    assert math.degrees(M.rotation_error(np.eye(3), rot_z(math.pi / 2))) == pytest.approx(90.0)
    assert math.degrees(M.rotation_error(rot_x(0.3), rot_x(0.3) @ rot_z(math.pi))) == pytest.approx(180.0)
    assert M.rotation_error(rot_x(1e-7), np.eye(3)) == pytest.approx(1e-7, rel=1e-6)  # no arccos precision loss
    R = mat_from_euler(0.2, -0.4, 1.0)
    assert M.rotation_error(R, R) == pytest.approx(0.0, abs=1e-12)


#: Diver attitudes in the camera frame, with the Z-Y-X pitch of R_cam_diver at and near
#: ±90° (the diver seen from behind), where differences of its Euler angles are degenerate.
ATTITUDES = [
    np.eye(3),
    mat_from_euler(0.3, math.pi / 2, -1.2),
    mat_from_euler(-2.0, -math.pi / 2, 0.4),
    mat_from_euler(1.0, math.radians(89.0), 2.5),
    mat_from_euler(0.2, -0.4, 3.1),
]


@pytest.mark.parametrize("R", ATTITUDES)
def test_euler_errors_single_body_axis_reads_on_that_axis(R):
    for axis, rot in enumerate((rot_x, rot_y, rot_z)):
        for angle in (math.radians(2.0), -0.3, 1.2):
            expected = np.zeros(3)
            expected[axis] = abs(angle)
            np.testing.assert_allclose(M.euler_errors(R, R @ rot(angle)), expected, atol=1e-12)


def test_euler_errors_within_geodesic_error_at_any_attitude():
    rng = np.random.default_rng(3)
    attitudes = np.concatenate([np.stack(ATTITUDES), Rotation.random(300, random_state=4).as_matrix()])
    for magnitude in (1e-6, math.radians(2.0), math.radians(10.0), math.radians(60.0)):
        directions = rng.normal(size=(len(attitudes), 3))
        rotvecs = magnitude * directions / np.linalg.norm(directions, axis=1, keepdims=True)
        R_hat = attitudes @ Rotation.from_rotvec(rotvecs).as_matrix()
        per_axis = M.euler_errors(attitudes, R_hat)
        geodesic = M.rotation_error(attitudes, R_hat)
        np.testing.assert_allclose(geodesic, magnitude, rtol=1e-9)
        assert np.all(per_axis <= geodesic[:, None] * (1 + 1e-9) + 1e-15)
        if magnitude <= math.radians(2.0):
            # Small errors: the body-axis components of the error's rotation vector.
            np.testing.assert_allclose(per_axis, np.abs(rotvecs), atol=magnitude**2)


def test_euler_errors_ignore_the_camera_attitude_and_wrap_at_180():
    # Differences of R_cam_diver's Z-Y-X angles read this 2° rotation about the diver's z
    # axis, 0.06° short of pitch 90°, as 71° of roll and of yaw.
    R = mat_from_euler(0.3, math.pi / 2 - 1e-3, -1.2)
    np.testing.assert_allclose(np.degrees(M.euler_errors(R, R @ rot_z(math.radians(2.0)))), [0.0, 0.0, 2.0], atol=1e-9)
    # The same relative error seen from any camera attitude gives the same per-axis errors.
    error = mat_from_euler(0.05, -0.02, 0.01)
    reference = M.euler_errors(np.eye(3), error)
    np.testing.assert_allclose(reference, [0.05, 0.02, 0.01], atol=1e-12)
    for G in ATTITUDES:
        np.testing.assert_allclose(M.euler_errors(G, G @ error), reference, atol=1e-12)
    a, b = rot_z(math.radians(179.0)), rot_z(math.radians(-179.0))
    np.testing.assert_allclose(np.degrees(M.euler_errors(a, b)), [0.0, 0.0, 2.0], atol=1e-9)
    assert M.euler_errors(np.stack([R, a]), np.stack([R @ error, b])).shape == (2, 3)
    assert M.euler_errors(np.stack([[R, a]] * 3), np.stack([[R, b]] * 3)).shape == (3, 2, 3)


def test_add_metric_invariant_cases():
    rng = np.random.default_rng(1)
    P = skeleton(rng)
    R = mat_from_euler(0.3, 0.1, -0.5)
    t = np.array([0.2, -0.1, 4.0])
    assert M.add_metric(P, R, t, R, t) == pytest.approx(0.0, abs=1e-12)
    # A pure translation offset moves every joint by the offset.
    assert M.add_metric(P, R, t, R, t + [0.0, 0.3, 0.4]) == pytest.approx(0.5)
    # The same relative error seen from a different camera pose gives the same ADD.
    G = mat_from_euler(1.0, -0.7, 2.0)
    R_hat, t_hat = R @ rot_z(0.2), t + [0.05, 0.0, 0.1]
    a = M.add_metric(P, R, t, R_hat, t_hat)
    b = M.add_metric(P, G @ R, G @ t + 1.0, G @ R_hat, G @ t_hat + 1.0)
    assert a == pytest.approx(b)
    # Per-frame skeletons and one shared skeleton agree.
    Rs, ts = np.stack([R, G]), np.stack([t, t])
    R_hats, t_hats = np.stack([R_hat, G @ rot_x(0.1)]), np.stack([t_hat, t])
    per_frame = M.add_metric(np.stack([P, P]), Rs, ts, R_hats, t_hats)
    np.testing.assert_allclose(M.add_metric(P, Rs, ts, R_hats, t_hats), per_frame)
    # Rotating a single joint at the origin changes nothing; one at 1 m by 180° moves it 2 m.
    P1 = np.zeros((16, 3))
    P1[0] = [1.0, 0.0, 0.0]
    assert M.add_metric(P1, np.eye(3), t, rot_z(math.pi), t) == pytest.approx(2.0 / 16)


def test_add_accuracy_threshold_is_half_body_height():
    H = 1.8
    add = np.array([0.1, 0.899, 0.9, 1.5])
    assert M.add_accuracy(add, H) == pytest.approx(0.5)  # 0.9 is not below 0.9
    assert M.add_accuracy(add, 2 * 1.5 + 0.01) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="body_height"):
        M.add_accuracy(add, 0.0)


def test_range_band_edges():
    edges = []
    for name, (low, high) in RANGE_BANDS_M.items():
        edges += [(low, name), (high, name), (low - 1e-3, ""), (high + 1e-3, "")]
    r = np.array([e for e, _ in edges])
    assert list(M.range_band(r)) == [n for _, n in edges]
    assert M.range_band(3.0) == "close" and M.range_band(8.0) == ""


def test_pose_error_table_keys_bands_and_units():
    rng = np.random.default_rng(2)
    P = skeleton(rng)
    ranges = [3.0, 3.2, 5.0, 11.0, 8.0]  # 8 m falls in no band
    t = np.array([[0.0, 0.0, r] for r in ranges])
    R = np.stack([mat_from_euler(0.1, 0.2, 0.3)] * len(ranges))
    t_hat = t + [0.10, 0.0, 0.0]  # 10 cm in x
    R_hat = R @ rot_x(math.radians(90.0))
    table = M.pose_error_table(R, t, R_hat, t_hat, P, body_height=1.8)
    assert list(table) == ["close", "medium", "long", "in_bands", "overall"]
    for row in table.values():
        assert tuple(row) == TABLE2_KEYS
    assert table["close"]["x_err_cm"] == pytest.approx(10.0)
    assert table["close"]["z_err_cm"] == pytest.approx(0.0)
    assert table["medium"]["rte"] == pytest.approx(0.02)
    assert table["overall"]["trans_err_cm"] == pytest.approx(10.0)
    assert table["overall"]["orient_err_deg"] == pytest.approx(90.0)
    per_axis = [table["overall"][f"{axis}_err_deg"] for axis in ("roll", "pitch", "yaw")]
    assert per_axis == pytest.approx([90.0, 0.0, 0.0], abs=1e-9)
    assert table["overall"]["rte"] == pytest.approx(np.mean([0.1 / r for r in ranges]))
    assert table["in_bands"]["rte"] == pytest.approx(np.mean([0.1 / r for r in ranges if r != 8.0]))
    add = M.add_metric(P, R, t, R_hat, t_hat)
    assert table["overall"]["add_0_5"] == pytest.approx(np.mean(add < 0.9))
    # An empty band reports NaN, not zero.
    only_close = M.pose_error_table(R[:2], t[:2], R_hat[:2], t_hat[:2], P, 1.8)
    assert all(math.isnan(v) for v in only_close["long"].values())


def test_mpjpe_and_pck_small_arrays():
    target = np.zeros((2, 16, 3))
    pred = target.copy()
    pred[0, :, 0] = 0.03
    pred[1, :, 1] = 0.01
    assert M.mpjpe(pred, target) == pytest.approx(0.02)
    t2 = np.zeros((16, 2))
    p2 = t2.copy()
    p2[:4] = [3.0, 4.0]  # 5 px off
    assert M.pck_2d(p2, t2, threshold_px=5.0) == pytest.approx(1.0)
    assert M.pck_2d(p2, t2, threshold_px=4.9) == pytest.approx(12 / 16)


def test_bad_shapes_raise_value_error():
    with pytest.raises(ValueError, match="t_est"):
        M.translation_error(np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="same shape"):
        M.translation_error(np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="R_est"):
        M.rotation_error(np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="pred"):
        M.mpjpe(np.zeros((15, 3)), np.zeros((15, 3)))
    with pytest.raises(ValueError, match="target"):
        M.pck_2d(np.zeros((16, 2)), np.zeros((16, 3)), 5.0)
    with pytest.raises(ValueError, match="joints_body"):
        M.add_metric(np.zeros((16, 2)), np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="t_true"):
        M.relative_translation_error(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="t_true"):
        M.translation_error(np.array([math.nan, 0.0, 1.0]), np.zeros(3))
    with pytest.raises(ValueError, match="R_true"):
        M.pose_error_table(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((16, 3)), 1.8)


def test_reference_figures_and_format_table():
    assert TABLE2_VIDEOPOSE5CH["overall"]["trans_err_cm"] == 29.38
    assert TABLE2_VIDEOPOSE5CH["overall"]["add_0_5"] == 0.9307
    assert TABLE7_ABLATION_OVERALL["detector2d_videopose3d"]["orient_err_deg"] == 24.75
    assert TABLE9_AUGMENTATION_OVERALL["depth"]["add_0_5"] == 0.8371
    for row in TABLE2_VIDEOPOSE5CH.values():
        assert tuple(row) == TABLE2_KEYS
    text = M.format_table(TABLE2_VIDEOPOSE5CH)
    assert "29.38" in text and "93.07" in text and "ADD(0.5)" in text and "medium" in text
    partial = M.format_table({"depth": {"trans_err_cm": 40.0}}, TABLE9_AUGMENTATION_OVERALL, title="Table 9")
    assert "40.00" in partial and "39.77" in partial
