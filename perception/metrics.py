"""Pose-estimation metrics of the source paper (Wang et al., Sensors 2026, eqs 22–25).

Every function takes the true pose first and the estimate second. Poses are the diver's
body frame in the OpenCV camera frame: rotations ``R_cam_diver`` (…, 3, 3) and
translations ``t_cam_diver`` (…, 3) in metres. Functions return SI units (m, rad) or
fractions; only :func:`pose_error_table` and :func:`format_table` — the report layer —
convert to centimetres and degrees, as the paper's Table 2 does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from diverfollow.geometry import FloatArray, rotation_angle
from diverfollow.perception.paper_results import (
    RANGE_BANDS_M,
    TABLE2_KEYS,
    TABLE2_VIDEOPOSE5CH,
)
from diverfollow.skeleton import NUM_JOINTS

__all__ = [
    "BANDS",
    "add_accuracy",
    "add_metric",
    "euler_errors",
    "format_table",
    "mpjpe",
    "pck_2d",
    "pose_error_table",
    "range_band",
    "relative_translation_error",
    "rotation_error",
    "translation_axis_errors",
    "translation_error",
]

#: Table-2 columns: the three range bands, the frames in any of them ("in_bands", not the paper's), then all
#: frames ("overall": also those between and beyond the bands, such as an approach from far away).
BANDS: tuple[str, ...] = ("close", "medium", "long", "in_bands", "overall")


# --------------------------------------------------------------------------- shape checks


def _vectors(name: str, a: ArrayLike, dim: int = 3) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _rotations(name: str, R: ArrayLike) -> FloatArray:
    arr = np.asarray(R, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


def _same_shape(name_a: str, a: FloatArray, name_b: str, b: FloatArray) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_a} and {name_b} must have the same shape, got {a.shape} and {b.shape}")


def _joints(name: str, a: ArrayLike, dim: int) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (NUM_JOINTS, dim):
        raise ValueError(f"{name} must have shape (..., {NUM_JOINTS}, {dim}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return arr


# --------------------------------------------------------------------------- per-frame errors


def translation_axis_errors(t_true: ArrayLike, t_est: ArrayLike) -> FloatArray:
    """Absolute per-axis translation errors |t̂ − t| (…, 3), m, camera axes (x, y, z).

    The paper's Table 2 "X/Y/Z" columns (reported there in cm) are their means.
    """
    t, t_hat = _vectors("t_true", t_true), _vectors("t_est", t_est)
    _same_shape("t_true", t, "t_est", t_hat)
    return np.abs(t_hat - t)


def euler_errors(R_true: ArrayLike, R_est: ArrayLike) -> FloatArray:
    """Absolute roll/pitch/yaw errors (…, 3), rad: the Euler angles of the error rotation.

    Definition used here: the error rotation ``E = R_trueᵀ · R̂`` (so that R̂ = R_true · E)
    acts in the diver's body frame (DESIGN.md step 4: x from hip to thorax, y across the
    shoulders, z = x × y); its roll, pitch and yaw are the angles about those body axes
    x, y, z, with the project's composition E = Rz(yaw) · Ry(pitch) · Rx(roll)
    (:func:`diverfollow.geometry.euler_from_mat`), taken with SciPy's ``Rotation``. Each
    is at most the geodesic error of eq (23) (:func:`rotation_error`) — exactly, for
    errors below 90° — and for a small error they are the body-axis components of its
    rotation vector. A rotation about one body axis reads on that axis alone.

    The paper's Table 2 roll/pitch/yaw columns (in degrees; the paper gives no equation
    for them — eqs 22–25 are translation, rotation, RTE and ADD) are differences of the
    Euler angles of the true and estimated R_cam_diver. Seen from behind, the diver's
    forward axis lies along the optical axis, so the Z-Y-X pitch of R_cam_diver sits near
    ±90°, where roll and yaw are degenerate: a 2° rotation there reads as ~30° of roll
    and of yaw. Our figures are therefore not the paper's definition; they are what its
    columns intend, error about each of the diver's axes, at every attitude.
    """
    R, R_hat = _rotations("R_true", R_true), _rotations("R_est", R_est)
    _same_shape("R_true", R, "R_est", R_hat)
    error = np.swapaxes(R, -1, -2) @ R_hat
    # Intrinsic "ZYX" returns (yaw, pitch, roll) of E = Rz(yaw)·Ry(pitch)·Rx(roll).
    yaw_pitch_roll = Rotation.from_matrix(error.reshape(-1, 3, 3)).as_euler("ZYX")
    return np.abs(yaw_pitch_roll[:, ::-1]).reshape(R.shape[:-2] + (3,))


def translation_error(t_true: ArrayLike, t_est: ArrayLike) -> FloatArray:
    """Translation error ‖t − t̂‖ (…,), m — paper eq (22)."""
    t, t_hat = _vectors("t_true", t_true), _vectors("t_est", t_est)
    _same_shape("t_true", t, "t_est", t_hat)
    return np.linalg.norm(t - t_hat, axis=-1)


def rotation_error(R_true: ArrayLike, R_est: ArrayLike) -> FloatArray:
    """Rotation error arccos((tr(R R̂ᵀ) − 1) / 2) (…,), rad, in [0, π] — paper eq (23).

    Frame by frame with :func:`diverfollow.geometry.rotation_angle`, which evaluates eq (23)
    in a form that keeps full precision near 0 and π, where arccos does not.
    """
    R, R_hat = _rotations("R_true", R_true), _rotations("R_est", R_est)
    _same_shape("R_true", R, "R_est", R_hat)
    angles = [rotation_angle(a, b) for a, b in zip(R.reshape(-1, 3, 3), R_hat.reshape(-1, 3, 3), strict=True)]
    return np.asarray(angles, dtype=np.float64).reshape(R.shape[:-2])


def relative_translation_error(t_true: ArrayLike, t_est: ArrayLike) -> FloatArray:
    """Relative translation error RTE = ‖t − t̂‖ / ‖t‖ (…,), fraction — paper eq (24)."""
    t = _vectors("t_true", t_true)
    norm = np.linalg.norm(t, axis=-1)
    if np.any(norm <= 0):
        raise ValueError("t_true must be non-zero: RTE divides by the true range ‖t‖")
    return translation_error(t, t_est) / norm


def add_metric(
    joints_body: ArrayLike, R_true: ArrayLike, t_true: ArrayLike, R_est: ArrayLike, t_est: ArrayLike
) -> FloatArray:
    """ADD (…,), m: mean over the joints of ‖(R p + t) − (R̂ p + t̂)‖ — paper eq (25).

    ``joints_body`` are the diver's 16 joints in his body frame, (16, 3) for one skeleton
    or (…, 16, 3) per frame; the poses are (…, 3, 3) and (…, 3).
    """
    P = _joints("joints_body", joints_body, 3)
    R, R_hat = _rotations("R_true", R_true), _rotations("R_est", R_est)
    t, t_hat = _vectors("t_true", t_true), _vectors("t_est", t_est)
    _same_shape("R_true", R, "R_est", R_hat)
    _same_shape("t_true", t, "t_est", t_hat)
    if R.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"R_true (…, 3, 3) and t_true (…, 3) must share leading dims, got {R.shape} and {t.shape}")
    # (R p + t) − (R̂ p + t̂) = (R − R̂) p + (t − t̂); row vectors: p @ (R − R̂)ᵀ, broadcasting
    # one (16, 3) skeleton over the frames.
    moved = P @ np.swapaxes(R - R_hat, -1, -2) + (t - t_hat)[..., None, :]
    return np.linalg.norm(moved, axis=-1).mean(axis=-1)


def add_accuracy(add: ArrayLike, body_height: ArrayLike, fraction: float = 0.5) -> float:
    """ADD(0.5): share of frames whose ADD is below ``fraction`` × the diver's body height.

    ``add`` (N,) in m; ``body_height`` in m, one for all frames or (N,) per frame (frames
    of several divers); strict inequality, as "below" in the paper.
    """
    a = np.asarray(add, dtype=np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError("add must hold at least one frame")
    h = np.asarray(body_height, dtype=np.float64)
    if h.ndim > 1 or (h.ndim == 1 and h.shape != a.shape) or not (np.all(np.isfinite(h)) and np.all(h > 0)):
        raise ValueError(
            f"body_height must be a finite length > 0 in metres, one or one per frame ({a.size}), got {body_height!r}"
        )
    if not (fraction > 0):
        raise ValueError(f"fraction must be > 0, got {fraction!r}")
    return float(np.mean(a < fraction * h))


def mpjpe(pred: ArrayLike, target: ArrayLike) -> float:
    """Mean per-joint position error, m: mean of ‖pred − target‖ over (…, 16, 3) joints.

    Protocol #1 of Human3.6M (no alignment) — the lifter's 3D loss term in the paper.
    """
    p, q = _joints("pred", pred, 3), _joints("target", target, 3)
    _same_shape("pred", p, "target", q)
    return float(np.linalg.norm(p - q, axis=-1).mean())


def pck_2d(pred: ArrayLike, target: ArrayLike, threshold_px: float) -> float:
    """Percentage of correct 2D keypoints (fraction): share of joints within ``threshold_px`` pixels.

    ``pred`` and ``target`` are (…, 16, 2) image coordinates (u, v), px; a joint counts
    as correct when its distance is ≤ the threshold.
    """
    p, q = _joints("pred", pred, 2), _joints("target", target, 2)
    _same_shape("pred", p, "target", q)
    if not (math.isfinite(threshold_px) and threshold_px > 0):
        raise ValueError(f"threshold_px must be a finite pixel distance > 0, got {threshold_px!r}")
    return float(np.mean(np.linalg.norm(p - q, axis=-1) <= threshold_px))


# --------------------------------------------------------------------------- range bands and Table 2


def range_band(range_m: ArrayLike) -> np.ndarray:
    """Paper range band of each true range ‖t‖ (m): "close", "medium", "long" or "" (none).

    Bands (paper): close 2.643–3.499 m, medium 4.484–6.029 m, long 10.070–11.477 m, both
    edges inclusive.
    """
    r = np.asarray(range_m, dtype=np.float64)
    out = np.full(r.shape, "", dtype="<U6")
    for name, (low, high) in RANGE_BANDS_M.items():
        out[(r >= low) & (r <= high)] = name
    return out


def pose_error_table(
    R_true: ArrayLike,
    t_true: ArrayLike,
    R_est: ArrayLike,
    t_est: ArrayLike,
    joints_body: ArrayLike,
    body_height: ArrayLike,
) -> dict[str, dict[str, float]]:
    """Pose errors in the layout of the paper's Table 2, per range band and overall.

    Inputs: N frames of true and estimated poses, (N, 3, 3) and (N, 3), camera frame, m;
    the diver's joints in his body frame, (16, 3) or (N, 16, 3), m; his body height, m,
    one or (N,) per frame.
    Frames with no estimate must be left out by the caller (ADD(0.5) then describes the
    frames that had one).

    Returns ``{band: row}`` for ``band`` in :data:`BANDS`, each row with exactly the keys
    of :data:`TABLE2_KEYS` — means over the band's frames: ``x/y/z_err_cm`` and
    ``trans_err_cm`` in cm, ``roll/pitch/yaw_err_deg`` and ``orient_err_deg`` in degrees,
    ``rte`` and ``add_0_5`` as fractions. The band is that of the true range ‖t‖; "in_bands"
    pools the frames of the three bands, "overall" every frame (those outside all three bands
    count there only); a band with no frames has NaN values.
    """
    R, R_hat = _rotations("R_true", R_true), _rotations("R_est", R_est)
    t, t_hat = _vectors("t_true", t_true), _vectors("t_est", t_est)
    if R.ndim != 3 or t.ndim != 2 or R.shape[0] != t.shape[0] or t.shape[0] == 0:
        raise ValueError(
            f"R_true must be (N, 3, 3) and t_true (N, 3) with the same N ≥ 1, got {R.shape} and {t.shape}"
        )
    _same_shape("R_true", R, "R_est", R_hat)
    _same_shape("t_true", t, "t_est", t_hat)

    axis = translation_axis_errors(t, t_hat) * 100.0
    euler = np.degrees(euler_errors(R, R_hat))
    per_frame = {
        "x_err_cm": axis[:, 0],
        "y_err_cm": axis[:, 1],
        "z_err_cm": axis[:, 2],
        "roll_err_deg": euler[:, 0],
        "pitch_err_deg": euler[:, 1],
        "yaw_err_deg": euler[:, 2],
        "trans_err_cm": translation_error(t, t_hat) * 100.0,
        "rte": relative_translation_error(t, t_hat),
        "orient_err_deg": np.degrees(rotation_error(R, R_hat)),
    }
    add = add_metric(joints_body, R, t, R_hat, t_hat)
    bands = range_band(np.linalg.norm(t, axis=-1))
    table: dict[str, dict[str, float]] = {}
    for band in BANDS:
        mask = {"overall": np.ones(len(t), dtype=bool), "in_bands": bands != ""}.get(band, bands == band)
        if not mask.any():
            table[band] = dict.fromkeys(TABLE2_KEYS, math.nan)
            continue
        row = {key: float(np.mean(values[mask])) for key, values in per_frame.items()}
        heights = np.asarray(body_height, dtype=np.float64)
        row["add_0_5"] = add_accuracy(add[mask], heights[mask] if heights.ndim == 1 else heights)
        table[band] = {key: row[key] for key in TABLE2_KEYS}
    return table


_ROW_LABELS: dict[str, str] = {
    "x_err_cm": "X error (cm)",
    "y_err_cm": "Y error (cm)",
    "z_err_cm": "Z error (cm)",
    "roll_err_deg": "roll error (°)",
    "pitch_err_deg": "pitch error (°)",
    "yaw_err_deg": "yaw error (°)",
    "trans_err_cm": "translation error (cm)",
    "rte": "RTE (%)",
    "orient_err_deg": "orientation error (°)",
    "add_0_5": "ADD(0.5) (%)",
}


def _cell(key: str, value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{100.0 * value:.2f}" if key in ("rte", "add_0_5") else f"{value:.2f}"


def format_table(
    ours: Mapping[str, Mapping[str, float]],
    reference: Mapping[str, Mapping[str, float]] = TABLE2_VIDEOPOSE5CH,
    title: str = "Pose errors (ours | paper, Table 2)",
) -> str:
    """Plain-text table of ``ours`` beside ``reference``, one row per metric, two columns per band.

    ``ours`` and ``reference`` map a band (or a variant name) to a row as returned by
    :func:`pose_error_table`; columns follow ``ours``' order, and a missing reference
    figure prints as "—". RTE and ADD(0.5) print in percent.
    """
    columns = list(ours)
    keys = [k for k in TABLE2_KEYS if any(k in ours[c] for c in columns)]
    label_w = max(len(_ROW_LABELS.get(k, k)) for k in keys)
    width = {c: max(8, len(c)) for c in columns}
    header = " " * label_w + "".join(f" | {c:>{width[c]}} {'paper':>8}" for c in columns)
    lines = [title, header, "-" * len(header)]
    for key in keys:
        cells = "".join(
            f" | {_cell(key, ours[c].get(key)):>{width[c]}} {_cell(key, reference.get(c, {}).get(key)):>8}"
            for c in columns
        )
        lines.append(f"{_ROW_LABELS.get(key, key):<{label_w}}{cells}")
    return "\n".join(lines)
