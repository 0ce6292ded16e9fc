"""The diver model (proportions, MJCF, keypoints) and its procedural motion."""

from __future__ import annotations

import copy
import math
import pickle
import tracemalloc
import warnings

import mujoco
import numpy as np
import pytest

from diverfollow.geometry import mat_to_quat, quat_to_mat, rotation_angle, wrap_angle
from diverfollow.skeleton import (
    HEAD,
    HIP,
    JOINT_NAMES,
    LELBOW,
    LIMBS,
    LSHOULDER,
    RELBOW,
    RSHOULDER,
    THORAX,
    body_frame,
)
from diverfollow.world.diver import (
    BODY_FRACTIONS,
    FIN_LENGTH_RANGE_M,
    HINGE_NAMES,
    ROOT_NQ,
    DiverAppearance,
    DiverBody,
    DiverKinematics,
    diver_xml,
)
from diverfollow.world.motion import BEHAVIOUR_SPECS, BEHAVIOURS, DiverMotion, MotionConfig

DT = 0.1
PRIMITIVES = {
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    mujoco.mjtGeom.mjGEOM_CYLINDER,
    mujoco.mjtGeom.mjGEOM_BOX,
}


@pytest.fixture(scope="module")
def kinematics() -> DiverKinematics:
    return DiverKinematics(DiverBody.from_height(1.75, np.random.default_rng(3)))


def random_qpos(kin: DiverKinematics, rng: np.random.Generator) -> np.ndarray:
    """A random pose: random root pose, every hinge uniform in its range."""
    q = kin.home_qpos()
    q[:3] = rng.uniform(-5.0, 5.0, 3)
    q[3:7] = mat_to_quat(quat_to_mat(rng.standard_normal(4)))
    ranges = kin.model.jnt_range[1:]
    q[ROOT_NQ:] = rng.uniform(ranges[:, 0], ranges[:, 1])
    return q


def run(motion: DiverMotion, kin: DiverKinematics, seconds: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Step ``seconds`` at DT; returns the qpos sequence, the joints sequence and behaviours."""
    qpos, joints, behaviours = [], [], []
    for _ in range(round(seconds / DT)):
        q = motion.step(DT)
        kin.set_qpos(q)
        qpos.append(q)
        joints.append(kin.joints_world())
        behaviours.append(motion.behaviour)
    return np.array(qpos), np.array(joints), behaviours


def forced(kin: DiverKinematics, behaviour: str, seed: int = 0, depth: float = 12.0) -> DiverMotion:
    """A motion that only ever runs ``behaviour``, reset at ``depth`` (m) heading along x."""
    motion = DiverMotion(kin, MotionConfig(behaviours=(behaviour,)), np.random.default_rng(seed))
    kin.set_qpos(motion.reset(np.array([0.0, 0.0, -depth]), 0.0))
    return motion


def torso_elevation(joints: np.ndarray) -> np.ndarray:
    """Angle (rad) of the Hip→Thorax axis above the horizontal, per frame."""
    axis = joints[:, THORAX] - joints[:, HIP]
    return np.arcsin(axis[:, 2] / np.linalg.norm(axis, axis=1))


# ----------------------------------------------------------------------------- the model
@pytest.mark.parametrize("height", [1.55, 1.75, 1.95])
def test_model_compiles_and_runs_kinematics_without_warnings(height: float) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        kin = DiverKinematics(DiverBody.from_height(height))
        kin.set_qpos(random_qpos(kin, np.random.default_rng(0)))
    assert all(w.number == 0 for w in kin.data.warning)
    assert kin.model.nq == ROOT_NQ + len(HINGE_NAMES) == 33
    assert kin.model.body(1).name == "diver_pelvis"
    assert kin.model.joint(0).name == "diver_root" and kin.model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    for name in JOINT_NAMES:
        assert kin.model.site(f"kp_{name}").id >= 0
    assert kin.model.key("home").id == 0


def test_every_element_is_named_and_every_geom_is_a_visual_primitive(kinematics: DiverKinematics) -> None:
    m = kinematics.model
    for kind, count in [
        (mujoco.mjtObj.mjOBJ_BODY, m.nbody),
        (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
        (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
        (mujoco.mjtObj.mjOBJ_SITE, m.nsite),
    ]:
        names = [mujoco.mj_id2name(m, kind, i) for i in range(1 if kind == mujoco.mjtObj.mjOBJ_BODY else 0, count)]
        assert all(names), f"unnamed {kind}"
        assert len(set(names)) == len(names)
    assert set(m.geom_type.tolist()) <= PRIMITIVES
    assert m.nmat == m.ntex == m.nmesh == 0
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()
    assert (m.jnt_limited[1:] == 1).all()
    geom_names = {m.geom(i).name for i in range(m.ngeom)}
    equipment = ("tank", "bcd_jacket", "l_fin_blade", "r_fin_blade", "mask_lens", "regulator", "weight_belt")
    for part in equipment:
        assert f"diver_{part}_geom" in geom_names


def test_appearance_colours_reach_the_geoms() -> None:
    look = DiverAppearance(suit_rgba=(0.9, 0.1, 0.1, 1.0), tank_rgba=(0.1, 0.9, 0.1, 1.0))
    kin = DiverKinematics(DiverBody.from_height(1.75), look)
    np.testing.assert_allclose(kin.model.geom("diver_l_thigh_geom").rgba, look.suit_rgba)
    np.testing.assert_allclose(kin.model.geom("diver_tank_geom").rgba, look.tank_rgba)
    assert diver_xml(kin.body, look).startswith('<mujoco model="diver">')


def test_equipment_dimensions(kinematics: DiverKinematics) -> None:
    m, body = kinematics.model, kinematics.body
    radius, half_length = m.geom("diver_tank_geom").size[:2]
    assert 2 * radius == pytest.approx(0.18) and 2 * half_length == pytest.approx(0.66)
    kinematics.set_qpos(kinematics.home_qpos())
    tank = kinematics.data.geom_xpos[m.geom("diver_tank_geom").id]
    assert tank[0] < -body.chest_depth_m / 2  # on the back
    J = kinematics.joints_world()
    assert J[HIP, 2] < tank[2] < J[THORAX, 2]  # between the shoulder blades, not the hips
    # the fin tip lies fin_length past the ankle, along the foot
    blade = m.geom("diver_l_fin_blade_geom")
    tip_x = blade.pos[0] + blade.size[0]
    assert tip_x == pytest.approx(body.fin_length_m)
    assert FIN_LENGTH_RANGE_M[0] <= body.fin_length_m <= FIN_LENGTH_RANGE_M[1]


def test_home_pose_is_the_h36m_skeleton_in_the_diver_frame(kinematics: DiverKinematics) -> None:
    kinematics.set_qpos(kinematics.home_qpos())
    J = kinematics.joints_world()
    np.testing.assert_allclose(J[HIP], 0.0, atol=1e-12)
    assert J[HIP, 2] < J[JOINT_NAMES.index("Spine"), 2] < J[THORAX, 2] < J[HEAD, 2]  # z up
    assert J[LSHOULDER, 1] > 0 > J[RSHOULDER, 1]  # y to the diver's left
    assert J[JOINT_NAMES.index("LAnkle"), 2] < J[JOINT_NAMES.index("LKnee"), 2] < J[JOINT_NAMES.index("LHip"), 2]
    frame = body_frame(J)
    np.testing.assert_allclose(frame.rotation[:, 0], [0, 0, 1], atol=1e-12)  # spine up
    np.testing.assert_allclose(frame.rotation[:, 2], [1, 0, 0], atol=1e-12)  # chest forward (x)
    returned = kinematics.joints_world()
    returned[:] = 0.0
    assert np.any(kinematics.joints_world() != 0.0), "joints_world must return a copy"


def test_body_frame_is_right_handed_and_orthonormal(kinematics: DiverKinematics) -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        kinematics.set_qpos(random_qpos(kinematics, rng))
        R = body_frame(kinematics.joints_world()).rotation
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_limb_lengths_equal_keypoint_distances_in_any_pose(kinematics: DiverKinematics) -> None:
    rng = np.random.default_rng(2)
    expected = kinematics.body.limb_lengths()
    assert expected.shape == (len(LIMBS),)
    for qpos in [kinematics.home_qpos()] + [random_qpos(kinematics, rng) for _ in range(10)]:
        kinematics.set_qpos(qpos)
        J = kinematics.joints_world()
        measured = np.array([np.linalg.norm(J[a] - J[b]) for a, b in LIMBS])
        np.testing.assert_allclose(measured, expected, rtol=0, atol=1e-9)
    J = kinematics.joints_world()
    assert np.linalg.norm(J[LSHOULDER] - J[RSHOULDER]) == pytest.approx(kinematics.body.shoulder_joint_spacing_m)


def test_proportions_follow_drillis_and_contini_within_the_variation() -> None:
    for height in (1.55, 1.75, 1.95):
        nominal = DiverBody.from_height(height)
        for name, fraction in BODY_FRACTIONS.items():
            assert getattr(nominal, name) == pytest.approx(fraction * height, rel=1e-12)
    variation, bodies = 0.03, []
    for seed in range(30):
        body = DiverBody.from_height(1.8, np.random.default_rng(seed), variation)
        bodies.append(body)
        for name, fraction in BODY_FRACTIONS.items():
            assert abs(getattr(body, name) / (fraction * 1.8) - 1.0) <= 2 * variation + 1e-12
        assert FIN_LENGTH_RANGE_M[0] <= body.fin_length_m <= FIN_LENGTH_RANGE_M[1]
    limbs = np.array([b.limb_lengths() for b in bodies])
    assert np.all(limbs.std(axis=0) > 0.005 * limbs.mean(axis=0)), "divers must not share one skeleton"
    assert DiverBody.from_height(1.8, np.random.default_rng(7)) == DiverBody.from_height(1.8, np.random.default_rng(7))


@pytest.mark.parametrize("height", [2.3, 1.2, float("nan")])
def test_height_out_of_range_is_refused(height: float) -> None:
    with pytest.raises(ValueError, match=r"diver\.height_m must be in \[1\.55, 1\.95\] m, got"):
        DiverBody.from_height(height)


def test_set_qpos_checks_the_shape(kinematics: DiverKinematics) -> None:
    with pytest.raises(ValueError, match="shape"):
        kinematics.set_qpos(np.zeros(7))


# ----------------------------------------------------------------------------- the motion
def test_same_seed_same_motion_bit_for_bit(kinematics: DiverKinematics) -> None:
    def sequence(seed: int) -> np.ndarray:
        motion = DiverMotion(kinematics, MotionConfig(mean_behaviour_duration_s=4.0), np.random.default_rng(seed))
        first = motion.reset(np.array([1.0, 2.0, -10.0]), 0.5)
        return np.array([first] + [motion.step(DT) for _ in range(1500)])

    a, b, c = sequence(11), sequence(11), sequence(12)
    assert a.shape == (1501, kinematics.model.nq)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_pickled_or_copied_motion_and_kinematics_continue_identically(kinematics: DiverKinematics) -> None:
    motion = DiverMotion(kinematics, MotionConfig(mean_behaviour_duration_s=3.0), np.random.default_rng(6))
    kinematics.set_qpos(motion.reset(np.array([0.0, 0.0, -10.0]), 0.0))
    run(motion, kinematics, 5.0)
    clones = [pickle.loads(pickle.dumps((kinematics, motion))), copy.deepcopy((kinematics, motion))]
    for clone_kin, clone_motion in clones:
        qpos, joints, _ = run(clone_motion, clone_kin, 10.0)
        expected_qpos, expected_joints, _ = run(copy.deepcopy(motion), kinematics, 10.0)
        assert np.array_equal(qpos, expected_qpos)
        assert np.array_equal(joints, expected_joints)


def test_step_returns_a_fresh_array_and_the_position_integrates_the_velocity(kinematics: DiverKinematics) -> None:
    motion = forced(kinematics, "swim")
    q0 = motion.step(DT)
    velocity = motion.velocity_world
    q1 = motion.step(DT)
    assert q0 is not q1 and not np.array_equal(q0, q1)
    np.testing.assert_allclose((q1[:3] - q0[:3]) / DT, motion.velocity_world, atol=1e-12)
    assert np.linalg.norm(velocity) == pytest.approx(np.linalg.norm(motion.velocity_world), rel=0.05)


def test_swimming_speed_depth_trim_and_smoothness(kinematics: DiverKinematics) -> None:
    config = MotionConfig(speed_mps=0.35, behaviours=("swim",))
    motion = DiverMotion(kinematics, config, np.random.default_rng(5))
    motion.reset(np.array([0.0, 0.0, -12.0]), 0.0)
    speeds = []
    qpos, joints = [], []
    for _ in range(600):
        q = motion.step(DT)
        kinematics.set_qpos(q)
        qpos.append(q)
        joints.append(kinematics.joints_world())
        speeds.append(np.linalg.norm(motion.velocity_world))
    qpos, joints = np.array(qpos), np.array(joints)
    assert np.mean(speeds) == pytest.approx(0.35, rel=0.2)
    depth = -qpos[:, 2]
    assert np.all((depth >= 4.0) & (depth <= 20.0))
    assert np.all(np.abs(np.degrees(torso_elevation(joints))) <= 25.0)
    assert_smooth(qpos)


def assert_smooth(qpos: np.ndarray) -> None:
    """No jumps: bounded change per DT of every hinge, of the root position and rotation."""
    hinge_step = np.abs(np.diff(qpos[:, ROOT_NQ:], axis=0))
    assert hinge_step.max() < 0.4, f"a hinge moved {hinge_step.max():.2f} rad in {DT} s"
    assert np.linalg.norm(np.diff(qpos[:, :3], axis=0), axis=1).max() < 0.15
    turns = [rotation_angle(quat_to_mat(a), quat_to_mat(b)) for a, b in zip(qpos[:-1, 3:7], qpos[1:, 3:7], strict=True)]
    assert max(turns) < 0.25


def test_flutter_kick_runs_at_half_to_one_hertz_with_legs_in_antiphase(kinematics: DiverKinematics) -> None:
    motion = forced(kinematics, "swim", seed=8)
    qpos, _, _ = run(motion, kinematics, 60.0)
    left = qpos[:, ROOT_NQ + HINGE_NAMES.index("diver_l_hip_flex")]
    right = qpos[:, ROOT_NQ + HINGE_NAMES.index("diver_r_hip_flex")]
    spectrum = np.abs(np.fft.rfft(left - left.mean()))
    frequencies = np.fft.rfftfreq(left.size, DT)
    assert 0.5 <= frequencies[np.argmax(spectrum)] <= 1.0
    assert np.corrcoef(left, right)[0, 1] < -0.9
    knee = qpos[:, ROOT_NQ + HINGE_NAMES.index("diver_l_knee")]
    assert np.ptp(knee) > math.radians(15.0), "the kick flexes the knees"


def test_motion_stays_in_joint_ranges_and_depth_range_and_is_smooth(kinematics: DiverKinematics) -> None:
    config = MotionConfig(depth_range_m=(4.0, 7.0), mean_behaviour_duration_s=5.0, speed_mps=0.8)
    motion = DiverMotion(kinematics, config, np.random.default_rng(9))
    motion.reset(np.array([0.0, 0.0, -5.0]), 0.0)
    qpos, _, behaviours = run(motion, kinematics, 1200.0)
    assert set(behaviours) == set(BEHAVIOURS)
    depth = -qpos[:, 2]
    assert depth.min() >= 4.0 and depth.max() <= 7.0
    ranges = kinematics.model.jnt_range[1:]
    assert np.all(qpos[:, ROOT_NQ:] >= ranges[:, 0] - 1e-12) and np.all(qpos[:, ROOT_NQ:] <= ranges[:, 1] + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(qpos[:, 3:7], axis=1), 1.0, atol=1e-12)
    assert_smooth(qpos)


def test_upright(kinematics: DiverKinematics) -> None:
    _, joints, _ = run(forced(kinematics, "upright"), kinematics, 30.0)
    assert np.all(np.degrees(torso_elevation(joints)) > 70.0)
    assert np.all(joints[:, HEAD, 2] > joints[:, HIP, 2])


def test_head_down(kinematics: DiverKinematics) -> None:
    _, joints, _ = run(forced(kinematics, "head_down"), kinematics, 30.0)
    assert np.all(joints[:, HEAD, 2] < joints[:, HIP, 2] - 0.3)


def test_roll_sweeps_the_body_frame_about_the_spine(kinematics: DiverKinematics) -> None:
    _, joints, _ = run(forced(kinematics, "roll"), kinematics, 20.0)
    angles = []
    for J in joints:
        R = body_frame(J).rotation
        spine, chest = R[:, 0], R[:, 2]
        down = np.array([0.0, 0.0, -1.0]) - spine * -spine[2]  # world down, ⊥ to the spine
        angles.append(math.atan2(np.dot(np.cross(down, chest), spine), np.dot(down, chest)))
    assert np.ptp(np.unwrap(angles)) > math.pi


def test_turn_changes_heading_and_banks_into_the_turn(kinematics: DiverKinematics) -> None:
    motion = forced(kinematics, "turn", seed=4)
    headings, rates, shoulder_drop = [], [], []
    for _ in range(100):
        before = motion.heading_rad
        kinematics.set_qpos(motion.step(DT))
        J = kinematics.joints_world()
        rates.append(wrap_angle(motion.heading_rad - before))
        shoulder_drop.append(J[RSHOULDER, 2] - J[LSHOULDER, 2])  # > 0: left shoulder lower
        headings.append(motion.heading_rad)
    assert abs(np.sum(rates)) > math.radians(45.0)
    turning = np.abs(rates) > math.radians(0.5)
    assert np.all(np.sign(shoulder_drop)[turning] == np.sign(rates)[turning])


@pytest.mark.parametrize("seed", range(3))
def test_climb_and_descend_change_depth_and_pitch_the_body(kinematics: DiverKinematics, seed: int) -> None:
    # Paths climb or descend at 20–35°; the trimmed diver's slightly arched back lifts the
    # Hip→Thorax axis by a few degrees more.
    qpos, joints, _ = run(forced(kinematics, "climb", seed, depth=15.0), kinematics, 8.0)
    assert -qpos[-1, 2] < 15.0 - 0.5
    assert np.degrees(torso_elevation(joints[-30:])).mean() > 12.0
    qpos, joints, _ = run(forced(kinematics, "descend", seed, depth=8.0), kinematics, 8.0)
    assert -qpos[-1, 2] > 8.0 + 0.5
    assert np.degrees(torso_elevation(joints[-30:])).mean() < -5.0


def test_stop_glides_to_rest(kinematics: DiverKinematics) -> None:
    motion = DiverMotion(kinematics, MotionConfig(behaviours=("swim", "stop")), np.random.default_rng(2))
    motion.reset(np.array([0.0, 0.0, -12.0]), 0.0)
    speeds, behaviours = [], []
    for _ in range(3000):
        motion.step(DT)
        speeds.append(np.linalg.norm(motion.velocity_world[:2]))
        behaviours.append(motion.behaviour)
    starts = [i for i in range(1, len(behaviours)) if behaviours[i] == "stop" != behaviours[i - 1]]
    assert starts, "no swim → stop transition in the run"
    i = starts[0]
    glide = np.array(speeds[i : i + 30])
    assert np.all(np.diff(glide) < 1e-12), "the speed decays monotonically"
    assert glide[5] > 0.5 * glide[0], "a glide, not a halt"
    if behaviours[i + 100] == "stop":
        assert speeds[i + 100] < 0.05


def test_hover_holds_station_and_sculls(kinematics: DiverKinematics) -> None:
    qpos, _, _ = run(forced(kinematics, "hover"), kinematics, 30.0)
    assert np.ptp(qpos[:, 2]) < 0.1
    assert np.linalg.norm(qpos[-1, :2] - qpos[0, :2]) < 0.05
    ankle = qpos[:, ROOT_NQ + HINGE_NAMES.index("diver_l_ankle")]
    assert np.std(ankle) > math.radians(3.0)


@pytest.mark.parametrize("seed", range(4))
def test_gesture_raises_one_arm_and_relaxes_the_other(kinematics: DiverKinematics, seed: int) -> None:
    _, joints, _ = run(forced(kinematics, "gesture", seed=seed), kinematics, 5.0)
    J = joints[-1]
    down = J[HIP] - J[THORAX]

    def raised(shoulder: int, elbow: int) -> float:
        arm = J[elbow] - J[shoulder]
        return math.degrees(math.acos(np.dot(arm, down) / np.linalg.norm(arm) / np.linalg.norm(down)))

    angles = sorted([raised(LSHOULDER, LELBOW), raised(RSHOULDER, RELBOW)])
    assert angles[1] > 55.0 and angles[0] < 40.0


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_each_behaviour_can_be_forced(kinematics: DiverKinematics, behaviour: str) -> None:
    qpos, _, behaviours = run(forced(kinematics, behaviour), kinematics, 20.0)
    assert set(behaviours) == {behaviour}
    assert_smooth(qpos)


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_each_bout_starts_at_the_speed_and_climb_its_spec_draws(kinematics: DiverKinematics, behaviour: str) -> None:
    """reset() starts the first bout established: its speed and climb are the spec's draws."""
    spec = BEHAVIOUR_SPECS[behaviour]
    cruise = MotionConfig().speed_mps
    for seed in range(8):
        motion = forced(kinematics, behaviour, seed=seed, depth=12.0)
        v = motion.velocity_world
        horizontal = math.hypot(v[0], v[1])
        if spec.swims:
            low, high = (cruise * spec.speed_factor * f for f in (2.0 - 1.15, 1.15))
            climb = math.atan2(v[2], horizontal)  # the breathing bob is off while swimming
            speed = math.hypot(horizontal, v[2])
            assert low - 1e-12 <= speed <= high + 1e-12, (seed, speed, low, high)
            drawn = (0.0, 0.0) if spec.climb_deg is None else sorted(spec.climb_sign * c for c in spec.climb_deg)
            wander = 2.0 * spec.climb_wander_deg  # the wander is clipped at 2 sigma
            assert drawn[0] - wander - 1e-9 <= math.degrees(climb) <= drawn[1] + wander + 1e-9, (seed, climb)
        else:
            assert horizontal < 1e-12, (seed, v)


def test_config_and_reset_are_validated(kinematics: DiverKinematics) -> None:
    with pytest.raises(ValueError, match=r"MotionConfig\.speed_mps must be in \[0, 1\] m/s, got 1.5"):
        MotionConfig(speed_mps=1.5)
    with pytest.raises(ValueError, match="unknown behaviour 'dance'"):
        MotionConfig(behaviours=("swim", "dance"))
    with pytest.raises(ValueError, match=r"MotionConfig\.kick_frequency_hz must be in \[0.5, 1\] Hz, got 2.0"):
        MotionConfig(kick_frequency_hz=2.0)
    with pytest.raises(ValueError, match=r"MotionConfig\.depth_range_m must be \(min, max\) m with .* max - min >= 2"):
        MotionConfig(depth_range_m=(10.0, 9.0))
    motion = DiverMotion(kinematics, MotionConfig(), np.random.default_rng(0))
    with pytest.raises(RuntimeError, match="before reset"):
        motion.step(DT)
    with pytest.raises(ValueError, match="depth"):
        motion.reset(np.array([0.0, 0.0, -1.0]), 0.0)


def test_a_long_swim_holds_memory_flat_and_every_pose_finite(kinematics: DiverKinematics) -> None:
    """10,000 steps (1,000 s, every behaviour in turn) keep nothing per step and stay finite.

    The speed figure lives in the bench (``env_steps_per_s``: each env step runs the
    diver's motion), not here: a wall-clock bound in a test fails on a busy machine.
    """
    motion = DiverMotion(kinematics, MotionConfig(), np.random.default_rng(5))
    kinematics.set_qpos(motion.reset(np.array([0.0, 0.0, -12.0]), 0.0))
    for _ in range(500):  # warm-up: first-call caches and lazy buffers are not growth
        kinematics.set_qpos(motion.step(DT))
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        largest = 0.0
        for _ in range(10_000):
            qpos = motion.step(DT)
            kinematics.set_qpos(qpos)
            largest = max(largest, float(np.max(np.abs(qpos))))
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert math.isfinite(largest)
    assert grown < 64 * 1024, f"{grown} bytes kept over 10,000 steps"
