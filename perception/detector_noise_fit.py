"""Fitting :class:`~diverfollow.perception.detector_noise.DetectorNoiseModel` to a detector's measured 2D errors.

The ``synthetic`` perception mode stands in for ``full`` only if its detector-noise model
has the learned detector's statistics. :func:`fit_detector_noise` estimates every
parameter of the model from :class:`DetectorErrorFrames` — per camera frame the true 2D
joints with their in-image and occlusion flags (the world's projections and ray casts),
and the detector's output on that frame (``python -m diverfollow.calibrate_detector``
records them from ``full``-mode episodes, so that the detector sees video and the
errors' temporal correlation can be measured). :func:`error_statistics` summarises
measured or simulated errors (median and p90 px error, missing rate), and
:func:`simulate_detections` runs a model on the same true joints, for the check that a
fit reproduces what it was fitted to.

The fit, in the order the parameters depend on each other (steps of the model's docstring):

1. **L/R swaps** (step 3), per left/right pair p of
   :data:`~diverfollow.perception.detector_noise.LR_PAIRS`: a frame is *decidable* for
   the pair when both joints are in the image and found and lie apart (the true joints'
   distance ≥ :data:`SWAP_MIN_SEPARATION` × the apparent size L_t). A detection is *on* a
   true joint of its pair when it is within :data:`SWAP_RATIO` of its distance to the
   other; the pair is *swapped* when each detection is on the other joint's truth.
   ``pair_swap_probability[p]`` = swapped / decidable (not collapsed: the model's collapse
   overrides its swap), ``pair_swap_persistence[p]`` = the share of swapped decidable frames whose
   successor in the track (decidable too) is swapped, raised where needed to the least
   the chain allows (π·(1 − a) ≤ 1 − π). A swap in an undecidable frame costs nothing and
   cannot be seen. The whole-frame ``swap_probability`` is 0: a frame's swaps are its
   pairs' (a whole-frame swap shows as every pair swapped at once). A decidable pair is
   *collapsed* when both detections are on the same joint's truth (both found on one
   limb): ``pair_collapse_probability`` and ``pair_collapse_persistence`` are fitted as
   the swaps' are. Swapped pairs are crossed back, and the joint of a collapsed pair that
   sits on the other's truth moved back by that offset, before the jitter is measured, so
   they keep their jitter and AR pairs. **View factors** (step 3b): each chain's shares are
   fitted as s_p·m_b over the view bins b (the diver's roll in the image,
   :meth:`~diverfollow.perception.detector_noise.DetectorNoiseModel.roll_bins`), the
   multiplicative model's maximum-likelihood point for the counts (:func:`_multiplicative`),
   the factors m_b of mean 1 over the decidable frames; the persistence is pooled.
2. **Bias along the bone** (step 0), inside the rounds of the fit's items 3–5: each joint's mean
   inlier error along the image direction of its bone (from its
   :data:`~diverfollow.perception.detector_noise.BIAS_REFERENCE` joint, in frames where
   that bone is at least :data:`BIAS_MIN_BONE` L_t long) as a share of L_t; the jitter,
   the outliers and the AR coefficient are measured on the errors with it taken out.
3. **Jitter scale** (step 1) on the visible joints (in the image, not occluded): the
   per-axis error e follows N(0, σ²) with σ_tj = (σ₀ + f·L_t)·c_j, so E|e| = σ·√(2/π);
   σ₀ and f are the non-negative least-squares line through |e|·√(π/2)/c_j against L_t,
   c_j the mean of |e|·√(π/2)/(σ₀ + f·L_t) over joint j's errors, normalised to mean 1.
   The line and the factors alternate with the outlier rejection below (a few rounds
   from a robust start), so outliers never enter them. When L_t spreads less than
   :data:`MIN_SIZE_SPREAD` of its mean, σ₀ and f cannot be told apart: the fit takes σ
   proportional to the size (σ₀ = 0).
4. **Occluded joints** (step 6): ``occluded_sigma_factor`` is the same mean over the
   occluded joints' inlier errors relative to the visible σ. (The model's AR(1) jitter
   carries a joint's spread over from frame to frame, so this reads true where
   occlusion lasts several frames, as it does on video; flags that flipped every frame
   would mix the two spreads.)
5. **Gross outliers** (step 4): an error beyond :data:`OUTLIER_SIGMAS` σ is an outlier
   (a Gaussian passes that with probability exp(−τ²/2), 3·10⁻⁴ for τ = 4). An outlier of
   the model lands uniformly in a disc of radius R·L_t, so u = |e|/L_t has u² uniform on
   [a², R²] above the threshold a = τσ/L_t: R² = mean(2u² − a²); and the flagged share
   is p·mean(1 − (a/R)²) (outliers that land inside the threshold pass as inliers), which
   gives ``outlier_probability`` p — estimated per joint and view bin and fitted as
   p·c_j·m_b (``outlier_joint_factors``, ``outlier_roll_factors``, each of mean 1 over the
   joints found) as the pairs' view factors are; R is fitted to the offsets less their mean towards the
   body's centre, ``outlier_inward_limbs`` (a share of L_t). ``outlier_persistence`` is the
   share of the joints flagged in one frame that are flagged again in the next frame of the track (found in
   both), raised where needed to the least the chain allows.
6. **Temporal correlation** (step 2): ``ar_coefficient`` is the lag-1 correlation of the
   normalised inlier errors e/σ over consecutive camera frames of one track (both frames
   with a detection, the joint an inlier in both). A constant per-joint offset of the
   detector beyond step 0's bias along the bone has no term in the model; it shows as
   persistence here (and is reported by :func:`joint_bias` for the card).
7. **Missing joints** (steps 5–6): ``dropout_probability`` is the share of visible joints
   reported missing on frames where the detector ran; ``occluded_dropout_probability``
   follows from the occluded joints' missing share m as 1 − (1 − m)/(1 − p_dropout),
   since the model drops an occluded joint by either draw. Frames on which the detector
   did not run at all (no box) are not joint dropouts: the model has no term for them,
   and :func:`error_statistics` reports their rate separately.

Pixels are OpenCV's (:mod:`diverfollow.camera`), joints the 16 of
:data:`diverfollow.skeleton.JOINT_NAMES`. Pure numpy/scipy: no torch, no envs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from diverfollow.geometry import FloatArray
from diverfollow.perception.detector_noise import LR_PAIRS, NUM_ROLL_BINS, DetectorNoiseModel
from diverfollow.skeleton import NUM_JOINTS

__all__ = [
    "MIN_DETECTED_FRAMES",
    "MIN_SIZE_SPREAD",
    "OUTLIER_SIGMAS",
    "SWAP_MIN_SEPARATION",
    "SWAP_RATIO",
    "DetectorErrorFrames",
    "DetectorNoiseFit",
    "ErrorStatistics",
    "error_statistics",
    "fit_detector_noise",
    "joint_bias",
    "simulate_detections",
]

#: A detection is on a true joint of its pair when its distance to it is below this share
#: of its distance to the pair's other true joint (a pair is swapped, collapsed or right by
#: where its two detections are on).
SWAP_RATIO = 0.5
#: A pair's swap is decidable in a frame when its two true joints lie at least this many
#: apparent sizes L_t apart: closer, a swap is within the jitter.
SWAP_MIN_SEPARATION = 0.3
#: A joint's bone carries step 0's bias in a frame where its image length is at least this many L_t
#: (a bone seen end-on has no direction to be biased along).
BIAS_MIN_BONE = 0.2
#: An error beyond this many σ of the jitter is a gross outlier.
OUTLIER_SIGMAS = 4.0
#: Apparent sizes spreading less than this share of their mean (std / mean) fit σ ∝ L_t.
MIN_SIZE_SPREAD = 0.1
#: The fewest frames with a detection a fit accepts.
MIN_DETECTED_FRAMES = 10
#: The fewest visible joint detections a fit accepts.
MIN_VISIBLE_DETECTIONS = 20
#: Rounds of the alternating jitter fit and outlier rejection (it settles in two or three).
FIT_ROUNDS = 6

_PAIR_A = np.array([a for a, _ in LR_PAIRS])
_PAIR_B = np.array([b for _, b in LR_PAIRS])
_SQRT_HALF_PI = math.sqrt(math.pi / 2.0)


@dataclass(frozen=True)
class DetectorErrorFrames:
    """A detector's output beside the truth, one row per camera frame (N rows).

    Attributes:
        true_px: (N, 16, 2) the joints' true projections (px); NaN behind the camera.
        in_image: (N, 16) bool, the true joint lies in the image.
        occluded: (N, 16) bool, the ray from the camera to the joint is blocked (diver's own body, tank).
        detected_px: (N, 16, 2) the detector's joints (px), NaN where it reported the joint
            missing (below its confidence threshold, or placed outside the image) or did not run.
        confidence: (N, 16) the detector's per-joint confidence in [0, 1] (0 where it did not run).
        detector_ran: (N,) bool, the detector ran on this frame (a box was found).
        range_m: (N,) the diver's true range ‖t‖ (m, camera frame).
        water: (N,) str, a label of the frame's water (e.g. ``"II turbidity 0.20"``).
        track: (N,) int, the sequence each row belongs to (an episode): rows i and i + 1 of
            one track are consecutive camera frames.
        image_size: (width, height) px of the frames.
    """

    true_px: FloatArray
    in_image: NDArray[np.bool_]
    occluded: NDArray[np.bool_]
    detected_px: FloatArray
    confidence: FloatArray
    detector_ran: NDArray[np.bool_]
    range_m: FloatArray
    water: NDArray[np.str_]
    track: NDArray[np.int64]
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        n = len(self.detector_ran)
        shapes = {
            "true_px": (n, NUM_JOINTS, 2), "in_image": (n, NUM_JOINTS), "occluded": (n, NUM_JOINTS),
            "detected_px": (n, NUM_JOINTS, 2), "confidence": (n, NUM_JOINTS), "detector_ran": (n,),
            "range_m": (n,), "water": (n,), "track": (n,),
        }  # fmt: skip
        for name, shape in shapes.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(f"DetectorErrorFrames.{name} must have shape {shape} ({n} frames), got {got}")
        width, height = self.image_size
        if width <= 0 or height <= 0:
            raise ValueError(f"DetectorErrorFrames.image_size must be (width, height) > 0 px, got {self.image_size}")
        if np.isfinite(self.detected_px[~self.detector_ran]).any():
            raise ValueError("DetectorErrorFrames.detected_px must be NaN on frames where detector_ran is False")

    def __len__(self) -> int:
        return len(self.detector_ran)

    def select(self, rows: NDArray[np.bool_]) -> DetectorErrorFrames:
        """The rows where ``rows`` (N,) is True, track ids kept (select whole tracks, or runs of
        consecutive rows, to keep the lag-1 pairs meaningful)."""
        values = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "image_size"}
        return DetectorErrorFrames(**{k: v[rows] for k, v in values.items()}, image_size=self.image_size)

    @classmethod
    def concatenate(cls, parts: Sequence[DetectorErrorFrames]) -> DetectorErrorFrames:
        """The rows of ``parts`` in order (same image size; their track ids must already differ)."""
        if not parts:
            raise ValueError("DetectorErrorFrames.concatenate needs at least one part")
        sizes = {p.image_size for p in parts}
        if len(sizes) != 1:
            raise ValueError(f"DetectorErrorFrames.concatenate: parts of several image sizes {sorted(sizes)}")
        names = [f.name for f in fields(cls) if f.name != "image_size"]
        return cls(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names}, image_size=parts[0].image_size)


class DetectorNoiseFit(NamedTuple):
    """The fitted model and what it was fitted on (counts of frames and joint detections).

    ``counts``: ``frames`` (rows), ``detected_frames`` (the detector ran),
    ``decidable_pairs`` and ``swapped_pairs`` (step 1: frame-and-pair cases, summed over
    the 6 pairs), ``visible_detections`` and ``occluded_detections`` (joints found),
    ``outliers`` (flagged, both kinds), ``ar_pairs`` (joint-axis lag-1 pairs).
    ``proportional``: the size spread was too small and σ₀ was fixed at 0.
    """

    model: DetectorNoiseModel
    counts: dict[str, int]
    proportional: bool


class ErrorStatistics(NamedTuple):
    """Measured (or simulated) 2D errors of one group of frames and joints.

    ``median_px`` and ``p90_px``: the distance between the detected and the true joint (px)
    over the joints found, as the pipeline gets them (a swap counts as its error);
    ``median_size_fraction``: the median of that distance over L_t; ``missing_rate``: the
    share of the joints (in the image) reported missing on frames where the detector ran;
    ``frames``: frames on which the detector ran with the diver in front of the camera;
    ``no_detection_rate``: the share of frames with ≥ 8 joints in the image on which the
    detector did not run (no box; NaN for simulated errors, whose model always runs).
    """

    frames: int
    joints: int
    median_px: float
    p90_px: float
    median_size_fraction: float
    missing_rate: float
    no_detection_rate: float


class _PairStates(NamedTuple):
    """Step 1's per frame and left/right pair flags, each (N, 6)."""

    decidable: NDArray[np.bool_]  # both joints in the image, found, and apart
    swapped: NDArray[np.bool_]  # each detection on the other joint's truth
    crossed: NDArray[np.bool_]  # swapped, or the one found joint on the other's truth: crossed back
    collapsed: NDArray[np.bool_]  # both detections on one joint's truth
    onto_second: NDArray[np.bool_]  # collapsed onto the pair's second joint


def _pair_states(frames: DetectorErrorFrames, size: FloatArray) -> _PairStates:
    """Step 1's flags (module docstring). A detection is *on* a true joint when it lies within
    :data:`SWAP_RATIO` of its distance to the pair's other true joint."""
    a, b = _PAIR_A, _PAIR_B
    k, d = frames.true_px, frames.detected_px
    with np.errstate(invalid="ignore"):
        separation = np.linalg.norm(k[:, a] - k[:, b], axis=-1)
        apart = frames.detector_ran[:, None] & frames.in_image[:, a] & frames.in_image[:, b] & (
            separation >= SWAP_MIN_SEPARATION * size[:, None])  # fmt: skip
        a_to_a, a_to_b = np.linalg.norm(d[:, a] - k[:, a], axis=-1), np.linalg.norm(d[:, a] - k[:, b], axis=-1)
        b_to_a, b_to_b = np.linalg.norm(d[:, b] - k[:, a], axis=-1), np.linalg.norm(d[:, b] - k[:, b], axis=-1)
        a_on_a, a_on_b = a_to_a < SWAP_RATIO * a_to_b, a_to_b < SWAP_RATIO * a_to_a
        b_on_a, b_on_b = b_to_a < SWAP_RATIO * b_to_b, b_to_b < SWAP_RATIO * b_to_a
        found_a, found_b = np.isfinite(a_to_a), np.isfinite(b_to_b)
    decidable = apart & found_a & found_b
    swapped = decidable & a_on_b & b_on_a
    single = apart & (found_a != found_b) & np.where(found_a, a_on_b, b_on_a)
    onto_second = decidable & a_on_b & b_on_b
    collapsed = onto_second | (decidable & a_on_a & b_on_a)
    return _PairStates(decidable, swapped, swapped | single, collapsed, onto_second)


def _persistence(
    decidable: NDArray[np.bool_], state: NDArray[np.bool_], track: NDArray[np.int64]
) -> tuple[float, ...]:
    """Each pair's measured persistence: the share of its decidable frames in ``state`` whose successor in the
    track (decidable too) is in it as well (module docstring, step 1; :func:`_least_stay` raises it)."""
    stays = []
    consecutive = track[1:] == track[:-1]
    for p in range(len(LR_PAIRS)):
        both = consecutive & decidable[1:, p] & decidable[:-1, p] & state[:-1, p]
        stays.append(float(state[1:, p][both].mean()) if both.any() else 0.0)
    return tuple(stays)


def _multiplicative(n: FloatArray, d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Shares s_c (columns) and view factors m_b (rows) with the count n_bc ≈ m_b·s_c·d_bc (d: the exposure).

    The maximum-likelihood point of the multiplicative model for Poisson counts, by alternating
    s_c = Σ_b n_bc / Σ_b m_b·d_bc and m_b = Σ_c n_bc / Σ_c s_c·d_bc; the factors are scaled to a
    mean of 1 over the exposure and a row without exposure keeps 1. Nothing counted: s = 0, m = 1.
    """
    s, m = np.zeros(n.shape[1]), np.ones(n.shape[0])
    if not n.sum() > 0.0:
        return s, m
    for _ in range(50):
        s = n.sum(axis=0) / np.maximum((m[:, None] * d).sum(axis=0), 1e-12)
        expected = (s[None, :] * d).sum(axis=1)
        m = np.where(expected > 0, n.sum(axis=1) / np.maximum(expected, 1e-12), 1.0)
        mean = float((m * d.sum(axis=1)).sum() / d.sum())
        m, s = m / mean, s * mean
    return s, m


def _view_factors(
    decidable: NDArray[np.bool_], state: NDArray[np.bool_], view: NDArray[np.int64]
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Step 1 and 3b for one kind of pair chain: each pair's share s_p (at most 0.999: a pair always in the
    state keeps the chain proper) and each view bin's factor m_b, share s_p·m_b (:func:`_multiplicative` on
    the frames in the state among the decidable ones; nothing in the state: s = 0, m = 1)."""
    bins = np.arange(NUM_ROLL_BINS)
    d = np.array([(decidable & (view == b)[:, None]).sum(axis=0) for b in bins], dtype=np.float64)  # (bins, pairs)
    n = np.array([(state & decidable & (view == b)[:, None]).sum(axis=0) for b in bins], dtype=np.float64)
    s, m = _multiplicative(n, d)
    return tuple(float(v) for v in np.minimum(s, 0.999)), tuple(float(v) for v in m)


def _least_stay(shares: tuple[float, ...], stays: tuple[float, ...]) -> tuple[float, ...]:
    """Each chain's persistence raised where needed to the least its share allows (π·(1 − a) <= 1 − π)."""
    return tuple(float(np.clip(max(a, (2.0 * s - 1.0) / s if s > 0 else 0.0), 0.0, 0.999))
                 for s, a in zip(shares, stays, strict=True))  # fmt: skip


def _fit_line(abs_error: FloatArray, size: FloatArray, factor: FloatArray, proportional: bool) -> tuple[float, float]:
    """σ₀, f ≥ 0: least squares of |e|·√(π/2) ≈ (σ₀ + f·L)·c over the given errors (1-D arrays)."""
    target = _SQRT_HALF_PI * abs_error
    if proportional:
        slope = float(np.sum(target * factor * size) / max(float(np.sum((factor * size) ** 2)), 1e-300))
        return 0.0, max(slope, 0.0)
    design = np.column_stack([factor, factor * size])
    solution = lsq_linear(design, target, bounds=(0.0, np.inf)).x
    return float(solution[0]), float(solution[1])


def fit_detector_noise(frames: DetectorErrorFrames) -> DetectorNoiseFit:
    """Fit every parameter of :class:`DetectorNoiseModel` to measured errors (module docstring).

    Raises:
        ValueError: fewer than :data:`MIN_DETECTED_FRAMES` frames with a detection or
            :data:`MIN_VISIBLE_DETECTIONS` visible joints found (the message gives both counts).
    """
    n = len(frames)
    size = DetectorNoiseModel.apparent_size_px(frames.true_px)
    ran = frames.detector_ran & (size > 0.0)
    in_image = frames.in_image & np.isfinite(frames.true_px).all(axis=-1) & ran[:, None]
    occluded = frames.occluded & in_image
    visible = in_image & ~frames.occluded
    found = np.isfinite(frames.detected_px).all(axis=-1) & in_image
    if ran.sum() < MIN_DETECTED_FRAMES or (found & visible).sum() < MIN_VISIBLE_DETECTIONS:
        raise ValueError(
            f"fit_detector_noise needs >= {MIN_DETECTED_FRAMES} frames with a detection and >= "
            f"{MIN_VISIBLE_DETECTIONS} visible joints found, got {int(ran.sum())} frames and "
            f"{int((found & visible).sum())} joints (run more or longer episodes)"
        )

    # Step 6 first: the missing shares are taken on the detector's own output slots.
    dropout = float((~found[visible]).mean())
    occluded_missing = float((~found[occluded]).mean()) if occluded.any() else math.nan
    occluded_dropout = 0.0 if not math.isfinite(occluded_missing) else (
        float(np.clip(1.0 - (1.0 - occluded_missing) / max(1.0 - dropout, 1e-12), 0.0, 1.0))
    )  # fmt: skip

    # Step 1: swaps per pair, then every swapped pair crossed back (detections, and which were found).
    decidable, swapped, crossed, collapsed, onto_second = _pair_states(frames, size)
    # The model's collapse overrides its swap: a swap shows only where the pair is not collapsed.
    view = DetectorNoiseModel.roll_bins(frames.true_px)
    pair_share, pair_view = _view_factors(decidable & ~collapsed, swapped, view)
    collapse_share, collapse_view = _view_factors(decidable, collapsed, view)
    pair_stay = _least_stay(pair_share, _persistence(decidable & ~collapsed, swapped, frames.track))
    collapse_stay = _least_stay(collapse_share, _persistence(decidable, collapsed, frames.track))
    detected = frames.detected_px.copy()
    k = frames.true_px
    for p, (a, b) in enumerate(LR_PAIRS):
        rows = crossed[:, p]
        detected[rows, a], detected[rows, b] = frames.detected_px[rows, b], frames.detected_px[rows, a]
        # A collapsed pair's joint that sits on the other's truth keeps its jitter, moved back to its own.
        on_b, on_a = collapsed[:, p] & onto_second[:, p], collapsed[:, p] & ~onto_second[:, p]
        detected[on_b, a] = frames.detected_px[on_b, a] - k[on_b, b] + k[on_b, a]
        detected[on_a, b] = frames.detected_px[on_a, b] - k[on_a, a] + k[on_a, b]
    raw_error = detected - frames.true_px
    found = np.isfinite(raw_error).all(axis=-1) & in_image
    size_tj = np.broadcast_to(size[:, None], (n, NUM_JOINTS))
    # Step 0's bone directions (unit, image) and where they are long enough to carry a bias.
    unit, bone_length = DetectorNoiseModel.bone_directions(k)
    directed = np.nan_to_num(bone_length) >= BIAS_MIN_BONE * size_tj
    along = np.sum(np.where(found[..., None], raw_error, 0.0) * unit, axis=-1) / np.maximum(size_tj, 1e-12)
    bias = np.zeros(NUM_JOINTS)

    def debiased(bias: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The errors with step 0's bias taken out, their radii and per-axis magnitudes (0 where not found)."""
        moved = bias[None, :, None] * size_tj[..., None] * unit
        e = np.where(found[..., None], raw_error - moved, 0.0)
        return e, np.linalg.norm(e, axis=-1), np.abs(e)

    error, radius, abs_error = debiased(bias)

    # Steps 2-4: alternate the jitter line and factors with the outlier rejection.
    spread = float(np.std(size[ran]) / max(float(np.mean(size[ran])), 1e-12))
    proportional = spread < MIN_SIZE_SPREAD
    vis_found = visible & found
    # Robust start: σ ∝ L from the median radius (a 2D Gaussian's median radius is 1.1774 σ).
    sigma0, slope = 0.0, float(np.median(radius[vis_found] / size_tj[vis_found])) / math.sqrt(2.0 * math.log(2.0))
    factors = np.ones(NUM_JOINTS)
    occluded_factor = 1.0
    inlier = found
    for _ in range(FIT_ROUNDS):
        sigma = np.maximum((sigma0 + slope * size_tj) * factors, 1e-9)
        sigma = np.where(occluded, occluded_factor * sigma, sigma)
        inlier = found & (radius <= OUTLIER_SIGMAS * sigma)
        rows = vis_found & inlier
        if rows.sum() < 2:
            break
        # Step 0: each joint's mean inlier error along its bone (a share of L_t), then the rest without it.
        biased_rows = rows & directed
        counts = biased_rows.sum(axis=0)
        bias = np.where(counts > 0, np.where(biased_rows, along, 0.0).sum(axis=0) / np.maximum(counts, 1), 0.0)
        bias = np.clip(bias, -1.0, 1.0)
        error, radius, abs_error = debiased(bias)
        joint_of = np.broadcast_to(np.arange(NUM_JOINTS), (n, NUM_JOINTS))[rows]
        e_rows = abs_error[rows]  # (M, 2)
        l_rows = size_tj[rows]
        sigma0, slope = _fit_line(e_rows.ravel(), np.repeat(l_rows, 2), np.repeat(factors[joint_of], 2), proportional)
        base = np.maximum(sigma0 + slope * l_rows, 1e-9)
        ratio = _SQRT_HALF_PI * e_rows.mean(axis=1) / base  # per detection, both axes
        per_joint = np.bincount(joint_of, minlength=NUM_JOINTS)
        sums = np.bincount(joint_of, weights=ratio, minlength=NUM_JOINTS)
        factors = np.where(per_joint > 0, sums / np.maximum(per_joint, 1), np.nan)
        factors = np.where(np.isfinite(factors), factors, np.nanmean(factors))
        mean_factor = float(factors.mean())
        if not mean_factor > 0.0:  # no jitter at all (a noiseless detector): nothing to apportion
            factors = np.ones(NUM_JOINTS)
            break
        factors, sigma0, slope = factors / mean_factor, sigma0 * mean_factor, slope * mean_factor
        occ_rows = occluded & found & inlier
        if occ_rows.any():
            visible_sigma = np.maximum((sigma0 + slope * size_tj) * factors, 1e-9)
            occluded_factor = float(_SQRT_HALF_PI * np.mean(abs_error[occ_rows] / visible_sigma[occ_rows][:, None]))

    sigma = np.maximum((sigma0 + slope * size_tj) * factors, 1e-9)
    sigma = np.where(occluded, occluded_factor * sigma, sigma)
    inlier = found & (radius <= OUTLIER_SIGMAS * sigma)
    flagged = found & ~inlier

    # Step 4: outlier radius and probability.
    defaults = DetectorNoiseModel()
    inward_unit = DetectorNoiseModel.toward_centre(k)
    outlier_inward = 0.0
    if flagged.any():
        offsets = error[flagged] / size_tj[flagged][:, None]  # (M, 2) in units of L_t
        outlier_inward = float(np.clip(np.mean(np.sum(offsets * inward_unit[flagged], axis=1)), -1.0, 1.0))
        u2 = np.sum((offsets - outlier_inward * inward_unit[flagged]) ** 2, axis=1)
        a2 = (OUTLIER_SIGMAS * sigma[flagged] / size_tj[flagged]) ** 2
        outlier_radius = math.sqrt(max(float(np.mean(2.0 * u2 - a2)), float(np.max(a2))))
        gaussian_false = math.exp(-0.5 * OUTLIER_SIGMAS**2)
        # The flagged share less the Gaussian's, over the share of outliers that land beyond the threshold, per
        # joint and view bin (step 3b), and p·c_j·m_b fitted to those estimates.
        found_bj = np.zeros((NUM_ROLL_BINS, NUM_JOINTS))
        outliers_bj = np.zeros((NUM_ROLL_BINS, NUM_JOINTS))
        ratio = np.where(found, OUTLIER_SIGMAS * sigma / size_tj / outlier_radius, 1.0)
        seen_tj = np.where(found, 1.0 - np.minimum(ratio, 1.0) ** 2, 0.0)
        for b in range(NUM_ROLL_BINS):
            rows = found & (view == b)[:, None]
            found_bj[b] = rows.sum(axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                seen_b = np.where(rows, seen_tj, 0.0).sum(axis=0) / found_bj[b]
                share_b = ((flagged & rows).sum(axis=0) / found_bj[b] - gaussian_false) / np.maximum(seen_b, 1e-12)
            outliers_bj[b] = np.where(found_bj[b] > 0, np.clip(np.nan_to_num(share_b), 0.0, 1.0), 0.0) * found_bj[b]
        joint_share, roll_factors = _multiplicative(outliers_bj, found_bj)
        exposure = found_bj.sum(axis=0)
        outlier_probability = float(np.clip((joint_share * exposure).sum() / exposure.sum(), 0.0, 1.0))
        outlier_joint = np.ones(NUM_JOINTS)
        if outlier_probability > 0.0:
            outlier_joint = np.where(exposure > 0, joint_share / outlier_probability, 1.0)
    else:
        outlier_radius, outlier_probability = defaults.outlier_radius_limbs, 0.0
        roll_factors, outlier_joint = np.ones(NUM_ROLL_BINS), np.ones(NUM_JOINTS)
    # Step 4's persistence: of the joints flagged in a frame and found in the next, the share flagged again.
    consecutive = found[1:] & found[:-1] & (frames.track[1:] == frames.track[:-1])[:, None]
    stays = flagged[:-1] & consecutive
    outlier_stay = float((flagged[1:] & stays).sum() / stays.sum()) if stays.any() else 0.0
    outlier_stay = _least_stay((outlier_probability,), (outlier_stay,))[0] if outlier_probability > 0.0 else 0.0

    # Step 5: lag-1 correlation of the normalised inlier errors within a track.
    z = np.where(inlier[..., None], error / sigma[..., None], 0.0)
    pair = inlier[1:] & inlier[:-1] & (frames.track[1:] == frames.track[:-1])[:, None]
    now, before = z[1:][pair], z[:-1][pair]
    denominator = math.sqrt(float(np.sum(now**2)) * float(np.sum(before**2)))
    ar = float(np.clip(np.sum(now * before) / denominator, 0.0, 0.99)) if denominator > 0 else 0.0

    model = DetectorNoiseModel(
        sigma0_px=sigma0, sigma_limb_fraction=slope, joint_sigma_factors=tuple(float(f) for f in factors),
        ar_coefficient=ar, swap_probability=0.0, outlier_probability=outlier_probability,
        outlier_radius_limbs=outlier_radius, outlier_persistence=outlier_stay, outlier_inward_limbs=outlier_inward,
        dropout_probability=dropout,
        occluded_sigma_factor=occluded_factor,
        occluded_dropout_probability=occluded_dropout, pair_swap_probability=pair_share,
        pair_swap_persistence=pair_stay, pair_collapse_probability=collapse_share,
        pair_collapse_persistence=collapse_stay, bone_bias_limbs=tuple(float(b) for b in bias),
        pair_swap_roll_factors=pair_view, pair_collapse_roll_factors=collapse_view,
        outlier_roll_factors=tuple(float(v) for v in roll_factors),
        outlier_joint_factors=tuple(float(v) for v in outlier_joint),
    )  # fmt: skip
    counts = {
        "frames": n,
        "detected_frames": int(ran.sum()),
        "decidable_pairs": int(decidable.sum()),
        "swapped_pairs": int(swapped.sum()),
        "collapsed_pairs": int(collapsed.sum()),
        "visible_detections": int((visible & found).sum()),
        "occluded_detections": int((occluded & found).sum()),
        "outliers": int(flagged.sum()),
        "ar_pairs": int(2 * pair.sum()),
    }
    return DetectorNoiseFit(model, counts, proportional)


def simulate_detections(
    model: DetectorNoiseModel, frames: DetectorErrorFrames, rng: np.random.Generator
) -> DetectorErrorFrames:
    """``frames`` with the detections replaced by ``model``'s on the same true joints (each track one sequence).

    The detector runs where it ran in ``frames`` (the model has no term for frames without a
    box, so those stay without a detection); confidences are 1 where a joint was found.
    """
    detected = np.full_like(frames.true_px, np.nan)
    for track in np.unique(frames.track):
        rows = np.flatnonzero(frames.track == track)
        detected[rows] = model.apply(frames.true_px[rows], rng, frames.image_size, frames.occluded[rows])
    detected[~frames.detector_ran] = np.nan
    confidence = np.isfinite(detected).all(axis=-1).astype(np.float64)
    values = {f.name: getattr(frames, f.name) for f in fields(frames)}
    return DetectorErrorFrames(**{**values, "detected_px": detected, "confidence": confidence})


def error_statistics(
    frames: DetectorErrorFrames, rows: NDArray[np.bool_] | None = None, joints: str = "all", simulated: bool = False
) -> ErrorStatistics:
    """The errors of ``frames`` (rows where ``rows`` is True; all by default) (:class:`ErrorStatistics`).

    Args:
        joints: which joints count: "all" in the image, "visible" (not occluded) or "occluded".
        simulated: the detections are a model's (``no_detection_rate`` is then NaN).
    """
    if joints not in ("all", "visible", "occluded"):
        raise ValueError(f"joints must be 'all', 'visible' or 'occluded', got {joints!r}")
    selected = np.ones(len(frames), dtype=bool) if rows is None else np.asarray(rows, dtype=bool)
    size = DetectorNoiseModel.apparent_size_px(frames.true_px)
    in_view = selected & (frames.in_image.sum(axis=1) >= 8)
    ran = selected & frames.detector_ran & (size > 0.0)  # as the fit counts them
    mask = frames.in_image & np.isfinite(frames.true_px).all(axis=-1) & ran[:, None]
    if joints == "visible":
        mask &= ~frames.occluded
    elif joints == "occluded":
        mask &= frames.occluded
    found = mask & np.isfinite(frames.detected_px).all(axis=-1)
    distance = np.linalg.norm(frames.detected_px - frames.true_px, axis=-1)[found]
    relative = distance / np.broadcast_to(size[:, None], found.shape)[found]
    no_detection = math.nan
    if not simulated and in_view.any():
        no_detection = float((~frames.detector_ran[in_view]).mean())
    return ErrorStatistics(
        frames=int(ran.sum()),
        joints=int(mask.sum()),
        median_px=float(np.median(distance)) if distance.size else math.nan,
        p90_px=float(np.percentile(distance, 90)) if distance.size else math.nan,
        median_size_fraction=float(np.median(relative)) if relative.size else math.nan,
        missing_rate=float((~found[mask]).mean()) if mask.any() else math.nan,
        no_detection_rate=no_detection,
    )


def joint_bias(frames: DetectorErrorFrames) -> FloatArray:
    """(16, 2) mean error of each visible joint found, as a share of L_t (no term of the model; for the card).

    A detector that places a joint consistently off its label (e.g. the hip centre a little
    low) shows here; NaN for a joint never found.
    """
    size = DetectorNoiseModel.apparent_size_px(frames.true_px)
    mask = frames.in_image & ~frames.occluded & frames.detector_ran[:, None] & (size > 0)[:, None]
    mask &= np.isfinite(frames.detected_px).all(axis=-1) & np.isfinite(frames.true_px).all(axis=-1)
    relative = (frames.detected_px - frames.true_px) / np.where(size > 0, size, 1.0)[:, None, None]
    out = np.full((NUM_JOINTS, 2), np.nan)
    for j in range(NUM_JOINTS):
        if mask[:, j].any():
            out[j] = relative[mask[:, j], j].mean(axis=0)
    return out
