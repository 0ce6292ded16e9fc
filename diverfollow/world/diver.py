"""The articulated scuba diver: body proportions, its MJCF model and its forward kinematics.

Diver frame
-----------
The model is written for a diver standing in the anatomical ``home`` pose: the root body
``diver_pelvis`` sits at the pelvis centre, midway between the hip joints, with

* z up (feet → head),
* x forward (the way the chest faces),
* y to the diver's left.

Swimming prone is a rotation of the free root joint, done by :mod:`diverfollow.world.motion`.

Hinge sign conventions (the same on both sides): flexion is positive for the lumbar spine,
neck, shoulders, elbows, wrists, hips and knees; plantar flexion (toes and fins pointing
away from the shin) is positive at the ankles; abduction (limb away from the midline) and
internal rotation are positive at shoulders and hips; lateral bending (lumbar, neck) is
positive toward the diver's left and twist is positive turning to the left.

The 16 keypoint sites ``"kp_" + JOINT_NAMES[i]`` sit at the joint centres of the
Human3.6M skeleton (:mod:`diverfollow.skeleton`): Hip at the pelvis centre, Spine at
mid-torso, Thorax at the base of the neck between the shoulder joints, Head at the centre
of the head. Every limb's keypoints lie on the hinge axes that move it, so
:meth:`DiverBody.limb_lengths` holds in every pose.

Proportions: Drillis & Contini (1966) as tabulated in Winter, *Biomechanics and Motor
Control of Human Movement*, ch. 4 (segment lengths as fractions of body height);
equipment figures from DESIGN.md. See ``diverfollow/models/diver/README.md``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from diverfollow.geometry import FloatArray
from diverfollow.skeleton import JOINT_NAMES

HEIGHT_RANGE_M: tuple[float, float] = (1.55, 1.95)

#: Segment dimensions as fractions of body height H. The first block is Drillis & Contini
#: (Winter, ch. 4); torso, neck and head heights are differences of its landmark heights
#: (shoulder 0.818 H, hip joint 0.530 H, chin 0.870 H). The girths are not in Drillis &
#: Contini: they are typical adult values (a 1.75 m diver in a 5 mm suit) scaled with H.
BODY_FRACTIONS: dict[str, float] = {
    "shoulder_width_m": 0.259,
    "hip_width_m": 0.191,
    "upper_arm_m": 0.186,
    "forearm_m": 0.146,
    "hand_m": 0.108,
    "thigh_m": 0.245,
    "shank_m": 0.246,
    "foot_m": 0.152,
    "ankle_height_m": 0.039,
    "torso_m": 0.818 - 0.530,
    "neck_m": 0.870 - 0.818,
    "head_m": 0.130,
    "chest_depth_m": 0.130,
    "head_width_m": 0.090,
    "upper_arm_radius_m": 0.026,
    "forearm_radius_m": 0.021,
    "thigh_radius_m": 0.037,
    "shank_radius_m": 0.026,
}

FIN_LENGTH_NOMINAL_M = 0.55
FIN_LENGTH_RANGE_M: tuple[float, float] = (0.50, 0.60)
#: An 11-litre aluminium ("AL80") cylinder.
TANK_LENGTH_M = 0.66
TANK_DIAMETER_M = 0.18

#: Height of the lumbar pivot above the hip-joint line, as a fraction of the torso length
#: (about L3–L4, just below the navel).
_LUMBAR_FRACTION = 0.25
#: Ankle-to-heel distance as a fraction of the foot length.
_HEEL_FRACTION = 0.22

#: Lumbar and neck hinges: name, axis in the body frame, range in degrees. The limbs'
#: hinges follow in :func:`_arm_xml` / :func:`_leg_xml`, whose abduction, rotation and
#: wrist axes flip sign on the right so that every sign convention holds on both sides.
_TRUNK_HINGES: tuple[tuple[str, tuple[float, float, float], tuple[float, float]], ...] = (
    ("diver_lumbar_flex", (0.0, 1.0, 0.0), (-30.0, 60.0)),
    ("diver_lumbar_lateral", (-1.0, 0.0, 0.0), (-35.0, 35.0)),
    ("diver_lumbar_twist", (0.0, 0.0, 1.0), (-40.0, 40.0)),
    ("diver_neck_flex", (0.0, 1.0, 0.0), (-70.0, 50.0)),
    ("diver_neck_lateral", (-1.0, 0.0, 0.0), (-40.0, 40.0)),
    ("diver_neck_twist", (0.0, 0.0, 1.0), (-70.0, 70.0)),
)
_ARM_RANGES_DEG: dict[str, tuple[float, float]] = {
    "shoulder_flex": (-50.0, 180.0),
    "shoulder_abd": (-30.0, 180.0),
    "shoulder_rot": (-90.0, 90.0),
    "elbow": (0.0, 150.0),
    "wrist": (-70.0, 70.0),
}
_LEG_RANGES_DEG: dict[str, tuple[float, float]] = {
    "hip_flex": (-30.0, 120.0),
    "hip_abd": (-25.0, 45.0),
    "hip_rot": (-40.0, 40.0),
    "knee": (0.0, 150.0),
    "ankle": (-30.0, 75.0),
}
_SIDES: tuple[tuple[str, float], ...] = (("l", 1.0), ("r", -1.0))

#: The 26 hinge joints in qpos order, after the 7 free-joint coordinates.
HINGE_NAMES: tuple[str, ...] = (
    tuple(name for name, _, _ in _TRUNK_HINGES)
    + tuple(f"diver_{side}_{joint}" for side, _ in _SIDES for joint in _ARM_RANGES_DEG)
    + tuple(f"diver_{side}_{joint}" for side, _ in _SIDES for joint in _LEG_RANGES_DEG)
)
#: Number of free-joint coordinates (position, quaternion w x y z) ahead of the hinges.
ROOT_NQ = 7


@dataclass(frozen=True)
class DiverBody:
    """Segment dimensions (m) of one diver, derived from height with Drillis & Contini fractions.

    ``shoulder_width_m`` and ``hip_width_m`` are Drillis & Contini's outer body breadths;
    the joint centres lie one limb radius inside them (:attr:`shoulder_joint_spacing_m`,
    :attr:`hip_joint_spacing_m`). ``torso_m`` runs from the hip-joint line up to the
    shoulder-joint line, ``neck_m`` from there to the chin, and ``head_m`` from the chin to
    the crown. The radii are those of the suited limb segments.
    The fins add ``fin_length_m`` past the ankle; the tank is ``tank_length_m`` long and
    ``tank_diameter_m`` across.
    """

    height_m: float
    shoulder_width_m: float
    hip_width_m: float
    upper_arm_m: float
    forearm_m: float
    hand_m: float
    thigh_m: float
    shank_m: float
    foot_m: float
    ankle_height_m: float
    torso_m: float
    neck_m: float
    head_m: float
    chest_depth_m: float
    head_width_m: float
    upper_arm_radius_m: float
    forearm_radius_m: float
    thigh_radius_m: float
    shank_radius_m: float
    fin_length_m: float = FIN_LENGTH_NOMINAL_M
    tank_length_m: float = TANK_LENGTH_M
    tank_diameter_m: float = TANK_DIAMETER_M

    def __post_init__(self) -> None:
        lo, hi = HEIGHT_RANGE_M
        if not (math.isfinite(self.height_m) and lo <= self.height_m <= hi):
            raise ValueError(f"diver.height_m must be in [{lo}, {hi}] m, got {self.height_m!r}")
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"diver.{field.name} must be a positive length in m, got {value!r}")

    @classmethod
    def from_height(cls, height_m: float, rng: np.random.Generator | None = None, variation: float = 0.03) -> DiverBody:
        """The Drillis & Contini diver of ``height_m`` (m, in [1.55, 1.95]).

        With ``rng``, every proportion (and the fin length) is multiplied by its own factor
        1 + variation·N(0, 1), the normal draw clipped to ±2σ, so that no two divers share a
        skeleton. The fin length stays in [0.5, 0.6] m; the tank is the standard 11-litre one.
        """
        lo, hi = HEIGHT_RANGE_M
        if not (math.isfinite(height_m) and lo <= height_m <= hi):
            raise ValueError(f"diver.height_m must be in [{lo}, {hi}] m, got {height_m!r}")
        if not (math.isfinite(variation) and 0.0 <= variation <= 0.1):
            raise ValueError(f"diver variation must be in [0, 0.1], got {variation!r}")

        def factor() -> float:
            if rng is None:
                return 1.0
            return 1.0 + variation * float(np.clip(rng.standard_normal(), -2.0, 2.0))

        dims = {name: fraction * height_m * factor() for name, fraction in BODY_FRACTIONS.items()}
        fin = float(np.clip(FIN_LENGTH_NOMINAL_M * factor(), *FIN_LENGTH_RANGE_M))
        return cls(height_m=float(height_m), fin_length_m=fin, **dims)

    @property
    def shoulder_joint_spacing_m(self) -> float:
        """Distance (m) between the shoulder joint centres (the LShoulder and RShoulder keypoints)."""
        return self.shoulder_width_m - 2.0 * self.upper_arm_radius_m

    @property
    def hip_joint_spacing_m(self) -> float:
        """Distance (m) between the hip joint centres (the LHip and RHip keypoints)."""
        return self.hip_width_m - 2.0 * self.thigh_radius_m

    @property
    def stature_m(self) -> float:
        """Standing height (m) of this body, sole to crown: the sum of its drawn segments.

        ``height_m`` is the nominal height the proportions were drawn from; with
        per-diver variation the body itself is up to a few percent taller or shorter.
        """
        return self.ankle_height_m + self.shank_m + self.thigh_m + self.torso_m + self.neck_m + self.head_m

    def limb_lengths(self) -> FloatArray:
        """(8,) true limb lengths (m) in :data:`diverfollow.skeleton.LIMBS` order.

        These are the prior of the scale correction; they equal the distances between the
        model's keypoint sites in any pose.
        """
        upper_arm, forearm, thigh, shank = self.upper_arm_m, self.forearm_m, self.thigh_m, self.shank_m
        return np.array([upper_arm, forearm, upper_arm, forearm, thigh, shank, thigh, shank])


RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class DiverAppearance:
    """Colours (linear RGBA in [0, 1]) of the diver's suit and equipment; the default is a
    black wetsuit with a blue trim, black fins and BCD, and an aluminium tank."""

    suit_rgba: RGBA = (0.05, 0.05, 0.07, 1.0)
    accent_rgba: RGBA = (0.10, 0.35, 0.75, 1.0)
    skin_rgba: RGBA = (0.80, 0.62, 0.52, 1.0)
    fin_rgba: RGBA = (0.08, 0.08, 0.10, 1.0)
    tank_rgba: RGBA = (0.72, 0.74, 0.76, 1.0)
    bcd_rgba: RGBA = (0.10, 0.10, 0.12, 1.0)
    mask_rgba: RGBA = (0.06, 0.06, 0.08, 1.0)
    lens_rgba: RGBA = (0.25, 0.35, 0.45, 1.0)
    gear_rgba: RGBA = (0.15, 0.15, 0.15, 1.0)
    metal_rgba: RGBA = (0.60, 0.60, 0.62, 1.0)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            rgba = getattr(self, field.name)
            if len(rgba) != 4 or not all(0.0 <= c <= 1.0 for c in rgba):
                raise ValueError(f"diver appearance {field.name} must be 4 values in [0, 1], got {rgba!r}")


def _f(*values: float) -> str:
    """MJCF number list; 12 significant digits keep the keypoint distances exact to 1e-9 m."""
    return " ".join(f"{v:.12g}" for v in values)


def _rgba(rgba: RGBA) -> str:
    return _f(*rgba)


def _hinge(name: str, axis: tuple[float, float, float], range_deg: tuple[float, float]) -> str:
    lo, hi = (math.radians(a) for a in range_deg)
    return f'<joint name="{name}" axis="{_f(*axis)}" range="{_f(lo, hi)}"/>'


def _arm_xml(side: str, s: float, body: DiverBody, look: DiverAppearance, shoulder_z: float) -> str:
    """Upper arm, forearm and hand of one side (s = +1 left, −1 right), hanging along −z."""
    b, p = body, f"diver_{side}"
    axes = {
        "shoulder_flex": (0.0, -1.0, 0.0),
        "shoulder_abd": (s, 0.0, 0.0),
        "shoulder_rot": (0.0, 0.0, -s),
        "elbow": (0.0, -1.0, 0.0),
        "wrist": (-s, 0.0, 0.0),
    }
    j = {name: _hinge(f"{p}_{name}", axes[name], rng) for name, rng in _ARM_RANGES_DEG.items()}
    kp = "L" if side == "l" else "R"
    band_z = -0.35 * b.upper_arm_m
    return f"""
      <body name="{p}_upper_arm" pos="{_f(0, s * b.shoulder_joint_spacing_m / 2, shoulder_z)}">
        {j["shoulder_flex"]}{j["shoulder_abd"]}{j["shoulder_rot"]}
        <geom name="{p}_upper_arm_geom" type="capsule" size="{_f(b.upper_arm_radius_m)}"
              fromto="{_f(0, 0, 0, 0, 0, -b.upper_arm_m)}" rgba="{_rgba(look.suit_rgba)}"/>
        <geom name="{p}_arm_band_geom" type="cylinder" size="{_f(b.upper_arm_radius_m * 1.06, 0.025)}"
              pos="{_f(0, 0, band_z)}" rgba="{_rgba(look.accent_rgba)}"/>
        <site name="kp_{kp}Shoulder"/>
        <body name="{p}_forearm" pos="{_f(0, 0, -b.upper_arm_m)}">
          {j["elbow"]}
          <geom name="{p}_forearm_geom" type="capsule" size="{_f(b.forearm_radius_m)}"
                fromto="{_f(0, 0, 0, 0, 0, -b.forearm_m)}" rgba="{_rgba(look.suit_rgba)}"/>
          <site name="kp_{kp}Elbow"/>
          <body name="{p}_hand" pos="{_f(0, 0, -b.forearm_m)}">
            {j["wrist"]}
            <geom name="{p}_hand_geom" type="ellipsoid" size="{_f(0.025 * b.height_m, 0.014, b.hand_m / 2)}"
                  pos="{_f(0, 0, -b.hand_m / 2)}" rgba="{_rgba(look.skin_rgba)}"/>
            <site name="kp_{kp}Wrist"/>
          </body>
        </body>
      </body>"""


def _leg_xml(side: str, s: float, body: DiverBody, look: DiverAppearance) -> str:
    """Thigh, shank and finned foot of one side (s = +1 left, −1 right), standing along −z."""
    b, p = body, f"diver_{side}"
    axes = {
        "hip_flex": (0.0, -1.0, 0.0),
        "hip_abd": (s, 0.0, 0.0),
        "hip_rot": (0.0, 0.0, -s),
        "knee": (0.0, 1.0, 0.0),
        "ankle": (0.0, 1.0, 0.0),
    }
    j = {name: _hinge(f"{p}_{name}", axes[name], rng) for name, rng in _LEG_RANGES_DEG.items()}
    kp = "L" if side == "l" else "R"
    heel_x, toe_x = -_HEEL_FRACTION * b.foot_m, (1.0 - _HEEL_FRACTION) * b.foot_m
    pocket_half = (0.5 * (toe_x - heel_x) + 0.01, 0.05, 0.5 * b.ankle_height_m + 0.008)
    blade_len = b.fin_length_m - toe_x
    blade_z = -b.ankle_height_m + 0.012
    return f"""
    <body name="{p}_thigh" pos="{_f(0, s * b.hip_joint_spacing_m / 2, 0)}">
      {j["hip_flex"]}{j["hip_abd"]}{j["hip_rot"]}
      <geom name="{p}_thigh_geom" type="capsule" size="{_f(b.thigh_radius_m)}"
            fromto="{_f(0, 0, 0, 0, 0, -b.thigh_m)}" rgba="{_rgba(look.suit_rgba)}"/>
      <site name="kp_{kp}Hip"/>
      <body name="{p}_shank" pos="{_f(0, 0, -b.thigh_m)}">
        {j["knee"]}
        <geom name="{p}_shank_geom" type="capsule" size="{_f(b.shank_radius_m)}"
              fromto="{_f(0, 0, 0, 0, 0, -b.shank_m)}" rgba="{_rgba(look.suit_rgba)}"/>
        <site name="kp_{kp}Knee"/>
        <body name="{p}_foot" pos="{_f(0, 0, -b.shank_m)}">
          {j["ankle"]}
          <geom name="{p}_fin_pocket_geom" type="box" size="{_f(*pocket_half)}"
                pos="{_f(0.5 * (heel_x + toe_x), 0, -0.5 * b.ankle_height_m)}" rgba="{_rgba(look.fin_rgba)}"/>
          <geom name="{p}_fin_strap_geom" type="box" size="{_f(0.015, 0.052, 0.02)}"
                pos="{_f(heel_x - 0.005, 0, -0.5 * b.ankle_height_m)}" rgba="{_rgba(look.accent_rgba)}"/>
          <geom name="{p}_fin_blade_geom" type="box" size="{_f(blade_len / 2, 0.1, 0.006)}"
                pos="{_f(toe_x + blade_len / 2, 0, blade_z)}" rgba="{_rgba(look.fin_rgba)}"/>
          <site name="kp_{kp}Ankle"/>
        </body>
      </body>
    </body>"""


def diver_xml(body: DiverBody, appearance: DiverAppearance) -> str:
    """A complete standalone MJCF ``<mujoco model="diver">`` string for ``body``.

    Primitive geoms coloured by rgba only, all in the ``visual`` class (contype 0,
    conaffinity 0, group 2); the root body ``diver_pelvis`` has the free joint
    ``diver_root``; the ``home`` keyframe stands the diver at the world origin.
    """
    b, look = body, appearance
    lumbar_z = _LUMBAR_FRACTION * b.torso_m
    shoulder_z = b.torso_m - lumbar_z  # in the torso body, which starts at the lumbar pivot
    half_depth = b.chest_depth_m / 2
    pelvis = (0.9 * half_depth, 0.5 * b.hip_width_m, 0.3 * b.torso_m)
    belt = (0.93 * pelvis[0] + 0.01, 0.93 * pelvis[1] + 0.01, 0.025)  # the pelvis is ~0.92 as wide there
    tank_r = b.tank_diameter_m / 2
    tank_x = -(half_depth + 0.03 + tank_r)
    tank_top = shoulder_z + 0.04
    tank_z = tank_top - b.tank_length_m / 2
    head_z = b.neck_m + b.head_m / 2  # head centre above the Thorax keypoint
    hood = (0.44 * b.head_m, b.head_width_m / 2, b.head_m / 2)
    face_x = 0.55 * hood[0]
    mask_z = b.neck_m + 0.62 * b.head_m
    mouth_z = b.neck_m + 0.22 * b.head_m
    front = hood[0] * 0.92
    trunk = {name: _hinge(name, axis, rng) for name, axis, rng in _TRUNK_HINGES}
    arms = "".join(_arm_xml(side, s, b, look, shoulder_z) for side, s in _SIDES)
    legs = "".join(_leg_xml(side, s, b, look) for side, s in _SIDES)
    def strap(s: float) -> str:  # over the shoulder from the back, down the chest
        back = (-half_depth, s * 0.32 * b.shoulder_width_m, shoulder_z + 0.02)
        front = (0.5 * half_depth, s * 0.3 * b.shoulder_width_m, shoulder_z - 0.22)
        return _f(*back, *front)

    straps = "".join(
        f"""
      <geom name="diver_bcd_{side}_strap_geom" type="capsule" size="0.022" fromto="{strap(s)}"
            rgba="{_rgba(look.accent_rgba)}"/>"""
        for side, s in _SIDES
    )
    home_qpos = _f(0, 0, 0, 1, 0, 0, 0, *([0.0] * len(HINGE_NAMES)))
    return f"""<mujoco model="diver">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2" density="1000"/>
      <site group="4" size="0.01" rgba="1 0.2 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <body name="diver_pelvis" childclass="visual">
      <freejoint name="diver_root"/>
      <site name="kp_Hip"/>
      <geom name="diver_pelvis_geom" type="ellipsoid" size="{_f(*pelvis)}"
            pos="{_f(0, 0, 0.1 * b.torso_m)}" rgba="{_rgba(look.suit_rgba)}"/>
      <geom name="diver_weight_belt_geom" type="ellipsoid" size="{_f(*belt)}"
            pos="{_f(0, 0, 0.22 * b.torso_m)}" rgba="{_rgba(look.gear_rgba)}"/>
      <geom name="diver_belt_buckle_geom" type="box" size="0.012 0.04 0.03"
            pos="{_f(belt[0], 0, 0.22 * b.torso_m)}" rgba="{_rgba(look.metal_rgba)}"/>
      <body name="diver_torso" pos="{_f(0, 0, lumbar_z)}">
        {trunk["diver_lumbar_flex"]}{trunk["diver_lumbar_lateral"]}{trunk["diver_lumbar_twist"]}
        <site name="kp_Spine" pos="{_f(0, 0, 0.5 * b.torso_m - lumbar_z)}"/>
        <site name="kp_Thorax" pos="{_f(0, 0, shoulder_z)}"/>
        <geom name="diver_abdomen_geom" type="ellipsoid"
              size="{_f(0.88 * half_depth, 0.4 * b.shoulder_width_m, 0.3 * b.torso_m)}"
              pos="{_f(0, 0, 0.15 * b.torso_m)}" rgba="{_rgba(look.suit_rgba)}"/>
        <geom name="diver_chest_geom" type="ellipsoid"
              size="{_f(half_depth, 0.5 * b.shoulder_width_m, 0.34 * b.torso_m)}"
              pos="{_f(0, 0, shoulder_z - 0.3 * b.torso_m)}" rgba="{_rgba(look.suit_rgba)}"/>
        <geom name="diver_bcd_jacket_geom" type="ellipsoid"
              size="{_f(half_depth + 0.015, 0.44 * b.shoulder_width_m, 0.27 * b.torso_m)}"
              pos="{_f(-0.01, 0, shoulder_z - 0.45 * b.torso_m)}" rgba="{_rgba(look.bcd_rgba)}"/>
        <geom name="diver_bcd_backplate_geom" type="box" size="{_f(0.015, 0.15, 0.3 * b.torso_m)}"
              pos="{_f(-half_depth - 0.015, 0, shoulder_z - 0.35 * b.torso_m)}" rgba="{_rgba(look.bcd_rgba)}"/>{straps}
        <geom name="diver_tank_geom" type="cylinder" size="{_f(tank_r, b.tank_length_m / 2)}"
              pos="{_f(tank_x, 0, tank_z)}" rgba="{_rgba(look.tank_rgba)}"/>
        <geom name="diver_tank_valve_geom" type="cylinder" size="0.025 0.035"
              pos="{_f(tank_x, 0, tank_top + 0.035)}" rgba="{_rgba(look.metal_rgba)}"/>
        <geom name="diver_first_stage_geom" type="box" size="0.03 0.04 0.03"
              pos="{_f(tank_x, 0, tank_top + 0.08)}" rgba="{_rgba(look.gear_rgba)}"/>
        <body name="diver_head" pos="{_f(0, 0, shoulder_z)}">
          {trunk["diver_neck_flex"]}{trunk["diver_neck_lateral"]}{trunk["diver_neck_twist"]}
          <site name="kp_Head" pos="{_f(0, 0, head_z)}"/>
          <geom name="diver_neck_geom" type="capsule" size="{_f(0.3 * b.head_width_m)}"
                fromto="{_f(0, 0, 0, 0, 0, b.neck_m + 0.2 * b.head_m)}" rgba="{_rgba(look.suit_rgba)}"/>
          <geom name="diver_hood_geom" type="ellipsoid" size="{_f(*hood)}"
                pos="{_f(0, 0, head_z)}" rgba="{_rgba(look.suit_rgba)}"/>
          <geom name="diver_face_geom" type="ellipsoid"
                size="{_f(0.55 * hood[0], 0.36 * b.head_width_m, 0.32 * b.head_m)}"
                pos="{_f(face_x, 0, b.neck_m + 0.45 * b.head_m)}" rgba="{_rgba(look.skin_rgba)}"/>
          <geom name="diver_mask_frame_geom" type="box" size="0.025 0.085 0.042"
                pos="{_f(front, 0, mask_z)}" rgba="{_rgba(look.mask_rgba)}"/>
          <geom name="diver_mask_lens_geom" type="box" size="0.006 0.075 0.032"
                pos="{_f(front + 0.027, 0, mask_z)}" rgba="{_rgba(look.lens_rgba)}"/>
          <geom name="diver_mask_strap_geom" type="cylinder" size="{_f(hood[1] + 0.004, 0.012)}"
                pos="{_f(0, 0, mask_z)}" rgba="{_rgba(look.mask_rgba)}"/>
          <geom name="diver_regulator_geom" type="cylinder" size="0.035 0.025" zaxis="1 0 0"
                pos="{_f(front + 0.02, 0, mouth_z)}" rgba="{_rgba(look.gear_rgba)}"/>
          <geom name="diver_regulator_hose_geom" type="capsule" size="0.011"
                fromto="{_f(front + 0.01, -0.03, mouth_z, -0.05, -0.09, 0.0)}" rgba="{_rgba(look.gear_rgba)}"/>
        </body>{arms}
      </body>{legs}
    </body>
  </worldbody>
  <keyframe>
    <key name="home" qpos="{home_qpos}"/>
  </keyframe>
</mujoco>
"""


class DiverKinematics:
    """Owns the diver's own MjModel/MjData and computes its forward kinematics from a qpos.

    qpos layout: ``[x, y, z, qw, qx, qy, qz]`` of the pelvis in the world frame (m, unit
    quaternion), then the 26 hinge angles (rad) in :data:`HINGE_NAMES` order.
    """

    def __init__(self, body: DiverBody, appearance: DiverAppearance = DiverAppearance()) -> None:
        self.body = body
        self.appearance = appearance
        self.model = mujoco.MjModel.from_xml_string(diver_xml(body, appearance))
        self.data = mujoco.MjData(self.model)
        hinge_adr = [int(self.model.joint(name).qposadr[0]) for name in HINGE_NAMES]
        assert hinge_adr == list(range(ROOT_NQ, ROOT_NQ + len(HINGE_NAMES))), "hinge qpos order changed"
        self._kp_site_ids = np.array([self.model.site(f"kp_{name}").id for name in JOINT_NAMES])
        self._qpos = self.data.qpos
        self._home_qpos = self.model.key("home").qpos.copy()
        self.set_qpos(self._home_qpos)

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        del state["_qpos"]  # a view into data.qpos, which pickling would detach
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._qpos = self.data.qpos

    def set_qpos(self, qpos: np.ndarray) -> None:
        """Write a full qpos (length ``model.nq``) and run ``mujoco.mj_kinematics``."""
        if qpos.shape != self._qpos.shape:
            raise ValueError(f"diver qpos must have shape {self._qpos.shape}, got {qpos.shape}")
        self._qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)

    def joints_world(self) -> FloatArray:
        """(16, 3) keypoint positions (m, world frame) in ``JOINT_NAMES`` order; a copy."""
        return self.data.site_xpos[self._kp_site_ids]

    def home_qpos(self) -> FloatArray:
        """The ``home`` keyframe: standing upright at the world origin, all hinges at zero."""
        return self._home_qpos.copy()
