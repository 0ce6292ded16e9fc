"""The runtime detector-noise model: what a 2D pose detector does to the true 2D joints (px).

:class:`DetectorNoiseModel` turns exact projections of the diver's joints into what an
HRNet-class detector would report: size-scaled jitter that drifts over a few frames
(AR(1)), left/right swaps, gross outliers, missed and occluded joints. It is used in two
places: the ``synthetic`` perception mode corrupts the world's true 2D joints with it one
frame at a time (:class:`DetectorNoiseStream`), and the lifter's training data
(:mod:`.virtual_camera`) corrupts whole generated sequences (:meth:`DetectorNoiseModel.apply`),
so the lifter is trained on the errors it meets at run time.

Pixels follow OpenCV's convention of :mod:`diverfollow.camera`; joints are the 16 of
:data:`diverfollow.skeleton.JOINT_NAMES`. Every draw comes from the ``numpy.random.Generator``
passed in. This module imports neither torch nor the training-data generators.

A model fitted to a learned detector's measured errors
(:mod:`~diverfollow.perception.detector_noise_fit`, ``python -m diverfollow.calibrate_detector``)
is a JSON file (:meth:`DetectorNoiseModel.save` / :meth:`DetectorNoiseModel.load`, format
:data:`DETECTOR_NOISE_FORMAT`), written atomically and validated on load.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.signal import lfilter

from diverfollow.geometry import FloatArray
from diverfollow.io import read_json, write_json
from diverfollow.perception.sequences import check_joint_array
from diverfollow.skeleton import FLIP_PERMUTATION, HIP, LIMBS, NUM_JOINTS, PARENTS, SPINE, THORAX

__all__ = [
    "BIAS_REFERENCE", "CALIBRATED_DETECTOR_NOISE", "DETECTOR_NOISE_FORMAT", "LR_PAIRS", "NUM_ROLL_BINS",
    "ROLL_BIN_EDGES_DEG",
    "DetectorNoiseModel", "DetectorNoiseStream", "calibrated_detector_noise", "in_image", "remove_bone_bias",
]  # fmt: skip

DETECTOR_NOISE_FORMAT = "diverfollow.detector_noise_model/4"
#: The model fitted to the shipped keypoint detector (its card beside it, ``.md``): ``synthetic``'s default.
CALIBRATED_DETECTOR_NOISE = Path(__file__).resolve().parent / "weights" / "detector_noise.json"
#: The 6 left/right joint pairs (hips, knees, ankles, shoulders, elbows, wrists), each (a, b) with a < b.
LR_PAIRS: tuple[tuple[int, int], ...] = tuple(
    (j, FLIP_PERMUTATION[j]) for j in range(NUM_JOINTS) if FLIP_PERMUTATION[j] > j
)
_NUM_PAIRS = len(LR_PAIRS)
#: The joint each joint's bone bias points away from (step 0): its parent, and for the root (Hip) the Spine.
BIAS_REFERENCE: tuple[int, ...] = (SPINE, *PARENTS[1:])
#: Inner edges (deg) of the view bins of the roll factors (step 3b): the image angle between "up" and the
#: diver's Hip → Thorax, |·| in [0, 180]; bins [0, 30), [30, 60), [60, 90), [90, 180].
ROLL_BIN_EDGES_DEG: tuple[float, ...] = (30.0, 60.0, 90.0)
NUM_ROLL_BINS = len(ROLL_BIN_EDGES_DEG) + 1
_PAIR_CHAINS = ("pair_swap", "pair_collapse")
_ROLL_FACTORS = ("pair_swap_roll_factors", "pair_collapse_roll_factors", "outlier_roll_factors")
_TUPLE_FIELDS = {"joint_sigma_factors": NUM_JOINTS, "bone_bias_limbs": NUM_JOINTS, "outlier_joint_factors": NUM_JOINTS,
                 **{f"{chain}_{kind}": _NUM_PAIRS for chain in _PAIR_CHAINS
                                                       for kind in ("probability", "persistence")},
                 **dict.fromkeys(_ROLL_FACTORS, NUM_ROLL_BINS)}  # fmt: skip


@dataclass(frozen=True)
class DetectorNoiseModel:
    """A parametric model of a 2D pose detector's errors, applied to true 2D joints (px).

    Per frame t and joint j (all draws from the Generator passed to :meth:`apply`):

    0. **Bias along the bone.** Joint j is moved by ``bone_bias_limbs[j]`` · L_t (L_t of
       step 1) along the image direction from its :data:`BIAS_REFERENCE` joint (its
       parent; the Spine for the root) to it: negative draws the bone short. A learned
       detector places some joints consistently inside the body's outline (fitted to the
       stage-5 detector, ``perception/weights/detector_noise.md``: the pelvis 8 % of L_t
       towards the Spine, the hips 4–6 % and the elbows and a wrist 5–7 % towards their
       parents), which makes the skeleton look smaller and puts PnP too far;
       the jitter below is about this moved position, and a collapsed pair lands on it.
    1. **Scale.** The frame's apparent size L_t (px) is the mean 2D length of the 8
       :data:`~diverfollow.skeleton.LIMBS` of the true pose; the joint's noise level is
       σ_tj = (sigma0_px + sigma_limb_fraction · L_t) · joint_sigma_factors[j]. A detector's
       heatmap error is a roughly constant fraction of the person's size in its input
       crop (the crop is resized to the person), plus a floor from the image resolution.
    2. **Temporal correlation.** The error follows a stationary AR(1) process,
       e_t = ρ·e_{t−1} + sqrt(1 − ρ²)·σ_t·ξ_t, ξ ~ N(0, I), e_0 = σ_0·ξ_0, with
       ρ = ``ar_coefficient``: per-frame std σ, lag-1 autocorrelation ρ (jitter that drifts
       over a few frames, as a per-frame detector's does on video).
    3. **Left/right swaps.** With probability ``swap_probability`` per frame the whole
       frame's left and right joints trade places (:data:`FLIP_PERMUTATION`). Beside
       that, each left/right pair p of :data:`LR_PAIRS` (a knee with the other knee, …)
       is swapped on its own, as a two-state Markov chain over the frames: swapped in a
       share ``pair_swap_probability[p]`` of the frames (its stationary law) and staying
       swapped from one frame to the next with probability ``pair_swap_persistence[p]``
       (it enters the swapped state with π(1 − a)/(1 − π)). A learned detector that
       cannot tell a diver's back from its front labels each limb's pair this way, for
       runs of frames.
       **Collapsed pairs**, the same kind of chain (``pair_collapse_probability``,
       ``pair_collapse_persistence``): both joints of the pair land on the same limb —
       on one joint's true position (chosen with even odds when the collapse starts, kept
       while it lasts), each with its own jitter. A heatmap detector does this when both
       the left and the right heatmap peak on the more salient limb (fitted to the
       stage-3 detector in follow episodes, the diver seen from behind: ankles collapsed
       in 82 % of the frames, knees 62 %, wrists 59 %, elbows 45 %). A collapsed pair
       overrides its swap.
    3b. **The view.** The shares of step 3's chains and of step 4's outliers are multiplied
       by a factor of the frame's view bin: the image angle between "up" and the diver's
       Hip → Thorax (:meth:`roll_bins`, edges :data:`ROLL_BIN_EDGES_DEG`;
       ``pair_swap_roll_factors``, ``pair_collapse_roll_factors``, ``outlier_roll_factors``,
       capped at a share of 1; a chain's persistence stays). A learned detector fails
       most where the diver lies across the image (fitted to the stage-5 detector: its
       pairs collapse 0.16 times as often as on average with the diver upright in the
       image and 1.4–1.8 times beyond 30°, swap 0.1 and 1.2–2.5 times, and its outliers
       0.63 and 1.1–1.3 times); the lifter is weakest in those views too, and errors
       drawn alike in every view leave the pose nearer the truth than the detector does.
    4. **Gross outliers.** In a share ``outlier_probability`` · ``outlier_joint_factors[j]``
       (· step 3b's view factor) of the frames joint j lands
       uniformly in a disc of radius ``outlier_radius_limbs`` · L_t around its true
       position. With ``outlier_persistence`` a > 0 each joint's outliers form a two-state
       Markov chain like the pairs' of step 3 (staying an outlier with probability a), and
       the offset, drawn when the outlier starts, is kept (in units of L_t) while it lasts:
       a learned detector that misplaces a joint misplaces it the same way for runs of
       frames (fitted to the stage-5 detector: 0.56), which the lifter's temporal window
       takes for the pose, where an outlier of one frame is voted down. With a = 0 they are
       independent per frame and drawn as before the persistence existed. The disc's
       centre is moved ``outlier_inward_limbs`` · L_t towards the centre of the body (the
       mean of the true joints in the image): a detector's gross errors land on the body
       more often than off it (fitted to the stage-5 detector: 0.31 L_t), which shrinks the
       skeleton and puts PnP too far, where outliers in every direction do not.
    5. **Missing joints** are NaN: joints behind the camera or outside the image, and each
       joint with probability ``dropout_probability`` per frame (a low-confidence
       detection that is discarded).
    6. **Occluded joints** (a mask from the caller, e.g. the world's ray casts, which flag
       joints hidden by the diver's own body or tank too) are still found, as a heatmap
       detector infers a hidden joint from the rest of the body, but with σ ×
       ``occluded_sigma_factor``, and they are dropped with probability
       ``occluded_dropout_probability`` (1 makes every occluded joint missing).

    The defaults are placeholders of the right order for HRNet-class detectors on a
    ~100 px person (≈2–3 px jitter); the detector's calibration replaces them.
    """

    sigma0_px: float = 1.0
    sigma_limb_fraction: float = 0.04
    joint_sigma_factors: tuple[float, ...] = (
        1.0, 1.0, 1.2, 1.5, 1.0, 1.2, 1.5, 1.0, 1.0, 1.0, 1.0, 1.2, 1.5, 1.0, 1.2, 1.5,
    )  # fmt: skip
    ar_coefficient: float = 0.6
    swap_probability: float = 0.01
    outlier_probability: float = 0.005
    outlier_radius_limbs: float = 2.0
    outlier_persistence: float = 0.0
    outlier_inward_limbs: float = 0.0
    dropout_probability: float = 0.01
    occluded_sigma_factor: float = 2.0
    occluded_dropout_probability: float = 0.25
    pair_swap_probability: tuple[float, ...] = (0.0,) * _NUM_PAIRS
    pair_swap_persistence: tuple[float, ...] = (0.0,) * _NUM_PAIRS
    pair_collapse_probability: tuple[float, ...] = (0.0,) * _NUM_PAIRS
    pair_collapse_persistence: tuple[float, ...] = (0.0,) * _NUM_PAIRS
    bone_bias_limbs: tuple[float, ...] = (0.0,) * NUM_JOINTS
    pair_swap_roll_factors: tuple[float, ...] = (1.0,) * NUM_ROLL_BINS
    pair_collapse_roll_factors: tuple[float, ...] = (1.0,) * NUM_ROLL_BINS
    outlier_roll_factors: tuple[float, ...] = (1.0,) * NUM_ROLL_BINS
    outlier_joint_factors: tuple[float, ...] = (1.0,) * NUM_JOINTS

    def __post_init__(self) -> None:
        for name in ("sigma0_px", "sigma_limb_fraction", "outlier_radius_limbs", "occluded_sigma_factor"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"DetectorNoiseModel.{name} must be finite and >= 0, got {value!r}")
        for name in ("swap_probability", "outlier_probability", "dropout_probability", "occluded_dropout_probability"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"DetectorNoiseModel.{name} must be a probability in [0, 1], got {value!r}")
        if not (math.isfinite(self.outlier_inward_limbs) and abs(self.outlier_inward_limbs) <= 1.0):
            raise ValueError(f"DetectorNoiseModel.outlier_inward_limbs must be in [-1, 1], got "
                             f"{self.outlier_inward_limbs!r}")  # fmt: skip
        stay, share = self.outlier_persistence, self.outlier_probability
        if not (math.isfinite(stay) and 0.0 <= stay < 1.0):
            raise ValueError(f"DetectorNoiseModel.outlier_persistence must be in [0, 1), got {stay!r}")
        if stay > 0.0 and share * (1.0 - stay) > (1.0 - share) + 1e-12:
            raise ValueError(f"DetectorNoiseModel: outliers cannot be a share {share:g} of the frames staying with "
                             f"probability {stay:g} (needs outlier_probability·(1 − outlier_persistence) <= "
                             f"1 − outlier_probability)")  # fmt: skip
        if not (math.isfinite(self.ar_coefficient) and 0.0 <= self.ar_coefficient < 1.0):
            raise ValueError(f"DetectorNoiseModel.ar_coefficient must be in [0, 1), got {self.ar_coefficient!r}")
        f = self.joint_sigma_factors
        if len(f) != NUM_JOINTS or not all(math.isfinite(x) and x >= 0.0 for x in f):
            raise ValueError(f"DetectorNoiseModel.joint_sigma_factors must be {NUM_JOINTS} values >= 0, got {f!r}")
        c = self.outlier_joint_factors
        if len(c) != NUM_JOINTS or not all(math.isfinite(x) and x >= 0.0 for x in c):
            raise ValueError(f"DetectorNoiseModel.outlier_joint_factors must be {NUM_JOINTS} values >= 0, got {c!r}")
        b = self.bone_bias_limbs
        if len(b) != NUM_JOINTS or not all(math.isfinite(x) and abs(x) <= 1.0 for x in b):
            raise ValueError(f"DetectorNoiseModel.bone_bias_limbs must be {NUM_JOINTS} values in [-1, 1], got {b!r}")
        for name in _ROLL_FACTORS:
            values = getattr(self, name)
            if len(values) != NUM_ROLL_BINS or not all(math.isfinite(x) and x >= 0.0 for x in values):
                raise ValueError(f"DetectorNoiseModel.{name} must be {NUM_ROLL_BINS} values >= 0 (one per view bin), "
                                 f"got {values!r}")  # fmt: skip
        for chain in _PAIR_CHAINS:
            for kind in ("probability", "persistence"):
                values = getattr(self, f"{chain}_{kind}")
                if len(values) != _NUM_PAIRS or not all(math.isfinite(x) and 0.0 <= x < 1.0 for x in values):
                    raise ValueError(f"DetectorNoiseModel.{chain}_{kind} must be {_NUM_PAIRS} values in [0, 1), "
                                     f"got {values!r}")  # fmt: skip
            shares, stays = getattr(self, f"{chain}_probability"), getattr(self, f"{chain}_persistence")
            for p, (share, stay) in enumerate(zip(shares, stays, strict=True)):
                if share * (1.0 - stay) > (1.0 - share) + 1e-12:
                    raise ValueError(f"DetectorNoiseModel.{chain}: pair {p} (joints {LR_PAIRS[p]}) cannot be in that "
                                     f"state in a share {share:g} of the frames staying with probability {stay:g} "
                                     f"(needs share·(1 − stay) <= 1 − share)")  # fmt: skip

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path, source: dict[str, Any] | None = None) -> None:
        """Write the model as JSON, atomically: ``format``, ``model`` (every field) and ``source``
        (what it was fitted to: command, weights, frames; free-form, JSON-serialisable)."""
        write_json(Path(path), {"format": DETECTOR_NOISE_FORMAT, "model": asdict(self), "source": source or {}})

    @classmethod
    def load(cls, path: str | Path) -> DetectorNoiseModel:
        """Read a model written by :meth:`save`; ValueError naming the file, the field and the problem.

        Every field must be present (a fitted model states all of its parameters) and no
        other; values are checked as the constructor checks them.
        """
        where = str(path)
        payload = read_json(path, "detector noise model", DETECTOR_NOISE_FORMAT)
        values = payload.get("model")
        if not isinstance(values, dict):
            raise ValueError(f"detector noise model {where!r}: 'model' must be an object of the model's fields, "
                             f"got {type(values).__name__}")  # fmt: skip
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in values]
        unknown = sorted(set(values) - set(names))
        if missing or unknown:
            raise ValueError(f"detector noise model {where!r}: fields missing {missing}, unknown {unknown}; "
                             f"expected exactly {names}")  # fmt: skip
        kwargs: dict[str, Any] = {}
        for name in names:
            value = values[name]
            if name in _TUPLE_FIELDS:
                if not isinstance(value, list) or not all(_is_number(v) for v in value):
                    raise ValueError(f"detector noise model {where!r}: {name} must be a list of "
                                     f"{_TUPLE_FIELDS[name]} numbers, got {value!r}")  # fmt: skip
                kwargs[name] = tuple(float(v) for v in value)
            elif not _is_number(value):
                raise ValueError(f"detector noise model {where!r}: {name} must be a number, got {value!r}")
            else:
                kwargs[name] = float(value)
        try:
            return cls(**kwargs)
        except ValueError as exc:
            raise ValueError(f"detector noise model {where!r}: {exc}") from None

    @classmethod
    def noiseless(cls) -> DetectorNoiseModel:
        """A model that returns the true 2D (still NaN outside the image)."""
        return cls(
            sigma0_px=0.0, sigma_limb_fraction=0.0, joint_sigma_factors=(1.0,) * NUM_JOINTS, ar_coefficient=0.0,
            swap_probability=0.0, outlier_probability=0.0, dropout_probability=0.0, occluded_dropout_probability=0.0,
        )  # fmt: skip

    # The geometry of a frame's joints reads no parameter: static, called on the class or on a model.

    @staticmethod
    def apparent_size_px(keypoints_2d: ArrayLike) -> FloatArray:
        """(T,) mean 2D length (px) of the 8 limbs of each frame (NaN limbs ignored; 0 if none)."""
        return _apparent_size(check_joint_array("keypoints_2d", keypoints_2d, 2))

    def biased_px(self, keypoints_2d: ArrayLike) -> FloatArray:
        """(T, 16, 2) the true joints moved by step 0's bias (px); one whose reference is not projected stays."""
        k = check_joint_array("keypoints_2d", keypoints_2d, 2)
        return self._biased(k, _apparent_size(k))

    def _biased(self, k: FloatArray, size: FloatArray) -> FloatArray:
        """:meth:`biased_px` of checked joints ``k`` whose (T,) sizes are ``size``."""
        if not any(self.bone_bias_limbs):
            return k.copy()
        return _along_bones(k, np.asarray(self.bone_bias_limbs), size)

    @staticmethod
    def bone_directions(keypoints_2d: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(T, 16, 2) unit image directions from each joint's :data:`BIAS_REFERENCE` joint to it, and (T, 16)
        their lengths (px); a direction is 0 where a joint is not projected or sits on its reference."""
        k = check_joint_array("keypoints_2d", keypoints_2d, 2)
        bone = k - k[:, _BIAS_REFERENCE]
        length = np.linalg.norm(bone, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = np.nan_to_num(np.where(length[..., None] > 1e-9, bone / length[..., None], 0.0))
        return unit, length

    @staticmethod
    def toward_centre(keypoints_2d: ArrayLike) -> FloatArray:
        """(T, 16, 2) unit image directions from each joint to the mean of the frame's projected joints (0 at it)."""
        k = check_joint_array("keypoints_2d", keypoints_2d, 2)
        finite = np.isfinite(k).all(axis=-1, keepdims=True)
        centre = np.where(finite, k, 0.0).sum(axis=1, keepdims=True) / np.maximum(finite.sum(axis=1, keepdims=True), 1)
        towards = centre - k
        length = np.linalg.norm(towards, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = towards / length
        return np.where(np.isfinite(unit) & (length > 1e-9), unit, 0.0)

    @staticmethod
    def image_roll_rad(keypoints_2d: ArrayLike) -> FloatArray:
        """(T,) each frame's image angle (rad) from "up" (−v) to the Hip → Thorax line, clockwise on screen;
        0 where either joint is not projected or they coincide."""
        k = check_joint_array("keypoints_2d", keypoints_2d, 2)
        spine = k[:, THORAX] - k[:, HIP]
        with np.errstate(invalid="ignore"):
            angle = np.arctan2(spine[:, 0], -spine[:, 1])
        known = np.isfinite(angle) & (np.linalg.norm(np.nan_to_num(spine), axis=-1) > 1e-9)
        return np.where(known, angle, 0.0)

    @staticmethod
    def roll_bins(keypoints_2d: ArrayLike) -> np.ndarray:
        """(T,) each frame's view bin (step 3b): |:meth:`image_roll_rad`| binned at :data:`ROLL_BIN_EDGES_DEG`
        (bin 0 where the roll is not known)."""
        return np.digitize(np.abs(np.degrees(DetectorNoiseModel.image_roll_rad(keypoints_2d))), ROLL_BIN_EDGES_DEG)

    def sigma_px(self, keypoints_2d: ArrayLike) -> FloatArray:
        """(T, 16) per-joint noise standard deviation σ_tj (px) per axis."""
        return self._sigma(self.apparent_size_px(keypoints_2d))

    def _sigma(self, size: FloatArray) -> FloatArray:
        """:meth:`sigma_px` of frames whose (T,) sizes are ``size``."""
        return (self.sigma0_px + self.sigma_limb_fraction * size)[:, None] * np.asarray(self.joint_sigma_factors)

    def apply(
        self,
        keypoints_2d: ArrayLike,
        rng: np.random.Generator,
        image_size: tuple[int, int] | None = None,
        occluded: ArrayLike | None = None,
        range_m: ArrayLike | None = None,
    ) -> FloatArray:
        """The detector's output (T, 16, 2) (px) for true 2D joints ``keypoints_2d`` (T, 16, 2) (px).

        Args:
            keypoints_2d: true projections (px); NaN for joints behind the camera.
            rng: the source of every draw.
            image_size: (width, height) px; joints whose true position lies outside the
                image are NaN in the output. None: no image bounds.
            occluded: optional (T, 16) bool mask of occluded joints (step 6).
            range_m: not used here (this model's errors follow the image alone); taken so that a
                sequence is noised alike by this model and by a replayed detector's
                (:meth:`~diverfollow.perception.detector_error_bank.ReplayedDetectorNoise.apply`), which needs it.
        """
        k = check_joint_array("keypoints_2d", keypoints_2d, 2)
        T = k.shape[0]
        occ = _check_mask("occluded", occluded, (T, NUM_JOINTS))
        size = _apparent_size(k)
        sigma = self._sigma(size)
        if occ is not None:
            sigma = np.where(occ, self.occluded_sigma_factor * sigma, sigma)
        xi = rng.standard_normal((T, NUM_JOINTS, 2))
        rho = self.ar_coefficient
        innovation = math.sqrt(1.0 - rho * rho)
        drive = innovation * sigma[..., None] * xi
        drive[0] = sigma[0, :, None] * xi[0]  # start in the stationary distribution
        error = lfilter([1.0], [1.0, -rho], drive, axis=0)  # e_t = ρ·e_{t−1} + drive_t
        states = None
        view = self.roll_bins(k)
        if self.corrupts_pairs:
            states = np.empty((T, 3, _NUM_PAIRS), dtype=bool)
            state = None
            for t in range(T):
                state = states[t] = self._pair_step(state, rng, int(view[t]))
        outliers = None
        if self.persistent_outliers:
            outliers = (np.empty((T, NUM_JOINTS), dtype=bool), np.empty((T, NUM_JOINTS, 2)))
            step = None
            for t in range(T):
                step = self._outlier_step(step, rng, int(view[t]))
                outliers[0][t], outliers[1][t] = step
        anchor = self._biased(k, size)
        return self._corrupt(k, anchor + error, rng, image_size, occ, states, anchor, view, size, outliers)

    @property
    def corrupts_pairs(self) -> bool:
        """Whether any left/right pair swaps or collapses on its own (step 3's chains; none: no draws for them)."""
        return any(p > 0.0 for chain in _PAIR_CHAINS for p in getattr(self, f"{chain}_probability"))

    @property
    def persistent_outliers(self) -> bool:
        """Whether the outliers are step 4's chains (``outlier_persistence`` > 0) rather than independent draws."""
        return self.outlier_persistence > 0.0 and self.outlier_probability > 0.0

    def _outlier_step(
        self, previous: tuple[np.ndarray, np.ndarray] | None, rng: np.random.Generator, view: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """(16,) bool, each joint an outlier this frame, and (16, 2) its offset in units of L_t (step 4's chains).

        From the last frame's (None: the stationary law) in view bin ``view`` (step 3b); an outlier that goes
        on keeps its offset.
        """
        share = self._outlier_shares(np.array([view]))[0]
        stay = np.full(NUM_JOINTS, self.outlier_persistence)
        state = _chain_step(share, stay, None if previous is None else previous[0], rng)
        offset = _disc_offsets(self.outlier_radius_limbs, NUM_JOINTS, rng)
        if previous is not None:
            offset = np.where((state & previous[0])[:, None], previous[1], offset)
        return state, offset

    def _outlier_shares(self, view: np.ndarray) -> FloatArray:
        """(T, 16) each joint's outlier share in frames of view bins ``view`` (T,): p·c_j·m_b, at most 1."""
        factors = np.asarray(self.outlier_roll_factors)[view][:, None] * np.asarray(self.outlier_joint_factors)
        return np.minimum(self.outlier_probability * factors, 1.0)

    def _pair_step(self, previous: np.ndarray | None, rng: np.random.Generator, view: int = 0) -> np.ndarray:
        """(3, 6) bool: each pair's [swapped, collapsed, collapsed onto its second joint] this frame.

        From the last frame's states (None: the stationary law), in view bin ``view`` (step 3b).
        """
        swapped, collapsed = (
            _chain_step(np.minimum(np.asarray(getattr(self, f"{chain}_probability"))
                                   * getattr(self, f"{chain}_roll_factors")[view], 1.0),
                        getattr(self, f"{chain}_persistence"), None if previous is None else previous[i], rng)
            for i, chain in enumerate(_PAIR_CHAINS)
        )  # fmt: skip
        draw = rng.random(_NUM_PAIRS) < 0.5
        onto_second = draw if previous is None else np.where(previous[1], previous[2], draw)
        return np.stack([swapped, collapsed, onto_second])

    def _corrupt(
        self,
        k: FloatArray,
        out: FloatArray,
        rng: np.random.Generator,
        image_size: tuple[int, int] | None,
        occluded: np.ndarray | None,
        pair_states: np.ndarray | None,
        anchor: FloatArray,
        view: np.ndarray,
        size: FloatArray,
        outliers: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> FloatArray:
        """Steps 3–6 (swaps, outliers, missing joints) on ``out`` = ``anchor`` + jitter, (T, 16, 2).

        ``k`` is the true 2D, ``anchor`` the biased one (:meth:`biased_px`), ``view`` its (T,) view bins
        (:meth:`roll_bins`), ``size`` its (T,) sizes (:meth:`apparent_size_px`);
        ``pair_states``: (T, 3, 6) the pairs' chains of step 3 (:meth:`_pair_step`; None: none);
        ``outliers``: (T, 16) and (T, 16, 2), step 4's chains (:meth:`_outlier_step`; None:
        independent draws here).
        """
        T = k.shape[0]
        jitter = out - anchor
        swap = rng.random(T) < self.swap_probability
        out[swap] = out[swap][:, list(FLIP_PERMUTATION)]
        if pair_states is not None:
            for p, (a, b) in enumerate(LR_PAIRS):
                rows = pair_states[:, 0, p]
                out[rows, a], out[rows, b] = out[rows, b].copy(), out[rows, a].copy()
                collapsed, onto_b = pair_states[:, 1, p], pair_states[:, 2, p]
                target = np.where(onto_b[:, None], anchor[:, b], anchor[:, a])
                out[collapsed, a] = target[collapsed] + jitter[collapsed, a]
                out[collapsed, b] = target[collapsed] + jitter[collapsed, b]

        if outliers is None:  # independent per frame
            outlier = rng.random((T, NUM_JOINTS)) < self._outlier_shares(view)
            offset = _disc_offsets(self.outlier_radius_limbs, T * NUM_JOINTS, rng).reshape(T, NUM_JOINTS, 2)
        else:
            outlier, offset = outliers
        jump = offset * size[:, None, None]
        if self.outlier_inward_limbs:
            jump = jump + self.outlier_inward_limbs * size[:, None, None] * self.toward_centre(k)
        out = np.where(outlier[..., None], k + jump, out)

        missing = ~np.isfinite(k).all(axis=-1) | (rng.random((T, NUM_JOINTS)) < self.dropout_probability)
        if image_size is not None:
            missing |= ~in_image(k, image_size)
        if occluded is not None:
            missing |= occluded & (rng.random((T, NUM_JOINTS)) < self.occluded_dropout_probability)
        out[missing] = np.nan
        return out

    def stream(self, rng: np.random.Generator) -> DetectorNoiseStream:
        """The same model applied online, one frame at a time (see :class:`DetectorNoiseStream`)."""
        return DetectorNoiseStream(self, rng)


class DetectorNoiseStream:
    """:class:`DetectorNoiseModel` one frame at a time, for a detector in the loop.

    Keeps the AR(1) jitter state between calls, so a stream of frames has the same
    statistics as :meth:`DetectorNoiseModel.apply` on the whole sequence: per-frame std σ,
    lag-1 autocorrelation ρ, the same swap, outlier and dropout rates (tested). The draws
    come in another order, so the two forms are equal in distribution, not bit for bit.
    :meth:`reset` starts a new track (the next error is drawn from the stationary law).
    """

    def __init__(self, model: DetectorNoiseModel, rng: np.random.Generator) -> None:
        self.model = model
        self.rng = rng
        self._error: FloatArray | None = None
        self._pairs: np.ndarray | None = None
        self._outliers: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        self._error = None
        self._pairs = None
        self._outliers = None

    def __call__(
        self,
        keypoints_2d: ArrayLike,
        image_size: tuple[int, int] | None = None,
        occluded: ArrayLike | None = None,
        range_m: float | None = None,
    ) -> FloatArray:
        """The detector's output (16, 2) px for this frame's true 2D joints (16, 2) px.

        Arguments as :meth:`DetectorNoiseModel.apply` for one frame; ``occluded`` is (16,) bool.
        ``range_m`` (the diver's range) is not used: this model's errors scale with his apparent
        size alone (a replayed detector's view cell needs it,
        :class:`~diverfollow.perception.detector_error_bank.DetectorErrorReplay`).
        """
        k = np.asarray(keypoints_2d, dtype=np.float64)
        if k.shape != (NUM_JOINTS, 2):
            raise ValueError(f"keypoints_2d must have shape ({NUM_JOINTS}, 2) px, got {k.shape}")
        k = k[None]
        occ = _check_mask("occluded", occluded, (NUM_JOINTS,))
        size = _apparent_size(k)
        sigma = self.model._sigma(size)[0][:, None]
        if occ is not None:
            sigma = np.where(occ[:, None], self.model.occluded_sigma_factor * sigma, sigma)
        xi = self.rng.standard_normal((NUM_JOINTS, 2))
        if self._error is None:
            error = sigma * xi
        else:
            rho = self.model.ar_coefficient
            error = rho * self._error + math.sqrt(1.0 - rho * rho) * sigma * xi
        self._error = error
        states = None
        view = self.model.roll_bins(k)
        if self.model.corrupts_pairs:
            self._pairs = self.model._pair_step(self._pairs, self.rng, int(view[0]))
            states = self._pairs[None]
        outliers = None
        if self.model.persistent_outliers:
            self._outliers = self.model._outlier_step(self._outliers, self.rng, int(view[0]))
            outliers = (self._outliers[0][None], self._outliers[1][None])
        anchor = self.model._biased(k, size)
        return self.model._corrupt(k, anchor + error[None], self.rng, image_size, None if occ is None else occ[None],
                                   states, anchor, view, size, outliers)[0]  # fmt: skip


@lru_cache(maxsize=4)
def calibrated_detector_noise(path: Path = CALIBRATED_DETECTOR_NOISE) -> DetectorNoiseModel:
    """The fitted model at ``path`` (default: the shipped one), read once (a model is immutable).

    Raises:
        FileNotFoundError: no such file (one line: how to make one, or how to do without).
        ValueError: the file is not a valid model (:meth:`DetectorNoiseModel.load`).
    """
    if not path.is_file():
        raise FileNotFoundError(
            f"no calibrated detector-noise model at {path}: fit one with python -m diverfollow.calibrate_detector, "
            "or set perception.detector_noise=keys for the parametric perception.detector_* keys"
        )
    return DetectorNoiseModel.load(path)


def remove_bone_bias(keypoints_px: ArrayLike, bone_bias_limbs: ArrayLike) -> FloatArray:
    """(T, 16, 2) detections with a detector's bias along the bones (step 0) taken out (px).

    The inverse of :meth:`DetectorNoiseModel.biased_px` read off the detections themselves:
    joint j moves −b_j·L̂_t along the image direction from its :data:`BIAS_REFERENCE` joint to
    it, L̂_t and the directions from the detected joints (NaN joints stay NaN; one whose
    reference was not found stays where it is). With the bias measured for a detector (its
    calibration, ``python -m diverfollow.calibrate_detector``) this undoes what it does
    consistently: draw the bones short, which makes the diver look smaller and puts PnP too far.
    """
    bias = np.asarray(bone_bias_limbs, dtype=np.float64)
    if bias.shape != (NUM_JOINTS,) or not np.all(np.isfinite(bias)):
        raise ValueError(f"bone_bias_limbs must be {NUM_JOINTS} finite values (shares of the limb size), got "
                         f"shape {bias.shape}")  # fmt: skip
    return _along_bones(check_joint_array("keypoints_px", keypoints_px, 2), -bias)


def in_image(keypoints_px: FloatArray, image_size: tuple[int, int]) -> np.ndarray:
    """(..., 16) bool: each joint (..., 16, 2) px lies in an image of ``image_size`` (width, height), pixel edges
    included; False where it is not projected (NaN)."""
    w, h = image_size
    u, v = keypoints_px[..., 0], keypoints_px[..., 1]
    with np.errstate(invalid="ignore"):
        return (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)


def _along_bones(k: FloatArray, shift: FloatArray, size: FloatArray | None = None) -> FloatArray:
    """(T, 16, 2) joints ``k`` each moved ``shift[j]`` · L_t along the image direction from its
    :data:`BIAS_REFERENCE` joint to it, L_t (``size``, None: computed) and the directions read off ``k``
    itself (step 0's geometry)."""
    unit, _ = DetectorNoiseModel.bone_directions(k)
    if size is None:
        size = _apparent_size(k)
    return k + shift[None, :, None] * size[:, None, None] * unit


_LIMB_A = np.array([i for i, _ in LIMBS])
_LIMB_B = np.array([j for _, j in LIMBS])
_BIAS_REFERENCE = np.array(BIAS_REFERENCE)


def _apparent_size(k: FloatArray) -> FloatArray:
    """:meth:`DetectorNoiseModel.apparent_size_px` of checked (T, 16, 2) joints."""
    lengths = np.linalg.norm(k[:, _LIMB_A] - k[:, _LIMB_B], axis=-1)
    valid = np.isfinite(lengths)
    counts = valid.sum(axis=1)
    total = np.where(valid, lengths, 0.0).sum(axis=1)
    return np.where(counts > 0, total / np.maximum(counts, 1), 0.0)


def _chain_step(share: ArrayLike, stay: ArrayLike, previous: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
    """(n,) bool: a two-state Markov chain per element, one frame on (None: drawn from its stationary law).

    In the state a share ``share`` of the frames; staying with probability ``stay``, so
    entering it with share·(1 − stay)/(1 − share).
    """
    p, a = np.asarray(share, dtype=np.float64), np.asarray(stay, dtype=np.float64)
    u = rng.random(p.shape)
    if previous is None:
        return u < p
    with np.errstate(divide="ignore", invalid="ignore"):
        enter = np.where(p < 1.0, p * (1.0 - a) / (1.0 - p), 1.0)
    return u < np.where(previous, a, enter)


def _disc_offsets(radius: float, n: int, rng: np.random.Generator) -> FloatArray:
    """(n, 2) points drawn uniformly in a disc of ``radius`` about the origin."""
    r = radius * np.sqrt(rng.random(n))
    angle = rng.uniform(0.0, 2.0 * math.pi, n)
    return np.stack([r * np.cos(angle), r * np.sin(angle)], axis=-1)


def _is_number(value: Any) -> bool:
    """A JSON number (bool is not one, although Python counts it as an int)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_mask(name: str, mask: ArrayLike | None, shape: tuple[int, ...]) -> np.ndarray | None:
    if mask is None:
        return None
    arr = np.asarray(mask, dtype=bool)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr

