"""Procedural, seeded diver motion: smooth random swimming paths and behaviours.

The diver's root (pelvis) moves kinematically: its position integrates its velocity, and
its world orientation is

    R_world_diver = Rz(ψ) · Ry(β − γ) · Rz(φ + bank)

in the diver frame of :mod:`diverfollow.world.diver` (x chest, y left, z feet → head),
with ψ the heading (about world z), γ the path's climb angle (positive up), β the body's
attitude (0 upright, π/2 prone and horizontal, π head-down), φ the roll about the diver's
own long axis and bank = −1.2 s · ψ̇ · sin(β − γ), which lowers the inside shoulder in a
turn. Swimming prone, the diver travels head-first along
x_T = (cos γ cos ψ, cos γ sin ψ, sin γ) at its speed.

Behaviours (each a :class:`BehaviourSpec` of :data:`BEHAVIOUR_SPECS`: its posture, speed,
path, rhythms and the ranges its random targets are drawn from; :data:`BEHAVIOURS` are the
swimming diver's, the default of ``diver.behaviours``, and :data:`STATION_BEHAVIOURS` those of
a diver who hovers or works in place, StationKeep-v0's) follow one another at random (or
as a behaviour's ``then`` says), each for a gamma-distributed time of mean
``MotionConfig.mean_behaviour_duration_s``; postures blend over :data:`BLEND_S` with a
smoothstep, while speed, turn rate, climb angle and roll rate
follow first-order lags, so no coordinate jumps. Every random draw is made at a
behaviour or wander event from the Generator given to :class:`DiverMotion`: the same seed
gives the same qpos sequence bit for bit.

Figures (DESIGN.md): cruise 0.2–0.5 m/s, sprint near 1 m/s; flutter kick 0.5–1 Hz from the
hips with knee flexion, legs in antiphase; near-horizontal trimmed body; turns bank and
pitch the torso.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from diverfollow.geometry import wrap_angle
from diverfollow.world.diver import HINGE_NAMES, ROOT_NQ, DiverKinematics

#: Shortest posture blend (s): a smoothstep from the old posture to the new one. Larger
#: changes take longer, so that no hinge averages more than 1.5 rad/s over the blend, and
#: the whole body pitches (attitude β) at no more than 0.8 rad/s on average.
BLEND_S = 1.2
_BLEND_MAX_HINGE_RATE = 1.5
_BLEND_MAX_ATTITUDE_RATE = 0.8
#: Time constants (s) of the first-order lags.
_TAU_ACCEL_S = 1.5
_TAU_GLIDE_S = 2.5
_TAU_TURN_S = 1.0
_TAU_CLIMB_S = 1.5
_TAU_ROLL_S = 0.5
#: Each swimming bout's speed is drawn uniformly within this factor of the cruise speed.
_MAX_SPEED_FACTOR = 1.15
#: Speed against which the kick frequency scales: f = f_cruise · sqrt(v / 0.35 m/s), clipped.
_KICK_REFERENCE_SPEED_MPS = 0.35
_KICK_FREQ_SCALE = (0.75, 1.35)
#: Oscillation amplitudes (rad) and frequencies (Hz).
_KICK_HIP = math.radians(14.0)
_KICK_KNEE = math.radians(25.0)
_KICK_ANKLE = math.radians(10.0)
_SCULL_ANKLE = math.radians(10.0)
_SCULL_HZ = 0.4
_WAVE_AMPLITUDE = math.radians(22.0)
_WAVE_HZ = 1.0
_BOB_M = 0.03
_BOB_HZ = 0.22  # breathing, about 13 breaths a minute
#: Bank angle (rad) per turn rate (rad/s), and the torso's bend, twist and arch into a turn;
#: the turning posture saturates at :data:`_TURN_POSE_MAX_RPS` (about 24° of bank).
_TURN_POSE_MAX_RPS = math.radians(20.0)
_BANK_GAIN_S = 1.2
_TURN_BEND_GAIN_S = 0.5
_TURN_TWIST_GAIN_S = 0.4
_TURN_ARCH_GAIN_S = 0.3
_NECK_TURN_GAIN_S = 1.0
#: Roll recovery: proportional gain (1/s) toward the nearest upright roll, and its rate cap.
_ROLL_RECOVERY_GAIN = 0.8
_ROLL_RECOVERY_MAX_RPS = math.radians(40.0)
#: Depth keeping: the diver steers so that its vertical speed toward a depth limit is at
#: most this gain times its distance (m) to a limit drawn this far inside the range.
_DEPTH_GAIN = 0.25
_DEPTH_MARGIN_M = 0.5
_DEPTH_MIN_SPEED_MPS = 0.1
_MAX_CLIMB = math.radians(40.0)
#: Interval (s) between wander events that redraw the small random turn and climb terms.
_WANDER_INTERVAL_S = (2.0, 5.0)
#: Standard deviation (rad) of the random perturbation of every posture target.
_POSTURE_JITTER = math.radians(3.0)
#: Homing (a bout that swims back to the diver's station): turn rate (1/s) per rad of
#: heading error, the speed's proportional fall (1/s) near the station, and the distance
#: (m) inside which the diver counts as back and stops steering. A homing bout lasts until
#: the diver is back, or at most this long (s) past its drawn duration.
_HOMING_MAX_EXTENSION_S = 30.0
_HOMING_TURN_GAIN = 0.8
_HOMING_SPEED_GAIN = 0.4
_HOME_RADIUS_M = 0.3

_HINGE_INDEX: dict[str, int] = {name.removeprefix("diver_"): i for i, name in enumerate(HINGE_NAMES)}


def _posture(**angles_deg: float) -> np.ndarray:
    """Hinge-angle vector (rad, :data:`HINGE_NAMES` order); ``both_x`` sets ``l_x`` and ``r_x``."""
    q = np.zeros(len(HINGE_NAMES))
    for name, deg in angles_deg.items():
        sides = ("l_", "r_") if name.startswith("both_") else ("",)
        for side in sides:
            q[_HINGE_INDEX[side + name.removeprefix("both_")]] = math.radians(deg)
    return q


def _arm(side: str, **angles_deg: float) -> dict[str, float]:
    return {f"{side}_{joint}": deg for joint, deg in angles_deg.items()}


#: Posture pieces (degrees). Legs and trunk for prone swimming, the frog-kick rest
#: position, upright hanging; arms along the body, folded under the chest, relaxed.
_SWIM_BODY = {"lumbar_flex": -8.0, "neck_flex": -40.0, "both_hip_abd": 5.0, "both_knee": 12.0, "both_ankle": 45.0}
_FROG_BODY = {
    "lumbar_flex": -10.0, "neck_flex": -40.0, "both_hip_abd": 15.0, "both_hip_rot": -20.0, "both_knee": 80.0,
    "both_ankle": 5.0,
}  # fmt: skip
_UPRIGHT_BODY = {"both_hip_flex": 15.0, "both_hip_abd": 6.0, "both_knee": 30.0, "both_ankle": 35.0}
_HEAD_DOWN_BODY = {"lumbar_flex": 5.0, "neck_flex": -45.0, "both_hip_abd": 5.0, "both_knee": 10.0, "both_ankle": 50.0}
_ARMS_ALONG = {"both_shoulder_flex": -5.0, "both_shoulder_abd": 8.0, "both_elbow": 15.0}
_ARMS_FOLDED = {"both_shoulder_flex": 35.0, "both_shoulder_abd": 10.0, "both_shoulder_rot": 65.0, "both_elbow": 105.0}
_ARMS_RELAXED = {"both_shoulder_flex": 20.0, "both_shoulder_abd": 15.0, "both_elbow": 40.0}
_ARMS_REACHING = {"both_shoulder_flex": 60.0, "both_shoulder_abd": 10.0, "both_elbow": 40.0}
_GESTURES: dict[str, dict[str, float]] = {
    "ok": {"shoulder_flex": 60.0, "shoulder_abd": 20.0, "elbow": 105.0, "wrist": -20.0},
    "point": {"shoulder_flex": 85.0, "shoulder_abd": 8.0, "elbow": 8.0},
    "wave": {"shoulder_abd": 85.0, "shoulder_rot": -65.0, "elbow": 95.0},
}
_RELAXED_ARM = {"shoulder_flex": 10.0, "shoulder_abd": 10.0, "elbow": 25.0}
#: The gesture that waves its forearm (about the shoulder's rotation axis, :data:`_WAVE_HZ`).
_WAVING_GESTURE = "wave"
#: Attitude β of a prone, horizontal body (rad).
_PRONE = 0.5 * math.pi


@dataclass(frozen=True)
class BehaviourSpec:
    """One behaviour of the motion library: what a bout of it asks of the diver.

    Angles in degrees and rates in deg/s, as the table is written; shares are of the
    full flutter kick, fin scull, breathing bob or forearm wave (0 none, 1 full).

    Attributes:
        name: the behaviour's name (a value of ``diver.behaviours``).
        body: hinge angles (deg) of the legs and trunk; ``both_x`` sets ``l_x`` and ``r_x``.
        arms: hinge angles (deg) of the arms; None: along the body or folded under the
            chest, at even odds (that coin is tossed for every behaviour).
        weight: relative odds of being chosen next, among the enabled behaviours.
        swims: a flutter-kick swimming bout, at a speed drawn uniformly within
            :data:`_MAX_SPEED_FACTOR` of the cruise speed; otherwise the diver's target
            speed is 0.
        speed_factor: the swimming speed's share of that drawn speed.
        attitude_jitter_deg: standard deviation (deg) of a normal draw added to the prone
            attitude of a swimming bout.
        attitude_deg: (low, high) of a uniform draw of the attitude β (deg: 0 upright, 90
            prone, 180 head-down); None: prone.
        turn_rate_share: (low, high) of a uniform draw of the turn rate as a share of
            ``max_turn_rate_dps``, turning either way at even odds; None: no turn.
        climb_deg: (low, high) of a uniform draw of the climb angle's size (deg); None: level.
        climb_sign: +1 climbs, −1 descends.
        roll_rate_dps: (low, high) of a uniform draw of a steady roll rate's size (deg/s),
            either way at even odds; None: the diver recovers to the nearest upright roll.
        gesture: one arm, either at even odds, makes one of :data:`_GESTURES` (drawn
            evenly) and the other relaxes; overrides ``arms``.
        kick, scull, bob: shares of the flutter kick, fin scull and breathing bob.
        turn_wander_share, turn_wander_dps: standard deviation of the path's wandering
            turn rate, as a share of ``max_turn_rate_dps`` plus a fixed rate (deg/s).
        climb_wander_deg: standard deviation (deg) of the wandering climb angle (clipped at 2σ).
        homing: the bout steers back to the diver's station (where the motion was reset,
            horizontally), its speed falling to 0 there; the bout lasts until the diver is
            back (at most :data:`_HOMING_MAX_EXTENSION_S` past its drawn duration).
        backward: a homing bout back-kicks: the diver keeps facing away from the station and
            swims tail first toward it (turning so that its back points home), slowing while
            its back points elsewhere; otherwise it turns toward the station and swims head first.
        then: the behaviour that follows this one (if enabled), instead of a random draw.
    """

    name: str
    body: Mapping[str, float]
    arms: Mapping[str, float] | None = None
    weight: float = 1.0
    swims: bool = False
    speed_factor: float = 1.0
    attitude_jitter_deg: float = 0.0
    attitude_deg: tuple[float, float] | None = None
    turn_rate_share: tuple[float, float] | None = None
    climb_deg: tuple[float, float] | None = None
    climb_sign: float = 1.0
    roll_rate_dps: tuple[float, float] | None = None
    gesture: bool = False
    kick: float = 0.0
    scull: float = 0.0
    bob: float = 0.0
    turn_wander_share: float = 0.0
    turn_wander_dps: float = 0.0
    climb_wander_deg: float = 0.0
    homing: bool = False
    backward: bool = False
    then: str | None = None


#: Plain swimming, which the other swimming behaviours vary: flutter kick at a cruise-like
#: speed, the prone attitude within a few degrees, a gently wandering path. Divers mostly swim.
_SWIM = BehaviourSpec(
    "swim", body=_SWIM_BODY, weight=4.0, swims=True, kick=1.0, attitude_jitter_deg=3.0, turn_wander_share=0.12,
    climb_wander_deg=4.0,
)  # fmt: skip

#: The behaviour table, in the order of :data:`BEHAVIOURS`.
BEHAVIOUR_SPECS: Mapping[str, BehaviourSpec] = {
    spec.name: spec
    for spec in (
        _SWIM,
        replace(_SWIM, name="turn", weight=2.0, speed_factor=0.85, turn_rate_share=(0.5, 1.0), turn_wander_share=0.05),
        replace(_SWIM, name="climb", weight=1.0, climb_deg=(20.0, 35.0), climb_wander_deg=2.0),
        replace(_SWIM, name="descend", weight=1.0, climb_deg=(20.0, 35.0), climb_sign=-1.0, climb_wander_deg=2.0,
                kick=0.6, speed_factor=0.8),
        BehaviourSpec("stop", body=_FROG_BODY, scull=0.3, bob=1.0, turn_wander_dps=3.0),
        BehaviourSpec("hover", body=_FROG_BODY, scull=1.0, bob=1.0, turn_wander_dps=3.0),
        BehaviourSpec("upright", body=_UPRIGHT_BODY, arms=_ARMS_RELAXED, attitude_deg=(0.0, 12.0), kick=0.35,
                      scull=0.5, bob=1.0, turn_wander_dps=4.0),
        BehaviourSpec("head_down", body=_HEAD_DOWN_BODY, arms=_ARMS_REACHING, attitude_deg=(150.0, 170.0), kick=0.3,
                      bob=0.5, turn_wander_dps=3.0),
        replace(_SWIM, name="roll", weight=1.0, arms=_ARMS_ALONG, roll_rate_dps=(25.0, 45.0), kick=0.7,
                speed_factor=0.6),
        BehaviourSpec("gesture", body=_UPRIGHT_BODY, gesture=True, attitude_deg=(15.0, 45.0), scull=0.6, bob=1.0),
        # A diver at work in place: drifting slowly, turning on the spot, short swims away and back.
        BehaviourSpec("drift", body=_FROG_BODY, swims=True, speed_factor=0.25, scull=1.0, bob=1.0,
                      turn_wander_dps=6.0, climb_wander_deg=4.0),
        BehaviourSpec("turn_in_place", body=_FROG_BODY, turn_rate_share=(0.15, 0.35), scull=1.0, bob=1.0),
        replace(_SWIM, name="swim_away", weight=0.6, speed_factor=0.5, turn_wander_share=0.05, then="swim_back"),
        replace(_SWIM, name="swim_back", weight=0.4, speed_factor=0.5, kick=0.7, turn_wander_share=0.0,
                climb_wander_deg=0.0, homing=True, backward=True),
    )
}  # fmt: skip
#: The swimming diver's behaviours: Follow-v0's (the default of ``diver.behaviours``) and
#: the detector dataset's categories.
BEHAVIOURS: tuple[str, ...] = (
    "swim", "turn", "climb", "descend", "stop", "hover", "upright", "head_down", "roll", "gesture",
)  # fmt: skip
#: A diver who hovers or works in place: StationKeep-v0's (the default of ``station.behaviours``).
STATION_BEHAVIOURS: tuple[str, ...] = (
    "hover", "upright", "gesture", "drift", "turn_in_place", "swim_away", "swim_back",
)  # fmt: skip
#: Every behaviour of the library.
ALL_BEHAVIOURS: tuple[str, ...] = tuple(BEHAVIOUR_SPECS)


#: Allowed values of the motion settings. ``diverfollow.config`` validates the scenario's
#: ``diver.*`` keys against these same bounds, so a scenario that passes builds a motion.
SPEED_RANGE_MPS: tuple[float, float] = (0.0, 1.0)
#: Mean behaviour duration (s): at least the longest posture blend, so that most bouts
#: settle into their posture before the next begins.
MEAN_BEHAVIOUR_DURATION_RANGE_S: tuple[float, float] = (2.0, 3600.0)
#: Smallest depth range (max − min, m): the diver steers to stay :data:`_DEPTH_MARGIN_M`
#: inside each limit, and the world starts it at least 1 m inside them.
MIN_DEPTH_SPAN_M = 2.0
MAX_TURN_RATE_RANGE_DPS: tuple[float, float] = (0.0, 90.0)  # exclusive at 0
KICK_FREQUENCY_RANGE_HZ: tuple[float, float] = (0.5, 1.0)


@dataclass(frozen=True)
class MotionConfig:
    """Settings of the diver's motion (SI units; depth = −z, in m).

    speed_mps: cruise speed (m/s), in :data:`SPEED_RANGE_MPS`; each swimming bout draws
        its own speed around it.
    behaviours: the behaviours to choose from (names in :data:`ALL_BEHAVIOURS`).
    mean_behaviour_duration_s: mean time (s) spent in one behaviour, in
        :data:`MEAN_BEHAVIOUR_DURATION_RANGE_S`.
    depth_range_m: (min, max) depth (m) the diver keeps inside, by steering; 0 ≤ min and
        max − min ≥ :data:`MIN_DEPTH_SPAN_M`.
    max_turn_rate_dps: largest heading rate (deg/s), in (0, 90].
    kick_frequency_hz: flutter-kick frequency (Hz) at 0.35 m/s, in [0.5, 1.0]; it scales
        with the square root of speed.

    Errors name the field as ``MotionConfig.<field>``; a scenario's ``diver.*`` keys are
    checked against the same bounds by ``diverfollow.config`` before a motion is built.
    """

    speed_mps: float = 0.35
    behaviours: tuple[str, ...] = BEHAVIOURS
    mean_behaviour_duration_s: float = 8.0
    depth_range_m: tuple[float, float] = (4.0, 20.0)
    max_turn_rate_dps: float = 20.0
    kick_frequency_hz: float = 0.8

    def __post_init__(self) -> None:
        lo, hi = SPEED_RANGE_MPS
        if not (math.isfinite(self.speed_mps) and lo <= self.speed_mps <= hi):
            raise ValueError(f"MotionConfig.speed_mps must be in [{lo:g}, {hi:g}] m/s, got {self.speed_mps!r}")
        if not self.behaviours:
            raise ValueError(f"MotionConfig.behaviours must name at least one of {ALL_BEHAVIOURS}, got ()")
        for name in self.behaviours:
            if name not in ALL_BEHAVIOURS:
                raise ValueError(f"MotionConfig.behaviours: unknown behaviour {name!r}; choose from {ALL_BEHAVIOURS}")
        lo, hi = MEAN_BEHAVIOUR_DURATION_RANGE_S
        if not (math.isfinite(self.mean_behaviour_duration_s) and lo <= self.mean_behaviour_duration_s <= hi):
            raise ValueError(
                f"MotionConfig.mean_behaviour_duration_s must be in [{lo:g}, {hi:g}] s, "
                f"got {self.mean_behaviour_duration_s!r}"
            )
        shallow, deep = self.depth_range_m
        finite = math.isfinite(shallow) and math.isfinite(deep)
        if not (finite and shallow >= 0.0 and deep - shallow >= MIN_DEPTH_SPAN_M):
            raise ValueError(
                f"MotionConfig.depth_range_m must be (min, max) m with 0 <= min and max - min >= "
                f"{MIN_DEPTH_SPAN_M:g}, got {self.depth_range_m!r}"
            )
        lo, hi = MAX_TURN_RATE_RANGE_DPS
        if not (math.isfinite(self.max_turn_rate_dps) and lo < self.max_turn_rate_dps <= hi):
            raise ValueError(
                f"MotionConfig.max_turn_rate_dps must be in ({lo:g}, {hi:g}] deg/s, got {self.max_turn_rate_dps!r}"
            )
        lo, hi = KICK_FREQUENCY_RANGE_HZ
        if not (math.isfinite(self.kick_frequency_hz) and lo <= self.kick_frequency_hz <= hi):
            raise ValueError(
                f"MotionConfig.kick_frequency_hz must be in [{lo:g}, {hi:g}] Hz, got {self.kick_frequency_hz!r}"
            )


@dataclass(frozen=True, slots=True)
class _Blended:
    """The scalars of a posture that blend with its hinge angles; shares are of the full rhythm."""

    attitude: float  # β (rad): 0 upright, π/2 prone, π head-down
    kick: float  # flutter-kick amplitude
    scull: float
    bob: float
    wave_l: float  # waving amplitude of each forearm
    wave_r: float

    def toward(self, target: _Blended, w: float) -> _Blended:
        """The blend ``self + w · (target − self)``, field by field."""
        return _Blended(
            attitude=self.attitude + w * (target.attitude - self.attitude),
            kick=self.kick + w * (target.kick - self.kick),
            scull=self.scull + w * (target.scull - self.scull),
            bob=self.bob + w * (target.bob - self.bob),
            wave_l=self.wave_l + w * (target.wave_l - self.wave_l),
            wave_r=self.wave_r + w * (target.wave_r - self.wave_r),
        )


@dataclass(frozen=True)
class _Targets:
    """What one behaviour bout asks for; angles in rad, rates in rad/s."""

    speed_mps: float
    turn_rate: float
    climb: float
    roll_rate: float | None  # None: recover to the nearest upright roll
    posture: np.ndarray
    blended: _Blended
    turn_wander: float  # standard deviation of the wandering turn rate
    climb_wander: float  # standard deviation of the wandering climb angle
    homing: bool = False  # steer back to the station (BehaviourSpec.homing)
    backward: bool = False  # ... tail first (BehaviourSpec.backward)

_L_HIP, _R_HIP = _HINGE_INDEX["l_hip_flex"], _HINGE_INDEX["r_hip_flex"]
_L_KNEE, _R_KNEE = _HINGE_INDEX["l_knee"], _HINGE_INDEX["r_knee"]
_L_ANKLE, _R_ANKLE = _HINGE_INDEX["l_ankle"], _HINGE_INDEX["r_ankle"]
_L_SHOULDER_ROT, _R_SHOULDER_ROT = _HINGE_INDEX["l_shoulder_rot"], _HINGE_INDEX["r_shoulder_rot"]
_LUMBAR_FLEX, _LUMBAR_LATERAL = _HINGE_INDEX["lumbar_flex"], _HINGE_INDEX["lumbar_lateral"]
_LUMBAR_TWIST, _NECK_TWIST = _HINGE_INDEX["lumbar_twist"], _HINGE_INDEX["neck_twist"]


_TWO_PI = 2.0 * math.pi
_SCULL_OMEGA = _TWO_PI * _SCULL_HZ
_WAVE_OMEGA = _TWO_PI * _WAVE_HZ
_BOB_OMEGA = _TWO_PI * _BOB_HZ
#: Phase by which each knee's flexion trails its hip's extension in the flutter kick.
_KNEE_LAG = math.pi / 3.0
_SIN_MAX_CLIMB = math.sin(_MAX_CLIMB)


def _smoothstep(x: float) -> float:
    return x * x * (3.0 - 2.0 * x)


def _climb_bound(reach_mps: float, speed_mps: float) -> float:
    """Largest climb angle (rad) toward a depth limit whose vertical speed stays within
    ``reach_mps`` (negative: the diver must move away from the limit).

    The speed is floored at :data:`_DEPTH_MIN_SPEED_MPS` so that the bound stays a
    continuous function of depth for a diver at rest; the vertical speed still keeps to
    ``reach_mps``.
    """
    speed = max(speed_mps, _DEPTH_MIN_SPEED_MPS)
    if reach_mps >= speed * _SIN_MAX_CLIMB:
        return _MAX_CLIMB
    return math.asin(max(-_SIN_MAX_CLIMB, reach_mps / speed))


def _dynamic_margins(max_turn_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Largest offsets (rad) below and above its posture that each hinge gets from the
    kick, sculling, waving and turning; postures keep this far inside the joint ranges."""
    m = np.zeros(len(HINGE_NAMES))
    m[[_L_HIP, _R_HIP]] = _KICK_HIP
    m[[_L_ANKLE, _R_ANKLE]] = _KICK_ANKLE + _SCULL_ANKLE
    m[[_L_SHOULDER_ROT, _R_SHOULDER_ROT]] = _WAVE_AMPLITUDE
    turn = min(max_turn_rate, _TURN_POSE_MAX_RPS)
    m[_LUMBAR_LATERAL] = _TURN_BEND_GAIN_S * turn
    m[_LUMBAR_TWIST] = _TURN_TWIST_GAIN_S * turn
    m[_LUMBAR_FLEX] = _TURN_ARCH_GAIN_S * turn
    m[_NECK_TWIST] = _NECK_TURN_GAIN_S * turn
    above = m.copy()
    above[[_L_KNEE, _R_KNEE]] = _KICK_KNEE  # the kick only ever flexes the knees further
    return m, above


class DiverMotion:
    """Generates the diver's qpos, step by step, from a seeded random behaviour sequence.

    ``step(dt)`` returns the full qpos (length ``kinematics.model.nq``): pelvis position
    (m, world), orientation quaternion (w, x, y, z) and the hinge angles (rad). It does not
    touch ``kinematics.data``; pass the result to :meth:`DiverKinematics.set_qpos`.
    """

    def __init__(self, kinematics: DiverKinematics, config: MotionConfig, rng: np.random.Generator) -> None:
        model = kinematics.model
        if model.nq != ROOT_NQ + len(HINGE_NAMES):
            expected = ROOT_NQ + len(HINGE_NAMES)
            raise ValueError(f"DiverMotion needs the diverfollow diver model (nq = {expected}), got nq = {model.nq}")
        self._config = config
        self._rng = rng
        self._max_turn = math.radians(config.max_turn_rate_dps)
        self._depth_lo = config.depth_range_m[0] + _DEPTH_MARGIN_M
        self._depth_hi = config.depth_range_m[1] - _DEPTH_MARGIN_M
        # Farther than this from both depth limits, no climb the diver can reach is bounded.
        free = max(_MAX_SPEED_FACTOR * config.speed_mps, _DEPTH_MIN_SPEED_MPS) * _SIN_MAX_CLIMB / _DEPTH_GAIN
        self._depth_free_lo, self._depth_free_hi = self._depth_lo + free, self._depth_hi - free
        self._kick_omega = _TWO_PI * config.kick_frequency_hz
        hinge_range = model.jnt_range[1:]  # joint 0 is the free root
        below, above = _dynamic_margins(self._max_turn)
        self._posture_lo = hinge_range[:, 0] + below
        self._posture_hi = hinge_range[:, 1] - above
        weights = [BEHAVIOUR_SPECS[b].weight for b in config.behaviours]
        self._behaviour_cdf = np.cumsum(weights) / sum(weights)

        # The state, all of it set again by reset(); these values stand until then.
        self._qpos = np.zeros(model.nq)
        self._hinges = self._qpos[ROOT_NQ:]  # a view: postures are written straight into qpos
        n = len(HINGE_NAMES)
        self._posture, self._posture_from, self._posture_delta = np.zeros(n), np.zeros(n), np.zeros(n)
        self._base: list[float] = self._posture.tolist()  # the posture as floats, for the per-step arithmetic
        still = _Blended(attitude=_PRONE, kick=0.0, scull=0.0, bob=0.0, wave_l=0.0, wave_r=0.0)
        self._blended = self._blend_from = still
        self._targets = _Targets(
            speed_mps=0.0, turn_rate=0.0, climb=0.0, roll_rate=None, posture=np.zeros(n), blended=still,
            turn_wander=0.0, climb_wander=0.0,
        )  # fmt: skip
        self._position = [0.0, 0.0, 0.0]
        self._velocity = [0.0, 0.0, 0.0]
        self._heading = 0.0
        self._speed = self._turn_rate = self._climb = 0.0
        self._roll = self._roll_rate = self._roll_goal = 0.0
        self._turn_target = self._climb_target = 0.0
        self._home = (0.0, 0.0)  # the station (world x, y) a homing bout swims back to
        self._phase_kick = 0.0
        self._blend, self._blend_rate = 1.0, 1.0 / BLEND_S
        # Per-step gains of the first-order lags, for the step length _lag_dt (see _set_lags).
        self._lag_dt = -1.0
        self._lag_accel = self._lag_glide = self._lag_turn = self._lag_climb = self._lag_roll = 0.0
        self._behaviour = config.behaviours[0]
        self._time = 0.0
        self._behaviour_end = -math.inf  # makes a step before reset() fail loudly
        self._wander_next = math.inf
        self._started = False

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        del state["_hinges"]  # a view into _qpos, which pickling would detach
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._hinges = self._qpos[ROOT_NQ:]

    # ----------------------------------------------------------------- public state
    @property
    def velocity_world(self) -> np.ndarray:
        """(3,) root (pelvis) linear velocity (m/s, world frame)."""
        return np.array(self._velocity)

    @property
    def heading_rad(self) -> float:
        """Heading ψ (rad, about world z, wrapped to [−π, π)): the direction of travel."""
        return float(wrap_angle(self._heading))

    @property
    def behaviour(self) -> str:
        """Name of the behaviour now running."""
        return self._behaviour

    # ----------------------------------------------------------------- episode
    def reset(self, position_world: np.ndarray, heading_rad: float) -> np.ndarray:
        """Start a new motion with the pelvis at ``position_world`` (m, world) heading ``heading_rad``.

        The first behaviour starts already established, at its speed and in its posture.
        Returns the qpos.
        """
        p = [float(c) for c in np.asarray(position_world, dtype=np.float64).reshape(3)]
        lo, hi = self._config.depth_range_m
        if not lo <= -p[2] <= hi:
            raise ValueError(
                f"DiverMotion.reset: the depth must be in MotionConfig.depth_range_m [{lo}, {hi}] m, got {-p[2]!r}"
            )
        self._position = p
        self._home = (p[0], p[1])
        self._heading = float(heading_rad)
        self._time = 0.0
        self._roll = 0.0
        self._phase_kick = 0.0
        self._begin_behaviour(self._draw_behaviour())
        t = self._targets
        self._speed = t.speed_mps
        self._turn_rate = self._turn_target
        climb_lo, climb_hi = self._climb_limits()
        self._climb = max(climb_lo, min(climb_hi, self._climb_target))
        self._roll_rate = t.roll_rate or 0.0
        self._posture[:] = t.posture
        self._hinges[:] = t.posture
        self._base = self._posture.tolist()
        self._lag_dt = -1.0
        self._blended = t.blended
        self._blend = 1.0
        self._started = True
        return self.step(0.0)

    def step(self, dt: float) -> np.ndarray:
        """Advance ``dt`` seconds (≥ 0) and return the full diver qpos (a new array)."""
        self._time += dt
        if self._time >= self._behaviour_end and not self._still_homing():
            if not self._started:
                raise RuntimeError("DiverMotion.step() called before reset()")
            self._begin_behaviour(self._next_behaviour())
            self._begin_blend()
        if self._time >= self._wander_next:
            self._draw_wander()
        if dt != self._lag_dt:
            self._set_lags(dt)
        if self._blend < 1.0:
            self._advance_blend(dt)
        t = self._targets

        # Path: first-order lags toward the behaviour's targets; depth keeping bounds the climb.
        speed = self._speed
        target = t.speed_mps
        if t.homing:
            target = self._steer_home(target)
        speed += (target - speed) * (self._lag_accel if target > speed else self._lag_glide)
        self._speed = speed
        max_turn = self._max_turn
        turn_rate = self._turn_rate + (self._turn_target - self._turn_rate) * self._lag_turn
        turn_rate = max_turn if turn_rate > max_turn else -max_turn if turn_rate < -max_turn else turn_rate
        self._turn_rate = turn_rate
        heading = self._heading = self._heading + turn_rate * dt
        depth = -self._position[2]
        if self._depth_free_lo < depth < self._depth_free_hi:  # the bounds cannot bind here
            climb = self._climb + (self._climb_target - self._climb) * self._lag_climb
        else:
            climb_lo, climb_hi = self._climb_limits()
            climb_target = max(climb_lo, min(climb_hi, self._climb_target))
            climb = self._climb + (climb_target - self._climb) * self._lag_climb
            climb = max(climb_lo, min(climb_hi, climb))
        self._climb = climb
        roll_target = t.roll_rate
        if roll_target is None:
            error = _ROLL_RECOVERY_GAIN * (self._roll_goal - self._roll)
            cap = _ROLL_RECOVERY_MAX_RPS
            roll_target = cap if error > cap else -cap if error < -cap else error
        self._roll_rate += (roll_target - self._roll_rate) * self._lag_roll
        self._roll += self._roll_rate * dt

        # Rhythms; the kick quickens with speed, the others keep their rates.
        ratio = math.sqrt(abs(speed) * (1.0 / _KICK_REFERENCE_SPEED_MPS))  # < 0: back-kicking
        lo, hi = _KICK_FREQ_SCALE
        ratio = hi if ratio > hi else lo if ratio < lo else ratio
        kick_phase = self._phase_kick = (self._phase_kick + self._kick_omega * ratio * dt) % _TWO_PI
        time = self._time
        scull_phase = _SCULL_OMEGA * time
        wave_phase = _WAVE_OMEGA * time
        bob_phase = _BOB_OMEGA * time

        # Flutter kick (legs in antiphase, each knee flexing most just after its hip's
        # upstroke, fins pitching with the hip's speed), fin sculling, waving, and the torso
        # bending, twisting and arching into a turn.
        hinges, base, blended = self._hinges, self._base, self._blended
        kick = blended.kick
        hip = kick * _KICK_HIP * math.sin(kick_phase)
        knee_mean = 0.5 * kick * _KICK_KNEE
        knee = knee_mean * math.cos(kick_phase + _KNEE_LAG)
        ankle = kick * _KICK_ANKLE * math.cos(kick_phase) + blended.scull * _SCULL_ANKLE * math.sin(scull_phase)
        wave = _WAVE_AMPLITUDE * math.sin(wave_phase)
        hinges[_L_HIP] = base[_L_HIP] + hip
        hinges[_R_HIP] = base[_R_HIP] - hip
        hinges[_L_KNEE] = base[_L_KNEE] + knee_mean + knee
        hinges[_R_KNEE] = base[_R_KNEE] + knee_mean - knee
        hinges[_L_ANKLE] = base[_L_ANKLE] + ankle
        hinges[_R_ANKLE] = base[_R_ANKLE] - ankle
        hinges[_L_SHOULDER_ROT] = base[_L_SHOULDER_ROT] + blended.wave_l * wave
        hinges[_R_SHOULDER_ROT] = base[_R_SHOULDER_ROT] + blended.wave_r * wave
        cap = _TURN_POSE_MAX_RPS
        turn_pose = cap if turn_rate > cap else -cap if turn_rate < -cap else turn_rate
        hinges[_LUMBAR_LATERAL] = base[_LUMBAR_LATERAL] + _TURN_BEND_GAIN_S * turn_pose
        hinges[_LUMBAR_TWIST] = base[_LUMBAR_TWIST] + _TURN_TWIST_GAIN_S * turn_pose
        hinges[_LUMBAR_FLEX] = base[_LUMBAR_FLEX] - _TURN_ARCH_GAIN_S * abs(turn_pose)
        hinges[_NECK_TWIST] = base[_NECK_TWIST] + _NECK_TURN_GAIN_S * turn_pose

        # Root orientation R = Rz(ψ) · Ry(β − γ) · Rz(φ + bank) as a quaternion product;
        # banking into the turn lowers the inside shoulder. Written out in scalars rather
        # than through mju_mulQuat or SciPy: this runs every step, where each library call
        # on small arrays costs about as much as the whole product.
        pitch = blended.attitude - climb
        roll = self._roll - _BANK_GAIN_S * turn_pose * math.sin(pitch)
        cz, sz = math.cos(0.5 * heading), math.sin(0.5 * heading)
        cy, sy = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
        cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
        w0, x0, y0, z0 = cz * cy, -sz * sy, cz * sy, sz * cy  # Rz(ψ) · Ry(pitch)
        q = self._qpos
        q[3] = w0 * cr - z0 * sr
        q[4] = x0 * cr + y0 * sr
        q[5] = y0 * cr - x0 * sr
        q[6] = z0 * cr + w0 * sr

        # Root position integrates the path velocity plus the breathing bob.
        vel, pos = self._velocity, self._position
        horizontal = speed * math.cos(climb)
        vel[0] = horizontal * math.cos(heading)
        vel[1] = horizontal * math.sin(heading)
        vel[2] = speed * math.sin(climb) + blended.bob * (_BOB_M * _BOB_OMEGA) * math.cos(bob_phase)
        pos[0] += vel[0] * dt
        pos[1] += vel[1] * dt
        pos[2] += vel[2] * dt
        q[0], q[1], q[2] = pos
        return q.copy()

    def _advance_blend(self, dt: float) -> None:
        """Move the posture blend (a smoothstep over at least :data:`BLEND_S`) on by ``dt`` seconds."""
        self._blend = min(1.0, self._blend + dt * self._blend_rate)
        w = _smoothstep(self._blend)
        np.multiply(self._posture_delta, w, out=self._posture)
        self._posture += self._posture_from
        self._hinges[:] = self._posture
        self._base = self._posture.tolist()
        self._blended = self._blend_from.toward(self._targets.blended, w)

    def _set_lags(self, dt: float) -> None:
        """Per-step gains 1 − exp(−dt/τ) of the first-order lags, cached for this ``dt``."""
        self._lag_dt = dt
        self._lag_accel = 1.0 - math.exp(-dt / _TAU_ACCEL_S)
        self._lag_glide = 1.0 - math.exp(-dt / _TAU_GLIDE_S)
        self._lag_turn = 1.0 - math.exp(-dt / _TAU_TURN_S)
        self._lag_climb = 1.0 - math.exp(-dt / _TAU_CLIMB_S)
        self._lag_roll = 1.0 - math.exp(-dt / _TAU_ROLL_S)

    # ----------------------------------------------------------------- behaviours
    def _climb_limits(self) -> tuple[float, float]:
        """Climb angles (rad) that depth keeping allows now, at the current speed."""
        depth = -self._position[2]
        speed = self._speed
        return (
            -_climb_bound(_DEPTH_GAIN * (self._depth_hi - depth), speed),
            _climb_bound(_DEPTH_GAIN * (depth - self._depth_lo), speed),
        )

    def _steer_home(self, speed_mps: float) -> float:
        """Aim a homing bout's turn at the station; its target speed (m/s, < 0 tail first), 0 there."""
        dx, dy = self._home[0] - self._position[0], self._home[1] - self._position[1]
        distance = math.hypot(dx, dy)
        if distance < _HOME_RADIUS_M:
            self._turn_target = 0.0
            return 0.0
        backward = self._targets.backward
        travel = self._heading + math.pi if backward else self._heading  # the direction the diver moves in
        error = float(wrap_angle(math.atan2(dy, dx) - travel))
        cap = self._max_turn
        turn = _HOMING_TURN_GAIN * error
        self._turn_target = cap if turn > cap else -cap if turn < -cap else turn
        # Moving away from the station, the diver slows and turns before it swims back.
        speed = min(speed_mps, _HOMING_SPEED_GAIN * distance) * max(0.0, math.cos(error))
        return -speed if backward else speed

    def _still_homing(self) -> bool:
        """Whether a homing bout goes on past its drawn end: the diver is not yet back (for a while)."""
        if not self._targets.homing or self._time >= self._behaviour_end + _HOMING_MAX_EXTENSION_S:
            return False
        return math.hypot(self._home[0] - self._position[0], self._home[1] - self._position[1]) >= _HOME_RADIUS_M

    def _next_behaviour(self) -> str:
        """The behaviour after the present one: its ``then`` if that is enabled, else a random draw."""
        follow_up = BEHAVIOUR_SPECS[self._behaviour].then
        if follow_up is not None and follow_up in self._config.behaviours:
            return follow_up
        return self._draw_behaviour()

    def _draw_behaviour(self) -> str:
        index = int(np.searchsorted(self._behaviour_cdf, self._rng.random(), side="right"))
        return self._config.behaviours[min(index, len(self._config.behaviours) - 1)]

    def _begin_behaviour(self, name: str) -> None:
        """Make ``name`` the running behaviour: draw its targets, duration and path wander."""
        mean = self._config.mean_behaviour_duration_s
        self._behaviour = name
        self._behaviour_end = self._time + max(0.25 * mean, float(self._rng.gamma(4.0, mean / 4.0)))
        self._targets = self._draw_targets(BEHAVIOUR_SPECS[name])
        self._roll_goal = 2.0 * math.pi * round(self._roll / (2.0 * math.pi))
        self._draw_wander()

    def _begin_blend(self) -> None:
        """Start blending from the present posture to the new behaviour's."""
        self._blend = 0.0
        self._posture_from[:] = self._posture
        np.subtract(self._targets.posture, self._posture, out=self._posture_delta)
        hinge_change = float(np.abs(self._posture_delta).max())
        attitude_change = abs(self._targets.blended.attitude - self._blended.attitude)
        duration = max(BLEND_S, hinge_change / _BLEND_MAX_HINGE_RATE, attitude_change / _BLEND_MAX_ATTITUDE_RATE)
        self._blend_rate = 1.0 / duration
        self._blend_from = self._blended

    def _draw_wander(self) -> None:
        """Redraw the small random turn and climb terms that make the path meander."""
        rng, t = self._rng, self._targets
        self._wander_next = self._time + float(rng.uniform(*_WANDER_INTERVAL_S))
        turn = t.turn_rate + t.turn_wander * float(rng.standard_normal())
        self._turn_target = max(-self._max_turn, min(self._max_turn, turn))
        climb = t.climb + t.climb_wander * float(np.clip(rng.standard_normal(), -2.0, 2.0))
        self._climb_target = max(-_MAX_CLIMB, min(_MAX_CLIMB, climb))

    def _draw_targets(self, spec: BehaviourSpec) -> _Targets:
        """Random targets of one bout of the behaviour ``spec``.

        The draws come in a fixed order, each only where the spec asks for it: the arms'
        coin (always), the swimming speed and attitude jitter, the turn, the climb, the
        roll, the gesture, the attitude, then the posture jitter.
        """
        rng, max_turn, deg = self._rng, self._max_turn, math.radians
        along = rng.random() < 0.5
        arms = spec.arms if spec.arms is not None else _ARMS_ALONG if along else _ARMS_FOLDED
        speed, attitude, turn, climb, roll_rate = 0.0, _PRONE, 0.0, 0.0, None
        if spec.swims:
            speed = self._config.speed_mps * float(rng.uniform(2.0 - _MAX_SPEED_FACTOR, _MAX_SPEED_FACTOR))
            speed *= spec.speed_factor
        if spec.attitude_jitter_deg:
            attitude = _PRONE + deg(spec.attitude_jitter_deg) * float(rng.standard_normal())
        if spec.turn_rate_share is not None:
            turn = float(rng.choice((-1.0, 1.0))) * float(rng.uniform(*spec.turn_rate_share)) * max_turn
        if spec.climb_deg is not None:
            climb = spec.climb_sign * deg(float(rng.uniform(*spec.climb_deg)))
        if spec.roll_rate_dps is not None:
            roll_rate = float(rng.choice((-1.0, 1.0))) * deg(float(rng.uniform(*spec.roll_rate_dps)))
        wave_l = wave_r = 0.0
        if spec.gesture:
            side, other = ("l", "r") if rng.random() < 0.5 else ("r", "l")
            gesture = tuple(_GESTURES)[int(rng.integers(len(_GESTURES)))]
            arms = _arm(side, **_GESTURES[gesture]) | _arm(other, **_RELAXED_ARM)
            if gesture == _WAVING_GESTURE:
                wave_l, wave_r = (1.0, 0.0) if side == "l" else (0.0, 1.0)
        if spec.attitude_deg is not None:
            attitude = deg(float(rng.uniform(*spec.attitude_deg)))
        posture = _posture(**spec.body, **arms) + _POSTURE_JITTER * rng.standard_normal(len(HINGE_NAMES))
        np.clip(posture, self._posture_lo, self._posture_hi, out=posture)
        return _Targets(
            speed_mps=speed,
            turn_rate=turn,
            climb=climb,
            roll_rate=roll_rate,
            posture=posture,
            blended=_Blended(
                attitude=attitude, kick=spec.kick, scull=spec.scull, bob=spec.bob, wave_l=wave_l, wave_r=wave_r
            ),
            turn_wander=spec.turn_wander_share * max_turn + deg(spec.turn_wander_dps),
            climb_wander=deg(spec.climb_wander_deg),
            homing=spec.homing,
            backward=spec.backward,
        )
