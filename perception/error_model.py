"""An error model of the synthetic perception stack, fitted to its measured errors.

The ``noise`` perception mode corrupts the true diver pose with this model instead of
running the lifter, PnP and the filter: the statistics of the ``synthetic`` stack at
the cost of the oracle (for fast policy training). What it reproduces, per camera frame
while the diver is in view:

Every error channel is affine in the true depth z — errors of a monocular pose grow with
range, but not in proportion (a near diver's errors are set by the lifter's pose error,
a far one's by pixel noise): e = (b₀ + b₁·z) + max(s₀ + s₁·z, 0)·η per axis, with η a
unit-variance AR(1) process per axis (lag-1 coefficient ρ at the camera rate), so that
the filtered errors drift slowly. The channels:

* **position** (camera frame, m);
* **orientation**: R̂ = R·exp([e]×), a body-frame rotation-vector error (rad);
* **relative velocity** (camera axes, m/s);
* **missed estimates**: a two-state Markov chain over camera frames with the measured
  chances that an estimate is missing after a present one and present after a missing
  one (gated, failed or coasting frames of the filter).

:func:`fit_error_model` estimates every b, s and ρ from paired true and estimated poses
of whole episodes (``python -m diverfollow.eval --perception synthetic
--fit-error-model PATH``); :class:`ErrorModelStream` draws from a fitted model, one
frame at a time. Files are JSON, written atomically and validated on load.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from diverfollow.geometry import FloatArray, mat_from_rotvec, rotvec_from_mat
from diverfollow.io import read_json, write_json

__all__ = [
    "DEFAULT_ERROR_MODEL",
    "ERROR_MODEL_FORMAT",
    "ChannelError",
    "EpisodeErrors",
    "ErrorModelStream",
    "PerceptionErrorModel",
    "fit_error_model",
]

ERROR_MODEL_FORMAT = "diverfollow.perception_error_model/2"
#: The error model shipped with the package, fitted to the shipped lifter.
DEFAULT_ERROR_MODEL = Path(__file__).resolve().parent / "weights" / "error_model.json"
#: Depths below this use it in the depth scaling (m): the stack is not used closer.
MIN_DEPTH_M = 0.5
#: The far end of the depths a model is checked over (m): no camera resolves a diver beyond.
MAX_DEPTH_M = 30.0
#: Fits whose measured depths spread less than this (m, standard deviation) cannot
#: separate b₀ from b₁: position and velocity errors are then taken as proportional to
#: depth (b₀ = s₀ = 0), orientation errors as independent of it (b₁ = s₁ = 0).
MIN_DEPTH_SPREAD_M = 0.5
#: Channels of the model, with whether a single-depth fit takes them as proportional to depth.
CHANNELS: dict[str, bool] = {"position_m": True, "rotation_rad": False, "velocity_mps": True}
#: The largest plausible error of each channel (limit, unit): at every depth in
#: [MIN_DEPTH_M, MAX_DEPTH_M] both the bias line b₀ + b₁·z and the spread line s₀ + s₁·z must
#: stay within ±limit. The bounds are generous — a fit of a working stack passes them by an
#: order of magnitude (the shipped model's largest position bias is 1.7 m and spread 2.6 m,
#: both at 30 m; its largest rotation spread 0.2 rad) — and they keep every drawn error
#: finite, so no coefficient that passes can turn an estimate into inf or NaN (a slope of
#: 1e308 passed a finiteness check and did). Why each limit:
#:
#: * position 30 m (:data:`MAX_DEPTH_M`): an error beyond the farthest depth the model
#:   covers is no estimate of where the diver is;
#: * rotation π rad: a rotation-vector error beyond a half turn is the same rotation the
#:   other way round, and a spread of π already means an orientation drawn at random;
#: * velocity 10 m/s: ten times a diver's sprint (about 1 m/s) or the vehicle's top speed.
CHANNEL_LIMITS: dict[str, tuple[float, str]] = {
    "position_m": (MAX_DEPTH_M, "m"),
    "rotation_rad": (math.pi, "rad"),
    "velocity_mps": (10.0, "m/s"),
}


@dataclass(frozen=True)
class ChannelError:
    """One 3-axis error channel at true depth z (m): e = bias + bias_slope·z + max(std + std_slope·z, 0)·η.

    η is a unit AR(1) process with lag-1 coefficient ``ar`` in (−1, 1) (a stationary
    process; a fit gives [0, 0.999]); ``*_slope`` are per metre of depth. Units are the
    channel's (:data:`CHANNEL_LIMITS`); :meth:`check_magnitudes` bounds the lines.
    """

    bias: tuple[float, float, float]
    std: tuple[float, float, float]
    ar: tuple[float, float, float]
    bias_slope: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std_slope: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("bias", "std", "ar", "bias_slope", "std_slope"):
            values = getattr(self, name)
            if len(values) != 3 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values
            ):
                raise ValueError(f"error channel {name} must be three finite numbers, got {values!r}")
        for axis, s0, s1 in zip("xyz", self.std, self.std_slope, strict=True):
            if s0 + s1 * MIN_DEPTH_M < 0.0 and s0 + s1 * MAX_DEPTH_M < 0.0:
                raise ValueError(
                    f"error channel spread std + std_slope·z of axis {axis} must be >= 0 somewhere in "
                    f"[{MIN_DEPTH_M}, {MAX_DEPTH_M}] m, got std {s0!r}, std_slope {s1!r}"
                )
        if not all(-1.0 < a < 1.0 for a in self.ar):
            raise ValueError(
                f"error channel ar must be in (-1, 1) (the lag-1 correlation of a stationary AR(1)), got {self.ar!r}"
            )

    def check_magnitudes(self, limit: float, unit: str) -> None:
        """ValueError unless the bias and the spread lines stay within ±``limit`` (``unit``) over
        depths [:data:`MIN_DEPTH_M`, :data:`MAX_DEPTH_M`] m, naming the axis, the fields and values."""
        for axis in range(3):
            for line, intercept, slope in (("bias", self.bias, self.bias_slope), ("std", self.std, self.std_slope)):
                b0, b1 = intercept[axis], slope[axis]
                # An affine line takes its extremes at the ends of the depth range.
                worst = max(abs(b0 + b1 * MIN_DEPTH_M), abs(b0 + b1 * MAX_DEPTH_M))
                if not worst <= limit:
                    raise ValueError(
                        f"error channel {line} + {line}_slope·z of axis {'xyz'[axis]} must stay within "
                        f"±{limit:g} {unit} over depths [{MIN_DEPTH_M:g}, {MAX_DEPTH_M:g}] m, got {line} {b0!r}, "
                        f"{line}_slope {b1!r} {unit}/m (reaching {worst:.3g} {unit})"
                    )


@dataclass(frozen=True)
class PerceptionErrorModel:
    """The fitted error model (see the module docstring); ``source`` says what it was fitted to."""

    position_m: ChannelError
    rotation_rad: ChannelError
    velocity_mps: ChannelError
    miss_after_hit: float
    hit_after_miss: float
    camera_rate_hz: float
    source: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, (limit, unit) in CHANNEL_LIMITS.items():
            channel = getattr(self, name)
            if not isinstance(channel, ChannelError):
                # ValueError, not TypeError: one error type for every bad field.
                raise ValueError(f"error model {name} must be a ChannelError, got {type(channel).__name__}")
            try:
                channel.check_magnitudes(limit, unit)
            except ValueError as exc:
                raise ValueError(f"error model {name}: {exc}") from None
        for name in ("miss_after_hit", "hit_after_miss"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"error model {name} must be a probability in [0, 1], got {value!r}")
        if self.hit_after_miss == 0.0:
            raise ValueError("error model hit_after_miss must be > 0 (an estimate that never returns)")
        if not (math.isfinite(self.camera_rate_hz) and self.camera_rate_hz > 0.0):
            raise ValueError(f"error model camera_rate_hz must be > 0, got {self.camera_rate_hz!r}")

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the model as JSON, atomically."""
        write_json(Path(path), {"format": ERROR_MODEL_FORMAT, **asdict(self)})

    @classmethod
    def load(cls, path: str | Path) -> PerceptionErrorModel:
        """Read a model written by :meth:`save`; ValueError naming the file and the problem."""
        where = str(path)
        payload = read_json(path, "error model", ERROR_MODEL_FORMAT)
        try:
            channels = {name: _load_channel(name, payload[name]) for name in CHANNELS}
            return cls(
                **channels,
                miss_after_hit=float(payload["miss_after_hit"]),
                hit_after_miss=float(payload["hit_after_miss"]),
                camera_rate_hz=float(payload["camera_rate_hz"]),
                source=dict(payload.get("source", {})),
            )
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"error model {where!r}: missing or malformed field ({exc!r})") from None
        except ValueError as exc:
            raise ValueError(f"error model {where!r}: {exc}") from None

    def stream(self, rng: np.random.Generator) -> ErrorModelStream:
        return ErrorModelStream(self, rng)

    def card(self, fitted_to: str = "") -> str:
        """A model card (Markdown) for the file: what it was fitted to, how, and its parameters."""
        src = self.source
        rows = []
        for name, unit in (("position_m", "m"), ("rotation_rad", "rad"), ("velocity_mps", "m/s")):
            ch = getattr(self, name)
            for axis, b, b1, sd, s1, ar in zip("xyz", ch.bias, ch.bias_slope, ch.std, ch.std_slope, ch.ar, strict=True):
                rows.append(f"| {name} | {axis} | {b:+.4f} | {b1:+.5f} | {sd:.4f} | {s1:+.5f} | {ar:.3f} | {unit} |")
        table = "\n".join(rows)
        # A backslash at the end of a template line continues it without a newline.
        return f"""# Perception error model — the `noise` mode's

Written by `python -m diverfollow.eval --fit-error-model` with the fitted JSON beside it; do not edit by hand.
Format `{ERROR_MODEL_FORMAT}`; the model is described in `diverfollow.perception.error_model`.

Fitted to the `synthetic` perception stack with lifter weights `{src.get("lifter_weights", "?")}` on scenarios
{", ".join(src.get("scenarios", []))}, {src.get("episodes_per_scenario", "?")} episodes each from seed \
{src.get("seed", "?")}:
{src.get("measured_frames", "?")} camera frames with a fresh estimate out of {src.get("frames", "?")} with the \
diver in view.

```
{src.get("command", "?")}
```

Wall time of the run {src.get("wall_time_s", float("nan")) / 60:.1f} min.

e = (b₀ + b₁·z) + max(s₀ + s₁·z, 0)·η at true depth z (m); b₁ and s₁ are per metre of depth.
Depths of the fit: {src.get("depth_range_m", "?")} m.

| channel | axis | b₀ | b₁ | s₀ | s₁ | lag-1 (at {self.camera_rate_hz:g} Hz) | unit |
| --- | --- | --- | --- | --- | --- | --- | --- |
{table}

Missed estimates: P(miss | estimate) = {self.miss_after_hit:.4f}, P(estimate | miss) = {self.hit_after_miss:.4f}
(stationary coverage {self.hit_after_miss / (self.hit_after_miss + self.miss_after_hit):.3f}).
{fitted_to}"""


def _load_channel(name: str, fields: dict[str, Any]) -> ChannelError:
    """The :class:`ChannelError` of a file's channel ``name``; its ValueErrors name the channel."""
    try:
        return ChannelError(**{k: tuple(v) for k, v in fields.items()})
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


class NoisyPose(NamedTuple):
    """One frame of the error model: the corrupted pose, or ``measured=False`` (no estimate)."""

    position: FloatArray
    rotation: FloatArray
    velocity: FloatArray
    measured: bool


class ErrorModelStream:
    """Draws from a :class:`PerceptionErrorModel` one camera frame at a time (AR and miss state kept)."""

    def __init__(self, model: PerceptionErrorModel, rng: np.random.Generator) -> None:
        self.model = model
        self.rng = rng
        channels = [getattr(model, name) for name in CHANNELS]
        # The spread and bias lines of every channel and axis, stacked so that one frame's
        # lines at its depth take two array operations: (2, 3, 3) = (spread | bias, channel, axis).
        self._intercepts = np.array([[c.std for c in channels], [c.bias for c in channels]])
        self._slopes = np.array([[c.std_slope for c in channels], [c.bias_slope for c in channels]])
        self._ar = np.array([c.ar for c in channels])
        self._innovation = np.sqrt(1.0 - self._ar**2)
        self.reset()

    def reset(self) -> None:
        """A new track: AR states from their stationary law, the estimate present."""
        self._eta = self.rng.standard_normal((3, 3))
        self._missing = False

    def __call__(self, position: FloatArray, rotation: FloatArray, velocity: FloatArray) -> NoisyPose:
        """Corrupt one frame's true pose (camera frame: Spine position m, R_cam_diver, velocity m/s)."""
        self._eta = self._ar * self._eta + self._innovation * self.rng.standard_normal((3, 3))
        draw = float(self.rng.random())
        if self._missing:
            self._missing = draw >= self.model.hit_after_miss
        else:
            self._missing = draw < self.model.miss_after_hit
        depth = max(float(position[2]), MIN_DEPTH_M)
        spread, bias = self._intercepts + self._slopes * depth
        error = bias + np.maximum(spread, 0.0) * self._eta
        return NoisyPose(
            position + error[0], rotation @ mat_from_rotvec(error[1]), velocity + error[2], not self._missing
        )


class EpisodeErrors(NamedTuple):
    """Paired truth and estimate of one episode, one row per camera frame with the diver in view.

    ``measured`` marks frames with a fresh estimate; the other rows' estimates are ignored.
    """

    true_position: FloatArray  # (N, 3) m
    true_rotation: FloatArray  # (N, 3, 3)
    true_velocity: FloatArray  # (N, 3) m/s
    est_position: FloatArray
    est_rotation: FloatArray
    est_velocity: FloatArray
    measured: np.ndarray  # (N,) bool


def _depth_design(depth: FloatArray, form: str) -> FloatArray:
    """(N, 2) regressors [1, z] of an affine fit, [0, z] of a proportional one, [1, 0] of a flat one."""
    ones, zeros = np.ones_like(depth), np.zeros_like(depth)
    columns = {"affine": (ones, depth), "proportional": (zeros, depth), "flat": (ones, zeros)}[form]
    return np.column_stack(columns)


def _within_limit(line: FloatArray, measured_from: float, measured_to: float, limit: float) -> FloatArray:
    """The (2, 3) intercepts and slopes of ``line`` with each axis's line kept within ±``limit`` over
    [MIN_DEPTH_M, MAX_DEPTH_M]: where it leaves that band at an end of the range, it is turned about its value at
    the nearest measured depth so that it reaches the band's edge (0.999 of it) there. A fit of a few metres'
    depths whose slope is steep then stays a model (its lines beyond the data are extrapolations either way)."""
    line = line.copy()
    edge = 0.999 * limit
    for axis in range(line.shape[1]):
        for end, pivot in ((MIN_DEPTH_M, measured_from), (MAX_DEPTH_M, measured_to)):
            b0, b1 = line[:, axis]
            value = b0 + b1 * end
            if abs(value) > edge and end != pivot:
                at_pivot = float(np.clip(b0 + b1 * pivot, -edge, edge))
                b1 = (math.copysign(edge, value) - at_pivot) / (end - pivot)
                line[:, axis] = (at_pivot - b1 * pivot, b1)
    return line


def _fit_channel(
    errors: list[FloatArray], depths: list[FloatArray], measured: list[np.ndarray], proportional: bool,
    limit: float = math.inf,
) -> ChannelError:
    """Affine-in-depth bias and spread, and the lag-1 coefficient, per axis.

    ``errors`` are per-episode (N, 3) errors, ``depths`` (N,) true depths. The bias is the
    least-squares line through the errors against depth; the spread the line through the
    absolute residuals, times √(π/2) (for Gaussian residuals E|r| = σ·√(2/π)); ρ the lag-1
    correlation of the residuals divided by their spread. When the depths spread less than
    :data:`MIN_DEPTH_SPREAD_M`, both lines go through the origin (``proportional``) or are flat. Both lines
    are kept within the channel's ``limit`` (:func:`_within_limit`).
    """
    e = np.concatenate([x[m] for x, m in zip(errors, measured, strict=True)])
    z = np.concatenate([d[m] for d, m in zip(depths, measured, strict=True)])
    form = "affine" if z.std() >= MIN_DEPTH_SPREAD_M else "proportional" if proportional else "flat"
    design = _depth_design(z, form)
    bias = np.linalg.lstsq(design, e, rcond=None)[0]  # (2, 3): intercepts, slopes
    spread = math.sqrt(math.pi / 2.0) * np.linalg.lstsq(design, np.abs(e - design @ bias), rcond=None)[0]
    # A steep fitted spread line may cross zero inside the measured depths: lift it there.
    spread[0] -= np.minimum(spread[0] + spread[1] * z.min(), 0.0)
    bias = _within_limit(bias, float(z.min()), float(z.max()), limit)
    spread = _within_limit(spread, float(z.min()), float(z.max()), limit)
    # ρ is the lag-1 correlation of the normalised residuals over consecutive measured
    # frames, divided by their own spread there (heavy tails make that spread exceed 1).
    products, before, after = np.zeros(3), np.zeros(3), np.zeros(3)
    for x, d, m in zip(errors, depths, measured, strict=True):
        rows = _depth_design(d, form)
        centred = (x - rows @ bias) / np.maximum(rows @ spread, 1e-12)
        pair = m[1:] & m[:-1]
        products += (centred[1:][pair] * centred[:-1][pair]).sum(axis=0)
        after += (centred[1:][pair] ** 2).sum(axis=0)
        before += (centred[:-1][pair] ** 2).sum(axis=0)
    ar = np.clip(products / np.maximum(np.sqrt(before * after), 1e-12), 0.0, 0.999)
    return ChannelError(
        tuple(bias[0].tolist()), tuple(spread[0].tolist()), tuple(ar.tolist()),
        bias_slope=tuple(bias[1].tolist()), std_slope=tuple(spread[1].tolist()),
    )  # fmt: skip


def fit_error_model(
    episodes: Sequence[EpisodeErrors], camera_rate_hz: float, source: dict[str, Any] | None = None
) -> PerceptionErrorModel:
    """Fit every parameter of :class:`PerceptionErrorModel` to measured episodes.

    Raises:
        ValueError: with fewer than 50 measured frames in all, or inconsistent shapes.
    """
    if not episodes:
        raise ValueError("fit_error_model needs at least one episode")
    for i, ep in enumerate(episodes):
        n = len(ep.measured)
        shapes = (ep.true_position.shape, ep.est_position.shape, ep.true_velocity.shape, ep.est_velocity.shape)
        rotation_shapes = (ep.true_rotation.shape, ep.est_rotation.shape)
        if any(s != (n, 3) for s in shapes) or any(s != (n, 3, 3) for s in rotation_shapes):
            raise ValueError(f"episode {i}: every array must have {n} rows ((N, 3) or (N, 3, 3))")
    measured = [np.asarray(ep.measured, dtype=bool) for ep in episodes]
    total = int(sum(m.sum() for m in measured))
    if total < 50:
        raise ValueError(f"fit_error_model needs at least 50 measured frames, got {total}")
    depth = [np.maximum(ep.true_position[:, 2], MIN_DEPTH_M) for ep in episodes]
    errors = {
        "position_m": [ep.est_position - ep.true_position for ep in episodes],
        "velocity_mps": [ep.est_velocity - ep.true_velocity for ep in episodes],
    }
    errors["rotation_rad"] = [
        np.array(
            [rotvec_from_mat(R.T @ R_hat) for R, R_hat in zip(ep.true_rotation, ep.est_rotation, strict=True)]
        ).reshape(-1, 3)
        for ep in episodes
    ]
    hits = misses = hit_to_miss = miss_to_hit = 0
    for m in measured:
        before, after = m[:-1], m[1:]
        hits += int(before.sum())
        misses += int((~before).sum())
        hit_to_miss += int((before & ~after).sum())
        miss_to_hit += int((~before & after).sum())
    fitted_depths = np.concatenate([z[m] for z, m in zip(depth, measured, strict=True)])
    depth_range = [round(float(fitted_depths.min()), 2), round(float(fitted_depths.max()), 2)]
    return PerceptionErrorModel(
        **{name: _fit_channel(errors[name], depth, measured, proportional, CHANNEL_LIMITS[name][0])
           for name, proportional in CHANNELS.items()},
        miss_after_hit=hit_to_miss / max(hits, 1),
        hit_after_miss=miss_to_hit / misses if misses else 1.0,
        camera_rate_hz=float(camera_rate_hz),
        source={
            **(source or {}),
            "measured_frames": total,
            "frames": int(sum(len(m) for m in measured)),
            "depth_range_m": depth_range,
        },
    )
