"""The simulated world: water volume, seafloor, the AUV with its cameras and the diver.

One MuJoCo model holds the scene. The AUV is a free body driven by thrust and Fossen
hydrodynamics (``world.auv``), stepped in a second, minimal model (joint, inertia and
collision box only) whose state is copied into the scene after each control step: every
body, geom and site of the scene would otherwise cost time in each of the 20 physics
substeps, where only the vehicle moves. The diver is articulated in its own kinematic model
(``world.diver``), animated by the motion library (``world.motion``); its bodies are
mirrored here as mocap bodies, so the diver is rendered, and collides with the AUV, while
adding no degrees of freedom to the physics step.

Frames: world z up, the surface at z = 0; AUV body x forward, y left, z up; camera frames
are OpenCV's (see :func:`diverfollow.geometry.opencv_camera_rotation`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np
from numba import njit

from diverfollow.camera import CameraIntrinsics, Projection, _project
from diverfollow.config import SUIT_COLOURS, Scenario
from diverfollow.geometry import FloatArray, cross3, mat_to_quat, opencv_camera_rotation, quat_to_mat, rot_z
from diverfollow.skeleton import NUM_JOINTS, SPINE, BodyFrame, _body_axes, body_frame, bone_lengths
from diverfollow.world.auv import Hydrodynamics
from diverfollow.world.auv_model import auv_body_xml, auv_default_classes_xml
from diverfollow.world.auv_params import AUVParams
from diverfollow.world.diver import DiverAppearance, DiverBody, DiverKinematics
from diverfollow.world.faults import CurrentGusts
from diverfollow.world.motion import DiverMotion, MotionConfig
from diverfollow.world.optics import visibility_range_m

ONBOARD_CAMERA = "onboard"
CHASE_CAMERA = "chase"
CHASE_SIZE = (640, 480)
#: A keypoint counts as occluded when the first surface on its camera ray lies this much
#: nearer than the joint centre (joint centres sit inside limbs about 5–10 cm thick).
OCCLUSION_MARGIN_M = 0.12
#: The AUV level and at rest 10 m deep (both world models hold its free joint first).
_HOME_KEYFRAME = '<keyframe><key name="home" qpos="0 0 -10 1 0 0 0"/></keyframe>'


class Pose(NamedTuple):
    """A rigid transform: ``rotation`` R_parent_child (3×3) and ``translation`` (3,) of the child origin."""

    rotation: FloatArray
    translation: FloatArray


class Keypoints2D(NamedTuple):
    """The diver's 16 joints in the onboard image: pixels (16, 2) and per-joint flags."""

    pixels: FloatArray
    in_image: np.ndarray
    occluded: np.ndarray


class StandoffGoal(NamedTuple):
    """Where the onboard camera should sit relative to the diver, and how far from it an episode may start.

    ``distance_m`` from the diver's Spine joint along the sight line, ``vertical_offset_m``
    above it, at ``bearing_deg`` around the diver's heading (0 in front of it, 180 behind,
    90 on its left); the start is that point plus Gaussian noise of ``start_jitter_m`` per axis.
    """

    distance_m: float
    bearing_deg: float
    vertical_offset_m: float
    start_jitter_m: float

    @classmethod
    def follow(cls, scenario: Scenario) -> StandoffGoal:
        """The follow task's goal: the scenario's ``follow.*`` keys."""
        f = scenario.follow
        return cls(f.standoff_m, f.bearing_deg, f.vertical_offset_m, f.start_jitter_m)


class _GroundTruth(NamedTuple):
    """Everything the accessors report about the current state, computed once per step."""

    current_world: FloatArray
    current_gust_world: FloatArray
    auv: Pose
    auv_velocity_body: FloatArray
    auv_angular_velocity_body: FloatArray
    camera_velocity_world: FloatArray
    joints_world: FloatArray
    camera: Pose
    joints_camera: FloatArray
    diver_pose_camera: Pose
    projection: Projection


@njit(cache=True)
def _camera_view(joints_world, R_world_cam, p_world_cam, fx, fy, cx, cy, u_max, v_max):  # type: ignore[no-untyped-def]
    """Joints in the camera frame, the torso frame there (NaN if degenerate) and their projection.

    One compiled call per step around the single implementations of the body frame
    (``skeleton._body_axes``) and of the projection (``camera._project``).
    """
    joints_camera = (joints_world - p_world_cam) @ R_world_cam
    rotation = np.empty((3, 3))
    if _body_axes(joints_camera, rotation) != 0:
        rotation[:] = np.nan
    pixels, in_front, in_image = _project(joints_camera, fx, fy, cx, cy, u_max, v_max)
    return joints_camera, rotation, pixels, in_front, in_image


class World:
    """The MuJoCo world of one scenario; :meth:`reset` draws a new diver and start state.

    The ground-truth accessors return arrays of the state after the last :meth:`reset` or
    :meth:`step`, computed once per step and shared between callers: do not modify them.
    """

    def __init__(
        self, scenario: Scenario, auv_params: AUVParams = AUVParams(), goal: StandoffGoal | None = None
    ) -> None:
        self.scenario = scenario
        #: Where the camera should sit relative to the diver (:meth:`goal_world`); the follow goal unless given.
        self.goal = StandoffGoal.follow(scenario) if goal is None else goal
        self.auv_params = auv_params
        self.dt = 1.0 / scenario.episode.control_hz
        self.substeps = scenario.substeps
        self.intrinsics = CameraIntrinsics(scenario.camera.width, scenario.camera.height, scenario.camera.fovy_deg)
        #: How far the water lets the camera see the diver (m): the 2 % contrast range of a black
        #: target in the scenario's ``water.*`` (:func:`~diverfollow.world.optics.visibility_range_m`).
        self.visibility_range_m = visibility_range_m(scenario.water)
        self._diver = DiverKinematics(DiverBody.from_height(scenario.diver.height_m), self._appearance())
        self.model = mujoco.MjModel.from_xml_string(self._scene_xml())
        self.data = mujoco.MjData(self.model)
        self.physics_model = mujoco.MjModel.from_xml_string(self._physics_xml())
        self.physics_data = mujoco.MjData(self.physics_model)
        self.hydro = Hydrodynamics(
            auv_params, self.physics_model, "auv", failed_thruster=scenario.faults.failed_thruster
        )
        for model in (self.model, self.physics_model):
            if model.jnt_qposadr[model.joint("auv_root").id] != 0:
                raise RuntimeError("the AUV's free joint must come first in every world model")
        self._auv_body = self.model.body("auv").id
        self._auv_geoms = {g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == self._auv_body}
        self._camera_id = self.model.camera(ONBOARD_CAMERA).id
        self._camera_mount = Pose(
            opencv_camera_rotation(quat_to_mat(self.model.cam_quat[self._camera_id])),
            self.model.cam_pos[self._camera_id].copy(),
        )
        mirror_bodies = [self.model.body(f"mirror_{i}").id for i in range(1, self._diver.model.nbody)]
        if list(self.model.body_mocapid[mirror_bodies]) != list(range(len(mirror_bodies))):
            raise RuntimeError("the diver's mirror bodies must be the scene's mocap bodies, in the diver's order")
        self._mirror_geoms = np.array([self.model.geom(f"mirror_geom_{g}").id for g in range(self._diver.model.ngeom)])
        self._diver_geom_set = set(self._mirror_geoms.tolist())
        self._floor_z = -scenario.water.seafloor_depth_m
        self._hull_radius = float(np.linalg.norm(auv_params.hull_half_extents))
        self.time = 0.0
        self.motion: DiverMotion | None = None
        self._current_phase = np.zeros(2)
        self._gusts = CurrentGusts(scenario.faults.current_gust_mps)
        self._drift = np.zeros(3)
        self._truth: _GroundTruth | None = None

    # ------------------------------------------------------------------ building
    def _appearance(self) -> DiverAppearance:
        return DiverAppearance(suit_rgba=SUIT_COLOURS[self.scenario.diver.suit_colour])

    def _camera_xml(self) -> str:
        cam = self.scenario.camera
        pitch = math.radians(cam.mount_pitch_deg)
        up = (math.sin(pitch), 0.0, math.cos(pitch))
        return (
            f'<camera name="{ONBOARD_CAMERA}" pos="{cam.mount_x_m:g} 0 {cam.mount_z_m:g}" '
            f'xyaxes="0 -1 0 {up[0]:.9f} {up[1]:g} {up[2]:.9f}" fovy="{cam.fovy_deg:g}"/>'
            f'<camera name="{CHASE_CAMERA}" pos="-2.2 -0.6 0.9" xyaxes="0.26 -0.97 0 0.3 0.08 0.95" fovy="70"/>'
            '<light name="auv_lamp" mode="track" pos="0.25 0 0.05" dir="1 0 -0.1" directional="false" '
            'cutoff="50" exponent="6" diffuse="0.35 0.35 0.35" castshadow="false"/>'
        )

    def _mirror_xml(self) -> str:
        """Mocap copies of the diver's bodies and geoms (poses are written every step)."""
        m = self._diver.model
        bodies = []
        for b in range(1, m.nbody):
            geoms = []
            for g in np.flatnonzero(m.geom_bodyid == b):
                size = " ".join(f"{v:.6g}" for v in m.geom_size[g])
                pos = " ".join(f"{v:.6g}" for v in m.geom_pos[g])
                quat = " ".join(f"{v:.9g}" for v in m.geom_quat[g])
                rgba = " ".join(f"{v:.4g}" for v in m.geom_rgba[g])
                gtype = mujoco.mjtGeom(m.geom_type[g]).name.removeprefix("mjGEOM_").lower()
                geoms.append(
                    f'<geom name="mirror_geom_{g}" type="{gtype}" size="{size}" pos="{pos}" quat="{quat}" '
                    f'rgba="{rgba}" contype="0" conaffinity="1" group="1"/>'
                )
            bodies.append(f'<body name="mirror_{b}" mocap="true" pos="0 0 -10">{"".join(geoms)}</body>')
        return "".join(bodies)

    def _options_xml(self) -> str:
        dt = 1.0 / self.scenario.episode.physics_hz
        return f"""<compiler angle="radian" autolimits="true"/>
  <option timestep="{dt:.9g}" integrator="Euler" gravity="0 0 -9.81" density="0" viscosity="0">
    <flag contact="disable"/>
  </option>
  <default>
    {auv_default_classes_xml()}
  </default>"""

    def _physics_xml(self) -> str:
        return f"""<mujoco model="diverfollow_physics">
  {self._options_xml()}
  <worldbody>{auv_body_xml(self.auv_params, visuals=False)}</worldbody>
  {_HOME_KEYFRAME}
</mujoco>"""

    def _scene_xml(self) -> str:
        s = self.scenario
        offw = max(s.camera.width, CHASE_SIZE[0])
        offh = max(s.camera.height, CHASE_SIZE[1])
        floor = -s.water.seafloor_depth_m
        return f"""
<mujoco model="diverfollow_world">
  {self._options_xml()}
  <statistic extent="1" center="0 0 -10"/>
  <visual>
    <global offwidth="{offw}" offheight="{offh}" fovy="60"/>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
    <map znear="0.05" zfar="80" fogstart="0" fogend="30" haze="0"/>
    <rgba fog="0.04 0.22 0.33 1"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.25 0.25 0.25" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="water_sky" type="skybox" builtin="gradient" rgb1="0.10 0.38 0.50" rgb2="0.01 0.06 0.10"
             width="64" height="64"/>
    <texture name="sand" type="2d" builtin="flat" rgb1="0.78 0.72 0.55" rgb2="0.55 0.50 0.38" mark="random"
             random="0.08" width="256" height="256"/>
    <material name="seafloor" texture="sand" texrepeat="40 40" reflectance="0" specular="0"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 0" dir="0.2 0.1 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="seafloor" type="plane" size="200 200 10" pos="0 0 {floor:g}" material="seafloor"
          contype="0" conaffinity="0" group="0"/>
    {auv_body_xml(self.auv_params, self._camera_xml())}
    {self._mirror_xml()}
  </worldbody>
  {_HOME_KEYFRAME}
</mujoco>"""

    # ------------------------------------------------------------------ episode
    def reset(self, rng: np.random.Generator) -> None:
        """Draw a diver, its motion and the AUV's start behind it; time restarts at 0."""
        s = self.scenario
        self._truth = None
        body = DiverBody.from_height(s.diver.height_m, rng=rng, variation=s.diver.height_variation)
        self._diver = DiverKinematics(body, self._appearance())
        self._copy_mirror_geometry()
        config = MotionConfig(
            speed_mps=s.diver.speed_mps,
            behaviours=s.diver.behaviours,
            mean_behaviour_duration_s=s.diver.behaviour_duration_s,
            depth_range_m=(s.diver.depth_min_m, s.diver.depth_max_m),
        )
        self.motion = DiverMotion(self._diver, config, rng)
        depth = rng.uniform(s.diver.depth_min_m + 1.0, s.diver.depth_max_m - 1.0)
        heading = rng.uniform(-math.pi, math.pi)
        qpos = self.motion.reset(np.array([0.0, 0.0, -depth]), heading)
        self._drift[:] = 0.0
        self._current_phase = rng.uniform(0.0, 2.0 * math.pi, size=2)
        # A child generator: the gusts' draws leave this rng's stream as it was.
        self._gusts.reset(rng.spawn(1)[0] if self._gusts.enabled else None)
        self._set_diver(qpos)

        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_resetData(self.physics_model, self.physics_data)
        jitter_m = self.goal.start_jitter_m
        goal = self.goal_world()
        jitter = rng.normal(0.0, jitter_m, size=3) if jitter_m > 0 else np.zeros(3)
        camera_start = goal + jitter
        to_diver = self._diver.joints_world()[SPINE] - camera_start
        yaw = math.atan2(to_diver[1], to_diver[0])
        # Level and facing the diver; the CG sits behind the camera by the mount offset.
        self.physics_data.qpos[0:3] = camera_start - rot_z(yaw) @ self._camera_mount.translation
        self.physics_data.qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        self._copy_vehicle_state()
        self.time = 0.0
        self._write_mocap()
        mujoco.mj_forward(self.model, self.data)
        self._refresh_truth()

    def show_still(self, diver: DiverKinematics, camera: Pose) -> None:
        """Show ``diver`` in the pose it holds and put the onboard camera at ``camera``, at rest.

        For labelled stills, such as the detector's training frames: no physics, no motion
        step, no current. ``diver`` is any diver model (its body sizes and suit colour
        replace this world's; its qpos, already set, is its pose in the world frame);
        ``camera`` is R_world_cam (OpenCV axes) and the optical centre (m, world): the AUV
        is placed so that its camera mount lands there. The ground-truth accessors and a
        render then show this state; :meth:`step` needs a :meth:`reset` first.
        """
        if diver.model.ngeom != len(self._mirror_geoms):
            raise ValueError(f"diver must have the world's {len(self._mirror_geoms)} geoms, got {diver.model.ngeom}")
        self._truth = None
        self.motion = None
        self._diver = diver
        self._copy_mirror_geometry()
        self.model.geom_rgba[self._mirror_geoms] = diver.model.geom_rgba
        self._drift[:] = 0.0
        self._gusts.reset(None)
        self.time = 0.0
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_resetData(self.physics_model, self.physics_data)
        R_world_body = camera.rotation @ self._camera_mount.rotation.T
        self.physics_data.qpos[0:3] = camera.translation - R_world_body @ self._camera_mount.translation
        self.physics_data.qpos[3:7] = mat_to_quat(R_world_body)
        self._copy_vehicle_state()
        self._write_mocap()
        mujoco.mj_forward(self.model, self.data)
        self._refresh_truth()

    @property
    def diver_geom_ids(self) -> np.ndarray:
        """Ids, in :attr:`model`, of the geoms that draw the diver (e.g. to mask it in a segmentation render)."""
        return self._mirror_geoms.copy()

    def goal_world(self) -> FloatArray:
        """Where the onboard camera should be (world frame, m), as the env's range is measured.

        At the :attr:`goal`'s bearing around the diver's heading, its vertical offset above the
        Spine joint and its distance from it along the sight line: the horizontal leg is
        √(distance² − offset²), at least 0.5 m. :meth:`reset` puts the camera (not the centre
        of gravity) there, plus the goal's start jitter. The follow goal (the default) is
        ``follow.standoff_m``, ``follow.bearing_deg`` and ``follow.vertical_offset_m``.
        """
        assert self.motion is not None, "reset() first"
        g = self.goal
        angle = self.motion.heading_rad + math.radians(g.bearing_deg)
        spine = self._diver.joints_world()[SPINE]
        horizontal = math.sqrt(max(g.distance_m**2 - g.vertical_offset_m**2, 0.25))
        return spine + np.array([horizontal * math.cos(angle), horizontal * math.sin(angle), g.vertical_offset_m])

    def _current_at(self, t: float) -> FloatArray:
        """Water current (m/s, world frame) at time ``t``: a constant flow plus a slow seeded variation."""
        c = self.scenario.current
        direction = math.radians(c.direction_deg)
        ax, ay = math.cos(direction), math.sin(direction)
        w = 2.0 * math.pi / c.variation_period_s
        along = c.speed_mps + c.variation_mps * math.sin(w * t + self._current_phase[0])
        across = 0.5 * c.variation_mps * math.sin(1.7 * w * t + self._current_phase[1])
        return np.array([along * ax - across * ay, along * ay + across * ax, 0.0])

    def current_world(self) -> FloatArray:
        """Water current (m/s, world frame) now: the mean current with its slow variation, plus any gust."""
        return self._state().current_world

    def current_gust_world(self) -> FloatArray:
        """The gust part of :meth:`current_world` now (m/s, world frame; zeros without ``faults.current_gust_mps``)."""
        return self._state().current_gust_world

    def step(self, command: FloatArray) -> None:
        """Apply the normalised body command (surge, sway, heave, yaw) for one control period."""
        assert self.motion is not None, "reset() first"
        current = self._state().current_world  # held over the control period
        self.hydro.step(self.physics_model, self.physics_data, command, current, self.substeps)
        self._copy_vehicle_state()
        self.time += self.dt
        self._drift += current * self.dt
        self._set_diver(self.motion.step(self.dt))
        self._write_mocap()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._refresh_truth()

    def _refresh_truth(self) -> None:
        joints_world = self._diver.joints_world()
        R = opencv_camera_rotation(self.data.cam_xmat[self._camera_id].reshape(3, 3))
        p = self.data.cam_xpos[self._camera_id].copy()
        k = self.intrinsics
        joints_camera, R_cam_diver, pixels, in_front, in_image = _camera_view(
            joints_world, R, p, k.fx, k.fy, k.cx, k.cy, k.width - 0.5, k.height - 0.5
        )
        if not math.isfinite(R_cam_diver[0, 0]):
            body_frame(joints_camera)  # raises with the reason the torso frame is undefined
        R_auv = self.data.xmat[self._auv_body].reshape(3, 3).copy()
        velocity = self.physics_data.qvel
        v_world, w_body = velocity[0:3].copy(), velocity[3:6].copy()
        gust = self._gusts.velocity(self.time)
        current = self._current_at(self.time)
        self._truth = _GroundTruth(
            current + gust if self._gusts.enabled else current,
            gust,
            Pose(R_auv, self.data.xpos[self._auv_body].copy()),
            v_world @ R_auv,
            w_body,
            v_world + R_auv @ cross3(w_body, self._camera_mount.translation),
            joints_world, Pose(R, p), joints_camera,
            Pose(R_cam_diver, joints_camera[SPINE].copy()), Projection(pixels, in_front, in_image),
        )

    def _state(self) -> _GroundTruth:
        if self._truth is None:
            raise RuntimeError("the world has no state yet: call reset() first")
        return self._truth

    def _copy_vehicle_state(self) -> None:
        """Mirror the stepped vehicle into the scene (both models hold the AUV's free joint first)."""
        self.data.qpos[0:7] = self.physics_data.qpos
        self.data.qvel[0:6] = self.physics_data.qvel

    def _set_diver(self, qpos: FloatArray) -> None:
        qpos = qpos.copy()
        qpos[0:3] += self._drift
        self._diver.set_qpos(qpos)

    def _copy_mirror_geometry(self) -> None:
        m = self._diver.model
        self.model.geom_size[self._mirror_geoms] = m.geom_size
        self.model.geom_pos[self._mirror_geoms] = m.geom_pos
        self.model.geom_quat[self._mirror_geoms] = m.geom_quat
        self.model.geom_rbound[self._mirror_geoms] = m.geom_rbound
        self.model.geom_aabb[self._mirror_geoms] = m.geom_aabb

    def _write_mocap(self) -> None:
        d = self._diver.data
        self.data.mocap_pos[:] = d.xpos[1:]
        self.data.mocap_quat[:] = d.xquat[1:]

    # ------------------------------------------------------------------ ground truth
    def diver_joints_world(self) -> FloatArray:
        """The diver's 16 joints (16, 3) in the world frame, skeleton order."""
        return self._state().joints_world

    def diver_velocity_world(self) -> FloatArray:
        """Velocity of the diver's root over ground: its swimming plus the current's drift (m/s)."""
        assert self.motion is not None, "reset() first"
        return self.motion.velocity_world + self.current_world()

    def diver_limb_lengths(self) -> FloatArray:
        """True lengths of the 8 scale-correction limbs (the prior measured on land)."""
        return self._diver.body.limb_lengths()

    def diver_bone_lengths(self) -> FloatArray:
        """True lengths of the diver's 15 bones (:func:`~diverfollow.skeleton.bone_lengths` order; measured on land).

        The segments are rigid: every bone keeps its length in every pose but Hip–Spine,
        which the torso's bend changes by about a millimetre.
        """
        return bone_lengths(self._state().joints_camera)

    @property
    def diver_height_m(self) -> float:
        """This episode's diver's actual body height (m, sole to crown), not the scenario's nominal one."""
        return self._diver.body.stature_m

    def camera_pose_world(self) -> Pose:
        """Onboard camera in the world: R_world_cam (OpenCV axes) and its position."""
        return self._state().camera

    def diver_joints_camera(self) -> FloatArray:
        """The diver's 16 joints (16, 3) in the onboard camera frame (OpenCV axes)."""
        return self._state().joints_camera

    def diver_body_frame_world(self) -> BodyFrame:
        """The diver's torso frame (DESIGN §4) in the world frame."""
        state = self._state()
        return BodyFrame(state.camera.rotation @ state.diver_pose_camera.rotation, state.joints_world[SPINE].copy())

    def diver_pose_camera(self) -> Pose:
        """The diver's torso frame (DESIGN §4) in the onboard camera frame: R_cam_diver, t_cam_diver."""
        return self._state().diver_pose_camera

    def diver_projection(self) -> Projection:
        """Pixels of the 16 joints in the onboard image with in-front and in-image flags."""
        return self._state().projection

    def diver_within_visibility(self) -> bool:
        """Whether the diver's Spine joint lies within :attr:`visibility_range_m` of the onboard camera."""
        return math.hypot(*self._state().diver_pose_camera.translation.tolist()) <= self.visibility_range_m

    def diver_keypoints_2d(self) -> Keypoints2D:
        """Projections of the 16 joints with in-image and occlusion flags (ray cast to each joint)."""
        cam = self.camera_pose_world()
        joints_world = self.diver_joints_world()
        projection = self.diver_projection()
        rays = joints_world - cam.translation
        distance = np.linalg.norm(rays, axis=1)
        hit_geom = np.full(NUM_JOINTS, -1, dtype=np.int32)
        hit_dist = np.zeros(NUM_JOINTS)
        mujoco.mj_multiRay(
            self.model, self.data, cam.translation, (rays / distance[:, None]).ravel(), None, 1, self._auv_body,
            hit_geom, hit_dist, None, NUM_JOINTS, float(distance.max() + 1.0),
        )
        occluded = (hit_geom >= 0) & (hit_dist < distance - OCCLUSION_MARGIN_M)
        return Keypoints2D(projection.pixels, projection.in_image, occluded)

    def auv_pose_world(self) -> Pose:
        """The AUV's body frame in the world: R_world_body and the CG's position (m)."""
        return self._state().auv

    def auv_velocity_body(self) -> tuple[FloatArray, FloatArray]:
        """AUV linear (m/s) and angular (rad/s) velocity in its body frame (what a DVL and gyro give)."""
        state = self._state()
        return state.auv_velocity_body, state.auv_angular_velocity_body

    def camera_velocity_world(self) -> FloatArray:
        """Velocity over ground (m/s, world frame) of the onboard camera's optical centre."""
        return self._state().camera_velocity_world

    def camera_mount(self) -> Pose:
        """The onboard camera in the AUV body frame: R_body_cam (OpenCV axes) and its position (m)."""
        return self._camera_mount

    def auv_depth(self) -> float:
        return -float(self._state().auv.translation[2])

    def collision(self) -> str | None:
        """What the AUV touches, if anything: 'diver', 'seafloor' or 'surface'.

        Contacts are off in the physics step (a collision ends the episode, so no contact
        response is needed, and the narrow phase against ~40 diver geoms would cost more than
        the vehicle itself); this runs MuJoCo's collision detection once, at the current state.
        """
        x, y, z = self.data.xpos[self._auv_body].tolist()
        hx, hy, hz = self.diver_joints_world()[0].tolist()
        # No part of the diver reaches further from its hip than its height (fins included),
        # so the narrow phase is only run when the hulls can touch.
        reach = self._diver.body.height_m + self._hull_radius
        if (x - hx) ** 2 + (y - hy) ** 2 + (z - hz) ** 2 < reach * reach:
            options = self.model.opt
            options.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            try:
                mujoco.mj_collision(self.model, self.data)
            finally:
                options.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
            for i in range(self.data.ncon):
                contact = self.data.contact[i]
                pair = {int(contact.geom1), int(contact.geom2)}
                if pair & self._auv_geoms and pair & self._diver_geom_set:
                    return "diver"
        if z - self._hull_radius < self._floor_z:
            return "seafloor"
        if z + self._hull_radius > 0.0:
            return "surface"
        return None
