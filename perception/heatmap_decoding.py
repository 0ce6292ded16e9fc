"""Heatmaps ↔ keypoints: training targets, DARK sub-pixel decoding, and the crop's affine transform.

Coordinates. Pixels follow OpenCV's convention everywhere: integer coordinates are pixel
centres, x to the right, y down. Three planes are involved:

* the **image** (the full camera frame, px);
* the **crop** (the square network input, ``size`` px): image → crop by the 2×3 affine
  matrix of a :class:`CropTransform` (the matrix ``cv2.warpAffine`` takes);
* the **heatmap** (``size / stride`` px): heatmap pixel k covers crop pixels
  [stride·k, stride·k + stride), so its centre is crop pixel stride·k + (stride − 1)/2
  (:func:`heatmap_to_crop`). This mapping is the one a resize with pixel-area alignment
  uses, and it is mirror-symmetric: flipping the crop flips the heatmap exactly (the
  "unbiased data processing" point of Huang et al., CVPR 2020).

Targets (:func:`gaussian_heatmaps`) are Gaussians centred on the joint's exact sub-pixel
heatmap location, sampled at the pixel centres: no rounding of the centre to a pixel, so
nothing biases the network (Zhang et al., "Distribution-Aware Coordinate Representation for
Human Pose Estimation" (DARK), CVPR 2020, §3.3).

Decoding (:func:`decode_heatmaps`) is DARK (§3.2 of the same paper): the heatmap is
smoothed with the Gaussian of the training targets (modulation, so that a network's
multi-peaked output is Gaussian-like again), rescaled to its original maximum, its log
taken, and the location refined from the integer maximum m by one Newton step of the
second-order Taylor expansion of the log-heatmap there, μ = m − H⁻¹ ∇ (three-point central
differences, exact for a quadratic, so they reach one pixel past the maximum where DARK's
code reaches two). The log of a Gaussian is an exact quadratic, so a target decodes back
to its centre to within the sampling error of the smoothing: measured on targets with
σ = 1.5 at random sub-pixel places in a 32-px heatmap, at most 1e-5 px at 5 px or more from
the edge, 0.004 px at 3 px, 0.05 px at 2 px, 0.3 px at 1 px (the smoothing's zero padding
pulls peaks at the edge inwards), where the argmax errs by up to 0.5 px everywhere, i.e.
up to 2 crop px at stride 4. The crop's margin (:data:`DEFAULT_MARGIN`) keeps a boxed
diver's joints 3 heatmap px or more from the edge.

The confidence of a joint is the maximum of its raw heatmap (1 at a target's peak); below
:data:`DEFAULT_MIN_CONFIDENCE` a joint is *missing* — reported as NaN downstream, which the
lifter pipeline fills from the joint's last sighting and PnP leaves out — rather than given
a wrong position.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter

from diverfollow.geometry import FloatArray

__all__ = [
    "DEFAULT_MARGIN",
    "DEFAULT_MIN_CONFIDENCE",
    "DEFAULT_SIGMA",
    "CropTransform",
    "DecodedKeypoints",
    "crop_to_heatmap",
    "decode_heatmaps",
    "gaussian_heatmaps",
    "heatmap_to_crop",
    "missing_joints",
]

#: Standard deviation of the target Gaussians, in heatmap pixels (HRNet's 2 at a 64×48
#: heatmap; 1.5 at 32×32 keeps the same share of the crop).
DEFAULT_SIGMA = 1.5
#: Heatmap maximum below which a joint is reported missing. A trained net puts ~1 on a
#: clearly seen joint; HRNet's evaluation keeps joints above 0.2. A starting value until
#: the detector's calibration on held-out renders (issue 9, item 5) sets it from data.
DEFAULT_MIN_CONFIDENCE = 0.3
#: Crop side as a multiple of the person box's longer side (HRNet's 1.25 padding).
DEFAULT_MARGIN = 1.25
#: Heatmap values below this are clamped before the log (a zero heatmap has no log).
_LOG_FLOOR = 1e-10


def heatmap_to_crop(points_hm: ArrayLike, stride: int) -> FloatArray:
    """Heatmap coordinates (…, 2) → crop pixels: stride·k + (stride − 1)/2 on each axis."""
    return np.asarray(points_hm, dtype=np.float64) * stride + (stride - 1) / 2.0


def crop_to_heatmap(points_crop: ArrayLike, stride: int) -> FloatArray:
    """Crop pixels (…, 2) → heatmap coordinates: the inverse of :func:`heatmap_to_crop`."""
    return (np.asarray(points_crop, dtype=np.float64) - (stride - 1) / 2.0) / stride


@dataclass(frozen=True)
class CropTransform:
    """The affine map from the full image to a square network crop (OpenCV pixel convention).

    Attributes:
        matrix: (2, 3) image → crop: [u_c, v_c] = matrix @ [u, v, 1] (``cv2.warpAffine``'s M).
        size: side of the square crop (px).
    """

    matrix: FloatArray
    size: int

    @classmethod
    def from_box(
        cls,
        box_px: ArrayLike,
        size: int,
        margin: float = DEFAULT_MARGIN,
        rotation_rad: float = 0.0,
        scale: float = 1.0,
    ) -> CropTransform:
        """The crop around a person box: square, the box's aspect kept, centred on the box.

        The crop covers ``margin · scale · max(box width, box height)`` image pixels on each
        side, so a tall box is padded left and right and a wide one top and bottom; the box
        centre maps to the crop centre ((size − 1)/2, (size − 1)/2).

        Args:
            box_px: (x0, y0, x1, y1) in image pixels, x1 > x0 and y1 > y0.
            size: side of the crop (px).
            margin: crop side over the box's longer side (≥ 1 keeps the whole box).
            rotation_rad: rotation of the crop about the box centre (training augmentation):
                the image content turns by this angle counter-clockwise as seen in the crop.
            scale: extra zoom out (> 1) or in (< 1) on top of ``margin`` (augmentation).

        Raises:
            ValueError: a box that is not four finite numbers with positive width and height,
                or a non-positive size, margin or scale.
        """
        box = np.asarray(box_px, dtype=np.float64)
        if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] <= box[0] or box[3] <= box[1]:
            raise ValueError(f"box_px must be finite (x0, y0, x1, y1) px with x1 > x0 and y1 > y0, got {box.tolist()}")
        if not (isinstance(size, (int, np.integer)) and size >= 1):
            raise ValueError(f"crop size must be a positive integer (px), got {size!r}")
        for name, value in (("margin", margin), ("scale", scale)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"crop {name} must be a positive finite number, got {value!r}")
        centre = 0.5 * (box[:2] + box[2:])
        side = float(max(box[2] - box[0], box[3] - box[1])) * margin * scale
        zoom = size / side
        c, s = np.cos(rotation_rad), np.sin(rotation_rad)
        linear = zoom * np.array([[c, s], [-s, c]])
        offset = np.full(2, (size - 1) / 2.0) - linear @ centre
        return cls(np.hstack([linear, offset[:, None]]), int(size))

    @classmethod
    def full_frame(cls, width: int, height: int, size: int) -> CropTransform:
        """The crop that holds the whole frame, aspect kept (letterboxed): for a frame without a box."""
        return cls.from_box((-0.5, -0.5, width - 0.5, height - 0.5), size, margin=1.0)

    def to_crop(self, points_px: ArrayLike) -> FloatArray:
        """Image pixels (…, 2) → crop pixels."""
        points = np.asarray(points_px, dtype=np.float64)
        return points @ self.matrix[:, :2].T + self.matrix[:, 2]

    def to_image(self, points_crop: ArrayLike) -> FloatArray:
        """Crop pixels (…, 2) → image pixels: the exact inverse of :meth:`to_crop`."""
        points = np.asarray(points_crop, dtype=np.float64)
        linear_inv = np.linalg.inv(self.matrix[:, :2])
        return (points - self.matrix[:, 2]) @ linear_inv.T

    def crop(self, frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
        """Cut the (size, size, channels) crop from ``frame`` (bilinear; black outside the frame)."""
        return np.asarray(
            cv2.warpAffine(
                np.ascontiguousarray(frame), self.matrix, (self.size, self.size),
                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0,
            ),
            dtype=np.uint8,
        )  # fmt: skip


def gaussian_heatmaps(
    keypoints_hm: ArrayLike,
    size: int | tuple[int, int],
    sigma: float = DEFAULT_SIGMA,
    visible: ArrayLike | None = None,
) -> NDArray[np.float32]:
    """Unbiased Gaussian target heatmaps: exp(−|p − μ|² / 2σ²) at every heatmap pixel centre p.

    Args:
        keypoints_hm: (…, J, 2) joint locations μ in heatmap coordinates (sub-pixel, not rounded).
        size: heatmap side, or (height, width).
        sigma: Gaussian standard deviation (heatmap px).
        visible: (…, J) bool: joints to draw; the others (and non-finite locations) get an
            all-zero heatmap. None: every finite joint.

    Returns:
        (…, J, height, width) float32 targets, peak ≤ 1 (1 when μ is a pixel centre).
    """
    points = np.asarray(keypoints_hm, dtype=np.float64)
    if points.ndim < 2 or points.shape[-1] != 2:
        raise ValueError(f"keypoints_hm must have shape (..., J, 2) heatmap px, got {points.shape}")
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive number of heatmap px, got {sigma!r}")
    height, width = (size, size) if isinstance(size, (int, np.integer)) else size
    draw = np.all(np.isfinite(points), axis=-1)
    if visible is not None:
        mask = np.asarray(visible, dtype=bool)
        if mask.shape != points.shape[:-1]:
            raise ValueError(f"visible must have shape {points.shape[:-1]} (one flag per joint), got {mask.shape}")
        draw &= mask
    safe = np.where(draw[..., None], points, 0.0)
    gx = np.exp(-((np.arange(width) - safe[..., 0:1]) ** 2) / (2 * sigma**2))  # (…, J, W)
    gy = np.exp(-((np.arange(height) - safe[..., 1:2]) ** 2) / (2 * sigma**2))  # (…, J, H)
    heatmaps = gy[..., :, None] * gx[..., None, :] * draw[..., None, None]
    return heatmaps.astype(np.float32)


@dataclass(frozen=True)
class DecodedKeypoints:
    """Joints decoded from heatmaps.

    Attributes:
        keypoints_hm: (…, J, 2) sub-pixel locations in heatmap coordinates (x, y), always finite.
        confidence: (…, J) the raw heatmap maximum of each joint.
    """

    keypoints_hm: FloatArray
    confidence: FloatArray


def _argmax_2d(heatmaps: NDArray[np.floating]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    flat = heatmaps.reshape(*heatmaps.shape[:-2], -1).argmax(axis=-1)
    return np.divmod(flat, heatmaps.shape[-1])


def decode_heatmaps(
    heatmaps: ArrayLike, sigma: float = DEFAULT_SIGMA, method: str = "dark"
) -> DecodedKeypoints:
    """Sub-pixel joint locations and confidences from heatmaps (DARK; module docstring).

    Vectorised over every leading axis (batch, joints).

    Args:
        heatmaps: (…, H, W) heatmaps (at least 3 px on each side).
        sigma: the targets' Gaussian standard deviation (heatmap px): the modulation kernel.
        method: "dark" (Gaussian modulation, log, Taylor step) or "argmax" (the integer
            maximum: the baseline DARK improves on).

    Returns:
        :class:`DecodedKeypoints`. Where the log-heatmap is not concave at the maximum (a
        flat or saddle-shaped peak) the integer maximum is kept, and the step is limited to
        ±1 px, so a location never leaves the neighbourhood of the maximum.
    """
    if method not in ("dark", "argmax"):
        raise ValueError(f"method must be 'dark' or 'argmax', got {method!r}")
    raw = np.asarray(heatmaps, dtype=np.float64)
    if raw.ndim < 2 or raw.shape[-1] < 3 or raw.shape[-2] < 3:
        raise ValueError(f"heatmaps must have shape (..., H, W) with H, W >= 3, got {raw.shape}")
    raw = np.where(np.isfinite(raw), raw, 0.0)
    row, col = _argmax_2d(raw)
    confidence = np.take_along_axis(
        raw.reshape(*raw.shape[:-2], -1), (row * raw.shape[-1] + col)[..., None], axis=-1
    )[..., 0]
    location = np.stack([col, row], axis=-1).astype(np.float64)
    if method == "argmax":
        return DecodedKeypoints(location, confidence)

    height, width = raw.shape[-2:]
    axes = (raw.ndim - 2, raw.ndim - 1)
    smooth = gaussian_filter(raw, sigma=sigma, axes=axes, mode="constant", truncate=3.0)
    peak = smooth.max(axis=axes, keepdims=True)
    smooth = smooth * (np.maximum(raw.max(axis=axes, keepdims=True), 0.0) / np.where(peak > 0, peak, 1.0))
    # The 3×3 neighbourhood of the maximum in one gather, the edge row or column repeated
    # past the border (a maximum on the edge gets a zero one-sided difference there).
    offsets = np.array([-1, 0, 1])
    rows = np.clip(row[..., None] + offsets, 0, height - 1)  # (…, 3)
    cols = np.clip(col[..., None] + offsets, 0, width - 1)
    index = rows[..., :, None] * width + cols[..., None, :]  # (…, 3, 3)
    flat = smooth.reshape(*smooth.shape[:-2], -1)
    near = np.take_along_axis(flat, index.reshape(*index.shape[:-2], 9), axis=-1).reshape(index.shape)
    log_hm = np.log(np.maximum(near, _LOG_FLOOR))  # [1 + dr, 1 + dc]
    centre = log_hm[..., 1, 1]
    dx = 0.5 * (log_hm[..., 1, 2] - log_hm[..., 1, 0])
    dy = 0.5 * (log_hm[..., 2, 1] - log_hm[..., 0, 1])
    dxx = log_hm[..., 1, 2] - 2 * centre + log_hm[..., 1, 0]
    dyy = log_hm[..., 2, 1] - 2 * centre + log_hm[..., 0, 1]
    dxy = 0.25 * (log_hm[..., 2, 2] - log_hm[..., 2, 0] - log_hm[..., 0, 2] + log_hm[..., 0, 0])
    det = dxx * dyy - dxy**2
    concave = (dxx < 0) & (det > 1e-12)
    safe_det = np.where(concave, det, 1.0)
    # −H⁻¹∇ with H = [[dxx, dxy], [dxy, dyy]].
    step_x = -(dyy * dx - dxy * dy) / safe_det
    step_y = -(dxx * dy - dxy * dx) / safe_det
    step = np.stack([step_x, step_y], axis=-1)
    step = np.where(concave[..., None], np.clip(step, -1.0, 1.0), 0.0)
    return DecodedKeypoints(location + step, confidence)


def missing_joints(confidence: ArrayLike, min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> NDArray[np.bool_]:
    """(…, J) True where a joint's confidence is below ``min_confidence`` (or not finite): missing, not wrong."""
    conf = np.asarray(confidence, dtype=np.float64)
    return ~(np.isfinite(conf) & (conf >= min_confidence))

