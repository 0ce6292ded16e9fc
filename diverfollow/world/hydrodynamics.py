"""Fossen hydrodynamics of the BlueROV2 Heavy: the wrench written into MuJoCo's ``xfrc_applied``.

Sources (see ``diverfollow/models/auv/README.md`` for the full list): parameters of
von Benzon et al., "An Open-Source Benchmark Simulator: Control of a BlueROV2 Underwater
Robot", J. Mar. Sci. Eng. 2022, 10(12):1898 (model parameters; Table A1 for the thruster
positions); equations of Fossen, *Handbook of Marine Craft Hydrodynamics and Motion
Control*, Wiley 2011 (2nd ed. 2021): rigid-body kinetics, hydrostatics, added mass and
damping, and ocean-current forces.

Frames: world z up (MuJoCo's). Body frame at the centre of gravity (CG), which is the
MuJoCo body origin: x forward, y left, z up. Fossen writes the body frame x forward,
y starboard, z down; the two differ by a rotation of π about x, under which diagonal
inertia, added-mass and damping matrices and every cross product are unchanged, so his
equations hold here as written. ν = [v; ω] is the body-frame velocity (m/s, rad/s),
v_c the world-frame water current (m/s) and ν_r = ν − [Rᵀ v_c; 0] the velocity
relative to the water (the current is irrotational).

Equations of motion (Fossen 2011, 6-DoF model in relative velocity for an irrotational
current)::

    M_RB ν̇ + C_RB(ν) ν + M_A ν̇_r + C_A(ν_r) ν_r + D(ν_r) ν_r + g(η) = τ

with M_RB = diag(m, m, m, I_x, I_y, I_z), M_A = diag(X_u̇, Y_v̇, Z_ẇ, K_ṗ, M_q̇, N_ṙ)
(added-mass magnitudes), C_A(ν_r) ν_r = [ω × (A₁ v_r); v_r × (A₁ v_r) + ω × (A₂ ω)]
with A₁, A₂ the translational and rotational diagonal blocks of M_A (Fossen's C_A for
a diagonal M_A), D(ν_r) = diag(D_lin) + diag(D_quad)·|ν_r|, and g(η) the weight W = m g at
the CG and the buoyancy B = ρ ∇ g, world-up, at the centre of buoyancy r_b. The body
frame derivative of the current is ν̇_c = −ω × (Rᵀ v_c) + Rᵀ v̇_c, so ν̇_r = ν̇ − [ν̇_c; 0].

How it is put into MuJoCo. MuJoCo integrates the rigid body itself: with the body's
inertia set to M_RB (and the CG at the body origin) it solves
M_RB ν̇ = F + W_b − C_RB(ν) ν for an applied body wrench F, gravity W_b included. Added
mass cannot enter as an explicit force from the last step's acceleration (Z_ẇ > m makes
that iteration diverge), so it is applied implicitly. Write the hydrodynamic and
thrust wrench that does not depend on ν̇ as ::

    f = τ − C_A(ν_r) ν_r − D(ν_r) ν_r + [Rᵀ(B e_z); r_b × Rᵀ(B e_z)] + M_A [ν̇_c; 0]

Fossen's equation gives the acceleration at the current state,
ν̇ = (M_RB + M_A)⁻¹ (f + W_b − C_RB(ν) ν) (element-wise, every matrix being diagonal),
and the wrench applied to MuJoCo is F = f − M_A ν̇. Substituting, M_RB ν̇ =
F + W_b − C_RB(ν) ν holds exactly, so MuJoCo's step reproduces Fossen's ν̇ at every
state; MuJoCo's Euler step is then a semi-implicit Euler step of Fossen's equations.
Were contacts on, the added mass would not be seen by contact forces (a contact
accelerates the body with M_RB only). F is written,
rotated to the world frame, into ``data.xfrc_applied`` of the AUV body (MuJoCo applies
it at the body's centre of mass, here the CG); gravity is MuJoCo's, so the model's
gravity must be (0, 0, −g) and its own fluid model must be off (density = viscosity = 0).
The world runs with contacts disabled in the physics (``<flag contact="disable"/>``) and
detects collisions itself.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from diverfollow.world.auv_params import AUVParams

__all__ = ["fossen_coefficients", "fossen_xfrc"]

# Rows of the coefficient table handed to the kernel; columns are the six body axes.
_RIGID, _ADDED, _LINEAR, _QUADRATIC, _STATICS = range(5)


def fossen_coefficients(params: AUVParams) -> np.ndarray:
    """The (5, 6) coefficient table that :func:`fossen_xfrc` reads, columns the six body axes.

    Rows: rigid-body mass and inertia (kg, kg·m²); added-mass magnitudes; linear damping;
    quadratic damping; statics (weight N, buoyancy N, centre of buoyancy x y z m, 0).
    """
    coefficients = np.zeros((5, 6))
    coefficients[_RIGID] = (params.mass, params.mass, params.mass, *params.inertia)
    coefficients[_ADDED] = params.added_mass
    coefficients[_LINEAR] = params.linear_damping
    coefficients[_QUADRATIC] = params.quadratic_damping
    coefficients[_STATICS, :5] = (params.weight_n, params.buoyancy_n, *params.center_of_buoyancy)
    return coefficients


@njit(cache=True)
def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True)
def _to_world(R: tuple, a: tuple) -> tuple:
    return (
        R[0] * a[0] + R[1] * a[1] + R[2] * a[2],
        R[3] * a[0] + R[4] * a[1] + R[5] * a[2],
        R[6] * a[0] + R[7] * a[1] + R[8] * a[2],
    )


@njit(cache=True)
def _to_body(R: tuple, a: tuple) -> tuple:
    return (
        R[0] * a[0] + R[3] * a[1] + R[6] * a[2],
        R[1] * a[0] + R[4] * a[1] + R[7] * a[2],
        R[2] * a[0] + R[5] * a[1] + R[8] * a[2],
    )


@njit(cache=True)
def fossen_xfrc(
    qpos: np.ndarray,
    qvel: np.ndarray,
    xfrc: np.ndarray,
    tau_body: np.ndarray,
    current_world: np.ndarray,
    current_accel_world: np.ndarray,
    coefficients: np.ndarray,
) -> None:
    """Write into ``xfrc`` (6,) the world-frame force (N) and torque (N·m) at the CG.

    ``qpos`` (7,) and ``qvel`` (6,) are the free joint's slices (world position,
    quaternion w x y z; world linear velocity, body angular velocity); ``tau_body`` (6,)
    is the thrust wrench in the body frame; the current and its derivative are world
    frame (m/s, m/s²); ``coefficients`` is the (5, 6) table of :func:`fossen_coefficients`.
    See the module docstring for the equations.
    """
    if tau_body.shape[0] != 6:
        raise ValueError("tau_body must have shape (6,): body force (N) and torque (N·m)")
    if current_world.shape[0] != 3 or current_accel_world.shape[0] != 3:
        raise ValueError("current_world and current_accel_world must have shape (3,) (m/s, m/s²)")
    # Body-to-world rotation from the unit quaternion, row-major.
    n = 1.0 / math.sqrt(qpos[3] ** 2 + qpos[4] ** 2 + qpos[5] ** 2 + qpos[6] ** 2)
    w, x, y, z = qpos[3] * n, qpos[4] * n, qpos[5] * n, qpos[6] * n
    R = (
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )  # fmt: skip
    v = _to_body(R, (qvel[0], qvel[1], qvel[2]))
    omega = (qvel[3], qvel[4], qvel[5])
    v_current = _to_body(R, (current_world[0], current_world[1], current_world[2]))
    a_current = _to_body(R, (current_accel_world[0], current_accel_world[1], current_accel_world[2]))
    omega_x_vc = _cross(omega, v_current)
    nu_dot_current = (a_current[0] - omega_x_vc[0], a_current[1] - omega_x_vc[1], a_current[2] - omega_x_vc[2])
    v_rel = (v[0] - v_current[0], v[1] - v_current[1], v[2] - v_current[2])
    nu_rel = (v_rel[0], v_rel[1], v_rel[2], omega[0], omega[1], omega[2])

    added = coefficients[_ADDED]
    rigid = coefficients[_RIGID]
    weight, buoyancy = coefficients[_STATICS, 0], coefficients[_STATICS, 1]
    r_b = (coefficients[_STATICS, 2], coefficients[_STATICS, 3], coefficients[_STATICS, 4])

    # C_A(ν_r) ν_r for a diagonal M_A; v_r × (A₁ v_r) is the Munk moment.
    a1v = (added[0] * v_rel[0], added[1] * v_rel[1], added[2] * v_rel[2])
    a2w = (added[3] * omega[0], added[4] * omega[1], added[5] * omega[2])
    ca_force = _cross(omega, a1v)
    munk = _cross(v_rel, a1v)
    ca_spin = _cross(omega, a2w)
    ca = (ca_force[0], ca_force[1], ca_force[2], munk[0] + ca_spin[0], munk[1] + ca_spin[1], munk[2] + ca_spin[2])
    # Buoyancy: world-up B at r_b; world up in the body frame is the third row of R.
    up = (R[6], R[7], R[8])
    f_buoy = (buoyancy * up[0], buoyancy * up[1], buoyancy * up[2])
    m_buoy = _cross(r_b, f_buoy)
    statics = (f_buoy[0], f_buoy[1], f_buoy[2], m_buoy[0], m_buoy[1], m_buoy[2])
    # What MuJoCo adds itself: −C_RB(ν) ν at the CG, and the weight.
    mass_omega_x_v = _cross(omega, (rigid[0] * v[0], rigid[1] * v[1], rigid[2] * v[2]))
    gyro = _cross(omega, (rigid[3] * omega[0], rigid[4] * omega[1], rigid[5] * omega[2]))
    by_mujoco = (
        -mass_omega_x_v[0] - weight * up[0],
        -mass_omega_x_v[1] - weight * up[1],
        -mass_omega_x_v[2] - weight * up[2],
        -gyro[0],
        -gyro[1],
        -gyro[2],
    )

    def applied(i: int) -> float:
        """Generalised force i to apply: f_i − M_A,i ν̇_i, with ν̇_i from Fossen's equation."""
        damping = (coefficients[_LINEAR, i] + coefficients[_QUADRATIC, i] * abs(nu_rel[i])) * nu_rel[i]
        current_inertia = added[i] * nu_dot_current[i] if i < 3 else 0.0
        f = tau_body[i] - ca[i] - damping + statics[i] + current_inertia
        nu_dot = (f + by_mujoco[i]) / (rigid[i] + added[i])
        return f - added[i] * nu_dot

    force = _to_world(R, (applied(0), applied(1), applied(2)))
    torque = _to_world(R, (applied(3), applied(4), applied(5)))
    for i in range(3):
        xfrc[i] = force[i]
        xfrc[3 + i] = torque[i]
