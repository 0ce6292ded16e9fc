"""Randomised scenes for the 2D detector's training frames: what is drawn, and from which ranges.

One :class:`SceneDraw` fixes everything one frame shows: the diver's behaviour and how long
its motion ran, its body size and suit, its attitude beyond the motion library's, where its
Spine joint lies in the image and how far, the AUV's attitude, and the water. Every value
comes from the scenario configuration's own bounds (``diverfollow.config``: the same
ranges ``--set`` accepts), except the few geometric ranges named below, which the scenario
does not have because the env flies the AUV instead of placing it.

Distributions (all from one ``numpy.random.Generator``):

- behaviour: uniform over :data:`~diverfollow.world.motion.BEHAVIOURS` (the motion then
  runs that behaviour alone, for a uniform time in [0, :data:`MAX_MOTION_S`]), so that
  rare behaviours are as frequent as swimming; cruise speed uniform in ``diver.speed_mps``'s bounds;
- body height uniform in ``diver.height_m``'s bounds, proportion variation uniform in
  ``diver.height_variation``'s; suit colour and Jerlov water type uniform over their choices;
- range: log-uniform in [range_min_m, range_max_m], so that each octave of apparent size
  is as frequent as the next;
- Spine pixel: uniform over the image grown by :data:`OUTSIDE_MARGIN` of its size on every
  side, so the diver is often cut by an edge;
- extra diver attitude: yaw uniform in [−180°, 180°), pitch and roll uniform in
  ±:data:`EXTRA_TILT_DEG`, applied about the Spine joint in the world frame on top of the
  motion library's attitude (prone, upright, head-down, rolling, banking);
- AUV attitude: yaw uniform in [−180°, 180°), pitch uniform in ``camera.mount_pitch_deg``'s
  bounds (the camera looking up or down at the diver), roll uniform in ±:data:`AUV_ROLL_DEG`;
- water: turbidity, sensor noise, blur and marine snow as lo + (hi − lo)·u² (u uniform in
  [0, 1]: the full allowed range, half the frames in its mildest quarter); light level
  hi − (hi − lo)·u² (dim light is the severe end); vignetting uniform;
- diver depth uniform in [diver.depth_min_m, diver.depth_max_m] of the default scenario,
  moved as needed to keep the camera between 1 m below the surface and 1 m above the seafloor.

Follow views (``SceneLimits.follow_share``, 0 by default): that share of the frames shows
what a following vehicle sees, the diver from behind. Such a frame redraws, from
``choice_rng`` after everything above, the diver's extra yaw as its heading relative to the
camera's line of sight (uniform in ±:data:`FOLLOW_YAW_DEG`; 0: swimming straight away), its
extra pitch and roll in ±:data:`FOLLOW_TILT_DEG`, and the Spine pixel over the central
:data:`FOLLOW_IMAGE_SHARE` of the image (a tracking vehicle keeps the diver near the centre);
the rest is drawn as above. Uniform draws put only about a quarter of the views within 45°
of behind, and few of them along the swimming direction, which is the view the follow
scenarios show for whole episodes.

Held-out sets (:class:`SceneLimits`): a dataset may fix the water to a scenario preset's
``water`` section (``medium``: nominal water, ``turbid``) and restrict the suits, the
behaviours and the body heights it draws, so that a training set can leave out what a
held-out set shows. A limit never moves the other fields' draws: every value is still drawn
from the scene stream in the same order (a fixed water still draws its seven values and
discards them; a height range is the same one uniform draw between other bounds), and a
restricted suit or behaviour is drawn from its own stream (``choice_rng``), uniform over the
allowed names. So frame i depends on (seed, limits, i) alone, and without limits every
frame is the one drawn before limits existed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from diverfollow.camera import CameraIntrinsics, normalise_pixels
from diverfollow.config import (
    JERLOV_TYPE_NAMES,
    PRESET_NAMES,
    SUIT_COLOURS,
    CameraConfig,
    DiverConfig,
    Scenario,
    WaterConfig,
    make_scenario,
)
from diverfollow.world.motion import BEHAVIOURS, SPEED_RANGE_MPS

#: The longest time (s) the motion library runs before a frame is taken.
MAX_MOTION_S = 20.0
#: Share of the image width and height by which the Spine pixel may lie outside each edge.
OUTSIDE_MARGIN = 0.15
#: Largest extra pitch and roll (deg) of the diver about its Spine joint.
EXTRA_TILT_DEG = 45.0
#: Largest roll (deg) of the AUV (a vehicle trimmed level, disturbed by waves and turns).
AUV_ROLL_DEG = 10.0
#: Camera depth limits (m) below the surface and above the seafloor.
CAMERA_CLEARANCE_M = 1.0
#: Largest heading (deg) of the diver relative to the camera's line of sight in a follow view.
FOLLOW_YAW_DEG = 40.0
#: Largest extra pitch and roll (deg) of the diver in a follow view.
FOLLOW_TILT_DEG = 15.0
#: Share of the image width and height, centred, over which a follow view's Spine pixel is drawn.
FOLLOW_IMAGE_SHARE = 0.7

#: Names of the categorical fields, in the order their integer codes index.
CATEGORIES: dict[str, tuple[str, ...]] = {
    "behaviour": BEHAVIOURS,
    "suit_colour": tuple(SUIT_COLOURS),
    "jerlov_type": JERLOV_TYPE_NAMES,
}


def config_bounds(section: type, name: str) -> tuple[float, float]:
    """The (low, high) bounds that ``diverfollow.config`` allows for the field ``name`` of ``section``."""
    for f in dataclasses.fields(section):
        if f.name == name and f.metadata.get("bounds") is not None:
            low, high = f.metadata["bounds"]
            return float(low), float(high)
    raise KeyError(f"{section.__name__} has no bounded field {name!r}")


#: ``SceneLimits.water`` that draws every water type and degradation (the default).
RANDOM_WATER = "random"
#: The water keys a scene draws (``WaterConfig`` fields; the seafloor is the scenario's).
DRAWN_WATER_KEYS = (
    "jerlov_type",
    "turbidity",
    "light_level",
    "noise_std",
    "blur_sigma_px",
    "marine_snow",
    "vignetting",
)


@dataclass(frozen=True)
class SceneLimits:
    """What a dataset's scenes may show: the default draws everything the scenarios allow.

    Attributes:
        water: ``"random"`` (every water type and degradation, drawn per frame) or a scenario
            preset's name, whose ``water`` section every frame then shows (``medium``: the
            nominal water, ``turbid``).
        suits: the suit colours to draw from (names of ``SUIT_COLOURS``); empty: all.
        behaviours: the behaviours to draw from (names of ``BEHAVIOURS``); empty: all.
        height_range_m: (low, high) body heights to draw from (m), inside ``diver.height_m``'s
            bounds; ``None``: those bounds.
        follow_share: the share of frames drawn as follow views (module docstring), in [0, 1].

    Raises:
        ValueError: a value outside its choices or bounds, named as the CLI flag.
    """

    water: str = RANDOM_WATER
    suits: tuple[str, ...] = ()
    behaviours: tuple[str, ...] = ()
    height_range_m: tuple[float, float] | None = None
    follow_share: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.follow_share, (int, float)) and 0.0 <= self.follow_share <= 1.0):
            raise ValueError(f"--follow-share must be a number in [0, 1], got {self.follow_share!r}")
        if self.water != RANDOM_WATER and self.water not in PRESET_NAMES:
            raise ValueError(
                f"--water must be {RANDOM_WATER} or a scenario preset from {{{', '.join(PRESET_NAMES)}}}, "
                f"got {self.water!r}"
            )
        for flag, names, choices in (("--suits", self.suits, tuple(SUIT_COLOURS)),
                                     ("--behaviours", self.behaviours, BEHAVIOURS)):  # fmt: skip
            unknown = [name for name in names if name not in choices]
            if unknown:
                raise ValueError(f"{flag} must be names from {{{', '.join(choices)}}}, got {unknown[0]!r}")
            if len(set(names)) != len(names):
                raise ValueError(f"{flag} names one twice: {','.join(names)!r}")
        if self.height_range_m is not None:
            low, high = self.height_range_m
            bound_low, bound_high = config_bounds(DiverConfig, "height_m")
            if not (math.isfinite(low) and math.isfinite(high) and bound_low <= low < high <= bound_high):
                raise ValueError(
                    f"--height-range must be lo:hi with {bound_low:g} <= lo < hi <= {bound_high:g} m "
                    f"(diver.height_m), got {low:g}:{high:g}"
                )

    @classmethod
    def parse(
        cls, water: str, suits: str, behaviours: str, height_range: str, follow_share: float = 0.0
    ) -> SceneLimits:
        """The limits from the CLI's text: comma-separated names ("" for all) and ``lo:hi`` ("" for all)."""
        heights: tuple[float, float] | None = None
        if height_range:
            parts = height_range.split(":")
            try:
                if len(parts) != 2:
                    raise ValueError
                heights = (float(parts[0]), float(parts[1]))
            except ValueError:
                raise ValueError(
                    f"--height-range must be lo:hi in metres (e.g. 1.6:1.8), got {height_range!r}"
                ) from None
        return cls(water, _names(suits), _names(behaviours), heights, follow_share)

    def water_config(self) -> WaterConfig | None:
        """The fixed water section (the preset's), or ``None`` when the water is drawn."""
        return None if self.water == RANDOM_WATER else make_scenario(self.water).water



#: The scene limits' names: the dataset spec and manifest fields that say what a dataset may show.
SCENE_LIMIT_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(SceneLimits))


def _names(text: str) -> tuple[str, ...]:
    return tuple(name.strip() for name in text.split(",")) if text.strip() else ()


@dataclass(frozen=True)
class SceneDraw:
    """Everything one training frame shows (SI units; angles in degrees, as drawn).

    Attributes:
        behaviour: the motion library's behaviour the diver runs (one of ``BEHAVIOURS``).
        motion_time_s: how long the motion ran from its start before the frame (s).
        speed_mps: the motion's cruise speed (m/s).
        height_m: the diver's nominal body height (m); its proportions then vary by
            ``height_variation`` (relative std) as in the env.
        height_variation: relative std of each body proportion.
        suit_colour: wetsuit colour (a key of ``SUIT_COLOURS``).
        range_m: camera-to-Spine distance ‖t‖ (m), camera frame.
        spine_u_px, spine_v_px: where the Spine joint projects (px, OpenCV convention; may
            lie outside the image).
        extra_yaw_deg, extra_pitch_deg, extra_roll_deg: the diver's rotation about its Spine
            joint, R = Rz(yaw)·Ry(pitch)·Rx(roll) in the world frame, after the motion. In a
            follow view the yaw is instead the diver's heading relative to the camera's line of
            sight (the renderer turns the diver to it).
        auv_yaw_deg, auv_pitch_deg, auv_roll_deg: the AUV's attitude, R_world_body =
            Rz(yaw)·Ry(pitch)·Rx(roll) (body x forward, y left, z up; pitch > 0 nose down).
        diver_depth_m: depth of the Spine joint below the surface (m).
        jerlov_type, turbidity, light_level, noise_std, blur_sigma_px, marine_snow, vignetting:
            the water and camera effects, as the scenario keys ``water.*`` of the same names.
        follow_view: a follow view (module docstring): the diver seen from behind.
    """

    behaviour: str
    motion_time_s: float
    speed_mps: float
    height_m: float
    height_variation: float
    suit_colour: str
    range_m: float
    spine_u_px: float
    spine_v_px: float
    extra_yaw_deg: float
    extra_pitch_deg: float
    extra_roll_deg: float
    auv_yaw_deg: float
    auv_pitch_deg: float
    auv_roll_deg: float
    diver_depth_m: float
    jerlov_type: str
    turbidity: float
    light_level: float
    noise_std: float
    blur_sigma_px: float
    marine_snow: float
    vignetting: float
    follow_view: bool = False

    def water(self, base: WaterConfig) -> WaterConfig:
        """``base`` with this draw's water keys (validated by the scenario config)."""
        return dataclasses.replace(
            base, jerlov_type=self.jerlov_type, turbidity=self.turbidity, light_level=self.light_level,
            noise_std=self.noise_std, blur_sigma_px=self.blur_sigma_px, marine_snow=self.marine_snow,
            vignetting=self.vignetting,
        )  # fmt: skip

    def codes(self) -> dict[str, float | int]:
        """Every field as a number: categorical fields as their index in :data:`CATEGORIES`."""
        values: dict[str, float | int] = {}
        for f in dataclasses.fields(self):
            value: Any = getattr(self, f.name)
            values[f.name] = CATEGORIES[f.name].index(value) if f.name in CATEGORIES else float(value)
        return values


def _mild_to_severe(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    low, high = bounds
    return low + (high - low) * float(rng.random()) ** 2


def _choose(
    rng: np.random.Generator, choice_rng: np.random.Generator | None, names: tuple[str, ...], allowed: tuple[str, ...]
) -> str:
    """A name uniform over ``names`` from ``rng``; with ``allowed``, that draw is made and discarded and the name
    is drawn uniform over ``allowed`` from ``choice_rng`` instead (so ``rng``'s later draws do not move)."""
    drawn = names[int(rng.integers(len(names)))]
    if not allowed:
        return drawn
    if choice_rng is None:
        raise ValueError("draw_scene: restricted suits or behaviours need a choice_rng")
    return allowed[int(choice_rng.integers(len(allowed)))]


def draw_scene(
    rng: np.random.Generator, intrinsics: CameraIntrinsics, range_m: tuple[float, float], scenario: Scenario,
    limits: SceneLimits = SceneLimits(), choice_rng: np.random.Generator | None = None,
) -> SceneDraw:  # fmt: skip
    """Draw one frame's scene (see the module docstring for every distribution).

    ``range_m`` is the (min, max) camera-to-Spine range (m); ``scenario`` gives the diver's
    depth range and the seafloor (the other ranges are the config's bounds, not its values).
    ``limits`` restricts the draws (module docstring); restricted suits or behaviours and
    follow views are drawn from ``choice_rng``, which must then be given.
    """
    near, far = range_m
    width, height = intrinsics.width, intrinsics.height
    u = rng.uniform(-OUTSIDE_MARGIN * width - 0.5, (1.0 + OUTSIDE_MARGIN) * width - 0.5)
    v = rng.uniform(-OUTSIDE_MARGIN * height - 0.5, (1.0 + OUTSIDE_MARGIN) * height - 0.5)
    pitch_low, pitch_high = config_bounds(CameraConfig, "mount_pitch_deg")
    heights = limits.height_range_m or config_bounds(DiverConfig, "height_m")
    draw = SceneDraw(
        behaviour=_choose(rng, choice_rng, BEHAVIOURS, limits.behaviours),
        motion_time_s=float(rng.uniform(0.0, MAX_MOTION_S)),
        speed_mps=float(rng.uniform(*SPEED_RANGE_MPS)),
        height_m=float(rng.uniform(*heights)),
        height_variation=float(rng.uniform(*config_bounds(DiverConfig, "height_variation"))),
        suit_colour=_choose(rng, choice_rng, CATEGORIES["suit_colour"], limits.suits),
        range_m=float(math.exp(rng.uniform(math.log(near), math.log(far)))),
        spine_u_px=float(u),
        spine_v_px=float(v),
        extra_yaw_deg=float(rng.uniform(-180.0, 180.0)),
        extra_pitch_deg=float(rng.uniform(-EXTRA_TILT_DEG, EXTRA_TILT_DEG)),
        extra_roll_deg=float(rng.uniform(-EXTRA_TILT_DEG, EXTRA_TILT_DEG)),
        auv_yaw_deg=float(rng.uniform(-180.0, 180.0)),
        auv_pitch_deg=float(rng.uniform(pitch_low, pitch_high)),
        auv_roll_deg=float(rng.uniform(-AUV_ROLL_DEG, AUV_ROLL_DEG)),
        diver_depth_m=float(rng.uniform(scenario.diver.depth_min_m, scenario.diver.depth_max_m)),
        jerlov_type=JERLOV_TYPE_NAMES[int(rng.integers(len(JERLOV_TYPE_NAMES)))],
        turbidity=_mild_to_severe(rng, config_bounds(WaterConfig, "turbidity")),
        light_level=float(sum(config_bounds(WaterConfig, "light_level")))
        - _mild_to_severe(rng, config_bounds(WaterConfig, "light_level")),
        noise_std=_mild_to_severe(rng, config_bounds(WaterConfig, "noise_std")),
        blur_sigma_px=_mild_to_severe(rng, config_bounds(WaterConfig, "blur_sigma_px")),
        marine_snow=_mild_to_severe(rng, config_bounds(WaterConfig, "marine_snow")),
        vignetting=float(rng.uniform(*config_bounds(WaterConfig, "vignetting"))),
    )
    fixed = limits.water_config()
    if fixed is not None:
        draw = dataclasses.replace(draw, **{key: getattr(fixed, key) for key in DRAWN_WATER_KEYS})
    if limits.follow_share > 0.0:
        if choice_rng is None:
            raise ValueError("draw_scene: follow views need a choice_rng")
        if choice_rng.random() < limits.follow_share:
            draw = _follow_view(draw, choice_rng, width, height)
    return draw


def _follow_view(draw: SceneDraw, rng: np.random.Generator, width: int, height: int) -> SceneDraw:
    """``draw`` made a follow view: heading, tilt and Spine pixel redrawn from ``rng`` (module docstring)."""
    margin = 0.5 * (1.0 - FOLLOW_IMAGE_SHARE)
    return dataclasses.replace(
        draw,
        follow_view=True,
        extra_yaw_deg=float(rng.uniform(-FOLLOW_YAW_DEG, FOLLOW_YAW_DEG)),
        extra_pitch_deg=float(rng.uniform(-FOLLOW_TILT_DEG, FOLLOW_TILT_DEG)),
        extra_roll_deg=float(rng.uniform(-FOLLOW_TILT_DEG, FOLLOW_TILT_DEG)),
        spine_u_px=float(rng.uniform(margin * width - 0.5, (1.0 - margin) * width - 0.5)),
        spine_v_px=float(rng.uniform(margin * height - 0.5, (1.0 - margin) * height - 0.5)),
    )


def spine_in_camera(draw: SceneDraw, intrinsics: CameraIntrinsics) -> np.ndarray:
    """The Spine joint's position (3,) in the camera frame (m, OpenCV axes) that ``draw`` asks for."""
    ray = np.append(normalise_pixels([draw.spine_u_px, draw.spine_v_px], intrinsics), 1.0)
    return draw.range_m * ray / np.linalg.norm(ray)
