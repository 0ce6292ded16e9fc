"""Typed scenario configuration: presets, dotted-key overrides and their validation.

A scenario is a tree of frozen dataclasses. Every leaf is addressed by a dotted key such
as ``diver.height_m``; its allowed values live beside the field (``_field``'s ``bounds``
or ``choices``), so the CLI's ``--set key=value`` and ``gymnasium.make(..., key=value)``
share one parser and one validator, and an error always names the key, the value and
what was expected.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from diverfollow.world.diver import HEIGHT_RANGE_M
from diverfollow.world.motion import (
    ALL_BEHAVIOURS,
    BEHAVIOURS,
    MEAN_BEHAVIOUR_DURATION_RANGE_S,
    MIN_DEPTH_SPAN_M,
    SPEED_RANGE_MPS,
    STATION_BEHAVIOURS,
)
from diverfollow.world.thrusters import THRUSTER_POSITIONS_M

#: Jerlov water types, oceanic I–III and coastal 1C–9C, clearest to murkiest.
JERLOV_TYPE_NAMES: tuple[str, ...] = ("I", "IA", "IB", "II", "III", "1C", "3C", "5C", "7C", "9C")

BEHAVIOUR_NAMES: tuple[str, ...] = BEHAVIOURS

SUIT_COLOURS: dict[str, tuple[float, float, float, float]] = {
    "black": (0.05, 0.05, 0.07, 1.0),
    "blue": (0.08, 0.15, 0.45, 1.0),
    "red": (0.55, 0.08, 0.06, 1.0),
    "yellow": (0.85, 0.75, 0.10, 1.0),
    "grey": (0.35, 0.36, 0.38, 1.0),
}


def _field(
    default: Any, doc: str, bounds: tuple[float, float] | None = None, choices: Sequence[Any] | None = None
) -> Any:
    metadata = {"doc": doc, "bounds": bounds, "choices": tuple(choices) if choices else None}
    return field(default=default, metadata=metadata)


@dataclass(frozen=True)
class DiverConfig:
    height_m: float = _field(1.75, "body height of the diver (m)", HEIGHT_RANGE_M)
    height_variation: float = _field(0.03, "relative std of each body proportion between divers", (0.0, 0.08))
    speed_mps: float = _field(0.35, "cruise speed of the diver (m/s)", SPEED_RANGE_MPS)
    behaviours: tuple[str, ...] = _field(
        BEHAVIOUR_NAMES, "behaviours the motion library draws from", choices=BEHAVIOUR_NAMES
    )
    behaviour_duration_s: float = _field(
        8.0, "mean duration of one behaviour (s)", MEAN_BEHAVIOUR_DURATION_RANGE_S
    )
    depth_min_m: float = _field(4.0, "shallowest depth the diver swims at (m)", (1.0, 50.0))
    depth_max_m: float = _field(20.0, "deepest depth the diver swims at (m)", (1.0, 50.0))
    suit_colour: str = _field("black", "wetsuit colour", choices=tuple(SUIT_COLOURS))


@dataclass(frozen=True)
class CameraConfig:
    fovy_deg: float = _field(64.0, "vertical field of view in water (deg)", (20.0, 120.0))
    width: int = _field(640, "image width (px)", (64, 1920))
    height: int = _field(480, "image height (px)", (48, 1080))
    rate_hz: float = _field(10.0, "camera frame rate (Hz); frames are taken on control steps", (1.0, 50.0))
    mount_x_m: float = _field(0.24, "camera position ahead of the AUV's centre of gravity (m)", (-0.5, 0.5))
    mount_z_m: float = _field(0.0, "camera position above the centre of gravity (m)", (-0.3, 0.3))
    mount_pitch_deg: float = _field(0.0, "camera tilt, positive looking down (deg)", (-45.0, 45.0))


@dataclass(frozen=True)
class WaterConfig:
    jerlov_type: str = _field("II", "Jerlov water type of the optics", choices=JERLOV_TYPE_NAMES)
    turbidity: float = _field(0.2, "extra turbidity on top of the water type (0 none, 1 murky)", (0.0, 1.0))
    light_level: float = _field(1.0, "ambient light level (1 daylight at shallow depth)", (0.05, 1.0))
    noise_std: float = _field(0.01, "sensor noise std, fraction of full scale", (0.0, 0.2))
    blur_sigma_px: float = _field(0.0, "Gaussian blur of forward scattering / defocus (px)", (0.0, 5.0))
    marine_snow: float = _field(0.0, "marine snow particles per 1000 px", (0.0, 5.0))
    vignetting: float = _field(0.3, "lens fall-off towards the corners (0 none, 1 natural cos⁴)", (0.0, 1.0))
    seafloor_depth_m: float = _field(30.0, "depth of the seafloor (m)", (5.0, 200.0))


@dataclass(frozen=True)
class CurrentConfig:
    speed_mps: float = _field(0.0, "mean water current speed (m/s)", (0.0, 1.5))
    direction_deg: float = _field(90.0, "direction the current flows towards, from world +x (deg)", (-180.0, 180.0))
    variation_mps: float = _field(0.0, "amplitude of the slow current variation (m/s)", (0.0, 0.5))
    variation_period_s: float = _field(60.0, "period of the slow current variation (s)", (5.0, 600.0))


@dataclass(frozen=True)
class FollowConfig:
    standoff_m: float = _field(4.0, "range to keep from the diver (m)", (1.0, 15.0))
    bearing_deg: float = _field(
        180.0, "where to sit around the diver: 180 behind, 90 on its left (deg)", (-180.0, 180.0)
    )
    vertical_offset_m: float = _field(0.0, "height to keep above the diver (m)", (-5.0, 5.0))
    lost_timeout_s: float = _field(5.0, "time without a valid estimate before the episode ends (s)", (0.5, 120.0))
    start_jitter_m: float = _field(0.3, "random error of the AUV's start position (m)", (0.0, 3.0))


@dataclass(frozen=True)
class StationConfig:
    """StationKeep-v0's goal: the pose the AUV holds relative to the diver, and the diver's behaviours."""

    distance_m: float = _field(3.0, "distance to hold from the diver's Spine joint (m)", (1.0, 10.0))
    bearing_deg: float = _field(
        0.0, "where to hold around the diver's heading: 0 in front of it, 180 behind, 90 on its left (deg)",
        (-180.0, 180.0),
    )
    vertical_offset_m: float = _field(0.0, "height to hold above the diver's Spine joint (m)", (-3.0, 3.0))
    start_jitter_m: float = _field(0.3, "random error of the AUV's start position (m)", (0.0, 3.0))
    behaviours: tuple[str, ...] = _field(
        STATION_BEHAVIOURS, "behaviours of StationKeep-v0's diver (in place of diver.behaviours)",
        choices=ALL_BEHAVIOURS,
    )


@dataclass(frozen=True)
class EpisodeConfig:
    duration_s: float = _field(60.0, "episode length (s); sets the time limit", (1.0, 3600.0))
    control_hz: float = _field(10.0, "control rate (Hz)", (1.0, 50.0))
    physics_hz: float = _field(200.0, "physics rate (Hz); a multiple of the control rate", (50.0, 2000.0))


#: How the lifted pose is scaled before PnP: by the diver's limb lengths (eqs 4–5, the
#: paper's) or not at all (the lifter's own metric scale, learnt from divers of 1.55–1.95 m).
SCALE_CORRECTIONS: tuple[str, ...] = ("limbs", "none")
#: Whether the placed lifted shape is fitted to the diver's bone lengths and the detected 2D
#: and posed by the fitted joints' torso frame (beyond the paper: :mod:`diverfollow.perception.shape_refinement`).
SHAPE_REFINEMENTS: tuple[str, ...] = ("none", "bones")
#: Whether the detections are moved back by the detector's bias along the bones before the stack (beyond the
#: paper): ``model``, the bias of the detector-noise model that stands for the detector, or ``none``.
BONE_BIAS_CORRECTIONS: tuple[str, ...] = ("model", "none")
#: Which detector-noise model the ``synthetic`` mode draws from: the shipped detector's recorded
#: whole-frame errors replayed by view and posture (``perception/weights/detector_error_bank.npz``,
#: ``python -m diverfollow.calibrate_detector --bank``; the fitted model where a joint's error was not
#: recorded), the parametric model fitted to them (``perception/weights/detector_noise.json``: its pose
#: errors 26-43 % below ``full``'s at medium and long range, docs/benchmarks.md 2026-12-24) or the
#: parametric ``perception.detector_*`` keys.
DETECTOR_NOISE_SOURCES: tuple[str, ...] = ("replay", "calibrated", "keys")
#: The keys of the parametric detector-noise model (``perception.detector_noise=keys``).
DETECTOR_NOISE_KEYS: tuple[str, ...] = (
    "detector_jitter_px", "detector_jitter_size_fraction", "detector_swap_probability",
    "detector_outlier_probability", "detector_dropout_probability", "detector_occluded_dropout",
)  # fmt: skip
#: How the ``full`` mode's keypoint detector cuts its crop: turned with the diver's roll, so
#: that he is seen level (:mod:`diverfollow.perception.crop_orientation`), or always upright.
CROP_ORIENTATIONS: tuple[str, ...] = ("roll", "upright")
#: Whether the ``full`` mode's heatmap detector (the one it builds from weights) also runs on the mirrored crop
#: and averages the two: +0.9 PCK points in follow views, +1.6 over every view, twice the network's time, no
#: measured closed-loop gain (docs/benchmarks.md, 2026-12-24).
DETECTOR_FLIP_TESTS: tuple[str, ...] = ("off", "on")
#: Whether the learned modes (``synthetic`` and ``full``) check each fresh pose before the filter takes it (the
#: lifter's scale correction and the pose's reprojection onto the detections:
#: :meth:`~diverfollow.perception.pipeline.PerceptionPipeline.push`), or take every PnP pose (the paper's stack).
POSE_CHECKS: tuple[str, ...] = ("on", "off")


@dataclass(frozen=True)
class PerceptionConfig:
    """The perception stack's settings: the synthetic mode's detector-noise model, the shape, the crop, the filter."""

    detector_noise: str = _field(
        "replay", "synthetic mode's detector noise: replay (the shipped detector's recorded 2D errors, whole "
        "frames of a like view and posture, perception/weights/detector_error_bank.npz), calibrated (a parametric "
        "model fitted to them, perception/weights/detector_noise.json) or keys (the parametric "
        "perception.detector_* keys)",
        choices=DETECTOR_NOISE_SOURCES,
    )
    detector_jitter_px: float = _field(1.0, "keys model: detector jitter floor, std per axis (px)", (0.0, 20.0))
    detector_jitter_size_fraction: float = _field(
        0.04, "keys model: detector jitter growing with the diver's image size: std per px of mean limb length",
        (0.0, 0.5),
    )
    detector_swap_probability: float = _field(
        0.01, "keys model: chance per frame that left and right are swapped", (0.0, 1.0)
    )
    detector_outlier_probability: float = _field(
        0.005, "keys model: chance per joint and frame of a gross outlier", (0.0, 1.0)
    )
    detector_dropout_probability: float = _field(
        0.01, "keys model: chance per joint and frame that it is not found", (0.0, 1.0)
    )
    detector_occluded_dropout: float = _field(
        0.25, "keys model: chance per frame that an occluded joint is not found", (0.0, 1.0)
    )
    scale_correction: str = _field(
        "limbs", "scale of the lifted pose: limbs (the diver's limb lengths, paper eqs 4–5) or none (the lifter's)",
        choices=SCALE_CORRECTIONS,
    )
    shape_refinement: str = _field(
        "bones", "fit the placed lifted shape to the diver's bone lengths and the detected 2D and take its pose: "
        "bones (beyond the paper; the default since it measured better closed loop), or none (the paper's stack)",
        choices=SHAPE_REFINEMENTS,
    )
    bone_bias_correction: str = _field(
        "model", "move the detections back by the detector's calibrated bias along the bones before the stack: "
        "model (synthetic: its detector-noise model's; full: the shipped calibration, for the shipped detector "
        "only) or none (the paper's stack takes the detections as they are)",
        choices=BONE_BIAS_CORRECTIONS,
    )
    crop_orientation: str = _field(
        "roll", "full mode: the detector's crop turns with the diver's roll (roll) or stays upright (upright)",
        choices=CROP_ORIENTATIONS,
    )
    detector_flip_test: str = _field(
        "off", "full mode: the detector it builds from weights also reads the mirrored crop and averages the two "
        "(on: +0.9 PCK points in follow views, no measured closed-loop gain, +7 ms a frame on 2 cores), or not "
        "(off); a ready detector passed to the mode keeps its own setting",
        choices=DETECTOR_FLIP_TESTS,
    )
    pose_checks: str = _field(
        "on", "synthetic and full modes: a fresh pose the lifter's scale correction or the detections do not bear "
        "out gives no measurement (on), or every PnP pose reaches the filter, as in the paper (off)",
        choices=POSE_CHECKS,
    )
    filter_accel_psd: float = _field(
        0.1, "Kalman filter: spectral density of the diver's acceleration (m²/s³)", (1e-4, 100.0)
    )
    filter_max_coast_s: float = _field(2.0, "Kalman filter: prediction without measurements before invalid (s)",
                                       (0.1, 30.0))  # fmt: skip
    filter_coast_decay_s: float = _field(
        0.5, "Kalman filter: time constant of the velocity's and angular rate's decay while coasting (s; 0: none)",
        (0.0, 30.0),
    )
    filter_depth_noise_per_m: float = _field(
        0.06, "Kalman filter: depth (z) measurement noise std per metre of depth (m/m)", (0.005, 0.5)
    )
    filter_gate_probability: float = _field(
        0.999, "Kalman filter: chi-square probability of the measurement gate (1 disables it)", (0.9, 1.0)
    )


@dataclass(frozen=True)
class FaultsConfig:
    """Injected faults of the camera, the perception's timing and the vehicle; all off by default."""

    latency_s: float = _field(
        0.0, "age of the estimate the policy receives: the perception's processing delay (s)", (0.0, 1.0)
    )
    frame_drop_probability: float = _field(0.0, "chance per camera frame that it does not arrive", (0.0, 1.0))
    blackout_every_s: float = _field(
        0.0, "mean time between the onsets of camera blackouts (s; exponential gaps; 0 never)", (0.0, 3600.0)
    )
    blackout_s: float = _field(0.0, "length of one camera blackout, black or saturated frames (s)", (0.0, 60.0))
    failed_thruster: int = _field(
        -1, "thruster that produces no thrust, unknown to the allocation (-1 none, 0-7)",
        (-1, len(THRUSTER_POSITIONS_M) - 1),
    )
    current_gust_mps: float = _field(
        0.0, "peak speed of random current gusts on top of the mean current (m/s)", (0.0, 1.5)
    )


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    diver: DiverConfig = DiverConfig()
    camera: CameraConfig = CameraConfig()
    water: WaterConfig = WaterConfig()
    current: CurrentConfig = CurrentConfig()
    follow: FollowConfig = FollowConfig()
    station: StationConfig = StationConfig()
    episode: EpisodeConfig = EpisodeConfig()
    perception: PerceptionConfig = PerceptionConfig()
    faults: FaultsConfig = FaultsConfig()

    def __post_init__(self) -> None:
        _check_consistency(self)

    @property
    def substeps(self) -> int:
        return int(round(self.episode.physics_hz / self.episode.control_hz))

    @property
    def max_episode_steps(self) -> int:
        return int(math.ceil(self.episode.duration_s * self.episode.control_hz - 1e-9))

    def get(self, key: str) -> Any:
        section, leaf = _split_key(key)
        return getattr(getattr(self, section), leaf)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SECTIONS: dict[str, type] = {
    "diver": DiverConfig,
    "camera": CameraConfig,
    "water": WaterConfig,
    "current": CurrentConfig,
    "follow": FollowConfig,
    "station": StationConfig,
    "episode": EpisodeConfig,
    "perception": PerceptionConfig,
    "faults": FaultsConfig,
}


def all_keys() -> list[str]:
    """Every dotted key a scenario accepts."""
    return [f"{s}.{f.name}" for s, cls in _SECTIONS.items() for f in dataclasses.fields(cls)]


def describe_keys() -> str:
    """One line per key: name, default, allowed values and meaning (for ``--help``)."""
    lines = []
    for section, cls in _SECTIONS.items():
        for f in dataclasses.fields(cls):
            lines.append(f"  {section}.{f.name} = {f.default!r}  {_allowed(f)}  {f.metadata['doc']}")
    return "\n".join(lines)


def _split_key(key: str) -> tuple[str, str]:
    section, _, leaf = key.partition(".")
    cls = _SECTIONS.get(section)
    if cls is None or leaf not in {f.name for f in dataclasses.fields(cls)}:
        raise KeyError(f"unknown scenario key {key!r}; known keys: {', '.join(all_keys())}")
    return section, leaf


def _allowed(f: dataclasses.Field) -> str:
    if f.metadata["choices"]:
        return "one of {" + ", ".join(map(str, f.metadata["choices"])) + "}"
    lo, hi = f.metadata["bounds"]
    return f"in [{lo:g}, {hi:g}]"


def _coerce(key: str, f: dataclasses.Field, value: Any) -> Any:
    """Convert ``value`` (a Python value or a CLI string) to the field's type and check it."""
    kind = type(f.default)
    try:
        if kind is tuple:
            items = value.split(",") if isinstance(value, str) else list(value)
            coerced: Any = tuple(str(v).strip() for v in items if str(v).strip())
            bad = [v for v in coerced if v not in f.metadata["choices"]]
            if bad or not coerced:
                raise ValueError
            return coerced
        if kind is str:
            if not isinstance(value, str) or value not in f.metadata["choices"]:
                raise ValueError
            return value
        if kind is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise ValueError
            coerced = int(value)
        else:
            if isinstance(value, bool):
                raise ValueError
            coerced = float(value)
            if not math.isfinite(coerced):
                raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be {kind.__name__} {_allowed(f)}, got {value!r}") from None
    lo, hi = f.metadata["bounds"]
    if not lo <= coerced <= hi:
        raise ValueError(f"{key} must be {_allowed(f)}, got {value!r}")
    return coerced


def check_value(key: str, value: Any) -> Any:
    """``value`` for the scenario key ``key`` in the key's own type, checked against its bounds or choices.

    The key alone: whether it is consistent with the other keys (e.g. a blackout length with
    its spacing) is checked when a whole scenario is made. KeyError for an unknown key,
    ValueError naming the key, the value and what is allowed.
    """
    section, leaf = _split_key(key)
    f = next(f for f in dataclasses.fields(_SECTIONS[section]) if f.name == leaf)
    return _coerce(key, f, value)


def with_overrides(scenario: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """A copy of ``scenario`` with dotted-key overrides applied and validated."""
    sections = {name: getattr(scenario, name) for name in _SECTIONS}
    for key, value in overrides.items():
        section, leaf = _split_key(key)
        sections[section] = dataclasses.replace(sections[section], **{leaf: check_value(key, value)})
    return dataclasses.replace(scenario, **sections)


def parse_set_args(pairs: Sequence[str]) -> dict[str, str]:
    """Parse CLI ``key=value`` strings (values stay strings; :func:`with_overrides` converts)."""
    out: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects key=value, got {pair!r}")
        out[key.strip()] = value.strip()
    return out


def _check_consistency(s: Scenario) -> None:
    if s.diver.depth_max_m - s.diver.depth_min_m < MIN_DEPTH_SPAN_M:
        raise ValueError(
            f"diver.depth_max_m ({s.diver.depth_max_m:g}) must be at least {MIN_DEPTH_SPAN_M:g} m deeper than "
            f"diver.depth_min_m ({s.diver.depth_min_m:g}): the diver keeps inside that range by steering"
        )
    if s.diver.depth_max_m + 3.0 > s.water.seafloor_depth_m:
        raise ValueError(
            f"water.seafloor_depth_m ({s.water.seafloor_depth_m:g}) must be at least 3 m below "
            f"diver.depth_max_m ({s.diver.depth_max_m:g})"
        )
    ratio = s.episode.physics_hz / s.episode.control_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(
            f"episode.physics_hz ({s.episode.physics_hz:g}) must be a whole multiple of "
            f"episode.control_hz ({s.episode.control_hz:g})"
        )
    ratio = s.episode.control_hz / s.camera.rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(
            f"camera.rate_hz ({s.camera.rate_hz:g}) must divide episode.control_hz ({s.episode.control_hz:g})"
        )
    if abs(s.station.vertical_offset_m) >= s.station.distance_m:
        raise ValueError(
            f"station.vertical_offset_m ({s.station.vertical_offset_m:g}) must be smaller in size than "
            f"station.distance_m ({s.station.distance_m:g}): the offset is one leg of the distance"
        )
    if s.perception.detector_noise != "keys":
        defaults = PerceptionConfig()
        changed = [f"perception.{k}={getattr(s.perception, k)!r}" for k in DETECTOR_NOISE_KEYS
                   if getattr(s.perception, k) != getattr(defaults, k)]  # fmt: skip
        if changed:
            raise ValueError(
                f"{', '.join(changed)} set the parametric detector-noise model, which perception.detector_noise="
                f"{s.perception.detector_noise!r} does not use; set perception.detector_noise=keys as well"
            )
    faults = s.faults
    if (faults.blackout_s > 0.0) != (faults.blackout_every_s > 0.0):
        raise ValueError(
            f"faults.blackout_s ({faults.blackout_s:g}) and faults.blackout_every_s ({faults.blackout_every_s:g}) "
            "must both be 0 (no blackouts) or both be positive"
        )
    if faults.blackout_s > 0.0 and faults.blackout_every_s <= faults.blackout_s:
        raise ValueError(
            f"faults.blackout_every_s ({faults.blackout_every_s:g}), the mean time from one blackout's onset to "
            f"the next, must be longer than faults.blackout_s ({faults.blackout_s:g})"
        )


#: The paper's range bands (Wang et al. 2026, §4), (low, high) in metres of the true
#: camera-to-diver range ‖t‖: close 2.64–3.50 m, medium 4.48–6.03 m, long 10.07–11.48 m.
#: Each preset keeps the standoff at the centre of its band; the perception metrics bin by them.
RANGE_BANDS_M: dict[str, tuple[float, float]] = {
    "close": (2.643, 3.499),
    "medium": (4.484, 6.029),
    "long": (10.070, 11.477),
}

_PRESET_OVERRIDES: dict[str, dict[str, Any]] = {
    "default": {},
    "close": {"follow.standoff_m": 3.07},
    "medium": {"follow.standoff_m": 5.26},
    "long": {"follow.standoff_m": 10.77, "water.jerlov_type": "I", "follow.lost_timeout_s": 8.0},
    "turbid": {"follow.standoff_m": 3.0, "water.jerlov_type": "3C", "water.turbidity": 0.5,
               "water.light_level": 0.5, "water.blur_sigma_px": 1.0, "water.marine_snow": 1.0,
               "water.noise_std": 0.03},
    "current": {"current.speed_mps": 0.4, "current.variation_mps": 0.15, "current.variation_period_s": 45.0},
    # StationKeep-v0's reference: a light tidal flow (its diver's behaviours are station.behaviours in any preset).
    "station": {"current.speed_mps": 0.15, "current.variation_mps": 0.05, "current.variation_period_s": 60.0},
}
PRESET_NAMES: tuple[str, ...] = tuple(_PRESET_OVERRIDES)


def parse_scenario_names(text: str, flag: str = "--scenario") -> list[str]:
    """Comma-separated preset names (``"close,medium,long"``), each a preset, none twice; ValueError otherwise."""
    names = [name.strip() for name in text.split(",")]
    for name in names:
        if name not in PRESET_NAMES:
            raise ValueError(f"{flag} must be presets from {{{', '.join(PRESET_NAMES)}}}, got {name!r}")
    if len(set(names)) != len(names):
        raise ValueError(f"{flag} names a preset twice: {text!r}")
    return names


def make_scenario(name: str = "default", overrides: Mapping[str, Any] | None = None) -> Scenario:
    """The named preset with ``overrides`` (dotted keys) applied."""
    if name not in _PRESET_OVERRIDES:
        raise ValueError(f"scenario must be one of {{{', '.join(PRESET_NAMES)}}}, got {name!r}")
    preset = with_overrides(Scenario(name=name), _PRESET_OVERRIDES[name])
    return with_overrides(preset, overrides or {})
