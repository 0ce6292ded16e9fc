"""The BlueROV2 Heavy model: Fossen dynamics, the roll/pitch hold, passive stability, allocation and MJCF.

The key check integrates Fossen's 6-DoF equations independently of the module (matrix
form, scipy's RK45 at rtol 1e-8, quaternion kinematics) and compares MuJoCo's velocity
response with it, for the open-loop vehicle and, with the attitude hold written again
independently, for the closed loop.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import warnings

import mujoco
import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from diverfollow.geometry import (
    euler_from_mat,
    mat_from_euler,
    mat_to_quat,
    quat_to_mat,
)
from diverfollow.world import auv
from diverfollow.world.auv import Hydrodynamics
from diverfollow.world.auv_model import auv_body_xml, auv_default_classes_xml
from diverfollow.world.auv_params import AUVParams
from diverfollow.world.thrusters import ThrusterAllocation

TIMESTEP = 0.005
# As the README asks of the world: Euler, MuJoCo's gravity and no fluid model of its own,
# contacts off in the physics (the world detects collisions itself).
OPTION = (
    f'<option timestep="{TIMESTEP}" integrator="Euler" gravity="0 0 -9.81" density="0" viscosity="0">'
    '<flag contact="disable"/></option>'
)
PARAMS = AUVParams()
OPEN_LOOP = dataclasses.replace(PARAMS, attitude_hold=False)


def world_xml(params: AUVParams = PARAMS, option: str = OPTION, camera_xml: str = "") -> str:
    return (
        f"<mujoco>{option}<default>{auv_default_classes_xml()}</default>"
        f"<worldbody>{auv_body_xml(params, camera_xml)}</worldbody></mujoco>"
    )


def make_sim(
    timestep: float = TIMESTEP, params: AUVParams = PARAMS
) -> tuple[mujoco.MjModel, mujoco.MjData, Hydrodynamics]:
    model = mujoco.MjModel.from_xml_string(world_xml(params, OPTION.replace(f'"{TIMESTEP}"', f'"{timestep}"')))
    return model, mujoco.MjData(model), Hydrodynamics(params, model)


def roll_pitch_deg(data: mujoco.MjData, hydro: Hydrodynamics) -> NDArray[np.float64]:
    return np.degrees(euler_from_mat(data.xmat[hydro.body_id].reshape(3, 3))[:2])


def body_velocity(data: mujoco.MjData, hydro: Hydrodynamics) -> NDArray[np.float64]:
    R = data.xmat[hydro.body_id].reshape(3, 3)
    return np.concatenate([R.T @ data.qvel[0:3], data.qvel[3:6]])


# ------------------------------------------------------------------ reference dynamics


def skew(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def reference_hold_torque(R: NDArray[np.float64], w: NDArray[np.float64], params: AUVParams) -> NDArray[np.float64]:
    """The PD hold written again: the tilt as the rotation vector (body axes) that takes the body's up axis to world up.

    Levelling the body means rotating its up axis z_b = R e_z onto e_z, by the angle
    between them about z_b × e_z (world axes); the error is minus that rotation in body
    axes, so a pure roll φ gives (φ, 0).
    """
    z_body = R[:, 2]
    axis = np.cross(z_body, [0.0, 0.0, 1.0])
    sine = np.linalg.norm(axis)
    if sine < 1e-15:
        return -np.asarray(params.attitude_kd) * w[:2]
    angle = math.atan2(sine, z_body[2])
    error = -(R.T @ (angle * axis / sine))[:2]
    return -np.asarray(params.attitude_kp) * error - np.asarray(params.attitude_kd) * w[:2]


def fossen_rhs(
    y: NDArray[np.float64],
    params: AUVParams,
    tau: NDArray[np.float64],
    current_world: NDArray[np.float64],
    hold: bool = False,
) -> NDArray[np.float64]:
    """d/dt of (world position, quaternion w x y z, body ν) by Fossen (2011) in matrix form.

    C_RB in the parametrisation [[0, −m S(v)], [−m S(v), −S(I ω)]] (r_g = 0), C_A as
    [[0, −S(A₁ v_r)], [−S(A₁ v_r), −S(A₂ ω)]], a constant current. With ``hold`` the
    attitude hold's roll and pitch torques (unsaturated) are added to ``tau``.
    """
    q = y[3:7] / np.linalg.norm(y[3:7])
    R = quat_to_mat(q)
    nu = y[7:13]
    v, w = nu[:3], nu[3:]
    if hold:
        tau = tau + np.concatenate([np.zeros(3), reference_hold_torque(R, w, params), [0.0]])
    v_c = R.T @ current_world
    nu_r = nu - np.concatenate([v_c, np.zeros(3)])
    m = params.mass
    inertia = np.diag(params.inertia)
    M = np.diag([m, m, m, *params.inertia]) + np.diag(params.added_mass)
    C_rb = np.block([[np.zeros((3, 3)), -m * skew(v)], [-m * skew(v), -skew(inertia @ w)]])
    A1 = np.diag(params.added_mass[:3])
    A2 = np.diag(params.added_mass[3:])
    C_a = np.block([[np.zeros((3, 3)), -skew(A1 @ nu_r[:3])], [-skew(A1 @ nu_r[:3]), -skew(A2 @ w)]])
    D = np.diag(params.linear_damping) + np.diag(params.quadratic_damping) * np.abs(nu_r)
    f_weight = R.T @ np.array([0.0, 0.0, -params.mass * params.gravity])
    f_buoyancy = R.T @ np.array([0.0, 0.0, params.water_density * params.displaced_volume * params.gravity])
    g = -np.concatenate([f_weight + f_buoyancy, np.cross(params.center_of_buoyancy, f_buoyancy)])
    nu_dot_current = np.concatenate([-np.cross(w, v_c), np.zeros(3)])
    rhs = tau - C_rb @ nu - C_a @ nu_r - D @ nu_r - g + np.diag(params.added_mass) @ nu_dot_current
    nu_dot = np.linalg.solve(M, rhs)
    qw, qx, qy, qz = q
    q_dot = 0.5 * np.array(
        [
            -qx * w[0] - qy * w[1] - qz * w[2],
            qw * w[0] + qy * w[2] - qz * w[1],
            qw * w[1] - qx * w[2] + qz * w[0],
            qw * w[2] + qx * w[1] - qy * w[0],
        ]
    )
    return np.concatenate([R @ v, q_dot, nu_dot])


def reference_velocities(
    tau: NDArray[np.float64],
    current_world: NDArray[np.float64],
    times: NDArray[np.float64],
    hold: bool = False,
    quat0: NDArray[np.float64] | tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
) -> NDArray[np.float64]:
    y0 = np.concatenate([np.zeros(3), quat0, np.zeros(6)])
    solution = solve_ivp(
        lambda t, y: fossen_rhs(y, PARAMS, tau, current_world, hold),
        (0.0, times[-1]),
        y0,
        t_eval=times,
        rtol=1e-8,
        atol=1e-10,
    )
    assert solution.success
    return solution.y[7:13].T


def mujoco_velocities(
    command: NDArray[np.float64],
    current_world: NDArray[np.float64],
    times: NDArray[np.float64],
    timestep: float,
    params: AUVParams = OPEN_LOOP,
    quat0: NDArray[np.float64] | tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
) -> tuple[NDArray[np.float64], float]:
    """Body velocities at ``times``, and the least headroom (N) a vertical thruster kept at any substep."""
    model, data, hydro = make_sim(timestep, params)
    data.qpos[3:7] = quat0
    substeps_per_sample = round((times[1] - times[0]) / timestep)
    samples = [np.zeros(6)]
    headroom = math.inf
    limits = (PARAMS.thruster_max_forward_n, PARAMS.thruster_max_reverse_n)
    for _ in range(len(times) - 1):
        for _ in range(substeps_per_sample):
            hydro.step(model, data, command, current_world, 1)
            t = hydro.last_thrusts[4:]
            headroom = min(headroom, float(np.min(limits[0] - t)), float(np.min(limits[1] + t)))
        samples.append(body_velocity(data, hydro))
    return np.array(samples), headroom


@pytest.mark.parametrize(
    ("command", "current_world", "timestep"),
    [
        ((0.15, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), TIMESTEP),
        ((0.0, 0.0, 0.6, 0.0), (0.0, 0.0, 0.0), TIMESTEP),
        ((0.0, 0.0, 0.0, 0.6), (0.0, 0.0, 0.0), TIMESTEP),
        ((0.3, 0.0, 0.0, 0.3), (0.0, 0.3, 0.0), TIMESTEP),
        ((0.6, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.001),
    ],
    ids=["surge", "heave", "yaw", "surge+yaw-in-current", "fast-surge-pitching-over"],
)
def test_velocity_response_matches_independent_fossen_integration(
    command: tuple[float, ...], current_world: tuple[float, ...], timestep: float
) -> None:
    """The open-loop vehicle's body velocities over 10 s of a step command follow Fossen's equations.

    Above about 0.33 m/s (surge command ≳ 0.18) the Munk moment of the added mass,
    (Z_ẇ − X_u̇)·u·w, outgrows the hydrostatic pitch stiffness B·BG and the vehicle pitches
    over into a loop. That divergence magnifies the integrator's first-order error (5.5 %
    at 5 ms, 1.1 % at 1 ms), so that case is compared at a 1 ms step.
    """
    allocation = ThrusterAllocation(PARAMS)
    tau = allocation.wrench(allocation.allocate(np.array(command)))
    current = np.array(current_world)
    times = np.arange(201) * 0.05  # 10 s
    simulated, _ = mujoco_velocities(np.array(command), current, times, timestep)
    reference = reference_velocities(tau, current, times)
    # 5 % of each component's peak; components that stay at rounding level (< 1e-3) get 5e-5.
    tolerance = 0.05 * np.maximum(np.abs(reference).max(axis=0), 1e-3)
    error = np.abs(simulated - reference).max(axis=0)
    assert np.all(error <= tolerance), f"max |error| per component {error}, allowed {tolerance}"


@pytest.mark.parametrize(
    ("command", "current_world", "tilt_deg"),
    [
        ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0)),
        ((0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0)),
        pytest.param((0.6, 0.3, 0.2, 0.3), (0.2, 0.1, 0.0), (0.0, 0.0), marks=pytest.mark.slow),
        ((0.3, 0.0, -0.2, 0.0), (0.0, 0.0, 0.0), (6.0, -5.0)),
    ],
    ids=["full-surge", "full-sway", "mixed-in-current", "levelling-from-a-tilt"],
)
def test_closed_loop_response_matches_fossen_with_an_independent_hold(
    command: tuple[float, ...], current_world: tuple[float, ...], tilt_deg: tuple[float, float]
) -> None:
    """With the hold on, MuJoCo follows Fossen's equations closed by an independently written PD hold.

    The hold uses the vertical thrusters only. These runs keep them short of their limits,
    so the hold's torques are delivered in full and the pilot's wrench is scaled (where
    horizontal thrusters bind) exactly as in the open-loop allocation: the reference adds
    the unsaturated PD torques to the open-loop wrench.
    """
    allocation = ThrusterAllocation(PARAMS)
    tau = allocation.wrench(allocation.allocate(np.array(command)))
    current = np.array(current_world)
    quat0 = mat_to_quat(mat_from_euler(math.radians(tilt_deg[0]), math.radians(tilt_deg[1]), 0.4))
    times = np.arange(201) * 0.05  # 10 s
    simulated, headroom = mujoco_velocities(np.array(command), current, times, TIMESTEP, PARAMS, quat0)
    assert headroom > 1.0
    reference = reference_velocities(tau, current, times, hold=True, quat0=quat0)
    tolerance = 0.05 * np.maximum(np.abs(reference).max(axis=0), 1e-3)
    error = np.abs(simulated - reference).max(axis=0)
    assert np.all(error <= tolerance), f"max |error| per component {error}, allowed {tolerance}"


@pytest.mark.parametrize("hold", [True, False], ids=["hold-on", "hold-off"])
def test_step_equals_python_loop_of_thrusts_apply_and_mj_step(hold: bool) -> None:
    command = np.array([0.4, -0.2, 0.3, 0.5])
    current = np.array([0.1, 0.3, 0.0])
    current_accel = np.array([0.0, 0.01, 0.0])
    model, compiled, hydro = make_sim(params=dataclasses.replace(PARAMS, attitude_hold=hold))
    python = mujoco.MjData(model)
    for d in (compiled, python):
        d.qpos[3:7] = mat_to_quat(mat_from_euler(0.2, -0.1, 0.5))
    hydro.step(model, compiled, command, current, 100, current_accel)
    for _ in range(100):
        thrusts = hydro.thrusts(python, command)
        torque = hydro.attitude_torque(python)
        np.testing.assert_array_equal(thrusts, hydro.allocation.allocate(command, torque))
        assert np.any(torque != 0.0) == hold
        hydro.apply(python, hydro.allocation.wrench(thrusts), current, current_accel)
        mujoco.mj_step(model, python)
    np.testing.assert_array_equal(compiled.qpos, python.qpos)
    np.testing.assert_array_equal(compiled.qvel, python.qvel)
    np.testing.assert_array_equal(hydro.last_thrusts, thrusts)


@pytest.fixture
def without_compiled_loop(monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    """The compiled physics loop made unbuildable (its C library "missing"), restored after."""

    def missing_library() -> None:
        raise ImportError("MuJoCo's C library was not found (simulated by the test)")

    auv._compiled_substeps.cache_clear()
    monkeypatch.setattr(auv, "_load_c_mj_step", missing_library)
    yield
    monkeypatch.undo()
    auv._compiled_substeps.cache_clear()


def _run_commands(params: AUVParams) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    rng = np.random.default_rng(11)
    model, data, hydro = make_sim(params=params)
    data.qpos[3:7] = mat_to_quat(mat_from_euler(0.2, -0.1, 0.5))
    for command in rng.uniform(-1.0, 1.0, size=(30, 4)):
        hydro.step(model, data, command, np.array([0.2, -0.1, 0.05]), 20, np.array([0.0, 0.01, 0.0]))
    return data.qpos.copy(), data.qvel.copy(), hydro.last_thrusts


@pytest.mark.parametrize("hold", [True, False], ids=["hold-on", "hold-off"])
def test_without_the_compiled_loop_step_warns_once_and_matches_it(hold: bool, request: pytest.FixtureRequest) -> None:
    params = dataclasses.replace(PARAMS, attitude_hold=hold)
    compiled = _run_commands(params)
    assert auv._compiled_substeps() is not None, "the compiled loop should build in the test environment"
    request.getfixturevalue("without_compiled_loop")
    with pytest.warns(RuntimeWarning, match=r"compiled physics loop is unavailable \(ImportError: .*twice as slow"):
        fallback = _run_commands(params)
    assert auv._compiled_substeps() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the warning comes once, not at every step
        again = _run_commands(params)
    for a, b, c in zip(compiled, fallback, again, strict=True):
        assert np.all(np.isfinite(a)) and np.any(a != 0.0)
        np.testing.assert_allclose(b, a, rtol=0.0, atol=1e-12)  # the same kernels: equal in practice
        np.testing.assert_array_equal(c, b)


def test_a_pickled_simulation_continues_identically() -> None:
    command = np.array([0.3, 0.1, -0.2, 0.4])
    current = np.array([0.0, 0.2, 0.0])
    sim = make_sim()
    sim[1].qpos[3:7] = mat_to_quat(mat_from_euler(0.1, 0.05, 0.0))
    sim[2].step(sim[0], sim[1], command, current, 50)
    copy = pickle.loads(pickle.dumps(sim))
    np.testing.assert_array_equal(copy[2].last_thrusts, sim[2].last_thrusts)
    for model, data, hydro in (sim, copy):
        hydro.step(model, data, command, current, 50)
    np.testing.assert_array_equal(sim[1].qpos, copy[1].qpos)
    np.testing.assert_array_equal(sim[1].qvel, copy[1].qvel)
    np.testing.assert_array_equal(sim[2].last_thrusts, copy[2].last_thrusts)


def test_two_simulations_of_the_same_inputs_agree_bit_for_bit() -> None:
    rng = np.random.default_rng(3)
    commands = rng.uniform(-1.0, 1.0, size=(40, 4))
    runs = []
    for _ in range(2):
        model, data, hydro = make_sim()
        for command in commands:
            hydro.step(model, data, command, np.array([0.1, -0.2, 0.0]), 20)
        runs.append((data.qpos.copy(), data.qvel.copy(), hydro.last_thrusts))
    for first, second in zip(*runs, strict=True):
        np.testing.assert_array_equal(first, second)


# ------------------------------------------------------------------ statics


def test_passively_stable_in_roll_and_pitch_and_slightly_heavy() -> None:
    assert 0.5 < PARAMS.weight_n - PARAMS.buoyancy_n < 1.5
    model, data, hydro = make_sim(params=OPEN_LOOP)
    data.qpos[3:7] = mat_to_quat(mat_from_euler(math.radians(20.0), math.radians(15.0), 0.0))
    hydro.step(model, data, np.zeros(4), np.zeros(3), int(20.0 / TIMESTEP))
    np.testing.assert_array_equal(hydro.last_thrusts, np.zeros(8))
    roll, pitch, _ = euler_from_mat(data.xmat[hydro.body_id].reshape(3, 3))
    assert abs(math.degrees(roll)) < 2.0
    assert abs(math.degrees(pitch)) < 2.0
    assert data.qpos[2] < -0.1  # sinks slowly: terminal heave speed of ~1 N net weight is ~3 cm/s
    assert -0.1 < data.qvel[2] < 0.0


def test_neutral_at_rest_apart_from_net_weight() -> None:
    model, data, hydro = make_sim()
    hydro.apply(data, np.zeros(6), np.zeros(3))
    mujoco.mj_forward(model, data)
    accel = data.qacc[:3]
    expected = -(PARAMS.weight_n - PARAMS.buoyancy_n) / (PARAMS.mass + PARAMS.added_mass[2])
    np.testing.assert_allclose(accel, [0.0, 0.0, expected], atol=1e-12)


# ------------------------------------------------------------------ attitude hold


def run_substeps(
    command: tuple[float, ...], seconds: float, params: AUVParams = PARAMS, quat0: tuple[float, ...] = (1, 0, 0, 0)
) -> tuple[mujoco.MjData, Hydrodynamics, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Hold ``command`` for ``seconds``, one substep per step() call.

    Returns the data, the Hydrodynamics, and per substep the body velocity (n, 6), roll and
    pitch (n, 2) in degrees and the thrusts (n, 8).
    """
    model, data, hydro = make_sim(params=params)
    data.qpos[3:7] = quat0
    c, current = np.array(command, dtype=np.float64), np.zeros(3)
    velocity, attitude, thrusts = [], [], []
    for _ in range(round(seconds / TIMESTEP)):
        hydro.step(model, data, c, current, 1)
        velocity.append(body_velocity(data, hydro))
        attitude.append(roll_pitch_deg(data, hydro))
        thrusts.append(hydro.last_thrusts)
    return data, hydro, np.array(velocity), np.array(attitude), np.array(thrusts)


def steady_speed(max_force: float, linear: float, quadratic: float) -> float:
    """u > 0 with linear·u + quadratic·u² = max_force."""
    return (-linear + math.sqrt(linear**2 + 4.0 * quadratic * max_force)) / (2.0 * quadratic)


def test_without_the_hold_the_vehicle_pitches_over_at_cruise_speed() -> None:
    """The problem the hold solves: the Munk moment beats the righting moment above ≈ 0.33 m/s."""
    _, _, _, attitude, _ = run_substeps((1.0, 0.0, 0.0, 0.0), 20.0, OPEN_LOOP)
    assert np.abs(attitude[:, 1]).max() > 45.0
    _, _, _, attitude, _ = run_substeps((0.0, 1.0, 0.0, 0.0), 20.0, OPEN_LOOP)
    assert np.abs(attitude[:, 0]).max() > 45.0


@pytest.mark.parametrize(
    ("command", "axis"),
    [((1.0, 0.0, 0.0, 0.0), 0), ((0.0, 1.0, 0.0, 0.0), 1), ((-1.0, 0.0, 0.0, 0.0), 0), ((1.0, 1.0, 0.0, 0.0), None)],
    ids=["surge", "sway", "astern", "surge+sway"],
)
def test_the_hold_keeps_the_vehicle_level_at_full_surge_and_sway(
    command: tuple[float, ...], axis: int | None
) -> None:
    """20 s of a full command: |roll|, |pitch| < 5° throughout, thrusts within limits at every substep, steady speed."""
    _, hydro, velocity, attitude, thrusts = run_substeps(command, 20.0)
    assert np.abs(attitude).max() < 5.0, f"max |roll|, |pitch| {np.abs(attitude).max(axis=0)} deg"
    assert np.all(thrusts <= PARAMS.thruster_max_forward_n)
    assert np.all(thrusts >= -PARAMS.thruster_max_reverse_n)
    one_second = round(1.0 / TIMESTEP)
    final, earlier = velocity[-1], velocity[-5 * one_second]
    np.testing.assert_allclose(final[:3], earlier[:3], atol=2e-3)  # steady
    if axis is not None:
        # The horizontal thrusters reach their limits and the hold costs the pilot nothing:
        # the speed is that of the full max_wrench against the damping.
        linear, quadratic = PARAMS.linear_damping[axis], PARAMS.quadratic_damping[axis]
        expected = steady_speed(hydro.allocation.max_wrench[axis], linear, quadratic)
        assert abs(final[axis]) == pytest.approx(expected, rel=2e-3)
        assert abs(final[axis]) >= 0.7
        assert np.sign(final[axis]) == np.sign(command[axis])
    else:
        assert np.linalg.norm(final[:2]) >= 0.7


@pytest.mark.parametrize("yaw", [1.0, -0.5])
def test_yaw_command_works_with_the_hold_on(yaw: float) -> None:
    _, hydro, velocity, attitude, thrusts = run_substeps((0.0, 0.0, 0.0, yaw), 10.0)
    max_torque = abs(yaw) * hydro.allocation.max_wrench[3]
    expected = steady_speed(max_torque, PARAMS.linear_damping[5], PARAMS.quadratic_damping[5])
    assert velocity[-1, 5] == pytest.approx(math.copysign(expected, yaw), rel=2e-3)
    assert np.abs(attitude).max() < 1.0
    assert np.all(thrusts <= PARAMS.thruster_max_forward_n) and np.all(thrusts >= -PARAMS.thruster_max_reverse_n)
    # Turning while surging at full speed: still level.
    _, _, velocity, attitude, _ = run_substeps((1.0, 0.0, 0.0, yaw), 10.0)
    assert np.abs(attitude).max() < 5.0
    assert velocity[-1, 5] * yaw > 0.0


def test_the_hold_levels_a_tilted_vehicle_quickly_without_overshoot() -> None:
    quat0 = tuple(mat_to_quat(mat_from_euler(math.radians(25.0), math.radians(-20.0), 1.0)))
    _, _, _, attitude, thrusts = run_substeps((0.0, 0.0, 0.0, 0.0), 3.0, quat0=quat0)
    after_one_second = attitude[round(1.0 / TIMESTEP) :]
    assert np.abs(after_one_second).max() < 0.5
    assert attitude[:, 0].min() > -1.0 and attitude[:, 1].max() < 1.0  # critically damped-ish
    # Levelling from 25° asks more than the thrusters give: saturated, never past a limit.
    assert np.isclose(thrusts.min(), -PARAMS.thruster_max_reverse_n)
    assert thrusts.min() >= -PARAMS.thruster_max_reverse_n and thrusts.max() <= PARAMS.thruster_max_forward_n


def test_the_hold_has_priority_over_the_pilot_when_thrusters_saturate() -> None:
    """Full climb asks all four vertical thrusters for full reverse; the pilot is scaled to leave the hold room."""
    quat0 = tuple(mat_to_quat(mat_from_euler(0.0, math.radians(10.0), 0.0)))
    model, data, hydro = make_sim()
    data.qpos[3:7] = quat0
    torque = hydro.attitude_torque(data)
    thrusts = hydro.thrusts(data, np.array([0.0, 0.0, 1.0, 0.0]))
    wrench = hydro.allocation.wrench(thrusts)
    np.testing.assert_allclose(wrench[3:5], torque, atol=1e-9)  # the hold gets all it asks
    assert 0.0 < wrench[2] < hydro.allocation.max_wrench[2]  # climb scaled down, not reversed
    np.testing.assert_allclose(wrench[[0, 1, 5]], 0.0, atol=1e-9)
    assert np.isclose(thrusts.min(), -PARAMS.thruster_max_reverse_n)


# ------------------------------------------------------------------ allocation


def wanted_wrench(allocation: ThrusterAllocation, command: NDArray[np.float64]) -> NDArray[np.float64]:
    surge, sway, heave, yaw = np.clip(command, -1.0, 1.0) * allocation.max_wrench
    return np.array([surge, sway, heave, 0.0, 0.0, yaw])


def test_allocated_wrench_is_parallel_to_the_wanted_one_within_limits() -> None:
    allocation = ThrusterAllocation(PARAMS)
    rng = np.random.default_rng(0)
    commands = np.vstack([rng.uniform(-1.0, 1.0, size=(200, 4)), np.eye(4), -np.eye(4)])
    for command in commands:
        thrusts = allocation.allocate(command)
        assert np.all(thrusts <= PARAMS.thruster_max_forward_n + 1e-9)
        assert np.all(thrusts >= -PARAMS.thruster_max_reverse_n - 1e-9)
        wanted = wanted_wrench(allocation, command)
        got = allocation.wrench(thrusts)
        scale = got @ wanted / (wanted @ wanted)
        assert 0.0 < scale <= 1.0 + 1e-12
        np.testing.assert_allclose(got, scale * wanted, atol=1e-9)
        saturated = np.isclose(thrusts, PARAMS.thruster_max_forward_n) | np.isclose(
            thrusts, -PARAMS.thruster_max_reverse_n
        )
        assert scale > 1.0 - 1e-12 or np.any(saturated), "scaled down without reaching a limit"


def test_attitude_torques_come_first_and_the_pilot_wrench_is_scaled_into_the_headroom() -> None:
    allocation = ThrusterAllocation(PARAMS)
    rng = np.random.default_rng(1)
    limits = (PARAMS.thruster_max_forward_n, PARAMS.thruster_max_reverse_n)
    scaled_pilot = scaled_hold = 0
    for _ in range(400):
        command = rng.uniform(-1.0, 1.0, size=4)
        torque = rng.uniform(-1.5, 1.5, size=2) * allocation.max_attitude_torque
        thrusts = allocation.allocate(command, torque)
        assert np.all(thrusts <= limits[0]) and np.all(thrusts >= -limits[1])
        got = allocation.wrench(thrusts)
        # The hold's part: the torque asked, or, if that alone passes a limit, the same direction scaled down.
        hold = allocation.wrench(allocation.allocate(np.zeros(4), torque))
        hold_scale = hold[3:5] @ torque / (torque @ torque)
        np.testing.assert_allclose(hold[3:5], hold_scale * torque, atol=1e-9)
        assert 0.0 < hold_scale <= 1.0 + 1e-12
        scaled_hold += hold_scale < 1.0 - 1e-9
        # What is left is the pilot's wrench, scaled by a factor in [0, 1].
        wanted = wanted_wrench(allocation, command)
        pilot = got - hold
        pilot_scale = pilot @ wanted / (wanted @ wanted)
        np.testing.assert_allclose(pilot, pilot_scale * wanted, atol=1e-9)
        assert -1e-12 <= pilot_scale <= 1.0 + 1e-12
        saturated = np.isclose(thrusts, limits[0]) | np.isclose(thrusts, -limits[1])
        assert pilot_scale > 1.0 - 1e-12 or np.any(saturated), "scaled down without reaching a limit"
        scaled_pilot += pilot_scale < 1.0 - 1e-9
    assert scaled_pilot > 50 and scaled_hold > 50  # both cases were exercised


def test_attitude_torque_comes_from_the_vertical_thrusters_and_its_maximum() -> None:
    allocation = ThrusterAllocation(PARAMS)
    for axis, (row, lever) in enumerate(((3, 0.218), (4, 0.120))):
        torque = np.zeros(2)
        torque[axis] = 100.0  # more than the thrusters give
        thrusts = allocation.allocate(np.zeros(4), torque)
        np.testing.assert_allclose(thrusts[:4], 0.0, atol=1e-12)
        got = allocation.wrench(thrusts)
        # Two vertical thrusters forward, two in reverse: the reverse limit binds.
        assert got[row] == pytest.approx(4 * lever * PARAMS.thruster_max_reverse_n)
        assert got[row] == pytest.approx(allocation.max_attitude_torque[axis])
        np.testing.assert_allclose(np.delete(got, row), 0.0, atol=1e-9)


def test_full_commands_reach_max_wrench_and_show_the_forward_reverse_asymmetry() -> None:
    allocation = ThrusterAllocation(PARAMS)
    for axis, row in enumerate((0, 1, 2, 5)):
        full = np.zeros(4)
        full[axis] = 1.0
        positive = allocation.wrench(allocation.allocate(full))[row]
        negative = allocation.wrench(allocation.allocate(-full))[row]
        strongest = max(abs(positive), abs(negative))
        assert strongest == pytest.approx(allocation.max_wrench[axis])
    # The vertical thrusters all push down under forward thrust (ArduSub's layout), so a
    # full climb runs them in reverse (4 × 40 N) and a full dive forward (4 × 50 N). The
    # horizontal ones are mirrored front to rear, so surge is symmetric.
    up = allocation.wrench(allocation.allocate(np.array([0.0, 0.0, 1.0, 0.0])))[2]
    down = allocation.wrench(allocation.allocate(np.array([0.0, 0.0, -1.0, 0.0])))[2]
    assert up == pytest.approx(4 * PARAMS.thruster_max_reverse_n)
    assert down == pytest.approx(-4 * PARAMS.thruster_max_forward_n)
    assert up < abs(down)
    ahead = allocation.wrench(allocation.allocate(np.array([1.0, 0.0, 0.0, 0.0])))[0]
    astern = allocation.wrench(allocation.allocate(np.array([-1.0, 0.0, 0.0, 0.0])))[0]
    assert ahead == pytest.approx(-astern)
    assert ahead == pytest.approx(4 * PARAMS.thruster_max_reverse_n * math.sqrt(0.5))


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((4, 1)), np.array([0.0, math.nan, 0.0, 0.0])])
def test_allocate_and_step_reject_bad_commands(bad: NDArray[np.float64]) -> None:
    with pytest.raises(ValueError, match="command"):
        ThrusterAllocation(PARAMS).allocate(bad)
    model, data, hydro = make_sim()
    with pytest.raises(ValueError, match="command"):
        hydro.step(model, data, bad, np.zeros(3), 2)
    with pytest.raises(ValueError, match="command"):
        hydro.thrusts(data, bad)


@pytest.mark.parametrize("bad", [np.zeros(3), np.array([0.0, math.inf])])
def test_allocate_rejects_bad_attitude_torques(bad: NDArray[np.float64]) -> None:
    with pytest.raises(ValueError, match="attitude_torque"):
        ThrusterAllocation(PARAMS).allocate(np.zeros(4), bad)


@pytest.mark.parametrize("bad", [np.zeros(6), np.full(8, math.inf)])
def test_wrench_rejects_bad_thrusts(bad: NDArray[np.float64]) -> None:
    with pytest.raises(ValueError, match="thrusts"):
        ThrusterAllocation(PARAMS).wrench(bad)


# ------------------------------------------------------------------ MJCF and validation


def test_mjcf_compiles_steps_without_warnings_and_names_everything() -> None:
    camera = '<camera name="onboard" pos="0.24 0 0" xyaxes="0 -1 0 0 0 1" fovy="64"/>'
    model = mujoco.MjModel.from_xml_string(world_xml(camera_xml=camera))
    data = mujoco.MjData(model)
    hydro = Hydrodynamics(PARAMS, model)
    hydro.step(model, data, np.array([0.5, 0.2, -0.3, 0.4]), np.array([0.2, 0.0, 0.0]), 400)
    warnings = [mujoco.mjtWarning(i).name for i, w in enumerate(data.warning) if w.number]
    assert not warnings
    for kind, count in [
        (mujoco.mjtObj.mjOBJ_BODY, model.nbody),
        (mujoco.mjtObj.mjOBJ_GEOM, model.ngeom),
        (mujoco.mjtObj.mjOBJ_SITE, model.nsite),
        (mujoco.mjtObj.mjOBJ_JOINT, model.njnt),
    ]:
        first = 1 if kind == mujoco.mjtObj.mjOBJ_BODY else 0  # body 0 is the world
        assert all(mujoco.mj_id2name(model, kind, i) for i in range(first, count)), kind
    assert model.camera("onboard").bodyid[0] == hydro.body_id
    assert model.joint("auv_root").type[0] == mujoco.mjtJoint.mjJNT_FREE
    colliding = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    assert [model.geom(g).name for g in colliding] == ["auv_collision_hull"]
    np.testing.assert_allclose(model.geom("auv_collision_hull").size, PARAMS.hull_half_extents)
    assert model.geom("auv_collision_hull").rgba[3] == 0.0
    assert set(model.geom_group[[g for g in range(model.ngeom) if g not in colliding]]) == {1}
    np.testing.assert_allclose(model.site("auv_cb").pos, PARAMS.center_of_buoyancy)
    assert model.geom_matid.max() == -1 and model.ntex == 0 and model.nmesh == 0


def test_thruster_sites_match_the_allocation_geometry() -> None:
    model = mujoco.MjModel.from_xml_string(world_xml())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    allocation = ThrusterAllocation(PARAMS)
    for i in range(8):
        site = model.site(f"thruster_{i}").id
        np.testing.assert_allclose(data.site_xpos[site], allocation.positions[i], atol=1e-12)
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3)[:, 2], allocation.directions[i], atol=1e-6)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mass", -1.0),
        ("inertia", (0.1, 0.1, 0.5)),
        ("added_mass", (1.0, 2.0)),
        ("hull_half_extents", (0.2, 0.0, 0.1)),
        ("attitude_hold", "yes"),
        ("attitude_kp", (80.0, -1.0)),
        ("attitude_kd", (12.0,)),
        ("attitude_kd", (12.0, math.nan)),
    ],
)
def test_params_validation_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"AUVParams.{field}"):
        AUVParams(**{field: value})


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ('<option gravity="0 0 -9.8"/>', "gravity"),
        ('<option density="1000"/>', "fluid model"),
    ],
)
def test_hydrodynamics_rejects_an_inconsistent_model(option: str, message: str) -> None:
    model = mujoco.MjModel.from_xml_string(world_xml(option=option))
    with pytest.raises(ValueError, match=message):
        Hydrodynamics(PARAMS, model)
